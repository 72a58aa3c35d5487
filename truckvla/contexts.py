"""Where a training or inference loop reads its context tokens from: a :class:`ContextSource` (the embed
cache, an online backbone, :class:`TensorContexts` in tests), views over one (:class:`WithoutImages`) and
:class:`Preloaded`, the contexts of one window set read once onto the device."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Protocol

import torch
from torch import Tensor

_READ_LOCK = threading.Lock()  # one reader of a context source at a time (Preloaded.prefetch)
PRELOAD_MAX_BYTES = 1 << 30  # contexts of a run up to 1 GiB are held in memory, else read per batch


class ContextSource(Protocol):
    """Random access to cached context tokens (truckvla.cache.ContextCache satisfies it)."""

    @property
    def n_tokens(self) -> int: ...

    @property
    def dim(self) -> int: ...

    def __contains__(self, window_id: str) -> bool: ...

    def get(self, window_ids: Sequence[str]) -> Tensor:
        """[len(window_ids), n_tokens, dim] float32."""
        ...


class TensorContexts:
    """An in-memory ContextSource over a [N, M, C] tensor (tests, benchmarks)."""

    def __init__(self, window_ids: Sequence[str], tokens: Tensor):
        if tokens.dim() != 3 or tokens.shape[0] != len(window_ids):
            raise ValueError(f"tokens must be [{len(window_ids)}, M, C], got {tuple(tokens.shape)}")
        self._row = {w: i for i, w in enumerate(window_ids)}
        self._tokens = tokens.float()
        self.window_ids = list(window_ids)

    @property
    def n_tokens(self) -> int:
        return self._tokens.shape[1]

    @property
    def dim(self) -> int:
        return self._tokens.shape[2]

    def __contains__(self, window_id: str) -> bool:
        return window_id in self._row

    def get(self, window_ids: Sequence[str]) -> Tensor:
        try:
            rows = [self._row[w] for w in window_ids]
        except KeyError as e:
            raise KeyError(f"window {e.args[0]} is not in the context source") from None
        return self._tokens[rows]


class ContextView:
    """A ContextSource over another one (`source`): the same token count and width."""

    source: ContextSource

    @property
    def n_tokens(self) -> int:
        return self.source.n_tokens

    @property
    def dim(self) -> int:
        return self.source.dim


class WithoutImages(ContextView):
    """A ContextSource with every token but the history span (the last `history` tokens) zeroed: the
    vision ablation (evaluate a model blind) and the history-only models (train one blind)."""

    def __init__(self, source: ContextSource, history: int):
        if not 0 < history < source.n_tokens:
            raise ValueError(f"history span of {history} tokens does not fit a context of {source.n_tokens}")
        self.source, self.history = source, history

    def __contains__(self, window_id: str) -> bool:
        return window_id in self.source

    def get(self, window_ids: Sequence[str]) -> Tensor:
        z = self.source.get(window_ids).clone()
        z[:, : -self.history] = 0.0
        return z


class Preloaded(ContextView):
    """The contexts of one window set, read once into one tensor when they fit PRELOAD_MAX_BYTES (else
    read per batch from the source): by position (``ctx[rows]``) or by window id (``ctx.get(ids)``, so
    it is a ContextSource too). Every training loop (experts, FVS, residuals) reads contexts through it.
    The tokens live on `device` (read once, so no batch is copied per step). A set too large to preload
    is read per batch, and :meth:`prefetch` reads the next batch on a background thread (into pinned
    memory for a GPU) while the current one computes."""

    def __init__(self, source: ContextSource, window_ids: Sequence[str], chunk: int = 512,
                 device: torch.device | str = "cpu"):
        self.source, self.window_ids, self.device = source, list(window_ids), torch.device(device)
        self._row = {w: i for i, w in enumerate(self.window_ids)}
        nbytes = len(self.window_ids) * source.n_tokens * source.dim * 4
        self.tokens: Tensor | None = None
        if nbytes <= PRELOAD_MAX_BYTES:
            parts = [
                source.get(self.window_ids[i : i + chunk]) for i in range(0, len(self.window_ids), chunk)
            ]
            tokens = torch.cat(parts).float() if parts else torch.zeros(0, source.n_tokens, source.dim)
            self.tokens = tokens.to(self.device, non_blocking=True)
        self._next: tuple[list[int], Future] | None = None
        self._reader: ThreadPoolExecutor | None = None

    def _read(self, rows: list[int]) -> Tensor:
        with _READ_LOCK:  # sources (the cache's resident shards, an online backbone) are not thread-safe
            batch = self.source.get([self.window_ids[i] for i in rows]).float()
        return batch.pin_memory() if self.device.type == "cuda" else batch

    def prefetch(self, rows: Tensor) -> None:
        """Start reading `rows` (the next batch) in the background; a no-op when everything is preloaded."""
        if self.tokens is not None:
            return
        self._reader = self._reader or ThreadPoolExecutor(1, thread_name_prefix="prefetch")
        wanted = rows.tolist()
        self._next = (wanted, self._reader.submit(self._read, wanted))

    def __contains__(self, window_id: str) -> bool:
        return window_id in self._row

    def __getitem__(self, rows: Tensor) -> Tensor:
        if self.tokens is not None:
            return self.tokens[rows]
        wanted = rows.tolist()
        if self._next is not None and self._next[0] == wanted:
            batch, self._next = self._next[1].result(), None
        else:
            batch = self._read(wanted)
        return batch.to(self.device, non_blocking=True)

    def get(self, window_ids: Sequence[str]) -> Tensor:
        try:
            rows = torch.tensor([self._row[w] for w in window_ids], dtype=torch.long)
        except KeyError as e:
            raise KeyError(f"window {e.args[0]} was not preloaded") from None
        return self[rows]


# ------------------------------------------------------------------------------------------ the step
