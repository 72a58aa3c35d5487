"""A ROS 2 corpus through the study's data path: ingest -> split -> embed -> eval on the smoke profile.

The corpus is a ROS 2 copy (tests/foreign_logs.py, mcap-ros2-support's writer: cdr messages, the pose on
/tf under a static map->odom) of some of the smoke workspace's synthetic logs, so every window has a
foxglove twin to compare with. eval scores the smoke workspace's models on the ROS 2 test windows.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from foreign_logs import ROS2_TF_TOPICS, write_ros2_copy

import stages.embed
import stages.eval
import stages.ingest
import stages.lib.eval
import stages.split
from truckvla.cache import REPORT_FILE, active_cache_dirs
from truckvla.config import load_params
from truckvla.logs.files import log_files
from truckvla.logs.mcap_reader import read_log

pytestmark = pytest.mark.slow
PER_CORPUS = {"car": 4, "targeted": 4, "general": 4, "test": 4}  # the first logs of each smoke corpus


@pytest.fixture(scope="module")
def ros2_study(smoke_workspace, tmp_path_factory, mlflow_store):
    src = smoke_workspace
    root = tmp_path_factory.mktemp("ros2-study")
    raw = yaml.safe_load((src / "params.yaml").read_text())
    for corpus, n in PER_CORPUS.items():
        (root / "ros2" / corpus).mkdir(parents=True)
        for path in log_files(src / "data/raw/synth" / corpus)[:n]:
            write_ros2_copy(read_log(path, read_scene=False), root / "ros2" / corpus / path.name)
    raw["ingest"]["sources"] = {c: str(root / "ros2" / c) for c in PER_CORPUS}
    raw["ingest"]["topics"].update(ROS2_TF_TOPICS)
    raw["profiles"]["smoke"]["split"]["budgets"] = [2]  # 3 train scenarios per source here
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    shutil.copytree(src / "data/models", root / "data/models", ignore=shutil.ignore_patterns(".work"))
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.chdir(root)
        mp.setenv("MLFLOW_TRACKING_URI", mlflow_store)
        mp.setenv("MLFLOW_EXPERIMENT_NAME", "test-ros2-study")
        for stage, argv in ((stages.ingest, []), (stages.split, []),
                            *((stages.embed, [str(k)]) for k in raw["shards"]), (stages.eval, [])):
            mp.setattr(sys, "argv", ["stage", *argv])
            stage.main()
    return root, src, out.getvalue()


def test_ros2_windows_equal_their_foxglove_twins(ros2_study):
    root, src, _ = ros2_study
    ros = {w["window_id"]: w for w in pq.read_table(root / "data/windows/windows.parquet").to_pylist()}
    fox = {w["window_id"]: w for w in pq.read_table(src / "data/windows/windows.parquet").to_pylist()}
    assert len(ros) == 3 * sum(PER_CORPUS.values()) and set(ros) <= set(fox)
    for window_id, w in ros.items():
        twin = fox[window_id]
        for key in ("history", "future"):
            assert np.abs(np.subtract(w[key], twin[key])).max() < 1e-4, window_id
        assert w["image_ids"] == twin["image_ids"] and w["family"] == twin["family"]
    report = json.loads((root / "data/windows/ingest_report.json").read_text())
    assert report["files_rejected"] == 0 and report["windows_rejected"] == 0 and not report["warnings"]


def test_split_embed_and_eval_run_on_the_ros2_corpus(ros2_study):
    root, _, log = ros2_study
    manifest = json.loads((root / "data/splits/manifest.json").read_text())
    test_ids = {p.stem for p in (root / "ros2/test").glob("*.mcap")}
    assert set(manifest["corpora"]["test"]["test"]) == test_ids
    shards = [json.loads((d / REPORT_FILE).read_text()) for d in active_cache_dirs(root / "data/cache")]
    n = 3 * sum(PER_CORPUS.values())
    totals = tuple(sum(r[k] for r in shards) for k in ("skipped", "embedded", "cached"))
    assert totals == (0, n, n) and len(shards) == len(load_params(root / "params.yaml").shards)
    metrics = json.loads((root / "data/eval/metrics.json").read_text())
    assert set(metrics["methods"]) == set(stages.lib.eval.METHODS)
    assert all(
        math.isfinite(s["mean"]) for cells in metrics["methods"].values() for s in cells["k1"].values()
    )
    assert metrics["protocol"]["test_scenarios"] == len(test_ids) and metrics["protocol"]["windows"] == 12
    per_window = (
        pq.read_table(root / "data/eval/per_window.parquet", columns=["window_id"]).column(0).to_pylist()
    )
    assert {w.split("@")[0] for w in per_window} == test_ids
