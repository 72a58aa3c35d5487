"""Tractor-semitrailer and car kinematics, capability limits and footprints."""

import math

import numpy as np
import pytest

from truckvla.world.types import TruckGeometry
from truckvla.world.vehicles import (
    CAR_LIMITS,
    TRUCK_LIMITS,
    box_corners,
    boxes_overlap,
    footprint_boxes,
    max_accel,
    point_box_distance,
    steady_articulation,
    steer_axle_xy,
    step_car,
    step_truck,
    trailer_axle_xy,
)

G = TruckGeometry()


def _drive_circle(front_radius: float, v: float = 5.0, dt: float = 0.01, distance: float = 250.0):
    """Constant steer so that the steer axle runs a circle of `front_radius`; returns the final
    (x, y, theta1, theta2) and the circle's centre."""
    r1 = math.sqrt(front_radius**2 - G.wheelbase**2)  # drive-axle (VCP) radius
    steer = math.atan(G.wheelbase / r1)
    state = (0.0, 0.0, 0.0, 0.0)  # trailer starts straight: it must settle onto the circle
    for _ in range(int(distance / (v * dt))):
        state = step_truck(state, v, steer, dt, G)
    return np.array(state), np.array([0.0, r1])  # left turn: centre to the left of the start


@pytest.mark.parametrize("radius", [50.0, 300.0])
def test_steady_state_off_tracking_matches_formula(radius):
    """Off-tracking here is the radius of the tractor's steer-axle (front) path minus the radius of
    the trailer-axle path in a steady constant-radius turn (SAE J695). With R the steer-axle radius,
    the kinematic answer is R - sqrt(R^2 - (L1^2 + L2^2 - c^2)) (kingpin c ahead of the drive axle).
    Measured from the drive axle instead, it is R1 - sqrt(R1^2 + c^2 - L2^2)."""
    state, centre = _drive_circle(radius, distance=max(250.0, 2.0 * radius))
    ego = state[None, :3]
    r_front = np.linalg.norm(steer_axle_xy(ego, G.wheelbase)[0] - centre)
    r_drive = np.linalg.norm(state[:2] - centre)
    r_trailer = np.linalg.norm(trailer_axle_xy(ego, state[None, 3], G)[0] - centre)
    expected = radius - math.sqrt(radius**2 - (G.wheelbase**2 + G.trailer_wheelbase**2 - G.kingpin_offset**2))
    assert r_front == pytest.approx(radius, rel=1e-3)
    assert r_front - r_trailer == pytest.approx(expected, rel=0.10)
    r1 = math.sqrt(radius**2 - G.wheelbase**2)
    drive_expected = r1 - math.sqrt(r1**2 + G.kingpin_offset**2 - G.trailer_wheelbase**2)
    assert r_drive - r_trailer == pytest.approx(drive_expected, rel=0.10)
    # and the settled articulation is the closed-form steady state
    assert state[2] - state[3] == pytest.approx(steady_articulation(1.0 / r1, G), abs=2e-3)


def test_trailer_settles_behind_tractor_on_straight():
    state = (0.0, 0.0, 0.0, 0.25)  # trailer yawed 0.25 rad off the tractor
    gammas = []
    for _ in range(1500):  # 150 m at 10 m/s
        state = step_truck(state, 10.0, 0.0, 0.01, G)
        gammas.append(abs(state[2] - state[3]))
    assert gammas[-1] < 1e-3
    assert all(b <= a + 1e-12 for a, b in zip(gammas, gammas[1:], strict=False))  # monotone decay
    # the decay length is ~L2: after one trailer wheelbase of travel, ~1/e of the offset is left
    assert gammas[int(G.trailer_wheelbase / 0.1)] == pytest.approx(0.25 * math.exp(-1.0), rel=0.15)


def test_car_bicycle_turns_on_its_circle():
    wheelbase, radius = 2.8, 40.0
    state = (0.0, 0.0, 0.0)
    for _ in range(2000):
        state = step_car(state, 8.0, math.atan(wheelbase / radius), 0.01)
    assert math.hypot(state[0], state[1] - radius) == pytest.approx(radius, rel=1e-3)


def test_truck_has_little_spare_acceleration_at_speed():
    mass = 30_000.0
    high = max_accel(TRUCK_LIMITS, 27.0, mass)
    low = max_accel(TRUCK_LIMITS, 10.0, mass)
    assert 0.1 <= high <= 0.5
    assert low > 2 * high  # power-limited: more at low speed
    assert max_accel(TRUCK_LIMITS, TRUCK_LIMITS.v_max, mass) == 0.0
    assert max_accel(CAR_LIMITS, 27.0, 1_700.0) >= 1.0
    assert TRUCK_LIMITS.b_comf < CAR_LIMITS.b_comf and TRUCK_LIMITS.b_hard < CAR_LIMITS.b_hard
    assert TRUCK_LIMITS.a_lat_max < CAR_LIMITS.a_lat_max


def test_footprints_cover_tractor_and_trailer():
    ego = np.array([[10.0, 5.0, 0.3, 20.0]])
    boxes = footprint_boxes(ego, np.array([0.1]), "truck")
    assert boxes.shape == (1, 2, 5)
    tractor, trailer = boxes[0]
    assert 2 * tractor[3] == pytest.approx(G.wheelbase + G.tractor_front_overhang + G.tractor_rear_overhang)
    assert 2 * trailer[3] == pytest.approx(G.trailer_length)
    assert trailer[2] == pytest.approx(0.1)
    # the trailer's front face sits trailer_front_overhang ahead of the kingpin
    kingpin = ego[0, :2] + G.kingpin_offset * np.array([math.cos(0.3), math.sin(0.3)])
    front_mid = box_corners(boxes[0, 1])[[0, 3]].mean(0)
    assert np.linalg.norm(front_mid - kingpin) == pytest.approx(G.trailer_front_overhang)
    car = footprint_boxes(ego, np.array([np.nan]), "car")
    assert car.shape == (1, 1, 5)


def test_box_geometry_helpers():
    box = np.array([0.0, 0.0, 0.0, 2.0, 1.0])
    assert point_box_distance(np.array(3.0), np.array(0.0), box) == pytest.approx(1.0)
    assert point_box_distance(np.array(0.5), np.array(0.5), box) == 0.0
    assert point_box_distance(np.array(5.0), np.array(5.0), box) == pytest.approx(5.0)
    other = np.array([3.5, 0.0, math.pi / 2, 1.0, 1.0])
    assert not boxes_overlap(box, other)
    assert boxes_overlap(box, other, margin=0.3)
    crossing = np.array([0.0, 0.0, math.pi / 2, 3.0, 0.2])  # a plus sign: no corner inside the other
    assert boxes_overlap(box, crossing)
