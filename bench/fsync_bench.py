#!/usr/bin/env python3
"""What durable outputs cost: `pdt convert` of 1M transitions and a 10k-step pre-training that
checkpoints every 500 steps, with the syncs (the default) and with `PDT_NO_FSYNC=1`.

    python bench/fsync_bench.py [--pdt target/release/pdt] [--repeats 3] [--steps 10000]
                                [--transitions 1000000] [--json]

The input is convert_bench.py's cached hopper-shaped D4RL file. Runs are interleaved (synced,
unsynced, synced, ...) so the machine's drift falls on both; medians are reported, with the
syncs' cost as a percentage of the unsynced time (the issue's bound: under 2% of either).
A busy machine's run-to-run spread (several %) can hide a 1% cost, so each command also runs
once under `strace -f -c -w -e trace=fsync,fdatasync`: the wall-clock time spent inside the
syncs themselves, and how many there were, against that run's time (`--repeats 0` does only
this).
The pre-training uses a small model (2 x 64, K 10, batch 32, one thread): the cheaper each
step, the larger the syncs' share, so this errs towards overstating their cost.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from convert_bench import ensure_input  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

MODEL = """
[model]
embed_dim = 64
n_layer = 2
context = 10
rtg_bins = 32
[train]
batch_size = 32
warmup_steps = 200
save_every = 500
log_every = 100
threads = 1
"""


def timed(cmd: list, synced: bool) -> float:
    env = dict(os.environ)
    env.pop("PDT_NO_FSYNC", None)
    if not synced:
        env["PDT_NO_FSYNC"] = "1"
    t = time.perf_counter()
    subprocess.run([str(c) for c in cmd], check=True, env=env, capture_output=True)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pdt", default=str(REPO / "target/release/pdt"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--transitions", type=int, default=1_000_000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    src = ensure_input(args.transitions)
    times: dict[str, dict[str, list[float]]] = {"convert": {}, "pretrain": {}}
    with tempfile.TemporaryDirectory(dir=REPO / "target") as tmp:
        tmp = Path(tmp)
        cfg = tmp / "model.toml"
        cfg.write_text(MODEL)
        data = tmp / "data"
        for r in range(args.repeats):
            for synced in (True, False):
                key = "synced" if synced else "unsynced"
                shutil.rmtree(data, ignore_errors=True)
                t = timed([args.pdt, "convert", src, "-o", data, "--env", "hopper"], synced)
                times["convert"].setdefault(key, []).append(t)
                out = tmp / "pre.mpk"
                shutil.rmtree(tmp / "pre.run", ignore_errors=True)
                out.unlink(missing_ok=True)
                t = timed([args.pdt, "pretrain", "--data", data, "--steps", args.steps, "--out",
                           out, "--config", cfg], synced)
                times["pretrain"].setdefault(key, []).append(t)
                print(f"repeat {r + 1} {key}: convert {times['convert'][key][-1]:.2f} s, "
                      f"pretrain {times['pretrain'][key][-1]:.2f} s", file=sys.stderr, flush=True)
        traced = {
            "convert": [args.pdt, "convert", src, "-o", data, "--env", "hopper"],
            "pretrain": [args.pdt, "pretrain", "--data", data, "--steps", args.steps, "--out",
                         tmp / "pre.mpk", "--config", cfg],
        }
        inside = {}
        for what, cmd in traced.items():
            if what == "convert":
                shutil.rmtree(data, ignore_errors=True)
            else:
                shutil.rmtree(tmp / "pre.run", ignore_errors=True)
                (tmp / "pre.mpk").unlink(missing_ok=True)
            log = tmp / f"{what}.strace"
            t = timed(["strace", "-f", "-c", "-w", "-e", "trace=fsync,fdatasync", "-o", log,
                       *cmd], True)
            total = [line.split() for line in log.read_text().splitlines()
                     if line.rstrip().endswith("total")]
            secs, calls = (float(total[0][1]), int(total[0][-2])) if total else (0.0, 0)
            inside[what] = {"run_s": t, "in_syncs_s": secs, "syncs": calls,
                            "share_pct": 100 * secs / t}
            print(f"{what} under strace: {t:.2f} s, {calls} syncs taking {secs:.3f} s",
                  file=sys.stderr, flush=True)
    result = {}
    for what, by in times.items():
        r = {"inside_syncs": inside[what]}
        if by:
            s, u = statistics.median(by["synced"]), statistics.median(by["unsynced"])
            r.update({"synced_s": s, "unsynced_s": u, "cost_pct": 100 * (s - u) / u, "runs": by})
        result[what] = r
    lines = ["| command | with syncs (s) | PDT_NO_FSYNC=1 (s) | difference | syncs | inside them |",
             "|---|---:|---:|---:|---:|---:|"]
    for w, r in result.items():
        i = r["inside_syncs"]
        medians = (f"{r['synced_s']:.2f} | {r['unsynced_s']:.2f} | {r['cost_pct']:+.1f}%"
                   if "synced_s" in r else "- | - | -")
        lines.append(f"| {w} | {medians} | {i['syncs']} | {i['in_syncs_s']:.3f} s "
                     f"({i['share_pct']:.2f}%) |")
    print("\n".join(lines), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
