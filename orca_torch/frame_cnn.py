"""A small frame encoder trained on a task's own frames, by a time-contrastive objective.

The paper's Humanoid recipe: an encoder fitted to images of the simulator instead of
frozen ImageNet features. :class:`FrameCNN` is a four-layer CNN on small frames (64-96 px);
:func:`train_frame_encoder` fits it to episodes of frames with no label of any kind (no
state, action, reward or success): a frame's positive is a frame at most ``window`` steps
from it in the same episode, its negatives the other frames of the batch (``"episode"``:
those of its own episode only, single-view TCN style; ``"batch"``: of every episode), with
the InfoNCE loss on unit embeddings and random shifts of a few pixels as augmentation.
:class:`TrainedFrameEncoder` is the result: frames in any layout the package's encoders
take, resized to the training size and normalised as in training, to ``(..., F)`` features;
it records what it was trained on (:attr:`TrainedFrameEncoder.meta`) and saves to a file
that loads without running code (:meth:`~TrainedFrameEncoder.save`, :func:`load_trained_encoder`).

Example:
    >>> import torch
    >>> episodes = [torch.randint(0, 256, (12, 32, 32, 3), dtype=torch.uint8) for _ in range(3)]
    >>> enc = train_frame_encoder(episodes, size=32, steps=2, episodes_per_batch=2,
    ...                           frames_per_episode=4, progress=False)
    >>> enc(episodes[0]).shape
    torch.Size([12, 64])
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from orca_torch.encoders import frame_layout, frames_to_chw
from orca_torch.functional.utils import describe

__all__ = [
    "ENCODER_FORMAT",
    "FrameCNN",
    "TrainedFrameEncoder",
    "frames_digest",
    "load_trained_encoder",
    "train_frame_encoder",
]

#: the format tag of a trained encoder file
ENCODER_FORMAT = "orca_torch.frame_encoder/1"
OBJECTIVES = ("episode", "batch")


class FrameCNN(nn.Module):
    """Four stride-2 convolutions (kernel 3, padding 1) with ReLUs, then a linear map to
    ``features``: ``(M, 3, size, size)`` float to ``(M, features)``. (On a CPU, oneDNN's
    kernel-3 convolutions of 32 channels and more ran 3-5x faster than kernel 4 or 16
    channels at the same size.)

    Args:
        size: the input frames' height and width (a multiple of 16, at least 32).
        channels: the four convolutions' output channels.
        features: the embedding size.
    """

    def __init__(self, size: int = 64, channels: Sequence[int] = (32, 32, 64, 64),
                 features: int = 64) -> None:
        super().__init__()
        if isinstance(size, bool) or not isinstance(size, int) or size < 32 or size % 16:
            raise ValueError(f"size must be an int >= 32 and a multiple of 16, got {size!r}.")
        channels = [int(c) for c in channels]
        if len(channels) != 4 or min(channels) < 1:
            raise ValueError(f"channels must be four ints >= 1, got {channels!r}.")
        if isinstance(features, bool) or not isinstance(features, int) or features < 1:
            raise ValueError(f"features must be an int >= 1, got {features!r}.")
        layers: list[nn.Module] = []
        prev = 3
        for c in channels:
            layers += [nn.Conv2d(prev, c, kernel_size=3, stride=2, padding=1), nn.ReLU()]
            prev = c
        self.convs = nn.Sequential(*layers)
        self.head = nn.Linear(prev * (size // 16) ** 2, features)
        self.size, self.channels, self.features = size, tuple(channels), features

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.convs(x).flatten(1))

    def arch(self) -> dict[str, Any]:
        """The architecture as JSON-able values (what :class:`FrameCNN` is built from)."""
        return {"name": "FrameCNN", "size": self.size, "channels": list(self.channels),
                "kernel": 3, "features": self.features}


class TrainedFrameEncoder(nn.Module):
    """Frames to features with a :class:`FrameCNN` and the normalisation it was trained with.

    Frames are ``(..., H, W, 3)`` uint8, or ``(..., 3, H, W)`` uint8 / float in ``[0, 1]``
    (as :func:`~orca_torch.encoders.frames_to_chw` reads them); they are resized to the
    CNN's size (bilinear, antialiased, as the envs and the ResNet encoder resize) and
    normalised by the training frames' per-channel mean and std. Frozen: it runs without
    gradients and in eval mode unless ``trainable``.

    Args:
        cnn: the network.
        mean, std: ``(3,)`` per-channel statistics of the training frames (in ``[0, 1]``).
        meta: what it was trained on and how (JSON-able; see :func:`train_frame_encoder`).
        batch_size: frames per forward pass.
        trainable: let gradients reach the CNN.
    """

    def __init__(self, cnn: FrameCNN, mean: Tensor, std: Tensor, meta: dict[str, Any],
                 *, batch_size: int = 256, trainable: bool = False) -> None:
        super().__init__()
        self.cnn = cnn
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).view(1, 3, 1, 1))
        self.meta = dict(meta)
        self.batch_size = int(batch_size)
        self.trainable = bool(trainable)
        if not self.trainable:
            self.cnn.requires_grad_(False)
            self.cnn.eval()

    @property
    def size(self) -> int:
        """The frame size the CNN takes."""
        return self.cnn.size

    def train(self, mode: bool = True) -> TrainedFrameEncoder:
        super().train(mode)
        if not self.trainable:
            self.cnn.eval()
        return self

    def prepare(self, x: Tensor) -> Tensor:
        """``(M, 3, H, W)`` float in [0, 1] -> the CNN's normalised input."""
        if tuple(x.shape[-2:]) != (self.size, self.size):
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear",
                              align_corners=False, antialias=True)
        return (x - self.mean) / self.std

    def forward(self, frames: Tensor) -> Tensor:
        """Encodes frames ``(..., H, W, 3)`` or ``(..., 3, H, W)`` into ``(..., F)``."""
        frame_layout(frames)  # (an error names the frames given, not a batch of them)
        lead = frames.shape[:-3]
        flat = frames.reshape(-1, *frames.shape[-3:])
        if flat.shape[0] == 0:
            raise ValueError(f"no frames to encode ({describe(frames)}).")
        device = self.mean.device
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.trainable):
            parts = [self.cnn(self.prepare(frames_to_chw(flat[i : i + self.batch_size]
                                                         .to(device))))
                     for i in range(0, flat.shape[0], self.batch_size)]
        out = torch.cat(parts) if len(parts) > 1 else parts[0]
        return out.reshape(*lead, out.shape[-1])

    def save(self, path: str | os.PathLike) -> Path:
        """Writes the encoder (architecture, weights, statistics and :attr:`meta`) to
        ``path``, atomically; :func:`load_trained_encoder` reads it back with
        ``weights_only=True``."""
        from orca_torch.fileio import atomic_save

        path = Path(path)
        atomic_save({"format": ENCODER_FORMAT, "arch": self.cnn.arch(), "meta": self.meta,
                     "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()}},
                    path, then="save it again")
        return path

    def extra_repr(self) -> str:
        m = self.meta
        return (f"size={self.size}, features={self.cnn.features}, task={m.get('task')!r}, "
                f"objective={m.get('train', {}).get('objective')!r}")


def is_trained_encoder_file(payload: object) -> bool:
    """Whether a loaded torch file's content is a trained encoder's."""
    return isinstance(payload, dict) and payload.get("format") == ENCODER_FORMAT


def load_trained_encoder(path: str | os.PathLike, *, payload: dict | None = None
                         ) -> TrainedFrameEncoder:
    """The :class:`TrainedFrameEncoder` saved in ``path`` (loaded with ``weights_only=True``;
    ``payload``: the file's content when already read). A file of another kind, another
    version or a damaged one is a ``ValueError`` that names it."""
    from orca_torch.fileio import load_torch_file

    path = Path(path)
    fix = "Train it again (orca-torch encoder train)."
    if payload is None:
        payload = load_torch_file(path, "encoder file", fix)
    if not is_trained_encoder_file(payload):
        raise ValueError(f"{path} is not a trained frame encoder (no format "
                         f"{ENCODER_FORMAT!r}). {fix}")
    arch, meta, state = payload.get("arch"), payload.get("meta"), payload.get("state_dict")
    if not (isinstance(arch, dict) and arch.get("name") == "FrameCNN"
            and isinstance(meta, dict) and isinstance(state, dict)):
        raise ValueError(f"the encoder file {path} lacks its architecture, metadata or "
                         f"weights (a damaged or foreign file). {fix}")
    try:
        cnn = FrameCNN(int(arch["size"]), arch["channels"], int(arch["features"]))
        enc = TrainedFrameEncoder(cnn, torch.zeros(3), torch.ones(3), meta)
        enc.load_state_dict(state, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"the encoder file {path} does not fit its architecture "
                         f"({type(err).__name__}: {err}). {fix}") from None
    bad = [k for k, v in enc.state_dict().items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"the encoder file {path} holds non-finite weights ({bad[0]}). {fix}")
    return enc


def frames_digest(episodes: Sequence[Tensor]) -> str:
    """The SHA-256 of training episodes (their shapes and bytes, in order)."""
    h = hashlib.sha256()
    for ep in episodes:
        ep = torch.as_tensor(ep)
        h.update(repr((tuple(ep.shape), str(ep.dtype))).encode())
        h.update(ep.contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def _check_episodes(episodes: Sequence[Tensor], size: int) -> list[Tensor]:
    if isinstance(episodes, Tensor) or not len(episodes):
        raise ValueError("episodes must be a non-empty list of (T, H, W, 3) uint8 frames, got "
                         f"{type(episodes).__name__}.")
    out = []
    for i, ep in enumerate(episodes):
        if not isinstance(ep, Tensor) or ep.dtype != torch.uint8 or ep.dim() != 4 or (
                ep.shape[-1] != 3) or ep.shape[0] < 2:
            got = describe(ep) if isinstance(ep, Tensor) else type(ep).__name__
            raise ValueError(f"episode {i} must be (T, H, W, 3) uint8 frames with T >= 2, "
                             f"got {got}.")
        if tuple(ep.shape[1:3]) != (size, size):
            raise ValueError(f"episode {i} has {tuple(ep.shape[1:3])} frames; the encoder "
                             f"trains on {size}x{size} frames: render or resize them so.")
        out.append(ep)
    return out


def _shift(x: Tensor, pad: int, g: torch.Generator) -> Tensor:
    """Random shifts of up to ``pad`` pixels (replicated borders), one per image."""
    if pad == 0:
        return x
    n, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy = torch.randint(0, 2 * pad + 1, (n,), generator=g)
    dx = torch.randint(0, 2 * pad + 1, (n,), generator=g)
    rows = (dy[:, None] + torch.arange(h))[:, :, None]  # (n, h, 1)
    cols = (dx[:, None] + torch.arange(w))[:, None, :]  # (n, 1, w)
    idx = torch.arange(n)[:, None, None]
    return padded.permute(0, 2, 3, 1)[idx, rows, cols].permute(0, 3, 1, 2).contiguous()


def train_frame_encoder(
    episodes: Sequence[Tensor],
    *,
    size: int = 64,
    objective: str = "episode",
    steps: int = 1500,
    episodes_per_batch: int = 8,
    frames_per_episode: int = 16,
    window: int = 2,
    temperature: float = 0.1,
    shift: int = 4,
    lr: float = 1e-3,
    channels: Sequence[int] = (32, 32, 64, 64),
    features: int = 64,
    seed: int = 0,
    meta: dict[str, Any] | None = None,
    progress: bool = True,
) -> TrainedFrameEncoder:
    """Fits a :class:`FrameCNN` to episodes of frames by time contrast; no labels are used.

    Each step draws ``episodes_per_batch`` episodes and, in each, ``frames_per_episode``
    anchor frames and, for each anchor, a positive at most ``window`` steps away in the same
    episode. Every frame is shifted by up to ``shift`` pixels. The loss is InfoNCE over
    the unit embeddings at ``temperature``: each anchor must pick its positive among the
    positives of its own episode (``objective="episode"``: the single-view time-contrastive
    setting, negatives from the same scene, so that what is learnt is what changes over an
    episode rather than what tells scenes apart) or of the whole batch (``"batch"``).

    Args:
        episodes: ``(T_i, size, size, 3)`` uint8 frames of each episode (T_i >= 2).
        size: the frame size (the CNN's input).
        objective: ``"episode"`` or ``"batch"`` (the negatives, above).
        steps, episodes_per_batch, frames_per_episode, window, temperature, shift, lr: the
            optimisation (Adam).
        channels, features: the :class:`FrameCNN`.
        seed: seeds the initialisation and every draw (the result is deterministic on one
            machine and thread count).
        meta: what to record beside the training facts (task, camera, render settings...).
        progress: a progress bar.

    Returns:
        The :class:`TrainedFrameEncoder`, frozen; its ``meta["train"]`` holds the settings,
        the first and last losses and the seconds taken, ``meta["data"]`` the episodes'
        count, frame count and :func:`frames_digest`.
    """
    from tqdm.auto import tqdm

    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}.")
    for name, value, least in (("steps", steps, 1), ("episodes_per_batch", episodes_per_batch, 1),
                               ("frames_per_episode", frames_per_episode, 2),
                               ("window", window, 1), ("shift", shift, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an int >= {least}, got {value!r}.")
    if not (math.isfinite(temperature) and temperature > 0 and math.isfinite(lr) and lr > 0):
        raise ValueError(f"temperature and lr must be finite and > 0, got {temperature!r}, "
                         f"{lr!r}.")
    episodes = _check_episodes(episodes, size)
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    cnn = FrameCNN(size, channels, features)
    frames = torch.cat([e.reshape(-1, 3) for e in episodes]).float() / 255.0
    mean, std = frames.mean(0), frames.std(0).clamp(min=1e-3)
    enc = TrainedFrameEncoder(cnn, mean, std, {}, trainable=True)
    opt = torch.optim.Adam(cnn.parameters(), lr=lr)
    lengths = torch.tensor([e.shape[0] for e in episodes])
    E, K = min(episodes_per_batch, len(episodes)), frames_per_episode
    losses = []
    t0 = time.perf_counter()
    bar = tqdm(range(steps), desc="encoder", disable=not progress, leave=False)
    for _ in bar:
        picks = torch.randperm(len(episodes), generator=g)[:E]
        anchors, positives = [], []
        for e in picks.tolist():
            n = int(lengths[e])
            # one anchor in each of K equal strata of the episode (spread, so that the
            # other anchors' positives are mostly far in time)
            t = ((torch.arange(K) + torch.rand(K, generator=g)) * (n / K)).long().clamp(max=n - 1)
            d = torch.randint(1, window + 1, (K,), generator=g)
            sign = torch.where(torch.rand(K, generator=g) < 0.5, -1, 1)
            p = t + sign * d
            p = torch.where((p < 0) | (p >= n), t - sign * d, p).clamp(0, n - 1)
            anchors.append(episodes[e][t])
            positives.append(episodes[e][p])
        x = torch.cat(anchors + positives).permute(0, 3, 1, 2).float().div_(255.0)
        z = F.normalize(cnn(enc.prepare(_shift(x, shift, g))), dim=1)
        za, zp = z[: E * K], z[E * K :]
        logits = za @ zp.T / temperature  # (E*K, E*K)
        if objective == "episode":  # only the positives of the anchor's own episode
            block = torch.arange(E).repeat_interleave(K)
            logits = logits.masked_fill(block[:, None] != block[None, :], -math.inf)
        labels = torch.arange(E * K)
        loss = 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if progress and len(losses) % 25 == 0:
            bar.set_postfix(loss=f"{sum(losses[-25:]) / 25:.3f}")
    bar.close()
    first = sum(losses[:25]) / len(losses[:25])
    last = sum(losses[-25:]) / len(losses[-25:])
    info = {
        **(meta or {}),
        "arch": cnn.arch(),
        "train": {"objective": objective, "steps": steps, "episodes_per_batch": E,
                  "frames_per_episode": K, "window": window, "temperature": temperature,
                  "shift": shift, "lr": lr, "seed": seed, "loss_first": round(first, 4),
                  "loss_last": round(last, 4),
                  "seconds": round(time.perf_counter() - t0, 1),
                  "threads": torch.get_num_threads()},
        "data": {**(meta or {}).get("data", {}), "episodes": len(episodes),
                 "frames": int(lengths.sum()), "sha256": frames_digest(episodes)},
    }
    out = TrainedFrameEncoder(cnn, mean, std, info)
    return out
