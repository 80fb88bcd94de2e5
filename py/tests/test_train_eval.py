"""A tiny pre-train -> fine-tune -> evaluate through the package, the Policy loop, the errors,
and Ctrl-C."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import pdt
from conftest import TINY


@pytest.fixture(scope="module")
def trained(tmp_path_factory, hopper_dataset):
    d = tmp_path_factory.mktemp("run")
    pre = pdt.pretrain(hopper_dataset, d / "pre.mpk", steps=20, seed=1, **TINY)
    ft = pdt.finetune(d / "pre.mpk", pdt.Dataset(hopper_dataset), d / "ft.mpk", trajectories=5,
                      steps=10, seed=1, batch_size=8, warmup_steps=5, log_every=5, threads=2)
    return d, pre, ft


def test_pretrain_and_finetune_return_the_clis_summaries(trained):
    d, pre, ft = trained
    assert pre["kind"] == "pretrain" and pre["steps"] == 20 and pre["loss_rtg"] is None
    assert ft["kind"] == "finetune" and ft["steps"] == 10 and ft["loss_rtg"] > 0
    for s in (pre, ft):
        assert math.isfinite(s["loss_action"]) and len(s["weights_sha256"]) == 64
        assert Path(s["checkpoint"]).is_file() and (Path(s["run_dir"]) / "metrics.jsonl").is_file()
    lines = [json.loads(l) for l in (d / "pre.run" / "metrics.jsonl").read_text().splitlines()]
    assert [l["step"] for l in lines] == [5, 10, 15, 20]


def test_finetune_warns_when_the_action_loss_grows(tmp_path, hopper_dataset):
    # configs/demo.toml's model, pre-trained enough to act, then fine-tuned with Eq. 2 summed as
    # one gradient (docs/SCIENCE.md): the cross-entropy takes the trunk and the action loss rises.
    demo = dict(n_layer=2, embed_dim=64, context=10, rtg_bins=32, batch_size=32, log_every=10,
                threads=2)
    pdt.pretrain(hopper_dataset, tmp_path / "pre.mpk", steps=300, lr=3e-4, warmup_steps=50, **demo)
    tune = dict(trajectories=10, steps=200, lr=1e-3, warmup_steps=10, **demo)
    with pytest.warns(UserWarning, match="action loss grew"):
        s = pdt.finetune(tmp_path / "pre.mpk", hopper_dataset, tmp_path / "joint.mpk",
                         rtg_gradient="joint", rtg_weight=10.0, **tune)
    assert s["action_loss_grew"] and s["loss_action_late"] > 1.1 * s["loss_action_early"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = pdt.finetune(tmp_path / "pre.mpk", hopper_dataset, tmp_path / "default.mpk", **tune)
    assert not s["action_loss_grew"]


def test_the_same_seed_gives_the_same_weights(tmp_path, hopper_dataset, trained):
    _, pre, _ = trained
    again = pdt.pretrain(hopper_dataset, tmp_path / "again.mpk", steps=20, seed=1, **TINY)
    assert again["weights_sha256"] == pre["weights_sha256"]


def test_evaluate_scores_rollouts_in_mujoco(trained, hopper_dataset):
    d, _, _ = trained
    ev = pdt.evaluate(d / "ft.mpk", episodes=2, seed=3, max_steps=40, threads=2)
    assert ev["env"] == "Hopper-v4" and ev["seed"] == 3
    # The sample count is the extension's one default, not a number repeated in Python.
    assert ev["mode"] == f"pdt (max of {pdt.DEFAULT_RTG_SAMPLES} RTG samples)"
    returns = [e["return"] for e in ev["episodes"]]
    assert len(returns) == 2 and all(0 < e["length"] <= 40 for e in ev["episodes"])
    assert ev["return_mean"] == pytest.approx(np.mean(returns))
    ref = pdt.Dataset(hopper_dataset).info["reference"]
    assert ev["d4rl_normalized_mean"] == pytest.approx(
        100 * (ev["return_mean"] - ref["min"]) / (ref["max"] - ref["min"]))
    dt = pdt.evaluate(d / "ft.mpk", episodes=1, mode="dt", target_return=500, max_steps=20)
    assert dt["mode"] == "dt (target return 500)"
    v5 = pdt.evaluate(d / "pre.mpk", env="Hopper-v5", episodes=1, max_steps=20)
    assert v5["env"] == "Hopper-v5"


def test_a_policy_loop_takes_the_actions_evaluate_takes(trained):
    d, _, _ = trained
    ev = pdt.evaluate(d / "ft.mpk", episodes=1, seed=5, max_steps=60, threads=1)
    policy = pdt.Policy.load(d / "ft.mpk")
    assert (policy.state_dim, policy.act_dim, policy.env, policy.kind) == (11, 3, "hopper", "finetune")
    env = pdt.make_env("Hopper-v4")
    obs, _ = env.reset(seed=5)
    policy.reset(seed=5)
    assert policy.mode.startswith("pdt")
    total, reward, steps = 0.0, 0.0, 0
    while steps < 60:
        action = policy.act(obs, reward)
        assert action.dtype == np.float32 and action.shape == (3,)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += reward
        steps += 1
        if terminated or truncated:
            break
    assert steps == ev["episodes"][0]["length"]
    assert total == pytest.approx(ev["episodes"][0]["return"], abs=1e-9)


def test_bad_settings_and_files_raise_clear_errors(tmp_path, trained, hopper_dataset):
    d, _, _ = trained
    with pytest.raises(ValueError, match="n_layers.*n_layer"):
        pdt.pretrain(hopper_dataset, tmp_path / "x.mpk", steps=5, n_layers=2)
    with pytest.raises(ValueError, match="batch_size"):
        pdt.pretrain(hopper_dataset, tmp_path / "x.mpk", steps=5, batch_size=0)
    with pytest.raises(ValueError, match="'ten' is not a step count"):
        pdt.pretrain(hopper_dataset, tmp_path / "x.mpk", steps="ten")
    with pytest.raises(ValueError, match="fine-tuning keeps the model"):
        pdt.finetune(d / "pre.mpk", hopper_dataset, tmp_path / "x.mpk", steps=5, n_layer=4)
    with pytest.raises(FileExistsError, match="force"):
        pdt.pretrain(hopper_dataset, d / "pre.mpk", steps=5, **TINY)
    with pytest.raises(FileNotFoundError, match="missing.mpk"):
        pdt.evaluate(tmp_path / "missing.mpk")
    (tmp_path / "cut.mpk").write_bytes((d / "ft.mpk").read_bytes()[:1000])
    with pytest.raises(pdt.PdtError, match="truncated or corrupt"):
        pdt.Policy.load(tmp_path / "cut.mpk")
    with pytest.raises(pdt.PdtError, match="obs 11 / act 3.*maze2d"):
        pdt.evaluate(d / "ft.mpk", env="maze2d-umaze", episodes=1)
    with pytest.raises(ValueError, match="pdt or dt"):
        pdt.evaluate(d / "ft.mpk", mode="greedy")
    with pytest.raises(pdt.PdtError, match="no trained RTG head"):
        pdt.evaluate(d / "pre.mpk", mode="pdt")
    with pytest.raises(ValueError, match="episodes must be at least 1"):
        pdt.evaluate(d / "ft.mpk", episodes=0)
    policy = pdt.Policy.load(d / "ft.mpk")
    with pytest.raises(ValueError, match="reset"):
        policy.act(np.zeros(11))
    policy.reset()
    with pytest.raises(ValueError, match="11"):
        policy.act(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        policy.act(np.full(11, np.nan))
    assert not (tmp_path / "x.mpk").exists()


def test_finetune_runs_the_papers_protocol(tmp_path, trained, hopper_dataset):
    d, _, _ = trained
    ft = pdt.finetune(d / "pre.mpk", hopper_dataset, tmp_path / "p.mpk", trajectories=5,
                      eval_episodes=2, epochs=6, steps_per_epoch=2, max_steps=15, batch_size=8,
                      threads=2)
    assert ft["steps"] == 12 and len(ft["epochs"]) == 6
    last = [e["return_mean"] for e in ft["epochs"][-5:]]
    assert ft["score"]["epochs_averaged"] == 5
    assert ft["score"]["return_mean"] == pytest.approx(np.mean(last))
    with pytest.raises(ValueError, match="disagrees"):
        pdt.finetune(d / "pre.mpk", hopper_dataset, tmp_path / "q.mpk", steps=7, epochs=6,
                     steps_per_epoch=2, eval_episodes=1)


INTERRUPTED = r"""
import sys, pdt
sys.path.insert(0, {tests!r})
from conftest import TINY
print("started", flush=True)
try:
    {call}
except KeyboardInterrupt as e:
    print("interrupted:", e, flush=True)
    sys.exit(3)
"""


def interrupt(call: str, metrics: Path, lines: int) -> None:
    """Runs `call` in a child Python, sends it Ctrl-C once `metrics` has `lines` lines, and
    checks that it raised KeyboardInterrupt."""
    script = INTERRUPTED.format(tests=str(Path(__file__).parent), call=call)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "started"
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.is_file() and metrics.read_text().count("\n") >= lines):
        time.sleep(0.05)
    assert metrics.is_file(), "training never logged a step"
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 3, (stdout, stderr)
    assert "interrupted" in stdout


def test_ctrl_c_stops_training_and_keeps_a_resumable_checkpoint(tmp_path, hopper_dataset):
    out = tmp_path / "long.mpk"
    metrics = tmp_path / "long.run" / "metrics.jsonl"
    interrupt(f"pdt.pretrain({str(hopper_dataset)!r}, {str(out)!r}, steps=1_000_000, **TINY)", metrics, 2)
    ckpt = pdt.Policy.load(out)
    assert ckpt.kind == "pretrain"
    # The checkpoint holds the steps done so far and continues with resume=True.
    done = json.loads(metrics.read_text().splitlines()[-1])["step"]
    resumed = pdt.pretrain(hopper_dataset, out, steps=done + 10, resume=True, **TINY)
    assert resumed["resumed_from"] >= done and resumed["steps"] == done + 10
    assert [f.name for f in tmp_path.iterdir() if f.name.startswith(".")] == []


def test_ctrl_c_during_an_epochs_evaluation_keeps_the_epoch(tmp_path):
    # maze2d episodes never end early, so epoch 1's evaluation (500 x 300 steps) is long: step
    # 5, the last line before it, is logged just before it starts.
    maze = Path(__file__).parents[2] / "datasets" / "maze2d-umaze"
    pre, out = tmp_path / "pre.mpk", tmp_path / "ft.mpk"
    pdt.pretrain(maze, pre, steps=5, **TINY)
    run = dict(epochs=2, steps_per_epoch=5)
    interrupt(f"pdt.finetune({str(pre)!r}, {str(maze)!r}, {str(out)!r}, eval_episodes=500, "
              f"**{run!r}, **TINY)", tmp_path / "ft.run" / "metrics.jsonl", 1)
    # The epoch's weights were saved; resuming evaluates epoch 1 again, then runs epoch 2.
    assert pdt.Policy.load(out).kind == "finetune"
    ft = pdt.finetune(pre, maze, out, eval_episodes=2, max_steps=10, resume=True, **run, **TINY)
    assert ft["resumed_from"] == 5 and [e["epoch"] for e in ft["epochs"]] == [1, 2]


CQL_TINY = dict(hidden=32, layers=2, n_actions=3, batch_size=32, log_every=5, threads=2)


def test_cql_and_cql_bc_train_and_act_as_policies(tmp_path, hopper_dataset):
    s = pdt.train_cql(hopper_dataset, tmp_path / "cql.mpk", trajectories=10, steps=10, eval_episodes=2,
                      epochs=2, steps_per_epoch=5, max_steps=20, **CQL_TINY)
    assert s["kind"] == "cql" and s["steps"] == 10 and [e["epoch"] for e in s["epochs"]] == [1, 2]
    assert s["score"]["epochs_averaged"] == 2 and s["last"]["bc_nll"] is None
    b = pdt.train_cql_bc(pdt.Dataset(hopper_dataset), tmp_path / "cqlbc.mpk", trajectories=10, steps=10,
                         bc_weight=0.5, **CQL_TINY)
    assert b["kind"] == "cql-bc" and b["pool_pairs"] > b["labelled_transitions"]
    assert math.isfinite(b["last"]["bc_nll"])

    policy = pdt.Policy.load(tmp_path / "cql.mpk")
    assert policy.kind == "cql" and (policy.state_dim, policy.act_dim) == (11, 3)
    ev = pdt.evaluate(tmp_path / "cql.mpk", episodes=1, seed=3, max_steps=15)
    assert ev["mode"].startswith("actor")
    env = pdt.make_env("Hopper-v4")
    obs, _ = env.reset(seed=3)
    policy.reset(seed=3)
    reward, done, n = 0.0, False, 0
    while not done and n < 15:
        action = policy.act(obs, reward)
        assert action.shape == (3,) and np.all(np.abs(action) < 1)
        obs, reward, terminated, truncated, _ = env.step(action)
        done, n = terminated or truncated, n + 1
    assert n == ev["episodes"][0]["length"]

    with pytest.raises(ValueError, match="cql_alfa"):
        pdt.train_cql(hopper_dataset, tmp_path / "x.mpk", steps=2, cql_alfa=3.0)
    with pytest.raises(pdt.PdtError, match="MLP actor"):
        policy.reset(mode="pdt")


def test_keywords_and_flags_make_one_job(tmp_path, hopper_dataset):
    """Python's keywords and the CLI's flags go through one rule (pdt-job's TrainRequest): the
    same run either way, down to the config it records and the weights it learns."""
    flags = subprocess.run(
        [sys.executable, "-m", "pdt", "train", "dt", "--data", str(hopper_dataset), "--trajectories", "5",
         "--steps", "4", "--batch-size", "8", "--threads", "1", "--lr", "3e-4", "--eval-episodes", "1",
         "--max-steps", "5", "--rtg-samples", "3", "--out", str(tmp_path / "a.mpk"), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, check=False)
    assert flags.returncode == 0, flags.stderr.decode()[-2000:]
    a = json.loads(flags.stdout)
    b = pdt.train_dt(hopper_dataset, tmp_path / "b.mpk", trajectories=5, steps=4, batch_size=8, threads=1,
                     lr=3e-4, eval_episodes=1, max_steps=5, rtg_samples=3)
    assert a["weights_sha256"] == b["weights_sha256"]
    assert (tmp_path / "a.run" / "config.toml").read_text() == (tmp_path / "b.run" / "config.toml").read_text()
    assert a["epochs"][0]["return_mean"] == b["epochs"][0]["return_mean"]


def test_dt_and_bc_run_the_same_protocol_and_dt_aims_at_its_labelled_best(tmp_path, hopper_dataset):
    dt = pdt.train_dt(hopper_dataset, tmp_path / "dt.mpk", trajectories=5, eval_episodes=1,
                      epochs=2, steps_per_epoch=2, max_steps=10, batch_size=8, threads=2)
    bc = pdt.train_bc(hopper_dataset, tmp_path / "bc.mpk", eval_episodes=1, epochs=2,
                      steps_per_epoch=2, max_steps=10, batch_size=8, threads=2)
    for s in (dt, bc):
        assert s["steps"] == 4 and len(s["epochs"]) == 2 and s["score"]["epochs_averaged"] == 2
    ev = pdt.evaluate(tmp_path / "dt.mpk", episodes=1, max_steps=5)
    assert ev["target_return"] == pytest.approx(dt["epochs"][0]["target_return"])
    assert pdt.evaluate(tmp_path / "dt.mpk", episodes=1, max_steps=5, target_return="chen")["target_return"] == 3600
    with pytest.raises(ValueError, match="labelled-best"):
        pdt.evaluate(tmp_path / "dt.mpk", episodes=1, target_return="best")
