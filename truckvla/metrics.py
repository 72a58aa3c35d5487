"""Trajectory metrics of the paper's evaluation protocol (docs/protocol.md#metrics).

Frames and units
----------------
Every trajectory is a sequence of future poses at ``DT`` = 0.1 s steps (t0+0.1 .. t0+6.4 s for the
64-pose convention) in the t0 vehicle (VCP) frame: x forward, y left, metres; yaw counter-clockwise,
radians. Tensors are shaped ``[..., T, D]`` with ``D >= 2`` (x, y[, yaw]); the leading ``...`` are
windows (any batch shape). Candidate sets add a ``K`` axis just before ``T``: ``[..., K, T, D]``.

Horizons
--------
A horizon ``H`` seconds covers the first ``round(H / DT)`` poses: 1 s -> 10 poses, 3 s -> 30,
6.4 s -> 64. ADE@H is the mean Euclidean position error over those poses, FDE@H the error at the last.

Per-window metric keys (all per window, metres unless noted)
------------------------------------------------------------
``window_metrics`` (K_cand = 1): ``"ade@1s"``, ``"ade@3s"``, ``"ade@6.4s"``, ``"fde@6.4s"``,
``"lat_ade@6.4s"``, ``"lon_ade@6.4s"``, ``"heading_err_deg"`` (degrees, final pose).
``oracle_metrics`` (K_cand = 16): ``"min_ade@1s"``, ``"min_ade@3s"``, ``"min_ade@6.4s"``,
``"min_fde@6.4s"``; each metric picks its own best candidate per window.

Aggregation
-----------
Per inference-noise seed: ``scenario_equal_mean`` over the common windows (each scenario weighs the
same). Across seeds: ``mean_std`` (sample std, ddof=1; NaN for a single seed).

All functions are batched torch code (no Python loop over windows) and keep the input dtype/device.
Shape mismatches raise ``ValueError`` naming both shapes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from truckvla.timebase import DT

HORIZONS_S = (1.0, 3.0, 6.4)
FINAL_HORIZON_S = HORIZONS_S[-1]


def horizon_key(horizon_s: float) -> str:
    """Key suffix of a horizon: 1.0 -> "1s", 3.0 -> "3s", 6.4 -> "6.4s"."""
    return f"{horizon_s:g}s"


WINDOW_METRIC_KEYS = (
    *(f"ade@{horizon_key(h)}" for h in HORIZONS_S),
    f"fde@{horizon_key(FINAL_HORIZON_S)}",
    f"lat_ade@{horizon_key(FINAL_HORIZON_S)}",
    f"lon_ade@{horizon_key(FINAL_HORIZON_S)}",
    "heading_err_deg",
)
ORACLE_METRIC_KEYS = (
    *(f"min_ade@{horizon_key(h)}" for h in HORIZONS_S),
    f"min_fde@{horizon_key(FINAL_HORIZON_S)}",
)


# --------------------------------------------------------------------------------------------- helpers


def horizon_steps(horizon_s: float, n_poses: int | None = None, dt: float = DT) -> int:
    """Number of poses through ``horizon_s`` seconds: ``round(horizon_s / dt)``.

    Raises ValueError if it is below 1 or (when ``n_poses`` is given) above ``n_poses``.
    """
    n = round(horizon_s / dt)
    if n < 1 or (n_poses is not None and n > n_poses):
        raise ValueError(
            f"horizon {horizon_s} s -> {n} poses at dt={dt} s, outside 1..{n_poses} available poses"
        )
    return n


def _check_pair(pred: Tensor, gt: Tensor, min_dim: int = 2, what: str = "pred") -> None:
    """pred [..., T, >=min_dim] and gt [..., T, >=min_dim] with equal ``...`` and ``T``."""
    if pred.ndim < 2 or gt.ndim < 2 or pred.shape[:-1] != gt.shape[:-1]:
        raise ValueError(
            f"{what} shape {tuple(pred.shape)} and gt shape {tuple(gt.shape)} must agree on all but the "
            "last (coordinate) axis: [..., T, D]"
        )
    if pred.shape[-1] < min_dim or gt.shape[-1] < min_dim:
        raise ValueError(
            f"{what} shape {tuple(pred.shape)} and gt shape {tuple(gt.shape)} need at least {min_dim} "
            "coordinates on the last axis"
        )


def _check_cands(cands: Tensor, gt: Tensor) -> None:
    """cands [..., K, T, >=2] against gt [..., T, >=2]."""
    if cands.ndim < 3 or gt.ndim < 2 or cands.shape[:-3] + cands.shape[-2:-1] != gt.shape[:-1]:
        raise ValueError(
            f"cands shape {tuple(cands.shape)} must be [..., K, T, D] for gt shape {tuple(gt.shape)} "
            "[..., T, D] (same ... and T)"
        )
    if cands.shape[-1] < 2 or gt.shape[-1] < 2:
        raise ValueError(
            f"cands shape {tuple(cands.shape)} and gt shape {tuple(gt.shape)} need x, y on the last axis"
        )


def _position_errors(pred: Tensor, gt: Tensor, n: int) -> Tensor:
    """Euclidean position error of the first ``n`` poses: [..., n]."""
    return torch.linalg.vector_norm(pred[..., :n, :2] - gt[..., :n, :2], dim=-1)


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap radians to [-pi, pi]."""
    return torch.atan2(torch.sin(a), torch.cos(a))


# ----------------------------------------------------------------------------------- per-window metrics


def ade(pred: Tensor, gt: Tensor, horizon_s: float = FINAL_HORIZON_S) -> Tensor:
    """Mean Euclidean position error (m) over the poses through ``horizon_s``.

    pred, gt: [..., T, >=2] (x, y first) -> [...].
    """
    _check_pair(pred, gt)
    n = horizon_steps(horizon_s, pred.shape[-2])
    return _position_errors(pred, gt, n).mean(dim=-1)


def fde(pred: Tensor, gt: Tensor, horizon_s: float = FINAL_HORIZON_S) -> Tensor:
    """Euclidean position error (m) of the pose at ``horizon_s``. pred, gt: [..., T, >=2] -> [...]."""
    _check_pair(pred, gt)
    n = horizon_steps(horizon_s, pred.shape[-2])
    return torch.linalg.vector_norm(pred[..., n - 1, :2] - gt[..., n - 1, :2], dim=-1)


def min_ade(cands: Tensor, gt: Tensor, horizon_s: float = FINAL_HORIZON_S) -> Tensor:
    """Oracle best-of-K ADE (m): min over K of ADE@horizon. cands [..., K, T, >=2], gt [..., T, >=2] -> [...].

    The minimum is taken for this metric and horizon alone (no shared candidate selection).
    """
    _check_cands(cands, gt)
    n = horizon_steps(horizon_s, cands.shape[-2])
    return _position_errors(cands, gt.unsqueeze(-3), n).mean(dim=-1).amin(dim=-1)


def min_fde(cands: Tensor, gt: Tensor, horizon_s: float = FINAL_HORIZON_S) -> Tensor:
    """Oracle best-of-K FDE (m) at ``horizon_s``. cands [..., K, T, >=2], gt [..., T, >=2] -> [...]."""
    _check_cands(cands, gt)
    n = horizon_steps(horizon_s, cands.shape[-2])
    err = torch.linalg.vector_norm(cands[..., n - 1, :2] - gt.unsqueeze(-3)[..., n - 1, :2], dim=-1)
    return err.amin(dim=-1)


def lateral_longitudinal_ade(
    pred: Tensor, gt: Tensor, horizon_s: float = FINAL_HORIZON_S
) -> tuple[Tensor, Tensor]:
    """Mean absolute lateral and longitudinal position error (m) through ``horizon_s``.

    The error ``pred - gt`` at each step is resolved in the logged trajectory's heading at that step
    (gt yaw): longitudinal = component along the heading, lateral = component across it (left
    normal). pred [..., T, >=2], gt [..., T, 3] (x, y, yaw) -> ``(lat, lon)``, each [...].

    Note: the paper's text says "along the corresponding coordinate axes"; the logged heading at each step
    is what the protocol uses (docs/protocol.md#where-the-code-departs-from-the-paper). They coincide
    while the logged yaw is ~0.
    """
    _check_pair(pred, gt)
    if gt.shape[-1] < 3:
        raise ValueError(
            f"gt shape {tuple(gt.shape)} needs yaw as its third coordinate (pred shape {tuple(pred.shape)})"
        )
    n = horizon_steps(horizon_s, pred.shape[-2])
    err = pred[..., :n, :2] - gt[..., :n, :2]
    c, s = torch.cos(gt[..., :n, 2]), torch.sin(gt[..., :n, 2])
    lon = err[..., 0] * c + err[..., 1] * s
    lat = -err[..., 0] * s + err[..., 1] * c
    return lat.abs().mean(dim=-1), lon.abs().mean(dim=-1)


def final_heading_error_deg(pred: Tensor, gt: Tensor, horizon_s: float = FINAL_HORIZON_S) -> Tensor:
    """Absolute wrapped yaw difference (degrees, in [0, 180]) at the pose at ``horizon_s`` (default the
    final 6.4 s pose). pred, gt: [..., T, 3] -> [...]."""
    _check_pair(pred, gt, min_dim=3)
    n = horizon_steps(horizon_s, pred.shape[-2])
    return torch.rad2deg(wrap_angle(pred[..., n - 1, 2] - gt[..., n - 1, 2]).abs())


def window_metrics(pred: Tensor, gt: Tensor) -> dict[str, Tensor]:
    """K_cand = 1 metrics per window, keyed by ``WINDOW_METRIC_KEYS``.

    pred, gt: [..., 64, 3] (x, y, yaw) -> {key: [...]}.
    """
    _check_pair(pred, gt, min_dim=3)
    out = {f"ade@{horizon_key(h)}": ade(pred, gt, h) for h in HORIZONS_S}
    hk = horizon_key(FINAL_HORIZON_S)
    out[f"fde@{hk}"] = fde(pred, gt, FINAL_HORIZON_S)
    out[f"lat_ade@{hk}"], out[f"lon_ade@{hk}"] = lateral_longitudinal_ade(pred, gt, FINAL_HORIZON_S)
    out["heading_err_deg"] = final_heading_error_deg(pred, gt, FINAL_HORIZON_S)
    return out


def oracle_metrics(cands: Tensor, gt: Tensor) -> dict[str, Tensor]:
    """K_cand = K oracle metrics per window, keyed by ``ORACLE_METRIC_KEYS``.

    cands [..., K, 64, >=2], gt [..., 64, >=2] -> {key: [...]}; each metric picks its own candidate.
    """
    out = {f"min_ade@{horizon_key(h)}": min_ade(cands, gt, h) for h in HORIZONS_S}
    out[f"min_fde@{horizon_key(FINAL_HORIZON_S)}"] = min_fde(cands, gt, FINAL_HORIZON_S)
    return out


# ---------------------------------------------------------------------------------------- aggregation


def _values_and_groups(values: Tensor | Sequence[float], scenario_ids: Sequence[str]):
    v = torch.as_tensor(values).detach().to(device="cpu", dtype=torch.float64)
    if v.ndim != 1 or v.shape[0] != len(scenario_ids):
        raise ValueError(
            f"values shape {tuple(v.shape)} must be [N] with N = len(scenario_ids) = {len(scenario_ids)}"
        )
    if v.shape[0] == 0:
        raise ValueError("no windows to aggregate")
    names, inverse = np.unique(np.asarray(list(scenario_ids), dtype=str), return_inverse=True)
    idx = torch.from_numpy(inverse.reshape(-1).astype(np.int64))
    sums = torch.zeros(len(names), dtype=torch.float64).index_add_(0, idx, v)
    counts = torch.bincount(idx, minlength=len(names)).to(torch.float64)
    return names, sums / counts


def per_scenario_means(values: Tensor | Sequence[float], scenario_ids: Sequence[str]) -> dict[str, float]:
    """Mean of ``values[N]`` (one per window) within each scenario: {scenario_id: mean}, sorted by id."""
    names, means = _values_and_groups(values, scenario_ids)
    return {str(name): float(m) for name, m in zip(names, means.tolist(), strict=True)}


def scenario_equal_mean(values: Tensor | Sequence[float], scenario_ids: Sequence[str]) -> float:
    """Mean of per-scenario means of ``values[N]``: every scenario weighs the same however many windows
    it has. (With the protocol's equal window counts this equals the plain mean.)"""
    _, means = _values_and_groups(values, scenario_ids)
    return float(means.mean())


def aggregate_windows(metrics: Mapping[str, Tensor], scenario_ids: Sequence[str]) -> dict[str, float]:
    """``scenario_equal_mean`` of each per-window metric [N] (e.g. a ``window_metrics`` result)."""
    return {k: scenario_equal_mean(v, scenario_ids) for k, v in metrics.items()}


def mean_std(values: Tensor | Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1) of one aggregate over inference-noise seeds.

    A single seed gives std = NaN (the sample std is undefined; matches ``numpy.std(ddof=1)``), so a
    table cannot silently show "+- 0" for an unreplicated number. Empty input raises ValueError.
    """
    v = torch.as_tensor(values).detach().to(device="cpu", dtype=torch.float64).reshape(-1)
    if v.numel() == 0:
        raise ValueError("mean_std needs at least one value")
    mean = float(v.mean())
    std = float(v.std(correction=1)) if v.numel() > 1 else math.nan
    return mean, std


def ci95(values: Sequence[float]) -> tuple[float, float, float]:
    """(mean, low, high): the two-sided 95 % Student-t interval of the mean of replicated values (seeds,
    draws). Fewer than two values give NaN bounds: one number has no interval."""
    from scipy.stats import t

    mean, std = mean_std(values)
    n = len(values)
    if n < 2:
        return mean, math.nan, math.nan
    half = float(t.ppf(0.975, n - 1)) * std / math.sqrt(n)
    return mean, mean - half, mean + half
