#!/usr/bin/env python3
"""Writes an experiment's results page (docs/results/NAME.md) from its published files.

    .venv/bin/python scripts/results_page.py docs/results/cpu-table1 [--out docs/results/cpu-table1.md]

Reads only what scripts/publish_results.py committed under the directory (table.csv,
paired.md, plateau.md, raw/, status.json, curves/), so the page can be rebuilt from a clone
without the runs. It writes:
- the status: how many of the plan's jobs have finished (a page of a grid still running says
  so first; its numbers are not a result yet);
- Table 1's layout: one row per (dataset, labels), one column per method, the
  dataset-normalized score's mean +- 95% CI over seeds, the paper's number in brackets, and
  "k/n rising" where k of the cell's n seeds end "still rising" by the plateau rule;
- the same in D4RL-normalized points, Figure 2, the paired and sign tests (paired.md);
- the still-rising jobs with their curves, the per-seed scores, and the cost by method
  (wall time per job, of it evaluating: each epoch's env steps over its env-steps/s).
The prose between the `findings` markers is written by hand and kept when the page is rebuilt.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import statistics
import sys
from collections import defaultdict
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from publish_results import write_atomic  # noqa: E402

BEGIN, END = "<!-- findings:begin -->", "<!-- findings:end -->"
PLACEHOLDER = "(Written by hand once the grid has finished: where the paper's claims hold on pdt's data and where they do not, with the numbers.)"

METHODS = [
    ("pdt", "PDT (stop-gradient RTG head)"),
    ("pdt-joint", "PDT, Eq. 2 (`pdt-joint`)"),
    ("dt", "DT"),
    ("bc", "BC (pool)"),
    ("cql", "CQL"),
    ("cql-bc", "CQL+BC"),
]
LABELS = ["10", "25", "full"]
ORDER = {m: i for i, (m, _) in enumerate(METHODS)}


def md_table(header: list[str], rows: list[list[str]], right_from: int = 1) -> list[str]:
    align = ["---" if i < right_from else "---:" for i in range(len(header))]
    return ["| " + " | ".join(r) + " |" for r in [header, align] + rows]


def label_key(labels) -> str:
    """raw/'s labels ('10', 'all', None) as table.csv names them ('10', 'full', 'pool')."""
    return "pool" if labels is None else ("full" if labels == "all" else str(labels))


def plateau_verdicts(text: str) -> dict[str, str]:
    """job -> verdict, from plateau.md's table."""
    out = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0] not in ("job", "") and not cells[0].startswith("---"):
            out[cells[0]] = cells[2]
    return out


def load(src: Path):
    raw = {}
    for p in sorted((src / "raw").glob("*.json")):
        raw[p.stem] = json.loads(p.read_text())
    table = {}
    with (src / "table.csv").open() as f:
        for r in csv.DictReader(f):
            table[(r["dataset"], r["method"], r["labels"])] = r
    verdicts = plateau_verdicts((src / "plateau.md").read_text())
    status = json.loads((src / "status.json").read_text())
    return raw, table, verdicts, status


def rising_marks(raw: dict, verdicts: dict) -> dict:
    """(dataset, method, labels) -> (seeds still rising, seeds judged)."""
    marks = defaultdict(lambda: [0, 0])
    for job, verdict in verdicts.items():
        cell = (raw.get(job) or {}).get("cell")
        if not cell:
            continue
        m = marks[(cell["dataset"], cell["method"], label_key(cell["labels"]))]
        m[1] += 1
        m[0] += verdict == "still rising"
    return marks


def fmt(mean: str, ci: str, digits: int) -> str:
    if not mean:
        return "—"
    text = f"{float(mean):.{digits}f}"
    return text + (f" ± {float(ci):.{digits}f}" if ci else " (1 seed)")


def score_rows(table: dict, marks: dict, datasets: list[str], d4rl: bool) -> list[list[str]]:
    rows = []
    for ds in datasets:
        for lab in LABELS:
            row = [ds, lab]
            any_cell = False
            for method, _ in METHODS:
                cell = (ds, method, "pool" if method == "bc" else lab)
                r = table.get(cell)
                if r is None:
                    row.append("")
                    continue
                if d4rl:
                    text = fmt(r["d4rl_normalized_mean"], r["d4rl_normalized_ci95"], 1)
                else:
                    text = fmt(r["dataset_normalized_mean"], r["dataset_normalized_ci95"], 2)
                    if r["paper"]:
                        text += f" [{float(r['paper']):.2f}]"
                any_cell |= bool(r["dataset_normalized_mean"]) or bool(r["paper"])
                k, n = marks.get(cell, (0, 0))
                if k:
                    text += f" ↑{k}/{n}"
                row.append(text)
            if any_cell:
                rows.append(row)
    return rows


def per_seed(raw: dict) -> list[str]:
    by_cell = defaultdict(dict)
    for job in raw.values():
        cell, score = job.get("cell"), job.get("score")
        if cell and score:
            key = (cell["dataset"], cell["method"], label_key(cell["labels"]))
            by_cell[key][cell["seed"]] = score["d4rl_normalized_mean"]
    seeds = sorted({s for v in by_cell.values() for s in v})
    rows = []
    for (ds, method, lab) in sorted(by_cell, key=lambda k: (k[0], ORDER.get(k[1], 99), k[2])):
        v = by_cell[(ds, method, lab)]
        rows.append([ds, method, lab] + [f"{v[s]:.1f}" if s in v else "—" for s in seeds])
    return md_table(["dataset", "method", "labels"] + [f"seed {s}" for s in seeds], rows,
                    right_from=3)


def cost(raw: dict) -> list[str]:
    """Median wall time per finished job by method, budget and environment; of it evaluating."""
    groups = defaultdict(list)
    envs = []
    for job in raw.values():
        spec = job["job"]
        kind = spec["job"]
        method = (job.get("cell") or {}).get("method", kind)
        env = str(spec.get("data") or "").removeprefix("pdt/").split("-")[0] or "-"
        epochs = (spec.get("protocol") or {}).get("epochs")
        steps = ((spec.get("config") or {}).get("train") or {}).get("steps")
        budget = (f"{epochs['count']} x {epochs['steps']:,}" if epochs
                  else (f"{steps:,} steps" if steps else "-"))
        evaluating = sum(e["env_steps"] / e["env_steps_per_s"] for e in job.get("epochs", [])
                         if e.get("env_steps") and e.get("env_steps_per_s"))
        # A job resumed after an interruption times only its last stretch.
        if job.get("wall_time") and not job.get("resumed_from"):
            groups[(method, budget, env)].append((job["wall_time"], evaluating))
            envs += [env] if env not in envs else []
    rows = []
    for method, budget in sorted({k[:2] for k in groups}, key=lambda k: (ORDER.get(k[0], -1), k[1])):
        row, n = [method, budget], 0
        for env in envs:
            xs = groups.get((method, budget, env))
            if not xs:
                row.append("")
                continue
            walls = [w for w, _ in xs]
            n += len(xs)
            share = sum(e for _, e in xs) / sum(walls)
            row.append(f"{statistics.median(walls):,.0f} s" + (f" ({share:.0%})" if share else ""))
        rows.append(row[:2] + [str(n)] + row[2:])
    return md_table(["job", "budget (epochs x steps)", "finished"] + envs, rows, right_from=2)


def late_trend(job: dict) -> float | None:
    """The least-squares slope of the last five epochs' D4RL scores, times four."""
    ys = [e["d4rl_normalized_mean"] for e in job.get("epochs", [])][-5:]
    if len(ys) < 5:
        return None
    mean = sum(ys) / 5
    return 4 * sum((i - 2) * (y - mean) for i, y in enumerate(ys)) / 10


def busy_hours(raw: dict) -> tuple[float, int] | None:
    """Hours in which at least one job ran (the union of the jobs' [finished_at - wall_time,
    finished_at]), and the sittings: stretches with no gap over 10 minutes."""
    spans = sorted((end - job["wall_time"], end) for job in raw.values()
                   if job.get("finished_at") and job.get("wall_time")
                   for end in [datetime.fromisoformat(job["finished_at"]).timestamp()])
    if not spans:
        return None
    total, sittings = 0.0, 1
    start, stop = spans[0]
    for a, b in spans[1:]:
        if a > stop:
            total += stop - start
            sittings += a - stop > 600
            start, stop = a, b
        else:
            stop = max(stop, b)
    return (total + stop - start) / 3600, sittings


def page(src: Path, out: Path, kept: str) -> str:
    raw, table, verdicts, status = load(src)
    # plateau.md also judges the jobs still running at publication (their partial curves).
    verdicts = {j: v for j, v in verdicts.items() if j in raw}
    marks = rising_marks(raw, verdicts)
    datasets = list(dict.fromkeys(ds for ds, _, _ in table))
    rel = os.path.relpath(src, out.parent)
    name = status["experiment"]
    done = status["finished"] == status["jobs"]
    cost_lines = cost(raw)
    cpu_s = sum(job.get("wall_time") or 0 for job in raw.values())
    lines = [f"# Table 1 on two cores ({name})", ""]
    if done:
        lines += [f"All {status['jobs']} jobs of `experiments/{name}.toml` have finished "
                  f"({status['scored_jobs']} scored)."]
    else:
        lines += [f"**Running: {status['finished']} of {status['jobs']} jobs finished "
                  f"({status['scored_finished']} of {status['scored_jobs']} scored).** "
                  "The tables hold the finished cells only; they are not a result until the "
                  "grid has run to the end."]
    busy = busy_hours(raw)
    ran = (f"; the grid has run for {busy[0]:.1f} hours of wall time with `--jobs 2`, in {busy[1]} "
           "sittings, often beside builds and the test suite" if busy else "")
    lines += ["", f"Finished jobs took {cpu_s / 3600:.1f} CPU-hours (one thread each){ran}; the "
              "cost table below splits the time by method.", "",
              "Rows named `pdt/...` are pdt's regenerations of D4RL's datasets in MuJoCo "
              "(`pdt datasets`), not D4RL's files. The bracketed numbers are the paper's Table 1 "
              "on D4RL's files (its PDT is Eq. 2), for orientation, not a like-for-like "
              "comparison.", "", "## What the numbers say", "", BEGIN, kept.strip(), END, ""]
    header = ["dataset", "labels"] + [title for _, title in METHODS]
    lines += ["## Table 1: score over the dataset's best trajectory return", "",
              "Mean over seeds ± the 95% confidence interval (Student t), the paper's number in "
              "brackets. ↑k/n: k of the cell's n seeds are \"still rising\" by the plateau rule "
              "(docs/BUDGET.md): read those cells with their curves (below). BC trains on the "
              "reward-free pool, the same at every label size.", ""]
    lines += md_table(header, score_rows(table, marks, datasets, d4rl=False), right_from=2)
    lines += ["", "## D4RL-normalized score (x100)", ""]
    lines += md_table(header, score_rows(table, marks, datasets, d4rl=True), right_from=2)
    lines += ["", "## Figure 2", "", f"![Figure 2]({rel}/fig2.png)", "",
              f"Per dataset: ![bars]({rel}/bars.png)", ""]
    paired = (src / "paired.md").read_text().split("\n", 1)[1].strip()
    lines += ["## Paired tests", "", paired, ""]
    rising = sorted(j for j, v in verdicts.items() if v == "still rising")
    trends = {j: late_trend(raw[j]) for j in rising if j in raw}
    flat_late = sum(t is not None and abs(t) <= 1.0 for t in trends.values())
    lines += ["## Still rising", "",
              f"{len(rising)} of the {len(verdicts)} judged jobs end \"still rising\" by the "
              f"rule ([plateau.md]({rel}/plateau.md) has every verdict and its numbers). With 10 "
              "epochs per cell the rule's rise, `w(10) - w(5)`, is the mean of epochs 6-10 less "
              "that of epochs 1-5, so a run that climbed early and is level since reads as "
              "rising. Beside the verdict, not instead of it: the *late trend*, the least-squares "
              "slope over the last five epochs times four (the rise a straight line through them "
              f"makes from the first to the last); {flat_late} of these {len(trends)} jobs have a "
              "late trend within ±1 point.", ""]
    rows = []
    for j in rising:
        job = raw.get(j, {})
        last5 = [e["d4rl_normalized_mean"] for e in job.get("epochs", [])][-5:]
        curve = f"[curve]({rel}/curves/{j}.png)" if (src / "curves" / f"{j}.png").exists() else ""
        t = trends.get(j)
        rows.append([j, ", ".join(f"{x:.1f}" for x in last5),
                     "" if t is None else f"{t:+.1f}", curve])
    lines += md_table(["job", "last five epochs (D4RL)", "late trend", ""], rows, right_from=2)
    lines += ["", "## Per seed (D4RL-normalized)", "",
              f"Every job's epochs, losses and machine are in [raw/]({rel}/raw/).", ""]
    lines += per_seed(raw)
    lines += ["", "## Cost", "", "The median wall time of a finished job, one thread, two jobs "
              "at once, by environment; in brackets the share of it spent evaluating (each "
              "epoch's env steps over its env-steps/s). Jobs that ran beside builds or the test "
              "suite took up to 4x longer: medians, not sums, are the costs. Jobs resumed after an "
              "interruption time only their last stretch and are left out.", ""]
    lines += cost_lines
    lines += ["", "## Reproduce", "", "```", f"pdt experiment experiments/{name}.toml --jobs 2",
              f".venv/bin/python scripts/publish_results.py runs/{name} --pdt target/release/pdt",
              f".venv/bin/python scripts/results_page.py docs/results/{name}", "```", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("published", type=Path, help="what publish_results.py wrote (docs/results/NAME)")
    ap.add_argument("--out", type=Path, help="default: the directory's name + .md beside it")
    args = ap.parse_args()
    src = args.published
    for need in ("table.csv", "paired.md", "plateau.md", "status.json", "raw"):
        if not (src / need).exists():
            raise SystemExit(f"error: {src / need} is missing: run scripts/publish_results.py first")
    out = args.out or src.parent / f"{src.name}.md"
    kept = PLACEHOLDER
    if out.exists():
        m = re.search(re.escape(BEGIN) + r"(.*?)" + re.escape(END), out.read_text(), re.S)
        if m and m.group(1).strip():
            kept = m.group(1)
    write_atomic(out, page(src, out, kept).encode())
    print(out)


if __name__ == "__main__":
    main()
