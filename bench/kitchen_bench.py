#!/usr/bin/env python3
"""FrankaKitchen-v1's step: pdt's (`pdt env bench kitchen`, Rust over the MuJoCo library the
`mujoco` wheel ships) against gymnasium-robotics 1.4.2's (Python over the same library, with
the MuJoCo 3.17 workaround of tests/py/kitchen_ref.py), one thread each, uniform random actions,
resetting at episode ends, in one run on the same machine, reported as a ratio.

    python bench/kitchen_bench.py [--pdt target/release/pdt] [--steps 20000] [--json]

Both step the same physics (40 substeps of the whole scene and its contacts per env step),
which is most of the cost, so the ratio measures what pdt adds or saves around it: the action
scaling, the noisy observation and the task checks.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def reference(steps: int, seed: int) -> float:
    """gymnasium-robotics' seconds per step."""
    sys.path.insert(0, str(REPO / "tests" / "py"))
    warnings.filterwarnings("ignore")
    import gymnasium as gym
    import numpy as np

    import kitchen_ref  # noqa: F401  (registers the env under MuJoCo 3.17's workaround)

    env = gym.make("FrankaKitchen-v1")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, 9))
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return (time.perf_counter() - start) / steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pdt", default=str(REPO / "target" / "release" / "pdt"))
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    proc = subprocess.run([args.pdt, "env", "bench", "kitchen", "--steps", str(args.steps),
                           "--seed", str(args.seed), "--json"], capture_output=True, text=True,
                          env=env, check=True)
    pdt = json.loads(proc.stdout)
    pdt_s = pdt["seconds"] / pdt["steps"]
    ref_s = reference(args.steps, args.seed)
    out = {"steps": args.steps, "pdt_ms_per_step": 1e3 * pdt_s,
           "reference_ms_per_step": 1e3 * ref_s, "speedup": ref_s / pdt_s}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"FrankaKitchen-v1, {args.steps} random steps, one thread: pdt "
              f"{out['pdt_ms_per_step']:.3f} ms/step, gymnasium-robotics "
              f"{out['reference_ms_per_step']:.3f} ms/step: {out['speedup']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
