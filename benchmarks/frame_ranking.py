"""The reward-ranking check on frames, before any training: does a reward from a demo video
rank the scripted expert's episodes on other scenes above random behaviour, and an episode
in order above the same episode reversed? One row per task and encoder.

Encoders: ``trained`` (``--trained``, a file from ``orca-torch encoder train`` per task, on
``--size`` frames), ``resnet50-random`` (the package's ResNet-50 with random weights, on
224x224 frames: ImageNet weights cannot be had here) and ``state`` (the state runs' reward:
Metaworld features of the expert demo's states, Euclidean, tau 10). The frame rewards take
the demo video (``--demo``, imported by ``demos import``; imported again at 224 for the
ResNet from the same video, ``--video``), the state reward the scripted expert's demo of
the same scene; every demo is misaligned as the runs' (``--misaligned``, seed 1000). The
learner's episodes are rendered as the runs render them (``--no-shadows``,
``--lite-render``): ``--experts`` scripted-expert episodes on scenes 2000, 2001, ... to the
horizon, ``--randoms`` episodes of a random policy (sticky and uniform in turn) on scenes
3000, 3001, ...

For each reward (ORCA at its default temperature, the paper's; ORCA ``progress``, the tuned
scale) it reports P(expert > random) over every (expert, random) pair of summed rewards,
P(in order > reversed) over the experts, and the summed rewards themselves.

    python benchmarks/frame_ranking.py --tasks door-close-v3 button-press-v3 window-open-v3 \
        --trained 'encoders/{task}.pt' --demo 'demos/{task}.pt' --video 'demos/{task}.mp4' \
        --no-shadows --lite-render --out benchmarks/results/frame_ranking.json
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

EXPERT_SEED, RANDOM_SEED, DEMO_SEED = 2000, 3000, 1000
RESNET_SIZE = 224


def episodes(task: str, *, experts: int, randoms: int, sizes: tuple[int, ...], shadows: bool,
             lite_render: bool) -> list[dict]:
    """The learner episodes: states and frames at each of ``sizes`` (one env per size,
    stepped with the same actions: the same states, each size rendered natively)."""
    from orca_torch.tasks.metaworld import expert_policy, get_task, make_gym_env

    spec = get_task(task)
    out = []
    plan = [("expert", EXPERT_SEED + i) for i in range(experts)]
    plan += [("random", RANDOM_SEED + i) for i in range(randoms)]
    for k, (kind, seed) in enumerate(plan):
        envs = [make_gym_env(task, pixels=True, size=s, seed=seed, time_feature=False,
                             shadows=shadows, lite_render=lite_render) for s in sizes]
        obs = [e.reset()[0] for e in envs]
        rng = np.random.default_rng(seed)
        policy = expert_policy(spec) if kind == "expert" else None
        sticky = k % 2 == 0
        action = rng.uniform(-1, 1, envs[0].action_space.shape).astype(np.float32)
        states, frames = [obs[0]["observation"]], [[o["pixels"]] for o in obs]
        for _ in range(spec.horizon):
            if policy is not None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    action = np.clip(policy.get_action(
                        obs[0]["observation"].astype(np.float64)), -1, 1).astype(np.float32)
            elif not sticky or rng.random() < 0.1:
                action = rng.uniform(-1, 1, envs[0].action_space.shape).astype(np.float32)
            obs = [e.step(action)[0] for e in envs]
            states.append(obs[0]["observation"])
            for f, o in zip(frames, obs, strict=True):
                f.append(o["pixels"])
        for e in envs:
            e.close()
        out.append({"kind": kind, "seed": seed, "states": torch.from_numpy(np.stack(states)),
                    **{f"frames{s}": torch.from_numpy(np.stack(f))
                       for s, f in zip(sizes, frames, strict=True)}})
    return out


def _misaligned(demo, misaligned: str):
    from orca_torch.tasks import misalign
    from orca_torch.training.config import parse_misaligned

    speed, level = parse_misaligned(misaligned)
    return misalign(demo, speed=speed, level=level, seed=DEMO_SEED)


def rewards_for(task: str, encoder: str, eps: list[dict], args) -> dict:
    from orca_torch import SequenceReward
    from orca_torch.encoder_files import load_encoder
    from orca_torch.encoders import ResNetEncoder
    from orca_torch.tasks import collect_demo, load_demo, task_spec
    from orca_torch.tasks.video import import_video

    if encoder == "state":
        demo = _misaligned(collect_demo(task, seed=DEMO_SEED, pixels=False), args.misaligned)
        inputs, feats = demo.get("state"), task_spec(task).reward_features([demo])
        common = dict(metric="euclidean", context=3, **feats)
        options = task_spec(task).options_for("orca")
        key = "states"
    elif encoder == "trained":
        demo = _misaligned(load_demo(args.demo.replace("{task}", task)), args.misaligned)
        enc = load_encoder(args.trained.replace("{task}", task))
        inputs, common, options = demo.get("pixels"), dict(encoder=enc, metric="cosine",
                                                           context=3), {}
        key = f"frames{enc.size}"
    else:  # resnet50-random on the same video, imported at 224
        video = import_video(args.video.replace("{task}", task), task=task, size=RESNET_SIZE,
                             orientation="auto")
        demo = _misaligned(video, args.misaligned)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            enc = ResNetEncoder(weights=None, size=RESNET_SIZE, pool=False)
        inputs, common, options = demo.get("pixels"), dict(encoder=enc, metric="cosine",
                                                           context=3), {}
        key = f"frames{RESNET_SIZE}"
    t0 = time.perf_counter()
    encoder_module = common.pop("encoder", None)
    if encoder_module is not None:  # frames encoded once, for both scales (the same maths
        with torch.no_grad():       # as the module encoding them itself)
            inputs = encoder_module(inputs)
            feats = {id(ep): encoder_module(ep[key]) for ep in eps}
    else:
        feats = {id(ep): ep[key] for ep in eps}
    encode_s = time.perf_counter() - t0
    out = {}
    for label, scale, opts in (("orca (paper's)", None, options), ("orca progress (tuned)",
                                                                   "progress", {})):
        # (progress: the factor the first episode fixes scales every sum alike)
        module = SequenceReward("orca", inputs, scale=scale, **common, **opts).eval()
        t0 = time.perf_counter()
        sums, reversed_sums = [], []
        with torch.no_grad():
            for ep in eps:
                x = feats[id(ep)]
                r = module(x[1:][None], initial=x[:1])  # (1, T): the reset frame first
                sums.append(float(r.sum()))
                if ep["kind"] == "expert":
                    rev = torch.cat([x[:1], x[1:].flip(0)])
                    reversed_sums.append(float(module(rev[1:][None], initial=rev[:1]).sum()))
        kinds = [ep["kind"] for ep in eps]
        expert = [s for s, k in zip(sums, kinds, strict=True) if k == "expert"]
        random = [s for s, k in zip(sums, kinds, strict=True) if k == "random"]
        wins = [(e > r) + 0.5 * (e == r) for e in expert for r in random]
        order = [(e > v) + 0.5 * (e == v) for e, v in zip(expert, reversed_sums, strict=True)]
        out[label] = {
            "p_expert_over_random": round(float(np.mean(wins)), 3),
            "p_in_order_over_reversed": round(float(np.mean(order)), 3),
            "expert": [round(v, 4) for v in expert], "random": [round(v, 4) for v in random],
            "reversed": [round(v, 4) for v in reversed_sums],
            "seconds": round(time.perf_counter() - t0 + encode_s, 1),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", required=True)
    ap.add_argument("--encoders", nargs="+", default=["trained", "resnet50-random", "state"],
                    choices=["trained", "resnet50-random", "state"])
    ap.add_argument("--trained", default="encoders/{task}.pt")
    ap.add_argument("--demo", default="demos/{task}.pt", help="the imported video demo")
    ap.add_argument("--video", default="demos/{task}.mp4", help="its video (for 224 px)")
    ap.add_argument("--misaligned", default="fast:2")
    ap.add_argument("--experts", type=int, default=3)
    ap.add_argument("--randoms", type=int, default=3)
    ap.add_argument("--size", type=int, default=64, help="the trained encoders' frames")
    ap.add_argument("--no-shadows", dest="shadows", action="store_false")
    ap.add_argument("--lite-render", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON result (default: print only)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = tuple(sorted({args.size} | ({RESNET_SIZE} if "resnet50-random" in args.encoders
                                        else set())))
    result = {"machine": machine(), "command": " ".join(sys.argv), "tasks": {}}
    for task in args.tasks:
        t0 = time.perf_counter()
        eps = episodes(task, experts=args.experts, randoms=args.randoms, sizes=sizes,
                       shadows=args.shadows, lite_render=args.lite_render)
        row = {"render_seconds": round(time.perf_counter() - t0, 1)}
        for enc in args.encoders:
            row[enc] = rewards_for(task, enc, eps, args)
            print(task, enc, {k: (v["p_expert_over_random"], v["p_in_order_over_reversed"])
                              for k, v in row[enc].items()}, flush=True)
        result["tasks"][task] = row
        if args.out is not None:  # after each task: a long run keeps what it measured
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(result, indent=1) + "\n")
    if args.out is None:
        print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
