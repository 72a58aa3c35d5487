"""Cutting prediction windows from a decoded log: grid, frames, interpolation, rejections."""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from truckvla.config import WindowConfig
from truckvla.logs.windows import interpolate_poses, make_windows, window_times
from truckvla.world.types import CAMERAS

SPEC = WindowConfig(rate_hz=1.0, history=16, future=64, frame_offsets_s=(-0.3, -0.2, -0.1, 0.0),
                    max_gap_s=0.25)
TOPICS = {c: f"/camera/{c}/compressed" for c in CAMERAS}
JPEG = cv2.imencode(".jpg", np.full((8, 8, 3), 128, np.uint8))[1].tobytes()


def fake_log(duration=12.0, speed=20.0, yaw_rate=0.05, jitter=0.0, seed=0):
    """A constant-turn drive whose pose at any time is known in closed form."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration, 0.1) + rng.uniform(-jitter, jitter, int(round(duration / 0.1)))
    yaw = yaw_rate * t
    radius = speed / yaw_rate
    pose = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), yaw], axis=1)
    cams = np.arange(0, duration, 0.1)
    return SimpleNamespace(
        path="fake.mcap",
        metadata={"scenario_id": "s1", "family": "general", "vehicle": "truck"},
        pose_t=t, pose=pose,
        camera_t={c: cams for c in CAMERAS},
        camera_jpeg={c: [JPEG] * len(cams) for c in CAMERAS},
        image_format={c: "jpeg" for c in CAMERAS},
    ), (speed, yaw_rate)


def test_window_grid_fits_history_and_future_inside_the_log():
    log, _ = fake_log(duration=12.0)
    np.testing.assert_allclose(window_times(log.pose_t, SPEC), [1.5, 2.5, 3.5, 4.5, 5.5])


def test_jittered_poses_are_interpolated_onto_the_exact_grid():
    log, (speed, yaw_rate) = fake_log(jitter=0.004)
    out = make_windows(log, SPEC, "targeted", TOPICS)
    assert len(out.rows) == 5 and not out.rejections
    row = out.rows[0]
    future = np.asarray(row["future"]).reshape(64, 3)
    history = np.asarray(row["history"]).reshape(16, 3)
    # In the t0 frame a constant turn is the same arc for every window.
    tau = np.arange(1, 65) * 0.1
    radius = speed / yaw_rate
    expected = np.stack([radius * np.sin(yaw_rate * tau), radius * (1 - np.cos(yaw_rate * tau))], axis=1)
    assert np.abs(future[:, :2] - expected).max() < 0.02  # linear interpolation error on a 400 m arc
    np.testing.assert_allclose(future[:, 2], yaw_rate * tau, atol=1e-4)
    np.testing.assert_allclose(history[-1], 0.0, atol=1e-6)
    assert history[0, 0] == pytest.approx(-speed * 1.5, rel=1e-3)


def test_windows_reference_four_frames_per_camera_at_or_before_t0():
    log, _ = fake_log()
    out = make_windows(log, SPEC, "targeted", TOPICS)
    ids = out.rows[0]["image_ids"]  # t0 = 1.5 s -> frames 12..15
    assert ids == [f"s1/{c}/{i:05d}" for c in CAMERAS for i in (12, 13, 14, 15)]
    assert set(out.images) == {i for r in out.rows for i in r["image_ids"]}


def test_interpolation_of_yaw_crosses_the_pi_wrap():
    t = np.array([0.0, 1.0])
    pose = np.array([[0, 0, np.pi - 0.1], [0, 0, -np.pi + 0.1]])
    assert interpolate_poses(t, pose, np.array([0.5]))[0, 2] == pytest.approx(np.pi)


def test_a_pose_gap_rejects_only_the_windows_that_span_it():
    log, _ = fake_log()
    keep = (log.pose_t < 9.0) | (log.pose_t > 9.5)
    log.pose_t, log.pose = log.pose_t[keep], log.pose[keep]
    out = make_windows(log, SPEC, "targeted", TOPICS)
    rejected = {r.window for r in out.rejections}
    assert rejected == {"s1@3.5", "s1@4.5", "s1@5.5"}
    for r in out.rejections:
        assert r.reason.startswith("pose topic has a 0.") and "max_gap_s 0.25" in r.reason
    assert [r["window_id"] for r in out.rows] == ["s1@1.5", "s1@2.5"]


def test_an_undecodable_jpeg_rejects_its_window_naming_the_topic():
    log, _ = fake_log()
    log.camera_jpeg["front_tele"] = list(log.camera_jpeg["front_tele"])
    log.camera_jpeg["front_tele"][24] = b"\xff\xd8 not a jpeg"
    out = make_windows(log, SPEC, "targeted", TOPICS)
    (rejection,) = out.rejections
    assert rejection.window == "s1@2.5"
    assert "/camera/front_tele/compressed: frame 24" in rejection.reason and "JPEG" in rejection.reason
    assert len(out.rows) == 4


def test_a_camera_that_stops_early_rejects_later_windows():
    log, _ = fake_log()
    log.camera_t["cross_left"] = log.camera_t["cross_left"][:30]
    out = make_windows(log, SPEC, "targeted", TOPICS)
    assert len(out.rows) == 2
    assert all(r.reason.startswith("/camera/cross_left/compressed: no frame") for r in out.rejections)
