"""A real `dvc repro` of the smoke profile in a fresh copy of the repository."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from truckvla.splits import check_disjoint

REPO = Path(__file__).resolve().parents[1]


def sh(args, cwd, **kw):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
           "DVC_NO_ANALYTICS": "1"}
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
    sh(["dvc", "repro", "split"], root)
    return root


def test_repro_split_produces_the_world_windows_and_disjoint_splits(smoke_repo):
    lock = (smoke_repo / "dvc.lock").read_text()
    assert all(f"  {stage}:" in lock for stage in ("synth", "ingest", "split"))
    synth = json.loads((smoke_repo / "data/raw/synth/synth_report.json").read_text())
    assert synth["scenarios"] == {"car": 8, "targeted": 8, "general": 8, "test": 4}
    report = json.loads((smoke_repo / "data/windows/ingest_report.json").read_text())
    assert report["files_read"] == 28 and report["files_rejected"] == 0 and report["windows"] == 28 * 3
    manifest = json.loads((smoke_repo / "data/splits/manifest.json").read_text())
    check_disjoint(manifest)
    windows = pq.read_table(smoke_repo / "data/windows/windows.parquet", columns=["scenario_id"])
    split_ids = {s for sides in manifest["corpora"].values() for ids in sides.values() for s in ids}
    assert split_ids == set(windows.column("scenario_id").to_pylist())
    assert set(manifest["budgets"]["targeted"]) == {"2", "4"}


def test_a_second_repro_skips_every_stage(smoke_repo):
    start = time.perf_counter()
    out = sh(["dvc", "repro", "split"], smoke_repo).stdout
    assert time.perf_counter() - start < 15
    assert "Running stage" not in out
    assert all(f"Stage '{s}' didn't change, skipping" in out for s in ("synth", "ingest", "split"))
    assert "up to date" in sh(["dvc", "status", "--with-deps", "split"], smoke_repo).stdout


def test_the_same_params_give_the_same_logs(smoke_repo):
    """Determinism: a second synth run writes byte-identical windows."""
    first = (smoke_repo / "data/windows/windows.parquet").read_bytes()
    sh(["dvc", "repro", "--force", "split"], smoke_repo)
    assert (smoke_repo / "data/windows/windows.parquet").read_bytes() == first
