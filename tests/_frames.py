"""Random frames in every layout the encoders may meet, and a plain reference of how the
frame path reads and resizes them (permute, scale to [0, 1], ``F.interpolate``), for the
property tests of ``frames_to_chw``, the encoders and ``resize_frame``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from hypothesis import strategies as st

# what encoders.py documents: a channel dim holds 3k entries (k stacked RGB frames, k <= 16);
# uint8 prefers channels last, float channels first
MAX_CHANNELS = 48


@dataclass
class Frames:
    """Frames drawn in a known layout: ``frames`` is ``x`` (``(*lead, C, H, W)``) as it is
    (``"chw"``) or with its channels moved last (``"hwc"``)."""

    frames: torch.Tensor
    layout: str
    channels: int

    def __repr__(self) -> str:  # what hypothesis prints for a failing example
        return (f"Frames({self.layout}, C={self.channels}, shape={tuple(self.frames.shape)}, "
                f"{self.frames.dtype}, contiguous={self.frames.is_contiguous()})")


@st.composite
def frames(draw, max_side: int = 12, max_lead: int = 3) -> Frames:
    """HWC or CHW; uint8 or float (16, 32, 64 bits); 1, 2, 3, 4 or 6 (two stacked RGB)
    channels; square or not; sides 1..max_side; batches of rank 0-3 (sizes 0..max_lead)."""
    layout = draw(st.sampled_from(["hwc", "chw"]))
    dtype = draw(st.sampled_from([torch.uint8, torch.float32, torch.float64, torch.float16]))
    C = draw(st.sampled_from([1, 2, 3, 4, 6]))
    H = draw(st.integers(1, max_side))
    W = draw(st.one_of(st.just(H), st.integers(1, max_side)))
    lead = tuple(draw(st.lists(st.integers(0, max_lead), max_size=3)))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    shape = (*lead, C, H, W)
    if dtype == torch.uint8:
        x = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    else:
        x = torch.rand(shape, generator=g, dtype=torch.float64).to(dtype)
    if layout == "hwc":
        x = x.movedim(-3, -1)
        if draw(st.booleans()):
            x = x.contiguous()
    return Frames(x, layout, C)


def _channel_dim(n: int) -> bool:
    return n % 3 == 0 and 3 <= n <= MAX_CHANNELS


def reading(frames: torch.Tensor) -> str | None:
    """How the documented rule reads ``frames``: ``"hwc"``, ``"chw"``, or None (refused)."""
    last, first = _channel_dim(frames.shape[-1]), _channel_dim(frames.shape[-3])
    order = ("hwc", "chw") if frames.dtype == torch.uint8 else ("chw", "hwc")
    for layout in order:
        if last if layout == "hwc" else first:
            return layout
    return None


def check_reading(case: Frames) -> str | None:
    """:func:`reading`, checked against the layout the frames were drawn in: RGB frames
    (3 or 6 channels) that only one reading fits, or that the dtype's preferred reading
    fits, are read as drawn; frames of 1, 2 or 4 channels are never read in the layout
    they were drawn in (their channel dim is no RGB one)."""
    got = reading(case.frames)
    other = "hwc" if case.layout == "chw" else "chw"
    preferred = "hwc" if case.frames.dtype == torch.uint8 else "chw"
    if case.channels not in (3, 6):
        assert got != case.layout, case
    elif not reading_fits(case.frames, other) or case.layout == preferred:
        assert got == case.layout, case
    else:  # both fit and the dtype prefers the other
        assert got == other, case
    return got


def reading_fits(frames: torch.Tensor, layout: str) -> bool:
    return _channel_dim(frames.shape[-1] if layout == "hwc" else frames.shape[-3])


def reference_chw(frames: torch.Tensor, layout: str) -> torch.Tensor:
    """``(M, 3, H, W)`` float32 in [0, 1]: permuted, the last RGB frame of a stack, uint8
    divided by 255, the leading dims flattened."""
    x = frames.permute(*range(frames.dim() - 3), -1, -3, -2) if layout == "hwc" else frames
    x = x[..., -3:, :, :].reshape(-1, 3, *x.shape[-2:])
    x = x.to(torch.float32)
    return x / 255 if frames.dtype == torch.uint8 else x


def reference_resize(x: torch.Tensor, size: int | None) -> torch.Tensor:
    """``(M, 3, H, W)`` -> ``(M, 3, size, size)``, bilinear with antialiasing."""
    if size is None or tuple(x.shape[-2:]) == (size, size):
        return x
    return F.interpolate(x, size=(size, size), mode="bilinear", antialias=True,
                         align_corners=False)


def count(frames: torch.Tensor) -> int:
    return math.prod(frames.shape[:-3])
