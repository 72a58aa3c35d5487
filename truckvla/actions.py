"""Alpamayo-native action space: normalized (acceleration, curvature) per future step.

Frame and units
---------------
Every pose is ``(x, y, yaw)`` in the vehicle-control-point (VCP) frame at the prediction time t0:
x forward, y left (metres), yaw counter-clockwise (radians). Poses are sampled at 10 Hz (``DT``):

* history: ``N_HISTORY`` = 16 poses at t0-1.5 s .. t0 (the last one is the origin with yaw 0);
* future:  ``N_FUTURE``  = 64 poses at t0+0.1 s .. t0+6.4 s.

An action is a ``(N_FUTURE, 2)`` array: per step i, the longitudinal acceleration a_i (m/s^2) and the
path curvature k_i (1/m), each normalized with the native passenger-car statistics
(``ActionNorm``): ``((a - MU_A) / SIGMA_A, (k - MU_K) / SIGMA_K)``. Speeds are signed (reversing is
negative). All functions take any number of leading batch dimensions.

The two maps
------------
``actions_to_trajectory`` ("D", differentiable) integrates the unicycle model from the origin,
heading 0 and speed v0::

    v[i+1]  = v[i] + a[i] dt
    th[i+1] = th[i] + k[i] (v[i] dt + a[i] dt^2 / 2)
    x[i+1]  = x[i] + dt/2 (v[i] cos th[i] + v[i+1] cos th[i+1])      (y likewise with sin)

``trajectory_to_actions`` ("T", training targets only) inverts it by regularized least squares:

1. yaw: unwrap the future yaw after th0 = 0 and smooth it (3rd-difference penalty);
2. speed: fit v1..v64 to the trapezoid model  p[i+1] - p[i] = dt/2 (v[i] u[i] + v[i+1] u[i+1]),
   u = (cos th, sin th), with v0 fixed; the residuals are on the positions the model integrates to
   (the right weighting for white pose noise); 3rd-difference penalty, tiny ridge;
3. acceleration: the smoothed dv/dt (2nd-difference penalty);
4. curvature: fit dth[i] = k[i] s[i], s[i] = v[i] dt + a[i] dt^2 / 2, where v is the speed D will
   rebuild from (v0, a). The data weight is s^2, so a stopped vehicle (s ~ 0) gives no evidence and
   its curvature is set by the 1st/2nd-difference penalties (toward its neighbours) and the ridge
   (toward 0): there is no division, hence no blow-up at standstill.

``estimate_v0`` is step 2 over the 16 history poses with no speed fixed and a free position offset,
read at t0. Its 2nd-difference penalty is strong, so the fit is close to constant acceleration over
the 1.5 s: logged poses carry several centimetres of along-track noise (a 3 ms stamp jitter is 8 cm at
highway speed), and every m/s of v0 error is a velocity error a sampled plan carries over its whole
horizon. T absorbs a v0 error in its first accelerations, so D(T(Y, v0), v0) stays close to Y either
way, but those accelerations are then noise the expert cannot predict. Measured on the default car
corpus against a two-sided cubic fit over t0 +- 1 s: 0.355 m/s std of error at the old weight 30, 0.188
at 1000 (the minimum of a sweep from 30 to 1e6); the price is lag when the acceleration changes
inside the history (a 2 m/s^2 braking onset 0.7 s before t0 reads 0.38 m/s high), which, unlike the
noise, the expert can learn to correct from the same history (docs/experiments.md, section 7).

The fixed matrices (penalties, trapezoid weights, the two constant smoothers) are built once per
device and cached; the per-trajectory systems are solved batched with a Cholesky factorization.
T and ``estimate_v0`` compute in float64 and return the input dtype; D runs in the input dtype.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from truckvla.timebase import DT, N_FUTURE, N_HISTORY

__all__ = [
    "MU_A",
    "SIGMA_A",
    "MU_K",
    "SIGMA_K",
    "ActionNorm",
    "NATIVE_NORM",
    "estimate_v0",
    "trajectory_to_actions",
    "actions_to_trajectory",
]

# Native (passenger-car) action statistics of Alpamayo, kept unchanged for trucks.
MU_A = 0.0290  # m/s^2
SIGMA_A = 0.6810  # m/s^2
MU_K = 0.000269  # 1/m
SIGMA_K = 0.02615  # 1/m


@dataclass(frozen=True)
class ActionNorm:
    """Affine normalization of (acceleration, curvature)."""

    mu_a: float = MU_A
    sigma_a: float = SIGMA_A
    mu_k: float = MU_K
    sigma_k: float = SIGMA_K

    def normalize(self, accel: Tensor, curvature: Tensor) -> Tensor:
        """(a [m/s^2], k [1/m]) of shape (...) each -> normalized actions (..., 2)."""
        return torch.stack(((accel - self.mu_a) / self.sigma_a, (curvature - self.mu_k) / self.sigma_k), -1)

    def denormalize(self, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Normalized actions (..., 2) -> (a [m/s^2], k [1/m]), each of shape (...)."""
        return (
            actions[..., 0] * self.sigma_a + self.mu_a,
            actions[..., 1] * self.sigma_k + self.mu_k,
        )


NATIVE_NORM = ActionNorm()

# Regularization weights: each penalty is weight * ||D_n x||^2 with D_n the n-th difference matrix
# over the per-step sequence. Data terms: (th - th_raw)^2 for yaw, |p - p_model|^2 / dt^2 for speed,
# (a - dv/dt)^2 for acceleration, (k s - dth)^2 for curvature.
_YAW_W3, _YAW_RIDGE = 1.0, 1e-8
_SPEED_W3, _SPEED_RIDGE = 300.0, 1e-8
_HIST_SPEED_W2, _HIST_SPEED_W3, _HIST_SPEED_RIDGE = 1000.0, 10.0, 1e-8
_HIST_YAW_W3 = 1.0
_ACCEL_W2, _ACCEL_RIDGE = 1.0, 1e-8
_CURV_W1, _CURV_W2, _CURV_RIDGE = 1e-4, 10.0, 1e-4


# ----------------------------------------------------------------------------------------------
# input checks
# ----------------------------------------------------------------------------------------------


def _check_finite(t: Tensor, name: str, event_dims: int) -> None:
    """Raise ValueError naming `name` and the first offending batch index if t has NaN/Inf."""
    finite = torch.isfinite(t)
    if bool(finite.all()):
        return
    lead = t.shape[: t.dim() - event_dims]
    bad = ~finite.reshape(*lead, -1).all(-1) if event_dims else ~finite
    n_bad = int(bad.sum())
    if len(lead) == 0:
        where = "(unbatched input)"
    else:
        first = tuple(int(i) for i in torch.nonzero(bad)[0])
        where = f"at batch index {first[0] if len(first) == 1 else first}"
    verb = "contain" if name.endswith("s") else "contains"
    raise ValueError(
        f"{name} {verb} NaN/Inf {where}; {n_bad} of {max(bad.numel(), 1)} batch entries are non-finite. "
        "Drop or repair those windows before converting."
    )


def _check_shape(t: Tensor, name: str, tail: tuple[int, ...]) -> None:
    if t.dim() < len(tail) or tuple(t.shape[-len(tail) :]) != tail:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, tail))}), got {tuple(t.shape)}")


# ----------------------------------------------------------------------------------------------
# cached fixed matrices
# ----------------------------------------------------------------------------------------------


def _diff(n: int, order: int) -> Tensor:
    """(n - order, n) forward-difference matrix of the given order (float64)."""
    d = torch.eye(n, dtype=torch.float64)
    for _ in range(order):
        d = d[1:] - d[:-1]
    return d


def _penalty(n: int, w1: float = 0.0, w2: float = 0.0, w3: float = 0.0, ridge: float = 0.0) -> Tensor:
    """sum_n w_n D_n^T D_n + ridge I, (n, n) float64."""
    p = ridge * torch.eye(n, dtype=torch.float64)
    for order, w in ((1, w1), (2, w2), (3, w3)):
        if w and n > order:
            d = _diff(n, order)
            p = p + w * d.T @ d
    return p


def _trapezoid_weights(n_v: int, free_offset: bool) -> Tensor:
    """wmat (n_poses, n_v) such that p_j / dt = sum_i wmat[j, i] v_i u_i under the trapezoid model.

    Future (free_offset=False): poses j = 1..n_v-1 after the fixed origin p_0 = 0.
    History (free_offset=True): poses j = 0..n_v-1 with an unknown offset, removed by centring.
    """
    j = torch.arange(n_v).unsqueeze(-1)
    i = torch.arange(n_v)
    w = 0.5 * ((i < j).double() + ((i >= 1) & (i <= j)).double())
    return w - w.mean(0) if free_offset else w[1:]


class _Fixed(NamedTuple):
    yaw_smoother: Tensor  # (64, 64): smoothed future yaw = raw @ M^T (th0 = 0 fixed)
    speed_w: Tensor  # (64, 65) trapezoid weights of the future, unknowns [v0, v1..v64]
    speed_gram: Tensor  # (65, 65) speed_w^T speed_w
    speed_penalty: Tensor  # (65, 65)
    accel_smoother: Tensor  # (64, 64): a = (dv/dt) @ M^T
    curv_penalty: Tensor  # (64, 64)
    hist_yaw_smoother: Tensor  # (16, 16)
    hist_w: Tensor  # (16, 16) centred trapezoid weights of the history
    hist_gram: Tensor  # (16, 16)
    hist_penalty: Tensor  # (16, 16)


@functools.lru_cache(maxsize=8)
def _fixed(device: torch.device) -> _Fixed:
    """The fixed matrices, built once per device (everything is solved in float64)."""
    n, h = N_FUTURE, N_HISTORY
    eye = functools.partial(torch.eye, dtype=torch.float64)
    # th[1:] = argmin |th - th_raw|^2 + w3 |D3 [0, th]|^2 + ridge |th|^2
    yaw = torch.linalg.inv(eye(n) + _penalty(n + 1, w3=_YAW_W3)[1:, 1:] + _YAW_RIDGE * eye(n))
    speed_w = _trapezoid_weights(n + 1, free_offset=False)
    hist_w = _trapezoid_weights(h, free_offset=True)
    mats = _Fixed(
        yaw_smoother=yaw,
        speed_w=speed_w,
        speed_gram=speed_w.T @ speed_w,
        speed_penalty=_penalty(n + 1, w3=_SPEED_W3, ridge=_SPEED_RIDGE),
        accel_smoother=torch.linalg.inv(eye(n) + _penalty(n, w2=_ACCEL_W2, ridge=_ACCEL_RIDGE)),
        curv_penalty=_penalty(n, w1=_CURV_W1, w2=_CURV_W2, ridge=_CURV_RIDGE),
        hist_yaw_smoother=torch.linalg.inv(eye(h) + _penalty(h, w3=_HIST_YAW_W3, ridge=_YAW_RIDGE)),
        hist_w=hist_w,
        hist_gram=hist_w.T @ hist_w,
        hist_penalty=_penalty(h, w2=_HIST_SPEED_W2, w3=_HIST_SPEED_W3, ridge=_HIST_SPEED_RIDGE),
    )
    return _Fixed(*(m.to(device) for m in mats))


# ----------------------------------------------------------------------------------------------
# least-squares building blocks (float64, batched over leading dims)
# ----------------------------------------------------------------------------------------------


def _unwrap(yaw: Tensor, start: Tensor | None = None) -> Tensor:
    """Unwrap along the last dim so consecutive differences lie in [-pi, pi).

    With `start`, the sequence is unwrapped relative to that preceding angle.
    """
    seq = yaw if start is None else torch.cat((start.unsqueeze(-1), yaw), -1)
    d = torch.remainder(seq.diff(dim=-1) + torch.pi, 2 * torch.pi) - torch.pi
    out = seq[..., :1] + torch.cat((torch.zeros_like(d[..., :1]), d.cumsum(-1)), -1)
    return out if start is None else out[..., 1:]


def _trapezoid_normal(
    xy: Tensor, th: Tensor, wmat: Tensor, gram: Tensor, penalty: Tensor
) -> tuple[Tensor, Tensor]:
    """Normal equations (lhs (..., n_v, n_v), rhs (..., n_v)) of the trapezoid speed fit.

    Model: p_{j+1} - p_j = dt/2 (v_j u_j + v_{j+1} u_{j+1}), u = (cos th, sin th); each position is
    then linear in the speeds, p_j / dt = sum_i wmat[j, i] v_i u_i. The residuals are taken on the
    positions xy (..., n_poses, 2) rather than on their differences: the right weighting for white
    pose noise. lhs[i, i'] = cos(th_i - th_i') gram[i, i'] + penalty[i, i'].
    """
    u = torch.stack((th.cos(), th.sin()), -1)  # (..., n_v, 2)
    lhs = torch.addcmul(penalty, u @ u.transpose(-1, -2), gram)
    rhs = ((wmat.T @ xy) * u).sum(-1) / DT
    return lhs, rhs


def _spd_solve(lhs: Tensor, rhs: Tensor) -> Tensor:
    chol = torch.linalg.cholesky(lhs)
    return torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------


def estimate_v0(history: Tensor) -> Tensor:
    """Signed speed at t0 (m/s), shape (...), from history poses (..., 16, 3) in the t0 frame.

    Regularized least-squares fit of the trapezoid speed model over the 16 history poses (yaw
    unwrapped and lightly smoothed), read at the last pose.
    """
    _check_shape(history, "history poses", (N_HISTORY, 3))
    _check_finite(history, "history poses", 2)
    with torch.no_grad():
        h = history.to(torch.float64)
        m = _fixed(h.device)
        th = _unwrap(h[..., 2]) @ m.hist_yaw_smoother.T
        lhs, rhs = _trapezoid_normal(h[..., :2], th, m.hist_w, m.hist_gram, m.hist_penalty)
        return _spd_solve(lhs, rhs)[..., -1].to(history.dtype)


def trajectory_to_actions(future: Tensor, v0: Tensor | float, norm: ActionNorm = NATIVE_NORM) -> Tensor:
    """T: future poses (..., 64, 3) in the t0 frame and t0 speed v0 (...) -> normalized actions (..., 64, 2).

    v0 is usually ``estimate_v0(history)``; it broadcasts against the leading dims of `future`.
    Not differentiable (training targets only).
    """
    _check_shape(future, "future poses", (N_FUTURE, 3))
    v0 = torch.as_tensor(v0, dtype=future.dtype, device=future.device)
    _check_finite(future, "future poses", 2)
    _check_finite(v0, "v0", 0)
    with torch.no_grad():
        f = future.to(torch.float64)
        lead = torch.broadcast_shapes(f.shape[:-2], v0.shape)
        f = f.expand(*lead, N_FUTURE, 3)
        v0d = v0.to(torch.float64).expand(lead)
        m = _fixed(f.device)

        # 1. yaw, unwrapped after th0 = 0, smoothed with th0 fixed.
        th_raw = _unwrap(f[..., 2], torch.zeros_like(v0d))
        th = torch.cat((torch.zeros_like(v0d).unsqueeze(-1), th_raw @ m.yaw_smoother.T), -1)

        # 2. speeds v1..v64 of the trapezoid model, v0 fixed (moved to the right-hand side).
        lhs, rhs = _trapezoid_normal(f[..., :2], th, m.speed_w, m.speed_gram, m.speed_penalty)
        rhs = rhs[..., 1:] - lhs[..., 1:, 0] * v0d.unsqueeze(-1)
        v = torch.cat((v0d.unsqueeze(-1), _spd_solve(lhs[..., 1:, 1:], rhs)), -1)  # (..., 65)

        # 3. acceleration = smoothed dv/dt.
        a = (v.diff(dim=-1) / DT) @ m.accel_smoother.T  # (..., 64)

        # 4. curvature from dth = k s, s from the speed D rebuilds out of (v0, a).
        v_d = torch.cat((v0d.unsqueeze(-1), v0d.unsqueeze(-1) + (a * DT).cumsum(-1)), -1)
        s = v_d[..., :-1] * DT + a * (0.5 * DT * DT)
        k = _spd_solve(torch.diag_embed(s * s) + m.curv_penalty, s * th.diff(dim=-1))

        return norm.normalize(a, k).to(future.dtype)


def actions_to_trajectory(
    actions: Tensor,
    v0: Tensor | float,
    *,
    return_speed: bool = False,
    norm: ActionNorm = NATIVE_NORM,
    check_finite: bool = True,
) -> Tensor | tuple[Tensor, Tensor]:
    """D: normalized actions (..., 64, 2) and t0 speed v0 (...) -> future poses (..., 64, 3).

    Differentiable in both arguments; v0 broadcasts against the leading dims of `actions`. With
    ``return_speed`` also returns the signed speeds (..., 64) at the returned poses. The finite-input
    check forces a host sync; pass ``check_finite=False`` inside a GPU training loop.
    """
    _check_shape(actions, "actions", (N_FUTURE, 2))
    v0 = torch.as_tensor(v0, dtype=actions.dtype, device=actions.device)
    if check_finite:
        _check_finite(actions, "actions", 2)
        _check_finite(v0, "v0", 0)
    a, k = norm.denormalize(actions)  # (..., 64)
    lead = torch.broadcast_shapes(a.shape[:-1], v0.shape)
    a, k = a.expand(*lead, N_FUTURE), k.expand(*lead, N_FUTURE)
    v0 = v0.expand(lead).unsqueeze(-1)

    v = torch.cat((v0, v0 + (a * DT).cumsum(-1)), -1)  # (..., 65)
    dth = k * (v[..., :-1] * DT + a * (0.5 * DT * DT))
    th = torch.cat((torch.zeros_like(v0), dth.cumsum(-1)), -1)  # (..., 65)
    vx, vy = v * th.cos(), v * th.sin()
    x = (0.5 * DT) * (vx[..., :-1] + vx[..., 1:]).cumsum(-1)
    y = (0.5 * DT) * (vy[..., :-1] + vy[..., 1:]).cumsum(-1)
    poses = torch.stack((x, y, th[..., 1:]), -1)
    return (poses, v[..., 1:]) if return_speed else poses
