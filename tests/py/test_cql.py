"""`pdt train cql` and `pdt train cql-bc` through the real binary: the checkpoint read back by
Python's `msgpack` and `safetensors`, the paper's protocol with MuJoCo rollouts, `pdt eval` and
`pdt checkpoint` on the MLP actor, resume, and one-line errors."""

from __future__ import annotations

import json

import msgpack
import pytest
from safetensors.numpy import load as load_safetensors

import fixtures as fx
import pdtlib
from pdtlib import check_ok
from test_bad_input import assert_clean_error

TINY = """
[cql]
hidden = 32
layers = 2
n_actions = 3
batch_size = 32
[train]
log_every = 5
"""


@pytest.fixture(scope="module")
def env(tmp_path_factory, pdt):
    d = tmp_path_factory.mktemp("cql")
    src = d / "hopper-medium-v2.hdf5"
    fx.write_medium_like(src, n_traj=30, seed=7)
    data = d / "data"
    check_ok(pdtlib.run_pdt(pdt, "convert", src, "-o", data))
    cfg = d / "tiny.toml"
    cfg.write_text(TINY)
    return d, data, cfg


def test_cql_trains_under_the_protocol_and_evaluates_as_a_policy(env, run):
    d, data, cfg = env
    out = d / "cql.mpk"
    proc = run(
        "train", "cql", "--data", data, "--trajectories", "10", "--out", out, "--config", cfg,
        "--eval-episodes", "2", "--epochs", "2", "--steps-per-epoch", "10", "--max-steps", "30",
        "--json",
    )
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["kind"] == "cql" and s["steps"] == 20 and s["labelled_transitions"] > 0
    assert s["pool_pairs"] is None and s["last"]["bc_nll"] is None
    assert [e["epoch"] for e in s["epochs"]] == [1, 2]
    assert s["epochs"][0]["mode"].startswith("actor")
    assert s["score"]["epochs_averaged"] == 2

    c = msgpack.unpackb(out.read_bytes(), raw=False)
    assert c["format"] == "pdt-checkpoint" and c["kind"] == "cql"
    assert c["actor"] == {"hidden": 32, "layers": 2}
    assert len(c["dataset"]["labelled"]) == 10 and c["config"]["train"]["trajectories"] == "10"
    actor = load_safetensors(c["weights"])
    # Three linear layers (two hidden, one out) -> mean and log-std per action.
    assert sum(1 for k in actor if k.endswith("weight")) == 3
    out_w = [v for k, v in actor.items() if k.startswith("net.out.weight")][0]
    assert out_w.shape == (32, 6)
    critics = load_safetensors(c["critics"])
    assert any(k.startswith("targets.q2") for k in critics) and any(k.startswith("log_alpha") for k in critics)
    metrics = [json.loads(line) for line in (d / "cql.run" / "metrics.jsonl").read_text().splitlines()]
    steps = [m for m in metrics if "td_loss" in m]
    assert {"td_loss", "cql_gap", "q_data", "actor_loss", "alpha", "steps_per_s"} <= steps[0].keys()

    proc = run("eval", "--checkpoint", out, "--episodes", "2", "--max-steps", "25", "--json")
    check_ok(proc)
    e = json.loads(proc.stdout)
    assert e["mode"].startswith("actor") and len(e["episodes"]) == 2
    assert all(0 < ep["length"] <= 25 for ep in e["episodes"])
    assert_clean_error(run("eval", "--checkpoint", out, "--mode", "pdt", "--max-steps", "5"), "MLP actor")
    assert_clean_error(run("eval", "--checkpoint", out, "--target-return", "3600", "--max-steps", "5"), "MLP actor")

    info = run("checkpoint", out, "--json")
    check_ok(info)
    i = json.loads(info.stdout)
    assert (i["kind"], i["step"], i["actor"]["hidden"]) == ("cql", 20, 32)
    assert i["weights_sha256"] == s["weights_sha256"]
    text = run("checkpoint", out)
    check_ok(text)
    assert "kind         cql at step 20" in text.stdout


def test_cql_bc_resume_and_reproducibility(env, run):
    d, data, cfg = env
    args = ["train", "cql-bc", "--data", data, "--trajectories", "5", "--config", cfg, "--threads", "1", "--json"]
    whole = d / "whole.mpk"
    proc = run(*args, "--steps", "12", "--out", whole)
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["kind"] == "cql-bc" and s["pool_pairs"] > s["labelled_transitions"]
    assert s["last"]["bc_nll"] is not None

    part = d / "part.mpk"
    check_ok(run(*args, "--steps", "7", "--out", part))
    proc = run(*args, "--steps", "12", "--out", part, "--resume")
    check_ok(proc)
    r = json.loads(proc.stdout)
    assert (r["resumed_from"], r["steps"]) == (7, 12)
    assert r["weights_sha256"] == s["weights_sha256"], "resume at step 7 == the uninterrupted run"
    lag = run(*args, "--steps", "3", "--out", d / "lag.mpk", "--lagrange-gap", "5")
    check_ok(lag)
    assert json.loads(lag.stdout)["last"]["alpha_prime"] > 0
    again = run(*args, "--steps", "12", "--out", d / "again.mpk")
    assert json.loads(again.stdout)["weights_sha256"] == s["weights_sha256"]
    other = run(*args, "--steps", "12", "--out", d / "other.mpk", "--seed", "1")
    assert json.loads(other.stdout)["weights_sha256"] != s["weights_sha256"]


def test_bad_cql_inputs_fail_in_one_line(env, run, tmp_path):
    d, data, cfg = env
    cql = tmp_path / "c.mpk"
    check_ok(run("train", "cql", "--data", data, "--steps", "3", "--out", cql, "--config", cfg))
    # A checkpoint of another kind for --resume: CQL+BC cannot continue a CQL run, nor a DT one.
    assert_clean_error(
        run("train", "cql-bc", "--data", data, "--steps", "5", "--out", cql, "--config", cfg, "--resume"),
        "cannot resume a cql run as cql-bc",
    )
    dt = tmp_path / "dt.mpk"
    dt_cfg = tmp_path / "dt.toml"
    dt_cfg.write_text("[model]\nembed_dim = 16\nn_layer = 1\ncontext = 5\nrtg_bins = 8\n[train]\nbatch_size = 8\n")
    check_ok(run("train", "dt", "--data", data, "--steps", "2", "--out", dt, "--config", dt_cfg))
    assert_clean_error(
        run("train", "cql", "--data", data, "--steps", "5", "--out", dt, "--config", cfg, "--resume"),
        "dt.mpk", "not a CQL run",
    )
    # A pool of another env.
    maze_src = tmp_path / "maze2d-umaze-v1.hdf5"
    fx.write_maze2d_stream(maze_src)
    maze = tmp_path / "maze"
    check_ok(run("convert", maze_src, "-o", maze))
    assert_clean_error(
        run("train", "cql-bc", "--data", data, "--pool", maze, "--steps", "3", "--out", tmp_path / "p.mpk", "--config", cfg),
        "pool", "maze2d",
    )
    assert not (tmp_path / "p.mpk").exists()
    assert_clean_error(
        run("train", "cql", "--data", data, "--trajectories", "9999", "--steps", "3", "--out", tmp_path / "t.mpk"),
        "9999",
    )
    bad = tmp_path / "bad.toml"
    bad.write_text("[cql]\nalpha = 3\n")
    assert_clean_error(run("train", "cql", "--data", data, "--steps", "3", "--out", tmp_path / "b.mpk", "--config", bad), "bad.toml", "alpha")
    zero = tmp_path / "zero.toml"
    zero.write_text("[cql]\nbatch_size = 0\n")
    assert_clean_error(run("train", "cql", "--data", data, "--steps", "3", "--out", tmp_path / "z.mpk", "--config", zero), "batch_size")
