"""Frame encoders: map learner and demo frames to the features the cost is computed on.

Every encoder maps frames independently: ``(M, *frame_shape) -> (M, F)`` (any leading dims
work for the encoders here). :class:`~orca_torch.SequenceReward` calls it once on the demos
and on every batch of learner frames, so any ``nn.Module`` with that contract can be used
(e.g. an ``nn.Linear`` on states, or a pretrained vision model).

* :class:`StateEncoder` selects state dims and optionally centres and scales them (identity
  by default).
* :class:`ResNetEncoder` is the paper's encoder: an ImageNet ResNet50 cut after ``layer4``,
  its ``2048 x 7 x 7`` spatial features flattened (or average-pooled to 2048), on frames
  resized to 224x224 and ImageNet-normalised: the package's own ResNet-50
  (:mod:`orca_torch.resnet`) loaded from torchvision's weight files, no torchvision needed.

Frames may be ``uint8`` channels-last ``(..., H, W, C)`` (what TorchRL's pixel envs give),
``uint8`` channels-first or float channels-first ``(..., C, H, W)`` in ``[0, 1]``; with
stacked frames (``C = 3k``, e.g. from ``CatFrames``) the encoder sees the last frame, as the
reference does.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from orca_torch.functional.utils import describe

__all__ = ["ResNetEncoder", "ScriptedEncoder", "StateEncoder", "frame_layout", "frames_to_chw"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_MAX_STACK = 16  # at most this many stacked RGB frames are recognised along a channel dim


# ------------------------------------------------------------------------------- pixels
def _is_channel_dim(size: int) -> bool:
    return size % 3 == 0 and 3 <= size <= 3 * _MAX_STACK


def frame_layout(frames: Tensor) -> str:
    """How :func:`frames_to_chw` reads ``frames``: ``"hwc"`` (channels last) or ``"chw"``;
    frames it cannot read raise the ``TypeError`` / ``ValueError`` it raises, naming their
    shape. The encoders call it on the frames they are given before encoding them in
    batches, so that an error names the frames a user passed."""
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
    return "hwc" if channels_last else "chw"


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
    channels_last = frame_layout(frames) == "hwc"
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
            stop = self._slice.stop
            if stop is not None and stop > 0 and x.shape[-1] < stop:
                raise ValueError(
                    f"StateEncoder(slice({self._slice.start}, {stop})) keeps entries up to {stop} "
                    f"but the states have only {x.shape[-1]} ({describe(states)})."
                )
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
# the indices of the nn.Sequential trunk earlier versions of ResNetEncoder kept as backbone
_OLD_TRUNK = {"0": "conv1", "1": "bn1", "4": "layer1", "5": "layer2", "6": "layer3", "7": "layer4"}


def _imagenet_file(name: str) -> Path:
    """torchvision's ImageNet ResNet-50 checkpoint ``name`` in torch's hub cache, downloaded
    there (its sha256 checked) when it is not there yet."""
    from orca_torch.resnet import IMAGENET_WEIGHTS

    url = IMAGENET_WEIGHTS[name]
    file_name = url.rsplit("/", 1)[1]
    path = Path(torch.hub.get_dir()) / "checkpoints" / file_name
    if path.is_file():
        return path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        hash_prefix = file_name.rsplit("-", 1)[1].split(".", 1)[0]
        torch.hub.download_url_to_file(url, str(path), hash_prefix=hash_prefix)
    except Exception as err:  # offline, refused, or a bad download (nothing is left behind)
        raise OSError(
            f"ResNetEncoder(weights={name!r}) needs torchvision's ImageNet ResNet-50 weights "
            f"{file_name}, which are not in torch's cache ({path.parent}) and could not be "
            f"downloaded from {url} ({type(err).__name__}: {err}). Download that file where "
            f"you can and pass weights=PATH (or copy it to {path}); weights=None gives random "
            f"weights (rewards that are not the paper's)."
        ) from None
    return path


def _backbone_state(state: dict[str, Tensor], backbone: nn.Module) -> dict[str, Tensor]:
    """A weights file's entries under the backbone's names: an encoder's own state_dict
    (``backbone.*``) and an earlier version's trunk (``0.*``, ``4.*``, ...) are renamed."""
    from orca_torch.resnet import ResNet50

    if any(k.startswith("backbone.") for k in state):
        state = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
    if isinstance(backbone, ResNet50) and all(k.split(".", 1)[0] in _OLD_TRUNK for k in state):
        state = {_OLD_TRUNK[k.split(".", 1)[0]] + "." + k.split(".", 1)[1]: v
                 for k, v in state.items()}
    return state


class ResNetEncoder(nn.Module):
    """The paper's frame encoder: ImageNet ResNet-50 features after ``layer4``.

    The network is the package's own :class:`~orca_torch.resnet.ResNet50` (torchvision's
    architecture and parameter names; torchvision is not needed), loaded from torchvision's
    weight files. Frames are converted to float RGB (the last of stacked frames), resized to
    ``size x size`` (bilinear, antialiased) and normalised with the ImageNet mean and std,
    then encoded ``batch_size`` frames at a time (each batch moved to the module's device
    as it is). The output is the flattened ``2048 x 7 x 7`` layer-4 map of a 224x224 frame
    (100352 features, as the reference) or, with ``pool=True``, its spatial mean (2048).

    Args:
        weights: a local weights file: a torchvision ``resnet50`` ``state_dict`` such as
            ``resnet50-11ad3fa6.pth`` (the IMAGENET1K_V2 weights; its ``fc.*`` entries are
            not used), or a ``state_dict`` of this encoder; ``"DEFAULT"``, ``"IMAGENET1K_V2"``
            or ``"IMAGENET1K_V1"``: that torchvision checkpoint from torch's hub cache
            (``torch.hub.get_dir()/checkpoints``), downloaded there once if it is missing;
            None: random weights, with a warning (the rewards are then not the paper's). A
            file that does not fit is an error naming it and its first bad key.
        pool: average-pool the spatial map instead of flattening it.
        size: the resize target (224 as in the paper); None keeps the input size.
        normalize: apply the ImageNet normalisation.
        batch_size: frames per forward pass of the backbone (bounds the memory).
        trainable: False (default) keeps the backbone in eval mode and runs it without
            gradients; True lets gradients reach it (e.g. to fine-tune with smooth ORCA)
            and lets ``.train()`` switch its batch norms.
        backbone: a module mapping ``(M, 3, size, size)`` to ``(M, C, h, w)`` used instead
            of the ResNet-50 (``weights`` then names a file of its ``state_dict``, or is
            ignored).
        chunk_size: the former name of ``batch_size`` (deprecated).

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
        batch_size: int = 32,
        trainable: bool = False,
        backbone: nn.Module | None = None,
        chunk_size: int | None = None,
    ) -> None:
        super().__init__()
        from orca_torch.resnet import (
            IMAGENET_WEIGHTS,
            ResNet50,
            load_resnet_weights,
            read_weights_file,
        )

        if chunk_size is not None:
            warnings.warn("ResNetEncoder(chunk_size=) is now batch_size=", DeprecationWarning,
                          stacklevel=2)
            batch_size = chunk_size
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}.")
        if size is not None and (isinstance(size, bool) or not isinstance(size, int)
                                 or size < 1):
            raise ValueError(f"size must be None or an int >= 1, got {size!r}.")
        path = None
        if weights is not None and not isinstance(weights, (str, os.PathLike)):
            raise TypeError(f"weights must be None, a file path or a weights name, got "
                            f"{type(weights).__name__}.")
        if weights is not None and Path(weights).is_file():
            path = Path(weights)
        own = backbone is None
        if own:
            if weights is None:
                warnings.warn(
                    "ResNetEncoder(weights=None): the ResNet-50 has random weights, so its "
                    "features and the rewards computed from them are not the paper's. For "
                    "the paper's encoder pass weights=PATH to torchvision's ImageNet "
                    "resnet50 file (resnet50-11ad3fa6.pth) or weights='DEFAULT'.",
                    UserWarning, stacklevel=2,
                )
            elif path is None:
                name = str(weights)
                if name not in IMAGENET_WEIGHTS:
                    raise ValueError(
                        f"weights must be None, a local file or one of "
                        f"{list(IMAGENET_WEIGHTS)}, got {name!r} (no such file)."
                    )
                path = _imagenet_file(name)
            # no initialisation to overwrite: built on "meta", then given the file's tensors
            with torch.device("meta" if path is not None else "cpu"):
                backbone = ResNet50(num_classes=None)
        elif path is None and weights not in (None, "DEFAULT"):
            raise FileNotFoundError(f"no weights file at {str(weights)!r} for the backbone.")
        if path is not None:
            state = _backbone_state(read_weights_file(path), backbone)
            load_resnet_weights(backbone, path, state=state, assign=own)
        self.backbone = backbone
        self.weights = None if path is None else str(path)
        self.pool = bool(pool)
        self.size = size
        self.normalize = bool(normalize)
        self.batch_size = int(batch_size)
        self.trainable = bool(trainable)
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if not self.trainable:
            for param in self.backbone.parameters():  # (a ScriptModule has no requires_grad_)
                param.requires_grad_(False)
            self.backbone.eval()

    @property
    def chunk_size(self) -> int:
        """The former name of :attr:`batch_size`."""
        return self.batch_size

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
        frame_layout(frames)  # (an error names the frames given, not a batch of them)
        lead = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:])
        if flat.shape[0] == 0:
            raise ValueError(f"no frames to encode ({describe(frames)}).")
        param = next(self.backbone.parameters(), None)
        device = param.device if param is not None else self.mean.device
        dtype = param.dtype if param is not None and param.is_floating_point() else None
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.trainable):
            parts = []
            for i in range(0, flat.shape[0], self.batch_size):
                x = frames_to_chw(flat[i : i + self.batch_size].to(device))
                parts.append(self._encode(x if dtype is None else x.to(dtype)))
        out = torch.cat(parts, 0) if len(parts) > 1 else parts[0]
        return out.reshape(*lead, out.shape[-1])


# ------------------------------------------------------------------------------- TorchScript
class ScriptedEncoder(nn.Module):
    """A user's TorchScript (or any) module as a frame encoder: frames in any layout the
    package reads are converted to float ``(M, 3, H, W)`` in ``[0, 1]`` (the last of stacked
    frames), resized to ``size x size`` when given (bilinear, antialiased), and passed to
    ``module``, which must return ``(M, F)`` (a feature map ``(M, C, h, w)`` is flattened).
    Frozen: it runs without gradients, in eval mode.

    Args:
        module: e.g. ``torch.jit.load("enc.ts")``.
        size: the frame size ``module`` takes (None: as they come).
        batch_size: frames per call.
    """

    def __init__(self, module: nn.Module, *, size: int | None = None, batch_size: int = 64,
                 source: str | None = None) -> None:
        super().__init__()
        self.module = module
        self.size = size
        self.batch_size = int(batch_size)
        self.source = source
        self.module.eval()

    def train(self, mode: bool = True) -> ScriptedEncoder:
        super().train(mode)
        self.module.eval()
        return self

    def forward(self, frames: Tensor) -> Tensor:
        frame_layout(frames)  # (an error names the frames given, not a batch of them)
        lead = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:])
        if flat.shape[0] == 0:
            raise ValueError(f"no frames to encode ({describe(frames)}).")
        param = next(iter(self.module.parameters()), None)
        device = param.device if param is not None else torch.device("cpu")
        parts = []
        with torch.no_grad():
            for i in range(0, flat.shape[0], self.batch_size):
                x = frames_to_chw(flat[i : i + self.batch_size].to(device))
                if self.size is not None and tuple(x.shape[-2:]) != (self.size, self.size):
                    x = F.interpolate(x, size=(self.size, self.size), mode="bilinear",
                                      align_corners=False, antialias=True)
                y = self.module(x)
                if not isinstance(y, Tensor) or y.dim() < 2 or y.shape[0] != x.shape[0]:
                    got = describe(y) if isinstance(y, Tensor) else type(y).__name__
                    raise ValueError(
                        f"the encoder module {self.source or ''} returned {got} for "
                        f"{x.shape[0]} frames; a frame encoder returns (M, F) features (or "
                        f"(M, C, h, w) maps) for (M, 3, H, W) float frames in [0, 1].")
                parts.append(y.flatten(1).float())
        out = torch.cat(parts) if len(parts) > 1 else parts[0]
        return out.reshape(*lead, out.shape[-1])
