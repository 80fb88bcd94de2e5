"""Scale: a 10M-transition D4RL-layout file, written here by h5py in chunks, converts in under
2 GiB, and opening the result (to verify it, or to pre-train on it) holds what its manifest's
memory plan says and a few shards, never a second copy.

``SCALE_TRANSITIONS`` sets the size (10M unless told otherwise); the peak resident memory of
each pdt process is read from ``wait4``, so only that process is measured.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

OBS, ACT, LEN = 11, 3, 1000  # hopper's dims, trajectories of 1000 steps
GIB = 1 << 30
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "demo.toml"


def write_big_d4rl(path: Path, n: int) -> None:
    """The D4RL layout (SPEC.md §4) with next_observations, a million rows at a time, so the
    test itself never holds the file's columns."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        obs = f.create_dataset("observations", (n, OBS), dtype="f4", chunks=(65536, OBS))
        nxt = f.create_dataset("next_observations", (n, OBS), dtype="f4", chunks=(65536, OBS))
        act = f.create_dataset("actions", (n, ACT), dtype="f4", chunks=(65536, ACT))
        rew = f.create_dataset("rewards", (n,), dtype="f4", chunks=(65536,))
        term = f.create_dataset("terminals", (n,), dtype="bool", chunks=(65536,))
        tout = f.create_dataset("timeouts", (n,), dtype="bool", chunks=(65536,))
        step = 1_000_000
        for a in range(0, n, step):
            b = min(n, a + step)
            o = rng.standard_normal((b - a + 1, OBS), dtype=np.float32)
            obs[a:b] = o[:-1]
            nxt[a:b] = o[1:]
            act[a:b] = rng.uniform(-1, 1, (b - a, ACT)).astype(np.float32)
            rew[a:b] = rng.uniform(0, 3, b - a).astype(np.float32)
            t = np.arange(a, b)
            term[a:b] = False
            tout[a:b] = (t % LEN) == LEN - 1


def run_measured(cmd: list[str]) -> tuple[int, bytes]:
    """Runs `cmd` to completion; returns its own peak resident bytes (wait4's ru_maxrss, KiB
    on Linux) and its stdout. A failure shows its stderr."""
    with open(os.devnull, "rb") as null_in:
        out_r, out_w = os.pipe()
        pid = os.posix_spawn(cmd[0], cmd, dict(os.environ),
                             file_actions=[(os.POSIX_SPAWN_DUP2, out_w, 1),
                                           (os.POSIX_SPAWN_DUP2, null_in.fileno(), 0)])
    os.close(out_w)
    chunks = []
    with os.fdopen(out_r, "rb") as r:
        while block := r.read(1 << 16):
            chunks.append(block)
    _, status, usage = os.wait4(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, f"{cmd} failed ({status})"
    return usage.ru_maxrss * 1024, b"".join(chunks)


def test_ten_million_transitions_convert_in_under_two_gib_and_open_as_planned(pdt, tmp_path):
    n = int(os.environ.get("SCALE_TRANSITIONS", "10000000"))
    src = tmp_path / "hopper-big-v2.hdf5"
    write_big_d4rl(src, n)
    out = tmp_path / "big"

    convert_rss, _ = run_measured([str(pdt), "convert", str(src), "-o", str(out), "--json"])
    assert convert_rss < 2 * GIB, f"convert of {n} transitions peaked at {convert_rss / GIB:.2f} GiB"

    inspect_rss, stdout = run_measured([str(pdt), "inspect", str(out), "--verify", "--json"])
    info = json.loads(stdout)
    assert info["verify"]["ok"] and info["n_transitions"] == n
    plan = info["memory"]
    floats = n * (2 * OBS + ACT + 1) * 4
    assert plan["dataset"] == floats + 2 * n, plan
    assert plan["reward_free"] == n * (OBS + ACT) * 4 + 2 * n, plan
    # Opening holds the plan and a few shards being decoded (up to about 300 MiB each, with the
    # allocator's caches); nothing holds a second copy of the columns.
    slack = 768 * (1 << 20)
    assert inspect_rss < plan["dataset"] + slack, (
        f"inspect --verify peaked at {inspect_rss / GIB:.2f} GiB for a plan of {plan['dataset'] / GIB:.2f} GiB")
    pretrain_rss, _ = run_measured([str(pdt), "pretrain", "--data", str(out), "--steps", "5",
                                    "--config", str(CONFIG), "--out", str(tmp_path / "pre.mpk"), "--json"])
    assert pretrain_rss < plan["reward_free"] + slack, (
        f"pretrain peaked at {pretrain_rss / GIB:.2f} GiB for a plan of {plan['reward_free'] / GIB:.2f} GiB")
    report = os.environ.get("FAULTS_REPORT")
    if report:
        with open(report, "a") as f:
            f.write(json.dumps({"scale": n, "convert_peak_rss": convert_rss,
                                "open_peak_rss": inspect_rss, "pretrain_peak_rss": pretrain_rss,
                                "plan": plan}) + "\n")
