"""Smoke tests of the training loop: a few hundred steps of state SAC on door-close-v3."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

pytest.importorskip("metaworld")

from orca_torch.training.loop import TrainConfig, train  # noqa: E402
from orca_torch.training.relabel import (  # noqa: E402
    DemoReward,
    RewardSanityError,
    RewardSchedule,
    parse_reward_schedule,
)


def _cfg(out, **kw) -> TrainConfig:
    base = dict(task="door-close-v3", misaligned="fast:2", steps=500, eval_every=250,
                eval_episodes=1, checkpoint_every=250, fast=True, threads=1, progress=False,
                agent_options={"random_steps": 125, "hidden": 32, "batch_size": 32},
                out=str(out))
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight")
    result = train(_cfg(out))
    return out, result


def test_smoke_losses_finite_and_evaluated(straight_run):
    out, result = straight_run
    assert result["step"] == 500
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "q_abs"):
        assert torch.isfinite(torch.tensor(result[key])), key
    rows = (out / "log.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + evaluations at 250 and 500
    assert 0.0 <= result["success_rate"] <= 1.0
    assert (out / "episodes" / "eval_00000500.pt").exists()


def test_buffer_holds_relabelled_rewards(straight_run):
    out, _ = straight_run
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    storage = ck["rb"]["_storage"]["_storage"]
    n = ck["rb"]["_storage"]["_len"]
    reward, env_reward = storage["next.reward"][:n], storage["next.env_reward"][:n]
    assert not torch.allclose(reward, env_reward)
    # the first episode sums to the paper's 10 (scale = 10 / |first episode's sum|)
    assert float(reward[:125].sum()) == pytest.approx(10.0, rel=1e-4)
    # recompute the first episode's reward from the stored states and demos
    demos = torch.load(out / "demos.pt", weights_only=False)
    from orca_torch.training.loop import make_feature_fn

    feats = make_feature_fn("door-close-v3", demos["demo_states"])
    states = torch.cat([storage["observation"][:1], storage["next.observation"][:125]])[None]
    fn = DemoReward(demos["demo_features"], method="orca", config={"tau": 10.0}, context=3,
                    scale=ck["rewards"]["rewards"][0]["scale"])
    expected = fn(feats(states)[:, 1:], torch.tensor([125]))[0]
    torch.testing.assert_close(reward[:125].reshape(-1), expected, rtol=1e-4, atol=1e-6)


def test_resume_continues_exactly(straight_run, tmp_path):
    out, _ = straight_run
    train(_cfg(tmp_path), stop_after_segments=1)
    train(_cfg(tmp_path), resume=True)
    a = torch.load(out / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    for key, value in a["agent"].items():
        assert torch.equal(value, b["agent"][key]), key
    assert (out / "log.csv").read_text().splitlines()[1:] != []
    rows_a = [r.split(",")[3:] for r in (out / "log.csv").read_text().splitlines()]
    rows_b = [r.split(",")[3:] for r in (tmp_path / "log.csv").read_text().splitlines()]
    assert rows_a == rows_b  # every logged value but the wall time


def test_reward_schedule_switches_methods():
    spec = parse_reward_schedule("temporal_ot:300,orca")
    assert spec == [("temporal_ot", 300), ("orca", None)]
    demo = torch.linspace(0, 1, 5)[:, None]
    sched = RewardSchedule(spec, lambda name: DemoReward([demo], method=name))
    assert sched.at(0).method == "temporal_ot" and sched.at(299).method == "temporal_ot"
    assert sched.at(300).method == "orca"
    with pytest.raises(ValueError, match="needs a step count"):
        parse_reward_schedule("temporal_ot,orca")
    with pytest.raises(ValueError, match="unknown reward method 'orcaa'"):
        parse_reward_schedule("orcaa")


def test_underflowing_rewards_stop_with_a_clear_message():
    demo = torch.randn(60, 6) * 5
    fn = DemoReward([demo], method="orca", config={"tau": 1e-3})
    with pytest.raises(RewardSanityError, match="raise tau"):
        fn(torch.randn(1, 50, 6) * 5, torch.tensor([50]))


def test_several_demos_pool_per_trajectory():
    demo = torch.linspace(0, 1, 6)[:, None]
    far = demo + 5.0
    one = DemoReward([demo], scale=1.0, config={"tau": 1.0})
    two = DemoReward([far, demo], scale=1.0, config={"tau": 1.0})
    x = demo[None]
    torch.testing.assert_close(one(x, torch.tensor([6])), two(x, torch.tensor([6])))


def test_cli_help():
    out = subprocess.run([sys.executable, "-m", "orca_torch", "train", "--help"],
                         capture_output=True, text=True, check=True).stdout
    for flag in ("--reward", "--demo", "--misaligned", "--agent", "--resume", "--num-envs"):
        assert flag in out
