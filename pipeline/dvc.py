"""The DVC side of the flows: the stage graph as DVC reads it from dvc.yaml, and one stage run.

DVC stays the only judge of staleness: a stage is always run as `dvc --wait-for-lock repro
--single-item <stage>`, so the flows and a plain `dvc repro` share one cache and one `dvc.lock`.
DVC holds its repository lock only around the bookkeeping, not while the stage's command runs, so
independent stages (the sweep's matrix members) started at once really run in parallel.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

TAIL_LINES = 25  # log lines quoted in a failure message


class StageFailed(RuntimeError):
    """`dvc repro` of one stage failed; the message names the stage and quotes the end of its log."""

    def __init__(self, stage: str, returncode: int, log: Path, tail: list[str]):
        self.stage, self.returncode, self.log, self.tail = stage, returncode, log, tail
        quoted = "\n".join(f"  | {line}" for line in tail)
        super().__init__(f"stage '{stage}' failed (dvc exit status {returncode}); "
                         f"last lines of {log}:\n{quoted}")

    def __reduce__(self):  # pickled by a Dask worker back to the flow: rebuild from the fields
        return StageFailed, (self.stage, self.returncode, self.log, self.tail)


@dataclass(frozen=True)
class StageGraph:
    order: tuple[str, ...]  # DVC addresses (a matrix member reads sweep@targeted-2-0), upstream first
    upstream: dict[str, tuple[str, ...]]  # stage -> the stages whose outputs it depends on

    def depth(self) -> dict[str, int]:
        """Stage -> the number of stages on its longest path to the end of the graph (0 for a last stage):
        the flow starts the ready stage with the most work behind it first (critical path first)."""
        downstream: dict[str, list[str]] = {s: [] for s in self.order}
        for stage, deps in self.upstream.items():
            for dep in deps:
                downstream[dep].append(stage)
        depth: dict[str, int] = {}
        for stage in reversed(self.order):  # every downstream stage comes later in the order
            depth[stage] = max((depth[d] + 1 for d in downstream[stage]), default=0)
        return depth

    def downstream_of(self, stage: str) -> set[str]:
        """Every stage that depends on `stage`, directly or through others."""
        below: set[str] = set()
        for other in self.order[self.order.index(stage) + 1:]:
            if any(u == stage or u in below for u in self.upstream[other]):
                below.add(other)
        return below

    def independent_groups(self) -> dict[str, tuple[str, ...]]:
        """Matrix/foreach groups (the part of an address before '@') -> their members."""
        groups: dict[str, list[str]] = {}
        for stage in self.order:
            if "@" in stage:
                groups.setdefault(stage.split("@", 1)[0], []).append(stage)
        return {name: tuple(members) for name, members in groups.items()}


def stage_graph(root: str | Path) -> StageGraph:
    """Every pipeline stage of `root/dvc.yaml` (matrix members expanded), in a topological order that
    keeps dvc.yaml's order among stages that do not depend on each other."""
    import networkx as nx
    from dvc.repo import Repo
    from dvc.stage import PipelineStage

    with Repo(str(root)) as repo:
        stages = [s for s in repo.index.stages if isinstance(s, PipelineStage)]
        graph = repo.index.graph  # edges point from a stage to the stages it depends on
        position = {_address(s): i for i, s in enumerate(stages)}
        upstream = {}
        for s in stages:
            # .dvc files (data/retrain.dvc, the accepted logs) are data, not steps of the flow
            deps = [_address(d) for d in graph.successors(s)
                    if isinstance(d, PipelineStage) and _address(d) in position]
            upstream[_address(s)] = tuple(sorted(deps, key=position.__getitem__))
    forward = nx.DiGraph()
    forward.add_nodes_from(position)
    forward.add_edges_from((dep, stage) for stage, deps in upstream.items() for dep in deps)
    order = tuple(nx.lexicographical_topological_sort(forward, key=position.__getitem__))
    return StageGraph(order=order, upstream=upstream)


def _address(stage) -> str:
    """What `dvc repro` takes in the repository root: the name, or `path/dvc.yaml:name` elsewhere
    (DVC's own `addressing` is relative to the process's working directory, not the root)."""
    return stage.name if stage.path_in_repo == "dvc.yaml" else f"{stage.path_in_repo}:{stage.name}"


def dvc_env() -> dict[str, str]:
    """The environment for DVC and the stages' `python -m stages.<name>`: this interpreter first on PATH."""
    bin_dir = str(Path(sys.executable).parent)
    path = f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"
    return {**os.environ, "PATH": path, "DVC_NO_ANALYTICS": "1"}


class DvcFailed(RuntimeError):
    """A plain dvc command (add, push, ...) failed; the message quotes its output and says what to fix."""


def run_dvc(root: str | Path, *args: str, hint: str = "") -> str:
    """`dvc <args>` in `root`; returns its output, or raises DvcFailed quoting it (and `hint`)."""
    cmd = [sys.executable, "-m", "dvc", *args]
    done = subprocess.run(cmd, cwd=root, env=dvc_env(), capture_output=True, text=True,
                          stdin=subprocess.DEVNULL)
    if done.returncode != 0:
        out = (done.stdout + done.stderr).strip()[-3000:]
        raise DvcFailed(f"`dvc {' '.join(args)}` in {root} failed (exit status {done.returncode}): {out}"
                        + (f"\n{hint}" if hint else ""))
    return done.stdout


def stale_stages(root: str | Path) -> set[str]:
    """The pipeline stages `dvc status` finds changed (command, params, deps or outs), by address.
    A stage downstream of a stale one is not listed until that one has run: the caller adds those."""
    status = json.loads(run_dvc(root, "status", "--json") or "{}")
    return {name for name in status if not name.endswith(".dvc")}  # .dvc files are data, not stages


def log_path(root: str | Path, log_dir: str, stage: str) -> Path:
    return Path(root) / log_dir / f"{stage}.log"


def repro(root: str | Path, stage: str, log_dir: str, *, force: bool = False, attempt: int = 1) -> dict:
    """`dvc --wait-for-lock repro --single-item <stage>` in `root`, its output appended to the stage's log.
    Returns {"stage", "ran" (False when DVC found it up to date), "seconds"}; raises StageFailed."""
    cmd = [sys.executable, "-m", "dvc", "--wait-for-lock", "repro", "--single-item", stage]
    if force:
        cmd.append("--force")
    log = log_path(root, log_dir, stage)
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with log.open("a") as out:
        out.write(f"== attempt {attempt} at {datetime.now(UTC).isoformat(timespec='seconds')}: "
                  f"{' '.join(cmd[2:])}\n")
        out.flush()
        returncode = subprocess.run(cmd, cwd=root, env=dvc_env(), stdout=out, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL).returncode
    seconds = time.perf_counter() - start
    text = log.read_text(errors="replace")
    this_attempt = text[text.rfind("== attempt "):]
    if returncode != 0:
        lines = [line[-500:] for line in this_attempt.splitlines()[1:] if line.strip()]  # \r splits tqdm bars
        raise StageFailed(stage, returncode, log, lines[-TAIL_LINES:])
    return {"stage": stage, "ran": f"Running stage '{stage}'" in this_attempt, "seconds": round(seconds, 2)}
