#!/usr/bin/env python3
"""Benchmark `pdt eval` against the Python evaluation loop of the public DT repositories
(bench/torch_eval.py), and raw MuJoCo stepping against gymnasium (`just bench eval`).

    python bench/eval_bench.py [--pdt target/release/pdt] [--episodes 10] [--threads 2]
                               [--rtg-samples 10] [--repeats 1] [--env-steps 20000] [--json]

1. Writes (once, under target/bench/) a HalfCheetah-shaped D4RL HDF5 file (obs 17, act 6,
   random values), converts it, and trains a default-size model for 2 steps each with
   `pdt pretrain` and `pdt finetune` (the weights' values do not change the cost of a rollout; HalfCheetah never
   terminates, so every episode is 1000 steps).
2. Policy + env, same machine, same thread count, interleaved:
     pdt eval --checkpoint C --episodes 10 --mode pdt --rtg-samples R --threads N --json
     python bench/torch_eval.py --checkpoint C --episodes 10 --rtg-samples R --threads N
   (the same weights and the same N of RTG samples: the same policy; env_steps_per_s)
3. Raw stepping, one thread, uniform random actions: `pdt env bench ENV --steps S` against a
   gymnasium loop of the same length, for HalfCheetah, Hopper and Walker2d (v4).
4. The exact policy's ceiling: the multiply-adds one env-step needs in pdt's rollout
   (`step_flops`, counted from pdt_model::fused::step), and what one thread's GEMM reaches on
   the rollout's own shapes in the same minute (torch.mm, MKL; faer matched it on these shapes,
   bench/NOTES.md). Their quotient is the env-steps/s pdt eval could reach at N threads if
   everything but those GEMMs took no time, and the ratio to the Python loop it allows.
Prints markdown tables with the ratios; --json puts the numbers on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "target" / "bench"


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def run_json(cmd, env=None) -> dict:
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        sys.exit(f"error: {' '.join(map(str, cmd))} failed:\n{p.stderr}")
    return json.loads(p.stdout)


def checkpoint(pdt: Path) -> Path:
    import h5py

    CACHE.mkdir(parents=True, exist_ok=True)
    ckpt = CACHE / "eval-halfcheetah-ft.mpk"
    if ckpt.exists():
        return ckpt
    src = CACHE / "eval-halfcheetah-random.hdf5"
    rng = np.random.default_rng(0)
    n, T = 20, 1000
    with h5py.File(src, "w") as f:
        f["observations"] = rng.normal(size=(n * T, 17)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, size=(n * T, 6)).astype(np.float32)
        f["rewards"] = rng.normal(4.0, 1.0, size=n * T).astype(np.float32)
        f["terminals"] = np.zeros(n * T, bool)
        timeouts = np.zeros(n * T, bool)
        timeouts[T - 1 :: T] = True
        f["timeouts"] = timeouts
    data = CACHE / "eval-halfcheetah"
    run_json([pdt, "convert", src, "-o", data, "--env", "halfcheetah", "--force", "--json"])
    # PDT mode samples RTGs from the RTG head, which only fine-tuning trains (pdt eval refuses
    # a DT checkpoint there): pre-train and fine-tune for 2 steps each.
    pre = CACHE / "eval-halfcheetah-pre.mpk"
    run_json([pdt, "pretrain", "--data", data, "--steps", "2", "--warmup-steps", "1",
              "--out", pre, "--force", "--json"])
    run_json([pdt, "finetune", "--checkpoint", pre, "--data", data, "--trajectories", "all",
              "--steps", "2", "--warmup-steps", "1", "--out", ckpt, "--force", "--json"])
    return ckpt


def gym_steps_per_s(env_id: str, steps: int) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def step_flops(ckpt: Path) -> tuple[float, int, int]:
    """FLOPs of one env-step of pdt eval's PDT mode (pdt_model::fused::step), default token order,
    with the window's tokens T and the width d.

    read at s_t over the window's T = 3K - 2 tokens: layer 0 (q, k, v came with the tokens)
    attends and runs its projection and MLP over every token; a middle layer adds its q, k, v;
    the last layer runs only at the newest token and attends to its inputs (W_k q, two T x d
    passes, W_v); then extend (R_t, one token through every layer), and the three new tokens'
    embeddings and first-layer q, k, v.
    """
    import msgpack

    c = msgpack.unpackb(ckpt.read_bytes(), raw=False)
    m = c["config"]["model"]
    d, n_layer, t = m["embed_dim"], m["n_layer"], 3 * m["context"] - 2
    attention = 2 * t * t * d  # scores and weighted values over the causal window (full T x T)
    first = attention + 9 * d * d * t  # projection d^2 and MLP 8 d^2 per token
    middle = 3 * d * d * t + first
    last = 14 * d * d + 2 * t * d if n_layer > 1 else 0
    extend = n_layer * (12 * d * d + 2 * (t + 1) * d)
    push = 3 * (3 * d * d + d * max(c["state_dim"], c["act_dim"], 1))
    heads = d * (m["rtg_bins"] + c["act_dim"])
    macs = first + max(n_layer - 2, 0) * middle + last + extend + push + heads
    return 2.0 * macs, t, d


def gemm_flops_per_s(rows: int, d: int) -> float:
    """One thread's float32 GEMM speed on the rollout's MLP shapes ([rows, d] x [d, 4d] and back)."""
    import torch

    torch.set_num_threads(1)
    a, w1, w2 = torch.randn(rows, d), torch.randn(d, 4 * d), torch.randn(4 * d, d)
    u, y = torch.empty(rows, 4 * d), torch.empty(rows, d)
    reps = 200
    torch.mm(a, w1, out=u)
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, w1, out=u)
        torch.mm(u, w2, out=y)
    return reps * 4.0 * rows * d * 4 * d / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pdt", default=str(ROOT / "target" / "release" / "pdt"))
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--threads", default="2", help="comma-separated thread counts")
    ap.add_argument("--rtg-samples", type=int, default=10, help="N of paper Eq. 3, both sides (pdt's default)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--env-steps", type=int, default=20000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    pdt = Path(args.pdt)
    ckpt = checkpoint(pdt)
    threads = [int(t) for t in args.threads.split(",")]

    policy = {t: {"pdt": [], "torch": []} for t in threads}
    ceiling = {t: [] for t in threads}
    flops, tokens, dim = step_flops(ckpt)
    for rep in range(args.repeats):
        for t in threads:
            env = dict(os.environ, OMP_NUM_THREADS=str(t), MKL_NUM_THREADS=str(t))
            sides = ["pdt", "torch"] if rep % 2 == 0 else ["torch", "pdt"]
            for side in sides:
                if side == "pdt":
                    r = run_json([pdt, "eval", "--checkpoint", ckpt, "--episodes", args.episodes,
                                  "--mode", "pdt", "--rtg-samples", args.rtg_samples,
                                  "--threads", t, "--json"], env)
                else:
                    r = run_json([sys.executable, ROOT / "bench" / "torch_eval.py", "--checkpoint", ckpt,
                                  "--episodes", args.episodes, "--rtg-samples", args.rtg_samples,
                                  "--threads", t, "--json"], env)
                    if r["unloaded"] or r["unexpected"]:
                        sys.exit(f"error: torch model did not take the checkpoint's weights: {r}")
                policy[t][side].append(r["env_steps_per_s"])
                log(f"repeat {rep} threads {t} {side}: {r['env_steps_per_s']:.0f} env-steps/s")
            # Each thread runs its share of the episodes as one group: [share x T, d] rows.
            share = -(-args.episodes // t)
            ceiling[t].append(t * gemm_flops_per_s(share * tokens, dim) / flops)

    raw = {}
    for env_id, name in [("HalfCheetah-v4", "halfcheetah"), ("Hopper-v4", "hopper"), ("Walker2d-v4", "walker2d")]:
        ours = run_json([pdt, "env", "bench", name, "--steps", args.env_steps, "--json"])["steps_per_s"]
        theirs = gym_steps_per_s(env_id, args.env_steps)
        raw[env_id] = {"pdt": ours, "gymnasium": theirs, "ratio": ours / theirs}

    med = lambda xs: float(np.median(xs))  # noqa: E731
    result = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "episodes": args.episodes,
        "policy": {str(t): {"pdt": med(v["pdt"]), "torch": med(v["torch"]),
                            "ratio": med(v["pdt"]) / med(v["torch"]),
                            "gemm_ceiling": med(ceiling[t]),
                            "ceiling_ratio": med(ceiling[t]) / med(v["torch"])} for t, v in policy.items()},
        "flops_per_env_step": flops,
        "raw_env": raw,
    }
    table = [f"HalfCheetah-v4, {args.episodes} episodes x 1000 steps, {args.rtg_samples} RTG samples, policy + env "
             f"(env-steps/s, median of {args.repeats})",
             "", "| threads | pdt eval | Python DT loop | pdt/Python | GEMM-only ceiling | ceiling/Python |",
             "|---|---|---|---|---|---|"]
    for t, v in result["policy"].items():
        table.append(f"| {t} | {v['pdt']:.0f} | {v['torch']:.0f} | {v['ratio']:.1f}x "
                     f"| {v['gemm_ceiling']:.0f} | {v['ceiling_ratio']:.1f}x |")
    table += ["", f"Ceiling: {flops / 1e6:.1f} MFLOP per env-step at the same minute's one-thread GEMM "
              "speed on the rollout's shapes, times the threads, as if nothing else took time."]
    table += ["", f"Raw stepping, 1 thread, random actions, {args.env_steps} steps (steps/s)", "",
              "| env | pdt | gymnasium | pdt/gymnasium |", "|---|---|---|---|"]
    for e, v in raw.items():
        table.append(f"| {e} | {v['pdt']:.0f} | {v['gymnasium']:.0f} | {v['ratio']:.1f}x |")
    text = "\n".join(table)
    if args.json:
        log(text)
        print(json.dumps(result))
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
