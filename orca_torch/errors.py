"""Errors shared by every layer, and which optional extra a missing module belongs to.

It imports nothing heavy, so that the command line can name a missing extra before
importing torch.
"""

from __future__ import annotations

__all__ = ["UsageError", "EXTRA_OF_MODULE", "missing_extra"]


class UsageError(Exception):
    """Bad arguments found after parsing (the command line's exit code 2)."""


# top-level module -> the extra of ``pyproject.toml`` that installs it (None: no extra
# holds it, install the package itself)
EXTRA_OF_MODULE: dict[str, str | None] = {
    "gymnasium": "envs",
    "metaworld": "envs",
    "mujoco": "envs",
    "imageio": "envs",
    "matplotlib": "plot",
    "torchvision": "vision",
    "ray": "cluster",
    "triton": "triton",
    "tensorboard": "log",
    "wandb": None,
    "mlflow": None,
}


def missing_extra(err: BaseException) -> str | None:
    """For a ``ModuleNotFoundError`` of an optional dependency, how to install it, else None.

    >>> missing_extra(ModuleNotFoundError("No module named 'gymnasium'", name="gymnasium"))
    "needs the 'envs' extra (No module named 'gymnasium'): pip install 'orca_torch[envs]'"
    """
    if not isinstance(err, ModuleNotFoundError) or not err.name:
        return None
    module = err.name.split(".")[0]
    if module not in EXTRA_OF_MODULE:
        return None
    extra = EXTRA_OF_MODULE[module]
    if extra is None:
        return f"needs {module} ({err}): pip install {module}"
    return f"needs the '{extra}' extra ({err}): pip install 'orca_torch[{extra}]'"
