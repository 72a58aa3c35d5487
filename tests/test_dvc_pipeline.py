"""A real `dvc repro` of the whole smoke study in a fresh copy of the repository: every stage from
synth to report, then a second repro that skips everything."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from truckvla.splits import check_disjoint

REPO = Path(__file__).resolve().parents[1]


def sh(args, cwd, extra_env=None, **kw):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
           "DVC_NO_ANALYTICS": "1", **(extra_env or {})}
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, check=True, **kw)


@pytest.fixture(scope="module")
def smoke_repo(tmp_path_factory):
    """The committed and untracked-but-not-ignored files, as a clean clone would have them."""
    root = tmp_path_factory.mktemp("repo")
    files = sh(["git", "ls-files", "-co", "--exclude-standard", "-z"], REPO).stdout.split("\0")
    for name in filter(None, files):
        if (REPO / name).is_file():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_bytes((REPO / name).read_bytes())
    params = (root / "params.yaml").read_text().replace("profile: default", "profile: smoke", 1)
    (root / "params.yaml").write_text(params)
    sh(["git", "init", "-q"], root)
    sh(["git", "add", "-A"], root)
    sh(["git", "-c", "user.email=ci@truckvla", "-c", "user.name=ci", "commit", "-qm", "clone"], root)
    env = {"MLFLOW_TRACKING_URI": f"sqlite:///{root}/mlflow.db"}
    start = time.perf_counter()
    sh(["dvc", "repro"], root, extra_env=env)
    print(f"dvc repro of the whole smoke study from a clean copy: {time.perf_counter() - start:.1f} s")
    return root


STAGES = ("synth", "ingest", "split", "embed", "base", "sft", "fvs", "eval", "report")
SWEEP = [f"sweep@{s}-{b}-{d}" for s in ("targeted", "general") for b in (2, 10, 100, 200) for d in range(3)]


def test_repro_produces_the_world_windows_and_disjoint_splits(smoke_repo):
    synth = json.loads((smoke_repo / "data/raw/synth/synth_report.json").read_text())
    assert synth["scenarios"] == {"car": 8, "targeted": 14, "general": 14, "test": 4}
    report = json.loads((smoke_repo / "data/windows/ingest_report.json").read_text())
    assert report["files_read"] == 40 and report["files_rejected"] == 0 and report["windows"] == 40 * 3
    manifest = json.loads((smoke_repo / "data/splits/manifest.json").read_text())
    check_disjoint(manifest)
    windows = pq.read_table(smoke_repo / "data/windows/windows.parquet", columns=["scenario_id"])
    split_ids = {s for sides in manifest["corpora"].values() for ids in sides.values() for s in ids}
    assert split_ids == set(windows.column("scenario_id").to_pylist())
    assert set(manifest["budgets"]["targeted"]) == {"2", "10"}


def test_repro_runs_every_stage_and_all_24_sweep_members(smoke_repo):
    lock = (smoke_repo / "dvc.lock").read_text()
    for stage in (*STAGES, *SWEEP):
        assert f"  {stage}:" in lock, stage
    members = {m: json.loads((smoke_repo / "data/sweep" / m[6:] / "metrics.json").read_text()) for m in SWEEP}
    trained = {m for m, v in members.items() if "skipped" not in v}
    # smoke sweeps budgets 2 and 10 (a subset of the matrix); the other members say why they did not train
    assert trained == {m for m in SWEEP if m.split("-")[1] in ("2", "10")}
    assert all("not in split.budgets" in members[m]["skipped"] for m in set(SWEEP) - trained)
    for m in trained:
        assert (smoke_repo / "data/sweep" / m[6:] / "model.safetensors").is_file()
        assert members[m]["test"]["ade@6.4s"]["std"] >= 0
    for name in ("table1.md", "table2.md", "data_sweep.png", "qualitative.png", "report.md", "claims.json"):
        assert (smoke_repo / "data/report" / name).stat().st_size > 0, name


def test_a_second_repro_skips_every_stage(smoke_repo):
    start = time.perf_counter()
    out = sh(["dvc", "repro"], smoke_repo, extra_env={"MLFLOW_TRACKING_URI": f"sqlite:///{smoke_repo}/mlflow.db"})
    assert time.perf_counter() - start < 15
    assert "Running stage" not in out.stdout
    assert all(f"Stage '{s}' didn't change, skipping" in out.stdout for s in (*STAGES, *SWEEP))
    assert "up to date" in sh(["dvc", "status"], smoke_repo).stdout


def test_the_same_params_give_the_same_logs(smoke_repo, tmp_path):
    """Determinism: a second synth + ingest run writes byte-identical windows (in a copy, so the study
    above stays intact)."""
    copy = tmp_path / "repo"
    shutil.copytree(smoke_repo, copy, symlinks=True)
    first = (copy / "data/windows/windows.parquet").read_bytes()
    sh(["dvc", "repro", "--force", "--single-item", "synth"], copy)
    sh(["dvc", "repro", "--force", "--single-item", "ingest"], copy)
    assert (copy / "data/windows/windows.parquet").read_bytes() == first
