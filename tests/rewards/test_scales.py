"""The demo-calibrated scales: the functional shapes and the module's scale="calibrated" /
"progress", against float64 loops written from their formulas."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from orca_torch import ORCAReward, SequenceReward
from orca_torch.functional import (
    calibrated_log_rewards,
    cost_matrix,
    demo_cost_scale,
    orca_coverage,
    orca_progress_rewards,
    orca_rewards,
    value_checks,
)
from orca_torch.functional.shaping import (
    CALIBRATED_SHARPNESS,
    PROGRESS_SHARPNESS,
    PROGRESS_SUBGOAL_SHARPNESS,
    PROGRESS_WEIGHT,
)
from orca_torch.rewards import RewardSchedule
from orca_torch.rewards.spec import SCALE_CHOICES as SCALE_NAMES
from orca_torch.rewards.spec import parse_scale
from orca_torch.testing.reference import cost_reference, orca_log_reference, orca_reference
from orca_torch.training.config import TrainConfig

KC, KP = CALIBRATED_SHARPNESS, PROGRESS_SHARPNESS
KQ, W = PROGRESS_SUBGOAL_SHARPNESS, PROGRESS_WEIGHT


# ------------------------------------------------------------------------ loop references
def median_ref(self_cost: np.ndarray) -> float:
    """Lower median of the off-diagonal entries (torch's median), 0 for one frame."""
    n = self_cost.shape[0]
    vals = sorted(float(self_cost[i, j]) for i in range(n) for j in range(n) if i != j)
    return vals[(len(vals) - 1) // 2] if vals else 0.0


def calibrated_ref(cost: np.ndarray, s: float, tau: float, smooth: float = 0.0,
                   k: float = KC) -> np.ndarray:
    """``(T, n)`` -> ``(T,)``: hard, ORCA in probability space at temperature ``n s / k``
    (what the formula claims it is); smooth, the log recursion at ``tau`` rescaled."""
    T, n = cost.shape
    if smooth == 0.0:
        return orca_reference(cost, tau=n * s / k if s > 0 else tau)[0]
    factor = k * tau / (n * s) if s > 0 else 1.0
    return np.exp(orca_log_reference(cost, tau=tau, smooth=smooth)[:, n - 1] * factor)


def progress_ref(cost: np.ndarray, s: float, tau: float, smooth: float = 0.0) -> np.ndarray:
    """``(T, n)`` -> ``(T,)``: ``(1 - w)`` calibrated ORCA at ``k`` plus ``w`` times the mean
    of ``q_j = exp(k_q tau (L[t, j] - L[t, j-1]) / s)``, loop by loop."""
    T, n = cost.shape
    complete = calibrated_ref(cost, s, tau, smooth, k=KP)
    if smooth == 0.0 and s > 0:
        L, f = orca_log_reference(cost, tau=s / KQ), 1.0  # hard: the same as rescaling
    else:
        L, f = orca_log_reference(cost, tau=tau, smooth=smooth), (KQ * tau / s if s > 0 else 1.0)
    out = np.zeros(T)
    for t in range(T):
        q = 0.0
        for j in range(n):
            prev = L[t, j - 1] if j > 0 else 0.0
            q += math.exp(f * (L[t, j] - prev))
        out[t] = (1 - W) * complete[t] + W * q / n
    return out


def module_ref(x: np.ndarray, lengths: list[int], demos: list[np.ndarray], *, scale: str,
               tau: float, context: int, smooth: float = 0.0,
               target: float = 10.0) -> np.ndarray:
    """What a fresh SequenceReward(scale=scale, pool="trajectory") must give on its first
    call: per rollout, the shaped rewards of the demo whose shaped rewards sum highest, 0 on
    padding, all times ``target / |sum of rollout 0's|``."""
    B, T = x.shape[:2]
    units = [median_ref(cost_reference(d, d, "euclidean", context)) for d in demos]
    shape = calibrated_ref if scale == "calibrated" else progress_ref
    out = np.zeros((B, T))
    for b in range(B):
        L = lengths[b]
        best, best_sum = None, -math.inf
        for d, s in zip(demos, units, strict=True):
            r = shape(cost_reference(x[b, :L], d, "euclidean", context), s, tau, smooth)
            if r.sum() > best_sum:
                best, best_sum = r, r.sum()
        out[b, :L] = best
    return out * (target / abs(out[0].sum()))


# ------------------------------------------------------------------------ functional
@pytest.mark.parametrize("seed", range(4))
def test_demo_cost_scale_matches_loop_with_ragged_padding(seed):
    g = np.random.default_rng(seed)
    D, N = 3, int(g.integers(1, 7))
    lengths = g.integers(1, N + 1, size=D)
    lengths[0] = N
    cost = g.random((D, N, N)) * 3
    for d in range(D):  # symmetric like a real self-cost, garbage (NaN) in the padding
        cost[d] = (cost[d] + cost[d].T) / 2
        cost[d, lengths[d]:, :] = np.nan
        cost[d, :, lengths[d]:] = np.nan
    got = demo_cost_scale(torch.from_numpy(cost), torch.from_numpy(lengths))
    want = [median_ref(cost[d, : lengths[d], : lengths[d]]) for d in range(D)]
    torch.testing.assert_close(got, torch.tensor(want, dtype=torch.float64))


def _problems(T, N, seed):
    g = np.random.default_rng(seed)
    cost = g.random((2, 3, T, N)) * 2  # (B, D, T, N)
    n = np.array([N, max(1, N - 2), max(1, N // 2)])
    s = np.array([0.7, 1.3, 0.0 if N > 2 else 0.4])  # one demo without a unit of its own
    return cost, n, s


SHAPES = [(1, 1, 0.0), (1, 4, 0.0), (5, 1, 0.0), (3, 2, 0.0), (4, 9, 0.0), (11, 6, 0.0),
          (7, 5, 0.3)]


@pytest.mark.parametrize("T,N,smooth", SHAPES)
def test_calibrated_log_rewards_match_loop(T, N, smooth):
    cost, n, s = _problems(T, N, T * 100 + N)
    tau = 0.6
    logr = orca_rewards(torch.from_numpy(cost), tau=tau, smooth=smooth, log=True,
                        demo_lengths=torch.from_numpy(n)[None])
    got = calibrated_log_rewards(logr, torch.from_numpy(s)[None], torch.from_numpy(n)[None],
                                 tau=tau)
    assert got.shape == (2, 3, T) and got.dtype == torch.float64
    for b in range(2):
        for d in range(3):
            want = calibrated_ref(cost[b, d, :, : n[d]], s[d], tau, smooth)
            np.testing.assert_allclose(got[b, d].exp().numpy(), want, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("T,N,smooth", SHAPES)
def test_progress_rewards_match_loop(T, N, smooth):
    cost, n, s = _problems(T, N, T * 10 + N)
    tau = 0.6
    L = orca_coverage(torch.from_numpy(cost), tau=tau, demo_lengths=torch.from_numpy(n)[None],
                      smooth=smooth)
    got = orca_progress_rewards(L, torch.from_numpy(s)[None], tau=tau,
                                demo_lengths=torch.from_numpy(n)[None])
    assert got.shape == (2, 3, T) and got.dtype == torch.float64
    for b in range(2):
        for d in range(3):
            want = progress_ref(cost[b, d, :, : n[d]], s[d], tau, smooth)
            np.testing.assert_allclose(got[b, d].numpy(), want, rtol=1e-9, atol=1e-300)


def test_shapes_do_not_depend_on_tau_and_lie_in_unit_interval():
    g = torch.Generator().manual_seed(0)
    cost = torch.rand(4, 12, 8, generator=g, dtype=torch.float64) * 3
    s = torch.tensor(1.1, dtype=torch.float64)
    for shape in ("calibrated", "progress"):
        r = []
        for t in (0.05, 1.0, 40.0):
            if shape == "calibrated":
                r.append(calibrated_log_rewards(orca_rewards(cost, tau=t, log=True), s, 8,
                                                tau=t).exp())
            else:
                r.append(orca_progress_rewards(orca_coverage(cost, tau=t), s, tau=t))
        torch.testing.assert_close(r[0], r[1])
        torch.testing.assert_close(r[1], r[2])
        assert bool((r[0] > 0).all()) and bool((r[0] < 1).all()), shape
    # a perfect in-order match is paid 1 at the last subgoal; padded steps are paid 0
    zero = torch.zeros(1, 5, 5, dtype=torch.float64)
    assert float(orca_progress_rewards(orca_coverage(zero), 1.0)[0, -1]) == 1.0
    assert float(calibrated_log_rewards(orca_rewards(zero, log=True), 1.0, 5)[0, -1]) == 0.0
    padded = orca_coverage(cost, learner_lengths=torch.tensor([12, 3, 12, 1]))
    rp = orca_progress_rewards(padded, s)
    assert float(rp[1, 3:].abs().max()) == 0.0 and float(rp[3, 1:].abs().max()) == 0.0
    torch.testing.assert_close(rp[0], orca_progress_rewards(orca_coverage(cost), s)[0])


def test_shapes_rank_in_order_above_stopping_and_reversed():
    demo = torch.linspace(0, 1, 20)[:, None].double()
    s = demo_cost_scale(cost_matrix(demo, demo, metric="euclidean"))
    walk = torch.cat([demo, demo[-1:].expand(10, 1)])  # (30, 1) in order, then held
    stop = torch.cat([demo[:15], demo[14:15].expand(15, 1)])  # stops at 3/4, held
    x = torch.stack([walk, stop, walk.flip(0)])
    cost = cost_matrix(x, demo, metric="euclidean")
    bounded = (orca_rewards(cost, log=True) / 20).exp().sum(-1)
    assert float(bounded[0]) < 1.05 * float(bounded[1])  # what the shapes improve on
    for r in (calibrated_log_rewards(orca_rewards(cost, log=True), s, 20).exp(),
              orca_progress_rewards(orca_coverage(cost), s)):
        total = r.sum(-1)
        assert float(total[0]) > 1.5 * float(total[1])  # measured 1.6x and 2.4x
        assert float(total[1]) > 10 * float(total[2])


def test_shape_errors():
    L = torch.zeros(2, 3, 4)
    with pytest.raises(ValueError, match="tau must be a finite number > 0"):
        orca_progress_rewards(L, 1.0, tau=0.0)
    with pytest.raises(ValueError, match="sharpness must be a finite number > 0"):
        calibrated_log_rewards(L[..., 0], 1.0, 4, sharpness=-1.0)
    with pytest.raises(ValueError, match="subgoal_sharpness must be a finite number > 0"):
        orca_progress_rewards(L, 1.0, subgoal_sharpness=math.inf)
    with pytest.raises(ValueError, match="progress_weight must be a finite number >= 0"):
        orca_progress_rewards(L, 1.0, progress_weight=math.nan)
    with pytest.raises(ValueError, match=r"progress_weight must be in \[0, 1\]"):
        orca_progress_rewards(L, 1.0, progress_weight=1.5)
    with pytest.raises(ValueError, match="cost_scale must broadcast"):
        orca_progress_rewards(L, torch.ones(3))
    with pytest.raises(ValueError, match="cost_scale holds NaN"):
        calibrated_log_rewards(L[..., 0], torch.tensor([1.0, math.nan]), 4)
    with pytest.raises(ValueError, match=r"demo_lengths must lie in \[1, 4\]"):
        orca_progress_rewards(L, 1.0, demo_lengths=torch.tensor([5, 1]))
    with pytest.raises(ValueError, match="demo_lengths must be >= 1"):
        calibrated_log_rewards(L[..., 0], 1.0, 0)
    with pytest.raises(ValueError, match="demo_lengths must broadcast"):
        calibrated_log_rewards(L[..., 0], 1.0, torch.tensor([3, 3, 3]))
    with pytest.raises(TypeError, match="demo_lengths must be an integer tensor"):
        orca_progress_rewards(L, 1.0, demo_lengths=torch.tensor([2.0, 1.0]))
    with pytest.raises(TypeError, match="demo_lengths must be an int or an integer tensor"):
        calibrated_log_rewards(L[..., 0], 1.0, None)
    with pytest.raises(TypeError, match="log_coverage must be a floating tensor"):
        orca_progress_rewards(torch.zeros(2, 3, dtype=torch.long), 1.0)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., N, N\)"):
        demo_cost_scale(torch.zeros(3, 4))
    with value_checks(False):  # the data-dependent checks can be turned off
        orca_progress_rewards(L, 1.0, demo_lengths=torch.tensor([4, 2]))


# ------------------------------------------------------------------------ module
def _demos(seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(7, 3, generator=g), torch.rand(4, 3, generator=g),
            torch.rand(2, 3, generator=g), torch.rand(1, 3, generator=g)]


@pytest.mark.parametrize("scale", ["calibrated", "progress"])
@pytest.mark.parametrize("context,smooth", [(1, 0.0), (3, 0.0), (2, 0.2)])
def test_module_matches_loop(scale, context, smooth):
    demos = _demos(context)
    g = torch.Generator().manual_seed(10 + context)
    x = torch.rand(4, 9, 3, generator=g) * 1.5
    lengths = [9, 5, 1, 8]
    tau = 0.4
    m = ORCAReward(demos, metric="euclidean", context=context, tau=tau, smooth=smooth,
                   scale=scale)
    got = m(x, lengths=torch.tensor(lengths))
    want = module_ref(x.double().numpy(), lengths, [d.double().numpy() for d in demos],
                      scale=scale, tau=tau, context=context, smooth=smooth)
    np.testing.assert_allclose(got.double().numpy(), want, rtol=2e-5, atol=1e-8)
    want_s = [median_ref(cost_reference(d.numpy(), d.numpy(), "euclidean", context))
              for d in demos]
    np.testing.assert_allclose(m.demo_cost_scale.numpy(), want_s, rtol=1e-6)
    assert float(m.demo_cost_scale[-1]) == 0.0  # the one-frame demo: no unit, uses tau


@pytest.mark.parametrize("scale", ["calibrated", "progress"])
def test_factor_is_fixed_on_the_first_trajectory_only(scale):
    demos = _demos(1)
    g = torch.Generator().manual_seed(3)
    x1, x2 = torch.rand(3, 8, 3, generator=g), torch.rand(2, 6, 3, generator=g)
    m = ORCAReward(demos, metric="euclidean", scale=scale, target_return=7.0)
    assert not bool(m.scale_fixed) and m.scale_factor is None
    r1 = m(x1)
    assert bool(m.scale_fixed) and float(r1[0].sum()) == pytest.approx(7.0, rel=1e-5)
    factor = m.scale_factor
    state = {k: v.clone() for k, v in m.state_dict().items()}
    r2 = m(x2)  # later calls keep the factor and change no state
    assert all(torch.equal(v, state[k]) for k, v in m.state_dict().items())
    unit = ORCAReward(demos, metric="euclidean", scale=scale)
    unit(x2[:1])  # its own factor, on x2's first row
    shaped2 = unit(x2).double() / unit.scale_factor
    torch.testing.assert_close(r2.double(), shaped2 * factor, rtol=1e-5, atol=0)
    assert bool((r1 <= factor * (1 + 1e-6)).all())  # the shape is in [0, 1]
    m.reset_scale()
    m(x2)
    assert m.scale_factor == pytest.approx(7.0 / float(shaped2[0].sum()), rel=1e-5)


@pytest.mark.parametrize("scale", ["calibrated", "progress"])
def test_state_dict_round_trip(scale):
    demos = _demos(2)
    m = ORCAReward(demos, metric="euclidean", context=2, tau=0.3, scale=scale)
    x = torch.rand(3, 6, 3)
    r = m(x)
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    fresh = ORCAReward([d + 5.0 for d in demos], metric="euclidean", context=2, tau=0.3,
                       scale=scale)  # other demos: everything must come from the state_dict
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert torch.equal(fresh.demo_cost_scale, m.demo_cost_scale)
    assert set(m.state_dict()) == {"demo_features", "demo_lengths", "log_scale",
                                   "scale_fixed", "demo_cost_scale", "_extra_state"}
    assert bool(fresh.scale_fixed) and fresh.scale_factor == m.scale_factor
    torch.testing.assert_close(fresh(x), r, rtol=0, atol=0)
    plain = ORCAReward(demos, metric="euclidean", scale=None).state_dict()
    with pytest.raises(ValueError, match=r"saved by a ORCAReward of scale None"):
        fresh.load_state_dict(plain)
    del plain["_extra_state"]  # as saved before the scale was recorded: the keys decide
    with pytest.raises(RuntimeError, match="demo_cost_scale"):
        fresh.load_state_dict(plain)


def test_a_state_dict_of_another_scale_or_method_is_refused():
    demos = _demos(2)
    x = torch.rand(1, 6, 3)
    progress = ORCAReward(demos, metric="euclidean", scale="progress")
    calibrated = ORCAReward(demos, metric="euclidean", scale="calibrated")
    progress(x)  # fixes its factor
    for src, dst, name in ((progress, calibrated, "'progress'"),
                           (calibrated, progress, "'calibrated'")):
        with pytest.raises(ValueError, match=f"of scale {name}, and this module's scale"):
            dst.load_state_dict(src.state_dict())
    assert not bool(calibrated.scale_fixed)  # nothing of the other's was kept
    other = SequenceReward("dtw", demos, metric="euclidean", scale="first_episode")
    first = SequenceReward("ot", demos, metric="euclidean", scale="first_episode")
    with pytest.raises(ValueError, match="of method 'ot', and this module's method is 'dtw'"):
        other.load_state_dict(first.state_dict())
    # a state_dict saved before the scale was recorded loads as before
    old = {k: v for k, v in progress.state_dict().items() if k != "_extra_state"}
    again = ORCAReward(demos, metric="euclidean", scale="progress")
    again.load_state_dict(old)
    assert again.scale_factor == progress.scale_factor


def test_other_scales_keep_their_state_dict_keys():
    for scale in (None, "first_episode", "bounded", 2.0):
        keys = set(ORCAReward(_demos(), scale=scale).state_dict())
        assert keys == {"demo_features", "demo_lengths", "log_scale", "scale_fixed",
                        "_extra_state"}


def test_set_demos_recomputes_the_cost_unit():
    m = ORCAReward(_demos(), metric="euclidean", scale="progress")
    s0 = m.demo_cost_scale.clone()
    m.set_demos([d * 3.0 for d in _demos()])
    torch.testing.assert_close(m.demo_cost_scale, s0 * 3.0)
    # so the rewards of a trajectory scaled with its demos do not change (the one-frame
    # demo, which has no unit and keeps tau, left out)
    x = torch.rand(2, 6, 3)
    demos = _demos()[:3]
    for scale in ("calibrated", "progress"):
        a = ORCAReward(demos, metric="euclidean", scale=scale)(x)
        b = ORCAReward([d * 3.0 for d in demos], metric="euclidean", scale=scale)(x * 3)
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_scale_errors_and_pooling():
    for scale in ("calibrated", "progress"):
        with pytest.raises(ValueError, match=f"scale='{scale}' shapes ORCA's log rewards"):
            SequenceReward("dtw", torch.rand(3, 2), scale=scale)
    with pytest.raises(ValueError, match="scale must be None, one of"):
        ORCAReward(torch.rand(3, 2), scale="progres")
    # per-step pooling takes the best demo at every step, of the shaped rewards
    demos = _demos(4)
    x = torch.rand(2, 6, 3)
    for scale in ("calibrated", "progress"):
        step = ORCAReward(demos, metric="euclidean", scale=scale, pool="step")
        single = []
        for d in demos:
            one = ORCAReward(d, metric="euclidean", scale=scale)
            single.append(one(x) / one.scale_factor)
        best = torch.stack(single).max(0).values
        torch.testing.assert_close(step(x), best * (10.0 / best[0].sum()))
        _, info = step(x, return_info=True)  # the info keeps ORCA's own log rewards
        plain = ORCAReward(demos, metric="euclidean", scale=None)(x, return_info=True)[1]
        torch.testing.assert_close(info["demo_rewards"], plain["demo_rewards"])


def test_schedule_with_a_calibrated_stage():
    demo = torch.rand(6, 2)
    s = RewardSchedule([(SequenceReward("temporal_ot", demo, metric="euclidean"), 10),
                        (ORCAReward(demo, metric="euclidean", scale="progress"), None)])
    assert "stages.1.demo_cost_scale" in s.state_dict()
    s.set_step(20)
    r = s(torch.rand(1, 5, 2))
    assert s.scale == "progress" and float(r.sum()) == pytest.approx(10.0, rel=1e-5)
    assert bool(s.state_dict()["stages.1.scale_fixed"])


def test_cli_accepts_the_calibrated_scales():
    assert {"calibrated", "progress"} <= set(SCALE_NAMES)
    assert parse_scale("calibrated") == "calibrated"
    assert parse_scale("progress") == "progress"
    TrainConfig(task="door-close-v3", reward="orca", scale="progress").validate()
    with pytest.raises(ValueError, match="demo-calibrated scales calibrated, progress"):
        parse_scale("progres")


# ------------------------------------------------------------------ the scale objects
@pytest.mark.parametrize("scale", [None, 2.5, "first_episode", "bounded", "calibrated",
                                   "progress"])
def test_each_scale_has_one_object_that_names_it(scale):
    from orca_torch.rewards.scales import make_scale

    obj = make_scale(scale)
    assert obj.value == scale
    m = ORCAReward(_demos(), metric="euclidean", scale=scale)
    assert type(m.scaling) is type(obj) and m.scale == scale
    # the module's buffers are the ones the object declares, beside the factor's two (and
    # the record of the method and scale they belong to)
    assert set(m.state_dict()) == {"demo_features", "demo_lengths", "log_scale",
                                   "scale_fixed", "_extra_state", *obj.buffers}


def test_make_scale_refuses_what_check_scale_refuses():
    from orca_torch.rewards.scales import make_scale

    for bad in ("progres", 0.0, -1.0, math.inf, True):
        with pytest.raises(ValueError, match="scale"):
            make_scale(bad)


def test_setting_the_scale_swaps_its_rule():
    x = torch.rand(2, 6, 3)
    m = ORCAReward(_demos()[:3], metric="euclidean", tau=0.5, scale="progress")
    m(x)  # fixes the progress factor
    m.scale = None  # as the plots do: the raw rewards at tau
    raw = ORCAReward(_demos()[:3], metric="euclidean", tau=0.5, scale=None)
    torch.testing.assert_close(m(x), raw(x), rtol=0, atol=0)
    m.scale = "calibrated"  # a demo-unit scale again: its unit from the stored demos
    cal = ORCAReward(_demos()[:3], metric="euclidean", tau=0.5, scale="calibrated")
    torch.testing.assert_close(m.demo_cost_scale, cal.demo_cost_scale)
    with pytest.raises(ValueError, match="shapes ORCA"):
        SequenceReward("dtw", _demos()[:3], metric="euclidean").scale = "progress"


@pytest.mark.parametrize("scale", ["progress", "first_episode", None])
def test_a_module_pickled_before_the_scale_objects_still_loads(scale):
    m = ORCAReward(_demos()[:3], metric="euclidean", scale=scale)
    x = torch.rand(2, 6, 3)
    want = m(x)
    old = ORCAReward(_demos()[:3], metric="euclidean", scale=scale)
    old.load_state_dict(m.state_dict())
    old.__dict__["scale"] = old.__dict__.pop("scaling").value  # the old layout: plain
    keys = old.__dict__.pop("tensor_keys")  # attributes for the scale and the keys
    old.__dict__.update(vars(keys))
    buf = io.BytesIO()
    torch.save(old, buf)
    buf.seek(0)
    back = torch.load(buf, weights_only=False)
    assert back.scale == scale and "scale" not in back.__dict__
    assert back.tensor_keys == keys and "in_key" not in back.__dict__
    torch.testing.assert_close(back(x), want, rtol=0, atol=0)


def test_a_swapped_scale_forgets_the_old_factor_and_keeps_the_demo_unit_current():
    x = torch.rand(2, 6, 3)
    m = ORCAReward(_demos()[:3], metric="euclidean", tau=0.5, scale="first_episode")
    m(x)
    assert bool(m.scale_fixed)
    m.scale = "first_episode"  # the same scale: nothing changes
    assert bool(m.scale_fixed)
    m.scale = "progress"  # another: its own factor, fixed by its own first call
    assert not bool(m.scale_fixed)
    fresh = ORCAReward(_demos()[:3], metric="euclidean", tau=0.5, scale="progress")
    torch.testing.assert_close(m(x), fresh(x))
    m.scale = None
    m.set_demos([d * 2.0 for d in _demos()[:3]])  # the unit stays current while unused
    twice = ORCAReward([d * 2.0 for d in _demos()[:3]], metric="euclidean", scale="progress")
    torch.testing.assert_close(m.state_dict()["demo_cost_scale"], twice.demo_cost_scale)


def test_streaming_refuses_a_first_episode_scale_set_after_it_was_built():
    from torchrl.envs import TransformedEnv

    from orca_torch.transforms import ORCARewardTransform
    from tests.test_streaming_rules import DEMOS, PointEnv

    m = ORCAReward(DEMOS, metric="euclidean", tau=0.3, pool="step", scale=None)
    env = TransformedEnv(PointEnv(horizon=6), ORCARewardTransform(reward_module=m))
    assert env.rollout(3)["next", "reward"].shape[0] == 3
    m.scale = "first_episode"
    with pytest.raises(ValueError, match="cannot stream"):
        env.rollout(3)


# ---------------------------------------------------------------- at tau other than 1
# the calibrated and progress scales against a float64 reference made from ORCA_SPEC.md
# and SequenceReward's formulas: tau must cancel exactly
def _euclid64(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(T, F), (N, F) -> (T, N) Euclidean distances, float64, from differences."""
    return (x.double()[:, None, :] - y.double()[None, :, :]).pow(2).sum(-1).sqrt()


def _log_coverage(cost: torch.Tensor, tau: float) -> torch.Tensor:
    """The spec's ordered coverage in log space, a plain loop: (T, N) -> (T, N).

    cov[t, 0] = max(cov[t-1, 0], P[t, 0]); cov[t, j] = max(cov[t-1, j], cov[t, j-1] P[t, j])
    for 1 <= j <= N-2; the last column is not accumulated: cov[t, N-1] = cov[t, N-2] P."""
    T, N = cost.shape
    logp = -cost / tau
    L = torch.full((T, N), -math.inf, dtype=torch.float64)
    for t in range(T):
        for j in range(N):
            if N == 1:
                L[t, 0] = logp[t, 0]
                continue
            here = logp[t, 0] if j == 0 else L[t, j - 1] + logp[t, j]
            if j == N - 1 or t == 0:
                L[t, j] = here
            else:
                L[t, j] = max(float(L[t - 1, j]), float(here))
    return L


def _demo_cost_unit(demo: torch.Tensor) -> float:
    """The demo's median cost between two different frames (torch's lower median)."""
    c = _euclid64(demo, demo)
    n = c.shape[0]
    off = sorted(float(c[i, j]) for i in range(n) for j in range(n) if i != j)
    return off[(len(off) - 1) // 2]


def _scaled_reference(scale: str, x: torch.Tensor, demo: torch.Tensor, tau: float) -> torch.Tensor:
    """SequenceReward(scale=...)'s rewards (B, T) from its docstring's formulas: the shape in
    the demo's own cost unit s, times 10 / |summed shape of the first trajectory|."""
    N, s = demo.shape[0], _demo_cost_unit(demo)
    shaped = []
    for xb in x:
        L = _log_coverage(_euclid64(xb, demo), tau)  # at tau: tau * L = -(in-order cost)
        mu = -tau * L[:, N - 1] / (N * s)  # the cost per subgoal, in the demo's unit
        if scale == "calibrated":
            shaped.append(torch.exp(-5.0 * mu))
        else:  # progress: 0.9 exp(-10 mu) + 0.1 mean_j exp(4 tau / s (L_j - L_{j-1}))
            prev = torch.cat([torch.zeros(L.shape[0], 1, dtype=L.dtype), L[:, :-1]], 1)
            q = torch.exp(4.0 * tau / s * (L - prev))
            shaped.append(0.9 * torch.exp(-10.0 * mu) + 0.1 * q.mean(-1))
    shaped = torch.stack(shaped)
    return shaped * (10.0 / shaped[0].sum())


@pytest.mark.parametrize("scale", ["calibrated", "progress"])
def test_demo_unit_scales_at_tau_other_than_one_match_the_reference(scale):
    torch.manual_seed(0)
    demo = torch.rand(6, 3, dtype=torch.float64)
    # in order with noise, reversed, and stopped half way: rewards of every size
    x = torch.stack([demo + 0.05 * torch.randn(6, 3, dtype=torch.float64),
                     demo.flip(0), demo[[0, 1, 2, 2, 2, 2]]])
    out = {}
    for tau in (3.0, 0.3, 1.0):
        module = ORCAReward(demo, metric="euclidean", tau=tau, scale=scale)
        out[tau] = module(x)
        ref = _scaled_reference(scale, x, demo, tau)
        torch.testing.assert_close(out[tau], ref, rtol=1e-10, atol=1e-12)
    # tau cancels: the same rewards at every tau (the reference is computed at each tau)
    torch.testing.assert_close(out[3.0], out[0.3], rtol=1e-10, atol=1e-12)
    # and the shape is not flat: it ranks the in-order walk first
    assert out[3.0][0].sum() > out[3.0][1].sum() and out[3.0][0].sum() > out[3.0][2].sum()
