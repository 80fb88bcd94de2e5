"""Durable outputs, seen in the system calls: under `strace`, every rename (or hard link) that
puts an output in place comes after an fsync of what it names, and is followed by an fsync of
the directory that holds it, for convert, pretrain, finetune, train cql, report and datasets
build. With `PDT_NO_FSYNC=1` the same check fails, as it did before pdt synced anything."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import fixtures as fx
from pdtlib import check_ok, run_pdt

TRACE = "fsync,fdatasync,rename,renameat,renameat2,link,linkat"
TMP_MARK = ".pdt-tmp-"

TINY = """
[model]
embed_dim = 16
n_layer = 1
context = 5
rtg_bins = 8
[train]
batch_size = 8
warmup_steps = 2
log_every = 5
"""
CQL = """
[cql]
hidden = 32
layers = 2
n_actions = 2
batch_size = 16
"""

pytestmark = pytest.mark.skipif(shutil.which("strace") is None,
                                reason="strace is missing: scripts/setup.sh installs it")


def calls(log: Path) -> list[tuple[str, list[str]]]:
    """(syscall, paths) in order; a call split across threads (`<unfinished ...>`) is joined,
    and -y's `<path>` after each descriptor is its path."""
    pending: dict[str, str] = {}
    out = []
    for line in log.read_text().splitlines():
        # strace pads the pid column ("9065  fsync(...)" beside five-digit pids).
        pid, _, rest = line.strip().partition(" ")
        rest = rest.lstrip()
        if rest.endswith("<unfinished ...>"):
            pending[pid] = rest[: -len("<unfinished ...>")]
            continue
        resumed = re.match(r"<\.\.\. \w+ resumed>(.*)", rest)
        if resumed:
            rest = pending.pop(pid, "") + resumed.group(1)
        m = re.match(r"(\w+)\((.*)\)\s+=\s+(-?\d+)", rest)
        if not m or m.group(3) != "0":
            continue
        name, args = m.group(1), m.group(2)
        if name in ("fsync", "fdatasync"):
            fd = re.match(r"\d+<(.*)>", args)
            out.append((name, [os.path.realpath(fd.group(1))] if fd else []))
            continue
        # rename("a", "b"), renameat2(AT_FDCWD</cwd>, "a", AT_FDCWD</cwd>, "b", 0), linkat(...)
        dirs = re.findall(r"(?:AT_FDCWD|\d+)<([^>]*)>", args)
        names = re.findall(r'"((?:[^"\\]|\\.)*)"', args)
        if len(names) != 2:
            continue
        if dirs and len(dirs) == 2:
            names = [os.path.join(d, n) for d, n in zip(dirs, names)]
        out.append((name, [os.path.realpath(n) for n in names]))
    return out


def placements(events):
    """The renames and links that put an output in place: not those whose target is itself a
    temporary name (an old output moved aside, a figure inside a report's staging directory)."""
    return [i for i, (n, ps) in enumerate(events)
            if n.startswith(("rename", "link")) and TMP_MARK not in ps[1]]


def unsynced(events: list[tuple[str, list[str]]]) -> list[str]:
    """Every placement that breaks the rule, said. The sync of what it names must come since
    the last placement from that name (a checkpoint's temporary name serves every save), and
    the sync of its directory before the next placement into that directory."""
    problems = []
    placed = placements(events)
    synced = lambda e: e[0] in ("fsync", "fdatasync")  # noqa: E731
    for k, i in enumerate(placed):
        name, (src, dst) = events[i]
        parent = os.path.dirname(dst)
        since = max([j for j in placed[:k] if events[j][1][0] == src], default=-1)
        if not any(synced(e) and e[1] == [src] for e in events[since + 1:i]):
            problems.append(f"{name} {src} -> {dst}: {src} was not synced first")
        until = min([j for j in placed[k + 1:] if os.path.dirname(events[j][1][1]) == parent],
                    default=len(events))
        if not any(synced(e) and e[1] == [parent] for e in events[i + 1:until]):
            problems.append(f"{name} {src} -> {dst}: {parent} was not synced after")
    return problems


def traced(pdt, tmp: Path, *args, env=None):
    """Runs pdt under strace: (placements checked, problems)."""
    log = tmp / f"strace-{len(list(tmp.glob('strace-*')))}.log"
    cmd = ["strace", "-f", "-qq", "-y", "-o", str(log), "-e", f"trace={TRACE}", str(pdt),
           *map(str, args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                          env={**os.environ, **(env or {})})
    assert proc.returncode == 0, proc.stderr
    events = calls(log)
    return len(placements(events)), unsynced(events)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, pdt):
    d = tmp_path_factory.mktemp("durable").resolve()
    src = d / "hopper-medium-v2.hdf5"
    fx.write_medium_like(src, n_traj=30, seed=7)
    (d / "tiny.toml").write_text(TINY)
    (d / "cql.toml").write_text(CQL)
    return d, src, d / "tiny.toml"


def commands(d: Path, src: Path, cfg: Path, tag: str):
    """Each command in the issue's list, writing under d/tag/ (absolute paths throughout)."""
    o = d / tag
    o.mkdir()
    data = o / "data"
    yield "convert", ["convert", src, "-o", data]
    yield "pretrain", ["pretrain", "--data", data, "--steps", "10", "--out", o / "pre.mpk",
                       "--config", cfg]
    yield "finetune", ["finetune", "--checkpoint", o / "pre.mpk", "--data", data,
                       "--trajectories", "10", "--steps", "10", "--out", o / "ft.mpk"]
    yield "train cql", ["train", "cql", "--data", data, "--trajectories", "10", "--steps", "4",
                        "--out", o / "cql.mpk", "--config", d / "cql.toml"]
    yield "report", None  # made below: it needs an experiment's run
    yield "datasets build", ["datasets", "build", "pdt/maze2d-large-v0", "--transitions", "2000",
                             "--dir", o / "registry", "--policy-cache", o / "policies"]


def experiment_run(pdt, o: Path) -> Path:
    x = o / "tiny-x.toml"
    x.write_text(f'datasets = ["{o / "data"}"]\nmethods = ["bc"]\nlabels = [10]\nseeds = [0]\n'
                 "[budget]\nbc_steps = 5\nepochs = 1\nsteps_per_epoch = 5\neval_episodes = 1\n"
                 + TINY)
    check_ok(run_pdt(pdt, "experiment", x, "--runs", o / "runs"))
    return o / "runs" / "tiny-x"


def run_all(pdt, inputs, tag, env=None):
    d, src, cfg = inputs
    found = {}
    for what, args in commands(d, src, cfg, tag):
        if args is None:
            args = ["report", experiment_run(pdt, d / tag)]
        found[what] = traced(pdt, d, *args, env=env)
    return found


def test_every_output_is_synced_before_its_rename_and_its_directory_after(pdt, inputs):
    for what, (placed, problems) in run_all(pdt, inputs, "synced").items():
        assert placed > 0, f"{what}: no output was put in place (is strace tracing it?)"
        assert not problems, f"{what}:\n" + "\n".join(problems)


def test_without_the_syncs_the_check_fails(pdt, inputs):
    """PDT_NO_FSYNC=1 (scratch runs) skips every sync: the check sees it, so it is not a test
    that cannot fail."""
    found = run_all(pdt, inputs, "unsynced", env={"PDT_NO_FSYNC": "1"})
    for what, (placed, problems) in found.items():
        assert placed > 0 and len(problems) >= placed, (what, placed, problems)
