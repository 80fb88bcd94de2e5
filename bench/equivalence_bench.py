#!/usr/bin/env python3
"""Do pdt's DT and CQL learn as independent references do? `just bench equivalence`.

    python bench/equivalence_bench.py [--pdt target/release/pdt] [--seeds 5] [--jobs 2]
                                      [--out out/equivalence] [--only dt|cql] [--table]
                                      [--rerun-pdt]

For each of pdt's halfcheetah- and hopper-medium (`pdt datasets build`; exported to D4RL's HDF5
layout by `pdt export` for the references), 10 labelled trajectories and all, and seeds 0..N-1
(each the training seed and the labelled subset's), it trains
- `pdt train dt` and bench/equivalence/ref_dt.py (CORL's DT recipe in PyTorch), and
- `pdt train cql` and bench/equivalence/ref_cql.py (CORL's CQL recipe in PyTorch),
on the same labelled trajectories (read from pdt's checkpoint), at the same sizes and budget,
scored by the same protocol (10 epochs of 10 episodes from pdt's evaluation seeds, the mean of
the last five; the DT aiming at the labelled trajectories' best return). Each run is one line
of OUT/results.jsonl (finished runs are skipped, so a stopped bench resumes; with --rerun-pdt,
a change to pdt retrains pdt's side of every finished cell against the reference runs already
there, which are deterministic, and the newer line wins); then the
comparison, stated before anything ran (MARGINS):
- final scores: Welch's two-sided t-test, and equivalence when the 90% interval of the
  difference of means lies inside +-SCORE_MARGIN D4RL points (two one-sided tests at 5%);
- learning curves: the same on the log of each logged metric's mean over the last epoch (DT:
  action MSE; CQL: TD loss and Q of the data's actions), against a ratio of CURVE_RATIO.
Prints the tables docs/BASELINES.md shows, and writes OUT/summary.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE / "equivalence"))

import protocol  # noqa: E402

# Stated before the runs (docs/BASELINES.md): what counts as learning alike.
SCORE_MARGIN = 10.0  # D4RL-normalized points
CURVE_RATIO = 1.5  # a metric's mean over the last epoch, pdt's over the reference's

DATASETS = {"pdt/halfcheetah-medium-v0": "halfcheetah", "pdt/hopper-medium-v0": "hopper"}
LABELS = ["10", "all"]
EPOCHS, EVAL_EPISODES = 10, 10

# The budget and sizes both sides use: small nets, so the grid fits two cores.
DT = {"embed_dim": 64, "n_layer": 2, "n_head": 1, "context": 10, "dropout": 0.1,
      "batch_size": 32, "lr": 3e-4, "warmup_steps": 500, "steps_per_epoch": 500, "log_every": 50}
CQL = {"hidden": 64, "layers": 2, "n_actions": 10, "batch_size": 256, "actor_lr": 1e-4,
       "alpha_lr": 1e-4, "critic_lr": 3e-4, "steps_per_epoch": 1000, "log_every": 100}
METRICS = {"dt": ["loss_action"], "cql": ["td_loss", "q_data"]}

lock = threading.Lock()


def sh(cmd, env=None) -> str:
    r = subprocess.run([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       text=True, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd[:3]))} failed: {r.stderr.strip()[-400:]}")
    return r.stdout


def one_thread() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def configs(out: Path) -> dict:
    dt = out / "dt.toml"
    dt.write_text(
        "[model]\n" + "".join(f"{k} = {DT[k]}\n" for k in ("embed_dim", "n_layer", "n_head",
                                                           "context", "dropout"))
        + "[train]\n" + "".join(f"{k} = {DT[k]}\n" for k in ("batch_size", "lr",
                                                            "warmup_steps", "log_every")))
    cql = out / "cql.toml"
    cql.write_text("[cql]\n" + "".join(f"{k} = {CQL[k]}\n" for k in (
        "hidden", "layers", "n_actions", "batch_size", "actor_lr", "alpha_lr", "critic_lr"))
        + f"[train]\nlog_every = {CQL['log_every']}\n")
    return {"dt": dt, "cql": cql}


def metrics_curve(run_dir: Path, names) -> list:
    rows = []
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        v = json.loads(line)
        if "epoch" in v or "step" not in v:
            continue
        rows.append({"step": v["step"], **{n: v[n] for n in names if n in v}})
    return rows


def run_cell(a, cfg, name, labels, seed, method, ref=None) -> None:
    out = Path(a.out)
    env = DATASETS[name]
    key = f"{name.split('/')[1]}-l{labels}-s{seed}-{method}"
    ck = out / "ckpt" / f"{key}.mpk"
    ck.parent.mkdir(parents=True, exist_ok=True)
    budget = DT if method == "dt" else CQL
    cmd = [a.pdt, "train", method, "--data", name, "--trajectories", labels,
           "--subset-seed", seed, "--seed", seed, "--config", cfg[method], "--threads", 1,
           "--epochs", EPOCHS, "--steps-per-epoch", budget["steps_per_epoch"],
           "--eval-episodes", EVAL_EPISODES, "--out", ck, "--force", "--json"]
    summary = json.loads(sh(cmd, one_thread()))
    info = json.loads(sh([a.pdt, "checkpoint", ck, "--json"]))
    labelled = info["dataset"]["labelled"]
    pdt_row = {"impl": "pdt", "method": method, "seed": seed,
               "epochs": [{"epoch": e["epoch"], "return_mean": e["return_mean"],
                           "d4rl": e["d4rl_normalized_mean"]} for e in summary["epochs"]],
               "score": summary["score"]["d4rl_normalized_mean"],
               "curve": metrics_curve(Path(summary["run_dir"]), METRICS[method]),
               "seconds": summary["wall_time"]}
    if method == "dt":
        pdt_row["target_return"] = summary["epochs"][-1].get("target_return")
        pdt_row["token_order"] = info["config"]["model"].get("token_order") or "state-first"
        flags = ["--embed-dim", DT["embed_dim"], "--n-layer", DT["n_layer"], "--n-head",
                 DT["n_head"], "--context", DT["context"], "--dropout", DT["dropout"],
                 "--batch-size", DT["batch_size"], "--lr", DT["lr"], "--warmup-steps",
                 DT["warmup_steps"], "--log-every", DT["log_every"]]
    else:
        flags = ["--hidden", CQL["hidden"], "--layers", CQL["layers"], "--n-actions",
                 CQL["n_actions"], "--batch-size", CQL["batch_size"], "--actor-lr",
                 CQL["actor_lr"], "--alpha-lr", CQL["alpha_lr"], "--critic-lr", CQL["critic_lr"],
                 "--log-every", CQL["log_every"]]
    fresh = ref is None  # a reference run to record beside pdt's (--rerun-pdt keeps the old)
    ref = ref or json.loads(sh([sys.executable, HERE / "equivalence" / f"ref_{method}.py",
                         "--hdf5", out / "data" / f"{name.split('/')[1]}.hdf5", "--env", env,
                         "--labelled", ",".join(map(str, labelled)), "--seed", seed,
                         "--epochs", EPOCHS, "--steps-per-epoch", budget["steps_per_epoch"],
                         "--eval-episodes", EVAL_EPISODES, "--threads", 1, *flags], one_thread()))
    with lock, open(out / "results.jsonl", "a") as f:
        for row in (pdt_row, ref) if fresh else (pdt_row,):
            f.write(json.dumps({"dataset": name, "labels": labels, **row}) + "\n")
    print(f"{name:26} {labels:>3} seed {seed} {method:3}  pdt {pdt_row['score']:6.1f}  "
          f"torch {ref['score']:6.1f}  ({pdt_row['seconds']:.0f} s / {ref['seconds']:.0f} s)",
          flush=True)


def prepare(a) -> dict:
    out = Path(a.out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    for name in DATASETS:
        h5 = out / "data" / f"{name.split('/')[1]}.hdf5"
        if not h5.exists():
            sh([a.pdt, "datasets", "build", name])
            path = sh([a.pdt, "datasets", "path", name]).strip()
            sh([a.pdt, "export", path, "-o", h5, "--force"])
    return configs(out)


def last_epoch_mean(curve, metric, steps_per_epoch) -> float:
    last = max(r["step"] for r in curve)
    vals = [r[metric] for r in curve if r["step"] > last - steps_per_epoch and metric in r]
    return float(np.mean(vals))


def compare(out: Path) -> dict:
    rows = [json.loads(l) for l in (out / "results.jsonl").read_text().splitlines()]
    cells = {}
    for r in rows:
        cells.setdefault((r["method"], r["dataset"], r["labels"]), {}).setdefault(
            r["impl"], {})[r["seed"]] = r
    result = []
    for (method, name, labels), by in sorted(cells.items()):
        seeds = sorted(set(by.get("pdt", {})) & set(by.get("torch", {})))
        if len(seeds) < 2:
            continue
        pick = lambda impl, f: [f(by[impl][s]) for s in seeds]  # noqa: E731
        entry = {"method": method, "dataset": name, "labels": labels, "seeds": len(seeds),
                 "pdt": pick("pdt", lambda r: r["score"]),
                 "torch": pick("torch", lambda r: r["score"])}
        entry["score"] = protocol.welch(entry["pdt"], entry["torch"], SCORE_MARGIN)
        spe = (DT if method == "dt" else CQL)["steps_per_epoch"]
        entry["epochs"] = {impl: np.mean(pick(impl, lambda r: [e["d4rl"] for e in r["epochs"]]),
                                         axis=0).tolist() for impl in ("pdt", "torch")}
        entry["curves"] = {}
        for m in METRICS[method]:
            vals = {impl: pick(impl, lambda r: last_epoch_mean(r["curve"], m, spe))
                    for impl in ("pdt", "torch")}
            logs = {k: [math.log(abs(x) + 1e-12) for x in v] for k, v in vals.items()}
            entry["curves"][m] = {**vals, **protocol.welch(logs["pdt"], logs["torch"],
                                                           math.log(CURVE_RATIO))}
        result.append(entry)
    return {"score_margin": SCORE_MARGIN, "curve_ratio": CURVE_RATIO, "cells": result}


def table(summary: dict) -> str:
    lines = ["| method | dataset | labels | seeds | pdt | PyTorch reference | difference (90% CI) "
             f"| Welch p | equivalent (±{summary['score_margin']:g}) |",
             "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for c in summary["cells"]:
        s = c["score"]
        sd = lambda v: np.std(v, ddof=1)  # noqa: E731
        lines.append(
            f"| {c['method']} | {c['dataset']} | {c['labels']} | {c['seeds']} "
            f"| {np.mean(c['pdt']):.1f} ± {sd(c['pdt']):.1f} "
            f"| {np.mean(c['torch']):.1f} ± {sd(c['torch']):.1f} "
            f"| {s['diff']:+.1f} ({s['ci90'][0]:+.1f}, {s['ci90'][1]:+.1f}) | {s['p']:.2f} "
            f"| {'yes' if s['equivalent'] else 'no'} |")
    lines += ["", "| method | dataset | labels | metric (last epoch) | pdt | PyTorch reference "
              f"| ratio (90% CI) | Welch p | within ×{summary['curve_ratio']:g} |",
              "|---|---|---|---|---:|---:|---:|---:|---|"]
    for c in summary["cells"]:
        for m, v in c["curves"].items():
            lo, hi = (math.exp(x) for x in v["ci90"])
            lines.append(
                f"| {c['method']} | {c['dataset']} | {c['labels']} | {m} "
                f"| {np.mean(v['pdt']):.4g} | {np.mean(v['torch']):.4g} "
                f"| {math.exp(v['diff']):.2f} ({lo:.2f}, {hi:.2f}) | {v['p']:.2f} "
                f"| {'yes' if v['equivalent'] else 'no'} |")
    lines += ["", "| method | dataset | labels | impl | D4RL by epoch (mean over seeds) |",
              "|---|---|---|---|---|"]
    for c in summary["cells"]:
        for impl in ("pdt", "torch"):
            eps = ", ".join(f"{x:.1f}" for x in c["epochs"][impl])
            lines.append(f"| {c['method']} | {c['dataset']} | {c['labels']} | {impl} | {eps} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pdt", type=Path, default=REPO / "target" / "release" / "pdt")
    ap.add_argument("--out", default=str(REPO / "out" / "equivalence"))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2, help="runs at once, one thread each")
    ap.add_argument("--only", choices=["dt", "cql"], default=None)
    ap.add_argument("--table", action="store_true", help="only compare what has run")
    ap.add_argument("--rerun-pdt", action="store_true",
                    help="retrain pdt's side of finished cells, keeping their reference runs")
    a = ap.parse_args(argv)
    a.pdt = a.pdt.resolve()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if not a.table:
        cfg = prepare(a)
        done = {}
        if (out / "results.jsonl").exists():
            for l in (out / "results.jsonl").read_text().splitlines():
                r = json.loads(l)
                if r["impl"] == "torch":
                    done[(r["dataset"], r["labels"], r["seed"], r["method"])] = r
        methods = [a.only] if a.only else ["dt", "cql"]
        cells = [(n, l, s, m) for m in methods for n in DATASETS for l in LABELS
                 for s in range(a.seeds)]
        todo = [(*c, done[c]) if a.rerun_pdt else c for c in cells
                if (c in done) == a.rerun_pdt]
        with ThreadPoolExecutor(a.jobs) as pool:
            for f in [pool.submit(run_cell, a, cfg, *c) for c in todo]:
                f.result()
    summary = compare(out)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(table(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
