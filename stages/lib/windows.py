"""data/windows as model input, for the stages that read images: the embed stage and, with an online
backbone (truckvla.cache.OnlineContext), every stage that trains or evaluates."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from stages.lib import paths
from stages.lib.common import StageError
from truckvla.backbones import decode_image

WINDOWS = paths.WINDOWS_DIR
COLUMNS = ["window_id", "scenario_id", "corpus", "history", "image_ids"]


def image_store(windows_dir: Path, corpus: str) -> Path:
    return Path(windows_dir) / "images" / f"{corpus}.parquet"


def read_image_store(path: Path) -> dict[str, bytes]:
    """image_id -> JPEG bytes of one corpus; raises StageError naming the file when it is unreadable."""
    try:
        t = pq.read_table(path, columns=["image_id", "jpeg"])
    except Exception as e:  # a truncated or foreign file: every window of the corpus is skipped
        raise StageError(f"{path}: unreadable image store ({type(e).__name__}: {e})") from None
    return dict(zip(t.column("image_id").to_pylist(), t.column("jpeg").to_pylist(), strict=True))


class WindowSource:
    """data/windows as model input: ``load(window_ids)`` -> (uint8 images [B, 16, H, W, 3], history
    [B, 16, 3]).

    The loader of truckvla.cache.OnlineContext for online backbones. Image stores are read on first use.
    """

    def __init__(self, windows_dir: str | Path = WINDOWS, input_size: tuple[int, int] = (96, 128)):
        self.windows_dir = Path(windows_dir)
        table = read_windows(self.windows_dir)
        self.rows = {r["window_id"]: r for r in table.to_pylist()}
        self.input_size = input_size
        self._stores: dict[str, dict[str, bytes]] = {}

    def load(self, window_ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        images, history = [], []
        for w in window_ids:
            if w not in self.rows:
                raise KeyError(f"window {w!r} is not in {self.windows_dir / 'windows.parquet'}")
            row = self.rows[w]
            corpus = row["corpus"]
            if corpus not in self._stores:
                self._stores[corpus] = read_image_store(image_store(self.windows_dir, corpus))
            store = self._stores[corpus]
            images.append(np.stack([decode_image(store[i], self.input_size) for i in row["image_ids"]]))
            history.append(np.asarray(row["history"], np.float32).reshape(-1, 3))
        return np.stack(images), np.stack(history)


def read_windows(windows_dir: Path):
    path = Path(windows_dir) / "windows.parquet"
    if not path.is_file():
        raise StageError(f"{path} not found: run the ingest stage first (dvc repro ingest)")
    return pq.read_table(path, columns=COLUMNS)


