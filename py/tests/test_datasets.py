"""pdt.datasets: the registry by name, built small from its real recipes, and registry names
wherever a dataset is read, with the CLI's one-line errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

import pdt
from conftest import HOPPER, TINY

NAME = "pdt/halfcheetah-medium-v0"  # SAC with the shipped policies: seconds to build small


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pdt", *args], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    report = pdt.datasets.build(NAME, transitions=3000, dir=root, threads=2)
    return root, report


def test_list_names_the_registry(tmp_path):
    rows = pdt.datasets.list(dir=tmp_path)
    names = [r["name"] for r in rows]
    assert "pdt/hopper-medium-v0" in names and "pdt/kitchen-partial-v0" in names
    assert len(names) == 11 and all(n.startswith(pdt.datasets.NAMESPACE) for n in names)
    assert all(r["built"] is None and r["path"].startswith(str(tmp_path)) for r in rows)


def test_build_then_path_and_list(built):
    root, report = built
    assert report["name"] == NAME and report["resized"]
    assert report["collect"]["transitions"] == 3000
    assert pdt.datasets.path(NAME, dir=root) == root / "pdt" / "halfcheetah-medium-v0"
    row = next(r for r in pdt.datasets.list(dir=root) if r["name"] == NAME)
    assert row["built"]["sha256"] == report["sha256"]
    # Built already: the same report, nothing collected again.
    assert pdt.datasets.build(NAME, transitions=3000, dir=root)["sha256"] == report["sha256"]


def test_a_registry_name_is_a_dataset_everywhere(built, tmp_path, monkeypatch):
    root, report = built
    monkeypatch.setenv("PDT_DATASETS_DIR", str(root))
    ds = pdt.Dataset(NAME)
    assert ds.info["n_transitions"] == 3000 and ds.env == "halfcheetah"
    s = pdt.pretrain(NAME, tmp_path / "pre.mpk", steps=5, **TINY)
    assert s["steps"] == 5
    s = pdt.finetune(tmp_path / "pre.mpk", NAME, tmp_path / "ft.mpk", trajectories=2, steps=5,
                     **TINY)
    assert s["steps"] == 5
    s = pdt.train_cql_bc(NAME, tmp_path / "cqlbc.mpk", pool=NAME, trajectories=2, steps=3,
                         hidden=16, layers=1, batch_size=8, n_actions=2, threads=2)
    assert s["kind"] == "cql-bc" and s["pool_pairs"] == 3000
    assert pdt.export(NAME, tmp_path / "x.hdf5") > 0


def test_not_built_is_the_clis_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setenv("PDT_DATASETS_DIR", str(tmp_path))
    want = cli("pretrain", "--data", "pdt/walker2d-medium-v0", "--steps", "5",
               "--out", str(tmp_path / "x.mpk"))
    assert want.returncode != 0
    line = want.stderr.strip().splitlines()[-1].removeprefix("error: ")
    assert "pdt datasets build pdt/walker2d-medium-v0" in line
    for call in (lambda: pdt.pretrain("pdt/walker2d-medium-v0", tmp_path / "x.mpk", steps=5),
                 lambda: pdt.Dataset("pdt/walker2d-medium-v0"),
                 lambda: pdt.datasets.path("pdt/walker2d-medium-v0"),
                 lambda: pdt.train_cql_bc(HOPPER, tmp_path / "y.mpk", pool="pdt/walker2d-medium-v0",
                                          trajectories=2, steps=1)):
        with pytest.raises(ValueError) as e:
            call()
        # clap puts "invalid value ... for '--data <DATA>': " before the same message.
        assert line.endswith(str(e.value)) and "\n" not in str(e.value), (line, e.value)
    # D4RL's names are D4RL's: pdt's regeneration has its own.
    with pytest.raises(ValueError, match="pdt/hopper-medium-v0"):
        pdt.Dataset("hopper-medium-v2")
    with pytest.raises(ValueError, match="no dataset"):
        pdt.datasets.build("pdt/hopper-medium-v9")
