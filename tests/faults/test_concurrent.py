"""Two writers of one output at once: one wins, the other says so in one line, never a mix.

Each case starts two processes on the same output together (several rounds, so that their
timing varies), then checks that exactly one succeeded, that the other failed in one ``error:``
line naming the output, and that the output is one writer's whole result: for training, the
two use different seeds, and the checkpoint and its ``metrics.jsonl`` are the winner's alone.
"""

from __future__ import annotations

import json
import subprocess

import pytest

from pdtlib import check_ok
from test_kill import (BUILT, ENV, built_identity, checkpoint_identity, converted, dataset_identity, file_identity,
                       run, temporaries)

ROUNDS = 3


def together(pdt, first, second, cwd):
    procs = [
        subprocess.Popen([str(pdt), *map(str, a)], cwd=cwd, env=ENV, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for a in (first, second)
    ]
    return [(p, *p.communicate(timeout=600)) for p in procs]


def each_round_one_wins(pdt, tmp_path, args, name, identity, reference, *needles):
    """ROUNDS times: two writers of `args(out)` started together into a fresh `out` (`name`
    with the round); one wins, and `out` is the reference result."""
    for r in range(ROUNDS):
        out = tmp_path / name.format(r)
        one_won(together(pdt, args(out), args(out), tmp_path), out, *needles)
        assert identity(pdt, out) == reference
    assert temporaries(tmp_path) == []


def one_won(results, out, *needles):
    codes = [p.returncode for p, _, _ in results]
    assert sorted(codes) == [0, 1], f"exit codes {codes}: {[e for _, _, e in results]}"
    winner = codes.index(0)
    _, _, err = results[1 - winner]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(out) in lines[0], err
    assert any(n in lines[0] for n in needles), err
    return winner


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, pdt):
    d = tmp_path_factory.mktemp("concurrent")
    return d, *converted(pdt, d, n_traj=400, seed=5)


def test_two_conversions_into_one_directory(inputs, pdt, tmp_path):
    _, src, data, _ = inputs
    args = lambda out: ["convert", src, "-o", out, "--shard-mib", "1"]  # noqa: E731
    each_round_one_wins(pdt, tmp_path, args, "out-{}", dataset_identity, dataset_identity(pdt, data),
                        "already exists")


def test_two_trainings_into_one_checkpoint(inputs, pdt, tmp_path):
    _, _, data, cfg = inputs
    args = lambda out, seed: ["pretrain", "--data", data, "--steps", "30", "--config", cfg,  # noqa: E731
                              "--seed", seed, "--out", out, "--json"]
    refs = {}
    for seed in ("1", "2"):
        proc = check_ok(run(pdt, args(tmp_path / f"ref-{seed}.mpk", seed), tmp_path))
        refs[seed] = (json.loads(proc.stdout)["weights_sha256"],
                      (tmp_path / f"ref-{seed}.run" / "metrics.jsonl").read_text())
    for r in range(ROUNDS):
        out = tmp_path / f"out-{r}.mpk"
        results = together(pdt, args(out, "1"), args(out, "2"), tmp_path)
        # The loser names the run it found busy (out-R.run) or the checkpoint it found written.
        winner = one_won(results, tmp_path / f"out-{r}", "another pdt process", "already exists")
        seed = ("1", "2")[winner]
        assert checkpoint_identity(pdt, out) == refs[seed][0]
        strip = lambda text: [{k: v for k, v in json.loads(l).items() if k not in ("steps_per_s", "wall_time")}  # noqa: E731,E741
                              for l in text.splitlines()]
        assert strip((out.with_suffix(".run") / "metrics.jsonl").read_text()) == strip(refs[seed][1])
    assert temporaries(tmp_path) == []


def test_two_collections_into_one_file(pdt, tmp_path):
    args = lambda out: ["collect", "hopper", "--quality", "random", "--episodes", "20", "-o", out]  # noqa: E731
    check_ok(run(pdt, args(tmp_path / "ref.hdf5"), tmp_path))
    each_round_one_wins(pdt, tmp_path, args, "out-{}.hdf5", file_identity, file_identity(pdt, tmp_path / "ref.hdf5"),
                        "exists")


def test_two_builds_into_one_cache(pdt, tmp_path):
    """A registry build holds `.NAME.lock` in the cache: a second build of that dataset there
    is refused while the first runs (and finds it built once it is done)."""
    args = lambda cache: ["datasets", "build", BUILT, "--transitions", "20k", "--dir", cache,  # noqa: E731
                          "--policy-cache", tmp_path / "policies"]
    check_ok(run(pdt, args(tmp_path / "ref"), tmp_path))
    each_round_one_wins(pdt, tmp_path, args, "cache-{}", built_identity, built_identity(pdt, tmp_path / "ref"),
                        "another pdt process")
    proc = check_ok(run(pdt, args(tmp_path / "cache-0"), tmp_path))
    assert "built" in proc.stderr
    assert temporaries(tmp_path) == []
