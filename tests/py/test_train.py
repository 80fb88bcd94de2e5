"""`pdt pretrain`, `pdt finetune`, `pdt train dt|bc` and `pdt checkpoint`, driven through the real
binary on a small h5py-written dataset, with the checkpoints read back by Python's `msgpack` and
`safetensors` (the way a PyTorch user would)."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest
from safetensors.numpy import load as load_safetensors

import fixtures as fx
from pdtlib import check_ok
from test_bad_input import assert_clean_error

TINY = """
[model]
embed_dim = 16
n_layer = 1
context = 5
rtg_bins = 8
[train]
batch_size = 8
warmup_steps = 5
log_every = 5
lr = 1e-3
"""


@pytest.fixture(scope="module")
def env(tmp_path_factory, pdt):
    """A converted hopper-like dataset and a tiny config."""
    import pdtlib

    d = tmp_path_factory.mktemp("train")
    src = d / "hopper-medium-v2.hdf5"
    fx.write_medium_like(src, n_traj=30, seed=7)
    data = d / "data"
    check_ok(pdtlib.run_pdt(pdt, "convert", src, "-o", data))
    cfg = d / "tiny.toml"
    cfg.write_text(TINY)
    return d, data, cfg


def read_checkpoint(path: Path) -> dict:
    return msgpack.unpackb(path.read_bytes(), raw=False)


def test_pretrain_writes_a_complete_checkpoint(env, run):
    d, data, cfg = env
    out = d / "pre.mpk"
    proc = run("pretrain", "--data", data, "--steps", "0.02k", "--out", out, "--config", cfg, "--seed", "3", "--json")
    check_ok(proc)
    summary = json.loads(proc.stdout)
    assert summary["kind"] == "pretrain" and summary["steps"] == 20
    assert summary["checkpoint"] == str(out) and summary["steps_per_s"] > 0
    ckpt = read_checkpoint(out)
    assert ckpt["format"] == "pdt-checkpoint" and ckpt["version"] == 1 and ckpt["kind"] == "pretrain"
    assert ckpt["step"] == 20
    assert ckpt["config"]["model"]["embed_dim"] == 16 and ckpt["config"]["train"]["seed"] == 3
    assert ckpt["rtg_scale"] == 1000.0 and ckpt["rtg_range"] is None
    manifest = json.loads((data / "manifest.json").read_text())
    np.testing.assert_array_equal(np.float32(ckpt["state_mean"]), np.float32(manifest["state_mean"]))
    np.testing.assert_array_equal(np.float32(ckpt["state_std"]), np.float32(manifest["state_std"]))
    assert ckpt["dataset"]["source_sha256"] == manifest["source_sha256"]
    assert len(ckpt["optimizer"]) > 0
    # The weights are plain safetensors: any PyTorch user can load them.
    weights = load_safetensors(ckpt["weights"])
    assert weights["embed_state.weight"].shape == (11, 16)
    assert weights["predict_rtg.weight"].shape == (16, 8)
    assert all(np.isfinite(w).all() for w in weights.values())

    rows = [json.loads(line) for line in (d / "pre.run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [5, 10, 15, 20]
    assert set(rows[0]) >= {"step", "loss_action", "loss_rtg", "lr", "grad_norm", "steps_per_s", "wall_time"}
    assert (d / "pre.run" / "config.toml").read_text().count("embed_dim = 16") == 1


def test_same_seed_same_weights_other_seed_other_weights(env, run):
    d, data, cfg = env
    shas = []
    for name, seed in [("s1.mpk", "5"), ("s2.mpk", "5"), ("s3.mpk", "6")]:
        proc = run("pretrain", "--data", data, "--steps", "10", "--out", d / name, "--config", cfg, "--seed", seed, "--threads", "1", "--json")
        check_ok(proc)
        shas.append(json.loads(proc.stdout)["weights_sha256"])
    assert shas[0] == shas[1] != shas[2]


def test_finetune_dt_bc_and_checkpoint_command(env, run):
    d, data, cfg = env
    pre = d / "pre-ft.mpk"
    check_ok(run("pretrain", "--data", data, "--steps", "10", "--out", pre, "--config", cfg))
    ft = d / "ft.mpk"
    proc = run(
        "finetune", "--checkpoint", pre, "--data", data, "--trajectories", "10", "--steps", "10",
        "--out", ft, "--config", cfg, "--freeze", "attention", "--json",
    )
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert s["kind"] == "finetune" and s["loss_rtg"] is not None
    c = read_checkpoint(ft)
    assert len(c["dataset"]["labelled"]) == 10 and c["config"]["finetune"]["freeze"] == "attention"
    lo, hi = c["rtg_range"]
    assert lo < hi

    proc = run("checkpoint", ft, "--json")
    check_ok(proc)
    info = json.loads(proc.stdout)
    assert info["kind"] == "finetune" and info["step"] == 10 and info["n_params"] > 0
    assert info["pretrained_from"] == json.loads(run("checkpoint", pre, "--json").stdout)["weights_sha256"]
    assert len(info["weights_sha256"]) == 64

    proc = run("finetune", "--checkpoint", pre, "--data", data, "--trajectories", "all", "--steps", "5",
               "--out", d / "ft-norh.mpk", "--config", cfg, "--no-rtg-head", "--json")
    check_ok(proc)
    assert json.loads(proc.stdout)["loss_rtg"] is None

    proc = run("train", "dt", "--data", data, "--trajectories", "10", "--steps", "5", "--out", d / "dt.mpk", "--config", cfg, "--json")
    check_ok(proc)
    assert json.loads(proc.stdout)["kind"] == "dt"
    # DT takes Chen et al.'s token order unless asked for PDT's; the checkpoint and its
    # description say which.
    order = lambda ck: json.loads(run("checkpoint", ck, "--json").stdout)["config"]["model"]["token_order"]  # noqa: E731
    assert (order(d / "dt.mpk"), order(pre), order(ft)) == ("return-first", "state-first", "state-first")
    assert "return-first tokens" in run("checkpoint", d / "dt.mpk").stdout
    check_ok(run("train", "dt", "--data", data, "--trajectories", "10", "--steps", "5", "--out", d / "dt-sf.mpk",
                 "--config", cfg, "--token-order", "state-first"))
    assert order(d / "dt-sf.mpk") == "state-first"
    assert_clean_error(run("train", "dt", "--data", data, "--out", d / "dt-x.mpk", "--token-order", "sideways"),
                       "sideways", "state-first, return-first")
    proc = run("train", "bc", "--data", data, "--steps", "5", "--out", d / "bc.mpk", "--config", cfg, "--json")
    check_ok(proc)
    assert json.loads(proc.stdout)["kind"] == "bc"
    text = run("checkpoint", d / "bc.mpk")
    check_ok(text)
    assert "kind         bc at step 5" in text.stdout


def test_resume_grows_the_run(env, run):
    d, data, cfg = env
    out = d / "res.mpk"
    check_ok(run("pretrain", "--data", data, "--steps", "10", "--out", out, "--config", cfg))
    proc = run("pretrain", "--data", data, "--steps", "15", "--out", out, "--config", cfg, "--resume", "--json")
    check_ok(proc)
    s = json.loads(proc.stdout)
    assert (s["resumed_from"], s["steps"]) == (10, 15)


def test_bad_training_inputs_fail_in_one_line(env, run, tmp_path):
    d, data, cfg = env
    pre = d / "pre-bad.mpk"
    check_ok(run("pretrain", "--data", data, "--steps", "5", "--out", pre, "--config", cfg))

    cut = tmp_path / "cut.mpk"
    cut.write_bytes(pre.read_bytes()[:1000])
    assert_clean_error(run("checkpoint", cut), "cut.mpk", "truncated")
    assert_clean_error(
        run("finetune", "--checkpoint", cut, "--data", data, "--steps", "5", "--out", tmp_path / "x.mpk"), "cut.mpk"
    )
    foreign = tmp_path / "foreign.mpk"
    foreign.write_bytes((d / "hopper-medium-v2.hdf5").read_bytes())
    assert_clean_error(run("checkpoint", foreign), "foreign.mpk", "not a pdt checkpoint")

    # A checkpoint whose dims don't fit the data: maze2d-like data has obs 4 / act 2.
    maze_src = tmp_path / "maze2d-umaze-v1.hdf5"
    fx.write_maze2d_stream(maze_src)
    maze = tmp_path / "maze"
    check_ok(run("convert", maze_src, "-o", maze))
    assert_clean_error(
        run("finetune", "--checkpoint", pre, "--data", maze, "--steps", "5", "--out", tmp_path / "m.mpk", "--config", cfg),
        "obs 11 / act 3",
    )
    assert not (tmp_path / "m.mpk").exists()

    assert_clean_error(run("pretrain", "--data", data, "--steps", "5", "--out", pre, "--config", cfg), "--force")
    assert_clean_error(run("pretrain", "--data", tmp_path / "nowhere", "--steps", "5", "--out", tmp_path / "n.mpk"), "nowhere")
    assert_clean_error(
        run("finetune", "--checkpoint", pre, "--data", data, "--trajectories", "9999", "--steps", "5", "--out", tmp_path / "t.mpk"),
        "9999",
    )
    bad_cfg = tmp_path / "bad.toml"
    bad_cfg.write_text("[model]\nlayers = 2\n")
    assert_clean_error(run("pretrain", "--data", data, "--steps", "5", "--out", tmp_path / "c.mpk", "--config", bad_cfg), "bad.toml", "layers")
    bad_heads = tmp_path / "heads.toml"
    bad_heads.write_text("[model]\nembed_dim = 10\nn_head = 3\n")
    assert_clean_error(run("pretrain", "--data", data, "--steps", "5", "--out", tmp_path / "h.mpk", "--config", bad_heads), "n_head")
    assert_clean_error(
        run("pretrain", "--data", data, "--steps", "5", "--out", tmp_path / "g.mpk", "--device", "cuda"), "--features cuda"
    )
    proc = run("pretrain", "--data", data, "--steps", "ten", "--out", tmp_path / "s.mpk")
    assert proc.returncode != 0 and "ten" in proc.stderr


def test_finetune_rtg_gradient_flags_metrics_and_errors(env, run):
    d, data, cfg = env
    pre = d / "pre-rule.mpk"
    check_ok(run("pretrain", "--data", data, "--steps", "10", "--out", pre, "--config", cfg))
    for rule in ["joint", "clip-each", "normalized", "detached"]:
        ft = d / f"ft-{rule}.mpk"
        proc = run(
            "finetune", "--checkpoint", pre, "--data", data, "--trajectories", "10", "--steps", "20",
            "--out", ft, "--config", cfg, "--rtg-gradient", rule, "--rtg-weight", "0.5", "--json",
        )
        check_ok(proc)
        s = json.loads(proc.stdout)
        assert s["loss_action_early"] > 0 and s["loss_action_late"] > 0
        assert isinstance(s["action_loss_grew"], bool)
        c = read_checkpoint(ft)["config"]["finetune"]
        assert (c["rtg_gradient"], c["rtg_weight"]) == (rule, 0.5)
        rows = [json.loads(line) for line in (d / f"ft-{rule}.run" / "metrics.jsonl").read_text().splitlines()]
        assert all(r["grad_norm_action"] > 0 and r["grad_norm_rtg"] > 0 for r in rows), rows
    # The default is the study's (docs/SCIENCE.md).
    check_ok(run("finetune", "--checkpoint", pre, "--data", data, "--steps", "5", "--out", d / "ft-default.mpk", "--config", cfg))
    assert read_checkpoint(d / "ft-default.mpk")["config"]["finetune"]["rtg_gradient"] == "detached"

    proc = run("finetune", "--checkpoint", pre, "--data", data, "--steps", "5", "--out", d / "x.mpk", "--config", cfg, "--rtg-gradient", "sideways")
    assert proc.returncode != 0 and "sideways" in proc.stderr and "detached" in proc.stderr
    proc = run("finetune", "--checkpoint", pre, "--data", data, "--steps", "5", "--out", d / "x.mpk", "--config", cfg, "--rtg-weight=-1")
    assert_clean_error(proc, "rtg_weight")
    assert not (d / "x.mpk").exists()
