"""Non-reactive simulation of a planned trajectory: a tracking controller drives the world's kinematic
tractor-semitrailer (truckvla.world.vehicles.step_truck) from the logged initial state.

A plan is N waypoints (x, y, yaw) of the drive-axle centre (the VCP) at t = dt, 2 dt, .. in the world
frame. The path is the initial position followed by the waypoints; the controller runs at the log
rate (10 Hz), the vehicle integrates at 50 Hz (the world's SUBSTEPS), as the world does.

Lateral (kinematic LQR in the distance domain): with e_y the offset left of the path and e_psi the
heading error, the curvature command kappa = kappa_ref - e_y / Lp^2 - 2 zeta e_psi / Lp makes
e_y'' + (2 zeta / Lp) e_y' + e_y / Lp^2 = 0 along the path (a critically damped return over the
preview length Lp = max(preview_min_m, v * preview_time_s)); kappa_ref is the plan's own curvature,
d yaw / ds, at the projection. Steering = atan(L1 kappa), within the truck's lock and steer rate.
Longitudinal: acceleration = the plan's (smoothed, `_timing`) + speed_gain (v_ref - v)
+ position_gain (s_ref - s), s_ref(t) being the plan's arc length at time t, within the tracker's
braking and traction bounds and through the world's throttle/brake lag (world.simulate.TAU_ACCEL).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from truckvla.config import TrackerConfig
from truckvla.timebase import DT
from truckvla.world.simulate import SUBSTEPS, TAU_ACCEL
from truckvla.world.types import TruckGeometry
from truckvla.world.vehicles import TRUCK_LIMITS, step_truck

STATE = ("x", "y", "yaw", "trailer_yaw", "v", "acc", "steer")  # columns of Rollout.states
_GEOM = TruckGeometry()
FIT_POSES = 16  # the whole 1.5 s history
SMOOTH_STEPS = 21  # the plan's speed and acceleration: a cubic Savitzky-Golay fit over 2 s of its timing
_MIN_SEGMENT_M = 0.05  # shorter path segments (a standing plan) carry no heading of their own


@dataclass(frozen=True)
class InitialState:
    x: float
    y: float
    yaw: float
    trailer_yaw: float
    v: float
    acc: float
    steer: float


@dataclass(frozen=True)
class Rollout:
    states: np.ndarray  # (N + 1, 7) STATE at t = 0, dt, .., N dt
    lateral_error: np.ndarray  # (N + 1,) distance of the VCP from the plan's path, m


def initial_state(history: np.ndarray, origin: np.ndarray, hitch: float) -> InitialState:
    """From a window's history (16, 3: x, y, yaw in the t0 frame, 0.1 s apart), the world pose of the
    t0 frame and the logged articulation at t0. Logged stamps jitter by milliseconds, which is
    centimetres at highway speed, so speed and acceleration come from a quadratic fit of the distance
    travelled over the last FIT_POSES poses and the yaw rate from a linear fit of their yaws."""
    h = np.asarray(history, dtype=float)[-FIT_POSES:]
    t = (np.arange(len(h)) - (len(h) - 1)) * DT  # t0 = 0
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(h[:, :2], axis=0).T))])
    a2, v, _ = np.polyfit(t, dist, 2)
    yaw_rate = np.polyfit(t, np.unwrap(h[:, 2]), 1)[0]
    v = max(float(v), 0.0)
    steer = math.atan(_GEOM.wheelbase * yaw_rate / v) if v > 0.5 else 0.0
    yaw = float(origin[2])
    return InitialState(float(origin[0]), float(origin[1]), yaw, yaw - hitch, v, 2.0 * float(a2), steer)


def local_to_world(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(..., 3) poses in the frame of `origin` (x forward, y left) -> the world frame."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    out = np.empty_like(np.asarray(poses, dtype=float))
    out[..., 0] = origin[0] + c * poses[..., 0] - s * poses[..., 1]
    out[..., 1] = origin[1] + s * poses[..., 0] + c * poses[..., 1]
    out[..., 2] = origin[2] + poses[..., 2]
    return out


class PathTracker:
    """The controller of the module docstring on one plan: `command` gives the (acceleration, steering)
    commands at step k of the plan's clock from the vehicle's state, held for DT by `advance`. `track`
    runs it over the whole plan; the closed loop (truckvla.closed_loop) runs a few steps of each plan
    against reactive traffic before it replans."""

    def __init__(self, plan: np.ndarray, init: InitialState, cfg: TrackerConfig, geom: TruckGeometry = _GEOM):
        plan = np.asarray(plan, dtype=float)
        self.cfg, self.geom = cfg, geom
        self.path = np.concatenate([[[init.x, init.y]], plan[:, :2]])
        self.yaw_path = np.unwrap(np.concatenate([[init.yaw], plan[:, 2]]))
        self.seg = np.diff(self.path, axis=0)
        self.seg_len = np.hypot(self.seg[:, 0], self.seg[:, 1])
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        moving = self.seg_len > _MIN_SEGMENT_M
        curvature = np.diff(self.yaw_path) / np.maximum(self.seg_len, _MIN_SEGMENT_M)
        self.kappa_seg = np.where(moving, curvature, 0.0)
        self.v_ref, self.a_ref = _timing(self.cum)
        self.segment = 0  # the path segment the vehicle was last projected on

    def project(self, x: float, y: float) -> tuple[int, float, float]:
        """(segment, fraction along it, signed offset left of the path) of the VCP; moves `segment`."""
        self.segment, u, e_y = _project(self.path, self.seg, self.seg_len, self.segment, x, y)
        return self.segment, u, e_y

    def command(self, k: int, state: np.ndarray, projection: tuple[int, float, float]) -> tuple[float, float]:
        """(a_cmd, steer_cmd) at plan step k for state (STATE order) projected on the path at `projection`."""
        cfg, lim = self.cfg, TRUCK_LIMITS
        x, y, yaw, _, v, _, _ = state
        i, u, e_y = projection
        heading = self.yaw_path[i] + min(u, 1.0) * (self.yaw_path[i + 1] - self.yaw_path[i])  # the plan's own
        e_psi = (yaw - heading + math.pi) % (2 * math.pi) - math.pi
        preview = max(cfg.preview_min_m, v * cfg.preview_time_s)
        kappa = self.kappa_seg[i] - e_y / preview**2 - 2.0 * cfg.damping * e_psi / preview
        steer_cmd = min(max(math.atan(self.geom.wheelbase * kappa), -lim.steer_max), lim.steer_max)
        s_along = self.cum[i] + u * self.seg_len[i]
        a_cmd = (self.a_ref[k] + cfg.speed_gain * (self.v_ref[k] - v)
                 + cfg.position_gain * (self.cum[k] - s_along))
        return min(max(a_cmd, -cfg.brake_max), cfg.accel_max), steer_cmd


def advance(state: tuple, a_cmd: float, steer_cmd: float, geom: TruckGeometry = _GEOM) -> tuple:
    """The vehicle (STATE order) after DT under held commands: SUBSTEPS of the world's kinematic
    tractor-semitrailer through its throttle/brake lag and steer-rate limit."""
    x, y, yaw, trailer_yaw, v, acc, steer = state
    pose = (x, y, yaw, trailer_yaw)
    lim, tau, sub = TRUCK_LIMITS, TAU_ACCEL["truck"], DT / SUBSTEPS
    for _ in range(SUBSTEPS):
        acc += (a_cmd - acc) * sub / tau
        steer += min(max(steer_cmd - steer, -lim.steer_rate * sub), lim.steer_rate * sub)
        pose = step_truck(pose, v, steer, sub, geom)
        v = max(v + acc * sub, 0.0)
        if v == 0.0:
            acc = max(acc, 0.0)
    return (*pose, v, acc, steer)


def track(plan: np.ndarray, init: InitialState, cfg: TrackerConfig, geom: TruckGeometry = _GEOM) -> Rollout:
    """Drive the truck along `plan` (N, 3) world waypoints, one every DT, from `init`."""
    n = len(plan)
    tracker = PathTracker(plan, init, cfg, geom)
    state = (init.x, init.y, init.yaw, init.trailer_yaw, init.v, init.acc, init.steer)
    states = np.zeros((n + 1, len(STATE)))
    lateral = np.zeros(n + 1)
    for k in range(n + 1):
        projection = tracker.project(state[0], state[1])
        states[k] = state
        lateral[k] = abs(projection[2])
        if k == n:
            break
        state = advance(state, *tracker.command(k, state, projection), geom)
    return Rollout(states, lateral)


def _timing(cum: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed and acceleration along the plan at each step. Differencing waypoints would turn the
    centimetres of stamp jitter in a logged trajectory into m/s^2 of acceleration noise, so both come
    from a local cubic fit (Savitzky-Golay, as nuPlan/NAVSIM smooth before their comfort checks)."""
    if len(cum) < SMOOTH_STEPS:
        v = np.gradient(cum, DT)
        return v, np.gradient(v, DT)
    return savgol(cum, SMOOTH_STEPS, 1), savgol(cum, SMOOTH_STEPS, 2)


def savgol(x: np.ndarray, window: int, deriv: int) -> np.ndarray:
    """The deriv-th derivative of x (sampled every DT) by a cubic Savitzky-Golay fit, edges included
    (scipy's mode "interp"); the filter is linear, so it is applied as a cached matrix."""
    return _savgol_matrix(len(x), window, deriv) @ x


@functools.lru_cache(maxsize=32)
def _savgol_matrix(n: int, window: int, deriv: int) -> np.ndarray:
    return savgol_filter(np.eye(n), window, 3, deriv=deriv, delta=DT, axis=0, mode="interp")


def _project(path, seg, seg_len, start: int, x: float, y: float) -> tuple[int, float, float]:
    """Nearest point of the path to (x, y), searching segments from `start` on (the vehicle moves
    forward along it): (segment, fraction along it, signed offset left of it). Past the path's end the
    last segment is extended."""
    best = (math.inf, start, 0.0, 0.0)
    last = len(seg) - 1
    for i in range(max(start - 1, 0), min(start + 12, last + 1)):
        if seg_len[i] < _MIN_SEGMENT_M and i < last:
            continue
        length = max(seg_len[i], 1e-9)
        tx, ty = seg[i, 0] / length, seg[i, 1] / length
        dx, dy = x - path[i, 0], y - path[i, 1]
        along = dx * tx + dy * ty
        u = along / length
        u = min(max(u, 0.0), 1.0 if i < last else math.inf)
        px, py = path[i, 0] + u * seg[i, 0], path[i, 1] + u * seg[i, 1]
        dist = math.hypot(x - px, y - py)
        if dist < best[0] - 1e-9:
            best = (dist, i, u, tx * (y - py) - ty * (x - px))
    if math.isinf(best[0]):  # a standing plan: every segment is shorter than _MIN_SEGMENT_M
        return min(start, last), 0.0, math.hypot(x - path[0, 0], y - path[0, 1])
    return best[1], best[2], best[3]
