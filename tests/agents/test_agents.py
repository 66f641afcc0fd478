"""Agents: DrQ-v2 pieces on fake pixel batches (no rendering), its n-step targets from a
replay buffer, SAC round trips."""

from __future__ import annotations

import io
import os

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import LossModule

from orca_torch.agents import SACAgent
from orca_torch.agents.drqv2 import DrQv2Agent, DrQv2Config, DrQv2Loss, random_shift
from orca_torch.agents.sac import FAST_SAC
from orca_torch.transforms import TrajectoryRewardTransform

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



def _assert_same_after_an_update(a, b, batch) -> None:
    """One update of each agent from the same seed leaves them bit for bit equal."""
    torch.manual_seed(1)
    a.update(batch)
    torch.manual_seed(1)
    b.update(batch)
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y), name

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
    # the actor's loss reaches neither the encoder nor the critic, only the actor
    for p in agent.parameters():
        p.grad = None
    h = agent.encoder(batch["pixels"].permute(0, 3, 1, 2).float())  # not detached here
    agent.loss.actor_loss(h).backward()
    assert all(p.grad is None for p in agent.encoder.parameters())
    assert all(p.grad is None for p in agent.loss.qvalue_network_params.values(True, True))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())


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
    agent.set_step(0)  # std 1: acting noise is not clipped to std_clip (DrQ-v2's act)
    noisy = torch.stack([agent.policy(td.clone())["action"] for _ in range(20)])
    with set_interaction_type(InteractionType.DETERMINISTIC):
        mean = agent.policy(td.clone())["action"]
    inside = (mean.abs() < 0.5)[None].expand_as(noisy)
    assert (noisy - mean)[inside].abs().max() > TINY.std_clip + 0.1
    assert noisy.abs().max() < 1.0
    # the losses' noise is clipped, and the bound clamp passes the gradient straight through
    mu = torch.full((1000, 4), 0.95, requires_grad=True)
    a = agent.loss.noisy_action(mu)
    assert ((a - mu).abs() <= TINY.std_clip + 1e-6).all() and a.abs().max() < 1.0
    a.sum().backward()
    torch.testing.assert_close(mu.grad, torch.ones_like(mu))


def test_drqv2_state_round_trip():
    torch.manual_seed(0)
    a = DrQv2Agent((16, 16, 9), SPEC, TINY)
    a.update(_pixel_batch())
    b = DrQv2Agent((16, 16, 9), SPEC, TINY)
    buf = io.BytesIO()  # through a file, as a checkpoint (load_state_dict may share tensors)
    torch.save({"agent": a.state_dict(), "optim": a.optim_state_dict()}, buf)
    buf.seek(0)
    saved = torch.load(buf, weights_only=False)
    b.load_state_dict(saved["agent"])
    b.load_optim_state_dict(saved["optim"])
    td = _pixel_batch(2).select("pixels")
    with set_interaction_type(InteractionType.DETERMINISTIC):
        torch.testing.assert_close(a.policy(td.clone())["action"], b.policy(td.clone())["action"])
    # the optimisers and the target critic came along: one more update agrees exactly
    _assert_same_after_an_update(a, b, _pixel_batch())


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


def _pixel_episode(T, traj_id, terminal, size=16, c=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    pix = torch.randint(0, 256, (T + 1, size, size, c), dtype=torch.uint8, generator=g)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({
        "pixels": pix[:-1], "action": torch.rand(T, 4, generator=g) * 2 - 1,
        "collector": {"traj_ids": torch.full((T,), traj_id)},
        "next": {"pixels": pix[1:], "reward": torch.randn(T, 1, generator=g), "done": done,
                 "terminated": done.clone() if terminal else torch.zeros_like(done),
                 "truncated": torch.zeros_like(done) if terminal else done.clone()},
    }, batch_size=[T])


def test_drqv2_is_a_torchrl_loss_module_with_settable_keys():
    agent = DrQv2Agent((16, 16, 9), SPEC, TINY)
    assert isinstance(agent.loss, DrQv2Loss) and isinstance(agent.loss, LossModule)
    out = agent.loss(_pixel_batch())
    assert set(out.keys()) >= {"loss_qvalue", "loss_actor", "target_value", "exploration_std"}
    batch = _pixel_batch().rename_key_("pixels", "img").rename_key_(("next", "pixels"),
                                                                    ("next", "img"))
    agent.loss.set_keys(pixels="img")
    assert torch.isfinite(agent.loss(batch)["loss_qvalue"])
    # frame_stack is honoured: the channels must match it
    with pytest.raises(ValueError, match="frame_stack=2 needs 6"):
        DrQv2Agent((16, 16, 9), SPEC, DrQv2Config(frame_stack=2))
    assert DrQv2Agent((16, 16, 6), SPEC, DrQv2Config(frame_stack=2, channels=4,
                                                      hidden=8)).encoder.net[0].in_channels == 6


def test_drqv2_n_step_targets_from_the_replay_buffer_are_exact():
    """Whole episodes -> TrajectoryRewardTransform(n_steps=3) -> buffer -> the loss's
    target equals sum_j gamma^j r_{t+j} + (1 - terminated) gamma^k min Q'(o_{t+k})."""
    torch.manual_seed(0)
    n, gamma = 3, 0.8
    cfg = DrQv2Config(hidden=16, feature_dim=8, channels=4, gamma=gamma, n_step=n, pad=0,
                      std_start=0.0, std_end=0.0)  # no noise, no shift: a deterministic target
    agent = DrQv2Agent((16, 16, 9), SPEC, cfg)
    with torch.no_grad():  # make the target critic differ from the online one
        for p in agent.loss.target_qvalue_network_params.values(True, True):
            p.add_(0.1 * torch.randn_like(p))
    episodes = [_pixel_episode(6, 0, terminal=True, seed=1),
                _pixel_episode(4, 1, terminal=False, seed=2)]
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100),
                                transform=TrajectoryRewardTransform(None, n_steps=n, gamma=gamma))
    rb.extend(torch.cat(episodes))
    target = agent.loss.target_value(rb[:])[:, 0]

    def q_target(pix):
        h = agent.encoder(pix[None].permute(0, 3, 1, 2).float())
        q1, q2 = agent.loss._q(agent.loss.target_qvalue_network_params, h, agent.actor(h))
        return float(torch.min(q1, q2))

    expected = []
    for ep in episodes:
        r, L = ep["next", "reward"][:, 0], ep.shape[0]
        for t in range(L):
            k = min(n, L - t)
            ret = sum(gamma**j * float(r[t + j]) for j in range(k))
            term = bool(ep["next", "terminated"][t + k - 1])
            with torch.no_grad():
                boot = 0.0 if term else gamma**k * q_target(ep["next", "pixels"][t + k - 1])
            expected.append(ret + boot)
    torch.testing.assert_close(target, torch.tensor(expected), rtol=1e-5, atol=1e-5)
    # the terminal episode's last transitions do not bootstrap
    assert agent.loss.target_value(rb[:])[5, 0] == pytest.approx(float(episodes[0]["next",
                                                                                   "reward"][5]))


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
                      progress_bar=False)
    result = train(cfg)
    assert torch.isfinite(torch.tensor(result["loss_qvalue"]))


def _sac_batch(b=32, obs=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    term = torch.rand(b, 1, generator=g) < 0.2
    return TensorDict({
        "observation": torch.randn(b, obs, generator=g),
        "action": torch.rand(b, 4, generator=g) * 2 - 1,
        "next": {"observation": torch.randn(b, obs, generator=g),
                 "reward": torch.randn(b, 1, generator=g),
                 "done": term.clone(), "terminated": term},
    }, batch_size=[b])


def test_sac_plain_losses_equal_sacloss_on_the_same_noise():
    torch.manual_seed(0)
    agent = SACAgent(6, SPEC, FAST_SAC.__class__(hidden=32, batch_size=32))
    batch = _sac_batch()
    torch.manual_seed(3)
    ref = agent.loss(batch.clone())
    torch.manual_seed(3)
    got = agent.losses(batch)
    for k in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha"):
        torch.testing.assert_close(got[k], ref[k].detach(), rtol=1e-6, atol=1e-6)
    # the same gradients on every parameter
    grads = []
    for out in (ref, got):
        agent.zero_grad(set_to_none=True)
        agent.loss.log_alpha.grad = None
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        grads.append([p.grad.clone() for p in (
            *agent.loss.actor_network_params.flatten_keys().values(),
            *agent.loss.qvalue_network_params.flatten_keys().values(), agent.loss.log_alpha)])
        if out is ref:
            torch.manual_seed(3)
            got = agent.losses(batch)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_sac_update_follows_the_sacloss_path_over_several_updates():
    """The plain-tensor update with fused Adams against SACLoss with for-loop Adams (the
    agent's previous update): the same parameters after 20 updates, to float rounding."""
    torch.manual_seed(0)
    cfg = FAST_SAC.__class__(hidden=32, batch_size=32, lr=1e-3)
    new, old = SACAgent(6, SPEC, cfg), SACAgent(6, SPEC, cfg)
    old.load_state_dict(new.state_dict())
    for opt in old.optimizers.values():
        for group in opt.param_groups:
            group["fused"] = None
    for i in range(20):
        batch = _sac_batch(seed=i)
        torch.manual_seed(100 + i)
        s_new = new.update(batch)
        torch.manual_seed(100 + i)
        s_old = old.update_sacloss(batch.clone())
        for k in s_new:
            assert s_new[k] == pytest.approx(s_old[k], rel=1e-4, abs=1e-5), (i, k)
    for (name, x), y in zip(new.state_dict().items(), old.state_dict().values(), strict=True):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5, msg=name)


def test_sac_old_optimiser_state_resumes_on_the_fused_kernel():
    torch.manual_seed(0)
    a = SACAgent(6, SPEC, FAST_SAC.__class__(hidden=16, batch_size=32))
    a.update(_sac_batch())
    buf = io.BytesIO()  # through a file, as a checkpoint (loading may share the tensors)
    torch.save(a.optim_state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=False)
    for s in state.values():  # as saved by the for-loop Adams of earlier versions
        for group in s["param_groups"]:
            group["fused"] = None
    b = SACAgent(6, SPEC, FAST_SAC.__class__(hidden=16, batch_size=32))
    b.load_state_dict(a.state_dict())
    b.load_optim_state_dict(state)
    assert all(g["fused"] for opt in b.optimizers.values() for g in opt.param_groups)
    _assert_same_after_an_update(a, b, _sac_batch(seed=1))


def _three_adams(agent):
    """The optimisers of SACAgent before they became one Adam's groups."""
    L, lr = agent.loss, agent.config.lr
    return {"actor": torch.optim.Adam(list(L.actor_network_params.flatten_keys().values()),
                                      lr=lr, fused=True),
            "critic": torch.optim.Adam(list(L.qvalue_network_params.flatten_keys().values()),
                                       lr=lr, fused=True),
            "alpha": torch.optim.Adam([L.log_alpha], lr=lr, fused=True)}


def test_sac_one_adam_is_the_three_adams_of_earlier_versions_bit_for_bit():
    torch.manual_seed(0)
    cfg = FAST_SAC.__class__(hidden=16, batch_size=32, lr=1e-3)
    new, old = SACAgent(6, SPEC, cfg), SACAgent(6, SPEC, cfg)
    old.load_state_dict(new.state_dict())
    old.optimizers = _three_adams(old)
    assert len(new.optimizers) == 1 and len(new.optimizer.param_groups) == 3
    for i in range(4):
        for agent in (new, old):
            torch.manual_seed(100 + i)
            agent.update(_sac_batch(seed=i))
    for (name, x), y in zip(new.state_dict().items(), old.state_dict().values(), strict=True):
        assert torch.equal(x, y), name


def test_sac_checkpoint_of_three_adams_resumes_exactly_on_one():
    """A checkpoint saved by the three-Adam agent (keys actor, critic, alpha) resumes on the
    one-Adam agent as the three-Adam agent would have gone on, bit for bit."""
    torch.manual_seed(0)
    cfg = FAST_SAC.__class__(hidden=16, batch_size=32, lr=1e-3)
    old = SACAgent(6, SPEC, cfg)
    old.optimizers = _three_adams(old)
    for i in range(3):
        old.update(_sac_batch(seed=i))
    buf = io.BytesIO()
    torch.save({"weights": old.state_dict(), "optim": old.optim_state_dict()}, buf)
    assert set(old.optim_state_dict()) == {"actor", "critic", "alpha"}
    buf.seek(0)
    saved = torch.load(buf, weights_only=False)
    new = SACAgent(6, SPEC, cfg)
    new.load_state_dict(saved["weights"])
    new.load_optim_state_dict(saved["optim"])
    steps = {int(s["step"]) for s in new.optimizer.state.values()}
    assert steps == {3} and len(new.optimizer.state) == sum(
        len(g["params"]) for g in new.optimizer.param_groups)
    for i in range(3, 6):
        for agent in (new, old):
            torch.manual_seed(100 + i)
            agent.update(_sac_batch(seed=i))
    for (name, x), y in zip(new.state_dict().items(), old.state_dict().values(), strict=True):
        assert torch.equal(x, y), name
    with pytest.raises(KeyError, match="another agent"):
        new.load_optim_state_dict({"actor": saved["optim"]["actor"]})


def test_the_config_offers_the_agents_there_are():
    """TrainConfig's --agent choices (written out so that the CLI starts without torch) are
    orca_torch.agents.AGENTS, and each names an agent class."""
    import dataclasses

    from orca_torch.agents import AGENTS, agent_class
    from orca_torch.training.config import TrainConfig

    field = {f.name: f for f in dataclasses.fields(TrainConfig)}["agent"]
    assert tuple(field.metadata["choices"]) == AGENTS
    assert all(agent_class(name).__name__.endswith("Agent") for name in AGENTS)
