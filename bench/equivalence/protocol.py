"""What the equivalence references share with pdt: the data (a pdt dataset exported to D4RL's
HDF5 layout by `pdt export`, read with h5py), the labelled trajectories (read from pdt's own
checkpoint, so both sides train on the same ones), the evaluation protocol (paper 4.1.2: E
epochs of `eval_episodes` rollouts, the score the mean of the last five) with pdt's evaluation
seeds, and D4RL's normalisation. Nothing here is an algorithm; ref_dt.py and ref_cql.py are.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Sequence

import gymnasium as gym
import h5py
import numpy as np

# D4RL's reference returns (SPEC.md §2; pdt-data's env.rs holds the same table).
REF = {"halfcheetah": (-280.178953, 12135.0), "hopper": (-20.272305, 3234.3),
       "walker2d": (1.629008, 4592.3)}
GYM_ID = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}


def d4rl_normalized(env: str, ret: float) -> float:
    lo, hi = REF[env]
    return 100.0 * (ret - lo) / (hi - lo)


def epoch_seed(seed: int, epoch: int) -> int:
    """pdt_job::epoch_seed: episode i of `epoch` in a run seeded `seed` resets with this + i."""
    return (seed << 32) | ((epoch % (1 << 16)) << 16)


@dataclass
class Trajectory:
    observations: np.ndarray  # (T, obs) float32
    actions: np.ndarray  # (T, act) float32
    rewards: np.ndarray  # (T,) float32
    next_observations: np.ndarray  # (T, obs) float32
    terminals: np.ndarray  # (T,) float32

    @property
    def ret(self) -> float:
        return float(self.rewards.astype(np.float64).sum())


@dataclass
class Data:
    trajectories: List[Trajectory]
    #: Over every observation of the dataset (reward-free information, as pdt uses).
    obs_mean: np.ndarray
    obs_std: np.ndarray

    def labelled(self, indices: Sequence[int]) -> List[Trajectory]:
        return [self.trajectories[i] for i in indices]


def load(hdf5: str) -> Data:
    """A D4RL file split where `terminals | timeouts`, as pdt convert splits it."""
    with h5py.File(hdf5, "r") as f:
        obs = f["observations"][:].astype(np.float32)
        act = f["actions"][:].astype(np.float32)
        rew = f["rewards"][:].astype(np.float32)
        term = f["terminals"][:].astype(bool)
        tout = f["timeouts"][:].astype(bool)
        nxt = f["next_observations"][:].astype(np.float32)
    ends = [int(e) for e in np.flatnonzero(term | tout)]
    if not ends or ends[-1] != len(rew) - 1:
        ends.append(len(rew) - 1)  # a trailing piece, kept as pdt keeps it (truncated)
    trajs, start = [], 0
    for e in ends:
        sl = slice(start, e + 1)
        trajs.append(Trajectory(obs[sl], act[sl], rew[sl], nxt[sl], term[sl].astype(np.float32)))
        start = e + 1
    return Data(trajs, obs.mean(0), obs.std(0))


def labelled_indices(checkpoint_json: str) -> List[int]:
    """The labelled trajectories of a pdt run (`pdt checkpoint CKPT --json`)."""
    return list(json.loads(checkpoint_json)["dataset"]["labelled"])


def evaluate(env: str, seed: int, epoch: int, episodes: int,
             act: Callable[[np.ndarray, int, np.ndarray], np.ndarray],
             reset: Callable[[int], None],
             observe: Callable[[np.ndarray, np.ndarray], None]) -> Dict[str, float]:
    """Runs `episodes` episodes side by side, from pdt's evaluation seeds for (seed, epoch).

    `reset(n)` starts a policy's state for n episodes; `act(obs, t, live)` gives the actions
    of the live episodes at step t; `observe(rewards, live)` passes the rewards of the step.
    """
    envs = [gym.make(GYM_ID[env]) for _ in range(episodes)]
    base = epoch_seed(seed, epoch)
    obs = np.stack([e.reset(seed=base + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
    reset(episodes)
    live = np.ones(episodes, dtype=bool)
    returns = np.zeros(episodes)
    t = 0
    while live.any():
        idx = np.flatnonzero(live)
        actions = act(obs[idx], t, live)
        rewards = np.zeros(episodes, dtype=np.float32)
        for k, i in enumerate(idx):
            o, r, terminated, truncated, _ = envs[i].step(actions[k])
            obs[i] = o
            rewards[i] = r
            returns[i] += r
            if terminated or truncated:
                live[i] = False
        observe(rewards, live)
        t += 1
    mean = float(returns.mean())
    return {"epoch": epoch, "return_mean": mean, "d4rl": d4rl_normalized(env, mean)}


def arguments(doc: str, steps_per_epoch: int, log_every: int) -> argparse.ArgumentParser:
    """The flags every reference takes: the data, the labels, the seed and the budget."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--hdf5", required=True)
    p.add_argument("--env", required=True, choices=sorted(REF))
    p.add_argument("--labelled", required=True, help="trajectory indices, comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--steps-per-epoch", type=int, default=steps_per_epoch)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--log-every", type=int, default=log_every)
    p.add_argument("--threads", type=int, default=1)
    return p


def setup(a) -> "tuple[np.random.Generator, Data, List[Trajectory]]":
    """Threads and seeds (torch's, then the batches' generator), the data and its labelled
    trajectories, in the order both references draw them."""
    import torch

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    data = load(a.hdf5)
    return rng, data, data.labelled([int(i) for i in a.labelled.split(",")])


def run(a, method: str, update: Callable[[bool], "Dict[str, float] | None"],
        act: Callable[[np.ndarray, int, np.ndarray], np.ndarray],
        reset: Callable[[int], None] = lambda n: None,
        observe: Callable[[np.ndarray, np.ndarray], None] = lambda r, live: None,
        training: Callable[[bool], None] = lambda on: None, **extra) -> None:
    """The protocol's loop: each epoch `a.steps_per_epoch` calls of `update(log)` (the step's
    metrics when `log`, every `a.log_every` steps), then an evaluation; `training(on)` switches
    dropout around it. Prints the one JSON line the driver reads."""
    curve, epochs, started, step = [], [], time.monotonic(), 0
    for epoch in range(1, a.epochs + 1):
        training(True)
        for _ in range(a.steps_per_epoch):
            step += 1
            metrics = update(step % a.log_every == 0)
            if metrics is not None:
                curve.append({"step": step, **metrics})
        training(False)
        epochs.append(evaluate(a.env, a.seed, epoch, a.eval_episodes, act, reset, observe))
    print(json.dumps({"impl": "torch", "method": method, "seed": a.seed, **extra,
                      "epochs": epochs, "score": score(epochs), "curve": curve,
                      "seconds": time.monotonic() - started}))


def score(epochs: List[Dict[str, float]]) -> float:
    """The paper's score: the mean D4RL-normalized return of the last five epochs."""
    tail = epochs[-5:]
    return float(np.mean([e["d4rl"] for e in tail]))


def welch(a: Sequence[float], b: Sequence[float], margin: float) -> Dict[str, float]:
    """Welch's two-sided t-test of mean(a) = mean(b), and the 90% interval of the difference
    that two one-sided tests at 5% read against +-`margin` (equivalent when inside)."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    diff = float(a.mean() - b.mean())
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1)) if se > 0 else 1e9
    t = diff / se if se > 0 else 0.0
    p = float(2 * stats.t.sf(abs(t), df))
    half = float(stats.t.ppf(0.95, df) * se)
    lo, hi = diff - half, diff + half
    return {"diff": diff, "t": float(t), "df": float(df), "p": p, "ci90": [lo, hi],
            "margin": margin, "equivalent": bool(lo > -margin and hi < margin)}
