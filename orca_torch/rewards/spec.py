"""What a reward is made of, decided once: the scales, the schedule syntax.
"""

from __future__ import annotations

import math
from typing import Any

_NAMED_SCALES = ("first_episode", "bounded", "calibrated", "progress")
# ORCA shapes measured in each demo's own cost unit (they hold the demo_cost_scale buffer)
DEMO_UNIT_SCALES = ("calibrated", "progress")
# scales whose factor target_return / |sum| is fixed on the first trajectory rewarded
FIRST_EPISODE_SCALES = ("first_episode", *DEMO_UNIT_SCALES)
# the summed reward that factor gives the first trajectory, unless told otherwise
DEFAULT_TARGET_RETURN = 10.0



def check_scale(scale: Any) -> str | float | None:
    if scale is None or scale in _NAMED_SCALES:
        return scale
    if isinstance(scale, bool) or not isinstance(scale, (int, float)):
        raise ValueError(
            f"scale must be None, one of {list(_NAMED_SCALES)} or a number > 0, got {scale!r}."
        )
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"a numeric scale must be finite and > 0, got {scale!r}.")
    return float(scale)



# ------------------------------------------------------------------------------ schedule
def parse_reward_schedule(spec: str) -> list[tuple[str, int | None]]:
    """``"temporal_ot:500000,orca"`` -> ``[("temporal_ot", 500000), ("orca", None)]``.

    Each entry is ``name[:steps]``: the method is used for that many env steps, the last
    one for the rest of the run. Names are checked against ``known`` methods by
    :class:`RewardSchedule`'s callers; this parser checks the syntax only.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(
            f"a reward schedule is a method name or a list like 'temporal_ot:500000,orca', "
            f"got {spec!r}."
        )
    out: list[tuple[str, int | None]] = []
    parts = [p.strip() for p in spec.split(",")]
    for i, part in enumerate(parts):
        name, sep, steps = part.partition(":")
        if not name:
            raise ValueError(f"empty method name in the reward schedule {spec!r}.")
        if sep:
            if not steps.isdigit() or int(steps) <= 0:
                raise ValueError(
                    f"steps of {name!r} in {spec!r} must be a positive integer, got {steps!r}."
                )
            if i == len(parts) - 1:
                raise ValueError(
                    f"the last method of {spec!r} runs for the rest of the run: drop its "
                    f"':{steps}'."
                )
            out.append((name, int(steps)))
        elif i < len(parts) - 1:
            raise ValueError(
                f"every method but the last needs a step count, e.g. '{name}:500000', in "
                f"{spec!r}."
            )
        else:
            out.append((name, None))
    return out


