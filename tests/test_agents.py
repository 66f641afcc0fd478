"""Agents: DrQ-v2 pieces on fake pixel batches (no rendering), SAC round trips, n-step
relabelling of whole episodes."""

from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.data import Bounded

from orca_torch.agents import SACAgent, make_agent  # noqa: F401
from orca_torch.agents.drqv2 import DrQv2Agent, DrQv2Config, random_shift
from orca_torch.agents.sac import FAST_SAC
from orca_torch.training.episodes import EpisodeRelabel, split_episodes

SPEC = Bounded(-1.0, 1.0, shape=(4,))
TINY = DrQv2Config(hidden=32, feature_dim=8, batch_size=8, channels=4, std_steps=100)


def _pixel_batch(b=8, size=16, c=9):
    return TensorDict({
        "pixels": torch.randint(0, 256, (b, size, size, c), dtype=torch.uint8),
        "action": torch.rand(b, 4) * 2 - 1,
        "steps_to_next_obs": torch.full((b, 1), 3),
        "next": {"pixels": torch.randint(0, 256, (b, size, size, c), dtype=torch.uint8),
                 "reward": torch.randn(b, 1), "terminated": torch.zeros(b, 1, dtype=torch.bool)},
    }, batch_size=[b])


def test_random_shift_is_an_integer_shift_of_the_padded_image():
    torch.manual_seed(0)
    x = torch.arange(2 * 1 * 6 * 6, dtype=torch.float32).reshape(2, 1, 6, 6)
    y = random_shift(x, 2)
    assert y.shape == x.shape
    padded = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate")
    for i in range(2):  # every output is one crop of its own padded image
        crops = [padded[i, :, r:r + 6, c:c + 6] for r in range(5) for c in range(5)]
        assert any(torch.equal(y[i], crop) for crop in crops)
    assert torch.equal(random_shift(x, 0), x)


def test_drqv2_updates_are_finite_and_train_the_encoder_through_the_critic_only():
    torch.manual_seed(0)
    agent = DrQv2Agent((16, 16, 9), SPEC, TINY)
    batch = _pixel_batch()
    enc0 = [p.clone() for p in agent.encoder.parameters()]
    for _ in range(3):
        stats = agent.update(batch)
    assert all(torch.isfinite(torch.tensor(v)) for v in stats.values())
    assert any(not torch.equal(a, b) for a, b in zip(enc0, agent.encoder.parameters(), strict=True))
    # the actor's loss does not reach the encoder (the actor sees detached features)
    agent.opt_encoder.zero_grad(set_to_none=True)
    h = agent.encoder(batch["pixels"].permute(0, 3, 1, 2).float()).detach()
    agent.actor(h).sum().backward()
    assert all(p.grad is None for p in agent.encoder.parameters())


def test_drqv2_noise_schedule_and_deterministic_policy():
    torch.manual_seed(0)
    agent = DrQv2Agent((16, 16, 9), SPEC, TINY)
    td = _pixel_batch(2).select("pixels")
    assert agent.std() == pytest.approx(1.0)
    agent.set_step(50)
    assert agent.std() == pytest.approx(0.55)
    agent.set_step(10_000)
    assert agent.std() == pytest.approx(0.1)
    with set_interaction_type(InteractionType.DETERMINISTIC):
        a1 = agent.policy(td.clone())["action"]
        a2 = agent.policy(td.clone())["action"]
    torch.testing.assert_close(a1, a2)
    noisy = agent.policy(td.clone())["action"]
    assert not torch.equal(noisy, a1)
    assert (noisy - a1).abs().max() <= TINY.std_clip + 1e-6
    assert noisy.abs().max() <= 1.0


def test_drqv2_state_round_trip():
    torch.manual_seed(0)
    a = DrQv2Agent((16, 16, 9), SPEC, TINY)
    a.update(_pixel_batch())
    b = DrQv2Agent((16, 16, 9), SPEC, TINY)
    b.load_state_dict(a.state_dict())
    b.load_optim_state_dict(a.optim_state_dict())
    td = _pixel_batch(2).select("pixels")
    with set_interaction_type(InteractionType.DETERMINISTIC):
        torch.testing.assert_close(a.policy(td.clone())["action"], b.policy(td.clone())["action"])


def test_sac_update_changes_actor_and_is_finite():
    torch.manual_seed(0)
    agent = SACAgent(5, SPEC, FAST_SAC.__class__(hidden=16, batch_size=8))
    batch = TensorDict({
        "observation": torch.randn(8, 5), "action": torch.rand(8, 4) * 2 - 1,
        "next": {"observation": torch.randn(8, 5), "reward": torch.randn(8, 1),
                 "done": torch.zeros(8, 1, dtype=torch.bool),
                 "terminated": torch.zeros(8, 1, dtype=torch.bool)},
    }, batch_size=[8])
    before = [p.clone() for p in agent.policy.parameters()]
    stats = agent.update(batch)
    assert all(torch.isfinite(torch.tensor(v)) for v in stats.values())
    after = agent.policy.parameters()
    assert any(not torch.equal(x, y) for x, y in zip(before, after, strict=True))
    assert agent.q_abs(batch) >= 0.0


def _episode(T, traj_id, obs_dim=3):
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    obs = torch.randn(T + 1, obs_dim)
    return TensorDict({
        "observation": obs[:-1], "action": torch.zeros(T, 2),
        "collector": {"traj_ids": torch.full((T,), traj_id)},
        "next": {"observation": obs[1:], "reward": torch.zeros(T, 1), "done": done,
                 "terminated": torch.zeros(T, 1, dtype=torch.bool), "truncated": done.clone()},
    }, batch_size=[T])


def test_relabel_writes_episode_rewards_and_nstep_returns():
    eps = torch.cat([_episode(5, 0), _episode(4, 1)])
    assert [e.shape[0] for e in split_episodes(eps)] == [5, 4]

    def reward(features, lengths):  # reward = step index + 1 (0 on padding)
        r = torch.arange(1, features.shape[1] + 1, dtype=torch.float32).expand(len(lengths), -1)
        return r * (torch.arange(features.shape[1]) < lengths[:, None])

    one = EpisodeRelabel(lambda step: reward, lambda s: s)._inv_call(eps.clone())
    torch.testing.assert_close(one["next", "reward"].reshape(-1),
                               torch.tensor([1., 2, 3, 4, 5, 1, 2, 3, 4]))
    torch.testing.assert_close(one["next", "env_reward"], eps["next", "reward"])
    three = EpisodeRelabel(lambda step: reward, lambda s: s, n_step=3, gamma=0.5)
    three = three._inv_call(eps.clone())
    r = three["next", "reward"].reshape(-1)
    assert r[0] == pytest.approx(1 + 0.5 * 2 + 0.25 * 3)
    assert r[4] == pytest.approx(5.0)  # the episode's last step has no look-ahead
    assert r[5] == pytest.approx(1 + 0.5 * 2 + 0.25 * 3)  # the next episode starts afresh
    torch.testing.assert_close(three["next", "observation"][0], eps["next", "observation"][2])


@pytest.mark.slow
@pytest.mark.render
@pytest.mark.skipif(not os.environ.get("ORCA_SLOW_TESTS"),
                    reason="renders Metaworld frames (minutes on a software renderer); "
                           "set ORCA_SLOW_TESTS=1")
def test_drqv2_smoke_on_tiny_rendered_frames(tmp_path):
    pytest.importorskip("metaworld")
    from orca_torch.training.loop import TrainConfig, train

    cfg = TrainConfig(task="door-close-v3", agent="drqv2", misaligned="fast:2", steps=250,
                      eval_every=250, eval_episodes=1, checkpoint_every=250, pixel_size=32,
                      agent_options={"random_steps": 125, "hidden": 32, "batch_size": 16,
                                     "channels": 8}, out=str(tmp_path), threads=1,
                      progress=False)
    result = train(cfg)
    assert torch.isfinite(torch.tensor(result["loss_qvalue"]))
