"""One way to run a stage's tasks on worker processes (embed, eval, closed_loop).

Workers are spawned, not forked (the parent may hold an initialised OpenMP pool), each set up once by
its initializer; results come back in task order, so the numbers never depend on the worker count. One
worker runs everything in this process instead (the initializer runs here; torch's thread count is
restored afterwards). A worker that dies fails the stage at once with the key to turn down, instead of
hanging (an executor, unlike multiprocessing.Pool, raises BrokenProcessPool)."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

import torch

from stages.lib.common import StageError

Job = TypeVar("Job")
Result = TypeVar("Result")


def worker_count(requested: int) -> int:
    """A `workers` param: 0 means one per CPU core."""
    return requested if requested > 0 else (os.cpu_count() or 1)


def map_tasks(
    task: Callable[[Job], Result],
    jobs: Sequence[Job] | Iterable[Job],
    n_workers: int,
    initializer: Callable[..., None],
    initargs: tuple = (),
    *,
    workers_key: str,
    in_process: Callable[[], None] | None = None,
) -> Iterator[Result]:
    """task(job) for every job, in order: on `n_workers` spawned processes set up by
    initializer(*initargs), or here when n_workers is 1 (set up by `in_process`, default the
    initializer). `workers_key` (e.g. "embed.workers") names the param a failure message points at."""
    if n_workers <= 1:
        threads = torch.get_num_threads()
        try:
            (in_process or (lambda: initializer(*initargs)))()
            yield from map(task, jobs)
        finally:
            torch.set_num_threads(threads)
        return
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(n_workers, mp_context=context, initializer=initializer, initargs=initargs)
    with pool:
        try:
            yield from pool.map(task, jobs)
        except BrokenProcessPool as e:
            raise StageError(f"a worker process died ({e}); re-run with {workers_key}: 1 to see its "
                             "error") from None
