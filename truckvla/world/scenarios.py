"""Seeded scenario layouts: work zones (MUTCD Part 6), incident scenes, general highway driving.

A layout is everything that does not depend on how the ego drives: the road, posted limits, closed
regions, channelizing devices, scene actors (stopped, emergency, pedestrians) and the initial
traffic. All positions are drawn in road coordinates (s, d) and converted to the world once.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from truckvla.world.road import DS, FT, MPH, make_road, road_curvature
from truckvla.world.traffic import TrafficInit, empty_traffic
from truckvla.world.types import FAMILIES, Actor, Road, ScenarioSpec, StaticObject

EGO_S0 = 200.0  # arc length where the ego starts: room behind it for following traffic

# BGR colours
ORANGE = (0, 110, 255)
DRUM = (0, 90, 235)
FLARE = (60, 40, 255)
SIGN = (0, 150, 255)
AMBER = (0, 190, 255)
CONCRETE = (175, 178, 180)
HIVIS = (40, 235, 200)
CAR_COLORS = (
    (235, 235, 235),
    (30, 30, 32),
    (175, 175, 178),
    (40, 40, 190),
    (150, 70, 30),
    (105, 105, 108),
    (50, 90, 45),
    (70, 130, 190),
    (120, 40, 110),
)
TRAILER_COLORS = ((228, 228, 226), (200, 200, 198), (60, 60, 170), (150, 120, 70))

# MUTCD 2009 Table 6C-2: longitudinal buffer space (ft) by speed (mph)
_BUFFER_MPH = [20, 25, 30, 35, 40, 45, 50, 55, 60, 65, 70, 75]
_BUFFER_FT = [115, 155, 200, 250, 305, 360, 425, 495, 570, 645, 730, 820]

EMERGENCY = {  # name: (length, width, height), colour
    "police": ((5.1, 2.0, 1.6), (235, 235, 235)),
    "fire": ((10.5, 2.5, 3.3), (30, 30, 200)),
    "ambulance": ((6.8, 2.4, 2.9), (240, 240, 240)),
    "tow": ((7.5, 2.5, 2.9), (20, 150, 230)),
}


def taper_length_ft(w_ft: float, s_mph: float) -> float:
    """MUTCD Table 6C-4 merging taper: L = W S for S >= 45 mph, W S^2 / 60 below."""
    return w_ft * s_mph if s_mph >= 45 else w_ft * s_mph**2 / 60.0


def buffer_length_ft(s_mph: float) -> float:
    return float(np.interp(s_mph, _BUFFER_MPH, _BUFFER_FT))


@dataclass(frozen=True)
class Closure:
    """A region of the road closed to traffic. Devices begin at s_start; from s_full to s_end the band
    d_lo + shift(s) <= d <= d_hi + shift(s) is fully closed. `lanes` are the travel lanes it takes."""

    kind: str  # "work_zone", "incident" (in a lane) or "shoulder"
    lanes: tuple[int, ...]
    s_start: float
    s_full: float
    s_end: float
    d_lo: float
    d_hi: float


@dataclass(frozen=True)
class Scenario:
    spec: ScenarioSpec
    road: Road
    kappa: np.ndarray  # (M,) road curvature
    limit: np.ndarray  # (M,) posted speed limit, m/s
    shift: np.ndarray  # (M,) lateral shift of every open lane centre (work-zone lane shift), m
    closures: tuple[Closure, ...]
    slow_zones: tuple[tuple[float, float], ...]  # incident scenes: move over or slow down ~20 mph
    traffic_slow: np.ndarray  # (M,) speed traffic slows to near scenes (rubbernecking), m/s
    statics: tuple[StaticObject, ...]
    actors: tuple[Actor, ...]  # scene actors with poses for every frame
    traffic: TrafficInit
    ego_lane: int
    ego_s0: float
    n_frames: int
    subtype: str
    info: dict = field(default_factory=dict)

    def lane_center(self, lane, s):
        return self.road.lane_center(lane) + np.interp(s, self.road.s, self.shift)

    def blocked(self, lanes, s, upstream: float = 250.0, downstream: float = 30.0):
        """Whether lane `lanes[k]` is closed at or within `upstream` metres ahead of s[k]."""
        out = np.zeros(np.shape(lanes), dtype=bool)
        for c in self.closures:
            if c.lanes:
                out |= np.isin(lanes, c.lanes) & (s > c.s_start - upstream) & (s < c.s_end + downstream)
        return out


def closure_band(scn: Scenario, c: Closure, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sh = np.interp(s, scn.road.s, scn.shift)
    return c.d_lo + sh, c.d_hi + sh


# ---------------------------------------------------------------------------------------------
# spec lists


def scenario_specs(
    corpus: str, counts, vehicle: str, duration_s: float, base_seed: int
) -> list[ScenarioSpec]:
    """Specs for one corpus: `counts` maps family -> number (a dict or an object with attributes).

    Seeds come from (base_seed, corpus, family, index) so corpora never share a world."""
    specs = []
    for fam_idx, family in enumerate(FAMILIES):
        n = counts.get(family, 0) if isinstance(counts, dict) else getattr(counts, family, 0)
        for i in range(int(n)):
            ss = np.random.SeedSequence([int(base_seed), zlib.crc32(corpus.encode()), fam_idx, i])
            seed = int(ss.generate_state(1, np.uint32)[0])
            specs.append(ScenarioSpec(f"{corpus}-{family}-{i:04d}", family, vehicle, seed, float(duration_s)))
    return specs


# ---------------------------------------------------------------------------------------------
# helpers


@dataclass
class _Layout:
    """Mutable accumulator while a family builder places things."""

    rng: np.random.Generator
    road: Road
    n_frames: int
    statics: list = field(default_factory=list)
    actors: list = field(default_factory=list)

    def static(self, kind, s, d, size, color, flashing=False, yaw=0.0):
        x, y, h = self.road.to_world(np.atleast_1d(s), np.atleast_1d(d))
        for xi, yi, hi in zip(x, y, h, strict=True):
            self.statics.append(
                StaticObject(kind, float(xi), float(yi), float(hi + yaw), size, color, flashing)
            )

    def stopped(self, kind, s, d, size, color, yaw=0.0, flashing=False):
        x, y, h = self.road.to_world(np.array([s]), np.array([d]))
        pose = np.array([[x[0], y[0], h[0] + yaw]])
        self.actors.append(Actor(kind, np.repeat(pose, self.n_frames, 0), size, color, flashing))

    def pedestrian(self, s_rng, d_rng, color):
        """A person walking back and forth inside a rectangle, or standing."""
        rng = self.rng
        a = np.array([rng.uniform(*s_rng), rng.uniform(*d_rng)])
        b = np.array([rng.uniform(*s_rng), rng.uniform(*d_rng)]) if rng.random() < 0.6 else a
        span = max(float(np.hypot(*(b - a))), 1e-6)
        t = np.arange(self.n_frames) * 0.1
        u = t * rng.uniform(0.5, 1.3) / span + rng.uniform(0, 2)
        tri = 1.0 - np.abs((u % 2.0) - 1.0)  # 0 -> 1 -> 0 triangle wave
        p = a + (b - a) * tri[:, None]
        x, y, h = self.road.to_world(p[:, 0], p[:, 1])
        walk_dir = np.where(np.gradient(tri) >= 0, 0.0, np.pi) + np.arctan2(*(b - a)[::-1])
        yaw = h + (walk_dir if span > 1e-3 else rng.uniform(-np.pi, np.pi))
        self.actors.append(Actor("pedestrian", np.stack([x, y, yaw], 1), (0.5, 0.6, 1.75), color))


def _line(s0, s1, d0, d1, spacing):
    n = max(int(np.ceil((s1 - s0) / spacing)), 1) + 1
    return np.linspace(s0, s1, n), np.linspace(d0, d1, n)


def _speed_profile(road: Road, zones) -> np.ndarray:
    lim = np.full(len(road.s), road.speed_limit)
    for s0, s1, v in zones:
        lim[(road.s >= s0) & (road.s < s1)] = v
    return lim


def _nominal_speed(vehicle: str, limit: float) -> float:
    return min(limit, 29.0) if vehicle == "truck" else limit + 2 * MPH


def _merge_event_time(rng, spec: ScenarioSpec) -> float:
    """When (at the nominal speed) the ego would reach a closure of its own lane: late enough for the
    merge to fit (trucks need longer), early enough that the drive reaches the closure."""
    if spec.vehicle == "truck":
        return max(min(rng.uniform(10.0, 14.0), spec.duration_s - rng.uniform(0.5, 2.5)), 7.0)
    return max(min(rng.uniform(6.5, 10.5), spec.duration_s - rng.uniform(1.5, 3.5)), 5.0)


def _ego_lane(rng, vehicle: str, n_lanes: int) -> int:
    """Trucks keep to the right lanes; cars use any."""
    if vehicle == "truck":
        return int(rng.choice(min(2, n_lanes), p=[0.6, 0.4]))
    return int(rng.integers(n_lanes))


def _road(rng, spec: ScenarioSpec, n_lanes: int, limit: float, p_curve: float, curve_at=None) -> Road:
    length = EGO_S0 + 40.0 * spec.duration_s + 700.0
    return make_road(rng, length, n_lanes, limit, p_curve, curve_at)


# ---------------------------------------------------------------------------------------------
# families


def _construction(rng, spec, n_frames):
    n_lanes = int(rng.choice([3, 4]))
    limit_mph = float(rng.choice([55, 60, 65, 70]))
    road = _road(rng, spec, n_lanes, limit_mph * MPH, 0.3)
    lay = _Layout(rng, road, n_frames)
    w = road.lane_width
    right = rng.random() < 0.6
    closed = 0 if right else n_lanes - 1
    side = -1.0 if right else 1.0  # direction from the open lanes towards the closure
    in_closed = rng.random() < 0.55
    ego_lane = closed if in_closed else closed - int(side)
    if spec.vehicle == "truck" and not in_closed and not right and rng.random() < 0.5:
        ego_lane = max(ego_lane - 1, 0)  # trucks often stay right, away from a left closure
    v_nom = _nominal_speed(spec.vehicle, limit_mph * MPH)
    # when (at the nominal speed) the ego reaches the taper
    t_ev = _merge_event_time(rng, spec) if in_closed else rng.uniform(2.0, max(3.0, 0.6 * spec.duration_s))
    s_start = EGO_S0 + v_nom * t_ev

    reduce_mph = float(rng.choice([0, 10, 10, 10, 15, 20]))
    wz_mph = limit_mph - reduce_mph
    taper = taper_length_ft(w / FT, limit_mph) * FT
    s_full = s_start + taper
    buffer = buffer_length_ft(wz_mph) * FT * rng.uniform(0.3, 1.0)  # Table 6C-2 is guidance; sites vary
    s_work0, s_work1 = s_full + buffer, s_full + buffer + rng.uniform(80.0, 300.0)
    s_end = s_work1 + 30.0  # termination taper ~100 ft
    shift = np.zeros(len(road.s))
    shift_m = 0.0
    if rng.random() < 0.3:
        shift_m = -side * rng.uniform(0.6, 1.4)  # open lanes move away from the work space
        shifting = 0.5 * taper  # MUTCD shifting taper >= L/2
        shift = np.interp(
            road.s, [s_full, s_full + shifting, s_work1, s_work1 + shifting], [0, shift_m, shift_m, 0]
        )
    lane_line = w if right else (n_lanes - 1) * w  # line between the closed and the adjacent open lane
    outer = 0.0 if right else n_lanes * w
    inset = side * 0.3  # devices sit 0.3 m inside the closed lane
    closure = Closure(
        "work_zone",
        (closed,),
        s_start,
        s_full,
        s_end,
        -road.shoulder_right - 1.0 if right else lane_line,
        lane_line if right else n_lanes * w + road.shoulder_left + 1.0,
    )
    zones = [(s_start - rng.uniform(100.0, 300.0), s_end + 50.0, wz_mph * MPH)] if reduce_mph else []
    limit = _speed_profile(road, zones)

    device, dsize, dcolor = (
        ("barrel", (0.6, 0.6, 0.95), DRUM) if rng.random() < 0.6 else ("cone", (0.36, 0.36, 0.71), ORANGE)
    )
    taper_gap = limit_mph * FT * rng.uniform(0.6, 1.0)  # MUTCD 6F.63: taper spacing <= S ft
    tangent_gap = 2.0 * wz_mph * FT * rng.uniform(0.5, 1.0)  # tangent spacing <= 2S ft
    s, d = _line(s_start, s_full, outer, lane_line + inset, taper_gap)
    lay.static(device, s, d, dsize, dcolor)
    s = np.arange(s_full + tangent_gap, s_work1, tangent_gap)
    lay.static(device, s, lane_line + inset + np.interp(s, road.s, shift), dsize, dcolor)
    s, d = _line(s_work1, s_end, lane_line + inset, outer, 6.0)
    lay.static(device, s[1:], d[1:] + np.interp(s[1:], road.s, shift), dsize, dcolor)
    # arrow board behind the devices at the taper end; work space contents
    lay.static("arrow_board", s_full + 5.0, road.lane_center(closed), (0.5, 2.4, 3.0), AMBER, flashing=True)
    # the work space: the half of the closed lane away from traffic when a barrier lines it
    far_edge = outer - side * 0.4
    barrier = rng.random() < 0.4
    if barrier:
        s = np.arange(s_work0, s_work1, 4.0)
        lay.static(
            "barrier", s, lane_line + 4.0 * inset + np.interp(s, road.s, shift), (3.8, 0.6, 0.81), CONCRETE
        )
    else:
        sw = rng.uniform(s_work0 + 10.0, max(s_work0 + 11.0, s_work1 - 20.0))
        lay.stopped("truck", sw, road.lane_center(closed) + side * 0.2, (9.0, 2.5, 3.2), (0, 160, 240))
    near_edge = lane_line + (7.0 if barrier else 3.0) * inset
    for _ in range(int(rng.integers(1, 5))):
        lay.pedestrian((s_work0, s_work1), tuple(sorted([far_edge, near_edge])), HIVIS)
    sign_d = -road.shoulder_right - 1.0 if right else n_lanes * w + road.shoulder_left + 1.0
    for back in (120.0, 300.0, 500.0):
        lay.static("sign", s_start - back, sign_d, (0.1, 1.2, 2.1), SIGN)
    info = {
        "closure_side": "right" if right else "left",
        "taper_length_m": f"{taper:.1f}",
        "taper_spacing_m": f"{taper_gap:.1f}",
        "buffer_m": f"{buffer:.1f}",
        "work_zone_limit_mps": f"{wz_mph * MPH:.2f}",
        "lane_shift_m": f"{shift_m:.2f}",
        "device": device,
    }
    return road, lay, limit, shift, (closure,), (), ego_lane, "lane_closure", info


def _accident(rng, spec, n_frames):
    n_lanes = int(rng.choice([3, 4]))
    limit_mph = float(rng.choice([55, 60, 65, 70]))
    road = _road(rng, spec, n_lanes, limit_mph * MPH, 0.3)
    lay = _Layout(rng, road, n_frames)
    w = road.lane_width
    where = str(rng.choice(["shoulder_right", "lane", "shoulder_left"], p=[0.45, 0.4, 0.15]))
    v_nom = _nominal_speed(spec.vehicle, limit_mph * MPH)
    if where == "lane":
        lane = int(rng.choice([0, n_lanes - 1, 1], p=[0.45, 0.35, 0.2]))
        in_lane = rng.random() < 0.5
        ego_lane = (
            lane
            if in_lane
            else (lane + 1 if lane + 1 < n_lanes and (lane == 0 or rng.random() < 0.5) else lane - 1)
        )
        d_lo = -road.shoulder_right - 1.0 if lane == 0 else lane * w
        d_hi = n_lanes * w + road.shoulder_left + 1.0 if lane == n_lanes - 1 else (lane + 1) * w
        lanes = (lane,)
        area = (lane * w + 0.25, (lane + 1) * w - 0.25)  # where scene objects may stand
    elif where == "shoulder_right":
        in_lane = False
        ego_lane = _ego_lane(rng, spec.vehicle, n_lanes)
        d_lo, d_hi, lanes = -road.shoulder_right - 1.0, -0.25, ()
        area = (-road.shoulder_right + 0.15, -0.45)
    else:
        in_lane = False
        ego_lane = int(rng.choice([n_lanes - 1, n_lanes - 2])) if spec.vehicle == "car" else 1
        d_lo, d_hi, lanes = n_lanes * w + 0.25, n_lanes * w + road.shoulder_left + 1.0, ()
        area = (n_lanes * w + 0.45, n_lanes * w + road.shoulder_left - 0.15)
    t_ev = _merge_event_time(rng, spec) if in_lane else rng.uniform(3.0, max(4.0, 0.7 * spec.duration_s))
    s_start = EGO_S0 + v_nom * t_ev
    taper = rng.uniform(30.0, 70.0)  # incident tapers are short (MUTCD 6I: devices as available)
    s_full = s_start + taper
    mid = 0.5 * (area[0] + area[1])
    room = area[1] - area[0]

    flashing_dev = rng.random() < 0.6
    kind, size, color = (
        ("flare", (0.3, 0.3, 0.12), FLARE) if flashing_dev else ("cone", (0.36, 0.36, 0.71), ORANGE)
    )
    if where == "shoulder_right":
        near, far = area[1], area[0]
    elif where == "shoulder_left":
        near, far = area[0], area[1]
    else:
        near, far = (
            (area[1], area[0]) if ego_lane > lane or (ego_lane == lane and lane == 0) else (area[0], area[1])
        )
    s, d = _line(s_start, s_full, far, near, rng.uniform(6.0, 12.0))
    lay.static(kind, s, d, size, color, flashing=flashing_dev)

    pos = s_full + rng.uniform(5.0, 12.0)
    names = [str(rng.choice(["police", "fire", "ambulance"]))]  # the first responder, lights on
    if rng.random() < 0.5:
        names.append(str(rng.choice([k for k in EMERGENCY if k != names[0]])))
    ev = names[0]
    (length, width, height), col = EMERGENCY[ev]
    yaw = rng.uniform(-0.25, 0.25) if room - width > 0.8 else 0.0
    lay.stopped(
        "emergency", pos + length / 2, mid, (length, width, height), col, yaw=yaw, flashing=ev != "tow"
    )
    pos += length + rng.uniform(6.0, 15.0)
    for _ in range(int(rng.integers(1, 4))):
        length, width, height = 4.7, 1.85, 1.45
        yaw = rng.uniform(-0.3, 0.3) if room > 3.0 else rng.uniform(-0.08, 0.08)
        extent = length * abs(np.sin(yaw)) + width * abs(np.cos(yaw))
        d = mid + rng.uniform(-1, 1) * max(0.0, 0.5 * (room - extent))
        col = CAR_COLORS[int(rng.integers(len(CAR_COLORS)))]
        lay.stopped("stopped_car", pos + length / 2, d, (length, width, height), col, yaw=yaw)
        pos += length + rng.uniform(3.0, 10.0)
    for ev in names[1:]:
        (length, width, height), col = EMERGENCY[ev]
        lay.stopped("emergency", pos + length / 2, mid, (length, width, height), col, flashing=ev != "tow")
        pos += length + rng.uniform(4.0, 8.0)
    s_scene1 = pos
    for _ in range(int(rng.integers(0, 5))):
        color = HIVIS if rng.random() < 0.6 else CAR_COLORS[int(rng.integers(len(CAR_COLORS)))]
        lay.pedestrian((s_full + 2.0, s_scene1), (area[0] + 0.25, area[1] - 0.25), color)
    if where == "lane":
        s = np.arange(s_full + 8.0, s_scene1 + 5.0, 12.0)
        lay.static("cone", s, np.full(len(s), near), (0.36, 0.36, 0.71), ORANGE)
    s_end = s_scene1 + 10.0
    closure = Closure("incident" if lanes else "shoulder", lanes, s_start, s_full, s_end, d_lo, d_hi)
    limit = _speed_profile(road, [])
    info = {
        "scene": where,
        "scene_lane": str(lanes[0]) if lanes else "shoulder",
        "emergency": ",".join(names),
        "devices": kind,
    }
    return road, lay, limit, np.zeros(len(road.s)), (closure,), ((s_start, s_end),), ego_lane, where, info


def _general(rng, spec, n_frames):
    n_lanes = int(rng.choice([3, 4]))
    limit_mph = float(rng.choice([55, 60, 65, 70, 70]))
    subtype = str(rng.choice(["cruise", "follow", "slowdown", "cut_in", "lane_change"]))
    curve_at = EGO_S0 + rng.uniform(0.0, 150.0) if subtype == "cruise" else None
    road = _road(rng, spec, n_lanes, limit_mph * MPH, 0.6, curve_at)
    lay = _Layout(rng, road, n_frames)
    ego_lane = _ego_lane(rng, spec.vehicle, n_lanes)
    if subtype == "lane_change" and spec.vehicle == "car" and ego_lane == n_lanes - 1:
        ego_lane -= 1  # leave a lane to pass in
    return road, lay, _speed_profile(road, []), np.zeros(len(road.s)), (), (), ego_lane, subtype, {}


# ---------------------------------------------------------------------------------------------
# traffic


def _traffic(rng, scn_parts, spec: ScenarioSpec) -> TrafficInit:
    road, closures, ego_lane, subtype, limit = scn_parts
    n_lanes = road.n_lanes
    v_ego = _nominal_speed(spec.vehicle, road.speed_limit)
    closed = {ln for c in closures for ln in c.lanes}
    ego_front, ego_rear = (7.5, 15.0) if spec.vehicle == "truck" else (3.8, 1.1)
    rows = []
    for lane in range(n_lanes):
        if lane in closed:
            continue
        density = rng.uniform(5.0, 18.0) / 1000.0  # vehicles per metre
        pos = EGO_S0 - 200.0 + rng.exponential(1.0 / density)
        while pos < EGO_S0 + 30.0 * spec.duration_s + 150.0:
            truck = rng.random() < 0.25 and not (n_lanes >= 3 and lane == n_lanes - 1)
            length = rng.uniform(20.5, 22.5) if truck else rng.uniform(4.3, 5.3)
            v_lim = limit[int(pos / DS)]
            fac = rng.uniform(0.9, 1.0) if truck else rng.uniform(0.95, 1.12)
            rows.append([lane, pos + length / 2, length, truck, fac, v_lim])
            pos += length + 8.0 + 1.6 * v_lim + rng.exponential(1.0 / density)
    rows = [r for r in rows if not _near_ego(r, ego_lane, v_ego, spec, ego_front, ego_rear)]
    if subtype in ("follow", "slowdown", "lane_change"):
        headway = {
            "follow": rng.uniform(1.6, 2.6),
            "slowdown": rng.uniform(1.8, 2.8),
            "lane_change": rng.uniform(4, 8),
        }
        fac = {"follow": rng.uniform(0.85, 0.97), "slowdown": 1.0, "lane_change": rng.uniform(0.6, 0.8)}[
            subtype
        ]
        truck = subtype == "lane_change" and rng.random() < 0.5
        length = 21.0 if truck else 4.8
        dv = max(v_ego - fac * road.speed_limit, 0.0)
        gap = headway[subtype] * v_ego + (
            dv * dv / 1.0 if subtype == "follow" else 0.0
        )  # room to slow gently
        s_lead = EGO_S0 + ego_front + gap + length / 2
        rows = [r for r in rows if not (r[0] == ego_lane and EGO_S0 < r[1] < s_lead + 40.0 + 2.0 * v_ego)]
        rows.append([ego_lane, s_lead, length, truck, fac, road.speed_limit])
        if subtype == "lane_change":  # clear the lane to pass in
            pass_lane = ego_lane + 1 if ego_lane + 1 < n_lanes else ego_lane - 1
            rows = [r for r in rows if not (r[0] == pass_lane and EGO_S0 - 80 < r[1] < EGO_S0 + 250)]
    cut = None
    if subtype == "cut_in":
        side = ego_lane + 1 if ego_lane + 1 < n_lanes else ego_lane - 1
        s_cut = EGO_S0 + ego_front + rng.uniform(15.0, 35.0)
        rows = [r for r in rows if not (r[0] in (side, ego_lane) and abs(r[1] - s_cut) < 45.0)]
        rows.append([side, s_cut, 4.8, False, rng.uniform(0.9, 0.98), road.speed_limit])
        cut = (len(rows) - 1, 1 if ego_lane > side else -1, rng.uniform(1.5, 4.0))
    if not rows:
        return empty_traffic()
    rows.sort(key=lambda r: (r[0], r[1]))
    a = np.array([[r[0], r[1], r[2], float(r[3]), r[4], r[5]] for r in rows])
    n = len(a)
    truck = a[:, 3] > 0.5
    lane = a[:, 0].astype(int)
    v_cap = np.where(truck, rng.uniform(26.0, 29.0, n), 45.0)
    v = np.minimum(a[:, 4] * a[:, 5], v_cap)
    T = np.where(truck, rng.uniform(1.6, 2.4, n), rng.uniform(1.0, 1.8, n))
    # never start a follower faster than it can follow: same lane, next one ahead
    for i in range(n - 1):
        if lane[i + 1] == lane[i]:
            gap = a[i + 1, 1] - a[i + 1, 2] / 2 - a[i, 1] - a[i, 2] / 2
            v[i] = min(v[i], max(gap - 4.0, 0.0) / T[i], v[i + 1] + 2.0) if gap < 2.0 * T[i] * v[i] else v[i]
    slow_t, slow_v, slow_b = np.full(n, np.inf), np.zeros(n), np.ones(n)
    if subtype == "slowdown":
        lead = np.flatnonzero((lane == ego_lane) & (a[:, 1] > EGO_S0))
        for j in lead[:3]:
            slow_t[j] = rng.uniform(1.5, 0.5 * spec.duration_s)
            slow_v[j] = v[j] * rng.uniform(0.35, 0.75)
            slow_b[j] = rng.uniform(0.8, 1.6)
    cut_t, cut_dir = np.full(n, np.inf), np.zeros(n, dtype=int)
    if cut is not None:
        j = int(np.flatnonzero((lane == rows[cut[0]][0]) & (np.abs(a[:, 1] - rows[cut[0]][1]) < 1e-9))[0])
        cut_t[j], cut_dir[j] = cut[2], cut[1]
    sizes = np.stack(
        [a[:, 2], np.where(truck, 2.6, rng.uniform(1.75, 1.95, n)), np.where(truck, 4.1, 1.5)], 1
    )
    colors = np.array(
        [
            TRAILER_COLORS[int(rng.integers(len(TRAILER_COLORS)))]
            if t
            else CAR_COLORS[int(rng.integers(len(CAR_COLORS)))]
            for t in truck
        ],
        dtype=float,
    )
    return TrafficInit(
        kind=tuple("truck" if t else "car" for t in truck),
        size=sizes,
        color=colors,
        s=a[:, 1],
        lane=lane,
        v=v,
        v_factor=a[:, 4],
        v_cap=v_cap,
        a_lat=np.where(truck, 1.6, rng.uniform(2.5, 3.5, n)),
        T=T,
        a=np.where(truck, rng.uniform(0.3, 0.6, n), rng.uniform(1.0, 1.8, n)),
        b=np.where(truck, 1.5, rng.uniform(1.5, 2.5, n)),
        b_max=np.where(truck, 4.5, 7.0),
        s0=np.where(truck, 3.0, 2.0),
        polite=rng.uniform(0.1, 0.5, n),
        t_lc=np.where(truck, rng.uniform(5.0, 7.0, n), rng.uniform(3.5, 5.5, n)),
        slow_t=slow_t,
        slow_v=slow_v,
        slow_b=slow_b,
        cut_t=cut_t,
        cut_dir=cut_dir,
    )


def _near_ego(row, ego_lane, v_ego, spec, ego_front, ego_rear) -> bool:
    lane, s, length = row[0], row[1], row[2]
    if lane == ego_lane:
        headway = 2.0 if spec.vehicle == "truck" else 1.3
        return (
            EGO_S0 - ego_rear - length / 2 - 10.0 - 1.5 * v_ego
            < s
            < EGO_S0 + ego_front + length / 2 + 1.3 * headway * v_ego
        )
    if abs(lane - ego_lane) == 1:
        return EGO_S0 - ego_rear - length / 2 - 3.0 < s < EGO_S0 + ego_front + length / 2 + 3.0
    return False


def make_scenario(spec: ScenarioSpec) -> Scenario:
    if spec.family not in FAMILIES:
        raise ValueError(f"unknown family {spec.family!r}; expected one of {FAMILIES}")
    rng = np.random.default_rng(spec.seed)
    n_frames = int(round(spec.duration_s * 10)) + 1
    builder = {"construction": _construction, "accident": _accident, "general": _general}[spec.family]
    road, lay, limit, shift, closures, slow_zones, ego_lane, subtype, info = builder(rng, spec, n_frames)
    traffic_slow = np.full(len(road.s), np.inf)
    for s0, s1 in slow_zones:
        traffic_slow[(road.s > s0 - 20.0) & (road.s < s1 + 10.0)] = road.speed_limit - 10 * MPH
    traffic = _traffic(rng, (road, closures, ego_lane, subtype, limit), spec)
    c = closures[0] if closures else None
    info = {
        "scenario_id": spec.scenario_id,
        "family": spec.family,
        "vehicle": spec.vehicle,
        "seed": str(spec.seed),
        "subtype": subtype,
        "n_lanes": str(road.n_lanes),
        "lane_width_m": f"{road.lane_width:.2f}",
        "speed_limit_mps": f"{road.speed_limit:.2f}",
        "ego_start_lane": str(ego_lane),
        "closure_kind": c.kind if c else "none",
        "closure_lanes": ",".join(map(str, c.lanes)) if c and c.lanes else "none",
        "closure_s_start": f"{c.s_start:.1f}" if c else "nan",
        "closure_s_full": f"{c.s_full:.1f}" if c else "nan",
        "closure_s_end": f"{c.s_end:.1f}" if c else "nan",
        "closure_d_lo": f"{c.d_lo:.2f}" if c else "nan",
        "closure_d_hi": f"{c.d_hi:.2f}" if c else "nan",
        **info,
    }
    return Scenario(
        spec,
        road,
        road_curvature(road),
        limit,
        shift,
        closures,
        slow_zones,
        traffic_slow,
        tuple(lay.statics),
        tuple(lay.actors),
        traffic,
        ego_lane,
        EGO_S0,
        n_frames,
        subtype,
        info,
    )
