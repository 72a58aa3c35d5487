"""Seeded generators: every random draw of a run is a pure function of integers (seed, step, purpose), so
a resumed run, a worker process and another device replay exactly the same noise."""

from __future__ import annotations

import hashlib

import torch


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers (blake2b of their decimal join): independent streams per purpose."""
    digest = hashlib.blake2b(":".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def step_generator(seed: int, step: int, purpose: int = 0) -> torch.Generator:
    """The generator of one step's noise and flow times: a pure function of (seed, step)."""
    return torch.Generator().manual_seed(derive_seed(seed, step, purpose))
