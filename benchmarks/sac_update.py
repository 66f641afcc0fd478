"""One SAC update: the project's :class:`~orca_torch.agents.sac.SACAgent` against a plain-torch
SAC update of the same networks, batch and hyperparameters.

The plain-torch update is written here from the same definitions (twin Q MLPs on
``cat(obs, action)``, a tanh-Gaussian actor with the agent's scale mapping, entropy temperature
``alpha = exp(log_alpha)`` towards the target entropy ``-act_dim``, TD(0) targets from the
target critics' ``min(Q - alpha log pi)``, summed squared errors of both critics, one backward
of ``loss_actor + loss_qvalue + loss_alpha``, three Adams, a Polyak step ``lerp(tau)``), starts
from copies of the agent's weights, and is first checked to give the agent's losses on one
batch with the same noise. Then both are timed interleaved (A B A B ...) in one process at
each thread count, and the medians are written with the machine they ran on:

    python benchmarks/sac_update.py --rounds 11 --updates 20 --out benchmarks/results/sac_update.json

``project_sacloss`` is the agent's previous update path (TorchRL's ``SACLoss`` + ``SoftUpdate``,
:meth:`SACAgent.update_sacloss`), kept for comparison; ``plain_foreach`` is the plain update
with ``foreach=True`` Adams, ``plain_fused`` with ``fused=True`` (what the agent uses).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sac_budget import machine  # noqa: E402

OBS, ACT = 40, 4  # Metaworld's state observation and action sizes


def make_agent(seed: int = 0):
    from torchrl.data import Bounded

    from orca_torch.agents.sac import FAST_SAC, SACAgent

    torch.manual_seed(seed)
    return SACAgent(OBS, Bounded(-1.0, 1.0, shape=(ACT,)), FAST_SAC)


def make_batch(batch_size: int, seed: int = 0) -> TensorDict:
    """A batch shaped like a replay-buffer sample of collected episodes."""
    g = torch.Generator().manual_seed(seed)
    b = batch_size
    zeros = torch.zeros(b, 1, dtype=torch.bool)
    term = torch.rand(b, 1, generator=g) < 0.05
    return TensorDict({
        "observation": torch.randn(b, OBS, generator=g),
        "action": torch.rand(b, ACT, generator=g) * 2 - 1,
        "done": zeros.clone(), "terminated": zeros.clone(), "truncated": zeros.clone(),
        "collector": {"traj_ids": torch.randint(0, 100, (b,), generator=g)},
        "next": {"observation": torch.randn(b, OBS, generator=g),
                 "reward": torch.randn(b, 1, generator=g),
                 "done": term.clone(), "terminated": term.clone(), "truncated": zeros.clone()},
    }, batch_size=[b])


class PlainSAC(nn.Module):
    """A plain-torch SAC with the agent's networks (copied) and hyperparameters."""

    def __init__(self, agent, impl: dict | None = None):
        super().__init__()
        cfg = agent.config
        self.gamma, self.tau = cfg.gamma, cfg.target_tau
        self.target_entropy = float(agent.loss.target_entropy)
        self.scale_map = copy.deepcopy(agent.policy.module[0].module[1])  # NormalParamExtractor

        def mlp(params, i=None):
            sizes = [(params[f"{k}.weight"], params[f"{k}.bias"]) for k in sorted(
                {n.rsplit(".", 1)[0] for n in params}, key=lambda s: int(s.rsplit(".", 1)[1]))]
            layers = []
            for w, bb in sizes:
                w, bb = (w, bb) if i is None else (w[i], bb[i])
                lin = nn.Linear(w.shape[1], w.shape[0])
                with torch.no_grad():
                    lin.weight.copy_(w)
                    lin.bias.copy_(bb)
                layers += [lin, nn.ReLU()]
            return nn.Sequential(*layers[:-1])

        actor = agent.loss.actor_network_params.flatten_keys().to_dict()
        q = agent.loss.qvalue_network_params.flatten_keys().to_dict()
        tq = agent.loss.target_qvalue_network_params.flatten_keys().to_dict()
        self.actor = mlp(actor)
        self.q1, self.q2 = mlp(q, 0), mlp(q, 1)
        self.q1_t, self.q2_t = mlp(tq, 0), mlp(tq, 1)
        for p in list(self.q1_t.parameters()) + list(self.q2_t.parameters()):
            p.requires_grad_(False)
        self.log_alpha = nn.Parameter(agent.loss.log_alpha.detach().clone())
        kw = {"lr": cfg.lr, **(impl or {})}
        self.opts = [torch.optim.Adam(self.actor.parameters(), **kw),
                     torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()),
                                      **kw),
                     torch.optim.Adam([self.log_alpha], **kw)]

    def pi(self, obs):
        """A reparameterised tanh-Gaussian action and its log-probability."""
        loc, scale = self.actor(obs).chunk(2, -1)
        scale = self.scale_map.scale_mapping(scale).clamp_min(self.scale_map.scale_lb)
        x = loc + torch.empty_like(loc).normal_() * scale
        lim = 1.0 - torch.finfo(x.dtype).resolution  # TanhNormal's safe tanh
        a = torch.tanh(x).clamp(-lim, lim)
        logp = (-((x - loc) ** 2) / (2 * scale ** 2) - scale.log()
                - math.log(math.sqrt(2 * math.pi))).sum(-1)
        logp = logp - (2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))).sum(-1)
        return a, logp

    def losses(self, obs, act, reward, next_obs, terminated):
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            a2, logp2 = self.pi(next_obs)
            x2 = torch.cat([next_obs, a2], -1)
            v = torch.min(self.q1_t(x2) - alpha * logp2[:, None],
                          self.q2_t(x2) - alpha * logp2[:, None])
            target = (reward + self.gamma * (~terminated).float() * v).squeeze(-1)
        x = torch.cat([obs, act], -1)
        loss_q = ((self.q1(x).squeeze(-1) - target) ** 2
                  + (self.q2(x).squeeze(-1) - target) ** 2).mean()
        a, logp = self.pi(obs)
        xa = torch.cat([obs, a], -1)
        qa = torch.min(torch.func.functional_call(
            self.q1, {k: p.detach() for k, p in self.q1.named_parameters()}, (xa,)),
            torch.func.functional_call(
            self.q2, {k: p.detach() for k, p in self.q2.named_parameters()}, (xa,)))
        loss_actor = (alpha * logp - qa.squeeze(-1)).mean()
        loss_alpha = (-self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        return loss_actor, loss_q, loss_alpha

    def update(self, obs, act, reward, next_obs, terminated):
        la, lq, lal = self.losses(obs, act, reward, next_obs, terminated)
        for o in self.opts:
            o.zero_grad(set_to_none=True)
        (la + lq + lal).backward()
        for o in self.opts:
            o.step()
        with torch.no_grad():
            for net, tnet in ((self.q1, self.q1_t), (self.q2, self.q2_t)):
                for p, tp in zip(net.parameters(), tnet.parameters(), strict=True):
                    tp.lerp_(p, self.tau)
        return la.detach(), lq.detach(), lal.detach()


def plain_inputs(batch):
    return (batch["observation"], batch["action"], batch["next", "reward"],
            batch["next", "observation"], batch["next", "terminated"])


def check_same_losses(batch_size: int = 256) -> dict:
    """The agent's losses (old and new path) and the plain update's, on one batch with the same
    noise; then both after 5 updates. Raises when they disagree beyond float tolerance."""
    agent = make_agent(0)
    plain = PlainSAC(agent)
    batch = make_batch(batch_size, 1)
    torch.manual_seed(5)
    out = agent.loss(batch.clone())
    ref = {k: float(out[k].detach()) for k in ("loss_actor", "loss_qvalue", "loss_alpha")}
    torch.manual_seed(5)
    got = dict(zip(ref, (float(x) for x in plain.losses(*plain_inputs(batch))), strict=True))
    res = {"sacloss": ref, "plain": got}
    if hasattr(agent, "losses"):
        torch.manual_seed(5)
        res["project"] = {k: float(v) for k, v in agent.losses(batch).items() if k in ref}
    for name in [n for n in res if n != "sacloss"]:
        for k in ref:
            if abs(res[name][k] - ref[k]) > 1e-4 * max(1.0, abs(ref[k])):
                raise AssertionError(f"{name} {k}: {res[name][k]} != SACLoss {ref[k]}")
    for i in range(5):
        torch.manual_seed(10 + i)
        agent.update(batch)
        torch.manual_seed(10 + i)
        plain.update(*plain_inputs(batch))
    diff = max(float((agent.loss.actor_network_params.flatten_keys()[k]
                      - dict(plain.actor.named_parameters())[k.rsplit(".", 2)[-2] + "."
                                                              + k.rsplit(".", 1)[-1]]).abs().max())
               for k in agent.loss.actor_network_params.flatten_keys().keys())
    res["actor_param_max_abs_diff_after_5_updates"] = diff
    if diff > 1e-4:
        raise AssertionError(f"actor parameters differ by {diff} after 5 updates")
    return res


def time_variants(threads: int, rounds: int, updates: int, batch_size: int) -> dict:
    torch.set_num_threads(threads)
    agent = make_agent(0)
    variants = {"project": agent.update,
                "plain": (lambda p: lambda b: p.update(*plain_inputs(b)))(PlainSAC(agent)),
                "plain_foreach": (lambda p: lambda b: p.update(*plain_inputs(b)))(
                    PlainSAC(agent, {"foreach": True})),
                "plain_fused": (lambda p: lambda b: p.update(*plain_inputs(b)))(
                    PlainSAC(agent, {"fused": True}))}
    if hasattr(agent, "update_sacloss"):
        old = make_agent(0)
        variants["project_sacloss"] = old.update_sacloss
    batches = [make_batch(batch_size, s) for s in range(8)]
    for fn in variants.values():  # warm-up
        for b in batches[:3]:
            fn(b)
    rates: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(rounds):
        for name, fn in variants.items():
            t = time.perf_counter()
            for i in range(updates):
                fn(batches[i % len(batches)])
            rates[name].append(updates / (time.perf_counter() - t))
    return {k: {"median_updates_per_s": round(statistics.median(v), 2),
                "rounds": [round(x, 2) for x in v]} for k, v in rates.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--rounds", type=int, default=11)
    p.add_argument("--updates", type=int, default=20, help="updates per variant per round")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--out", help="write the JSON here")
    p.add_argument("--note", default="", help="what else ran on the machine (kept in the JSON)")
    a = p.parse_args(argv)
    res = {"check": check_same_losses(a.batch_size), "batch_size": a.batch_size,
           "obs_dim": OBS, "act_dim": ACT, "agent": "FAST_SAC (2x256)",
           "updates_per_round": a.updates, "interleaved": True, "timings": {}}
    for t in a.threads:
        res["timings"][f"threads_{t}"] = time_variants(t, a.rounds, a.updates, a.batch_size)
        res["timings"][f"threads_{t}"]["cpu"] = machine()
        print(t, {k: v["median_updates_per_s"] for k, v in res["timings"][f"threads_{t}"].items()
                  if k != "cpu"}, flush=True)
    res["cpu"] = machine()
    res["conditions"] = a.note
    print(json.dumps(res["check"], indent=1))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
