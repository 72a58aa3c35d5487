"""Truck-PDMS on a fleet's own logs: a ROS 2 bag written with rosbags (cameras, TF ego pose, a
vision_msgs Detection3DArray tracks topic) and a Lanelet2 map written with lanelet2, through the log
reader and window cutter ingest uses and the score stage's scorer; and the embedded world's scenes
scored through their written Lanelet2 maps against the in-memory map the world builds."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely
import torch
import yaml
from foreign_scenes import ORIGIN, TOPICS, TRACKS, FleetDrive, table_row, write_bag, write_map, write_table
from safetensors.torch import save_file

import stages.score
from stages.lib.catalog import CTRV
from truckvla.baselines import ctrv_predict
from truckvla.config import MapSpec, TracksSpec, load_params
from truckvla.logs.mcap_reader import read_log
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.scene import SceneMissing
from truckvla.logs.topics import TopicMap
from truckvla.logs.windows import make_windows
from truckvla.metrics import window_metrics
from truckvla.scoring.road_map import ALIGN_TOLERANCE_M
from truckvla.scoring.scene import NO_MAP
from truckvla.scoring.windows import LOGGED, load_log, score_window
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.lanelet_map import WORLD_ORIGIN, write_scenario_map
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.road import to_road
from truckvla.world.scenarios import make_scenario, scenario_specs
from truckvla.world.simulate import simulate

P = load_params("params.yaml", "default")
DETECTIONS = TracksSpec(TRACKS, "detection3d")
TOPIC_MAP = TopicMap.from_dict(TOPICS)


def _fleet_log(root, name: str, drive: FleetDrive, map_shift_m: float | None = 0.0):
    """Write the bag, its map (None: none) and the scenario table naming both; (bag .mcap, table)."""
    root.mkdir(parents=True, exist_ok=True)
    bag = write_bag(root / name, drive)
    map_file = None
    if map_shift_m is not None:
        map_file = f"{name}.osm"
        write_map(root / map_file, drive.road, shift_m=map_shift_m)
    table = ScenarioTable.load(write_table(root / f"{name}.csv", [table_row(bag, map_file)]))
    return bag, table


def _score(bag, table, plans_of=None):
    """Every window ingest cuts from the bag, scored: {window_id: {plan: scores}} and the loaded log."""
    loaded = load_log(bag, TOPIC_MAP, table, tracks=DETECTIONS)
    rows = make_windows(loaded.log, P.ingest.window, "test", dict(TOPIC_MAP.cameras)).rows
    assert rows, "the bag must be long enough for windows"
    out = {}
    for r in rows:
        history, future = np.reshape(r["history"], (-1, 3)), np.reshape(r["future"], (-1, 3))
        plans = plans_of(history) if plans_of else {}
        out[r["window_id"]] = score_window(loaded, r["t0"], history, future, plans, P.score).scores
    return out, loaded


def _ctrv(history):
    t = torch.arange(-len(history) + 1, 1) * 0.1
    return {"ctrv": ctrv_predict(torch.tensor(history, dtype=torch.float32), t).numpy().astype(float)}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    return root, _fleet_log(root, "drive_0412", FleetDrive())


def test_the_logged_drive_of_a_rosbags_bag_on_its_lanelet2_map_scores_nc_dac_1(fleet):
    _, (bag, table) = fleet
    scores, loaded = _score(bag, table, _ctrv)
    assert loaded.scene.missing == ()
    assert len(loaded.scene.logged.actors) == 2 and loaded.scene.is_device.sum() == 6  # the tracks' classes
    for window, s in scores.items():
        logged = s[LOGGED]
        assert logged["nc"] == 1.0 and logged["dac"] == 1.0, (window, logged)
        assert math.isfinite(logged["pdms"]) and logged["pdms"] > 0.9
        assert 0.9 < logged["device_clearance_m"] < 1.5  # the shoulder cones, from the trailer's edge
        assert math.isfinite(s["ctrv"]["pdms"])
    assert abs(next(iter(scores.values()))[LOGGED]["progress_m"] - 20.0 * 6.4) < 0.5


def test_an_agent_moved_onto_the_egos_path_fails_nc(fleet):
    root, _ = fleet
    drive = FleetDrive()
    drive.agents[0] = dataclasses.replace(drive.agents[0], s0=200.0, d=1.75, speed=0.0)  # stopped, lane 0
    bag, table = _fleet_log(root / "moved", "drive_0412", drive)
    scores, _ = _score(bag, table)
    nc = {w: s[LOGGED]["nc"] for w, s in scores.items()}
    assert 0.0 in nc.values(), nc
    hit = [s[LOGGED] for s in scores.values() if s[LOGGED]["nc"] == 0.0]
    assert all(s["first_violation"] == "collision" and s["pdms"] == 0.0 for s in hit)


def test_a_map_shifted_2_m_laterally_is_rejected_or_fails_dac_as_its_offset_dictates(fleet):
    """The ego holds lane 0's centre, 1.75 m from its right edge: the map moved 2 m left puts the
    drive-axle centre 0.25 m off every lane, within the alignment tolerance, so it is scored and the
    footprints' 1.55 m beyond the edge fail DAC; moved 4 m, the path is 2.25 m off and rejected."""
    root, _ = fleet
    offset = 2.0 - 1.75
    assert offset <= ALIGN_TOLERANCE_M
    bag, table = _fleet_log(root / "shift2", "drive_0412", FleetDrive(), map_shift_m=2.0)
    scores, _ = _score(bag, table)
    for s in scores.values():
        assert s[LOGGED]["dac"] == 0.0 and s[LOGGED]["pdms"] == 0.0
        assert s[LOGGED]["first_violation"] == "off drivable area"
    bag, table = _fleet_log(root / "shift4", "drive_0412", FleetDrive(), map_shift_m=4.0)
    with pytest.raises(SceneMissing, match=r"up to 2\.25 m off every lane"):
        load_log(bag, TOPIC_MAP, table, tracks=DETECTIONS)


def test_autowares_tracked_objects_score_as_the_same_drives_detections(fleet):
    """The same drives with the tracks as autoware_perception_msgs TrackedObjects (no cone class in
    Autoware: the cones become unknown agents beside the road): every sub-score as with Detection3D, for
    the logged drive and for the one with an agent moved onto the ego's path."""
    root, _ = fleet
    autoware = TracksSpec(TRACKS, "tracked_objects")
    for name, moved in (("plain", False), ("moved", True)):
        scores = {}
        for kind, spec in (("detection3d", DETECTIONS), ("tracked_objects", autoware)):
            drive = FleetDrive(tracks_kind=kind)
            if moved:
                drive.agents[0] = dataclasses.replace(drive.agents[0], s0=200.0, d=1.75, speed=0.0)
            bag, table = _fleet_log(root / f"aw-{name}-{kind}", "drive_0412", drive)
            loaded = load_log(bag, TOPIC_MAP, table, tracks=spec)
            rows = make_windows(loaded.log, P.ingest.window, "test", dict(TOPIC_MAP.cameras)).rows
            scores[kind] = [score_window(loaded, r["t0"], np.reshape(r["history"], (-1, 3)),
                                         np.reshape(r["future"], (-1, 3)), {}, P.score).scores[LOGGED]
                            for r in rows]
        assert len(scores["tracked_objects"]) == len(scores["detection3d"]) >= 5
        for a, b in zip(scores["detection3d"], scores["tracked_objects"], strict=True):
            for key in ("nc", "dac", "ttc", "ep", "comfort", "pdms"):
                assert a[key] == b[key], (name, key, a[key], b[key])
            assert math.isnan(b["device_clearance_m"])  # no device class on an Autoware topic
        assert (0.0 in [s["nc"] for s in scores["tracked_objects"]]) == moved


def test_a_table_rows_map_overrides_score_map(fleet):
    root, (bag, table) = fleet
    wrong = write_map(root / "elsewhere.osm", FleetDrive().road, shift_m=4.0)
    spec = MapSpec(str(wrong), ORIGIN, "utm")
    loaded = load_log(bag, TOPIC_MAP, table, map_source=spec, tracks=DETECTIONS)  # the row's map wins
    assert loaded.scene.road.source.endswith("drive_0412.osm")
    row = dict(table.by_file[bag.name], map="")
    with pytest.raises(SceneMissing, match=r"elsewhere\.osm.*2\.25 m off every lane"):
        load_log(bag, TOPIC_MAP, dataclasses.replace(table, by_file={bag.name: row}), map_source=spec,
                 tracks=DETECTIONS)


def test_tracks_in_another_frame_than_the_poses_are_rejected_naming_both(fleet):
    root, _ = fleet
    bag, table = _fleet_log(root / "frame", "drive_0412", FleetDrive(tracks_frame="base_link"))
    with pytest.raises(SceneMissing, match=r"frame\(s\) \['base_link'\], the ego poses in 'map'"):
        load_log(bag, TOPIC_MAP, table, tracks=DETECTIONS)


def test_without_a_map_what_needs_none_is_scored_and_the_rest_is_reported(fleet):
    root, _ = fleet
    bag, table = _fleet_log(root / "nomap", "drive_0412", FleetDrive(), map_shift_m=None)
    scores, loaded = _score(bag, table)
    assert loaded.scene.missing == (NO_MAP,)
    for s in scores.values():
        logged = s[LOGGED]
        assert math.isnan(logged["dac"]) and math.isnan(logged["pdms"])
        assert logged["nc"] == 1.0 and logged["ttc"] == 1.0 and logged["comfort"] == 1.0
        assert abs(logged["progress_m"] - 20.0 * 6.4) < 0.5  # along the logged path


def test_a_map_without_tracks_scores_dac_and_reports_the_agents_missing(fleet):
    root, (bag, table) = fleet
    loaded = load_log(bag, TOPIC_MAP, table)  # no tracks topic configured, no SceneUpdate in the bag
    assert not loaded.scene.has_agents and "no tracks" in loaded.scene.missing[0]
    rows = make_windows(loaded.log, P.ingest.window, "test", dict(TOPIC_MAP.cameras)).rows
    s = score_window(loaded, rows[0]["t0"], np.reshape(rows[0]["history"], (-1, 3)),
                     np.reshape(rows[0]["future"], (-1, 3)), {}, P.score).scores[LOGGED]
    assert s["dac"] == 1.0 and math.isnan(s["nc"]) and math.isnan(s["ttc"]) and math.isnan(s["pdms"])


# ---- the embedded world through its written maps


@pytest.fixture(scope="module")
def world_logs(tmp_path_factory):
    """Three truck drives of the long-tail families, each logged with its Lanelet2 map beside it."""
    root = tmp_path_factory.mktemp("world_maps")
    specs = scenario_specs("maptest", {"construction": 2, "accident": 1}, "truck", 12.0, base_seed=20261216)
    out = []
    for spec in specs:
        drive = simulate(spec)
        rig = CameraRig.for_vehicle("truck", width=64, height=48)
        path = root / f"{spec.scenario_id}.mcap"
        write_drive_mcap(drive, render_drive_jpeg(drive, rig), path, pose_jitter_s=P.synth.pose_jitter_s,
                         rig=rig, rng=np.random.default_rng([spec.seed, 1]))
        write_scenario_map(make_scenario(spec), path.with_suffix(".osm"))
        out.append(path)
    return out


def test_the_worlds_written_map_scores_as_its_in_memory_map(world_logs):
    """Sub-scores equal, measures within the map's coordinate rounding (lat/lon to 11 digits: ~1e-6 m)."""
    compared = 0
    for path in world_logs:
        memory = load_log(path)
        written = load_log(path, map_source=MapSpec(str(path.with_suffix(".osm")), WORLD_ORIGIN))
        assert written.scene.scenario is not None and written.scene.static_kind == memory.scene.static_kind
        assert len(written.scene.closed) == len(memory.scene.closed)
        for r in make_windows(memory.log, P.ingest.window, "test", dict(P.ingest.topics.cameras)).rows:
            history, future = np.reshape(r["history"], (-1, 3)), np.reshape(r["future"], (-1, 3))
            plans = {**_ctrv(history), "drift": future + np.linspace(0, 1, 64)[:, None] * [0.0, 1.8, 0.0]}
            a = score_window(memory, r["t0"], history, future, plans, P.score).scores
            b = score_window(written, r["t0"], history, future, plans, P.score).scores
            for key in a:
                for name in ("nc", "dac", "ttc", "ep", "comfort", "pdms", "device_strikes"):
                    assert a[key][name] == pytest.approx(b[key][name], abs=1e-6), (r["window_id"], key, name)
                for name in ("progress_m", "offroad_area_m2", "device_clearance_m"):
                    assert a[key][name] == pytest.approx(b[key][name], abs=1e-3, nan_ok=True)
                compared += 1
    assert compared >= 3 * 5 * 3


def test_a_world_map_written_for_another_frame_is_rejected_with_its_offset(world_logs, tmp_path):
    path = world_logs[0]
    moved = (WORLD_ORIGIN[0] + 0.001, WORLD_ORIGIN[1])  # 111 m north
    with pytest.raises(SceneMissing, match=r"m off every lane"):
        load_log(path, map_source=MapSpec(str(path.with_suffix(".osm")), moved))


def test_a_missing_map_file_is_named(world_logs, tmp_path):
    with pytest.raises(SceneMissing, match="does not exist"):
        load_log(world_logs[0], map_source=MapSpec(str(tmp_path / "none.osm"), WORLD_ORIGIN))



# ---- the score stage on a fleet's test corpus


def test_the_score_stage_scores_a_fleets_bags_on_their_maps_and_lists_what_each_lacks(tmp_path, monkeypatch):
    """Three bag directories of one corpus: one with its map, one whose table row names none (scored
    without DAC, listed under incomplete), one whose map is 4 m off (unscorable, with the offset); CTRV
    as eval's method, the windows as ingest cuts them."""
    repo = Path(__file__).resolve().parents[1]
    src = tmp_path / "data/raw/fleet/test"
    src.mkdir(parents=True)
    rows_of_table = []
    for name, shift in (("drive_0412", 0.0), ("drive_0413", None), ("drive_0414", 4.0)):
        write_bag(src / name, FleetDrive())  # a bag directory: metadata.yaml and its MCAP part
        if shift is not None:
            write_map(src / f"{name}.osm", FleetDrive().road, shift_m=shift)
        rows_of_table.append(table_row(src / name, f"{name}.osm" if shift is not None else None))
    table = write_table(src / "scenarios.csv", rows_of_table)
    raw = yaml.safe_load((repo / "params.yaml").read_text())
    raw["profile"] = "smoke"
    raw["ingest"]["sources"]["test"] = str(src.relative_to(tmp_path))
    raw["ingest"]["scenario_table"] = str(table.relative_to(tmp_path))
    raw["ingest"]["topics"] = {**raw["ingest"]["topics"], **TOPICS,
                               "pose": {**raw["ingest"]["topics"]["pose"], **TOPICS["pose"]}}
    raw["score"]["tracks"] = {"topic": TRACKS, "kind": "detection3d"}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    p = load_params(tmp_path / "params.yaml")
    sidecar = ScenarioTable.load(table)
    rows = []
    for path in sorted(p for p in src.iterdir() if p.is_dir()):
        log = read_log(path, TOPIC_MAP, read_scene=False, scenarios=sidecar)
        rows += make_windows(log, p.ingest.window, "test", dict(TOPIC_MAP.cameras)).rows
    (tmp_path / "data/windows").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "data/windows/windows.parquet")
    history = torch.tensor([r["history"] for r in rows], dtype=torch.float64).reshape(len(rows), -1, 3)
    future = torch.tensor([r["future"] for r in rows], dtype=torch.float32).reshape(len(rows), -1, 3)
    t_history = (torch.arange(-15, 1, dtype=torch.float64) * 0.1).expand(len(rows), -1)
    pred = ctrv_predict(history, t_history).float()
    ade = window_metrics(pred, future)["ade@6.4s"].tolist()
    ids = [r["window_id"] for r in rows]
    out = tmp_path / "data/eval"
    out.mkdir(parents=True)
    save_file({f"{CTRV.name}@seed0": pred}, str(out / "trajectories.safetensors"),
              metadata={"window_ids": json.dumps(ids)})
    pq.write_table(pa.Table.from_pylist([{"method": CTRV.name, "seed": 0, "window_id": w, "ade@6.4s": a}
                                         for w, a in zip(ids, ade, strict=True)]), out / "per_window.parquet")
    (out / "metrics.json").write_text(json.dumps({"protocol": {"seeds": [0]}}))

    monkeypatch.chdir(tmp_path)
    stages.score.main()
    metrics = json.loads((tmp_path / "data/score/metrics.json").read_text())
    (unscorable,) = metrics["unscorable"]
    assert unscorable["scenario_id"] == "drive_0414" and "2.25 m off every lane" in unscorable["reason"]
    (incomplete,) = metrics["incomplete"]
    assert incomplete["scenario_id"] == "drive_0413" and incomplete["missing"] == [NO_MAP]
    assert metrics["sanity"]["logged_nc_dac_rate"] == pytest.approx(0.5)  # drive_0413 has no DAC
    # at 20 m/s the estimated articulation settles (37.5 m) after the first window's t0 (1.5 s)
    early = sorted(w["window_id"] for w in metrics["unscorable_windows"])
    assert early == ["drive_0412@1.5", "drive_0413@1.5"]
    scored = pq.read_table(tmp_path / "data/score/per_window.parquet").to_pylist()
    logged = [r for r in scored if r["method"] == LOGGED]
    assert {r["scenario_id"] for r in logged} == {"drive_0412", "drive_0413"}
    assert all(r["nc"] == 1.0 and r["dac"] == 1.0 for r in logged if r["scenario_id"] == "drive_0412")
    assert all(math.isnan(r["pdms"]) for r in scored if r["scenario_id"] == "drive_0413")
    assert metrics["methods"][LOGGED]["all"]["pdms"]["mean"] > 0.9  # over drive_0412's windows


def test_the_worlds_map_is_the_travelled_way_its_lanes_and_its_road_as_the_spec_draws_them(world_logs):
    """Against the spec's road directly (the scorer's earlier route): the travelled way as one band
    d in [shift, n w + shift], the lane of a point floor((d - shift) / w), progress the reference
    line's arc length."""
    rng = np.random.default_rng(0)
    for path in world_logs:
        scene = load_log(path).scene
        road, shift = scene.scenario.road, scene.scenario.shift
        s_lo, s_hi = (float(v) for v in to_road(road, *scene.road.right_bounds[0].coords.xy)[0][[0, -1]])
        s = np.arange(s_lo, s_hi, 0.5)
        sh = np.interp(s, road.s, shift)
        x0, y0, _ = road.to_world(s, sh)
        x1, y1, _ = road.to_world(s, road.n_lanes * road.lane_width + sh)
        band = shapely.Polygon(np.concatenate([np.stack([x0, y0], 1), np.stack([x1, y1], 1)[::-1]]))
        assert shapely.symmetric_difference(band, scene.lanes).area < 1e-3 * band.area
        ps = rng.uniform(s_lo + 10, s_hi - 10, 2000)
        pd = rng.uniform(-2.0, road.n_lanes * road.lane_width + 2.0, 2000) + np.interp(ps, road.s, shift)
        px, py, _ = road.to_world(ps, pd)
        want = np.floor((pd - np.interp(ps, road.s, shift)) / road.lane_width).astype(int)
        want[(want < 0) | (want >= road.n_lanes)] = -1
        got = scene.lane_index(px, py)
        clear = np.abs((pd - np.interp(ps, road.s, shift)) / road.lane_width
                       - np.round((pd - np.interp(ps, road.s, shift)) / road.lane_width)) > 0.01
        assert (got[clear] == want[clear]).all()
        on_ref = np.stack(road.to_world(ps[:2], np.interp(ps[:2], road.s, shift))[:2], 1)
        assert abs(np.diff(scene.progress(on_ref))[0] - np.diff(ps[:2])[0]) < 0.05
