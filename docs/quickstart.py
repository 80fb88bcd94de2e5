#!/usr/bin/env python3
"""pdt from Python in two minutes: the paper's question on a small dataset.

    pip install "pdt-py[gym]" matplotlib      # or, in a checkout: just wheel
    python docs/quickstart.py [OUT_DIR]       # default: out/quickstart

1. Builds a small registry dataset: pdt/halfcheetah-medium-v0, pdt's regeneration of D4RL's
   halfcheetah-medium in MuJoCo (the shipped SAC policy), cut to 30 trajectories.
2. Pre-trains a small Decision Transformer on it without reading a reward.
3. Fine-tunes it on 10 reward-labelled trajectories (PDT: actions plus the RTG head), and
   trains the Decision Transformer from scratch on the same 10 (DT), both scored after every
   epoch by the paper's protocol.
4. Evaluates both checkpoints in MuJoCo and draws the learning curves and the scores into
   OUT_DIR/curves.png and OUT_DIR/scores.png (py/README.md shows them).

The budgets are a demo's, far below the paper's (docs/BUDGET.md says what converges); episodes
are cut at 300 steps, so the D4RL-normalized scores are those of 300-step episodes.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

import matplotlib

matplotlib.use("Agg")  # files, not windows
import matplotlib.pyplot as plt  # noqa: E402

import pdt  # noqa: E402

MODEL: Dict[str, Any] = dict(embed_dim=64, n_layer=2, n_head=1, context=10, rtg_bins=32,
                             batch_size=32, lr=3e-4, warmup_steps=50, log_every=20,
                             save_every=10_000, seed=0)
PROTOCOL: Dict[str, Any] = dict(eval_episodes=3, epochs=5, steps_per_epoch=100, max_steps=300)


def losses(run_dir: str) -> List[Dict[str, Any]]:
    """The training lines of a run's metrics.jsonl (its epoch lines carry ``eval``)."""
    lines = [json.loads(l) for l in Path(run_dir, "metrics.jsonl").read_text().splitlines()]
    return [m for m in lines if "loss_action" in m]


def main(out: Path) -> None:
    started = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)

    name = "pdt/halfcheetah-medium-v0"
    built = pdt.datasets.build(name, transitions=30_000, dir=out / "datasets")
    data = pdt.Dataset(built.path)
    print(f"{name}: {len(data)} trajectories, {data.info['n_transitions']} transitions "
          f"({built.seconds:.1f} s to build)")

    pre = pdt.pretrain(data, out / "pre.mpk", steps=1500, force=True, **MODEL)
    print(f"pre-trained reward-free: {pre.steps} steps, action loss {pre.loss_action:.4f}")

    ft = pdt.finetune(out / "pre.mpk", data, out / "pdt.mpk", trajectories=10, force=True,
                      **{**MODEL, **PROTOCOL})
    dt = pdt.train_dt(data, out / "dt.mpk", trajectories=10, force=True,
                      **{**MODEL, **PROTOCOL})
    runs = {"PDT (pre-train + 10 labels)": ft, "DT (10 labels)": dt}

    fig, (ax_loss, ax_score) = plt.subplots(1, 2, figsize=(10, 3.6))
    for label, s in runs.items():
        lines = losses(s.run_dir)
        ax_loss.plot([m["step"] for m in lines], [m["loss_action"] for m in lines], label=label)
        ax_score.plot([e.epoch for e in s.epochs], [e.d4rl_normalized_mean for e in s.epochs],
                      marker="o", label=label)
    ax_loss.set(xlabel="fine-tuning step", ylabel="action MSE", title="Training loss")
    ax_score.set(xlabel="epoch", ylabel="D4RL-normalized (300-step episodes)",
                 title="Score by epoch (3 episodes each)")
    for ax in (ax_loss, ax_score):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=100)

    scores = {label: pdt.evaluate(s.checkpoint, episodes=5, seed=100, max_steps=300)
              for label, s in runs.items()}
    fig, ax = plt.subplots(figsize=(5, 3.6))
    labels = list(scores)
    bars = ax.bar(labels, [e.return_mean for e in scores.values()],
                  yerr=[e.return_std for e in scores.values()], capsize=4,
                  color=["tab:blue", "tab:orange"])
    ax.bar_label(bars, [f"{e.d4rl_normalized_mean:.1f} D4RL" for e in scores.values()],
                 label_type="center", color="white")
    ax.set(ylabel="return (300-step episodes), mean +- std", title="Evaluation: 5 episodes each")
    ax.tick_params(axis="x", labelsize=8)
    fig.tight_layout()
    fig.savefig(out / "scores.png", dpi=100)

    for label, e in scores.items():
        print(f"{label}: return {e.return_mean:.1f} +- {e.return_std:.1f}, "
              f"D4RL-normalized {e.d4rl_normalized_mean:.1f} (protocol score "
              f"{runs[label].score.d4rl_normalized_mean if runs[label].score else float('nan'):.1f})")
    print(f"wrote {out / 'curves.png'} and {out / 'scores.png'} in "
          f"{time.monotonic() - started:.0f} s")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("out/quickstart"))
