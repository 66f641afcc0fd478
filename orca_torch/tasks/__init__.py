"""Tasks and demonstrations: the paper's Metaworld suite, Humanoid pose sequences, scripted
expert demos and the misalignment protocol.

Importing this package sets ``MUJOCO_GL=egl`` unless a backend was chosen already (see
:mod:`orca_torch.tasks._render`).
"""

from orca_torch.tasks import _render  # noqa: F401  (chooses MUJOCO_GL before mujoco loads)
from orca_torch.tasks.demo import (
    check_demo,
    demo_meta,
    load_demo,
    make_demo,
    save_demo,
    write_strip,
    write_video,
)
from orca_torch.tasks.metaworld import (
    TASKS,
    MetaworldTask,
    collect_metaworld_demo,
    expert_policy,
    metaworld_feature_scale,
    metaworld_reward_features,
)
from orca_torch.tasks.metaworld import make_env as make_metaworld_env

__all__ = [
    "TASKS",
    "MetaworldTask",
    "check_demo",
    "collect_metaworld_demo",
    "demo_meta",
    "expert_policy",
    "load_demo",
    "make_demo",
    "make_metaworld_env",
    "metaworld_feature_scale",
    "metaworld_reward_features",
    "save_demo",
    "write_strip",
    "write_video",
]
