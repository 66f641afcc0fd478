"""The learned reward cannot be poisoned: GAIfO checks every state it is given and refuses a
discriminator step on a non-finite loss or gradient, leaving everything as it was."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement

from orca_torch.encoders import StateEncoder
from orca_torch.functional import value_checks
from orca_torch.gaifo import GAIfOReward, GAIfORewardTransform
from orca_torch.rewards import RewardSanityError


def _batch(s, s_next, reward=None) -> TensorDict:
    nxt = {"observation": s_next}
    if reward is not None:
        nxt["reward"] = reward
    return TensorDict({"observation": s, "next": nxt}, batch_size=s.shape[:-1])


def _trained(updates: int = 3) -> GAIfOReward:
    torch.manual_seed(0)
    reward = GAIfOReward(torch.randn(20, 3), hidden=(8,), lr=1e-2)
    for _ in range(updates):  # Adam has moments to lose
        reward.update(_batch(torch.randn(16, 3), torch.randn(16, 3)))
    return reward


def _snapshot(reward: GAIfOReward):
    return copy.deepcopy(reward.state_dict()), torch.get_rng_state()


def _assert_unchanged(reward: GAIfOReward, snap, rng: bool = True) -> None:
    before, rng_state = snap
    after = reward.state_dict()
    assert sorted(before) == sorted(after)
    for key, value in before.items():
        if key == "_extra_state":
            assert after[key]["num_updates"] == value["num_updates"]
            old, new = value["optimizer"], after[key]["optimizer"]
            assert (old is None) == (new is None)
            if old is not None:
                for i, state in old["state"].items():
                    for name, t in state.items():
                        assert torch.equal(t, new["state"][i][name]), (i, name)
        else:
            assert torch.equal(value, after[key]), key
    if rng:
        assert torch.equal(rng_state, torch.get_rng_state())  # not even a demo pair drawn


def _poisoned(kind: str, where: str) -> TensorDict:
    s, s_next = torch.randn(16, 3), torch.randn(16, 3)
    (s if where == "observation" else s_next)[5, 2] = float(kind)
    return _batch(s, s_next)


@pytest.mark.parametrize("where", ["observation", "next"])
@pytest.mark.parametrize("kind", ["nan", "inf", "-inf"])
def test_update_with_a_nonfinite_state_raises_and_changes_nothing(kind, where):
    reward = _trained()
    batch = _poisoned(kind, where)
    snap = _snapshot(reward)
    key = "'observation'" if where == "observation" else r"\('next', 'observation'\)"
    with pytest.raises(ValueError, match=rf"update: the learner (next )?states at {key} must be "
                                         rf"finite.*{'NaN' if kind == 'nan' else 'inf'} at "
                                         r"state index \(5, 2\)"):
        reward.update(batch)
    _assert_unchanged(reward, snap)
    probe = torch.randn(32, 3), torch.randn(32, 3)
    assert bool(torch.isfinite(reward.compute(*probe)).all())
    reward.update(_batch(torch.randn(16, 3), torch.randn(16, 3)))  # and it trains on
    assert reward.num_updates == 4


@pytest.mark.parametrize("kind", ["nan", "inf"])
def test_with_value_checks_off_the_step_is_still_refused(kind):
    """The states go unchecked, but a non-finite loss or gradient never reaches Adam."""
    for updates in (3, 0):  # with Adam moments, and before the optimiser exists
        reward = _trained(updates)
        batch = _poisoned(kind, "observation")
        snap = _snapshot(reward)
        what = r"(the discriminator.s output|the loss|the gradient of \S+)"
        with value_checks(False), pytest.raises(
                RewardSanityError, match=what + r" .*is not finite.*step was refused.*"
                                                r"unchanged.*value_checks is off"):
            reward.update(batch)
        _assert_unchanged(reward, snap, rng=False)  # the demo pairs were drawn
        assert all(p.grad is None for p in reward.parameters())
        assert bool(torch.isfinite(reward.compute(torch.randn(8, 3), torch.randn(8, 3))).all())


def test_a_nonfinite_loss_on_finite_states_is_refused():
    reward = _trained()
    batch = _batch(torch.randn(16, 3), torch.randn(16, 3))
    snap = _snapshot(reward)
    original = reward.loss_module.forward

    def nan_loss(td):
        out = original(td)
        out["loss"] = out["loss"] * float("nan")
        return out

    reward.loss_module.forward = nan_loss
    with pytest.raises(RewardSanityError, match=r"the loss is not finite \(loss nan\).*refused.*"
                                                r"states were finite.*smaller lr"):
        reward.update(batch)
    _assert_unchanged(reward, snap, rng=False)


@pytest.mark.parametrize("kind", ["nan", "inf"])
def test_compute_forward_and_the_transform_refuse_nonfinite_states(kind):
    reward = _trained()
    s, s_next = torch.randn(6, 3), torch.randn(6, 3)
    s[4, 0] = float(kind)
    bad = "NaN" if kind == "nan" else "inf"
    for fn in (reward.compute, reward.discriminator_logits):
        with pytest.raises(ValueError, match=rf"^obs must be finite.*{bad} at state index \(4, 0"):
            fn(s, s_next)
        with pytest.raises(ValueError, match=rf"^next_obs must be finite.*{bad} at state index"):
            fn(s_next, s)
    td = _batch(s, s_next, torch.zeros(6, 1))
    with pytest.raises(ValueError, match=rf"GAIfOReward: the states at 'observation' must be "
                                         rf"finite.*{bad} at state index \(4, 0\)"):
        reward(td)
    assert torch.equal(td["next", "reward"], torch.zeros(6, 1))  # nothing written
    assert ("next", "env_reward") not in td.keys(True)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(6), batch_size=6,
                                sampler=SamplerWithoutReplacement(shuffle=False),
                                transform=GAIfORewardTransform(reward))
    rb.extend(td)
    with pytest.raises(ValueError, match=r"GAIfORewardTransform \(a sampled batch\): the states "
                                         r"at 'observation' must be finite.*state index \(4, 0\)"):
        rb.sample()
    # with the value checks off the states are not scanned: the NaN row's reward is NaN,
    # never a number, and the other rows are the checked ones
    clean = reward.compute(s[:4], s_next[:4])
    with value_checks(False):
        r = reward.compute(s, s_next)
    if kind == "nan":
        assert bool(torch.isnan(r[4])) and not bool(torch.isnan(r[5]))
    torch.testing.assert_close(r[:4], clean, rtol=0, atol=0)


def test_a_nonfinite_entry_the_features_drop_is_no_error_but_one_they_keep_is():
    torch.manual_seed(0)
    reward = GAIfOReward(torch.randn(10, 3), hidden=(8,), features=StateEncoder(slice(0, 3)))
    s = torch.randn(4, 4)  # a 4th entry (the elapsed time) that the features drop
    s[1, 3] = float("nan")
    assert bool(torch.isfinite(reward.compute(s, s)).all())
    s[2, 1] = float("inf")
    with pytest.raises(ValueError, match=r"inf at state index \(2, 1\)"):
        reward.compute(s, s)


def test_finite_states_too_large_for_float32_are_refused():
    reward = _trained()
    s = torch.randn(3, 3, dtype=torch.float64)
    s[1, 1] = 1e300
    with pytest.raises(ValueError, match=r"finite states at index \(1,\).*too large for float32"):
        reward.compute(s, s)


def test_wrong_dtype_or_shape_is_a_clear_error_before_anything_changes():
    reward = _trained()
    ints = torch.randint(0, 3, (5, 3))
    wide, s, s_next = torch.randn(5, 4), torch.randn(5, 3), torch.randn(5, 3)
    snap = _snapshot(reward)
    with pytest.raises(TypeError, match=r"obs must be floating-point states.*int64.*\.float\(\)"):
        reward.compute(ints, ints)
    with pytest.raises(TypeError, match=r"learner states at 'observation' must be floating-point"):
        reward.update(_batch(ints, ints))
    with pytest.raises(ValueError, match="state width mismatch"):
        reward.update(_batch(wide, wide))
    with pytest.raises(ValueError, match="they must match"):
        reward.update(_batch(s, s_next[:, None]))
    with pytest.raises(ValueError, match=r"reward at \('next', 'reward'\) is shape \(5, 2\).*"
                                         r"one reward per transition"):
        reward(_batch(s, s_next, torch.zeros(5, 2)))
    _assert_unchanged(reward, snap)


def test_damaged_parameters_are_named_not_turned_into_nan_rewards():
    reward = _trained()
    with torch.no_grad():
        next(reward.loss_module.parameters())[0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite logits on finite inputs.*non-finite "
                                         r"parameters: \S+weight.*Load a checkpoint"):
        reward.compute(torch.randn(4, 3), torch.randn(4, 3))
