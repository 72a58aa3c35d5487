"""Scheduled retraining: new logs are checked, accepted into training corpora or quarantined with their
reason; the deployment is served on its cron schedule by a real Prefect server; and a retraining run
over the smoke study moves the champion only for a better model."""

import json
import os
import shutil
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from pipeline_helpers import dvc, free_port, repo_copy, sh, spawn, stop, wait_for_http

from pipeline.retrain import DEPLOYMENT, take_in_new_logs
from truckvla.config import load_params
from truckvla.logs.files import log_files


def new_log(path: Path, scenario_id: str, family: str, vehicle: str, params) -> Path:
    """A fresh scenario from the embedded world, written as a real MCAP log."""
    from stages.lib.synth import synth_one
    from truckvla.world.types import ScenarioSpec

    path.parent.mkdir(parents=True, exist_ok=True)
    spec = ScenarioSpec(scenario_id, family, vehicle, seed=987654, duration_s=params.synth.duration_s)
    synth_one((spec, str(path), params.synth))
    return path


def fill_drop_dir(root: Path) -> dict[str, str]:
    """One good log and one of each kind of bad log; returns name -> what must become of it."""
    params = load_params(root / "params.yaml")
    drop = root / params.orchestration.retrain.drop_dir
    new_log(drop / "targeted/new-accident.mcap", "dropin-accident-0000", "accident", "truck", params)
    (drop / "general").mkdir(parents=True)
    (drop / "general/truncated.mcap").write_bytes(b"\x89MCAP0\r\n" + b"not really a log" * 64)
    test_log = log_files(root / "data/raw/synth/test")[0]
    shutil.copy(test_log, drop / "targeted/leaked-test-scenario.mcap")
    new_log(drop / "targeted/car-drive.mcap", "dropin-car-general-0000", "general", "car", params)
    taken = log_files(root / "data/raw/synth/targeted")[0].name  # a new drive, an ingested log's name
    new_log(drop / "targeted" / taken, "dropin-accident-0001", "accident", "truck", params)
    (drop / "test").mkdir()
    shutil.copy(test_log, drop / "test" / test_log.name)
    return {
        "new-accident.mcap": "accepted",
        "truncated.mcap": "ingest rejected it",
        "leaked-test-scenario.mcap": f"scenario {test_log.stem} is already in corpus test",
        "car-drive.mcap": "ego vehicle ['car'] does not match corpus targeted (truck)",
        taken: f"a log named {taken} is already in corpus targeted",
        test_log.name: "not in a training corpus directory (car, targeted, general): new logs never join "
                       "the test corpus",
    }


def windows_of(root: Path, corpus: str):
    table = pq.read_table(root / "data/windows/windows.parquet")
    return [row for row in table.to_pylist() if row["corpus"] == corpus]


def test_new_logs_join_their_training_corpus_and_bad_ones_are_quarantined_with_the_reason(
        smoke_workspace, tmp_path, prefect_harness):
    import stages.ingest

    root = tmp_path / "ws"
    shutil.copytree(smoke_workspace / "data", root / "data")
    shutil.copy(smoke_workspace / "params.yaml", root / "params.yaml")
    expected = fill_drop_dir(root)
    test_windows = windows_of(root, "test")
    intake = take_in_new_logs(str(root))

    assert [Path(a["file"]).name for a in intake.accepted] == ["new-accident.mcap"]
    assert intake.accepted[0]["scenarios"] == ["dropin-accident-0000"]
    assert (root / "data/retrain/targeted/new-accident.mcap").is_file()
    assert {Path(q["file"]).name: q["reason"] for q in intake.quarantined}.keys() == expected.keys() - {
        "new-accident.mcap"}
    for record in intake.quarantined:
        name = Path(record["file"]).name
        assert record["reason"].startswith(expected[name]), (name, record["reason"])
        stored = json.loads((Path(record["quarantined_as"]).parent / f"{name}.reason.json").read_text())
        assert stored["reason"] == record["reason"] and Path(record["quarantined_as"]).is_file()
    assert not list((root / "data/incoming").rglob("*.mcap"))  # the drop directory is emptied

    # Ingest reads the accepted log into its training corpus; the test corpus is exactly as it was.
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        stages.ingest.main()
    targeted = {row["scenario_id"] for row in windows_of(root, "targeted")}
    assert "dropin-accident-0000" in targeted
    assert windows_of(root, "test") == test_windows

    # The same log dropped again is refused: its scenario is known now.
    again = root / "data/incoming/targeted/new-accident-again.mcap"
    shutil.copy(root / "data/retrain/targeted/new-accident.mcap", again)
    (record,) = take_in_new_logs(str(root)).quarantined
    assert record["reason"] == "scenario dropin-accident-0000 is already in corpus targeted"


def test_the_retraining_deployment_is_served_on_its_cron_schedule_by_a_prefect_server(tmp_path):
    """A real `prefect server start` on a free loopback port, `python -m pipeline.retrain serve` against it;
    the deployment and its schedule are read back with the Prefect client and one run is triggered."""
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    root = repo_copy(tmp_path / "repo")
    cfg = load_params(root / "params.yaml").orchestration.retrain
    port = free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect-home"), "PREFECT_API_URL": api,
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_SERVER_UI_ENABLED": "false"}
    start = time.perf_counter()
    server = spawn([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                    "--port", str(port)], tmp_path / "server.log", env=env)
    served = None
    try:
        wait_for_http(f"{api}/health", 120, server)
        served = spawn([sys.executable, "-m", "pipeline.retrain", "serve", "--root", str(root)],
                       tmp_path / "serve.log", cwd=root, env=env)
        with temporary_settings({PREFECT_API_URL: api}), get_client(sync_client=True) as client:
            deployment = None
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and (deployment is None or deployment.status != "READY"):
                assert served.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
                time.sleep(1)
                try:
                    deployment = client.read_deployment_by_name(f"truckvla-retrain/{DEPLOYMENT}")
                except Exception:  # not registered yet
                    deployment = None
            assert deployment is not None, (tmp_path / "serve.log").read_text()[-3000:]
            assert deployment.status == "READY"  # the serving process is polling for runs
            (schedule,) = deployment.schedules
            assert schedule.active and schedule.schedule.cron == cfg.cron
            assert schedule.schedule.timezone == cfg.timezone
            assert deployment.parameters == {"root": str(root.resolve())}
            # The served flow really runs: a run now (an empty drop directory) completes.
            run = client.create_flow_run_from_deployment(deployment.id)
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and not client.read_flow_run(run.id).state.is_final():
                time.sleep(1)
            final = client.read_flow_run(run.id).state
            assert final.is_completed(), (final, (tmp_path / "serve.log").read_text()[-3000:])
    finally:
        if served is not None:
            stop(served)
        stop(server)
    print(f"prefect server + serve + one run: {time.perf_counter() - start:.1f} s")


@pytest.mark.slow
@pytest.mark.xdist_group("study-chain")  # tests/conftest.py: runs first, on one worker
def test_retraining_on_new_logs_reruns_the_study_and_the_champion_moves_only_if_better(smoke_study, tmp_path):
    from mlflow.tracking import MlflowClient

    from pipeline.retrain import retrain
    from stages.lib.tracking import tracking_uri

    root = smoke_study.copy(tmp_path / "repo")
    params = load_params(root / "params.yaml")
    registry = params.orchestration.registry
    client = MlflowClient(tracking_uri=tracking_uri(root))
    champion_before = client.get_model_version_by_alias(registry.model_name, registry.alias)
    test_windows = windows_of(root, "test")
    drop = root / params.orchestration.retrain.drop_dir
    new_log(drop / "targeted/new-construction.mcap", "dropin-construction-0000", "construction", "truck",
            params)
    (drop / "targeted/empty.mcap").write_bytes(b"")

    out = retrain(root=str(root))
    assert [Path(a["file"]).name for a in out["accepted"]] == ["new-construction.mcap"]
    assert [Path(q["file"]).name for q in out["quarantined"]] == ["empty.mcap"]
    # The study reran on the new log; the test corpus is untouched and DVC finds everything up to date.
    assert "dropin-construction-0000" in {row["scenario_id"] for row in windows_of(root, "targeted")}
    assert windows_of(root, "test") == test_windows
    assert "Running stage" not in dvc("repro", cwd=root).stdout
    # A second version was registered and the decision compares both numbers.
    versions = client.search_model_versions(f"name='{registry.model_name}'")
    assert len(versions) == 2
    new = max(versions, key=lambda v: int(v.version))
    old_ade, new_ade = float(champion_before.tags["val_ade_6.4s"]), float(new.tags["val_ade_6.4s"])
    assert out["decision"] == new.tags["champion.decision"]
    assert f"{old_ade:.4f}" in out["decision"] and f"{new_ade:.4f}" in out["decision"]
    champion_after = client.get_model_version_by_alias(registry.model_name, registry.alias)
    assert new.tags["decided_on"] == champion_before.tags["decided_on"] == "val/ade@6.4s"
    expected = new.version if new_ade < old_ade else champion_before.version
    assert str(champion_after.version) == str(expected)
    # The accepted log is versioned data: the flow leaves the tree so that committing dvc.lock and
    # data/retrain.dvc pins it, and pushed everything to the DVC remote of .dvc/config (the default
    # directory beside the checkout). A clone of that commit pulls it and reruns nothing.
    assert out["pin"].startswith("git add dvc.lock data/retrain.dvc && git commit")
    sh(["git", "add", "dvc.lock", "data/retrain.dvc"], root)
    sh(["git", "-c", "user.email=ci@truckvla", "-c", "user.name=ci", "commit", "-qm", "retrain"], root)
    assert sh(["git", "status", "--porcelain"], root).stdout == ""  # nothing else to pin
    assert "nfiles: 1" in sh(["git", "show", "HEAD:data/retrain.dvc"], root).stdout  # the accepted log
    clone = root.parent / "retrained-clone"  # beside the original: the default remote resolves the same
    sh(["git", "clone", "-q", str(root), str(clone)], root.parent)
    assert not (clone / "data/retrain/targeted/new-construction.mcap").exists()
    dvc("pull", cwd=clone)
    assert (clone / "data/retrain/targeted/new-construction.mcap").read_bytes() == (
        root / "data/retrain/targeted/new-construction.mcap").read_bytes()
    assert "Data and pipelines are up to date" in dvc("status", cwd=clone).stdout
    again = dvc("repro", cwd=clone).stdout
    assert "Running stage" not in again and "Stage 'ingest' didn't change, skipping" in again
    assert (clone / "data/windows/windows.parquet").read_bytes() == (
        root / "data/windows/windows.parquet").read_bytes()

    # Nothing new: nothing reruns.
    assert retrain(root=str(root))["decision"] is None
