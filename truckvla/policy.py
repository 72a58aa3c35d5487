"""A trained model as a driving policy: one window's 16 camera images and 16 history poses in, the 64
future waypoints (x, y, yaw) in the t0 frame out, for K candidates.

It runs what the eval stage runs, live: the frozen backbone encodes the images and history to context
tokens (the eval stage reads the same tokens from the embed cache, stored as fp16), and
truckvla.evaluation.ExpertMethods rolls the expert out, steered or corrected, from the given noise.

A policy directory (pipeline/policy.py packs one into an MLflow Model):

  policy.json   {"model": catalog name, "kind": "expert" | "fvs" | "far", "blind": bool,
                 "backbone": {"id", "build" (the `embed` config that rebuilds it), "packages"
                 (the pip packages that ship its code and weights, with versions)},
                 "inference": the model's own settings from its config.json (sample_steps, alpha)}
  expert/       the expert (model.safetensors + config.json); for a steered model the frozen one
  steering/     the FVS or final-action residual module (steered models only)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from truckvla.actions import estimate_v0
from truckvla.backbones import build_backbone
from truckvla.config import EmbedConfig
from truckvla.contexts import TensorContexts
from truckvla.datasets import WindowSet
from truckvla.evaluation import ExpertMethods
from truckvla.expert import CheckpointError, load_expert
from truckvla.steering import load_steering
from truckvla.timebase import N_FUTURE

POLICY_FILE = "policy.json"
KINDS = ("expert", "fvs", "far")


class Policy:
    """A loaded policy directory; :meth:`predict` is a pure function of its inputs."""

    def __init__(self, directory: str | Path):
        directory = Path(directory)
        try:
            self.spec = json.loads((directory / POLICY_FILE).read_text())
            kind, backbone = self.spec["kind"], self.spec["backbone"]
            self.backbone = build_backbone(EmbedConfig(**backbone["build"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"{directory / POLICY_FILE}: not a policy ({e})") from None
        if kind not in KINDS:
            raise CheckpointError(f"{directory / POLICY_FILE}: kind {kind!r} is not one of {KINDS}")
        if self.backbone.backbone_id != backbone["id"]:
            raise CheckpointError(
                f"{directory / POLICY_FILE}: the backbone here builds as {self.backbone.backbone_id}, the "
                f"policy was trained on {backbone['id']}: install the packages it names "
                f"({', '.join(backbone['packages'])})")
        self.name, settings = self.spec["model"], self.spec["inference"]
        expert, config = load_expert(directory / "expert")
        if config["inference"]["sample_steps"] != settings["sample_steps"]:
            raise CheckpointError(f"{directory}: the expert samples {config['inference']['sample_steps']} "
                                  f"steps, the policy {settings['sample_steps']}")
        steering = {}
        if kind != "expert":
            module, _ = load_steering(directory / "steering")
            if module.spec.kind != kind:
                raise CheckpointError(f"{directory}/steering is a {module.spec.kind} module, not {kind}")
            steering = {self.name: (module, settings)}
        self.methods = ExpertMethods.from_checkpoints(
            expert, settings["sample_steps"], steering, plain=self.name if kind == "expert" else None,
            blind=bool(self.spec.get("blind")), where=f"{directory}: ")

    @property
    def input_size(self) -> tuple[int, int]:
        """(H, W) the backbone takes its images at (decode with truckvla.backbones.decode_image)."""
        return self.backbone.input_size

    @torch.no_grad()
    def predict(self, images: np.ndarray | Tensor, history: np.ndarray | Tensor, noise: Tensor) -> Tensor:
        """images uint8 [B, 16, H, W, 3] (camera-major, then frame), history [B, 16, 3] (x, y, yaw at
        t0-1.5 s .. t0, t0 frame), noise [B, K, 64, 2] -> trajectories float32 [B, K, 64, 3]."""
        history = torch.as_tensor(history, dtype=torch.float32)
        b = history.shape[0]
        if noise.shape[0] != b or noise.shape[2:] != (N_FUTURE, 2):
            raise ValueError(f"noise must be [{b}, K, {N_FUTURE}, 2], got {tuple(noise.shape)}")
        tokens = self.backbone.encode(images, history)
        ids = tuple(f"request-{i}" for i in range(b))
        # Only the history and v0 matter to a rollout; the future is unknown at inference.
        windows = WindowSet(ids, ids, ("",) * b, ("",) * b, history, torch.zeros(b, N_FUTURE, 3),
                            estimate_v0(history.double()).float(), torch.zeros(b, N_FUTURE, 2))
        return self.methods.predict(windows, TensorContexts(ids, tokens), noise)[self.name]


__all__ = ["KINDS", "POLICY_FILE", "Policy"]
