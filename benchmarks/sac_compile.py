"""Does torch.compile speed up a SAC update on this CPU?

A plain-torch SAC update of the protocol's sizes (twin 2x256 critics and their targets, a
2x256 tanh-Gaussian actor, batch 256, fused Adam, one thread) is timed eager, then with its
two losses compiled (forward and backward through AOTAutograd), then eager again.

    python -m benchmarks.sac_compile [--out benchmarks/results/sac_compile.json]

Issue 24 asks whether a compiled update could buy a protocol run 1.5x env steps per second.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from torch import nn

B, OBS, ACT, HIDDEN = 256, 39, 4, 256
GAMMA, TAU, LOG_2PI_HALF, LOG_2 = 0.99, 0.005, 0.9189385, 0.6931472


def _mlp(i: int, o: int) -> nn.Module:
    return nn.Sequential(nn.Linear(i, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
                         nn.Linear(HIDDEN, o))


class PlainSAC:
    """The update, written as plainly as torch allows."""

    def __init__(self) -> None:
        self.q1, self.q2 = _mlp(OBS + ACT, 1), _mlp(OBS + ACT, 1)
        self.t1, self.t2 = _mlp(OBS + ACT, 1), _mlp(OBS + ACT, 1)
        self.t1.load_state_dict(self.q1.state_dict())
        self.t2.load_state_dict(self.q2.state_dict())
        self.actor = _mlp(OBS, 2 * ACT)
        self.log_alpha = torch.zeros((), requires_grad=True)
        critics = [*self.q1.parameters(), *self.q2.parameters()]
        self.opt_q = torch.optim.Adam(critics, lr=3e-4, fused=True)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=3e-4, fused=True)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=3e-4)
        self.critic_loss, self.actor_loss = self._critic_loss, self._actor_loss

    def pi(self, s):
        mu, log_std = self.actor(s).chunk(2, -1)
        std = log_std.clamp(-5, 2).exp()
        u = mu + std * torch.randn_like(mu)
        logp = (-0.5 * ((u - mu) / std) ** 2 - std.log() - LOG_2PI_HALF).sum(-1)
        logp = logp - (2 * (LOG_2 - u - nn.functional.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), logp

    def _critic_loss(self, s, a, r, s2, d):
        with torch.no_grad():
            a2, logp2 = self.pi(s2)
            sa2 = torch.cat([s2, a2], -1)
            target = torch.min(self.t1(sa2), self.t2(sa2)).squeeze(-1)
            y = r + GAMMA * (1 - d) * (target - self.log_alpha.exp() * logp2)
        sa = torch.cat([s, a], -1)
        return ((self.q1(sa).squeeze(-1) - y) ** 2).mean() + (
            (self.q2(sa).squeeze(-1) - y) ** 2).mean()

    def _actor_loss(self, s):
        a, logp = self.pi(s)
        sa = torch.cat([s, a], -1)
        q = torch.min(self.q1(sa), self.q2(sa)).squeeze(-1)
        return (self.log_alpha.exp().detach() * logp - q).mean(), logp.detach()

    def update(self, s, a, r, s2, d) -> None:
        self.opt_q.zero_grad()
        self.critic_loss(s, a, r, s2, d).backward()
        self.opt_q.step()
        self.opt_a.zero_grad()
        loss, logp = self.actor_loss(s)
        loss.backward()
        self.opt_a.step()
        self.opt_alpha.zero_grad()
        (-(self.log_alpha * (logp - ACT)).mean()).backward()
        self.opt_alpha.step()
        with torch.no_grad():
            for target, online in ((self.t1, self.q1), (self.t2, self.q2)):
                for pt, po in zip(target.parameters(), online.parameters(), strict=True):
                    pt.lerp_(po, TAU)


def bench_ms(sac: PlainSAC, batch, n: int = 100) -> float:
    for _ in range(10):
        sac.update(*batch)
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(n):
            sac.update(*batch)
        best = min(best, (time.perf_counter() - t) / n * 1e3)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/results/sac_compile.json")
    args = ap.parse_args()
    from benchmarks.machine import machine

    torch.set_num_threads(1)
    torch.manual_seed(0)
    batch = (torch.randn(B, OBS), torch.rand(B, ACT) * 2 - 1, torch.randn(B),
             torch.randn(B, OBS), torch.zeros(B))
    sac = PlainSAC()
    first = bench_ms(sac, batch)
    sac.critic_loss = torch.compile(sac._critic_loss)
    sac.actor_loss = torch.compile(sac._actor_loss)
    t = time.perf_counter()
    sac.update(*batch)
    compile_s = time.perf_counter() - t
    compiled = bench_ms(sac, batch)
    sac.critic_loss, sac.actor_loss = sac._critic_loss, sac._actor_loss
    again = bench_ms(sac, batch)
    res = {"machine": machine(), "command": "python -m benchmarks.sac_compile "
           + " ".join(sys.argv[1:]), "eager_ms_before_and_after": [first, again],
           "compiled_ms": compiled, "compile_s": compile_s}
    print(f"eager {first:.2f} / {again:.2f} ms, compiled {compiled:.2f} ms "
          f"(compiling took {compile_s:.0f} s)")
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
