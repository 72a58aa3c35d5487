"""The context cache: every window's frozen-backbone tokens, written once, read by every training run.

The embed stage runs one member per shard of scenarios (params `shards`); member k writes
``<root>/shard-<k>/`` (root is ``data/cache`` in the pipeline), holding its windows only:
  active.json                the backbone this member last wrote, and the shard count it ran under
  <backbone-id>/backbone.json            the backbone's id, name, config, n_tokens, dim and token layout
  <backbone-id>/shard-00000.safetensors  tensor ``z``: fp16 [rows, n_tokens, dim]; metadata ``window_ids``
  <backbone-id>/shard-00001.safetensors  ... (file shards of ``embed.shard_windows`` windows)
  <backbone-id>/index.parquet            window_id, shard (file name), row, content (hash of the inputs)
  <backbone-id>/embed_report.json        what the member's last run did (written by the stage)

:class:`CacheWriter` appends file shards to one directory and rewrites its index after each (an
interrupted run keeps what it finished). Readers go through :func:`read_active` (the active backbone
over every shard) and :func:`active_cache` (:class:`ContextCache` over the union of the shards'
directories); :class:`OnlineContext` gives the same ``get`` for an online backbone, running it per batch.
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


def shard_root(root: str | Path, shard: int) -> Path:
    """What embed member ``shard`` writes under ``root``."""
    return Path(root) / f"shard-{shard}"


def read_active(root: str | Path = "data/cache") -> dict[str, Any]:
    """The active backbone over every shard under ``root``: {"backbone_id", "online", "shards" (the
    count), "directories" (each shard's cache directory; empty when online), "build" (online: the
    `embed` config that rebuilds the backbone, truckvla.backbones.build_backbone)}.

    Shard 0's active.json gives the shard count the embed members last ran under (directories of other
    shard counts are ignored); every shard must name the same backbone and count. FileNotFoundError
    naming the stage to run otherwise."""
    root = Path(root)
    first = shard_root(root, 0) / ACTIVE_FILE
    if not first.is_file():
        raise FileNotFoundError(f"{first} not found: no context cache under {root}; {RUN_EMBED}")
    active = json.loads(first.read_text())
    directories = []
    for shard in range(active["shards"]):
        path = shard_root(root, shard) / ACTIVE_FILE
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: {first} names {active['shards']} shards; {RUN_EMBED}")
        found = json.loads(path.read_text())
        if (found["backbone_id"], found["online"], found["shards"]) != (
                active["backbone_id"], active["online"], active["shards"]):
            raise FileNotFoundError(
                f"{path} names backbone {found['backbone_id']} of {found['shards']} shards, {first} "
                f"{active['backbone_id']} of {active['shards']}: the shards are from different embed "
                f"runs; {RUN_EMBED}")
        if not active["online"]:
            directories.append(shard_root(root, shard) / found["directory"])
    out = {k: active[k] for k in ("backbone_id", "online", "shards")}
    return {**out, "directories": directories, **({"build": active["build"]} if active["online"] else {})}


def active_cache_dirs(root: str | Path = "data/cache") -> list[Path]:
    """The cache directory of every shard of the active backbone under ``root``."""
    active = read_active(root)
    if active["online"]:
        raise FileNotFoundError(f"{Path(root)}: the active backbone {active['backbone_id']} is online and "
                                "has no cache; build it (truckvla.backbones.build_backbone) and read "
                                "contexts through truckvla.cache.OnlineContext")
    return active["directories"]


def active_cache(root: str | Path = "data/cache", max_resident_mb: float = 256) -> ContextCache:
    """The one reader of the active backbone's contexts: every shard's windows."""
    return ContextCache(active_cache_dirs(root), max_resident_mb)


def set_active(root: str | Path, backbone: dict[str, Any], build: dict[str, Any] | None = None,
               shard: int = 0, shards: int = 1) -> None:
    """Record ``backbone`` (its backbone.json payload) as the one embed member ``shard`` of ``shards``
    wrote under ``root``; an online one also records ``build``, the config that rebuilds it inside
    training and evaluation."""
    directory = shard_root(root, shard)
    directory.mkdir(parents=True, exist_ok=True)
    online = bool(backbone.get("online"))
    if online and build is None:
        raise ValueError(f"online backbone {backbone['backbone_id']}: set_active needs its build config")
    _write_json(directory / ACTIVE_FILE, {"backbone_id": backbone["backbone_id"], "online": online,
                                          "directory": None if online else backbone["backbone_id"],
                                          "shard": shard, "shards": shards,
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
    """Random-access reader of one or more cache directories (``<backbone-id>/``: safetensors fp16 file
    shards + parquet index): the union of their windows, e.g. every embed shard's (:func:`active_cache`).

    File shards are opened lazily with ``safe_open`` and kept open; a decoded one is kept in an LRU
    bounded by ``max_resident_mb`` (default 256 MB, 12 files of 1024 default windows), so memory stays
    bounded whatever the cache size. A file larger than the bound is read row by row instead.
    Picklable: a copy (e.g. in a DataLoader worker) reopens its own handles.
    """

    def __init__(self, directories: str | Path | Sequence[str | Path], max_resident_mb: float = 256):
        if isinstance(directories, str | Path):
            directories = [directories]
        self.directories = [Path(d) for d in directories]
        if not self.directories:
            raise FileNotFoundError(f"no context cache directories given; {RUN_EMBED}")
        self._files: list[Path] = []
        self._loc: dict[str, tuple[int, int]] = {}
        where: dict[str, Path] = {}
        for directory in self.directories:
            meta, index = directory / BACKBONE_FILE, directory / INDEX_FILE
            if not meta.is_file() or not index.is_file():
                raise FileNotFoundError(f"{directory}: no context cache here ({BACKBONE_FILE} and "
                                        f"{INDEX_FILE} expected); {RUN_EMBED}")
            backbone = json.loads(meta.read_text())
            if directory == self.directories[0]:
                self.backbone: dict[str, Any] = backbone
            elif backbone["backbone_id"] != self.backbone["backbone_id"]:
                raise ValueError(f"{directory} holds backbone {backbone['backbone_id']}, "
                                 f"{self.directories[0]} {self.backbone['backbone_id']}")
            t = pq.read_table(index, columns=["window_id", "shard", "row"])
            names = t.column("shard").to_pylist()
            number = {s: len(self._files) + i for i, s in enumerate(sorted(set(names)))}
            self._files += [directory / s for s in sorted(set(names))]
            for w, name, r in zip(t.column("window_id").to_pylist(), names, t.column("row").to_pylist(),
                                  strict=True):
                if w in where:
                    raise ValueError(f"window {w!r} is cached in both {where[w]} and {directory}: the embed "
                                     f"shards are from different runs; {RUN_EMBED}")
                where[w] = directory
                self._loc[w] = (number[name], r)
        self.backbone_id: str = self.backbone["backbone_id"]
        self.n_tokens: int = int(self.backbone["n_tokens"])
        self.dim: int = int(self.backbone["dim"])
        self.max_resident_bytes = int(max_resident_mb * 2**20)
        self.window_ids: list[str] = sorted(self._loc)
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
            path = self._files[shard]
            if not path.is_file():
                raise FileNotFoundError(f"{path}: shard named by {path.parent / INDEX_FILE} is missing; "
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
                where = ", ".join(str(d) for d in self.directories)
                raise KeyError(f"window {w!r} is not in the context cache {where} "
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
    history [B, 16, 3] (stages.lib.windows.WindowSource.load does this for the pipeline's data/windows).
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


__all__ = ["ContextCache", "CacheWriter", "OnlineContext", "active_cache", "active_cache_dirs", "cache_bytes",
           "read_active", "read_index", "set_active", "shard_root"]
