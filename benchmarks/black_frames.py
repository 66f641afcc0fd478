"""Counts the all-black frames a tiny pixel DrQ-v2 run renders (its training and evaluation
envs in one process, an evaluation every 125 steps inside one 500-step segment).

    MUJOCO_GL=egl python benchmarks/black_frames.py [--out /tmp/black_frames]

A frame whose every pixel is 0 never comes from a Metaworld scene: it is a frame read back
from a GL context that was not the env's own (see README, "Found later"). Prints the count
of frames rendered and of black ones, run by run in the order they rendered (an env freed
before may share its label with a later one: labels come from object ids).
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="/tmp/black_frames", help="the run folder (replaced)")
    args = parser.parse_args()

    from orca_torch.tasks import _gym
    from orca_torch.training import TrainConfig, train

    rendered: list[tuple[int, bool]] = []
    render_frame = _gym.TaskAdapter.render_frame

    def counting(self):
        frame = render_frame(self)
        rendered.append((id(self), bool(frame.max() == 0)))
        return frame

    _gym.TaskAdapter.render_frame = counting
    shutil.rmtree(args.out, ignore_errors=True)
    cfg = TrainConfig(task="door-close-v3", misaligned="fast:2", agent="drqv2", pixel_size=24,
                      reward_input="pixels", reward_size=24, encoder_weights="random",
                      steps=500, eval_every=125, eval_episodes=1, checkpoint_every=500,
                      checkpoint_minutes=0.0, threads=1, device="cpu", progress_bar=False,
                      agent_options={"random_steps": 125, "hidden": 16, "batch_size": 8,
                                     "feature_dim": 8, "channels": 4, "buffer_size": 600},
                      out=args.out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the random-weight encoder's warning
        train(cfg)
    names: dict[int, str] = {}
    for (env, black), group in itertools.groupby(rendered):
        label = names.setdefault(env, f"env {len(names)}")
        print(f"{label}: {len(list(group))} frames{' BLACK' if black else ''}")
    print(f"frames {len(rendered)}, black {sum(b for _, b in rendered)}")


if __name__ == "__main__":
    main()
