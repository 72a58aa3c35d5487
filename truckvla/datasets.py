"""Prediction windows as training/evaluation tensors: poses, v0 and the action targets T(Y*, v0).

A :class:`WindowSet` holds, for N windows in a fixed order, the history and future poses (t0 VCP
frame), the t0 speed ``v0 = estimate_v0(history)`` and the normalized action targets
``x* = T(future, v0)`` [N, 64, 2] (truckvla.actions). Rows come from the window table
(``data/windows/windows.parquet``; see truckvla.logs.windows.window_row) and are selected by
scenario id, so every split stays scenario-disjoint.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import Tensor

from truckvla.actions import estimate_v0, trajectory_to_actions
from truckvla.timebase import N_FUTURE, N_HISTORY

COLUMNS = ["window_id", "scenario_id", "corpus", "family", "vehicle", "t0", "history", "future"]

__all__ = ["WindowSet", "WindowTable", "load_windows", "read_window_table", "window_set_from_rows"]


@dataclass(frozen=True)
class WindowSet:
    window_ids: tuple[str, ...]
    scenario_ids: tuple[str, ...]
    families: tuple[str, ...]
    vehicles: tuple[str, ...]
    history: Tensor  # [N, 16, 3] float32
    future: Tensor  # [N, 64, 3] float32
    v0: Tensor  # [N] float32, m/s
    actions: Tensor  # [N, 64, 2] float32, normalized x* = T(future, v0)

    def __len__(self) -> int:
        return len(self.window_ids)

    def to(self, device: torch.device | str) -> WindowSet:
        """The same windows with their tensors on `device`."""
        return dataclasses.replace(self, history=self.history.to(device), future=self.future.to(device),
                                   v0=self.v0.to(device), actions=self.actions.to(device))

    def subset(self, index: Sequence[int] | Tensor) -> WindowSet:
        idx = torch.as_tensor(index, dtype=torch.long, device=self.v0.device)
        pick = idx.tolist()
        return WindowSet(
            tuple(self.window_ids[i] for i in pick),
            tuple(self.scenario_ids[i] for i in pick),
            tuple(self.families[i] for i in pick),
            tuple(self.vehicles[i] for i in pick),
            self.history[idx],
            self.future[idx],
            self.v0[idx],
            self.actions[idx],
        )

    def of_scenarios(self, scenario_ids: Iterable[str]) -> WindowSet:
        """The windows of these scenarios, in this set's order."""
        keep = set(scenario_ids)
        return self.subset([i for i, s in enumerate(self.scenario_ids) if s in keep])

    def spread(self, max_windows: int) -> WindowSet:
        """At most `max_windows` windows spread evenly over the scenarios (round-robin, deterministic):
        a balanced, fixed validation subset. 0 or a cap >= N keeps everything."""
        if max_windows <= 0 or max_windows >= len(self):
            return self
        by_scenario: dict[str, list[int]] = {}
        for i, s in enumerate(self.scenario_ids):
            by_scenario.setdefault(s, []).append(i)
        queues = [by_scenario[s] for s in sorted(by_scenario)]
        pick: list[int] = []
        depth = 0
        while len(pick) < max_windows:
            for q in queues:
                if depth < len(q) and len(pick) < max_windows:
                    pick.append(q[depth])
            depth += 1
        return self.subset(sorted(pick))


def window_set_from_rows(rows: Sequence[dict]) -> WindowSet:
    """Window-table rows (dicts with COLUMNS) -> a WindowSet, with v0 and T computed batched."""
    if not rows:
        empty3 = torch.zeros(0, N_HISTORY, 3)
        return WindowSet(
            (), (), (), (), empty3, torch.zeros(0, N_FUTURE, 3), torch.zeros(0), torch.zeros(0, N_FUTURE, 2)
        )
    history = torch.from_numpy(np.asarray([r["history"] for r in rows], dtype=np.float32)).view(
        -1, N_HISTORY, 3
    )
    future = torch.from_numpy(np.asarray([r["future"] for r in rows], dtype=np.float32)).view(-1, N_FUTURE, 3)
    v0 = estimate_v0(history.double())
    actions = trajectory_to_actions(future.double(), v0).float()
    return WindowSet(
        tuple(r["window_id"] for r in rows),
        tuple(r["scenario_id"] for r in rows),
        tuple(r["family"] for r in rows),
        tuple(r["vehicle"] for r in rows),
        history,
        future,
        v0.float(),
        actions,
    )


class WindowTable:
    """The window table's rows, indexed by scenario; WindowSets (with T) are built only for what is
    selected, so a small training subset does not pay for the whole table."""

    def __init__(self, rows: Sequence[dict]):
        self.rows = sorted(rows, key=lambda r: r["window_id"])
        self._by_scenario: dict[str, list[int]] = {}
        for i, r in enumerate(self.rows):
            self._by_scenario.setdefault(r["scenario_id"], []).append(i)

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def window_ids(self) -> list[str]:
        return [r["window_id"] for r in self.rows]

    def select(self, scenario_ids: Iterable[str], window_filter=None) -> WindowSet:
        """The windows of these scenarios (those passing `window_filter(window_id)` if given), sorted by
        window id."""
        idx = sorted(i for s in set(scenario_ids) for i in self._by_scenario.get(s, ()))
        rows = [
            self.rows[i] for i in idx if window_filter is None or window_filter(self.rows[i]["window_id"])
        ]
        return window_set_from_rows(rows)


def read_window_table(path: str | Path) -> WindowTable:
    return WindowTable(pq.read_table(path, columns=COLUMNS).to_pylist())


def load_windows(path: str | Path, scenario_ids: Iterable[str] | None = None) -> WindowSet:
    """Read the window table (optionally only some scenarios), sorted by window id."""
    table = read_window_table(path)
    if scenario_ids is None:
        return window_set_from_rows(table.rows)
    return table.select(scenario_ids)
