"""Highway geometry: a reference line with a smooth curvature profile, and (s, d) <-> world.

Curves are circular arcs entered and left through clothoids (curvature linear in arc length), with
radii no tighter than the AASHTO minimum for the design speed and never below 300 m.
"""

from __future__ import annotations

import numpy as np

from truckvla.world.types import Road

MPH = 0.44704  # m/s per mph
FT = 0.3048  # m per ft
G = 9.81
DS = 0.5  # reference-line sample spacing, metres
R_MIN = 300.0  # tightest radius the world draws, metres


def aashto_min_radius(v: float) -> float:
    """AASHTO Green Book minimum radius R = V^2 / (g (e + f)) at e = 8 % superelevation, with the
    side-friction factor f falling from 0.14 at 80 km/h to 0.10 at 115 km/h (Table 3-7)."""
    kmh = v * 3.6
    f = float(np.interp(kmh, [80.0, 115.0], [0.14, 0.10]))
    return max(R_MIN, v * v / (G * (0.08 + f)))


def curvature_profile(
    rng: np.random.Generator,
    length: float,
    design_speed: float,
    p_curve: float,
    curve_at: float | None = None,
) -> np.ndarray:
    """Curvature (1/m) at every DS metres: straights, clothoid-arc-clothoid curves.

    `curve_at` forces a curve to begin there (used when a scenario wants a curve inside the drive).
    """
    n = int(length / DS) + 1
    s = np.arange(n) * DS
    kappa = np.zeros(n)
    r_min = aashto_min_radius(design_speed)
    pos = float(rng.uniform(0.0, 300.0)) if curve_at is None else curve_at
    first = True
    while pos < length:
        if (first and curve_at is not None) or rng.random() < p_curve:
            radius = float(np.exp(rng.uniform(np.log(r_min), np.log(max(3.0 * r_min, 2500.0)))))
            k = rng.choice([-1.0, 1.0]) / radius
            # spiral length from the lateral-jerk comfort criterion L = v^3 / (R C), C = 0.3-0.9 m/s^3
            spiral = max(60.0, design_speed**3 / (radius * rng.uniform(0.3, 0.9)))
            arc = rng.uniform(80.0, 500.0)
            knots = pos + np.array([0.0, spiral, spiral + arc, 2 * spiral + arc])
            kappa += np.interp(s, knots, [0.0, k, k, 0.0], left=0.0, right=0.0)
            pos = knots[-1]
        first = False
        pos += rng.uniform(100.0, 500.0)
    return kappa


def make_road(
    rng: np.random.Generator,
    length: float,
    n_lanes: int,
    speed_limit: float,
    p_curve: float = 0.4,
    curve_at: float | None = None,
) -> Road:
    kappa = curvature_profile(rng, length, speed_limit + 5 * MPH, p_curve, curve_at)
    heading0 = rng.uniform(-np.pi, np.pi)
    heading = heading0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * DS)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    xy = np.zeros((len(kappa), 2))
    xy[1:, 0] = np.cumsum(np.cos(mid) * DS)
    xy[1:, 1] = np.cumsum(np.sin(mid) * DS)
    return Road(
        s=np.arange(len(kappa)) * DS,
        xy=xy,
        heading=heading,
        n_lanes=n_lanes,
        # AASHTO: 3.0 m right shoulder; median shoulder 1.2 m on 4-lane, 3.0 m on 6+ lane freeways
        shoulder_right=3.0,
        shoulder_left=3.0 if n_lanes >= 3 else 1.2,
        speed_limit=speed_limit,
    )


def road_curvature(road: Road) -> np.ndarray:
    """(M,) signed curvature of the reference line, 1/m (positive = turning left)."""
    return np.gradient(road.heading, road.s)


def paved_bounds(road: Road) -> tuple[float, float]:
    """Lateral extent (d_min, d_max) of the paved surface: shoulders included."""
    return -road.shoulder_right, road.n_lanes * road.lane_width + road.shoulder_left


def to_road(road: Road, x: np.ndarray, y: np.ndarray, s_guess: np.ndarray | None = None):
    """World points -> road coordinates (s, d) by Newton steps along the reference line.

    `s_guess` must be within ~20 m of the answer; without it a coarse search finds one.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if s_guess is None:
        idx = np.arange(0, len(road.s), 20)
        d2 = (x[..., None] - road.xy[idx, 0]) ** 2 + (y[..., None] - road.xy[idx, 1]) ** 2
        s = road.s[idx][d2.argmin(-1)]
    else:
        s = np.broadcast_to(np.asarray(s_guess, dtype=float), x.shape).copy()
    for _ in range(3):
        x0, y0, h = road.to_world(s, np.zeros_like(s))
        s = np.clip(s + (x - x0) * np.cos(h) + (y - y0) * np.sin(h), road.s[0], road.s[-1])
    x0, y0, h = road.to_world(s, np.zeros_like(s))
    return s, -(x - x0) * np.sin(h) + (y - y0) * np.cos(h)
