"""The expert driver: a careful professional truck driver, or an ordinary car driver.

Decisions (10 Hz): which lane to be in (mandatory merges out of closures, move-over at incident
scenes, discretionary passing, keep right) and when a gap is acceptable. Control (10 Hz, held over
the integration substeps): a speed plan that anticipates limits, curves and scenes, IDM+ car
following, and pure-pursuit steering to a lateral reference that blends lane centres with a
minimum-jerk profile and keeps a berth from closures.

Each scenario draws a style (headway, lane-change duration, comfort deceleration, berth, ...) and
human variability (reaction delay, steering lag, slow lateral wander), so several futures are
plausible from the same past.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from truckvla.timebase import DT
from truckvla.world.road import DS, MPH
from truckvla.world.scenarios import Scenario
from truckvla.world.traffic import EgoView, Traffic, acc_accel_scalar
from truckvla.world.vehicles import CarGeometry, TruckGeometry, limits_for, max_accel


@dataclass(frozen=True)
class DriverProfile:
    """Ranges a scenario's style is drawn from (uniform), per ego vehicle."""

    headway: tuple[float, float]  # s, desired time gap to the leader
    lc_duration: tuple[float, float]  # s, length of the minimum-jerk lateral profile (its ends are slow)
    b_comf: tuple[float, float]  # m/s^2, deceleration it plans with
    accel_use: tuple[float, float]  # fraction of the available acceleration it uses
    merge_lead: tuple[float, float]  # s before a closure at which it starts to merge out
    berth: tuple[float, float]  # m, lateral offset away from devices and scenes
    speed_offset: tuple[float, float]  # m/s above (+) or below (-) the posted limit
    caution: tuple[float, float]  # m/s slower than the limit passing a scene it moved away from
    reaction: tuple[float, float]  # s, perception-reaction delay
    steer_lag: tuple[float, float]  # s, first-order lag of the steering
    wander: tuple[float, float]  # m, amplitude of slow lateral wander in the lane
    curve_comp: tuple[float, float]  # fraction of the trailer's off-tracking it steers out for
    lc_return: float  # probability of moving back after passing a scene (keep right)
    gap_min: float  # m, shortest lead or lag gap it accepts for a lane change
    lc_threshold: float  # m/s^2, acceleration gain needed for a discretionary change
    keep_right: float  # m/s^2, bias towards the right lane
    preview: float  # s, pure-pursuit look-ahead time
    a_idm: float  # m/s^2, IDM+ acceleration scale of the following term


TRUCK_PROFILE = DriverProfile(
    headway=(1.9, 2.6),
    lc_duration=(6.8, 9.0),  # observed (|dd/dt| > 0.1 m/s) ~6-8 s
    b_comf=(1.0, 1.8),
    accel_use=(0.8, 1.0),
    merge_lead=(10.0, 14.0),
    berth=(0.25, 0.45),
    speed_offset=(-2.5 * MPH, 0.0),
    caution=(3 * MPH, 8 * MPH),
    reaction=(0.5, 1.0),
    steer_lag=(0.25, 0.4),
    wander=(0.02, 0.06),
    curve_comp=(0.5, 1.0),
    lc_return=0.7,
    gap_min=18.0,
    lc_threshold=0.3,
    keep_right=0.4,
    preview=1.3,
    a_idm=1.0,
)
CAR_PROFILE = DriverProfile(
    headway=(1.2, 1.5),
    lc_duration=(4.3, 5.4),  # observed ~4-5 s
    b_comf=(1.8, 3.0),
    accel_use=(0.6, 1.0),
    merge_lead=(6.0, 9.0),
    berth=(0.05, 0.25),
    speed_offset=(0.0, 5 * MPH),
    caution=(0.0, 4 * MPH),
    reaction=(0.4, 0.8),
    steer_lag=(0.15, 0.3),
    wander=(0.02, 0.06),
    curve_comp=(0.0, 0.0),
    lc_return=0.3,
    gap_min=8.0,
    lc_threshold=0.15,
    keep_right=0.1,
    preview=1.0,
    a_idm=1.5,
)


@dataclass(frozen=True)
class DriverStyle:
    headway: float
    lc_duration: float
    b_comf: float
    accel_use: float
    merge_lead: float
    berth: float
    speed_offset: float
    caution: float
    reaction: float
    steer_lag: float
    curve_comp: float
    lc_return: bool
    bias: float  # m, own preferred position in the lane
    wander_amp: tuple[float, float]
    wander_period: tuple[float, float]
    wander_phase: tuple[float, float]
    mass: float  # kg, this drive's gross weight


def draw_style(rng: np.random.Generator, vehicle: str) -> DriverStyle:
    p = TRUCK_PROFILE if vehicle == "truck" else CAR_PROFILE

    def u(r):
        return float(rng.uniform(*r))

    amp = u(p.wander)
    split = u((0.3, 0.7))
    return DriverStyle(
        headway=u(p.headway),
        lc_duration=u(p.lc_duration),
        b_comf=u(p.b_comf),
        accel_use=u(p.accel_use),
        merge_lead=u(p.merge_lead),
        berth=u(p.berth),
        speed_offset=u(p.speed_offset),
        caution=u(p.caution),
        reaction=u(p.reaction),
        steer_lag=u(p.steer_lag),
        curve_comp=u(p.curve_comp),
        lc_return=bool(rng.random() < p.lc_return),
        bias=u((-0.08, 0.08)),
        wander_amp=(amp * split, amp * (1 - split)),
        wander_period=(u((5.0, 9.0)), u((12.0, 25.0))),
        wander_phase=(u((0, 2 * math.pi)), u((0, 2 * math.pi))),
        mass=u(limits_for(vehicle).mass),
    )


@dataclass
class EgoState:
    s: float
    d: float
    yaw: float  # world yaw of the tractor / car
    yaw2: float  # world yaw of the trailer (= yaw for a car)
    v: float
    acc: float
    steer: float


def _at(arr: list, s: float) -> float:
    """Linear interpolation of a DS-spaced list at arc length s."""
    x = s / DS
    i = min(max(int(x), 0), len(arr) - 2)
    f = min(max(x - i, 0.0), 1.0)
    return arr[i] + (arr[i + 1] - arr[i]) * f


class Driver:
    def __init__(self, scn: Scenario, style: DriverStyle):
        self.scn, self.style = scn, style
        self.vehicle = scn.spec.vehicle
        self.truck = self.vehicle == "truck"
        self.profile = TRUCK_PROFILE if self.truck else CAR_PROFILE
        self.lim = limits_for(self.vehicle)
        self.geom = TruckGeometry() if self.truck else CarGeometry()
        road = scn.road
        self.w, self.n_lanes = road.lane_width, road.n_lanes
        self.heading = road.heading.tolist()
        self.kappa = scn.kappa.tolist()
        self.shift = scn.shift.tolist()
        if self.truck:
            g = self.geom
            self.front = g.wheelbase + g.tractor_front_overhang
            self.rear = g.trailer_length - g.trailer_front_overhang - g.kingpin_offset
            self.width = g.width
        else:
            g = self.geom
            self.front, self.rear, self.width = g.wheelbase + g.front_overhang, g.rear_overhang, g.width
        self.room = 0.5 * (self.w - self.width) - 0.12  # how far it may sit off the lane centre
        self.margin_end = 10.0 if self.truck else 5.0  # lane change done this far before a closure
        self.b_plan = 0.6 * style.b_comf
        self._profiles()
        self.lane = scn.ego_lane
        self.lc = None  # (t0, duration, lane_from, lane_to, mandatory)
        self.pending = None  # (t_start, lane_to, mandatory)
        self.cooldown_until = 0.0
        self.return_lane = None
        self.signal = None  # lane it signals to move into
        self.drop_back = False  # slowing a little to merge behind a vehicle in the target lane
        self.n_delay = max(int(round(style.reaction / DT)), 1)
        self.queue = deque([0.0] * self.n_delay, maxlen=self.n_delay)
        self.lanes_occ = np.zeros(self.n_lanes, dtype=bool)

    # ---- plans over the road ----

    def _adjacent(self, c, lane: int) -> int:
        """+1 if closure c borders the lane on its right, -1 on its left, 0 otherwise."""
        lo, hi = lane * self.w, (lane + 1) * self.w
        if lane in c.lanes:
            return 0
        if abs(c.d_hi - lo) < 0.6:
            return 1
        if abs(c.d_lo - hi) < 0.6:
            return -1
        return 0

    def _profiles(self):
        scn, st, lim = self.scn, self.style, self.lim
        s = scn.road.s
        v_des = np.minimum(scn.limit + st.speed_offset, lim.v_max)
        v_des = np.minimum(v_des, np.sqrt(lim.a_lat_comf / np.maximum(np.abs(scn.kappa), 1e-6)))
        berth = np.zeros((self.n_lanes, len(s)))
        v_lane = np.repeat(v_des[None], self.n_lanes, 0)
        for c in scn.closures:
            ramp = max(3.0 * scn.road.speed_limit, 40.0)
            window = np.interp(s, [c.s_start - ramp, c.s_start, c.s_end, c.s_end + 20.0], [0, 1, 1, 0])
            for lane in range(self.n_lanes):
                side = self._adjacent(c, lane)
                berth[lane] += side * st.berth * window
                if c.kind != "work_zone" and scn.slow_zones:
                    # move-over law: next to the scene slow to ~20 mph under the limit, else be cautious
                    near = side != 0 or lane in c.lanes
                    v_scene = scn.road.speed_limit - (20 * MPH if near else st.caution)
                    zone = (s > c.s_start - 10.0) & (s < c.s_end + 10.0)
                    v_lane[lane, zone] = np.minimum(v_lane[lane, zone], v_scene)
        # anticipation: v(s)^2 <= min over s' >= s of v_des(s')^2 + 2 b (s' - s)
        e = v_lane**2 + 2 * self.b_plan * s
        v_allow = np.sqrt(
            np.maximum(np.minimum.accumulate(e[:, ::-1], 1)[:, ::-1] - 2 * self.b_plan * s, 0.0)
        )
        comp = np.zeros(len(s))
        if self.truck:  # centre the swept path: steer out by part of the trailer's off-tracking
            g = self.geom
            comp = (
                -st.curve_comp
                * scn.kappa
                * (g.trailer_wheelbase**2 - g.kingpin_offset**2 - g.wheelbase**2)
                / 4
            )
        off = np.clip(berth + comp[None] + st.bias, -self.room, self.room)
        centre = (np.arange(self.n_lanes)[:, None] + 0.5) * self.w + scn.shift[None]
        self.lane_d = [row.tolist() for row in centre + off]
        self.v_allow = [row.tolist() for row in v_allow]

    def initial_speed(self) -> float:
        v = _at(self.v_allow[self.lane], self.scn.ego_s0)
        for c in self.scn.closures:
            if self.lane in c.lanes:
                v = min(v, self._merge_speed(c.s_start - self.margin_end - self.scn.ego_s0 - self.front))
        return v

    def wander(self, t: float) -> float:
        st = self.style
        return sum(
            a * math.sin(2 * math.pi * t / p + ph)
            for a, p, ph in zip(st.wander_amp, st.wander_period, st.wander_phase, strict=True)
        )

    def d_ref(self, t: float, s: float) -> float:
        if self.lc is None:
            return _at(self.lane_d[self.lane], s) + self.wander(t)
        t0, dur, lf, lt, _ = self.lc
        u = min(max((t - t0) / dur, 0.0), 1.0)
        q = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
        return (1 - q) * _at(self.lane_d[lf], s) + q * _at(self.lane_d[lt], s) + self.wander(t)

    # ---- where the ego is ----

    def extent(self, e: EgoState) -> tuple[float, float, float, float]:
        """(s_front, s_rear, d_min, d_max) of the footprint, small-angle road-frame approximation."""
        h = _at(self.heading, e.s)
        k = _at(self.kappa, e.s)
        p1 = e.yaw - h
        pts = [(self.front, p1), (-0.8 if self.truck else -self.rear, p1)]
        if self.truck:
            g = self.geom
            kp = g.kingpin_offset
            p2 = e.yaw2 - h
            pts = [(self.front, p1), (kp + g.trailer_front_overhang, p2), (-self.rear, p2)]
        ds = [ell * math.cos(p) for ell, p in pts]
        dd = [e.d + ell * math.sin(p) - 0.5 * k * ell * ell for ell, p in pts]
        half = 0.5 * self.width
        return e.s + max(ds), e.s + min(ds), min(dd) - half, max(dd) + half

    def view(self, e: EgoState, traffic: Traffic | None = None) -> EgoView:
        self._ext = s_front, s_rear, d_min, d_max = self.extent(e)  # reused by decide/control this tick
        sh = _at(self.shift, e.s)
        lanes = np.zeros(self.n_lanes, dtype=bool)
        lo = min(max(int(math.floor((d_min - sh + 0.05) / self.w)), 0), self.n_lanes - 1)
        hi = min(max(int(math.floor((d_max - sh - 0.05) / self.w)), 0), self.n_lanes - 1)
        lanes[lo : hi + 1] = True
        lanes[self.lane] = True
        if self.lc is not None:
            lanes[self.lc[3]] = True
        self.lanes_occ = lanes.copy()  # where its own leaders are
        lanes = lanes.copy()
        if self.signal is not None and traffic is not None and self._yields(traffic, self.signal, e, s_rear):
            lanes[self.signal] = True  # the follower there has seen the signal and makes room
        return EgoView(
            e.s, s_front, s_rear, e.v, e.acc, lanes, self.style.headway, self.profile.a_idm, self.style.b_comf
        )

    # ---- lane decisions ----

    def _open(self, lane: int, s: float) -> bool:
        return 0 <= lane < self.n_lanes and not self.scn.blocked(np.array([lane]), np.array([s]), 400.0)[0]

    def _desired(self, t: float, e: EgoState, s_front: float, s_rear: float):
        """(lane, mandatory) the driver wants now."""
        v = max(e.v, 1.0)
        for c in self.scn.closures:
            if self.lane in c.lanes and s_front < c.s_end:
                if (c.s_start - s_front) / v > self.style.merge_lead and s_front < c.s_start - 30.0:
                    continue
                order = (-1, 1) if self.truck else (1, -1)
                for step in order:
                    if self._open(self.lane + step, e.s):
                        return self.lane + step, True
            side = self._adjacent(c, self.lane)
            if side and c.kind != "work_zone" and s_front < c.s_start:
                time_to = (c.s_start - s_front) / v
                if time_to < self.style.merge_lead and s_front < c.s_start - v * self.style.lc_duration * 0.6:
                    away = self.lane + side
                    banned = self.truck and self.n_lanes >= 3 and away == self.n_lanes - 1  # trucks keep out
                    if self._open(away, e.s) and not banned:
                        self.return_lane = self.lane if self.style.lc_return else None
                        return away, False
        past = all(s_rear > c.s_end + 30.0 for c in self.scn.closures)
        if self.return_lane is not None and past and self._open(self.return_lane, e.s):
            return self.return_lane, False
        if self.scn.spec.family == "general" and t >= self.cooldown_until:
            return self._discretionary(e, s_front, s_rear), False
        return self.lane, False

    def _neighbours(self, traffic: Traffic, lane: int, e: EgoState, s_front: float, s_rear: float):
        """Lead and lag gaps in `lane` and the accelerations they imply."""
        if traffic.n == 0:
            return np.inf, e.v, 0.0, np.inf, 0.0
        occ = (traffic.lane == lane) | (traffic.tgt == lane)
        front, rear = traffic.s + traffic.half, traffic.s - traffic.half
        ahead = occ & (traffic.s > e.s)
        behind = occ & (traffic.s <= e.s)
        g_lead = np.where(ahead, rear - s_front, np.inf)
        g_lag = np.where(behind, s_rear - front, np.inf)
        i, j = int(g_lead.argmin()), int(g_lag.argmin())
        gl, gf = float(g_lead[i]), float(g_lag[j])
        v_lead = float(traffic.v[i]) if np.isfinite(gl) else e.v
        a_lead = float(traffic.acc[i]) if np.isfinite(gl) else 0.0
        a_fol = 0.0
        if np.isfinite(gf):
            p = traffic.p
            a_fol = acc_accel_scalar(
                float(traffic.v[j]),
                float(traffic.v[j]) + 3.0,
                gf,
                e.v,
                e.acc,
                float(p.T[j]),
                float(p.a[j]),
                float(p.b[j]),
                float(p.s0[j]),
            )
        return gl, v_lead, a_lead, gf, a_fol

    def _yields(self, traffic: Traffic, lane: int, e: EgoState, s_rear: float) -> bool:
        """Whether the nearest follower in `lane` can let the ego in braking at most 3 m/s^2."""
        if traffic.n == 0:
            return False
        behind = ((traffic.lane == lane) | (traffic.tgt == lane)) & (traffic.s <= e.s)
        g = np.where(behind, s_rear - traffic.s - traffic.half, np.inf)
        j = int(g.argmin())
        if not math.isfinite(g[j]) or g[j] > 150.0:
            return False
        p = traffic.p
        vj = float(traffic.v[j])
        a = acc_accel_scalar(
            vj, vj + 3.0, float(g[j]), e.v, e.acc, float(p.T[j]), float(p.a[j]), float(p.b[j]), float(p.s0[j])
        )
        return a > -3.0

    def _gap_ok(
        self, traffic: Traffic, lane: int, e: EgoState, s_front: float, s_rear: float, mandatory: bool
    ) -> bool:
        gl, v_lead, a_lead, gf, a_fol = self._neighbours(traffic, lane, e, s_front, s_rear)
        gmin = self.profile.gap_min * (0.6 if mandatory else 1.0)
        a_me = self._follow(e.v, gl, v_lead, a_lead)
        ok_lead = gl > gmin + 0.3 * e.v and a_me > -0.5 * self.style.b_comf
        # someone just ahead in the target lane, not pulling away: drop back behind them
        self.drop_back = mandatory and (
            (not ok_lead and gl > -self.front - self.rear and v_lead - e.v < 1.0) or gf < 0.0
        )  # or someone alongside: let them go by
        return ok_lead and gf > gmin + 0.2 * e.v and a_fol > (-3.0 if mandatory else -1.0)

    def _follow(
        self, v: float, gap: float, v_lead: float, a_lead: float = 0.0, headway: float | None = None
    ) -> float:
        """IDM+ interaction term with the driver's headway and comfortable deceleration, relaxed by
        the constant-acceleration heuristic (as traffic.acc_accel) so a stable short gap is no emergency."""
        if not math.isfinite(gap):
            return math.inf
        st, a, b = self.style, self.profile.a_idm, self.style.b_comf
        headway = st.headway if headway is None else headway
        g = max(gap, 0.1)
        s_star = 4.0 + max(0.0, v * headway + v * (v - v_lead) / (2 * math.sqrt(a * b)))
        a_int = a * (1.0 - (s_star / g) ** 2)
        al = min(a_lead, a)
        if v_lead * (v - v_lead) <= -2 * g * al and v_lead * v_lead - 2 * g * al > 1e-6:
            cah = v * v * al / (v_lead * v_lead - 2 * g * al)
        else:
            cah = al - max(v - v_lead, 0.0) ** 2 / (2 * g)
        if a_int >= cah:
            return a_int
        return 0.01 * a_int + 0.99 * (cah + b * math.tanh((a_int - cah) / b))

    def _discretionary(self, e: EgoState, s_front: float, s_rear: float) -> int:
        traffic = self._traffic
        gl, vl, al, _, _ = self._neighbours(traffic, self.lane, e, s_front, s_rear)
        a_cur = min(self._follow(e.v, gl, vl, al), 1.0)
        best, best_gain = self.lane, 0.0
        for step in (-1, 1):
            lane = self.lane + step
            if not self._open(lane, e.s) or (self.truck and self.n_lanes >= 3 and lane == self.n_lanes - 1):
                continue
            g2, v2, a2, _, _ = self._neighbours(traffic, lane, e, s_front, s_rear)
            gain = (
                min(self._follow(e.v, g2, v2, a2), 1.0)
                - a_cur
                - self.profile.lc_threshold
                + self.profile.keep_right * -step
            )
            if gain > best_gain:
                best, best_gain = lane, gain
        return best

    def decide(self, t: float, e: EgoState, traffic: Traffic) -> None:
        self._traffic = traffic
        if self.lc is not None:
            t0, dur, _, lt, _ = self.lc
            if t >= t0 + dur:
                self.lane, self.lc = lt, None
                self.cooldown_until = t + 8.0
            return
        s_front, s_rear, _, _ = self._ext
        want, mandatory = self._desired(t, e, s_front, s_rear)
        self.drop_back = False
        if want == self.lane:
            self.pending = self.signal = None
            return
        self.signal = want
        if self.pending is None:
            if self._gap_ok(traffic, want, e, s_front, s_rear, mandatory):
                self.pending = (t + self.style.reaction, want, mandatory)
        elif t >= self.pending[0]:
            if self.pending[1] == want and self._gap_ok(traffic, want, e, s_front, s_rear, mandatory):
                self.lc = (t, self.style.lc_duration, self.lane, want, mandatory)
                self.signal = None
            self.pending = None

    # ---- control ----

    def control(self, t: float, e: EgoState, traffic: Traffic) -> tuple[float, float]:
        """(acceleration command after the reaction delay, curvature command)."""
        st = self.style
        s_front = self._ext[0]
        v = e.v
        gap, v_lead, a_lead, gap2, v_lead2, a_lead2 = math.inf, v, 0.0, math.inf, v, 0.0
        if traffic.n:
            # leaders: the lane it keeps or moves into, and (with a short time gap, as it is leaving
            # them) anyone else the cab front would still hit
            lane = self.lane if self.lc is None else self.lc[3]
            occ = (traffic.lane == lane) | (traffic.tgt == lane)
            psi = e.yaw - _at(self.heading, e.s)
            d_front = e.d + self.front * math.sin(psi)
            d_tr = traffic.d
            need = 0.5 * (traffic.p.size[:, 1] + self.width) + 0.3 - np.abs(d_tr - d_front)
            g_all = np.where(traffic.s > e.s, traffic.s - traffic.half - s_front, np.inf)
            # ignore those it will have cleared sideways before it closes in on them
            away = np.maximum(v * math.sin(psi) * np.sign(d_front - d_tr), 0.05)
            t_clear = np.maximum(need, 0.0) / away
            hit = (need > 0) & (g_all - np.maximum(v - traffic.v, 0.0) * t_clear < 3.0 + 0.3 * v)
            for mask, first in ((occ, True), (hit & ~occ, False)):
                g = np.where(mask, g_all, np.inf)
                i = int(g.argmin())
                if math.isfinite(g[i]):
                    if first:
                        gap, v_lead, a_lead = float(g[i]), float(traffic.v[i]), float(traffic.acc[i])
                    else:
                        gap2, v_lead2, a_lead2 = float(g[i]), float(traffic.v[i]), float(traffic.acc[i])
        preview = e.s + v * 1.0
        lanes = [self.lane] if self.lc is None else [self.lc[2], self.lc[3]]
        v_target = min(_at(self.v_allow[ln], preview) for ln in lanes)
        for c in self.scn.closures:
            if not c.lanes or e.s > c.s_end:
                continue
            room = c.s_start - self.margin_end - s_front
            if self.lc is None and self.lane in c.lanes:
                v_target = min(v_target, self._merge_speed(room))
            elif self.lc is not None and self.lc[2] in c.lanes and self.lc[4]:
                remaining = max(self.lc[0] + self.lc[1] - t, 0.1)
                v_target = min(v_target, max(room + self.front, 0.0) / remaining + 0.5)
        a_avail = max_accel(self.lim, v, st.mass) * st.accel_use
        a_free = min(max(0.6 * (v_target - v), -st.b_comf), a_avail)
        if self.drop_back and self.signal is not None and self.lc is None:
            a_free = min(a_free, -0.4 * st.b_comf)
        a_cmd = min(
            a_free, self._follow(v, gap, v_lead, a_lead), self._follow(v, gap2, v_lead2, a_lead2, 0.5)
        )
        a_cmd = min(max(a_cmd, -self.lim.b_hard), a_avail)
        self.queue.append(a_cmd)
        a_applied = self.queue[0]
        if min(gap, gap2) < 2.0 + 0.3 * v:  # imminent: brake now, no reaction delay
            a_applied = -self.lim.b_hard
        return a_applied, self._steer(t, e)

    def _merge_speed(self, room: float) -> float:
        """Fastest speed from which comfortable braking keeps a full lane change possible before `room`
        runs out: v <= x / T_lc at every remaining distance x, reached by braking at b_plan."""
        b, T, x = self.style.b_comf, self.style.lc_duration, max(room, 0.0)
        return x / T if x < b * T * T else math.sqrt(2 * b * x - (b * T) ** 2)

    def _steer(self, t: float, e: EgoState) -> float:
        v = max(e.v, 0.5)
        ld = max(v * self.profile.preview, 10.0)
        h = _at(self.heading, e.s)
        k = _at(self.kappa, e.s)
        dd = self.d_ref(t + ld / v, e.s + ld) - e.d + 0.5 * k * ld * ld
        psi = e.yaw - h
        x = ld * math.cos(psi) + dd * math.sin(psi)
        y = -ld * math.sin(psi) + dd * math.cos(psi)
        kappa = 2.0 * y / (x * x + y * y)
        k_max = min(self.lim.a_lat_max / (v * v), math.tan(self.lim.steer_max) / self.geom.wheelbase)
        return min(max(kappa, -k_max), k_max)
