"""DVC stage `synth_report`: the synth shards' reports and samples -> one report over every drive.

Reads data/raw/synth/shards/shard-<k>/{report,samples}.json of every shard 0..n-1 (the top-level
`shards`) and writes
  data/raw/synth/world_validation.json/.png  what separates the truck from the car in the generated
                                             drives (truckvla.world.validation), over all shards
  data/raw/synth/synth_report.json           scenarios per corpus, images, MB, and each shard's seconds
The drives are merged sorted by scenario_id, so both files are the same for any shard count.
"""

from __future__ import annotations

from stages.lib.common import params, run, write_json
from stages.lib.synth_report import OUT, read_shard
from truckvla.world.validation import plot_world_validation, validation_from_samples


def main() -> None:
    n_shards = len(params().shards)
    reports, samples = [], []
    for shard in range(n_shards):
        report, found = read_shard(shard, n_shards)
        reports.append(report)
        samples += found
    validation = validation_from_samples(samples)
    write_json(OUT / "world_validation.json", validation)
    plot_world_validation(validation, OUT / "world_validation.png")  # empty panels when synth is disabled
    scenarios = {corpus: sum(r["scenarios"][corpus] for r in reports) for corpus in reports[0]["scenarios"]}
    total, n_bytes = sum(scenarios.values()), sum(r["bytes"] for r in reports)
    write_json(OUT / "synth_report.json", {
        "scenarios": scenarios,
        "images": sum(r["images"] for r in reports),
        "mb_total": round(n_bytes / 1e6, 2),
        "kb_per_scenario": round(n_bytes / max(total, 1) / 1e3, 1),
        "shards": [{k: r[k] for k in ("shard", "seconds", "scenarios_per_s", "images_per_s", "cpu_seconds",
                                      "scenarios_per_cpu_s")}
                   | {"scenarios": sum(r["scenarios"].values())} for r in reports],
        "shard_seconds": round(sum(r["seconds"] for r in reports), 2),  # summed: the work, not the wall time
    })
    print(f"synth_report: {total} scenarios in {n_shards} shards, {n_bytes / 1e6:.1f} MB")


if __name__ == "__main__":
    run(main)

