"""The road a plan is scored on, from a Lanelet2 map: lanes, the drivable area and its closed regions.

A map is read with the `lanelet2` package (`load_map`: a `.osm` and its projection origin) or built
in memory (the embedded world's road, truckvla.world.lanelet_map); `road_map` turns it into shapely
geometry in the frame the logged poses are in:

- lanes: lanelets of a DRIVABLE_SUBTYPES subtype, chained by shared end points (a lanelet follows
  another when its bounds start where the other's end), one polygon per chain; shoulders, sidewalks
  and bicycle lanes are not lanes (nuPlan/NAVSIM: the travelled way is what a plan may use);
- closed regions: areas of a CLOSED_SUBTYPES subtype (closed lanes, work zones, keep-out regions);
- the drivable area: the union of the lanes less every closed region;
- the progress reference: the right bound of the rightmost lane (a chain whose right bound is no
  lanelet's left bound) nearest the ego's first pose; EP measures arc length along it.

`check_alignment` rejects a map whose projection puts the logged ego path off every lane, with the
measured offset, before anything is scored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from truckvla.config import MapSpec
from truckvla.logs.scene import SceneMissing

DRIVABLE_SUBTYPES = ("highway", "road")  # Lanelet2 lanelet subtypes a truck's plan may use
CLOSED_SUBTYPES = ("closed", "keepout", "construction")  # area subtypes closed to traffic
# The ego's drive-axle centre may stray this far outside every lane (localisation error, a wheel on
# the line) before the map is taken to be misaligned; further out nothing of the log is scored.
ALIGN_TOLERANCE_M = 0.5


class MapError(SceneMissing):
    """The map cannot be used for this log: `path` (the map) and why, with the measured fault."""


@dataclass(frozen=True)
class RoadMap:
    source: str  # the .osm, or a description of an in-memory map
    lanes: tuple[shapely.Geometry, ...]  # one polygon per lane (chained lanelets)
    rightmost: tuple[bool, ...]  # per lane: no lanelet lies to its right
    right_bounds: tuple[shapely.LineString, ...]  # per lane: its right bound, in driving direction
    closed: tuple[shapely.Geometry, ...]
    travelled: shapely.Geometry  # union of the lanes (prepared)
    drivable: shapely.Geometry  # travelled less the closed regions (prepared)

    def lane_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lane of each point (its index in `lanes`; -1 off every lane)."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        out = np.full(x.shape, -1, dtype=int)
        for i, lane in reversed(list(enumerate(self.lanes))):
            out[shapely.intersects_xy(lane, x, y)] = i
        return out

    def around(self, xy: np.ndarray, margin_m: float) -> RoadMap:
        """The lanes and closed regions within `margin_m` of the path `xy` (N, 2): a city's map has
        thousands of lanes a drive never comes near, and every lane is tested for every footprint."""
        near = shapely.buffer(shapely.LineString(np.asarray(xy, dtype=float)[:, :2]), margin_m)
        keep = [i for i, lane in enumerate(self.lanes) if shapely.intersects(lane, near)]
        if len(keep) == len(self.lanes):
            return self
        closed = tuple(c for c in self.closed if shapely.intersects(c, near))
        return _assemble(self.source, [self.lanes[i] for i in keep], [self.rightmost[i] for i in keep],
                         [self.right_bounds[i] for i in keep], closed)

    def reference(self, xy: np.ndarray) -> shapely.LineString:
        """The progress reference near the point `xy` (module docstring)."""
        candidates = [i for i, r in enumerate(self.rightmost) if r] or list(range(len(self.lanes)))
        point = shapely.Point(*xy)
        best = min(candidates, key=lambda i: shapely.distance(self.lanes[i], point))
        return self.right_bounds[best]


def load_map(source: MapSpec):
    """The lanelet2 LaneletMap of `source`; MapError when the file is missing or does not parse."""
    from lanelet2.io import Origin, load
    from lanelet2.projection import LocalCartesianProjector, UtmProjector

    path = Path(source.path)
    if not path.is_file():
        raise MapError(path, "the Lanelet2 map named for this log does not exist (score.map.path or the "
                             "scenario table's map column)")
    projector = (LocalCartesianProjector if source.projector == "local_cartesian" else UtmProjector)(
        Origin(*source.origin))
    try:
        return load(str(path), projector)
    except RuntimeError as e:
        raise MapError(path, f"lanelet2 cannot parse the map ({str(e).strip()})") from None


def road_map(llmap, source: str) -> RoadMap:
    """Lanes, closed regions and the drivable area of a lanelet2 LaneletMap (module docstring)."""
    lanelets = [ll for ll in llmap.laneletLayer if _attr(ll, "subtype") in DRIVABLE_SUBTYPES]
    if not lanelets:
        raise MapError(source, f"the map has no lanelet of subtype {' or '.join(DRIVABLE_SUBTYPES)}: "
                               "no lane to score a plan in")
    chains = _chains(lanelets)
    left_ids = {ll.leftBound.id for ll in lanelets}
    lanes, rightmost, right_bounds = [], [], []
    for chain in chains:
        left = _joined([_xy(ll.leftBound) for ll in chain])
        right = _joined([_xy(ll.rightBound) for ll in chain])
        lanes.append(shapely.make_valid(shapely.Polygon(np.concatenate([right, left[::-1]]))))
        rightmost.append(all(ll.rightBound.id not in left_ids for ll in chain))
        right_bounds.append(shapely.LineString(right))
    closed = []
    for area in llmap.areaLayer:
        if _attr(area, "subtype") not in CLOSED_SUBTYPES:
            continue
        ring = _joined([_xy(ls) for ls in area.outerBound])
        if len(ring) >= 3:
            closed.append(shapely.make_valid(shapely.Polygon(ring)))
    return _assemble(str(source), lanes, rightmost, right_bounds, tuple(closed))


def _assemble(source: str, lanes, rightmost, right_bounds, closed) -> RoadMap:
    travelled = shapely.union_all(lanes) if lanes else shapely.GeometryCollection()
    drivable = travelled.difference(shapely.union_all(closed)) if closed else travelled
    for g in (*lanes, travelled, drivable):
        shapely.prepare(g)
    return RoadMap(source, tuple(lanes), tuple(rightmost), tuple(right_bounds), tuple(closed),
                   travelled, drivable)


def check_alignment(road: RoadMap, ego_xy: np.ndarray, log_path) -> float:
    """The largest distance (m) of a logged ego position from every lane; MapError past the tolerance."""
    points = shapely.points(np.asarray(ego_xy, dtype=float)[:, :2])
    dist = shapely.distance(road.travelled, points)
    worst = int(np.argmax(dist))
    offset = float(dist[worst])
    if offset > ALIGN_TOLERANCE_M:
        off = float(np.mean(dist > ALIGN_TOLERANCE_M))
        raise MapError(road.source, f"misaligned with {log_path}: the logged ego path is up to "
                                    f"{offset:.2f} m off every lane ({off:.0%} of its poses beyond "
                                    f"{ALIGN_TOLERANCE_M} m; "
                                    f"worst at pose {worst}, x = {ego_xy[worst, 0]:.1f}, y = "
                                    f"{ego_xy[worst, 1]:.1f}): check the map's projection origin and "
                                    "the pose topic's frame; nothing of this log is scored")
    return offset


def _attr(primitive, key: str) -> str:
    return str(primitive.attributes[key]) if key in primitive.attributes else ""


def _xy(ls) -> np.ndarray:
    return np.array([(p.x, p.y) for p in ls], dtype=float).reshape(-1, 2)


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """Polylines end to end, a point shared by consecutive parts kept once."""
    out = [parts[0]]
    for p in parts[1:]:
        out.append(p[1:] if len(p) and np.allclose(p[0], out[-1][-1]) else p)
    return np.concatenate(out)


def _chains(lanelets) -> list[list]:
    """Lanelets chained into lanes: b follows a when both of b's bounds start on the points a's end on."""
    def ends(ll, k):
        return ll.leftBound[k].id, ll.rightBound[k].id

    starts = {ends(ll, 0): ll for ll in lanelets}
    successor = {ll.id: starts.get(ends(ll, -1)) for ll in lanelets}
    has_pred = {s.id for s in successor.values() if s is not None}
    chains, seen = [], set()
    for ll in sorted(lanelets, key=lambda ll: ll.id):
        if ll.id in has_pred or ll.id in seen:
            continue
        chain = []
        while ll is not None and ll.id not in seen:
            seen.add(ll.id)
            chain.append(ll)
            ll = successor[ll.id]
        chains.append(chain)
    for ll in sorted(lanelets, key=lambda ll: ll.id):  # loops (a ring road) have no first lanelet
        if ll.id not in seen:
            seen.add(ll.id)
            chains.append([ll])
    return chains
