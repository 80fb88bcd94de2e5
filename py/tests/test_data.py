"""pdt.convert / pdt.Dataset / pdt.export against files h5py wrote."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import pdt
from conftest import write_hopper_hdf5


def test_dataset_arrays_equal_the_h5py_source(tmp_path):
    src = write_hopper_hdf5(tmp_path / "hopper-medium-v2.hdf5")
    summary = pdt.convert(tmp_path / "hopper-medium-v2.hdf5", tmp_path / "ds")
    assert summary["env"] == "hopper"
    assert summary["n_trajectories"] == 3 and summary["n_transitions"] == sum(src["lengths"])

    ds = pdt.Dataset(tmp_path / "ds")
    assert len(ds) == 3 and ds.obs_dim == 11 and ds.act_dim == 3 and ds.env == "hopper"
    start = 0
    for i, n in enumerate(src["lengths"]):
        t = ds[i]
        rows = slice(start, start + n)
        assert len(t) == n and t.index == i
        for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
            got = getattr(t, key)
            assert got.dtype == src[key].dtype, key
            np.testing.assert_array_equal(got, src[key][rows], err_msg=key)
        assert t.observations.shape == (n, 11) and t.actions.shape == (n, 3)
        # Shards keep infos in float32 (docs/FORMAT.md).
        np.testing.assert_allclose(t.infos["qpos"], src["infos/qpos"][rows], rtol=1e-6, atol=1e-6)
        assert t.infos["qvel"].shape == (n, 6)
        rtg = np.cumsum(src["rewards"][rows].astype(np.float64)[::-1])[::-1]
        np.testing.assert_allclose(t.returns_to_go, rtg, rtol=1e-6)
        assert t.total_return == pytest.approx(rtg[0], rel=1e-6)
        start += n
    assert ds[-1].index == 2
    assert [t.index for t in ds] == [0, 1, 2]
    mean = src["observations"].astype(np.float64).mean(axis=0)
    np.testing.assert_allclose(ds.state_mean, mean, rtol=1e-5, atol=1e-6)


def test_export_writes_back_what_h5py_wrote(tmp_path):
    src = write_hopper_hdf5(tmp_path / "hopper-medium-v2.hdf5")
    pdt.convert(tmp_path / "hopper-medium-v2.hdf5", tmp_path / "ds")
    size = pdt.export(pdt.Dataset(tmp_path / "ds"), tmp_path / "back.hdf5")
    assert size == (tmp_path / "back.hdf5").stat().st_size
    with h5py.File(tmp_path / "back.hdf5", "r") as f:
        for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
            np.testing.assert_array_equal(f[key][()], src[key], err_msg=key)


def test_export_minari_writes_episodes_with_their_last_state(tmp_path):
    src = write_hopper_hdf5(tmp_path / "hopper-medium-v2.hdf5")
    pdt.convert(tmp_path / "hopper-medium-v2.hdf5", tmp_path / "no-next")
    # Minari keeps each episode's last state: without next_observations it is unknown.
    with pytest.raises(pdt.PdtError, match="next_observations"):
        pdt.export_minari(tmp_path / "no-next", tmp_path / "minari")
    with h5py.File(tmp_path / "hopper-medium-v2.hdf5", "a") as f:
        f["next_observations"] = np.roll(src["observations"], -1, axis=0)
    pdt.convert(tmp_path / "hopper-medium-v2.hdf5", tmp_path / "ds")
    written, id_ = pdt.export_minari(tmp_path / "ds", tmp_path / "minari", gym_version=5)
    assert id_ == "pdt/hopper/ds-v0" and written == tmp_path / "minari" / "pdt" / "hopper" / "ds-v0"
    meta = json.loads((written / "data" / "metadata.json").read_text())
    assert meta["dataset_id"] == id_ and '"Hopper-v5"' in meta["env_spec"]
    with h5py.File(written / "data" / "main_data.hdf5", "r") as f:
        episodes = [f[f"episode_{i}"] for i in range(meta["total_episodes"])]
        assert sum(len(e["actions"]) for e in episodes) == len(src["actions"]) == meta["total_steps"]
        for e in episodes:
            assert len(e["observations"]) == len(e["actions"]) + 1
    # And back: pdt.convert takes the Minari dataset.
    info = pdt.convert(written, tmp_path / "again")
    assert info["n_transitions"] == len(src["actions"]) and info["env"] == "hopper"
    with pytest.raises(FileExistsError, match="exists"):
        pdt.export_minari(tmp_path / "ds", tmp_path / "minari")


def test_the_shipped_pool_opens_with_its_manifest(hopper_dataset):
    ds = pdt.Dataset(hopper_dataset)
    assert len(ds) == 880 and ds.info["n_transitions"] == 126_056
    returns = [t.total_return for t in ds]
    assert max(returns) == pytest.approx(ds.info["return"]["max"], rel=1e-6)


def test_labelled_subsets_are_seeded_samples(hopper_dataset):
    ds = pdt.Dataset(hopper_dataset)
    a, b, c = ds.labelled_subset(10, seed=0), ds.labelled_subset(10, seed=0), ds.labelled_subset(10, seed=1)
    assert len(a) == 10 and a.indices == b.indices and a.indices != c.indices
    assert a.indices == sorted(a.indices) and len(set(a.indices)) == 10
    assert [t.index for t in a] == a.indices and a[0].index == a.indices[0]
    assert len(ds.labelled_subset("all")) == 880
    with pytest.raises(ValueError, match="881"):
        ds.labelled_subset(881)
    with pytest.raises(ValueError, match="'ten'"):
        ds.labelled_subset("ten")


def test_bad_input_raises_the_clis_message(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.hdf5"):
        pdt.convert(tmp_path / "missing.hdf5", tmp_path / "out", env="hopper")
    (tmp_path / "junk.hdf5").write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(pdt.PdtError, match="not an HDF5 file"):
        pdt.convert(tmp_path / "junk.hdf5", tmp_path / "out", env="hopper")
    with pytest.raises(ValueError, match="cannot tell the env"):
        pdt.convert(tmp_path / "junk.hdf5", tmp_path / "out")
    with pytest.raises(ValueError, match="unknown env"):
        pdt.convert(tmp_path / "junk.hdf5", tmp_path / "out", env="ant")

    write_hopper_hdf5(tmp_path / "hopper-x.hdf5")
    with h5py.File(tmp_path / "hopper-x.hdf5", "a") as f:
        f["observations"][3, 2] = np.nan
    with pytest.raises(pdt.PdtError, match=r"observations\[3, 2\] is NaN"):
        pdt.convert(tmp_path / "hopper-x.hdf5", tmp_path / "out")
    assert not (tmp_path / "out").exists()

    write_hopper_hdf5(tmp_path / "hopper-y.hdf5")
    pdt.convert(tmp_path / "hopper-y.hdf5", tmp_path / "ok")
    with pytest.raises(FileExistsError, match="force"):
        pdt.convert(tmp_path / "hopper-y.hdf5", tmp_path / "ok")
    pdt.convert(tmp_path / "hopper-y.hdf5", tmp_path / "ok", force=True)

    with pytest.raises(FileNotFoundError):
        pdt.Dataset(tmp_path / "nowhere")
    with pytest.raises(IndexError, match="out of range"):
        pdt.Dataset(tmp_path / "ok")[3]
    with pytest.raises(TypeError, match="path"):
        pdt.Dataset(3.5)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == [], "no temp files left"


def test_convert_relabels_kitchen_rewards_by_the_rule_asked_for(tmp_path):
    # Two demonstrations of 4 steps; the microwave (qpos 22) reaches its goal at step 2.
    obs = np.zeros((8, 60), dtype=np.float32)
    obs[2:4, 22] = obs[6:8, 22] = -0.75
    src = tmp_path / "kitchen-partial-v0.hdf5"
    with h5py.File(src, "w") as f:
        f["observations"] = obs
        f["actions"] = np.zeros((8, 9), dtype=np.float32)
        f["rewards"] = np.full(8, 9.0, dtype=np.float32)  # the file's own: replaced
        f["terminals"] = np.array([0, 0, 0, 1, 0, 0, 0, 1], dtype=bool)
        f["timeouts"] = np.zeros(8, dtype=bool)
    for rule, want in [("ordered", [0, 1, 0, 0]), ("count", [0, 1, 1, 1]), (None, [0, 1, 0, 0])]:
        out = tmp_path / f"out-{rule}"
        summary = pdt.convert(src, out, kitchen_reward=rule)
        assert summary["kitchen_reward"] == (rule or "ordered")
        first = pdt.Dataset(out)[0]
        assert first.rewards.tolist() == want, rule
    with pytest.raises(ValueError, match="ordered"):
        pdt.convert(src, tmp_path / "bad", kitchen_reward="sum")
