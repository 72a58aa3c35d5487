"""The scenario a log records: its MCAP metadata record and/or a row of a sidecar table.

ROS bags rarely carry a scenario record, so `ingest.scenario_table` may name a CSV or parquet table
with one row per log:

    file                  scenario_id   family        vehicle   corpus
    drive_0412.mcap       hwy-0412      construction  truck     targeted
    drive_0413.mcap                     general       truck     general

A row is found by `file` (the log's file name) or else by `scenario_id` (matched against the log's
record); `family` and `vehicle` are required, `scenario_id` defaults to the file name without
`.mcap`, and `corpus` (optional) is the split hint: a log found in another corpus directory is
rejected. Values that both the record and the row give must agree. `map` (optional: a Lanelet2 .osm,
relative to the table), `map_origin` ("lat lon" of the poses' frame) and `map_projector` (local_cartesian
or utm) name the log's map for the score stage (truckvla.scoring.windows.table_map).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

from truckvla.logs.errors import LogError
from truckvla.logs.topics import FAMILIES, REQUIRED_METADATA_KEYS, VEHICLES

KEY_COLUMNS = ("file", "scenario_id")
COLUMNS = ("file", "scenario_id", "family", "vehicle", "corpus", "map", "map_origin", "map_projector")


@dataclass(frozen=True)
class ScenarioTable:
    path: str
    by_file: dict[str, dict[str, str]] = field(default_factory=dict)
    by_id: dict[str, dict[str, str]] = field(default_factory=dict)

    @classmethod
    def load(cls, path) -> ScenarioTable:
        """Read and check the table; ValueError naming the file, the row and the column."""
        path = Path(path)
        try:
            if path.suffix == ".parquet":
                import pyarrow.parquet as pq

                rows = pq.read_table(path).to_pylist()
            else:
                with open(path, newline="") as f:
                    rows = list(csv.DictReader(f))
        except Exception as e:
            raise ValueError(
                f"{path}: unreadable scenario table ({type(e).__name__}: {e}); it must be a CSV "
                "with a header row, or a parquet file"
            ) from None
        columns = set(rows[0]) if rows else set()
        unknown = sorted(columns - set(COLUMNS))
        if not rows or unknown or not {"family", "vehicle"} <= columns or not columns & set(KEY_COLUMNS):
            raise ValueError(
                f"{path}: a scenario table needs columns family, vehicle and file and/or scenario_id "
                f"(optional: corpus); found {sorted(columns) or 'no rows'}"
                + (f", unknown {unknown}" if unknown else "")
            )
        table = cls(str(path))
        for n, raw in enumerate(rows, start=2 if path.suffix != ".parquet" else 1):
            row = {k: str(v).strip() for k, v in raw.items() if v is not None and str(v).strip()}
            for col in ("family", "vehicle"):
                if col not in row:
                    raise ValueError(f"{path}: row {n}: {col} is empty")
            if not any(k in row for k in KEY_COLUMNS):
                raise ValueError(f"{path}: row {n}: neither file nor scenario_id is set")
            for key, index in (("file", table.by_file), ("scenario_id", table.by_id)):
                if key in row:
                    if row[key] in index:
                        raise ValueError(f"{path}: row {n}: {key} {row[key]!r} appears twice")
                    index[row[key]] = row
        return table

    def row_for(self, file_name: str, scenario_id: str | None) -> dict[str, str] | None:
        row = self.by_file.get(file_name)
        return row if row is not None or scenario_id is None else self.by_id.get(scenario_id)


def scenario_metadata(
    path, records: dict[str, dict[str, str]], record: str, table: ScenarioTable | None, warnings: list[str]
) -> dict[str, str]:
    """The log's scenario (record merged with its sidecar row); LogError when neither gives it whole."""
    path = Path(path)
    rec = records.get(record)
    row = table.row_for(path.name, (rec or {}).get("scenario_id")) if table is not None else None
    if rec is None and row is None:
        have = sorted(records) or "none"
        sidecar = (
            f"nor a row in {table.path} (by file {path.name!r})"
            if table is not None
            else "and ingest.scenario_table is not set"
        )
        raise LogError(
            path,
            f"metadata:{record}",
            f"no '{record}' metadata record (records: {have}) {sidecar}; "
            f"add one with keys {', '.join(REQUIRED_METADATA_KEYS)} (e.g. `mcap add metadata`), set "
            "ingest.topics.metadata to the record's name, or list the file in a scenario table "
            "(ingest.scenario_table)",
        )
    meta = dict(rec or {})
    for key, value in (row or {}).items():
        if key == "file":
            continue
        if meta.get(key) and meta[key] != value:
            raise LogError(
                path,
                f"metadata:{record}.{key}",
                f"the '{record}' record says {meta[key]!r}, row "
                f"{row.get('file') or row.get('scenario_id')!r} of {table.path} says {value!r}; "
                "make them agree",
            )
        meta[key] = value
    if row is not None and "scenario_id" not in meta:
        meta["scenario_id"] = path.stem
    for key in REQUIRED_METADATA_KEYS:
        if not meta.get(key):
            raise LogError(
                path,
                f"metadata:{record}.{key}",
                f"the '{record}' metadata record has no '{key}'; add "
                f"it (required keys: {', '.join(REQUIRED_METADATA_KEYS)}) or give it in a scenario table",
            )
    for key, known in (("family", FAMILIES), ("vehicle", VEHICLES)):
        if meta[key] not in known:
            warnings.append(
                f"metadata:{record}.{key}: unknown {key} {meta[key]!r} (the study knows "
                f"{', '.join(known)}); its windows are kept under {meta[key]!r}, but the study's "
                f"per-{key} tables have no column for it: fix the record or the scenario table"
            )
    return meta
