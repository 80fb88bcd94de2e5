#!/usr/bin/env python3
"""CQL(H) in eager PyTorch, one file, written here after CORL's recipe (tinkoff-ai/CORL
`algorithms/offline/cql.py`, its D4RL defaults): the independent reference pdt's `pdt train
cql` is compared against (bench/equivalence_bench.py, docs/BASELINES.md).

    python bench/equivalence/ref_cql.py --hdf5 D.hdf5 --env hopper --labelled 3,17,40 --seed 0

CORL's choices, kept: a tanh-Gaussian actor whose log-std is `multiplier * out + offset`
(trainable scalars from 1 and -1), clamped to [-20, 2], hidden layers at PyTorch's default init
and the last at Xavier-uniform gain 1e-2; two critics over [s, a] with orthogonal init (hidden
gain sqrt 2, last 1e-2); Polyak targets (tau 5e-3, every step); a learned temperature from
log-alpha 0 toward entropy -act_dim at the actor's rate; TD target
`r + gamma (1 - terminal) min_j Qbar_j(s', a')`, no entropy in it; the conservative term over
N uniform, N current-policy and N next-policy actions, all scored at s with importance
weights, `cql_alpha` 10, Lagrange off; every loss computed first, then the temperature, actor
and critics stepped in that order (Adam); states normalised by the data's mean and std (+1e-3);
the evaluation action tanh(mean).

Sizes and rates are flags (the driver passes the budget both sides use); one JSON line out.
"""

from __future__ import annotations

import argparse
import copy
import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import protocol


def network(d_in: int, d_out: int, hidden: int, layers: int, orthogonal: bool) -> nn.Sequential:
    mods, width = [], d_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    mods.append(nn.Linear(width, d_out))
    net = nn.Sequential(*mods)
    if orthogonal:
        for m in net[:-1]:
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight, gain=math.sqrt(2))
                nn.init.zeros_(m.bias)
        nn.init.orthogonal_(net[-1].weight, gain=1e-2)
    else:
        nn.init.xavier_uniform_(net[-1].weight, gain=1e-2)
    nn.init.zeros_(net[-1].bias)
    return net


class Actor(nn.Module):
    def __init__(self, obs: int, act: int, hidden: int, layers: int):
        super().__init__()
        self.act = act
        self.net = network(obs, 2 * act, hidden, layers, orthogonal=False)
        self.log_std_multiplier = nn.Parameter(torch.tensor(1.0))
        self.log_std_offset = nn.Parameter(torch.tensor(-1.0))

    def forward(self, s: torch.Tensor, deterministic: bool = False):
        mean, log_std = self.net(s).split(self.act, dim=-1)
        log_std = (self.log_std_multiplier * log_std + self.log_std_offset).clamp(-20.0, 2.0)
        if deterministic:
            return torch.tanh(mean), None
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)  # reparameterised
        a = torch.tanh(u)
        # log N(u; mean, std) - log |d tanh(u)/du|, the second written stably.
        logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
                - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return a, logp

    def repeated(self, s: torch.Tensor, n: int):
        """N draws per state: (B, N, act), (B, N)."""
        b = s.shape[0]
        a, logp = self(s.repeat_interleave(n, dim=0))
        return a.view(b, n, -1), logp.view(b, n)


class Critic(nn.Module):
    def __init__(self, obs: int, act: int, hidden: int, layers: int):
        super().__init__()
        self.net = network(obs + act, 1, hidden, layers, orthogonal=True)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        if a.dim() == 3:  # (B, N, act): every action at its state
            b, n = a.shape[:2]
            s = s.repeat_interleave(n, dim=0)
            return self.net(torch.cat([s, a.reshape(b * n, -1)], -1)).view(b, n)
        return self.net(torch.cat([s, a], -1)).squeeze(-1)


class Cql:
    def __init__(self, obs: int, act: int, a: argparse.Namespace):
        self.a, self.act_dim = a, act
        self.actor = Actor(obs, act, a.hidden, a.layers)
        self.q1, self.q2 = Critic(obs, act, a.hidden, a.layers), Critic(obs, act, a.hidden, a.layers)
        self.q1_target, self.q2_target = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = nn.Parameter(torch.tensor(0.0))
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=a.actor_lr)
        self.critic_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()],
                                           lr=a.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=a.alpha_lr)

    def update(self, s, a, r, s2, done):
        cfg, n = self.a, self.a.n_actions
        new_a, logp = self.actor(s)
        alpha_loss = -(self.log_alpha * (logp + -self.act_dim).detach()).mean()
        alpha = self.log_alpha.exp()
        q_new = torch.min(self.q1(s, new_a), self.q2(s, new_a))
        actor_loss = (alpha.detach() * logp - q_new).mean()

        q1, q2 = self.q1(s, a), self.q2(s, a)
        with torch.no_grad():
            a2, _ = self.actor(s2)
            target = torch.min(self.q1_target(s2, a2), self.q2_target(s2, a2))
            y = r + (1.0 - done) * cfg.gamma * target
            rand = torch.empty(s.shape[0], n, self.act_dim).uniform_(-1.0, 1.0)
            cur, cur_logp = self.actor.repeated(s, n)
            nxt, nxt_logp = self.actor.repeated(s2, n)
        td1, td2 = F.mse_loss(q1, y), F.mse_loss(q2, y)
        density = math.log(0.5 ** self.act_dim)
        gaps = []
        for q, q_sa in ((self.q1, q1), (self.q2, q2)):
            cat = torch.cat([q(s, rand) - density, q(s, nxt) - nxt_logp, q(s, cur) - cur_logp], 1)
            gaps.append((torch.logsumexp(cat, dim=1) - q_sa).mean())
        critic_loss = td1 + td2 + cfg.cql_alpha * (gaps[0] + gaps[1])

        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        with torch.no_grad():
            for tgt, src in ((self.q1_target, self.q1), (self.q2_target, self.q2)):
                for pt, ps in zip(tgt.parameters(), src.parameters()):
                    pt.mul_(1.0 - cfg.tau).add_(cfg.tau * ps)
        # pdt's metric names: the mean of both critics' TD losses, Q1 of the data's actions.
        return {"td_loss": float((td1 + td2) / 2), "q_data": float(q1.mean()),
                "cql_gap": float((gaps[0] + gaps[1]) / 2), "alpha": float(alpha)}


def main() -> None:
    p = protocol.arguments(__doc__, steps_per_epoch=1000, log_every=100)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--layers", type=int, default=3)
    p.add_argument("--n-actions", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--actor-lr", type=float, default=3e-5)
    p.add_argument("--alpha-lr", type=float, default=3e-5)
    p.add_argument("--critic-lr", type=float, default=3e-4)
    p.add_argument("--cql-alpha", type=float, default=10.0)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=5e-3)
    a = p.parse_args()
    rng, data, trajs = protocol.setup(a)
    mean, std = data.obs_mean, data.obs_std + 1e-3
    cat = lambda f: np.concatenate([getattr(t, f) for t in trajs])  # noqa: E731
    s, s2 = (cat("observations") - mean) / std, (cat("next_observations") - mean) / std
    replay = [torch.from_numpy(x.astype(np.float32)) for x in
              (s, cat("actions"), cat("rewards"), s2, cat("terminals"))]
    obs, act = s.shape[1], replay[1].shape[1]
    cql = Cql(obs, act, a)

    @torch.no_grad()
    def act_fn(o: np.ndarray, t: int, live: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(((o - mean) / std).astype(np.float32))
        return cql.actor(x, deterministic=True)[0].numpy()

    def update(log: bool):
        idx = torch.from_numpy(rng.integers(0, len(replay[0]), a.batch_size))
        m = cql.update(*(x[idx] for x in replay))
        return m if log else None

    protocol.run(a, "cql", update, act_fn)


if __name__ == "__main__":
    main()
