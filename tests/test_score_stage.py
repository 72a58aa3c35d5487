"""The score stage end to end on a workspace of real logs: drives the world simulator wrote, a log by
another tool without scene ground truth (tests/foreign_logs.py), their windows as ingest cuts them,
and eval's files holding the CTRV baseline's predictions for two seeds."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import yaml
from foreign_logs import Drive as ForeignDrive
from foreign_logs import write_foxglove
from safetensors.torch import load_file, save_file

import stages.score
from stages.lib.catalog import CTRV
from stages.lib.common import StageError
from truckvla.baselines import ctrv_predict
from truckvla.config import load_params
from truckvla.logs.mcap_reader import read_log
from truckvla.logs.windows import make_windows
from truckvla.metrics import window_metrics
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("score_stage")
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["profile"] = "smoke"
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    p = load_params(root / "params.yaml")
    logs = root / "data/raw/synth/test"
    logs.mkdir(parents=True)
    for spec in scenario_specs("test", {"construction": 2, "accident": 2}, "truck", 10.0, base_seed=77):
        drive = simulate(spec)
        rig = CameraRig.for_vehicle("truck", width=64, height=48)
        write_drive_mcap(drive, render_drive_jpeg(drive, rig), logs / f"{spec.scenario_id}.mcap",
                         pose_jitter_s=0.003, rig=rig)
    write_foxglove(logs / "fleet-0001.mcap", ForeignDrive(seed=3),
                   metadata={"scenario_id": "fleet-0001", "family": "construction", "vehicle": "truck"})
    rows = []
    for path in sorted(logs.glob("*.mcap")):
        log = read_log(path, read_scene=False)
        rows += make_windows(log, p.ingest.window, "test", dict(p.ingest.topics.cameras)).rows
    (root / "data/windows").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "data/windows/windows.parquet")

    # eval's outputs, for CTRV (the one method eval computes without a model)
    history = torch.tensor([r["history"] for r in rows], dtype=torch.float64).reshape(len(rows), -1, 3)
    future = torch.tensor([r["future"] for r in rows], dtype=torch.float32).reshape(len(rows), -1, 3)
    t_history = (torch.arange(-15, 1, dtype=torch.float64) * 0.1).expand(len(rows), -1)
    pred = ctrv_predict(history, t_history).float()
    ade = window_metrics(pred, future)["ade@6.4s"].tolist()
    ids = [r["window_id"] for r in rows]
    out = root / "data/eval"
    out.mkdir(parents=True)
    save_file({f"{CTRV.name}@seed{s}": pred.clone() for s in SEEDS}, str(out / "trajectories.safetensors"),
              metadata={"window_ids": json.dumps(ids)})
    pq.write_table(pa.Table.from_pylist([
        {"method": CTRV.name, "seed": s, "window_id": w, "ade@6.4s": a}
        for s in SEEDS for w, a in zip(ids, ade, strict=True)
    ]), out / "per_window.parquet")
    (out / "metrics.json").write_text(json.dumps({"protocol": {"seeds": list(SEEDS)}}))
    return root, rows


def without_score(root, tmp_path):
    """A copy of the workspace without the score stage's outputs."""
    copy = tmp_path / "ws"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("score"))
    return copy


def _run(root, monkeypatch):
    monkeypatch.chdir(root)
    stages.score.main()
    return json.loads((root / "data/score/metrics.json").read_text())


def test_the_score_stage_scores_every_rollout_and_lists_the_log_without_scene(workspace, monkeypatch):
    root, rows = workspace
    metrics = _run(root, monkeypatch)
    synthetic = [r for r in rows if not r["scenario_id"].startswith("fleet")]
    (unscorable,) = metrics["unscorable"]
    assert unscorable["scenario_id"] == "fleet-0001" and "no scene ground truth" in unscorable["reason"]
    # the synthetic logs were scored through the world's Lanelet2 maps, written with lanelet2's writer
    maps = sorted(path.name for path in (root / "data/score/maps").glob("*.osm"))
    assert maps == sorted({f"{r['scenario_id']}.osm" for r in synthetic})
    assert unscorable["windows"] == len(rows) - len(synthetic) > 0
    assert metrics["protocol"]["windows_scored"] == len(synthetic)
    assert metrics["protocol"]["seeds"] == list(SEEDS)
    assert metrics["sanity"]["logged_nc_dac_rate"] >= 0.95
    ctrv = metrics["methods"][CTRV.name]["all"]
    assert ctrv["pdms"]["seeds"] == 2 and ctrv["pdms"]["std"] == 0.0  # CTRV is deterministic
    assert 0.0 <= ctrv["pdms"]["mean"] <= 1.0
    table = pq.read_table(root / "data/score/per_window.parquet").to_pylist()
    assert len(table) == len(synthetic) * (1 + len(SEEDS))
    assert not any(r["window_id"].startswith("fleet") for r in table)
    for r in table:
        nc, dac, ttc, ep, c = (r[k] for k in ("nc", "dac", "ttc", "ep", "comfort"))
        assert r["pdms"] == pytest.approx(nc * dac * (5 * ttc + 5 * ep + 2 * c) / 12)
    rho = metrics["correlation"]["spearman_ade_pdms_windows"]
    assert rho["n"] == len(synthetic) * len(SEEDS[:1])
    assert (root / "data/score/footprints.png").stat().st_size > 10_000


def test_the_score_stage_is_deterministic(workspace, monkeypatch):
    root, _ = workspace
    _run(root, monkeypatch)
    first = str(pq.read_table(root / "data/score/per_window.parquet").to_pylist())  # NaN-safe
    _run(root, monkeypatch)
    assert str(pq.read_table(root / "data/score/per_window.parquet").to_pylist()) == first


def test_missing_eval_trajectories_name_the_file_and_the_fix(workspace, monkeypatch, tmp_path):
    root, _ = workspace
    copy = without_score(root, tmp_path)
    (copy / "data/eval/trajectories.safetensors").unlink()
    monkeypatch.chdir(copy)
    with pytest.raises(StageError, match=r"trajectories.safetensors is missing: run the eval stage"):
        stages.score.main()


def test_a_model_name_outside_the_catalog_is_refused(workspace, monkeypatch, tmp_path):
    root, rows = workspace
    copy = without_score(root, tmp_path)
    ids = json.dumps([r["window_id"] for r in rows])
    path = copy / "data/eval/trajectories.safetensors"
    save_file({"my-model@seed0": torch.zeros(len(rows), 64, 3)}, str(path), metadata={"window_ids": ids})
    monkeypatch.chdir(copy)
    with pytest.raises(StageError, match="'my-model@seed0' names no model"):
        stages.score.main()


def test_eval_windows_that_are_no_test_windows_name_the_stage_to_rerun(workspace, monkeypatch, tmp_path):
    root, rows = workspace
    copy = without_score(root, tmp_path)
    table = pq.read_table(copy / "data/windows/windows.parquet").to_pylist()
    pq.write_table(pa.Table.from_pylist(table[1:]), copy / "data/windows/windows.parquet")
    monkeypatch.chdir(copy)
    with pytest.raises(StageError, match=r"data/eval is older than the windows; re-run eval"):
        stages.score.main()


def test_a_plan_with_nan_waypoints_is_listed_and_the_rest_is_scored(workspace, monkeypatch, tmp_path):
    root, rows = workspace
    copy = without_score(root, tmp_path)
    path = copy / "data/eval/trajectories.safetensors"
    tensors = load_file(str(path))
    j = next(i for i, r in enumerate(rows) if not r["scenario_id"].startswith("fleet"))
    tensors[f"{CTRV.name}@seed1"][j, 10] = float("nan")
    save_file(tensors, str(path), metadata={"window_ids": json.dumps([r["window_id"] for r in rows])})
    metrics = _run(copy, monkeypatch)
    (bad,) = metrics["unscorable_plans"]
    assert (bad["method"], bad["seed"], bad["window_id"]) == (CTRV.name, 1, rows[j]["window_id"])
    scored = pq.read_table(copy / "data/score/per_window.parquet").num_rows
    assert scored == len([r for r in rows if not r["scenario_id"].startswith("fleet")]) * 3 - 1
