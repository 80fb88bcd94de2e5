#!/usr/bin/env python3
"""Benchmark `pdt pretrain`'s training speed against the same model and step in eager PyTorch
(bench/torch_dt.py).

    python bench/train_bench.py [--pdt target/release/pdt] [--steps 60] [--repeats 3]
                                [--threads 1,2] [--transitions 50000] [--json]

1. Generates (once, cached under target/bench/) a hopper-shaped D4RL HDF5 file with the
   generator of bench/convert_bench.py (obs 11, act 3, trajectories of up to 1000 steps) and
   converts it with `pdt convert FILE -o DIR --env hopper`.
2. For each repeat, for each thread count (interleaved; which side goes first alternates
   between repeats), runs
     pdt pretrain --data DIR --steps S --out TMP/x.mpk --force --threads N --json --warmup-steps 10
   and reads `steps_per_s` (1 / median step time after pdt's timing warm-up of
   min(S // 10, 10) steps), then
     python bench/torch_dt.py --threads N --steps S --json
   with OMP_NUM_THREADS=N (torch_dt.py also calls torch.set_num_threads(N) and
   torch.set_num_interop_threads(1)), which times its steps by the same rule.
3. Prints a markdown table of the medians over repeats: threads, pdt steps/s, torch steps/s,
   pdt/torch; with --json the JSON goes to stdout and the table to stderr.

Both sides time the batch construction inside the step (pdt: sampling contexts from the
dataset + upload; torch: random arrays of the same shapes + torch.from_numpy), and neither times
process start, data loading, model construction or the final checkpoint write.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import resource
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

import convert_bench  # noqa: E402  (the HDF5 generator and its cache)

BENCH_DIR = convert_bench.BENCH_DIR
TORCH_DT = HERE / "torch_dt.py"


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def _run(cmd: list[str], env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL, env=env)
    if proc.returncode != 0:
        log(f"$ {' '.join(cmd)}\nexit {proc.returncode}\n{proc.stdout[-2000:]}{proc.stderr[-4000:]}")
        sys.exit(f"error: {Path(cmd[0]).name} {cmd[1]} failed")
    return proc


def _json(proc: subprocess.CompletedProcess, what: str) -> dict:
    try:
        return json.loads(proc.stdout)
    except json.JSONDecodeError as e:
        sys.exit(f"error: {what} printed no JSON ({e}): {proc.stdout[:500]}")


def ensure_dataset(pdt: Path, n: int) -> Path:
    """The converted dataset directory, made again when missing or older than its HDF5 file."""
    src = convert_bench.ensure_input(n)
    out = BENCH_DIR / f"train-hopper-{n}"
    manifest = out / "manifest.json"
    if manifest.exists() and manifest.stat().st_mtime >= src.stat().st_mtime:
        log(f"using cached {out}")
        return out
    log(f"converting {src} -> {out} ...")
    _run([str(pdt), "convert", str(src), "-o", str(out), "--env", "hopper", "--force"])
    return out


def thread_env(n: int) -> dict:
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(n)
    env["MKL_NUM_THREADS"] = str(n)
    return env


def run_pdt(pdt: Path, data: Path, steps: int, threads: int, tmp: Path) -> dict:
    cmd = [str(pdt), "pretrain", "--data", str(data), "--steps", str(steps), "--out", str(tmp / "x.mpk"),
           "--force", "--threads", str(threads), "--json", "--warmup-steps", "10"]
    return _json(_run(cmd, thread_env(threads)), "pdt pretrain --json")


def run_torch(steps: int, threads: int) -> dict:
    cmd = [sys.executable, str(TORCH_DT), "--threads", str(threads), "--steps", str(steps), "--json",
           "--warmup-steps", "10"]
    return _json(_run(cmd, thread_env(threads)), "torch_dt.py --json")


def torch_info() -> dict:
    """What torch is and which kernels it has, asked in a child with the default environment."""
    code = (
        "import json, torch; print(json.dumps({'version': torch.__version__, "
        "'default_num_threads': torch.get_num_threads(), "
        "'default_interop_threads': torch.get_num_interop_threads(), "
        "'mkl': torch.backends.mkl.is_available(), 'mkldnn': torch.backends.mkldnn.is_available(), "
        "'openmp': torch.backends.openmp.is_available(), "
        "'cpu_capability': torch.backends.cpu.get_cpu_capability(), "
        "'cuda_available': torch.cuda.is_available()}))"
    )
    proc = _run([sys.executable, "-c", code])
    return json.loads(proc.stdout)


def cpu_sample() -> tuple[float, float, float]:
    """(wall s, CPU seconds busy on the whole machine, CPU seconds of our finished children), to
    tell afterwards how much of the machine something else used during the benchmark."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    busy = (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")  # user..steal, no guest double count
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.monotonic(), busy, ru.ru_utime + ru.ru_stime


def report(res: dict) -> str:
    t = res["torch"]
    lines = [
        f"pdt pretrain vs eager PyTorch {t['version']} (MKL {t['mkl']}, oneDNN/mkldnn {t['mkldnn']}, "
        f"CPU capability {t['cpu_capability']}; torch.get_num_threads() by default = {t['default_num_threads']}), "
        f"{res['n_params']} parameters, torch GELU {'/'.join(res['torch_gelu'])}, batch 64 x K 20, "
        f"{res['steps']} steps per run "
        f"(median after the first {res['timing_warmup']}), {res['repeats']} repeats, "
        f"os.cpu_count() = {res['cpu_count']}; other processes used {res['other_cpu_cores']:.2f} cores on average",
        "",
        "| threads | pdt steps/s | torch steps/s | pdt / torch | pdt runs | torch runs |",
        "|---:|---:|---:|---:|---|---|",
    ]
    for row in res["rows"]:
        lines.append(
            f"| {row['threads']} | {row['pdt_steps_per_s']:.2f} | {row['torch_steps_per_s']:.2f} | "
            f"{row['ratio']:.2f} | {', '.join(f'{x:.2f}' for x in row['pdt_runs'])} | "
            f"{', '.join(f'{x:.2f}' for x in row['torch_runs'])} |"
        )
    if res["other_cpu_cores"] > 0.1:
        lines += ["", f"warning: other processes kept {res['other_cpu_cores']:.2f} cores busy on average "
                      "during the benchmark; the numbers are not trustworthy"]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pdt", type=Path, default=REPO / "target" / "release" / "pdt")
    ap.add_argument("--steps", type=int, default=60)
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

    data = ensure_dataset(pdt, args.transitions)
    tinfo = torch_info()
    log(f"pdt={pdt}  torch={tinfo['version']}  cpu_count={os.cpu_count()}")
    loadavg_before = os.getloadavg()
    sample_before = cpu_sample()
    runs = {n: {"pdt": [], "torch": [], "pdt_json": [], "torch_json": []} for n in threads}
    with tempfile.TemporaryDirectory(prefix="pdt-train-bench-") as tmp:
        for rep in range(args.repeats):
            for n in threads:
                order = ("pdt", "torch") if rep % 2 == 0 else ("torch", "pdt")
                for side in order:
                    out = run_pdt(pdt, data, args.steps, n, Path(tmp)) if side == "pdt" else run_torch(args.steps, n)
                    runs[n][side].append(float(out["steps_per_s"]))
                    runs[n][f"{side}_json"].append(out)
                log(f"repeat {rep + 1}/{args.repeats}, {n} thread(s): pdt {runs[n]['pdt'][-1]:.2f} steps/s, "
                    f"torch {runs[n]['torch'][-1]:.2f} steps/s")
    loadavg_after = os.getloadavg()
    sample_after = cpu_sample()
    wall = sample_after[0] - sample_before[0]
    other = (sample_after[1] - sample_before[1]) - (sample_after[2] - sample_before[2])

    n_pdt = {r["n_params"] for n in threads for r in runs[n]["pdt_json"]}
    n_torch = {r["n_params"] for n in threads for r in runs[n]["torch_json"]}
    if n_pdt != n_torch or len(n_pdt) != 1:
        sys.exit(f"error: parameter counts differ: pdt {sorted(n_pdt)}, torch {sorted(n_torch)}")
    rows = []
    for n in threads:
        p, t = statistics.median(runs[n]["pdt"]), statistics.median(runs[n]["torch"])
        rows.append({
            "threads": n,
            "pdt_steps_per_s": p,
            "torch_steps_per_s": t,
            "ratio": p / t,
            "pdt_runs": runs[n]["pdt"],
            "torch_runs": runs[n]["torch"],
            "torch_reported_threads": sorted({r["threads"] for r in runs[n]["torch_json"]}),
        })
    res = {
        "pdt": str(pdt),
        "data": str(data),
        "transitions": args.transitions,
        "steps": args.steps,
        "timing_warmup": min(args.steps // 10, 10),
        "repeats": args.repeats,
        "n_params": n_pdt.pop(),
        "cpu_count": os.cpu_count(),
        "loadavg_before": loadavg_before,
        "loadavg_after": loadavg_after,
        "wall_s": wall,
        # Machine-wide busy CPU time not spent by the benchmark's own children, per second.
        "other_cpu_cores": max(other, 0.0) / wall,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": tinfo,
        "torch_gelu": sorted({r["gelu"] for n in threads for r in runs[n]["torch_json"]}),
        "rows": rows,
    }
    table = report(res)
    if args.json:
        log(table)
        print(json.dumps(res, indent=2))
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
