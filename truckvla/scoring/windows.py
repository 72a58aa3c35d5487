"""Score the plans of one prediction window in its log's scene: the logged future (the reference,
whose simulated progress EP is measured against) and any number of predicted trajectories."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from truckvla.config import MapSpec, ScoreConfig, TracksSpec
from truckvla.logs.mcap_reader import RawLog, read_log
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.scene import SceneMissing, read_scene
from truckvla.logs.topics import DEFAULT_TOPICS, TopicMap
from truckvla.logs.windows import interpolate_poses
from truckvla.scoring.planning_score import score_rollout, window_scene
from truckvla.scoring.road_map import MapError, load_map, road_map
from truckvla.scoring.scene import ScoringScene, rebuild, scoring_scene, world_map_stretch
from truckvla.scoring.tracker import Rollout, initial_state, local_to_world, track
from truckvla.scoring.tracks import check_scene_frame, ego_scene, read_detections
from truckvla.world.lanelet_map import WORLD_ORIGIN, write_scenario_map

LOGGED = "logged"  # the key of the logged future among a window's plans


@dataclass(frozen=True)
class LoadedLog:
    log: RawLog
    scene: ScoringScene


def load_log(path, topic_map: TopicMap = DEFAULT_TOPICS, scenarios: ScenarioTable | None = None,
             map_source: MapSpec | None = None, tracks: TracksSpec | None = None,
             world_maps: Path | None = None) -> LoadedLog:
    """The log and its scoring scene; LogError (unreadable) or SceneMissing (no usable scene).

    map_source: the Lanelet2 map of every log without a scenario-table row naming its own (`map`,
    `map_origin`); without either, the world's map for a synthetic log, else none. world_maps: a
    directory the world writes a synthetic log's map into (<scenario_id>.osm), read back like a fleet's
    (None: the world's map in memory).
    tracks: the agents' topic (None: the SceneUpdate on topic_map.scene)."""
    if tracks is not None and tracks.kind == "scene_update":
        topic_map = replace(topic_map, scene=tracks.topic)
    log = read_log(path, topic_map, read_scene=True, scenarios=scenarios)
    map_source = table_map(log, scenarios) or map_source
    if map_source is None and world_maps is not None and log.metadata.get("world_seed"):
        map_source = world_map(log, Path(world_maps))
    road = None
    if map_source is not None:
        try:
            road = road_map(load_map(map_source), map_source.path)
        except MapError as e:
            raise SceneMissing(log.path, f"map {e.path}: {e.reason}") from None
    if tracks is not None and tracks.kind != "scene_update":
        logged = read_detections(log, tracks, topic_map.pose.world_frame, topic_map.time_source)
        has_agents = True
    elif len(log.scene):
        logged, has_agents = read_scene(log), True
        check_scene_frame(logged, log)
    elif road is not None:  # a map and no tracks: what needs no agents is scored
        logged, has_agents = ego_scene(log), False
    else:
        logged, has_agents = read_scene(log), True  # raises: no scene ground truth
    return LoadedLog(log, scoring_scene(logged, log.pose[:, :2], road, has_agents))


def world_map(log: RawLog, directory: Path) -> MapSpec:
    """The Lanelet2 map of a synthetic log's scenario around its drive, written by the world into
    `directory`: the same lanes and closed areas as the in-memory map, through lanelet2's writer."""
    scn = rebuild(log.path, log.metadata)
    path = directory / f"{scn.spec.scenario_id}.osm"
    directory.mkdir(parents=True, exist_ok=True)
    write_scenario_map(scn, path, **world_map_stretch(log.metadata, scn, log.pose[:, :2]))
    return MapSpec(str(path), WORLD_ORIGIN)


def table_map(log: RawLog, scenarios: ScenarioTable | None) -> MapSpec | None:
    """The map a scenario-table row names (`map`, relative to the table; `map_origin` "lat lon";
    optional `map_projector`), or None."""
    meta = log.metadata
    if not meta.get("map"):
        return None
    base = Path(scenarios.path).parent if scenarios is not None else Path(".")
    try:
        origin = [float(v) for v in meta.get("map_origin", "").replace(",", " ").split()]
        return MapSpec(str(base / meta["map"]), tuple(origin), meta.get("map_projector", "local_cartesian"))
    except ValueError as e:
        raise SceneMissing(log.path, f"scenario table: map {meta['map']!r} needs map_origin \"lat lon\" "
                                     f"(and map_projector local_cartesian or utm): {e}") from None


@dataclass(frozen=True)
class WindowResult:
    scores: dict[str, dict]  # plan key -> score_rollout's dict
    rollouts: dict[str, Rollout]
    origin: np.ndarray  # (3,) world pose of the window's t0 frame


def score_window(loaded: LoadedLog, t0: float, history: np.ndarray, future: np.ndarray,
                 plans: dict[str, np.ndarray], cfg: ScoreConfig) -> WindowResult:
    """history (16, 3), future (64, 3) and every plan (64, 3) in the t0 frame, as in windows.parquet."""
    log, scene = loaded.log, loaded.scene
    origin = interpolate_poses(log.pose_t, log.pose, np.array([t0]))[0]
    init = initial_state(history, origin, scene.logged.hitch_angle(t0))
    ws = window_scene(scene, t0, len(future), origin[:2])
    rollouts = {LOGGED: track(local_to_world(future, origin), init, cfg.tracker)}
    scores = {LOGGED: score_rollout(rollouts[LOGGED], ws, cfg, None)}
    for key, plan in plans.items():
        rollouts[key] = track(local_to_world(plan, origin), init, cfg.tracker)
        scores[key] = score_rollout(rollouts[key], ws, cfg, scores[LOGGED]["progress_m"])
    return WindowResult(scores, rollouts, origin)
