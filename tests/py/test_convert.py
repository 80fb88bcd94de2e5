"""End to end: D4RL-layout HDF5 -> `pdt convert` -> MCAP shards read back with the Python
`mcap` package and numpy -> `pdt inspect` -> `pdt export` -> h5py -> `pdt convert` again."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest

import fixtures as fx
from test_bad_input import assert_clean_error
from pdtlib import check_ok, describe, dtype_name, sha256_file

# --env for each good fixture (its file name names no env, so --env is what picks it)
ENVS = {
    "medium": "hopper",
    "replay": "hopper",
    "column_chunked": "hopper",
    "maze2d": "maze2d-umaze",
    "kitchen": "kitchen",
}
# D4RL's reference scores (d4rl/infos.py), checked where the env is known to have them
REFERENCE = {"hopper": (-20.272305, 3234.3)}

MAIN_FLOAT = ("observations", "actions", "rewards")


@dataclass
class Case:
    name: str
    env: str
    src: Path
    arrays: dict
    out: Path
    proc: object


@pytest.fixture(scope="module", params=list(fx.GOOD_WRITERS))
def case(request, tmp_path_factory, run) -> Case:
    name = request.param
    work = tmp_path_factory.mktemp(name)
    src = work / f"{name}.hdf5"
    arrays = fx.GOOD_WRITERS[name](src)
    out = work / "out"
    proc = run("convert", src, "-o", out, "--env", ENVS[name])
    if name == "kitchen":
        # Kitchen's rewards are relabelled at conversion, by default in the paper's order.
        lengths = [e - s for s, e, _ in fx.expected_splits(arrays)]
        arrays = {**arrays, "rewards": fx.kitchen_rewards(arrays["observations"], lengths, "ordered")}
    return Case(name, ENVS[name], src, arrays, out, proc)


@pytest.fixture(scope="module")
def shards(case, read_shards):
    check_ok(case.proc)
    return read_shards(case.out)


def _expected_returns(arrays) -> np.ndarray:
    rewards = fx.as_stored("rewards", arrays["rewards"])
    return np.array(
        [np.sum(rewards[s:e], dtype=np.float64) for s, e, _ in fx.expected_splits(arrays)]
    )


def _info_name(key: str) -> str:
    return key[len("infos/") :]


# ---------------------------------------------------------------------------------------------
# convert


def test_convert_succeeds_and_leaves_only_the_output(case):
    check_ok(case.proc)
    assert case.out.is_dir()
    assert sorted(p.name for p in case.src.parent.iterdir()) == sorted([case.src.name, "out"]), (
        "convert left something beside its output"
    )
    names = sorted(p.name for p in case.out.iterdir())
    assert "manifest.json" in names
    assert all(n == "manifest.json" or (n.startswith("shard-") and n.endswith(".mcap")) for n in names), names


def test_trajectories_split_at_terminals_or_timeouts(case, shards):
    splits = fx.expected_splits(case.arrays)
    got = [(t["T"], t["truncated"]) for t in shards.trajectories]
    assert got == [(e - s, trunc) for s, e, trunc in splits]
    assert sum(t["T"] for t in shards.trajectories) == len(case.arrays["rewards"])


def test_every_value_round_trips(case, shards):
    a = case.arrays
    obs_dim = a["observations"].shape[1]
    act_dim = a["actions"].shape[1]
    has_next = "next_observations" in a
    infos = fx.info_keys(a)
    for (s, e, trunc), t in zip(fx.expected_splits(a), shards.trajectories, strict=True):
        where = f"trajectory {t['index']} (rows {s}..{e})"
        assert (t["obs_dim"], t["act_dim"]) == (obs_dim, act_dim), where
        assert t["has_next_observations"] == has_next, where
        assert t["truncated"] == trunc, where
        for key in MAIN_FLOAT:
            np.testing.assert_array_equal(
                t[key], fx.as_stored(key, a[key][s:e]), err_msg=f"{key} of {where}"
            )
        for key in ("terminals", "timeouts"):
            np.testing.assert_array_equal(t[key], a[key][s:e], err_msg=f"{key} of {where}")
        if has_next:
            np.testing.assert_array_equal(
                t["next_observations"],
                fx.as_stored("next_observations", a["next_observations"][s:e]),
                err_msg=f"next_observations of {where}",
            )
        else:
            assert t["next_observations"] is None
        assert sorted(t["infos"]) == sorted(_info_name(k) for k in infos), where
        for key in infos:
            got = t["infos"][_info_name(key)]
            want = fx.as_stored(key, a[key][s:e])
            assert got.dtype == want.dtype, f"{key} of {where}: {got.dtype} != {want.dtype}"
            np.testing.assert_array_equal(got, want, err_msg=f"{key} of {where}")


def test_flags_of_the_last_step(case, shards):
    """Every trajectory but a trailing truncated one ends with terminals | timeouts, and no
    earlier step of it has either flag."""
    for t in shards.trajectories:
        done = t["terminals"] | t["timeouts"]
        assert not done[:-1].any(), f"trajectory {t['index']} has a flag before its last step"
        assert done[-1] != t["truncated"], f"trajectory {t['index']}: flag vs truncated bit"


def test_info_descriptors(case, shards):
    want = {
        _info_name(k): {
            "name": _info_name(k),
            "dtype": dtype_name(fx.as_stored(k, case.arrays[k]).dtype),
            "shape": list(case.arrays[k].shape[1:]),
        }
        for k in fx.info_keys(case.arrays)
    }
    first = shards.trajectories[0]["info_meta"]
    assert {d["name"]: d for d in first} == want
    for t in shards.trajectories:
        assert t["info_meta"] == first, "info descriptors differ between trajectories"
    assert shards.manifest["infos"] == first, "manifest infos != message descriptors (order too)"


def test_manifest(case, shards):
    m = shards.manifest
    a = case.arrays
    splits = fx.expected_splits(a)
    lengths = [e - s for s, e, _ in splits]
    assert m["env"] == case.env
    assert m["source_file"] == case.src.name
    assert m["source_sha256"] == sha256_file(case.src)
    assert m["obs_dim"] == a["observations"].shape[1]
    assert m["act_dim"] == a["actions"].shape[1]
    assert m["n_trajectories"] == len(splits)
    assert m["n_transitions"] == len(a["rewards"])
    assert m["truncated_trajectories"] == sum(trunc for *_, trunc in splits)
    assert m["max_trajectory_length"] == max(lengths)
    assert m["trajectory_lengths"] == lengths
    assert m["has_next_observations"] == ("next_observations" in a)
    returns = _expected_returns(a)
    np.testing.assert_allclose(
        [m["return"]["min"], m["return"]["mean"], m["return"]["max"]],
        [returns.min(), returns.mean(), returns.max()],
        rtol=1e-5,
        atol=1e-4,
    )
    obs = fx.as_stored("observations", a["observations"]).astype(np.float64)
    np.testing.assert_allclose(m["state_mean"], obs.mean(axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m["state_std"], obs.std(axis=0), rtol=1e-5, atol=1e-6)
    if case.env in REFERENCE:
        lo, hi = REFERENCE[case.env]
        assert m["reference"]["min"] == pytest.approx(lo)
        assert m["reference"]["max"] == pytest.approx(hi)
    assert sum(s["n_trajectories"] for s in m["shards"]) == len(splits)
    assert sum(s["n_transitions"] for s in m["shards"]) == len(a["rewards"])


def test_content_sha256_is_messages_then_attachment(case, shards):
    h = hashlib.sha256()
    for data in shards.messages:
        h.update(data)
    h.update(shards.attachment_bytes)
    assert shards.manifest["content_sha256"] == h.hexdigest()


def test_mcap_metadata_records(case, shards):
    m = shards.manifest
    for index, (records, entry) in enumerate(zip(shards.mcap_metadata, m["shards"], strict=True)):
        assert set(records) >= {"pdt.dataset", "pdt.shard"}, sorted(records)
        ds = records["pdt.dataset"]
        assert ds["format_version"] == "1"
        assert ds["env"] == case.env
        assert ds["source_file"] == case.src.name
        assert ds["source_sha256"] == m["source_sha256"]
        for key in ("obs_dim", "act_dim", "n_trajectories", "n_transitions"):
            assert int(ds[key]) == m[key], key
        np.testing.assert_allclose(json.loads(ds["state_mean"]), m["state_mean"], rtol=1e-6)
        np.testing.assert_allclose(json.loads(ds["state_std"]), m["state_std"], rtol=1e-6)
        if case.env in REFERENCE:
            lo, hi = REFERENCE[case.env]
            assert float(ds["ref_min"]) == pytest.approx(lo)
            assert float(ds["ref_max"]) == pytest.approx(hi)
        sh = records["pdt.shard"]
        assert int(sh["shard_index"]) == index
        assert int(sh["first_trajectory"]) == entry["first_trajectory"]
        assert int(sh["n_trajectories"]) == entry["n_trajectories"]
        assert int(sh["n_transitions"]) == entry["n_transitions"]


def _assert_metadata_equal(got: dict, arrays: dict, what: str):
    want_keys = fx.metadata_keys(arrays)
    assert sorted(got) == sorted(want_keys), f"{what}: metadata keys"
    for key in want_keys:
        want = np.asarray(arrays[key])
        value = np.asarray(got[key])
        assert value.shape == want.shape, f"{what}: {key} shape {value.shape} != {want.shape}"
        if want.dtype.kind in "SU":
            dec = np.vectorize(lambda x: x.decode() if isinstance(x, bytes) else str(x), otypes=[object])
            assert value.dtype.kind in "SUO", f"{what}: {key} is not a string ({value.dtype})"
            np.testing.assert_array_equal(dec(value), dec(want), err_msg=f"{what}: {key}")
        else:
            assert value.dtype == want.dtype, f"{what}: {key} dtype {value.dtype} != {want.dtype}"
            np.testing.assert_array_equal(value, want, err_msg=f"{what}: {key}")


def test_metadata_attachment(case, shards):
    assert shards.metadata_tree is not None
    if not fx.metadata_keys(case.arrays):
        assert shards.metadata_tree == {}
    _assert_metadata_equal(shards.metadata, case.arrays, "d4rl_metadata.msgpack")


def test_metadata_attachment_node_dtypes(case, shards):
    """Spot-check the raw msgpack nodes: string nodes say "str", scalars have shape []."""
    tree = shards.metadata_tree
    if "algorithm" in tree:
        node = tree["algorithm"]["array"]
        assert node["shape"] == [] and list(node["values"]) == ["str"]
        assert len(node["values"]["str"]) == 1
    if "policy" in tree:
        assert "group" in tree["policy"]
        assert tree["policy"]["group"]["fc0"]["group"]["weight"]["array"]["shape"] == list(
            case.arrays["metadata/policy/fc0/weight"].shape
        )


# ---------------------------------------------------------------------------------------------
# inspect


def test_inspect_json(case, run):
    check_ok(case.proc)
    proc = check_ok(run("inspect", case.out, "--json"))
    try:
        info = json.loads(proc.stdout)
    except json.JSONDecodeError as e:
        raise AssertionError(f"inspect --json did not print JSON: {e}{describe(proc)}")
    a = case.arrays
    splits = fx.expected_splits(a)
    returns = _expected_returns(a)
    assert info["env"] == case.env
    assert info["n_trajectories"] == len(splits)
    assert info["n_transitions"] == len(a["rewards"])
    assert info["obs_dim"] == a["observations"].shape[1]
    assert info["act_dim"] == a["actions"].shape[1]
    assert info["truncated_trajectories"] == sum(t for *_, t in splits)
    assert info["source_sha256"] == hashlib.sha256(case.src.read_bytes()).hexdigest()
    np.testing.assert_allclose(
        [info["return"]["min"], info["return"]["mean"], info["return"]["max"]],
        [returns.min(), returns.mean(), returns.max()],
        rtol=1e-5,
        atol=1e-4,
    )


def test_inspect_verify(case, run):
    check_ok(case.proc)
    proc = check_ok(run("inspect", case.out, "--verify", "--json"))
    info = json.loads(proc.stdout)
    manifest = json.loads((case.out / "manifest.json").read_text())
    verify = info["verify"]
    assert verify["ok"] is True
    assert verify["content_sha256"] == manifest["content_sha256"]
    assert isinstance(verify["read_s"], float) and verify["read_s"] >= 0


# ---------------------------------------------------------------------------------------------
# export and convert again


@pytest.fixture(scope="module")
def exported(case, run, tmp_path_factory):
    check_ok(case.proc)
    work = tmp_path_factory.mktemp(f"{case.name}-export")
    back = work / "back.hdf5"
    proc = run("export", case.out, "-o", back)
    return back, proc


def _datasets(f: h5py.File) -> dict[str, h5py.Dataset]:
    out = {}
    f.visititems(lambda name, obj: out.__setitem__(name, obj) if isinstance(obj, h5py.Dataset) else None)
    return out


def _is_bool_enum(ds: h5py.Dataset) -> bool:
    t = ds.id.get_type()
    if not isinstance(t, h5py.h5t.TypeEnumID):
        return False
    base = t.get_super()
    members = {t.get_member_name(i): t.get_member_value(i) for i in range(t.get_nmembers())}
    return base.get_size() == 1 and members == {b"FALSE": 0, b"TRUE": 1}


def test_export_reproduces_the_source(case, exported):
    back, proc = exported
    check_ok(proc)
    assert sorted(p.name for p in back.parent.iterdir()) == ["back.hdf5"], "export left files"
    a = case.arrays
    with h5py.File(back, "r") as f:
        ds = _datasets(f)
        assert sorted(ds) == sorted(a), "exported dataset keys differ from the source's"
        for key in fx.per_step_keys(a):
            value = ds[key][()]
            want = fx.as_stored(key, a[key])
            if key in ("terminals", "timeouts"):
                assert value.dtype == np.bool_, f"{key}: {value.dtype}"
                assert _is_bool_enum(ds[key]), f"{key} is not h5py's bool enum over int8"
            else:
                assert value.dtype == want.dtype, f"{key}: {value.dtype} != {want.dtype}"
            np.testing.assert_array_equal(value, want, err_msg=key)
        meta = {key: ds[key][()] for key in fx.metadata_keys(a)}
    _assert_metadata_equal(meta, a, "exported metadata")


def test_convert_of_export_has_the_same_content(case, shards, exported, run, read_shards):
    back, proc = exported
    check_ok(proc)
    out2 = back.parent.parent / f"{back.parent.name}-reconverted"
    check_ok(run("convert", back, "-o", out2, "--env", case.env))
    again = read_shards(out2)
    m1, m2 = shards.manifest, again.manifest
    assert m2["content_sha256"] == m1["content_sha256"]
    assert m2["source_sha256"] == sha256_file(back)
    assert m2["source_file"] == "back.hdf5"
    skip = {"source_file", "source_sha256", "shards"}
    assert {k: v for k, v in m2.items() if k not in skip} == {
        k: v for k, v in m1.items() if k not in skip
    }
    assert again.messages == shards.messages
    assert again.attachment_bytes == shards.attachment_bytes


# ---------------------------------------------------------------------------------------------
# fixture-specific facts


def test_maze2d_stream_splits_at_every_timeout(tmp_path, run, read_shards):
    src = tmp_path / "maze.hdf5"
    a = fx.write_maze2d_stream(src)
    out = tmp_path / "out"
    check_ok(run("convert", src, "-o", out, "--env", ENVS["maze2d"]))
    s = read_shards(out)
    n_timeouts = int(a["timeouts"].sum())
    assert n_timeouts >= 10
    assert len(s.trajectories) == n_timeouts + 1
    for t in s.trajectories[:-1]:
        assert t["timeouts"][-1] and not t["terminals"].any() and not t["truncated"]
        assert 50 <= t["T"] <= 150
    assert s.trajectories[-1]["truncated"] and not s.trajectories[-1]["timeouts"].any()
    assert s.manifest["truncated_trajectories"] == 1
    # the goal is constant inside each trajectory
    for t in s.trajectories:
        goal = t["infos"]["goal"]
        np.testing.assert_array_equal(goal, np.broadcast_to(goal[0], goal.shape))


def test_kitchen_has_nothing_truncated(tmp_path, run, read_shards):
    src = tmp_path / "kitchen.hdf5"
    a = fx.write_kitchen_like(src)
    out = tmp_path / "out"
    check_ok(run("convert", src, "-o", out, "--env", ENVS["kitchen"]))
    s = read_shards(out)
    assert [t["T"] for t in s.trajectories] == [212, 167, 240, 189]
    assert not any(t["truncated"] for t in s.trajectories)
    assert s.manifest["truncated_trajectories"] == 0
    assert s.manifest["infos"] == []
    assert (s.trajectories[0]["obs_dim"], s.trajectories[0]["act_dim"]) == (60, 9)
    assert a["terminals"].sum() == 4
    assert s.manifest["kitchen_reward"] == "ordered"


@pytest.mark.parametrize("rule", ["ordered", "once", "count"])
def test_kitchen_rewards_are_labelled_by_the_rule_asked_for(tmp_path, run, read_shards, rule):
    src = tmp_path / "kitchen.hdf5"
    a = fx.write_kitchen_like(src)
    out = tmp_path / "out"
    check_ok(run("convert", src, "-o", out, "--env", "kitchen", "--kitchen-reward", rule))
    s = read_shards(out)
    lengths = [t["T"] for t in s.trajectories]
    want = fx.kitchen_rewards(a["observations"], lengths, rule)
    got = np.concatenate([t["rewards"] for t in s.trajectories])
    np.testing.assert_array_equal(got, want)
    assert s.manifest["kitchen_reward"] == rule
    if rule != "count":
        # Every demonstration ends with all four done, each paid once.
        assert [float(t["rewards"].sum()) for t in s.trajectories] == [4.0] * 4
    if rule == "ordered":
        # Out of order, a task pays only when the ones before it are done: later than once.
        once = fx.kitchen_rewards(a["observations"], lengths, "once")
        assert not np.array_equal(got, once)


def test_kitchen_reward_labels_are_for_kitchen_only(tmp_path, run):
    src = tmp_path / "hopper-medium-v2.hdf5"
    fx.write_medium_like(src)
    assert_clean_error(run("convert", src, "-o", tmp_path / "o", "--kitchen-reward", "once"),
                       "kitchen data, not hopper")
    assert_clean_error(run("convert", src, "-o", tmp_path / "o", "--kitchen-reward", "sum"),
                       "ordered")


def test_replay_float64_is_stored_as_float32(tmp_path, run, read_shards):
    src = tmp_path / "replay.hdf5"
    a = fx.write_replay_like(src)
    assert a["observations"].dtype == np.float64
    # the fixture really has values float32 cannot hold exactly
    assert (a["observations"].astype(np.float32).astype(np.float64) != a["observations"]).any()
    out = tmp_path / "out"
    check_ok(run("convert", src, "-o", out, "--env", "hopper"))
    s = read_shards(out)
    np.testing.assert_array_equal(s.concat("observations"), a["observations"].astype(np.float32))
    np.testing.assert_array_equal(s.concat_info("qpos"), a["infos/qpos"].astype(np.float32))
    # the first trajectories are 1 and 2 steps long; one ends with both flags
    assert [t["T"] for t in s.trajectories[:3]] == [1, 37, 2]
    both = [t for t in s.trajectories if t["terminals"][-1] and t["timeouts"][-1]]
    assert len(both) == 1
    # metadata keeps its float64 dtype
    assert s.metadata["metadata/policy/fc0/weight"].dtype == np.float64
    np.testing.assert_array_equal(
        s.metadata["metadata/policy/fc0/weight"], a["metadata/policy/fc0/weight"]
    )


def test_several_shards(tmp_path, run, read_shards):
    """--shard-mib 1 on ~1.3 MiB of trajectories: several shards, the attachment only in shard
    0, global log_time / first_trajectory, and the same content as a one-shard conversion."""
    src = tmp_path / "big.hdf5"
    a = fx.write_medium_like(src, n_traj=20, seed=5)
    one, many = tmp_path / "one", tmp_path / "many"
    check_ok(run("convert", src, "-o", one, "--env", "hopper"))
    check_ok(run("convert", src, "-o", many, "--env", "hopper", "--shard-mib", "1"))
    s1, s = read_shards(one), read_shards(many)
    assert len(s1.manifest["shards"]) == 1
    assert len(s.manifest["shards"]) >= 2
    assert len({t["shard"] for t in s.trajectories}) == len(s.manifest["shards"])
    np.testing.assert_array_equal(s.concat("observations"), a["observations"])
    np.testing.assert_array_equal(s.concat_info("qvel"), a["infos/qvel"])
    assert s.messages == s1.messages
    assert s.manifest["content_sha256"] == s1.manifest["content_sha256"]
    _assert_metadata_equal(s.metadata, a, "multi-shard attachment")
    for records in s.mcap_metadata:
        assert records["pdt.dataset"] == s.mcap_metadata[0]["pdt.dataset"]
    check_ok(run("inspect", many, "--verify", "--json"))


# ---------------------------------------------------------------------------------------------
# the env from the file name


def test_env_guessed_from_file_name(tmp_path, run, read_shards):
    named = tmp_path / "hopper-medium-v2.hdf5"
    fx.write_medium_like(named)
    out = tmp_path / "guessed"
    check_ok(run("convert", named, "-o", out))
    s = read_shards(out)
    assert s.manifest["env"] == "hopper"
    assert s.manifest["source_file"] == "hopper-medium-v2.hdf5"
    assert s.mcap_metadata[0]["pdt.dataset"]["env"] == "hopper"
    info = json.loads(check_ok(run("inspect", out, "--json")).stdout)
    assert info["env"] == "hopper"
    # same data as an explicit --env conversion of the same arrays under another name
    plain = tmp_path / "plain" / "data.hdf5"
    plain.parent.mkdir()
    shutil.copyfile(named, plain)
    out2 = tmp_path / "explicit"
    check_ok(run("convert", plain, "-o", out2, "--env", "hopper"))
    assert read_shards(out2).manifest["content_sha256"] == s.manifest["content_sha256"]


def test_unknown_env_without_flag_fails_naming_env_flag(tmp_path, run):
    src = tmp_path / "mystery-dataset.hdf5"
    fx.write_medium_like(src)
    parent = tmp_path / "outs"
    parent.mkdir()
    out = parent / "ds"
    proc = run("convert", src, "-o", out)
    assert proc.returncode != 0, describe(proc)
    assert "--env" in proc.stderr, describe(proc)
    assert "panicked" not in proc.stderr and "Traceback" not in proc.stderr, describe(proc)
    assert not out.exists()
    assert list(parent.iterdir()) == []
