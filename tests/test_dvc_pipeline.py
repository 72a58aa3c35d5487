"""The smoke study in a fresh copy of the repository (the session's, tests/conftest.py): every stage
from synth to report and every sweep member in dvc.lock, a second `dvc repro` that skips everything,
params tracked per section, and `make results`."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from truckvla.config import load_params
from truckvla.splits import check_disjoint


def sh(args, cwd, extra_env=None, **kw):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
           "DVC_NO_ANALYTICS": "1", **(extra_env or {})}
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, check=True, **kw)


@pytest.fixture(scope="module")
def smoke_repo(smoke_study):
    """The session's smoke study (tests/conftest.py): a clean copy of the repository on the
    smoke profile, every stage run through DVC. Tests that change it work on smoke_study.copy()."""
    return smoke_study.root


SHARD_IDS = load_params(Path(__file__).resolve().parents[1] / "params.yaml").shards
SYNTH = {f"synth@{k}" for k in SHARD_IDS}
EMBED = {f"embed@{k}" for k in SHARD_IDS}
SHARDS = (*sorted(SYNTH), "synth_report", *sorted(EMBED))
STAGES = (*SHARDS, "ingest", "split", "base", "sft", "fvs", "eval", "score", "closed_loop", "report")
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
    # smoke sweeps budgets 2 and 10 and draws 0 and 1 (a subset of the matrix); the other members say why
    # they did not train
    assert trained == {m for m in SWEEP if m.split("-")[1] in ("2", "10") and m.split("-")[2] in ("0", "1")}
    for m in set(SWEEP) - trained:
        reason = members[m]["skipped"]
        assert "not in split.budgets" in reason or "outside split.draws" in reason, m
    for m in trained:
        assert (smoke_repo / "data/sweep" / m[6:] / "model.safetensors").is_file()
        assert members[m]["test"]["ade@6.4s"]["std"] >= 0
    for name in ("table1.md", "table2.md", "table3.md", "data_sweep.png", "qualitative.png", "footprints.png",
                 "report.md", "claims.json"):
        assert (smoke_repo / "data/report" / name).stat().st_size > 0, name


def test_a_second_repro_skips_every_stage(smoke_repo):
    start = time.perf_counter()
    out = sh(["dvc", "repro"], smoke_repo, extra_env={"MLFLOW_TRACKING_URI": f"sqlite:///{smoke_repo}/mlflow.db"})
    assert time.perf_counter() - start < 15
    assert "Running stage" not in out.stdout
    assert all(f"Stage '{s}' didn't change, skipping" in out.stdout for s in (*STAGES, *SWEEP))
    assert "up to date" in sh(["dvc", "status"], smoke_repo).stdout


ALL_TRAINED = {"base", "sft", "fvs", "eval", *SWEEP}
# (a key of the active profile's override, a new value, exactly the stages that read it and so go stale)
PROFILE_EDITS = [
    ("profiles.smoke.synth.duration_s", 11.0, {*SYNTH, "closed_loop"}),  # closed_loop: the rig
    ("profiles.smoke.compute.amp", True, {*EMBED, *ALL_TRAINED}),  # every stage running a model
    ("profiles.smoke.ingest.strict", True, {"ingest", "score", "closed_loop"}),  # both read ingest.topics
    ("profiles.smoke.split.val_fraction", 0.3, {"split", *SWEEP}),
    ("profiles.smoke.embed.batch_windows", 8, {*EMBED, "closed_loop"}),  # closed_loop runs it online
    ("profiles.smoke.expert.n_heads", 2, ALL_TRAINED),
    ("profiles.smoke.base.train.lr", 2.0e-3, {"base"}),
    ("profiles.smoke.sft.train.lr", 1.0e-4, {"sft", *SWEEP}),
    ("profiles.smoke.fvs.lambda_b", 2.0, {"fvs", "eval"}),  # eval compares fvs.alpha with each model's
    ("profiles.smoke.eval.windows_per_scenario", 2, {"eval", "closed_loop", *SWEEP}),  # closed_loop: seeds
    ("profiles.smoke.score.ttc_bound_s", 2.0, {"score", "closed_loop"}),
    ("profiles.smoke.closed_loop.replan_hz", 1.0, {"closed_loop"}),
    ("profiles.smoke.report.qualitative_windows", 2, {"report"}),
    ("profiles.smoke.orchestration.retries", 5, set()),  # no stage reads orchestration (but accepted_dir)
    ("profiles.paper.fvs.lambda_b", 2.0, set()),  # not the active profile
]


def stale_stages(repo) -> set[str]:
    return set(json.loads(sh(["dvc", "status", "--json"], repo).stdout))


def test_editing_one_profile_key_stales_exactly_the_stages_that_read_it(smoke_study, tmp_path):
    """Params are tracked per section a stage reads, with the profile's override of that section."""
    import yaml

    copy = smoke_study.copy(tmp_path / "repo")
    original = (copy / "params.yaml").read_text()
    assert stale_stages(copy) == set()
    for key, value, readers in PROFILE_EDITS:
        raw = yaml.safe_load(original)
        *path, last = key.split(".")
        node = raw
        for part in path:
            node = node.setdefault(part, {})
        assert node.get(last) != value, key
        node[last] = value
        (copy / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
        stale = stale_stages(copy)
        assert stale == readers, (f"editing {key} stales {sorted(stale)}; exactly its readers "
                                  f"{sorted(readers)} should be: check their params in dvc.yaml")
    (copy / "params.yaml").write_text(original)
    assert stale_stages(copy) == set()


def test_make_results_writes_docs_results_md_from_the_report_and_refuses_a_stale_one(smoke_study, tmp_path):
    copy = smoke_study.copy(tmp_path / "repo")
    provenance = json.loads((copy / "data/report/provenance.json").read_text())
    commit = sh(["git", "rev-parse", "HEAD"], copy).stdout.strip()
    assert provenance["git.commit"] == commit and provenance["profile"] == "smoke"
    sh([sys.executable, "-m", "pipeline.results"], copy)  # what `make results` runs
    page = (copy / "docs/results.md").read_text()
    assert f"git commit `{commit}`" in page and f"params hash `{provenance['params_hash']}`" in page
    report = (copy / "data/report/report.md").read_text()
    claims = next(line for line in report.splitlines() if line.startswith("| Targeted SFT vs Base: ADE"))
    assert claims in page  # the numbers come from the run's report, verbatim
    assert "](results/data_sweep.png)" in page
    figure = (copy / "data/report/data_sweep.png").read_bytes()
    assert (copy / "docs/results/data_sweep.png").read_bytes() == figure
    # a report that no longer matches the params is refused, naming what to run
    params = (copy / "params.yaml").read_text()
    (copy / "params.yaml").write_text(params.replace("qualitative_windows: 4", "qualitative_windows: 3"))
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    failed = subprocess.run([sys.executable, "-m", "pipeline.results"], cwd=copy, capture_output=True,
                            text=True, env=env)
    assert failed.returncode == 1
    assert "data/report is out of date (report changed, `dvc status`): run the study first" in failed.stderr


@pytest.mark.skipif(shutil.which("chromium") is not None, reason="with Chromium the screenshot is taken "
                    "(tests/test_mlflow_compare.py checks it)")
def test_make_results_refreshes_every_picture_the_docs_show(smoke_study, tmp_path):
    """`make results` (pipeline.results --pictures) rewrites the world validation and the previews from the
    run, and says it could not refresh the MLflow screenshot where there is no Chromium."""
    import cv2

    copy = smoke_study.copy(tmp_path / "repo")
    for name in ("world_validation.png", "preview_construction.png", "preview_accident.png"):
        (copy / "docs" / name).write_bytes(b"stale")
    done = subprocess.run([sys.executable, "-m", "pipeline.results", "--pictures"], cwd=copy,
                          capture_output=True, text=True)
    assert done.returncode == 1 and "docs/mlflow_compare.png was not refreshed" in done.stderr, done.stderr
    assert "apt-get install" in done.stderr  # the screenshot's own refusal names the fix
    for name in ("world_validation.json", "world_validation.png"):
        assert (copy / "docs" / name).read_bytes() == (copy / "data/raw/synth" / name).read_bytes()
    for family in ("construction", "accident"):
        image = cv2.imread(str(copy / f"docs/preview_{family}.png"))
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 100, family
