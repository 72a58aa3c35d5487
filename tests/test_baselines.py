"""Checks of the CTRV baseline (docs/protocol.md#ctrv-baseline) against hand-derived closed forms."""

from __future__ import annotations

import math

import pytest
import torch

from truckvla.baselines import ctrv_estimate, ctrv_predict, ctrv_propagate

F64 = torch.float64
T_HIST = torch.arange(-15, 1, dtype=F64) * 0.1  # 16 poses, t0 - 1.5 s .. t0
T_FUT = torch.arange(1, 65, dtype=F64) * 0.1  # 64 poses, t0 + 0.1 .. t0 + 6.4 s


def _arc(v: float, w: float, t: torch.Tensor) -> torch.Tensor:
    """Exact CTRV poses [len(t), 3] through the origin (yaw 0) at t = 0."""
    if w == 0.0:
        return torch.stack((v * t, torch.zeros_like(t), torch.zeros_like(t)), dim=-1)
    return torch.stack((v * torch.sin(w * t) / w, v * (1 - torch.cos(w * t)) / w, w * t), dim=-1)


def _to_world(poses: torch.Tensor, x0=120.0, y0=-45.0, yaw0=2.5) -> torch.Tensor:
    """Express t0-frame poses in a world frame where the t0 pose is (x0, y0, yaw0)."""
    c, s = math.cos(yaw0), math.sin(yaw0)
    x = x0 + c * poses[..., 0] - s * poses[..., 1]
    y = y0 + s * poses[..., 0] + c * poses[..., 1]
    return torch.stack((x, y, poses[..., 2] + yaw0), dim=-1)


def test_constant_speed_straight_is_exact():
    hist = _to_world(_arc(8.0, 0.0, T_HIST))  # arbitrary world frame: output must be in the t0 frame
    pred = ctrv_predict(hist, T_HIST)
    assert pred.shape == (64, 3) and pred.dtype == F64
    torch.testing.assert_close(pred, _arc(8.0, 0.0, T_FUT), atol=1e-6, rtol=0)
    assert pred[-1, 0].item() == pytest.approx(51.2, abs=1e-6)  # 8 m/s * 6.4 s


def test_constant_turn_matches_analytic_arc():
    v, w, dt = 12.0, 0.2, 0.1
    hist = _to_world(_arc(v, w, T_HIST))
    speed, yaw_rate = ctrv_estimate(hist, T_HIST)
    # Specified estimator: chord length / dt along the midpoint heading = v sin(w dt/2) / (w dt/2).
    v_chord = v * math.sin(w * dt / 2) / (w * dt / 2)
    assert speed.item() == pytest.approx(v_chord, abs=1e-9)
    assert yaw_rate.item() == pytest.approx(w, abs=1e-9)
    pred = ctrv_predict(hist, T_HIST)
    torch.testing.assert_close(pred, _arc(v_chord, w, T_FUT), atol=1e-6, rtol=0)
    # ... and the chord bias against the true arc stays at the millimetre level over 6.4 s.
    assert (pred[:, :2] - _arc(v, w, T_FUT)[:, :2]).norm(dim=-1).max().item() < 2e-3
    # Left turn: positive yaw rate moves the truck to +y and turns it CCW.
    assert pred[-1, 1].item() > 0 and pred[-1, 2].item() == pytest.approx(w * 6.4)


def test_uneven_intervals_use_actual_dt():
    # A slow, jittery log: median interval 0.12 s, not the nominal 0.1 s.
    intervals = torch.tensor([0.12, 0.08, 0.12, 0.15, 0.12, 0.1, 0.12, 0.11, 0.12, 0.13, 0.12, 0.09, 0.12,
                              0.14, 0.12], dtype=F64)
    t = torch.cat((torch.zeros(1, dtype=F64), intervals.cumsum(0)))
    t = t - t[-1]  # last pose at t0 = 0
    hist = _to_world(_arc(5.0, 0.0, t))
    speed, _ = ctrv_estimate(hist, t)
    assert speed.item() == pytest.approx(5.0, abs=1e-12)
    # Assuming the nominal 0.1 s interval would read median(5 * interval / 0.1) = 6 m/s.
    assert ctrv_estimate(hist, T_HIST)[0].item() == pytest.approx(6.0, abs=1e-9)
    torch.testing.assert_close(ctrv_predict(hist, t), _arc(5.0, 0.0, T_FUT), atol=1e-6, rtol=0)
    # Yaw rate on an arc is exact for any interval pattern.
    _, yaw_rate = ctrv_estimate(_to_world(_arc(10.0, -0.3, t)), t)
    assert yaw_rate.item() == pytest.approx(-0.3, abs=1e-12)


def test_median_is_robust_to_one_outlier_pair():
    gen = torch.Generator().manual_seed(0)
    clean = _arc(10.0, 0.0, T_HIST)
    noisy = clean.clone()
    noisy[:, :2] += 0.003 * torch.randn(16, 2, generator=gen, dtype=F64)
    noisy[:, 2] += 0.0005 * torch.randn(16, generator=gen, dtype=F64)
    noisy[8:, 0] += 2.0  # a 2 m localisation jump: one pair reads 30 m/s
    noisy[8:, 2] += 0.2  # ... and a 0.2 rad heading jump: one pair reads ~2 rad/s
    speed, yaw_rate = ctrv_estimate(noisy, T_HIST)
    assert abs(speed.item() - 10.0) < 0.1
    assert abs(yaw_rate.item()) < 0.02
    truth = _arc(10.0, 0.0, T_FUT)[:, :2]
    err = (ctrv_predict(noisy, T_HIST)[:, :2] - truth).norm(dim=-1)
    assert err.max().item() < 1.0
    # The same per-pair estimates averaged instead: ~11.2 m/s and ~0.13 rad/s, tens of metres off.
    dyaw = noisy[1:, 2] - noisy[:-1, 2]
    mid = noisy[:-1, 2] + dyaw / 2
    disp = noisy[1:, :2] - noisy[:-1, :2]
    v_mean = ((disp[:, 0] * mid.cos() + disp[:, 1] * mid.sin()) / 0.1).mean()
    assert v_mean.item() > 11.0
    err_mean = (ctrv_propagate(v_mean, (dyaw / 0.1).mean())[:, :2] - truth).norm(dim=-1)
    assert err_mean.max().item() > 10.0


def test_reversing_gives_negative_speed():
    hist = _to_world(_arc(-3.0, 0.0, T_HIST), yaw0=-1.0)  # yaw forward, moving backward
    speed, yaw_rate = ctrv_estimate(hist, T_HIST)
    assert speed.item() == pytest.approx(-3.0, abs=1e-12)
    assert yaw_rate.item() == pytest.approx(0.0, abs=1e-12)
    pred = ctrv_predict(hist, T_HIST)
    torch.testing.assert_close(pred, _arc(-3.0, 0.0, T_FUT), atol=1e-6, rtol=0)
    assert pred[-1, 0].item() == pytest.approx(-19.2, abs=1e-6)
    # Reversing on an arc: exact arc with the (negative) chord speed.
    v, w = -2.0, 0.15
    pred = ctrv_predict(_arc(v, w, T_HIST), T_HIST)
    v_chord = v * math.sin(w * 0.05) / (w * 0.05)
    torch.testing.assert_close(pred, _arc(v_chord, w, T_FUT), atol=1e-6, rtol=0)
    assert pred[-1, 0].item() < 0


def test_straight_line_limit_is_continuous():
    v = torch.tensor(25.0, dtype=F64)
    p0 = ctrv_propagate(v, torch.tensor(0.0, dtype=F64))
    p1 = ctrv_propagate(v, torch.tensor(1e-7, dtype=F64))
    assert (p0 - p1).abs().max().item() < 1e-5
    torch.testing.assert_close(p0, _arc(25.0, 0.0, T_FUT), atol=1e-9, rtol=0)
    # Across the 1e-6 rad/s threshold the jump is below v w t^2 / 2 ~ 0.5 mm.
    below = ctrv_propagate(v, torch.tensor(0.999e-6, dtype=F64))
    above = ctrv_propagate(v, torch.tensor(1.001e-6, dtype=F64))
    assert (below - above).abs().max().item() < 1e-3
    # Just above the threshold the closed form is accurate even in float32.
    p32 = ctrv_propagate(torch.tensor(25.0), torch.tensor(2e-6))
    p64 = ctrv_propagate(v, torch.tensor(2e-6, dtype=F64))
    assert (p32.double() - p64).abs().max().item() < 1e-4


def test_batched_matches_single_windows():
    hists = torch.stack([_to_world(_arc(v, w, T_HIST), yaw0=y0)
                         for v, w, y0 in [(8.0, 0.0, 0.3), (12.0, 0.2, -2.0), (-3.0, -0.1, 3.0)]])
    batch = ctrv_predict(hists.reshape(3, 1, 16, 3), T_HIST.expand(3, 1, 16))
    assert batch.shape == (3, 1, 64, 3)
    for i in range(3):
        torch.testing.assert_close(batch[i, 0], ctrv_predict(hists[i], T_HIST))


def test_bad_inputs_raise():
    hist = _arc(5.0, 0.0, T_HIST)
    with pytest.raises(ValueError, match=r"\(15,\).*\(16, 3\)"):
        ctrv_predict(hist, T_HIST[:15])
    with pytest.raises(ValueError, match=r"\(16, 2\)"):
        ctrv_predict(hist[:, :2], T_HIST)
    with pytest.raises(ValueError, match="increasing"):
        ctrv_predict(hist, T_HIST.flip(0))


def test_absolute_float64_timestamps_with_float32_poses():
    hist = _arc(8.0, 0.1, T_HIST).float()
    t_abs = T_HIST + 1.7e9  # epoch seconds: float32 could not hold 0.1 s steps
    pred = ctrv_predict(hist, t_abs)
    assert pred.dtype == torch.float32
    torch.testing.assert_close(pred.double(), ctrv_predict(hist.double(), T_HIST), atol=1e-3, rtol=0)
