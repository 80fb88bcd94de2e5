"""The whole public API of pdt, used as a typed program: `mypy --strict` passes on it
(test_typing.py), and it runs, on the shipped hopper data with a tiny model."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import numpy.typing as npt

import pdt
import pdt.experiment
from pdt.results import (BuildReport, ConvertSummary, Episode, EvalSummary, ExperimentRun,
                         ExperimentSummary, RegistryEntry, RlSummary, Score, TrainSummary)

TINY: Dict[str, Any] = dict(n_layer=1, embed_dim=16, n_head=1, context=5, rtg_bins=8,
                               batch_size=8, warmup_steps=5, log_every=5, save_every=1000,
                               threads=2)


def data(shipped: Path, work: Path) -> pdt.Dataset:
    size: int = pdt.export(shipped, work / "hopper.hdf5")
    assert size > 0
    c: ConvertSummary = pdt.convert(work / "hopper.hdf5", work / "hopper", env="hopper")
    n: int = c.n_transitions
    assert c.return_ is not None and c.return_.max >= c.return_.min and n > 0
    minari_dir, minari_id = pdt.export_minari(c.output, work / "minari")
    assert isinstance(minari_dir, Path) and minari_id.startswith("pdt/")
    ds = pdt.Dataset(c.output)
    t: pdt.Trajectory = ds[0]
    obs: np.ndarray = t.observations
    assert obs.shape[1] == ds.obs_dim and len(t) > 0 and t.total_return == float(t.returns_to_go[0])
    labelled: pdt.LabelledSubset = ds.labelled_subset(3, seed=0)
    lengths: List[int] = [len(x) for x in labelled]
    assert len(lengths) == 3 and ds.state_mean.shape == (ds.obs_dim,)
    return ds


def train(ds: pdt.Dataset, work: Path) -> List[Path]:
    pre: TrainSummary = pdt.pretrain(ds, work / "pre.mpk", steps=10, **TINY)
    ft: TrainSummary = pdt.finetune(work / "pre.mpk", ds, work / "ft.mpk", trajectories=3,
                                    eval_episodes=1, epochs=2, steps_per_epoch=5, max_steps=20,
                                    **TINY)
    score: Optional[Score] = ft.score
    assert score is not None and score.epochs_averaged == 2
    epochs: List[EvalSummary] = ft.epochs
    assert [e.epoch for e in epochs] == [1, 2]
    dt: TrainSummary = pdt.train_dt(ds, work / "dt.mpk", trajectories=3, steps=5, **TINY)
    bc: TrainSummary = pdt.train_bc(ds, work / "bc.mpk", steps=5, **TINY)
    small = dict(hidden=16, layers=1, batch_size=8, n_actions=2, threads=2)
    cql: RlSummary = pdt.train_cql(ds, work / "cql.mpk", trajectories=3, steps=3, **small)
    cql_bc: RlSummary = pdt.train_cql_bc(ds, work / "cqlbc.mpk", trajectories=3, steps=3,
                                         **small)
    assert cql_bc.pool_pairs is not None and cql.last is not None
    assert pre.loss_rtg is None and ft.loss_rtg is not None
    assert pre.to_dict()["kind"] == pre["kind"] == "pretrain"
    return [Path(s.checkpoint) for s in (ft, dt, bc)] + [Path(cql.checkpoint)]


def evaluate(checkpoints: List[Path]) -> None:
    for ckpt in checkpoints:
        ev: EvalSummary = pdt.evaluate(ckpt, episodes=2, max_steps=20, threads=2)
        episodes: List[Episode] = ev.episodes
        assert len(episodes) == 2 and all(e.length <= 20 for e in episodes)
        mean: float = ev.d4rl_normalized_mean
        assert np.isfinite(mean)
    policy = pdt.Policy.load(checkpoints[0])
    env: pdt.Env = pdt.make_env(policy.env)
    obs, _ = env.reset(seed=0)
    policy.reset(seed=0)
    reward = 0.0
    for _ in range(5):
        action: npt.NDArray[np.float32] = policy.act(obs, reward)
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break


def envs() -> None:
    env = pdt.make_env("Hopper-v5")
    _, info = env.reset(seed=1)
    assert "x_position" in info
    kitchen = pdt.make_env("FrankaKitchen-v1", tasks_to_complete=["microwave"])
    assert isinstance(kitchen, pdt.KitchenEnv) and kitchen.tasks == ["microwave"]
    vec: pdt.VecEnv = pdt.make_vec("Hopper-v4", 3, threads=1)
    o, _ = vec.reset(seed=0)
    o, r, term, trunc, vinfo = vec.step(np.zeros((3, 3), np.float32))
    assert o.shape == (3, 11) and r.shape == (3,) and "_x_position" in vinfo


def registry(work: Path) -> None:
    rows: List[RegistryEntry] = pdt.datasets.list(dir=work / "registry")
    assert all(r.built is None for r in rows)
    report: BuildReport = pdt.datasets.build("pdt/maze2d-large-v0", transitions=500,
                                             dir=work / "registry")
    where: Path = pdt.datasets.path("pdt/maze2d-large-v0", dir=work / "registry")
    assert Path(report.path) == where and pdt.datasets.resolve(str(where)) == str(where)
    try:
        pdt.datasets.path("pdt/hopper-medium-v0", dir=work / "registry")
    except ValueError as e:
        assert "pdt datasets build" in str(e)
    assert issubclass(pdt.PdtError, Exception)


def experiment_line(file: Path, runs: Path) -> str:
    """An experiment's outcome in a line (typed; test_experiment_ray.py runs experiments)."""
    summary: ExperimentSummary = pdt.experiment.run(file, runs=runs, jobs=2)
    run: Optional[ExperimentRun] = summary.run
    done = 0 if run is None else run.done + run.already_done
    return f"{done} jobs, table {summary.report.table_md}, {len(summary.report.still_rising)} rising"


def main(shipped: Path, work: Path) -> None:
    work.mkdir(parents=True, exist_ok=True)
    ds = data(shipped, work)
    evaluate(train(ds, work))
    envs()
    registry(work)
    print(f"pdt {pdt.__version__}: the typed API ran")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
