#!/usr/bin/env python3
"""The CQL update of pdt-rl (crates/pdt-rl/src/cql.rs) in eager PyTorch, timed the way
`pdt train cql --json` times its updates: the reference `just bench cql` compares against.

    python bench/torch_cql.py [--threads 1] [--steps 40] [--obs 11] [--act 3] [--json]

Same nets (actor 3 x 256 ReLU -> mean and log-std; two critics 3 x 256 over [s, a]; Polyak
targets; learned log-alpha), orthogonal init, batch 256, N = 10 sampled actions of each of the
three kinds, CORL's losses and update order (temperature, actor, critics, targets), Adam with
the same learning rates. Each timed step draws a batch of random transitions of the same shape
(pdt samples from its replay, on the same side of the clock) and all of the step's noise.
Prints `steps_per_s` = 1 / median step time after min(steps // 10, 10) warm-up steps, and the
actor's parameter count.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np
import torch
from torch import nn


def mlp(d_in: int, d_out: int, hidden: int = 256, layers: int = 3) -> nn.Sequential:
    mods, width = [], d_in
    for _ in range(layers):
        lin = nn.Linear(width, hidden)
        nn.init.orthogonal_(lin.weight, gain=math.sqrt(2))
        nn.init.zeros_(lin.bias)
        mods += [lin, nn.ReLU()]
        width = hidden
    out = nn.Linear(width, d_out)
    nn.init.orthogonal_(out.weight, gain=1e-2)
    nn.init.zeros_(out.bias)
    return nn.Sequential(*mods, out)


class Actor(nn.Module):
    def __init__(self, obs: int, act: int):
        super().__init__()
        self.net, self.act = mlp(obs, 2 * act), act

    def sample(self, s: torch.Tensor, eps: torch.Tensor):
        out = self.net(s)
        mean, log_std = out[:, : self.act], out[:, self.act :].clamp(-20.0, 2.0)
        u = mean + log_std.exp() * eps
        gauss = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_det = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
        return torch.tanh(u), (gauss - log_det).sum(-1)


class Critic(nn.Module):
    def __init__(self, obs: int, act: int):
        super().__init__()
        self.net = mlp(obs + act, 1)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s, a], -1)).squeeze(-1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--obs", type=int, default=11)
    ap.add_argument("--act", type=int, default=3)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--n-actions", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(0)
    obs, act, b, n = args.obs, args.act, args.batch, args.n_actions
    gamma, tau, cql_alpha = 0.99, 5e-3, 10.0

    actor = Actor(obs, act)
    q1, q2 = Critic(obs, act), Critic(obs, act)
    t1, t2 = Critic(obs, act), Critic(obs, act)
    t1.load_state_dict(q1.state_dict())
    t2.load_state_dict(q2.state_dict())
    for p in list(t1.parameters()) + list(t2.parameters()):
        p.requires_grad_(False)
    log_alpha = torch.zeros(1, requires_grad=True)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-5)
    critic_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    alpha_opt = torch.optim.Adam([log_alpha], lr=3e-5)
    rng = np.random.default_rng(0)

    def step() -> None:
        s = torch.from_numpy(rng.standard_normal((b, obs), dtype=np.float32))
        a = torch.from_numpy(rng.uniform(-1, 1, (b, act)).astype(np.float32))
        r = torch.from_numpy(rng.standard_normal(b, dtype=np.float32))
        s2 = torch.from_numpy(rng.standard_normal((b, obs), dtype=np.float32))
        done = torch.from_numpy((rng.random(b) < 0.01).astype(np.float32))
        normal = lambda rows: torch.from_numpy(rng.standard_normal((rows, act), dtype=np.float32))  # noqa: E731
        eps_next, eps_cur, eps_nxt, eps_pi = normal(b), normal(b * n), normal(b * n), normal(b)
        a_rand = torch.from_numpy(rng.uniform(-1, 1, (b * n, act)).astype(np.float32))

        # Temperature and actor, from the same weights the critics update from.
        a_pi, logp = actor.sample(s, eps_pi)
        alpha = log_alpha.exp().detach()
        actor_loss = (alpha * logp - torch.min(q1(s, a_pi), q2(s, a_pi))).mean()
        alpha_loss = -(log_alpha * (logp.detach() - act)).mean()

        # Critics: TD to the smaller target at a' ~ pi(.|s'), no entropy term; CQL(H).
        with torch.no_grad():
            a2, _ = actor.sample(s2, eps_next)
            y = r + gamma * (1 - done) * torch.min(t1(s2, a2), t2(s2, a2))
        s_n = s.repeat_interleave(n, 0)
        with torch.no_grad():
            a_cur, lp_cur = actor.sample(s_n, eps_cur)
            a_nxt, lp_nxt = actor.sample(s2.repeat_interleave(n, 0), eps_nxt)
        states = torch.cat([s_n, s_n, s_n], 0)
        actions = torch.cat([a_rand, a_nxt, a_cur], 0)
        log_w = torch.cat([torch.full((b * n,), act * math.log(0.5)), lp_nxt, lp_cur], 0)
        critic_loss = 0.0
        for q in (q1, q2):
            q_sa = q(s, a)
            td = (q_sa - y).pow(2).mean()
            scored = (q(states, actions) - log_w).view(3, b, n).permute(1, 0, 2).reshape(b, 3 * n)
            gap = (torch.logsumexp(scored, 1) - q_sa).mean()
            critic_loss = critic_loss + td + cql_alpha * gap

        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        with torch.no_grad():
            for t, q in ((t1, q1), (t2, q2)):
                for pt, pq in zip(t.parameters(), q.parameters()):
                    pt.mul_(1 - tau).add_(pq, alpha=tau)

    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    warm = min(args.steps // 10, 10)
    median = statistics.median(times[warm:])
    n_params = sum(p.numel() for p in actor.parameters())
    out = {"steps_per_s": 1.0 / median, "n_params": n_params, "steps": args.steps, "threads": args.threads}
    print(json.dumps(out) if args.json else f"{out['steps_per_s']:.2f} updates/s ({n_params} actor params)")


if __name__ == "__main__":
    main()
