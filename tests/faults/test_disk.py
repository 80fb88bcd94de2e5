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
from pathlib import Path

import pytest

import fixtures as fx
import pdtlib
from pdtlib import check_ok, describe
from test_kill import CQL, TINY, temporaries

ENV = {**os.environ, "NO_COLOR": "1", "RUST_BACKTRACE": "0"}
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
    src = d / "hopper-medium-v2.hdf5"
    fx.write_medium_like(src, n_traj=40, seed=3)
    data = d / "data"
    check_ok(run(pdt, ["convert", src, "-o", data], d))
    cfg = d / "tiny.toml"
    cfg.write_text(TINY)
    (d / "cql.toml").write_text(CQL)
    check_ok(run(pdt, ["pretrain", "--data", data, "--steps", "12", "--config", cfg, "--out", d / "pre.mpk"], d))
    for p in d.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    yield d, src, data, cfg
    shutil.rmtree(d, ignore_errors=True)


def writers(world):
    d, src, data, cfg = world
    return {
        "convert": (lambda o: ["convert", src, "-o", o, "--shard-mib", "1"], "out"),
        "export": (lambda o: ["export", data, "-o", o], "out.hdf5"),
        "pretrain": (lambda o: ["pretrain", "--data", data, "--steps", "12", "--config", cfg, "--out", o], "out.mpk"),
        "collect": (lambda o: ["collect", "hopper", "--quality", "random", "--episodes", "3", "-o", o], "out.hdf5"),
        "finetune": (lambda o: ["finetune", "--checkpoint", d / "pre.mpk", "--data", data, "--trajectories", "5",
                                "--epochs", "1", "--steps-per-epoch", "12", "--eval-episodes", "1", "--config", cfg,
                                "--out", o], "out.mpk"),
        "train-dt": (lambda o: ["train", "dt", "--data", data, "--trajectories", "5", "--steps", "12", "--config", cfg,
                                "--out", o], "out.mpk"),
        "train-cql": (lambda o: ["train", "cql", "--data", data, "--trajectories", "5", "--epochs", "1",
                                 "--steps-per-epoch", "12", "--eval-episodes", "1", "--max-steps", "30",
                                 "--config", d / "cql.toml", "--out", o], "out.mpk"),
    }


NAMES = ["convert", "export", "pretrain", "collect", "finetune", "train-dt", "train-cql"]


@pytest.mark.parametrize("name", NAMES)
def test_a_full_disk_fails_in_one_line_and_keeps_the_old_output(name, world, pdt, tmp_path):
    args, out_name = writers(world)[name]
    out = tmp_path / out_name
    check_ok(run(pdt, args(out), tmp_path))
    before = snapshot(out)
    # Smaller than the output, larger than a line of metrics.
    limit = max(4096, sum(len(b) for b in before.values()) // 8)
    proc = run(pdt, [*args(out), "--force"], tmp_path, preexec=size_limit(limit))
    line = one_error_line(proc)
    assert "too large" in line.lower() or "no space" in line.lower(), line
    assert snapshot(out) == before, f"{name}: the output it replaced changed"
    assert temporaries(tmp_path) == [], f"{name}: temporary files left"


@pytest.mark.parametrize("name", NAMES)
def test_a_read_only_directory_fails_in_one_line_and_writes_nothing(name, world, pdt):
    args, out_name = writers(world)[name]
    d = world[0] / f"ro-{name}"
    d.mkdir()
    d.chmod(0o555)
    proc = run(pdt, args(d / out_name), world[0], preexec=as_nobody)
    one_error_line(proc, str(d))
    assert list(d.iterdir()) == []
