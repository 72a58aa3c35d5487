"""A non-privileged reference planner in the style of nuPlan's PDM-Closed, as a closed-loop policy.

At every replanning tick it sees what a driver of the truck can observe at t0, nothing of the future:
the map (the road's lanes, the closures its work zones and incident scenes close, the posted limit),
the ego's own state, and the other agents and objects where they are now (traffic and scripted actors:
their pose and speed at t0; the devices, signs and barriers). It proposes lane-following IDM drives:
to the centre of the ego's lane and of each neighbouring lane, each at a few desired speeds (the limit,
70 % of it, a stop), the leader being the nearest agent ahead in the proposal's corridor moving on at
its current velocity. Each proposal is checked against the agents extrapolated at constant velocity
(the tractor's and the trailer's boxes, the trailer aligned with the tractor) and the static objects,
and against the map (the truck's width inside the travel lanes, outside every closure). The plan: the
proposal of most progress without a contact or leaving the map; when every proposal has one, the one
whose first contact or exit comes latest. `unavoidable` counts the ticks at which no proposal was free;
`unavoidable_at_take_over`: already at the first (the drive's event cannot be avoided without foresight).

It is the expert driver's counterpart without foresight: the expert plans by simulating the world's
own future (its traffic's reactions included), this planner only extrapolates what it sees.
"""

from __future__ import annotations

import numpy as np

from truckvla.closed_loop import ClosedLoopWorld, Observation, Planner
from truckvla.logs.windows import to_frame
from truckvla.timebase import DT, N_FUTURE
from truckvla.world.road import to_road
from truckvla.world.traffic import idm_accel
from truckvla.world.types import TruckGeometry
from truckvla.world.vehicles import boxes_overlap, footprint_boxes

SPEED_FACTORS = (1.0, 0.7, 0.0)  # desired speed as a share of the posted limit
LANE_OFFSETS = (0, -1, 1)  # the ego's lane, then the neighbours (right, left)
LATERAL_TAU_S = 1.5  # first-order approach to the target lane's centre
IDM = {"T": 2.0, "a": 1.0, "b": 2.0, "s0": 6.0}  # a loaded truck's IDM parameters
CORRIDOR_M = 0.5  # a leader's box within this of the truck's width at the target lateral position


class ReferencePlanner(Planner):
    """PDM-Closed-style lane-following IDM proposals scored against the observed scene (docstring)."""

    def __init__(self, name: str = "pdm-reference"):
        self.name = name
        g = TruckGeometry()
        self.half_width = g.width / 2
        self.front = g.wheelbase + g.tractor_front_overhang  # the bumper ahead of the VCP
        self.unavoidable, self.unavoidable_at_take_over = 0, False

    def take_over(self, world: ClosedLoopWorld) -> None:
        self.unavoidable = 0
        self.unavoidable_at_take_over = False

    def observed(self, w: ClosedLoopWorld, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(A, 5) boxes and (A, 2) velocities of what is seen at frame k: traffic, actors, statics."""
        scn, traffic = w.scn, w.sim.traffic
        boxes, vel = [], []
        if traffic.n:
            x, y, heading = scn.road.to_world(traffic.s, traffic.d)
            size = np.asarray(scn.traffic.size, float)
            boxes.append(np.column_stack([x, y, heading, size[:, 0] / 2, size[:, 1] / 2]))
            vel.append(np.column_stack([traffic.v * np.cos(heading), traffic.v * np.sin(heading)]))
        for a in scn.actors:
            poses = np.asarray(a.poses, float).reshape(-1, 3)
            if k >= len(poses) or not np.isfinite(poses[k]).all():
                continue
            before = poses[k - 1] if k > 0 and np.isfinite(poses[k - 1]).all() else poses[k]
            boxes.append([[*poses[k], a.size[0] / 2, a.size[1] / 2]])
            vel.append([(poses[k, :2] - before[:2]) / DT])
        for o in scn.statics:
            boxes.append([[o.x, o.y, o.yaw, o.size[0] / 2, o.size[1] / 2]])
            vel.append([[0.0, 0.0]])
        if not boxes:
            return np.zeros((0, 5)), np.zeros((0, 2))
        return np.concatenate([np.asarray(b, float) for b in boxes]), np.concatenate(
            [np.asarray(v, float) for v in vel])

    def proposal(self, w: ClosedLoopWorld, lane: int, v0: float, obs_sd: np.ndarray, obs_v: np.ndarray,
                 obs_half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, d) over t0+0.1 .. t0+6.4 s of one proposal (road coordinates)."""
        scn, e = w.scn, w.ego_state()
        s, d, v = e.s, e.d, max(e.v, 0.0)
        out = np.empty((N_FUTURE, 2))
        for k in range(N_FUTURE):
            t = (k + 1) * DT
            d_target = float(scn.lane_center(lane, s))
            ahead = obs_sd[:, 0] + obs_v * t - s
            corridor = np.abs(obs_sd[:, 1] - d_target) < self.half_width + obs_half[:, 1] + CORRIDOR_M
            leading = corridor & (ahead > 0)
            if leading.any():
                j = int(np.argmin(np.where(leading, ahead, np.inf)))
                gap, v_lead = float(ahead[j] - obs_half[j, 0]) - self.front, float(obs_v[j])
            else:
                gap, v_lead = np.inf, v
            acc = (float(idm_accel(v, v0, gap, v - v_lead, **IDM)) if v0 > 0
                   else -IDM["b"] * float(v > 0))
            v = max(v + acc * DT, 0.0)
            s += v * DT
            d += (d_target - d) * DT / LATERAL_TAU_S
            out[k] = s, d
        return out[:, 0], out[:, 1]

    def plan(self, obs: Observation, timings: dict[str, float]) -> np.ndarray:
        w = obs.world
        scn, e = w.scn, w.ego_state()
        road = scn.road
        k0 = int(round(obs.t0 / DT))
        boxes, vel = self.observed(w, k0)
        obs_s, obs_d = to_road(road, boxes[:, 0], boxes[:, 1]) if len(boxes) else (np.zeros(0), np.zeros(0))
        heading = np.interp(obs_s, road.s, road.heading) if len(boxes) else np.zeros(0)
        obs_v = (vel[:, 0] * np.cos(heading) + vel[:, 1] * np.sin(heading)) if len(boxes) else np.zeros(0)
        shift0 = float(np.interp(e.s, road.s, scn.shift))
        lane0 = int(np.clip(np.floor((e.d - shift0) / road.lane_width), 0, road.n_lanes - 1))
        limit = float(np.interp(e.s, road.s, scn.limit))
        t = np.arange(1, N_FUTURE + 1) * DT
        future = boxes[None].repeat(N_FUTURE, 0)
        future[:, :, :2] += vel[None] * t[:, None, None]
        best, best_key = None, None
        for offset in LANE_OFFSETS:
            lane = lane0 + offset
            if not 0 <= lane < road.n_lanes:
                continue
            for factor in SPEED_FACTORS:
                s, d = self.proposal(w, lane, factor * limit, np.column_stack([obs_s, obs_d]), obs_v,
                                     boxes[:, 3:5])
                x, y, yaw_road = road.to_world(s, d)
                ds = np.diff(np.concatenate([[e.s], s]))
                dd = np.diff(np.concatenate([[e.d], d]))
                yaw = yaw_road + np.arctan2(dd, np.maximum(ds, 1e-3))
                poses = np.column_stack([x, y, yaw])
                bad = self.first_violation(w, poses, s, d, future)
                key = (bad is None, bad if bad is not None else 0, s[-1] - e.s)
                if best_key is None or key > best_key:
                    best, best_key = poses, key
        if not best_key[0]:
            self.unavoidable += 1
            self.unavoidable_at_take_over |= obs.tick == 0
        return to_frame(best, np.asarray(w.state[:3], float))

    def first_violation(self, w: ClosedLoopWorld, poses: np.ndarray, s: np.ndarray, d: np.ndarray,
                        future: np.ndarray) -> int | None:
        """The first step at which the proposal touches an observed agent or object (extrapolated) or
        leaves the map (the travel lanes, outside every closure); None: it does neither."""
        scn, road = w.scn, w.scn.road
        fp = footprint_boxes(poses, poses[:, 2], "truck")  # (T, 2, 5)
        bad = np.zeros(len(poses), dtype=bool)
        if future.shape[1]:
            bad |= boxes_overlap(fp[:, :, None, :], future[:, None, :, :]).any((1, 2))
        shift = np.interp(s, road.s, scn.shift)
        bad |= (d - self.half_width < shift) | (d + self.half_width > shift + road.n_lanes * road.lane_width)
        for c in scn.closures:
            lo, hi = c.d_lo + shift, c.d_hi + shift
            inside = (s > c.s_full) & (s < c.s_end)
            bad |= inside & (d + self.half_width > lo) & (d - self.half_width < hi)
        hits = np.flatnonzero(bad)
        return int(hits[0]) if len(hits) else None


__all__ = ["ReferencePlanner"]
