"""Checks the registry datasets built in a cache (`pdt datasets build --all`): each file's sha256
against its report and the registry, and sampled transitions replayed in gymnasium (kitchen in
gymnasium-robotics, maze2d in pdt's own env), as tests/py/test_registry.py does for the small builds CI makes.

    .venv/bin/python scripts/check_registry.py [--dir DIR] [--samples 300]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "py"))

from pdtlib import sha256_file  # noqa: E402
from test_collect import assert_replays  # noqa: E402
from test_kitchen import assert_kitchen_replays  # noqa: E402
from test_registry import assert_maze_replays  # noqa: E402

GYM_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", help="the datasets cache (default: pdt's)")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--pdt", default=os.environ.get("PDT_BIN", str(ROOT / "target/debug/pdt")))
    args = ap.parse_args()
    cmd = [args.pdt, "datasets", "list", "--json"] + (["--dir", args.dir] if args.dir else [])
    listed = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    bad = 0
    for e in listed:
        r = e["built"]
        if r is None:
            print(f"{e['name']}: not built")
            continue
        sha = sha256_file(r["hdf5"])
        verdict = {True: "the registry's", False: "NOT the registry's", None: "registry has none"}
        matches = None if e.get("sha256") is None else sha == e["sha256"]
        ok = sha == r["sha256"] and matches is not False
        try:
            if e["env"] in GYM_IDS:
                assert_replays(GYM_IDS[e["env"]], r["hdf5"], samples=args.samples)
            elif e["env"] == "kitchen":
                assert_kitchen_replays(r["hdf5"], samples=args.samples)
            else:
                with tempfile.TemporaryDirectory() as tmp:
                    assert_maze_replays(args.pdt, r["hdf5"], tmp, samples=args.samples)
            replayed = f"{args.samples} sampled transitions replay"
        except AssertionError as err:
            ok, replayed = False, f"REPLAY FAILED: {err}"
        bad += not ok
        print(f"{e['name']}: sha256 {sha[:12]} ({verdict[matches]}); {replayed}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
