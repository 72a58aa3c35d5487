"""simulate(spec) -> Drive: the expert ego and IDM/MOBIL traffic on a scenario layout.

Decisions and traffic run at the 10 Hz log rate; the ego's kinematics integrate at 50 Hz in road
coordinates (exact Frenet kinematics: ds/dt = v cos(psi) / (1 - kappa_road d), dd/dt = v sin(psi)),
with the trailer yaw integrated in the world frame. Poses go to the world frame once at the end.
"""

from __future__ import annotations

import math

import numpy as np

from truckvla.timebase import DT
from truckvla.world.driver import Driver, EgoState, draw_style
from truckvla.world.road import DS
from truckvla.world.scenarios import Scenario, make_scenario
from truckvla.world.traffic import Traffic
from truckvla.world.types import Actor, Drive, ScenarioSpec
from truckvla.world.vehicles import steady_articulation

SUBSTEPS = 5  # 50 Hz integration
TAU_ACCEL = {"truck": 0.4, "car": 0.25}  # s, brake/throttle response lag (air brakes are slower)


def simulate(spec: ScenarioSpec) -> Drive:
    return simulate_scenario(make_scenario(spec))


def _traffic_profiles(scn: Scenario):
    s = scn.road.s
    v = np.minimum(scn.limit, scn.traffic_slow)
    b = 1.5
    e = v**2 + 2 * b * s
    v_allow = np.sqrt(np.maximum(np.minimum.accumulate(e[::-1])[::-1] - 2 * b * s, 0.0))
    w = int(150.0 / DS)
    k = np.abs(scn.kappa)
    k_ahead = np.lib.stride_tricks.sliding_window_view(np.pad(k, (0, w - 1), mode="edge"), w).max(1)
    return v_allow, k_ahead


class World:
    """One scenario's world, stepped at the log rate: the traffic, the expert driver and the ego state.

    `simulate_scenario` lets the expert drive every step (`expert_step`); the closed loop
    (truckvla.closed_loop) lets it drive the history and then steps the traffic itself against an ego
    another controller moves. The ego's kinematics are in road coordinates (module docstring).
    """

    def __init__(self, scn: Scenario):
        self.scn = scn
        spec = scn.spec
        self.truck = spec.vehicle == "truck"
        self.style = draw_style(np.random.default_rng([spec.seed, 7]), spec.vehicle)
        self.driver = Driver(scn, self.style)
        v_profile, k_ahead = _traffic_profiles(scn)
        n_lanes = scn.road.n_lanes
        masks = [np.isin(np.arange(n_lanes), c.lanes) for c in scn.closures]
        closed = [
            (m, c.s_start - 250.0, c.s_end + 30.0)
            for m, c in zip(masks, scn.closures, strict=True)
            if c.lanes
        ]
        obstacles = [(m, c.s_start) for m, c in zip(masks, scn.closures, strict=True) if c.lanes]
        self.traffic = Traffic(
            scn.traffic, n_lanes, scn.road.lane_width, scn.shift, v_profile, k_ahead, DS, closed, obstacles
        )
        g = self.driver.geom
        s0 = scn.ego_s0
        k0 = float(np.interp(s0, scn.road.s, scn.kappa))
        yaw0 = float(np.interp(s0, scn.road.s, scn.road.heading))
        self.ego = EgoState(
            s=s0,
            d=self.driver.d_ref(0.0, s0),
            yaw=yaw0,
            yaw2=yaw0 - (steady_articulation(k0, g) if self.truck else 0.0),
            v=self.driver.initial_speed(),
            acc=0.0,
            steer=math.atan(k0 * g.wheelbase),
        )

    def expert_step(self, t: float) -> None:
        """The expert drives from t to t + DT; the traffic reacts to it."""
        driver, e = self.driver, self.ego
        view = driver.view(e, self.traffic)
        driver.decide(t, e, self.traffic)
        a_tgt, kappa_cmd = driver.control(t, e, self.traffic)
        self.traffic.step(t, DT, view)
        self.integrate_ego(a_tgt, math.atan(kappa_cmd * driver.geom.wheelbase))

    def integrate_ego(self, a_tgt: float, steer_cmd: float) -> None:
        """DT of the ego under held acceleration and steering commands (SUBSTEPS of exact Frenet
        kinematics through the throttle/brake lag and the driver's steering lag and rate limit)."""
        driver, e = self.driver, self.ego
        g, lim = driver.geom, driver.lim
        L1 = g.wheelbase
        c, L2 = (g.kingpin_offset, g.trailer_wheelbase) if self.truck else (0.0, 1.0)
        heading, kappa = driver.heading, driver.kappa
        tau_a, tau_s = TAU_ACCEL[self.scn.spec.vehicle], self.style.steer_lag
        dt = DT / SUBSTEPS
        v_max = lim.v_max
        s, d, yaw, yaw2, v, acc, steer = e.s, e.d, e.yaw, e.yaw2, e.v, e.acc, e.steer
        for _ in range(SUBSTEPS):
            acc += (a_tgt - acc) * dt / tau_a
            rate = min(max((steer_cmd - steer) / tau_s, -lim.steer_rate), lim.steer_rate)
            steer += rate * dt
            x = s / DS
            i = min(int(x), len(heading) - 2)
            f = x - i
            h = heading[i] + (heading[i + 1] - heading[i]) * f
            kr = kappa[i] + (kappa[i + 1] - kappa[i]) * f
            psi = yaw - h
            w1 = v * math.tan(steer) / L1
            w2 = (v * math.sin(yaw - yaw2) + c * w1 * math.cos(yaw - yaw2)) / L2
            s += v * math.cos(psi) / (1.0 - kr * d) * dt
            d += v * math.sin(psi) * dt
            yaw += w1 * dt
            yaw2 += w2 * dt
            v = min(max(v + acc * dt, 0.0), v_max)
            if v == 0.0:
                acc = max(acc, 0.0)
        e.s, e.d, e.yaw, e.yaw2, e.v, e.acc, e.steer = s, d, yaw, yaw2, v, acc, steer


def simulate_scenario(scn: Scenario) -> Drive:
    world = World(scn)
    traffic = world.traffic
    n = scn.n_frames
    ego = np.zeros((n, 5))  # s, d, yaw, yaw2, v
    t_s = np.zeros((n, traffic.n))
    t_d = np.zeros((n, traffic.n))
    for k in range(n):
        e = world.ego
        ego[k] = (e.s, e.d, e.yaw, e.yaw2, e.v)
        t_s[k], t_d[k] = traffic.s, traffic.d
        if k == n - 1:
            break
        world.expert_step(k * DT)
    return _drive(scn, world.style, ego, t_s, t_d)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _drive(scn, style, ego, t_s, d) -> Drive:
    road = scn.road
    n = len(ego)
    x, y, _ = road.to_world(ego[:, 0], ego[:, 1])
    truck = scn.spec.vehicle == "truck"
    ego_out = np.stack([x, y, _wrap(ego[:, 2]), ego[:, 4]], 1)
    trailer_yaw = _wrap(ego[:, 3]) if truck else np.full(n, np.nan)
    actors = list(scn.actors)
    if t_s.shape[1]:
        tx, ty, th = road.to_world(t_s, d)
        ds = np.gradient(t_s, axis=0) if n > 1 else np.ones_like(t_s)
        dd = np.gradient(d, axis=0) if n > 1 else np.zeros_like(d)
        yaw = _wrap(th + np.arctan2(dd, np.maximum(ds, 0.05)))
        p = scn.traffic
        for j in range(t_s.shape[1]):
            actors.append(
                Actor(
                    p.kind[j],
                    np.stack([tx[:, j], ty[:, j], yaw[:, j]], 1),
                    tuple(float(v) for v in p.size[j]),
                    tuple(int(v) for v in p.color[j]),
                )
            )
    info = dict(scn.info)
    info.update(
        {
            "driver_headway_s": f"{style.headway:.2f}",
            "driver_lc_duration_s": f"{style.lc_duration:.2f}",
            "driver_comfort_decel_mps2": f"{style.b_comf:.2f}",
            "driver_berth_m": f"{style.berth:.2f}",
            "driver_reaction_s": f"{style.reaction:.2f}",
            "mass_kg": f"{style.mass:.0f}",
            "world_seed": str(scn.spec.seed),
            "duration_s": f"{scn.spec.duration_s:.1f}",
        }
    )
    return Drive(scn.spec, road, np.arange(n) * DT, ego_out, trailer_yaw, scn.statics, tuple(actors), info)
