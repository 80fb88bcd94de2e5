#!/usr/bin/env python3
"""Benchmark `pdt train cql`'s update speed against the same update in eager PyTorch
(bench/torch_cql.py).

    python bench/cql_bench.py [--pdt target/release/pdt] [--steps 40] [--repeats 3]
                              [--threads 1,2] [--transitions 50000] [--json]

Uses the hopper-shaped dataset of bench/train_bench.py (cached under target/bench/). For each
repeat and thread count (interleaved; which side goes first alternates between repeats) it runs
    pdt train cql --data DIR --trajectories all --steps S --out TMP/x.mpk --force --threads N --json
and reads `steps_per_s` (1 / median update time after min(S // 10, 10) updates), then
    python bench/torch_cql.py --threads N --steps S --json
with OMP_NUM_THREADS=N, timed by the same rule. Prints a markdown table of the medians:
threads, pdt updates/s, torch updates/s, pdt/torch (the issue's bar: >= 1.5 at 1 and 2 threads).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

import train_bench as tb  # noqa: E402  (dataset cache, process helpers, torch facts)

TORCH_CQL = HERE / "torch_cql.py"


def run_pdt(pdt: Path, data: Path, steps: int, threads: int, tmp: Path) -> dict:
    cmd = [str(pdt), "train", "cql", "--data", str(data), "--trajectories", "all", "--steps", str(steps),
           "--out", str(tmp / "x.mpk"), "--force", "--threads", str(threads), "--json"]
    return tb._json(tb._run(cmd, tb.thread_env(threads)), "pdt train cql --json")


def run_torch(steps: int, threads: int) -> dict:
    cmd = [sys.executable, str(TORCH_CQL), "--threads", str(threads), "--steps", str(steps), "--json"]
    return tb._json(tb._run(cmd, tb.thread_env(threads)), "torch_cql.py --json")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pdt", type=Path, default=REPO / "target" / "release" / "pdt")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--transitions", type=int, default=50_000)
    ap.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    args = ap.parse_args(argv)
    threads = [int(x) for x in args.threads.split(",") if x.strip()]
    if args.steps < 2 or args.repeats < 1 or not threads or min(threads) < 1:
        ap.error("--steps must be >= 2, --repeats >= 1, --threads positive integers")
    pdt = args.pdt.resolve()
    if not (pdt.is_file() and os.access(pdt, os.X_OK)):
        sys.exit(f"error: no pdt binary at {pdt} (cargo build --release -p pdt-cli, or pass --pdt)")

    data = tb.ensure_dataset(pdt, args.transitions)
    tinfo = tb.torch_info()
    before = tb.cpu_sample()
    runs = {n: {"pdt": [], "torch": [], "pdt_json": [], "torch_json": []} for n in threads}
    with tempfile.TemporaryDirectory(prefix="pdt-cql-bench-") as tmp:
        for rep in range(args.repeats):
            for n in threads:
                order = ("pdt", "torch") if rep % 2 == 0 else ("torch", "pdt")
                for side in order:
                    out = run_pdt(pdt, data, args.steps, n, Path(tmp)) if side == "pdt" else run_torch(args.steps, n)
                    runs[n][side].append(float(out["steps_per_s"]))
                    runs[n][f"{side}_json"].append(out)
                tb.log(f"repeat {rep + 1}/{args.repeats}, {n} thread(s): pdt {runs[n]['pdt'][-1]:.2f} updates/s, "
                       f"torch {runs[n]['torch'][-1]:.2f} updates/s")
    after = tb.cpu_sample()
    wall = after[0] - before[0]
    other = max((after[1] - before[1]) - (after[2] - before[2]), 0.0) / wall

    n_pdt = {r["n_params"] for n in threads for r in runs[n]["pdt_json"]}
    n_torch = {r["n_params"] for n in threads for r in runs[n]["torch_json"]}
    if n_pdt != n_torch or len(n_pdt) != 1:
        sys.exit(f"error: actor parameter counts differ: pdt {sorted(n_pdt)}, torch {sorted(n_torch)}")
    rows = []
    for n in threads:
        p, t = statistics.median(runs[n]["pdt"]), statistics.median(runs[n]["torch"])
        rows.append({"threads": n, "pdt_updates_per_s": p, "torch_updates_per_s": t, "ratio": p / t,
                     "pdt_runs": runs[n]["pdt"], "torch_runs": runs[n]["torch"]})
    lines = [
        f"pdt train cql vs eager PyTorch {tinfo['version']} (CPU capability {tinfo['cpu_capability']}), "
        f"batch 256, N 10, 3 x 256 nets ({n_pdt.pop()} actor parameters), {args.steps} updates per run "
        f"(median after the first {min(args.steps // 10, 10)}), {args.repeats} repeats; "
        f"other processes used {other:.2f} cores on average",
        "",
        "| threads | pdt updates/s | torch updates/s | pdt / torch |",
        "|---:|---:|---:|---:|",
    ]
    lines += [f"| {r['threads']} | {r['pdt_updates_per_s']:.2f} | {r['torch_updates_per_s']:.2f} | {r['ratio']:.2f} |"
              for r in rows]
    if other > 0.1:
        lines += ["", f"warning: other processes kept {other:.2f} cores busy; the numbers are not trustworthy"]
    table = "\n".join(lines)
    if args.json:
        tb.log(table)
        print(json.dumps({"rows": rows, "torch": tinfo, "other_cpu_cores": other, "steps": args.steps}, indent=2))
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
