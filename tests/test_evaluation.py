"""The test protocol's parts: balanced windows, shared noise, one rollout serving several methods,
CTRV candidates, aggregation over seeds and per-scenario consistency."""

from __future__ import annotations

import math

import pytest
import torch

from truckvla.actions import actions_to_trajectory
from truckvla.config import ExpertConfig
from truckvla.contexts import TensorContexts
from truckvla.datasets import WindowSet
from truckvla.evaluation import (
    ExpertMethods,
    balanced_windows,
    candidate_noise,
    consistency,
    ctrv_trajectories,
    k1_scores,
    over_seeds,
    window_noise,
    window_t0,
)
from truckvla.expert import ActionExpert
from truckvla.flow import best_of
from truckvla.metrics import ade
from truckvla.steering import build_steering, steering_specs
from truckvla.timebase import N_FUTURE, N_HISTORY

ECFG = ExpertConfig(d_model=32, n_layers=1, n_heads=4, ffn_mult=2, n_fourier=4, sample_steps=10)
CTX_DIM, CTX_TOKENS = 8, 5


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny models (tests/conftest.py)


def windows(layout: dict[str, list[float]], speed: float = 20.0) -> WindowSet:
    """Straight constant-speed windows; layout: scenario id -> t0 of its windows."""
    ids, scenarios = [], []
    for scenario, t0s in layout.items():
        for t0 in t0s:
            ids.append(f"{scenario}@{t0:.1f}")
            scenarios.append(scenario)
    n = len(ids)
    t_hist = torch.arange(-(N_HISTORY - 1), 1) * 0.1
    t_fut = torch.arange(1, N_FUTURE + 1) * 0.1
    history = torch.zeros(n, N_HISTORY, 3)
    history[..., 0] = speed * t_hist
    future = torch.zeros(n, N_FUTURE, 3)
    future[..., 0] = speed * t_fut
    return WindowSet(
        tuple(ids),
        tuple(scenarios),
        tuple(s.split("-")[0] for s in scenarios),
        ("truck",) * n,
        history,
        future,
        torch.full((n,), speed),
        torch.zeros(n, N_FUTURE, 2),
    )


def contexts(ws: WindowSet) -> TensorContexts:
    g = torch.Generator().manual_seed(3)
    return TensorContexts(ws.window_ids, torch.randn(len(ws), CTX_TOKENS, CTX_DIM, generator=g))


def expert() -> ActionExpert:
    torch.manual_seed(0)
    return ActionExpert(ECFG, CTX_DIM).eval()


def test_balanced_windows_takes_the_same_count_per_scenario_spread_in_time_and_reports_the_short():
    ws = windows(
        {
            "accident-a": [1.5, 2.5, 10.5, 11.5, 3.5, 4.5],
            "construction-b": [1.5, 2.5, 3.5],
            "accident-c": [1.5],
        }
    )
    test, short = balanced_windows(ws, 3)
    assert short == {"accident-c": 1}
    by = {}
    for w, s in zip(test.window_ids, test.scenario_ids, strict=True):
        by.setdefault(s, []).append(window_t0(w))
    assert {s: len(v) for s, v in by.items()} == {"accident-a": 3, "construction-b": 3}
    # spread over the drive in time order (1.5, 3.5, 10.5), not over the ids' string order
    assert sorted(by["accident-a"]) == [1.5, 3.5, 10.5]
    with pytest.raises(ValueError, match="per_scenario"):
        balanced_windows(ws, 0)


def test_candidate_noise_is_shared_across_set_sizes_and_differs_across_seeds():
    a, b = candidate_noise(4, 16, seed=1), candidate_noise(4, 1, seed=1)
    assert a.shape == (4, 16, N_FUTURE, 2) and torch.equal(a[:, :1], b)
    assert torch.equal(a, candidate_noise(4, 16, seed=1))
    assert not torch.allclose(a, candidate_noise(4, 16, seed=2))
    assert not torch.allclose(a[:, 0], a[:, 1])


def test_a_window_noise_is_its_row_of_the_test_set_noise_whatever_the_set_size():
    full = candidate_noise(104, 16, seed=3)  # the default profile's test set
    for i in (0, 1, 17, 103):
        assert torch.equal(window_noise(3, i, 16), full[i])
    assert torch.equal(window_noise(3, 5, 1), full[5, :1])
    with pytest.raises(ValueError, match="noise index must be >= 0"):
        window_noise(3, -1, 1)


def test_one_rollout_serves_the_expert_and_its_residuals_and_matches_best_of():
    ws = windows({"accident-a": [1.5, 2.5], "construction-b": [1.5, 2.5, 3.5]})
    ctx, e = contexts(ws), expert()
    fvs_spec, far_spec = steering_specs(
        "mlp", hidden_dim=ECFG.d_model, n_steps=ECFG.sample_steps, width=16, layers=2
    )
    torch.manual_seed(1)
    fvs, far = build_steering(fvs_spec), build_steering(far_spec)  # zero-initialized outputs
    methods = ExpertMethods(e, plain="sft", residuals={"far": far}, steered={"fvs": fvs}, alphas={"fvs": 1.0})
    noise = candidate_noise(len(ws), 4, seed=0)
    out = methods.predict(ws, ctx, noise, rows_per_call=8)  # 2 windows per call: chunking is exercised
    assert set(out) == {"sft", "far", "fvs"} and out["sft"].shape == (len(ws), 4, N_FUTURE, 3)
    with torch.no_grad():
        reference = best_of(e, ctx.get(ws.window_ids), noise)
    expected = actions_to_trajectory(reference, ws.v0[:, None])
    assert torch.allclose(out["sft"], expected, atol=1e-5)
    # zero-initialized residual and steering leave the frozen rollout unchanged
    assert torch.allclose(out["far"], out["sft"], atol=1e-6) and torch.allclose(
        out["fvs"], out["sft"], atol=1e-6
    )


def test_k1_scores_equal_candidate_zero_of_the_best_of_set():
    ws = windows({"accident-a": [1.5, 2.5], "construction-b": [1.5, 2.5]})
    ctx, e = contexts(ws), expert()
    methods = ExpertMethods(e, plain="m")
    scores = k1_scores(methods, ws, ctx, seeds=(0, 1))["m"]
    sixteen = methods.predict(ws, ctx, candidate_noise(len(ws), 16, seed=0))["m"]
    seed0 = float(ade(sixteen[:, 0], ws.future).mean())
    one = methods.predict(ws, ctx, candidate_noise(len(ws), 1, seed=0))["m"]
    assert math.isclose(float(ade(one[:, 0], ws.future).mean()), seed0, rel_tol=1e-5)
    assert scores["ade@6.4s"]["std"] > 0 and math.isfinite(scores["ade@6.4s"]["mean"])


def test_ctrv_candidates_repeat_the_exact_constant_speed_prediction():
    ws = windows({"accident-a": [1.5]}, speed=25.0)
    pred = ctrv_trajectories(ws, 16)
    assert pred.shape == (1, 16, N_FUTURE, 3)
    assert torch.allclose(pred[0, 7], ws.future[0], atol=1e-4)
    assert torch.equal(pred[:, 0], pred[:, 15])


def test_over_seeds_gives_mean_and_sample_std():
    out = over_seeds([{"ade": 1.0, "fde": 2.0}, {"ade": 3.0, "fde": 2.0}])
    assert out["ade"] == {"mean": 2.0, "std": math.sqrt(2.0)} and out["fde"]["std"] == 0.0


def test_consistency_counts_wins_and_the_mean_reduction_per_family():
    ref = {"a1": 2.0, "a2": 4.0, "c1": 1.0}
    new = {"a1": 1.0, "a2": 5.0, "c1": 0.5}
    fam = {"a1": "accident", "a2": "accident", "c1": "construction"}
    out = consistency(new, ref, fam)
    assert out["wins"] == 2 and out["scenarios"] == 3
    assert out["by_family"]["accident"] == {
        "scenarios": 2,
        "wins": 1,
        "mean_reduction_pct": (50.0 - 25.0) / 2,
    }
    assert out["by_family"]["construction"]["mean_reduction_pct"] == 50.0
    assert math.isclose(out["mean_reduction_pct"], (50.0 - 25.0 + 50.0) / 3)
    with pytest.raises(ValueError, match="no common"):
        consistency({"x": 1.0}, {"y": 1.0}, {"x": "f", "y": "f"})
