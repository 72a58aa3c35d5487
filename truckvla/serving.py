"""The policy (truckvla.policy) as an MLflow pyfunc model: what `mlflow.pyfunc.load_model` and
`mlflow models serve` run. pipeline/policy.py packs and logs it.

Input: a DataFrame, one row per window, as the ingest stage builds a window:
  <camera>_<j>   16 columns, camera in CAMERAS order (cross_left, front_wide, cross_right, front_tele),
                 j = 0..3 the frames at t0 -0.3, -0.2, -0.1, 0.0 s: the JPEG bytes (a served request sends
                 them base64-encoded, as MLflow does for binary columns) or, in-process, a file path
  history        16 poses [x, y, yaw] at t0-1.5 s .. t0 in the t0 frame (m, m, rad)
  noise_seed     optional, default 0: the eval stage's noise seed
  noise_index    optional, default the row's position: the window's position in the eval test set
                 (window i of seed s gets the noise eval gives it: truckvla.evaluation.window_noise)
  candidates     optional, default 1: K, the same for every row
Output: float32 [N, K, 64, 3], the waypoints (x, y, yaw) at t0+0.1 .. t0+6.4 s in the t0 frame.
"""

from __future__ import annotations

from pathlib import Path

import mlflow.pyfunc
import numpy as np
import torch

from truckvla.backbones import ImageError, decode_image
from truckvla.backbones.base import N_FRAMES
from truckvla.evaluation import window_noise
from truckvla.logs.topics import CAMERAS
from truckvla.policy import Policy
from truckvla.timebase import N_FUTURE, N_HISTORY

IMAGE_COLUMNS = tuple(f"{camera}_{j}" for camera in CAMERAS for j in range(N_FRAMES))
HISTORY = "history"
OPTIONAL = ("noise_seed", "noise_index", "candidates")
ARTIFACT = "policy"  # the policy directory, an artifact of the MLflow Model


class RequestError(ValueError):
    """A request the policy cannot read; the message names the field and how to fix it."""


def signature():
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Array, ColSpec, Schema, TensorSpec

    inputs = Schema([*(ColSpec("binary", c) for c in IMAGE_COLUMNS),
                     ColSpec(Array(Array("double")), HISTORY),
                     *(ColSpec("long", c, required=False) for c in OPTIONAL)])
    outputs = Schema([TensorSpec(np.dtype(np.float32), (-1, -1, N_FUTURE, 3), "trajectories")])
    return ModelSignature(inputs=inputs, outputs=outputs)


def _image(value, row: int, column: str, size: tuple[int, int]) -> np.ndarray:
    if isinstance(value, str | Path):
        try:
            value = Path(value).read_bytes()
        except OSError as e:
            raise RequestError(f"row {row} column {column}: cannot read image file {value} ({e})") from None
    if not isinstance(value, bytes | bytearray):
        raise RequestError(f"row {row} column {column}: expected JPEG bytes or a file path, got "
                           f"{type(value).__name__}")
    try:
        return decode_image(bytes(value), size)
    except ImageError as e:
        raise RequestError(f"row {row} column {column}: {e}; send the JPEG as the camera logged it") from None


def _history(value, row: int) -> np.ndarray:
    try:
        poses = np.asarray([list(p) for p in value], dtype=np.float64)
    except (TypeError, ValueError):
        poses = np.empty(0)
    if poses.shape != (N_HISTORY, 3) or not np.isfinite(poses).all():
        raise RequestError(f"row {row} column {HISTORY}: expected {N_HISTORY} finite poses [x, y, yaw] "
                           f"(t0-1.5 s .. t0 in the t0 frame), got shape {poses.shape}")
    return poses


def _optional(frame, column: str, row: int, default: int) -> int:
    if column not in frame.columns or frame[column].iloc[row] is None or frame[column].isna().iloc[row]:
        return default
    value = frame[column].iloc[row]
    if int(value) != value:
        raise RequestError(f"row {row} column {column}: expected an integer, got {value!r}")
    return int(value)


def read_request(frame, input_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
    """(images uint8 [N, 16, H, W, 3], history [N, 16, 3], noise [N, K, 64, 2]) of a request frame."""
    missing = [c for c in (*IMAGE_COLUMNS, HISTORY) if c not in frame.columns]
    if missing:
        raise RequestError(f"missing columns {missing}: a window needs the 16 camera frames "
                           f"{list(IMAGE_COLUMNS)} and {HISTORY!r}")
    if len(frame) == 0:
        raise RequestError("the request has no rows: send one row per window")
    images, history, noise = [], [], []
    ks = {_optional(frame, "candidates", r, 1) for r in range(len(frame))}
    if len(ks) != 1 or min(ks) < 1:
        raise RequestError(f"column candidates: K must be the same integer >= 1 on every row, got "
                           f"{sorted(ks)}")
    k = ks.pop()
    for r in range(len(frame)):
        images.append(np.stack([_image(frame[c].iloc[r], r, c, input_size) for c in IMAGE_COLUMNS]))
        history.append(_history(frame[HISTORY].iloc[r], r))
        seed, index = _optional(frame, "noise_seed", r, 0), _optional(frame, "noise_index", r, r)
        if index < 0:
            raise RequestError(f"row {r} column noise_index: must be >= 0, got {index}")
        noise.append(window_noise(seed, index, k))
    return np.stack(images), np.stack(history).astype(np.float32), torch.stack(noise)


class PolicyModel(mlflow.pyfunc.PythonModel):
    """The MLflow pyfunc: the policy directory is its artifact ``policy``."""

    def load_context(self, context) -> None:
        self.policy = Policy(context.artifacts[ARTIFACT])

    def predict(self, context, model_input, params=None) -> np.ndarray:
        import pandas as pd

        frame = model_input if isinstance(model_input, pd.DataFrame) else pd.DataFrame(model_input)
        images, history, noise = read_request(frame, self.policy.input_size)
        return self.policy.predict(images, history, noise).numpy()
