"""One loader for every frame encoder a run can be given (``--encoder``): a name, a URL, or
a file of any of the kinds below. It stands above :mod:`orca_torch.encoders` and
:mod:`orca_torch.frame_cnn`, which it builds from.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import Tensor, nn

from orca_torch.encoders import ResNetEncoder, ScriptedEncoder

__all__ = ["ENCODER_NAMES", "is_torchscript_file", "load_encoder"]


#: the encoders by name: torchvision's ImageNet ResNet-50 weights (downloaded once into
#: torch's hub cache, their hash checked), or random weights (tests: not the paper's)
ENCODER_NAMES = ("resnet50", "resnet50:IMAGENET1K_V1", "resnet50:IMAGENET1K_V2",
                 "resnet50:random")


def is_torchscript_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a TorchScript archive (``torch.jit.save``)."""
    import zipfile

    if not zipfile.is_zipfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError):
        return False
    return any(n.endswith("/constants.pkl") or "/code/" in n for n in names)


def _weights_from_url(url: str) -> Path:
    """A weights file fetched by ``torch.hub`` into its cache (``check_hash``: a file name
    ``NAME-<sha256 prefix>.EXT`` is checked against its bytes), its cached path."""
    from urllib.parse import urlparse

    name = Path(urlparse(url).path).name
    if not name:
        raise ValueError(f"--encoder {url}: the URL names no file.")
    try:
        torch.hub.load_state_dict_from_url(url, map_location="cpu", check_hash=True,
                                           weights_only=True, progress=False)
    except Exception as err:  # offline, refused, a bad hash, not a weights file
        raise OSError(f"--encoder {url}: could not fetch it into torch's hub cache "
                      f"({type(err).__name__}: {' '.join(str(err).split())[:200]}). Download "
                      f"the file where you can and pass its path.") from None
    return Path(torch.hub.get_dir()) / "checkpoints" / name


def load_encoder(spec: str | os.PathLike, *, size: int | None = None) -> nn.Module:
    """The frame encoder ``spec`` names, through one loader: what ``--encoder`` takes.

    Args:
        spec: one of :data:`ENCODER_NAMES` (``"resnet50"``: ImageNet IMAGENET1K_V2 weights
            from torch's hub cache, downloaded there once with their hash checked;
            ``"resnet50:random"``: random weights, with a warning), an ``http(s)://`` or
            ``file://`` URL of torchvision-format ResNet-50 weights (fetched by
            ``torch.hub.load_state_dict_from_url`` with ``check_hash``), or a file: an
            encoder trained by ``orca-torch encoder train``
            (:class:`~orca_torch.frame_cnn.TrainedFrameEncoder`), a torchvision ResNet-50
            ``state_dict`` (:class:`ResNetEncoder`), or a TorchScript module
            (:class:`ScriptedEncoder`: ``(M, 3, H, W)`` float frames in [0, 1] in,
            ``(M, F)`` out).
        size: the frame size of the ResNet-50 and TorchScript encoders (None: 224 for the
            ResNet, as they come for TorchScript); a trained encoder has its own.

    Returns:
        An ``nn.Module`` mapping frames ``(..., H, W, 3)`` to ``(..., F)``, frozen. Its
        ``encoder_source`` attribute records what it is (``kind``, and for files the
        ``path`` and ``sha256``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: a name that is none of these, or a file of another kind (named, with
            what it holds).
    """
    import hashlib

    text = os.fspath(spec)
    kind, path, module = None, None, None
    if text in ENCODER_NAMES:
        weights = {"resnet50": "DEFAULT", "resnet50:random": None}.get(
            text, text.split(":", 1)[-1])
        module = ResNetEncoder(weights=weights, size=size or 224)
        kind = "resnet50-random" if weights is None else "resnet50-imagenet"
        path = None if module.weights is None else Path(module.weights)
    elif text.startswith(("http://", "https://", "file://")):
        path = _weights_from_url(text)
        module, kind = ResNetEncoder(weights=path, size=size or 224), "resnet50-file"
    else:
        path = Path(text)
        if not path.is_file():
            raise FileNotFoundError(
                f"--encoder {text!r}: no such file, and not one of {list(ENCODER_NAMES)} or a "
                f"URL. Give a trained encoder (orca-torch encoder train), a torchvision "
                f"resnet50 weights file, or a TorchScript module.")
        if is_torchscript_file(path):
            try:
                scripted = torch.jit.load(str(path), map_location="cpu")
            except Exception as err:
                raise ValueError(f"--encoder {path}: a TorchScript archive that does not load "
                                 f"({type(err).__name__}: {err}).") from None
            module, kind = ScriptedEncoder(scripted, size=size, source=str(path)), "torchscript"
        else:
            from orca_torch.fileio import load_torch_file
            from orca_torch.frame_cnn import is_trained_encoder_file, load_trained_encoder

            fix = ("Give a trained encoder (orca-torch encoder train), a torchvision resnet50 "
                   "weights file, or a TorchScript module (torch.jit.save).")
            payload = load_torch_file(path, "encoder file", fix)
            if is_trained_encoder_file(payload):
                module, kind = load_trained_encoder(path, payload=payload), "trained"
            elif isinstance(payload, dict) and payload and all(
                    isinstance(v, Tensor) for v in payload.values()):
                module, kind = ResNetEncoder(weights=path, size=size or 224), "resnet50-file"
            else:
                raise ValueError(f"--encoder {path} holds a {type(payload).__name__}, not an "
                                 f"encoder. {fix}")
    source = {"kind": kind, "spec": text}
    if path is not None:
        source["path"] = str(Path(path).resolve())
        with open(path, "rb") as f:
            source["sha256"] = hashlib.file_digest(f, "sha256").hexdigest()
    module.encoder_source = source
    return module
