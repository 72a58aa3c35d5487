"""Table IV's paired differences and failure causes (stages/lib/report_closed_loop.py) on rows whose
answers are known."""

from __future__ import annotations

import numpy as np

from stages.lib.report_closed_loop import (
    compared_pairs,
    comparisons,
    failure_causes,
    paired_section,
)


def rows(method: str, pdms, causes=None) -> list[dict]:
    out = []
    for i, v in enumerate(pdms):
        seed, scenario = i % 2, f"s{i // 2}"
        out.append({"method": method, "seed": seed, "scenario_id": scenario, "pdms": float(v),
                    "first_violation": (causes or {}).get(i, "")})
    return out


def test_every_model_is_compared_with_ctrv_and_the_stated_pairs_only_where_both_drove():
    pairs = compared_pairs({"ctrv", "fvs-mlp", "sft-targeted", "sft-general", "expert", "my-driver"})
    assert pairs == [("sft-targeted", "ctrv"), ("sft-general", "ctrv"), ("fvs-mlp", "ctrv"),
                     ("fvs-mlp", "sft-targeted"), ("sft-targeted", "sft-general")]


def test_a_method_better_on_every_paired_drive_is_higher_and_noise_alone_is_no_difference():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.8, 20)  # 10 scenarios x 2 seeds
    found = comparisons(rows("ctrv", base) + rows("fvs-mlp", base + 0.1)
                        + rows("sft-targeted", base + rng.normal(0, 0.05, 20)))
    by = {(c["a"], c["b"]): c for c in found}
    better = by[("fvs-mlp", "ctrv")]
    assert abs(better["difference"] - 0.1) < 1e-12
    assert abs(better["ci95"][0] - 0.1) < 1e-9 and abs(better["ci95"][1] - 0.1) < 1e-9
    assert better["verdict"] == "fvs-mlp higher" and better["scenarios"] == 10 and better["seeds"] == 2
    assert better["windows"] == 20
    noise = by[("sft-targeted", "ctrv")]
    assert noise["ci95"][0] < 0 < noise["ci95"][1] and noise["verdict"] == "no difference at 95 %"
    assert by[("fvs-mlp", "sft-targeted")]["verdict"] == "fvs-mlp higher"


def test_failed_drives_are_counted_by_what_ended_them_and_the_report_shows_both_tables():
    closed = (rows("ctrv", [0.0, 0.5, 0.0, 0.9], {0: "off drivable area", 2: "collision"})
              + rows("fvs-mlp", [0.0, 0.9, 0.9, 0.9], {0: "device strike"}))
    causes = failure_causes(closed)
    assert causes == {"ctrv": {"clean": 2, "collision": 1, "off drivable area": 1},
                      "fvs-mlp": {"clean": 3, "device strike": 1}}
    text = paired_section(comparisons(closed), causes, 2)
    assert "| FVS (MLP) − CTRV |" in text
    assert "| Method | collision | device strike | off drivable area | clean |" in text
    assert "| CTRV | 1 | 0 | 1 | 2 |" in text
