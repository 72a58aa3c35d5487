"""Where a single sample's error comes from (docs/experiments.md, section 7), on a default workspace.

    python experiments/v0_diagnosis.py [--samples 8]

1. calibration: for Base on car val and the two SFT models on their own val splits, the ADE@6.4s of a
   sample against the logged future next to the ADE between two samples (equal when the sampler is
   calibrated), the mean of the samples' trajectories, the rollout from the noise mean, and the
   longitudinal / lateral split;
2. the first accelerations: a sample's ADE when its first k accelerations are replaced by the
   target's (how much of the error a correct starting speed would remove);
3. estimate_v0 against a two-sided cubic fit over t0 +- 1 s of the logged poses, for a sweep of its
   2nd-difference weight, on the three training corpora.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from run_variant import set_v0_weights  # noqa: E402

from stages.lib.runs import MODELS, load_inputs, load_trained_expert, split_windows  # noqa: E402
from truckvla import actions  # noqa: E402
from truckvla.actions import actions_to_trajectory, estimate_v0, trajectory_to_actions  # noqa: E402
from truckvla.baselines import ctrv_predict  # noqa: E402
from truckvla.flow import best_of  # noqa: E402
from truckvla.metrics import ade, lateral_longitudinal_ade, scenario_equal_mean  # noqa: E402

MODELS_ON_THEIR_VAL = (("base", "car"), ("sft-targeted", "targeted"), ("sft-general", "general"))
SEED = 12345
W2_SWEEP = (30, 100, 300, 1000, 3000, 10000)


@torch.no_grad()
def calibration(inputs, samples: int) -> None:
    print("| model | val split | CTRV | sample vs logged | sample vs sample | mean of samples "
          "| from the noise mean | lon: sample / mean | lat: sample / mean |\n" + "|---" * 9 + "|")
    for model, corpus in MODELS_ON_THEIR_VAL:
        expert, _ = load_trained_expert(MODELS / model, inputs.cache.dim, f"dvc repro {model.split('-')[0]}")
        expert.eval()
        ws = split_windows(inputs, corpus, "val")
        ids, v0, gt = ws.scenario_ids, ws.v0[:, None], ws.future
        memory = expert.encode_context(inputs.cache.get(list(ws.window_ids)))
        noise = torch.randn(len(ws), samples, 64, 2, generator=torch.Generator().manual_seed(SEED))
        sampled = best_of(expert, memory, noise)
        pred = actions_to_trajectory(sampled, v0)
        det = actions_to_trajectory(best_of(expert, memory, torch.zeros_like(noise[:, :1])), v0)[:, 0]
        each = gt[:, None].expand_as(pred)
        half = samples // 2
        t = torch.arange(16, dtype=torch.float64) * 0.1
        ctrv = ade(ctrv_predict(ws.history.double(), t.expand(len(ws), 16)).float(), gt)
        lat_s, lon_s = lateral_longitudinal_ade(pred, each)
        lat_m, lon_m = lateral_longitudinal_ade(pred.mean(1), gt)
        cells = [scenario_equal_mean(v, ids) for v in (
            ctrv, ade(pred, each).mean(1), ade(pred[:, :half], pred[:, half:]).mean(1),
            ade(pred.mean(1), gt), ade(det, gt))]
        splits = [scenario_equal_mean(v, ids) for v in (lon_s.mean(1), lon_m, lat_s.mean(1), lat_m)]
        print(f"| {model} | {corpus} ({len(ws)}) | " + " | ".join(f"{c:.3f}" for c in cells)
              + " | {:.2f} / {:.2f} | {:.2f} / {:.2f} |".format(*splits))
        replaced = []
        for k in (3, 8, 16, 32):
            fixed = sampled.clone()
            fixed[:, :, :k, 0] = ws.actions[:, None, :k, 0]
            err = ade(actions_to_trajectory(fixed, v0), each).mean(1)
            replaced.append(f"k = {k}: {scenario_equal_mean(err, ids):.3f}")
        print(f"|  | the first k accelerations from the target | | {'; '.join(replaced)} |" + " |" * 5)


def two_sided_speed(ws) -> torch.Tensor:
    """The t0 speed of a cubic least-squares fit to the logged x over t0 - 1 s .. t0 + 1 s."""
    x = torch.cat((ws.history.double(), ws.future.double()), 1)[:, 5:26, 0]
    t = (torch.arange(5, 26, dtype=torch.float64) - 15) * 0.1
    design = torch.stack([t**k for k in range(4)], -1)
    return torch.linalg.lstsq(design, x.T).solution[1]


def estimator_sweep(inputs) -> None:
    data = {c: split_windows(inputs, c, "train") for c in ("car", "targeted", "general")}
    reference = {c: two_sided_speed(ws) for c, ws in data.items()}
    default = actions._HIST_SPEED_W2, actions._HIST_SPEED_W3
    print("\n| 2nd-difference weight | " + " | ".join(f"{c}: v0 error std (bias), first-acceleration std"
                                                      for c in data) + " |\n|---|---|---|---|")
    for w2 in W2_SWEEP:
        set_v0_weights(w2, default[1])
        cells = []
        for c, ws in data.items():
            v0 = estimate_v0(ws.history.double())
            first = trajectory_to_actions(ws.future.double(), v0)[:, 0, 0]
            err = v0 - reference[c]
            cells.append(f"{float(err.std()):.3f} m/s ({float(err.mean()):+.3f}), {float(first.std()):.2f}")
        print(f"| {w2:g}{' (default)' if w2 == default[0] else ''} | " + " | ".join(cells) + " |")
    set_v0_weights(*default)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=8)
    a = ap.parse_args()
    torch.set_num_threads(1)
    inputs = load_inputs()
    calibration(inputs, a.samples)
    estimator_sweep(inputs)


if __name__ == "__main__":
    main()
