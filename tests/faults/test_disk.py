"""A full disk and a read-only directory: every writer fails in one clear line and loses nothing.

A full disk is a file-size limit (``ulimit -f``, SIGXFSZ ignored, so a write past it fails with
EFBIG as a full disk's fails with ENOSPC): the writer must exit non-zero with one ``error:`` line,
leave the output it was replacing (``--force``) exactly as it was, and leave no temporary file.
A read-only directory (the command run as ``nobody`` when the tests run as root, whom
permissions do not stop) must give the same.
"""

from __future__ import annotations

import os
import resource
import shutil
import signal
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

from pdtlib import check_ok, describe
from test_kill import BUILT, CQL, converted, temporaries

ENV = {**os.environ, "NO_COLOR": "1", "RUST_BACKTRACE": "0"}
SMOKE = Path(__file__).resolve().parents[2] / "experiments" / "smoke.toml"
NOBODY = 65534


def run(pdt, args, cwd, preexec=None) -> subprocess.CompletedProcess:
    return subprocess.run([str(pdt), *map(str, args)], cwd=cwd, env=ENV, capture_output=True, text=True,
                          timeout=600, stdin=subprocess.DEVNULL, preexec_fn=preexec)


def size_limit(limit: int):
    def pre():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    return pre


def as_nobody():
    if os.geteuid() == 0:
        os.setgid(NOBODY)
        os.setuid(NOBODY)


def one_error_line(proc, *needles) -> str:
    assert proc.returncode not in (0, 130, 143) and proc.returncode > 0, describe(proc)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), describe(proc)
    assert "panicked" not in proc.stderr and "internal error" not in proc.stderr, describe(proc)
    for n in needles:
        assert n in lines[0], f"{n!r} not in the error{describe(proc)}"
    # The output the user named, not a temporary name they never see.
    assert ".pdt-tmp-" not in lines[0], describe(proc)
    return lines[0]


def snapshot(path: Path) -> dict:
    """Every file under `path` (or `path` itself) with its bytes."""
    if path.is_file():
        return {path.name: path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def world(pdt):
    # World-readable, so that `nobody` can read the inputs and the binary's libraries.
    d = Path(tempfile.mkdtemp(prefix="pdt-disk-"))
    d.chmod(0o755)
    src, data, cfg = converted(pdt, d, n_traj=40, seed=3)
    (d / "cql.toml").write_text(CQL)
    check_ok(run(pdt, ["pretrain", "--data", data, "--steps", "12", "--config", cfg, "--out", d / "pre.mpk"], d))
    check_ok(run(pdt, ["finetune", "--checkpoint", d / "pre.mpk", "--data", data, "--trajectories", "5", "--steps", "12",
                       "--config", cfg, "--out", d / "ft.mpk"], d))
    check_ok(run(pdt, ["experiment", SMOKE, "--runs", d / "runs", "--jobs", "2"], d))
    # A maze2d-umaze model with its RTG head, for `pdt rtg-map`.
    check_ok(run(pdt, ["collect", "maze2d-umaze", "--steps", "3000", "-o", d / "maze2d-umaze-v1.hdf5"], d))
    check_ok(run(pdt, ["convert", d / "maze2d-umaze-v1.hdf5", "-o", d / "umaze"], d))
    check_ok(run(pdt, ["pretrain", "--data", d / "umaze", "--steps", "12", "--config", cfg, "--out", d / "maze-pre.mpk"], d))
    check_ok(run(pdt, ["finetune", "--checkpoint", d / "maze-pre.mpk", "--data", d / "umaze", "--trajectories", "all",
                       "--steps", "12", "--config", cfg, "--out", d / "maze-ft.mpk"], d))
    for p in d.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    yield d, src, data, cfg
    shutil.rmtree(d, ignore_errors=True)


@dataclass
class Writer:
    args: Callable[[Path], list]
    out_name: str
    # What makes the second run replace the first one's output.
    replace: tuple = ("--force",)
    # Puts the writer's input where its output goes (a report writes into its experiment).
    prepare: Callable[[Path], None] | None = None
    # The file-size limit: what the writer writes is larger (default: an eighth of its output).
    limit: int | None = None


def writers(world):
    d, src, data, cfg = world
    train = ["--trajectories", "5", "--config", cfg]
    return {
        "convert": Writer(lambda o: ["convert", src, "-o", o, "--shard-mib", "1"], "out"),
        "export": Writer(lambda o: ["export", data, "-o", o], "out.hdf5"),
        "pretrain": Writer(lambda o: ["pretrain", "--data", data, "--steps", "12", "--config", cfg, "--out", o],
                           "out.mpk"),
        "collect": Writer(lambda o: ["collect", "hopper", "--quality", "random", "--episodes", "3", "-o", o],
                          "out.hdf5"),
        "finetune": Writer(lambda o: ["finetune", "--checkpoint", d / "pre.mpk", "--data", data, *train, "--epochs",
                                      "1", "--steps-per-epoch", "12", "--eval-episodes", "1", "--out", o], "out.mpk"),
        "train-dt": Writer(lambda o: ["train", "dt", "--data", data, *train, "--steps", "12", "--out", o], "out.mpk"),
        "train-cql": Writer(lambda o: ["train", "cql", "--data", data, "--trajectories", "5", "--epochs", "1",
                                       "--steps-per-epoch", "12", "--eval-episodes", "1", "--max-steps", "30",
                                       "--config", d / "cql.toml", "--out", o], "out.mpk"),
        # A recording is replaced by the next one.
        "eval-record": Writer(lambda o: ["eval", "--checkpoint", d / "ft.mpk", "--episodes", "1", "--max-steps", "40",
                                         "--record", o], "out.mcap", replace=()),
        "datasets-build": Writer(lambda o: ["datasets", "build", BUILT, "--transitions", "5k", "--dir", o,
                                            "--policy-cache", o.parent / "policies", "--json"], "cache"),
        "rtg-map": Writer(lambda o: ["rtg-map", "--checkpoint", d / "maze-ft.mpk", "--samples", "2", "-o", o],
                          "map.png"),
        # The report is rewritten by the next `pdt report`; its figures are larger than the limit.
        "report": Writer(lambda o: ["report", o], "smoke", replace=(),
                         prepare=lambda o: shutil.copytree(d / "runs" / "smoke", o), limit=8192),
    }


NAMES = ["convert", "export", "pretrain", "collect", "finetune", "train-dt", "train-cql", "eval-record",
         "datasets-build", "report", "rtg-map"]


@pytest.mark.parametrize("name", NAMES)
def test_a_full_disk_fails_in_one_line_and_keeps_the_old_output(name, world, pdt, tmp_path):
    w = writers(world)[name]
    out = tmp_path / w.out_name
    if w.prepare:
        w.prepare(out)
    check_ok(run(pdt, w.args(out), tmp_path))
    before = snapshot(out)
    # Smaller than the output, larger than a line of metrics.
    limit = w.limit or max(4096, sum(len(b) for b in before.values()) // 8)
    proc = run(pdt, [*w.args(out), *w.replace], tmp_path, preexec=size_limit(limit))
    line = one_error_line(proc)
    assert "too large" in line.lower() or "no space" in line.lower(), line
    assert snapshot(out) == before, f"{name}: the output it replaced changed"
    assert temporaries(tmp_path) == [], f"{name}: temporary files left"


@pytest.mark.parametrize("name", NAMES)
def test_a_read_only_directory_fails_in_one_line_and_writes_nothing(name, world, pdt):
    w = writers(world)[name]
    d = world[0] / f"ro-{name}"
    d.mkdir()
    if w.prepare:
        w.prepare(d / w.out_name)
        for p in d.rglob("*"):
            p.chmod(0o555 if p.is_dir() else 0o444)
    before = snapshot(d)
    d.chmod(0o555)
    proc = run(pdt, w.args(d / w.out_name), world[0], preexec=as_nobody)
    one_error_line(proc, str(d))
    assert snapshot(d) == before
