"""Truck-PDMS (truckvla.scoring) on logs the real world simulator writes: the logged expert's own
trajectory, the sanity violations of the issue (a closed region, a stopped vehicle, a cone only the
trailer's off-tracking reaches), the tracker's accuracy and the trailer's steady-state off-tracking."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely

from truckvla.config import load_params
from truckvla.logs.mcap_reader import read_log
from truckvla.logs.scene import SceneMissing, read_scene
from truckvla.logs.windows import interpolate_poses, make_windows
from truckvla.scoring.planning_score import WindowScene, box_distance, score_rollout, window_scene
from truckvla.scoring.scene import scoring_scene
from truckvla.scoring.tracker import InitialState, initial_state, local_to_world, track
from truckvla.scoring.windows import LOGGED, load_log, score_window
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.road import to_road
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate
from truckvla.world.types import TruckGeometry
from truckvla.world.vehicles import (
    box_corners,
    boxes_overlap,
    footprint_boxes,
    steady_articulation,
    trailer_axle_xy,
)

P = load_params("params.yaml", "default")
CFG = P.score
G = TruckGeometry()


def _write(drive, path):
    rig = CameraRig.for_vehicle(drive.spec.vehicle, width=64, height=48)
    write_drive_mcap(drive, render_drive_jpeg(drive, rig), path, pose_jitter_s=P.synth.pose_jitter_s, rig=rig,
                     rng=np.random.default_rng([drive.spec.seed, 1]))
    return path


@pytest.fixture(scope="module")
def test_logs(tmp_path_factory):
    """Twelve truck drives of the two long-tail families, simulated and logged like the test corpus (with
    their own seeds; two of the work zones, 0005 and 0007, are passed beside their taper inside the
    windows' horizon), each with its windows as ingest cuts them."""
    root = tmp_path_factory.mktemp("score_logs")
    specs = scenario_specs("scoretest", {"construction": 8, "accident": 4}, "truck", 12.0, base_seed=20261216)
    out = []
    for spec in specs:
        path = _write(simulate(spec), root / f"{spec.scenario_id}.mcap")
        loaded = load_log(path)
        windows = make_windows(loaded.log, P.ingest.window, "test", dict(P.ingest.topics.cameras)).rows
        out.append((loaded, windows))
    return out


def _arrays(row):
    return np.reshape(row["history"], (-1, 3)), np.reshape(row["future"], (-1, 3))


def test_the_logged_expert_scores_nc_and_dac_1_on_95_percent_of_windows(test_logs):
    ok = []
    for loaded, windows in test_logs:
        for row in windows:
            history, future = _arrays(row)
            s = score_window(loaded, row["t0"], history, future, {}, CFG).scores[LOGGED]
            ok.append(s["nc"] == 1.0 and s["dac"] == 1.0)
    assert len(ok) >= 50
    assert np.mean(ok) >= 0.95, f"logged expert NC = DAC = 1 on {np.mean(ok):.1%} of {len(ok)} windows"


def _start(loaded, row, shift=None):
    log, scene = loaded.log, loaded.scene
    origin = interpolate_poses(log.pose_t, log.pose, np.array([row["t0"]]))[0]
    origin[:2] += 0.0 if shift is None else shift
    history, future = _arrays(row)
    return origin, initial_state(history, origin, scene.logged.hitch_angle(row["t0"])), future


def _towards_closures(loaded, row):
    """For each closed region of the scene, the road normal at the window's start pointing at it."""
    scn = loaded.scene.scenario
    origin, _, _ = _start(loaded, row)
    s, d = to_road(scn.road, origin[:1], origin[1:2])
    h = np.interp(s[0], scn.road.s, np.unwrap(scn.road.heading))
    left = np.array([-math.sin(h), math.cos(h)])
    for region in loaded.scene.closed:
        point = region.representative_point()
        _, d_region = to_road(scn.road, np.array([point.x]), np.array([point.y]))
        yield region, (-1.0 if d_region[0] < d[0] else 1.0) * left


def test_the_expert_shifted_2_m_into_a_closed_region_fails_dac(test_logs):
    """The logged future and its start moved 2 m towards a closed region. Only windows where the moved
    footprints stay on the travelled way and reach into the closed region count, so that the closed
    region, not the road edge, is what fails them."""
    cases = 0
    for loaded, windows in test_logs:
        for row in windows:
            for region, normal in _towards_closures(loaded, row):
                origin, init, future = _start(loaded, row, 2.0 * normal)
                rollout = track(local_to_world(future, origin), init, CFG.tracker)
                fp = footprint_boxes(rollout.states[:, :3], rollout.states[:, 3], "truck")
                polys = shapely.polygons(box_corners(fp))
                if not (shapely.covered_by(polys, loaded.scene.lanes).all()
                        and shapely.intersects(polys, region).any()):
                    continue
                cases += 1
                s = score_rollout(rollout, window_scene(loaded.scene, row["t0"], 64, origin[:2]), CFG, None)
                assert s["dac"] == 0.0 and s["pdms"] == 0.0, (row["window_id"], s)
                assert s["first_violation"] == "off drivable area" and s["offroad_area_m2"] > 0.1
                unshifted = score_window(loaded, row["t0"], *_arrays(row), {}, CFG).scores[LOGGED]
                assert unshifted["dac"] == 1.0
    assert cases >= 3, f"{cases} windows drive beside a closed region on the travelled way: too few"


def test_driving_into_a_stopped_vehicle_fails_nc(test_logs):
    """A straight plan at the current speed through the centre of a stopped vehicle (or a standing
    person) the window's horizon reaches: an at-fault collision with an agent."""
    cases = 0
    for loaded, windows in test_logs:
        for row in windows:
            origin, init, _ = _start(loaded, row)
            target = _stopped_ahead(loaded, row, origin, 20.0, init.v * 6.4 - 10.0)
            if target is None:
                continue
            heading = math.atan2(target[1], target[0])
            dist = init.v * 0.1 * np.arange(1, 65)
            plan = np.stack([dist * math.cos(heading), dist * math.sin(heading), np.full(64, heading)], 1)
            rollout = track(local_to_world(plan, origin), init, CFG.tracker)
            s = score_rollout(rollout, window_scene(loaded.scene, row["t0"], 64, origin[:2]), CFG, None)
            assert s["nc"] == 0.0 and s["pdms"] == 0.0, (row["window_id"], s)
            cases += 1
            break
    assert cases >= 3


def _stopped_ahead(loaded, row, origin, near, far):
    for actor in loaded.scene.logged.actors:
        pose, valid = actor.at(np.array([row["t0"], row["t0"] + 6.4]))
        ahead = local_frame(pose[0, :2], origin)
        if valid.all() and np.hypot(*(pose[1, :2] - pose[0, :2])) < 0.1 and near < ahead[0] < far:
            return ahead
    return None


def local_frame(xy, origin):
    c, s = math.cos(origin[2]), math.sin(origin[2])
    dx, dy = xy[0] - origin[0], xy[1] - origin[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy])


def _circle(radius: float, v: float, n: int):
    """A left-hand circle of the drive axle (radius), started in its steady state."""
    k = 1.0 / radius
    th = v * np.arange(1, n + 1) * 0.1 * k
    plan = np.stack([np.sin(th) / k, (1 - np.cos(th)) / k, th], 1)
    init = InitialState(0.0, 0.0, 0.0, -steady_articulation(k, G), v, 0.0, math.atan(G.wheelbase * k))
    return track(plan, init, CFG.tracker)


def _cone_scene(test_logs, cone_xy) -> WindowScene:
    scene = test_logs[0][0].scene
    cone = np.array([[cone_xy[0], cone_xy[1], 0.0, 0.18, 0.18]])
    return WindowScene(np.zeros((65, 0, 5)), np.zeros((65, 0), bool), np.zeros((65, 0, 2)), cone,
                       np.array([True]), scene)


def test_the_trailer_envelope_not_the_control_point_decides_a_cone_strike(test_logs):
    rollout = _circle(30.0, 5.0, 64)
    fp = footprint_boxes(rollout.states[:, :3], rollout.states[:, 3], "truck")
    centre = np.array([0.0, 30.0])

    # a cone inside the turn, where only the off-tracking trailer sweeps: a strike
    r_tractor_inner = 30.0 - G.width / 2
    last = rollout.states[-1:]
    r_trailer_axle = np.linalg.norm(trailer_axle_xy(last[:, :3], last[:, 3], G) - centre)
    r = 0.5 * (r_tractor_inner + r_trailer_axle)
    angle = -math.pi / 2 + 0.5 * rollout.states[-1, 2]  # halfway round the part of the circle driven
    cone = centre + r * np.array([math.cos(angle), math.sin(angle)])
    s = score_rollout(rollout, _cone_scene(test_logs, cone), CFG, None)
    assert s["device_strikes"] == 1 and s["device_clearance_m"] == 0.0
    cone_box = np.array([cone[0], cone[1], 0.0, 0.18, 0.18])
    assert box_distance(fp[:, 0], cone_box).min() > 0.3  # the tractor never comes near it ...
    assert np.hypot(*(rollout.states[:, :2] - cone).T).min() > G.width / 2 + 0.3  # ... nor its path

    # a cone outside the turn where a rigid 22 m box on the tractor's heading would swing its tail,
    # while the articulated trailer tracks inside: cleared
    rigid = fp[:, 0].copy()
    back = G.trailer_length - G.trailer_front_overhang - G.kingpin_offset  # drive axle to the trailer's rear
    front = G.wheelbase + G.tractor_front_overhang
    fwd = np.stack([np.cos(rigid[:, 2]), np.sin(rigid[:, 2])], -1)
    rigid[:, :2] = rollout.states[:, :2] + 0.5 * (front - back) * fwd
    rigid[:, 3] = 0.5 * (front + back)
    k = 40
    right = np.array([fwd[k, 1], -fwd[k, 0]])
    tail_outer = rollout.states[k, :2] - (back - 0.3) * fwd[k] + (G.width / 2 - 0.3) * right
    cone_box = np.array([tail_outer[0], tail_outer[1], 0.0, 0.18, 0.18])
    assert box_distance(rigid, cone_box).min() == 0.0  # the rigid approximation would strike it
    s = score_rollout(rollout, _cone_scene(test_logs, tail_outer), CFG, None)
    assert s["device_strikes"] == 0 and s["device_clearance_m"] > 0.5


@pytest.mark.parametrize(("radius", "speed"), [(300.0, 25.0), (500.0, 29.0), (-800.0, 27.0)])
def test_a_constant_curvature_plan_is_tracked_within_20_cm_at_highway_speed(radius, speed):
    """From straight-ahead steering and a straight trailer: the tracker must find the curve itself."""
    k = 1.0 / radius
    th = speed * np.arange(1, 65) * 0.1 * k
    plan = np.stack([np.sin(th) / k, (1 - np.cos(th)) / k, th], 1)
    rollout = track(plan, InitialState(0.0, 0.0, 0.0, 0.0, speed, 0.0, 0.0), CFG.tracker)
    assert rollout.lateral_error.max() < 0.2
    assert rollout.states[-1, 4] == pytest.approx(speed, abs=0.1)


@pytest.mark.parametrize("radius", [30.0, 60.0])
def test_the_trailers_steady_off_tracking_matches_the_kinematic_formula(radius):
    """The same formula tests/test_world_vehicles.py checks for the world's model, here through the
    tracker: measured from the drive axle, off-tracking = R1 - sqrt(R1^2 + c^2 - L2^2)."""
    v, n = 5.0, 1200  # 600 m: the trailer settles from straight
    k = 1.0 / radius
    th = v * np.arange(1, n + 1) * 0.1 * k
    plan = np.stack([np.sin(th) / k, (1 - np.cos(th)) / k, th], 1)
    rollout = track(plan, InitialState(0.0, 0.0, 0.0, 0.0, v, 0.0, 0.0), CFG.tracker)
    last = rollout.states[-1:]
    centre = np.array([0.0, radius])
    r_drive = np.linalg.norm(last[0, :2] - centre)
    r_trailer = np.linalg.norm(trailer_axle_xy(last[:, :3], last[:, 3], G)[0] - centre)
    expected = radius - math.sqrt(radius**2 + G.kingpin_offset**2 - G.trailer_wheelbase**2)
    assert r_drive == pytest.approx(radius, abs=0.05)
    assert r_drive - r_trailer == pytest.approx(expected, rel=0.02)


def test_a_log_without_scene_ground_truth_is_unscorable(test_logs, tmp_path):
    drive = simulate(scenario_specs("noscene", {"accident": 1}, "truck", 10.0, base_seed=3)[0])
    rig = CameraRig.for_vehicle("truck", width=64, height=48)
    images = render_drive_jpeg(drive, rig)
    path = write_drive_mcap(drive, images, tmp_path / "noscene.mcap", write_scene=False)
    with pytest.raises(SceneMissing, match="no scene ground truth"):
        read_scene(read_log(path))


def test_a_log_whose_world_spec_rebuilds_another_scene_is_unscorable(tmp_path):
    drive = simulate(scenario_specs("respec", {"construction": 1}, "truck", 10.0, base_seed=5)[0])
    moved = dataclasses.replace(drive, spec=dataclasses.replace(drive.spec, seed=drive.spec.seed + 1))
    log = read_log(_write(moved, tmp_path / "respec.mcap"))
    with pytest.raises(SceneMissing, match="re-run synth"):
        scoring_scene(read_scene(log), log.pose[:, :2])


def _agent_scene(test_logs, start_x: float, speed: float) -> WindowScene:
    """One car on the ego's line (y = 0), from x = start_x at a constant speed."""
    t = np.arange(65) * 0.1
    boxes = np.zeros((65, 1, 5))
    boxes[:, 0, 0], boxes[:, 0, 3], boxes[:, 0, 4] = start_x + speed * t, 2.4, 0.95
    velocity = np.zeros((65, 1, 2))
    velocity[:, 0, 0] = speed
    return WindowScene(boxes, np.ones((65, 1), bool), velocity, np.zeros((0, 5)), np.zeros(0, bool),
                       test_logs[0][0].scene)


@pytest.mark.parametrize(("start_x", "speed", "nc"), [
    (-40.0, 18.0, 1.0),  # a car closing from behind rear-ends the trailer: not the ego's fault
    (40.0, 5.0, 0.0),  # the ego runs into a slower car ahead: at fault
])
def test_who_is_at_fault_in_a_collision(test_logs, start_x, speed, nc):
    v = 10.0
    plan = np.stack([v * 0.1 * np.arange(1, 65), np.zeros(64), np.zeros(64)], 1)
    rollout = track(plan, InitialState(0.0, 0.0, 0.0, 0.0, v, 0.0, 0.0), CFG.tracker)
    fp = footprint_boxes(rollout.states[:, :3], rollout.states[:, 3], "truck")
    ws = _agent_scene(test_logs, start_x, speed)
    assert boxes_overlap(fp, ws.agents).any(), "the car must touch the truck for the rule to matter"
    assert score_rollout(rollout, ws, CFG, None)["nc"] == nc
