"""What a run shows while it runs: the progress bar's ETA and text, torchrl's log lines
above it, and the example's critic-loss line."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from orca_torch.training.state import RunState  # noqa: E402
from tests._tiny import tiny_config  # noqa: E402

_cfg = tiny_config


def test_eta_counts_the_steps_with_updates_and_the_evaluations_to_come():
    from orca_torch.training.progress import _eta, _eta_text, _evals_left

    # 3000 steps, eval every 1000 and at the end: after those at 1000 and 2000, one to come
    assert _evals_left(2000, 3000, 1000, 3000) == 1
    assert _evals_left(0, 1000, 1000, 3000) == 3
    assert _evals_left(3000, 3000, 1000, 3000) == 1  # all steps taken: the final one to come
    assert _evals_left(3000, 4000, 1000, 3000, final_done=True) == 0
    assert _evals_left(0, 250, 250, 510) == 3  # at 250, 500 and the final one (>= 510)
    # a run whose warm-up at 31 steps/s says nothing of the 1.5 s steps after it
    before = _eta(warmup_left=0, update_left=1000, evals_left=1, warmup_s=1 / 31,
                  update_s=None, eval_s=None)
    assert before == (0.0, ["updates", "evaluations"])
    assert _eta_text(*before) == "ETA unknown (no update timed yet)"
    seconds, unknown = _eta(warmup_left=500, update_left=1000, evals_left=2, warmup_s=0.1,
                            update_s=1.5, eval_s=None)
    assert (seconds, unknown) == (pytest.approx(50 + 1500), ["evaluations"])
    assert _eta_text(seconds, unknown) == "ETA > 25:50 (evaluations not timed yet)"
    done = _eta(warmup_left=0, update_left=1000, evals_left=2, warmup_s=None, update_s=1.5,
                eval_s=60.0)
    assert done == (pytest.approx(1620.0), []) and _eta_text(*done) == "ETA 27:00"


def test_progress_bar_says_what_the_run_is_doing():
    from orca_torch.training.progress import Progress

    cfg = _cfg("unused", steps=3000, eval_every=1000, progress_bar=True)
    state = RunState(next_eval=1000)
    progress = Progress(cfg, state, random_steps=2000)
    try:
        state.step = 1000
        progress.collected(1000)
        assert progress.bar.n == 1000  # counted when collected, before any update
        progress.timed_steps(1000, 32.0, updated=False)
        assert "warm-up (random actions)" in progress.bar.postfix
        assert "ETA unknown (no update timed yet)" in progress.bar.postfix
        progress.evaluating(3, 10)
        assert "evaluating 3/10 episodes" in progress.bar.postfix
        progress.evaluated({"success_rate": 0.5, "norm_return": 0.25}, 30.0)
        state.step, state.next_eval = 2000, 3000
        progress.collected(1000)
        progress.timed_steps(1000, 1500.0, updated=True)  # 1.5 s a step with updates
        # 1000 steps at 1.5 s and the final evaluation at 30 s
        assert "training, ETA 25:30, succ 0.50 norm 0.25" in progress.bar.postfix
    finally:
        progress.bar.close()


def test_the_eta_is_estimated_during_the_first_updates_and_before_an_evaluation():
    from orca_torch.training import progress as module

    cfg = _cfg("unused", steps=3000, eval_every=3000, eval_episodes=2, progress_bar=True,
               agent_options={"update_every": 2, "random_steps": 125, "hidden": 32,
                              "batch_size": 32})
    state = RunState(next_eval=3000)
    progress = module.Progress(cfg, state, random_steps=1000)
    clock = iter([0.0, 10.0, 20.0])
    progress.clock = lambda: next(clock)
    try:
        state.step = 1000
        progress.collected(1000)
        progress.timed_steps(1000, 20.0, updated=False)  # 0.02 s a warm-up step
        assert "ETA unknown (no update timed yet)" in progress.bar.postfix
        progress.collected(125)
        for i in (1, 2, 3):  # the first burst of updates: 10 s an update
            progress.updating(i, 62)
        progress.show()  # (updating redraws at most twice a second)
        text = progress.bar.postfix
        assert "ETA unknown" not in text and "updates and evaluations estimated" in text
        # steps at 0.02 + 10 / 2 s each, and an evaluation of 250 steps at 0.02 s
        # (the 125 steps collected are timed once their updates end: 2000 steps to go)
        assert "ETA ~2:47:25" in text, text
    finally:
        progress.bar.close()


def test_the_final_evaluation_says_so_and_counts_down():
    """A run whose every batch had updates (no warm-up timed) and whose only evaluation is
    the final one: the bar says it is the final evaluation and estimates it from the steps'
    collection time, then from its own episodes, counting down; never "ETA > 00:00"."""
    from orca_torch.training import progress as module

    assert module._eta_text(0.0, ["evaluations"]) == "ETA unknown (evaluations not timed yet)"
    cfg = _cfg("unused", steps=500, eval_every=10_000, eval_episodes=10, progress_bar=True)
    state = RunState(next_eval=10_000)
    progress = module.Progress(cfg, state, random_steps=0)
    now = [0.0]
    progress.clock = lambda: now[0]
    try:
        for _ in range(4):
            state.step += 125
            progress.collected(125, 1.25)  # 0.01 s a step to collect
            progress.timed_steps(125, 5.0, updated=True)
        progress.evaluating(1, 10)
        text = progress.bar.postfix
        assert "evaluating 1/10 episodes (the final evaluation)" in text, text
        # 10 episodes of 125 steps at 0.01 s
        assert "ETA ~00:12 (evaluations estimated)" in text and "ETA >" not in text, text
        now[0] = 7.0
        progress.evaluating(2, 10)  # the first episode took 7 s: 9 to go
        assert "ETA ~01:03" in progress.bar.postfix, progress.bar.postfix
        now[0] = 35.0
        progress.evaluating(6, 10)
        assert "evaluating 6/10 episodes (the final evaluation), ETA ~00:35" in (
            progress.bar.postfix), progress.bar.postfix
        progress.evaluated({"success_rate": 1.0, "norm_return": 0.5}, 70.0)
        assert "ETA 00:00, succ 1.00 norm 0.50" in progress.bar.postfix
    finally:
        progress.bar.close()


def test_torchrl_log_lines_go_above_the_bar():
    """torchrl's logger (coloured lines on its own stream, which land inside the bar) writes
    through tqdm.write, plain, on the same stream while the bar is shown; then it is back."""
    import io
    import logging

    import torchrl  # noqa: F401  (its logger at INFO, as in a run; alone the test saw none)
    from tqdm import tqdm

    from orca_torch.training.progress import torchrl_logs_above

    logger = logging.getLogger("torchrl")
    saved = list(logger.handlers)
    stream = io.StringIO()
    own = logging.StreamHandler(stream)  # stands for torchrl's handler (stdout, ANSI colours)
    own.setFormatter(logging.Formatter("\033[92m%(message)s\033[0m"))
    for h in saved:
        logger.removeHandler(h)
    logger.addHandler(own)
    try:
        bar = tqdm(total=10, file=stream)
        with torchrl_logs_above(bar):
            assert own not in logger.handlers
            logger.info("a line from torchrl")
        bar.close()
        assert logger.handlers == [own]  # its own handler is back
        text = stream.getvalue()
        assert "torchrl [INFO] a line from torchrl\n" in text and "\033[" not in text
        with torchrl_logs_above(tqdm(total=1, disable=True)):  # no bar: left as it is
            assert logger.handlers == [own]
    finally:
        logger.removeHandler(own)
        for h in saved:
            logger.addHandler(h)


def test_example_prints_no_critic_loss_before_an_update(monkeypatch):
    import importlib.util

    path = Path(__file__).parents[2] / "examples" / "train_sac_state.py"
    spec = importlib.util.spec_from_file_location("train_sac_state", path)
    example = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "train_sac_state", example)  # for its dataclass
    spec.loader.exec_module(example)
    assert example.critic_loss_text({}) == "critic loss - (no update yet)"
    assert example.critic_loss_text({"loss_qvalue": 0.25}) == "critic loss 0.250"
