"""Bad inputs and existing outputs: `pdt` must fail with one clean `error:` line naming the
problem, and leave nothing behind (no output directory, no temp directory beside it)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from mcap.reader import make_reader

import fixtures as fx
from pdtlib import check_ok, describe

TRACEBACK_MARKERS = ("panicked", "Traceback", "RUST_BACKTRACE", "stack backtrace", "thread 'main'")


def assert_clean_error(proc, *needles: str) -> str:
    """Non-zero exit; stderr is ONE non-empty line starting with `error:` that contains every
    needle; nothing that looks like a panic or a traceback."""
    assert proc.returncode > 0, f"expected a failure exit code{describe(proc)}"
    for marker in TRACEBACK_MARKERS:
        assert marker not in proc.stderr, f"{marker!r} in stderr{describe(proc)}"
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, f"stderr is {len(lines)} lines, not one{describe(proc)}"
    line = lines[0]
    assert line.startswith("error:"), f"stderr does not start with 'error:'{describe(proc)}"
    assert line[len("error:") :].strip(), f"empty error message{describe(proc)}"
    for needle in needles:
        assert needle in line, f"{needle!r} not in the error line{describe(proc)}"
    return line


def _dirs(tmp_path: Path) -> tuple[Path, Path, Path]:
    """(input dir, empty parent of the output, output path that does not exist yet)."""
    src_dir = tmp_path / "in"
    parent = tmp_path / "outs"
    src_dir.mkdir()
    parent.mkdir()
    return src_dir, parent, parent / "ds"


def _case_missing_actions(d: Path):
    p = d / "missing-actions.hdf5"
    fx.write_missing_actions(p)
    return p, ["actions"]


def _case_length_mismatch(d: Path):
    p = d / "short-rewards.hdf5"
    fx.write_length_mismatch(p)
    return p, ["rewards", "observations"]


def _case_nan_observations(d: Path):
    p = d / "nan-obs.hdf5"
    row, col = fx.write_nan_observations(p)
    return p, [f"observations[{row}, {col}]"]


def _case_inf_rewards(d: Path):
    p = d / "inf-rewards.hdf5"
    idx = fx.write_inf_rewards(p)
    return p, [f"rewards[{idx}]"]


def _case_nan_infos_qpos(d: Path):
    p = d / "nan-qpos.hdf5"
    row, col = fx.write_nan_infos_qpos(p)
    return p, [f"infos/qpos[{row}, {col}]"]


def _case_obs_1d(d: Path):
    p = d / "obs-1d.hdf5"
    fx.write_obs_1d(p)
    return p, ["observations"]


def _case_truncated(d: Path):
    p = d / "cut-short.hdf5"
    fx.write_truncated(p)
    return p, ["cut-short.hdf5"]


def _case_not_hdf5(d: Path):
    p = d / "plain-text.hdf5"
    fx.write_not_hdf5(p)
    return p, ["plain-text.hdf5"]


def _case_missing_file(d: Path):
    p = d / "no-such-file.hdf5"
    return p, [str(p)]


BAD_CASES = {
    "missing_actions": _case_missing_actions,
    "length_mismatch": _case_length_mismatch,
    "nan_observations": _case_nan_observations,
    "inf_rewards": _case_inf_rewards,
    "nan_infos_qpos": _case_nan_infos_qpos,
    "obs_1d": _case_obs_1d,
    "truncated": _case_truncated,
    "not_hdf5": _case_not_hdf5,
    "missing_file": _case_missing_file,
}


@pytest.mark.parametrize("name", list(BAD_CASES))
def test_bad_input_fails_cleanly(name, tmp_path, run):
    src_dir, parent, out = _dirs(tmp_path)
    src, needles = BAD_CASES[name](src_dir)
    before = sorted(p.name for p in src_dir.iterdir())
    proc = run("convert", src, "-o", out, "--env", "hopper")
    assert_clean_error(proc, *needles)
    assert not out.exists(), "the output directory exists after a failed convert"
    assert list(parent.iterdir()) == [], "a failed convert left files beside the output"
    assert sorted(p.name for p in src_dir.iterdir()) == before, "files appeared beside the input"


def test_the_bad_fixtures_are_really_bad(tmp_path):
    """Guards the fixtures themselves (so a pass above means pdt caught the problem)."""
    d = tmp_path
    fx.write_truncated(d / "t.hdf5")
    with pytest.raises(OSError, match="truncated"):
        h5py.File(d / "t.hdf5", "r")
    fx.write_not_hdf5(d / "n.hdf5")
    with pytest.raises(OSError, match="signature"):
        h5py.File(d / "n.hdf5", "r")
    row, col = fx.write_nan_observations(d / "nan.hdf5")
    with h5py.File(d / "nan.hdf5", "r") as f:
        assert tuple(np.argwhere(np.isnan(f["observations"][()]))[0]) == (row, col)
    idx = fx.write_inf_rewards(d / "inf.hdf5")
    with h5py.File(d / "inf.hdf5", "r") as f:
        r = f["rewards"][()]
        assert np.flatnonzero(~np.isfinite(r))[0] == idx and np.isposinf(r[idx])
    row, col = fx.write_nan_infos_qpos(d / "q.hdf5")
    with h5py.File(d / "q.hdf5", "r") as f:
        assert tuple(np.argwhere(np.isnan(f["infos/qpos"][()]))[0]) == (row, col)
        assert np.isfinite(f["observations"][()]).all()


# ---------------------------------------------------------------------------------------------
# existing outputs


def _sentinel_dir(path: Path) -> Path:
    path.mkdir()
    (path / "keep.txt").write_text("do not delete me\n")
    return path


def test_convert_onto_existing_dir_needs_force(tmp_path, run):
    src_dir, parent, out = _dirs(tmp_path)
    src = src_dir / "medium.hdf5"
    fx.write_medium_like(src)
    _sentinel_dir(out)
    proc = run("convert", src, "-o", out, "--env", "hopper")
    assert_clean_error(proc, "--force")
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert (out / "keep.txt").read_text() == "do not delete me\n"
    assert [p.name for p in parent.iterdir()] == ["ds"]


def test_convert_force_replaces_existing_dir(tmp_path, run, read_shards):
    src_dir, parent, out = _dirs(tmp_path)
    src = src_dir / "medium.hdf5"
    arrays = fx.write_medium_like(src)
    _sentinel_dir(out)
    check_ok(run("convert", src, "-o", out, "--env", "hopper", "--force"))
    assert not (out / "keep.txt").exists()
    assert [p.name for p in parent.iterdir()] == ["ds"]
    s = read_shards(out)
    np.testing.assert_array_equal(s.concat("observations"), arrays["observations"])


def test_failed_convert_with_force_keeps_existing_dir(tmp_path, run):
    """--force replaces the old output only once the new one is complete."""
    src_dir, parent, out = _dirs(tmp_path)
    src = src_dir / "nan-obs.hdf5"
    row, col = fx.write_nan_observations(src)
    _sentinel_dir(out)
    proc = run("convert", src, "-o", out, "--env", "hopper", "--force")
    assert_clean_error(proc, f"observations[{row}, {col}]")
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert [p.name for p in parent.iterdir()] == ["ds"]


@pytest.fixture()
def dataset(tmp_path, run):
    src = tmp_path / "medium.hdf5"
    arrays = fx.write_medium_like(src, n_traj=3)
    out = tmp_path / "ds"
    check_ok(run("convert", src, "-o", out, "--env", "hopper"))
    return out, arrays


def test_export_onto_existing_file_needs_force(tmp_path, run, dataset):
    out, arrays = dataset
    exp = tmp_path / "exp"
    exp.mkdir()
    back = exp / "back.hdf5"
    back.write_text("sentinel\n")
    proc = run("export", out, "-o", back)
    assert_clean_error(proc, "--force")
    assert back.read_text() == "sentinel\n"
    assert [p.name for p in exp.iterdir()] == ["back.hdf5"]

    check_ok(run("export", out, "-o", back, "--force"))
    assert [p.name for p in exp.iterdir()] == ["back.hdf5"]
    with h5py.File(back, "r") as f:
        np.testing.assert_array_equal(f["observations"][()], arrays["observations"])
        np.testing.assert_array_equal(f["terminals"][()], arrays["terminals"])


def test_export_to_new_file_leaves_no_temp(tmp_path, run, dataset):
    out, _ = dataset
    exp = tmp_path / "exp"
    exp.mkdir()
    check_ok(run("export", out, "-o", exp / "new.hdf5"))
    assert [p.name for p in exp.iterdir()] == ["new.hdf5"]


@pytest.mark.parametrize("command", ["inspect", "export"])
def test_missing_dataset_dir(tmp_path, run, command):
    missing = tmp_path / "no-such-dataset"
    args = [command, missing] + (["-o", tmp_path / "x.hdf5"] if command == "export" else [])
    proc = run(*args)
    assert_clean_error(proc, str(missing))
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "files appeared after a failure"


# ---------------------------------------------------------------------------------------------
# inspect --verify catches damage


def test_verify_detects_a_corrupted_chunk(tmp_path, run, dataset):
    out, _ = dataset
    shard = out / "shard-00000.mcap"
    with open(shard, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(shard.read_bytes())
    # a byte in the middle of the chunk record, well inside its compressed records
    pos = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[pos] ^= 0xFF
    shard.write_bytes(bytes(data))
    proc = run("inspect", out, "--verify", "--json")
    assert_clean_error(proc)


def test_verify_detects_a_wrong_content_hash(tmp_path, run, dataset):
    out, _ = dataset
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["content_sha256"] = "0" * 64
    manifest_path.write_text(json.dumps(manifest, indent=2))
    proc = run("inspect", out, "--verify")
    assert_clean_error(proc)
