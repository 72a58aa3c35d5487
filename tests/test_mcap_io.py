"""MCAP logs written and read by the mcap library: round trip, topic maps, and every bad input."""

from __future__ import annotations

import dataclasses
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer

from truckvla.logs.mcap_reader import LogError, RawLog, decode_jpeg, read_log
from truckvla.logs.topics import DEFAULT_TOPICS, PoseSpec, TopicMap, default_camera_topic
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import DEFAULT_START_NS, scenario_metadata, write_drive_mcap
from truckvla.world.preview import preview_image, preview_png
from truckvla.world.types import CAMERAS, Actor, Drive, Road, ScenarioSpec, StaticObject

# -- fixture helpers -----------------------------------------------------------------------------


def make_drive(vehicle: str = "truck", n: int = 160, v: float = 24.0) -> Drive:
    """A straight 3-lane road, a few cones, a car and a flashing emergency vehicle."""
    s = np.arange(0.0, 1200.0 + 1e-9, 2.0)
    road = Road(s=s, xy=np.stack([s, np.zeros_like(s)], -1), heading=np.zeros_like(s), n_lanes=3)
    t = np.arange(n) * 0.1
    x = 100.0 + v * t
    y = road.lane_center(1) + 0.3 * np.sin(0.4 * t)  # a gentle weave, so yaw is not constant
    yaw = np.arctan2(np.gradient(y, t), np.gradient(x, t))
    ego = np.stack([x, y, yaw, np.full(n, v)], -1)
    trailer_yaw = yaw * 0.8 if vehicle == "truck" else np.full(n, np.nan)
    statics = tuple(
        StaticObject("cone", 180.0 + 12 * k, 0.6 + 0.3 * k, 0.0, (0.36, 0.36, 0.71), (0, 110, 255))
        for k in range(6)
    )
    car = Actor(
        "car",
        np.stack([130.0 + 22 * t, np.full(n, road.lane_center(2)), np.zeros(n)], -1),
        (4.6, 1.85, 1.45),
        (150, 60, 30),
    )
    ev = Actor("emergency", np.tile([300.0, -1.8, 0.0], (n, 1)), (5.5, 2.0, 2.2), (240, 240, 240), True)
    spec = ScenarioSpec(f"targeted-accident-{vehicle}", "accident", vehicle, 1234, n * 0.1)
    return Drive(spec, road, t, ego, trailer_yaw, statics, (car, ev), {"move_over": "yes", "n_cones": "6"})


def tiny_images(n: int) -> dict[str, list[bytes]]:
    """Small, distinct, decodable JPEGs (fast stand-ins for rendered frames)."""
    out = {}
    for c, cam in enumerate(CAMERAS):
        frames = []
        for i in range(n):
            img = np.full((8, 8, 3), (i * 7 + c * 40) % 256, np.uint8)
            frames.append(cv2.imencode(".jpg", img)[1].tobytes())
        out[cam] = frames
    return out


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[Drive, dict[str, list[bytes]], Path]:
    """A 16 s truck scenario with real rendered frames, written once for the module."""
    drive = make_drive()
    images = render_drive_jpeg(drive, CameraRig.for_vehicle("truck"))
    path = write_drive_mcap(
        drive, images, tmp_path_factory.mktemp("logs") / "drive.mcap", rig=CameraRig.for_vehicle("truck")
    )
    return drive, images, path


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _write_poses(
    path: Path, stamps_ns, poses, *, metadata=True, topic_map: TopicMap = DEFAULT_TOPICS
) -> Path:
    """A hand-crafted log: cameras at the pose stamps, poses exactly as given (may be bad)."""
    img = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    with open(path, "wb") as f:
        w = Writer(f)
        if metadata:
            w.add_metadata("scenario", {"scenario_id": "crafted", "family": "general", "vehicle": "truck"})
        for k, (ns, (x, y, yaw)) in enumerate(zip(stamps_ns, poses, strict=True)):
            ts = Timestamp(seconds=int(ns) // 10**9, nanos=int(ns) % 10**9)
            for cam in CAMERAS:
                w.write_message(
                    topic_map.camera_topic(cam),
                    CompressedImage(
                        timestamp=Timestamp(
                            seconds=DEFAULT_START_NS // 10**9 + k // 10, nanos=(k % 10) * 10**8
                        ),
                        data=img,
                        format="jpeg",
                    ),
                    log_time=DEFAULT_START_NS + k * 10**8,
                    publish_time=DEFAULT_START_NS + k * 10**8,
                )
            q = Quaternion(z=math.sin(yaw / 2), w=math.cos(yaw / 2))
            w.write_message(
                topic_map.pose.topic,
                PoseInFrame(
                    timestamp=ts, frame_id="world", pose=Pose(position=Vector3(x=x, y=y), orientation=q)
                ),
                log_time=DEFAULT_START_NS + k * 10**8,
                publish_time=DEFAULT_START_NS + k * 10**8,
            )
        w.finish()
    return path


def _assert_log_error(excinfo, path: Path, topic: str):
    err = excinfo.value
    assert isinstance(err, ValueError)
    msg = str(err)
    assert str(path) in msg and topic in msg, msg
    assert err.path == str(path) and err.topic == topic


# -- round trip ----------------------------------------------------------------------------------


def test_round_trip_poses_images_metadata(rendered):
    drive, images, path = rendered
    log = read_log(path)
    assert isinstance(log, RawLog) and not log.truncated and log.warnings == ()
    n = len(drive.t)
    assert log.pose.shape == (n, 3) and log.pose_t.shape == (n,)
    assert np.abs(log.pose[:, :2] - drive.ego[:, :2]).max() < 1e-6
    assert np.abs(_wrap(log.pose[:, 2] - drive.ego[:, 2])).max() < 1e-6
    assert np.abs(log.pose_t - drive.t).max() < 1e-6
    assert log.t0_ns == DEFAULT_START_NS
    for cam in CAMERAS:
        assert log.camera_jpeg[cam] == images[cam]  # byte-identical
        assert len(log.camera_t[cam]) == n
        assert np.allclose(np.diff(log.camera_t[cam]), 0.1, atol=1e-6)  # 10 Hz
    assert log.metadata == scenario_metadata(drive)
    assert log.metadata["world_seed"] == "1234" and log.metadata["move_over"] == "yes"
    assert set(log.metadata) >= {"scenario_id", "family", "vehicle", "world_seed", "duration_s"}
    assert float(log.metadata["duration_s"]) == pytest.approx(16.0)
    assert set(log.records) == {"scenario", "camera_rig"}
    assert log.duration_s == pytest.approx(15.9)


def test_file_uses_zstd_chunks_and_foxglove_schemas(rendered):
    _, images, path = rendered
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        assert sum(ci.compressed_size for ci in summary.chunk_indexes) < sum(
            ci.uncompressed_size for ci in summary.chunk_indexes
        )
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        by_topic = {ch.topic: counts[cid] for cid, ch in summary.channels.items()}
        first = next(reader.iter_decoded_messages(topics=[DEFAULT_TOPICS.camera_topic("front_wide")]))
    for cam in CAMERAS:
        assert schemas[default_camera_topic(cam)] == "foxglove.CompressedImage"
        assert by_topic[default_camera_topic(cam)] == 160
    assert schemas["/ego/pose"] == "foxglove.PoseInFrame" and by_topic["/ego/pose"] == 160
    assert schemas["/scene/objects"] == "foxglove.SceneUpdate" and by_topic["/scene/objects"] == 32  # 2 Hz
    msg = first.decoded_message
    assert (
        msg.format == "jpeg" and msg.frame_id == "front_wide" and bytes(msg.data) == images["front_wide"][0]
    )
    assert first.message.log_time == first.message.publish_time == DEFAULT_START_NS
    assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == DEFAULT_START_NS


def test_scene_update_ground_truth(rendered):
    drive, _, path = rendered
    log = read_log(path)
    assert np.allclose(log.scene_t, np.arange(0, 16.0, 0.5))
    snap = log.scene_at(5.0)
    ids = set(snap.entity)
    assert {"statics", "actor/0", "actor/1", "ego"} <= ids
    assert sum(e == "statics" for e in snap.entity) == len(drive.statics)
    assert sum(e == "ego" for e in snap.entity) == 2  # tractor + trailer
    ev = snap.boxes[[e == "actor/1" for e in snap.entity]][0]
    assert np.allclose(ev, [300.0, -1.8, 0.0, 5.5, 2.0, 2.2])
    assert len(snap.lines) == 6  # shoulder edges, lane edges, 2 lane lines
    assert snap.colors.dtype == np.uint8


def test_pose_jitter_moves_only_the_stamps(tmp_path):
    drive = make_drive(n=60)
    path = write_drive_mcap(
        drive,
        tiny_images(60),
        tmp_path / "j.mcap",
        pose_jitter_s=0.003,
        rng=np.random.default_rng(5),
        write_scene=False,
    )
    log = read_log(path)
    off = log.pose_t - drive.t
    assert np.abs(off).max() <= 0.009 + 1e-9 and np.abs(off).max() > 1e-4
    assert np.all(np.diff(log.pose_t) > 0)
    assert np.abs(log.pose[:, :2] - drive.ego[:, :2]).max() < 1e-6
    assert np.allclose(log.camera_t["front_wide"], drive.t, atol=1e-9)  # cameras are not jittered
    assert len(log.scene) == 0
    again = read_log(
        write_drive_mcap(
            drive,
            tiny_images(60),
            tmp_path / "j2.mcap",
            pose_jitter_s=0.003,
            rng=np.random.default_rng(5),
            write_scene=False,
        )
    )
    assert np.array_equal(again.pose_t, log.pose_t)  # same rng, same file content


def test_custom_topic_map_round_trip(tmp_path):
    tm = TopicMap.from_dict(
        {
            "cameras": {"front_tele": "/sensors/tele/jpeg"},
            "pose": "/vehicle/vcp",
            "metadata": "drive_info",
            "scene": None,
        }
    )
    assert tm.camera_topic("front_tele") == "/sensors/tele/jpeg"
    assert tm.camera_topic("front_wide") == default_camera_topic("front_wide")
    assert hash(tm) == hash(pickle.loads(pickle.dumps(tm)))
    drive = make_drive("car", n=20)
    path = write_drive_mcap(drive, tiny_images(20), tmp_path / "c.mcap", topic_map=tm)
    log = read_log(path, tm)
    assert log.metadata["vehicle"] == "car" and len(log.pose) == 20
    with pytest.raises(LogError) as e:  # default camera names: the tele camera topic is not there
        read_log(path, dataclasses.replace(tm, cameras=DEFAULT_TOPICS.cameras))
    _assert_log_error(e, path, "/camera/front_tele/compressed")
    with pytest.raises(ValueError, match="unknown camera"):
        TopicMap(cameras={"rear": "/x", **dict(DEFAULT_TOPICS.cameras)})
    with pytest.raises(ValueError, match="unknown topic-map key"):
        TopicMap.from_dict({"pose_topic": "/x"})
    assert TopicMap(cameras=DEFAULT_TOPICS.camera_topics) == DEFAULT_TOPICS


def test_writer_is_atomic_and_validates(tmp_path):
    drive = make_drive(n=10)
    images = tiny_images(10)
    images["front_tele"] = images["front_tele"][:9]
    target = tmp_path / "x.mcap"
    with pytest.raises(ValueError, match="front_tele"):
        write_drive_mcap(drive, images, target)
    assert list(tmp_path.iterdir()) == []
    write_drive_mcap(drive, tiny_images(10), target)
    assert [p.name for p in tmp_path.iterdir()] == ["x.mcap"]  # no temporary file left behind


def test_preview_png_from_log_and_drive(rendered, tmp_path):
    drive, _, path = rendered
    out = preview_png(path, tmp_path / "p.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 300 and img.shape[1] >= 4 * 256
    from_drive = preview_image(drive, t=8.0)
    assert from_drive.shape == img.shape
    assert from_drive.std() > 20  # not a blank canvas


# -- bad inputs ----------------------------------------------------------------------------------


def test_zero_byte_file(tmp_path):
    p = tmp_path / "empty.mcap"
    p.write_bytes(b"")
    with pytest.raises(LogError, match="empty file") as e:
        read_log(p)
    _assert_log_error(e, p, "<file>")


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / "image.mcap"
    p.write_bytes(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    with pytest.raises(LogError, match="not an MCAP file") as e:
        read_log(p)
    _assert_log_error(e, p, "<file>")
    with pytest.raises(LogError, match="file not found"):
        read_log(tmp_path / "missing.mcap")


def test_truncated_file_is_salvaged_when_usable(rendered, tmp_path):
    drive, images, path = rendered
    data = path.read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: int(len(data) * 0.7)])
    log = read_log(p)
    assert log.truncated and "truncated" in log.warnings[0]
    n = len(log.pose_t)
    assert 10 < n < len(drive.t)
    assert np.abs(log.pose[:, :2] - drive.ego[:n, :2]).max() < 1e-6  # what is kept is intact
    for cam in CAMERAS:
        m = len(log.camera_jpeg[cam])
        assert m > 10 and log.camera_jpeg[cam] == images[cam][:m]
    assert log.metadata == scenario_metadata(drive)  # metadata is written first
    with pytest.raises(LogError, match="truncated") as e:
        read_log(p, allow_truncated=False)
    _assert_log_error(e, p, "<file>")


def test_truncated_file_without_usable_messages(rendered, tmp_path):
    _, _, path = rendered
    data = path.read_bytes()
    p = tmp_path / "stub.mcap"
    p.write_bytes(data[:2000])  # header, schemas, metadata, no complete chunk
    with pytest.raises(LogError, match="truncated") as e:
        read_log(p)
    err = e.value
    assert str(p) in str(err) and err.topic.startswith("/camera/") and err.topic in str(err)
    assert "mcap recover" in str(err)


def test_corrupt_chunk_is_treated_like_truncation(rendered, tmp_path):
    _, _, path = rendered
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        last = make_reader(f).get_summary().chunk_indexes[-1]
    start = last.chunk_start_offset + 200
    data[start : start + 400] = bytes(400)  # zero out part of the last chunk's compressed data
    p = tmp_path / "corrupt.mcap"
    p.write_bytes(bytes(data))
    log = read_log(p)
    assert log.truncated and 0 < len(log.pose_t) < 160


@pytest.mark.parametrize("camera", ["front_wide", "cross_right"])
def test_missing_camera_topic(tmp_path, camera):
    tm = TopicMap.from_dict({"cameras": {camera: "/somewhere/else"}})
    p = write_drive_mcap(make_drive(n=10), tiny_images(10), tmp_path / "m.mcap", topic_map=tm)
    with pytest.raises(LogError, match=f"camera '{camera}'") as e:
        read_log(p)
    _assert_log_error(e, p, default_camera_topic(camera))
    assert f"ingest.topics.cameras.{camera}" in str(e.value)
    assert "/somewhere/else" in str(e.value)  # lists the topics that are there


def test_missing_pose_topic(tmp_path):
    tm = TopicMap.from_dict({"pose": "/localization/pose"})
    p = write_drive_mcap(make_drive(n=10), tiny_images(10), tmp_path / "m.mcap", topic_map=tm)
    with pytest.raises(LogError, match="pose topic not found") as e:
        read_log(p)
    _assert_log_error(e, p, "/ego/pose")
    assert "ingest.topics.pose" in str(e.value)


def test_missing_scenario_metadata(tmp_path):
    tm = TopicMap.from_dict({"metadata": "drive"})
    p = write_drive_mcap(make_drive(n=10), tiny_images(10), tmp_path / "m.mcap", topic_map=tm)
    with pytest.raises(LogError, match="no 'scenario' metadata record") as e:
        read_log(p)
    _assert_log_error(e, p, "metadata:scenario")
    assert "drive" in str(e.value)  # names the records that are there


def test_non_monotonic_pose_timestamps(tmp_path):
    stamps = DEFAULT_START_NS + np.arange(20) * 10**8
    stamps[7] = stamps[5]
    poses = [(float(k), 0.0, 0.0) for k in range(20)]
    p = _write_poses(tmp_path / "m.mcap", stamps, poses)
    with pytest.raises(LogError, match=f"two different poses stamped {stamps[5]} ns") as e:
        read_log(p)
    _assert_log_error(e, p, "/ego/pose")
    # The same file read by log_time (monotonic) is fine.
    log = read_log(p, TopicMap(pose=PoseSpec(time_source="log_time")))
    assert np.allclose(np.diff(log.pose_t), 0.1)


def test_nan_in_pose(tmp_path):
    stamps = DEFAULT_START_NS + np.arange(20) * 10**8
    poses = [(float(k), 0.0, 0.1) for k in range(20)]
    poses[4] = (float("nan"), 0.0, 0.1)
    p = _write_poses(tmp_path / "m.mcap", stamps, poses)
    with pytest.raises(LogError, match="NaN") as e:
        read_log(p)
    _assert_log_error(e, p, "/ego/pose.pose")
    good = read_log(_write_poses(tmp_path / "ok.mcap", stamps, [(float(k), 0.0, 0.1) for k in range(20)]))
    assert np.allclose(good.pose[:, 2], 0.1)


def test_log_error_is_a_picklable_value_error(tmp_path):
    err = LogError(tmp_path / "a.mcap", "/ego/pose", "bad")
    back = pickle.loads(pickle.dumps(err))
    assert isinstance(back, ValueError) and str(back) == str(err) and back.topic == "/ego/pose"


def test_decode_jpeg(tmp_path):
    jpg = cv2.imencode(".jpg", np.full((6, 9, 3), 128, np.uint8))[1].tobytes()
    assert decode_jpeg(jpg).shape == (6, 9, 3)
    with pytest.raises(LogError, match="not a decodable") as e:
        decode_jpeg(b"\xff\xd8garbage", path=tmp_path / "a.mcap", topic="/camera/front_wide/compressed")
    assert str(tmp_path / "a.mcap") in str(e.value) and "/camera/front_wide/compressed" in str(e.value)
    with pytest.raises(LogError):
        decode_jpeg(b"")
