"""Vehicle kinematics, capability limits and footprints.

Tractor: kinematic bicycle about the VCP (drive-axle centre), wheelbase L1. Semitrailer: kingpin c
ahead of the VCP, trailer axle L2 behind the kingpin, with
    dtheta2/dt = (v sin(theta1 - theta2) + c dtheta1/dt cos(theta1 - theta2)) / L2.
Car: kinematic bicycle about the rear-axle centre.

Footprints are oriented boxes (cx, cy, yaw, half_length, half_width) so clearance checks stay exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from truckvla.world.types import CarGeometry, TruckGeometry

G = 9.81
RHO_AIR = 1.2  # kg/m^3
_TRUCK, _CAR = TruckGeometry(), CarGeometry()


@dataclass(frozen=True)
class TruckLimits:
    """What a loaded Class 8 tractor-semitrailer can do, and what a professional driver uses."""

    v_max: float = 29.0  # speed governor; US fleets govern at 62-68 mph (FMCSA/NHTSA 2016 limiter NPRM)
    a_launch: float = 1.0  # low-speed acceleration cap, traction/gearing of a loaded tractor
    power: float = 300e3  # W at the wheels: ~450 hp engine less ~10 % driveline loss
    mass: tuple[float, float] = (15_000.0, 36_287.0)  # kg: near-empty to the 80,000 lb federal gross limit
    c_rr: float = 0.0065  # rolling resistance of truck radial tyres (EPA SmartWay typical)
    cd_area: float = 6.0  # m^2: Cd ~0.6 x frontal area ~10 m^2, sleeper tractor + van trailer
    b_comf: float = 2.0  # comfortable service braking, load-securement friendly (naturalistic truck studies)
    b_hard: float = 4.5  # hard braking: FMVSS 121 loaded stop from 60 mph in 250 ft is ~4.7 m/s^2
    a_lat_comf: float = 1.5  # lateral accel a careful driver plans with (rollover threshold ~0.35 g, UMTRI)
    a_lat_max: float = 2.0  # never exceeded: ~0.2 g, well under the van-trailer rollover threshold
    steer_max: float = 0.6  # rad road-wheel angle (~35 deg steer-axle lock)
    steer_rate: float = 0.3  # rad/s road-wheel: ~20:1 steering ratio at ~6 rad/s handwheel rate


@dataclass(frozen=True)
class CarLimits:
    """A mid-size passenger car and an ordinary driver."""

    v_max: float = 40.0  # not binding on a highway; the driver's speed choice is
    a_launch: float = 2.0  # comfortable acceleration 1-2 m/s^2 (AASHTO / naturalistic driving)
    power: float = 110e3  # W
    mass: tuple[float, float] = (1_500.0, 1_900.0)  # kg, curb weight plus occupants
    c_rr: float = 0.010  # passenger-car tyres
    cd_area: float = 0.65  # m^2: Cd ~0.29 x 2.2 m^2
    b_comf: float = 3.4  # AASHTO Green Book comfortable deceleration (11.2 ft/s^2)
    b_hard: float = 7.0  # ~0.7 g emergency stop with ABS on dry pavement (NHTSA brake tests)
    a_lat_comf: float = 2.5  # ~0.25 g, ride-comfort studies of curve driving
    a_lat_max: float = 3.5  # ~0.35 g, upper end of normal driving
    steer_max: float = 0.6  # rad road-wheel angle
    steer_rate: float = 0.6  # rad/s road-wheel: ~15:1 ratio at ~9 rad/s handwheel rate


TRUCK_LIMITS = TruckLimits()
CAR_LIMITS = CarLimits()


def limits_for(vehicle: str) -> TruckLimits | CarLimits:
    return TRUCK_LIMITS if vehicle == "truck" else CAR_LIMITS


def geometry_for(vehicle: str) -> TruckGeometry | CarGeometry:
    return TruckGeometry() if vehicle == "truck" else CarGeometry()


def max_accel(lim: TruckLimits | CarLimits, v: float, mass: float) -> float:
    """Spare (power-limited) acceleration at speed v: wheel power over m v less road load."""
    if v >= lim.v_max:
        return 0.0
    drive = min(lim.a_launch, lim.power / (mass * max(v, 1.0)))
    resist = lim.c_rr * G + 0.5 * RHO_AIR * lim.cd_area * v * v / mass
    return max(drive - resist, 0.0) if v > 5.0 else drive


# ---- kinematics (scalar, math-only: the simulator calls these in its inner loop) ----


def trailer_yaw_rate(v: float, yaw_rate1: float, articulation: float, c: float, l2: float) -> float:
    """dtheta2/dt for articulation = theta1 - theta2."""
    return (v * math.sin(articulation) + c * yaw_rate1 * math.cos(articulation)) / l2


def step_truck(state, v: float, steer: float, dt: float, geom: TruckGeometry = _TRUCK):
    """One explicit midpoint step of (x, y, theta1, theta2) in the world frame; VCP = drive axle."""
    x, y, th1, th2 = state
    w1 = v * math.tan(steer) / geom.wheelbase
    w2 = trailer_yaw_rate(v, w1, th1 - th2, geom.kingpin_offset, geom.trailer_wheelbase)
    th1m, th2m = th1 + 0.5 * dt * w1, th2 + 0.5 * dt * w2
    w2m = trailer_yaw_rate(v, w1, th1m - th2m, geom.kingpin_offset, geom.trailer_wheelbase)
    return (x + v * math.cos(th1m) * dt, y + v * math.sin(th1m) * dt, th1 + w1 * dt, th2 + w2m * dt)


def step_car(state, v: float, steer: float, dt: float, geom: CarGeometry = _CAR):
    """One midpoint step of (x, y, theta) in the world frame; VCP = rear axle."""
    x, y, th = state
    w = v * math.tan(steer) / geom.wheelbase
    thm = th + 0.5 * dt * w
    return (x + v * math.cos(thm) * dt, y + v * math.sin(thm) * dt, th + w * dt)


def steady_articulation(kappa: float, geom: TruckGeometry) -> float:
    """Articulation theta1 - theta2 of a truck whose drive axle runs a circle of curvature kappa."""
    if abs(kappa) < 1e-9:
        return 0.0
    r = 1.0 / abs(kappa)
    c, l2 = geom.kingpin_offset, geom.trailer_wheelbase
    # r sin(g) + c cos(g) = l2  ->  g = asin(l2 / hypot(r, c)) - atan2(c, r)
    return math.copysign(math.asin(l2 / math.hypot(r, c)) - math.atan2(c, r), kappa)


# ---- points and footprints (vectorised over frames) ----


def _fwd(yaw):
    return np.stack([np.cos(yaw), np.sin(yaw)], -1)


def kingpin_xy(ego: np.ndarray, geom: TruckGeometry) -> np.ndarray:
    return ego[..., :2] + geom.kingpin_offset * _fwd(ego[..., 2])


def trailer_axle_xy(ego: np.ndarray, trailer_yaw: np.ndarray, geom: TruckGeometry) -> np.ndarray:
    return kingpin_xy(ego, geom) - geom.trailer_wheelbase * _fwd(trailer_yaw)


def steer_axle_xy(ego: np.ndarray, wheelbase: float) -> np.ndarray:
    return ego[..., :2] + wheelbase * _fwd(ego[..., 2])


def footprint_boxes(ego: np.ndarray, trailer_yaw: np.ndarray | None, vehicle: str) -> np.ndarray:
    """(N, K, 5) boxes [cx, cy, yaw, half_length, half_width]: K = 2 (tractor, trailer) or 1 (car).

    `ego` is Drive.ego (N, >=3); `trailer_yaw` is Drive.trailer_yaw (ignored for a car).
    """
    ego = np.asarray(ego, dtype=float)
    yaw = ego[:, 2]
    if vehicle == "car":
        g = CarGeometry()
        front, rear = g.wheelbase + g.front_overhang, g.rear_overhang
        c = ego[:, :2] + 0.5 * (front - rear) * _fwd(yaw)
        half = np.broadcast_to([0.5 * (front + rear), 0.5 * g.width], (len(ego), 2))
        return np.concatenate([c, yaw[:, None], half], -1)[:, None, :]
    g = TruckGeometry()
    front, rear = g.wheelbase + g.tractor_front_overhang, g.tractor_rear_overhang
    tc = ego[:, :2] + 0.5 * (front - rear) * _fwd(yaw)
    tractor = np.concatenate(
        [tc, yaw[:, None], np.broadcast_to([0.5 * (front + rear), 0.5 * g.width], (len(ego), 2))], -1
    )
    ty = np.asarray(trailer_yaw, dtype=float)
    kp = kingpin_xy(ego, g)
    trc = kp + (g.trailer_front_overhang - 0.5 * g.trailer_length) * _fwd(ty)
    trailer = np.concatenate(
        [trc, ty[:, None], np.broadcast_to([0.5 * g.trailer_length, 0.5 * g.width], (len(ego), 2))], -1
    )
    return np.stack([tractor, trailer], 1)


def trailer_pose(ego: np.ndarray, trailer_yaw: np.ndarray) -> np.ndarray:
    """(N, 3) centre x, y and yaw of the trailer box, for drawing."""
    return footprint_boxes(ego, trailer_yaw, "truck")[:, 1, :3]


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 5) boxes -> (..., 4, 2) corners, counter-clockwise from front-left."""
    f = _fwd(boxes[..., 2])
    lft = np.stack([-f[..., 1], f[..., 0]], -1)
    hl, hw = boxes[..., 3:4], boxes[..., 4:5]
    c = boxes[..., :2]
    return np.stack(
        [c + hl * f + hw * lft, c - hl * f + hw * lft, c - hl * f - hw * lft, c + hl * f - hw * lft], -2
    )


def box_outline(boxes: np.ndarray, per_side: int = 6) -> np.ndarray:
    """(..., 5) -> (..., P, 2) points along the box outline (corners plus points on the long sides)."""
    corners = box_corners(boxes)
    u = np.linspace(0.0, 1.0, per_side)[:, None]
    left = corners[..., 0:1, :] + u * (corners[..., 1:2, :] - corners[..., 0:1, :])
    right = corners[..., 3:4, :] + u * (corners[..., 2:3, :] - corners[..., 3:4, :])
    return np.concatenate([left, right], -2)


def point_box_distance(px: np.ndarray, py: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance from points to boxes (0 inside), broadcasting points against boxes."""
    dx, dy = px - boxes[..., 0], py - boxes[..., 1]
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    lx = np.abs(dx * c + dy * s) - boxes[..., 3]
    ly = np.abs(-dx * s + dy * c) - boxes[..., 4]
    return np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))


def boxes_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Separating-axis test of oriented boxes (broadcast), each inflated by `margin`."""
    ok = np.ones(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]), dtype=bool)
    d = b[..., :2] - a[..., :2]
    for axis_yaw in (a[..., 2], a[..., 2] + np.pi / 2, b[..., 2], b[..., 2] + np.pi / 2):
        n = _fwd(axis_yaw)
        ra = _radius(a, n) + margin
        rb = _radius(b, n) + margin
        ok &= np.abs((d * n).sum(-1)) <= ra + rb
    return ok


def _radius(box, n):
    f = _fwd(box[..., 2])
    proj = np.abs((f * n).sum(-1))
    return box[..., 3] * proj + box[..., 4] * np.sqrt(np.maximum(1.0 - proj * proj, 0.0))
