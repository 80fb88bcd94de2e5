"""`pdt datasets`: the registry's datasets, built small (`--transitions`) from their real recipes
(ARS for hopper, the shipped SAC policies for halfcheetah and walker2d, SAC retrained for their
medium-replay, the waypoint controller for maze2d-large, the scripted controller for kitchen),
every one sampled for genuine physics;
byte-identical rebuilds; a build resumed after it was cut; registry names where `--data` goes;
SAC policies written by one collection and recorded by another."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from pdtlib import check_ok, sha256_file
from test_bad_input import assert_clean_error
from test_collect import assert_replays
from test_kitchen import assert_kitchen_replays

GYM_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}
SMALL = 2000


@pytest.fixture(scope="module")
def built(tmp_path_factory, pdt):
    """Every registry dataset built with SMALL transitions (one shared policy cache)."""
    from pdtlib import run_pdt

    root = tmp_path_factory.mktemp("datasets")
    cache = tmp_path_factory.mktemp("policies")
    proc = run_pdt(pdt, "datasets", "build", "--all", "--transitions", SMALL, "--jobs", "2",
                   "--dir", root, "--policy-cache", cache, "--json", timeout=1800)
    check_ok(proc)
    listed = check_ok(run_pdt(pdt, "datasets", "list", "--dir", root, "--json"))
    return root, cache, json.loads(proc.stdout), json.loads(listed.stdout)


def assert_maze_replays(pdt, path, tmp_dir, samples: int = 100) -> None:
    """maze2d is not in gymnasium: pdt's own env replays sampled (qpos, qvel, action)."""
    from pdtlib import run_pdt

    with h5py.File(path) as f:
        act, nxt = f["actions"][:], f["next_observations"][:]
        qpos, qvel = f["infos/qpos"][:], f["infos/qvel"][:]
    idx = np.random.default_rng(2).choice(len(act), size=min(samples, len(act)), replace=False)
    episodes = [{"qpos": qpos[i].tolist(), "qvel": qvel[i].tolist(), "actions": [act[i].tolist()]}
                for i in idx]
    rec = Path(tmp_dir) / "replay.json"
    rec.write_text(json.dumps({"env": "maze2d-large", "episodes": episodes}))
    p = check_ok(run_pdt(pdt, "env", "replay", rec))
    for i, ep in zip(idx, json.loads(p.stdout)["episodes"]):
        np.testing.assert_allclose(np.float32(ep["obs"][0]), nxt[i], atol=1e-6)


def test_every_registry_dataset_builds_from_its_recipe_and_replays(built, pdt, run, tmp_path):
    root, _, reports, listed = built
    assert [r["name"] for r in reports] == [e["name"] for e in listed]
    assert len(listed) == 11
    for r, e in zip(reports, listed):
        s = r["collect"]
        assert s["transitions"] == SMALL and r["resized"] and r["sha256_matches"] is None, r
        assert r["sha256"] == sha256_file(r["hdf5"]), r["name"]
        assert e["built"]["sha256"] == r["sha256"]
        env = e["env"]
        with h5py.File(r["hdf5"]) as f:
            t = f["terminals"][:] | f["timeouts"][:]
            # maze2d's one stream keeps D4RL's unflagged tail.
            assert len(t) == SMALL and (t[-1] or env not in GYM_IDS), r["name"]
        if env in GYM_IDS:
            assert r["policy_eval"]["episodes"] == 10, r
            assert r["policy_eval"]["expert"] >= r["policy_eval"]["medium"], r
            assert_replays(GYM_IDS[env], r["hdf5"], samples=60)
        elif env == "kitchen":
            assert r["policy_eval"] is None and s["kitchen"]["reward"] == "ordered", r
            assert_kitchen_replays(r["hdf5"], samples=60)
        else:
            assert_maze_replays(pdt, r["hdf5"], tmp_path)
        check_ok(run("inspect", r["path"]))
    # The SAC policies are the shipped ones: their weights are what the files say.
    by = {r["name"]: r for r in reports}
    with h5py.File(by["pdt/halfcheetah-medium-v0"]["hdf5"]) as f:
        assert f["metadata/algorithm"][()] == b"SAC (pdt)"
        assert f["metadata/policy/fc0/weight"].shape == (256, 17)


def test_a_rebuild_is_byte_identical_and_a_cut_build_resumes(built, run, tmp_path):
    root, cache, reports, _ = built
    by = {r["name"]: r for r in reports}
    other = tmp_path / "again"
    for name in ("pdt/hopper-medium-replay-v0", "pdt/walker2d-medium-replay-v0", "pdt/maze2d-large-v0"):
        p = check_ok(run("datasets", "build", name, "--transitions", SMALL, "--dir", other,
                         "--policy-cache", cache, "--threads", "1", "--json"))
        assert json.loads(p.stdout)[0]["sha256"] == by[name]["sha256"], name
    # Built: a second build only reports it.
    p = check_ok(run("datasets", "build", "pdt/maze2d-large-v0", "--transitions", SMALL,
                     "--dir", other, "--json"))
    assert json.loads(p.stdout)[0]["sha256"] == by["pdt/maze2d-large-v0"]["sha256"]
    # Cut after collecting: the report and the converted directory are gone, the HDF5 stays.
    name = "pdt/walker2d-medium-replay-v0"
    hdf5 = other / f"{name}.hdf5"
    collected_at = hdf5.stat().st_mtime_ns
    (other / f"{name}.json").unlink()
    shutil.rmtree(other / name)
    (other / f"{name}.collected.json").write_text(json.dumps({
        "transitions": SMALL, "summary": by[name]["collect"], "policy_eval": by[name]["policy_eval"]}))
    p = check_ok(run("datasets", "build", name, "--transitions", SMALL, "--dir", other,
                     "--policy-cache", cache, "--json"))
    assert hdf5.stat().st_mtime_ns == collected_at, "the collection was not redone"
    assert json.loads(p.stdout)[0]["sha256"] == by[name]["sha256"]
    assert not (other / f"{name}.collected.json").exists()
    # Another size over a built one needs --force.
    assert_clean_error(run("datasets", "build", name, "--transitions", "1000", "--dir", other),
                       "built", "--force")


def test_registry_names_work_where_a_dataset_directory_goes(built, run, monkeypatch):
    root, _, reports, _ = built
    monkeypatch.setenv("PDT_DATASETS_DIR", str(root))
    p = check_ok(run("datasets", "path", "pdt/hopper-medium-v0"))
    assert p.stdout.strip() == str(root / "pdt" / "hopper-medium-v0")
    p = check_ok(run("inspect", "pdt/walker2d-medium-expert-v0", "--json"))
    assert json.loads(p.stdout)["n_transitions"] == SMALL
    check_ok(run("train", "dt", "--data", "pdt/hopper-medium-v0", "--trajectories", "2",
                 "--steps", "2", "--config", "configs/demo.toml", "--out", root / "dt.mpk"))


def test_registry_errors_are_one_line(run, tmp_path, monkeypatch):
    monkeypatch.setenv("PDT_DATASETS_DIR", str(tmp_path / "empty"))
    assert_clean_error(run("datasets", "build", "pdt/hopper-medium-v9"), "pdt/hopper-medium-v0")
    assert_clean_error(run("datasets", "path", "pdt/walker2d-medium-v0"),
                       "not built", "pdt datasets build pdt/walker2d-medium-v0")
    p = run("inspect", "pdt/halfcheetah-medium-v0")
    assert p.returncode != 0 and "pdt datasets build pdt/halfcheetah-medium-v0" in p.stderr, p.stderr
    assert "panicked" not in p.stderr
    # D4RL's names are D4RL's: asked of the registry, they name pdt's regeneration instead.
    for old, new in (("hopper-medium-v2", "pdt/hopper-medium-v0"),
                     ("maze2d-large-v1", "pdt/maze2d-large-v0")):
        assert_clean_error(run("datasets", "build", old), "D4RL", new)
        assert_clean_error(run("train", "dt", "--data", old, "--trajectories", "2"), "D4RL", new)


def test_no_listing_of_pdts_data_wears_a_d4rl_name(run, tmp_path):
    p = check_ok(run("datasets", "list", "--dir", tmp_path, "--json"))
    rows = json.loads(p.stdout)
    assert len(rows) == 11
    for row in rows:
        assert row["name"].startswith("pdt/") and row["name"].endswith("-v0"), row
        assert "regenerates" not in row and "-v2" not in json.dumps(row), row
    text = check_ok(run("datasets", "list", "--dir", tmp_path)).stdout
    assert "not D4RL's files" in text and "-v2" not in text


def test_sac_policies_saved_by_one_collection_are_recorded_by_another(run, tmp_path):
    """--save-policies / --policies; --transitions cuts the last episode as a time limit."""
    cache, policies = tmp_path / "cache", tmp_path / "cheetah.mpk"
    first = tmp_path / "medium.hdf5"
    check_ok(run("collect", "halfcheetah", "--behaviour", "sac", "--quality", "medium",
                 "--sac-steps", "1500", "--policy-cache", cache, "--transitions", "1500",
                 "--save-policies", policies, "-o", first))
    assert policies.stat().st_size < 1_000_000
    second = tmp_path / "medium-again.hdf5"
    p = check_ok(run("collect", "halfcheetah", "--behaviour", "sac", "--quality", "medium",
                     "--policies", policies, "--policy-cache", tmp_path / "none",
                     "--transitions", "1500", "-o", second, "--json"))
    s = json.loads(p.stdout)
    assert "sac" not in s, "no SAC run: the policies came from the file"
    assert sha256_file(first) == sha256_file(second)
    with h5py.File(second) as f:
        assert len(f["rewards"]) == 1500
        assert f["timeouts"][999] and f["timeouts"][1499] and f["timeouts"][:].sum() == 2
    assert_replays("HalfCheetah-v4", second, samples=50)
    assert_clean_error(run("collect", "hopper", "--policies", policies, "-o", tmp_path / "x.hdf5"),
                       "--behaviour sac")
    assert_clean_error(run("collect", "walker2d", "--behaviour", "sac", "--policies", policies,
                           "-o", tmp_path / "y.hdf5"), "HalfCheetah")
    bad = tmp_path / "bad.mpk"
    bad.write_bytes(b"\x93not policies")
    assert_clean_error(run("collect", "halfcheetah", "--behaviour", "sac", "--policies", bad,
                           "-o", tmp_path / "z.hdf5"), "bad.mpk", "not a pdt SAC policies file")
