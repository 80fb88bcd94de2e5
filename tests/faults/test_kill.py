"""Kill anywhere: every long command, SIGKILLed at seeded random moments, loses nothing.

For each command the suite first runs it uninterrupted (its duration sets the range of kill
moments; its output is the reference), then, per kill point, in a fresh directory: start it, kill
its whole process group at the drawn moment, and check that

* the output path holds nothing or a whole, valid result (a training checkpoint may be an
  earlier one, but it reads as a checkpoint; a dataset or a collected file is the final one);
* running it again (``--resume`` for training, ``--force`` over a whole output) succeeds, leaves
  no temporary file of the killed run behind, and ends with exactly the reference: the same
  weights, the same evaluations in ``metrics.jsonl``, the same dataset content, the same bytes.

SIGINT and SIGTERM are a request, not a kill: the command saves what resuming needs, says so in
one line and exits with 130 (143 for SIGTERM); resuming finishes with the reference weights.

``FAULTS_POINTS`` kill points per command (3 here, 50 in `just faults`); with ``FAULTS_REPORT``
set, each command's tally is appended there as a JSON line (README's Faults section).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import h5py
import pytest

import fixtures as fx
import pdtlib
from pdtlib import check_ok, describe

SEED = 20261216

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
save_every = 4
lr = 1e-3
threads = 1
"""

CQL = """
[cql]
hidden = 16
layers = 1
batch_size = 8
n_actions = 2
[train]
log_every = 5
save_every = 4
threads = 1
"""

ENV = {**os.environ, "NO_COLOR": "1", "RUST_BACKTRACE": "0"}


def start(pdt, args, cwd) -> subprocess.Popen:
    return subprocess.Popen(
        [str(pdt), *map(str, args)], cwd=cwd, env=ENV, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )


def run(pdt, args, cwd, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([str(pdt), *map(str, args)], cwd=cwd, env=ENV, capture_output=True,
                          text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def killed_at(pdt, args, cwd, delay: float) -> bool:
    """Runs `args`, SIGKILLs its process group after `delay` s; False when it finished first."""
    proc = start(pdt, args, cwd)
    try:
        proc.communicate(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return True


def temporaries(d: Path) -> list[str]:
    return sorted(p.name for p in d.rglob("*") if ".pdt-tmp-" in p.name or ".partial" in p.name)


@dataclass
class Command:
    name: str
    args: Callable[[Path], list]
    # The output's identity (equal to the reference's once complete); raises if it is not valid.
    identity: Callable[[object, Path], object]
    # How a killed run is finished: --resume over a partial run, --force over a whole output;
    # None: the same command.
    finish: str | None
    # Whether an output present after a kill must already be the final one.
    whole_when_present: bool
    # Whether the run's metrics.jsonl must end as the uninterrupted run's.
    logged: bool = False
    tally: dict = field(default_factory=lambda: {"points": 0, "killed": 0, "output_present": 0})


def checkpoint_identity(pdt, out: Path):
    proc = run(pdt, ["checkpoint", out, "--json"], out.parent)
    check_ok(proc)
    return json.loads(proc.stdout)["weights_sha256"]


def dataset_identity(pdt, out: Path):
    check_ok(run(pdt, ["inspect", out, "--verify"], out.parent))
    return json.loads((out / "manifest.json").read_text())["content_sha256"]


BUILT = "pdt/halfcheetah-medium-v0"  # shipped SAC policies: a 20k build takes a second or two


def built_identity(pdt, cache: Path):
    """A registry build's cache: the dataset absent (not finished) or whole and valid."""
    built = cache / BUILT
    return dataset_identity(pdt, built) if built.exists() else None


def file_identity(pdt, out: Path):
    with h5py.File(out) as f:
        assert "observations" in f and "actions" in f
    return pdtlib.sha256_file(out)


CLOCK = ("per_s", "wall_time", "seconds")


def without_clock(value):
    """A logged value without its timings, which no two runs share."""
    if isinstance(value, dict):
        return {k: without_clock(v) for k, v in value.items() if not any(c in k for c in CLOCK)}
    if isinstance(value, list):
        return [without_clock(v) for v in value]
    return value


def epoch_rows(out: Path) -> list[dict]:
    """Every line of the run's metrics.jsonl, timings aside: the losses and the evaluations."""
    path = out.with_suffix(".run") / "metrics.jsonl"
    return [without_clock(json.loads(line)) for line in path.read_text().splitlines()]


def converted(pdt, d: Path, n_traj: int, seed: int) -> tuple[Path, Path, Path]:
    """A hopper-like D4RL file in `d`, its conversion and the tiny config: (src, data, cfg)."""
    src = d / "hopper-medium-v2.hdf5"
    fx.write_medium_like(src, n_traj=n_traj, seed=seed)
    data = d / "data"
    check_ok(run(pdt, ["convert", src, "-o", data], d))
    cfg = d / "tiny.toml"
    cfg.write_text(TINY)
    return src, data, cfg


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, pdt):
    d = tmp_path_factory.mktemp("faults")
    _, data, cfg = converted(pdt, d, n_traj=60, seed=7)
    # Big enough that a conversion spends most of its time converting, not starting.
    big = d / "big" / "hopper-medium-v2.hdf5"
    big.parent.mkdir()
    fx.write_medium_like(big, n_traj=800, seed=8)
    (d / "cql.toml").write_text(CQL)
    pre = d / "pre.mpk"
    check_ok(run(pdt, ["pretrain", "--data", data, "--steps", "20", "--config", cfg, "--out", pre], d))
    return d, big, data, cfg, pre


def commands(inputs) -> list[Command]:
    d, big, data, cfg, pre = inputs
    train = ["--config", cfg, "--seed", "1"]
    return [
        Command("convert", lambda o: ["convert", big, "-o", o, "--shard-mib", "1"],
                dataset_identity, "--force", True),
        Command("pretrain", lambda o: ["pretrain", "--data", data, "--steps", "150", "--out", o, *train],
                checkpoint_identity, "--resume", False, logged=True),
        Command("finetune", lambda o: ["finetune", "--checkpoint", pre, "--data", data, "--trajectories", "10",
                                       "--epochs", "3", "--steps-per-epoch", "20", "--eval-episodes", "2",
                                       "--out", o, *train],
                checkpoint_identity, "--resume", False, logged=True),
        Command("train-dt", lambda o: ["train", "dt", "--data", data, "--trajectories", "10", "--steps", "150",
                                       "--out", o, *train],
                checkpoint_identity, "--resume", False, logged=True),
        Command("train-cql", lambda o: ["train", "cql", "--data", data, "--trajectories", "10", "--epochs", "3",
                                        "--steps-per-epoch", "20", "--eval-episodes", "1", "--max-steps", "30",
                                        "--out", o, "--config", d / "cql.toml", "--seed", "1"],
                checkpoint_identity, "--resume", False, logged=True),
        Command("collect", lambda o: ["collect", "halfcheetah", "--behaviour", "sac", "--quality", "medium-replay",
                                      "--sac-steps", "1500", "--policy-cache", o.parent / "cache", "-o", o],
                file_identity, "--force", True),
        # The cache directory is the output; the same command resumes an interrupted build.
        Command("datasets-build", lambda o: ["datasets", "build", BUILT, "--transitions", "20k", "--dir", o,
                                             "--policy-cache", o.parent / "cache"],
                built_identity, None, False),
    ]


OUT_NAMES = {"convert": "out", "collect": "out.hdf5", "datasets-build": "cache"}


@pytest.mark.parametrize("which", range(7), ids=["convert", "pretrain", "finetune", "train-dt", "train-cql", "collect",
                                                 "datasets-build"])
def test_killed_anywhere_then_run_again_gives_the_uninterrupted_result(which, inputs, pdt, points, tmp_path):
    cmd = commands(inputs)[which]
    name = OUT_NAMES.get(cmd.name, "out.mpk")
    ref_dir = tmp_path / "ref"
    ref_dir.mkdir()
    t0 = time.monotonic()
    check_ok(run(pdt, cmd.args(ref_dir / name), ref_dir))
    duration = time.monotonic() - t0
    reference = cmd.identity(pdt, ref_dir / name)
    ref_logged = epoch_rows(ref_dir / name) if cmd.logged else None

    rng = random.Random(f"{SEED}-{cmd.name}")
    for point in range(points):
        work = tmp_path / f"kill-{point}"
        work.mkdir()
        out = work / name
        # Up to a little past the end: the last writes, the renames and the exit count too.
        delay = rng.uniform(0.02, 1.1) * duration
        where = f"{cmd.name}, killed at {delay:.2f} s of {duration:.2f} s (point {point})"
        cmd.tally["points"] += 1
        cmd.tally["killed"] += killed_at(pdt, cmd.args(out), work, delay)
        got = cmd.identity(pdt, out) if out.exists() else None  # valid, whatever the moment
        if got is not None:
            cmd.tally["output_present"] += 1
            if cmd.whole_when_present:
                assert got == reference, f"{where}: a partial output under the final name"
        again = cmd.args(out) + ([cmd.finish] if cmd.finish and out.exists() else [])
        proc = run(pdt, again, work)
        check_ok(proc)
        assert cmd.identity(pdt, out) == reference, f"{where}: finished differently{describe(proc)}"
        if cmd.logged:
            assert epoch_rows(out) == ref_logged, f"{where}: the logged losses or evaluations differ"
        assert temporaries(work) == [], f"{where}: temporary files left"
    report = os.environ.get("FAULTS_REPORT")
    if report:
        with open(report, "a") as f:
            f.write(json.dumps({"command": cmd.name, **cmd.tally, "seconds": round(duration, 2)}) + "\n")


def wait_for(predicate, timeout=120.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_saves_a_resumable_checkpoint_and_says_so(sig, inputs, pdt, tmp_path):
    _, _, data, cfg, _ = inputs
    args = ["pretrain", "--data", data, "--steps", "400", "--config", cfg, "--seed", "2"]
    check_ok(run(pdt, [*args, "--out", tmp_path / "whole.mpk"], tmp_path))
    whole = checkpoint_identity(pdt, tmp_path / "whole.mpk")

    out = tmp_path / "part.mpk"
    metrics = tmp_path / "part.run" / "metrics.jsonl"
    proc = start(pdt, [*args, "--out", out], tmp_path)
    assert wait_for(lambda: metrics.exists() and metrics.read_text().count("\n") >= 2)
    os.kill(proc.pid, sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == (130 if sig == signal.SIGINT else 143), stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: interrupted at step"), stderr
    assert "resume" in lines[0] and str(out) in lines[0]
    step = json.loads(run(pdt, ["checkpoint", out, "--json"], tmp_path).stdout)["step"]
    assert 0 < step < 400
    check_ok(run(pdt, [*args, "--out", out, "--resume"], tmp_path))
    assert checkpoint_identity(pdt, out) == whole
    assert temporaries(tmp_path) == []


def test_sigint_stops_a_conversion_with_nothing_written(inputs, pdt, tmp_path):
    _, src, *_ = inputs
    big = tmp_path / "hopper-medium-v2.hdf5"
    fx.write_medium_like(big, n_traj=3000, seed=8)
    out = tmp_path / "out"
    proc = start(pdt, ["convert", big, "-o", out], tmp_path)
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.fail("the conversion finished before the signal: make the input bigger")
    assert proc.returncode == 130, stderr
    assert stderr.strip().splitlines() == [f"error: {out}: interrupted; nothing was written"], stderr
    assert not out.exists() and temporaries(tmp_path) == []
