#!/usr/bin/env python3
"""The PyTorch reference for `pdt pretrain`'s training speed: the same Pre-trained Decision
Transformer (crates/pdt-model/src/model.rs) and the same training step
(crates/pdt-train/src/train.rs), written plainly in eager PyTorch like nanoGPT.

    python bench/torch_dt.py [--threads N] [--steps S] [--json]

Model: tokens (s_t, R_t, a_t) per timestep; Linear embeddings of state, RTG (1 -> d) and action,
plus a learned timestep embedding added to all three; LayerNorm over the stacked sequence;
dropout; GPT-2 pre-LN blocks with hand-written causal attention under the same boolean mask as
`attention_mask` in model.rs (causal + padded keys + RTG key columns in pre-training),
masked_fill(-1e9), softmax, attention dropout; 4x MLP with GELU (exact erf form by default, as
model.rs since it dropped the tanh approximation; --gelu tanh for GPT-2's); ln_f; an action head
(Linear + tanh) read at R_t and an RTG head (Linear -> bins) read at s_t. Pre-training: RTG
inputs are zeros and RTG keys are masked.

Step (as `run` in train.rs): make a batch -> forward -> action MSE over real steps ->
backward -> clip the global gradient norm (0.25) -> AdamW (lr 1e-4 after a linear warm-up,
wd 1e-4, betas 0.9/0.999, eps 1e-8) -> read the loss as a Python float. The batch is built
INSIDE the timed region, as pdt's is (pdt times `pool.sample` + upload too): random host
arrays in the shapes pdt samples (states [64, 20, 11] ~ N(0, 1), actions ~ U(-1, 1),
consecutive timesteps < 1000, a few left-padded rows), turned into tensors.

steps/s = 1 / median step time after skipping the first min(steps // 10, 10) steps, the rule
`run` in train.rs uses (10 steps from 100 steps on; 6 at the default 60), unless
--timing-warmup says otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=0, help="intra-op threads (0: torch's default)")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--context", type=int, default=20, help="K")
    ap.add_argument("--state-dim", type=int, default=11)
    ap.add_argument("--act-dim", type=int, default=3)
    ap.add_argument("--max-ep-len", type=int, default=1000)
    ap.add_argument("--embed-dim", type=int, default=128)
    ap.add_argument("--n-layer", type=int, default=3)
    ap.add_argument("--n-head", type=int, default=1)
    ap.add_argument("--rtg-bins", type=int, default=64)
    ap.add_argument("--dropout", type=float, default=0.1)
    ap.add_argument("--gelu", choices=("exact", "tanh"), default="exact",
                    help="exact: erf form, as model.rs (Gelu::new()); tanh: GPT-2's approximation")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--grad-clip", type=float, default=0.25)
    ap.add_argument("--warmup-steps", type=int, default=10, help="learning-rate warm-up (pdt's --warmup-steps)")
    ap.add_argument("--timing-warmup", type=int, default=None,
                    help="steps left out of the median (default: min(steps // 10, 10), as pdt)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.threads < 0:
        ap.error("--steps must be >= 1 and --threads >= 0")
    return args


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None and ARGS.threads > 0:
    # Before torch is imported, so OpenMP/MKL start with this many threads.
    os.environ["OMP_NUM_THREADS"] = str(ARGS.threads)
    os.environ["MKL_NUM_THREADS"] = str(ARGS.threads)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

MASKED = -1.0e9  # model.rs: a score no softmax weight survives


class CausalSelfAttention(nn.Module):
    def __init__(self, d: int, n_head: int, dropout: float):
        super().__init__()
        assert d % n_head == 0
        self.c_attn = nn.Linear(d, 3 * d)
        self.c_proj = nn.Linear(d, d)
        self.attn_drop = nn.Dropout(dropout)
        self.resid_drop = nn.Dropout(dropout)
        self.n_head = n_head

    def forward(self, x, blocked):
        # x: (B, T, d); blocked: (B, nh, T, T), True where a query may not see a key
        b, t, d = x.shape
        hs = d // self.n_head
        q, k, v = self.c_attn(x).split(d, dim=2)  # 3 x (B, T, d)
        q = q.view(b, t, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        k = k.view(b, t, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        v = v.view(b, t, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(hs))  # (B, nh, T, T)
        att = att.masked_fill(blocked, MASKED)
        att = F.softmax(att, dim=-1)
        att = self.attn_drop(att)
        y = att @ v  # (B, nh, T, hs)
        y = y.transpose(1, 2).contiguous().view(b, t, d)  # (B, T, d)
        return self.resid_drop(self.c_proj(y))


class Mlp(nn.Module):
    def __init__(self, d: int, dropout: float, gelu: str = "exact"):
        super().__init__()
        self.c_fc = nn.Linear(d, 4 * d)
        self.c_proj = nn.Linear(4 * d, d)
        self.dropout = nn.Dropout(dropout)
        self.approximate = "tanh" if gelu == "tanh" else "none"

    def forward(self, x):
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x), approximate=self.approximate)))


class Block(nn.Module):
    def __init__(self, d: int, n_head: int, dropout: float, gelu: str = "exact"):
        super().__init__()
        self.ln_1 = nn.LayerNorm(d)  # eps 1e-5, as burn's default
        self.attn = CausalSelfAttention(d, n_head, dropout)
        self.ln_2 = nn.LayerNorm(d)
        self.mlp = Mlp(d, dropout, gelu)

    def forward(self, x, blocked):
        x = x + self.attn(self.ln_1(x), blocked)
        return x + self.mlp(self.ln_2(x))


def attention_mask(real, masked_rtg: bool, n_head: int):
    """model.rs `attention_mask`: True where query i may not attend to key j: j > i, j is a
    padded step, or (pre-training) j is an RTG token. real: (B, K) bool -> (B, nh, 3K, 3K)."""
    b, k = real.shape
    t = 3 * k
    causal = torch.ones(t, t, dtype=torch.bool).triu(1)  # (3K, 3K) True above the diagonal
    padded_key = (~real).unsqueeze(2).expand(b, k, 3).reshape(b, 1, t)  # (B, 1, 3K)
    blocked = causal.unsqueeze(0) | padded_key  # (B, 3K, 3K)
    if masked_rtg:
        rtg_key = (torch.arange(t) % 3 == 1).view(1, 1, t)  # (1, 1, 3K) RTG key columns
        blocked = blocked | rtg_key
    return blocked.unsqueeze(1).expand(b, n_head, t, t)  # (B, nh, 3K, 3K)


class Pdt(nn.Module):
    def __init__(self, state_dim, act_dim, max_ep_len=1000, embed_dim=128, n_layer=3, n_head=1,
                 dropout=0.1, rtg_bins=64, gelu="exact"):
        super().__init__()
        d = embed_dim
        self.embed_timestep = nn.Embedding(max_ep_len, d)
        self.embed_state = nn.Linear(state_dim, d)
        self.embed_rtg = nn.Linear(1, d)
        self.embed_action = nn.Linear(act_dim, d)
        self.embed_ln = nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList([Block(d, n_head, dropout, gelu) for _ in range(n_layer)])
        self.ln_f = nn.LayerNorm(d)
        self.predict_action = nn.Linear(d, act_dim)
        self.predict_rtg = nn.Linear(d, rtg_bins)
        self.n_head = n_head
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m):
        # GPT-2: N(0, 0.02) weights, zero biases; LayerNorms keep (1, 0).
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
        if isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)

    def forward(self, states, actions, rtg, timesteps, real, masked_rtg: bool = True):
        # states (B, K, obs), actions (B, K, act), rtg (B, K, 1), timesteps (B, K) int64,
        # real (B, K) bool -> action (B, K, act), rtg_logits (B, K, bins)
        b, k, _ = states.shape
        if masked_rtg:
            rtg = torch.zeros(b, k, 1)  # pre-training never looks at the RTG values
        time_emb = self.embed_timestep(timesteps)  # (B, K, d)
        s = self.embed_state(states) + time_emb
        r = self.embed_rtg(rtg) + time_emb
        a = self.embed_action(actions) + time_emb
        d = s.shape[-1]
        x = torch.stack([s, r, a], dim=2).reshape(b, 3 * k, d)  # (B, 3K, d): s_0 R_0 a_0 s_1 ...
        x = self.drop(self.embed_ln(x))
        blocked = attention_mask(real, masked_rtg, self.n_head)
        for block in self.blocks:
            x = block(x, blocked)
        x = self.ln_f(x).reshape(b, k, 3, d)
        at_s, at_r = x[:, :, 0], x[:, :, 1]  # (B, K, d) outputs at s_t and at R_t
        return torch.tanh(self.predict_action(at_r)), self.predict_rtg(at_s)


def expected_n_params(obs, act, max_ep_len, d, n_layer, bins):
    """The formula of `default_config_has_the_decision_transformer_size` (pdt-model tests.rs)."""
    block = 2 * (2 * d) + (d * 3 * d + 3 * d) + (d * d + d) + (d * 4 * d + 4 * d) + (4 * d * d + d)
    embeds = max_ep_len * d + (obs * d + d) + (d + d) + (act * d + d) + 2 * d
    heads = 2 * d + (d * act + act) + (d * bins + bins)
    return n_layer * block + embeds + heads


def make_batch(rng: np.random.Generator, b, k, obs, act, max_ep_len, pad_rows=2):
    """Host arrays shaped like pdt's `Pool::sample`, then tensors. `pad_rows` rows are left-padded
    (zeros, timestep 0, real = False) as when a context starts near a trajectory's end."""
    states = rng.standard_normal((b, k, obs), dtype=np.float32)
    actions = rng.uniform(-1.0, 1.0, size=(b, k, act)).astype(np.float32)
    start = rng.integers(0, max_ep_len - k + 1, size=(b, 1))
    timesteps = (start + np.arange(k)).astype(np.int64)
    real = np.ones((b, k), dtype=bool)
    for row in rng.choice(b, size=min(pad_rows, b), replace=False):
        pad = int(rng.integers(1, k))
        real[row, :pad] = False
    states[~real] = 0.0
    actions[~real] = 0.0
    timesteps[~real] = 0
    rtg = np.zeros((b, k, 1), dtype=np.float32)  # reward-free data
    return tuple(torch.from_numpy(x) for x in (states, actions, rtg, timesteps, real))


def main(args) -> int:
    if args.threads > 0:
        torch.set_num_threads(args.threads)
        torch.set_num_interop_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    model = Pdt(args.state_dim, args.act_dim, args.max_ep_len, args.embed_dim, args.n_layer,
                args.n_head, args.dropout, args.rtg_bins, args.gelu)
    model.train()
    n_params = sum(p.numel() for p in model.parameters())
    want = expected_n_params(args.state_dim, args.act_dim, args.max_ep_len, args.embed_dim,
                             args.n_layer, args.rtg_bins)
    assert n_params == want, f"torch model has {n_params} parameters, pdt's formula {want}"
    default_shape = (args.state_dim, args.act_dim, args.max_ep_len, args.embed_dim, args.n_layer,
                     args.n_head, args.rtg_bins) == (11, 3, 1000, 128, 3, 1, 64)
    if default_shape:
        assert n_params == 734_275, n_params  # what `pdt checkpoint X.mpk --json` reports

    # burn's AdamW, as pdt-train configures it: decay on every parameter.
    optim = torch.optim.AdamW(model.parameters(), lr=args.lr, betas=(0.9, 0.999), eps=1e-8,
                              weight_decay=args.weight_decay)
    b, k, act = args.batch_size, args.context, args.act_dim
    durations, losses = [], []
    for step in range(args.steps):
        t0 = time.perf_counter()
        states, actions, rtg, timesteps, real = make_batch(rng, b, k, args.state_dim, act, args.max_ep_len)
        action, _rtg_logits = model(states, actions, rtg, timesteps, real, masked_rtg=True)
        realf = real.float()
        se = ((action - actions) ** 2).sum(dim=2)  # (B, K)
        loss = (se * realf).sum() / (realf.sum() * act)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        lr = args.lr * min((step + 1) / max(args.warmup_steps, 1), 1.0)  # linear warm-up
        for g in optim.param_groups:
            g["lr"] = lr
        optim.step()
        la = loss.item()
        durations.append(time.perf_counter() - t0)
        if not math.isfinite(la):
            sys.exit(f"error: diverged at step {step}: loss {la}")
        losses.append(la)

    warm = args.timing_warmup if args.timing_warmup is not None else min(len(durations) // 10, 10)
    warm = min(warm, len(durations) - 1)
    median = statistics.median(durations[warm:])
    result = {
        "steps": args.steps,
        "timing_warmup": warm,
        "steps_per_s": 1.0 / median,
        "median_step_s": median,
        "n_params": n_params,
        "loss_action": losses[-1],
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "torch": torch.__version__,
        "mkl": torch.backends.mkl.is_available(),
        "mkldnn": torch.backends.mkldnn.is_available(),
        "omp_num_threads_env": os.environ.get("OMP_NUM_THREADS"),
        "gelu": args.gelu,
        "batch_in_timed_region": True,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {n_params} parameters: "
              f"{result['steps_per_s']:.2f} steps/s (median of steps {warm + 1}..{args.steps}), "
              f"last loss {losses[-1]:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
