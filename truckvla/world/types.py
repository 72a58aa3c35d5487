"""Plain data passed between the simulator, the cameras and the MCAP writer.

World frame: x east, y north, z up, metres; yaw counter-clockwise from +x, radians.
The road is described by a reference line (its right edge of the travelled way, lane 0's right
boundary) and a lateral offset `d` (left positive) from it. Lane `i` (0 = rightmost) has its centre
at `d = (i + 0.5) * lane_width`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The camera, family and vehicle names are the logs' vocabulary; the world re-exports them.
from truckvla.logs.topics import CAMERAS, FAMILIES, VEHICLES  # noqa: F401


@dataclass(frozen=True)
class TruckGeometry:
    """Class 8 tractor + 53 ft semitrailer. The VCP is the tractor's drive-axle (tandem) centre."""

    wheelbase: float = 6.0  # L1: steer axle to drive-axle centre
    kingpin_offset: float = 0.3  # c: kingpin ahead of the drive-axle centre
    trailer_wheelbase: float = 12.5  # L2: kingpin to trailer axle(-group) centre
    trailer_length: float = 16.15  # 53 ft box
    trailer_front_overhang: float = 1.0  # trailer front face ahead of the kingpin
    tractor_front_overhang: float = 1.5  # bumper ahead of the steer axle
    tractor_rear_overhang: float = 0.8  # frame behind the drive-axle centre
    width: float = 2.6
    tractor_height: float = 3.6
    trailer_height: float = 4.1


@dataclass(frozen=True)
class CarGeometry:
    """Mid-size passenger car. The VCP is the rear-axle centre."""

    wheelbase: float = 2.8
    front_overhang: float = 0.95
    rear_overhang: float = 1.05
    width: float = 1.85
    height: float = 1.45


@dataclass(frozen=True)
class ScenarioSpec:
    scenario_id: str  # unique within a study, e.g. "targeted-accident-0012"
    family: str  # one of FAMILIES
    vehicle: str  # one of VEHICLES: the ego vehicle type
    seed: int  # world seed: the same spec always simulates the same drive
    duration_s: float  # logged length of the drive


@dataclass(frozen=True)
class Road:
    s: np.ndarray  # (M,) arc length of the reference-line samples, metres, evenly spaced
    xy: np.ndarray  # (M, 2) reference-line points in the world frame
    heading: np.ndarray  # (M,) reference-line heading, radians
    n_lanes: int  # travel lanes in the ego direction
    lane_width: float = 3.66  # metres (US interstate standard)
    shoulder_right: float = 3.0  # paved right shoulder, metres
    shoulder_left: float = 1.2  # paved left (median) shoulder, metres
    speed_limit: float = 29.0  # posted limit, m/s

    def lane_center(self, lane: int | np.ndarray) -> np.ndarray:
        return (np.asarray(lane, dtype=float) + 0.5) * self.lane_width

    def to_world(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road coordinates (s, d) -> world (x, y, heading of the reference line at s)."""
        s = np.asarray(s, dtype=float)
        d = np.asarray(d, dtype=float)
        x0 = np.interp(s, self.s, self.xy[:, 0])
        y0 = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, np.unwrap(self.heading))
        return x0 - d * np.sin(h), y0 + d * np.cos(h), h


@dataclass(frozen=True)
class StaticObject:
    kind: str  # "cone", "barrel", "flare", "sign", "barrier", "arrow_board"
    x: float
    y: float
    yaw: float
    size: tuple[float, float, float]  # length, width, height in metres
    color: tuple[int, int, int]  # BGR, as OpenCV draws it
    flashing: bool = False  # drawn lit on alternate 0.5 s half-periods


@dataclass(frozen=True)
class Actor:
    kind: str  # "car", "truck", "emergency", "pedestrian", "stopped_car"
    poses: np.ndarray  # (N, 3) x, y, yaw per logged frame (same clock as Drive.t)
    size: tuple[float, float, float]  # length, width, height in metres
    color: tuple[int, int, int]  # BGR
    flashing: bool = False  # emergency light bar


@dataclass(frozen=True)
class Drive:
    """One simulated scenario, sampled at the log rate (10 Hz)."""

    spec: ScenarioSpec
    road: Road
    t: np.ndarray  # (N,) seconds from the start of the log
    ego: np.ndarray  # (N, 4) vehicle control point (tractor / car rear-axle centre): x, y, yaw, speed
    trailer_yaw: np.ndarray  # (N,) semitrailer yaw, NaN for a car
    statics: tuple[StaticObject, ...]
    actors: tuple[Actor, ...]
    info: dict = field(default_factory=dict)  # scenario details written to the MCAP metadata (str values)
