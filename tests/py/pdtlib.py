"""Helpers for the end-to-end tests (the fixtures themselves are in conftest.py).

* ``run_pdt(binary, *args) -> subprocess.CompletedProcess`` with text stdout/stderr.
* ``read_shards(dir) -> Shards``: reads ``manifest.json`` and every shard with the Python
  ``mcap`` package and decodes every ``pdt.trajectory.v1`` message with numpy, exactly as
  docs/FORMAT.md describes, checking the format's structural rules on the way.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

REPO = Path(__file__).resolve().parents[2]
DEFAULT_PDT = REPO / "target" / "debug" / "pdt"
RUN_TIMEOUT_S = 300
# docs/FORMAT.md: "Shard 0 carries one attachment, d4rl_metadata.msgpack" -- read as: always,
# an empty map when the source has no metadata/ group. Set to False if the format instead says
# "no attachment when there is no metadata" (then the tree reads as {} and hashes as b"").
METADATA_ATTACHMENT_WHEN_EMPTY = False

# dtype code -> (name used in manifest.json / msgpack, numpy little-endian dtype)
DTYPE_CODES = {
    0: ("f32", "<f4"),
    1: ("f64", "<f8"),
    2: ("i8", "i1"),
    3: ("i16", "<i2"),
    4: ("i32", "<i4"),
    5: ("i64", "<i8"),
    6: ("u8", "u1"),
    7: ("u16", "<u2"),
    8: ("u32", "<u4"),
    9: ("u64", "<u8"),
    10: ("bool", "u1"),
}
DTYPE_NAMES = {name: np.dtype(np_dtype) for name, np_dtype in DTYPE_CODES.values()}
DTYPE_NAMES["bool"] = np.dtype(bool)


def dtype_name(dtype) -> str:
    """numpy dtype -> the format's dtype name (f32, i64, bool, ...)."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return "bool"
    return {"f": "f", "i": "i", "u": "u"}[dtype.kind] + str(dtype.itemsize * 8)


# ---------------------------------------------------------------------------------------------
# running the binary


def pdt_path() -> Path:
    return Path(os.environ.get("PDT_BIN", str(DEFAULT_PDT)))


def run_pdt(
    binary, *args, timeout: float = RUN_TIMEOUT_S, env: dict | None = None
) -> subprocess.CompletedProcess:
    """`env`: variables set for this run on top of the environment."""
    return subprocess.run(
        [str(binary), *[str(a) for a in args]],
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
        env={**os.environ, **(env or {}), "NO_COLOR": "1", "RUST_BACKTRACE": "0"},
    )


def describe(proc: subprocess.CompletedProcess) -> str:
    """For assertion messages."""
    return (
        f"\n$ {' '.join(map(str, proc.args))}\nexit {proc.returncode}\n"
        f"--- stdout ---\n{proc.stdout}\n--- stderr ---\n{proc.stderr}"
    )


def check_ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, describe(proc)
    assert "panicked" not in proc.stderr, describe(proc)
    return proc


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# decoding a trajectory message (docs/FORMAT.md, "A trajectory message")


def _align8(n: int) -> int:
    return (n + 7) & ~7


def decode_trajectory(data: bytes) -> dict:
    """Decode one ``pdt.trajectory.v1`` message; asserts every layout rule of the format."""
    assert len(data) >= 28, f"message of {len(data)} bytes is shorter than the header"
    assert data[:4] == b"PDT1", f"bad magic {data[:4]!r}"
    header_len, T, obs_dim, act_dim, flags, n_infos = struct.unpack_from("<6I", data, 4)
    assert header_len % 8 == 0, f"header_len {header_len} is not a multiple of 8"
    assert flags & ~0b11 == 0, f"unknown flag bits in {flags:#x}"
    off = 28
    descriptors = []
    for _ in range(n_infos):
        (name_len,) = struct.unpack_from("<I", data, off)
        off += 4
        name = data[off : off + name_len].decode("utf-8")
        off += name_len
        code, ndim = data[off], data[off + 1]
        off += 2
        dims = tuple(struct.unpack_from(f"<{ndim}I", data, off))
        off += 4 * ndim
        assert code in DTYPE_CODES, f"info {name!r}: unknown dtype code {code}"
        descriptors.append((name, code, dims))
    assert off <= header_len, f"descriptors run to {off}, past header_len {header_len}"
    assert header_len == _align8(off), f"header_len {header_len} != align8({off})"
    assert data[off:header_len] == bytes(header_len - off), "non-zero header padding"

    pos = header_len

    def column(np_dtype: str, count: int, shape: tuple) -> np.ndarray:
        nonlocal pos
        assert pos % 8 == 0
        nbytes = count * np.dtype(np_dtype).itemsize
        end = pos + nbytes
        assert end <= len(data), f"column runs past the message ({end} > {len(data)})"
        arr = np.frombuffer(data, dtype=np_dtype, count=count, offset=pos).reshape(shape)
        padded = _align8(end)
        assert data[end:padded] == bytes(padded - end), f"non-zero column padding at {end}"
        pos = padded
        return arr

    def flag_column(name: str) -> np.ndarray:
        raw = column("u1", T, (T,))
        assert np.isin(raw, (0, 1)).all(), f"{name} holds bytes other than 0/1"
        return raw.astype(bool)

    traj = {
        "T": T,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "flags": flags,
        "has_next_observations": bool(flags & 1),
        "truncated": bool(flags & 2),
    }
    traj["observations"] = column("<f4", T * obs_dim, (T, obs_dim))
    traj["actions"] = column("<f4", T * act_dim, (T, act_dim))
    traj["rewards"] = column("<f4", T, (T,))
    traj["terminals"] = flag_column("terminals")
    traj["timeouts"] = flag_column("timeouts")
    traj["next_observations"] = (
        column("<f4", T * obs_dim, (T, obs_dim)) if flags & 1 else None
    )
    infos = {}
    info_meta = []
    for name, code, dims in descriptors:
        dname, np_dtype = DTYPE_CODES[code]
        count = T * int(np.prod(dims, dtype=np.int64))
        arr = column(np_dtype, count, (T, *dims))
        if dname == "bool":
            assert np.isin(arr, (0, 1)).all(), f"bool info {name} holds bytes other than 0/1"
            arr = arr.astype(bool)
        assert name not in infos, f"info {name!r} twice"
        infos[name] = arr
        info_meta.append({"name": name, "dtype": dname, "shape": list(dims)})
    traj["infos"] = infos
    traj["info_meta"] = info_meta
    assert pos == len(data), f"message is {len(data)} bytes, columns end at {pos}"
    return traj


# ---------------------------------------------------------------------------------------------
# the metadata tree (docs/FORMAT.md, "Metadata tree")


def _msgpack():
    try:
        import msgpack
    except ImportError:
        pytest.fail(
            "the Python package `msgpack` is needed to decode d4rl_metadata.msgpack: "
            "add it to the test environment (pip install msgpack)",
            pytrace=False,
        )
    return msgpack


def flatten_metadata_tree(tree: dict, prefix: str = "metadata/") -> dict[str, np.ndarray]:
    """{"name": {"group": {...}} | {"array": {shape, values: {dtype: data}}}} -> {"metadata/a/b": array}.

    Strings come back as numpy ``str`` arrays (a scalar string as a 0-d array)."""
    out = {}
    assert isinstance(tree, dict), f"metadata node at {prefix!r} is not a map"
    for name, node in tree.items():
        assert isinstance(name, str), f"non-string key {name!r} under {prefix!r}"
        key = prefix + name
        assert isinstance(node, dict) and len(node) == 1, f"{key}: bad node {node!r:.200}"
        (kind, body), = node.items()
        if kind == "group":
            out.update(flatten_metadata_tree(body, key + "/"))
        elif kind == "array":
            assert set(body) == {"shape", "values"}, f"{key}: array keys {set(body)}"
            shape = tuple(body["shape"])
            assert isinstance(body["values"], dict) and len(body["values"]) == 1, f"{key}: values"
            (dtype, data), = body["values"].items()
            assert isinstance(data, list), f"{key}: data is not a list"
            assert len(data) == int(np.prod(shape, dtype=np.int64)), f"{key}: data/shape mismatch"
            if dtype == "str":
                assert all(isinstance(s, str) for s in data), f"{key}: non-str in str data"
                out[key] = np.array(data, dtype=str).reshape(shape)
            else:
                assert dtype in DTYPE_NAMES, f"{key}: unknown dtype {dtype!r}"
                out[key] = np.array(data, dtype=DTYPE_NAMES[dtype]).reshape(shape)
        else:
            raise AssertionError(f"{key}: node kind {kind!r} is neither group nor array")
    return out


# ---------------------------------------------------------------------------------------------
# reading a converted dataset directory


@dataclass
class Shards:
    manifest: dict
    trajectories: list[dict]  # one decoded dict per trajectory, in global order
    messages: list[bytes]  # raw message data, same order
    metadata_tree: dict  # the decoded msgpack map
    metadata: dict[str, np.ndarray]  # the same, flattened to {"metadata/...": array}
    attachment_bytes: bytes  # the attachment's data, as hashed into content_sha256
    mcap_metadata: list[dict[str, dict[str, str]]] = field(default_factory=list)  # per shard

    def concat(self, key: str) -> np.ndarray:
        return np.concatenate([t[key] for t in self.trajectories])

    def concat_info(self, name: str) -> np.ndarray:
        return np.concatenate([t["infos"][name] for t in self.trajectories])


def _read_one_shard(path: Path) -> dict:
    """Both a linear, CRC-validating pass over every record and an indexed pass."""
    # linear pass, chunk by chunk
    records = []
    chunks = []
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if type(record).__name__ == "Chunk":
                chunks.append(record)
                records.extend(breakup_chunk(record, validate_crc=True))
            else:
                records.append(record)
    assert chunks, f"{path.name}: no chunks"
    for chunk in chunks:
        assert chunk.compression == "zstd", f"{path.name}: chunk compression {chunk.compression!r}"
        assert chunk.uncompressed_crc != 0, f"{path.name}: chunk without CRC"
    data_end = [i for i, r in enumerate(records) if isinstance(r, DataEnd)]
    assert len(data_end) == 1, f"{path.name}: {len(data_end)} DataEnd records"
    data_section = records[: data_end[0]]
    assert records[data_end[0]].data_section_crc != 0, f"{path.name}: no data section CRC"

    kinds = [type(r) for r in data_section]
    first_channel = kinds.index(Channel) if Channel in kinds else len(kinds)
    meta_pos = [i for i, k in enumerate(kinds) if k is Metadata]
    assert meta_pos, f"{path.name}: no metadata records"
    assert max(meta_pos) < first_channel, f"{path.name}: metadata after the first channel"

    channels = [r for r in data_section if isinstance(r, Channel)]
    schemas = {r.id: r for r in data_section if isinstance(r, Schema)}
    assert len(channels) == 1, f"{path.name}: {len(channels)} channels"
    channel = channels[0]
    assert channel.topic == "/trajectory"
    assert channel.message_encoding == "pdt.trajectory.v1"
    schema = schemas[channel.schema_id]
    assert schema.name == "pdt.trajectory.v1"
    assert len(schema.data) > 0, "empty schema data"
    linear_messages = [r for r in data_section if isinstance(r, Message)]
    assert all(m.channel_id == channel.id for m in linear_messages)
    linear_attachments = [r for r in data_section if isinstance(r, Attachment)]
    linear_metadata = {r.name: dict(r.metadata) for r in data_section if isinstance(r, Metadata)}

    # indexed pass (what a seeking reader does)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None, f"{path.name}: no summary section"
        assert summary.chunk_indexes, f"{path.name}: no chunk indexes"
        indexed = [m for _, _, m in reader.iter_messages(topics=["/trajectory"])]
        attachments = list(reader.iter_attachments())
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert [m.data for m in indexed] == [m.data for m in linear_messages], (
        f"{path.name}: indexed and linear reads disagree"
    )
    assert [(a.name, a.data) for a in attachments] == [
        (a.name, a.data) for a in linear_attachments
    ]
    assert metadata == linear_metadata
    return {"messages": linear_messages, "attachments": attachments, "metadata": metadata}


def read_shards(directory) -> Shards:
    directory = Path(directory)
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest.get("format") == "pdt-dataset", manifest.get("format")
    assert manifest.get("format_version") == 1
    shard_files = sorted(p.name for p in directory.glob("shard-*.mcap"))
    assert shard_files == [s["file"] for s in manifest["shards"]], (
        "manifest shards do not match the shard files on disk",
        shard_files,
        manifest["shards"],
    )
    trajectories, messages, per_shard_meta = [], [], []
    attachment = None
    for shard_index, entry in enumerate(manifest["shards"]):
        assert entry["file"] == f"shard-{shard_index:05d}.mcap"
        path = directory / entry["file"]
        assert entry["bytes"] == path.stat().st_size, f"{entry['file']}: bytes"
        shard = _read_one_shard(path)
        assert entry["first_trajectory"] == len(trajectories), f"{entry['file']}: first_trajectory"
        assert entry["n_trajectories"] == len(shard["messages"]), f"{entry['file']}: n_traj"
        names = [a.name for a in shard["attachments"]]
        if shard_index == 0 and (names or METADATA_ATTACHMENT_WHEN_EMPTY):
            assert names == ["d4rl_metadata.msgpack"], names
            assert shard["attachments"][0].media_type == "application/msgpack"
            attachment = shard["attachments"][0].data
        else:
            assert names == [], f"{entry['file']}: attachments {names}"
        n_transitions = 0
        for seq, msg in enumerate(shard["messages"]):
            index = len(trajectories)
            assert msg.log_time == index, f"message {index}: log_time {msg.log_time}"
            assert msg.publish_time == index, f"message {index}: publish_time {msg.publish_time}"
            assert msg.sequence == seq, f"message {index}: sequence {msg.sequence}"
            traj = decode_trajectory(msg.data)
            traj.update(index=index, shard=shard_index, sequence=seq)
            trajectories.append(traj)
            messages.append(msg.data)
            n_transitions += traj["T"]
        assert entry["n_transitions"] == n_transitions, f"{entry['file']}: n_transitions"
        per_shard_meta.append(shard["metadata"])

    if attachment is None:  # only when METADATA_ATTACHMENT_WHEN_EMPTY is False
        tree, flat, attachment = {}, {}, b""
    else:
        tree = _msgpack().unpackb(attachment, raw=False)
        flat = flatten_metadata_tree(tree)
    return Shards(
        manifest=manifest,
        trajectories=trajectories,
        messages=messages,
        metadata_tree=tree,
        metadata=flat,
        attachment_bytes=attachment,
        mcap_metadata=per_shard_meta,
    )
