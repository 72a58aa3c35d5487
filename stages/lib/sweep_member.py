"""One trained member of the data-efficiency sweep (stages.sweep, the stage's entry point, decides
whether it runs and imports this module; this one imports no stage module)."""

from __future__ import annotations

import fcntl
import hashlib
import json
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from stages.lib.catalog import BASE
from stages.lib.common import StageError, write_json
from stages.lib.mlflow_scores import metrics_on_test
from stages.lib.runs import METRICS_FILE, init_from, load_inputs, split_windows, train_model
from stages.lib.tracking import TrackedRun, Tracker
from truckvla.config import Params
from truckvla.device import torch_device, torch_threads
from truckvla.evaluation import ExpertMethods, balanced_windows, k1_scores


def sweep_key(p: Params, data_hash: str) -> str:
    """Identifies one sweep: same params and data -> the same parent run."""
    spec = {
        "profile": p.profile,
        "split": asdict(p.split),
        "expert": asdict(p.expert),
        "train": asdict(p.sft.train),
        "eval": asdict(p.eval),
        "data": data_hash,
    }
    return hashlib.md5(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def parent_run_id(tracker, key: str, params: dict) -> str:
    """The sweep's parent run, created by the first member; a file lock keeps two members started
    together on this machine from both creating it."""
    lock = Path(tempfile.gettempdir()) / f"truckvla-sweep-{key}.lock"
    with lock.open("w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        found = tracker.runs(f"tags.`sweep.key` = '{key}' and tags.stage = 'sweep-parent'")
        if found:
            return found[0].info.run_id
        parent = tracker.start_run("sweep", params=params, tags={"stage": "sweep-parent", "sweep.key": key})
        parent.client.set_terminated(parent.run_id, status="FINISHED")
        return parent.run_id


def train_member(p: Params, source: str, budget: int, draw: int, out_dir: Path) -> dict:
    start = time.perf_counter()
    torch_device(p.compute.device)  # refuse an unusable device before any work
    inputs = load_inputs()
    try:
        scenarios = inputs.manifest["budgets"][source][str(budget)][draw]
    except (KeyError, IndexError):
        raise StageError(
            f"the split manifest has no budget subset {source}/{budget}/draw {draw}: re-run "
            "the split stage (dvc repro split)"
        ) from None
    test, _short = balanced_windows(split_windows(inputs, "test", "test"), p.eval.windows_per_scenario)
    tracker = Tracker(p.profile)
    key = sweep_key(p, inputs.data_tags["data.hash"])
    parent = parent_run_id(
        tracker,
        key,
        {
            "profile": p.profile,
            "sources": list(p.split.sources),
            "budgets": list(p.split.budgets),
            "draws": p.split.draws,
        },
    )
    name = f"sweep-{out_dir.name}"
    expert, init_id = init_from(BASE.directory, p.expert, inputs.cache.dim, BASE.hint)
    summary = train_model(
        name,
        stage="sweep",
        params=p,
        train_cfg=p.sft.train,
        expert=expert,
        init=init_id,
        train=split_windows(inputs, source, "train", scenario_ids=scenarios),
        val=split_windows(inputs, source, "val"),
        inputs=inputs,
        tracker=tracker,
        parent_run_id=parent,
        out_dir=out_dir,
    )
    with torch_threads(p.sft.train.threads):  # as the member trained: two members share the cores
        test_scores = k1_scores(ExpertMethods(expert, plain=name), test, inputs.cache, p.eval.seeds)[name]
    summary.update(
        source=source,
        budget=budget,
        draw=draw,
        scenarios=scenarios,
        sweep_key=key,
        parent_run_id=parent,
        test=test_scores,
        test_windows=len(test),
        member_wall_s=round(time.perf_counter() - start, 2),
    )
    write_json(out_dir / METRICS_FILE, summary)
    tracked = TrackedRun(tracker.client, summary["mlflow_run_id"])
    tracked.log_metrics(metrics_on_test({"k1": test_scores}), p.sft.train.steps)
    tracked.set_tags({"sweep.source": source, "sweep.budget": str(budget), "sweep.draw": str(draw)})
    tracked.flush()
    ade = test_scores["ade@6.4s"]
    print(
        f"sweep {out_dir.name}: test ADE@6.4s {ade['mean']:.3f} +- {ade['std']:.3f} m "
        f"({summary['member_wall_s']} s)"
    )
    return json.loads((out_dir / METRICS_FILE).read_text())
