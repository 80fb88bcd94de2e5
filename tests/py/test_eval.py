"""`pdt eval` and `pdt finetune --eval-episodes` end to end: real training through the binary on
an h5py-written hopper-like dataset, rollouts in real MuJoCo, recordings read back by the Python
``mcap`` package. The tiny models learn nothing useful in a few steps; these tests pin the
machinery and the reports, not the scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from pdtlib import check_ok
from test_bad_input import assert_clean_error
from test_train import env  # noqa: F401  (the module-scoped dataset fixture)

HOPPER_REF = (-20.272305, 3234.3)


@pytest.fixture(scope="module")
def trained(env, pdt):
    """test_train's converted hopper-like dataset and tiny config, pre-trained and fine-tuned."""
    import pdtlib

    d, data, cfg = env
    pre = d / "pre.mpk"
    check_ok(pdtlib.run_pdt(pdt, "pretrain", "--data", data, "--steps", "10", "--out", pre, "--config", cfg))
    ft = d / "ft.mpk"
    check_ok(pdtlib.run_pdt(pdt, "finetune", "--checkpoint", pre, "--data", data, "--trajectories", "10",
                            "--steps", "10", "--out", ft, "--config", cfg))
    return d, data, cfg, pre, ft


def test_eval_json_reports_episodes_and_both_normalized_scores(trained, run):
    d, data, cfg, pre, ft = trained
    proc = run("eval", "--checkpoint", ft, "--episodes", "3", "--seed", "4", "--rtg-samples", "20", "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["env"] == "Hopper-v4" and s["mode"].startswith("pdt")
    assert len(s["episodes"]) == 3 and all(e["length"] >= 1 for e in s["episodes"])
    rets = np.array([e["return"] for e in s["episodes"]])
    assert s["return_mean"] == pytest.approx(rets.mean()) and s["return_std"] == pytest.approx(rets.std())
    lo, hi = HOPPER_REF
    assert s["d4rl_normalized_mean"] == pytest.approx(100 * (rets.mean() - lo) / (hi - lo))
    manifest = json.loads((data / "manifest.json").read_text())
    assert s["dataset_normalized_mean"] == pytest.approx(rets.mean() / manifest["return"]["max"])
    assert s["env_steps"] == sum(e["length"] for e in s["episodes"]) and s["env_steps_per_s"] > 0
    # Same seed, same episodes; the table form says the same.
    again = json.loads(run("eval", "--checkpoint", ft, "--episodes", "3", "--seed", "4", "--rtg-samples", "20", "--json").stdout)
    assert again["episodes"] == s["episodes"]
    table = run("eval", "--checkpoint", ft, "--episodes", "3", "--seed", "4", "--rtg-samples", "20")
    check_ok(table)
    assert "D4RL-normalized" in table.stdout and "Hopper-v4" in table.stdout


def test_dt_mode_v5_and_reward_free_checkpoints(trained, run):
    d, data, cfg, pre, ft = trained
    s = json.loads(run("eval", "--checkpoint", ft, "--env", "Hopper-v5", "--mode", "dt", "--target-return", "3600",
                       "--episodes", "2", "--json").stdout)
    assert s["env"] == "Hopper-v5" and s["mode"] == "dt (target return 3600)"
    s = json.loads(run("eval", "--checkpoint", pre, "--episodes", "2", "--json").stdout)
    assert s["mode"].startswith("dt") and s["dataset_normalized_mean"] is None
    assert_clean_error(run("eval", "--checkpoint", pre, "--mode", "pdt", "--episodes", "1"), "--mode dt")


def test_record_writes_foxglove_topics_the_mcap_package_reads(trained, run):
    d, data, cfg, pre, ft = trained
    rec = d / "rollouts.mcap"
    s = json.loads(run("eval", "--checkpoint", ft, "--episodes", "2", "--max-steps", "15", "--record", rec, "--json").stdout)
    with open(rec, "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        assert topics == {"/joint_states", "/observation", "/action", "/reward", "/return_to_go"}
        rewards = {}
        joints = []
        for _, channel, msg in reader.iter_messages(topics=["/reward", "/joint_states"]):
            body = json.loads(msg.data)
            if channel.topic == "/reward":
                rewards.setdefault(body["episode"], []).append(body["data"])
            else:
                joints.append(body)
    for i, ep in enumerate(s["episodes"]):
        assert len(rewards[i]) == ep["length"]
        assert sum(rewards[i]) == pytest.approx(ep["return"])
    assert len(joints[0]["position"]) == 6 and len(joints[0]["velocity"]) == 6
    assert not list(d.glob("*.pdt-tmp*"))


def test_finetune_protocol_evaluates_every_epoch_and_averages_the_last_five(trained, run):
    d, data, cfg, pre, ft = trained
    out = d / "ft-epochs.mpk"
    proc = run("finetune", "--checkpoint", pre, "--data", data, "--trajectories", "10", "--config", cfg,
               "--epochs", "6", "--steps-per-epoch", "3", "--eval-episodes", "2", "--max-steps", "20",
               "--rtg-samples", "10", "--out", out, "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["steps"] == 18 and len(s["epochs"]) == 6
    assert [e["epoch"] for e in s["epochs"]] == [1, 2, 3, 4, 5, 6]
    last5 = [e["return_mean"] for e in s["epochs"][-5:]]
    assert s["score"]["epochs_averaged"] == 5
    assert s["score"]["return_mean"] == pytest.approx(np.mean(last5))
    rows = [json.loads(l) for l in (d / "ft-epochs.run" / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval" in r]
    assert [r["step"] for r in evals] == [3, 6, 9, 12, 15, 18]
    assert_clean_error(run("finetune", "--checkpoint", pre, "--data", data, "--config", cfg, "--epochs", "2",
                           "--steps-per-epoch", "3", "--steps", "7", "--out", d / "x.mpk"), "steps disagrees")


def test_bad_eval_inputs_fail_in_one_line(trained, run, tmp_path):
    d, data, cfg, pre, ft = trained
    assert_clean_error(run("eval", "--checkpoint", ft, "--env", "walker2d"), "obs 11 / act 3", "obs 17 / act 6")
    assert_clean_error(run("eval", "--checkpoint", ft, "--env", "ant"), "unknown env 'ant'")
    cut = tmp_path / "cut.mpk"
    cut.write_bytes(ft.read_bytes()[:1000])
    assert_clean_error(run("eval", "--checkpoint", cut), "cut.mpk")
    assert_clean_error(run("eval", "--checkpoint", tmp_path / "missing.mpk"), "missing.mpk")
    assert_clean_error(run("eval", "--checkpoint", ft, "--episodes", "0"), "episodes must be at least 1")


def test_finetune_refuses_a_config_that_asks_for_another_model(trained, run, tmp_path):
    """One rule in every front end: fine-tuning keeps the pre-trained model, and a config
    that asks for another shape is refused in one line, naming the field (Python raises the
    same: py/tests)."""
    d, data, cfg, pre, ft = trained
    other = tmp_path / "wider.toml"
    other.write_text(TINY_WIDER)
    proc = run("finetune", "--checkpoint", pre, "--data", data, "--trajectories", "10", "--steps", "2",
               "--config", other, "--out", tmp_path / "w.mpk")
    assert_clean_error(proc, "model.embed_dim=32", "fine-tuning keeps the model", "model.embed_dim=16")
    assert not (tmp_path / "w.mpk").exists()
    # The same shape, or no [model] table at all, trains.
    proc = run("finetune", "--checkpoint", pre, "--data", data, "--trajectories", "10", "--steps", "2",
               "--config", cfg, "--out", tmp_path / "s.mpk")
    check_ok(proc)
    assert "warning" not in proc.stderr


TINY_WIDER = """
[model]
embed_dim = 32
[train]
batch_size = 8
warmup_steps = 2
"""


def episode_returns(path) -> list[float]:
    """Each trajectory's return in a D4RL file, split where D4RL splits (terminals | timeouts)."""
    import h5py

    with h5py.File(path) as f:
        rewards = f["rewards"][:].astype(np.float64)
        ends = f["terminals"][:] | f["timeouts"][:]
    out, start = [], 0
    for i in np.flatnonzero(ends):
        out.append(float(rewards[start:i + 1].sum()))
        start = i + 1
    return out


def test_dt_targets_read_only_the_labelled_returns(env, run):
    """DT's default target is the best return of its own labelled trajectories, as PDT's RTG bins
    are theirs: a semi-supervised user has no rewards for the rest of the pool, so no method's
    target may read them. Chen et al.'s fixed targets and a number are there on request."""
    d, data, cfg = env
    returns = episode_returns(d / "hopper-medium-v2.hdf5")
    dt = d / "dt-target.mpk"
    check_ok(run("train", "dt", "--data", data, "--trajectories", "5", "--subset-seed", "3",
                 "--steps", "2", "--out", dt, "--config", cfg))
    from test_train import read_checkpoint

    labelled = read_checkpoint(dt)["dataset"]["labelled"]
    best = max(returns[i] for i in labelled)
    assert best < max(returns), "the fixture's labelled five should miss the pool's best"
    s = json.loads(run("eval", "--checkpoint", dt, "--episodes", "1", "--max-steps", "5", "--json").stdout)
    assert s["target_return"] == pytest.approx(best, rel=1e-5), (s["target_return"], best)
    assert s["mode"].startswith("dt (target return")
    s = json.loads(run("eval", "--checkpoint", dt, "--episodes", "1", "--max-steps", "5",
                       "--target-return", "chen", "--json").stdout)
    assert s["target_return"] == 3600
    s = json.loads(run("eval", "--checkpoint", dt, "--episodes", "1", "--max-steps", "5",
                       "--target-return", "1234.5", "--json").stdout)
    assert s["target_return"] == 1234.5
    assert_clean_error(run("eval", "--checkpoint", dt, "--target-return", "best"), "labelled-best", "chen")
    # The no-RTG-head ablation reads a target the same way; a reward-free model reads none.
    pre = d / "pre-target.mpk"
    check_ok(run("pretrain", "--data", data, "--steps", "2", "--out", pre, "--config", cfg))
    norh = d / "norh-target.mpk"
    check_ok(run("finetune", "--checkpoint", pre, "--data", data, "--trajectories", "5", "--subset-seed", "3",
                 "--steps", "2", "--no-rtg-head", "--out", norh, "--config", cfg))
    s = json.loads(run("eval", "--checkpoint", norh, "--episodes", "1", "--max-steps", "5", "--json").stdout)
    assert s["target_return"] == pytest.approx(best, rel=1e-5)
    s = json.loads(run("eval", "--checkpoint", pre, "--episodes", "1", "--max-steps", "5", "--json").stdout)
    assert s["target_return"] is None


def test_bc_is_scored_by_the_same_protocol_as_every_method(env, run):
    d, data, cfg = env
    proc = run("train", "bc", "--data", data, "--config", cfg, "--epochs", "3", "--steps-per-epoch", "2",
               "--eval-episodes", "2", "--max-steps", "10", "--out", d / "bc-epochs.mpk", "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["kind"] == "bc" and s["steps"] == 6 and [e["epoch"] for e in s["epochs"]] == [1, 2, 3]
    assert s["score"]["epochs_averaged"] == 3
    assert s["score"]["return_mean"] == pytest.approx(np.mean([e["return_mean"] for e in s["epochs"]]))
