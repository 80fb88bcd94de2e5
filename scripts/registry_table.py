"""Prints datasets/README.md's registry table from the builds in a cache (`pdt datasets list
--json`), beside D4RL's published figures for the datasets they regenerate (registry.toml's
`regenerates`, which no listing of pdt's data carries).

    .venv/bin/python scripts/registry_table.py [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# D4RL's own files: episodes as the TFDS catalog's d4rl_mujoco_* v2 configs count them,
# transitions as D4RL states them (medium 1M; medium-expert = medium + expert; medium-replay the
# buffer), mean D4RL-normalized return of medium datasets from the DT repository's statistics.
# None: not found in a source we could read.
D4RL = {
    "hopper-medium-v2": (1_000_000, 2187, 44.3),
    "hopper-medium-replay-v2": (402_000, 2041, None),
    "hopper-medium-expert-v2": (2_000_000, 3214, None),
    "halfcheetah-medium-v2": (1_000_000, 1000, 40.7),
    "halfcheetah-medium-replay-v2": (202_000, 202, None),
    "halfcheetah-medium-expert-v2": (2_000_000, 2000, None),
    "walker2d-medium-v2": (1_000_000, 1191, 62.1),
    "walker2d-medium-replay-v2": (302_000, 1093, None),
    "walker2d-medium-expert-v2": (2_000_000, 2191, None),
    "maze2d-large-v1": (4_000_000, None, None),
    # The paper's Table 1 gives 601 trajectories; Minari's partial-v2 has 156,560 steps in 621.
    "kitchen-partial-v0": (None, 601, None),
}


def fmt(x, spec=",.0f"):
    return "—" if x is None else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir")
    ap.add_argument("--pdt", default=os.environ.get("PDT_BIN", str(ROOT / "target/debug/pdt")))
    args = ap.parse_args()
    cmd = [args.pdt, "datasets", "list", "--json"] + (["--dir", args.dir] if args.dir else [])
    listed = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    registry = tomllib.loads((ROOT / "datasets" / "registry.toml").read_text())["dataset"]
    regenerates = {d["name"]: d.get("regenerates") for d in registry}
    print("| dataset | transitions | trajectories | return min / mean / max | D4RL-norm. mean "
          "| regenerates: D4RL's transitions, trajectories, norm. mean | behaviour (norm., medium / expert) "
          "| build |")
    print("|---|---|---|---|---|---|---|---|")
    for e in listed:
        r = e["built"]
        if r is None:
            print(f"| {e['name']} | not built | | | | | | |")
            continue
        s = r["collect"]
        old = regenerates.get(e["name"])
        t, n, norm = D4RL.get(old, (None, None, None))
        p = r.get("policy_eval")
        behaviour = e.get("behaviour") or ("scripted" if e["env"] == "kitchen" else "waypoint")
        pol = (f"{behaviour.upper()} {p['medium_normalized']:.1f} / {p['expert_normalized']:.1f}"
               if p else behaviour)
        print(f"| {e['name']} | {s['transitions']:,} | {s['trajectories']:,} "
              f"| {s['return_min']:,.0f} / {s['return_mean']:,.0f} / {s['return_max']:,.0f} "
              f"| {s['d4rl_normalized_mean']:.1f} | {old}: {fmt(t)}, {fmt(n)}, {fmt(norm, '.1f')} "
              f"| {pol} | {r['seconds']:.0f} s |")


if __name__ == "__main__":
    main()
