"""The frozen-backbone interface: one window's 16 images + ego history -> context tokens z [n_tokens, d].

A backbone is a *pure function* of its config: no trainable weights, no state that changes between
calls, eval mode, gradients off. Its ``backbone_id`` (name + a hash of everything that determines
its output, weights included) keys the context cache, so a changed config gets a new cache and an
unchanged one is never recomputed. The trainable context projection belongs to the action expert.

Inputs of :meth:`FrozenBackbone.encode` for B windows:
  images   uint8 [B, 16, H, W, 3] RGB, camera-major: CAMERAS order (cross_left, front_wide,
           cross_right, front_tele), then the window's frame offsets (-0.3, -0.2, -0.1, 0.0 s);
           H x W = ``backbone.input_size`` (:func:`decode_image` decodes and resizes a JPEG to it)
  history  float [B, 16, 3] (x, y, yaw) poses at t0-1.5 .. t0 in the t0 frame
Output: float32 [B, n_tokens, dim].

Two kinds (``online``):
  * cacheable (``online = False``, e.g. the embedded EfficientNet-Lite0): the `embed` stage runs it
    once per window and training/eval read :class:`truckvla.cache.ContextCache`;
  * online (``online = True``): too big to cache (a multi-billion-parameter VLM whose per-window
    context is hundreds of MB). The `embed` stage writes no tensors for it; training and eval wrap
    it in :class:`truckvla.cache.OnlineContext`, which has the same ``get(window_ids)`` and runs the
    backbone per batch on the training device.

Also here: the fixed, documented ego-history map shared by every backbone (:func:`history_tokens`)
and fixed sinusoidal embeddings (:func:`sinusoid`).
"""

from __future__ import annotations

import hashlib
import json
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

import cv2
import numpy as np
import torch
from torch import Tensor

from truckvla.actions import estimate_v0
from truckvla.logs.topics import CAMERAS
from truckvla.timebase import DT, N_HISTORY

N_CAMERAS = len(CAMERAS)
N_FRAMES = 4  # frames per camera per window
N_IMAGES = N_CAMERAS * N_FRAMES
# Fixed scales that bring the raw history numbers to O(1): x (m), y (m), yaw (rad), speed (m/s).
HISTORY_SCALES = (20.0, 2.0, 0.1, 10.0)
HISTORY_FOURIER = "sin/cos(pi * 2^(k/2) * q), k = 0..F-1"

_forward_calls = 0  # encode() calls in this process, every backbone instance together


def forward_calls() -> int:
    """How many times any backbone's ``encode`` ran in this process (tests count cache hits with it)."""
    return _forward_calls


class ImageError(ValueError):
    """An image could not be decoded (the message says which and why)."""


@dataclass(frozen=True)
class TokenSpan:
    """A contiguous run of tokens in z and what it holds."""

    name: str
    start: int
    stop: int
    description: str


def config_hash(config: dict[str, Any], n: int = 10) -> str:
    """Short stable hash of a JSON-able config (sorted keys): the cache key suffix."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


class FrozenBackbone(ABC):
    """Frozen encoder of one window -> context tokens. Subclasses implement ``config`` and ``_encode``."""

    name: ClassVar[str]
    online: ClassVar[bool] = False  # True: too big to cache; runs inside training/eval (OnlineContext)
    packages: ClassVar[tuple[str, ...]] = ()  # the pip distributions that ship its code and weights
    n_tokens: int
    dim: int
    input_size: tuple[int, int]  # (H, W) the images must have
    device: torch.device = torch.device("cpu")  # where encode runs (see `to`)

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """JSON-able description of everything that determines the output (weights digest included)."""

    @abstractmethod
    def layout(self) -> list[TokenSpan]:
        """The token layout of z, in order; the spans tile [0, n_tokens)."""

    @abstractmethod
    def _encode(self, images: Tensor, history: Tensor) -> Tensor:
        """uint8 [B, 16, H, W, 3] and float [B, 16, 3] -> float32 [B, n_tokens, dim]."""

    def to(self, device: torch.device | str) -> FrozenBackbone:
        """Encode on `device`: the inputs move there and the tokens come back to the CPU. The id does not
        change (a GPU's tokens equal the CPU's to float tolerance, below the cache's fp16)."""
        self.device = torch.device(device)  # subclasses also move their network and fixed tensors
        return self

    @property
    def backbone_id(self) -> str:
        return f"{self.name}-{config_hash(self.config())}"

    def encode(self, images: np.ndarray | Tensor, history: np.ndarray | Tensor) -> Tensor:
        """Context tokens of B windows: float32 [B, n_tokens, dim] (see the module docstring)."""
        global _forward_calls
        images = torch.as_tensor(images).to(self.device)
        history = torch.as_tensor(history, dtype=torch.float32).to(self.device)
        h, w = self.input_size
        if images.dtype != torch.uint8 or images.shape[1:] != (N_IMAGES, h, w, 3):
            raise ValueError(f"{self.name}: images must be uint8 [B, {N_IMAGES}, {h}, {w}, 3], "
                             f"got {images.dtype} {tuple(images.shape)}")
        if history.shape != (images.shape[0], N_HISTORY, 3):
            raise ValueError(f"{self.name}: history must be [{images.shape[0]}, {N_HISTORY}, 3], "
                             f"got {tuple(history.shape)}")
        if not torch.isfinite(history).all():
            raise ValueError(f"{self.name}: history poses must be finite")
        _forward_calls += 1
        with torch.inference_mode():
            z = self._encode(images, history)
        assert z.shape == (images.shape[0], self.n_tokens, self.dim) and z.dtype == torch.float32
        return z.cpu()

    def describe(self) -> dict[str, Any]:
        """What the cache records about this backbone (backbone.json)."""
        return {"backbone_id": self.backbone_id, "name": self.name, "online": self.online,
                "n_tokens": self.n_tokens, "dim": self.dim, "input_size": list(self.input_size),
                "config": self.config(), "layout": [s.__dict__ for s in self.layout()]}


def decode_image(data: bytes, size: tuple[int, int]) -> np.ndarray:
    """JPEG (or PNG) bytes -> uint8 RGB [H, W, 3] at ``size`` = (H, W); resized with INTER_AREA if needed.

    Raises ImageError when the bytes do not decode. Images of the logs are BGR-encoded by OpenCV, so
    cv2.imdecode gives BGR, converted here to the RGB the pretrained backbones expect.
    """
    if not data:
        raise ImageError("empty image payload")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError(f"not a decodable image ({len(data)} bytes)")
    h, w = size
    if bgr.shape[:2] != (h, w):
        bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def sinusoid(positions: Tensor, dim: int, base: float = 100.0) -> Tensor:
    """Fixed sinusoidal embedding [..., dim] of (possibly fractional) positions [...]:
    [sin(p w_0), cos(p w_0), sin(p w_1), cos(p w_1), ...] with w_j = base^(-j / (dim/2))."""
    if dim % 2:
        raise ValueError(f"sinusoid: dim must be even, got {dim}")
    j = torch.arange(dim // 2, dtype=torch.float64)
    freq = base ** (-j / (dim // 2))
    angle = positions.to(torch.float64)[..., None] * freq
    return torch.stack([angle.sin(), angle.cos()], dim=-1).flatten(-2).to(torch.float32)


def history_features(history: Tensor) -> Tensor:
    """(x, y, yaw) [B, 16, 3] -> (x, y, yaw, speed) [B, 16, 4], float32.

    Speed (m/s, signed along the pose heading) by finite differences of the positions projected on
    each pose's heading: a forward difference at the first pose, central differences inside, and at
    t0 the action space's own estimate (truckvla.actions.estimate_v0, the v0 that D starts from).
    """
    h = history.to(torch.float64)
    xy, yaw = h[..., :2], h[..., 2]
    heading = torch.stack([yaw.cos(), yaw.sin()], dim=-1)
    d = torch.empty_like(xy)
    d[:, 0] = xy[:, 1] - xy[:, 0]
    d[:, 1:-1] = (xy[:, 2:] - xy[:, :-2]) / 2
    d[:, -1] = xy[:, -1] - xy[:, -2]
    speed = (d * heading).sum(-1) / DT
    speed[:, -1] = estimate_v0(h)
    return torch.cat([h, speed[..., None]], dim=-1).to(torch.float32)


@lru_cache
def history_map_digest(dim: int) -> str:
    """Hash of ``history_tokens`` on a fixed probe trajectory (a braking, curving drive).

    Backbones put it in their config, so a change to the history map or to the v0 estimate it uses
    (truckvla.actions) changes the backbone id instead of silently reusing stale cached tokens. The
    map runs in float64 and is rounded to float32, so the hash is the same on every machine.
    """
    t = np.arange(N_HISTORY) * DT - (N_HISTORY - 1) * DT
    s = 22.0 * t - 0.4 * t**2  # 22 m/s at t0, braking at 0.8 m/s^2
    yaw = 0.004 * s  # curvature 1/250 m
    probe = np.stack([np.sin(yaw) / 0.004, (1 - np.cos(yaw)) / 0.004, yaw], -1)
    tokens = history_tokens(torch.from_numpy(probe)[None], dim)
    return hashlib.sha256(tokens.numpy().tobytes()).hexdigest()[:12]


def history_from_tokens(tokens: Tensor) -> Tensor:
    """The inverse of ``history_tokens``' raw channels: history tokens [B, 16, dim] -> (x, y, yaw, speed)
    [B, 16, 4] in metres, radians and m/s (to the cache's fp16 precision). Every backbone ends z with
    the history span, so an expert reads its own state from the last 16 tokens of its context."""
    return tokens[..., :4].float() * torch.tensor(HISTORY_SCALES, dtype=torch.float32, device=tokens.device)


def history_tokens(history: Tensor, dim: int) -> Tensor:
    """The fixed map of the 16 history poses to 16 tokens [B, 16, dim] (dim a multiple of 32, >= 64).

    Per pose i (t = t0 - 1.5 s + 0.1 s * i), with q = (x/20 m, y/2 m, yaw/0.1 rad, speed/10 m/s):
      [0:4]          q itself (the raw numbers, scaled to O(1));
      [4:dim/4]      sinusoid(i) over dim/4 - 4 channels (the pose's time step);
      [dim/4:dim]    4 blocks of 3*dim/16 channels, one per quantity of q:
                     sin/cos(pi * 2^(k/2) * q), k = 0 .. 3*dim/32 - 1 (Fourier features).
    """
    if dim % 32 or dim < 64:
        raise ValueError(f"history_tokens: dim must be a multiple of 32 and >= 64, got {dim}")
    device, history = history.device, history.cpu()  # in float64 on the CPU: the same bits on every device
    b = history.shape[0]
    q = history_features(history).to(torch.float64) / torch.tensor(HISTORY_SCALES, dtype=torch.float64)
    step = sinusoid(torch.arange(N_HISTORY, dtype=torch.float64), dim // 4 - 4).to(torch.float64)
    n_freq = 3 * dim // 32
    omega = math.pi * 2.0 ** (torch.arange(n_freq, dtype=torch.float64) / 2)
    angle = q[..., None] * omega  # [B, 16, 4, F]
    fourier = torch.stack([angle.sin(), angle.cos()], dim=-1).flatten(-3)  # [B, 16, 4 * F * 2]
    out = torch.cat([q, step.expand(b, -1, -1), fourier], dim=-1)
    assert out.shape[-1] == dim
    return out.to(device, torch.float32)
