"""The scene a plan is scored in: the logged agents and statics, and the road from a Lanelet2 map.

Everything is in the frame of the logged poses. The agents (pose, footprint and velocity over time)
and static objects come from the log's tracks topic (truckvla.logs.scene: the world's foxglove
SceneUpdate; truckvla.logs.tracks: vision_msgs Detection3DArray). The road (lanes, drivable area,
closed regions, the progress reference) comes from a Lanelet2 map (truckvla.scoring.road_map):

- a map named for the log (score.map, or the scenario table's map column; the score stage names
  the world's own .osm of a synthetic log's scenario, truckvla.scoring.windows.world_map): read
  with lanelet2 and checked against the logged ego path (road_map.check_alignment) before it is used;
- else, for a synthetic log, the embedded world's map of the scenario its metadata names (family,
  vehicle, world_seed, duration_s): the layout is a pure function of the spec
  (truckvla.world.scenarios.make_scenario), so it is rebuilt, checked against the log (the logged
  static cubes must be the layout's, the logged reference road line the layout's road) and turned
  into the same Lanelet2 map the world writes (truckvla.world.lanelet_map), in memory, over the
  stretch of road around the drive;
- else the log has no map: what needs one (DAC, the lane rule of NC) is not scored, and `missing` says so.

A log whose spec cannot be rebuilt, whose rebuilt layout does not match what it logged, or whose map
does not align with its ego path is not scored (SceneMissing says why).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from truckvla.logs.scene import LoggedScene, SceneMissing
from truckvla.scoring.road_map import MapError, RoadMap, check_alignment, road_map
from truckvla.world.lanelet_map import scenario_lanelet_map
from truckvla.world.road import to_road
from truckvla.world.scenarios import Scenario, make_scenario
from truckvla.world.types import ScenarioSpec

DEVICE_KINDS = ("cone", "barrel", "drum", "flare")  # channelizing devices (the world's drum is its "barrel")
MATCH_TOLERANCE_M = 0.01  # logged vs rebuilt static positions (both are doubles of the same numbers)
ROAD_TOLERANCE_M = 0.05  # logged reference line vs the rebuilt road (10 m polyline vs the 0.5 m samples)
# the world's map is built this far around the logged drive; a named map is cut to MARGIN_AHEAD_M of it
MARGIN_BEHIND_M, MARGIN_AHEAD_M = 80.0, 320.0
NO_MAP = "no map: DAC not scored, nor NC where a side contact needs the lane rule (Truck-PDMS not given)"
NO_TRACKS = "no tracks: NC and TTC not scored (Truck-PDMS not given)"
NO_KINDS = "the statics carry no class: device clearance and strikes not scored"
_EMPTY = shapely.GeometryCollection()


@dataclass(frozen=True)
class ScoringScene:
    logged: LoggedScene
    road: RoadMap | None  # None: the log has no map
    reference: shapely.LineString  # what progress is measured along (the map's, else the logged path)
    static_kind: tuple[str, ...]  # kind of each logged static box ("unknown" where the log has none)
    is_device: np.ndarray  # (S,) bool: cone, drum or flare
    scenario: Scenario | None = None  # the rebuilt world layout (synthetic logs scored on the world's map)
    has_agents: bool = True  # the log has a tracks topic (False: NC and TTC are not scored)
    missing: tuple[str, ...] = ()  # what the log lacks, and what is not scored for it

    @property
    def drivable(self) -> shapely.Geometry:
        return _EMPTY if self.road is None else self.road.drivable

    @property
    def lanes(self) -> shapely.Geometry:
        """The travelled way alone (no exclusions)."""
        return _EMPTY if self.road is None else self.road.travelled

    @property
    def closed(self) -> tuple[shapely.Geometry, ...]:
        return () if self.road is None else self.road.closed

    @property
    def devices(self) -> np.ndarray:
        return self.logged.statics[self.is_device]

    def lane_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lane of world points (-1 off every lane); the map's lane polygons."""
        if self.road is None:
            raise ValueError(f"{self.logged.path}: {NO_MAP}")
        return self.road.lane_index(x, y)

    def progress(self, xy: np.ndarray) -> np.ndarray:
        """Arc length along the progress reference of each point (N, 2)."""
        return shapely.line_locate_point(self.reference, shapely.points(np.asarray(xy, dtype=float)))


def spec_of(logged: LoggedScene) -> ScenarioSpec:
    return spec_from(logged.path, logged.metadata)


def spec_from(path, meta: dict) -> ScenarioSpec:
    """The world spec a synthetic log's scenario record names; SceneMissing when it names none whole."""
    missing = [k for k in ("scenario_id", "family", "vehicle", "world_seed", "duration_s") if not meta.get(k)]
    if missing:
        raise SceneMissing(path, f"the scenario record has no {', '.join(missing)}: the drivable area and "
                                 "its closed regions are rebuilt from the world spec, which needs them")
    try:
        return ScenarioSpec(meta["scenario_id"], meta["family"], meta["vehicle"], int(meta["world_seed"]),
                            float(meta["duration_s"]))
    except ValueError as e:
        raise SceneMissing(path, f"the scenario record's world_seed/duration_s do not parse ({e})") from None


def rebuild(path, meta: dict) -> Scenario:
    """The layout of a synthetic log's world spec (make_scenario); SceneMissing when it cannot be."""
    spec = spec_from(path, meta)
    try:
        return make_scenario(spec)
    except ValueError as e:
        raise SceneMissing(path, f"the world cannot rebuild scenario {spec.scenario_id}: {e}") from None


def is_synthetic(logged: LoggedScene) -> bool:
    """The log names a world spec (world_seed is only ever written by the world)."""
    return bool(logged.metadata.get("world_seed"))


def scoring_scene(logged: LoggedScene, ego_xy: np.ndarray, road: RoadMap | None = None,
                  has_agents: bool = True) -> ScoringScene:
    """The scene of a log: `ego_xy` (N, 2) are the logged ego positions, `road` the map named for the
    log (None: the world's map for a synthetic log, else no map)."""
    if not logged.articulated:
        raise SceneMissing(logged.path, "the ego is not a tractor-semitrailer (its scene entity has one "
                                        "cube): Truck-PDMS scores articulated trucks only")
    missing = [] if has_agents else [NO_TRACKS]
    scn = None
    if road is not None:
        road = road.around(ego_xy, MARGIN_AHEAD_M)
        try:
            check_alignment(road, ego_xy, logged.path)
        except MapError as e:
            raise SceneMissing(logged.path, f"map {e.path}: {e.reason}") from None
        kinds = logged.static_kind
        if kinds is None and is_synthetic(logged):  # the world's SceneUpdate: the spec knows the kinds
            scn = rebuild(logged.path, logged.metadata)
            kinds = _match_statics(logged, scn)
            _check_road(logged, scn)
    elif is_synthetic(logged):
        scn = rebuild(logged.path, logged.metadata)
        kinds = _match_statics(logged, scn)
        _check_road(logged, scn)
        road = _world_map(logged, scn, ego_xy)
    else:
        kinds = logged.static_kind
        missing.append(NO_MAP)
    if kinds is None:
        kinds = ("unknown",) * len(logged.statics)
        if len(logged.statics):
            missing.append(NO_KINDS)
    reference = road.reference(ego_xy[0]) if road is not None else shapely.LineString(ego_xy[:, :2])
    is_device = np.array([k in DEVICE_KINDS for k in kinds], dtype=bool)
    return ScoringScene(logged, road, reference, tuple(kinds), is_device, scn, has_agents, tuple(missing))


def _world_map(logged: LoggedScene, scn: Scenario, ego_xy: np.ndarray) -> RoadMap:
    llmap = scenario_lanelet_map(scn, **world_map_stretch(logged.metadata, scn, ego_xy))
    return road_map(llmap, f"the world's map of {scn.spec.scenario_id} (world_seed {scn.spec.seed})")


def world_map_stretch(metadata: dict, scn: Scenario, ego_xy: np.ndarray) -> dict:
    """What of the world's road a log's map covers: MARGIN_BEHIND_M behind the logged drive to
    MARGIN_AHEAD_M ahead of it, with the taper side of the log's start lane."""
    s_ego, _ = to_road(scn.road, ego_xy[:, 0], ego_xy[:, 1])
    return {"start_lane": int(metadata.get("ego_start_lane", scn.ego_lane)),
            "s_lo": max(float(scn.road.s[0]), float(s_ego.min()) - MARGIN_BEHIND_M),
            "s_hi": min(float(scn.road.s[-1]), float(s_ego.max()) + MARGIN_AHEAD_M)}


def _match_statics(logged: LoggedScene, scn: Scenario) -> tuple[str, ...]:
    want = np.array([(o.x, o.y) for o in scn.statics]).reshape(-1, 2)
    got = logged.statics[:, :2]
    if len(want) != len(got) or (len(got) and np.abs(want - got).max() > MATCH_TOLERANCE_M):
        raise SceneMissing(
            logged.path,
            f"the world spec (world_seed {logged.metadata.get('world_seed')}) rebuilds {len(want)} static "
            f"objects that do not match the log's {len(got)}: the world code changed since the log was "
            "written, so its closed regions cannot be trusted; re-run synth",
        )
    return tuple(o.kind for o in scn.statics)


def _check_road(logged: LoggedScene, scn: Scenario) -> None:
    """The writer's second road line is the reference line (d = 0); it must lie on the rebuilt road."""
    if len(logged.lines) < 2:
        raise SceneMissing(logged.path, "the scene has no road lines, so the road cannot be checked")
    ref = logged.lines[1]
    _, d = to_road(scn.road, ref[:, 0], ref[:, 1])
    if np.abs(d).max() > ROAD_TOLERANCE_M:
        raise SceneMissing(logged.path, f"the logged road is {np.abs(d).max():.2f} m off the world spec's "
                                        "road: the world code changed since the log was written; "
                                        "re-run synth")
