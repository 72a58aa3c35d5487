"""The study flow: the stage graph from DVC, the fan-out, retries and failures on small real DVC repos,
and the whole smoke study through the flow on a 2-worker Dask LocalCluster against `dvc repro`."""

import json
import os
import socket
import time
from pathlib import Path

import pytest
import yaml
from pipeline_helpers import dvc, sh

from pipeline.dvc import stage_graph
from pipeline.flows import StudyFailed, study, task_runner
from pipeline.registry import FVS_VARIANTS
from truckvla.config import load_params

REPO = Path(__file__).resolve().parents[1]
PY = "python"  # the stages' interpreter: pipeline.dvc puts this venv first on PATH


def tiny_repo(root: Path, stages: dict, orchestration: dict | None = None) -> Path:
    """A git + DVC repository with the shipped params.yaml (its orchestration section patched) and the
    given dvc.yaml stages."""
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["orchestration"].update(orchestration or {})
    (root / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    (root / "dvc.yaml").write_text(yaml.safe_dump({"stages": stages}, sort_keys=False))
    sh(["git", "init", "-q"], root)
    dvc("init", "-q", cwd=root)
    return root


def sleeper(name: str, seconds: float) -> str:
    """A stage command that records when it started and ended."""
    return (f"{PY} -c \"import json, time; t = time.time(); time.sleep({seconds}); "
            f"json.dump([t, time.time()], open('out/{name}.json', 'w'))\"")


MATRIX_STAGES = {
    "prepare": {"cmd": f"{PY} -c \"import os; os.makedirs('out', exist_ok=True); open('out/prep', 'w')\"",
                "outs": ["out/prep"]},
    "member": {"matrix": {"source": ["a", "b"], "draw": [0, 1]},
               "cmd": sleeper("${item.source}-${item.draw}", 3.0),
               "deps": ["out/prep"], "outs": ["out/${item.source}-${item.draw}.json"]},
    "collect": {"cmd": f"{PY} -c \"import glob; "
                       f"open('out/all', 'w').write(str(len(glob.glob('out/*-*.json'))))\"",
                "deps": [f"out/{m}.json" for m in ("a-0", "a-1", "b-0", "b-1")], "outs": ["out/all"]},
}


def test_the_stage_graph_comes_from_dvc_with_matrix_members_expanded(tmp_path):
    graph = stage_graph(tiny_repo(tmp_path, MATRIX_STAGES))
    members = ("member@a-0", "member@a-1", "member@b-0", "member@b-1")
    assert graph.order == ("prepare", *members, "collect")
    assert graph.upstream["member@b-1"] == ("prepare",) and graph.upstream["collect"] == members
    assert graph.independent_groups() == {"member": members}
    assert graph.depth() == {"prepare": 2, **dict.fromkeys(members, 1), "collect": 0}
    assert graph.downstream_of("prepare") == {*members, "collect"}
    assert graph.downstream_of("member@a-1") == {"collect"} and graph.downstream_of("collect") == set()


def test_the_shipped_dvc_yaml_gives_every_stage_after_its_inputs():
    graph = stage_graph(REPO)
    dvc_yaml = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    names = {s.split("@")[0] for s in graph.order}
    assert names == set(dvc_yaml)
    for stage, deps in graph.upstream.items():
        assert all(graph.order.index(d) < graph.order.index(stage) for d in deps)
    if "sweep" in dvc_yaml:  # the data-efficiency sweep: one member per (source, budget, draw)
        params = yaml.safe_load((REPO / "params.yaml").read_text())
        split = params["split"]
        expected = len(split["sources"]) * len(split["budgets"]) * split["draws"]
        sweep = graph.independent_groups()["sweep"]
        assert len(sweep) == expected
        # The SFT -> FVS -> eval chain has more stages behind it than a member, so it starts first.
        depth = graph.depth()
        assert min(depth[s] for s in ("sft", "fvs", "eval")) > max(depth[m] for m in sweep)


@pytest.mark.parametrize("runner", ["threads", "dask"])
def test_independent_stages_run_at_once_and_the_rest_in_dag_order(tmp_path, prefect_harness, runner):
    root = tiny_repo(tmp_path, MATRIX_STAGES, {"max_workers": 4, "dask": {"address": "", "n_workers": 2}})
    cfg = load_params(root / "params.yaml").orchestration
    out = study.with_options(task_runner=task_runner(cfg, runner))(root=str(root), record=False)
    assert all(r["ran"] for r in out["stages"].values())
    spans = {p.stem: json.loads(p.read_text()) for p in (root / "out").glob("*-*.json")}
    assert len(spans) == 4
    members = [r for stage, r in out["stages"].items() if stage.startswith("member@")]
    workers = {r["worker"] for r in members}
    if runner == "dask":  # the members ran in both worker processes of the LocalCluster, not in the flow's
        assert len(workers) == 2 and f"{socket.gethostname()}:{os.getpid()}" not in workers
    else:  # all four threads at once: every member started before the first one ended
        assert max(start for start, _ in spans.values()) < min(end for _, end in spans.values())
    # Collect ran after every member.
    assert (root / "out/all").read_text() == "4"
    assert (root / "out/all").stat().st_mtime >= max(end for _, end in spans.values())
    # DVC recorded every stage: a second flow run finds them all up to date.
    again = study.with_options(task_runner=task_runner(cfg, "threads"))(root=str(root), record=False)
    assert not any(r["ran"] for r in again["stages"].values())
    assert "up to date" in dvc("status", cwd=root).stdout or dvc("status", cwd=root).stdout.strip() == ""


def test_an_up_to_date_stage_gets_no_task_and_a_stale_one_reruns_with_everything_below_it(tmp_path,
                                                                                          prefect_harness):
    root = tiny_repo(tmp_path, MATRIX_STAGES, {"max_workers": 4})
    cfg = load_params(root / "params.yaml").orchestration

    def flow(**kw) -> dict:
        return study.with_options(task_runner=task_runner(cfg, "threads"))(root=str(root), record=False,
                                                                         **kw)["stages"]

    flow()
    assert all(r == {"stage": s, "ran": False, "seconds": 0.0, "worker": None} for s, r in flow().items())
    # A new prepare command: `dvc status` lists only prepare, but everything below it reads its output.
    prepare = MATRIX_STAGES["prepare"]["cmd"].replace("'w')", "'w').write('2')")
    stages = {**MATRIX_STAGES, "prepare": {**MATRIX_STAGES["prepare"], "cmd": prepare}}
    (root / "dvc.yaml").write_text(yaml.safe_dump({"stages": stages}, sort_keys=False))
    assert all(r["ran"] for r in flow().values())
    forced = flow(force=["member@a-0"])  # a new span file, so collect's input changes too
    assert [s for s, r in forced.items() if r["ran"]] == ["member@a-0", "collect"]
    assert all(r["worker"] is None for s, r in forced.items() if s not in ("member@a-0", "collect"))
    with pytest.raises(StudyFailed, match="force: member@c-0 is not a stage of .*member@a-0"):
        flow(force=["member@c-0"])


CHAIN_STAGES = {  # prepare -> (two members, and a chain of three) -> collect
    "prepare": MATRIX_STAGES["prepare"],
    "member": {"matrix": {"draw": [0, 1]}, "cmd": sleeper("m-${item.draw}", 6.0),
               "deps": ["out/prep"], "outs": ["out/m-${item.draw}.json"]},
    **{f"chain{k}": {"cmd": sleeper(f"chain-{k}", 0.5), "outs": [f"out/chain-{k}.json"],
                     "deps": ["out/prep" if k == 1 else f"out/chain-{k - 1}.json"]} for k in (1, 2, 3)},
    "collect": {"cmd": f"{PY} -c \"open('out/all', 'w')\"",
                "deps": ["out/m-0.json", "out/m-1.json", "out/chain-3.json"], "outs": ["out/all"]},
}


def test_a_stage_starts_when_its_inputs_are_done_longest_path_first(tmp_path, prefect_harness):
    """Two workers: the chain (3 stages behind its first) takes a worker before the members (1 behind
    them) take both; when a worker frees up the next chain stage goes before the waiting member, without
    waiting for the running one."""
    root = tiny_repo(tmp_path, CHAIN_STAGES, {"max_workers": 2})
    cfg = load_params(root / "params.yaml").orchestration
    out = study.with_options(task_runner=task_runner(cfg, "threads"))(root=str(root), record=False)
    assert all(r["ran"] for r in out["stages"].values())
    span = {p.stem: json.loads(p.read_text()) for p in (root / "out").glob("*.json")}
    first, second = sorted(("m-0", "m-1"), key=lambda m: span[m][0])
    # chain1 and one member took the two workers; when chain1 ended, chain2 went before the other member
    assert span["chain-1"][0] < span[second][0] and span["chain-2"][0] < span[second][0]
    assert span["chain-2"][0] < span[first][1]  # no step waits for the member still running
    assert (root / "out/all").stat().st_mtime >= max(end for _, end in span.values())


FAILING_STAGES = {
    "ok": {"cmd": f"{PY} -c \"open('ok.txt', 'w')\"", "outs": ["ok.txt"]},
    "broken": {"cmd": f"{PY} -c \"import sys; print('loading the corpus'); "
                      f"sys.exit('error: the corpus is gone (exit 3)')\"",
               "deps": ["ok.txt"], "outs": ["broken.txt"]},
    "after": {"cmd": f"{PY} -c \"open('after.txt', 'w')\"", "deps": ["broken.txt"], "outs": ["after.txt"]},
    "flaky": {"cmd": f"{PY} -c \"import os, sys; "
                     f"n = int(open('tries').read()) if os.path.exists('tries') else 0; "
                     f"open('tries', 'w').write(str(n + 1)); sys.exit(1 if n < 1 else 0)\" && "
                     f"{PY} -c \"open('flaky.txt', 'w')\"",
              "outs": ["flaky.txt"]},
}


def task_runs(flow_run_name: str) -> dict:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterName

    with get_client(sync_client=True) as client:
        by_name = FlowRunFilter(name=FlowRunFilterName(any_=[flow_run_name]))
        (flow_run,) = client.read_flow_runs(flow_run_filter=by_name)
        runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id={"any_": [flow_run.id]}))
    return {r.name: r for r in runs}


def test_a_failing_stage_is_retried_then_fails_the_study_naming_the_stage_and_its_log(tmp_path,
                                                                                    prefect_harness):
    root = tiny_repo(tmp_path, FAILING_STAGES, {"retries": 2, "retry_delay_s": 0.1})
    cfg = load_params(root / "params.yaml").orchestration
    flow_run_name = f"failing-{time.time_ns()}"
    flow = study.with_options(task_runner=task_runner(cfg, "threads"), flow_run_name=flow_run_name)
    start = time.perf_counter()
    with pytest.raises(StudyFailed) as info:
        flow(root=str(root), record=False)
    message = str(info.value)
    assert "stage 'broken' failed (dvc exit status" in message
    assert "error: the corpus is gone (exit 3)" in message and "loading the corpus" in message
    assert str(root / "data/logs/broken.log") in message
    assert "not run because an upstream stage failed: after" in message
    # Retries: 1 + 2 attempts of the broken stage, each in its log, with the backoff 0.1 s then 0.2 s.
    runs = task_runs(flow_run_name)
    assert runs["broken"].run_count == 3 and runs["broken"].state.is_failed()
    assert (root / "data/logs/broken.log").read_text().count("== attempt ") == 3
    assert "== attempt 3 " in (root / "data/logs/broken.log").read_text()
    assert time.perf_counter() - start >= 0.3
    # The flaky stage failed once and passed on its retry: a failure stops only its downstream stages.
    assert runs["flaky"].run_count == 2 and runs["flaky"].state.is_completed()
    assert (root / "flaky.txt").exists() and (root / "ok.txt").exists() and not (root / "after.txt").exists()
    assert "after" not in runs  # never submitted


# --- the smoke study -------------------------------------------------------------------------------

def lock(root: Path) -> dict:
    return yaml.safe_load((root / "dvc.lock").read_text())["stages"]


def without_hashes(entries: list[dict]) -> list[str]:
    return sorted(e["path"] for e in entries)


@pytest.mark.slow
@pytest.mark.xdist_group("study-chain")  # tests/conftest.py: runs first, on one worker
def test_the_flow_runs_every_stage_and_fans_out_on_dask(smoke_study):
    root = smoke_study.root
    graph = stage_graph(root)
    assert set(smoke_study.result["stages"]) == set(graph.order)
    assert all(r["ran"] for r in smoke_study.result["stages"].values())  # a fresh copy: everything ran
    assert set(lock(root)) == set(graph.order)
    for stage in graph.order:
        for out in lock(root)[stage].get("outs", []):
            assert (root / out["path"]).exists(), f"{stage}: {out['path']} missing"
    sweep = graph.independent_groups()["sweep"]
    for member in sweep:
        assert (root / "data/sweep" / member.split("@")[1] / "metrics.json").is_file()
    # The matrix groups fanned out: the members of each (the synth and embed shards, the sweep) ran on
    # both worker processes of the LocalCluster.
    groups = graph.independent_groups()
    assert len(groups["synth"]) == len(groups["embed"]) == 3  # params.yaml's shards
    for name in ("synth", "embed", "sweep"):
        assert len({smoke_study.result["stages"][m]["worker"] for m in groups[name]}) == 2, name
    print(f"smoke: study flow on 2 Dask workers {smoke_study.seconds:.1f} s")


@pytest.mark.slow
def test_the_flow_leaves_the_dvc_lock_dvc_repro_leaves(smoke_study, tmp_path):
    """DVC takes the flow's dvc.lock as its own; the flow over an up-to-date tree runs nothing; and a
    plain `dvc repro` of the data stages writes the same lock entries, hashes included, and the same
    bytes."""
    root = smoke_study.root
    before = (root / "dvc.lock").read_bytes()
    assert "Running stage" not in dvc("repro", cwd=root).stdout
    assert "Data and pipelines are up to date" in dvc("status", cwd=root).stdout
    assert (root / "dvc.lock").read_bytes() == before

    copy = smoke_study.copy(tmp_path / "repo")
    cfg = load_params(copy / "params.yaml").orchestration
    again = study.with_options(task_runner=task_runner(cfg, "threads"))(root=str(copy), record=False)
    assert not any(r["ran"] for r in again["stages"].values())
    assert (copy / "dvc.lock").read_bytes() == before

    out = dvc("repro", "--force", "split", cwd=copy).stdout  # DVC's own walk: synth -> ingest -> split
    walk = (*stage_graph(copy).independent_groups()["synth"], "ingest", "split")
    assert all(f"Running stage '{s}'" in out for s in walk), out
    flow_lock, dvc_lock = lock(root), lock(copy)
    for stage in walk:
        a, b = flow_lock[stage], dvc_lock[stage]
        # the same command, params and inputs (hashes included: ingest's are synth's logs, byte for byte)
        assert (a["cmd"], a.get("params"), a["deps"]) == (b["cmd"], b.get("params"), b["deps"]), stage
        # the same outputs; synth's and ingest's directories hold their reports' timings, split's are equal
        assert without_hashes(a["outs"]) == without_hashes(b["outs"]), stage
    assert flow_lock["split"]["outs"] == dvc_lock["split"]["outs"]
    for path in ("data/windows/windows.parquet", "data/splits/manifest.json"):
        assert (copy / path).read_bytes() == (root / path).read_bytes(), path


@pytest.mark.slow
def test_the_study_registers_its_fvs_model_as_the_first_champion(smoke_study):
    from mlflow.tracking import MlflowClient

    from stages.lib.tracking import tracking_uri

    root = smoke_study.root
    cfg = load_params(root / "params.yaml").orchestration.registry
    client = MlflowClient(tracking_uri=tracking_uri(root))
    champion = client.get_model_version_by_alias(cfg.model_name, cfg.alias)
    assert champion.tags["variant"] in ("fvs-mlp", "fvs-transformer")
    assert smoke_study.result["decision"] == champion.tags["champion.decision"]
    assert "first version" in smoke_study.result["decision"]
    model_metrics = json.loads((root / "data/models" / champion.tags["variant"] / "metrics.json").read_text())
    assert champion.run_id == model_metrics["mlflow_run_id"]
    # Chosen on validation (the figure the fvs stage recorded with each model), never on test.
    val = {v: json.loads((root / "data/models" / v / "metrics.json").read_text())["val"]["ade@6.4s"]
           for v in FVS_VARIANTS}
    assert champion.tags["variant"] == min(val, key=val.__getitem__)
    assert champion.tags["decided_on"] == "val/ade@6.4s"
    assert float(champion.tags["val_ade_6.4s"]) == pytest.approx(min(val.values()), abs=1e-6)
    methods = json.loads((root / "data/eval/metrics.json").read_text())["methods"]
    test = methods[champion.tags["variant"]]["k1"]["ade@6.4s"]["mean"]
    assert float(champion.tags["test_ade_6.4s"]) == pytest.approx(test, abs=1e-6)  # logged, for information


def test_a_stage_failure_survives_the_trip_back_from_a_dask_worker():
    """Dask pickles a task's exception in the worker process; the flow must get the same message."""
    import pickle

    from pipeline.dvc import StageFailed

    failed = StageFailed("sft", 1, Path("data/logs/sft.log"), ["Traceback ...", "AttributeError: x"])
    again = pickle.loads(pickle.dumps(failed))
    assert str(again) == str(failed)
    assert (again.stage, again.returncode, again.tail) == ("sft", 1, failed.tail)
