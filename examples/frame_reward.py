"""ORCA rewards from the frames of a demo video: rank a few episodes by what they earn.

The reward of the paper's setting in a few lines of public API: a demo imported from a
video, misaligned, a frame encoder (a file from `orca-torch encoder train`, `resnet50`, a
torchvision weights file or a TorchScript module), and ORCA on the cosine cost of the
frames' features. The learner's episodes are rendered from the task's camera as the demo
was (same size and render settings). No training: see `orca-torch train --reward-input
pixels` for that.

    python examples/frame_reward.py --video docs/protocol-video/inputs/door-close-v3.mp4 \
        --encoder docs/protocol-video/inputs/encoders/door-close-v3.pt
"""

from __future__ import annotations

import argparse

import torch

from orca_torch import ORCAReward
from orca_torch.encoder_files import load_encoder
from orca_torch.tasks import collect_demo, misalign
from orca_torch.tasks.frames import explore_frames
from orca_torch.tasks.video import import_video


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="door-close-v3")
    ap.add_argument("--video", required=True, help="the demo video (mp4, gif, frame folder)")
    ap.add_argument("--encoder", required=True, help="FILE, resnet50 or a URL")
    ap.add_argument("--size", type=int, default=64)
    args = ap.parse_args()

    demo = import_video(args.video, task=args.task, size=args.size, orientation="auto")
    demo = misalign(demo, speed="fast", level=2, seed=0)
    reward = ORCAReward(demo["pixels"], encoder=load_encoder(args.encoder),
                        metric="cosine", context=3, scale=None)  # the raw rewards

    render = {"shadows": False, "lite_render": True}  # as the demos of docs/protocol-video
    expert = collect_demo(args.task, seed=2000, pixels=True, size=args.size,
                          full_episode=True, **render)["pixels"]
    episodes = {"expert, another scene": expert, "expert, reversed": expert.flip(0)}
    for i, frames in enumerate(explore_frames(args.task, seeds=[3000, 3001], size=args.size,
                                              **render)):
        episodes[f"random policy {i}"] = frames
    with torch.no_grad():
        for name, frames in episodes.items():
            r = reward(frames[None])[0]  # (T,) rewards of one episode's frames
            print(f"{name:24s} summed ORCA reward {float(r.sum()):10.4g}, "
                  f"last step {float(r[-1]):.3g}, steps {len(r)}")


if __name__ == "__main__":
    main()
