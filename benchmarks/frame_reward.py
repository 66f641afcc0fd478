"""What the frame reward of ``--reward-input pixels`` costs on this machine, and whether
rendering without shadows (``--no-shadows``) keeps the reward's ranking.

1. Rendering, ms a frame (door-close-v3, software GL here): the agent's 84x84 alone, the
   reward's 224x224 alone, and both from one render (what training does), with and without
   shadows and reflections.
2. The reward per episode: a 125-step episode's 224x224 frames through the ResNet-50
   (layer 4, 100352 features) and ORCA against a demo, on 1 and 2 threads.
3. Ranking: ORCA returns (cosine, raw probabilities summed) of the scripted expert on other
   scenes against a uniform-random policy's, from a demo collected the same way, with and
   without shadows. Random encoder weights unless ``--encoder-weights FILE`` is given (say
   which in any claim: random weights are not the paper's features).

    python benchmarks/frame_reward.py [--task door-close-v3] [--video FILE] \
        [--encoder-weights FILE] [--experts 2] [--randoms 2] [--out FILE.json]

(``--video``: the demo is that recording, imported at 224 px with its orientation
detected, instead of the scripted expert's rendered demo; the ranking then compares it with
learner frames rendered both with and without shadows. The result is printed, and written
to ``--out`` when given.)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine  # noqa: E402

TASK = "door-close-v3"  # the default task; --task sets another


def render_ms(frames: int = 10) -> dict:
    from orca_torch.tasks.metaworld import make_gym_env

    out = {}
    for shadows in (True, False):
        for name, kw in (("84", dict(pixels=True, size=84)),
                         ("224", dict(pixels=False, size=84, reward_size=224)),
                         ("84+224 one render", dict(pixels=True, size=84, reward_size=224))):
            env = make_gym_env(TASK, seed=0, shadows=shadows, **kw)
            env.reset()
            action = np.zeros(env.action_space.shape, dtype=np.float32)
            env.step(action)
            t0 = time.perf_counter()
            for _ in range(frames):
                env.step(action)
            out[f"{name}, shadows {'on' if shadows else 'off'}"] = round(
                (time.perf_counter() - t0) / frames * 1e3, 1)
            env.close()
    return out


def encoder(weights):
    from orca_torch.encoders import ResNetEncoder

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return ResNetEncoder(weights=weights, size=224).eval()


def episode_frames(policy: str, seed: int, shadows: bool) -> torch.Tensor:
    """(126, 224, 224, 3): the reset frame and 125 steps of the expert or a random policy."""
    from orca_torch.tasks import collect_demo
    from orca_torch.tasks.metaworld import make_gym_env

    if policy == "expert":
        d = collect_demo(TASK, seed=seed, pixels=True, size=224, shadows=shadows,
                         full_episode=True)
        return d.get("pixels")
    env = make_gym_env(TASK, seed=seed, pixels=True, size=224, shadows=shadows)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset()
    frames = [obs["pixels"]]
    for _ in range(env.horizon):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, _, term, trunc, _ = env.step(a)
        frames.append(obs["pixels"])
        if term or trunc:
            break
    env.close()
    return torch.from_numpy(np.stack(frames))


def ranking(weights, experts: int, randoms: int, video: str | None = None) -> dict:
    from orca_torch import SequenceReward
    from orca_torch.tasks import collect_demo
    from orca_torch.tasks.video import import_video

    enc = encoder(weights)
    out = {}
    recorded = (None if video is None else
                import_video(video, task=TASK, size=224, orientation="auto"))
    for shadows in (True, False):
        t0 = time.perf_counter()
        demo = recorded if recorded is not None else collect_demo(
            TASK, seed=1000, pixels=True, size=224, shadows=shadows)
        module = SequenceReward("orca", demo.get("pixels"), encoder=enc, metric="cosine",
                                scale=None, tau=1.0)
        returns = {}
        for policy, seeds in (("expert", range(1, 1 + experts)),
                              ("random", range(1, 1 + randoms))):
            vals = []
            for s in seeds:
                frames = episode_frames(policy, s, shadows)[1:]  # the frames steps reach
                with torch.inference_mode():
                    vals.append(float(module(frames[None]).sum()))
            returns[policy] = vals
        out[f"shadows {'on' if shadows else 'off'}"] = {
            "orca_return": returns,
            "expert_above_every_random": min(returns["expert"]) > max(returns["random"]),
            "demo_frames": int(demo.batch_size[0]),
            "seconds": round(time.perf_counter() - t0, 1),
        }
    return out


def reward_cost(weights) -> dict:
    from orca_torch import SequenceReward

    out = {}
    demo = torch.randint(0, 256, (60, 224, 224, 3), dtype=torch.uint8)
    frames = torch.randint(0, 256, (1, 125, 224, 224, 3), dtype=torch.uint8)
    enc = encoder(weights)
    module = SequenceReward("orca", demo, encoder=enc, metric="cosine", scale=None, tau=1.0)
    for th in (1, 2):
        torch.set_num_threads(th)
        with torch.inference_mode():
            module(frames[:, :8])
            t0 = time.perf_counter()
            module(frames)
            total = time.perf_counter() - t0
            t0 = time.perf_counter()
            enc(frames[0])
            enc_s = time.perf_counter() - t0
        out[f"{th} thread{'s' * (th > 1)}"] = {
            "episode_s": round(total, 2), "encoder_s": round(enc_s, 2),
            "ms_per_frame": round(enc_s / 125 * 1e3, 1)}
    return out


def main() -> None:
    global TASK
    ap = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("--task", default=TASK)
    ap.add_argument("--video", default=None, help="a recording of the task as the demo")
    ap.add_argument("--encoder-weights", default=None)
    ap.add_argument("--experts", type=int, default=2)
    ap.add_argument("--randoms", type=int, default=2)
    ap.add_argument("--out", default=None,
                    help="write the result there (e.g. benchmarks/results/frame_reward.json)")
    args = ap.parse_args()
    TASK = args.task
    res = {
        "command": " ".join(["python benchmarks/frame_reward.py", *sys.argv[1:]]),
        "encoder_weights": args.encoder_weights or "random (not the paper's features)",
        "render_ms_per_step": render_ms(),
        "reward_per_125_step_episode": reward_cost(args.encoder_weights),
        "ranking": ranking(args.encoder_weights, args.experts, args.randoms, args.video),
        "task": TASK, "video": args.video,
    }
    res["machine"] = machine()
    if args.out is not None:
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
