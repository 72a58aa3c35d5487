"""Safety audit of 200 simulated drives (both vehicles, all families) and the truck-vs-car report."""

import json

import numpy as np
import pytest

from truckvla.world.scenarios import make_scenario, scenario_specs
from truckvla.world.simulate import simulate_scenario
from truckvla.world.types import FAMILIES
from truckvla.world.validation import (
    drive_checks,
    drive_samples,
    lane_changes,
    plot_world_validation,
    validation_from_samples,
    world_validation,
)
from truckvla.world.vehicles import limits_for

N_PER = {"construction": 34, "accident": 33, "general": 33}  # x 2 vehicles = 200 drives


@pytest.fixture(scope="module")
def audited():
    out = []
    for vehicle in ("truck", "car"):
        for spec in scenario_specs("audit", N_PER, vehicle, 12.0, base_seed=2024):
            scn = make_scenario(spec)
            drive = simulate_scenario(scn)
            out.append((drive, drive_checks(drive, scn)))
    return out


def test_audit_covers_both_vehicles_and_all_families(audited):
    assert len(audited) == 200
    assert {(d.spec.vehicle, d.spec.family) for d, _ in audited} == {
        (v, f) for v in ("truck", "car") for f in FAMILIES
    }


def test_never_enters_a_closure_or_leaves_the_pavement(audited):
    """The ego footprint (trailer included) stays out of every closed region past the taper end and on
    the paved road (travel lanes and shoulders)."""
    bad = [
        (d.spec.scenario_id, d.spec.vehicle) for d, c in audited if c["closure_frames"] or c["offroad_frames"]
    ]
    assert bad == []


def test_never_touches_devices_scene_objects_or_traffic(audited):
    """No overlap with cones, barrels, flares, barriers, arrow boards, stopped/emergency vehicles or
    pedestrians (with a 0.15 m margin), nor with any traffic vehicle."""
    bad = [
        (d.spec.scenario_id, d.spec.vehicle) for d, c in audited if c["object_frames"] or c["traffic_frames"]
    ]
    assert bad == []


def test_limits_respected(audited):
    for drive, c in audited:
        lim = limits_for(drive.spec.vehicle)
        assert c["max_decel"] <= lim.b_hard + 0.05, drive.spec.scenario_id
        assert c["max_lat_accel"] <= lim.a_lat_max + 0.05, drive.spec.scenario_id
        assert c["max_speed"] <= lim.v_max + 0.01, drive.spec.scenario_id
        assert np.all(drive.ego[:, 3] >= 0.0)
    # braking stays comfortable in nearly every drive
    for vehicle in ("truck", "car"):
        decel = [c["max_decel"] for d, c in audited if d.spec.vehicle == vehicle]
        assert np.percentile(decel, 95) <= limits_for(vehicle).b_comf + 0.25


def test_truck_drives_like_a_truck(audited):
    drives = [d for d, _ in audited]
    lc = {
        v: [dur for d in drives if d.spec.vehicle == v for _, dur in lane_changes(d)]
        for v in ("truck", "car")
    }
    assert len(lc["truck"]) >= 15 and len(lc["car"]) >= 15
    assert np.mean(lc["truck"]) > np.mean(lc["car"]) + 1.0
    assert np.percentile(lc["truck"], 10) > np.percentile(lc["car"], 50)
    truck_decel = [c["max_decel"] for d, c in audited if d.spec.vehicle == "truck"]
    assert max(truck_decel) <= limits_for("truck").b_hard


def test_world_validation_report_and_plot(audited, tmp_path):
    report = world_validation([d for d, _ in audited[::4]])
    for vehicle in ("truck", "car"):
        r = report[vehicle]
        for key in ("lane_change_s", "max_decel_mps2", "work_zone_clearance_m", "off_tracking_m"):
            assert {"n", "mean", "p10", "p90"} <= set(r[key])
        assert r["work_zone_clearance_m"]["n"] > 0 and r["work_zone_clearance_m"]["p10"] > 0.0
    # the trailer tracks inside the tractor on curves; a car's rear axle barely does
    assert report["truck"]["off_tracking_m"]["mean"] > 5 * report["car"]["off_tracking_m"]["mean"] > 0
    # what the synth shards write and synth_report merges: the same report whatever the split and order
    samples = json.loads(json.dumps([drive_samples(d) for d, _ in audited[::4]]))
    assert validation_from_samples(samples[1::2] + samples[0::2][::-1]) == report
    path = tmp_path / "world.png"
    plot_world_validation(report, path)
    assert path.stat().st_size > 5_000
