"""The TensorDict keys a reward module reads and writes: ``module.tensor_keys``, one property
per key and ``set_keys``, as torchrl's losses have them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Self

from tensordict import NestedKey
from tensordict.utils import unravel_key

# the keys that are unravelled when set (the others are kept as given, as they always were)
_UNRAVELLED = ("in_key", "initial_key", "out_key", "env_reward_key")


@dataclasses.dataclass
class AcceptedKeys:
    """The TensorDict keys a :class:`~orca_torch.rewards.SequenceReward` reads and writes;
    change them with :meth:`TensorKeys.set_keys` (as torchrl's losses do).

    Attributes:
        in_key: the learner frames reached by each step (the reward at step t is computed
            from the frame reached by that step, so the default is ``("next",
            "observation")``).
        initial_key: the frame a step starts from: the value at a trajectory's first step
            is its reset frame; ``in_key`` without its leading ``"next"`` unless set. Read
            only with ``trajectory_features``.
        out_key: where the rewards are written.
        env_reward_key: where the environment's reward found at ``out_key`` is kept (once:
            relabelling again does not overwrite it); None: not kept.
        mask_key, traj_key, done_key: what delimits trajectories in a TensorDict batch (see
            :func:`~orca_torch.rewards.segment_trajectories`).
        demo_key: the entry of Demo TensorDicts read as the demo frames
            (``"pixels"`` when ``in_key`` ends with ``"pixels"``, else ``"state"``,
            unless set).
    """

    in_key: NestedKey = ("next", "observation")
    initial_key: NestedKey | None = "observation"
    out_key: NestedKey = ("next", "reward")
    env_reward_key: NestedKey | None = ("next", "env_reward")
    mask_key: NestedKey | None = ("collector", "mask")
    traj_key: NestedKey | None = ("collector", "traj_ids")
    done_key: NestedKey | None = ("next", "done")
    demo_key: NestedKey = "state"


def strip_next(key: NestedKey) -> NestedKey | None:
    """``key`` without its leading ``"next"`` (None for a key outside ``"next"``)."""
    key = unravel_key(key)
    if isinstance(key, tuple) and len(key) > 1 and key[0] == "next":
        return key[1] if len(key) == 2 else key[1:]
    return None


def _tensor_key(name: str) -> property:
    """``module.<name>``: the entry of ``module.tensor_keys`` (set with ``set_keys``)."""

    def get(self):
        return getattr(self.tensor_keys, name)

    def put(self, value):
        self.set_keys(**{name: value})

    return property(get, put, doc=f"``tensor_keys.{name}`` (see :meth:`TensorKeys.set_keys`).")


class TensorKeys:
    """What a reward module has of its TensorDict keys: ``tensor_keys`` (an
    :class:`AcceptedKeys`), the properties ``in_key``, ``out_key``... and :meth:`set_keys`.
    """

    # the class a module's tensor_keys is; also where pickles of modules find it
    _AcceptedKeys = AcceptedKeys
    tensor_keys: AcceptedKeys

    in_key = _tensor_key("in_key")
    initial_key = _tensor_key("initial_key")
    out_key = _tensor_key("out_key")
    env_reward_key = _tensor_key("env_reward_key")
    mask_key = _tensor_key("mask_key")
    traj_key = _tensor_key("traj_key")
    done_key = _tensor_key("done_key")
    demo_key = _tensor_key("demo_key")

    def set_keys(self, **keys: NestedKey | None) -> Self:
        """Sets TensorDict keys by name (those of :class:`AcceptedKeys`) and returns the
        module. Only the keys named change (``initial_key`` and ``demo_key`` are derived from
        ``in_key`` at construction only); ``demo_key`` names the demos' entry, read when
        demos are set.

        Example:
            >>> import torch
            >>> from orca_torch.rewards import SequenceReward
            >>> m = SequenceReward("dtw", torch.eye(3), metric="euclidean")
            >>> m.set_keys(in_key=("next", "state"), initial_key="state").initial_key
            'state'
        """
        names = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        unknown = sorted(set(keys) - names)
        if unknown:
            raise ValueError(
                f"{type(self).__name__}.set_keys got {unknown}; the keys it reads and writes "
                f"are {sorted(names)}."
            )
        changed = {}
        for name, key in keys.items():
            if name in ("in_key", "out_key") and key is None:
                raise ValueError(f"{name} cannot be None: it is where the module "
                                 f"{'reads its frames' if name == 'in_key' else 'writes'}.")
            changed[name] = unravel_key(key) if name in _UNRAVELLED and key is not None else key
        # a new object, not an edit: a shallow copy of the module keeps its own keys
        self.tensor_keys = dataclasses.replace(self.tensor_keys, **changed)
        return self

    def _init_keys(self, *, in_key: NestedKey, initial_key: NestedKey | None,
                   out_key: NestedKey, env_reward_key: NestedKey | None,
                   mask_key: NestedKey | None, traj_key: NestedKey | None,
                   done_key: NestedKey | None, demo_key: NestedKey | None) -> None:
        """Sets every key at construction: ``initial_key`` defaults to ``in_key`` without
        its leading ``"next"``, ``demo_key`` to ``"pixels"`` when ``in_key`` ends with
        ``"pixels"``, else ``"state"``."""
        in_key = unravel_key(in_key)
        if initial_key is None:
            initial_key = strip_next(in_key)
        if demo_key is None:
            last = in_key[-1] if isinstance(in_key, tuple) else in_key
            demo_key = "pixels" if last == "pixels" else "state"
        self.tensor_keys = self._AcceptedKeys()
        self.set_keys(
            in_key=in_key, initial_key=initial_key, out_key=out_key,
            env_reward_key=env_reward_key, mask_key=mask_key, traj_key=traj_key,
            done_key=done_key, demo_key=demo_key,
        )

    def _pop_pickled_keys(self, state: dict[str, Any]) -> dict[str, Any]:
        """The keys a module pickled before ``tensor_keys`` kept as plain attributes, popped
        from its pickled ``state`` (``__setstate__``)."""
        names = [f.name for f in dataclasses.fields(self._AcceptedKeys)]
        return {n: state.pop(n) for n in names if n in state}
