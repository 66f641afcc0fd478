"""Pure tensor maths: ORCA, its baselines, cost matrices and demo pooling.

Every function takes plain tensors with any leading batch dims (rollouts B, demos D) and
holds no state; the modules and TorchRL transforms of :mod:`orca_torch` call them.
"""

from orca_torch.functional._checks import set_value_checks, value_checks, value_checks_enabled
from orca_torch.functional._native import NativeInfo
from orca_torch.functional._native import info as native_info
from orca_torch.functional.cost import cost_matrix
from orca_torch.functional.orca import (
    orca_coverage,
    orca_rewards,
    orca_stream_init,
    orca_stream_step,
)
from orca_torch.functional.pool import pool_demos
from orca_torch.functional.registry import (
    get_reward_fn,
    is_causal,
    is_log_space,
    register_reward_fn,
    reward_fn_defaults,
    reward_fn_names,
)

register_reward_fn("orca", orca_rewards, options=("tau", "smooth"), causal=True)

__all__ = [
    "NativeInfo",
    "cost_matrix",
    "get_reward_fn",
    "is_causal",
    "is_log_space",
    "native_info",
    "orca_coverage",
    "orca_rewards",
    "orca_stream_init",
    "orca_stream_step",
    "pool_demos",
    "register_reward_fn",
    "reward_fn_defaults",
    "reward_fn_names",
    "set_value_checks",
    "value_checks",
    "value_checks_enabled",
]

# --- baselines ---
from orca_torch.functional.dtw import dtw_rewards  # noqa: E402
from orca_torch.functional.ot import ot_rewards  # noqa: E402
from orca_torch.functional.simple import (  # noqa: E402
    even_rewards,
    final_frame_rewards,
    stretched_identity_band,
    threshold_rewards,
)
from orca_torch.functional.temporal_ot import temporal_ot_rewards  # noqa: E402

__all__ += [
    "dtw_rewards",
    "even_rewards",
    "final_frame_rewards",
    "ot_rewards",
    "stretched_identity_band",
    "temporal_ot_rewards",
    "threshold_rewards",
]

# --- ORCA reward shapes with the demo's own cost unit (scale="calibrated" | "progress") ---
from orca_torch.functional.shaping import (  # noqa: E402
    calibrated_log_rewards,
    demo_cost_scale,
    orca_progress_rewards,
)

__all__ += ["calibrated_log_rewards", "demo_cost_scale", "orca_progress_rewards"]
