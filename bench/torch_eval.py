#!/usr/bin/env python3
"""The evaluation loop of the public Decision Transformer repositories, for `just bench eval`:
a gymnasium env, the PyTorch model of bench/torch_dt.py with a pdt checkpoint's weights, one
episode at a time, two full forward passes per step (RTG logits at s_t, then the action with the
sampled R_t in place), contexts of the last K steps left-padded with zeros.

    python bench/torch_eval.py --checkpoint ckpt.mpk --env HalfCheetah-v4 --episodes 10
                               [--threads 2] [--rtg-samples 250] [--json]

Timed: everything from the first reset to the last step (env, policy, tensors), as pdt eval's
env_steps_per_s is.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--checkpoint", required=True)
ap.add_argument("--env", default="HalfCheetah-v4")
ap.add_argument("--episodes", type=int, default=10)
ap.add_argument("--max-steps", type=int, default=1000)
ap.add_argument("--threads", type=int, default=0)
ap.add_argument("--rtg-samples", type=int, default=250)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--json", action="store_true")
ARGS = ap.parse_args()
if ARGS.threads > 0:
    os.environ["OMP_NUM_THREADS"] = str(ARGS.threads)
    os.environ["MKL_NUM_THREADS"] = str(ARGS.threads)

import gymnasium as gym  # noqa: E402
import msgpack  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.numpy import load as load_safetensors  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_dt import Pdt  # noqa: E402


def load(path):
    ckpt = msgpack.unpackb(open(path, "rb").read(), raw=False)
    m = ckpt["config"]["model"]
    model = Pdt(ckpt["state_dim"], ckpt["act_dim"], ckpt["max_ep_len"], m["embed_dim"], m["n_layer"],
                m["n_head"], 0.0, m["rtg_bins"])
    weights = {k: torch.from_numpy(v.copy()) for k, v in load_safetensors(ckpt["weights"]).items()}
    # burn stores Linear weights as (in, out); torch as (out, in).
    state = {}
    for k, v in weights.items():
        state[k] = v.T if k.endswith(".weight") and v.ndim == 2 and "embed_timestep" not in k else v
    state = {k.replace("attn.c_attn", "attn.c_attn").replace(".gamma", ".weight").replace(".beta", ".bias"): v
             for k, v in state.items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    model.eval()
    return ckpt, model, missing, unexpected


def main() -> int:
    if ARGS.threads > 0:
        torch.set_num_threads(ARGS.threads)
        torch.set_num_interop_threads(1)
    ckpt, model, missing, unexpected = load(ARGS.checkpoint)
    k = ckpt["config"]["model"]["context"]
    obs_dim, act_dim = ckpt["state_dim"], ckpt["act_dim"]
    mean = np.array(ckpt["state_mean"], np.float32)
    std = np.array(ckpt["state_std"], np.float32) + 1e-6
    lo, hi = ckpt["rtg_range"]
    bins = ckpt["config"]["model"]["rtg_bins"]
    width = (hi - lo) / bins
    centres = lo + (np.arange(bins) + 0.5) * width
    scale = ckpt["rtg_scale"]
    rng = np.random.default_rng(ARGS.seed)
    env = gym.make(ARGS.env)
    steps = 0
    returns = []
    t0 = time.perf_counter()
    with torch.no_grad():
        for ep in range(ARGS.episodes):
            obs, _ = env.reset(seed=ARGS.seed + ep)
            states = [((obs - mean) / std).astype(np.float32)]
            actions, rtgs = [], []
            ret = 0.0
            for t in range(ARGS.max_steps):
                n = min(len(states), k)
                pad = k - n
                s = np.zeros((k, obs_dim), np.float32)
                s[pad:] = np.array(states[-n:])
                a = np.zeros((k, act_dim), np.float32)
                prev = actions[-(n - 1):] if n > 1 else []
                if prev:
                    a[pad:pad + len(prev)] = np.array(prev)
                r = np.zeros((k, 1), np.float32)
                prev_r = rtgs[-(n - 1):] if n > 1 else []
                if prev_r:
                    r[pad:pad + len(prev_r), 0] = prev_r
                ts = np.zeros(k, np.int64)
                ts[pad:] = np.arange(len(states) - n, len(states))
                real = np.zeros(k, bool)
                real[pad:] = True
                tens = [torch.from_numpy(x).unsqueeze(0) for x in (s, a, r, ts, real)]
                _, logits = model(*tens, masked_rtg=False)
                p = torch.softmax(logits[0, -1].double(), 0).numpy()
                r_t = centres[rng.choice(bins, size=ARGS.rtg_samples, p=p / p.sum()).max()]
                r[-1, 0] = r_t / scale
                tens[2] = torch.from_numpy(r).unsqueeze(0)
                action, _ = model(*tens, masked_rtg=False)
                act = action[0, -1].numpy()
                obs, rew, term, trunc, _ = env.step(act)
                steps += 1
                ret += rew
                actions.append(act)
                rtgs.append(r_t / scale)
                states.append(((obs - mean) / std).astype(np.float32))
                if term or trunc:
                    break
            returns.append(ret)
    secs = time.perf_counter() - t0
    out = {"env": ARGS.env, "episodes": ARGS.episodes, "env_steps": steps, "seconds": secs,
           "env_steps_per_s": steps / secs, "threads": torch.get_num_threads(),
           "return_mean": float(np.mean(returns)), "unloaded": sorted(missing), "unexpected": sorted(unexpected)}
    print(json.dumps(out) if ARGS.json else out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
