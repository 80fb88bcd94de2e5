"""pdt: Pre-trained Decision Transformers for semi-supervised offline RL.

Pre-train once on reward-free logs, fine-tune on a few reward-labelled trajectories, and score
the result in real MuJoCo. This package is a thin layer over pdt's Rust crates (the same code
as the ``pdt`` command line), so the summaries it returns are the CLI's ``--json`` objects::

    import pdt

    pdt.convert("hopper-medium-replay-v2.hdf5", "data/hopper-mr")
    pdt.pretrain("data/hopper-mr", "pre.mpk", steps="100k")
    pdt.finetune("pre.mpk", "data/hopper-mr", "ft.mpk", trajectories=10, steps=5000)
    print(pdt.evaluate("ft.mpk", episodes=10).d4rl_normalized_mean)

Conventions follow gymnasium and d3rlpy: ``make_env(id)`` gives a ``gymnasium.Env`` (and
``import pdt`` registers ``gymnasium.make("pdt/Hopper-v4")`` and the others); ``make_vec(id, n)``
a ``gymnasium.vector.VectorEnv`` stepped in Rust; a ``Dataset`` holds trajectories of numpy
arrays; ``Policy.act(obs, reward)`` drives a checkpoint from your own loop. Every ``data`` or
``pool`` argument, and ``Dataset``, takes a registry name (``"pdt/hopper-medium-v0"``) once
``pdt.datasets.build`` has built it.

Long calls release the GIL and draw a progress bar on stderr when it is a terminal; Ctrl-C
stops them cleanly (no half-written output; an interrupted training run keeps its checkpoint
for ``resume=True``). Bad input raises ``ValueError``, ``FileNotFoundError``,
``FileExistsError`` or ``pdt.PdtError`` with the CLI's one-line message.
"""

from __future__ import annotations

import importlib.util
import json
import os
import warnings
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import _pdt
from .results import ConvertSummary, EvalSummary, RlSummary, TrainSummary
from ._pdt import (
    DEFAULT_EPISODES,
    DEFAULT_RTG_SAMPLES,
    DEFAULT_SHARD_MIB,
    DEFAULT_TRAJECTORIES,
    PdtError,
    __version__,
)

__all__ = [
    "DEFAULT_EPISODES",
    "DEFAULT_RTG_SAMPLES",
    "DEFAULT_SHARD_MIB",
    "DEFAULT_TRAJECTORIES",
    "Box",
    "Dataset",
    "Env",
    "KitchenEnv",
    "LabelledSubset",
    "PdtError",
    "Policy",
    "Trajectory",
    "TrainSummary",
    "RlSummary",
    "EvalSummary",
    "ConvertSummary",
    "VecEnv",
    "convert",
    "datasets",
    "evaluate",
    "export",
    "export_minari",
    "finetune",
    "make_env",
    "make_vec",
    "pretrain",
    "results",
    "train_bc",
    "train_cql",
    "train_cql_bc",
    "train_dt",
    "__version__",
]

PathLike = Union[str, "os.PathLike[str]"]
Steps = Union[int, str]


def _use_installed_gymnasium_assets() -> None:
    """Points pdt at the robot XMLs of the installed gymnasium (without importing it)."""
    try:
        spec = importlib.util.find_spec("gymnasium")
    except (ImportError, ValueError):
        return
    if spec is None or not spec.submodule_search_locations:
        return
    assets = Path(list(spec.submodule_search_locations)[0]) / "envs" / "mujoco" / "assets"
    if (assets / "hopper.xml").is_file():
        _pdt.set_assets_dir(str(assets))


_use_installed_gymnasium_assets()


def _path(p: Any, what: str) -> str:
    if isinstance(p, (Dataset, LabelledSubset)):
        p = p.path
    try:
        return os.fspath(p)
    except TypeError:
        raise TypeError(f"{what} must be a path (str or os.PathLike), not {type(p).__name__}") from None


def _opt_path(p: Any, what: str) -> Optional[str]:
    return None if p is None else _path(p, what)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    raise TypeError(f"settings: cannot pass a {type(v).__name__}")


# --------------------------------------------------------------------------------------------
# Data


def convert(
    src: PathLike,
    out: PathLike,
    env: Optional[str] = None,
    *,
    force: bool = False,
    shard_mib: int = DEFAULT_SHARD_MIB,
    threads: int = 0,
    kitchen_reward: Optional[str] = None,
) -> ConvertSummary:
    """Converts a D4RL HDF5 file into a pdt dataset directory (MCAP shards + manifest.json).

    ``src`` is a D4RL HDF5 file or a Minari dataset's directory. ``env`` is halfcheetah,
    hopper, walker2d, maze2d-umaze, maze2d-medium, maze2d-large or kitchen; from the Minari
    dataset's env spec, else guessed from the file name, when omitted. Returns a
    :class:`pdt.results.ConvertSummary` (``pdt convert --json``: paths, sizes, seconds,
    trajectories, returns, ...). The output appears only when complete;
    it must not exist unless ``force``. Kitchen data are relabelled: ``kitchen_reward`` is
    "ordered" (the default, the paper's), "once" (D4RL's) or "count" (Minari's).
    """
    return ConvertSummary.from_dict(json.loads(
        _pdt.convert(_path(src, "src"), _path(out, "out"), env, force, shard_mib, threads,
                     kitchen_reward)
    ))


def export(dataset: Union[PathLike, "Dataset"], out: PathLike, *, force: bool = False) -> int:
    """Writes a pdt dataset back to a D4RL HDF5 file (for any other D4RL tool); returns its size
    in bytes."""
    return _pdt.export(datasets.resolve(_path(dataset, "dataset")), _path(out, "out"), force)


def export_minari(dataset: Union[PathLike, "Dataset"], root: PathLike, *,
                  dataset_id: Optional[str] = None, gym_version: int = 4,
                  force: bool = False) -> Tuple[Path, str]:
    """Writes a pdt dataset as a Minari dataset under ``root`` (``root/<dataset_id>/data/``,
    so ``MINARI_DATASETS_PATH=root`` and ``minari.load_dataset(dataset_id)`` read it); the id
    defaults to ``pdt/<env>/<dataset dir name>-v0`` and the env spec names gymnasium's
    ``-v{gym_version}`` env. Returns the dataset's directory and id."""
    written, id_ = _pdt.export_minari(datasets.resolve(_path(dataset, "dataset")),
                                      _path(root, "root"), dataset_id,
                                      gym_version, force)
    return Path(written), id_


class Trajectory:
    """One trajectory: numpy arrays of ``observations`` [T, obs_dim], ``actions`` [T, act_dim],
    ``rewards`` [T], ``returns_to_go`` [T] (R_t, summed in float64), ``terminals`` and
    ``timeouts`` [T] (bool), ``next_observations`` (or None) and ``infos`` (a dict of arrays
    [T, ...], as in the source file)."""

    __slots__ = (
        "index",
        "observations",
        "actions",
        "rewards",
        "returns_to_go",
        "terminals",
        "timeouts",
        "next_observations",
        "truncated",
        "infos",
    )

    def __init__(self, fields: dict):
        self.index: int = fields["index"]
        self.observations: np.ndarray = fields["observations"]
        self.actions: np.ndarray = fields["actions"]
        self.rewards: np.ndarray = fields["rewards"]
        self.returns_to_go: np.ndarray = fields["returns_to_go"]
        self.terminals: np.ndarray = fields["terminals"]
        self.timeouts: np.ndarray = fields["timeouts"]
        self.next_observations: Optional[np.ndarray] = fields.get("next_observations")
        #: The source stream ended inside this trajectory (no terminal or timeout closed it).
        self.truncated: bool = fields["truncated"]
        self.infos: dict = fields["infos"]

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def total_return(self) -> float:
        """The undiscounted return (summed in float64)."""
        return float(self.returns_to_go[0]) if len(self) else 0.0

    def __repr__(self) -> str:
        return f"Trajectory(index={self.index}, len={len(self)}, return={self.total_return:.2f})"


class Dataset:
    """A dataset directory written by ``pdt.convert`` / ``pdt convert``, or a built registry
    dataset by name, loaded into memory (every shard checked against the manifest).
    ``len(ds)`` trajectories; ``ds[i]`` is a :class:`Trajectory`."""

    def __init__(self, path: PathLike):
        self.path: str = datasets.resolve(_path(path, "path"))
        self._ds = _pdt._Dataset(self.path)
        #: ``pdt inspect --json``: env, dims, counts, returns, reference scores, hashes.
        self.info: dict = json.loads(self._ds.info())

    def __len__(self) -> int:
        return len(self._ds)

    def __getitem__(self, i: int) -> Trajectory:
        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"trajectory indices are integers, not {type(i).__name__}")
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"trajectory {i} out of range (the dataset has {n})")
        return Trajectory(self._ds.trajectory(int(i)))

    def __iter__(self) -> Iterator[Trajectory]:
        return (self[i] for i in range(len(self)))

    @property
    def env(self) -> str:
        return self.info["env"]

    @property
    def obs_dim(self) -> int:
        return self.info["obs_dim"]

    @property
    def act_dim(self) -> int:
        return self.info["act_dim"]

    @property
    def state_mean(self) -> np.ndarray:
        return self._ds.state_mean_std()[0]

    @property
    def state_std(self) -> np.ndarray:
        return self._ds.state_mean_std()[1]

    def labelled_subset(
        self, n: Union[int, str] = DEFAULT_TRAJECTORIES, seed: int = 0
    ) -> "LabelledSubset":
        """The ``n`` trajectories (or ``"all"``) whose rewards fine-tuning reads: a seeded
        uniform sample, the same one ``finetune(trajectories=n, subset_seed=seed)`` uses."""
        return LabelledSubset(self, self._ds.labelled_indices(str(n), seed))

    def __repr__(self) -> str:
        return (
            f"Dataset({self.path!r}: {self.env}, {len(self)} trajectories, "
            f"{self.info['n_transitions']} transitions)"
        )


class LabelledSubset:
    """A seeded subset of a :class:`Dataset` (``indices`` into it, in dataset order)."""

    def __init__(self, dataset: Dataset, indices: Sequence[int]):
        self.dataset = dataset
        self.indices: list = list(indices)

    @property
    def path(self) -> str:
        return self.dataset.path

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> Trajectory:
        return self.dataset[self.indices[k]]

    def __iter__(self) -> Iterator[Trajectory]:
        return (self.dataset[i] for i in self.indices)

    def __repr__(self) -> str:
        return f"LabelledSubset({len(self)} of {len(self.dataset)} trajectories)"


# --------------------------------------------------------------------------------------------
# Training


# Keyword arguments that name files: given as paths, a Dataset or a LabelledSubset.
_PATH_KEYWORDS = ("data", "out", "checkpoint", "pool", "config", "run_dir", "record")


def _run(kind: str, **keywords: Any) -> Dict[str, Any]:
    """One job of ``kind`` from keyword arguments, through the rule the CLI's flags go through
    (pdt-job's ``TrainRequest``): the request's own keywords, every other one a setting by the
    config's field name. Returns the result's JSON object, the CLI's ``--json``."""
    for k in _PATH_KEYWORDS:
        if keywords.get(k) is not None:
            keywords[k] = _path(keywords[k], k)
    return json.loads(_pdt.run_job(kind, json.dumps(keywords, default=_jsonable)))


_TRAIN_DOC = """
    Keywords: ``config`` (a TOML file applied first), then settings, the config's fields by
    name as in a ``--config`` file: ``seed``, ``batch_size``, ``lr``, ``warmup_steps``,
    ``threads``, ``weight_decay``, ``grad_clip``, ``log_every``, ``save_every``, ``n_layer``,
    ``embed_dim``, ``n_head``, ``context``, ``dropout``, ``rtg_bins``, ``token_order``
    (``"return-first"``, DT's default, or ``"state-first"``, PDT's), ``qkv_init`` (``"gpt2"``
    or ``"xavier"``), ... (``model.n_layer`` works too); an unknown name is a ``ValueError``
    that lists the known ones. ``steps`` takes 2500, "100k" or "1m". The checkpoint ``out``
    must not exist unless ``force``; ``resume`` continues it. ``metrics.jsonl`` and
    ``config.toml`` go to ``run_dir`` (default: ``out`` with the extension ``.run``).

    The paper's protocol, for every scored run (not pre-training): ``eval_episodes`` > 0
    evaluates in MuJoCo after every epoch (``epochs`` x ``steps_per_epoch`` steps; one epoch
    without them) with ``env``, ``mode``, ``target_return``, ``rtg_samples`` and ``max_steps``
    as :func:`evaluate` takes them, and the summary's ``score`` is the mean of the last five.

    Returns a :class:`pdt.results.TrainSummary` (what ``pdt ... --json`` prints, ``to_dict()``):
    kind, checkpoint, steps, losses, steps/s, weights sha256, epochs, score, ...
"""


def pretrain(data: Union[PathLike, Dataset], out: PathLike, steps: Optional[Steps] = None,
             **keywords: Any) -> TrainSummary:
    """Pre-trains on the reward-free data: RTG tokens zeroed and masked, action loss only
    (``rtg_mask=False`` is the paper's Table 2 ablation). The rewards are never read.
    """
    return TrainSummary.from_dict(_run("pretrain", data=data, out=out, steps=steps, **keywords))


def finetune(checkpoint: PathLike, data: Union[PathLike, Dataset], out: PathLike,
             trajectories: Optional[Union[int, str]] = None, steps: Optional[Steps] = None,
             **keywords: Any) -> TrainSummary:
    """Fine-tunes a pre-trained checkpoint on ``trajectories`` labelled trajectories (a number
    or "all"; ``subset_seed`` picks them): action MSE plus the RTG head's cross-entropy (paper
    Eq. 2). ``freeze`` ("none", "attention", "attention-mlp") leaves parameters unchanged
    (Figure 4); ``rtg_head=False`` is the "w/o RTG prediction" ablation. ``rtg_weight`` and
    ``rtg_gradient`` ("joint", "clip-each", "normalized", "detached") set how the RTG loss's
    gradient joins the action loss's (docs/SCIENCE.md). The model is the checkpoint's: a
    setting that asks for another shape is a ``ValueError``. A ``UserWarning`` says when the
    action loss grew over the run.
    """
    summary = TrainSummary.from_dict(_run("finetune", checkpoint=checkpoint, data=data, out=out,
                                          trajectories=trajectories, steps=steps, **keywords))
    if summary.action_loss_warning:
        warnings.warn(summary.action_loss_warning, stacklevel=2)
    return summary


def train_dt(data: Union[PathLike, Dataset], out: PathLike,
             trajectories: Optional[Union[int, str]] = None, steps: Optional[Steps] = None,
             **keywords: Any) -> TrainSummary:
    """The Decision Transformer baseline: the same model from scratch on the labelled subset
    only (actions loss, as Chen et al.). It aims at ``dt_target`` (a setting: "labelled-best",
    the default, the best return of the labelled trajectories; "chen", Chen et al.'s per-env
    target; or a number)."""
    return TrainSummary.from_dict(
        _run("dt", data=data, out=out, trajectories=trajectories, steps=steps, **keywords))


def train_bc(data: Union[PathLike, Dataset], out: PathLike, steps: Optional[Steps] = None,
             **keywords: Any) -> TrainSummary:
    """Behavioural cloning baseline: actions only, on the whole reward-free data, scored by
    the paper's protocol as every other method is."""
    return TrainSummary.from_dict(_run("bc", data=data, out=out, steps=steps, **keywords))


for _f in (pretrain, finetune, train_dt, train_bc):
    _f.__doc__ = (_f.__doc__ or "") + _TRAIN_DOC


_RL_DOC = """
    Keywords: ``config`` (a TOML file with ``[cql]`` and ``[train]`` tables), then settings by
    name: ``cql_alpha``, ``n_actions``, ``actor_lr``, ``critic_lr``, ``alpha_lr``,
    ``batch_size``, ``hidden``, ``layers``, ``gamma``, ``tau``, ``lagrange``,
    ``target_action_gap``, ``seed``, ``threads``, ``log_every``, ``save_every``,
    ``subset_seed``; an unknown name is a ``ValueError`` that lists the known ones. ``steps``
    takes 2500, "20k" or "1m" (CORL's 1M is days on a laptop CPU: docs/BASELINES.md). The
    paper's protocol as :func:`finetune` takes it (``eval_episodes``, ``epochs``,
    ``steps_per_epoch``, ``env``, ``max_steps``). ``out`` must not exist unless ``force``;
    ``resume`` continues it exactly.

    Returns a :class:`pdt.results.RlSummary` (``pdt train cql --json``): kind, steps, the last
    update's TD loss, CQL gap, Q, alpha (and the pool's NLL for CQL+BC), updates/s, weights
    sha256, epochs, score.
    The checkpoint is a policy: :meth:`Policy.load` and :func:`evaluate` take it.
"""


def train_cql(data: Union[PathLike, Dataset], out: PathLike,
              trajectories: Optional[Union[int, str]] = None, steps: Optional[Steps] = None,
              **keywords: Any) -> RlSummary:
    """CQL (CORL's CQL(H)): an MLP actor and two critics trained on ``trajectories`` labelled
    trajectories (a number or "all") of ``data`` only."""
    return RlSummary.from_dict(
        _run("cql", data=data, out=out, trajectories=trajectories, steps=steps, **keywords))


def train_cql_bc(data: Union[PathLike, Dataset], out: PathLike,
                 trajectories: Optional[Union[int, str]] = None, steps: Optional[Steps] = None,
                 **keywords: Any) -> RlSummary:
    """CQL+BC: CQL on the labelled trajectories while the actor imitates every (s, a) of the
    reward-free ``pool`` (default: ``data`` itself, read without rewards), weighted by
    ``bc_weight`` (default 1)."""
    return RlSummary.from_dict(
        _run("cql-bc", data=data, out=out, trajectories=trajectories, steps=steps, **keywords))


for _f in (train_cql, train_cql_bc):
    _f.__doc__ = (_f.__doc__ or "") + _RL_DOC


# --------------------------------------------------------------------------------------------
# Evaluation


def evaluate(checkpoint: PathLike, env: Optional[str] = None, episodes: int = DEFAULT_EPISODES,
             seed: int = 0, **keywords: Any) -> EvalSummary:
    """Rolls a checkpoint out in MuJoCo, all episodes side by side: a
    :class:`pdt.results.EvalSummary` (``pdt eval --json``).

    ``env`` defaults to the checkpoint's dataset env (gymnasium v4; "hopper-v5" for v5).
    ``mode`` "pdt" takes R_t as the largest of ``rtg_samples`` bins drawn from the RTG head
    (paper Eq. 3; None: ``pdt.DEFAULT_RTG_SAMPLES``, docs/SCIENCE.md); "dt" uses
    ``target_return`` decremented by each reward: a number, "labelled-best" (the best return
    of the labelled trajectories) or "chen" (Chen et al.'s per-env target); default: the run's
    ``dt_target``, "labelled-best" unless set. The whole dataset's best return is never a
    target: it comes from rewards a semi-supervised run does not have. Episode i resets with
    seed + i. ``max_steps`` ends each episode early; ``threads`` (0: every core) sizes the
    pool; ``record`` writes every step to an MCAP file (topics /joint_states, /observation,
    /action, /reward, /return_to_go).

    It has ``return_mean``, ``return_std``, ``d4rl_normalized_mean``,
    ``dataset_normalized_mean``, ``episodes`` (``return_``, length, failure), ``env_steps_per_s``,
    ...
    """
    return EvalSummary.from_dict(
        _run("eval", checkpoint=checkpoint, env=env, episodes=episodes, seed=seed, **keywords))


class Policy:
    """A checkpoint acting in your own environment loop::

        policy = pdt.Policy.load("ft.mpk")
        env = pdt.make_env("Hopper-v4")
        obs, _ = env.reset(seed=0)
        policy.reset(seed=0)
        reward, done = 0.0, False
        while not done:
            action = policy.act(obs, reward)
            obs, reward, terminated, truncated, _ = env.step(action)
            done = terminated or truncated

    With the same seed, this loop takes the actions ``pdt.evaluate(..., episodes=1, seed=0)``
    takes.
    """

    def __init__(self, inner: Any, path: str):
        self._p = inner
        self.path = path
        self.mode: Optional[str] = None

    @classmethod
    def load(cls, checkpoint: PathLike) -> "Policy":
        """Loads a checkpoint (any kind) for acting on the CPU, dropout off."""
        path = _path(checkpoint, "checkpoint")
        return cls(_pdt._Policy(path), path)

    def reset(
        self,
        *,
        mode: Optional[str] = None,
        target_return: Optional[Union[float, str]] = None,
        rtg_samples: Optional[int] = None,
        seed: int = 0,
    ) -> None:
        """Starts an episode (modes as in :func:`evaluate`); ``seed`` seeds the RTG sampling."""
        self.mode = self._p.reset(mode, target_return, rtg_samples, seed)

    def act(self, obs: Any, reward: float = 0.0) -> np.ndarray:
        """The action (float32) for observation ``obs``; ``reward`` is what the previous action
        earned (ignored at an episode's first step)."""
        o = np.ascontiguousarray(obs, dtype=np.float64)
        if o.ndim != 1:
            raise ValueError(f"obs must be one observation (1-D), not shape {o.shape}")
        return self._p.act(o, float(reward))

    @property
    def state_dim(self) -> int:
        return self._p.state_dim

    @property
    def act_dim(self) -> int:
        return self._p.act_dim

    @property
    def env(self) -> str:
        """The env of the checkpoint's dataset."""
        return self._p.env

    @property
    def kind(self) -> str:
        """pretrain, finetune, dt, bc, cql or cql-bc."""
        return self._p.kind

    @property
    def best_return(self) -> Optional[float]:
        return self._p.best_return

    def __repr__(self) -> str:
        return f"Policy({self.path!r}: {self.kind}, {self.env}, obs {self.state_dim}, act {self.act_dim})"


from . import results  # noqa: E402

# --------------------------------------------------------------------------------------------
# Environments (pdt.envs): gymnasium's classes, registered as pdt/<id>.

from .envs import Box, Env, KitchenEnv, VecEnv, make_env, make_vec, register_envs  # noqa: E402
from . import datasets  # noqa: E402

register_envs()
