"""Encoders: pixel layouts, StateEncoder, ResNetEncoder's logic with an injected backbone
(the package's ResNet-50 itself: tests/test_resnet.py)."""

from __future__ import annotations

import re
import sys

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from torch import nn

from orca_torch import ORCAReward
from orca_torch.encoders import ResNetEncoder, ScriptedEncoder, StateEncoder, frames_to_chw
from tests import _frames

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def test_layouts_agree():
    hwc = torch.randint(0, 256, (2, 4, 5, 3), dtype=torch.uint8)
    chw = hwc.permute(0, 3, 1, 2)
    ref = chw.float() / 255
    torch.testing.assert_close(frames_to_chw(hwc), ref)
    torch.testing.assert_close(frames_to_chw(chw.contiguous()), ref)
    torch.testing.assert_close(frames_to_chw(ref), ref)


def test_stacked_frames_keep_the_last():
    frames = torch.randint(0, 256, (2, 6, 6, 9), dtype=torch.uint8)  # 3 stacked RGB (HWC)
    torch.testing.assert_close(
        frames_to_chw(frames), frames[..., 6:].permute(0, 3, 1, 2).float() / 255
    )
    chw = torch.rand(2, 12, 5, 5)  # 4 stacked (CatFrames along dim -3)
    torch.testing.assert_close(frames_to_chw(chw), chw[:, 9:])


def test_pixel_dtype_not_understood():
    with pytest.raises(TypeError, match="pixel dtype not understood.*torch.int64"):
        frames_to_chw(torch.zeros(2, 8, 8, 3, dtype=torch.int64))


def test_pixel_layout_not_understood():
    with pytest.raises(ValueError, match=r"pixel layout not understood.*\(2, 8, 8, 5\)"):
        frames_to_chw(torch.zeros(2, 8, 8, 5, dtype=torch.uint8))
    with pytest.raises(ValueError, match="at least 3 dims"):
        frames_to_chw(torch.zeros(8, 3))


def test_a_float_frame_that_fits_both_layouts_is_read_channels_first():
    x = torch.rand(3, 5, 3)  # (C, H, W) = (3, 5, 3); (H, W, C) = (3, 5, 3) would fit too
    torch.testing.assert_close(frames_to_chw(x), x[None])
    torch.testing.assert_close(frames_to_chw(x[None, None]), x[None])  # batched alike
    u = (x * 255).to(torch.uint8)  # uint8 that fits both: channels last
    torch.testing.assert_close(frames_to_chw(u), u.permute(2, 0, 1)[None].float() / 255)


@settings(max_examples=200, deadline=None)
@given(case=_frames.frames())
def test_any_frame_layout_is_read_as_documented_or_refused_naming_its_shape(case):
    frames = case.frames
    layout = _frames.check_reading(case)
    if layout is None:
        with pytest.raises(ValueError, match=re.escape(str(tuple(frames.shape)))):
            frames_to_chw(frames)
        return
    got = frames_to_chw(frames)
    assert got.dtype == torch.float32 and got.shape[0] == _frames.count(frames)
    torch.testing.assert_close(got, _frames.reference_chw(frames, layout), rtol=0, atol=0)


def _identity_encoders(size):
    """The encoders of this module around an identity network: their output is the frames
    as the network gets them (ResNetEncoder's ImageNet-normalised)."""
    return {"resnet": ResNetEncoder(backbone=nn.Identity(), size=size, batch_size=2),
            "scripted": ScriptedEncoder(nn.Identity(), size=size, batch_size=2)}


def _reference_features(name, x, size):
    x = _frames.reference_resize(x, size)
    return ((x - MEAN) / STD if name == "resnet" else x).flatten(1)


@pytest.mark.parametrize("name", ["resnet", "scripted"])
def test_non_square_frames_are_resized_to_the_encoder_size(name):
    torch.manual_seed(0)
    for shape in ((2, 3, 12, 8), (2, 3, 8, 12)):  # the right width, or the right height
        frames = torch.rand(shape)
        out = _identity_encoders(8)[name](frames)
        assert out.shape == (2, 3 * 8 * 8), shape
        torch.testing.assert_close(out, _reference_features(name, frames, 8))


@pytest.mark.parametrize("name", ["resnet", "scripted"])
def test_the_encoders_resize_with_antialiasing(name):
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (3, 24, 20, 3), dtype=torch.uint8)
    x = frames.permute(0, 3, 1, 2).float() / 255
    out = _identity_encoders(8)[name](frames)
    torch.testing.assert_close(out, _reference_features(name, x, 8))
    plain = F.interpolate(x, size=(8, 8), mode="bilinear", align_corners=False)
    assert (_frames.reference_resize(x, 8) - plain).abs().max() > 0.01  # the filter matters


@settings(max_examples=120, deadline=None)
@given(case=_frames.frames(max_side=16))
def test_the_encoders_read_and_resize_any_frame_layout_as_the_reference(case):
    frames = case.frames
    layout = _frames.check_reading(case)
    lead = tuple(frames.shape[:-3])
    for name, enc in _identity_encoders(8).items():
        if layout is None or _frames.count(frames) == 0:
            with pytest.raises(ValueError, match=re.escape(str(tuple(frames.shape)))):
                enc(frames)
            continue
        out = enc(frames)
        ref = _reference_features(name, _frames.reference_chw(frames, layout), 8)
        assert out.shape == (*lead, 3 * 8 * 8), (name, out.shape)
        torch.testing.assert_close(out.reshape(-1, 3 * 8 * 8), ref)


def test_state_encoder():
    x = torch.tensor([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]])
    torch.testing.assert_close(StateEncoder()(x), x)
    torch.testing.assert_close(StateEncoder(dims=[2, 0])(x), x[:, [2, 0]])
    torch.testing.assert_close(
        StateEncoder(slice(1, None), center=1.0, scale=2.0)(x), (x[:, 1:] - 1) / 2
    )
    enc = StateEncoder.from_demos(x, dims=[0, 1])
    y = enc(x)
    torch.testing.assert_close(y.mean(0), torch.zeros(2))
    torch.testing.assert_close(y.square().sum(-1).mean(), torch.tensor(1.0))  # one global spread
    with pytest.raises(ValueError, match="selects dim 5"):
        StateEncoder(dims=[5])(x)


class _Tiny(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 8, stride=8)
        self.bn = nn.BatchNorm2d(4)

    def forward(self, x):
        return self.bn(self.conv(x))


def test_resnet_encoder_preprocessing_and_chunks():
    torch.manual_seed(0)
    backbone = _Tiny()
    enc = ResNetEncoder(backbone=backbone, size=32, batch_size=3)
    frames = torch.randint(0, 256, (2, 4, 20, 20, 3), dtype=torch.uint8)
    out = enc(frames)
    assert out.shape == (2, 4, 4 * 4 * 4)  # flattened C x h x w
    x = frames.reshape(8, 20, 20, 3).permute(0, 3, 1, 2).float() / 255
    x = F.interpolate(x, size=(32, 32), mode="bilinear", align_corners=False, antialias=True)
    with torch.no_grad():
        ref = backbone.eval()((x - MEAN) / STD).flatten(1)
    torch.testing.assert_close(out.reshape(8, -1), ref)
    pooled = ResNetEncoder(backbone=backbone, size=32, pool=True)(frames)
    torch.testing.assert_close(pooled.reshape(8, 4), ref.reshape(8, 4, 16).mean(-1))


def test_resnet_encoder_frozen_by_default_and_trainable_on_request():
    frames = torch.rand(3, 3, 16, 16)
    enc = ResNetEncoder(backbone=_Tiny(), size=16)
    enc.train()
    assert not enc.backbone.training  # frozen batch norms stay in eval mode
    assert not enc(frames).requires_grad
    enc_t = ResNetEncoder(backbone=_Tiny(), size=16, trainable=True)
    out = enc_t(frames)
    out.sum().backward()
    assert enc_t.backbone.conv.weight.grad is not None


def test_resnet_encoder_local_weights(tmp_path):
    src = _Tiny()
    path = tmp_path / "w.pt"
    torch.save(src.state_dict(), path)
    enc = ResNetEncoder(path, backbone=_Tiny(), size=16)
    torch.testing.assert_close(enc.backbone.conv.weight, src.conv.weight)
    torch.save({"bogus": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match=r"w\.pt.*does not fit the model.*unexpected key 'bogus'"):
        ResNetEncoder(path, backbone=_Tiny(), size=16)


def test_reward_module_on_pixels_with_another_resolution():
    torch.manual_seed(0)
    enc = ResNetEncoder(backbone=_Tiny(), size=16)
    demo = torch.randint(0, 256, (5, 24, 24, 3), dtype=torch.uint8)
    m = ORCAReward(demo, encoder=enc, in_key=("next", "pixels"))
    learner = torch.randint(0, 256, (2, 6, 12, 12, 3), dtype=torch.uint8)  # smaller frames
    r = m(learner)
    assert r.shape == (2, 6) and torch.isfinite(r).all()
    # the demo itself, in order, beats it reversed
    assert float(m(demo[None]).sum()) > float(m(demo.flip(0)[None]).sum())


def test_resnet50_needs_no_torchvision(monkeypatch):
    monkeypatch.setitem(sys.modules, "torchvision", None)  # makes `import torchvision` fail
    with pytest.warns(UserWarning, match="random weights"):
        enc = ResNetEncoder(weights=None, size=32)
    assert enc(torch.zeros(1, 8, 8, 3, dtype=torch.uint8)).shape == (1, 2048)


def test_chunk_size_is_the_old_name_of_batch_size():
    with pytest.deprecated_call():
        enc = ResNetEncoder(backbone=_Tiny(), size=16, chunk_size=2)
    assert enc.batch_size == enc.chunk_size == 2


def test_torchvision_resnet50_from_local_file(tmp_path):
    try:
        models = pytest.importorskip("torchvision.models")
    except Exception as err:  # a torchvision build that does not match torch
        pytest.skip(f"torchvision unusable: {err}")
    model = models.resnet50(weights=None)
    path = tmp_path / "resnet50.pt"
    torch.save(model.state_dict(), path)
    enc = ResNetEncoder(path, batch_size=2)  # the package's ResNet-50, torchvision's weights
    frames = torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8)
    out = enc(frames)
    assert out.shape == (3, 2048 * 7 * 7)
    trunk = nn.Sequential(*list(model.children())[:-2]).eval()
    x = F.interpolate(
        frames.permute(0, 3, 1, 2).float() / 255,
        size=(224, 224),
        mode="bilinear",
        align_corners=False,
        antialias=True,
    )
    with torch.no_grad():
        torch.testing.assert_close(out, trunk((x - MEAN) / STD).flatten(1), rtol=1e-4, atol=1e-4)
