"""The process pools: idle processes lent to the stages still running (:func:`stages.workers.log_pool`,
:func:`stages.workers.spare_workers`), counted exactly, given back after use."""

from __future__ import annotations

import multiprocessing as mp
import signal
import time

import pytest

import stages.workers as w


def _probe(base: int) -> tuple[int, int]:
    """In a pool process: what spare_workers(base) gives, and then what a second taker would get."""
    with w.spare_workers(base) as got:
        with w.spare_workers(1) as second:
            return got, second


def test_spare_workers_outside_a_pool_is_the_base(monkeypatch):
    monkeypatch.setattr(w, "_SPARE", None)
    with w.spare_workers(3) as got:
        assert got == 3


def test_spare_workers_takes_every_idle_process_and_gives_it_back(monkeypatch):
    sem = mp.get_context("spawn").Semaphore(2)
    monkeypatch.setattr(w, "_SPARE", sem)
    with w.spare_workers(1) as got:
        assert got == 3
        with w.spare_workers(1) as none_left:
            assert none_left == 1
    with w.spare_workers(1) as again:              # both given back
        assert again == 3


def test_a_log_pool_lends_the_processes_it_never_started(monkeypatch):
    import os

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)))   # 8 CPUs, whatever this has
    with w.log_pool(3, 1) as (pool, _finished):     # one log, three workers: two never started
        assert pool.submit(_probe, 1).result() == (3, 1)


def test_a_log_pool_lends_a_process_once_no_job_is_queued():
    with w.log_pool(2, 3) as (pool, finished):
        finished()                                   # a process takes the third job: nothing lent
        assert pool.submit(_probe, 1).result() == (1, 1)
        finished()                                   # no job left: that process is idle
        assert pool.submit(_probe, 1).result() == (2, 1)


def test_a_log_pool_that_does_not_lend():
    with w.log_pool(3, 2, lend=False) as (pool, finished):
        finished()
        assert pool.submit(_probe, 1).result() == (1, 1)


def test_pools_are_capped_at_the_cpus_there_are(monkeypatch) -> None:
    """`--workers 100000` started 100000 processes (classify hung): no more than the usable CPUs."""
    import os

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})
    assert [w.capped(n) for n in (0, 1, 2, 3, 100_000)] == [1, 1, 2, 3, 3]
    with w.spawn_pool(100_000) as ex:
        assert ex._max_workers == 3
    with w.log_pool(100_000, 1) as (pool, _finished):    # one job in one process; two CPUs lent, not 99 999
        assert pool.submit(_probe, 1).result() == (3, 1)


def test_one_thread_children_keeps_the_users_setting_and_restores_the_rest(monkeypatch) -> None:
    import os

    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    with w.one_thread_children():
        assert [os.environ.get(v) for v in w.THREAD_VARS] == ["4", "1", "1"]
    assert [os.environ.get(v) for v in w.THREAD_VARS] == ["4", None, None]


# --- Ctrl-C stops a pool at once ------------------------------------------------------------------


def _sleep(s: float) -> float:
    time.sleep(s)
    return s


def _sigint_mask(_: int) -> bool:
    return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, set())


def test_an_interrupt_stops_the_pool_at_once_and_its_processes_never_see_sigint():
    with w.spawn_pool(2) as ex:
        # the workers start with SIGINT blocked: Ctrl-C, sent to the whole process group, is the parent's
        assert all(ex.map(_sigint_mask, range(2)))
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with w.spawn_pool(2) as ex:
            futures = [ex.submit(_sleep, 60.0) for _ in range(4)]
            time.sleep(1.0)
            procs = list(ex._processes.values())
            raise KeyboardInterrupt
    assert time.monotonic() - t0 < 40                  # not the 60 s jobs (shutdown used to wait, or hang)
    assert procs and not any(p.is_alive() for p in procs), procs
    assert all(f.cancelled() or f.done() for f in futures)
    # the parent's own mask is as it was
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, set())
