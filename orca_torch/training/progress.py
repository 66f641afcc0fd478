"""The progress bar of a training run: what it is doing, and an estimate of the time left
from the measured rates of warm-up steps, steps with updates and evaluations.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from typing import Any

from orca_torch.training.config import (
    TrainConfig,
)
from orca_torch.training.state import RunState


# ---------------------------------------------------------------------------- progress
def _evals_left(step: int, next_eval: int, eval_every: int, steps: int,
                final_done: bool = False) -> int:
    """Evaluations a run at ``step`` still makes: one at each ``next_eval + k * eval_every``
    below ``steps``, and the final one (unless ``final_done``)."""
    if step >= steps:
        return 0 if final_done else 1
    return len(range(next_eval, steps, eval_every)) + 1


def _eta(*, warmup_left: int, update_left: int, evals_left: int, warmup_s: float | None,
         update_s: float | None, eval_s: float | None) -> tuple[float, list[str]]:
    """The seconds a run still needs: ``warmup_left`` random-action steps at ``warmup_s``
    seconds a step, ``update_left`` steps with agent updates at ``update_s`` (timed apart:
    once updates start a step can take a hundred times longer) and ``evals_left``
    evaluations at ``eval_s`` each. A None time is one not measured yet.

    Returns:
        The seconds of the parts measured, and the names of the parts still to come without
        a measurement (``"warm-up"``, ``"updates"``, ``"evaluations"``): while there are
        any, the seconds are only a lower bound.
    """
    seconds, unknown = 0.0, []
    for name, count, each in (("warm-up", warmup_left, warmup_s),
                              ("updates", update_left, update_s),
                              ("evaluations", evals_left, eval_s)):
        if count <= 0:
            continue
        if each is None:
            unknown.append(name)
        else:
            seconds += count * each
    return seconds, unknown


def _eta_text(seconds: float, unknown: list[str], guessed: list[str] = ()) -> str:
    """:func:`_eta` for a progress bar: ``"ETA 12:30"``; ``"ETA unknown (...)"`` before any
    update was timed (warm-up steps say nothing of the steps after) and while nothing left
    is timed (never ``"ETA > 00:00"``); ``"ETA > 12:30 (...)"`` while a part is not timed
    yet; ``guessed`` parts are estimated, not yet measured."""
    from tqdm import tqdm

    if "updates" in unknown:
        return "ETA unknown (no update timed yet)"
    if unknown and seconds < 1:
        return f"ETA unknown ({' and '.join(unknown)} not timed yet)"
    if unknown:
        return f"ETA > {tqdm.format_interval(seconds)} ({' and '.join(unknown)} not timed yet)"
    if guessed:
        return f"ETA ~{tqdm.format_interval(seconds)} ({' and '.join(guessed)} estimated)"
    return f"ETA {tqdm.format_interval(seconds)}"


class Progress:
    """A run's tqdm bar: env steps, what the run is doing (warm-up, updates, evaluation
    episodes, a checkpoint), the last evaluation, and an ETA (:func:`_eta`) from the times
    this call measured: warm-up steps, steps with updates and evaluations, each apart.
    Before an evaluation is timed, one is estimated from the steps' collection time (an
    evaluation step is an env step without an update); during one, from its episodes so
    far, so the ETA counts down while it runs."""

    def __init__(self, cfg: TrainConfig, state: RunState, random_steps: int):
        from tqdm.auto import tqdm

        self.cfg, self.state, self.random_steps = cfg, state, random_steps
        self.step = state.step  # steps collected and updated on (the bar's count)
        # tqdm's own "<remaining" is left out: it extrapolates the mean rate so far
        self.bar = tqdm(total=cfg.steps, initial=state.step, disable=not cfg.progress_bar,
                        unit="step", dynamic_ncols=True,
                        desc=f"{cfg.task} {cfg.reward} s{cfg.seed}",
                        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} "
                                   "[{elapsed}, {rate_fmt}{postfix}]")
        self.timed = {"warm-up": [0.0, 0], "updates": [0.0, 0], "evaluations": [0.0, 0]}
        self.last_eval = ""
        self.final_done = False
        self._drawn = 0.0
        self.timed_count = state.step  # steps whose time is in self.timed
        self._burst: tuple[float, int] | None = None  # (time of the first update, its i)
        self._per_update: float | None = None  # measured in the first burst of updates
        self._collect = [0.0, 0]  # seconds and steps of collection (env steps, relabelling)
        # the evaluation running now: (clock at episode i0's start, i0, episode now, episodes)
        self._eval: tuple[float, int, int, int] | None = None
        self.clock = time.monotonic
        from orca_torch.tasks import task_spec

        self._eval_steps = cfg.eval_episodes * task_spec(cfg.task).horizon

    def _each(self, name: str) -> float | None:
        seconds, count = self.timed[name]
        return seconds / count if count else None

    def eta(self) -> str:
        cfg, step = self.cfg, self.timed_count
        left = max(cfg.steps - step, 0)
        warmup_left = min(max(self.random_steps - step, 0), left)
        warmup_s, update_s, eval_s = (self._each(n) for n in ("warm-up", "updates",
                                                              "evaluations"))
        seconds, count = self._collect
        step_s = seconds / count if count else warmup_s  # a step's collection
        guessed = []
        if update_s is None and self._per_update is not None:
            # the first burst of updates, timed as it goes: a step's collection and its share
            # of updates
            every = max(1, _update_every(cfg))
            update_s = (step_s or 0.0) + self._per_update / every
            guessed.append("updates")
        evals_left = _evals_left(step, self.state.next_eval, cfg.eval_every, cfg.steps,
                                 final_done=self.final_done)
        if self._eval is not None:  # the evaluation running now is counted apart
            t0, i0, i, episodes = self._eval
            elapsed, done = self.clock() - t0, i - i0  # episodes done since t0
            evals_left = max(evals_left - 1, 0)
            if done and eval_s is None:  # its episodes so far: what an evaluation costs
                eval_s = elapsed / done * episodes
                guessed.append("evaluations")
        if eval_s is None and step_s is not None:  # an evaluation step costs about a
            eval_s = self._eval_steps * step_s      # collected step (no update)
            guessed.append("evaluations")
        seconds, unknown = _eta(warmup_left=warmup_left, update_left=left - warmup_left,
                                evals_left=evals_left, warmup_s=warmup_s, update_s=update_s,
                                eval_s=eval_s)
        now_left = 0.0
        if self._eval is not None:
            if done:  # the rest of it at the rate of its own episodes
                now_left = (episodes - i + 1) * elapsed / done
            elif eval_s is not None:
                now_left = max(eval_s - elapsed, 0.0)
            else:
                unknown = sorted(set(unknown) | {"evaluations"})
        return _eta_text(seconds + now_left, unknown, guessed)

    def show(self, doing: str | None = None, *, every: float = 0.0) -> None:
        """Redraws the postfix (at most once in ``every`` seconds)."""
        if self.bar.disable or time.monotonic() - self._drawn < every:
            return
        self._drawn = time.monotonic()
        if doing is None:
            doing = ("warm-up (random actions)" if self.step < self.random_steps
                     else "training")
        self.bar.set_postfix_str(", ".join(p for p in (doing, self.eta(), self.last_eval) if p))

    def collected(self, n: int, seconds: float | None = None) -> None:
        """``n`` more steps are collected (the bar counts them now, before their updates),
        in ``seconds`` (env steps and relabelling; None: not timed)."""
        if seconds is not None:
            self._collect[0] += seconds
            self._collect[1] += n
        self.step += n
        self.bar.update(n)
        self.show()

    def timed_steps(self, n: int, seconds: float, updated: bool) -> None:
        """The ``n`` steps last collected are done; they took ``seconds`` (collecting and,
        when ``updated``, the agent's updates)."""
        entry = self.timed["updates" if updated else "warm-up"]
        entry[0] += seconds
        entry[1] += n
        self.timed_count += n
        self._burst = None
        self.show()

    def evaluated(self, row: dict[str, Any], seconds: float) -> None:
        entry = self.timed["evaluations"]
        entry[0] += seconds
        entry[1] += 1
        self._eval = None
        self.final_done = self.step >= self.cfg.steps
        self.last_eval = f"succ {row['success_rate']:.2f} norm {row['norm_return']:.2f}"
        self.show()

    def updating(self, i: int, k: int) -> None:
        now = self.clock()
        if self._burst is None:
            self._burst = (now, i)
        elif self.timed["updates"][1] == 0:  # no batch with updates timed yet
            t0, i0 = self._burst
            self._per_update = (now - t0) / (i - i0)
        self.show(f"update {i}/{k}", every=0.5)

    def evaluating(self, i: int, episodes: int) -> None:
        """Episode ``i`` (from 1) of an evaluation of ``episodes`` starts."""
        now = self.clock()
        if self._eval is None or i == 1 or i < self._eval[2]:
            self._eval = (now, i, i, episodes)
        else:
            self._eval = (*self._eval[:2], i, episodes)
        final = " (the final evaluation)" if self.step >= self.cfg.steps else ""
        self.show(f"evaluating {i}/{episodes} episodes{final}")


def _update_every(cfg: TrainConfig) -> int:
    return cfg.agent_settings().update_every


class _TqdmHandler(logging.Handler):
    """Writes log records above a tqdm bar (``tqdm.write``), plain text, on ``stream``."""

    def __init__(self, tqdm_cls, stream):
        super().__init__()
        self.tqdm_cls, self.stream = tqdm_cls, stream
        self.setFormatter(logging.Formatter("%(name)s [%(levelname)s] %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.tqdm_cls.write(self.format(record), file=self.stream)
        except Exception:  # noqa: BLE001 - logging must never break the run
            self.handleError(record)


@contextlib.contextmanager
def torchrl_logs_above(bar) -> Iterator[None]:
    """While ``bar`` is shown, torchrl's log lines (its handler writes coloured lines on
    stdout, which land inside the bar) go above the bar as plain text through
    ``tqdm.write``, on the stream torchrl's own handler uses; its handlers come back after.
    """
    if bar.disable:
        yield
        return
    import sys

    logger = logging.getLogger("torchrl")
    handlers = list(logger.handlers)
    stream = next((h.stream for h in handlers if isinstance(h, logging.StreamHandler)),
                  sys.stdout)
    ours = _TqdmHandler(type(bar), stream)
    ours.setLevel(min((h.level for h in handlers), default=logging.NOTSET))
    for h in handlers:
        logger.removeHandler(h)
    logger.addHandler(ours)
    try:
        yield
    finally:
        logger.removeHandler(ours)
        for h in handlers:
            logger.addHandler(h)


