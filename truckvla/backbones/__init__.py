"""Frozen encoders behind one small interface (truckvla.backbones.base.FrozenBackbone).

``BACKBONES`` maps a params name (``embed.backbone``) to a builder taking the `embed` config; add an
adapter by registering it here (docs/backbones.md).
"""

from __future__ import annotations

from collections.abc import Callable

from truckvla.backbones.base import (
    N_HISTORY,
    N_IMAGES,
    FrozenBackbone,
    ImageError,
    TokenSpan,
    config_hash,
    decode_image,
    forward_calls,
    history_features,
    history_tokens,
    sinusoid,
)
from truckvla.config import EmbedConfig


def _efficientnet_lite0(cfg: EmbedConfig) -> FrozenBackbone:
    from truckvla.backbones.efficientnet_lite import EfficientNetLite0

    return EfficientNetLite0(grid=cfg.grid, dim=cfg.dim, seed=cfg.seed,
                             input_size=(cfg.input_height, cfg.input_width), runtime=cfg.runtime)


BACKBONES: dict[str, Callable[[EmbedConfig], FrozenBackbone]] = {
    "efficientnet_lite0": _efficientnet_lite0,
}


def build_backbone(cfg: EmbedConfig) -> FrozenBackbone:
    """The backbone that ``cfg.backbone`` names, built from the `embed` config (online when the backbone
    is, or when ``cfg.online`` asks for it)."""
    try:
        builder = BACKBONES[cfg.backbone]
    except KeyError:
        known = sorted(BACKBONES)
        raise ValueError(f"embed.backbone: unknown backbone {cfg.backbone!r} (known: {known})") from None
    backbone = builder(cfg)
    if cfg.online:  # a cacheable backbone asked to run online: same id, same tokens, computed per batch
        backbone.online = True
    return backbone


__all__ = ["BACKBONES", "N_HISTORY", "N_IMAGES", "FrozenBackbone", "ImageError", "TokenSpan",
           "build_backbone",
           "config_hash", "decode_image", "forward_calls", "history_features", "history_tokens", "sinusoid"]
