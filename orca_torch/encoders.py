"""Frame encoders: map learner and demo frames to the features the cost is computed on.

Every encoder maps frames independently: ``(M, *frame_shape) -> (M, F)`` (any leading dims
work for the encoders here). :class:`~orca_torch.SequenceReward` calls it once on the demos
and on every batch of learner frames, so any ``nn.Module`` with that contract can be used
(e.g. an ``nn.Linear`` on states, or a pretrained vision model).

* :class:`StateEncoder` selects state dims and optionally centres and scales them (identity
  by default).
* :class:`ResNetEncoder` is the paper's encoder: an ImageNet ResNet50 cut after ``layer4``,
  its ``2048 x 7 x 7`` spatial features flattened (or average-pooled to 2048), on frames
  resized to 224x224 and ImageNet-normalised. It needs torchvision (an optional extra).

Frames may be ``uint8`` channels-last ``(..., H, W, C)`` (what TorchRL's pixel envs give),
``uint8`` channels-first or float channels-first ``(..., C, H, W)`` in ``[0, 1]``; with
stacked frames (``C = 3k``, e.g. from ``CatFrames``) the encoder sees the last frame, as the
reference does.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from orca_torch.functional.utils import describe

__all__ = ["StateEncoder", "ResNetEncoder", "frames_to_chw"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_MAX_STACK = 16  # at most this many stacked RGB frames are recognised along a channel dim


# ------------------------------------------------------------------------------- pixels
def _is_channel_dim(size: int) -> bool:
    return size % 3 == 0 and 3 <= size <= 3 * _MAX_STACK


def frames_to_chw(frames: Tensor, *, last_frame: bool = True) -> Tensor:
    """Frames of any supported layout as float ``(M, 3, H, W)`` in ``[0, 1]``.

    Args:
        frames: ``(..., H, W, C)`` uint8 (channels last), ``(..., C, H, W)`` uint8 or
            floating point in ``[0, 1]`` (channels first), with ``C = 3`` or ``3k`` for
            ``k`` stacked RGB frames. A uint8 tensor whose last dim looks like channels is
            read as channels last; a float tensor as channels first.
        last_frame: with stacked frames keep the last one (the reference's choice); with
            ``False`` stacked input is an error.

    Returns:
        ``(M, 3, H, W)`` float32, ``M`` the product of the leading dims.

    Raises:
        TypeError: a dtype other than uint8 or floating point.
        ValueError: fewer than 3 dims, or no dim of 3k channels where one is expected.

    Example:
        >>> frames_to_chw(torch.zeros(2, 5, 8, 8, 3, dtype=torch.uint8)).shape
        torch.Size([10, 3, 8, 8])
    """
    if not isinstance(frames, Tensor):
        raise TypeError(f"frames must be a torch.Tensor, got {type(frames).__name__}.")
    if frames.dtype != torch.uint8 and not frames.dtype.is_floating_point:
        raise TypeError(
            f"pixel dtype not understood: frames must be uint8 (0..255) or floating point "
            f"(0..1), got {describe(frames)}. Convert them, e.g. frames.to(torch.uint8)."
        )
    if frames.dim() < 3:
        raise ValueError(
            f"pixel layout not understood: frames need at least 3 dims, (H, W, C) or "
            f"(C, H, W), got {describe(frames)}."
        )
    last_ok, first_ok = _is_channel_dim(frames.shape[-1]), _is_channel_dim(frames.shape[-3])
    if frames.dtype == torch.uint8:
        channels_last = last_ok or not first_ok
    else:
        channels_last = last_ok and not first_ok
    if not (last_ok if channels_last else first_ok):
        raise ValueError(
            f"pixel layout not understood: expected (..., H, W, C) uint8 or (..., C, H, W) "
            f"with C = 3 (RGB) or a multiple of 3 (stacked RGB frames), got "
            f"{describe(frames)}."
        )
    x = frames.movedim(-1, -3) if channels_last else frames
    C = x.shape[-3]
    if C > 3:
        if not last_frame:
            raise ValueError(f"frames hold {C // 3} stacked RGB frames; expected one.")
        x = x[..., C - 3 :, :, :]
    x = x.reshape(-1, *x.shape[-3:])
    if frames.dtype == torch.uint8:
        return x.float().div_(255.0)
    return x.float()


# ------------------------------------------------------------------------------- states
class StateEncoder(nn.Module):
    """Selects state dims and optionally centres and scales them; identity by default.

    ``features = (state[..., dims] - center) / scale``.

    Args:
        dims: indices (or a slice) of the state dims to keep; None keeps all.
        center: subtracted after selection (a number or a ``(F,)`` tensor); None: 0.
        scale: divides after centring (a number or ``(F,)``); None: 1.

    Example:
        >>> enc = StateEncoder(dims=[0, 2], scale=2.0)
        >>> enc(torch.tensor([[2.0, 5.0, 4.0]]))
        tensor([[1., 2.]])
    """

    def __init__(
        self,
        dims: Sequence[int] | slice | Tensor | None = None,
        *,
        center: float | Tensor | None = None,
        scale: float | Tensor | None = None,
    ) -> None:
        super().__init__()
        self._slice = dims if isinstance(dims, slice) else None
        if dims is None or isinstance(dims, slice):
            self.register_buffer("dims", None)
        else:
            idx = torch.as_tensor(dims, dtype=torch.long).reshape(-1)
            if idx.numel() == 0:
                raise ValueError("dims must select at least one state dim, got none.")
            self.register_buffer("dims", idx)
        self.register_buffer("center", None if center is None else torch.as_tensor(center).float())
        if scale is not None:
            scale_t = torch.as_tensor(scale).float()
            if not bool(torch.isfinite(scale_t).all()) or bool((scale_t <= 0).any()):
                raise ValueError(f"scale must be finite and > 0, got {scale!r}.")
        else:
            scale_t = None
        self.register_buffer("scale", scale_t)

    @classmethod
    def from_demos(
        cls,
        demos: Tensor | Sequence[Tensor],
        *,
        dims: Sequence[int] | slice | None = None,
        normalize: str = "global",
    ) -> StateEncoder:
        """An encoder normalised by the demos' statistics.

        Args:
            demos: one ``(N, S)`` demo or a list of them.
            dims: state dims to keep.
            normalize: ``"global"`` centres on the demo mean and divides by one number, the
                demos' overall spread (the RMS distance to the mean; robust when some dim
                barely moves); ``"per_dim"`` divides each dim by its own std (fragile when a
                dim is nearly constant, see ORCA_SPEC.md).
        """
        if normalize not in ("global", "per_dim"):
            raise ValueError(f"normalize must be 'global' or 'per_dim', got {normalize!r}.")
        demos = [demos] if isinstance(demos, Tensor) else list(demos)
        sel = cls(dims)
        x = torch.cat([sel(torch.as_tensor(d).float()) for d in demos], dim=0)  # (sum N, F)
        center = x.mean(0)
        if normalize == "global":
            scale = (x - center).square().sum(-1).mean().sqrt().clamp(min=1e-8)
        else:
            scale = x.std(0, unbiased=False).clamp(min=1e-8)
        return cls(dims, center=center, scale=scale)

    def forward(self, states: Tensor) -> Tensor:
        if not isinstance(states, Tensor):
            raise TypeError(f"states must be a torch.Tensor, got {type(states).__name__}.")
        x = states if states.dtype.is_floating_point else states.float()
        if self._slice is not None:
            x = x[..., self._slice]
        elif self.dims is not None:
            if x.shape[-1] <= int(self.dims.max()):
                raise ValueError(
                    f"StateEncoder selects dim {int(self.dims.max())} but the states have "
                    f"only {x.shape[-1]} ({describe(states)})."
                )
            x = x.index_select(-1, self.dims)
        if self.center is not None:
            x = x - self.center.to(x.dtype)
        if self.scale is not None:
            x = x / self.scale.to(x.dtype)
        return x


# ------------------------------------------------------------------------------- ResNet
def _import_torchvision():
    try:
        import torchvision  # noqa: F401
        from torchvision.models import ResNet50_Weights, resnet50
    except Exception as err:  # ImportError, or a RuntimeError from a mismatched build
        raise ImportError(
            "ResNetEncoder needs torchvision, which could not be imported "
            f"({type(err).__name__}: {err}). Install the build matching your torch, e.g. "
            "`pip install 'orca_torch[vision]'` or `pip install torchvision` (see "
            "https://pytorch.org/get-started/locally/), or pass your own module as "
            "ResNetEncoder(backbone=...)."
        ) from err
    return resnet50, ResNet50_Weights


def _trunk(model: nn.Module) -> nn.Sequential:
    """A torchvision ResNet cut after ``layer4`` (no average pool, no fc)."""
    return nn.Sequential(
        model.conv1,
        model.bn1,
        model.relu,
        model.maxpool,
        model.layer1,
        model.layer2,
        model.layer3,
        model.layer4,
    )


class ResNetEncoder(nn.Module):
    """The paper's frame encoder: ImageNet ResNet50 features after ``layer4``.

    Frames are converted to float RGB (the last of stacked frames), resized to
    ``size x size`` (bilinear, antialiased) and normalised with the ImageNet mean and std,
    then encoded in chunks of ``chunk_size`` frames to bound memory. The output is the
    flattened ``2048 x 7 x 7`` spatial map (100352 features, as the reference) or, with
    ``pool=True``, its spatial mean (2048).

    Args:
        weights: ``"DEFAULT"`` (or any ``torchvision.models.ResNet50_Weights`` member name,
            downloaded by torchvision on first use), a path to a local ``state_dict`` file
            (a full ResNet50's, its ``fc.*`` entries ignored, or this encoder's own), or
            None for random weights.
        pool: average-pool the spatial map instead of flattening it.
        size: the resize target (224 as in the paper); None keeps the input size.
        normalize: apply the ImageNet normalisation.
        chunk_size: frames per forward pass of the backbone.
        trainable: False (default) keeps the backbone in eval mode and runs it without
            gradients; True lets gradients reach it (e.g. to fine-tune with smooth ORCA)
            and lets ``.train()`` switch its batch norms.
        backbone: a module mapping ``(M, 3, size, size)`` to ``(M, C, h, w)`` used instead
            of torchvision's ResNet50 (no torchvision needed).

    Example:
        >>> enc = ResNetEncoder(backbone=torch.nn.Conv2d(3, 4, 32, stride=32), size=64)
        >>> enc(torch.zeros(2, 3, 48, 48, 3, dtype=torch.uint8)).shape
        torch.Size([2, 3, 16])
    """

    def __init__(
        self,
        weights: str | os.PathLike | None = "DEFAULT",
        *,
        pool: bool = False,
        size: int | None = 224,
        normalize: bool = True,
        chunk_size: int = 32,
        trainable: bool = False,
        backbone: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if backbone is None:
            resnet50, weights_enum = _import_torchvision()
            if weights is not None and not Path(weights).is_file():
                name = str(weights)
                if name not in weights_enum.__members__:
                    raise ValueError(
                        f"weights must be None, a local file or one of "
                        f"{list(weights_enum.__members__)}, got {name!r} (no such file)."
                    )
                model = resnet50(weights=weights_enum[name])
            else:
                model = resnet50(weights=None)
            backbone = _trunk(model)
            if weights is not None and Path(weights).is_file():
                self._load_local(backbone, Path(weights))
        elif weights not in (None, "DEFAULT") and Path(weights).is_file():
            self._load_local(backbone, Path(weights))
        self.backbone = backbone
        self.pool = bool(pool)
        self.size = size
        self.normalize = bool(normalize)
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
        self.chunk_size = int(chunk_size)
        self.trainable = bool(trainable)
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if not self.trainable:
            self.backbone.requires_grad_(False)
            self.backbone.eval()

    @staticmethod
    def _load_local(backbone: nn.Module, path: Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if (
            isinstance(state, dict)
            and "state_dict" in state
            and isinstance(state["state_dict"], dict)
        ):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise ValueError(f"{path} does not hold a state_dict (got {type(state).__name__}).")
        if isinstance(backbone, nn.Sequential) and any(k.startswith("conv1.") for k in state):
            # a full torchvision ResNet50 state_dict: rename to the trunk's indices
            names = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"]
            rename = {n: str(i) for i, n in enumerate(names)}
            state = {
                rename[k.split(".", 1)[0]] + "." + k.split(".", 1)[1]: v
                for k, v in state.items()
                if k.split(".", 1)[0] in rename
            }
        elif any(k.startswith("backbone.") for k in state):
            state = {
                k[len("backbone.") :]: v for k, v in state.items() if k.startswith("backbone.")
            }
        missing, unexpected = backbone.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"weights file {path} does not match the backbone: missing {missing[:5]}, "
                f"unexpected {unexpected[:5]} (first 5 of each shown)."
            )

    def train(self, mode: bool = True) -> ResNetEncoder:
        super().train(mode)
        if not self.trainable:
            self.backbone.eval()  # frozen batch norms: keep ImageNet statistics
        return self

    def _encode(self, x: Tensor) -> Tensor:
        if self.size is not None and tuple(x.shape[-2:]) != (self.size, self.size):
            x = F.interpolate(
                x, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True
            )
        if self.normalize:
            x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        h = self.backbone(x)
        return h.mean(dim=(-2, -1)) if self.pool else h.flatten(1)

    def forward(self, frames: Tensor) -> Tensor:
        """Encodes frames ``(..., H, W, C)`` or ``(..., C, H, W)`` into ``(..., F)``."""
        lead_dims = frames.dim() - 3
        lead = frames.shape[:lead_dims]
        param = next(self.backbone.parameters(), None)
        device = param.device if param is not None else frames.device
        x = frames_to_chw(frames).to(device)
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.trainable):
            parts = [
                self._encode(x[i : i + self.chunk_size])
                for i in range(0, x.shape[0], self.chunk_size)
            ]
        if not parts:
            raise ValueError(f"no frames to encode ({describe(frames)}).")
        out = torch.cat(parts, 0) if len(parts) > 1 else parts[0]
        return out.reshape(*lead, out.shape[-1])
