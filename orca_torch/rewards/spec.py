"""What a run's reward is, decided once: the scales, the schedule syntax, the reward spec.

Every layer that needs to know a reward's name, scale or compatibility asks here: the
modules (:class:`~orca_torch.rewards.SequenceReward` checks its ``scale`` with
:func:`check_scale_for`), the streaming transform (:func:`streams`), ``TrainConfig``, the
sweeps, the reports and the plots (:class:`RewardSpec`). A run's strings
(``"temporal_ot:25000,orca"``, ``"auto"``, ``"2.5"``) are parsed by :meth:`RewardSpec.parse`
and nowhere else.

Example:
    >>> spec = RewardSpec.parse("temporal_ot:25000,orca", "auto")
    >>> spec.methods, spec.module_scales
    (('temporal_ot', 'orca'), ('first_episode', 'progress'))
    >>> spec.kind, spec.tag
    ('sequence', 'temporal_ot_25000+orca')
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = [
    "DEFAULT_SCALE",
    "DEFAULT_TARGET_RETURN",
    "DEMO_UNIT_SCALES",
    "FIRST_EPISODE_SCALES",
    "NAMED_SCALES",
    "NON_SEQUENCE_REWARDS",
    "SCALES",
    "SCALE_CHOICES",
    "RewardSpec",
    "ScaleKind",
    "check_scale",
    "check_scale_for",
    "default_scale",
    "parse_reward_schedule",
    "parse_scale",
    "resolve_scale",
    "streams",
]


@dataclass(frozen=True)
class ScaleKind:
    """What a named scale needs and does.

    Attributes:
        name: its name (``scale=`` of the modules, ``--scale`` of the CLI).
        log_methods: it needs a method with log-probability rewards (ORCA:
            ``functional.is_log_space``).
        orca_only: it shapes ORCA's log rewards in each demo's own cost unit (the module
            then holds a ``demo_cost_scale`` buffer).
        first_episode: its factor ``target_return / |sum|`` is fixed by the first
            trajectory the module rewards (so it needs whole episodes and cannot stream).
        uses_tau: ``tau`` changes its rewards (it cancels under the demo-unit scales).
    """

    name: str
    log_methods: bool = False
    orca_only: bool = False
    first_episode: bool = False
    uses_tau: bool = True


# the registry of named scales (a number or None are scales too: a constant factor, none)
SCALES: dict[str, ScaleKind] = {
    k.name: k
    for k in (
        ScaleKind("first_episode", first_episode=True),
        ScaleKind("bounded", log_methods=True),
        ScaleKind("calibrated", orca_only=True, first_episode=True, uses_tau=False),
        ScaleKind("progress", orca_only=True, first_episode=True, uses_tau=False),
    )
}
NAMED_SCALES = tuple(SCALES)
# ORCA shapes measured in each demo's own cost unit (they hold the demo_cost_scale buffer)
DEMO_UNIT_SCALES = tuple(n for n, k in SCALES.items() if k.orca_only)
# scales whose factor target_return / |sum| is fixed on the first trajectory rewarded
FIRST_EPISODE_SCALES = tuple(n for n, k in SCALES.items() if k.first_episode)
# the summed reward that factor gives the first trajectory, unless told otherwise
DEFAULT_TARGET_RETURN = 10.0
# what ``scale="auto"`` gives each method: ORCA the progress-shaped scale, which learned as
# well as the best in the scale study with the smallest Q values and ranks trajectories
# better than the other bounded forms (README, "Choosing ORCA's scale"); the others the
# paper's first-episode scale. ORCAReward's default scale is read from here too.
DEFAULT_SCALE = {"orca": "progress"}
_DEFAULT_SCALE_OTHERS = "first_episode"
# the values of ``--scale``: "auto" (DEFAULT_SCALE), the named scales, "none", or a number
SCALE_CHOICES = ("auto", *NAMED_SCALES, "none")
# rewards that are not a sequence module: a learned discriminator, the task's own reward
NON_SEQUENCE_REWARDS = ("gaifo", "env")


def default_scale(method: str) -> str:
    """The scale ``"auto"`` gives ``method`` (:data:`DEFAULT_SCALE`)."""
    return DEFAULT_SCALE.get(method, _DEFAULT_SCALE_OTHERS)


def check_scale(scale: Any) -> str | float | None:
    """A module's ``scale`` argument, checked: None, a name of :data:`NAMED_SCALES`, or a
    number > 0 (returned as a float)."""
    if scale is None or scale in SCALES:
        return scale
    if isinstance(scale, bool) or not isinstance(scale, (int, float)):
        raise ValueError(
            f"scale must be None, one of {list(NAMED_SCALES)} or a number > 0, got {scale!r}."
        )
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"a numeric scale must be finite and > 0, got {scale!r}.")
    if scale < FLOAT32_TINY:  # (a reward beyond the float range is inf: that raises)
        raise ValueError(
            f"a numeric scale must be at least float32's smallest normal number "
            f"{FLOAT32_TINY:.3g} (rewards are float32 in training), got {scale!r}: rewards "
            f"times it would round to 0 and the run would learn from nothing."
        )
    return float(scale)


FLOAT32_TINY = 2.0**-126  # float32's smallest normal number


def check_scale_for(method: str, scale: str | float | None, *, log_method: bool) -> None:
    """Raises ``ValueError`` when ``scale`` cannot scale ``method``'s rewards.

    Args:
        method: the reward method.
        scale: a checked module scale (:func:`check_scale`).
        log_method: whether the method gives log-probability rewards.
    """
    kind = SCALES.get(scale) if isinstance(scale, str) else None
    if kind is None:
        return
    if kind.log_methods and not log_method:
        raise ValueError(
            f"scale={scale!r} is ORCA's per-subgoal geometric mean of probabilities; "
            f"method {method!r} gives no log-probability rewards. Use scale=None, "
            f"'first_episode' or a number."
        )
    if kind.orca_only and method != "orca":
        raise ValueError(
            f"scale={scale!r} shapes ORCA's log rewards and ordered coverage with a "
            f"temperature calibrated on the demo; method {method!r} has neither. Use "
            f"scale=None, 'first_episode' or a number."
        )


def streams(scale: str | float | None) -> bool:
    """Whether rewards at ``scale`` can be computed one step at a time (the streaming env
    transform): not when a whole first episode fixes the factor."""
    kind = SCALES.get(scale) if isinstance(scale, str) else None
    return kind is None or not kind.first_episode


def parse_scale(text: str | float | None) -> str | float | None:
    """``--scale`` -> ``"auto"``, a name of :data:`NAMED_SCALES`, None (``"none"``) or a
    float > 0."""
    if text is None or text == "none":
        return None
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    elif text in SCALE_CHOICES:
        return text
    else:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise ValueError(
                f"--scale must be auto, first_episode, bounded, none or a number > 0, or one "
                f"of the demo-calibrated scales calibrated, progress; got {text!r}."
            ) from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"--scale must be a finite number > 0 when numeric, got {text!r}.")
    try:
        return check_scale(value)
    except ValueError as err:
        raise ValueError(f"--scale: {err}") from None


def resolve_scale(text: str | float | None, method: str) -> str | float | None:
    """``--scale`` for the reward ``method``: :func:`parse_scale`, with ``"auto"`` made
    :func:`default_scale`; None for the rewards of :data:`NON_SEQUENCE_REWARDS`."""
    if method in NON_SEQUENCE_REWARDS:
        return None
    scale = parse_scale(text)
    return default_scale(method) if scale == "auto" else scale


# ------------------------------------------------------------------------------ schedule
def parse_reward_schedule(spec: str) -> list[tuple[str, int | None]]:
    """``"temporal_ot:500000,orca"`` -> ``[("temporal_ot", 500000), ("orca", None)]``.

    Each entry is ``name[:steps]``: the method is used for that many env steps, the last
    one for the rest of the run. This checks the syntax only; :meth:`RewardSpec.parse`
    checks the names too.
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
            if not (steps.isascii() and steps.isdigit()) or int(steps) <= 0:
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


# ------------------------------------------------------------------------------ the spec
@dataclass(frozen=True)
class RewardSpec:
    """A run's reward, parsed: one method or a schedule of them, and the scale asked for.

    Attributes:
        text: the reward as given (``"orca"``, ``"temporal_ot:25000,orca"``, ``"gaifo"``).
        stages: ``((method, steps), ..., (method, None))``: each method but the last is used
            for ``steps`` env steps, the last for the rest of the run.
        scale: the scale asked for: ``"auto"``, a named scale, None or a float.
    """

    text: str
    stages: tuple[tuple[str, int | None], ...]
    scale: str | float | None = "auto"

    @classmethod
    def parse(cls, reward: str, scale: str | float | None = "auto") -> RewardSpec:
        """Parses ``--reward`` and ``--scale``; unknown names and bad syntax raise
        ``ValueError`` saying what is expected."""
        from orca_torch.functional import reward_fn_names

        try:
            schedule = parse_reward_schedule(reward)
        except ValueError as err:
            raise ValueError(f"--reward: {err}") from None
        known = reward_fn_names()
        names = [name for name, _ in schedule]
        for name in names:
            if name in NON_SEQUENCE_REWARDS:
                if len(names) > 1:
                    raise ValueError(
                        f"--reward: {name!r} cannot be part of a schedule ({reward!r}); "
                        f"schedules switch between the sequence rewards {known}."
                    )
            elif name not in known:
                raise ValueError(
                    f"--reward: unknown reward {name!r} in {reward!r}; expected one of "
                    f"{known + list(NON_SEQUENCE_REWARDS)} or a schedule such as "
                    f"'temporal_ot:500000,orca'."
                )
        return cls(reward, tuple(schedule), parse_scale(scale))

    @classmethod
    def of_saved(cls, config: dict[str, Any]) -> RewardSpec:
        """The spec of a saved run's config (``config.json`` as a dict: its ``reward`` and
        ``scale``, ``"auto"`` when an earlier version saved none)."""
        return cls.parse(config.get("reward", ""), config.get("scale", "auto"))

    @property
    def methods(self) -> tuple[str, ...]:
        """The method of each stage."""
        return tuple(name for name, _ in self.stages)

    @property
    def kind(self) -> str:
        """``"sequence"`` (a sequence module or a schedule of them), ``"gaifo"`` or ``"env"``."""
        first = self.methods[0]
        return first if first in NON_SEQUENCE_REWARDS else "sequence"

    @property
    def is_schedule(self) -> bool:
        return len(self.stages) > 1

    @property
    def module_scales(self) -> tuple[str | float | None, ...]:
        """The module ``scale`` of each stage (``"auto"`` resolved; None for gaifo and env).
        Two ``--scale`` values are the same choice for a run when these agree."""
        return tuple(resolve_scale(self.scale, name) for name in self.methods)

    @property
    def scale_text(self) -> str:
        """The scale as ``--scale`` writes it."""
        return "none" if self.scale is None else f"{self.scale:g}" if isinstance(
            self.scale, float) else self.scale

    @property
    def tag(self) -> str:
        """The reward as a folder name (``"temporal_ot_500000+orca"``)."""
        return self.text.replace(":", "_").replace(",", "+")

    def check(self, *, tau: float | None = None) -> None:
        """Raises ``ValueError`` when the scale or ``tau`` cannot apply to these rewards.

        Args:
            tau: the temperature asked for (None: each method's default).
        """
        from orca_torch.functional import reward_fn_defaults

        if self.kind != "sequence":
            # first_episode: the default of earlier versions, still in their saved configs
            if tau is not None or self.scale not in ("auto", "first_episode"):
                raise ValueError(
                    f"--tau and --scale set the sequence rewards; --reward {self.kind} has "
                    f"none (drop them)."
                )
            return
        with_tau = [n for n in self.methods if "tau" in reward_fn_defaults(n)]
        if tau is not None and not with_tau:
            raise ValueError(f"--tau: no reward of {self.text!r} has a temperature tau.")
        tau_scales = [resolve_scale(self.scale, n) for n in with_tau]
        if tau is not None and not any(
            not isinstance(s, str) or SCALES[s].uses_tau for s in tau_scales
        ):
            raise ValueError(
                f"--tau {tau:g} would change nothing: --scale {self.scale_text} gives "
                f"{' and '.join(dict.fromkeys(tau_scales))}, which sets ORCA's temperature "
                f"from the demo's own costs (tau cancels). Drop --tau, or pick a scale that "
                f"uses it (--scale first_episode, the paper's, or bounded, none, a number)."
            )
        from orca_torch.functional import is_log_space

        for name, scale in zip(self.methods, self.module_scales, strict=True):
            try:
                check_scale_for(name, check_scale(scale), log_method=is_log_space(name))
            except ValueError as err:
                raise ValueError(f"--scale {self.scale_text} with --reward {name}: {err}"
                                 ) from None


