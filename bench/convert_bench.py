#!/usr/bin/env python3
"""Benchmark `pdt convert` and `pdt inspect --verify` against h5py reading the same file.

    python bench/convert_bench.py [--transitions 1000000] [--pdt target/release/pdt]
                                  [--repeats 3] [--json] [--check] [--generate-only]

1. Generates (once, cached under target/bench/) a hopper-shaped D4RL float32 file: obs 11,
   act 3, rewards, terminals/timeouts (h5py bools), next_observations, infos/qpos [6],
   infos/qvel [6], infos/action_log_probs, a small metadata tree; trajectories of up to 1000
   steps; every dataset gzip-compressed with h5py's automatic chunking, as D4RL's files are.
   The data are smooth random walks (full float32 mantissas), so gzip does about as well as
   on real D4RL data.
2. Times, interleaved, `--repeats` times each, and reports the medians:
   (a) h5py: open the file and read every dataset into numpy (`f[k][()]`);
   (b) `pdt convert IN -o OUT --env hopper` (wall time; OUT is deleted before each run,
       outside the timing);
   (c) `pdt inspect OUT --verify --json` (wall time) and the `verify.read_s` it prints
       (seconds pdt took to read the whole dataset into memory).
3. Prints a markdown table with the ratios convert / h5py-read (target <= 1.5) and
   h5py-read / pdt-read (target >= 2); with --json the JSON goes to stdout and the table to
   stderr. --check exits 1 when a target is missed.

Thread counts are left at their defaults; os.cpu_count() is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
BENCH_DIR = REPO / "target" / "bench"
GENERATOR_VERSION = 1  # bump when the generated data change, to invalidate the cache
CONVERT_TARGET = 1.5  # convert / h5py-read must be <= this
READ_TARGET = 2.0  # h5py-read / pdt-read must be >= this


def log(*args):
    print(*args, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# the input file


def _trajectory_lengths(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Lengths and end kinds (0 = terminal, 1 = timeout, 2 = none) filling exactly n rows.

    Like hopper-medium: most episodes time out at 1000 steps, about a third fall earlier; the
    last piece is whatever is left and carries no flag."""
    lengths, kinds = [], []
    total = 0
    while total < n:
        if rng.random() < 0.35:
            length, kind = int(rng.integers(20, 1000)), 0
        else:
            length, kind = 1000, 1
        if total + length >= n:
            length, kind = n - total, 2
        lengths.append(length)
        kinds.append(kind)
        total += length
    return np.array(lengths, dtype=np.int64), np.array(kinds, dtype=np.int64)


def _walk(rng, n: int, dim: int, starts_rep: np.ndarray, scale: float, level: float) -> np.ndarray:
    """Per-trajectory random walks (restarting at each trajectory) around random levels."""
    steps = rng.standard_normal((n, dim), dtype=np.float32) * np.float32(scale)
    x = np.cumsum(steps, axis=0, dtype=np.float64)
    x -= x[starts_rep]  # restart each trajectory at 0
    x += level * rng.standard_normal((1, dim))
    return x


def generate(path: Path, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    lengths, kinds = _trajectory_lengths(rng, n)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    starts_rep = np.repeat(starts, lengths)

    qpos = _walk(rng, n, 6, starts_rep, 0.01, 0.5)
    qpos[:, 1] = 1.25 + 0.1 * np.tanh(qpos[:, 1])
    qvel = _walk(rng, n, 6, starts_rep, 0.15, 1.0)
    obs = np.concatenate([qpos[:, 1:], np.clip(qvel, -10, 10)], axis=1).astype(np.float32)
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    last = ends - 1
    next_obs[last] = obs[last] + rng.normal(0, 0.01, size=(len(last), obs.shape[1])).astype(np.float32)
    actions = np.tanh(_walk(rng, n, 3, starts_rep, 0.2, 0.5)).astype(np.float32)
    rewards = (
        3.0 + np.diff(qpos[:, 0], prepend=qpos[0, 0]) / 0.008 * 0.1 - 1e-3 * (actions**2).sum(1)
    ).astype(np.float32)
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    terminals[last[kinds == 0]] = True
    timeouts[last[kinds == 1]] = True

    arrays = {
        "observations": obs,
        "actions": actions,
        "rewards": rewards,
        "terminals": terminals,
        "timeouts": timeouts,
        "next_observations": next_obs,
        "infos/qpos": qpos.astype(np.float32),
        "infos/qvel": qvel.astype(np.float32),
        "infos/action_log_probs": rng.normal(-2.0, 0.5, size=n).astype(np.float32),
    }
    tmp = path.with_name(path.name + ".partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(tmp, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value, compression="gzip")  # h5py auto chunks, level 4
        f["metadata/algorithm"] = np.bytes_(b"SAC")
        f["metadata/iteration"] = np.int64(1000)
        f["metadata/policy/fc0/weight"] = rng.normal(0, 0.3, size=(256, 11)).astype(np.float32)
        f["metadata/policy/fc0/bias"] = np.zeros(256, dtype=np.float32)
        f["metadata/policy/nonlinearity"] = "relu"
        f.attrs["pdt_bench_generator"] = GENERATOR_VERSION
        f.attrs["pdt_bench_transitions"] = n
    os.replace(tmp, path)


def ensure_input(n: int) -> Path:
    path = BENCH_DIR / f"hopper-bench-{n}.hdf5"
    if path.exists():
        try:
            with h5py.File(path, "r") as f:
                ok = (
                    f.attrs.get("pdt_bench_generator") == GENERATOR_VERSION
                    and f.attrs.get("pdt_bench_transitions") == n
                    and f["observations"].shape == (n, 11)
                )
        except OSError:
            ok = False
        if ok:
            log(f"using cached {path}")
            return path
        path.unlink()
    log(f"generating {path} ({n} transitions) ...")
    t = time.perf_counter()
    generate(path, n)
    log(f"  done in {time.perf_counter() - t:.1f} s, {path.stat().st_size / 2**20:.1f} MiB")
    return path


# ---------------------------------------------------------------------------------------------
# the measurements


def h5py_read(path: Path) -> float:
    t = time.perf_counter()
    with h5py.File(path, "r") as f:
        keys = []
        f.visititems(lambda name, obj: keys.append(name) if isinstance(obj, h5py.Dataset) else None)
        data = {k: f[k][()] for k in keys}
    elapsed = time.perf_counter() - t
    assert data["observations"].shape[1] == 11
    return elapsed


def _run(cmd: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    elapsed = time.perf_counter() - t
    if proc.returncode != 0:
        log(f"$ {' '.join(cmd)}\nexit {proc.returncode}\n{proc.stdout}{proc.stderr}")
        sys.exit(f"error: {cmd[0]} {cmd[1]} failed")
    return elapsed, proc


def pdt_convert(pdt: Path, src: Path, out: Path) -> float:
    shutil.rmtree(out, ignore_errors=True)
    elapsed, _ = _run([str(pdt), "convert", str(src), "-o", str(out), "--env", "hopper"])
    return elapsed


def pdt_inspect_verify(pdt: Path, out: Path) -> tuple[float, float, float]:
    """(wall s, verify.read_s, verify.get_ns: one random trajectory access after loading)."""
    elapsed, proc = _run([str(pdt), "inspect", str(out), "--verify", "--json"])
    try:
        info = json.loads(proc.stdout)
        read_s = float(info["verify"]["read_s"])
        get_ns = float(info["verify"]["get_ns"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        sys.exit(f"error: `pdt inspect --verify --json` printed no verify.read_s/get_ns ({e}): {proc.stdout[:500]}")
    return elapsed, read_s, get_ns


def _median(xs):
    return statistics.median(xs)


def report(results: dict) -> str:
    m = results["median_s"]
    r = results["ratios"]
    rows = [
        ("h5py: read every dataset", m["h5py_read"], results["runs"]["h5py_read"]),
        ("pdt convert", m["convert"], results["runs"]["convert"]),
        ("pdt inspect --verify (wall)", m["inspect_verify_wall"], results["runs"]["inspect_verify_wall"]),
        ("pdt read (verify.read_s)", m["pdt_read"], results["runs"]["pdt_read"]),
    ]
    lines = [
        f"{results['transitions']} transitions, {results['file_mib']:.1f} MiB gzip HDF5, "
        f"{results['repeats']} repeats, os.cpu_count() = {results['cpu_count']}",
        "",
        "| measure | median (s) | runs (s) |",
        "|---|---:|---|",
    ]
    lines += [f"| {name} | {med:.3f} | {', '.join(f'{x:.3f}' for x in runs)} |" for name, med, runs in rows]
    lines += [
        "",
        "| ratio | value | target | met |",
        "|---|---:|---|---|",
        f"| convert / h5py read | {r['convert_over_h5py_read']['value']:.2f} | <= {CONVERT_TARGET} | "
        f"{'yes' if r['convert_over_h5py_read']['met'] else 'NO'} |",
        f"| h5py read / pdt read | {r['h5py_read_over_pdt_read']['value']:.2f} | >= {READ_TARGET} | "
        f"{'yes' if r['h5py_read_over_pdt_read']['met'] else 'NO'} |",
        "",
        f"random access to one trajectory after loading (Dataset::get): {results['random_access_ns']:.0f} ns",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--transitions", type=int, default=1_000_000)
    ap.add_argument("--pdt", type=Path, default=REPO / "target" / "release" / "pdt")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    ap.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    ap.add_argument("--generate-only", action="store_true", help="only make the input file")
    args = ap.parse_args(argv)
    if args.transitions < 1000 or args.repeats < 1:
        ap.error("--transitions must be >= 1000 and --repeats >= 1")

    src = ensure_input(args.transitions)
    if args.generate_only:
        print(src)
        return 0
    pdt = args.pdt.resolve()
    if not (pdt.is_file() and os.access(pdt, os.X_OK)):
        sys.exit(f"error: no pdt binary at {pdt} (cargo build --release -p pdt-cli, or pass --pdt)")

    out = BENCH_DIR / f"out-{args.transitions}"
    src.read_bytes()  # warm the page cache so neither side pays for the disk
    log(f"cpu_count={os.cpu_count()}  pdt={pdt}")
    runs = {"h5py_read": [], "convert": [], "inspect_verify_wall": [], "pdt_read": []}
    get_ns = []
    for i in range(args.repeats):
        runs["h5py_read"].append(h5py_read(src))
        runs["convert"].append(pdt_convert(pdt, src, out))
        wall, read_s, ns = pdt_inspect_verify(pdt, out)
        runs["inspect_verify_wall"].append(wall)
        runs["pdt_read"].append(read_s)
        get_ns.append(ns)
        log(f"repeat {i + 1}/{args.repeats}: " + ", ".join(f"{k}={v[-1]:.3f}s" for k, v in runs.items()))

    med = {k: _median(v) for k, v in runs.items()}
    conv = med["convert"] / med["h5py_read"]
    read = med["h5py_read"] / med["pdt_read"] if med["pdt_read"] > 0 else float("inf")
    results = {
        "transitions": args.transitions,
        "file": str(src),
        "file_mib": src.stat().st_size / 2**20,
        "dataset_mib": sum(p.stat().st_size for p in out.iterdir()) / 2**20,
        "repeats": args.repeats,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "h5py": h5py.__version__,
        "libhdf5": h5py.version.hdf5_version,
        "pdt": str(pdt),
        "median_s": med,
        "runs": runs,
        "random_access_ns": _median(get_ns),
        "ratios": {
            "convert_over_h5py_read": {"value": conv, "target_max": CONVERT_TARGET, "met": conv <= CONVERT_TARGET},
            "h5py_read_over_pdt_read": {"value": read, "target_min": READ_TARGET, "met": read >= READ_TARGET},
        },
    }
    table = report(results)
    if args.json:
        log(table)
        print(json.dumps(results, indent=2))
    else:
        print(table)
    met = all(r["met"] for r in results["ratios"].values())
    return 1 if (args.check and not met) else 0


if __name__ == "__main__":
    sys.exit(main())
