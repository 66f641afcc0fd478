"""benchmarks/reward_ranking.py on a finished tiny run: the eval scene's expert, the saved
evaluations, each stage of a schedule, and its refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from benchmarks.reward_ranking import rank_run, relative  # noqa: E402
from tests._tiny import tiny_config as _cfg  # noqa: E402


def test_reward_ranking_scores_the_eval_scene_expert_and_eval_episodes(straight_run):
    out, _ = straight_run
    res = rank_run(Path(out), [7, 8], ["temporal_ot", "orca"])
    assert res["eval_seed"] == _cfg(out).seed + 1_000_003
    assert set(res["rewards"]) == {"orca", "temporal_ot (--also)"}  # orca not scored twice
    for r in res["rewards"].values():
        assert sorted(r["eval_relative"]) == [250, 500]  # one entry per saved evaluation
        # a 500-step agent is far from the scripted expert under either reward, while
        # experts on other scenes stay near the eval scene's
        assert all(0 < v < 0.9 for v in r["eval_relative"].values())
        assert all(0.5 < v < 2 for v in r["other_scene_expert_relative"].values())
    orca = res["rewards"]["orca"]
    assert orca["eval_relative"][500] == pytest.approx(
        orca["eval_returns"][500] / orca["expert_return"])


def test_reward_ranking_scores_each_stage_of_a_schedule(straight_run, tmp_path):
    import shutil

    from orca_torch.training.build import save_reward_file
    from orca_torch.training.loop import build_demos, build_reward

    out, _ = straight_run
    run = tmp_path / "sched"
    shutil.copytree(out, run)
    cfg = _cfg(run, reward="temporal_ot:250,orca")
    (run / "config.json").write_text(json.dumps(cfg.__dict__))
    save_reward_file(build_reward(cfg, build_demos(cfg)), run / "reward.pt")
    res = rank_run(run, [], ["orca", "temporal_ot"])  # both are stages already
    assert list(res["rewards"]) == ["temporal_ot (stage 0)", "orca (stage 1)"]
    assert all(0 < v < 0.9 for r in res["rewards"].values() for v in r["eval_relative"].values())


def test_reward_ranking_bad_input(straight_run, tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(_cfg(tmp_path, reward="env").__dict__))
    with pytest.raises(SystemExit, match="no reward.pt"):
        rank_run(tmp_path, [7], [])
    out, _ = straight_run
    for bad in ("gaifo", "env", "temporal_ot:10,orca"):
        with pytest.raises(SystemExit, match="single sequence rewards"):
            rank_run(Path(out), [], [bad])
    with pytest.raises(ValueError, match="not_a_reward"):
        rank_run(Path(out), [], ["not_a_reward"])
    assert relative(2.0, 4.0) == 0.5 and relative(-8.0, -4.0) == 0.5  # costs: expert / agent
    assert relative(0.0, -4.0) is None
    with pytest.raises(ValueError, match="opposite signs"):
        relative(1.0, -4.0)
    with pytest.raises(ValueError, match="nothing to compare"):
        relative(1.0, 0.0)
