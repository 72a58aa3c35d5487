"""Training one expert as part of a stage (base, sft, and the sweep's members): inputs, the data of a
split, the MLflow run, and the model directory.

Inputs (each missing one names the stage that makes it):
  data/windows/windows.parquet   (ingest)  poses of every window -> v0, targets T(Y*, v0), metrics
  data/splits/manifest.json      (split)   scenario-disjoint train/val per corpus
  data/cache/shard-<k>/          (embed)   the frozen backbone's context tokens per window, per shard
A model directory data/models/<name>/ holds model.safetensors + config.json (truckvla.expert) and
metrics.json (validation before/after, loss curve, timings, the MLflow run id). Resumable
checkpoints live in data/models/.work/<name>/ while a run trains and are removed when it finishes,
so an interrupted `dvc repro` resumes where it stopped.
"""

from __future__ import annotations

import json
import resource
import shutil
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from stages.lib import paths
from stages.lib.catalog import MODELS_DIR
from stages.lib.common import StageError, write_json
from stages.lib.mlflow_scores import selected_metrics
from stages.lib.tracking import Tracker, data_hashes, git_commit
from stages.lib.windows import WindowSource
from truckvla.cache import ACTIVE_FILE, ContextCache, OnlineContext, read_active, shard_root
from truckvla.config import EmbedConfig, ExpertConfig, Params, TrainConfig
from truckvla.contexts import ContextSource
from truckvla.datasets import WindowSet, WindowTable, read_window_table
from truckvla.device import describe, torch_device
from truckvla.expert import ActionExpert, CheckpointError, load_expert, state_fingerprint
from truckvla.loop import VAL_METRIC, NonFiniteLossError
from truckvla.numerics import applied as numerics_applied
from truckvla.training import train_expert, validate

WINDOWS = paths.WINDOWS
MANIFEST = paths.MANIFEST
CACHE_ROOT = paths.CACHE
MODELS = MODELS_DIR
WORK = MODELS / ".work"
METRICS_FILE = "metrics.json"


@dataclass
class Inputs:
    manifest: dict
    table: WindowTable  # the window table (targets are computed per selected split)
    cache: ContextSource
    backbone_id: str
    data_tags: dict[str, str]  # data.hash and per-input md5s (MLflow tags, resume fingerprint)


def open_cache(root: Path = CACHE_ROOT) -> tuple[ContextSource, dict[str, list[Path]]]:
    """The active backbone's contexts over every embed shard under `root`, and the files that pin them:
    the embed cache, or, when the active backbone is online (active.json "online": true), the backbone
    itself run per batch through truckvla.cache.OnlineContext on data/windows. StageError naming
    `dvc repro embed` when there is neither."""
    try:
        active = read_active(root)
        if not active["online"]:
            directories = active["directories"]
            # The index names every window with the hash of its inputs, so it and backbone.json pin it.
            pins = {"cache_index": [d / "index.parquet" for d in directories],
                    "backbone": [directories[0] / "backbone.json"]}
            return ContextCache(directories), pins
    except (FileNotFoundError, ValueError) as e:
        raise StageError(f"context cache not found ({e}): run the embed stage first (dvc repro embed)"
                         ) from None
    # An online backbone is pinned by active.json (its id and build config) and the windows.
    pins = {"backbone": [shard_root(root, k) / ACTIVE_FILE for k in range(active["shards"])]}
    return online_contexts(root, active), pins


def online_contexts(root: Path, active: dict) -> OnlineContext:
    """The online backbone active.json names, rebuilt from the embed config it records."""
    from truckvla.backbones import build_backbone

    where = shard_root(root, 0) / ACTIVE_FILE
    try:
        backbone = build_backbone(EmbedConfig(**active["build"]))
    except (KeyError, TypeError, ValueError) as e:
        raise StageError(f"{where}: cannot rebuild the online backbone ({e}): re-run the embed stage "
                         "(dvc repro embed)") from None
    if backbone.backbone_id != active["backbone_id"]:
        raise StageError(f"{where} names backbone {active['backbone_id']} but its build config makes "
                         f"{backbone.backbone_id}: re-run the embed stage (dvc repro embed)")
    source = WindowSource(WINDOWS.parent, backbone.input_size)
    return OnlineContext(backbone, source.load, window_ids=source.rows)


def load_inputs() -> Inputs:
    """Check and read the three inputs."""
    if not WINDOWS.is_file():
        raise StageError(f"{WINDOWS} not found: run the ingest stage first (dvc repro ingest)")
    if not MANIFEST.is_file():
        raise StageError(f"{MANIFEST} not found: run the split stage first (dvc repro split)")
    source, pins = open_cache()
    manifest = json.loads(MANIFEST.read_text())
    table = read_window_table(WINDOWS)
    tags = data_hashes({"windows": WINDOWS, "splits": MANIFEST, **pins})
    return Inputs(manifest, table, source, source.backbone_id, tags)


def split_windows(inputs: Inputs, corpus: str, side: str, scenario_ids: list[str] | None = None) -> WindowSet:
    """The cached windows of manifest corpora[corpus][side] (or of the given scenarios), with targets;
    windows the cache lacks (see the embed report) are left out."""
    if scenario_ids is None:
        try:
            scenario_ids = inputs.manifest["corpora"][corpus][side]
        except KeyError:
            raise StageError(
                f"{MANIFEST} has no split {corpus}.{side}: re-run the split stage (dvc repro split)"
            ) from None
    windows = inputs.table.select(scenario_ids, window_filter=inputs.cache.__contains__)
    if len(windows) == 0:
        raise StageError(
            f"no cached windows for {corpus}.{side} ({len(scenario_ids)} scenarios): check the "
            "ingest report and re-run the embed stage (dvc repro embed)"
        )
    return windows


def new_expert(cfg: ExpertConfig, context_dim: int, seed: int) -> ActionExpert:
    """A freshly initialized expert; the initialization is a function of `seed` only."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ActionExpert(cfg, context_dim)


def init_from(
    model_dir: Path, cfg: ExpertConfig, context_dim: int, stage_hint: str
) -> tuple[ActionExpert, str]:
    """An expert initialized from a saved model; StageError naming the stage or both shapes."""
    expert = ActionExpert(cfg, context_dim)
    try:
        load_expert(model_dir, expected=expert, stage_hint=stage_hint)
    except CheckpointError as e:
        raise StageError(str(e)) from None
    return expert, f"{model_dir.name}:{state_fingerprint(expert.state_dict())}"


def load_trained_expert(directory: Path, context_dim: int, stage_hint: str) -> tuple[ActionExpert, dict]:
    """A saved expert rebuilt from its own config.json (not today's params) and its inference settings;
    StageError naming the stage to run when it is missing, unfit for the context cache or too old."""
    try:
        expert, config = load_expert(directory, stage_hint=stage_hint)
    except CheckpointError as e:
        raise StageError(str(e)) from None
    if expert.context_dim != context_dim:
        raise StageError(f"{directory}: trained on contexts of width {expert.context_dim}, the active "
                         f"context cache has {context_dim}: re-run {stage_hint}")
    settings = config.get("inference")
    if settings is None:
        raise StageError(f"{directory}/config.json has no 'inference' settings (written before they were "
                         f"saved with each model): re-run {stage_hint}")
    if settings["sample_steps"] != expert.cfg.sample_steps:
        raise StageError(f"{directory}/config.json: inference.sample_steps {settings['sample_steps']} is not "
                         f"the expert's own {expert.cfg.sample_steps}: re-run {stage_hint}")
    return expert, settings


def inference_settings(expert: ActionExpert) -> dict:
    """What sampling a trained expert needs besides its weights (saved in its config.json; eval uses it)."""
    return {"sample_steps": expert.cfg.sample_steps}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def train_model(
    name: str,
    *,
    stage: str,
    params: Params,
    train_cfg: TrainConfig,
    expert: ActionExpert,
    init: str,
    train: WindowSet,
    val: WindowSet,
    inputs: Inputs,
    tracker: Tracker | None,
    extra_val: dict[str, WindowSet] | None = None,
    parent_run_id: str | None = None,
    out_dir: Path | None = None,
    progress: bool = True,
) -> dict:
    """Train one model, track it as one MLflow run and write data/models/<name>/; returns its summary
    (also written as metrics.json). `extra_val` sets are evaluated with the selected weights (same
    seeded noise), e.g. Base on truck windows."""
    device = torch_device(params.compute.device)
    out_dir = out_dir or MODELS / name
    work_dir = WORK / name
    shutil.rmtree(out_dir, ignore_errors=True)
    run_params = {
        "model": name,
        "stage": stage,
        "init": init.split(":")[0],
        "profile": params.profile,
        "expert": asdict(params.expert),
        "train": asdict(train_cfg),
        "n_train_windows": len(train),
        "n_val_windows": len(val),
        "n_train_scenarios": len(set(train.scenario_ids)),
        "n_params": expert.n_params(),
        "context_tokens": inputs.cache.n_tokens,
        "context_dim": inputs.cache.dim,
        "backbone": inputs.backbone_id,
        "device": describe(device),
        "numerics": numerics_applied(),  # the CPU kernel caps (compute.reproducible; truckvla.numerics)
        "amp": params.compute.amp,
    }
    tags = {"stage": stage, "model": name, **git_commit(), **inputs.data_tags}
    tracked = tracker and tracker.start_run(name, params=run_params, tags=tags, parent_run_id=parent_run_id)
    with tracked or nullcontext() as run:
        val = val.spread(train_cfg.val_max_windows)
        start = time.perf_counter()
        try:
            result = train_expert(
                expert,
                train,
                val,
                inputs.cache,
                train_cfg,
                out_dir,
                work_dir=work_dir,
                init=init,
                fingerprint_extra=inputs.data_tags,
                meta={"model": name, "backbone": inputs.backbone_id,
                      "inference": inference_settings(expert)},
                log=run,
                progress=progress,
                desc=name,
                device=device,
                amp=params.compute.amp,
            )
            extra = {}
            for key, windows in (extra_val or {}).items():
                extra[key] = validate(
                    expert,
                    windows.spread(train_cfg.val_max_windows),
                    inputs.cache,
                    train_cfg.val_seed,
                    train_cfg.val_samples,
                )
                if run:
                    run.log_metrics({f"{key}/{k}": v for k, v in extra[key].items()}, result.best_step)
        except NonFiniteLossError as e:
            raise StageError(f"{name}: {e}") from None
        wall = time.perf_counter() - start
        summary = {
            "model": name,
            "init": init,
            "steps": train_cfg.steps,
            "batch_size": train_cfg.batch_size,
            "n_params": expert.n_params(),
            "n_train_windows": len(train),
            "n_val_windows": len(val),
            "best_step": result.best_step,
            "val": result.best_val,
            "init_val": result.history[0],
            "final_val": result.final_val,
            **{key: value for key, value in extra.items()},
            "history": result.history,
            "losses": result.losses,
            "wall_s": round(wall, 2),
            "train_s": round(result.train_s, 2),
            "steps_per_s": round(result.steps_per_s(train_cfg.steps - (result.resumed_from or 0)), 2),
            "resumed_from": result.resumed_from,
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "device": run_params["device"],
            "numerics": run_params["numerics"],
            "mlflow_run_id": run.run_id if run else None,
        }
        write_json(out_dir / METRICS_FILE, summary)
        if run:
            run.log_metrics(
                {"wall_s": wall, "peak_rss_mb": summary["peak_rss_mb"],
                 **selected_metrics(result.best_step, result.best_val)},
                train_cfg.steps,
            )
            run.log_artifacts(out_dir, "model")
    shutil.rmtree(work_dir, ignore_errors=True)
    print(
        f"{name}: val {VAL_METRIC} {result.history[0][VAL_METRIC]:.3f} m at init -> "
        f"{result.best_val[VAL_METRIC]:.3f} m (best step {result.best_step}/{train_cfg.steps}); "
        f"{wall:.1f} s, {summary['steps_per_s']} steps/s"
    )
    return summary
