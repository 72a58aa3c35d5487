"""The ingest stage end to end on real MCAP logs, good and bad: every bad file or window is rejected
with a reason naming the file and topic, the rest is ingested, and the report counts it all."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from truckvla.logs.topics import TopicMap
from truckvla.world.cameras import CameraRig, render_drive_jpeg
from truckvla.world.mcap_writer import write_drive_mcap
from truckvla.world.scenarios import scenario_specs
from truckvla.world.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
CORPORA = {"car": "car", "targeted": "truck", "general": "truck", "test": "truck"}


def write_log(spec, path, topic_map=None, corrupt_frame=None):
    drive = simulate(spec)
    images = render_drive_jpeg(drive, CameraRig.for_vehicle(spec.vehicle))
    if corrupt_frame is not None:
        camera, index = corrupt_frame
        images[camera][index] = b"\xff\xd8\xff garbage, not a JPEG"
    write_drive_mcap(drive, images, path, pose_jitter_s=0.003, topic_map=topic_map or TopicMap(),
                     rng=np.random.default_rng(spec.seed))
    return path


def run_ingest(root: Path, **ingest_overrides):
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["profile"] = "smoke"
    params["ingest"]["sources"] = {c: str(root / "logs" / c) for c in CORPORA}
    params["ingest"].update(ingest_overrides)
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    return subprocess.run([sys.executable, "-m", "stages.ingest"], cwd=root, capture_output=True, text=True,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ingest")
    good = {}
    for corpus, vehicle in CORPORA.items():
        (root / "logs" / corpus).mkdir(parents=True)
        (spec,) = scenario_specs(corpus, {"construction": 1}, vehicle, 10.0, base_seed=11)
        good[corpus] = write_log(spec, root / "logs" / corpus / f"{spec.scenario_id}.mcap")
    targeted = root / "logs" / "targeted"
    specs = scenario_specs("extra", {"accident": 4}, "truck", 10.0, base_seed=12)
    renamed = dict(TopicMap().cameras)
    renamed["front_tele"] = "/camera/tele_renamed"
    bad = {
        "zero": targeted / "zero.mcap",
        "not_mcap": targeted / "notes.mcap",
        "truncated": targeted / "truncated.mcap",
        "no_camera": write_log(specs[0], targeted / "no_camera.mcap", TopicMap(cameras=renamed)),
        "no_metadata": write_log(specs[1], targeted / "no_metadata.mcap", TopicMap(metadata="other")),
        "no_pose": write_log(specs[2], targeted / "no_pose.mcap", TopicMap(pose="/ego/elsewhere")),
        "bad_jpeg": write_log(specs[3], targeted / "bad_jpeg.mcap", corrupt_frame=("front_wide", 24)),
    }
    bad["zero"].write_bytes(b"")
    bad["not_mcap"].write_text("these are my notes, not a log\n")
    data = good["targeted"].read_bytes()
    bad["truncated"].write_bytes(data[:200])  # magic and header only: nothing usable
    return root, good, bad


def test_bad_files_are_rejected_with_reasons_and_the_rest_is_ingested(logs):
    root, good, bad = logs
    result = run_ingest(root)
    assert result.returncode == 0, result.stderr
    report = json.loads((root / "data/windows/ingest_report.json").read_text())
    assert report["files_read"] == len(good) + len(bad)
    reasons = {Path(r["file"]).stem: r["reason"] for r in report["rejections"] if r["window"] is None}
    assert set(reasons) == {"zero", "notes", "truncated", "no_camera", "no_metadata", "no_pose"}
    assert "/camera/front_tele/compressed" in reasons["no_camera"]
    assert "/ego/pose" in reasons["no_pose"]
    assert "scenario" in reasons["no_metadata"]
    for stem, reason in reasons.items():
        assert str(root / "logs" / "targeted" / stem) in reason  # the message names the file

    (jpeg_rejection,) = [r for r in report["rejections"] if r["window"] is not None]
    assert "/camera/front_wide/compressed: frame 24" in jpeg_rejection["reason"]
    windows = pq.read_table(root / "data/windows/windows.parquet").to_pylist()
    per_good_log = 3  # 10 s logs: t0 = 1.5, 2.5, 3.5
    assert len(windows) == report["windows"] == per_good_log * len(good) + per_good_log - 1
    assert report["windows_rejected"] == 1
    assert {w["corpus"] for w in windows} == set(CORPORA)
    images = pq.read_table(root / "data/windows/images/targeted.parquet")
    assert set(images.column("image_id").to_pylist()) == {
        i for w in windows if w["corpus"] == "targeted" for i in w["image_ids"]}


def test_strict_mode_stops_at_the_first_rejection(logs):
    root, _, _ = logs
    result = run_ingest(root, strict=True)
    assert result.returncode == 1
    assert "ingest.strict is set" in result.stderr and str(root / "logs" / "targeted") in result.stderr


def test_nothing_usable_fails_the_stage(tmp_path):
    for corpus in CORPORA:
        (tmp_path / "logs" / corpus).mkdir(parents=True)
        (tmp_path / "logs" / corpus / "empty.mcap").write_bytes(b"")
    result = run_ingest(tmp_path)
    assert result.returncode == 1 and "no usable windows in 4 files" in result.stderr


def test_a_missing_source_directory_names_the_stage_to_run(tmp_path):
    result = run_ingest(tmp_path)
    assert result.returncode == 1 and "dvc repro synth" in result.stderr


def test_logs_in_subdirectories_give_the_same_table_and_a_repeated_file_name_is_rejected(logs, tmp_path):
    """The synth shards write <corpus>/shard-<k>/: ingest reads at any depth, in file-name order, and a
    window records its log's file name only, so the table does not depend on the directories."""
    _, good, _ = logs
    flat, nested = tmp_path / "flat", tmp_path / "nested"
    for corpus, path in good.items():
        (flat / "logs" / corpus).mkdir(parents=True)
        shutil.copy(path, flat / "logs" / corpus / path.name)
        (nested / "logs" / corpus / "shard-1").mkdir(parents=True)
        shutil.copy(path, nested / "logs" / corpus / "shard-1" / path.name)
    first = nested / "logs" / "car" / "shard-0" / "deeper" / good["car"].name  # sorts before shard-1/
    first.parent.mkdir(parents=True)
    shutil.copy(good["car"], first)
    for root in (flat, nested):
        result = run_ingest(root)
        assert result.returncode == 0, result.stderr
    tables = [pq.read_table(root / "data/windows/windows.parquet") for root in (flat, nested)]
    assert tables[0].equals(tables[1]) and tables[0].num_rows == 3 * len(good)
    assert set(tables[0].column("source_file").to_pylist()) == {p.name for p in good.values()}
    for corpus in good:
        stores = [pq.read_table(r / "data/windows/images" / f"{corpus}.parquet") for r in (flat, nested)]
        assert stores[0].equals(stores[1]), corpus
    (rejection,) = json.loads((nested / "data/windows/ingest_report.json").read_text())["rejections"]
    second = nested / "logs" / "car" / "shard-1" / good["car"].name
    assert rejection["file"] == str(second)
    assert f"file name {good['car'].name!r} is already taken in corpus car by {first}" in rejection["reason"]
