"""The shipped datasets (issue 5): their hashes match datasets/README.md, they fit the size
budget, and the commands in the README regenerate them byte for byte."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest

from pdtlib import REPO, check_ok

DATASETS = REPO / "datasets"


def readme_hashes() -> dict[str, str]:
    text = (DATASETS / "README.md").read_text()
    return dict(re.findall(r"^\| ([\w./-]+) \| ([0-9a-f]{64}) \|$", text, re.M))


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_every_shipped_file_has_its_readme_hash_and_the_total_is_small():
    table = readme_hashes()
    files = sorted(p for p in DATASETS.rglob("*") if p.is_file() and p.name != "README.md")
    assert {str(p.relative_to(DATASETS)) for p in files} == set(table)
    for p in files:
        assert sha(p) == table[str(p.relative_to(DATASETS))], p
    assert sum(p.stat().st_size for p in files) <= 30 * 2**20


@pytest.mark.parametrize(
    "name, collect",
    [
        ("maze2d-umaze", ["collect", "maze2d-umaze", "--steps", "100k", "--seed", "0", "-o", "maze2d-umaze-v1.hdf5"]),
        ("hopper-medium-replay", ["collect", "hopper", "--quality", "medium-replay", "--seed", "0",
                                  "--budget-steps", "300k", "-o", "hopper-medium-replay-v2.hdf5"]),
        ("kitchen-partial", ["collect", "kitchen", "--quality", "partial", "--episodes", "32",
                             "--seed", "0", "-o", "kitchen-partial-v0.hdf5"]),
    ],
)
def test_the_readme_commands_regenerate_the_datasets(name, collect, run, tmp_path):
    src = tmp_path / collect[-1]
    args = collect[:-1] + [src]
    if "--budget-steps" in collect:
        args += ["--policy-cache", tmp_path / "cache"]  # train from scratch, as a newcomer would
    check_ok(run(*args, timeout=900))
    out = tmp_path / name
    check_ok(run("convert", src, "-o", out))
    for p in sorted((DATASETS / name).iterdir()):
        assert sha(out / p.name) == sha(p), f"{name}/{p.name} does not regenerate"
