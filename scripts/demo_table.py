#!/usr/bin/env python3
"""Prints the `just demo` comparison: `pdt eval --json` summaries side by side.

    python scripts/demo_table.py NAME=eval.json [NAME=eval.json ...]
"""

import json
import sys


def main(argv: list[str]) -> int:
    rows = []
    for arg in argv:
        name, _, path = arg.partition("=")
        with open(path) as f:
            rows.append((name, json.load(f)))
    print(f"\n{'method':<28} {'return':>18} {'D4RL-norm.':>11} {'dataset-norm.':>14}  env, mode")
    for name, s in rows:
        ret = f"{s['return_mean']:.1f} +- {s['return_std']:.1f}"
        dn = s["dataset_normalized_mean"]
        dn = "n/a" if dn is None else f"{dn:.3f}"
        print(f"{name:<28} {ret:>18} {s['d4rl_normalized_mean']:>11.1f} {dn:>14}  {s['env']}, {s['mode']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
