"""The ingest stage on logs other tools wrote (tests/foreign_logs.py: the mcap writers used directly).

Good logs of each pose convention must give windows whose poses match the known trajectory within 1 cm
and whose frames are the right ones (by their bytes). Each bad-input class is one file among good ones
in a run: its report entry says exactly what is wrong, and the good files of the run are ingested whole.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import subprocess
import sys
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from foreign_logs import CAMERAS, ROS2_CAMERAS, ROS2_TF_TOPICS, START_NS, Drive, write_foxglove, write_ros2
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import stages.ingest
from stages.lib.common import StageError
from truckvla.config import ParamsError, params_from_dict
from truckvla.logs.mcap_reader import read_log
from truckvla.logs.scenarios import ScenarioTable
from truckvla.logs.topics import POSE_KINDS, PoseSpec, TopicMap

REPO = Path(__file__).resolve().parents[1]
CORPORA = ("car", "targeted", "general", "test")
HISTORY = 16
OFFSETS = np.arange(-(HISTORY - 1), 64 + 1) * 0.1
FRAME_OFFSETS = (-0.3, -0.2, -0.1, 0.0)
WINDOWS_12S = 5  # a 12 s log: t0 = 1.5, 2.5, ..., 5.5 (history 1.5 s before, future 6.4 s after)


def meta(scenario_id: str, family: str = "general", vehicle: str = "truck") -> dict:
    return {"scenario_id": scenario_id, "family": family, "vehicle": vehicle}


@dataclass
class Run:
    root: Path
    report: dict
    windows: list[dict]
    images: dict[str, bytes]

    def rows(self, name: str) -> list[dict]:
        return [w for w in self.windows if Path(w["source_file"]).name == name]

    def rejections(self, name: str) -> list[dict]:
        return [r for r in self.report["rejections"] if Path(r["file"]).name == name]

    def file_reason(self, name: str) -> str:
        (r,) = [r for r in self.rejections(name) if r["window"] is None]
        return r["reason"]

    def warnings(self, name: str) -> list[str]:
        return [w for w in self.report["warnings"] if w.startswith(str(self.root / "logs")) and name in w]


def run_ingest(root: Path, topics: dict, **ingest) -> Run:
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["profile"] = "smoke"
    raw["ingest"]["sources"] = {c: str(root / "logs" / c) for c in CORPORA}
    raw["ingest"]["topics"].update(topics)
    raw["ingest"].update({"workers": 1, **ingest})
    (root / "params.yaml").write_text(yaml.safe_dump(raw))
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(io.StringIO()):
        mp.chdir(root)
        stages.ingest.main()
    out = root / "data/windows"
    images = {}
    for store in (out / "images").glob("*.parquet"):
        t = pq.read_table(store)
        images.update(zip(t.column("image_id").to_pylist(), t.column("jpeg").to_pylist(), strict=True))
    return Run(
        root,
        json.loads((out / "ingest_report.json").read_text()),
        pq.read_table(out / "windows.parquet").to_pylist(),
        images,
    )


def corpus_dirs(root: Path) -> Path:
    for c in CORPORA:
        (root / "logs" / c).mkdir(parents=True, exist_ok=True)
    return root / "logs"


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def check_windows(run: Run, name: str, drive: Drive, n: int | None = WINDOWS_12S) -> list[dict]:
    """Every window of `name` against the truth: poses within 1 cm (yaw 1 mrad), the exact frame bytes."""
    rows = run.rows(name)
    if n is not None:
        assert len(rows) == n and not run.rejections(name), run.rejections(name)
    base = (drive.camera_start_ns - START_NS) / 1e9
    for w in rows:
        truth = drive.arc.at(base + w["t0"] + OFFSETS)
        o = truth[HISTORY - 1]
        c, s = np.cos(o[2]), np.sin(o[2])
        dx, dy = truth[:, 0] - o[0], truth[:, 1] - o[1]
        want = np.stack([c * dx + s * dy, -s * dx + c * dy, truth[:, 2] - o[2]], axis=1)
        got = np.concatenate([np.reshape(w["history"], (-1, 3)), np.reshape(w["future"], (-1, 3))])
        assert np.abs(got[:, :2] - want[:, :2]).max() < 0.01, (name, w["window_id"])
        assert np.abs(_wrap(got[:, 2] - want[:, 2])).max() < 1e-3, (name, w["window_id"])
        frames = [
            drive.images[cam][int(round((w["t0"] + off) / 0.1))] for cam in CAMERAS for off in FRAME_OFFSETS
        ]
        assert [run.images[i] for i in w["image_ids"]] == frames, (name, w["window_id"])
    return rows


# -- run A: ROS 2 with TF, and one file of each bad-input class -------------------------------------

GOOD_A = {"a_tf.mcap": 1, "g_unknown.mcap": 7, "i_sidecar.mcap": 9, "j_tf.mcap": 10}  # file -> drive seed


def damage_chunk(path: Path, after_s: float) -> tuple[int, int]:
    """Zero part of the first chunk logged after `after_s`; returns its log_time range."""
    with open(path, "rb") as f:
        index = next(
            c
            for c in sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.message_start_time)
            if c.message_start_time >= START_NS + after_s * 1e9
        )
    data = bytearray(path.read_bytes())
    at = index.chunk_start_offset + 100
    data[at : at + 300] = bytes(300)
    path.write_bytes(bytes(data))
    return index.message_start_time, index.message_end_time


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    root = tmp_path_factory.mktemp("ros2-tf")
    logs = corpus_dirs(root)
    drives = {name: Drive(camera_offset_s=0.037, seed=seed) for name, seed in GOOD_A.items()}
    write_ros2(logs / "targeted/a_tf.mcap", drives["a_tf.mcap"], metadata=meta("ros-tf-1", "construction"))
    (logs / "targeted/b_dangling.mcap").symlink_to(root / "nowhere" / "drive.mcap")
    write_ros2(
        logs / "targeted/c_no_vehicle.mcap",
        Drive(seed=3),
        metadata=meta("ros-nochain"),
        tf_frames=("map", "odom", "base_footprint"),
    )
    write_ros2(logs / "targeted/d_duplicate.mcap", Drive(seed=4), metadata=meta("ros-tf-1", "construction"))
    write_ros2(logs / "general/e_short.mcap", Drive(duration_s=6.0, seed=5), metadata=meta("ros-short"))
    drives["f_damaged.mcap"] = Drive(duration_s=20.0, camera_offset_s=0.037, seed=6)
    write_ros2(
        logs / "general/f_damaged.mcap",
        drives["f_damaged.mcap"],
        metadata=meta("ros-damaged"),
        chunk_size=24 << 10,
    )
    lost = damage_chunk(logs / "general/f_damaged.mcap", after_s=2.0)
    write_ros2(
        logs / "general/g_unknown.mcap",
        drives["g_unknown.mcap"],
        metadata=meta("ros-unknown", family="roadworks", vehicle="tractor"),
    )
    write_ros2(
        logs / "general/h_repeat.mcap", Drive(seed=8), metadata=meta("ros-repeat"), repeat_stamp_at=100
    )
    write_ros2(logs / "car/i_sidecar.mcap", drives["i_sidecar.mcap"])  # no metadata record: the sidecar row
    write_ros2(logs / "test/j_tf.mcap", drives["j_tf.mcap"], metadata=meta("ros-test-1", "accident"))
    write_ros2(logs / "test/k_wrong_corpus.mcap", Drive(seed=11))
    with open(logs / "car/scenarios.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerows(
            [
                ("file", "scenario_id", "family", "vehicle", "corpus"),
                ("i_sidecar.mcap", "ros-car-sidecar", "general", "car", "car"),
                ("k_wrong_corpus.mcap", "", "accident", "truck", "targeted"),
            ]
        )
    run = run_ingest(root, ROS2_TF_TOPICS, scenario_table=str(logs / "car/scenarios.csv"))
    return run, drives, lost


def good_files_whole(run: Run, drives: dict) -> None:
    for name in GOOD_A:
        check_windows(run, name, drives[name])


def test_ros2_cameras_and_tf_chain_give_the_true_poses_and_frames(run_a):
    run, drives, _ = run_a
    good_files_whole(run, drives)
    (row, *_) = run.rows("a_tf.mcap")
    assert (
        row["scenario_id"] == "ros-tf-1" and row["family"] == "construction" and row["corpus"] == "targeted"
    )
    assert run.report["image_formats"] == {"jpeg": 5}  # the four good files and the damaged one


def test_a_dangling_symlink_is_one_rejected_file(run_a):
    run, drives, _ = run_a
    reason = run.file_reason("b_dangling.mcap")
    assert reason == (
        f"{run.root}/logs/targeted/b_dangling.mcap: <file>: dangling symlink (it points to "
        f"'{run.root}/nowhere/drive.mcap', which does not exist); fix or remove the link in the "
        "log directory"
    )
    good_files_whole(run, drives)


def test_a_tf_tree_without_the_vehicle_frame_is_rejected_naming_the_frames(run_a):
    run, drives, _ = run_a
    reason = run.file_reason("c_no_vehicle.mcap")
    assert reason.startswith(
        f"{run.root}/logs/targeted/c_no_vehicle.mcap: /tf: no transform chain from 'map' to "
        "'base_link': no transform has the child frame 'base_link' (transforms found: "
        "base_footprint->cross_left_optical, base_footprint->cross_right_optical, "
    )
    assert "map->odom, odom->base_footprint" in reason and "ingest.topics.pose.world_frame" in reason
    good_files_whole(run, drives)


def test_a_duplicate_scenario_id_keeps_the_first_file_and_names_both(run_a):
    run, drives, _ = run_a
    first, later = (str(run.root / "logs/targeted" / n) for n in ("a_tf.mcap", "d_duplicate.mcap"))
    assert run.file_reason("d_duplicate.mcap") == (
        f"{later}: metadata:scenario_id: scenario_id 'ros-tf-1' is already taken by {first} (the first file "
        "in "
        "sorted order wins); give each drive its own scenario_id"
    )
    assert not run.rows("d_duplicate.mcap") and not any(
        i.startswith("ros-tf-1/") and i not in {j for w in run.rows("a_tf.mcap") for j in w["image_ids"]}
        for i in run.images
    )
    good_files_whole(run, drives)


def test_a_log_too_short_for_a_window_is_reported(run_a):
    run, drives, _ = run_a
    assert run.file_reason("e_short.mcap") == (
        f"{run.root}/logs/general/e_short.mcap: too short for a window: the poses span 6.00 s and one window "
        "needs "
        "7.9 s (16 history + 64 future poses at 0.1 s); record longer drives or shorten "
        "ingest.window.history/future"
    )
    good_files_whole(run, drives)


def test_a_damaged_chunk_loses_only_its_time_range(run_a):
    run, drives, (start, end) = run_a
    (warning,) = run.warnings("f_damaged.mcap")
    assert "damaged chunk skipped" in warning and f"(log_time {start} .. {end} ns) are lost" in warning
    drive = drives["f_damaged.mcap"]
    accepted = check_windows(run, "f_damaged.mcap", drive, n=None)
    rejected = [r for r in run.rejections("f_damaged.mcap") if r["window"]]
    assert len(accepted) + len(rejected) == 13  # a 20 s log: t0 = 1.5 .. 13.5
    lost_end = (end - drive.camera_start_ns) / 1e9
    assert {w["t0"] for w in accepted} >= {t for t in np.arange(1.5, 14.0) if t - 1.5 > lost_end + 0.2}
    assert rejected and all("gap" in r["reason"] or "no frame" in r["reason"] for r in rejected)
    good_files_whole(run, drives)


def test_unknown_family_and_vehicle_are_warned_and_kept(run_a):
    run, drives, _ = run_a
    warnings = run.warnings("g_unknown.mcap")
    assert any(
        "metadata:scenario.family: unknown family 'roadworks' (the study knows construction, accident, "
        "general)" in w
        for w in warnings
    )
    assert any("metadata:scenario.vehicle: unknown vehicle 'tractor'" in w for w in warnings)
    assert {w["family"] for w in run.rows("g_unknown.mcap")} == {"roadworks"}
    good_files_whole(run, drives)


def test_repeated_header_stamps_name_a_time_source_the_config_accepts(run_a):
    run, drives, _ = run_a
    reason = run.file_reason("h_repeat.mcap")
    assert reason.startswith(
        f"{run.root}/logs/general/h_repeat.mcap: /tf: odom->base_link: two different poses stamped "
    )
    assert "set ingest.topics.pose.time_source to 'log_time'" in reason
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["ingest"]["topics"]["pose"]["time_source"] = "log_time"
    assert params_from_dict(raw).ingest.topics.pose.time_source == "log_time"
    good_files_whole(run, drives)


def test_the_sidecar_gives_the_scenario_and_its_corpus_hint_is_enforced(run_a):
    run, drives, _ = run_a
    rows = run.rows("i_sidecar.mcap")
    assert {(w["scenario_id"], w["family"], w["vehicle"], w["corpus"]) for w in rows} == {
        ("ros-car-sidecar", "general", "car", "car")
    }
    assert run.file_reason("k_wrong_corpus.mcap") == (
        f"{run.root}/logs/test/k_wrong_corpus.mcap: metadata:corpus: {run.root}/logs/car/scenarios.csv "
        "puts it in corpus 'targeted', but it is read as corpus 'test': move the file to "
        "ingest.sources.targeted or fix its row"
    )
    good_files_whole(run, drives)
    assert run.report["files_read"] == 11 and run.report["files_rejected"] == 6


def test_reading_a_real_log_does_not_import_the_world(run_a):
    run, _, _ = run_a
    code = (
        "import sys; import stages.ingest as s; from stages.lib.common import params; "
        "import truckvla.logs.mcap_reader, truckvla.logs.windows, truckvla.logs.scenarios; "
        "found, _, _ = s.ingest_file(('logs/targeted/a_tf.mcap', 'targeted', params().ingest)); "
        "assert len(found.rows) == 5, found.rejections; "
        "print(sorted(m for m in sys.modules if m.startswith('truckvla.world')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=run.root,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr


# -- runs B-D: foxglove with jittered log_time, ROS 2 odometry (PNG), foxglove FrameTransforms ------


def test_jittered_log_time_with_exact_header_stamps(tmp_path):
    logs = corpus_dirs(tmp_path)
    drive = Drive(seed=21)
    write_foxglove(logs / "targeted/jitter.mcap", drive, metadata=meta("fox-jitter"), log_jitter_s=0.15)
    write_foxglove(
        logs / "targeted/self_frame.mcap", Drive(seed=22), metadata=meta("fox-self"), frame_id="base_link"
    )
    with open(logs / "targeted/jitter.mcap", "rb") as f:  # the receive order really differs from the stamps
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        stamps = [
            m.decoded_message.timestamp.ToNanoseconds() for m in reader.iter_decoded_messages("/ego/pose")
        ]
    assert any(b < a for a, b in zip(stamps, stamps[1:], strict=False))
    run = run_ingest(tmp_path, {"pose": {"topic": "/ego/pose", "kind": "pose", "world_frame": "world"}})
    check_windows(run, "jitter.mcap", drive)
    assert run.file_reason("self_frame.mcap").startswith(
        f"{logs}/targeted/self_frame.mcap: /ego/pose: foxglove.PoseInFrame frame_id is the vehicle frame "
        "'base_link' itself: that is the vehicle relative to itself, not its pose in the world"
    )


def test_ros2_cameras_and_odometry_in_png(tmp_path):
    logs = corpus_dirs(tmp_path)
    drive = Drive(camera_offset_s=-0.021, seed=31, png=True)
    write_ros2(logs / "general/odom.mcap", drive, "odometry", metadata=meta("ros-odom"), world="odom")
    write_ros2(
        logs / "general/wrong_child.mcap",
        Drive(seed=32),
        "odometry",
        metadata=meta("ros-odom-2"),
        world="odom",
        vehicle="imu_link",
    )
    run = run_ingest(
        tmp_path,
        {"cameras": ROS2_CAMERAS, "pose": {"topic": "/odom", "kind": "odometry", "world_frame": "odom"}},
    )
    check_windows(run, "odom.mcap", drive)
    assert run.report["image_formats"] == {"png": 1}
    assert "expected the pose of 'base_link' in 'odom', found odom->imu_link" in run.file_reason(
        "wrong_child.mcap"
    )


def test_foxglove_frame_transforms_use_only_the_vehicle_frame(tmp_path):
    logs = corpus_dirs(tmp_path)
    drive = Drive(camera_offset_s=0.05, seed=41)
    write_foxglove(logs / "car/transforms.mcap", drive, "transforms", metadata=meta("fox-tf", vehicle="car"))
    run = run_ingest(tmp_path, {"pose": {"topic": "/tf", "kind": "transform", "world_frame": "world"}})
    check_windows(run, "transforms.mcap", drive)


def test_ros2_pose_stamped(tmp_path):
    drive = Drive(seed=51)
    write_ros2(tmp_path / "p.mcap", drive, "pose", metadata=meta("ros-pose"))
    tm = TopicMap(cameras=ROS2_CAMERAS, pose=PoseSpec(topic="/localization/pose", world_frame="map"))
    log = read_log(tmp_path / "p.mcap", tm)
    truth = drive.arc.at(log.pose_t + (drive.camera_start_ns - START_NS) / 1e9)
    assert len(log.pose_t) == 241 and np.abs(log.pose[:, :2] - truth[:, :2]).max() < 1e-6
    assert np.abs(_wrap(log.pose[:, 2] - truth[:, 2])).max() < 1e-9
    assert log.camera_jpeg["front_tele"] == drive.images["front_tele"]


# -- configuration ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        (
            "kind",
            "tf",
            "ingest.topics.pose.kind: expected one of ['pose', 'odometry', 'transform'], got 'tf'",
        ),
        ("time_source", "receive", "ingest.topics.pose.time_source: expected one of ['header', 'log_time']"),
        ("vehicle_frame", "world", "ingest.topics.pose.vehicle_frame: must differ from world_frame"),
        ("child_frame", "x", "ingest.topics.pose.child_frame: unknown key"),
        ("static_topic", "/tf_static", "ingest.topics.pose.static_topic: only transform poses have static"),
    ],
)
def test_the_pose_spec_is_validated_naming_the_key(key, value, message):
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["ingest"]["topics"]["pose"][key] = value
    with pytest.raises(ParamsError, match=message.replace("[", r"\[").replace("]", r"\]")):
        params_from_dict(raw)


def test_every_pose_kind_has_its_schemas():
    assert set(POSE_KINDS) == set(typing.get_args(typing.get_type_hints(PoseSpec)["kind"]))


def test_a_bad_scenario_table_stops_the_stage_naming_the_row(tmp_path):
    logs = corpus_dirs(tmp_path)
    (logs / "car/scenarios.csv").write_text("file,family,vehicle\na.mcap,general,truck\nb.mcap,,truck\n")
    with pytest.raises(ValueError, match=r"scenarios.csv: row 3: family is empty"):
        ScenarioTable.load(logs / "car/scenarios.csv")
    outside = tmp_path / "scenarios.csv"
    outside.write_text("file,family,vehicle\na.mcap,general,truck\n")
    with pytest.raises(StageError, match="outside every ingest.sources directory"):
        run_ingest(tmp_path, {}, scenario_table=str(outside))
