"""The closed loop (truckvla.closed_loop): the expert as the policy, a policy that cannot read the road, the
window it cuts against ingest's cut of its own MCAP, determinism, and the stage on the smoke study."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
import torch
import yaml
from foreign_logs import Drive as ForeignDrive
from foreign_logs import write_foxglove

from stages.lib.catalog import EXPERT_DRIVER
from stages.lib.closed_loop import METHODS, PHASES, drivable_logs
from stages.lib.synth import corpus_specs, synth_one
from truckvla.backbones import build_backbone
from truckvla.closed_loop import (
    ClosedLoopWorld,
    ConstantVelocity,
    CTRVPlanner,
    ExpertDriver,
    OnlineEncoder,
    tick_noise,
    write_mcap,
)
from truckvla.config import ParamsError, load_params
from truckvla.contexts import WithoutImages
from truckvla.logs.mcap_reader import read_log
from truckvla.logs.windows import make_windows
from truckvla.scoring.closed_loop import progress_m, score_drive
from truckvla.scoring.windows import load_log

REPO = Path(__file__).resolve().parents[1]
P = load_params(REPO / "params.yaml", "default")
SPECS = corpus_specs(P.synth)["test"]
EVENTS = ("collision", "static_collision", "device_strikes", "closed_intrusion_m2", "road_edge_m2")


def world(spec, render=False) -> ClosedLoopWorld:
    steps = P.closed_loop.steps_per_plan
    return ClosedLoopWorld(spec, P.ingest.window, P.score.tracker, steps, render=render)


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """{scenario_id: LoadedLog} of test scenarios logged by synth (simulate, render, write), on demand."""
    root, cache = tmp_path_factory.mktemp("closed_loop_logs"), {}

    def get(spec):
        if spec.scenario_id not in cache:
            path = root / f"{spec.scenario_id}.mcap"
            synth_one((spec, str(path), P.synth))
            cache[spec.scenario_id] = load_log(path)
        return cache[spec.scenario_id]

    return get


def drive_scores(run, loaded) -> dict:
    s = run.start
    poses = np.stack([a.poses for a in run.actors])[:, s:]
    expert = progress_m(loaded.scene, loaded.log.pose[[s, -1], :2])
    return score_drive(run.state[s:], run.tracking_error[s:], run.actors, poses, loaded.scene, P.score,
                       expert)


def straight_into_a_closed_region(loaded, start: int) -> bool:
    """Whether holding the heading and speed of frame `start` to the drive's end runs the truck's width
    into a closed region of the work zone (geometry only, from the log's scene)."""
    x, y, yaw = loaded.log.pose[start]
    reach = 12.0 * float(np.hypot(*(loaded.log.pose[start] - loaded.log.pose[start - 5])[:2])) / 0.5
    path = shapely.LineString([(x, y), (x + reach * np.cos(yaw), y + reach * np.sin(yaw))]).buffer(1.3)
    return any(path.intersects(region) for region in loaded.scene.closed)


def test_the_expert_as_the_policy_drives_its_logged_drive_again_without_an_event(logged):
    specs = [next(s for s in SPECS if s.family == f) for f in ("construction", "accident")]
    for spec in specs:
        loaded = logged(spec)
        run = world(spec).run(ExpertDriver(), seed=0)
        scores = drive_scores(run, loaded)
        assert all(scores[k] == 0 for k in EVENTS), (spec.scenario_id, {k: scores[k] for k in EVENTS})
        assert scores["nc"] == scores["dac"] == 1.0 and scores["pdms"] > 0.9, spec.scenario_id
        assert 0.97 < scores["progress_ratio"] < 1.03, spec.scenario_id
        # it keeps to the logged path: the lateral offset from the logged pose, in its frame, stays small
        pose = loaded.log.pose
        lateral = (-np.sin(pose[:, 2]) * (run.state[:, 0] - pose[:, 0])
                   + np.cos(pose[:, 2]) * (run.state[:, 1] - pose[:, 1]))
        assert np.abs(lateral).max() < 0.5, spec.scenario_id
        history = slice(0, run.start + 1)  # the expert drove it, as in the log
        assert np.allclose(run.state[history, :2], pose[history, :2], atol=1e-6)
        assert len(run.observations) == (len(run.t) - 1 - run.start + 4) // 5 and run.bad_plans == 0


def test_a_policy_that_holds_its_speed_into_a_work_zone_strikes_devices_or_intrudes(logged):
    start = P.ingest.window.history - 1
    spec = next(s for s in SPECS
                if s.family == "construction" and straight_into_a_closed_region(logged(s), start))
    loaded = logged(spec)
    blind = drive_scores(world(spec).run(ConstantVelocity(), seed=0), loaded)
    assert blind["device_strikes"] > 0 or blind["closed_intrusion_m2"] > 1.0, blind
    assert blind["dac"] == 0.0 and blind["pdms"] == 0.0
    assert blind["first_violation"] in ("off drivable area", "device strike", "static collision")
    expert = drive_scores(world(spec).run(ExpertDriver(), seed=0), loaded)
    assert expert["device_strikes"] == 0 and expert["closed_intrusion_m2"] == 0.0 and expert["dac"] == 1.0


class SeeingCTRV(CTRVPlanner):
    """CTRV that asks for the camera frames, so the closed loop cuts whole windows."""

    needs_images = True


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A rendered closed-loop drive of a construction scenario and its MCAP."""
    spec = next(s for s in SPECS if s.family == "construction")
    run = world(spec, render=True).run(SeeingCTRV("ctrv"), seed=0)
    path = write_mcap(run, tmp_path_factory.mktemp("closed_loop_drive") / f"{spec.scenario_id}.mcap")
    return spec, run, path


def test_the_window_the_closed_loop_cuts_is_the_one_ingest_cuts_from_the_drives_mcap(recorded):
    spec, run, path = recorded
    log = read_log(path)  # ingest's reader
    assert log.metadata["closed_loop_policy"] == "ctrv" and log.metadata["scenario_id"] == spec.scenario_id
    assert all(len(log.camera_jpeg[c]) == len(run.t) for c in log.camera_jpeg)
    cut = make_windows(log, dataclasses.replace(P.ingest.window, rate_hz=P.closed_loop.replan_hz), "test",
                       dict(P.ingest.topics.cameras))
    assert not cut.rejections
    by_id = {r["window_id"]: r for r in cut.rows}
    compared = 0
    for obs in run.observations:
        row = by_id.get(obs.window_id)
        if row is None:  # a tick too late for a 6.4 s future: ingest cuts no window there
            assert obs.t0 + 6.4 > log.pose_t[-1] + 0.05, obs.window_id
            continue
        assert np.allclose(np.reshape(row["history"], (-1, 3)), obs.history, atol=1e-5, rtol=0)  # float32
        assert row["image_ids"] == list(obs.image_ids)
        assert [cut.images[i] for i in row["image_ids"]] == list(obs.images)
        compared += 1
    assert compared >= 8


def test_a_drive_is_a_function_of_its_spec_policy_and_seed(recorded, tmp_path):
    spec, run, path = recorded
    again = world(spec, render=True).run(SeeingCTRV("ctrv"), seed=0)
    assert np.array_equal(again.state, run.state) and again.images == run.images
    assert write_mcap(again, tmp_path / path.name).read_bytes() == path.read_bytes()
    noise = tick_noise(0, spec.scenario_id, 3)
    assert torch.equal(noise, tick_noise(0, spec.scenario_id, 3))
    for other in (tick_noise(1, spec.scenario_id, 3), tick_noise(0, spec.scenario_id, 4),
                  tick_noise(0, "test-accident-0000", 3)):
        assert not torch.equal(noise, other)


def test_a_blind_models_tokens_are_the_online_tokens_with_the_images_zeroed(recorded):
    _, run, _ = recorded
    encoder = OnlineEncoder(build_backbone(P.embed))
    obs = run.observations[2]

    class One:  # the window's online tokens as a ContextSource
        n_tokens, dim = encoder.backbone.n_tokens, encoder.backbone.dim

        def get(self, ids):
            return encoder.encode(obs)

    zeroed = WithoutImages(One(), 16).get([obs.window_id])
    assert torch.equal(encoder.history_only(obs), zeroed)
    assert encoder.encode(obs)[:, :-16].abs().sum() > 0  # the images do make tokens


def test_logs_the_world_cannot_drive_are_listed_with_the_reason_and_the_rest_driven(tmp_path, logged):
    spec = SPECS[0]
    shutil.copy(logged(spec).log.path, tmp_path / f"{spec.scenario_id}.mcap")
    write_foxglove(tmp_path / "fleet-0001.mcap", ForeignDrive(seed=3),
                   metadata={"scenario_id": "fleet-0001", "family": "construction", "vehicle": "truck"})
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["ingest"]["sources"]["test"] = str(tmp_path)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw))
    found, not_driven = drivable_logs(load_params(tmp_path / "params.yaml", "default"))
    assert [s.scenario_id for _, s in found] == [spec.scenario_id]
    assert len(not_driven) == 1 and not_driven[0]["file"].endswith("fleet-0001.mcap")
    assert "no scene ground truth" in not_driven[0]["reason"]


@pytest.mark.parametrize(("key", "value", "message"), [
    ("replan_hz", 3.0, "closed_loop.replan_hz"),
    ("seeds", 9, "closed_loop.seeds"),
    ("scenarios_per_family", -1, "closed_loop.scenarios_per_family"),
])
def test_bad_closed_loop_params_are_refused_by_name(tmp_path, key, value, message):
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["closed_loop"][key] = value
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw))
    with pytest.raises(ParamsError, match=message):
        load_params(tmp_path / "params.yaml")


def test_the_stage_drives_every_method_through_every_scenario_and_logs_each_drive(smoke_study):
    root = smoke_study.root
    p = load_params(root / "params.yaml")
    metrics = json.loads((root / "data/closed_loop/metrics.json").read_text())
    scenarios = metrics["protocol"]["scenarios"]
    assert len(scenarios) == 2 * p.closed_loop.scenarios_per_family  # one per family on smoke
    assert list(metrics["methods"]) == list(METHODS) and metrics["protocol"]["seeds"] == [p.eval.seeds[0]]
    rows = pq.read_table(root / "data/closed_loop/per_scenario.parquet").to_pylist()
    assert sorted((r["method"], r["scenario_id"]) for r in rows) == sorted(
        (m, s) for m in METHODS for s in scenarios)
    for r in rows:
        if r["method"] == EXPERT_DRIVER:
            assert all(r[k] == 0 for k in EVENTS), r
        assert r["ticks"] > 0 and r["bad_plans"] == 0 and 0.0 <= r["pdms"] <= 1.0
        log = read_log(root / "data/closed_loop/drives" / r["method"] / f"seed{r['seed']}"
                       / f"{r['scenario_id']}.mcap")
        assert log.metadata["closed_loop_policy"] == r["method"]
        logged = read_log(next((root / p.ingest.sources["test"]).rglob(f"{r['scenario_id']}.mcap")))
        assert len(log.pose_t) == len(log.camera_t["front_wide"]) == len(logged.pose_t)  # every frame
    timing = metrics["timing"]
    assert timing["ticks"] == sum(r["ticks"] for r in rows) and timing["ticks_per_s"] > 0
    assert set(timing["cpu_s_by_phase"]) == set(PHASES) and timing["cpu_s_by_phase"]["encode"] > 0
