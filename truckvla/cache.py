"""The context cache: every window's frozen-backbone tokens, written once, read by every training run.

On disk, ``<root>/<backbone-id>/`` (root is ``data/cache`` in the pipeline):
  backbone.json              the backbone's id, name, config, n_tokens, dim and token layout
  shard-00000.safetensors    tensor ``z``: fp16 [rows, n_tokens, dim]; metadata ``window_ids`` (JSON)
  shard-00001.safetensors    ...
  index.parquet              window_id, shard (file name), row, content (hash of the window's inputs)
  embed_report.json          what the last embed run did (written by the stage)
and ``<root>/active.json`` names the backbone the embed stage last wrote.

:class:`CacheWriter` appends shards and rewrites the index after each (an interrupted run keeps what
it finished). :class:`ContextCache` is the random-access reader; :class:`OnlineContext` gives the
same ``get`` for an online backbone, running it per batch.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor

BACKBONE_FILE = "backbone.json"
INDEX_FILE = "index.parquet"
ACTIVE_FILE = "active.json"
REPORT_FILE = "embed_report.json"
TENSOR = "z"
INDEX_SCHEMA = pa.schema([("window_id", pa.string()), ("shard", pa.string()), ("row", pa.int32()),
                          ("content", pa.string())])
RUN_EMBED = "run the embed stage (dvc repro embed)"


def _write_json(path: Path, payload: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(path)


def active_cache_dir(root: str | Path = "data/cache") -> Path:
    """The directory of the backbone the embed stage last wrote (from ``<root>/active.json``)."""
    root = Path(root)
    path = root / ACTIVE_FILE
    active = read_active(root)
    if active.get("online"):
        raise FileNotFoundError(f"{path}: the active backbone {active['backbone_id']} is online and has no "
                                "cache; build it (truckvla.backbones.build_backbone) and read contexts "
                                "through truckvla.cache.OnlineContext")
    return root / active["directory"]


def read_active(root: str | Path = "data/cache") -> dict[str, Any]:
    """``<root>/active.json``: {"backbone_id", "online", "directory" (None when online), "build" (online:
    the `embed` config that rebuilds the backbone, truckvla.backbones.build_backbone)}."""
    path = Path(root) / ACTIVE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: no context cache under {root}; {RUN_EMBED}")
    return json.loads(path.read_text())


def set_active(root: str | Path, backbone: dict[str, Any], build: dict[str, Any] | None = None) -> None:
    """Record ``backbone`` (its backbone.json payload) as the active one under ``root``; an online one
    also records ``build``, the config that rebuilds it inside training and evaluation."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    online = bool(backbone.get("online"))
    if online and build is None:
        raise ValueError(f"online backbone {backbone['backbone_id']}: set_active needs its build config")
    _write_json(root / ACTIVE_FILE, {"backbone_id": backbone["backbone_id"], "online": online,
                                     "directory": None if online else backbone["backbone_id"],
                                     **({"build": build} if online else {})})


def read_index(directory: Path) -> dict[str, tuple[str, int, str]]:
    """window_id -> (shard, row, content hash) of a cache directory; empty when it has no index."""
    path = Path(directory) / INDEX_FILE
    if not path.is_file():
        return {}
    t = pq.read_table(path)
    return {w: (s, r, c) for w, s, r, c in zip(*(t.column(n).to_pylist() for n in INDEX_SCHEMA.names),
                                               strict=True)}


class CacheWriter:
    """Appends fp16 shards of context tokens to ``<root>/<backbone-id>/`` and keeps its index current.

    A window written again (its inputs changed: new content hash) points at its new row; the old row
    stays in its shard, unreferenced.
    """

    def __init__(self, directory: str | Path, backbone: dict[str, Any], shard_windows: int):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.backbone = backbone
        self.shard_windows = shard_windows
        meta = self.directory / BACKBONE_FILE
        if meta.is_file():
            old = json.loads(meta.read_text())
            if old["backbone_id"] != backbone["backbone_id"]:
                raise ValueError(f"{self.directory} holds backbone {old['backbone_id']}, "
                                 f"not {backbone['backbone_id']}")
        else:
            _write_json(meta, backbone)
        self.index = read_index(self.directory)
        existing = [int(p.stem.split("-")[1]) for p in self.directory.glob("shard-*.safetensors")]
        self._next_shard = max(existing, default=-1) + 1
        self._ids: list[str] = []
        self._contents: list[str] = []
        self._rows: list[np.ndarray] = []
        self.shards_written = 0
        self._dirty = not (self.directory / INDEX_FILE).is_file()

    def add(self, window_id: str, content: str, z: Tensor | np.ndarray) -> None:
        """Queue one window's tokens [n_tokens, dim]; a shard is written every ``shard_windows``."""
        z = torch.as_tensor(z)
        n, d = self.backbone["n_tokens"], self.backbone["dim"]
        if tuple(z.shape) != (n, d):
            raise ValueError(f"{window_id}: tokens must be [{n}, {d}], got {tuple(z.shape)}")
        self._ids.append(window_id)
        self._contents.append(content)
        self._rows.append(z.to(torch.float16).numpy())
        if len(self._ids) >= self.shard_windows:
            self.flush()

    def drop(self, window_id: str) -> None:
        """Forget a window (its current inputs could not be embedded): the index stops naming it."""
        if self.index.pop(window_id, None) is not None:
            self._dirty = True

    def close(self) -> None:
        """Write what is queued and the index if anything changed."""
        self.flush()
        if self._dirty:
            self._write_index()

    def flush(self) -> None:
        """Write the queued windows as one shard, then the index (atomically, via rename)."""
        if not self._ids:
            return
        name = f"shard-{self._next_shard:05d}.safetensors"
        tmp = self.directory / (name + ".tmp")
        save_file({TENSOR: torch.from_numpy(np.stack(self._rows))}, str(tmp),
                  metadata={"window_ids": json.dumps(self._ids), "backbone_id": self.backbone["backbone_id"]})
        tmp.chmod(0o644)  # safetensors writes 0600
        tmp.replace(self.directory / name)
        for row, (w, c) in enumerate(zip(self._ids, self._contents, strict=True)):
            self.index[w] = (name, row, c)
        self._write_index()
        self._next_shard += 1
        self.shards_written += 1
        self._ids, self._contents, self._rows = [], [], []

    def _write_index(self) -> None:
        self._dirty = False
        ids = sorted(self.index)
        table = pa.table({"window_id": ids, "shard": [self.index[w][0] for w in ids],
                          "row": [self.index[w][1] for w in ids], "content": [self.index[w][2] for w in ids]},
                         schema=INDEX_SCHEMA)
        tmp = self.directory / (INDEX_FILE + ".tmp")
        pq.write_table(table, tmp)
        tmp.replace(self.directory / INDEX_FILE)


class ContextCache:
    """Random-access reader of data/cache/<backbone-id>/ (safetensors fp16 shards + parquet index).

    Shards are opened lazily with ``safe_open`` and kept open; a decoded shard is kept in an LRU
    bounded by ``max_resident_mb`` (default 256 MB, 12 shards of 1024 default windows), so memory stays
    bounded whatever the cache size. A shard larger than the bound is read row by row instead.
    Picklable: a copy (e.g. in a DataLoader worker) reopens its own handles.
    """

    def __init__(self, directory: str | Path, max_resident_mb: float = 256):
        self.directory = Path(directory)
        meta, index = self.directory / BACKBONE_FILE, self.directory / INDEX_FILE
        if not meta.is_file() or not index.is_file():
            raise FileNotFoundError(f"{self.directory}: no context cache here ({BACKBONE_FILE} and "
                                    f"{INDEX_FILE} expected); {RUN_EMBED}")
        self.backbone: dict[str, Any] = json.loads(meta.read_text())
        self.backbone_id: str = self.backbone["backbone_id"]
        self.n_tokens: int = int(self.backbone["n_tokens"])
        self.dim: int = int(self.backbone["dim"])
        self.max_resident_bytes = int(max_resident_mb * 2**20)
        t = pq.read_table(index, columns=["window_id", "shard", "row"])
        self.window_ids: list[str] = t.column("window_id").to_pylist()
        shards = t.column("shard").to_pylist()
        self._shard_names = sorted(set(shards))
        number = {s: i for i, s in enumerate(self._shard_names)}
        rows = t.column("row").to_pylist()
        self._loc = {w: (number[s], r) for w, s, r in zip(self.window_ids, shards, rows, strict=True)}
        self._reset()

    def _reset(self) -> None:
        self._handles: dict[int, Any] = {}
        self._resident: OrderedDict[int, Tensor] = OrderedDict()
        self._resident_bytes = 0

    def __getstate__(self):
        state = self.__dict__.copy()
        for key in ("_handles", "_resident", "_resident_bytes"):
            state.pop(key)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._reset()

    def __len__(self) -> int:
        return len(self.window_ids)

    def __contains__(self, window_id: str) -> bool:
        return window_id in self._loc

    def _handle(self, shard: int):
        if shard not in self._handles:
            path = self.directory / self._shard_names[shard]
            if not path.is_file():
                raise FileNotFoundError(f"{path}: shard named by {self.directory / INDEX_FILE} is missing; "
                                        f"{RUN_EMBED} to rebuild it")
            self._handles[shard] = safe_open(str(path), framework="pt")
        return self._handles[shard]

    def _shard_rows(self, shard: int, rows: list[int]) -> Tensor:
        """fp16 [len(rows), n_tokens, dim] of one shard."""
        if shard in self._resident:
            self._resident.move_to_end(shard)
            return self._resident[shard][rows]
        z = self._handle(shard).get_slice(TENSOR)
        n_rows = z.get_shape()[0]
        size = n_rows * self.n_tokens * self.dim * 2
        if size > self.max_resident_bytes:
            return torch.cat([z[r : r + 1] for r in rows])
        while self._resident and self._resident_bytes + size > self.max_resident_bytes:
            _, old = self._resident.popitem(last=False)
            self._resident_bytes -= old.numel() * 2
        full = self._handle(shard).get_tensor(TENSOR)
        self._resident[shard] = full
        self._resident_bytes += size
        return full[rows]

    @property
    def resident_bytes(self) -> int:
        """Bytes of decoded shards currently held (bounded by max_resident_mb)."""
        return self._resident_bytes

    def get(self, window_ids: Sequence[str]) -> Tensor:
        """[B, n_tokens, dim] float32 of ``window_ids``, in that order; KeyError names a missing id."""
        out = torch.empty(len(window_ids), self.n_tokens, self.dim, dtype=torch.float32)
        by_shard: dict[int, tuple[list[int], list[int]]] = {}
        for i, w in enumerate(window_ids):
            try:
                shard, row = self._loc[w]
            except KeyError:
                raise KeyError(f"window {w!r} is not in the context cache {self.directory} "
                               f"({len(self)} windows); re-run the embed stage (dvc repro embed)") from None
            slots, rows = by_shard.setdefault(shard, ([], []))
            slots.append(i)
            rows.append(row)
        for shard, (slots, rows) in by_shard.items():
            out[slots] = self._shard_rows(shard, rows).to(torch.float32)
        return out


WindowLoader = Callable[[Sequence[str]], tuple[np.ndarray, np.ndarray]]


class OnlineContext:
    """The ContextCache ``get`` for an online backbone (one too big to cache): runs it per batch.

    ``load(window_ids)`` returns the windows' uint8 images [B, 16, H, W, 3] (RGB, camera-major) and
    history [B, 16, 3] (stages.windows.WindowSource.load does this for the pipeline's data/windows).
    Works with any FrozenBackbone, so it is tested with the embedded default.
    """

    def __init__(self, backbone, load: WindowLoader, window_ids: Iterable[str] | None = None,
                 batch_windows: int = 16):
        self.backbone = backbone
        self.batch_windows = batch_windows  # windows per backbone call: bounds its activation memory
        self.backbone_id: str = backbone.backbone_id
        self.n_tokens: int = backbone.n_tokens
        self.dim: int = backbone.dim
        self._load = load
        self.window_ids: list[str] = list(window_ids) if window_ids is not None else []
        self._known = set(self.window_ids)

    def __contains__(self, window_id: str) -> bool:
        return window_id in self._known

    def get(self, window_ids: Sequence[str]) -> Tensor:
        """[B, n_tokens, dim] float32, encoded ``batch_windows`` windows at a time."""
        ids = list(window_ids)
        parts = []
        for start in range(0, len(ids), self.batch_windows):
            images, history = self._load(ids[start:start + self.batch_windows])
            parts.append(self.backbone.encode(images, history))
        return torch.cat(parts) if parts else torch.zeros(0, self.n_tokens, self.dim)


def cache_bytes(directory: str | Path) -> int:
    """Bytes on disk of a cache directory (shards + index + metadata)."""
    return sum(p.stat().st_size for p in Path(directory).iterdir() if p.is_file())


__all__ = ["ContextCache", "CacheWriter", "OnlineContext", "active_cache_dir", "read_active", "set_active",
           "read_index",
           "cache_bytes"]
