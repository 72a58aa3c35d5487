"""What every stage script shares: its params, JSON output, and one way to fail."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from truckvla.config import Params, ParamsError, load_params

PARAMS_FILE = Path("params.yaml")


class StageError(RuntimeError):
    """A stage cannot do its work; the message says why and what to run or fix."""


def params() -> Params:
    return load_params(PARAMS_FILE)


def shard_arg(argv: list[str], n_shards: int) -> int:
    """The member's shard from its command line (dvc.yaml: `python -m stages.<stage> ${item.shard}`)."""
    if len(argv) != 1 or not argv[0].isdigit() or int(argv[0]) >= n_shards:
        raise StageError(f"usage: python -m stages.<synth|embed> <shard>, a shard of params.yaml's shards "
                         f"0..{n_shards - 1} (got {' '.join(argv) or 'nothing'})")
    return int(argv[0])


def write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


def run(main) -> None:
    """Run a stage's main(), turning expected failures into one clear line and exit status 1."""
    try:
        main()
    except (StageError, ParamsError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None
