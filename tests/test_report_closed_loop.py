"""The report's closed-loop section on the session's smoke study (tests/conftest.py): Table IV, the rank
agreement of ADE, non-reactive and closed-loop Truck-PDMS, and the worst-drive figure, each checked
against the closed_loop, score and eval stages' own files."""

from __future__ import annotations

import csv
import json
import math

import matplotlib.image
import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.stats import spearmanr

from stages.lib.catalog import CATALOG, EXPERT_DRIVER
from stages.lib.common import StageError
from stages.lib.report_closed_loop import closed_loop_figure, read_closed_loop
from truckvla.logs.mcap_reader import read_log

METHODS = [EXPERT_DRIVER, *(m.name for m in CATALOG)]
MODELS = METHODS[1:]
COLUMNS = ("pdms", "collision", "closed_intrusion_m2", "road_edge_m2", "device_strikes", "device_clearance_m",
           "progress_ratio", "comfort_violations")


@pytest.fixture(scope="module")
def study(smoke_study):
    root = smoke_study.root
    metrics = json.loads((root / "data/closed_loop/metrics.json").read_text())
    return {
        "root": root,
        "metrics": metrics,
        "seeds": metrics["protocol"]["seeds"],
        "scenarios": metrics["protocol"]["scenarios"],
        "drives": pq.read_table(root / "data/closed_loop/per_scenario.parquet").to_pylist(),
        "report": (root / "data/report/report.md").read_text(),
        "json": json.loads((root / "data/report/closed_loop.json").read_text()),
    }


def seed_mean(rows: list[dict], key: str, seeds: list[int]) -> float:
    """The mean over seeds of each seed's mean over its finite values."""
    per_seed = [np.mean(v) for s in seeds if (v := [r[key] for r in rows if r["seed"] == s and
                                                     math.isfinite(r[key])])]
    return float(np.mean(per_seed)) if per_seed else math.nan


def test_table4_lists_the_expert_then_every_model_with_the_closed_loops_means(study):
    root, seeds = study["root"], study["seeds"]
    with (root / "data/report/table4.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == METHODS
    for row in rows:
        drives = [d for d in study["drives"] if d["method"] == row["method"]]
        assert len(drives) == len(seeds) * len(study["scenarios"])
        for key in COLUMNS:
            expected = seed_mean(drives, key, seeds)
            assert (row[f"{key}_mean"] == "") == math.isnan(expected), (row["method"], key)
            if not math.isnan(expected):
                assert float(row[f"{key}_mean"]) == pytest.approx(expected), (row["method"], key)
            assert (row[f"{key}_std"] == "") == (len(seeds) < 2)
        assert 0.0 <= float(row["collision_mean"]) <= 1.0
    md = (root / "data/report/table4.md").read_text()
    lines = md.splitlines()
    assert lines[2].startswith("| Expert driver (reference) |") and "**" not in lines[2]
    assert ("±" in md) == (len(seeds) >= 2)
    best = max(float(r["pdms_mean"]) for r in rows[1:])  # the reference row is not ranked
    for line, row in zip(lines[3:], rows[1:], strict=True):
        pdms_cell = line.split(" | ")[1]
        assert pdms_cell.startswith("**") == (float(row["pdms_mean"]) == best), line
    assert "## Closed loop (Table IV)" in study["report"] and md in study["report"]
    family = (root / "data/report/table4_family.md").read_text()
    assert family in study["report"]
    families = {d["family"] for d in study["drives"]}
    assert {f"{f}: Truck-PDMS" for f in families} <= set(family.splitlines()[0].split(" | "))


def test_the_agreement_is_spearman_over_the_three_stages_files_on_the_closed_loops_scenarios(study):
    root, seeds, scenarios = study["root"], set(study["seeds"]), set(study["scenarios"])

    def means(rows, key):  # {(method, scenario): mean over the closed loop's seeds of the seed means}
        by = {}
        for r in rows:
            if r["seed"] in seeds and r["scenario_id"] in scenarios and r["method"] in MODELS:
                by.setdefault((r["method"], r["scenario_id"]), {}).setdefault(r["seed"], []).append(r[key])
        return {k: np.mean([np.mean(v) for v in per_seed.values()]) for k, per_seed in by.items()}

    values = {
        "ade": means(pq.read_table(root / "data/eval/per_scenario.parquet").to_pylist(), "ade@6.4s"),
        "open_loop_pdms": means(pq.read_table(root / "data/score/per_window.parquet").to_pylist(), "pdms"),
        "closed_loop_pdms": means(study["drives"], "pdms"),
    }
    keys = [(m, s) for m in MODELS for s in sorted(scenarios)]
    assert all(set(v) == set(keys) for v in values.values())
    result = study["json"]["agreement"]
    assert result["methods"] == MODELS and result["seeds"] == sorted(seeds)
    expected_sign = {"ade_vs_open_loop_pdms": -1, "ade_vs_closed_loop_pdms": -1,
                     "open_loop_pdms_vs_closed_loop_pdms": +1}
    assert {name: p["agreement_sign"] for name, p in result["pairs"].items()} == expected_sign
    for name, pair in result["pairs"].items():
        x, y = values[pair["x"]], values[pair["y"]]
        over_pairs = [x[k] for k in keys], [y[k] for k in keys]
        over_methods = ([np.mean([x[(m, s)] for s in scenarios]) for m in MODELS],
                        [np.mean([y[(m, s)] for s in scenarios]) for m in MODELS])
        for found, (a, b), n in ((pair["method_scenario"], over_pairs, len(keys)),
                                 (pair["methods"], over_methods, len(MODELS))):
            assert found["n"] == n, name
            if np.ptp(a) == 0 or np.ptp(b) == 0:
                assert found["rho"] is None, name
                continue
            assert found["rho"] == pytest.approx(spearmanr(a, b).statistic), name
            low, high = found["ci95"]
            assert -1.0 <= low <= high <= 1.0, name
            assert f"{found['rho']:+.3f} [{low:+.3f}, {high:+.3f}] (n = {n}" in study["report"], name
    assert "rho < 0" in study["report"] and "rho > 0" in study["report"]


def test_the_figure_draws_each_methods_worst_drive_from_its_log(study):
    root = study["root"]
    worst = study["json"]["worst_drives"]
    assert list(worst) == METHODS
    for method, chosen in worst.items():
        drives = [d for d in study["drives"] if d["method"] == method]
        first = min(drives, key=lambda d: (d["pdms"], -d["collision"],
                                           -(d["closed_intrusion_m2"] + d["road_edge_m2"]), d["scenario_id"],
                                           d["seed"]))
        assert (chosen["scenario_id"], chosen["seed"]) == (first["scenario_id"], first["seed"]), method
        assert chosen["pdms"] == min(d["pdms"] for d in drives)
        assert chosen["first_violation"] == first["first_violation"]
        assert (chosen["first_violation_t"] is None) == (not first["first_violation"])
        log = read_log(root / chosen["drive"], read_scene=False)
        assert log.metadata["closed_loop_policy"] == method
        assert (log.metadata["closed_loop_seed"], log.metadata["scenario_id"]) == (str(first["seed"]),
                                                                                  first["scenario_id"])
    image = matplotlib.image.imread(root / "data/report/closed_loop.png")
    assert image.shape[0] > 1000 and image.shape[1] > 1000  # a grid of a panel per method
    assert (image[..., :3] < 0.9).any(-1).mean() > 0.05  # drawn on, not a blank page
    assert "![closed loop](closed_loop.png)" in study["report"]


def test_a_missing_closed_loop_or_drive_names_the_stage_to_run(study, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(StageError, match=r"closed_loop/metrics.json not found: run the closed_loop stage"):
        read_closed_loop()
    drive = study["drives"][0]
    with pytest.raises(StageError, match=rf"drives/{drive['method']}/seed{drive['seed']}/"
                                         rf"{drive['scenario_id']}.mcap not found: re-run the closed_loop"):
        closed_loop_figure({drive["method"]: drive}, tmp_path / "closed_loop.png")
