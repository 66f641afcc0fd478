"""The smallest training run the tests use (a few hundred steps of the fast SAC), the one
such run the tests share, and the CLI run in this process."""

from __future__ import annotations


def tiny_config(out, **overrides):
    """A ``TrainConfig`` of 500 door-close steps (warm-up 125, SAC 2x32, batch 32), one
    evaluation episode every 250 steps and a checkpoint as often, with ``overrides``."""
    from orca_torch.training import TrainConfig

    base = dict(task="door-close-v3", misaligned="fast:2", steps=500, eval_every=250,
                eval_episodes=1, checkpoint_every=250, fast=True, threads=1, progress_bar=False,
                agent_options={"random_steps": 125, "hidden": 32, "batch_size": 32},
                out=str(out))
    base.update(overrides)
    return TrainConfig(**base)


_TRAINED: dict = {}


def straight_run(tmp_path_factory):
    """The ``straight_run`` fixture's value: a tiny door-close-v3 state SAC run
    (``tiny_config``), trained once per pytest process however many conftests ask for it
    (tests/ and benchmarks/tests/): ``(run directory, result dict)``."""
    if "run" not in _TRAINED:
        from orca_torch.training import train

        out = tmp_path_factory.mktemp("straight")
        _TRAINED["run"] = out, train(tiny_config(out))
    return _TRAINED["run"]


def run_main(capsys, *args) -> tuple[int, str]:
    """``orca-torch ARGS`` in this process: (exit code, stderr)."""
    from orca_torch.cli import main

    try:
        code = main(list(args))
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    return code, capsys.readouterr().err
