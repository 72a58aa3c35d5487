"""A scenario's road as a Lanelet2 map: its lanes as lanelets, its closed regions as areas.

The map is built with the `lanelet2` package's own types and written with its own writer
(`lanelet2.io.write`), so the scorer reads the embedded world's road exactly as it reads a fleet's
map (truckvla.scoring.road_map). Lane i (0 = rightmost) is a chain of lanelets of SEGMENT_M metres
between the bounds d = i w + shift(s) and (i + 1) w + shift(s) (a work zone's lane shift moves them),
sampled every SPACING_M metres; neighbouring lanes share their bound line strings and consecutive
lanelets their end points, as in a hand-made Lanelet2 map. Shoulders are not lanes (nuPlan/NAVSIM
maps: the travelled way is what a plan may use).

Closed regions (a work zone's or an incident's, truckvla.world.scenarios.Closure) are areas of
subtype CLOSED_SUBTYPE: the full-width band from `s_full` to `s_end`, and over the taper
(`s_start`..`s_full`) a wedge growing linearly, as the taper's devices do, from the band's far side
on the travelled way (where the devices start) to the full band; beyond the travelled way (the
shoulder) a band is closed from `s_start` on.

World frame -> geodetic: a local east-north-up frame at WORLD_ORIGIN (LocalCartesianProjector); the
world has no place on Earth, so the origin is a convention, written beside the map by whoever names it.
"""

from __future__ import annotations

import itertools

import numpy as np
import shapely
from lanelet2.core import Area, AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d
from lanelet2.io import Origin, write
from lanelet2.projection import LocalCartesianProjector

from truckvla.world.scenarios import Closure, Scenario, closure_band

WORLD_ORIGIN = (40.7608, -111.8910)  # lat, lon of the world frame's (0, 0): a convention, see above
SPACING_M = 1.0  # bound sample spacing: a 1 m chord of a 300 m radius is 0.4 mm off the arc
SEGMENT_M = 100.0  # lanelet length along the road
CLOSED_SUBTYPE = "closed"  # area subtype of a region closed to traffic
LANELET_ATTRIBUTES = {"type": "lanelet", "subtype": "highway", "location": "nonurban", "one_way": "yes"}


def world_projector(origin: tuple[float, float] = WORLD_ORIGIN) -> LocalCartesianProjector:
    return LocalCartesianProjector(Origin(*origin))


def write_scenario_map(scn: Scenario, path, origin: tuple[float, float] = WORLD_ORIGIN, **stretch) -> None:
    """The scenario's map (`scenario_lanelet_map`; `stretch`: its start_lane, s_lo, s_hi, default the
    whole road) as a Lanelet2 .osm at `path`."""
    write(str(path), scenario_lanelet_map(scn, **stretch), world_projector(origin))


def scenario_lanelet_map(scn: Scenario, start_lane: int | None = None, s_lo: float | None = None,
                         s_hi: float | None = None) -> LaneletMap:
    """The lanelets of every lane and the closed areas over s in [s_lo, s_hi] (default: the whole road).
    `start_lane` (default the scenario's) decides the side a middle-lane closure's taper starts on."""
    road = scn.road
    s_lo = float(road.s[0]) if s_lo is None else s_lo
    s_hi = float(road.s[-1]) if s_hi is None else s_hi
    start_lane = scn.ego_lane if start_lane is None else start_lane
    s = np.unique(np.concatenate([np.arange(s_lo, s_hi, SPACING_M), [s_hi]]))
    cuts = np.unique(np.concatenate([np.searchsorted(s, np.arange(s_lo, s_hi, SEGMENT_M)), [len(s) - 1]]))
    sh = np.interp(s, road.s, scn.shift)
    out = LaneletMap()
    ids = itertools.count(1)  # deterministic, unlike lanelet2.core.getId's process-wide counter
    bounds = []  # bounds[k][j]: line string k (d = k w + shift) over segment j
    for k in range(road.n_lanes + 1):
        x, y, _ = road.to_world(s, k * road.lane_width + sh)
        points = [Point3d(next(ids), float(a), float(b), 0.0) for a, b in zip(x, y, strict=True)]
        outer = k in (0, road.n_lanes)
        attrs = {"type": "line_thin", "subtype": "solid" if outer else "dashed"}
        bounds.append([LineString3d(next(ids), points[i:j + 1], AttributeMap(attrs))
                       for i, j in zip(cuts[:-1], cuts[1:], strict=True)])
    for lane in range(road.n_lanes):
        for left, right in zip(bounds[lane + 1], bounds[lane], strict=True):
            out.add(Lanelet(next(ids), left, right, AttributeMap({**LANELET_ATTRIBUTES, "lane": str(lane)})))
    for c in scn.closures:
        ring = closed_region_ring(scn, c, start_lane, s_lo, s_hi)
        if ring is None:
            continue
        points = [Point3d(next(ids), float(a), float(b), 0.0) for a, b in ring]
        outline = LineString3d(next(ids), [*points, points[0]], AttributeMap({"type": "keepout"}))
        attrs = {"type": "multipolygon", "subtype": CLOSED_SUBTYPE, "closure": c.kind}
        out.add(Area(next(ids), [outline], [], AttributeMap(attrs)))
    return out


def closed_region_ring(scn: Scenario, c: Closure, start_lane: int, s_lo: float, s_hi: float):
    """(P, 2) outline of the part of closure `c` within [s_lo, s_hi] (module docstring), or None."""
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
    # where the wedge starts with zero width the outline touches itself: drop the repeated points
    keep = np.concatenate([[True], np.hypot(*np.diff(ring, axis=0).T) > 1e-9])
    ring = ring[keep]
    return ring if shapely.Polygon(ring).area > 0.0 else None
