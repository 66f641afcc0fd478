"""GAIfO: the discriminator learns, the reward follows D, sampled batches are rewarded."""

from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs.transforms import Compose, MultiStepTransform

from orca_torch.encoders import StateEncoder
from orca_torch.gaifo import GAIFO_REWARDS, GAIfOReward, GAIfORewardTransform


def _line(n: int, step: float) -> torch.Tensor:
    """(n, 2) states walking along the first axis, second axis fixed at 0.5."""
    x = torch.arange(n, dtype=torch.float32) * step
    return torch.stack([x, torch.full_like(x, 0.5)], -1)


def _batch(s: torch.Tensor, s_next: torch.Tensor, reward: torch.Tensor | None = None):
    nxt = {"observation": s_next}
    if reward is not None:
        nxt["reward"] = reward
    return TensorDict({"observation": s, "next": nxt}, batch_size=s.shape[:-1])


def _backward_batch(m: int, gen: torch.Generator) -> TensorDict:
    """Learner transitions over the demo's states, but walking the other way."""
    s = torch.rand(m, generator=gen) * 3.0
    s = torch.stack([s, torch.full_like(s, 0.5)], -1)
    return _batch(s, s - torch.tensor([0.1, 0.0]))


def _forward_batch(m: int, gen: torch.Generator) -> TensorDict:
    s = torch.rand(m, generator=gen) * 3.0
    s = torch.stack([s, torch.full_like(s, 0.5)], -1)
    return _batch(s, s + torch.tensor([0.1, 0.0]))


def test_discriminator_separates_direction_of_motion():
    # demo and learner visit the same states; only the pair (s, s') tells them apart
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    demo = _line(31, 0.1)  # (31, 2): forward steps of 0.1 over [0, 3]
    reward = GAIfOReward(demo, hidden=(32, 32), lr=3e-3)
    first = reward.update(_backward_batch(64, gen))
    for _ in range(300):
        stats = reward.update(_backward_batch(64, gen))
    assert first["loss"] > 1.2  # ~ 2 log 2 at the start (BCE summed over both sides)
    assert stats["loss"] < 0.3, stats
    assert stats["accuracy"] > 0.95, stats
    # held-out transitions: forward ones look like the demo, backward ones do not
    fwd, bwd = _forward_batch(256, gen), _backward_batch(256, gen)
    d_fwd, d_bwd = (
        torch.sigmoid(reward.discriminator_logits(b["observation"], b["next", "observation"]))
        for b in (fwd, bwd)
    )
    assert float((d_fwd > 0.5).float().mean()) > 0.9
    assert float((d_bwd < 0.5).float().mean()) > 0.9
    assert reward.num_updates == 301


@pytest.mark.parametrize("kind", sorted(GAIFO_REWARDS))
def test_reward_is_the_documented_increasing_function_of_d(kind):
    torch.manual_seed(0)
    reward = GAIfOReward(torch.randn(20, 3), hidden=(16,), reward=kind, scale=2.0)
    s, s_next = torch.randn(200, 3) * 3, torch.randn(200, 3) * 3
    logit = reward.discriminator_logits(s, s_next).double()
    d = torch.sigmoid(logit)
    expected = {"gail": -torch.log1p(-d), "airl": torch.log(d) - torch.log1p(-d),
                "log_d": torch.log(d)}[kind]
    r = reward.compute(s, s_next).double()
    torch.testing.assert_close(r, 2.0 * expected, rtol=1e-4, atol=1e-5)
    order = torch.argsort(d)
    assert bool((r[order].diff() >= -1e-6).all())  # monotone in D
    assert float(r[order[-1]] - r[order[0]]) > 0  # and not constant


def test_forward_writes_reward_and_keeps_env_reward_once():
    torch.manual_seed(0)
    reward = GAIfOReward(torch.randn(10, 3), hidden=(8,))
    s, s_next = torch.randn(4, 5, 3), torch.randn(4, 5, 3)
    env_r = torch.arange(20.0).view(4, 5, 1)
    td = reward(_batch(s, s_next, env_r))
    assert td["next", "reward"].shape == (4, 5, 1)
    torch.testing.assert_close(td["next", "reward"][..., 0], reward.compute(s, s_next))
    torch.testing.assert_close(td["next", "env_reward"], env_r)
    td2 = reward(td)  # a second relabel keeps the env's reward, not the first relabel
    torch.testing.assert_close(td2["next", "env_reward"], env_r)
    no_reward = reward(_batch(s[0], s_next[0]))
    assert no_reward["next", "reward"].shape == (5, 1)
    assert ("next", "env_reward") not in no_reward.keys(True)


def test_ragged_demos_pairs_stay_inside_each_demo():
    a, b = torch.arange(5.0)[:, None], 100 + torch.arange(3.0)[:, None]
    reward = GAIfOReward([a, b], hidden=(4,), normalize=False)
    assert reward.demo_lengths == (5, 3)
    torch.testing.assert_close(reward.demo_s[:, 0], torch.tensor([0.0, 1, 2, 3, 100, 101]))
    torch.testing.assert_close(reward.demo_s_next - reward.demo_s, torch.ones(6, 1))


def test_demo_tensordicts_and_state_prefix_features():
    torch.manual_seed(0)
    demo = TensorDict({"state": torch.randn(12, 3)}, [12])
    reward = GAIfOReward([demo], features=StateEncoder(slice(0, 3)), hidden=(8,))
    s = torch.randn(6, 4)  # learner states carry a 4th (time) entry
    s_next = torch.randn(6, 4)
    r = reward.compute(s, s_next)
    s_other = s.clone()
    s_other[:, 3] = 7.0  # the time entry is not seen
    torch.testing.assert_close(reward.compute(s_other, s_next), r)
    stats = reward.update(_batch(s, s_next))
    assert 0.0 <= stats["accuracy"] <= 1.0


def test_gradient_penalty_is_reported():
    torch.manual_seed(0)
    reward = GAIfOReward(torch.randn(10, 3), hidden=(8,), grad_penalty=10.0)
    stats = reward.update(_batch(torch.randn(16, 3), torch.randn(16, 3)))
    assert stats["gp_loss"] > 0 and torch.isfinite(torch.tensor(stats["loss"]))
    plain = GAIfOReward(torch.randn(10, 3), hidden=(8,))
    assert plain.update(_batch(torch.randn(16, 3), torch.randn(16, 3)))["gp_loss"] == 0.0


def test_errors_name_what_is_wrong():
    reward = GAIfOReward(torch.randn(10, 3), hidden=(8,))
    with pytest.raises(ValueError, match="state width mismatch: obs have 4 entries per state, "
                                         "the demos 3"):
        reward.compute(torch.randn(5, 4), torch.randn(5, 4))
    with pytest.raises(ValueError, match=r"StateEncoder\(slice\(0, 3\)\)"):
        reward.update(_batch(torch.randn(5, 4), torch.randn(5, 4)))
    with pytest.raises(KeyError, match=r"no learner states at \[\('next', 'observation'\)\]"):
        reward.update(TensorDict({"observation": torch.randn(5, 3)}, [5]))
    with pytest.raises(KeyError, match="Set obs_key / next_obs_key"):
        reward(TensorDict({"obs": torch.randn(5, 3)}, [5]))
    with pytest.raises(ValueError, match="they must match"):
        reward.compute(torch.randn(5, 3), torch.randn(4, 3))
    with pytest.raises(TypeError, match="takes a TensorDict"):
        reward.update(torch.randn(5, 3))
    with pytest.raises(ValueError, match="unknown GAIfO reward 'logit'"):
        GAIfOReward(torch.randn(10, 3), reward="logit")
    with pytest.raises(ValueError, match="at least 2 consecutive states"):
        GAIfOReward(torch.randn(1, 3))
    with pytest.raises(ValueError, match=r"same state width S, got \[2, 3\]"):
        GAIfOReward([torch.randn(5, 3), torch.randn(5, 2)])
    with pytest.raises(ValueError, match="NaN or inf"):
        GAIfOReward(torch.full((4, 2), float("nan")))
    with pytest.raises(KeyError, match="demo 0 has no key 'state'"):
        GAIfOReward(TensorDict({"obs": torch.randn(4, 2)}, [4]))
    with pytest.raises(TypeError, match="must be a GAIfOReward"):
        GAIfORewardTransform(torch.nn.Linear(2, 2))


def test_state_dict_round_trip_restores_rewards_and_optimiser():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    demo = _line(31, 0.1)
    a = GAIfOReward(demo, hidden=(16,), lr=1e-2)
    for _ in range(5):
        a.update(_backward_batch(32, gen))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    torch.manual_seed(123)  # b starts from other weights
    b = GAIfOReward(demo, hidden=(16,), lr=1e-2)
    probe = _forward_batch(50, gen)
    s, s_next = probe["observation"], probe["next", "observation"]
    assert not torch.equal(a.compute(s, s_next), b.compute(s, s_next))
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.num_updates == 5
    torch.testing.assert_close(a.compute(s, s_next), b.compute(s, s_next), rtol=0, atol=0)
    # the Adam moments came along: one more identical step keeps them identical
    batch = _backward_batch(32, gen)
    torch.manual_seed(7)
    a.update(batch)
    torch.manual_seed(7)
    b.update(batch)
    torch.testing.assert_close(a.compute(s, s_next), b.compute(s, s_next), rtol=0, atol=0)
    fresh = GAIfOReward(demo, hidden=(16,), lr=1e-2)
    fresh.load_state_dict({k: v for k, v in a.state_dict().items() if k != "_extra_state"},
                          strict=False)  # weights without Adam state: the next step differs
    torch.manual_seed(7)
    a.update(batch)
    torch.manual_seed(7)
    fresh.update(batch)
    assert not torch.equal(a.compute(s, s_next), fresh.compute(s, s_next))


def _buffer(reward: GAIfOReward, n: int = 32):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=n,
                                sampler=SamplerWithoutReplacement(shuffle=False),
                                transform=GAIfORewardTransform(reward))
    gen = torch.Generator().manual_seed(3)
    data = _backward_batch(n, gen)
    data["next", "reward"] = torch.full((n, 1), -1.0)
    rb.extend(data)
    return rb, data


def test_transform_rewards_sampled_batches_and_leaves_storage():
    torch.manual_seed(0)
    reward = GAIfOReward(_line(31, 0.1), hidden=(16,), lr=1e-2)
    rb, data = _buffer(reward)
    first = rb.sample()
    torch.testing.assert_close(
        first["next", "reward"][..., 0],
        reward.compute(first["observation"], first["next", "observation"]))
    torch.testing.assert_close(first["next", "env_reward"], torch.full((32, 1), -1.0))
    gen = torch.Generator().manual_seed(4)
    for _ in range(20):
        reward.update(_backward_batch(32, gen))
    second = rb.sample()
    torch.testing.assert_close(second["observation"], first["observation"])  # same rows
    change = (second["next", "reward"] - first["next", "reward"]).abs().max()
    assert float(change) > 1e-3  # D learnt, so the sampled reward moved
    assert float(second["next", "reward"].mean()) < float(first["next", "reward"].mean())
    stored = rb.storage[:]  # keeps the env's reward and never gets an env_reward entry
    torch.testing.assert_close(stored["next", "reward"], torch.full((32, 1), -1.0))
    assert ("next", "env_reward") not in stored.keys(True)
    torch.testing.assert_close(data["next", "reward"], torch.full((32, 1), -1.0))


def test_transform_refuses_multistep_and_envs():
    reward = GAIfOReward(torch.randn(10, 2), hidden=(4,))
    with pytest.raises(ValueError, match="cannot be combined with MultiStepTransform"):
        Compose(MultiStepTransform(3, 0.9), GAIfORewardTransform(reward))
    rb, _ = _buffer(reward, 8)
    rb.append_transform(MultiStepTransform(3, 0.9))
    with pytest.raises(ValueError, match="one-step agent"):
        rb.sample()
    batch = _batch(torch.randn(4, 2), torch.randn(4, 2))
    batch["steps_to_next_obs"] = torch.full((4, 1), 3)
    with pytest.raises(ValueError, match="MultiStepTransform"):
        GAIfORewardTransform(reward)(batch)
    with pytest.raises(ValueError, match="frozen at collection"):
        GAIfORewardTransform(reward)._call(batch)
