"""Process pools shared by the stages: worker processes with one BLAS thread each, and the jobs
several sections hand them."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def one_thread_children() -> Iterator[None]:
    """Worker processes started inside inherit one BLAS thread each (unless the user set it):
    the pool is the parallelism. Spawned children read these before importing numpy."""
    saved = {v: os.environ.get(v) for v in THREAD_VARS}
    for v in THREAD_VARS:
        os.environ.setdefault(v, "1")
    try:
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


@contextlib.contextmanager
def spawn_pool(workers: int, initializer: Any = None, initargs: tuple[Any, ...] = ()) -> Iterator[Any]:
    """A :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` spawned processes, each with
    one BLAS thread (:func:`one_thread_children`) and set up by ``initializer(*initargs)``: the pool
    the stages share (spawned, not forked, so a child never inherits a parent's threads)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with one_thread_children(), ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                                     initializer=initializer, initargs=initargs) as ex:
        yield ex


def simulate_job(job: tuple[Any, ...]) -> Any:
    """``(seed, out, duration[, scenario])``: simulate the babbling scenario (or the named one) to
    ``out`` (overwriting it); returns ``out``. A process-pool job of the evaluation sections."""
    from simulator.scenario import simulate

    seed, out, duration = job[:3]
    simulate(job[3] if len(job) > 3 else "babbling", seed, out, duration=duration, force=True)
    return out
