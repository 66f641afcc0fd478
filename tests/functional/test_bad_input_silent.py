"""No silent wrong result: bad or extreme input gives the right number or a clear
error, never a wrong number, a silent truncation or a NaN turned into a reward.

Covers the cosine / Euclidean cost at huge and tiny scales, the threshold rule with a tiny
tau, float lengths, hyperparameters that require grad, +inf log rewards in pooling and NaN
observations in the streaming env transform.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from orca_torch.functional import (
    cost_matrix,
    dtw_rewards,
    even_rewards,
    final_frame_rewards,
    orca_coverage,
    orca_rewards,
    ot_rewards,
    pool_demos,
    stretched_identity_band,
    temporal_ot_rewards,
    threshold_rewards,
)
from orca_torch.testing import baselines as ref
from orca_torch.transforms import ORCARewardTransform


def _feats(*shape, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype)


# --------------------------------------------------------------------- cosine at any scale
@pytest.mark.parametrize("scale", [1e30, 1e20, 1e-20, 1e-30, 2.0**-140])
def test_cosine_is_scale_invariant_in_float32(scale):
    x, y = _feats(2, 6, 5, seed=1), _feats(3, 4, 5, seed=2)
    want = cost_matrix(x, y)  # float64 at scale 1
    # every learner frame at its own scale, the demo at yet another
    xs = (x.float() * scale).float()
    ys = (y.float() / scale if scale > 1 else y.float() * 7.0).float()
    assert torch.isfinite(xs).all() and (xs != 0).any(-1).all()
    got = cost_matrix(xs, ys)
    assert got.dtype == torch.float32
    tol = 1e-5 if scale > 2.0**-126 else 1e-3  # subnormal inputs carry fewer digits
    torch.testing.assert_close(got.double(), want, atol=tol, rtol=0)


def test_cosine_mixed_scales_in_one_batch_and_float64_extremes():
    x = _feats(4, 3, seed=3)
    scales = torch.tensor([1e300, 1e-300, 1.0, 5e-320], dtype=torch.float64)[:, None]
    y = _feats(5, 3, seed=4)
    want = cost_matrix(x, y)
    got = cost_matrix(x * scales, y * 1e-310)
    torch.testing.assert_close(got[:3], want[:3], atol=1e-12, rtol=0)
    torch.testing.assert_close(got[3], want[3], atol=1e-2, rtol=0)  # 5e-320: 3 digits left
    assert ((got >= 0) & (got <= 2)).all()


def test_cosine_of_identical_and_opposite_vectors_stays_in_0_2():
    x = _feats(50, 7, seed=5, dtype=torch.float32) * 1e5
    c = cost_matrix(x, torch.cat([x, -x]))
    assert (c >= 0).all() and (c <= 2).all()
    torch.testing.assert_close(c.diagonal(), torch.zeros(50), atol=1e-6, rtol=0)
    torch.testing.assert_close(c[:, 50:].diagonal(), torch.full((50,), 2.0), atol=1e-6, rtol=0)


def test_cosine_zero_vector_is_distance_one_with_gradient_minus_unit_y():
    y = torch.tensor([[3.0, 4.0], [0.0, -2.0]], dtype=torch.float64)
    x = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    c = cost_matrix(x, y)
    assert torch.equal(c.detach(), torch.ones(1, 2, dtype=torch.float64))
    c.sum().backward()
    # d(1 - x.y/|x||y|)/dx at x = 0 under the convention x/|x| -> x: -sum_j y_j/|y_j|
    torch.testing.assert_close(x.grad, torch.tensor([[-0.6, -0.8 + 1.0]], dtype=torch.float64))


# ---------------------------------------------------------------- Euclidean at any scale
@pytest.mark.parametrize("metric,scale", [
    ("euclidean", 1e30), ("euclidean", 1e20), ("euclidean", 1e-20), ("euclidean", 1e-30),
    ("sqeuclidean", 1e17), ("sqeuclidean", 1e-17),
])  # the true (squared) distances are normal float32 numbers
@pytest.mark.parametrize("F", [5, 100])  # direct differences and the matmul expansion
def test_euclidean_is_right_at_huge_and_tiny_scales(metric, F, scale):
    x, y = _feats(2, 4, F, seed=6), _feats(3, F, seed=7)
    power = 2 if metric == "sqeuclidean" else 1
    want = cost_matrix(x, y, metric=metric) * scale**power
    got = cost_matrix(x.float() * scale, y.float() * scale, metric=metric)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=0)


def test_euclidean_beyond_float32_range_overflows_loudly():
    x = torch.full((3, 4), 3e38)
    c = cost_matrix(x, -x, metric="sqeuclidean")
    assert torch.isinf(c).all()  # the true value does not exist in float32
    with pytest.raises(ValueError, match="contains inf"):
        orca_rewards(c)


# ----------------------------------------------------------------- threshold, tiny tau
@pytest.mark.parametrize("dtype,tau", [(torch.float32, 1e-30), (torch.float64, 1e-300)])
def test_threshold_depends_on_cost_over_tau_only(dtype, tau):
    c = 0.3 * torch.rand(3, 9, 6, generator=torch.Generator().manual_seed(8),
                         dtype=torch.float64)
    want = threshold_rewards(c, tau=0.5, threshold=0.7, return_assignment=True)
    got = threshold_rewards((c * (tau / 0.5)).to(dtype), tau=tau, threshold=0.7,
                            return_assignment=True)
    assert want[1].sum(-1).amax() > 0 and want[1][..., 1:].any()  # the tracker moves
    assert torch.equal(got[1].double(), want[1])
    torch.testing.assert_close(got[0].double(), want[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("dtype,tau", [(torch.float32, 1e-46), (torch.float64, 1e-320)])
def test_threshold_tau_below_the_dtype_range_still_tracks(dtype, tau):
    # tau is below the smallest float32 (float64: a subnormal); zero costs still match
    # (P = 1), others do not (P = 0); float32 used to fail here with "costs too large"
    c = torch.full((6, 3), 5.0, dtype=dtype)
    c[0, 0] = c[1, 1] = c[2, 2] = 0.0
    r = threshold_rewards(c, tau=tau)
    np.testing.assert_allclose(r.double().numpy(), [1 / 3, 2 / 3, 1.0] + [2 / 3] * 3,
                               rtol=1e-6)


def test_threshold_zero_always_advances_even_when_p_underflows():
    # P = exp(-1e6) underflows to 0, yet P > 0: the tracker moves on at every step
    c = torch.full((5, 4), 1e6, dtype=torch.float64)
    r, a = threshold_rewards(c, threshold=0.0, return_assignment=True)
    assert a.argmax(-1).tolist() == [0, 1, 2, 3, 3]
    np.testing.assert_allclose(r.numpy(), [0.0, 0.25, 0.5, 0.75, 0.75])


def test_threshold_hyperparameters_are_checked():
    c = torch.rand(4, 3)
    with pytest.raises(TypeError, match="threshold must be a number, got str"):
        threshold_rewards(c, threshold="0.9")
    with pytest.raises(ValueError, match=r"threshold must be a probability in \[0, 1\]"):
        threshold_rewards(c, threshold=math.nan)


# -------------------------------------------------------------------------- float lengths
ALL = [orca_rewards, orca_coverage, ot_rewards, temporal_ot_rewards, dtw_rewards,
       threshold_rewards, final_frame_rewards, even_rewards]
IDS = ["orca", "coverage", "ot", "temporal_ot", "dtw", "threshold", "final_frame", "even"]
FLOATS = [torch.tensor([3.0, 2.0]), torch.tensor([2.7, 2.0]), [3.0, 2.0], [3, 2.5], 2.0,
          np.array([3.0, 2.0])]


@pytest.mark.parametrize("fn", ALL, ids=IDS)
@pytest.mark.parametrize("lengths", FLOATS, ids=lambda v: type(v).__name__)
@pytest.mark.parametrize("arg", ["demo_lengths", "learner_lengths"])
def test_float_lengths_are_refused_never_truncated(fn, lengths, arg):
    with pytest.raises(TypeError, match=rf"{arg} must .*never rounded or truncated"):
        fn(torch.rand(2, 4, 3), **{arg: lengths})


@pytest.mark.parametrize("fn", ALL, ids=IDS)
def test_integer_lengths_of_any_kind_agree(fn):
    c = torch.rand(2, 4, 3, dtype=torch.float64)
    want = fn(c, demo_lengths=torch.tensor([3, 2]))
    for lengths in ([3, 2], (3, 2), np.array([3, 2]), torch.tensor([3, 2], dtype=torch.int32),
                    torch.tensor([3, 2], dtype=torch.uint8), [np.int64(3), np.int64(2)]):
        torch.testing.assert_close(fn(c, demo_lengths=lengths), want)


def test_float_lengths_refused_by_cost_matrix_and_band():
    x, y = torch.rand(2, 5, 3), torch.rand(2, 4, 3)
    with pytest.raises(TypeError, match="x_lengths must hold integers"):
        cost_matrix(x, y, x_lengths=torch.tensor([5.0, 2.0]))
    with pytest.raises(TypeError, match="y_lengths must .*never rounded"):
        cost_matrix(x, y[0], y_lengths=3.0)
    with pytest.raises(TypeError, match="learner_lengths must hold integers"):
        stretched_identity_band(5, 4, 1, learner_lengths=torch.tensor([2.7]))
    # the band used to truncate 2.7 to 2 and accept lengths outside [1, T]
    with pytest.raises(ValueError, match=r"learner_lengths must lie in \[1, T=5\]"):
        stretched_identity_band(5, 4, 1, learner_lengths=torch.tensor([9]))
    with pytest.raises(ValueError, match=r"demo_lengths must lie in \[1, N=4\]"):
        stretched_identity_band(5, 4, 1, demo_lengths=[0, 2])
    want = torch.from_numpy(ref.band(3, 2, 1)).bool()
    got = stretched_identity_band(5, 4, 1, learner_lengths=[3], demo_lengths=2)
    assert torch.equal(got[0, :3, :2], want) and not got[0, 3:].any() and not got[0, :, 2:].any()


# ------------------------------------------------------- hyperparameters requiring grad
def test_tau_requiring_grad_is_refused_not_detached():
    tau = torch.tensor(0.5, requires_grad=True)
    with pytest.raises(TypeError, match="tau is a tensor that requires grad.*tau.detach()"):
        threshold_rewards(torch.rand(4, 3), tau=tau)
    want = threshold_rewards(torch.rand(4, 3, generator=torch.Generator().manual_seed(0)),
                             tau=0.5)
    c = torch.rand(4, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(threshold_rewards(c, tau=tau.detach()), want)  # the fix given
    with torch.no_grad():  # no gradient asked for: nothing is lost
        torch.testing.assert_close(threshold_rewards(c, tau=tau), want)


# ------------------------------------------------------------------------------- pooling
def test_pool_refuses_plus_inf_log_rewards_but_takes_minus_inf():
    logr = torch.tensor([[[-1.0, -math.inf], [-2.0, -3.0]]])
    pooled, idx = pool_demos(logr, log=True)
    assert idx.tolist() == [0] and pooled[0, 0] == -1.0
    logr[0, 1, 1] = math.inf
    with pytest.raises(ValueError, match=r"NaN or \+inf .*first at index \(0, 1, 1\)"):
        pool_demos(logr, log=True)


# ------------------------------------------------------------ NaN in the env transform
class _ScriptedEnv(EnvBase):
    """Observations read from a fixed (T, F) script, one row per step (NaN rows allowed)."""

    def __init__(self, script, batch_size=()):
        super().__init__(batch_size=batch_size)
        self.script = script  # (T, *batch, F)
        B = self.batch_size
        F = script.shape[-1]
        self.observation_spec = Composite(
            observation=Unbounded((*B, F)), t=Unbounded((*B, 1), dtype=torch.int64), shape=B
        )
        self.action_spec = Bounded(-1, 1, (*B, 1))
        self.reward_spec = Unbounded((*B, 1))

    def _reset(self, td):
        B = self.batch_size
        return TensorDict(observation=torch.zeros(*B, self.script.shape[-1]),
                          t=torch.zeros(*B, 1, dtype=torch.int64), batch_size=B)

    def _step(self, td):
        t = td["t"] + 1
        done = t >= self.script.shape[0]
        obs = self.script[int(t.reshape(-1)[0]) - 1]
        return TensorDict(observation=obs, t=t, reward=torch.zeros(*self.batch_size, 1),
                          done=done, terminated=done, batch_size=self.batch_size)

    def _set_seed(self, seed):
        pass


DEMO = torch.linspace(0, 1, 5)[:, None].repeat(1, 2)  # (N=5, F=2)


def _env(script, batch_size=()):
    # two demos of different lengths: the short one is padded (NaN in its cost)
    t = ORCARewardTransform([DEMO, DEMO[::2]], metric="euclidean", tau=0.3)
    return TransformedEnv(_ScriptedEnv(script, batch_size), t)


def test_transform_with_a_padded_demo_matches_the_offline_reward():
    script = torch.linspace(0, 1, 6)[:, None].repeat(1, 2)  # (T=6, F=2): reaches the end
    env = _env(script)
    roll = env.rollout(6)
    streamed = roll["next", "reward"][:, 0]
    offline = env.transform.reward_module(roll.clone())["next", "reward"][:, 0]
    torch.testing.assert_close(streamed, offline)
    assert (streamed < 1.0).all()  # the padded columns of the short demo are no match


def test_nan_observation_raises_naming_the_key_and_env():
    script = torch.linspace(0, 1, 6)[:, None, None].repeat(1, 3, 2)  # (T, B=3, F)
    script[2, 1] = math.nan
    env = _env(script, batch_size=(3,))
    with pytest.raises(ValueError, match=r"observation 'observation' of env\(s\) at batch "
                                         r"index \[\(1,\)\] gives a non-finite cost"):
        env.rollout(6)


# ------------------------------------------------------------------------ pad_sequences
def test_pad_sequences_promotes_dtypes_instead_of_rounding():
    from orca_torch.functional.utils import pad_sequences

    a, b = torch.ones(2, 3), torch.full((1, 3), 1.1, dtype=torch.float64)
    for seqs in ([a, b], [b, a]):  # the order used to decide the dtype
        x, n = pad_sequences(seqs)
        assert x.dtype == torch.float64 and n.tolist() == [s.shape[0] for s in seqs]
        assert (x == 1.1).sum() == 3
    with pytest.raises(ValueError, match="0-dim tensor at index 1"):
        pad_sequences([a, torch.tensor(1.0)])  # was an IndexError
    with pytest.raises(TypeError, match="got list at index 0"):
        pad_sequences([[1.0, 2.0]])
    with pytest.raises(ValueError, match="on one device"):
        pad_sequences([a, a.to("meta")])


def test_numpy_scalars_are_numbers_but_strings_and_bools_are_not():
    c = torch.rand(5, 4, dtype=torch.float64)
    torch.testing.assert_close(threshold_rewards(c, tau=np.float32(0.5), threshold=np.float64(0.8)),
                               threshold_rewards(c, tau=0.5, threshold=0.8))
    torch.testing.assert_close(even_rewards(c, mask_k=np.int64(1)), even_rewards(c, mask_k=1))
    for bad in ("0.5", True, np.bool_(True), 0.5 + 0j):
        with pytest.raises(TypeError, match="tau must be a number"):
            threshold_rewards(c, tau=bad)
    with pytest.raises(TypeError, match="mask_k must be an int"):
        even_rewards(c, mask_k=1.0)
