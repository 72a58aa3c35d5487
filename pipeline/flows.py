"""The study as a Prefect flow: one task per DVC stage, in the stage graph's order.

  python -m pipeline.flows study [--profile smoke] [--task-runner threads|dask] [--root DIR]

Each task runs `dvc --wait-for-lock repro --single-item <stage>` (pipeline/dvc.py), so DVC decides
what is stale and the flow leaves the same `dvc.lock` as `dvc repro`. The stages and their edges come
from DVC itself. A stage starts as soon as every stage it depends on has finished, with as many stage
tasks in flight as the task runner has workers (threads, or a Dask cluster through prefect-dask;
`orchestration` in params.yaml; docs/cluster.md): the synth and embed shards run side by side, and the
sweep's members fill the workers around the SFT -> FVS -> eval chain instead of waiting for it. Among
ready stages the one with the longest path still behind it starts first. Failed tasks are retried with
exponential backoff; a failure names the stage and quotes the end of its log (`orchestration.log_dir`),
and only the stages downstream of it are not run.
At the end the study is recorded in MLflow (a `study-flow` run with the eval metrics, dvc.lock and
the report as artifacts) and its FVS policy is registered as an MLflow Model (pipeline/registry.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import socket
import sys
import time
from contextlib import closing
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.context import FlowRunContext
from prefect.futures import as_completed
from prefect.runtime import task_run
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.tasks import exponential_backoff

from pipeline.dvc import StageFailed, repro, stage_graph, stale_stages
from stages.lib import paths
from truckvla import numerics
from truckvla.config import PROFILES, OrchestrationConfig, Params, load_params


class StudyFailed(RuntimeError):
    """One or more stages failed; the message holds each failed stage's own message."""


def study_params(root: str | Path) -> Params:
    return load_params(Path(root) / "params.yaml")


def set_profile(root: str | Path, profile: str) -> None:
    """Point params.yaml's `profile:` at `profile` (what `dvc exp run -S profile=...` does), keeping the
    rest of the file as it is. DVC reads the profile from the file, so the flow has to as well."""
    path = Path(root) / "params.yaml"
    text = path.read_text()
    new, n = re.subn(r"^profile:[^\n#]*", f"profile: {profile}", text, count=1, flags=re.M)
    if n != 1:
        raise ValueError(f"{path}: no top-level `profile:` key")
    if new != text:
        path.write_text(new)


def task_runner(cfg: OrchestrationConfig, kind: str | None = None):
    """The flow's task runner: a thread pool, or a Dask cluster (an existing scheduler at
    `dask.address`, else a LocalCluster of `dask.n_workers` single-threaded worker processes)."""
    kind = kind or cfg.task_runner
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=cfg.max_workers)
    from prefect_dask import DaskTaskRunner

    if cfg.dask.address:
        return DaskTaskRunner(address=cfg.dask.address)
    return DaskTaskRunner(
        cluster_class="distributed.LocalCluster",
        cluster_kwargs={"n_workers": cfg.dask.n_workers, "threads_per_worker": 1, "processes": True,
                        "dashboard_address": None},
    )


def stages_at_once(cfg: OrchestrationConfig, runner) -> int | None:
    """Stage tasks the flow keeps in flight: the runner's workers, so that it, not the runner's queue,
    picks which ready stage starts next (None: an existing Dask cluster gets every ready stage)."""
    if isinstance(runner, ThreadPoolTaskRunner):
        return cfg.max_workers
    return None if cfg.dask.address else cfg.dask.n_workers


@task(name="dvc-repro", task_run_name="{stage}")
def repro_stage(root: str, stage: str, log_dir: str, force: bool = False) -> dict:
    result = repro(root, stage, log_dir, force=force, attempt=task_run.run_count)
    result["worker"] = f"{socket.gethostname()}:{os.getpid()}"  # a Dask worker process, or the flow's
    verb = "ran" if result["ran"] else "up to date"
    get_run_logger().info("stage %s: %s (%.1f s)", stage, verb, result["seconds"])
    return result


@flow(name="truckvla-study")
def study(root: str = ".", force: list[str] | None = None, record: bool = True) -> dict:
    """Every stage of `root/dvc.yaml` through DVC; `force` names stages to rerun even if DVC finds them
    up to date. The stages downstream of a failed one are not run; the others go on. Returns
    {"stages": {stage: result}, "seconds", "decision"}; a stage found up to date has "ran": False and
    "worker": None (no task ran it)."""
    logger = get_run_logger()
    root = str(Path(root).resolve())
    params = study_params(root)
    numerics.apply(root)  # the study's compute.reproducible for every process the flow starts
    cfg = params.orchestration
    graph = stage_graph(root)
    unknown = sorted(set(force or ()) - set(graph.order))
    if unknown:
        raise StudyFailed(f"force: {', '.join(unknown)} is not a stage of {root}/dvc.yaml; its stages: "
                          f"{', '.join(graph.order)}")
    stage_task = repro_stage.with_options(retries=cfg.retries,
                                          retry_delay_seconds=exponential_backoff(cfg.retry_delay_s))
    for group, members in graph.independent_groups().items():
        logger.info("%s: %d members fan out on the task runner", group, len(members))
    limit = stages_at_once(cfg, FlowRunContext.get().task_runner)
    depth, position = graph.depth(), {s: i for i, s in enumerate(graph.order)}
    start = time.perf_counter()
    # One `dvc status` instead of a no-op `dvc repro` per up-to-date stage (about 2 s each): what it
    # finds stale or `force` names runs, and so does everything downstream of those.
    to_run = stale_stages(root) | set(force or ())
    to_run |= {below for stage in to_run for below in graph.downstream_of(stage)}
    results = {s: {"stage": s, "ran": False, "seconds": 0.0, "worker": None}
               for s in graph.order if s not in to_run}
    waiting = sorted(to_run, key=lambda s: (-depth[s], "@" in s, position[s]))
    running: dict = {}  # future -> stage
    failures, not_run = [], []
    while waiting or running:
        for stage in [s for s in waiting if all(u in results for u in graph.upstream[s])]:
            if limit is not None and len(running) >= limit:
                break
            waiting.remove(stage)
            running[stage_task.submit(root, stage, cfg.log_dir, force=stage in (force or ()))] = stage
        with closing(as_completed(list(running))) as finished:
            future = next(finished)
        stage = running.pop(future)
        future.wait()  # sets the final state (a Dask future's state is otherwise read back from the API)
        if future.state.is_completed():
            results[stage] = future.result()
            continue
        error = future.result(raise_on_failure=False)
        failures.append(str(error) if isinstance(error, StageFailed) else f"stage '{stage}': {error!r}")
        below = graph.downstream_of(stage)
        not_run += [s for s in waiting if s in below]
        waiting = [s for s in waiting if s not in below]
    seconds = round(time.perf_counter() - start, 2)
    if failures:
        not_run = sorted(not_run, key=position.__getitem__)
        shown = ", ".join(not_run[:8]) + (f" and {len(not_run) - 8} more" if len(not_run) > 8 else "")
        note = f"\nnot run because an upstream stage failed: {shown}" if not_run else ""
        raise StudyFailed("\n".join(failures) + note)
    logger.info("study: %d stages (%d ran) in %.1f s", len(results),
                sum(r["ran"] for r in results.values()), seconds)
    decision = record_study(root, params, results, seconds) if record else None
    return {"stages": results, "seconds": seconds, "decision": decision}


def record_study(root: str, params: Params, results: dict, seconds: float) -> str:
    """The study's MLflow run (eval and score metrics, dvc.lock, eval and report artifacts) and its
    registered FVS model; returns the registry decision."""
    from pipeline.registry import publish, study_candidate
    from stages.lib.tracking import Tracker, flatten, git_commit, tracking_uri

    logger = get_run_logger()
    tracker = Tracker(params.profile, uri=tracking_uri(root))
    candidate = study_candidate(root)
    with tracker.start_run("study-flow", tags={"stage": "study-flow", **git_commit(root)},
                           params={"orchestration": dataclasses.asdict(params.orchestration),
                                   "numerics": numerics.applied()}) as run:
        run.log_metrics({f"stage_s/{s}": r["seconds"] for s, r in results.items()}, 0)
        run.log_metrics({"study_s": seconds,
                         **{f"candidate/{v}/val_ade_6.4s": s for v, s in candidate.val_scores.items()},
                         **{f"candidate/{v}/test_ade_6.4s": s for v, s in candidate.test_scores.items()}}, 0)
        eval_file = Path(root) / paths.EVAL_METRICS
        if eval_file.is_file():
            methods = json.loads(eval_file.read_text())["methods"]
            run.log_metrics({k: v for k, v in flatten(methods).items() if _is_float(v)}, 0)
            run.log_artifacts(eval_file, "eval")
        score_file = Path(root) / paths.SCORE_METRICS
        if score_file.is_file():  # Truck-PDMS per method: score/<method>.all.<metric>.mean|std
            score = json.loads(score_file.read_text())["methods"]
            run.log_metrics({f"score/{k}": v for k, v in flatten(score).items() if _is_float(v)}, 0)
            run.log_artifacts(score_file, "score")
        run.log_artifacts(Path(root) / "dvc.lock")
        if (Path(root) / paths.REPORT).is_dir():
            run.log_artifacts(Path(root) / paths.REPORT, "report")
        decision = publish(root, tracker.client, params.orchestration.registry, candidate,
                           tags={"study_run_id": run.run_id, "profile": params.profile})
        run.set_tags({"champion.decision": decision.message(), "registry.version": decision.version,
                      "registry.promoted": str(decision.promoted).lower()})
    logger.info(decision.message())
    return decision.message()


def _is_float(value: str) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.flows", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("study", help="run every stage through DVC as a Prefect flow")
    p.add_argument("--root", default=".", help="the repository (default: the current directory)")
    p.add_argument("--profile", choices=PROFILES, help="set params.yaml's profile: first")
    p.add_argument("--task-runner", choices=("threads", "dask"), help="default: orchestration.task_runner")
    p.add_argument("--force", action="append", default=[], metavar="STAGE",
                   help="rerun STAGE even if DVC finds it up to date (repeatable)")
    args = parser.parse_args(argv)
    if args.profile:
        set_profile(args.root, args.profile)
    cfg = study_params(args.root).orchestration
    try:
        runner = task_runner(cfg, args.task_runner)
        out = study.with_options(task_runner=runner)(root=args.root, force=args.force)
    except StudyFailed as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"study finished in {out['seconds']:.1f} s; {out['decision']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
