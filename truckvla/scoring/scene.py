"""The scene a plan is scored in: the logged scene plus the drivable area, in the world frame.

What comes from the log (truckvla.logs.scene): the static objects' boxes, every actor's track, the
ego's articulation at t0. What the logs do not carry, the drivable area and its exclusions, comes
from the scenario spec the log's metadata names (family, vehicle, world_seed, duration_s): the
world's layout is a pure function of the spec (truckvla.world.scenarios.make_scenario), so it is
rebuilt here and checked against the log (the logged static cubes must be the layout's, the logged
reference road line the layout's road) before it is used. A log whose spec cannot be rebuilt, or whose
rebuilt layout does not match what it logged, is not scored (SceneMissing says why).

Drivable area = the travelled way (lane 0's right edge to the last lane's left edge, moved with a
work zone's lane shift; shoulders are not lanes, as in nuPlan/NAVSIM maps) minus every closed region
of a work zone or incident: the full-width band from `s_full` to `s_end`, and over the taper
(`s_start`..`s_full`) a wedge growing linearly, as the taper's devices do, from the band's far side
on the travelled way (where the devices start) to the full band; beyond the travelled way (the
shoulder) a band is closed from `s_start` on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from truckvla.logs.scene import LoggedScene, SceneMissing
from truckvla.world.road import to_road
from truckvla.world.scenarios import Closure, Scenario, closure_band, make_scenario
from truckvla.world.types import ScenarioSpec

DEVICE_KINDS = ("cone", "barrel", "flare")  # channelizing devices (the world's drum is its "barrel")
MATCH_TOLERANCE_M = 0.01  # logged vs rebuilt static positions (both are doubles of the same numbers)
ROAD_TOLERANCE_M = 0.05  # logged reference line vs the rebuilt road (10 m polyline vs the 0.5 m samples)
MARGIN_BEHIND_M, MARGIN_AHEAD_M = 80.0, 320.0  # drivable area built this far around the logged drive


@dataclass(frozen=True)
class ScoringScene:
    logged: LoggedScene
    scenario: Scenario  # the rebuilt layout (road, closures, lane shift)
    drivable: shapely.Geometry  # world frame, prepared
    lanes: shapely.Geometry  # the travelled way alone (no exclusions)
    closed: tuple[shapely.Geometry, ...]  # closed regions (world frame), for drawing
    static_kind: tuple[str, ...]  # kind of each logged static box
    is_device: np.ndarray  # (S,) bool: cone, drum or flare

    @property
    def devices(self) -> np.ndarray:
        return self.logged.statics[self.is_device]

    def lane_index(self, x: np.ndarray, y: np.ndarray, s_guess: np.ndarray | None = None) -> np.ndarray:
        """Lane of world points (0 = rightmost; < 0 or >= n_lanes off the travelled way)."""
        road = self.scenario.road
        s, d = to_road(road, x, y, s_guess)
        return np.floor((d - np.interp(s, road.s, self.scenario.shift)) / road.lane_width).astype(int)


def spec_of(logged: LoggedScene) -> ScenarioSpec:
    meta = logged.metadata
    missing = [k for k in ("scenario_id", "family", "vehicle", "world_seed", "duration_s") if not meta.get(k)]
    if missing:
        raise SceneMissing(logged.path, f"the scenario record has no {', '.join(missing)}: the drivable "
                                        "area and its closed regions are rebuilt from the world spec, "
                                        "which needs them")
    try:
        return ScenarioSpec(meta["scenario_id"], meta["family"], meta["vehicle"], int(meta["world_seed"]),
                            float(meta["duration_s"]))
    except ValueError as e:
        raise SceneMissing(logged.path, f"the scenario record's world_seed/duration_s do not parse ({e})"
                           ) from None


def scoring_scene(logged: LoggedScene, ego_xy: np.ndarray) -> ScoringScene:
    """Rebuild and check the layout of the log's spec; `ego_xy` (N, 2) are the logged ego positions."""
    if not logged.articulated:
        raise SceneMissing(logged.path, "the ego is not a tractor-semitrailer (its scene entity has one "
                                        "cube): Truck-PDMS scores articulated trucks only")
    spec = spec_of(logged)
    try:
        scn = make_scenario(spec)
    except ValueError as e:
        raise SceneMissing(logged.path, f"the world cannot rebuild scenario {spec.scenario_id}: {e}"
                           ) from None
    kinds = _match_statics(logged, scn)
    _check_road(logged, scn)
    s_ego, _ = to_road(scn.road, ego_xy[:, 0], ego_xy[:, 1])
    s_lo = max(float(scn.road.s[0]), float(s_ego.min()) - MARGIN_BEHIND_M)
    s_hi = min(float(scn.road.s[-1]), float(s_ego.max()) + MARGIN_AHEAD_M)
    lanes = _band(scn, np.arange(s_lo, s_hi, 1.0), 0.0, scn.road.n_lanes * scn.road.lane_width, shifted=True)
    start_lane = int(logged.metadata.get("ego_start_lane", scn.ego_lane))
    regions = (_closed_region(scn, c, start_lane, s_lo, s_hi) for c in scn.closures)
    closed = tuple(r for r in regions if r is not None)
    drivable = lanes.difference(shapely.union_all(closed)) if closed else lanes
    shapely.prepare(drivable)
    is_device = np.array([k in DEVICE_KINDS for k in kinds], dtype=bool)
    return ScoringScene(logged, scn, drivable, lanes, closed, kinds, is_device)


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


def _band(scn: Scenario, s: np.ndarray, d_lo, d_hi, shifted: bool) -> shapely.Geometry:
    sh = np.interp(s, scn.road.s, scn.shift) if shifted else 0.0
    lo = np.broadcast_to(d_lo + sh, s.shape)
    hi = np.broadcast_to(d_hi + sh, s.shape)
    x0, y0, _ = scn.road.to_world(s, lo)
    x1, y1, _ = scn.road.to_world(s, hi)
    ring = np.concatenate([np.stack([x0, y0], 1), np.stack([x1, y1], 1)[::-1]])
    return shapely.make_valid(shapely.Polygon(ring))


def _closed_region(scn: Scenario, c: Closure, start_lane: int, s_lo: float, s_hi: float):
    a, b = max(c.s_start, s_lo), min(c.s_end, s_hi)
    if not b > a:
        return None
    s = np.unique(np.concatenate([np.arange(a, b, 1.0), [b], [c.s_full] if a < c.s_full < b else []]))
    lo, hi = closure_band(scn, c, s)
    width = scn.road.n_lanes * scn.road.lane_width
    if c.d_lo <= 0.0:
        far_low = True  # the band takes the right edge: its taper starts there
    elif c.d_hi >= width:
        far_low = False
    else:  # a middle lane: the taper starts on the side away from the ego (truckvla.world.scenarios)
        far_low = start_lane > c.lanes[0] if c.lanes else True
    # the taper's devices start on the travelled way's edge (or the lane's far edge), not beyond it
    grow = np.clip((s - c.s_start) / max(c.s_full - c.s_start, 1e-6), 0.0, 1.0)
    sh = np.interp(s, scn.road.s, scn.shift)
    if far_low:
        edge = np.maximum(lo, sh)
        hi = edge + grow * (hi - edge)
    else:
        edge = np.minimum(hi, width + sh)
        lo = edge - grow * (edge - lo)
    x0, y0, _ = scn.road.to_world(s, lo)
    x1, y1, _ = scn.road.to_world(s, hi)
    ring = np.concatenate([np.stack([x0, y0], 1), np.stack([x1, y1], 1)[::-1]])
    return shapely.make_valid(shapely.Polygon(ring))
