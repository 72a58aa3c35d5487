"""DVC stage `split`: scenario-disjoint train/val per training corpus, the held-out test corpus, and
the budget subsets of the data-efficiency sweep -> data/splits/manifest.json."""

from __future__ import annotations

import pyarrow.parquet as pq

from stages.lib.common import StageError, params, run, write_json
from stages.lib.split import OUT, WINDOWS
from truckvla.splits import check_disjoint, make_splits


def main() -> None:
    cfg = params().split
    if not WINDOWS.is_file():
        raise StageError(f"{WINDOWS} not found: run the ingest stage first (dvc repro ingest)")
    table = pq.read_table(WINDOWS, columns=["scenario_id", "corpus", "family"]).to_pylist()
    scenarios = sorted({(r["scenario_id"], r["corpus"], r["family"]) for r in table})
    try:
        manifest = make_splits(scenarios, cfg)
    except ValueError as e:
        raise StageError(str(e)) from None
    check_disjoint(manifest)
    windows_per = {}
    for r in table:
        windows_per[r["scenario_id"]] = windows_per.get(r["scenario_id"], 0) + 1
    manifest["windows"] = {
        corpus: {side: sum(windows_per[s] for s in ids) for side, ids in sides.items()}
        for corpus, sides in manifest["corpora"].items()
    }
    write_json(OUT / "manifest.json", manifest)
    for corpus, sides in manifest["corpora"].items():
        counts = ", ".join(f"{side} {len(ids)} scenarios / {manifest['windows'][corpus][side]} windows"
                           for side, ids in sides.items())
        print(f"{corpus}: {counts}")


if __name__ == "__main__":
    run(main)

