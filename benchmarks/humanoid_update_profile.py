"""Where a SAC update's time goes at Humanoid's sizes (349 observation entries with the time
feature, 17 actions) against Metaworld's (40, 4): the project's agent (``--fast``, 2x256,
batch 256), one torch thread, torch.profiler's self CPU time by operator.

    python benchmarks/humanoid_update_profile.py --updates 30 \
        --out benchmarks/results/humanoid_update_profile.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sac_budget import machine  # noqa: E402

SHAPES = {"humanoid": (349, 17), "metaworld": (40, 4)}


def batch(obs: int, act: int, size: int, seed: int = 0) -> TensorDict:
    """A batch shaped like a replay-buffer sample of collected episodes."""
    g = torch.Generator().manual_seed(seed)
    zeros = torch.zeros(size, 1, dtype=torch.bool)
    return TensorDict({
        "observation": torch.randn(size, obs, generator=g),
        "action": torch.rand(size, act, generator=g) * 2 - 1,
        "done": zeros.clone(), "terminated": zeros.clone(), "truncated": zeros.clone(),
        "next": {"observation": torch.randn(size, obs, generator=g),
                 "reward": torch.randn(size, 1, generator=g),
                 "done": zeros.clone(), "terminated": zeros.clone(),
                 "truncated": zeros.clone()},
    }, batch_size=[size])


def profile(name: str, updates: int, size: int, top: int) -> dict:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile
    from torchrl.data import Bounded

    from orca_torch.agents.sac import FAST_SAC, SACAgent

    obs, act = SHAPES[name]
    torch.manual_seed(0)
    agent = SACAgent(obs, Bounded(-1.0, 1.0, shape=(act,)), FAST_SAC)
    b = batch(obs, act, size)
    for _ in range(5):  # warm-up
        agent.update(b)
    t = time.perf_counter()
    for _ in range(updates):
        agent.update(b)
    ms = 1e3 * (time.perf_counter() - t) / updates
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            agent.update(b)
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows)
    return {"obs_dim": obs, "act_dim": act, "batch": size, "update_ms": round(ms, 2),
            "top_ops": [{"op": e.key, "self_share": round(e.self_cpu_time_total / total, 3),
                         "self_ms_per_update": round(e.self_cpu_time_total / 1e3 / updates, 3),
                         "calls_per_update": e.count // updates} for e in rows[:top]]}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--out")
    p.add_argument("--note", default="")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    res = {name: profile(name, a.updates, a.batch, a.top) for name in SHAPES}
    res["cpu"], res["conditions"] = machine(), a.note
    print(json.dumps(res, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
