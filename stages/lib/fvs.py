"""The work of the `fvs` stage (Stage II refinement of the frozen Targeted Truck-SFT expert).

Its entry module, stages/fvs.py, holds main and says what the stage reads and writes.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict

import torch

from stages.lib.catalog import STEERED_BASE, made_by, model
from stages.lib.common import StageError, write_json
from stages.lib.mlflow_scores import selected_metrics
from stages.lib.runs import METRICS_FILE, init_from, load_inputs, peak_rss_mb, split_windows
from stages.lib.tracking import Tracker, git_commit
from truckvla.config import FVSConfig, Params
from truckvla.contexts import Preloaded
from truckvla.device import describe, torch_device
from truckvla.expert import WEIGHTS_FILE, ActionExpert
from truckvla.loop import VAL_METRIC, NonFiniteLossError
from truckvla.numerics import applied as numerics_applied
from truckvla.steer_training import eta_reference, freeze, train_steering, validate_steering
from truckvla.steering import ARCHS, SteeringSpec, build_steering, n_trainable, steering_specs

STAGE = "fvs"


SFT = STEERED_BASE.directory


SFT_HINT = STEERED_BASE.hint


CORPUS = STEERED_BASE.corpus


MODELS = made_by(STAGE)  # the catalog's FVS and final-action residual models, trained in this order


def specs(p: Params) -> dict[str, SteeringSpec]:
    """name -> spec of the four models; FAR sized to FVS's parameter count per architecture."""
    cfg, out = p.fvs, {}
    for arch in ARCHS:
        size = asdict(cfg.mlp) if arch == "mlp" else asdict(cfg.transformer)
        fvs, far = steering_specs(arch, hidden_dim=p.expert.d_model, n_steps=p.expert.sample_steps,
                                  n_fourier=cfg.n_fourier, bound=cfg.far_bound, **size)
        out[("fvs", arch)], out[("far", arch)] = fvs, far
    return {m.name: out[(m.kind, m.arch)] for m in MODELS}


def inference_settings(p: Params, spec: SteeringSpec) -> dict:
    """What sampling with a steering model needs besides its weights (its config.json; eval uses it):
    the sampler steps it was trained with and, for FVS, the steering strength alpha."""
    settings = {"sample_steps": p.expert.sample_steps}
    if spec.kind == "fvs":
        settings["alpha"] = p.fvs.alpha
    return settings


def require_sft() -> None:
    if not (SFT / WEIGHTS_FILE).is_file():
        raise StageError(f"{SFT / WEIGHTS_FILE} not found: the frozen Targeted Truck-SFT checkpoint comes "
                         f"from {SFT_HINT}")


def load_frozen_sft(p: Params, context_dim: int) -> tuple[ActionExpert, str]:
    """The sft-targeted expert with every weight frozen; StageError naming the stage or both shapes."""
    require_sft()
    expert, init_id = init_from(SFT, p.expert, context_dim, SFT_HINT)
    return freeze(expert), init_id


def train_steering_models(p: Params, cfg: FVSConfig) -> dict[str, dict]:
    device = torch_device(p.compute.device)
    inputs = load_inputs()
    expert, init_id = load_frozen_sft(p, inputs.cache.dim)
    expert.to(device)
    train = split_windows(inputs, CORPUS, "train")
    val = split_windows(inputs, CORPUS, "val").spread(cfg.train.val_max_windows)
    contexts = Preloaded(inputs.cache, list(train.window_ids) + list(val.window_ids), device=device)

    t0 = time.perf_counter()
    sft_val = validate_steering(expert, None, val, contexts, cfg.train.val_seed, cfg.train.val_samples)
    reference = eta_reference(expert, train, contexts, cfg)
    prep_s = time.perf_counter() - t0
    print(f"frozen sft-targeted: val {VAL_METRIC} {sft_val[VAL_METRIC]:.3f} m; eta reference (train "
          f"{cfg.eta_quantile:g}-quantile of the frozen ADE) {reference:.3f} m ({prep_s:.1f} s)")

    all_specs = specs(p)
    counts = {}
    for name, spec in all_specs.items():
        counts[name] = n_trainable(build_steering(spec))
    for arch in ARCHS:
        a, b = counts[f"fvs-{arch}"], counts[f"far-{arch}"]
        print(f"{arch}: fvs-{arch} {a} vs far-{arch} {b} trainable parameters ({100 * (b - a) / a:+.2f} %)")

    tracker = Tracker(p.profile)
    summaries = {}
    for name, spec in all_specs.items():
        summaries[name] = train_one(name, spec, p, expert, init_id, train, val, contexts, inputs, tracker,
                                    sft_val, reference, counts, device)
    return summaries


def train_one(name, spec, p, expert, init_id, train, val, contexts, inputs, tracker, sft_val, reference,
              counts, device) -> dict:
    cfg = p.fvs
    out_dir = model(name).directory
    shutil.rmtree(out_dir, ignore_errors=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.train.seed)
        module = build_steering(spec)
    run_params = {"model": name, "stage": STAGE, "init": init_id.split(":")[0], "profile": p.profile,
                  "fvs": asdict(cfg), "spec": asdict(spec), "expert": asdict(p.expert),
                  "n_params": counts[name], "n_train_windows": len(train), "n_val_windows": len(val),
                  "eta_reference": reference, "device": describe(device), "amp": p.compute.amp,
                  "numerics": numerics_applied()}
    tags = {"stage": STAGE, "model": name, "sft.init": init_id, **git_commit(), **inputs.data_tags}
    with tracker.start_run(name, params=run_params, tags=tags) as tracked:
        start = time.perf_counter()
        try:
            result = train_steering(module, expert, train, val, contexts, cfg, out_dir, reference=reference,
                                    init_val=sft_val, meta={"model": name, "init": init_id,
                                                            "backbone": inputs.backbone_id,
                                                            "inference": inference_settings(p, spec)},
                                    log=tracked, desc=name, device=device, amp=p.compute.amp)
        except NonFiniteLossError as e:
            raise StageError(f"{name}: {e}") from None
        wall = time.perf_counter() - start
        summary = {
            "model": name,
            "init": init_id,
            "spec": asdict(spec),
            "n_params": counts[name],
            "steps": cfg.train.steps,
            "batch_size": cfg.train.batch_size,
            "gradient": cfg.gradient if spec.kind == "fvs" else "n/a",
            "n_train_windows": len(train),
            "n_val_windows": len(val),
            "sft_val": sft_val,
            "eta_reference": reference,
            "best_step": result.best_step,
            "val": {k: v for k, v in result.best_val.items() if k != "step"},
            "final_val": {k: v for k, v in result.final_val.items() if k != "step"},
            "history": result.history,
            "losses": result.losses,
            "terms": result.terms,
            "wall_s": round(wall, 2),
            "train_s": round(result.train_s, 2),
            "steps_per_s": round(result.steps_per_s(), 3),
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "device": run_params["device"],
            "numerics": run_params["numerics"],
            "mlflow_run_id": tracked.run_id,
        }
        write_json(out_dir / METRICS_FILE, summary)
        tracked.log_metrics({f"sft/{k}": v for k, v in sft_val.items()}, 0)
        tracked.log_metrics({"wall_s": wall, "steps_per_s": summary["steps_per_s"],
                             **selected_metrics(result.best_step, summary["val"])}, cfg.train.steps)
        tracked.log_artifacts(out_dir, "model")
    print(f"{name}: val {VAL_METRIC} {sft_val[VAL_METRIC]:.3f} m (frozen SFT) -> "
          f"{result.best_val[VAL_METRIC]:.3f} m (best step {result.best_step}/{cfg.train.steps}, "
          f"final {result.final_val[VAL_METRIC]:.3f} m); "
          f"{wall:.1f} s, {summary['steps_per_s']} steps/s")
    return summary

