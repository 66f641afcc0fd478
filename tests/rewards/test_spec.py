"""The reward spec and the registries: each decision is made in one place, and every layer
reads it from there."""

from __future__ import annotations

import inspect

import pytest
import torch

from orca_torch.functional import get_reward_fn, reward_fn_defaults, reward_fn_names
from orca_torch.functional.registry import register_reward_fn
from orca_torch.rewards import ORCAReward, SequenceReward
from orca_torch.rewards.spec import (
    DEFAULT_SCALE,
    DEMO_UNIT_SCALES,
    FIRST_EPISODE_SCALES,
    SCALES,
    RewardSpec,
    default_scale,
    resolve_scale,
    streams,
)


def test_defaults_come_from_the_functions_signatures():
    for name in reward_fn_names():
        fn = get_reward_fn(name).func  # the registered function
        params = inspect.signature(fn).parameters
        for key, value in reward_fn_defaults(name).items():
            assert params[key].default == value, (name, key)


def test_register_refuses_an_option_the_function_does_not_have():
    def fn(cost, *, demo_lengths=None, learner_lengths=None, return_assignment=False, a=1):
        return cost[..., 0]

    with pytest.raises(TypeError, match=r"options \['b'\] are not keyword arguments"):
        register_reward_fn("_nope", fn, options=("a", "b"), causal=True)


def test_the_registry_says_which_methods_give_log_rewards():
    """A method is log-space when its function takes ``log``: a flag the registry keeps,
    which the reward module and the scale checks read (a registered method with ``log``
    gets it, one without does not)."""
    from orca_torch.functional import is_log_space, reward_fn_names
    from orca_torch.functional.registry import _REGISTRY

    assert [n for n in reward_fn_names() if is_log_space(n)] == ["orca"]

    def with_log(cost, *, demo_lengths=None, learner_lengths=None, return_assignment=False,
                 log=False):
        return cost[..., 0]

    def without(cost, *, demo_lengths=None, learner_lengths=None, return_assignment=False):
        return cost[..., 0]

    try:
        register_reward_fn("_with_log", with_log, causal=True)
        register_reward_fn("_without", without, causal=True)
        assert is_log_space("_with_log") and not is_log_space("_without")
    finally:
        _REGISTRY.pop("_with_log", None)
        _REGISTRY.pop("_without", None)
    with pytest.raises(ValueError, match="unknown reward method"):
        is_log_space("nope")


def test_scale_groups_are_read_off_the_registry():
    assert DEMO_UNIT_SCALES == ("calibrated", "progress")
    assert FIRST_EPISODE_SCALES == ("first_episode", "calibrated", "progress")
    assert [n for n in SCALES if streams(n)] == ["bounded"]
    assert streams(None) and streams(2.5) and not streams("progress")


def test_orca_reward_defaults_to_the_spec_default_and_the_function_tau():
    demo = torch.rand(6, 2)
    m = ORCAReward(demo)
    assert m.scale == DEFAULT_SCALE["orca"] == default_scale("orca") == "progress"
    assert m.method_options["tau"] == inspect.signature(
        get_reward_fn("orca").func).parameters["tau"].default
    assert SequenceReward("orca", demo, tau=3.0).method_options == {"tau": 3.0, "smooth": 0.0}


@pytest.mark.parametrize("reward,scale,methods,scales,kind", [
    ("orca", "auto", ("orca",), ("progress",), "sequence"),
    ("temporal_ot", "auto", ("temporal_ot",), ("first_episode",), "sequence"),
    ("temporal_ot:25000,orca", "auto", ("temporal_ot", "orca"), ("first_episode", "progress"),
     "sequence"),
    ("dtw", "2.5", ("dtw",), (2.5,), "sequence"),
    ("orca", "none", ("orca",), (None,), "sequence"),
    ("gaifo", "auto", ("gaifo",), (None,), "gaifo"),
    ("env", "first_episode", ("env",), (None,), "env"),
])
def test_spec_parses_once_into_typed_fields(reward, scale, methods, scales, kind):
    spec = RewardSpec.parse(reward, scale)
    assert spec.methods == methods and spec.module_scales == scales and spec.kind == kind
    assert RewardSpec.of_saved({"reward": reward, "scale": scale}) == spec
    spec.check()


@pytest.mark.parametrize("reward,scale,tau,message", [
    ("orca,dtw", "auto", None, "every method but the last needs a step count"),
    ("gaifo:10,orca", "auto", None, "cannot be part of a schedule"),
    ("orcaa", "auto", None, "unknown reward 'orcaa'"),
    ("orca", "biggest", None, "--scale must be auto"),
    ("dtw", "bounded", None, "gives no log-probability rewards"),
    ("temporal_ot", "progress", None, "shapes ORCA's log rewards"),
    ("orca", "auto", 5.0, "--tau 5 would change nothing"),
    ("dtw", "auto", 5.0, "no reward of 'dtw' has a temperature"),
    ("gaifo", "bounded", None, "--reward gaifo has none"),
])
def test_spec_refuses_what_cannot_work(reward, scale, tau, message):
    with pytest.raises(ValueError, match=message):
        RewardSpec.parse(reward, scale).check(tau=tau)


def test_the_module_checks_its_scale_with_the_spec():
    with pytest.raises(ValueError, match="gives no log-probability rewards"):
        SequenceReward("dtw", torch.rand(5, 2), scale="bounded")
    with pytest.raises(ValueError, match="shapes ORCA's log rewards"):
        SequenceReward("ot", torch.rand(5, 2), scale="calibrated")


def test_task_specs_hold_each_tasks_facts():
    from orca_torch.tasks import HUMANOID_TASKS, METAWORLD_TASKS, task_names, task_spec
    from orca_torch.tasks.humanoid import STATE_DIM as HUMANOID_DIM
    from orca_torch.tasks.metaworld import STATE_DIM as METAWORLD_DIM

    for name in task_names():
        spec = task_spec(name)
        if name in METAWORLD_TASKS:
            assert (spec.family, spec.horizon, spec.state_dim, spec.fixed_length) == (
                "metaworld", METAWORLD_TASKS[name].horizon, METAWORLD_DIM, True)
        else:
            assert (spec.family, spec.horizon, spec.state_dim, spec.fixed_length) == (
                "humanoid", HUMANOID_TASKS[name].horizon, HUMANOID_DIM, False)
        assert spec.options_for("orca") == {"tau": 10.0} and spec.options_for("dtw") == {}
    with pytest.raises(ValueError, match="renamed it 'door-open-v3'"):
        task_spec("door-open-v2")
    bad = torch.zeros(5, 41)
    with pytest.raises(ValueError):
        task_spec("door-close-v3").check_states(bad, "the states of a test demo")


@pytest.mark.parametrize("text", ["1e-320", "1e-40"])
def test_a_numeric_scale_float32_cannot_hold_is_refused(text):
    with pytest.raises(ValueError, match=r"at least float32's smallest normal number.*would "
                                         r"round to 0"):
        RewardSpec.parse("orca", text)
    with pytest.raises(ValueError, match="float32's smallest normal"):
        SequenceReward("orca", torch.rand(5, 2), scale=float(text))
    assert RewardSpec.parse("orca", "1e-30").scale == 1e-30  # small, but a float32 number


@pytest.mark.parametrize("text, message", [
    ("temporal_ot:²,orca", "must be a positive integer, got '²'"),
    ("temporal_ot:２５,orca", "must be a positive integer, got '２５'"),
])
def test_a_reward_schedule_counts_steps_in_ascii_digits(text, message):
    with pytest.raises(ValueError, match=message):
        RewardSpec.parse(text, "auto")


@pytest.mark.parametrize("text", ["temporal_ot:0,orca", "dtw:1,temporal_ot:0,orca"])
def test_a_reward_schedule_stage_of_zero_steps_is_refused(text):
    with pytest.raises(ValueError, match=r"steps of 'temporal_ot' in .* must be a positive "
                                         r"integer, got '0'"):
        RewardSpec.parse(text, "auto")
    assert RewardSpec.parse(text.replace(":0", ":1"), "auto").methods[-1] == "orca"


def test_tau_is_taken_when_any_reward_of_a_schedule_uses_it():
    """threshold's first_episode scale uses tau, ORCA's progress does not: --tau sets
    the first stage's temperature (and would change nothing for ORCA alone)."""
    spec = RewardSpec.parse("threshold:1000,orca", "auto")
    assert [resolve_scale(spec.scale, n) for n in spec.methods] == ["first_episode", "progress"]
    spec.check(tau=0.5)
    RewardSpec.parse("orca:1000,threshold", "auto").check(tau=0.5)
    with pytest.raises(ValueError, match="--tau 0.5 would change nothing"):
        RewardSpec.parse("orca", "auto").check(tau=0.5)


@pytest.mark.parametrize("reward", [" orca ", "temporal_ot:25000, orca"])
def test_a_run_s_reward_has_no_spaces_but_a_saved_one_still_parses(reward):
    from orca_torch.training import TrainConfig

    with pytest.raises(ValueError, match="--reward has no spaces"):
        TrainConfig(task="door-close-v3", reward=reward).validate()
    # a run saved by an earlier version with such a reward is still read
    assert RewardSpec.parse(reward, "auto").methods[-1] == "orca"
