"""The host's speed, which every bench prints beside its times so that figures from different (or
shared) machines compare: the fp32 matmul rate, and the CPU it ran on. The CPU matters for numbers
too, not only for times: torch picks its kernels by instruction set (AVX2, AVX-512), which orders
float reductions differently, so the same seeds train to slightly different weights on another one.

`--short` times the matmul for 0.1 s instead of 0.4 s (the same figure, noisier).

    python bench/host.py [--short]"""

from __future__ import annotations

import sys
import time

import torch

from truckvla.device import cpu_name


def matmul_gflops(size: int = 1024, seconds: float = 0.4, device: torch.device | str = "cpu") -> float:
    """fp32 GEMM GFLOP/s of one square size, at the current torch thread count."""
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    a @ b
    sync()
    reps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        reps += 1
    sync()
    return 2 * size**3 * reps / (time.perf_counter() - start) / 1e9


def one_thread_matmul_gflops(seconds: float = 0.4) -> float:
    """The figure the docs quote beside every time: 1-thread fp32 matmul of 1024³ on the CPU."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return matmul_gflops(1024, seconds)
    finally:
        torch.set_num_threads(threads)


def host_line(seconds: float = 0.4) -> str:
    gflops = one_thread_matmul_gflops(seconds)
    return f"host: {cpu_name()}; 1-thread fp32 matmul {gflops:.1f} GFLOP/s (a shared machine reads low)"


if __name__ == "__main__":
    print(host_line(0.1 if "--short" in sys.argv[1:] else 0.4))
