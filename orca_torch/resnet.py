"""A ResNet-50 defined here, whose ``state_dict`` is torchvision's, so that its weight files
(e.g. ``resnet50-11ad3fa6.pth``, the IMAGENET1K_V2 weights) load unchanged without
torchvision.

The architecture is the usual ResNet-50 "v1.5" (He et al. 2016, with the stride of each
downsampling bottleneck on its 3x3 convolution): a 7x7/2 convolution, batch norm, ReLU and a
3x3/2 max pool; four stages of 3, 4, 6 and 3 bottleneck blocks (1x1, 3x3, 1x1 convolutions
of widths 64, 128, 256, 512, expanded 4x), the first block of each stage with a 1x1
convolution and batch norm on its shortcut (``downsample``); a global average pool and a
linear classifier (``fc``). Its parameter and buffer names are those of
``torchvision.models.resnet50().state_dict()``: ``conv1.weight``, ``bn1.running_mean``,
``layer1.0.conv1.weight``, ``layer1.0.downsample.0.weight``, ..., ``fc.bias``: 320 tensors.

Example:
    >>> model = ResNet50()
    >>> len(model.state_dict())
    320
    >>> model.features(torch.zeros(1, 3, 64, 64)).shape
    torch.Size([1, 2048, 2, 2])
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from orca_torch.fileio import load_error_cause

__all__ = [
    "Bottleneck",
    "IMAGENET_WEIGHTS",
    "ResNet50",
    "WeightsFileError",
    "load_resnet_weights",
    "read_weights_file",
    "resnet50_state_keys",
]

BLOCKS = (3, 4, 6, 3)
WIDTHS = (64, 128, 256, 512)
EXPANSION = 4

# torchvision's published ImageNet checkpoints of resnet50 (the file name ends with the first
# hex digits of its sha256, which torch.hub checks on download). DEFAULT is IMAGENET1K_V2.
IMAGENET_WEIGHTS = {
    "IMAGENET1K_V1": "https://download.pytorch.org/models/resnet50-0676ba61.pth",
    "IMAGENET1K_V2": "https://download.pytorch.org/models/resnet50-11ad3fa6.pth",
}
IMAGENET_WEIGHTS["DEFAULT"] = IMAGENET_WEIGHTS["IMAGENET1K_V2"]


class WeightsFileError(ValueError):
    """A weights file that cannot be read, or whose tensors do not fit the model."""


class Bottleneck(nn.Module):
    """``x -> relu(bn3(conv3(relu(bn2(conv2(relu(bn1(conv1(x)))))))) + shortcut(x))``.

    ``conv1`` (1x1) reduces to ``width`` channels, ``conv2`` (3x3, ``stride``) keeps them,
    ``conv3`` (1x1) expands to ``4 * width``; the shortcut is the identity, or ``downsample``
    (1x1 convolution with ``stride``, then batch norm) when the shape changes.
    """

    def __init__(self, in_channels: int, width: int, stride: int = 1) -> None:
        super().__init__()
        out_channels = width * EXPANSION
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        h = self.relu(self.bn1(self.conv1(x)))
        h = self.relu(self.bn2(self.conv2(h)))
        h = self.bn3(self.conv3(h))
        return self.relu(h + shortcut)


class ResNet50(nn.Module):
    """ResNet-50 with torchvision's parameter names (see the module docstring).

    Args:
        num_classes: outputs of the ``fc`` classifier (1000 for the ImageNet checkpoints);
            None builds the network without ``avgpool`` and ``fc``: ``forward`` then returns
            the layer-4 map, and loading a full checkpoint skips its ``fc.*`` entries.

    ``forward(x)`` maps ``(M, 3, H, W)`` (ImageNet-normalised) to ``(M, num_classes)``
    logits; :meth:`features` to the ``(M, 2048, ceil(H/32), ceil(W/32))`` layer-4 map.
    The weights are initialised as torchvision does (Kaiming-normal convolutions, unit batch
    norms); load trained ones with ``load_state_dict(torch.load(path))`` or
    :func:`load_resnet_weights` (which names the first bad key of a bad file).
    """

    def __init__(self, num_classes: int | None = 1000) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        channels = 64
        for stage, (blocks, width) in enumerate(zip(BLOCKS, WIDTHS, strict=True)):
            layer = []
            for b in range(blocks):
                stride = 2 if (b == 0 and stage > 0) else 1
                layer.append(Bottleneck(channels, width, stride))
                channels = width * EXPANSION
            self.add_module(f"layer{stage + 1}", nn.Sequential(*layer))
        self.num_classes = num_classes
        if num_classes is not None:
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(channels, num_classes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def features(self, x: Tensor) -> Tensor:
        """The layer-4 map ``(M, 2048, h, w)`` of ``(M, 3, H, W)`` inputs."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer1(x)
        x = self.layer2(x)
        x = self.layer3(x)
        return self.layer4(x)

    def forward(self, x: Tensor) -> Tensor:
        h = self.features(x)
        if self.num_classes is None:
            return h
        return self.fc(torch.flatten(self.avgpool(h), 1))


def resnet50_state_keys(*, head: bool = True) -> list[str]:
    """The names of a ResNet-50 ``state_dict`` in torchvision's order, from the block
    counts alone (320 names; 318 without the ``fc`` head)."""

    def bn(prefix: str) -> list[str]:
        return [f"{prefix}.{k}" for k in
                ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]

    keys = ["conv1.weight", *bn("bn1")]
    for stage, blocks in enumerate(BLOCKS):
        for b in range(blocks):
            p = f"layer{stage + 1}.{b}"
            for i in (1, 2, 3):
                keys += [f"{p}.conv{i}.weight", *bn(f"{p}.bn{i}")]
            if b == 0:
                keys += [f"{p}.downsample.0.weight", *bn(f"{p}.downsample.1")]
    if head:
        keys += ["fc.weight", "fc.bias"]
    return keys


# ------------------------------------------------------------------------------ weight files
def read_weights_file(path: str | os.PathLike) -> dict[str, Tensor]:
    """The ``state_dict`` in a weights file, read without unpickling code.

    Accepts a plain ``state_dict`` (what torchvision publishes), one under ``"state_dict"``
    or ``"model"``, and strips a ``module.`` prefix (``DataParallel``) from every key.

    Raises:
        FileNotFoundError: no such file.
        WeightsFileError: the file is truncated, not a torch file, or holds no
            ``{name: tensor}`` dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no weights file at {str(path)!r}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated, garbage, empty, or pickled code
        raise WeightsFileError(
            f"cannot read the weights file {str(path)!r} ({type(err).__name__}: "
            f"{load_error_cause(err)}): it is truncated, damaged or not a torch file of weights "
            f"(a state_dict), or it holds pickled code, which is never loaded; download it "
            f"again."
        ) from None
    for wrapper in ("state_dict", "model"):
        if isinstance(state, Mapping) and isinstance(state.get(wrapper), Mapping):
            state = state[wrapper]
    if not isinstance(state, Mapping) or not state:
        raise WeightsFileError(
            f"the weights file {str(path)!r} holds no state_dict (got "
            f"{type(state).__name__}{' (empty)' if isinstance(state, Mapping) else ''})."
        )
    bad = next((k for k, v in state.items() if not isinstance(k, str)
                or not isinstance(v, Tensor)), None)
    if bad is not None:
        raise WeightsFileError(
            f"the weights file {str(path)!r} is not a state_dict: entry {bad!r} is a "
            f"{type(state[bad]).__name__}, not a tensor."
        )
    if all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return dict(state)


def load_resnet_weights(
    model: nn.Module,
    path: str | os.PathLike,
    *,
    state: Mapping[str, Tensor] | None = None,
    assign: bool = False,
) -> nn.Module:
    """Loads a weights file into ``model`` after checking every key and shape.

    A model without the ``fc`` head (``ResNet50(num_classes=None)``) ignores the file's
    ``fc.*`` entries; any other missing or unexpected key, a shape that differs, or a
    non-finite value is an error naming the file and the first bad key.

    Args:
        model: a :class:`ResNet50` (or any module: its own ``state_dict`` keys are expected).
        path: the file (named in errors).
        state: the file's ``state_dict`` when already read (default: read ``path``).
        assign: take the file's tensors (cast to the model's dtypes) instead of copying
            them in, e.g. into a model built on the ``meta`` device.

    Returns:
        ``model``, loaded.
    """
    if state is None:
        state = read_weights_file(path)
    where = f"the weights file {str(path)!r}"
    expected = model.state_dict()
    if isinstance(model, ResNet50) and model.num_classes is None:
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            parts.append(f"missing key {missing[0]!r}{more}")
        if unexpected:
            more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
            parts.append(f"unexpected key {unexpected[0]!r}{more}")
        kind = "torchvision's resnet50" if isinstance(model, ResNet50) else "the model"
        raise WeightsFileError(
            f"{where} does not fit {kind}: {', '.join(parts)}; it has {len(state)} tensors, "
            f"the model {len(expected)}. Is it a ResNet-50 state_dict?"
        )
    for key, ref in expected.items():
        value = state[key]
        if tuple(value.shape) != tuple(ref.shape):
            raise WeightsFileError(
                f"{where}: key {key!r} has shape {tuple(value.shape)}, the model expects "
                f"{tuple(ref.shape)}. Is it a ResNet-50 (not ResNet-18/101) state_dict?"
            )
        if ref.is_floating_point() and not value.is_floating_point():
            # (load_state_dict would cast integers silently: weights of whole numbers)
            raise WeightsFileError(
                f"{where}: key {key!r} holds {value.dtype} values where the model's weights "
                f"are {ref.dtype}: not a weights file of trained floats (damaged, or "
                f"written by another program)."
            )
    floats = [k for k in expected if state[k].is_floating_point() and state[k].numel()]
    if floats:  # one sum a tensor, looked at once: non-finite when a value is (or overflows)
        sums = torch.stack([state[k].sum().float() for k in floats])
        if not bool(torch.isfinite(sums).all()):
            bad = next((k for k in floats if not bool(torch.isfinite(state[k]).all())), None)
            if bad is not None:
                raise WeightsFileError(
                    f"{where}: key {bad!r} holds non-finite values (nan or inf); the file is "
                    f"damaged: download it again."
                )
    if assign:
        state = {k: v.to(expected[k].dtype) for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=assign)
    return model
