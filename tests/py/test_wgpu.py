"""`--device wgpu` through the real binary, against the CPU: pre-training and fine-tuning compute
the CPU's run (same seed, same losses step by step), a checkpoint trained on wgpu evaluates as
the CPU's does, and a machine without a Vulkan device gets one line naming what to install.

The tests marked `wgpu` need a pdt built with the wgpu device: `just test-wgpu` builds one into
target/wgpu and runs them (`just test` deselects them and checks the default build's refusal).
The device is whatever Vulkan adapter the machine has; scripts/setup.sh installs lavapipe (Mesa's
Vulkan driver on the CPU) where there is none. Evaluation itself runs on the CPU by design: its
step model is plain buffers (crates/pdt-model/src/fused/step.rs)."""

from __future__ import annotations

import json

import pytest

import fixtures as fx
import pdtlib
from pdtlib import check_ok
from test_bad_input import assert_clean_error

# Small, dropout on: the masks are pdt's own hash on every device, so the runs still agree.
SMALL = """
[model]
embed_dim = 32
n_layer = 2
n_head = 2
context = 8
rtg_bins = 16
dropout = 0.1
[train]
batch_size = 16
warmup_steps = 5
log_every = 1
lr = 1e-3
[finetune]
trajectories = 10
rtg_gradient = "joint"
"""

# Relative, per logged step: float32 summed in another order, through 20 AdamW steps.
TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def env(tmp_path_factory, pdt):
    d = tmp_path_factory.mktemp("devices")
    src = d / "hopper-medium-v2.hdf5"
    fx.write_medium_like(src, n_traj=30, seed=4)
    data = d / "data"
    check_ok(pdtlib.run_pdt(pdt, "convert", src, "-o", data))
    cfg = d / "small.toml"
    cfg.write_text(SMALL)
    return d, data, cfg


def metrics(checkpoint) -> list[dict]:
    lines = checkpoint.with_suffix(".run").joinpath("metrics.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def assert_same_run(cpu_ckpt, gpu_ckpt, keys):
    a, b = metrics(cpu_ckpt), metrics(gpu_ckpt)
    assert len(a) == len(b) == 20
    for step_a, step_b in zip(a, b):
        for key in keys:
            x, y = step_a[key], step_b[key]
            assert abs(x - y) <= TOLERANCE * max(abs(x), 1e-6), (
                f"step {step_a['step']} {key}: cpu {x} vs wgpu {y}"
            )


def test_the_default_build_says_how_to_get_the_wgpu_device(env, run):
    d, data, cfg = env
    proc = run("pretrain", "--data", data, "--steps", "2", "--config", cfg, "--device", "wgpu",
               "--out", d / "never.mpk")
    assert_clean_error(proc, "built without the wgpu device", "--features wgpu")
    assert not (d / "never.mpk").exists()


@pytest.mark.wgpu
def test_pretrain_finetune_and_eval_on_wgpu_match_the_cpu(env, run):
    d, data, cfg = env

    def train(command, device, out, *extra):
        proc = run(command, "--data", data, "--steps", "20", "--seed", "2", "--config", cfg,
                   "--device", device, "--out", out, "--json", *extra, timeout=600)
        check_ok(proc)
        return json.loads(proc.stdout)

    pre = {dev: train("pretrain", dev, d / f"pre-{dev}.mpk") for dev in ("cpu", "wgpu")}
    assert_same_run(d / "pre-cpu.mpk", d / "pre-wgpu.mpk", ["loss_action", "grad_norm"])
    assert pre["cpu"]["n_params"] == pre["wgpu"]["n_params"]

    # Both fine-tunings start from the CPU's pre-trained weights, so they compare one step each.
    for dev in ("cpu", "wgpu"):
        train("finetune", dev, d / f"ft-{dev}.mpk", "--checkpoint", d / "pre-cpu.mpk")
    assert_same_run(d / "ft-cpu.mpk", d / "ft-wgpu.mpk", ["loss_action", "loss_rtg", "grad_norm"])

    # The wgpu checkpoint evaluates on the CPU like the CPU's: DT mode is deterministic, so the
    # episodes differ only by the weights' float rounding, through 50 steps of MuJoCo.
    def evaluate(ckpt):
        proc = run("eval", "--checkpoint", ckpt, "--episodes", "2", "--max-steps", "50",
                   "--mode", "dt", "--target-return", "300", "--json")
        check_ok(proc)
        return [ep["return"] for ep in json.loads(proc.stdout)["episodes"]]

    on_cpu, on_gpu = evaluate(d / "ft-cpu.mpk"), evaluate(d / "ft-wgpu.mpk")
    assert on_cpu == pytest.approx(on_gpu, rel=1e-3), (on_cpu, on_gpu)
    # PDT mode (RTGs sampled from the head) runs too.
    check_ok(run("eval", "--checkpoint", d / "ft-wgpu.mpk", "--episodes", "1", "--max-steps", "20"))


@pytest.mark.wgpu
def test_without_a_vulkan_device_wgpu_says_what_to_install(env, run):
    d, data, cfg = env
    # The Vulkan loader reads its drivers from these; pointing both at nothing leaves none.
    no_driver = {"VK_ICD_FILENAMES": str(d / "none.json"), "VK_DRIVER_FILES": str(d / "none.json")}
    proc = run("pretrain", "--data", data, "--steps", "2", "--config", cfg, "--device", "wgpu",
               "--out", d / "never.mpk", timeout=120, env=no_driver)
    assert_clean_error(proc, "no Vulkan device", "mesa-vulkan-drivers")
    assert not (d / "never.mpk").exists()
