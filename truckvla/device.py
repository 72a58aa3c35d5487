"""Where torch runs: the `compute` params section as a torch.device, and the rules that keep the numbers
of a CPU run and a GPU run of the same seeds equal to float tolerance.

* Every random draw (training noise, flow times, validation and evaluation noise) is made on the CPU by
  a seeded ``torch.Generator`` and then moved (:func:`randn`), so both devices see the same noise.
* Contexts are loaded onto the device once per window set (``contexts.Preloaded``) when they fit
  ``contexts.PRELOAD_MAX_BYTES`` (the default profile's do), else read per batch with the next batch
  prefetched on a thread into pinned memory.
* Checkpoints and results are moved back to the CPU before they are written.
* ``compute.amp`` turns on bf16 autocast for forward passes on CUDA; it changes the numbers at bf16
  precision and is off by default.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from contextlib import contextmanager, nullcontext
from functools import cache
from pathlib import Path

import torch
from torch import Tensor

from truckvla.config import DEVICE_SPEC, ParamsError


class DeviceError(ParamsError):
    """The configured device cannot be used here; the message names `compute.device` and the fix."""


def torch_device(spec: str) -> torch.device:
    """`auto` (CUDA when torch sees a GPU, else the CPU), `cpu`, `cuda` or `cuda:N` -> a torch.device."""
    if not DEVICE_SPEC.fullmatch(spec):
        raise DeviceError(f"compute.device: {spec!r} is not auto, cpu, cuda or cuda:N")
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise DeviceError(
            f"compute.device: {spec!r}, but this torch ({torch.__version__}, CUDA build: "
            f"{torch.version.cuda or 'none'}) sees no CUDA GPU; set compute.device to cpu or auto, or "
            "install a CUDA build of torch (TORCH_SPEC in the Makefile)"
        )
    index = int(spec.split(":")[1]) if ":" in spec else 0
    if index >= torch.cuda.device_count():
        raise DeviceError(f"compute.device: {spec!r}, but torch sees {torch.cuda.device_count()} CUDA "
                          f"device(s) (0..{torch.cuda.device_count() - 1})")
    return torch.device("cuda", index)


@cache
def cpu_name() -> str:
    """The CPU model (/proc/cpuinfo), its core count and the instruction set torch's CPU kernels use:
    the kernels order float reductions by instruction set, so the same seeds give slightly different
    numbers on an AVX2 and an AVX-512 CPU (docs/experiments.md section 11)."""
    info = Path("/proc/cpuinfo")
    names = [line.split(":", 1)[1].strip() for line in info.read_text().splitlines()
             if line.startswith("model name")] if info.exists() else []
    model = names[0] if names else "unknown CPU"
    return f"{model} x{len(names) or '?'}, torch kernels {torch.backends.cpu.get_cpu_capability()}"


def describe(device: torch.device) -> str:
    """What a run records about its device: 'cpu (AMD EPYC 7B13 x2, torch kernels AVX2)' or
    'cuda:0 (NVIDIA H100 80GB HBM3)'."""
    if device.type == "cpu":
        return f"cpu ({cpu_name()})"
    if device.type != "cuda":
        return str(device)
    index = device.index if device.index is not None else torch.cuda.current_device()
    return f"cuda:{index} ({torch.cuda.get_device_name(index)})"


def randn(shape: Sequence[int], generator: torch.Generator, device: torch.device | str = "cpu",
          dtype: torch.dtype = torch.float32) -> Tensor:
    """Seeded standard normal noise drawn on the CPU, then moved: the same numbers on every device."""
    return torch.randn(tuple(shape), generator=generator, dtype=dtype).to(device)


def autocast(device: torch.device, amp: bool):
    """bf16 autocast on CUDA when `amp` is set (where the GPU supports bf16); otherwise nothing."""
    if amp and device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()


def device_of(module: torch.nn.Module) -> torch.device:
    """Where a module's weights are (the CPU for a module without any)."""
    for t in (*module.parameters(), *module.buffers()):
        return t.device
    return torch.device("cpu")


@contextmanager
def torch_threads(n: int):
    """Run the block on `n` torch CPU threads (0 = one per core), restoring the count afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(n or os.cpu_count() or 1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
