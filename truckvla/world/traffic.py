"""Other vehicles: IDM car following and MOBIL lane changing, vectorised over actors.

Traffic lives in road coordinates: `s` is the box centre's arc length, the lateral position follows
the lane centres with a quintic blend during a lane change. The ego takes part as one more vehicle
(the last row) so traffic reacts to it and it can ask for its own leaders and followers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MOBIL_EVERY = 10  # ticks between lane-change decisions (1 s at 10 Hz)


def smoothstep5(u):
    """Minimum-jerk blend 0 -> 1 on u in [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def idm_accel(v, v0, gap, dv, T, a, b, s0):
    """Intelligent Driver Model (Treiber et al. 2000); gap = inf for a free road, dv = v - v_leader."""
    s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a * b)))
    r = v / np.maximum(v0, 0.1)
    r *= r
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    return a * (1.0 - r * r - inter)


def acc_accel(v, v0, gap, v_lead, a_lead, T, a, b, s0, coolness=0.99):
    """ACC model (Kesting, Treiber, Helbing 2010): IDM blended with the constant-acceleration
    heuristic, so a vehicle cutting in at a short but stable gap does not cause emergency braking."""
    free = ~np.isfinite(gap)
    g = np.where(free, 1e6, np.maximum(gap, 0.1))
    dv = v - v_lead
    s_star = s0 + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a * b)))
    r = v / np.maximum(v0, 0.1)
    r *= r
    a_idm = a * (1.0 - r * r - np.where(free, 0.0, (s_star / g) ** 2))
    al = np.minimum(a_lead, a)
    denom = v_lead * v_lead - 2.0 * g * al
    ok = (v_lead * dv <= -2.0 * g * al) & (denom > 1e-6)
    cah = np.where(ok, v * v * al / np.maximum(denom, 1e-6), al - np.maximum(dv, 0.0) ** 2 / (2.0 * g))
    blend = (1 - coolness) * a_idm + coolness * (cah + b * np.tanh((a_idm - cah) / b))
    return np.where(free | (a_idm >= cah), a_idm, blend)


def acc_accel_scalar(v, v0, gap, v_lead, a_lead, T, a, b, s0, coolness=0.99) -> float:
    """acc_accel for one vehicle, in plain floats (the ego driver's inner loop)."""
    s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b)))
    r = (v / max(v0, 0.1)) ** 2
    if not math.isfinite(gap):
        return a * (1.0 - r * r)
    g = max(gap, 0.1)
    a_idm = a * (1.0 - r * r - (s_star / g) ** 2)
    al = min(a_lead, a)
    dv = v - v_lead
    denom = v_lead * v_lead - 2.0 * g * al
    if v_lead * dv <= -2.0 * g * al and denom > 1e-6:
        cah = v * v * al / denom
    else:
        cah = al - max(dv, 0.0) ** 2 / (2.0 * g)
    if a_idm >= cah:
        return a_idm
    return (1 - coolness) * a_idm + coolness * (cah + b * math.tanh((a_idm - cah) / b))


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


def _nearest(mask, gap):
    """Per row: the smallest gap where mask holds (inf if none) and its column."""
    g = np.where(mask, gap, np.inf)
    j = g.argmin(1)
    return g[np.arange(len(g)), j], j


class Traffic:
    """IDM/MOBIL traffic on a road with `n_lanes` lanes of `lane_width`.

    Profiles are sampled every `ds` metres of arc length: `shift` (lane-centre shift), `v_profile`
    (speed traffic may drive, limits and scenes anticipated), `kappa_ahead` (sharpest curvature
    in the next stretch). `closed` lists (lane mask, s_lo, s_hi) where lanes may not be entered;
    `obstacles` lists (lane mask, s) where a lane ends (a stopped "leader" for IDM)."""

    def __init__(
        self, init: TrafficInit, n_lanes, lane_width, shift, v_profile, kappa_ahead, ds, closed, obstacles
    ):
        self.p = init
        self.n = n = len(init.s)
        self.n_lanes, self.w, self.ds = n_lanes, lane_width, ds
        self.shift, self.v_profile, self.kappa_ahead = shift, v_profile, kappa_ahead
        self.closed, self.obstacles = closed, obstacles
        self.s = init.s.astype(float).copy()
        self.v = init.v.astype(float).copy()
        self.lane = init.lane.astype(int).copy()
        self.tgt = self.lane.copy()
        self.prog = np.zeros(n)
        self.acc = np.zeros(n)
        self.cooldown = np.zeros(n)
        self.cut_done = ~np.isfinite(init.cut_t)
        self.half = 0.5 * init.size[:, 0]
        self.truck = np.array([k == "truck" for k in init.kind], dtype=bool)
        self.tick = 0
        self.rows = np.arange(n)
        # the ego's row is appended at index n
        self._S, self._F, self._R, self._V, self._A = (np.zeros(n + 1) for _ in range(5))
        self.d = self._lateral()

    def _idx(self, s):
        return np.minimum((np.maximum(s, 0.0) / self.ds).astype(int), len(self.v_profile) - 1)

    def _lateral(self):
        q = smoothstep5(self.prog)
        return self.w * (self.lane + 0.5 + (self.tgt - self.lane) * q) + self.shift[self._idx(self.s)]

    def blocked(self, lanes, s):
        out = np.zeros(len(lanes), dtype=bool)
        for mask, s_lo, s_hi in self.closed:
            out |= mask[lanes] & (s > s_lo) & (s < s_hi)
        return out

    def desired_speed(self, t):
        p = self.p
        i = self._idx(self.s + self.v)  # look ~1 s ahead
        v0 = np.minimum(p.v_factor * self.v_profile[i], p.v_cap)
        v0 = np.minimum(v0, np.sqrt(p.a_lat / np.maximum(self.kappa_ahead[i], 1e-6)))
        scripted = np.where(t >= p.slow_t, np.maximum(p.slow_v, v0 - p.slow_b * (t - p.slow_t)), np.inf)
        return np.minimum(v0, scripted)

    def step(self, t: float, dt: float, ego: EgoView) -> None:
        if self.n == 0:
            return
        p, n, r = self.p, self.n, self.rows
        S, F, R, V = self._S, self._F, self._R, self._V
        S[:n], F[:n], R[:n], V[:n] = self.s, self.s + self.half, self.s - self.half, self.v
        S[n], F[n], R[n], V[n] = ego.s, ego.front, ego.rear, ego.v
        occ = np.zeros((self.n_lanes, n + 1), dtype=bool)  # lane x vehicle
        occ[self.lane, r] = True
        occ[self.tgt, r] = True
        occ[:, n] = ego.lanes
        ahead = S[None, :] > self.s[:, None]
        behind = S[None, :] < self.s[:, None]
        lead_gap = R[None, :] - F[:n, None]
        lag_gap = R[:n, None] - F[None, :]
        A = self._A
        A[:n], A[n] = self.acc, ego.acc
        gap, j = _nearest((occ[self.lane] | occ[self.tgt]) & ahead, lead_gap)
        vl = np.where(np.isfinite(gap), V[j], self.v)
        al = np.where(np.isfinite(gap), A[j], 0.0)
        for mask, s_obs in self.obstacles:
            g_obs = np.where((self.s < s_obs) & (mask[self.lane] | mask[self.tgt]), s_obs - F[:n], np.inf)
            vl = np.where(g_obs < gap, 0.0, vl)
            al = np.where(g_obs < gap, 0.0, al)
            gap = np.minimum(gap, g_obs)
        v0 = self.desired_speed(t)
        acc = acc_accel(self.v, v0, gap, vl, al, p.T, p.a, p.b, p.s0)
        self.acc = np.minimum(np.maximum(acc, -p.b_max), p.a)
        if self.tick % MOBIL_EVERY == 0:
            self._mobil(t, occ, ahead, behind, lead_gap, lag_gap, v0, ego)
        self.tick += 1
        self.v = np.maximum(self.v + self.acc * dt, 0.0)
        self.s = self.s + self.v * dt
        changing = self.tgt != self.lane
        self.prog = np.where(changing, self.prog + dt / p.t_lc, 0.0)
        done = changing & (self.prog >= 1.0)
        self.lane = np.where(done, self.tgt, self.lane)
        self.prog[done] = 0.0
        self.cooldown = np.maximum(self.cooldown - dt, 0.0)
        self.d = self._lateral()

    def _mobil(self, t, occ, ahead, behind, lead_gap, lag_gap, v0, ego: EgoView) -> None:
        p, n = self.p, self.n
        V = self._V
        # the ego's own IDM parameters stand in when it is the new follower
        T, a, b = np.append(p.T, ego.T), np.append(p.a, ego.a), np.append(p.b, ego.b)
        s0 = np.append(p.s0, 4.0)
        acc_all = np.append(self.acc, ego.acc)
        v0_all = np.append(v0, ego.v + 5.0)
        free = (self.tgt == self.lane) & (self.cooldown <= 0.0)
        forced = ~self.cut_done & (t >= p.cut_t)
        best_gain, best_dir = np.full(n, -np.inf), np.zeros(n, dtype=int)
        for direction in (-1, 1):
            new = self.lane + direction
            newc = np.clip(new, 0, self.n_lanes - 1)
            ok = free & (new >= 0) & (new < self.n_lanes) & ~self.blocked(newc, self.s)
            if self.n_lanes >= 3:  # trucks keep out of the leftmost lane on 3+ lane freeways
                ok &= ~(self.truck & (new == self.n_lanes - 1))
            g_lead, jl = _nearest(occ[newc] & ahead, lead_gap)
            v_lead = np.where(np.isfinite(g_lead), V[jl], self.v)
            g_fol, jf = _nearest(occ[newc] & behind, lag_gap)
            has_fol = np.isfinite(g_fol)
            a_lead = np.where(np.isfinite(g_lead), acc_all[jl], 0.0)
            a_new = acc_accel(self.v, v0, g_lead, v_lead, a_lead, p.T, p.a, p.b, p.s0)
            vf = V[jf]
            a_fol_new = np.where(
                has_fol, acc_accel(vf, v0_all[jf], g_fol, self.v, self.acc, T[jf], a[jf], b[jf], s0[jf]), 0.0
            )
            a_fol_old = np.where(has_fol, acc_all[jf], 0.0)
            ego_behind = has_fol & (jf == n)
            safe = (a_fol_new > np.where(ego_behind, -1.0, -2.0)) & (g_lead > p.s0 + 0.3 * self.v)
            safe &= ~has_fol | (
                g_fol > np.where(ego_behind, 5.0 + 0.8 * ego.v, p.s0[np.minimum(jf, n - 1)] + 0.3 * vf)
            )
            bias = np.where(self.truck, 0.4, 0.15) * direction  # keep right: moving left costs
            gain = a_new - self.acc + p.polite * (a_fol_new - a_fol_old) - 0.2 - bias
            gain = np.where(forced & (direction == p.cut_dir), np.inf, gain)
            gain = np.where(ok & safe, gain, -np.inf)
            better = gain > best_gain
            best_gain, best_dir = np.where(better, gain, best_gain), np.where(better, direction, best_dir)
        i = int(np.argmax(best_gain))  # one start per decision tick keeps changes from colliding
        if best_gain[i] > 0.0:
            self.tgt[i] = self.lane[i] + best_dir[i]
            self.cooldown[i] = 4.0 + p.t_lc[i]
            self.cut_done[i] |= best_dir[i] == p.cut_dir[i]
