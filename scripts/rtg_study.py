#!/usr/bin/env python3
"""The fine-tuning study of docs/SCIENCE.md: what keeps the pre-trained action skill while the
RTG head learns. Every number in that page comes from this script.

    python scripts/rtg_study.py --pdt target/release/pdt --out out/study data
    python scripts/rtg_study.py --pdt target/release/pdt --out out/study tune
    python scripts/rtg_study.py --pdt target/release/pdt --out out/study confirm
    python scripts/rtg_study.py --out out/study table tune

Each cell (dataset, labelled trajectories, subset seed, variant) is one `pdt finetune` (or
`pdt train dt`) and one `pdt eval`, appended as a JSON line to OUT/results.jsonl; cells
already there are skipped, so a stopped study resumes. Cells run two at a time, one thread each
(the numbers are reproducible for that thread count).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

CONFIG = "configs/demo.toml"
PRETRAIN_STEPS = 4000
FINETUNE_STEPS = 2000
EPISODES = 10
SEEDS = (0, 1, 2)
# DT's fixed targets: Chen et al.'s for hopper (as issue 12 measured), halfcheetah and walker2d.
TARGET = {"hopper": 3600, "halfcheetah": 6000, "walker2d": 5000}

# name -> `pdt collect` arguments; `None`: the dataset shipped in datasets/.
DATASETS = {
    "hopper-medium": ["hopper", "--quality", "medium", "--episodes", "50", "--seed", "1"],
    "halfcheetah-medium-expert": ["halfcheetah", "--quality", "medium-expert", "--episodes", "50", "--seed", "1"],
    "halfcheetah-medium": ["halfcheetah", "--quality", "medium", "--episodes", "100", "--seed", "2"],
    "walker2d-medium": ["walker2d", "--quality", "medium", "--episodes", "100", "--seed", "2"],
    "hopper-medium-replay": None,
}
TUNE = ["hopper-medium", "halfcheetah-medium-expert"]
CONFIRM = ["halfcheetah-medium", "walker2d-medium", "hopper-medium-replay"]

# variant -> (what trains, extra training flags, evaluation flags). `{target}` is the env's.
VARIANTS = {
    # DT in Chen et al.'s token order (pdt's default for DT; docs/BASELINES.md) ...
    "dt": ("dt", [], ["--target-return", "{target}"]),
    "no-rtg-head": ("ft", ["--no-rtg-head"], ["--mode", "dt", "--target-return", "{target}"]),
    # The same checkpoints aiming at the whole dataset's best trajectory return: an oracle,
    # read from rewards a semi-supervised user does not have (Chen et al.'s targets are far
    # above what these datasets reach).
    "dt-best": ("same:dt", [], ["--mode", "dt", "--target-return", "{best}"]),
    "no-rtg-head-best": ("same:no-rtg-head", [], ["--mode", "dt", "--target-return", "{best}"]),
    # ... and at the labelled trajectories' best return: what such a user knows, and pdt's
    # default DT target.
    "dt-labelled": ("same:dt", [], ["--mode", "dt", "--target-return", "labelled-best"]),
    # ... and in PDT's, the action read at R_t (DT's order before pdt took Chen et al.'s).
    "dt-sf": ("dt", ["--token-order", "state-first"], ["--target-return", "{target}"]),
    "dt-sf-best": ("same:dt-sf", [], ["--mode", "dt", "--target-return", "{best}"]),
    "dt-sf-labelled": ("same:dt-sf", [], ["--mode", "dt", "--target-return", "labelled-best"]),
    "no-rtg-head-labelled": ("same:no-rtg-head", [], ["--mode", "dt", "--target-return", "labelled-best"]),
    "joint-w1": ("ft", ["--rtg-gradient", "joint", "--rtg-weight", "1"], []),
    "joint-w1-dt-eval": ("same:joint-w1", [], ["--mode", "dt", "--target-return", "{target}"]),
    "joint-w0.1": ("ft", ["--rtg-gradient", "joint", "--rtg-weight", "0.1"], []),
    "joint-w0.01": ("ft", ["--rtg-gradient", "joint", "--rtg-weight", "0.01"], []),
    "joint-w0.001": ("ft", ["--rtg-gradient", "joint", "--rtg-weight", "0.001"], []),
    # The N sweep of `detached` below, for Eq. 2's joint gradient too: at the paper's weight and
    # at the joint gradient's best.
    "joint-w1-n1": ("same:joint-w1", [], ["--rtg-samples", "1"]),
    "joint-w1-n10": ("same:joint-w1", [], ["--rtg-samples", "10"]),
    "joint-w1-n50": ("same:joint-w1", [], ["--rtg-samples", "50"]),
    "joint-w0.001-n1": ("same:joint-w0.001", [], ["--rtg-samples", "1"]),
    "joint-w0.001-n10": ("same:joint-w0.001", [], ["--rtg-samples", "10"]),
    "joint-w0.001-n50": ("same:joint-w0.001", [], ["--rtg-samples", "50"]),
    "clip-each": ("ft", ["--rtg-gradient", "clip-each", "--rtg-weight", "1"], []),
    "normalized-w1": ("ft", ["--rtg-gradient", "normalized", "--rtg-weight", "1"], []),
    "normalized-w0.1": ("ft", ["--rtg-gradient", "normalized", "--rtg-weight", "0.1"], []),
    "detached": ("ft", ["--rtg-gradient", "detached", "--rtg-weight", "1"], []),
    "detached-n1": ("same:detached", [], ["--rtg-samples", "1"]),
    "detached-n10": ("same:detached", [], ["--rtg-samples", "10"]),
    "detached-n50": ("same:detached", [], ["--rtg-samples", "50"]),
    "detached-dt-eval": ("same:detached", [], ["--mode", "dt", "--target-return", "{target}"]),
    "detached-lr1e-4": ("ft", ["--rtg-gradient", "detached", "--lr", "1e-4"], []),
    "detached-warmup500": ("ft", ["--rtg-gradient", "detached", "--warmup-steps", "500"], []),
    "normalized-w1-lr1e-4": ("ft", ["--rtg-gradient", "normalized", "--lr", "1e-4"], []),
    # The bin count is part of the model's shape, so these pre-train their own checkpoint.
    "detached-bins16": ("ft:bins16", ["--rtg-gradient", "detached"], []),
    "detached-bins64": ("ft:bins64", ["--rtg-gradient", "detached"], []),
    # PyTorch's MultiheadAttention initialisation of the query, key and value weights
    # (`qkv_init = "xavier"`), which learns PDT's token order faster (docs/BASELINES.md): its
    # own pre-training, then the default PDT, the ablation and DT in PDT's order.
    "xavier-detached": ("ft:xavier", ["--rtg-gradient", "detached"], []),
    "xavier-detached-n10": ("same:xavier-detached", [], ["--rtg-samples", "10"]),
    "xavier-no-rtg-head": ("ft:xavier", ["--no-rtg-head"], ["--mode", "dt", "--target-return", "{target}"]),
    "xavier-no-rtg-head-labelled": ("same:xavier-no-rtg-head", [], ["--mode", "dt", "--target-return", "labelled-best"]),
    "xavier-dt-sf": ("dt:xavier", ["--token-order", "state-first"], ["--target-return", "{target}"]),
    "xavier-dt-sf-labelled": ("same:xavier-dt-sf", [], ["--mode", "dt", "--target-return", "labelled-best"]),
}
XAVIER_VARIANTS = [v for v in VARIANTS if v.startswith("xavier-")]
TUNE_VARIANTS = [v for v in VARIANTS if v not in XAVIER_VARIANTS]
# The baselines (with the labelled-best and the oracle targets), Eq. 2 as written (joint-w1),
# and both gradient rules at their best weights with the same N sweep (1, 10, 50, and the
# paper's 250: `detached`, `joint-w0.001`).
CONFIRM_VARIANTS = ["dt", "dt-sf", "no-rtg-head", "dt-labelled", "dt-sf-labelled",
                    "no-rtg-head-labelled", "dt-best", "dt-sf-best",
                    "no-rtg-head-best", "joint-w1", "joint-w0.001", "joint-w0.001-n1",
                    "joint-w0.001-n10", "joint-w0.001-n50", "detached", "detached-n1",
                    "detached-n10", "detached-n50"]

lock = threading.Lock()


def run(cmd, log):
    with open(log, "a") as f:
        f.write("$ " + " ".join(map(str, cmd)) + "\n")
        f.flush()
        r = subprocess.run(list(map(str, cmd)), stdout=subprocess.PIPE, stderr=f, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{cmd[1]} failed (exit {r.returncode}); see {log}")
    return r.stdout


def env_of(name):
    return name.split("-")[0]


def data(args):
    out = Path(args.out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    for name, collect in DATASETS.items():
        d = out / "data" / name
        if d.exists():
            continue
        if collect is None:
            run([args.pdt, "export", f"datasets/{name}", "-o", out / f"{name}-v2.hdf5", "--force"], out / "log.txt")
        else:
            run([args.pdt, "collect", *collect, "-o", out / f"{name}-v2.hdf5", "--force"], out / "log.txt")
        run([args.pdt, "convert", out / f"{name}-v2.hdf5", "-o", d, "--force"], out / "log.txt")
        info = json.loads(run([args.pdt, "inspect", d, "--json"], out / "log.txt"))
        print(name, info["n_trajectories"], "trajectories", info["n_transitions"], "transitions",
              "D4RL-normalized mean", round(info["d4rl_normalized_return"]["mean"], 1), flush=True)


def config_for(args, model):
    """CONFIG with `model` (a variant's `binsB` or `xavier`) applied: the file and its tag."""
    if model is None:
        return CONFIG, ""
    text = Path(CONFIG).read_text()
    if model == "xavier":
        edited = text.replace("[model]\n", '[model]\nqkv_init = "xavier"\n')
    else:
        bins = int(model[len("bins"):])
        edited = text.replace("rtg_bins = 32", f"rtg_bins = {bins}")
    assert edited != text, model
    config = Path(args.out) / f"{model}.toml"
    with lock:  # whole, before any run reads it
        if not config.exists() or config.read_text() != edited:
            tmp = config.with_suffix(".tmp")
            tmp.write_text(edited)
            tmp.replace(config)
    return config, f"-{model}"


def pretrain(args, name, model=None):
    """The pre-trained checkpoint of `name` (with a variant's change to CONFIG's model)."""
    out = Path(args.out)
    config, tag = config_for(args, model)
    ck = out / "pre" / f"{name}{tag}.mpk"
    # An interrupted pre-training leaves a resumable checkpoint of the steps so far: only a
    # finished one (its marker beside it) counts.
    finished = ck.with_suffix(".finished")
    with lock:
        if not finished.exists():
            ck.parent.mkdir(parents=True, exist_ok=True)
            run([args.pdt, "pretrain", "--data", out / "data" / name, "--steps", PRETRAIN_STEPS,
                 "--config", config, "--threads", "1", "--out", ck, "--force"], out / "log.txt")
            finished.touch()
    return ck


def best_return(args, name):
    """The dataset's best trajectory return (`pdt inspect`), for the oracle target."""
    with lock:
        info = json.loads(run([args.pdt, "inspect", Path(args.out) / "data" / name, "--json"],
                              Path(args.out) / "log.txt"))
    return info["return"]["max"]


def done_cells(out):
    p = Path(out) / "results.jsonl"
    if not p.exists():
        return set()
    return {(r["dataset"], r["n"], r["seed"], r["variant"]) for r in map(json.loads, p.read_text().splitlines())}


ckpt_locks = {}


def checkpoint(args, name, n, seed, variant):
    """The fine-tuned (or DT) checkpoint of one cell, trained unless it is there, and the
    training's `--json` (kept beside it). One lock per checkpoint: evaluation-only variants
    that read it wait for it instead of training it twice."""
    out = Path(args.out)
    what, train_flags, _ = VARIANTS[variant]
    ck = out / "ckpt" / f"{name}-{n}-{seed}-{variant}.mpk"
    with lock:
        ck_lock = ckpt_locks.setdefault(ck, threading.Lock())
    with ck_lock:
        summary = ck.with_suffix(".train.json")
        if ck.exists() and summary.exists():
            return ck, json.loads(summary.read_text())
        ck.parent.mkdir(parents=True, exist_ok=True)
        log = out / "logs" / f"{name}-{n}-{seed}-{variant}.txt"
        log.parent.mkdir(parents=True, exist_ok=True)
        kind, _, model = what.partition(":")
        model = model or None
        common = ["--data", out / "data" / name, "--trajectories", n, "--subset-seed", seed,
                  "--steps", FINETUNE_STEPS, "--config", config_for(args, model)[0],
                  "--threads", "1", "--out", ck, "--force", "--json", *train_flags]
        if kind == "dt":
            cmd = [args.pdt, "train", "dt", *common]
        else:
            cmd = [args.pdt, "finetune", "--checkpoint", pretrain(args, name, model), *common]
        text = run(cmd, log)
        summary.write_text(text)
        return ck, json.loads(text)


def cell(args, name, n, seed, variant):
    out = Path(args.out)
    what, _, eval_flags = VARIANTS[variant]
    target = TARGET[env_of(name)]
    best = best_return(args, name)
    log = out / "logs" / f"{name}-{n}-{seed}-{variant}.txt"
    log.parent.mkdir(parents=True, exist_ok=True)
    if what.startswith("same:"):
        ck, _ = checkpoint(args, name, n, seed, what[5:])
        train = None  # the training's losses belong to the variant that trained it
    else:
        ck, train = checkpoint(args, name, n, seed, variant)
    # Every variant names its N: the study's baseline is the paper's 250, whatever pdt's default.
    if "--mode" not in eval_flags and "--rtg-samples" not in eval_flags:
        eval_flags = [*eval_flags, "--rtg-samples", "250"]
    ev = json.loads(run([args.pdt, "eval", "--checkpoint", ck, "--episodes", EPISODES, "--threads", "1",
                         "--json", *[f.format(target=target, best=best) for f in eval_flags]], log))
    row = {"dataset": name, "n": n, "seed": seed, "variant": variant,
           "d4rl": ev["d4rl_normalized_mean"], "return": ev["return_mean"],
           "mode": ev.get("mode"), "target_return": ev.get("target_return")}
    if train is not None:
        row.update(loss_action=train["loss_action"], loss_rtg=train.get("loss_rtg"),
                   loss_action_early=train.get("loss_action_early"),
                   loss_action_late=train.get("loss_action_late"))
    with lock:
        with open(out / "results.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
    print(f"{name:28} n={n:<3} seed={seed} {variant:22} D4RL {row['d4rl']:6.1f}", flush=True)


def grid(args, datasets, sizes, variants):
    done = done_cells(args.out)
    for name in datasets:
        pretrain(args, name)
    todo = [(d, n, s, v) for d in datasets for n in sizes for v in variants for s in SEEDS
            if (d, n, s, v) not in done]
    # Evaluation-only variants wait for the checkpoint they read: run the trained ones first.
    todo.sort(key=lambda c: VARIANTS[c[3]][0].startswith("same:"))
    with ThreadPoolExecutor(args.jobs) as pool:
        for f in [pool.submit(cell, args, *c) for c in todo]:
            f.result()


def table(args, which):
    rows = [json.loads(l) for l in (Path(args.out) / "results.jsonl").read_text().splitlines()]
    datasets = TUNE if which == "tune" else CONFIRM
    rows = [r for r in rows if r["dataset"] in datasets]
    if args.sizes:
        rows = [r for r in rows if str(r["n"]) in args.sizes.split(",")]
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in rows)]
    cols = sorted({(r["dataset"], r["n"]) for r in rows}, key=lambda c: (datasets.index(c[0]), c[1]))
    # Mean and population std over subset seeds per column; the last column is the mean of the
    # columns' means (every dataset and size counts once), shown once every seed of every column
    # is in.
    print("| variant | " + " | ".join(f"{d} {n}" for d, n in cols) + " | mean |")
    print("|---|" + "---:|" * (len(cols) + 1))
    for v in variants:
        cells, means, complete = [], [], True
        for d, n in cols:
            xs = [r["d4rl"] for r in rows if (r["dataset"], r["n"], r["variant"]) == (d, n, v)]
            complete &= len(xs) == len(SEEDS)
            if xs:
                means.append(statistics.mean(xs))
                cells.append(f"{means[-1]:.1f} ± {statistics.pstdev(xs):.1f}")
            else:
                cells.append("")
        mean = f"**{statistics.mean(means):.1f}**" if complete else "(incomplete)"
        print(f"| {v} | " + " | ".join(cells) + f" | {mean} |")
    # The training side of the same runs: action MSE over the first and the last fifth of the
    # logged steps, and the final RTG cross-entropy (ln B = 3.47 is a uniform guess over 32 bins).
    print("\n| variant | " + " | ".join(f"{d} {n}: action MSE early -> late, RTG CE" for d, n in cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for v in variants:
        cells = []
        for d, n in cols:
            xs = [r for r in rows if (r["dataset"], r["n"], r["variant"]) == (d, n, v) and r.get("loss_action_early")]
            if not xs:
                cells.append("")
                continue
            m = lambda k: statistics.mean(r[k] for r in xs)
            ce = f", {m('loss_rtg'):.2f}" if xs[0].get("loss_rtg") is not None else ""
            cells.append(f"{m('loss_action_early'):.4f} -> {m('loss_action_late'):.4f}{ce}")
        if any(cells):
            print(f"| {v} | " + " | ".join(cells) + " |")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["data", "tune", "confirm", "table"])
    p.add_argument("which", nargs="?", default="tune")
    p.add_argument("--pdt", default="target/release/pdt")
    p.add_argument("--out", default="out/study")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--variants", default=None, help="comma-separated variants (default: the stage's)")
    p.add_argument("--sizes", default=None, help="comma-separated label sizes")
    p.add_argument("--datasets", default=None)
    args = p.parse_args()
    args.pdt = os.path.abspath(args.pdt)
    pick = lambda s, default: s.split(",") if s else default
    if args.stage == "data":
        data(args)
    elif args.stage == "tune":
        grid(args, pick(args.datasets, TUNE), [int(x) for x in pick(args.sizes, ["10"])],
             pick(args.variants, TUNE_VARIANTS))
    elif args.stage == "confirm":
        grid(args, pick(args.datasets, CONFIRM), [int(x) for x in pick(args.sizes, ["10", "25"])],
             pick(args.variants, CONFIRM_VARIANTS))
    else:
        table(args, args.which)


if __name__ == "__main__":
    sys.exit(main())
