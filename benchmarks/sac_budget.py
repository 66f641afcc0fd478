"""Where a protocol run's time goes: env steps (collection and relabelling) against SAC updates.

Issue 12 asks whether SAC updates dominate a CPU run and, if so, whether fewer updates per
step (``update_every=2``) or a smaller batch buy more env steps. This builds the protocol's
run (state SAC, ``fast``: 2x256, batch 256, one update per step, one thread) through
:func:`orca_torch.training.loop.setup`, collects whole episodes with the same collector as
:func:`~orca_torch.training.loop.train`, and times collection and updates apart, for each
batch size asked for. The wall time of a 50k-step run under each choice follows from those
per-step costs (after the 2000 random steps every env step owes ``1 / update_every`` updates);
evaluations (10 episodes every 10k steps, a few percent of the env steps) and setup are left
out of that projection.

    python benchmarks/sac_budget.py --task door-close-v3 --reward orca --episodes 6 \
        --out benchmarks/results/sac_budget.json --note "what else ran"

Other processes on the machine slow both parts alike; the shares are what matter.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def machine() -> dict:
    """The CPU model, its vector ISA, the torch version: every result file records them."""
    import platform

    import torch

    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    model = next((line.split(":", 1)[1].strip() for line in info.splitlines()
                  if line.startswith("model name")), platform.processor())
    flags = set(next((line.split(":", 1)[1].split() for line in info.splitlines()
                      if line.startswith("flags")), []))
    isa = [f for f in ("avx512f", "avx2", "fma") if f in flags]
    return {"model": model, "isa": isa, "torch": torch.__version__,
            "threads": torch.get_num_threads()}


def measure(task: str, reward: str, episodes: int, batch_sizes: list[int],
            updates: int, fast: bool = True, episode_end: str = "task") -> dict:
    import torch
    from torchrl.collectors import Collector

    from orca_torch.training.config import TrainConfig
    from orca_torch.training.loop import collect, make_envs, setup

    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(task=task, reward=reward, agent="sac", fast=fast, steps=10**6,
                          misaligned="fast:2", threads=1, progress_bar=False, logger="csv",
                          episode_end=episode_end, out=str(Path(tmp) / "run"))
        cfg.validate()
        run = setup(cfg)
        run.explore.random = False  # time the policy's forward pass, as after random steps
        env = make_envs(cfg, cfg.seed, run.agent.uses_pixels)
        collector = Collector(env, run.explore, frames_per_batch=run.horizon,
                              total_frames=-1, trajs_per_batch=1, traj_format="cat",
                              auto_register_policy_transforms=False)
        steps, t_collect = 0, 0.0
        t = time.perf_counter()
        try:
            for i, batch in enumerate(collector):
                steps += collect(run, batch)  # relabels the episode on its way into the buffer
                now = time.perf_counter()
                if i > 0:  # the first episode pays for warm-up
                    t_collect += now - t
                else:
                    steps = 0
                t = now
                if i >= episodes:
                    break
        finally:
            collector.shutdown()
        per_step = t_collect / steps
        acfg = run.agent.config
        out = {"task": task, "reward": reward, "episode_end": episode_end,
               "obs_dim": int(run.rb.sample(1).get("observation").shape[-1]),
               "episode_steps_mean": steps / episodes,
               "torch_threads": torch.get_num_threads(),
               "agent": {"fast": fast, "hidden": acfg.hidden, "depth": acfg.depth,
                         "update_every": acfg.update_every},
               "collect_ms_per_step": 1e3 * per_step, "steps_timed": steps, "update_ms": {}}
        for bs in batch_sizes:
            run.agent.update(run.rb.sample(bs))  # warm-up
            t = time.perf_counter()
            for _ in range(updates):
                run.agent.update(run.rb.sample(bs))
            out["update_ms"][str(bs)] = 1e3 * (time.perf_counter() - t) / updates
    random_steps, total = run.agent.config.random_steps, 50_000
    out["cpu"] = machine()
    out["projected_50k_min"] = {
        f"batch{bs}_every{k}": round((total * per_step
                                      + (total - random_steps) / k * ms / 1e3) / 60, 1)
        for bs, ms in ((int(b), m) for b, m in out["update_ms"].items()) for k in (1, 2)
    }
    out["projected_1m_h"] = {
        f"batch{bs}_every{k}": round((1e6 * per_step + (1e6 - random_steps) / k * ms / 1e3)
                                     / 3600, 1)
        for bs, ms in ((int(b), m) for b, m in out["update_ms"].items()) for k in (1, 2)
    }
    out["env_steps_per_s"] = round(1 / per_step, 1)
    out["updates_per_s"] = {b: round(1e3 / m, 1) for b, m in out["update_ms"].items()}
    upd = out["update_ms"][str(batch_sizes[0])]
    out["update_share_every1"] = upd / (upd + 1e3 * per_step)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="door-close-v3")
    p.add_argument("--reward", default="orca")
    p.add_argument("--episodes", type=int, default=6, help="episodes timed (after one warm-up)")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 128])
    p.add_argument("--updates", type=int, default=300, help="updates timed per batch size")
    p.add_argument("--out", help="write the JSON here")
    p.add_argument("--note", default="", help="what else ran on the machine (kept in the JSON)")
    p.add_argument("--episode-end", default="task", choices=("task", "fall", "horizon"),
                   help="a Humanoid task's episode rule (train's --episode-end)")
    p.add_argument("--paper-agent", action="store_true",
                   help="time the default (paper) SAC, 2x1024, instead of --fast's 2x256")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.updates < 1 or min(a.batch_sizes) < 1:
        p.error("--episodes, --updates and --batch-sizes must be >= 1")
    res = measure(a.task, a.reward, a.episodes, a.batch_sizes, a.updates, fast=not a.paper_agent,
                  episode_end=a.episode_end)
    res["conditions"] = a.note
    print(json.dumps(res, indent=1))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
