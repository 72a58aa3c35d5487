"""Truck-PDMS: NAVSIM's non-reactive PDM Score for a tractor-semitrailer, from a simulated rollout.

Every check uses the footprints of BOTH bodies (truckvla.world.vehicles.footprint_boxes: the tractor
box and the trailer box at its own yaw) at every step t = 0, 0.1, .., 6.4 s, so the trailer's
off-tracking, not the control point, decides. Other agents follow their logged tracks (non-reactive).

    Truck-PDMS = NC x DAC x (5 TTC + 5 EP + 2 C) / 12            (Dauner et al., NAVSIM, 2024)

NC   no at-fault collision: 1; 0.5 when the only at-fault collisions are with static objects (devices,
     signs, barriers, arrow boards: NAVSIM's rule); 0 with an agent (vehicle, pedestrian, stopped
     vehicle). nuPlan's at-fault rules, per object and its first contact: never while the ego is
     stopped; never when the object is behind the body it touches (rear-ended: the angle from that
     body's heading to the object exceeds 150 deg); always with a stopped object or when the tractor's
     front face is in the contact; a side contact only while the ego straddles lanes or leaves the
     drivable area. Objects already touching the ego at t = 0 are not the plan's doing and are skipped.
DAC  drivable-area compliance: 1 when both footprints stay inside the drivable area at every step
     (truckvla.scoring.scene: the travelled way less every closed region), else 0.
TTC  1 unless, at some step with the ego moving, projecting the ego and every agent ahead of or beside
     it at constant velocity for ttc_step_s .. ttc_bound_s gives an overlap (nuPlan's projection).
EP   ego progress: the rollout's distance along the road over the expert rollout's, clipped to [0, 1];
     1 when the expert progresses less than min_progress_m.
C    comfort and stability: every limit of ComfortConfig holds at every step (longitudinal acceleration
     within [lon_accel_min, lon_accel_max], |lateral acceleration| v^2 tan(steer) / L1, |longitudinal
     jerk|, |yaw rate|, |yaw acceleration|, and the rollover margin 1 - |a_lat| / (threshold g)).
Continuous measures beside the score: the smallest distance from either footprint to any
channelizing device (cone, drum, flare) and the number of devices struck; the swept envelope's area
outside the drivable area (m^2), the trailer's alone, and the smallest rollover margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from truckvla.config import ScoreConfig
from truckvla.scoring.scene import ScoringScene
from truckvla.scoring.tracker import Rollout, savgol
from truckvla.timebase import DT
from truckvla.world.vehicles import G, box_corners, boxes_overlap, footprint_boxes, point_box_distance

SUBSCORES = ("nc", "dac", "ttc", "ep", "comfort", "pdms")
MEASURES = ("device_clearance_m", "device_strikes", "offroad_area_m2", "trailer_offroad_area_m2",
            "max_lat_accel", "rollover_margin", "progress_m", "tracking_error_m")
NEAR_M = 250.0  # objects farther than this from the ego at t0 cannot be reached in 6.4 s
COMFORT_WINDOW = 15  # steps (1.5 s) of the Savitzky-Golay fit behind every comfort derivative
BEHIND_DEG = 150.0  # nuPlan: an object more than this off the body's heading is behind it


@dataclass(frozen=True)
class WindowScene:
    """The scene objects near one window's ego, at the rollout's steps."""

    agents: np.ndarray  # (T, A, 5) boxes
    agent_valid: np.ndarray  # (T, A)
    agent_velocity: np.ndarray  # (T, A, 2) m/s
    statics: np.ndarray  # (S, 5)
    is_device: np.ndarray  # (S,)
    scene: ScoringScene


def window_scene(scene: ScoringScene, t0: float, n_steps: int, ego_xy: np.ndarray) -> WindowScene:
    times = t0 + np.arange(n_steps + 1) * DT
    boxes, valid = scene.logged.actor_boxes(times)
    later, _ = scene.logged.actor_boxes(times + DT)
    velocity = (later[..., :2] - boxes[..., :2]) / DT
    near_agents = (np.hypot(*(boxes[..., :2] - ego_xy).transpose(2, 0, 1)) < NEAR_M).any(0)
    statics = scene.logged.statics
    near_statics = np.hypot(*(statics[:, :2] - ego_xy).T) < NEAR_M
    return WindowScene(boxes[:, near_agents], valid[:, near_agents], velocity[:, near_agents],
                       statics[near_statics], scene.is_device[near_statics], scene)


def score_rollout(rollout: Rollout, ws: WindowScene, cfg: ScoreConfig, expert_progress: float | None) -> dict:
    """Sub-scores, Truck-PDMS, the continuous measures and the first violation (kind, t, x, y)."""
    st = rollout.states
    fp = footprint_boxes(st[:, :3], st[:, 3], "truck")  # (T, 2, 5): tractor, trailer
    polys = shapely.polygons(box_corners(fp))
    has_map = ws.scene.road is not None
    if has_map:
        inside = shapely.covered_by(polys, ws.scene.drivable)  # (T, 2)
        lanes = ws.scene.lane_index(*box_corners(fp).reshape(-1, 2).T).reshape(len(fp), -1)
        side_at_fault = (lanes.min(1) != lanes.max(1)) | ~inside.all(1)  # straddling or off the area
    else:  # no map: whether a side contact is at fault cannot be told (NC is then not given)
        inside, side_at_fault = np.ones(polys.shape, dtype=bool), None
    violations = []

    nc, contacts = _no_collision(fp, st, ws, cfg, side_at_fault)
    if not ws.scene.has_agents:
        nc = math.nan
    violations += contacts
    dac = float(inside.all()) if has_map else math.nan
    if dac == 0.0:
        k = int(np.flatnonzero(~inside.all(1))[0])
        part = int(np.flatnonzero(~inside[k])[0])
        where = shapely.difference(polys[k, part], ws.scene.drivable).representative_point()
        violations.append(("off drivable area", k, np.array([where.x, where.y])))
    offroad = _outside_area(polys[~inside], ws) if has_map else math.nan  # inside adds nothing outside
    trailer_offroad = _outside_area(polys[:, 1][~inside[:, 1]], ws) if has_map else math.nan

    clearance, strikes, strike = _devices(fp, ws)
    if strike is not None:
        violations.append(("device strike", *strike))
    ttc = _ttc(fp, st, ws, cfg) if ws.scene.has_agents else math.nan

    progress = _progress(st, ws)
    if expert_progress is None or expert_progress < cfg.min_progress_m:
        ep = 1.0
    else:
        ep = float(np.clip(progress / expert_progress, 0.0, 1.0))
    comfort, lat_max, margin = _comfort(st, cfg)
    pdms = nc * dac * (5 * ttc + 5 * ep + 2 * comfort) / 12
    first = min(violations, key=lambda v: v[1]) if violations else None
    return {
        "nc": nc, "dac": dac, "ttc": ttc, "ep": ep, "comfort": comfort, "pdms": pdms,
        "device_clearance_m": clearance, "device_strikes": strikes, "offroad_area_m2": offroad,
        "trailer_offroad_area_m2": trailer_offroad, "max_lat_accel": lat_max, "rollover_margin": margin,
        "progress_m": progress, "tracking_error_m": float(rollout.lateral_error.max()),
        "first_violation": first[0] if first else "",
        "first_violation_t": first[1] * DT if first else math.nan,
        "first_violation_x": float(first[2][0]) if first else math.nan,
        "first_violation_y": float(first[2][1]) if first else math.nan,
    }


def _no_collision(fp, st, ws: WindowScene, cfg: ScoreConfig, side_at_fault: np.ndarray | None):
    """NC and the at-fault contacts [(kind, step, xy)]; side_at_fault None (no map): a side contact's
    fault is undecided, and NC is NaN unless an at-fault agent contact already makes it 0."""
    n_steps = len(fp)
    agents = boxes_overlap(fp[:, :, None, :], ws.agents[:, None, :, :]) & ws.agent_valid[:, None, :]
    statics = boxes_overlap(fp[:, :, None, :], ws.statics[None, None, :, :])
    front = _front_face(fp[:, 0])
    fault_agent = fault_static = undecided = False
    contacts = []
    for hits, boxes, speeds, is_agent in (
        (agents, ws.agents, np.hypot(*ws.agent_velocity.transpose(2, 0, 1)), True),
        (statics, np.broadcast_to(ws.statics, (n_steps, *ws.statics.shape)), None, False),
    ):
        touching = hits.any(1)  # (T, objects)
        for j in np.flatnonzero(touching.any(0) & ~touching[0]):
            k = int(np.flatnonzero(touching[:, j])[0])
            part = int(np.flatnonzero(hits[k, :, j])[0])
            obj = boxes[k, j]
            if st[k, 4] < cfg.stopped_speed or _behind(fp[k, part], obj):
                continue
            stopped = speeds is None or speeds[k, j] < cfg.stopped_speed
            frontal = bool(boxes_overlap(front[k], obj))
            if stopped or frontal or (side_at_fault is not None and side_at_fault[k]):
                fault_agent |= is_agent
                fault_static |= not is_agent
                contacts.append(("collision" if is_agent else "static collision", k, obj[:2]))
            elif side_at_fault is None:
                undecided = True
    if fault_agent:
        return 0.0, contacts
    return (math.nan if undecided else 0.5 if fault_static else 1.0), contacts


def _front_face(tractor: np.ndarray) -> np.ndarray:
    """(T, 5) a 10 cm deep box on the tractor's front face."""
    face = tractor.copy()
    fwd = np.stack([np.cos(tractor[:, 2]), np.sin(tractor[:, 2])], -1)
    face[:, :2] += (tractor[:, 3:4] - 0.05) * fwd
    face[:, 3] = 0.05
    return face


def _behind(body: np.ndarray, obj: np.ndarray) -> bool:
    bearing = math.atan2(obj[1] - body[1], obj[0] - body[0]) - body[2]
    return abs((bearing + math.pi) % (2 * math.pi) - math.pi) > math.radians(BEHIND_DEG)


def _outside_area(polys: np.ndarray, ws: WindowScene) -> float:
    if not len(polys):
        return 0.0
    return float(shapely.difference(shapely.union_all(polys), ws.scene.drivable).area)


def box_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact distance between oriented boxes (broadcast; 0 when they overlap). Two disjoint convex
    polygons are closest at a vertex of one of them, so corner-to-box distances both ways suffice."""
    ca, cb = box_corners(a), box_corners(b)
    d_ab = point_box_distance(ca[..., 0], ca[..., 1], b[..., None, :]).min(-1)
    d_ba = point_box_distance(cb[..., 0], cb[..., 1], a[..., None, :]).min(-1)
    return np.where(boxes_overlap(a, b), 0.0, np.minimum(d_ab, d_ba))


def _devices(fp, ws: WindowScene):
    """(smallest clearance m or NaN without devices, devices struck, the first strike (step, xy))."""
    devices = ws.statics[ws.is_device]
    if not len(devices):
        return math.nan, 0, None
    dist = box_distance(fp[:, :, None, :], devices[None, None])  # (T, 2, D)
    struck = (dist <= 0.0).any(1)
    struck &= ~struck[0]
    strike = None
    if struck.any():
        k = int(np.flatnonzero(struck.any(1))[0])
        strike = (k, devices[int(np.flatnonzero(struck[k])[0]), :2])
    return float(dist.min()), int(struck.any(0).sum()), strike


def _ttc(fp, st, ws: WindowScene, cfg: ScoreConfig) -> float:
    taus = np.arange(1, int(round(cfg.ttc_bound_s / cfg.ttc_step_s)) + 1) * cfg.ttc_step_s  # (U,)
    n = len(fp)
    objects = np.concatenate([ws.agents, np.broadcast_to(ws.statics, (n, *ws.statics.shape))], 1)  # (T, O, 5)
    object_vel = np.concatenate([ws.agent_velocity, np.zeros((n, len(ws.statics), 2))], 1)
    valid = np.concatenate([ws.agent_valid, np.ones((n, len(ws.statics)), dtype=bool)], 1)
    vel = st[:, 4:5] * np.stack([np.cos(st[:, 2]), np.sin(st[:, 2])], -1)  # (T, 2)
    # only pairs whose centres can come close enough within the bound (at their relative speed) are projected
    closing = object_vel - vel[:, None, :]
    reach = np.hypot(closing[..., 0], closing[..., 1]) * taus[-1] + np.hypot(objects[..., 3], objects[..., 4])
    near = np.zeros(valid.shape, dtype=bool)
    for part in range(fp.shape[1]):
        gap = np.hypot(*(objects[..., :2] - fp[:, part, None, :2]).transpose(2, 0, 1))
        near |= gap <= reach + np.hypot(fp[:, part, 3], fp[:, part, 4])[:, None]
    k, j = np.nonzero(near & valid & (st[:, 4] >= cfg.stopped_speed)[:, None])
    if not len(k):
        return 1.0
    ego, obj = fp[k], objects[k, j]  # (P, 2, 5), (P, 5)
    now = boxes_overlap(ego, obj[:, None]).any(1)  # already touching: NC's business
    rel = obj[:, None, :2] - ego[..., :2]
    bearing = np.arctan2(rel[..., 1], rel[..., 0]) - ego[..., 2]
    ahead = (np.abs((bearing + np.pi) % (2 * np.pi) - np.pi) <= np.radians(BEHIND_DEG)).all(1)
    ego_at = np.repeat(ego[:, None], len(taus), 1)  # (P, U, 2, 5)
    ego_at[..., :2] += (taus[None, :, None] * vel[k][:, None, :])[:, :, None, :]
    obj_at = np.repeat(obj[:, None], len(taus), 1)  # (P, U, 5)
    obj_at[..., :2] += taus[None, :, None] * object_vel[k, j][:, None, :]
    hit = boxes_overlap(ego_at, obj_at[:, :, None]).any((1, 2))
    return float(not (hit & ahead & ~now).any())


def _progress(st, ws: WindowScene) -> float:
    s = ws.scene.progress(st[[0, -1], :2])
    return float(s[1] - s[0])


def comfort_steps(st, cfg: ScoreConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per step: whether every comfort and stability limit holds, |lateral acceleration| and the rollover
    margin. Derivatives of the simulated speed and yaw by a Savitzky-Golay fit (nuPlan and NAVSIM filter
    the same way before their comfort bounds): a 10 Hz difference would turn integration steps into jerk."""
    c = cfg.comfort
    window = min(COMFORT_WINDOW, len(st) - (1 - len(st) % 2))
    v, yaw = st[:, 4], np.unwrap(st[:, 2])
    acc, jerk = savgol(v, window, 1), savgol(v, window, 2)
    yaw_rate, yaw_acc = savgol(yaw, window, 1), savgol(yaw, window, 2)
    lat = np.abs(v * yaw_rate)
    margin = 1.0 - lat / (c.rollover_threshold_g * G)
    ok = ((acc >= c.lon_accel_min) & (acc <= c.lon_accel_max) & (lat <= c.lat_accel_max)
          & (np.abs(jerk) <= c.lon_jerk_max) & (np.abs(yaw_rate) <= c.yaw_rate_max)
          & (np.abs(yaw_acc) <= c.yaw_accel_max) & (margin >= c.rollover_margin_min))
    return ok, lat, margin


def _comfort(st, cfg: ScoreConfig) -> tuple[float, float, float]:
    """C (every limit holds at every step), the peak |lateral acceleration| and the smallest margin."""
    ok, lat, margin = comfort_steps(st, cfg)
    return float(ok.all()), float(lat.max()), float(margin.min())
