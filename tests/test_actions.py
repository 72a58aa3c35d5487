"""Tests of the Alpamayo-native action space (truckvla.actions).

Ground truth never comes from the decoder D itself: trajectories are integrated from a kinematic
bicycle model (rear-axle reference, yaw rate = v tan(delta) / L = v * kappa) on a 1 ms grid with the
trapezoid rule, or written in closed form (lane change), then sampled at 10 Hz and moved into the
t0 frame. The history comes from the same drive (t0-1.5 s .. t0).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from truckvla.actions import (
    DT,
    MU_A,
    MU_K,
    N_FUTURE,
    N_HISTORY,
    NATIVE_NORM,
    SIGMA_A,
    SIGMA_K,
    ActionNorm,
    actions_to_trajectory,
    estimate_v0,
    trajectory_to_actions,
)

FINE = 1e-3  # s, integration step of the ground truth
T_START, T_END = -(N_HISTORY - 1) * DT, N_FUTURE * DT
ADE_MAX, FDE_MAX = 0.05, 0.15  # m over 6.4 s


# ----------------------------------------------------------------------------------------------
# ground truth
# ----------------------------------------------------------------------------------------------


def _fine_time() -> np.ndarray:
    return T_START + FINE * np.arange(round((T_END - T_START) / FINE) + 1)


def _cumtrapz(f: np.ndarray) -> np.ndarray:
    return np.concatenate(([0.0], np.cumsum(0.5 * FINE * (f[1:] + f[:-1]))))


def _bicycle(speed, curvature) -> tuple[np.ndarray, np.ndarray]:
    """Integrate x' = v cos psi, y' = v sin psi, psi' = v kappa for speed(t), curvature(t)."""
    t = _fine_time()
    v, kappa = speed(t) + 0 * t, curvature(t) + 0 * t
    psi = _cumtrapz(v * kappa)
    return t, np.stack((_cumtrapz(v * np.cos(psi)), _cumtrapz(v * np.sin(psi)), psi), -1)


def _window(t: np.ndarray, poses: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample at 10 Hz and express in the t0 frame: history (16, 3), future (64, 3), float64."""
    idx = np.round((np.arange(-(N_HISTORY - 1), N_FUTURE + 1) * DT - T_START) / FINE).astype(int)
    p = poses[idx]
    o = p[N_HISTORY - 1]
    c, s = math.cos(o[2]), math.sin(o[2])
    dx, dy = p[:, 0] - o[0], p[:, 1] - o[1]
    yaw = np.angle(np.exp(1j * (p[:, 2] - o[2])))  # wrapped to (-pi, pi], as a log would store it
    w = torch.tensor(np.stack((c * dx + s * dy, -s * dx + c * dy, yaw), -1))
    return w[:N_HISTORY], w[N_HISTORY:]


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2)  # minimum-jerk 0 -> 1


def _lane_change() -> tuple[np.ndarray, np.ndarray]:
    """Closed form: 25 m/s, one 3.66 m lane to the left over 6 s (minimum-jerk lateral profile)."""
    t, v, width, dur, start = _fine_time(), 25.0, 3.66, 6.0, 0.2
    u = np.clip((t - start) / dur, 0.0, 1.0)
    y_dot = width * 30 * u**2 * (1 - u) ** 2 / dur
    return t, np.stack((v * t, width * _smoothstep(u), np.arctan2(y_dot, v)), -1)


def _accel_from_low_speed(t):
    accel = 1.5 * _smoothstep((t - T_START) / 2.0)  # jerk-limited ramp to 1.5 m/s^2
    return 0.5 + _cumtrapz(accel)


CASES = {
    "straight_25mps": lambda: _bicycle(lambda t: 25.0, lambda t: 0.0),
    "curve_R300_20mps": lambda: _bicycle(lambda t: 20.0, lambda t: 1 / 300),
    "curve_R50_8mps": lambda: _bicycle(lambda t: 8.0, lambda t: -1 / 50),
    # 12 m/s, 3 m/s^2 from t0+0.5 s: stopped at t0+4.5 s and stays stopped, on an R = 150 m curve.
    "brake_to_stop": lambda: _bicycle(
        lambda t: np.clip(12 - 3 * np.clip(t - 0.5, 0, None), 0, None), lambda t: 1 / 150
    ),
    "accel_from_low_speed": lambda: _bicycle(_accel_from_low_speed, lambda t: 1 / 80),
    "lane_change_3.66m": _lane_change,
    # 8 m/s -> stop over 3 s, wait 1 s, -> 4 m/s by t0+6.4 s, on an R = 100 m right curve.
    "stop_and_go": lambda: _bicycle(
        lambda t: np.where(t < 3.5, 8 * (1 - _smoothstep(t / 3)), 4 * _smoothstep((t - 4) / 2.4)),
        lambda t: -1 / 100,
    ),
    # piecewise-constant acceleration (kinks in speed): -2.5 m/s^2 to a stop, wait, then +1.5 m/s^2.
    "stop_and_go_sharp": lambda: _bicycle(
        lambda t: np.clip(7 - 2.5 * np.clip(t - 0.3, 0, None), 0, None) + 1.5 * np.clip(t - 4.5, 0, None),
        lambda t: 0.0,
    ),
    "standstill": lambda: _bicycle(lambda t: 0.0, lambda t: 0.0),
    "reversing_R20": lambda: _bicycle(lambda t: -2.0, lambda t: 1 / 20),
    # tight turn whose yaw passes +-pi (the logged yaw wraps)
    "yaw_wraps_past_pi": lambda: _bicycle(lambda t: 6.0, lambda t: 1 / 10),
}


def _errors(pred: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    d = (pred[..., :2] - truth[..., :2]).norm(dim=-1)
    return float(d.mean()), float(d[..., -1].max())


# ----------------------------------------------------------------------------------------------
# round trip D(T(Y)) on logged-like trajectories
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("case", list(CASES))
def test_round_trip_reproduces_trajectory(case, dtype, record_property):
    history, future = (x.to(dtype) for x in _window(*CASES[case]()))
    v0 = estimate_v0(history)
    actions = trajectory_to_actions(future, v0)
    assert actions.shape == (N_FUTURE, 2) and actions.dtype == dtype
    assert torch.isfinite(actions).all()
    recon = actions_to_trajectory(actions, v0)
    ade, fde = _errors(recon.double(), future.double())
    record_property("ade_m", ade)
    record_property("fde_m", fde)
    print(f"round trip {case:22s} {dtype}: v0={float(v0):8.4f} m/s  ADE={ade:.4f} m  FDE={fde:.4f} m")
    assert ade <= ADE_MAX and fde <= FDE_MAX, (case, ade, fde)


def test_round_trip_batched_matches_single_and_actions_are_plausible():
    windows = [_window(*CASES[c]()) for c in CASES]
    history = torch.stack([h for h, _ in windows])
    future = torch.stack([f for _, f in windows])
    v0 = estimate_v0(history)
    actions = trajectory_to_actions(future, v0)
    for i, (h, f) in enumerate(windows):
        torch.testing.assert_close(actions[i], trajectory_to_actions(f, estimate_v0(h)), rtol=1e-6, atol=1e-6)
    accel, curv = NATIVE_NORM.denormalize(actions)
    assert accel.abs().max() < 6.0  # m/s^2: nothing beyond the generated ones (max 5)
    assert curv.abs().max() < 0.12  # 1/m: tightest generated turn is R = 10 m
    ade, fde = _errors(actions_to_trajectory(actions, v0), future)
    assert ade <= ADE_MAX and fde <= FDE_MAX


@pytest.mark.parametrize("dv", [-0.3, 0.3])
def test_round_trip_absorbs_a_v0_error(dv):
    """T and D share v0, so a noisy v0 estimate changes the targets, not the reconstruction."""
    for case in ("lane_change_3.66m", "brake_to_stop", "stop_and_go"):
        history, future = _window(*CASES[case]())
        v0 = estimate_v0(history) + dv
        ade, fde = _errors(actions_to_trajectory(trajectory_to_actions(future, v0), v0), future)
        assert ade <= ADE_MAX and fde <= FDE_MAX, (case, ade, fde)


def test_stopped_vehicle_curvature_is_regularized_not_blown_up():
    history, future = _window(*CASES["brake_to_stop"]())
    actions = trajectory_to_actions(future, estimate_v0(history))
    _, curv = NATIVE_NORM.denormalize(actions)
    moving, stopped = curv[:40], curv[46:]  # stop at t0+4.5 s = step 45
    assert stopped.abs().max() <= moving.abs().max() + 1e-6  # pulled toward its neighbours / 0
    assert (stopped >= -1e-6).all()  # no sign flip from dividing by a tiny arc length

    # fully stopped, a few cm of pose jitter: no division blow-up, nothing moves far
    gen = torch.Generator().manual_seed(1)
    jitter = torch.zeros(64, N_FUTURE, 3, dtype=torch.float64)
    jitter[..., :2] += 0.01 * torch.randn(64, N_FUTURE, 2, generator=gen, dtype=torch.float64)
    jitter[..., 2] += 0.003 * torch.randn(64, N_FUTURE, generator=gen, dtype=torch.float64)
    actions = trajectory_to_actions(jitter, torch.zeros(64, dtype=torch.float64))
    accel, curv = NATIVE_NORM.denormalize(actions)
    assert torch.isfinite(actions).all()
    assert curv.abs().max() < 0.2 and accel.abs().max() < 1.5
    assert actions_to_trajectory(actions, 0.0)[..., :2].norm(dim=-1).max() < 0.1

    # exactly stopped: zero acceleration and zero curvature
    a0, k0 = NATIVE_NORM.denormalize(trajectory_to_actions(torch.zeros(N_FUTURE, 3), 0.0))
    assert a0.abs().max() < 1e-6 and k0.abs().max() < 1e-6


@settings(max_examples=25, deadline=None)
@given(
    v_start=st.floats(0.0, 30.0),
    accel=st.floats(-1.5, 1.0),
    curv=st.floats(-0.02, 0.02),
    curv_rate=st.floats(-0.002, 0.002),
)
def test_round_trip_property(v_start, accel, curv, curv_rate):
    t, poses = _bicycle(
        lambda t: np.clip(v_start + accel * (t - T_START), 0.0, None),
        lambda t: curv + curv_rate * (t - T_START),
    )
    history, future = _window(t, poses)
    v0 = estimate_v0(history)
    ade, fde = _errors(actions_to_trajectory(trajectory_to_actions(future, v0), v0), future)
    assert ade <= ADE_MAX and fde <= FDE_MAX


# ----------------------------------------------------------------------------------------------
# the decoder D
# ----------------------------------------------------------------------------------------------


def test_decoder_matches_closed_form_arc():
    """a = 0, constant kappa: heading is exactly linear, positions lie on the circle."""
    v0, kappa = 10.0, 1 / 40
    actions = NATIVE_NORM.normalize(
        torch.zeros(N_FUTURE, dtype=torch.float64), torch.full((N_FUTURE,), kappa)
    )
    poses, speed = actions_to_trajectory(actions, torch.tensor(v0, dtype=torch.float64), return_speed=True)
    t = DT * torch.arange(1, N_FUTURE + 1, dtype=torch.float64)
    psi = kappa * v0 * t
    torch.testing.assert_close(poses[:, 2], psi)
    torch.testing.assert_close(speed, torch.full_like(t, v0))
    circle = torch.stack((torch.sin(psi) / kappa, (1 - torch.cos(psi)) / kappa), -1)
    assert (poses[:, :2] - circle).norm(dim=-1).max() < 4e-3  # trapezoid-rule error only (~3 mm)


def test_decoder_follows_the_recurrence():
    gen = torch.Generator().manual_seed(0)
    actions = torch.randn(3, N_FUTURE, 2, generator=gen, dtype=torch.float64)
    v0 = torch.tensor([0.0, 5.0, -1.0], dtype=torch.float64)
    poses, speed = actions_to_trajectory(actions, v0, return_speed=True)
    a, k = NATIVE_NORM.denormalize(actions)
    x = y = th = torch.zeros(3, dtype=torch.float64)
    v = v0
    for i in range(N_FUTURE):  # the literal step-by-step model
        v_next = v + a[:, i] * DT
        th_next = th + k[:, i] * v * DT + k[:, i] * a[:, i] * DT**2 / 2
        x = x + DT / 2 * (v * torch.cos(th) + v_next * torch.cos(th_next))
        y = y + DT / 2 * (v * torch.sin(th) + v_next * torch.sin(th_next))
        v, th = v_next, th_next
        torch.testing.assert_close(poses[:, i], torch.stack((x, y, th), -1))
        torch.testing.assert_close(speed[:, i], v)


def test_decoder_gradcheck():
    gen = torch.Generator().manual_seed(0)
    actions = torch.randn(2, N_FUTURE, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    v0 = torch.tensor([3.0, 12.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, v: actions_to_trajectory(a, v), (actions, v0))
    assert torch.autograd.gradcheck(
        lambda a, v: actions_to_trajectory(a, v, return_speed=True)[1], (actions, v0)
    )


def test_decoder_float32_grad_flows():
    actions = torch.zeros(4, N_FUTURE, 2, requires_grad=True)
    poses = actions_to_trajectory(actions, torch.full((4,), 10.0))
    poses[..., :2].square().sum().backward()
    assert actions.grad is not None and torch.isfinite(actions.grad).all() and actions.grad.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# shapes and input validation
# ----------------------------------------------------------------------------------------------


def test_leading_dims_and_broadcasting():
    windows = [_window(*CASES[c]()) for c in ("straight_25mps", "curve_R50_8mps", "brake_to_stop")] * 2
    history = torch.stack([h for h, _ in windows]).reshape(2, 3, N_HISTORY, 3)
    future = torch.stack([f for _, f in windows]).reshape(2, 3, N_FUTURE, 3)
    v0 = estimate_v0(history)
    assert v0.shape == (2, 3)
    actions = trajectory_to_actions(future, v0)
    assert actions.shape == (2, 3, N_FUTURE, 2)
    poses, speed = actions_to_trajectory(actions, v0, return_speed=True)
    assert poses.shape == (2, 3, N_FUTURE, 3) and speed.shape == (2, 3, N_FUTURE)
    torch.testing.assert_close(poses[1, 2], actions_to_trajectory(actions[1, 2], v0[1, 2]))

    # unbatched with a Python float v0
    assert estimate_v0(history[0, 0]).shape == ()
    assert trajectory_to_actions(future[0, 0], 25.0).shape == (N_FUTURE, 2)
    assert actions_to_trajectory(actions[0, 0], 25.0).shape == (N_FUTURE, 3)

    # best-of-K: candidates (B, K, 64, 2) with v0 (B, 1)
    cands = actions.reshape(6, N_FUTURE, 2).unsqueeze(1).expand(6, 16, N_FUTURE, 2)
    out = actions_to_trajectory(cands, v0.reshape(6, 1))
    assert out.shape == (6, 16, N_FUTURE, 3)
    torch.testing.assert_close(out[:, 7], poses.reshape(6, N_FUTURE, 3))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_inputs_raise_naming_the_argument(bad):
    history = torch.zeros(5, N_HISTORY, 3)
    future = torch.zeros(5, N_FUTURE, 3)
    actions = torch.zeros(5, N_FUTURE, 2)
    v0 = torch.zeros(5)

    h = history.clone()
    h[3, 4, 0] = bad
    with pytest.raises(ValueError, match=r"history poses contain NaN/Inf at batch index 3"):
        estimate_v0(h)
    f = future.clone()
    f[3, 10, 2] = bad
    with pytest.raises(ValueError, match=r"future poses contain NaN/Inf at batch index 3"):
        trajectory_to_actions(f, v0)
    a = actions.clone()
    a[2, 0, 1] = bad
    with pytest.raises(ValueError, match=r"actions contain NaN/Inf at batch index 2"):
        actions_to_trajectory(a, v0)
    v = v0.clone()
    v[1] = bad
    with pytest.raises(ValueError, match=r"v0 contains NaN/Inf at batch index 1"):
        actions_to_trajectory(actions, v)
    with pytest.raises(ValueError, match=r"v0 contains NaN/Inf"):
        trajectory_to_actions(future, v)
    f2 = torch.zeros(2, 3, N_FUTURE, 3)
    f2[1, 2, 0, 0] = bad
    with pytest.raises(ValueError, match=r"future poses contain NaN/Inf at batch index \(1, 2\)"):
        trajectory_to_actions(f2, 0.0)


def test_wrong_shapes_raise():
    with pytest.raises(ValueError, match="history poses must have shape"):
        estimate_v0(torch.zeros(N_HISTORY - 1, 3))
    with pytest.raises(ValueError, match="future poses must have shape"):
        trajectory_to_actions(torch.zeros(N_FUTURE, 2), 0.0)
    with pytest.raises(ValueError, match="actions must have shape"):
        actions_to_trajectory(torch.zeros(N_FUTURE + 1, 2), 0.0)


# ----------------------------------------------------------------------------------------------
# v0 estimate
# ----------------------------------------------------------------------------------------------


def test_estimate_v0_exact_cases():
    for case, v_true in (("straight_25mps", 25.0), ("curve_R50_8mps", 8.0), ("reversing_R20", -2.0)):
        history, _ = _window(*CASES[case]())
        assert abs(float(estimate_v0(history)) - v_true) < 2e-3, case
    history, _ = _window(*CASES["standstill"]())
    assert abs(float(estimate_v0(history))) < 1e-9
    # Changing acceleration inside the history: the near-constant-acceleration fit lags (the price of
    # its noise rejection, truckvla.actions), by a bounded amount. Accelerating from 0.5 m/s:
    history, _ = _window(*CASES["accel_from_low_speed"]())
    v_true = _accel_from_low_speed(_fine_time())[round(-T_START / FINE)]  # speed at t0
    assert abs(float(estimate_v0(history)) - v_true) < 0.25
    # a 2 m/s^2 braking onset 0.7 s before t0 reads high, never low:
    history, _ = _window(*_bicycle(lambda t: 20 - 2 * np.clip(t + 0.7, 0, None), lambda t: 0.0))
    assert 0.0 < float(estimate_v0(history)) - 18.6 < 0.4


@pytest.mark.parametrize("case,v_true", [("straight_25mps", 25.0), ("standstill", 0.0)])
def test_estimate_v0_robust_to_pose_noise(case, v_true):
    history, _ = _window(*CASES[case]())
    gen = torch.Generator().manual_seed(0)
    noisy = history.expand(512, N_HISTORY, 3).clone()
    # 7 cm: the along-track noise of the default logs' 3 ms stamp jitter at 25 m/s
    noisy[..., :2] += 0.07 * torch.randn(512, N_HISTORY, 2, generator=gen, dtype=torch.float64)
    noisy[..., 2] += 0.003 * torch.randn(512, N_HISTORY, generator=gen, dtype=torch.float64)
    v0 = estimate_v0(noisy)
    err = v0 - v_true
    print(f"estimate_v0 {case} 7 cm noise: bias={float(err.mean()):+.4f} std={float(err.std()):.4f} m/s")
    assert abs(float(err.mean())) < 0.03
    assert float(err.std()) < 0.2
    assert float(err.abs().max()) < 0.7


# ----------------------------------------------------------------------------------------------
# normalization
# ----------------------------------------------------------------------------------------------


def test_normalization_constants_round_trip():
    assert (MU_A, SIGMA_A, MU_K, SIGMA_K) == (0.0290, 0.6810, 0.000269, 0.02615)
    assert ActionNorm(mu_a=0.0290, sigma_a=0.6810, mu_k=0.000269, sigma_k=0.02615) == NATIVE_NORM
    with pytest.raises(AttributeError):
        NATIVE_NORM.mu_a = 1.0  # frozen
    gen = torch.Generator().manual_seed(0)
    accel = torch.randn(7, N_FUTURE, generator=gen, dtype=torch.float64)
    curv = 0.01 * torch.randn(7, N_FUTURE, generator=gen, dtype=torch.float64)
    x = NATIVE_NORM.normalize(accel, curv)
    assert x.shape == (7, N_FUTURE, 2)
    torch.testing.assert_close(x[..., 0], (accel - MU_A) / SIGMA_A)
    torch.testing.assert_close(x[..., 1], (curv - MU_K) / SIGMA_K)
    a2, k2 = NATIVE_NORM.denormalize(x)
    torch.testing.assert_close(a2, accel)
    torch.testing.assert_close(k2, curv)
    # a straight constant-speed drive encodes to the normalized zero (a = 0, k = 0)
    history, future = _window(*CASES["straight_25mps"]())
    actions = trajectory_to_actions(future, estimate_v0(history))
    zero = torch.tensor([-MU_A / SIGMA_A, -MU_K / SIGMA_K], dtype=torch.float64)
    torch.testing.assert_close(actions, zero.expand(N_FUTURE, 2), atol=1e-5, rtol=0)
