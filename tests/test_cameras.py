"""The four-camera renderer on hand-made drives (the simulator is not needed)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from truckvla.world.cameras import (
    NEAR,
    CameraRig,
    DriveRenderer,
    clip_near,
    render_drive_jpeg,
    render_frame,
)
from truckvla.world.types import CAMERAS, Actor, Drive, Road, ScenarioSpec, StaticObject

CONE = (0, 110, 255)


# -- fixture helper ------------------------------------------------------------------------------


def straight_road(length: float = 1500.0, n_lanes: int = 3, curvature: float = 0.0) -> Road:
    s = np.arange(0.0, length + 1e-9, 2.0)
    h = curvature * s
    x = np.concatenate([[0.0], np.cumsum(np.cos(h[:-1]) * 2.0)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(h[:-1]) * 2.0)])
    return Road(s=s, xy=np.stack([x, y], -1), heading=h, n_lanes=n_lanes)


def cone(
    road: Road,
    s: float,
    d: float,
    kind: str = "cone",
    size=(0.36, 0.36, 0.71),
    color=CONE,
    flashing: bool = False,
) -> StaticObject:
    x, y, h = road.to_world(s, d)
    return StaticObject(kind, float(x), float(y), float(h), size, color, flashing)


def actor_along(
    road: Road, kind: str, s0: float, d: float, v: float, t: np.ndarray, size, color, flashing: bool = False
) -> Actor:
    x, y, h = road.to_world(s0 + v * t, np.full(len(t), d))
    return Actor(kind, np.stack([x, y, h], -1), size, color, flashing)


def make_drive(
    vehicle: str = "truck",
    *,
    n: int = 20,
    v: float = 25.0,
    s0: float = 200.0,
    lane: int = 1,
    statics=None,
    actors=None,
    road: Road | None = None,
    articulation: float = 0.0,
) -> Drive:
    """A hand-made drive: ego in `lane` at speed v on a 3-lane road; by default a few cones, a car
    in the left lane and a flashing emergency vehicle on the right shoulder."""
    road = road or straight_road()
    t = np.arange(n) * 0.1
    x, y, h = road.to_world(s0 + v * t, np.full(n, road.lane_center(lane)))
    ego = np.stack([x, y, h, np.full(n, v)], -1)
    trailer_yaw = h - articulation if vehicle == "truck" else np.full(n, np.nan)
    if statics is None:
        statics = [cone(road, s0 + 40 + 15 * k, 0.5 + 0.4 * k) for k in range(5)]
    if actors is None:
        actors = [
            actor_along(
                road, "car", s0 + 30, road.lane_center(2), v - 2, t, (4.6, 1.85, 1.45), (150, 60, 30)
            ),
            actor_along(road, "emergency", s0 + 90, -1.6, 0.0, t, (5.5, 2.0, 2.2), (240, 240, 240), True),
        ]
    spec = ScenarioSpec(f"test-{vehicle}-0001", "accident", vehicle, 11, n * 0.1)
    return Drive(spec, road, t, ego, trailer_yaw, tuple(statics), tuple(actors), {"lanes": "3"})


def changed(a: np.ndarray, b: np.ndarray, tol: int = 12) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).max(-1) > tol


# -- rig -----------------------------------------------------------------------------------------


def test_rigs_follow_the_vehicle_geometry():
    truck, car = CameraRig.for_vehicle("truck"), CameraRig.for_vehicle("car")
    assert truck.names == CAMERAS == car.names
    for rig, height in ((truck, 2.7), (car, 1.5)):
        assert all(abs(c.z - height) < 0.3 for c in rig.cameras)
        assert [c.hfov_deg for c in rig.cameras] == [120.0, 120.0, 120.0, 30.0]
        assert rig["cross_left"].yaw_deg > 90 and rig["cross_right"].yaw_deg < -90
        assert rig["cross_left"].y == -rig["cross_right"].y > 0
    assert truck["front_wide"].x > 4.0 > car["front_wide"].x  # cab vs windscreen, ahead of the VCP
    assert truck["front_tele"].fx == pytest.approx(64 / math.tan(math.radians(15)))
    with pytest.raises(ValueError, match="unknown vehicle"):
        CameraRig.for_vehicle("bicycle")


def test_rotation_is_a_proper_camera_frame():
    spec = CameraRig.for_vehicle("truck")["cross_left"]
    r = spec.rotation
    assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    assert r[1, 2] < 0  # camera y (down) points down in the vehicle frame


# -- output format, determinism ------------------------------------------------------------------


def test_shape_dtype_and_configurable_resolution():
    d = make_drive()
    for w, h in ((128, 96), (160, 120)):
        frames = render_frame(d, 3, CameraRig.for_vehicle("truck", width=w, height=h))
        assert set(frames) == set(CAMERAS)
        for img in frames.values():
            assert img.shape == (h, w, 3) and img.dtype == np.uint8 and img.flags.c_contiguous


def test_rendering_is_deterministic():
    d = make_drive(n=6)
    rig = CameraRig.for_vehicle("truck")
    a = DriveRenderer(d, rig).frame(4)
    b = DriveRenderer(make_drive(n=6), rig).frame(4)
    for cam in CAMERAS:
        assert np.array_equal(a[cam], b[cam])
    ja, jb = render_drive_jpeg(d, rig), render_drive_jpeg(make_drive(n=6), rig)
    assert ja == jb


def test_render_drive_jpeg_gives_every_frame_as_a_jpeg():
    d = make_drive(n=5)
    out = render_drive_jpeg(d, CameraRig.for_vehicle("truck", jpeg_quality=85))
    assert set(out) == set(CAMERAS)
    for frames in out.values():
        assert len(frames) == 5
        for jpg in frames:
            assert jpg[:2] == b"\xff\xd8" and 500 < len(jpg) < 20_000
            img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (96, 128, 3)


def test_scene_looks_like_a_road():
    img = render_frame(make_drive(statics=[], actors=[]), 0)["front_wide"].astype(int)
    top, bottom = img[5], img[-5]
    assert (top[:, 0] > top[:, 2]).all()  # sky: blue dominates (BGR)
    mid = bottom[40:88]
    assert (np.abs(mid - mid.mean(-1, keepdims=True)) < 20).all()  # asphalt ahead: grey
    assert (mid.mean(-1) < 140).mean() > 0.7
    assert (img[60:, :, :].min(-1) > 200).sum() > 20  # white lane markings


# -- content -------------------------------------------------------------------------------------


def _project_vehicle_point(spec, p_vehicle):
    c = spec.rotation @ (np.asarray(p_vehicle, float) - [spec.x, spec.y, spec.z])
    return spec.fx * c[0] / c[2] + spec.cx, spec.fy * c[1] / c[2] + spec.cy


def test_a_cone_ahead_appears_where_projected_in_front_wide():
    road = straight_road()
    s0, lane = 200.0, 1
    empty = make_drive(n=1, s0=s0, lane=lane, statics=[], actors=[], road=road)
    dx, dy = 15.0, 1.2  # ahead of the VCP, to its left
    obj = cone(road, s0 + dx, road.lane_center(lane) + dy, size=(0.5, 0.5, 0.9))
    with_cone = make_drive(n=1, s0=s0, lane=lane, statics=[obj], actors=[], road=road)
    rig = CameraRig.for_vehicle("truck")
    a, b = render_frame(empty, 0, rig), render_frame(with_cone, 0, rig)
    mask = changed(a["front_wide"], b["front_wide"])
    assert mask.sum() >= 4
    ys, xs = np.nonzero(mask)
    u, v = _project_vehicle_point(rig["front_wide"], (dx, dy, 0.45))
    assert xs.min() - 2 <= u <= xs.max() + 2 and ys.min() - 2 <= v <= ys.max() + 2
    assert u < 64  # left of the image centre, as the cone is left of the camera
    assert b["front_wide"][ys, xs, 2].mean() > b["front_wide"][ys, xs, 0].mean() + 60  # orange: red >> blue
    for cam in ("cross_left", "cross_right"):  # 70-190 deg: a cone 15 m straight ahead is out of view
        assert np.array_equal(a[cam], b[cam])


def test_front_tele_magnifies():
    road = straight_road()
    empty = make_drive(n=1, statics=[], actors=[], road=road)
    t = np.zeros(1)
    car = actor_along(
        road, "car", 200.0 + 45.0, road.lane_center(1), 0.0, t, (4.6, 1.85, 1.45), (40, 40, 160)
    )
    with_car = make_drive(n=1, statics=[], actors=[car], road=road)
    a, b = render_frame(empty, 0), render_frame(with_car, 0)
    wide = changed(a["front_wide"], b["front_wide"]).sum()
    tele = changed(a["front_tele"], b["front_tele"]).sum()
    assert wide >= 4
    assert tele > 10 * wide


def test_own_trailer_appears_in_the_side_views_of_a_truck_only():
    truck = make_drive("truck", n=1, statics=[], actors=[], articulation=0.1)
    no_trailer = dataclasses.replace(truck, trailer_yaw=np.full(1, np.nan))
    a, b = render_frame(truck, 0), render_frame(no_trailer, 0)
    for cam in ("cross_left", "cross_right"):
        assert changed(a[cam], b[cam]).mean() > 0.03, cam
    for cam in ("front_wide", "front_tele"):
        assert np.array_equal(a[cam], b[cam])
    # Left turn articulation: the trailer swings to the inside (left) and fills more of cross_left.
    assert (
        changed(a["cross_left"], b["cross_left"]).mean() > changed(a["cross_right"], b["cross_right"]).mean()
    )

    car = make_drive("car", n=1, statics=[], actors=[])
    assert np.isnan(car.trailer_yaw).all()
    c = render_frame(car, 0)
    # The car rig would see a trailer there if one were attached; with NaN trailer yaw none is drawn.
    attached = render_frame(dataclasses.replace(car, trailer_yaw=car.ego[:, 2].copy()), 0)
    assert changed(c["cross_left"], attached["cross_left"]).mean() > 0.01
    empty_again = render_frame(dataclasses.replace(car, trailer_yaw=np.full(1, np.nan)), 0)
    assert all(np.array_equal(c[cam], empty_again[cam]) for cam in CAMERAS)


def test_flashing_lights_alternate_every_half_period():
    road = straight_road()
    n = 12  # t = 0 .. 1.1 s, ego parked so only the lights change
    t = np.arange(n) * 0.1

    def drive(flashing: bool) -> Drive:
        ev = actor_along(
            road,
            "emergency",
            200.0 + 25.0,
            road.lane_center(1),
            0.0,
            t,
            (5.5, 2.0, 2.2),
            (240, 240, 240),
            flashing,
        )
        board = cone(
            road, 200.0 + 40.0, road.lane_center(0), "arrow_board", (0.3, 2.4, 3.2), (0, 200, 255), flashing
        )
        return make_drive(n=n, v=0.0, statics=[board], actors=[ev], road=road)

    r = DriveRenderer(drive(True), CameraRig.for_vehicle("truck"))
    a, b, a2 = (
        r.frame(2)["front_wide"],
        r.frame(7)["front_wide"],
        r.frame(11)["front_wide"],
    )  # 0.2 s, 0.7 s, 1.1 s
    assert changed(a, b).sum() >= 3
    assert np.array_equal(a, a2)  # same half-period phase one period later
    steady = DriveRenderer(drive(False), CameraRig.for_vehicle("truck"))
    assert np.array_equal(steady.frame(2)["front_wide"], steady.frame(7)["front_wide"])


def test_objects_behind_or_straddling_the_near_plane():
    road = straight_road()
    rig = CameraRig.for_vehicle("truck")
    fw = rig["front_wide"]
    s0, lane = 200.0, 1
    yc = road.lane_center(lane)
    cam_s = s0 + fw.x
    t = np.zeros(1)
    empty = make_drive(n=1, s0=s0, statics=[], actors=[], road=road)
    behind = [
        cone(road, cam_s - 3.0, yc),
        cone(road, cam_s - 0.1, yc + 0.5),
        cone(road, cam_s, yc),
        cone(road, s0 - 30.0, yc + 3.0),
    ]
    d_behind = make_drive(n=1, s0=s0, statics=behind, actors=[], road=road)
    a, b = render_frame(empty, 0, rig), render_frame(d_behind, 0, rig)
    assert np.array_equal(a["front_wide"], b["front_wide"])
    assert np.array_equal(a["front_tele"], b["front_tele"])
    # A long truck in the left lane from 10 m behind to 10 m ahead of the camera: it straddles the
    # near plane of front_wide and must show on the left only (no wrap-around to the right).
    side = actor_along(road, "truck", cam_s, yc + road.lane_width, 0.0, t, (20.0, 2.6, 4.0), (200, 200, 200))
    # And a box through the camera itself.
    through = actor_along(road, "car", cam_s, yc, 0.0, t, (6.0, 3.0, 3.2), (40, 40, 160))
    for actors in ([side], [through], [side, through]):
        d = make_drive(n=1, s0=s0, statics=[], actors=actors, road=road)
        frames = render_frame(d, 0, rig)
        for img in frames.values():
            assert img.shape == (96, 128, 3)
        if actors == [side]:
            ys, xs = np.nonzero(changed(a["front_wide"], frames["front_wide"]))
            assert len(xs) > 100 and xs.max() < 64


def test_curvature_is_followed():
    straight = render_frame(make_drive(statics=[], actors=[]), 0)["front_tele"]
    curved_road = straight_road(curvature=1 / 400.0)
    curved = render_frame(make_drive(statics=[], actors=[], road=curved_road), 0)["front_tele"]
    assert changed(straight, curved).mean() > 0.02

    def road_centroid_col(img):  # asphalt pixels in the upper road rows (far away)
        rows = img[44:56].astype(int)
        asphalt = np.abs(rows - 84).max(-1) < 10
        return np.nonzero(asphalt)[1].mean()

    assert road_centroid_col(curved) < road_centroid_col(straight) - 5  # a left curve: the road bends left


# -- near-plane clipping -------------------------------------------------------------------------


def _reference_clip(poly, near):
    out = []
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            t = (near - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out)


def _area_xz(poly):
    x, z = poly[:, 0], poly[:, 2]
    return 0.5 * abs(np.dot(x, np.roll(z, -1)) - np.dot(z, np.roll(x, -1)))


def test_clip_near_matches_sutherland_hodgman():
    rng = np.random.default_rng(0)
    polys = []
    for _ in range(300):  # random convex quads in a plane y = const (so the area is easy to check)
        ang = np.sort(rng.uniform(0, 2 * np.pi, 4))
        r = rng.uniform(0.5, 3.0)
        cx, cz = rng.uniform(-2, 2), rng.uniform(-2.0, 3.0)
        polys.append(np.stack([cx + r * np.cos(ang), np.full(4, 1.3), cz + r * np.sin(ang)], -1))
    polys = np.array(polys)
    out, kept = clip_near(polys, NEAR)
    assert out.shape[0] == kept.sum() and out.shape[1:] == (8, 3)
    assert (out[..., 2] >= NEAR - 1e-9).all()
    j = 0
    for poly, k in zip(polys, kept, strict=True):
        ref = _reference_clip(poly, NEAR)
        assert k == (len(ref) >= 3)
        if k:
            assert _area_xz(out[j]) == pytest.approx(_area_xz(ref), abs=1e-9)
            j += 1
    inside = polys.copy()
    inside[..., 2] += 10.0
    same, kept = clip_near(inside, NEAR)
    assert kept.all() and np.array_equal(same, inside)
