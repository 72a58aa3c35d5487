"""ROS 2 bags as users record them, written by `rosbags` (an independent rosbag2 writer) in the layout of
`ros2 bag record` (tests/ros2_bags.py), through the ingest stage: one test per class of issue 34.

Each test asserts the outcome against the drive's truth: the right windows (poses within 1 cm of the
true trajectory, the exact frame bytes), or a rejection or warning naming the log, the topic or TF link
and the measured fault. Most bags share one ingest run (`bags`); the drives are short and the frames
tiny, so the whole module stays fast.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
import zstandard
from foreign_logs import (
    CAMERAS,
    ROS2_CAMERAS,
    ROS2_TF_TOPICS,
    START_NS,
    Drive,
    _ros_stamp,
    compose,
    frames,
    ros2_messages,
    write_ros2,
)
from mcap.reader import make_reader
from ros2_bags import write_bag
from test_ingest_foreign import OFFSETS, check_windows, corpus_dirs, run_ingest

from truckvla.config import PoseSpec
from truckvla.logs.errors import LogError
from truckvla.logs.mcap_reader import Checks, read_log
from truckvla.logs.topics import TopicMap
from truckvla.logs.windows import window_poses

REPO = Path(__file__).resolve().parents[1]
TF = TopicMap(cameras=ROS2_CAMERAS, pose=PoseSpec(**ROS2_TF_TOPICS["pose"]), scene=None)
T0S_20S = [1.5 + k for k in range(13)]  # a 20 s drive's windows (history 1.5 s, future 6.4 s)


def scenario(scenario_id: str, family: str = "general") -> dict[str, str]:
    """The scenario as ROS 2 users can record it: metadata.yaml custom_data (`--custom-data`)."""
    return {"scenario_id": scenario_id, "family": family, "vehicle": "truck"}


def seconds(ns: int) -> float:
    return (ns - START_NS) / 1e9


def is_vehicle_tf(m) -> bool:
    return m[1] == "/tf" and m[3]["transforms"][0]["child_frame_id"] == "base_link"


def shift_stamps(m, ds: float):
    """The message with its header stamp(s) moved by ds seconds, its log_time kept (a clock fault)."""
    lt, topic, kind, msg = m
    def moved(header):
        ns = header["stamp"]["sec"] * 1_000_000_000 + header["stamp"]["nanosec"] + int(round(ds * 1e9))
        return {**header, "stamp": _ros_stamp(ns)}
    if kind == "tf2_msgs/msg/TFMessage":
        msg = {"transforms": [{**tf, "header": moved(tf["header"])} for tf in msg["transforms"]]}
    else:
        msg = {**msg, "header": moved(msg["header"])}
    return lt, topic, kind, msg


def wobble(t: float) -> tuple[float, float, float]:
    """A map -> odom that drifts and wobbles (a localiser's corrections), published at 10 Hz."""
    return (3.0 + 0.05 * t + math.sin(2 * math.pi * t / 4), -2.0 + 0.8 * math.cos(2 * math.pi * t / 5),
            0.3 + 0.02 * math.sin(2 * math.pi * t / 6))


def grade(t: float) -> tuple[float, float, float]:
    """z, pitch, roll of a 6 % climb at the Arc's 15 m/s (horizontal), on a road banked 0.03 rad."""
    return 0.06 * 15.0 * t, -math.atan(0.06), 0.03


DRIVES = {  # bag name -> drive
    "upper_gap": Drive(duration_s=20.0, seed=101),
    "second_publisher": Drive(duration_s=20.0, seed=102),
    "pose_clock_step": Drive(duration_s=20.0, seed=103),
    "camera_clock_step": Drive(duration_s=20.0, seed=104),
    "camera_clock_ahead": Drive(seed=105),
    "split_drive": Drive(duration_s=20.0, camera_offset_s=0.037, seed=106),
    "message_compressed": Drive(seed=107),
    "sqlite_bag": Drive(seed=108),
    "loose.mcap.zstd": Drive(seed=109),
    "format_field": Drive(seed=110),
    "grade": Drive(seed=111),
    "flat": Drive(seed=111),
    "chunk_codec": Drive(seed=112),
}


def build_bags(logs: Path) -> dict[str, object]:
    """Every bag of the shared run; returns what the tests need to know about them."""
    d = DRIVES
    # a gap in the upper link: 1 s of a wobbling map -> odom (10 Hz) missing, 15.0 .. 16.0 s
    msgs = [m for m in ros2_messages(d["upper_gap"], drift=wobble, drift_hz=10.0)
            if not (m[1] == "/tf" and m[3]["transforms"][0]["child_frame_id"] == "odom"
                    and 15.0 <= seconds(m[0]) < 16.0)]
    write_bag(logs / "targeted/upper_gap", msgs, custom_data=scenario("bag-upper-gap"))

    # another vehicle under the same frame names, 3.8 m behind, 8 .. 10 s, 25 ms out of phase
    msgs = ros2_messages(d["second_publisher"])
    other = []
    for lt, topic, kind, msg in msgs:
        if is_vehicle_tf((lt, topic, kind, msg)) and 8.0 <= seconds(lt) < 10.0:
            tf = msg["transforms"][0]
            q = tf["transform"]["rotation"]
            yaw = 2 * math.atan2(q["z"], q["w"])
            p = tf["transform"]["translation"]
            x, y, _ = compose((p["x"], p["y"], yaw), (-3.8, 0.0, 0.0))
            moved = {**tf, "transform": {"translation": {"x": x, "y": y, "z": 0.0}, "rotation": q}}
            other.append(shift_stamps((lt + 25_000_000, topic, kind, {"transforms": [moved]}), 0.025))
    write_bag(logs / "targeted/second_publisher", msgs + other, custom_data=scenario("bag-second-pub"))

    # clock faults: the pose's header stamps step back 0.75 s for 1 s (10 .. 11 s); the same in one
    # camera; one camera whose stamps run 0.5 s ahead of log_time throughout
    msgs = [shift_stamps(m, -0.75) if is_vehicle_tf(m) and 10.0 <= seconds(m[0]) - 0.002 < 11.0 else m
            for m in ros2_messages(d["pose_clock_step"])]
    write_bag(logs / "general/pose_clock_step", msgs, custom_data=scenario("bag-pose-clock"))
    front = ROS2_CAMERAS["front_wide"]
    msgs = [shift_stamps(m, -0.75) if m[1] == front and 10.0 <= seconds(m[0]) - 0.12 < 11.0 else m
            for m in ros2_messages(d["camera_clock_step"])]
    write_bag(logs / "general/camera_clock_step", msgs, custom_data=scenario("bag-camera-clock"))
    tele = ROS2_CAMERAS["front_tele"]
    msgs = [shift_stamps(m, 0.5) if m[1] == tele else m for m in ros2_messages(d["camera_clock_ahead"])]
    write_bag(logs / "general/camera_clock_ahead", msgs, custom_data=scenario("bag-camera-ahead"))

    # a split (--max-bag-duration), file-compressed bag; its scenario from the sidecar, by the bag's name
    parts = write_bag(logs / "car/split_drive", ros2_messages(d["split_drive"]), split_s=(6.0, 13.0),
                      compression="file")
    (logs / "car/scenarios.csv").write_text(
        "file,scenario_id,family,vehicle\nsplit_drive,bag-split,general,car\n"
    )

    # bags that used to be skipped or misread: message compression, sqlite3 storage (two parts), a loose
    # *.mcap.zstd; files that are not logs beside them
    write_bag(logs / "test/message_compressed", ros2_messages(d["message_compressed"]), compression="message",
              custom_data=scenario("bag-message-zstd", "accident"))
    write_bag(logs / "test/sqlite_bag", ros2_messages(d["sqlite_bag"]), storage="sqlite3", split_s=(6.0,),
              custom_data=scenario("bag-sqlite", "accident"))
    plain = logs / "loose.mcap"
    write_ros2(plain, d["loose.mcap.zstd"], metadata=scenario("bag-loose-zstd", "accident"))
    (logs / "test/loose.mcap.zstd").write_bytes(zstandard.ZstdCompressor().compress(plain.read_bytes()))
    plain.unlink()
    (logs / "test/notes.txt").write_text("drive notes\n")
    (logs / "test/old_drive.bag").write_bytes(b"#ROSBAG V2.0\n")
    (logs / "car/split_drive/split_drive_9.mcap").write_bytes(parts[0].read_bytes())  # not in metadata.yaml

    # wrong or misleading messages: front_wide frames that are PNG while their format field says jpeg; a
    # chunk compression the reader does not know
    png = frames(d["format_field"].n, 99, png=True)["front_wide"]
    msgs = [(lt, t, k, {**m, "data": png[round(seconds(m["header"]["stamp"]["sec"] * 10**9
                                                      + m["header"]["stamp"]["nanosec"]) * 10)]})
            if t == front else (lt, t, k, m) for lt, t, k, m in ros2_messages(d["format_field"])]
    write_bag(logs / "general/format_field", msgs, custom_data=scenario("bag-format"))
    d["format_field"].images["front_wide"] = png
    (part,) = write_bag(logs / "general/chunk_codec", ros2_messages(d["chunk_codec"]), chunk_zstd=True,
                        custom_data=scenario("bag-codec"))
    part.write_bytes(part.read_bytes().replace(b"\x04\x00\x00\x00zstd", b"\x04\x00\x00\x00zstx"))

    # 3-D: a 6 % grade on a banked road, and its flat twin (the same horizontal drive)
    write_bag(logs / "targeted/grade", ros2_messages(d["grade"], lift=grade),
              custom_data=scenario("bag-grade"))
    write_bag(logs / "targeted/flat", ros2_messages(d["flat"]), custom_data=scenario("bag-flat"))
    return {"parts": parts}


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("ros2-bags")
    logs = corpus_dirs(root)
    info = build_bags(logs)
    run = run_ingest(root, ROS2_TF_TOPICS, scenario_table=str(logs / "car/scenarios.csv"))
    return run, info


def window_reasons(run, name: str) -> dict[float, str]:
    return {float(r["window"].split("@")[1]): r["reason"] for r in run.rejections(name) if r["window"]}


def accepted(run, name: str) -> list[float]:
    return sorted(w["t0"] for w in run.rows(name))


# -- a gap in an upper TF link ------------------------------------------------------------------------


def test_a_gap_in_an_upper_tf_link_rejects_the_windows_across_it(bags):
    run, _ = bags
    drive = DRIVES["upper_gap"]
    reasons = window_reasons(run, "upper_gap")
    # the windows whose 1.5 s + 6.4 s span crosses 14.9 .. 16.0 s are rejected, naming the link and the gap
    assert sorted(reasons) == [t for t in T0S_20S if t + 6.4 > 14.9]
    assert all(r.startswith("/tf: map->odom has a 1.10 s gap (max_gap_s 0.25; the link is published every "
                            "0.10 s") for r in reasons.values()), reasons
    check_windows(run, "upper_gap", drive, n=None)
    assert accepted(run, "upper_gap") == [t for t in T0S_20S if t + 6.4 <= 14.9]
    # interpolated over, the last of them would be 0.44 m wrong (the issue measured up to 1.7 m)
    log = read_log(run.root / "logs/targeted/upper_gap", TF)
    t0 = max(reasons)
    got = window_poses(log, t0, run_window())
    truth = drive.arc.at(t0 + OFFSETS)
    o = truth[15]
    c, s = np.cos(o[2]), np.sin(o[2])
    want = np.stack([c * (truth[:, 0] - o[0]) + s * (truth[:, 1] - o[1]),
                     -s * (truth[:, 0] - o[0]) + c * (truth[:, 1] - o[1])], axis=1)
    assert np.abs(got[:, :2] - want).max() > 0.4


def run_window():
    from truckvla.config import load_params

    return load_params(REPO / "params.yaml").ingest.window


# -- a second publisher of the vehicle's link ----------------------------------------------------------


def test_a_second_publisher_of_a_link_is_rejected_naming_the_link_and_the_jump(bags):
    run, _ = bags
    reasons = window_reasons(run, "second_publisher")
    assert accepted(run, "second_publisher") == [1.5, 12.5, 13.5]  # the windows clear of 8 .. 10 s
    assert sorted(reasons) == [t for t in T0S_20S if t not in (1.5, 12.5, 13.5)]
    for reason in reasons.values():  # 3.8 m behind, 25 ms (0.4 m) apart in time: 4.2 m off the path
        jump = re.match(r"/tf: odom->base_link: \d+ pose\(s\) jump up to (\d+\.\d+) m off the path", reason)
        assert jump and 3.8 < float(jump[1]) < 4.3 and "two publishers of odom->base_link" in reason, reason
    check_windows(run, "second_publisher", DRIVES["second_publisher"], n=None)


# -- clock faults ---------------------------------------------------------------------------------------


def test_clock_faults_are_rejected_where_they_are_and_reported_per_topic(bags, tmp_path):
    run, _ = bags
    # the pose's stamps step back 0.75 s for 1 s: the windows needing 9.25 .. 10.95 s are rejected
    reasons = window_reasons(run, "pose_clock_step")
    assert accepted(run, "pose_clock_step") == [1.5, 2.5, 12.5, 13.5]
    assert set(reasons) == set(T0S_20S) - {1.5, 2.5, 12.5, 13.5}
    for reason in reasons.values():
        assert reason.startswith("/tf: odom->base_link: header stamps step back 0.75 s against log_time for "
                                 "20 message(s)"), reason
    check_windows(run, "pose_clock_step", DRIVES["pose_clock_step"], n=None)
    # the same in one camera: the windows that would take those frames (from 0.75 s in the future) are
    # rejected, the others get the right frames
    front = ROS2_CAMERAS["front_wide"]
    reasons = window_reasons(run, "camera_clock_step")
    assert sorted(reasons) == [9.5, 10.5]
    assert all(r.startswith(f"{front}: header stamps step back 0.75 s against log_time for 10 message(s)")
               for r in reasons.values())
    check_windows(run, "camera_clock_step", DRIVES["camera_clock_step"], n=None)
    assert len(run.rows("camera_clock_step")) == 11
    # one camera 0.5 s ahead of the others: a warning naming the topic and the offset; refused under strict
    tele = ROS2_CAMERAS["front_tele"]
    (warning,) = run.warnings("camera_clock_ahead")
    assert f"camera_clock_ahead: {tele}: header stamps run 0.50 s ahead of the log's other topics" in warning
    bag = run.root / "logs/general/camera_clock_ahead"
    with pytest.raises(LogError, match=f"{tele}: header stamps run 0.50 s ahead .*ingest.strict refuses"):
        read_log(bag, TF, checks=Checks(strict=True))


# -- a split bag ----------------------------------------------------------------------------------------


def test_a_split_compressed_bag_is_one_log_with_the_windows_across_its_splits(bags):
    run, info = bags
    assert [p.name for p in info["parts"]] == [f"split_drive_{k}.mcap.zstd" for k in range(3)]
    rows = check_windows(run, "split_drive", DRIVES["split_drive"], n=13)  # 13 windows, 8 cross a split
    assert {(w["scenario_id"], w["family"], w["vehicle"], w["source_file"]) for w in rows} == {
        ("bag-split", "general", "car", "split_drive")
    }
    (warning,) = run.warnings("split_drive")  # the file that metadata.yaml does not list
    assert "split_drive_9.mcap: a log file in the bag directory that metadata.yaml does not list" in warning


# -- nothing skipped without a word --------------------------------------------------------------------


def test_compressed_sqlite_and_loose_bags_are_read_and_other_files_named(bags):
    run, _ = bags
    for name in ("message_compressed", "sqlite_bag", "loose.mcap.zstd"):
        check_windows(run, name, DRIVES[name])
        assert not run.warnings(name), run.warnings(name)
    skipped = {Path(s["path"]).name: s["reason"] for s in run.report["skipped"]}
    assert skipped["notes.txt"].startswith("not a log: ingest reads *.mcap, *.mcap.zstd and *.db3 files and "
                                           "rosbag2 bag directories")
    assert skipped["old_drive.bag"].startswith("a ROS 1 bag: convert it")
    assert skipped["scenarios.csv"] == "the scenario table (ingest.scenario_table), not a log"
    assert run.report["files_skipped"] == len(skipped) == 3
    assert run.report["files_read"] == len(DRIVES)


# -- messages that say what happened ----------------------------------------------------------------------


def test_misleading_inputs_get_messages_that_say_what_happened(bags, tmp_path):
    run, _ = bags
    reason = run.file_reason("chunk_codec")
    assert reason == (
        f"{run.root}/logs/general/chunk_codec: <file>: part chunk_codec_0.mcap: chunks compressed with "
        "'zstx', which the MCAP reader does not decompress (it reads zstd, lz4 or uncompressed chunks); "
        "re-compress the file with `mcap compress --compression zstd` (mcap CLI) or re-export it"
    )
    front = ROS2_CAMERAS["front_wide"]
    (warning,) = run.warnings("format_field")
    assert f"format_field: {front}: 120 of 120 frames are PNG by their bytes while their format field says " \
           "'jpeg': read as png" in warning
    check_windows(run, "format_field", DRIVES["format_field"])
    # ingest.sources naming one log file (or one bag directory) reads it
    logs = corpus_dirs(tmp_path)
    one = logs / "test/one.mcap"
    write_ros2(one, Drive(seed=120), metadata=scenario("one-file", "accident"))
    write_bag(logs / "general/one_bag", ros2_messages(Drive(seed=121)), custom_data=scenario("one-bag"))
    write_ros2(logs / "car/c.mcap", Drive(seed=122), metadata=scenario("one-car"))
    write_ros2(logs / "targeted/t.mcap", Drive(seed=123), metadata=scenario("one-targeted"))
    sources = {"car": str(logs / "car"), "targeted": str(logs / "targeted"),
               "general": str(logs / "general/one_bag"), "test": str(one)}
    single = run_ingest(tmp_path, ROS2_TF_TOPICS, sources=sources)
    assert len(single.rows("one.mcap")) == len(single.rows("one_bag")) == 5
    assert single.report["files_rejected"] == 0


# -- a damaged first chunk ------------------------------------------------------------------------------


def test_a_damaged_first_chunk_keeps_the_logs_time_origin(tmp_path):
    logs = corpus_dirs(tmp_path)
    drive = Drive(duration_s=20.0, seed=130, frame_size=(64, 48))  # frames big enough for ~1 MiB chunks
    msgs = ros2_messages(drive)
    write_bag(logs / "targeted/twin", msgs, chunk_zstd=True, custom_data=scenario("bag-twin"))
    (part,) = write_bag(logs / "general/damaged", msgs, chunk_zstd=True, custom_data=scenario("bag-damaged"))
    with open(part, "rb") as f:
        first = min(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.message_start_time)
    data = bytearray(part.read_bytes())
    data[first.chunk_start_offset + 100 : first.chunk_start_offset + 400] = bytes(300)
    part.write_bytes(bytes(data))
    run = run_ingest(tmp_path, ROS2_TF_TOPICS)
    lost = seconds(first.message_end_time)
    assert lost > 2.0  # the first chunk held the first seconds of every topic
    warnings = run.warnings("damaged")
    assert any("camera frames were lost with a damaged chunk: the time origin is the first frame the chunk "
               "index records" in w for w in warnings), warnings
    twin = {w["window_id"].split("@")[1]: w for w in run.rows("twin")}
    got = run.rows("damaged")
    assert got and {w["window_id"].split("@")[1] for w in got} <= set(twin)
    for w in got:  # the same t0 means the same instant: the same poses and frames as the intact twin
        assert w["t0"] - 1.5 > lost
        other = twin[w["window_id"].split("@")[1]]
        for key in ("history", "future"):
            assert np.abs(np.subtract(w[key], other[key])).max() < 0.01, w["window_id"]
        assert [run.images[i] for i in w["image_ids"]] == [run.images[i] for i in other["image_ids"]]
    assert len(got) == sum(1 for t in T0S_20S if t - 1.5 > lost)


# -- 3-D poses ------------------------------------------------------------------------------------------


def test_a_6_percent_grade_gives_its_flat_twins_planar_windows_and_the_right_z(bags):
    run, _ = bags
    graded, flat = run.rows("grade"), run.rows("flat")
    assert len(graded) == len(flat) == 5
    for g, f in zip(graded, flat, strict=True):
        assert g["t0"] == f["t0"]
        for key in ("history", "future"):
            assert np.abs(np.subtract(g[key], f[key])).max() < 1e-6
        assert g["pose_3d"] and not f["pose_3d"]
        assert not np.any(f["history_3d"]) and not np.any(f["future_3d"])
        third = np.concatenate([np.reshape(g["history_3d"], (-1, 3)), np.reshape(g["future_3d"], (-1, 3))])
        np.testing.assert_allclose(third[:, 0], 0.9 * OFFSETS, atol=1e-4)  # z: 6 % of 15 m/s, from t0
        np.testing.assert_allclose(third[:, 1], 0.03, atol=1e-6)  # roll
        np.testing.assert_allclose(third[:, 2], -math.atan(0.06), atol=1e-6)  # pitch: nose up
    check_windows(run, "grade", DRIVES["grade"])
    a, b = (read_log(run.root / "logs/targeted" / n, TF) for n in ("grade", "flat"))
    assert np.abs(a.pose - b.pose).max() < 1e-9 and a.has_3d and not b.has_3d


# -- preview --------------------------------------------------------------------------------------------


def test_preview_reads_a_bag_by_the_active_params_topic_map(bags):
    run, _ = bags
    out = run.root / "split.png"
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "preview", str(run.root / "logs/car/split_drive"),
         "-o", str(out), "--params", str(run.root / "params.yaml")],
        capture_output=True, text=True, cwd=REPO,
    )
    assert done.returncode == 0 and out.is_file(), done.stderr
    raw = yaml.safe_load((run.root / "params.yaml").read_text())
    assert raw["ingest"]["topics"]["cameras"] == ROS2_CAMERAS and CAMERAS


# -- the direct CDR readers -----------------------------------------------------------------------------


def test_the_direct_cdr_readers_read_what_the_generic_decoder_reads():
    from foreign_logs import MSGDEFS, _tf
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory
    from ros2_bags import TYPESTORE, to_ros

    from truckvla.logs.messages import CDR_READERS, image_of, transforms_of

    factory = DecoderFactory()
    tfs = {"transforms": [_tf(START_NS + 7, "map", "odom", 1.5, -2.25, 0.3, z=4.0),
                          _tf(START_NS + 9, "", "base_link_with_a_longer_name", -7.0, 8.0, -3.0)]}
    cases = [
        ("tf2_msgs/msg/TFMessage", tfs),
        ("tf2_msgs/msg/TFMessage", {"transforms": []}),
        ("sensor_msgs/msg/CompressedImage",
         {"header": {"stamp": _ros_stamp(START_NS + 3), "frame_id": "cam"}, "format": "jpeg",
          "data": b"\xff\xd8"}),
        ("sensor_msgs/msg/CompressedImage",
         {"header": {"stamp": _ros_stamp(START_NS), "frame_id": ""}, "format": "png", "data": b""}),
    ]
    for k, (kind, msg) in enumerate(cases):
        data = bytes(TYPESTORE.serialize_cdr(to_ros(kind, msg), kind))
        schema = Schema(id=k + 1, name=kind, encoding="ros2msg", data=MSGDEFS[kind].encode())
        generic = factory.decoder_for("cdr", schema)(data)
        direct = CDR_READERS[kind](data)
        if kind.startswith("tf2"):
            assert direct == transforms_of(generic, kind)
        else:
            assert direct == image_of(generic, kind)
