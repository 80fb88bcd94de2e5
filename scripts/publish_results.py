"""Copies an experiment's report and its per-job results into docs/results/NAME/, to commit.

    .venv/bin/python scripts/publish_results.py runs/cpu-table1 [--out docs/results/cpu-table1]
        [--pdt target/debug/pdt] [--all-curves]

It runs `pdt report RUN --json` (the table, Figure 2, the bars, plateau.md, paired.md, every
curve), then writes under OUT:
- the report's files: table.md, table.csv, paired.md, plateau.md, fig2.png|svg, bars.png|svg;
- curves/JOB.png for every job the plateau rule calls still rising (the table's cells to read
  with their curve), or for every job with --all-curves (a budget study's curves are its
  result), re-encoded with a 256-colour palette (~15 KB instead of ~225 KB);
- raw/JOB.json for every finished job: its typed job (job.json), its cell, the protocol's
  score, each epoch's mean return and D4RL-normalized score, its losses and wall time: what a
  later reader needs to recompute every number of the table, without the checkpoints; and the
  machine that ran it (CPU model, whether it has AVX-512; a job that restore_results.py put
  back names its own in JOB/machine.json), and when it finished (`finished_at`):
  float sums differ between SIMD widths, so a seed's run is reproduced exactly only on the
  same kind of CPU, with the same thread count;
- raw/scores.csv: one line per (dataset, method, labels, seed), the per-seed results;
- status.json: how many of the plan's jobs (and of its scored jobs) have finished;
- resume/JOB.summary.json.gz and resume/JOB.metrics.jsonl.gz: the job's whole result and its
  log, exactly as the run wrote them, so that scripts/restore_results.py can put them back
  into a fresh runs/NAME/ on another machine and `pdt experiment` goes on from there.

Run it as jobs finish: a later run replaces the files and adds the new jobs, so nothing
measured is lost if the machine changes.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import json
import os
import subprocess
import tempfile
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

REPORT_FILES = ["table.md", "table.csv", "paired.md", "plateau.md", "fig2.png", "fig2.svg",
                "bars.png", "bars.svg"]

# What a training summary keeps beside its epochs (the rest is per-episode detail).
KEEP = ["kind", "steps", "resumed_from", "steps_per_s", "loss_action", "loss_rtg",
        "loss_action_early", "loss_action_late", "n_params", "weights_sha256", "wall_time",
        "score"]


def compact(job_dir: Path, node: dict) -> dict:
    summary = json.loads((job_dir / "summary.json").read_text())
    epochs = [
        {"epoch": e["epoch"], "return_mean": e["return_mean"],
         "d4rl_normalized_mean": e["d4rl_normalized_mean"], "mode": e.get("mode"),
         # what the epoch's evaluation cost: env_steps / env_steps_per_s seconds
         "env_steps": e.get("env_steps"), "env_steps_per_s": e.get("env_steps_per_s")}
        for e in summary.get("epochs", [])
        if "return_mean" in e
    ]
    out = {"id": node["id"], "cell": node.get("cell"), "job": node["job"]}
    out.update({k: summary[k] for k in KEEP if k in summary})
    out["epochs"] = epochs
    return out


def this_machine() -> dict:
    """What a run's exact numbers depend on besides its seeds and threads."""
    model, flags = "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "avx512f": "avx512f" in flags,
            "avx2": "avx2" in flags}


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=path.name + ".", suffix=".partial",
                                     delete=False) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(f.name, path)


def small_png(path: Path) -> bytes:
    """The figure with a 256-colour palette: line plots lose nothing visible."""
    from PIL import Image

    with Image.open(path) as im:
        out = io.BytesIO()
        im.convert("RGB").quantize(colors=256).save(out, "PNG", optimize=True)
        return out.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="an experiment's directory (runs/NAME)")
    ap.add_argument("--out", type=Path, help="default: docs/results/NAME")
    ap.add_argument("--pdt", default=os.environ.get("PDT_BIN", str(ROOT / "target/debug/pdt")))
    ap.add_argument("--all-curves", action="store_true",
                    help="every job's curve, not only the still-rising ones'")
    args = ap.parse_args()
    out = args.out or ROOT / "docs/results" / args.run.resolve().name
    report = json.loads(subprocess.run([args.pdt, "report", str(args.run), "--json"],
                                       check=True, capture_output=True, text=True).stdout)
    for name in REPORT_FILES:
        write_atomic(out / name, (args.run / name).read_bytes())
    curves = sorted((args.run / "curves").glob("*.png")) if args.all_curves else [
        args.run / "curves" / f"{job}.png" for job in report.get("still_rising", [])]
    for png in curves:
        if png.exists():
            write_atomic(out / "curves" / png.name, small_png(png))
    plan = json.loads((args.run / "plan.json").read_text())
    machine = this_machine()
    rows, finished = [], 0
    for node in plan["jobs"]:
        job_dir = args.run / node["id"]
        if not (job_dir / "summary.json").exists():
            continue
        finished += 1
        raw = compact(job_dir, node)
        # A job restored from an earlier publication ran there, not here.
        restored = job_dir / "machine.json"
        raw["machine"] = json.loads(restored.read_text()) if restored.exists() else machine
        # When it finished (UTC, the summary's mtime here), kept from the earlier publication
        # for a job that restore_results.py put back (whose summary's mtime is the restore's,
        # so a restored job the earlier publication did not date stays undated): the grid's
        # wall time is the union of the jobs' [finished_at - wall_time, finished_at].
        if not restored.exists():
            raw["finished_at"] = datetime.fromtimestamp(
                (job_dir / "summary.json").stat().st_mtime, timezone.utc).isoformat(
                    timespec="seconds")
        else:
            earlier = out / "raw" / f"{node['id']}.json"
            kept = json.loads(earlier.read_text()).get("finished_at") if earlier.exists() else None
            if kept:
                raw["finished_at"] = kept
        write_atomic(out / "raw" / f"{node['id']}.json",
                     (json.dumps(raw, indent=1) + "\n").encode())
        for name in ["summary.json", "metrics.jsonl"]:
            if (job_dir / name).exists():
                # mtime=0: the same bytes give the same archive, so git sees no change.
                write_atomic(out / "resume" / f"{node['id']}.{name}.gz",
                             gzip.compress((job_dir / name).read_bytes(), mtime=0))
        cell, score = node.get("cell"), raw.get("score")
        if cell and score:
            rows.append([cell["dataset"], cell["method"], cell.get("labels") or "pool",
                         cell["seed"], node["id"], f"{score['d4rl_normalized_mean']:.3f}",
                         f"{score['return_mean']:.2f}", raw.get("wall_time", "")])
    lines = [["dataset", "method", "labels", "seed", "job", "d4rl_normalized", "return",
              "wall_time_s"]] + sorted(rows, key=lambda r: tuple(map(str, r[:4])))
    text = io.StringIO(newline="")
    csv.writer(text).writerows(lines)
    write_atomic(out / "raw" / "scores.csv", text.getvalue().encode())
    status = {"experiment": plan["experiment"].get("name", out.name),
              "jobs": len(plan["jobs"]), "finished": finished,
              "scored_jobs": sum(n.get("cell") is not None for n in plan["jobs"]),
              "scored_finished": len(rows)}
    write_atomic(out / "status.json", (json.dumps(status, indent=1) + "\n").encode())
    print(f"{out}: {len(REPORT_FILES)} report files, {len(rows)} scored jobs in raw/, "
          f"{len(curves)} curves, {len(report.get('still_rising', []))} still rising")


if __name__ == "__main__":
    main()
