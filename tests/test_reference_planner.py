"""The PDM-Closed-style reference planner (truckvla/reference_planner.py): it drives a work zone that
holding the lane does not, from what it observes at each tick, and the stage adds it as a method row
when closed_loop.reference is on, flagging drives unavoidable at the take-over."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from stages.lib import closed_loop as stage
from stages.lib.catalog import REFERENCE_PLANNER
from stages.lib.report_closed_loop import paired_section, unavoidable_drives
from stages.lib.synth import corpus_specs, synth_one
from truckvla.closed_loop import ClosedLoopWorld, CTRVPlanner
from truckvla.config import load_params
from truckvla.reference_planner import ReferencePlanner
from truckvla.scoring.closed_loop import progress_m, score_drive
from truckvla.scoring.windows import load_log

REPO = Path(__file__).resolve().parents[1]
P = load_params(REPO / "params.yaml", "default")
SPEC = next(s for s in corpus_specs(P.synth)["test"] if s.scenario_id == "test-construction-0001")


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    path = tmp_path_factory.mktemp("reference_log") / f"{SPEC.scenario_id}.mcap"
    synth_one((SPEC, str(path), P.synth))
    return load_log(path)


def drive(planner):
    world = ClosedLoopWorld(SPEC, P.ingest.window, P.score.tracker, P.closed_loop.steps_per_plan,
                            render=False)
    return world.run(planner, seed=0)


def scores(run, loaded) -> dict:
    s = run.start
    poses = np.stack([a.poses for a in run.actors])[:, s:]
    expert = progress_m(loaded.scene, loaded.log.pose[[s, -1], :2])
    return score_drive(run.state[s:], run.tracking_error[s:], run.actors, poses, loaded.scene, P.score,
                       expert)


def test_it_drives_the_work_zone_that_ctrv_leaves_the_road_in_without_an_event(logged):
    ctrv = scores(drive(CTRVPlanner("ctrv")), logged)
    assert ctrv["dac"] == 0.0 and ctrv["first_violation"] == "off drivable area"
    planner = ReferencePlanner()
    run = drive(planner)
    mine = scores(run, logged)
    assert mine["nc"] == mine["dac"] == 1.0 and mine["collision"] == 0 and mine["device_strikes"] == 0
    assert mine["closed_intrusion_m2"] == 0.0 and mine["pdms"] > 0.9
    assert 0.9 < mine["progress_ratio"] < 1.1 and planner.unavoidable == 0
    assert not planner.unavoidable_at_take_over
    again = drive(ReferencePlanner())
    assert np.array_equal(again.state, run.state)  # a function of what it observes: deterministic


def test_the_stage_adds_it_as_a_method_row_with_the_unavoidable_flag(logged, monkeypatch):
    p = dataclasses.replace(P, closed_loop=dataclasses.replace(P.closed_loop, reference=True))
    names = stage.method_names(p)
    assert names[-1] == REFERENCE_PLANNER and names[:-1] == stage.METHODS
    assert stage.method_names(P) == stage.METHODS  # off by default: the default study is unchanged
    monkeypatch.setattr(stage, "DRIVES", Path(str(logged.log.path)).parent / "drives")
    monkeypatch.setitem(stage._WORKER, "p", p)
    monkeypatch.setitem(stage._WORKER, "planners", {"ctrv": CTRVPlanner("ctrv"),
                                                    REFERENCE_PLANNER: ReferencePlanner(REFERENCE_PLANNER)})
    rows = stage.drive_task((str(logged.log.path), SPEC, 0))
    assert [r["unavoidable_at_take_over"] for r in rows] == [None, False]
    assert unavoidable_drives(rows) == []
    flagged = [dict(rows[1], unavoidable_at_take_over=True)]
    assert unavoidable_drives(flagged) == [{"seed": 0, "scenario_id": SPEC.scenario_id}]
    assert f"avoids a\ncontact or leaving the map): {SPEC.scenario_id} (seed 0)." in paired_section(
        None, {"ctrv": {"clean": 1}}, 1, unavoidable_drives(flagged))
