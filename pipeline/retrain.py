"""Scheduled retraining on new drive logs.

  python -m pipeline.retrain serve [--root DIR]   serve the deployment on orchestration.retrain.cron
  python -m pipeline.retrain run [--root DIR]     one retraining run now

New MCAP logs are dropped as `<drop_dir>/<corpus>/<name>.mcap` for a training corpus (car, targeted,
general). Each is checked the way ingest reads it (topics, metadata, at least one usable window), for
the ego vehicle its corpus expects and for a scenario id no corpus has yet — a test scenario must never
be trained on. A log that passes moves to `<accepted_dir>/<corpus>/`, which ingest reads as extra
logs of that corpus (the test corpus is never extended); one that fails moves to
`<quarantine_dir>/<corpus>/` beside a `<name>.reason.json`, and the run goes on.

The accepted logs are versioned data: `<accepted_dir>` is tracked by DVC (`data/retrain.dvc`) and is a
declared dep of ingest in dvc.yaml. The flow runs `dvc add` on it, reruns the study through DVC (which
finds ingest stale by itself and decides the rest), lets the registry decide on the new FVS model
(pipeline/registry.py: on validation, never test), and pushes the data to the DVC remote of
.dvc/config (default: the directory `../truckvla-dvc-storage` beside the checkout; override with
`dvc remote modify --local storage url <dir or URL>`). The tree is then pinned by committing the
two files it changed: `git add dvc.lock data/retrain.dvc && git commit` (the returned `pin`); a clone
of that commit reproduces the retrained study with `dvc pull`.
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from prefect import flow, get_run_logger, task

from pipeline.dvc import run_dvc
from pipeline.flows import study, study_params, task_runner
from stages.lib import paths
from truckvla.config import Params

DEPLOYMENT = "scheduled-retraining"
CORPUS_VEHICLE = {"car": "car", "targeted": "truck", "general": "truck"}  # training corpus -> ego vehicle
PENDING = ".accepted-pending.json"  # in the drop dir: accepted logs no successful run has ingested yet


@dataclass
class Intake:
    accepted: list[dict] = field(default_factory=list)  # {"file" (under accepted_dir), "corpus", "scenarios"}
    quarantined: list[dict] = field(default_factory=list)  # {"file", "quarantined_as", "reason", "at"}


def read_pending(path: Path) -> list[dict]:
    return json.loads(path.read_text()) if path.is_file() else []


def known_scenarios(root: Path, pending: list[dict]) -> dict[str, str]:
    """scenario id -> corpus, for every scenario already ingested or accepted."""
    import pyarrow.parquet as pq

    known: dict[str, str] = {}
    windows = root / paths.WINDOWS
    if windows.is_file():
        table = pq.read_table(windows, columns=["scenario_id", "corpus"])
        known.update(zip(table.column("scenario_id").to_pylist(), table.column("corpus").to_pylist(),
                         strict=True))
    for log in pending:
        known.update(dict.fromkeys(log["scenarios"], log["corpus"]))
    return known


def known_files(root: Path) -> set[tuple[str, str]]:
    """(corpus, file name) of every ingested log: ingest reads one log per file name and corpus."""
    import pyarrow.parquet as pq

    windows = root / paths.WINDOWS
    if not windows.is_file():
        return set()
    table = pq.read_table(windows, columns=["corpus", "source_file"])
    return {(c, Path(f).name) for c, f in zip(table.column("corpus").to_pylist(),
                                               table.column("source_file").to_pylist(), strict=True)}


def check_log(path: Path, corpus: str | None, params: Params,
              known: dict[str, str]) -> tuple[str | None, set]:
    """(why the log cannot join `corpus`, or None; its scenario ids)."""
    from stages.lib.ingest import ingest_file

    if corpus not in CORPUS_VEHICLE:
        return (f"not in a training corpus directory ({', '.join(CORPUS_VEHICLE)}): new logs never join "
                "the test corpus"), set()
    try:
        found, _warnings, _size = ingest_file((str(path), corpus, params.ingest))
    except Exception as e:  # a log the reader does not even recognise must not stop the run
        return f"ingest could not read it: {type(e).__name__}: {e}", set()
    if not found.rows:
        reasons = "; ".join(r.reason for r in found.rejections) or "no prediction windows"
        return f"ingest rejected it: {reasons}", set()
    scenarios = {row["scenario_id"] for row in found.rows}
    vehicles = {row["vehicle"] for row in found.rows}
    if vehicles != {CORPUS_VEHICLE[corpus]}:
        expected = CORPUS_VEHICLE[corpus]
        return f"ego vehicle {sorted(vehicles)} does not match corpus {corpus} ({expected})", scenarios
    clashes = sorted(s for s in scenarios if s in known)
    if clashes:
        return f"scenario {clashes[0]} is already in corpus {known[clashes[0]]}", scenarios
    return None, scenarios


def quarantine(path: Path, corpus: str | None, reason: str, quarantine_dir: Path) -> dict:
    target_dir = quarantine_dir / (corpus or "unsorted")
    target_dir.mkdir(parents=True, exist_ok=True)
    target = target_dir / path.name
    shutil.move(str(path), target)
    record = {"file": str(path), "quarantined_as": str(target), "reason": reason,
              "at": datetime.now(UTC).isoformat(timespec="seconds")}
    (target_dir / f"{path.name}.reason.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


@task(name="take-in-new-logs")
def take_in_new_logs(root: str) -> Intake:
    """Move every log of the drop directory to the accepted or the quarantine directory."""
    logger = get_run_logger()
    root_path = Path(root)
    params = study_params(root)
    cfg = params.orchestration.retrain
    drop, accepted_dir = root_path / cfg.drop_dir, root_path / cfg.accepted_dir
    quarantine_dir = root_path / cfg.quarantine_dir
    pending_file = drop / PENDING
    pending = read_pending(pending_file)
    known, names = known_scenarios(root_path, pending), known_files(root_path)
    intake = Intake()
    for path in sorted(drop.rglob("*.mcap")) if drop.is_dir() else []:
        relative = path.relative_to(drop)
        corpus = relative.parts[0] if len(relative.parts) == 2 else None
        reason, scenarios = check_log(path, corpus, params, known)
        target = accepted_dir / str(corpus) / path.name
        if reason is None and target.exists():
            reason = f"a log named {path.name} was already accepted into {corpus}"
        if reason is None and (corpus, path.name) in names:
            reason = f"a log named {path.name} is already in corpus {corpus}: give it its own file name"
        if reason is not None:
            intake.quarantined.append(quarantine(path, corpus, reason, quarantine_dir))
            logger.warning("quarantined %s: %s", relative, reason)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(path), target)
        known.update(dict.fromkeys(scenarios, corpus))
        log = {"file": str(target.relative_to(root_path)), "corpus": corpus, "scenarios": sorted(scenarios)}
        intake.accepted.append(log)
        pending.append(log)
        pending_file.parent.mkdir(parents=True, exist_ok=True)
        pending_file.write_text(json.dumps(pending, indent=2) + "\n")  # at once: survives a crash
        logger.info("accepted %s into corpus %s", relative, corpus)
    return intake


def dvc_file(accepted_dir: str) -> str:
    """The DVC file that versions the accepted logs (committed to git)."""
    return f"{accepted_dir.rstrip('/')}.dvc"


@task(name="version-accepted-logs")
def version_accepted_logs(root: str, accepted_dir: str) -> None:
    """`dvc add` the accepted logs: data/retrain.dvc records their hash, the DVC cache holds them."""
    Path(root, accepted_dir).mkdir(parents=True, exist_ok=True)
    run_dvc(root, "add", "--quiet", accepted_dir)


@task(name="push-data")
def push_data(root: str) -> None:
    """Every DVC-tracked file of the study (accepted logs and stage outputs) to the default remote."""
    hint = ("the DVC remote is configured in .dvc/config (`dvc remote list`); set one with `dvc remote add "
            "-d storage <dir or URL>`, or move it with `dvc remote modify --local storage url ...`")
    run_dvc(root, "push", "--quiet", hint=hint)


@flow(name="truckvla-retrain")
def retrain(root: str = ".") -> dict:
    """Take in new logs and, if any were accepted, version them, rerun the study through DVC, let the
    registry decide, and push the data to the DVC remote."""
    logger = get_run_logger()
    root = str(Path(root).resolve())
    params = study_params(root)
    cfg = params.orchestration.retrain
    intake = take_in_new_logs(root)
    pending_file = Path(root) / cfg.drop_dir / PENDING
    pending = read_pending(pending_file)  # this run's logs and any a failed earlier run left
    if not pending:
        logger.info("no new logs (%d quarantined): nothing to retrain", len(intake.quarantined))
        return {"accepted": [], "quarantined": intake.quarantined, "decision": None, "pin": None}
    version_accepted_logs(root, cfg.accepted_dir)
    runner = task_runner(params.orchestration)
    out = study.with_options(task_runner=runner)(root=root)
    push_data(root)
    pending_file.unlink()
    pin = (f"git add dvc.lock {dvc_file(cfg.accepted_dir)} && "
           f"git commit -m 'retrain on {len(pending)} new logs'")
    logger.info("retrained on %d new logs: %s; data pushed to the DVC remote; pin it with: %s", len(pending),
                out["decision"], pin)
    return {"accepted": pending, "quarantined": intake.quarantined, "decision": out["decision"], "pin": pin}


def deployment(root: str | Path):
    """The retraining flow as a deployment on the cron schedule of params.yaml."""
    from prefect.schedules import Cron

    cfg = study_params(root).orchestration.retrain
    return retrain.to_deployment(
        name=DEPLOYMENT,
        schedule=Cron(cfg.cron, timezone=cfg.timezone),
        parameters={"root": str(Path(root).resolve())},
        description="Take in new drive logs, rerun the study through DVC, move the champion if better",
    )


def main(argv: list[str] | None = None) -> int:
    from prefect import serve

    parser = argparse.ArgumentParser(prog="python -m pipeline.retrain", description=__doc__.split("\n")[0])
    parser.add_argument("command", choices=("serve", "run"))
    parser.add_argument("--root", default=".", help="the repository (default: the current directory)")
    args = parser.parse_args(argv)
    if args.command == "serve":
        serve(deployment(args.root))
    else:
        print(json.dumps(retrain(root=args.root), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
