"""Temporal misalignment of demos: the paper's protocol, and pauses.

The protocol (ORCA paper, "Training protocol"): trim the expert demo once it has been
successful for 10% of the horizon; cut the trimmed demo into ``sections`` equal sections;
pick some of them and speed each one up (keep every k-th frame, k = 2, 4, 6, 8 or 10) or
slow it down (repeat each frame 1-5 extra times); always keep the final frame.

Here ``level`` (1-5) sets the strength: a sped-up section keeps every ``2 * level``-th
frame, a slowed-down one repeats each frame ``level`` extra times. How many sections are
changed is ``num_changed`` (default: drawn from 1..sections), which ones are drawn at
random, and with ``speed="mixed"`` each changed section is sped up or slowed down at random;
all draws come from ``seed``. Every output frame records, in ``"index"``, the frame of the
source expert demo it shows, so the index map composes through repeated misalignment.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from orca_torch.tasks.demo import check_demo, demo_meta, set_demo_meta

SPEEDS = ("fast", "slow", "mixed")
LEVELS = (1, 2, 3, 4, 5)


def trim_index(success: torch.Tensor, hold: int) -> int:
    """Number of frames to keep: up to the end of the first run of ``hold`` successes.

    Returns ``len(success)`` when the demo never stays successful that long.
    """
    run = 0
    for i, ok in enumerate(success.tolist()):
        run = run + 1 if ok else 0
        if run >= hold:
            return i + 1
    return len(success)


def trim_after_success(demo: TensorDictBase, *, horizon: int | None = None) -> TensorDictBase:
    """Cuts the demo once it has been successful for 10% of the horizon (consecutively).

    Args:
        demo: a Demo.
        horizon: the task's horizon (default: the demo's ``meta.horizon``, else its length).

    Returns:
        The trimmed demo (a new TensorDict).
    """
    from orca_torch.tasks.metaworld import success_hold_steps

    check_demo(demo)
    horizon = horizon or demo_meta(demo).get("horizon") or demo.batch_size[0]
    keep = trim_index(demo.get("success"), success_hold_steps(int(horizon)))
    return demo[:keep].clone()


def misalign_index(
    length: int,
    *,
    speed: str = "fast",
    level: int = 1,
    sections: int = 5,
    num_changed: int | None = None,
    seed: int = 0,
) -> tuple[torch.Tensor, list[dict]]:
    """The index map of a misaligned demo of ``length`` frames.

    Args:
        length: frames of the (trimmed) source demo.
        speed: ``"fast"``, ``"slow"`` or ``"mixed"``.
        level: 1-5; fast keeps every ``2 * level``-th frame, slow repeats each frame
            ``level`` extra times.
        sections: equal sections the demo is cut into (sizes differ by at most one).
        num_changed: sections to change (default: drawn from ``1..sections``).
        seed: seeds every random choice.

    Returns:
        ``(index, plan)``: ``index`` (M,) int64 into ``0..length-1``, non-decreasing, ending
        with ``length - 1``; ``plan`` lists each section's ``start``, ``stop`` and ``change``
        (``None``, ``"fast"`` or ``"slow"``).

    Example:
        >>> idx, _ = misalign_index(10, speed="fast", level=1, sections=1, seed=0)
        >>> idx.tolist()
        [0, 2, 4, 6, 8, 9]
    """
    if speed not in SPEEDS:
        raise ValueError(f"speed must be one of {SPEEDS}, got {speed!r}")
    if level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}, got {level!r}")
    if not isinstance(length, int) or length < 1:
        raise ValueError(f"length must be an int >= 1, got {length!r}")
    if not isinstance(sections, int) or not 1 <= sections <= length:
        raise ValueError(
            f"sections must be an int in 1..{length} (the demo's length), got {sections!r}"
        )
    if num_changed is not None and (
        not isinstance(num_changed, int) or not 1 <= num_changed <= sections
    ):
        raise ValueError(f"num_changed must be an int in 1..{sections}, got {num_changed!r}")
    rng = np.random.default_rng(seed)
    if num_changed is None:
        num_changed = int(rng.integers(1, sections + 1))
    changed = set(rng.choice(sections, size=num_changed, replace=False).tolist())
    bounds = np.linspace(0, length, sections + 1).round().astype(int)
    pieces, plan = [], []
    for s in range(sections):
        start, stop = int(bounds[s]), int(bounds[s + 1])
        frames = torch.arange(start, stop)
        change = None
        if s in changed:
            change = speed if speed != "mixed" else ("fast", "slow")[int(rng.integers(2))]
            if change == "fast":
                frames = frames[:: 2 * level]
            else:
                frames = frames.repeat_interleave(level + 1)
        pieces.append(frames)
        plan.append({"start": start, "stop": stop, "change": change})
    index = torch.cat(pieces)
    if index[-1] != length - 1:  # a sped-up last section may skip the final frame
        index = torch.cat([index, torch.tensor([length - 1])])
    return index.to(torch.int64), plan


def _reindex(demo: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
    out = demo[index].clone()
    # the source frame of each new frame, composed with any earlier index map
    out.set("index", demo.get("index")[index].clone())
    return out


def misalign(
    demo: TensorDictBase,
    *,
    speed: str = "fast",
    level: int = 1,
    sections: int = 5,
    num_changed: int | None = None,
    seed: int = 0,
    trim: bool = True,
    horizon: int | None = None,
) -> TensorDictBase:
    """A temporally misaligned copy of ``demo`` following the paper's protocol.

    Args:
        demo: an expert Demo.
        speed: ``"fast"``, ``"slow"`` or ``"mixed"``.
        level: 1-5, the strength (see the module docstring).
        sections: equal sections to cut the trimmed demo into.
        num_changed: sections to change (default: drawn from ``1..sections``).
        seed: seeds the choices; the same seed gives the same demo.
        trim: first trim the demo after 10% of the horizon of success.
        horizon: the task's horizon for trimming (default: ``meta.horizon``).

    Returns:
        The misaligned Demo; ``"index"`` maps each frame to the source demo's frame, and
        ``meta`` records ``kind="misaligned"``, ``speed``, ``level``, ``sections``,
        ``misalign_seed`` and the changed sections (``changed``, e.g. ``"0:fast,3:fast"``).
    """
    check_demo(demo)
    source = trim_after_success(demo, horizon=horizon) if trim else demo
    length = source.batch_size[0]
    if sections > length:
        raise ValueError(
            f"sections must be at most the trimmed demo's length ({length}), got {sections}"
        )
    index, plan = misalign_index(
        length, speed=speed, level=level, sections=sections, num_changed=num_changed,
        seed=seed,
    )
    out = _reindex(source, index)
    changed = ",".join(f"{i}:{p['change']}" for i, p in enumerate(plan) if p["change"])
    return set_demo_meta(
        out, kind="misaligned", speed=speed, level=level, sections=sections,
        misalign_seed=seed, changed=changed, source_length=length,
    )


def pause(demo: TensorDictBase, *, at: int, length: int) -> TensorDictBase:
    """Inserts a pause: frame ``at`` is shown ``length`` extra times.

    Args:
        demo: a Demo.
        at: the frame to hold (negative counts from the end).
        length: extra copies, >= 0.

    Returns:
        The paused Demo (``meta.kind="paused"``, ``pause_at``, ``pause_length``).
    """
    check_demo(demo)
    n = demo.batch_size[0]
    if not isinstance(at, int) or not -n <= at < n:
        raise ValueError(f"at must be a frame index in [{-n}, {n}), got {at!r}")
    if not isinstance(length, int) or length < 0:
        raise ValueError(f"length must be an int >= 0, got {length!r}")
    at = at % n
    index = torch.cat([torch.arange(at + 1), torch.full((length,), at), torch.arange(at + 1, n)])
    out = _reindex(demo, index)
    return set_demo_meta(out, kind="paused", pause_at=at, pause_length=length)
