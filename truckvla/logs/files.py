"""Where a corpus's logs are: every `*.mcap` under its directory, at any depth."""

from __future__ import annotations

from pathlib import Path


def log_files(directory: str | Path) -> list[Path]:
    """Every `*.mcap` under ``directory`` (subdirectories too, e.g. the synth shards' shard-<k>/), sorted
    by file name, then path: the order, and so the window table, do not depend on how the logs are
    spread over subdirectories."""
    return sorted(Path(directory).rglob("*.mcap"), key=lambda p: (p.name, str(p)))
