"""Puts an experiment's published jobs (scripts/publish_results.py) back into runs/NAME/, so
that `pdt experiment FILE` on a fresh machine goes on where the published run stopped.

    .venv/bin/python scripts/restore_results.py experiments/cpu-table1.toml --jobs 2
        [--from docs/results/cpu-table1] [--runs runs] [--pdt target/debug/pdt]

Give it the `--jobs` (or `--threads`) the experiment will run with: the plan, and so each
job, depends on the thread count, and a published job is restored only where this machine's
plan has the very same typed job. A job is restored only when every job that needs its
outputs is restored too: a published pre-training whose fine-tunings are not all published
runs again (same seeds and threads, so the same checkpoint), since its checkpoint is not
published; a dataset build likewise, since the datasets cache is this machine's. Nothing
already in runs/NAME/ is overwritten.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from publish_results import write_atomic  # noqa: E402


def restorable(jobs: list[dict], published: dict[str, dict]) -> list[str]:
    """The jobs to restore: published with the plan's own typed job, and needed by none that
    is not restored (the plan lists every job after the jobs it needs, so one pass backwards
    settles each job after all of its dependents)."""
    dependents: dict[str, list[str]] = {}
    for j in jobs:
        for d in j["deps"]:
            dependents.setdefault(d, []).append(j["id"])
    ok: set[str] = set()
    for j in reversed(jobs):
        same = j["id"] in published and published[j["id"]]["job"] == j["job"]
        if same and all(d in ok for d in dependents.get(j["id"], [])):
            ok.add(j["id"])
    return [j["id"] for j in jobs if j["id"] in ok]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file", type=Path, help="the experiment file (experiments/NAME.toml)")
    ap.add_argument("--from", dest="src", type=Path, help="default: docs/results/NAME")
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    ap.add_argument("--jobs", default="1")
    ap.add_argument("--threads")
    ap.add_argument("--pdt", default=os.environ.get("PDT_BIN", str(ROOT / "target/debug/pdt")))
    args = ap.parse_args()
    name = args.file.stem
    src = args.src or ROOT / "docs/results" / name
    cmd = [args.pdt, "experiment", str(args.file), "--runs", str(args.runs), "--jobs", args.jobs,
           "--dry-run", "--json"]
    if args.threads:
        cmd += ["--threads", args.threads]
    jobs = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    published = {}
    for raw in sorted((src / "raw").glob("*.json")):
        node = json.loads(raw.read_text())
        if (src / "resume" / f"{node['id']}.summary.json.gz").exists():
            published[node["id"]] = node
    run = args.runs / name
    restored = 0
    for id in restorable(jobs, published):
        job_dir = run / id
        if (job_dir / "summary.json").exists():
            continue
        # Where it ran (publish_results.py keeps it), then the log, then the summary: a job dir
        # whose summary is there is done.
        if published[id].get("machine"):
            write_atomic(job_dir / "machine.json", json.dumps(published[id]["machine"]).encode())
        for file in ["metrics.jsonl", "summary.json"]:
            packed = src / "resume" / f"{id}.{file}.gz"
            if packed.exists():
                write_atomic(job_dir / file, gzip.decompress(packed.read_bytes()))
        restored += 1
    other = sorted(set(published) - {j["id"] for j in jobs})
    print(f"{run}: restored {restored} of {len(published)} published jobs "
          f"({len(jobs)} planned)" + (f"; not in this plan: {', '.join(other)}" if other else ""),
          file=sys.stderr)


if __name__ == "__main__":
    main()
