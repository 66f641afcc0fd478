"""The frame encoder trained on a task's own frames (orca_torch.frame_cnn): its time-contrastive
training on synthetic episodes, its file, the checks of a run against what it records."""

from __future__ import annotations

import math
import re

import pytest
import torch
from hypothesis import given, settings

from orca_torch.frame_cnn import (
    FrameCNN,
    TrainedFrameEncoder,
    frames_digest,
    load_trained_encoder,
    train_frame_encoder,
)
from tests import _frames


def _episode(seed: int, n: int = 24, size: int = 32, side: int = 6) -> torch.Tensor:
    """A square crossing a noisy background along a diagonal (one scene per seed: its own
    background), ``(n, size, size, 3)`` uint8."""
    g = torch.Generator().manual_seed(seed)
    bg = (torch.rand(3, generator=g) * 120 + 30).to(torch.uint8)
    out = bg.expand(n, size, size, 3).clone()
    out += torch.randint(0, 12, out.shape, generator=g, dtype=torch.uint8)
    for t in range(n):
        x = 2 + t * (size - side - 4) // (n - 1)
        out[t, x:x + side, x:x + side] = torch.tensor([250, 220, 30], dtype=torch.uint8)
    return out


EPISODES = [_episode(s) for s in range(6)]


def _train(**kw):
    base = dict(size=32, steps=120, episodes_per_batch=4, frames_per_episode=6, shift=2,
                progress=False, meta={"task": "toy"})
    return train_frame_encoder(EPISODES, **{**base, **kw})


@pytest.fixture(scope="module")
def trained():
    return _train()


def test_the_loss_falls_and_features_order_frames_by_time(trained):
    t = trained.meta["train"]
    assert t["loss_last"] < t["loss_first"] < math.log(6)  # below chance from the start
    # on an episode of a scene it never saw, frames further apart are further apart
    new = _episode(99)

    def far_over_near(enc):
        f = torch.nn.functional.normalize(enc(new), dim=1)
        d = 1 - f @ f.T  # cosine distances
        near = torch.stack([d[i, i + 1] for i in range(23)]).mean()
        far = torch.stack([d[i, i + 12] for i in range(12)]).mean()
        return float(far / near)

    untrained = _train(steps=1)
    assert far_over_near(trained) > 5 * far_over_near(
        untrained)


def test_training_is_deterministic_for_a_seed_and_records_its_data(trained):
    again = _train()
    for (k, a), b in zip(trained.state_dict().items(), again.state_dict().values(),
                         strict=True):
        assert torch.equal(a, b), k
    other = _train(seed=1)
    assert not torch.equal(other.cnn.head.weight, trained.cnn.head.weight)
    data = trained.meta["data"]
    assert data["sha256"] == frames_digest(EPISODES) and data["frames"] == 6 * 24
    assert data["episodes"] == 6 and trained.meta["task"] == "toy"
    assert frames_digest(EPISODES[:-1]) != data["sha256"]


@pytest.mark.parametrize("objective", ["episode", "batch"])
def test_both_objectives_train(objective):
    enc = _train(objective=objective, steps=30)
    assert enc.meta["train"]["objective"] == objective
    assert math.isfinite(enc.meta["train"]["loss_last"])


def test_the_file_round_trips_without_pickled_code(trained, tmp_path):
    path = trained.save(tmp_path / "enc.pt")
    payload = torch.load(path, weights_only=True)  # plain data
    assert payload["arch"] == trained.cnn.arch() and payload["meta"] == trained.meta
    loaded = load_trained_encoder(path)
    frames = EPISODES[0]
    torch.testing.assert_close(loaded(frames), trained(frames), rtol=0, atol=0)
    # any layout and size: resized and converted as the other encoders do
    chw = frames.permute(0, 3, 1, 2).float() / 255
    torch.testing.assert_close(loaded(chw), trained(frames), rtol=1e-5, atol=1e-5)
    assert loaded(torch.zeros(2, 5, 48, 48, 3, dtype=torch.uint8)).shape == (2, 5, 64)
    assert not any(p.requires_grad for p in loaded.parameters())


def test_bad_files_and_inputs_are_named(trained, tmp_path):
    torch.save({"format": "orca_torch.frame_encoder/1", "arch": {"name": "Other"}, "meta": {},
                "state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="lacks its architecture"):
        load_trained_encoder(tmp_path / "other.pt")
    torch.save({"x": torch.zeros(1)}, tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="is not a trained frame encoder"):
        load_trained_encoder(tmp_path / "plain.pt")
    payload = torch.load(trained.save(tmp_path / "enc.pt"), weights_only=True)
    payload["state_dict"]["cnn.head.bias"][0] = math.nan
    torch.save(payload, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match="non-finite weights"):
        load_trained_encoder(tmp_path / "nan.pt")
    with pytest.raises(ValueError, match="episode 1 has \\(16, 16\\) frames"):
        train_frame_encoder([EPISODES[0], EPISODES[1][:, :16, :16]], size=32, steps=1,
                            progress=False)
    with pytest.raises(ValueError, match="episode 0 must be \\(T, H, W, 3\\) uint8"):
        train_frame_encoder([EPISODES[0].float()], size=32, steps=1, progress=False)
    with pytest.raises(ValueError, match="objective must be one of"):
        train_frame_encoder(EPISODES, size=32, objective="ae", progress=False)
    with pytest.raises(ValueError, match="size must be an int >= 32 and a multiple of 16"):
        FrameCNN(40)
    with pytest.raises(ValueError, match="no frames to encode"):
        trained(torch.zeros(0, 32, 32, 3, dtype=torch.uint8))
    assert isinstance(trained, TrainedFrameEncoder)


def test_a_run_that_differs_from_what_the_encoder_records_is_refused_with_the_flags():
    from orca_torch.training.encoder import check_encoder_fits

    meta = {"task": "door-close-v3", "camera": "corner",
            "render": {"size": 64, "shadows": False, "lite_render": True}}
    check_encoder_fits(meta, task="door-close-v3", size=64, shadows=False, lite_render=True,
                       where="enc.pt")
    with pytest.raises(ValueError) as caught:
        check_encoder_fits(meta, task="button-press-v3", size=96, shadows=True,
                           lite_render=False, where="--encoder enc.pt")
    text = str(caught.value)
    for part in ("--encoder enc.pt does not fit this run", "trained on 'door-close-v3'",
                 "pass --reward-size 64", "add --no-shadows", "add --lite-render",
                 "orca-torch encoder train --task button-press-v3"):
        assert part in text, part


# ---------------------------------------------------------------------------- the frame path
def _tiny_encoder() -> TrainedFrameEncoder:
    """A FrameCNN whose output is an affine function of every input pixel: each conv
    averages its 3x3 window per channel and adds a bias that keeps the ReLUs open (random
    weights let them die, and a constant output would agree with any reference)."""
    torch.manual_seed(0)
    cnn = FrameCNN(32, channels=(3, 3, 3, 3), features=3)
    with torch.no_grad():
        for conv in cnn.convs[::2]:
            conv.weight.zero_()
            for c in range(3):
                conv.weight[c, c] = 1 / 9
            conv.bias.fill_(10.0)
    return TrainedFrameEncoder(cnn, torch.tensor([0.4, 0.5, 0.6]),
                               torch.tensor([0.2, 0.25, 0.3]), {"task": "toy"}, batch_size=2)


def _reference(enc: TrainedFrameEncoder, x: torch.Tensor) -> torch.Tensor:
    """``(M, 3, H, W)`` float in [0, 1] -> features: resized (bilinear, antialiased),
    normalised by the encoder's statistics, through its CNN."""
    x = _frames.reference_resize(x, enc.size)
    with torch.no_grad():
        return enc.cnn((x - enc.mean) / enc.std)


def test_non_square_frames_are_resized_to_the_trained_size_with_antialiasing():
    enc = _tiny_encoder()
    for shape in ((2, 3, 48, 32), (2, 3, 32, 48), (2, 3, 64, 64)):
        x = torch.rand(shape)
        out = enc(x)
        torch.testing.assert_close(out, _reference(enc, x))
        assert (out[0] - out[1]).abs().max() > 1e-4  # (the features see the pixels)
    plain = torch.nn.functional.interpolate(x, size=(32, 32), mode="bilinear",
                                            align_corners=False)
    assert (enc(x) - enc.cnn((plain - enc.mean) / enc.std)).abs().max() > 1e-4


@settings(max_examples=80, deadline=None)
@given(case=_frames.frames(max_side=40))
def test_the_trained_encoder_reads_and_resizes_any_frame_layout_as_the_reference(case):
    enc = _tiny_encoder()
    frames = case.frames
    layout = _frames.check_reading(case)
    if layout is None or _frames.count(frames) == 0:
        with pytest.raises(ValueError, match=re.escape(str(tuple(frames.shape)))):
            enc(frames)
        return
    out = enc(frames)
    assert out.shape == (*frames.shape[:-3], 3)
    torch.testing.assert_close(out.reshape(-1, 3),
                               _reference(enc, _frames.reference_chw(frames, layout)))
