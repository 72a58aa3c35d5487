"""Hand-computed checks of truckvla.metrics (the paper's evaluation protocol)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from truckvla import metrics as M

T = 64
STEPS = torch.arange(1, T + 1, dtype=torch.float64)  # pose index i = 1..64 (t = 0.1 i s)


def _traj(x, y, yaw=None):
    x = torch.as_tensor(x, dtype=torch.float64).expand(T)
    y = torch.as_tensor(y, dtype=torch.float64).expand(T)
    yaw = torch.zeros(T, dtype=torch.float64) if yaw is None else torch.as_tensor(yaw).expand(T)
    return torch.stack((x, y, yaw.to(torch.float64)), dim=-1)


def test_horizon_steps():
    assert [M.horizon_steps(h) for h in M.HORIZONS_S] == [10, 30, 64]
    with pytest.raises(ValueError):
        M.horizon_steps(6.5, 64)
    with pytest.raises(ValueError):
        M.horizon_steps(0.01)


def test_ade_fde_hand_computed_each_horizon():
    # Error at pose i is (0.06 i, 0.08 i): Euclidean 0.1 i m (3-4-5), so ADE@H = 0.1 * mean(1..n).
    gt = _traj(STEPS * 2.0, 1.0)
    pred = gt.clone()
    pred[:, 0] += 0.06 * STEPS
    pred[:, 1] += 0.08 * STEPS
    expected_ade = {1.0: 0.55, 3.0: 1.55, 6.4: 3.25}
    expected_fde = {1.0: 1.0, 3.0: 3.0, 6.4: 6.4}
    for h in M.HORIZONS_S:
        assert M.ade(pred, gt, h).item() == pytest.approx(expected_ade[h], abs=1e-12)
        assert M.fde(pred, gt, h).item() == pytest.approx(expected_fde[h], abs=1e-12)
    # Batched: a [2, 3] grid of windows, each with its own constant offset c -> ADE = FDE = c.
    c = torch.arange(6, dtype=torch.float64).reshape(2, 3)
    preds = gt.expand(2, 3, T, 3).clone()
    preds[..., 1] += c[..., None]
    torch.testing.assert_close(M.ade(preds, gt.expand(2, 3, T, 3)), c)
    torch.testing.assert_close(M.fde(preds[..., :2], gt.expand(2, 3, T, 3)), c)


def test_oracle_metrics_pick_candidates_independently():
    gt = _traj(STEPS, 0.0)
    a = gt.clone()  # perfect through 1 s, then 10 m off
    a[10:, 1] += 10.0
    b = gt.clone()  # 1 m off everywhere
    b[:, 1] += 1.0
    cands = torch.stack((a, b))  # [K=2, 64, 3]
    # Per candidate: ADE@1s a=0, b=1; ADE@3s a=20*10/30, b=1; ADE@6.4s a=54*10/64=8.4375, b=1.
    assert M.min_ade(cands, gt, 1.0).item() == pytest.approx(0.0)
    assert M.min_ade(cands, gt, 3.0).item() == pytest.approx(1.0)
    assert M.min_ade(cands, gt, 6.4).item() == pytest.approx(1.0)
    assert M.min_fde(cands, gt, 6.4).item() == pytest.approx(1.0)
    # Choosing one candidate by ADE@6.4s (b) would give ADE@1s = 1, not the oracle 0.
    assert M.ade(b, gt, 1.0).item() == pytest.approx(1.0)
    assert M.ade(a, gt, 6.4).item() == pytest.approx(8.4375)

    # Batched over windows with the candidate order swapped in the second window, plus K=3.
    wins = torch.stack((torch.stack((a, b, b + 5)), torch.stack((b + 5, b, a))))  # [2, 3, 64, 3]
    out = M.oracle_metrics(wins, gt.expand(2, T, 3))
    assert tuple(out) == M.ORACLE_METRIC_KEYS
    assert tuple(out) == ("min_ade@1s", "min_ade@3s", "min_ade@6.4s", "min_fde@6.4s")
    torch.testing.assert_close(out["min_ade@1s"], torch.zeros(2, dtype=torch.float64))
    for key in ("min_ade@3s", "min_ade@6.4s", "min_fde@6.4s"):
        torch.testing.assert_close(out[key], torch.ones(2, dtype=torch.float64))
    # Equal to the independent per-metric minimum over per-candidate values.
    per_cand = M.ade(wins, gt.expand(2, 3, T, 3), 1.0)
    torch.testing.assert_close(out["min_ade@1s"], per_cand.min(dim=-1).values)


def test_lateral_longitudinal_on_gt_heading_90_deg():
    # Logged truck drives along +y (yaw 90 deg); prediction is offset (+0.5 x, +2.0 y).
    # Along the heading (0, 1): longitudinal 2.0 m; across it: lateral 0.5 m (to the right).
    gt = _traj(0.0, STEPS, torch.tensor(math.pi / 2, dtype=torch.float64))
    pred = gt.clone()
    pred[:, 0] += 0.5
    pred[:, 1] += 2.0
    lat, lon = M.lateral_longitudinal_ade(pred, gt)
    assert lat.item() == pytest.approx(0.5, abs=1e-12)
    assert lon.item() == pytest.approx(2.0, abs=1e-12)
    # Through 1 s only, with a 2-coordinate prediction: the same constant offsets.
    lat1, lon1 = M.lateral_longitudinal_ade(pred[:, :2], gt, 1.0)
    assert (lat1.item(), lon1.item()) == pytest.approx((0.5, 2.0), abs=1e-12)


def test_lateral_longitudinal_uses_per_step_heading():
    # gt heads 0 for the first 32 steps and 90 deg for the last 32; constant error (1, 0):
    # longitudinal on the first half, lateral on the second -> lat = lon = 0.5.
    yaw = torch.cat((torch.zeros(32), torch.full((32,), math.pi / 2, dtype=torch.float64)))
    gt = _traj(STEPS, 0.0, yaw)
    pred = gt.clone()
    pred[:, 0] += 1.0
    lat, lon = M.lateral_longitudinal_ade(pred, gt)
    assert (lat.item(), lon.item()) == pytest.approx((0.5, 0.5), abs=1e-12)


def test_final_heading_error_wraps():
    deg = math.radians
    pred_yaw = torch.tensor([deg(179), deg(-179), deg(370), 0.0, deg(30)], dtype=torch.float64)
    gt_yaw = torch.tensor([deg(-179), deg(179), deg(10), deg(180), deg(-45)], dtype=torch.float64)
    pred = torch.zeros(5, T, 3, dtype=torch.float64)
    gt = torch.zeros(5, T, 3, dtype=torch.float64)
    pred[:, -1, 2], gt[:, -1, 2] = pred_yaw, gt_yaw
    pred[:, :-1, 2] = 1.0  # earlier poses must not matter
    err = M.final_heading_error_deg(pred, gt)
    torch.testing.assert_close(err, torch.tensor([2.0, 2.0, 0.0, 180.0, 75.0], dtype=torch.float64))
    assert bool(((err >= 0) & (err <= 180)).all())


def test_window_metrics_keys_and_values():
    gt = _traj(STEPS, 0.0)
    pred = gt.clone()
    pred[:, 1] += 3.0  # pure lateral 3 m offset
    pred[-1, 2] = math.radians(10)
    out = M.window_metrics(pred.expand(4, T, 3), gt.expand(4, T, 3))
    assert tuple(out) == M.WINDOW_METRIC_KEYS
    assert tuple(out) == (
        "ade@1s", "ade@3s", "ade@6.4s", "fde@6.4s", "lat_ade@6.4s", "lon_ade@6.4s", "heading_err_deg"
    )
    expected = {"ade@1s": 3.0, "ade@3s": 3.0, "ade@6.4s": 3.0, "fde@6.4s": 3.0,
                "lat_ade@6.4s": 3.0, "lon_ade@6.4s": 0.0, "heading_err_deg": 10.0}
    for k, v in expected.items():
        assert out[k].shape == (4,)
        torch.testing.assert_close(out[k], torch.full((4,), v, dtype=torch.float64))


def test_scenario_equal_mean_vs_plain_mean():
    ids = ["a", "a", "b", "a", "a"]  # scenario "a" has 4 windows, "b" has 1
    values = torch.tensor([1.0, 1.0, 5.0, 1.0, 1.0])
    assert M.per_scenario_means(values, ids) == {"a": 1.0, "b": 5.0}
    assert M.scenario_equal_mean(values, ids) == pytest.approx(3.0)
    assert values.mean().item() == pytest.approx(1.8)  # the plain mean weighs "a" 4x
    # Balanced counts: equals the plain mean.
    assert M.scenario_equal_mean([1.0, 2.0, 3.0, 6.0], ["x", "x", "y", "y"]) == pytest.approx(3.0)
    agg = M.aggregate_windows({"ade@6.4s": values, "fde@6.4s": 2 * values}, ids)
    assert agg == pytest.approx({"ade@6.4s": 3.0, "fde@6.4s": 6.0})
    with pytest.raises(ValueError, match=r"\(5,\)"):
        M.scenario_equal_mean(values, ids[:4])
    with pytest.raises(ValueError):
        M.scenario_equal_mean([], [])


def test_mean_std_over_seeds_matches_numpy_ddof1():
    seeds = [1.25, 1.5, 1.0, 2.0]
    mean, std = M.mean_std(torch.tensor(seeds))
    assert mean == pytest.approx(np.mean(seeds))
    assert std == pytest.approx(np.std(seeds, ddof=1))
    mean1, std1 = M.mean_std([0.7])
    assert mean1 == pytest.approx(0.7) and math.isnan(std1)
    with pytest.raises(ValueError):
        M.mean_std([])


def test_shape_errors_name_both_shapes():
    gt = torch.zeros(4, T, 3)
    with pytest.raises(ValueError, match=r"\(4, 63, 3\).*\(4, 64, 3\)"):
        M.ade(torch.zeros(4, 63, 3), gt)
    with pytest.raises(ValueError, match=r"\(3, 64, 2\).*\(4, 64, 3\)"):
        M.fde(torch.zeros(3, T, 2), gt)
    with pytest.raises(ValueError, match=r"\(4, 64, 1\).*\(4, 64, 3\)"):
        M.ade(torch.zeros(4, T, 1), gt)
    with pytest.raises(ValueError, match=r"\(4, 16, 32, 3\).*\(4, 64, 3\)"):
        M.min_ade(torch.zeros(4, 16, 32, 3), gt)
    with pytest.raises(ValueError, match=r"\(5, 16, 64, 3\).*\(4, 64, 3\)"):
        M.oracle_metrics(torch.zeros(5, 16, T, 3), gt)
    with pytest.raises(ValueError, match=r"\(4, 64, 2\).*\(4, 64, 3\)"):
        M.window_metrics(torch.zeros(4, T, 2), gt)
    with pytest.raises(ValueError, match=r"\(4, 64, 2\)"):
        M.lateral_longitudinal_ade(gt, gt[..., :2])


def test_ci95_is_the_student_t_interval_of_the_mean():
    mean, low, high = M.ci95([1.0, 2.0, 3.0])  # sd 1, t(0.975, 2) = 4.30265
    assert mean == 2.0
    assert math.isclose(high - mean, 4.302653 / math.sqrt(3), rel_tol=1e-5)
    assert math.isclose(mean - low, high - mean)
    one = M.ci95([5.0])
    assert one[0] == 5.0 and math.isnan(one[1]) and math.isnan(one[2])  # one number has no interval
