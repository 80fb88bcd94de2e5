#!/usr/bin/env python3
"""The vector env: ``pdt.make_vec(id, N)`` (every sub-env stepped in Rust in one call) against
gymnasium 1.4.0's ``SyncVectorEnv`` over the same N ``gymnasium.make("pdt/<id>")`` envs (the
equality test's reference, so the physics is the same and the ratio is what the batching
saves), ``AsyncVectorEnv`` over them (gymnasium's way to use more cores: a process per
sub-env, observations through shared memory), and, for scale, ``SyncVectorEnv`` over gymnasium's own MuJoCo
envs. The same uniform
random actions for all, autoreset included, in one run on the same machine; env steps per
second are N x vector steps per second, medians of ``--repeats``.

    python bench/vec_bench.py [--env Hopper-v4] [--num-envs 16] [--steps 2000] [--json]

It runs on the installed pdt package (``just bench vec`` installs the release build).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings

import numpy as np


def rate(env, actions: np.ndarray) -> float:
    """Env steps per second over `actions` [steps, N, act_dim]."""
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return actions.shape[0] * actions.shape[1] / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="Hopper-v4")
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=2000, help="vector steps per measurement")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", default="1,2", help="pdt's thread counts to measure")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    import gymnasium as gym

    import pdt

    n = args.num_envs
    make = lambda id: (lambda: gym.make(id))  # noqa: E731
    sync_pdt = gym.vector.SyncVectorEnv([make(f"pdt/{args.env}") for _ in range(n)])
    sync_gym = gym.vector.SyncVectorEnv([make(args.env) for _ in range(n)])
    async_pdt = gym.vector.AsyncVectorEnv([make(f"pdt/{args.env}") for _ in range(n)])
    actions = np.random.default_rng(0).uniform(
        -1, 1, (args.steps, *sync_pdt.action_space.shape)).astype(np.float32)
    threads = [int(t) for t in args.threads.split(",")]
    ours = {t: pdt.make_vec(args.env, n, threads=t) for t in threads}
    runs: dict = {"sync_pdt": [], "async_pdt": [], "sync_gymnasium": [],
                  **{f"pdt_{t}": [] for t in threads}}
    for _ in range(args.repeats):
        runs["sync_pdt"].append(rate(sync_pdt, actions))
        runs["async_pdt"].append(rate(async_pdt, actions))
        runs["sync_gymnasium"].append(rate(sync_gym, actions))
        for t in threads:
            runs[f"pdt_{t}"].append(rate(ours[t], actions))
    med = {k: statistics.median(v) for k, v in runs.items()}
    result = {
        "env": args.env, "num_envs": n, "vector_steps": args.steps, "repeats": args.repeats,
        "cpus": os.cpu_count(), "env_steps_per_s": med,
        "ratio_vs_sync_pdt": {t: med[f"pdt_{t}"] / med["sync_pdt"] for t in threads},
        "ratio_vs_sync_gymnasium": {t: med[f"pdt_{t}"] / med["sync_gymnasium"] for t in threads},
        "ratio_vs_async_pdt": {t: med[f"pdt_{t}"] / med["async_pdt"] for t in threads},
    }
    async_pdt.close()
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{args.env}, {n} sub-envs, {args.steps} vector steps, median of {args.repeats} "
          f"({os.cpu_count()} CPUs); env steps/s:")
    print(f"  SyncVectorEnv over gymnasium.make('pdt/{args.env}'): {med['sync_pdt']:>10,.0f}")
    print(f"  AsyncVectorEnv over gymnasium.make('pdt/{args.env}'): {med['async_pdt']:>9,.0f}")
    print(f"  SyncVectorEnv over gymnasium.make('{args.env}'):     {med['sync_gymnasium']:>10,.0f}")
    for t in threads:
        print(f"  pdt.make_vec, {t} thread(s): {med[f'pdt_{t}']:>10,.0f}  "
              f"({result['ratio_vs_sync_pdt'][t]:.1f}x the first, "
              f"{result['ratio_vs_async_pdt'][t]:.1f}x the second, "
              f"{result['ratio_vs_sync_gymnasium'][t]:.1f}x the third)")


if __name__ == "__main__":
    main()
