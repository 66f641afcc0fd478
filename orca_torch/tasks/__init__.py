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
from orca_torch.tasks.humanoid import (
    HUMANOID_TASKS,
    HumanoidFeatures,
    PoseTask,
    collect_humanoid_demo,
    humanoid_reward_features,
    pose_progress,
)
from orca_torch.tasks.metaworld import (
    METAWORLD_TASKS,
    MetaworldFeatures,
    MetaworldTask,
    check_metaworld_states,
    collect_metaworld_demo,
    expert_cumulative_success,
    expert_policy,
    metaworld_feature_scale,
    metaworld_reward_features,
)
from orca_torch.tasks.misalign import misalign, misalign_index, pause, trim_after_success
from orca_torch.tasks.registry import TaskSpec, collect_demo, make_env, task_names, task_spec
from orca_torch.tasks.run_demos import DemoFrames, run_demos

__all__ = [
    "DemoFrames",
    "HUMANOID_TASKS",
    "HumanoidFeatures",
    "METAWORLD_TASKS",
    "MetaworldFeatures",
    "MetaworldTask",
    "check_metaworld_states",
    "PoseTask",
    "collect_demo",
    "collect_humanoid_demo",
    "humanoid_reward_features",
    "TaskSpec",
    "make_env",
    "misalign",
    "run_demos",
    "misalign_index",
    "pause",
    "pose_progress",
    "task_names",
    "task_spec",
    "trim_after_success",
    "check_demo",
    "collect_metaworld_demo",
    "demo_meta",
    "expert_cumulative_success",
    "expert_policy",
    "load_demo",
    "make_demo",
    "metaworld_feature_scale",
    "metaworld_reward_features",
    "save_demo",
    "write_strip",
    "write_video",
]
