"""Other vehicles: IDM car following and MOBIL lane changing, vectorised over actors.

Traffic lives in road coordinates: `s` is the box centre's arc length, the lateral position follows
the lane centres with a quintic blend during a lane change. The ego takes part as one more vehicle
(the last row) so traffic reacts to it and it can ask for its own leaders and followers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MOBIL_EVERY = 5  # ticks between lane-change decisions (0.5 s at 10 Hz)


def smoothstep5(u):
    """Minimum-jerk blend 0 -> 1 on u in [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def idm_accel(v, v0, gap, dv, T, a, b, s0):
    """Intelligent Driver Model (Treiber et al. 2000); gap = inf for a free road, dv = v - v_leader."""
    s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a * b)))
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    return a * (1.0 - (v / np.maximum(v0, 0.1)) ** 4 - inter)


@dataclass(frozen=True)
class TrafficInit:
    """Initial state and per-vehicle parameters (all arrays of length N)."""

    kind: tuple[str, ...]  # "car" or "truck"
    size: np.ndarray  # (N, 3) length, width, height
    color: np.ndarray  # (N, 3) BGR
    s: np.ndarray
    lane: np.ndarray  # int
    v: np.ndarray
    v_factor: np.ndarray  # desired speed / traffic speed profile
    v_cap: np.ndarray  # own top speed (truck governors)
    a_lat: np.ndarray  # lateral acceleration it accepts in curves
    T: np.ndarray  # IDM time headway
    a: np.ndarray  # IDM max acceleration
    b: np.ndarray  # IDM comfortable deceleration
    b_max: np.ndarray  # hardest braking
    s0: np.ndarray  # IDM jam distance
    polite: np.ndarray  # MOBIL politeness
    t_lc: np.ndarray  # lane-change duration
    slow_t: np.ndarray  # scripted slowdown start time (inf = none)
    slow_v: np.ndarray  # speed it slows to
    slow_b: np.ndarray  # deceleration of the scripted slowdown
    cut_t: np.ndarray  # scripted forced lane change time (inf = none)
    cut_dir: np.ndarray  # +1 left, -1 right


def empty_traffic() -> TrafficInit:
    z = np.zeros(0)
    return TrafficInit((), np.zeros((0, 3)), np.zeros((0, 3)), z, z.astype(int), *([z] * 16))


@dataclass
class EgoView:
    """What traffic needs to know about the ego at one tick."""

    s: float  # VCP arc length
    front: float  # arc length of the foremost point
    rear: float  # arc length of the rearmost point
    v: float
    acc: float
    lanes: np.ndarray  # (n_lanes,) bool: lanes the ego occupies or is moving into
    T: float
    a: float
    b: float


def leaders(q, lane_q, s, front, rear, v, occ):
    """Nearest vehicle ahead of each querier q that occupies lane lane_q: (gap, v_leader)."""
    n_lanes = occ.shape[1]
    valid = (lane_q >= 0) & (lane_q < n_lanes)
    mask = occ[:, np.clip(lane_q, 0, n_lanes - 1)].T & (s[None, :] > s[q, None]) & valid[:, None]
    mask[np.arange(len(q)), q] = False
    gap = np.where(mask, rear[None, :] - front[q, None], np.inf)
    j = gap.argmin(1)
    g = gap[np.arange(len(q)), j]
    return g, np.where(np.isfinite(g), v[j], v[q]), np.where(np.isfinite(g), j, -1)


def followers(q, lane_q, s, front, rear, occ):
    """Nearest vehicle behind each querier in lane lane_q: (gap, index or -1)."""
    n_lanes = occ.shape[1]
    valid = (lane_q >= 0) & (lane_q < n_lanes)
    mask = occ[:, np.clip(lane_q, 0, n_lanes - 1)].T & (s[None, :] < s[q, None]) & valid[:, None]
    mask[np.arange(len(q)), q] = False
    gap = np.where(mask, rear[q, None] - front[None, :], np.inf)
    j = gap.argmin(1)
    g = gap[np.arange(len(q)), j]
    return g, np.where(np.isfinite(g), j, -1)


class Traffic:
    """IDM/MOBIL traffic. `blocked(lanes, s)` says where a lane is closed (see scenarios.Scenario)."""

    def __init__(self, init: TrafficInit, n_lanes: int, v_profile, kappa_ahead, ds, blocked, obstacles):
        self.p = init
        self.n = len(init.s)
        self.n_lanes = n_lanes
        self.s = init.s.astype(float).copy()
        self.v = init.v.astype(float).copy()
        self.lane = init.lane.astype(int).copy()
        self.tgt = self.lane.copy()
        self.prog = np.zeros(self.n)
        self.acc = np.zeros(self.n)
        self.cooldown = np.zeros(self.n)
        self.cut_done = ~np.isfinite(init.cut_t)
        self.half = 0.5 * init.size[:, 0]
        self.v_profile, self.kappa_ahead, self.ds = v_profile, kappa_ahead, ds
        self.blocked = blocked  # (lanes (K,), s (K,)) -> bool (K,)
        self.obstacles = obstacles  # list of (lanes tuple, s_start): stopped "leaders" at closures
        self.truck = np.array([k == "truck" for k in init.kind], dtype=bool)
        self.tick = 0

    def _idx(self, s):
        return np.clip((s / self.ds).astype(int), 0, len(self.v_profile) - 1)

    def desired_speed(self, t):
        p = self.p
        i = self._idx(self.s + self.v)  # look ~1 s ahead
        v0 = np.minimum(p.v_factor * self.v_profile[i], p.v_cap)
        v0 = np.minimum(v0, np.sqrt(p.a_lat / np.maximum(self.kappa_ahead[i], 1e-6)))
        scripted = np.where(t >= p.slow_t, np.maximum(p.slow_v, v0 - p.slow_b * (t - p.slow_t)), np.inf)
        return np.minimum(v0, scripted)

    def _arrays(self, ego: EgoView):
        s = np.append(self.s, ego.s)
        front = np.append(self.s + self.half, ego.front)
        rear = np.append(self.s - self.half, ego.rear)
        v = np.append(self.v, ego.v)
        occ = np.zeros((self.n + 1, self.n_lanes), dtype=bool)
        r = np.arange(self.n)
        occ[r, self.lane] = True
        occ[r, self.tgt] = True
        occ[self.n] = ego.lanes
        return s, front, rear, v, occ

    def _own_gap(self, q, s, front, rear, v, occ):
        g1, v1, _ = leaders(q, self.lane, s, front, rear, v, occ)
        g2, v2, _ = leaders(q, self.tgt, s, front, rear, v, occ)
        gap, vl = np.where(g2 < g1, g2, g1), np.where(g2 < g1, v2, v1)
        for lanes, s_obs in self.obstacles:
            ahead = (self.s < s_obs) & (np.isin(self.lane, lanes) | np.isin(self.tgt, lanes))
            g_obs = np.where(ahead, s_obs - front[q], np.inf)
            vl = np.where(g_obs < gap, 0.0, vl)
            gap = np.minimum(gap, g_obs)
        return gap, vl

    def step(self, t: float, dt: float, ego: EgoView) -> None:
        if self.n == 0:
            return
        p = self.p
        s, front, rear, v, occ = self._arrays(ego)
        q = np.arange(self.n)
        gap, vl = self._own_gap(q, s, front, rear, v, occ)
        v0 = self.desired_speed(t)
        acc = idm_accel(self.v, v0, gap, self.v - vl, p.T, p.a, p.b, p.s0)
        self.acc = np.clip(acc, -p.b_max, p.a)
        if self.tick % MOBIL_EVERY == 0:
            self._mobil(t, s, front, rear, v, occ, v0, ego)
        self.tick += 1
        self.v = np.maximum(self.v + self.acc * dt, 0.0)
        self.s = self.s + self.v * dt
        changing = self.tgt != self.lane
        self.prog = np.where(changing, self.prog + dt / p.t_lc, 0.0)
        done = changing & (self.prog >= 1.0)
        self.lane = np.where(done, self.tgt, self.lane)
        self.prog[done] = 0.0
        self.cooldown = np.maximum(self.cooldown - dt, 0.0)

    def _mobil(self, t, s, front, rear, v, occ, v0, ego: EgoView) -> None:
        p = self.p
        q = np.arange(self.n)
        # the ego's own IDM parameters stand in when it is the new follower
        T = np.append(p.T, ego.T)
        a = np.append(p.a, ego.a)
        b = np.append(p.b, ego.b)
        s0 = np.append(p.s0, 4.0)
        acc_all = np.append(self.acc, ego.acc)
        v0_all = np.append(v0, ego.v + 5.0)
        free = (self.tgt == self.lane) & (self.cooldown <= 0.0)
        forced = ~self.cut_done & (t >= p.cut_t)
        best_gain, best_dir = np.full(self.n, -np.inf), np.zeros(self.n, dtype=int)
        for direction in (-1, 1):
            new = self.lane + direction
            ok = free & (new >= 0) & (new < self.n_lanes)
            ok &= ~self.blocked(np.clip(new, 0, self.n_lanes - 1), self.s)
            if self.n_lanes >= 3:  # trucks keep out of the leftmost lane on 3+ lane freeways
                ok &= ~(self.truck & (new == self.n_lanes - 1))
            g_lead, v_lead, _ = leaders(q, new, s, front, rear, v, occ)
            g_fol, j = followers(q, new, s, front, rear, occ)
            a_new = idm_accel(self.v, v0, g_lead, self.v - v_lead, p.T, p.a, p.b, p.s0)
            jj = np.where(j >= 0, j, 0)
            a_fol_new = np.where(
                j >= 0, idm_accel(v[jj], v0_all[jj], g_fol, v[jj] - self.v, T[jj], a[jj], b[jj], s0[jj]), 0.0
            )
            a_fol_old = np.where(j >= 0, acc_all[jj], 0.0)
            ego_behind = j == self.n
            safe = (a_fol_new > np.where(ego_behind, -1.0, -2.0)) & (g_lead > p.s0 + 0.3 * self.v)
            safe &= g_fol > np.where(ego_behind, 5.0 + 0.8 * ego.v, p.s0 + 0.3 * v[jj])
            bias = np.where(self.truck, 0.4, 0.15) * direction  # keep right: moving left costs
            gain = a_new - self.acc + p.polite * (a_fol_new - a_fol_old) - 0.2 - bias
            gain = np.where(forced & (direction == p.cut_dir), np.inf, gain)
            gain = np.where(ok & safe, gain, -np.inf)
            better = gain > best_gain
            best_gain, best_dir = np.where(better, gain, best_gain), np.where(better, direction, best_dir)
        best_gain[best_gain <= 0.0] = -np.inf
        if np.isfinite(best_gain).any() or np.isposinf(best_gain).any():
            i = int(np.argmax(best_gain))  # one start per decision tick keeps changes from colliding
            if best_gain[i] > 0.0:
                self.tgt[i] = self.lane[i] + best_dir[i]
                self.cooldown[i] = 4.0 + p.t_lc[i]
                self.cut_done[i] |= best_dir[i] == p.cut_dir[i]

    def lateral(self, lane_center) -> np.ndarray:
        """Lateral offset d of every vehicle: lane_center(lane, s) -> d."""
        d0 = lane_center(self.lane, self.s)
        d1 = lane_center(self.tgt, self.s)
        return d0 + (d1 - d0) * smoothstep5(self.prog)
