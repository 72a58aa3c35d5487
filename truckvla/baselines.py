"""Motion-only reference predictors. CTRV exactly as docs/protocol.md#ctrv-baseline states.

Constant turn rate and velocity (CTRV)
--------------------------------------
Input: the ego history ``[..., N, 3]`` poses (x, y metres; yaw radians CCW; N = 16 at 10 Hz by
convention, any N >= 2 works) in any common planar frame, and their timestamps ``[..., N]`` in seconds
(strictly increasing, possibly uneven intervals).

1. For each adjacent pose pair i -> i+1 with actual interval dt_i = t_{i+1} - t_i:
   - midpoint heading m_i = yaw_i + wrap(yaw_{i+1} - yaw_i) / 2 (the angular midpoint);
   - signed speed v_i = (displacement . (cos m_i, sin m_i)) / dt_i (m/s, negative when reversing);
   - yaw rate w_i = wrap(yaw_{i+1} - yaw_i) / dt_i (rad/s).
2. v = median_i v_i, w = median_i w_i (the mean of the two middle values for an even pair count).
3. Propagate from the last history pose, which is the origin with yaw 0 of the output frame, at
   t_k = k * dt, k = 1..n_future:
   x = v sin(w t) / w, y = v (1 - cos(w t)) / w (evaluated as 2 v sin^2(w t / 2) / w, stable in float32),
   yaw = w t; for |w| < 1e-6 rad/s the straight-line limit x = v t, y = 0 (yaw = w t is kept).

Both estimates are invariant to rigid motions of the input frame, so the output is expressed in the
last history pose's frame whatever frame the history uses (for model windows that is the t0 frame,
where the last pose is already the origin). The estimator is the specified chord one: on an exact arc
the chord speed is v * sin(w dt / 2) / (w dt / 2), e.g. 1.7e-5 relative low at w = 0.2 rad/s, dt = 0.1 s.
"""

from __future__ import annotations

import torch
from torch import Tensor

from truckvla.timebase import DT, N_FUTURE

STRAIGHT_YAW_RATE_RAD_S = 1e-6


def _wrap(a: Tensor) -> Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def _median_last(x: Tensor) -> Tensor:
    """Median over the last axis; the mean of the two middle values when its length is even."""
    s, _ = torch.sort(x, dim=-1)
    n = s.shape[-1]
    if n % 2:
        return s[..., n // 2]
    return 0.5 * (s[..., n // 2 - 1] + s[..., n // 2])


def ctrv_estimate(history: Tensor, t_history: Tensor) -> tuple[Tensor, Tensor]:
    """Median signed speed (m/s) and median yaw rate (rad/s) of a pose history.

    history [..., N, 3] (x, y, yaw), t_history [..., N] seconds -> (speed [...], yaw_rate [...]).
    Raises ValueError on bad shapes or non-increasing timestamps.
    """
    if history.ndim < 2 or history.shape[-1] != 3 or history.shape[-2] < 2:
        raise ValueError(f"history shape {tuple(history.shape)} must be [..., N>=2, 3] (x, y, yaw)")
    if tuple(t_history.shape) != tuple(history.shape[:-1]):
        raise ValueError(
            f"t_history shape {tuple(t_history.shape)} must equal history shape {tuple(history.shape)} "
            "without its last axis"
        )
    # Differences first, in the timestamps' own dtype: absolute (e.g. epoch) times survive float32 poses.
    dt = (t_history[..., 1:] - t_history[..., :-1]).to(history.dtype)
    if not bool((dt > 0).all()):
        raise ValueError("t_history must be strictly increasing along its last axis")
    dyaw = _wrap(history[..., 1:, 2] - history[..., :-1, 2])
    mid = history[..., :-1, 2] + 0.5 * dyaw
    disp = history[..., 1:, :2] - history[..., :-1, :2]
    speed = (disp[..., 0] * torch.cos(mid) + disp[..., 1] * torch.sin(mid)) / dt
    return _median_last(speed), _median_last(dyaw / dt)


def ctrv_propagate(speed: Tensor, yaw_rate: Tensor, n_future: int = N_FUTURE, dt: float = DT) -> Tensor:
    """Closed-form CTRV poses from the origin (yaw 0) at t = dt .. n_future * dt.

    speed (m/s), yaw_rate (rad/s): broadcastable [...] -> [..., n_future, 3] (x, y, yaw).
    """
    speed, yaw_rate = torch.broadcast_tensors(torch.as_tensor(speed), torch.as_tensor(yaw_rate))
    dtype = speed.dtype if speed.is_floating_point() else torch.get_default_dtype()
    speed, yaw_rate = speed.to(dtype), yaw_rate.to(dtype)
    t = torch.arange(1, n_future + 1, dtype=dtype, device=speed.device) * dt
    v, w = speed.unsqueeze(-1), yaw_rate.unsqueeze(-1)
    straight = w.abs() < STRAIGHT_YAW_RATE_RAD_S
    w_safe = torch.where(straight, torch.ones_like(w), w)
    wt = w_safe * t
    x = torch.where(straight, v * t, v * torch.sin(wt) / w_safe)
    y = torch.where(straight, torch.zeros_like(wt), 2.0 * v * torch.sin(0.5 * wt) ** 2 / w_safe)
    return torch.stack((x, y, w * t), dim=-1)


def ctrv_predict(
    history: Tensor, t_history: Tensor, n_future: int = N_FUTURE, dt: float = DT
) -> Tensor:
    """CTRV prediction in the last history pose's frame.

    history [..., N, 3] (x, y m, yaw rad, any common frame), t_history [..., N] s (actual, possibly
    uneven) -> [..., n_future, 3] poses at t_last + dt .. t_last + n_future * dt. Yaw is w * t,
    continuous (not wrapped), like the action decoder's heading.
    """
    speed, yaw_rate = ctrv_estimate(history, t_history)
    return ctrv_propagate(speed, yaw_rate, n_future, dt)
