#!/usr/bin/env python3
"""The Decision Transformer in eager PyTorch, one file, written here after CORL's recipe
(tinkoff-ai/CORL `algorithms/offline/dt.py`): the independent reference pdt's `pdt train dt` is
compared against (bench/equivalence_bench.py, docs/BASELINES.md).

    python bench/equivalence/ref_dt.py --hdf5 D.hdf5 --env hopper --labelled 3,17,40 --seed 0

CORL's choices, kept: tokens (R_t, s_t, a_t) per step, each with its own linear embedding plus a
learned timestep embedding; LayerNorm then dropout on the embedded sequence ("as in the
original implementation"); pre-LN blocks of causal multi-head attention (attention and residual
dropout) and a 4x GELU MLP; a final LayerNorm; the action read from the state token through a
Linear and tanh; N(0, 0.02) init; contexts drawn as a trajectory by length and a uniform start,
right-padded, their padded keys masked; the MSE over the whole padded batch times the mask;
AdamW (0.9, 0.999), weight decay 1e-4 on every parameter, linear warm-up, grad-norm clip 0.25;
returns-to-go scaled by 1/1000; states normalised by the data's mean and std (+1e-6).

Where pdt's DT differs by design: contexts are left-padded and the loss is the mean over real
steps. pdt's DT takes Chen et al.'s token order, as here; PDT's order (s_t, R_t, a_t, the action
read at R_t; SPEC.md §1) is `--token-order state-first`, which reproduces here how much more
slowly that order learns, and `--qkv-init gpt2` starts attention from pdt's N(0, 0.02) instead
of MultiheadAttention's Glorot init (docs/BASELINES.md). What is compared is whether the two learn alike,
not whether they are the same program.

The labelled trajectories, the budget and the evaluation (pdt's seeds, the target the labelled
trajectories' best return) are given on the command line by the driver; one JSON line out.
"""

from __future__ import annotations


import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import protocol

REWARD_SCALE = 1e-3
EPISODE_LEN = 1000


class Block(nn.Module):
    def __init__(self, tokens: int, dim: int, heads: int, dropout: float):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attention = nn.MultiheadAttention(dim, heads, dropout, batch_first=True)
        self.drop = nn.Dropout(dropout)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim),
                                 nn.Dropout(dropout))
        # True: may not attend.
        self.register_buffer("causal", ~torch.tril(torch.ones(tokens, tokens)).bool())

    def forward(self, x: torch.Tensor, padding: torch.Tensor | None) -> torch.Tensor:
        n = x.shape[1]
        h = self.norm1(x)
        a = self.attention(h, h, h, attn_mask=self.causal[:n, :n], key_padding_mask=padding,
                           need_weights=False)[0]
        x = x + self.drop(a)
        return x + self.mlp(self.norm2(x))


class DecisionTransformer(nn.Module):
    def __init__(self, obs: int, act: int, context: int, dim: int, layers: int, heads: int,
                 dropout: float, state_first: bool = False, gpt2_qkv: bool = False):
        super().__init__()
        self.obs, self.act, self.context, self.dim = obs, act, context, dim
        self.state_first = state_first
        self.timestep = nn.Embedding(EPISODE_LEN + context, dim)
        self.embed_state = nn.Linear(obs, dim)
        self.embed_action = nn.Linear(act, dim)
        self.embed_return = nn.Linear(1, dim)
        self.emb_norm, self.emb_drop = nn.LayerNorm(dim), nn.Dropout(dropout)
        self.blocks = nn.ModuleList([Block(3 * context, dim, heads, dropout)
                                     for _ in range(layers)])
        self.out_norm = nn.LayerNorm(dim)
        self.head = nn.Sequential(nn.Linear(dim, act), nn.Tanh())
        self.apply(self._init)
        if gpt2_qkv:  # pdt's start; by default MultiheadAttention keeps its own Glorot init
            for block in self.blocks:
                nn.init.normal_(block.attention.in_proj_weight, 0.0, 0.02)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, 0.0, 0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, s, a, r, t, padding=None):
        b, k = s.shape[0], s.shape[1]
        time = self.timestep(t)  # (B, K, D)
        ret, state = self.embed_return(r.unsqueeze(-1)) + time, self.embed_state(s) + time
        first, second = (state, ret) if self.state_first else (ret, state)
        tokens = torch.stack([first, second, self.embed_action(a) + time], dim=2)  # (B, K, 3, D)
        x = tokens.reshape(b, 3 * k, self.dim)  # (B, 3K, D): R_0, s_0, a_0, R_1, ... (or s_0, R_0, ...)
        if padding is not None:
            padding = padding.repeat_interleave(3, dim=1)  # (B, 3K)
        x = self.emb_drop(self.emb_norm(x))
        for block in self.blocks:
            x = block(x, padding)
        x = self.out_norm(x)
        return self.head(x[:, 1::3])  # (B, K, act): read at the second token, s_t (or R_t)


class Contexts:
    """CORL's sampler: a trajectory with probability proportional to its length, a uniform
    start, K steps, right-padded."""

    def __init__(self, trajs, mean, std, k: int, rng: np.random.Generator):
        self.trajs, self.k, self.rng = trajs, k, rng
        self.mean, self.std = mean, std + 1e-6
        lens = np.array([len(t.rewards) for t in trajs], float)
        self.p = lens / lens.sum()
        self.rtg = [np.cumsum(t.rewards[::-1].astype(np.float64))[::-1].astype(np.float32)
                    for t in trajs]

    def batch(self, b: int):
        k, obs, act = self.k, self.trajs[0].observations.shape[1], self.trajs[0].actions.shape[1]
        s = np.zeros((b, k, obs), np.float32)
        a = np.zeros((b, k, act), np.float32)
        r = np.zeros((b, k), np.float32)
        t = np.zeros((b, k), np.int64)
        mask = np.zeros((b, k), np.float32)
        for row in range(b):
            i = self.rng.choice(len(self.trajs), p=self.p)
            tr = self.trajs[i]
            start = int(self.rng.integers(0, len(tr.rewards)))
            n = min(k, len(tr.rewards) - start)
            sl = slice(start, start + n)
            s[row, :n] = (tr.observations[sl] - self.mean) / self.std
            a[row, :n] = tr.actions[sl]
            r[row, :n] = self.rtg[i][sl] * REWARD_SCALE
            t[row] = np.arange(start, start + k)
            mask[row, :n] = 1.0
        return [torch.from_numpy(x) for x in (s, a, r, t, mask)]


class Rollouts:
    """The DT's evaluation (CORL's eval_rollout), for several episodes at once: the last K
    states, actions and returns-to-go, the target decremented by each (scaled) reward."""

    def __init__(self, model: DecisionTransformer, mean, std, target: float):
        self.model, self.mean, self.std, self.target = model, mean, std + 1e-6, target

    def reset(self, n: int) -> None:
        m = self.model
        self.s = np.zeros((n, EPISODE_LEN + 1, m.obs), np.float32)
        self.a = np.zeros((n, EPISODE_LEN, m.act), np.float32)
        self.r = np.zeros((n, EPISODE_LEN + 1), np.float32)
        self.r[:, 0] = self.target * REWARD_SCALE
        self.t = 0

    @torch.no_grad()
    def act(self, obs: np.ndarray, t: int, live: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(live)
        self.s[idx, t] = (obs - self.mean) / self.std
        lo = max(0, t + 1 - self.model.context)
        ts = torch.arange(lo, t + 1).expand(len(idx), -1)
        pred = self.model(torch.from_numpy(self.s[idx, lo:t + 1]),
                          torch.from_numpy(self.a[idx, lo:t + 1]),
                          torch.from_numpy(self.r[idx, lo:t + 1]), ts)
        action = pred[:, -1].numpy()
        self.a[idx, t] = action
        self.t = t
        return action

    def observe(self, rewards: np.ndarray, live: np.ndarray) -> None:
        t = self.t
        self.r[:, t + 1] = self.r[:, t] - rewards * REWARD_SCALE


def main() -> None:
    p = protocol.arguments(__doc__, steps_per_epoch=500, log_every=50)
    p.add_argument("--embed-dim", type=int, default=64)
    p.add_argument("--n-layer", type=int, default=2)
    p.add_argument("--n-head", type=int, default=1)
    p.add_argument("--context", type=int, default=10)
    p.add_argument("--dropout", type=float, default=0.1)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup-steps", type=int, default=500)
    p.add_argument("--token-order", choices=["return-first", "state-first"],
                   default="return-first")
    p.add_argument("--qkv-init", choices=["xavier", "gpt2"], default="xavier",
                   help="the attention's q/k/v weights: MultiheadAttention's own, or N(0, 0.02)")
    a = p.parse_args()
    rng, data, trajs = protocol.setup(a)
    target = max(t.ret for t in trajs)  # pdt's default DT target: the labelled best return
    obs, act = trajs[0].observations.shape[1], trajs[0].actions.shape[1]
    model = DecisionTransformer(obs, act, a.context, a.embed_dim, a.n_layer, a.n_head, a.dropout,
                                a.token_order == "state-first", a.qkv_init == "gpt2")
    optim = torch.optim.AdamW(model.parameters(), lr=a.lr, betas=(0.9, 0.999), weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: min((s + 1) / a.warmup_steps, 1))
    contexts = Contexts(trajs, data.obs_mean, data.obs_std, a.context, rng)
    rollouts = Rollouts(model, data.obs_mean, data.obs_std, target)

    def update(log: bool):
        s, acts, r, t, mask = contexts.batch(a.batch_size)
        pred = model(s, acts, r, t, padding=~mask.bool())  # (B, K, act)
        se = F.mse_loss(pred, acts, reduction="none")  # (B, K, act)
        loss = (se * mask.unsqueeze(-1)).mean()  # CORL's: padded steps count as zeros
        optim.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        optim.step()
        sched.step()
        if log:  # pdt's action MSE: over the real steps only, for the comparison
            return {"loss_action": float((se * mask.unsqueeze(-1)).sum() / (mask.sum() * act))}
        return None

    protocol.run(a, "dt", update, rollouts.act, rollouts.reset, rollouts.observe,
                 training=model.train, target_return=target)


if __name__ == "__main__":
    main()
