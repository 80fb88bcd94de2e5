#!/usr/bin/env python3
"""Which kitchen tasks each method's policies did: for every scored job of an experiment's runs
directory, the evaluation episodes of its scored epochs (the last five, as the score), per task
the share of episodes that did it (at any point, in any order), averaged over seeds, as a
Markdown table.

    python scripts/task_rates.py runs/cpu-kitchen [--epochs 5]

Under the paper's ordered labels a policy that does the kettle but never the microwave first
scores 0; this table shows what it did instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

# The paper's kitchen tracks its four target tasks (the others are not the env's tasks).
TASKS = ["microwave", "kettle", "light switch", "slide cabinet"]


def job_rates(metrics: Path, epochs: int) -> dict[str, float] | None:
    evals = [json.loads(line)["eval"] for line in metrics.read_text().splitlines()
             if line.startswith('{"epoch"')]
    episodes = [e for ev in evals[-epochs:] for e in ev["episodes"]]
    if not episodes or "tasks" not in episodes[0]:
        return None
    return {t: sum(t in e["tasks"] for e in episodes) / len(episodes) for t in TASKS}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path)
    ap.add_argument("--epochs", type=int, default=5)
    args = ap.parse_args()
    plan = json.loads((args.runs / "plan.json").read_text())
    cells: dict[tuple[str, str], list[dict[str, float]]] = defaultdict(list)
    for job in plan["jobs"]:
        cell = job["cell"]
        metrics = args.runs / job["id"] / "metrics.jsonl"
        if cell is None or not (args.runs / job["id"] / "summary.json").is_file():
            continue
        rates = job_rates(metrics, args.epochs)
        if rates is not None:
            labels = "pool" if cell["labels"] is None else str(cell["labels"])
            cells[(cell["method"], labels)].append(rates)
    print("| method | labels | seeds | " + " | ".join(TASKS) + " |")
    print("|---|---|---|" + "---|" * len(TASKS))
    for (method, labels), runs in sorted(cells.items()):
        mean = {t: sum(r[t] for r in runs) / len(runs) for t in TASKS}
        print(f"| {method} | {labels} | {len(runs)} | "
              + " | ".join(f"{100 * mean[t]:.0f}%" for t in TASKS) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
