"""Process pools shared by the stages: worker processes with one BLAS thread each, and the jobs
several sections hand them."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from .signals import deferred, signals_held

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


def capped(workers: int) -> int:
    """``workers`` processes, but no more than the CPUs this process may run on (its affinity, which
    a container's CPU set limits; else the machine's count): more would only share those CPUs and cost
    a process start each (``--workers 100000`` started 100000). At least 1."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):          # pragma: no cover - not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(int(workers), cpus))


class _JobTerminated(SystemExit):
    """SIGTERM in a pool's process while it runs a job: unwinds the job (its temporary files are
    removed, the pools it made are stopped), after which the process exits (:func:`_job`)."""


_IN_JOB = False         # in a pool's process: a job is running
_TERMINATING = False    # ... and SIGTERM has been raised in it: it is unwinding


def _on_terminate(signum: int, frame: Any) -> None:
    """SIGTERM in a pool's process (:func:`stop_pool` sends it, and so does a ``timeout`` or ``kill``
    of the process group). Python's default, dying on the spot, left the job's temporary files and
    the processes of the job's own pool behind, running with no parent. Raised once: a second one
    (the group's, then stop_pool's) would cut the unwinding short."""
    global _TERMINATING
    if _TERMINATING or deferred(signum):
        return
    if _IN_JOB:
        _TERMINATING = True
        raise _JobTerminated(128 + signum)
    os._exit(128 + signum)      # idle: nothing to clean up


def _watch_parent(sentinel: int) -> None:
    """In a pool's process, a daemon thread: once the parent that started it is gone, SIGTERM to
    itself, so that its job unwinds as when :func:`stop_pool` ends it and the process exits. A parent
    killed outright (SIGKILL, the OOM killer) left its pool's processes running for ever: they finished
    their jobs into folders a re-run was writing too, then waited on queues whose pipes they hold both
    ends of, so they never saw the parent go. ``sentinel``: multiprocessing's handle on the parent,
    made before this process started, which is ready once the parent has ended (even one that ended
    while this process was still starting; its pid would by then be another process's parent)."""
    import signal
    import threading
    from multiprocessing.connection import wait

    # process-directed signals are the main thread's (one taken here would leave it asleep in its read)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM, signal.SIGHUP})
    wait([sentinel])
    # to the main thread itself, which then unwinds its job (or, idle, exits)
    signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)  # type: ignore[arg-type]


def _worker_start(initializer: Any, initargs: tuple[Any, ...]) -> None:
    """The initializer of every pool's process: SIGTERM as :func:`_on_terminate`, then unblocked (it
    was blocked while the process was started: :meth:`_Pool._spawn_process`), a watch on its parent
    (:func:`_watch_parent`), then ``initializer``."""
    import multiprocessing as mp
    import signal
    import threading

    from .signals import forget_held

    forget_held()          # (forked in the parent's held step)
    signal.signal(signal.SIGTERM, _on_terminate)
    # a terminal that closes hangs up the whole group: a job unwinds as for SIGTERM (under nohup the
    # parent ignores SIGHUP, and so does the process it starts)
    hup = signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN
    if hup:
        signal.signal(signal.SIGHUP, _on_terminate)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM} | ({signal.SIGHUP} if hup else set()))
    parent = mp.parent_process()
    if parent is not None and parent.sentinel is not None:
        threading.Thread(target=_watch_parent, args=(parent.sentinel,), name="opal-parent-watch",
                         daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


def _job(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` in a pool's process, as every job of :func:`pool` runs."""
    global _IN_JOB
    try:
        _IN_JOB = True
        try:
            return fn(*args, **kwargs)
        finally:
            _IN_JOB = False
    except _JobTerminated as ex:        # (also one raised as the job returned, in the finally)
        os._exit(int(ex.code or 143))   # unwound; the pool that sent SIGTERM waits for no result


def _pool_class() -> Any:
    from concurrent.futures import ProcessPoolExecutor

    class _Pool(ProcessPoolExecutor):  # type: ignore[misc]
        """Its processes start with SIGINT blocked: Ctrl-C (sent to the whole process group) reaches
        the parent alone, which stops them (:func:`pool`); a worker interrupted mid-job, or while still
        importing, printed its own traceback and could leave the pool's shutdown waiting for ever.
        The parent holds SIGINT back only while it starts a process
        (:func:`stages.signals.signals_held`; the child inherits the mask); one that comes then
        waits and is taken as soon as the process has started and is in the pool's table
        (ignoring it instead lost it: a start that sends a large initializer's data to the child
        takes a while). SIGTERM is held then too: one that cut a start short left the child reading
        half its data (an ``UnpicklingError`` traceback); the child unblocks it
        (:func:`_worker_start`). Every job runs through :func:`_job`."""

        def _spawn_process(self) -> None:
            with signals_held():
                super()._spawn_process()

        def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any:
            return super().submit(_job, fn, *args, **kwargs)

    return _Pool


def stop_pool(ex: Any) -> None:
    """Stop a process pool at once: cancel what is queued and end its processes: SIGTERM (each unwinds
    the job it runs and exits, :func:`_on_terminate`), then SIGKILL for what is still there 2 s later.
    Signals are held meanwhile (:func:`~stages.signals.signals_held`; at most about 17 s however many
    processes will not die): a second Ctrl-C cut the joins short and left a worker that SIGTERM had not
    ended."""
    with signals_held():
        _stop_pool(ex)


_TERM_GRACE_S = 2.0     # s a SIGTERM'd pool process has to unwind its job before SIGKILL
_KILL_WAIT_S = 10.0     # s to wait for SIGKILL'd processes to be reaped


_clock = time.monotonic    # (a test's fake clock replaces this, not the time module's)


def _join_all(procs: Sequence[Any], seconds: float) -> None:
    """Join ``procs`` within one deadline ``seconds`` from now (each join waits only for what is left)."""
    end = _clock() + seconds
    for p in procs:
        p.join(max(0.0, end - _clock()))


def _stop_pool(ex: Any) -> None:
    procs = list((getattr(ex, "_processes", None) or {}).values())
    manager = getattr(ex, "_executor_manager_thread", None)     # (shutdown forgets it)
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    # one deadline for all the processes, not one each: N stuck processes cost 2 s + 10 s, not N × 12 s
    _join_all(procs, _TERM_GRACE_S)
    for p in procs:
        if p.is_alive():
            p.kill()
    _join_all(procs, _KILL_WAIT_S)     # SIGKILL cannot be refused; a loaded machine may take a moment
    # the manager thread sees its processes gone and closes its wake-up pipe; waiting for it here keeps
    # the interpreter's exit hook, which writes to that pipe, from racing its close (an OSError(9)
    # traceback from a thread, now and then, at the end of an interrupted run)
    if manager is not None:
        manager.join(5.0)


def _tracker_without_hangup() -> None:
    """Start multiprocessing's resource tracker (if it is not running) with SIGHUP blocked: it ignores
    SIGINT and SIGTERM itself but not SIGHUP, so a closed terminal killed it with the run, and the pool
    then printed "resource_tracker: process died unexpectedly" and a KeyError traceback per semaphore
    (R21). The tracker inherits the mask it was started with (:func:`stages.signals.signals_held`
    blocks SIGHUP too); opal's own process unwinds as the hang-up asks."""
    from multiprocessing import resource_tracker

    from .signals import signals_held

    with signals_held():
        resource_tracker.ensure_running()


@contextlib.contextmanager
def pool(workers: int, context: str | None = None, initializer: Any = None, initargs: tuple[Any, ...] = ()
         ) -> Iterator[Any]:
    """A :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes started by the
    multiprocessing ``context`` (None: the platform's default) that Ctrl-C or any error leaving the
    ``with`` stops at once (:func:`stop_pool`) instead of waiting for its jobs; otherwise shut down,
    waiting, as usual."""
    import multiprocessing as mp

    _tracker_without_hangup()
    ex = _pool_class()(max(1, int(workers)), mp_context=mp.get_context(context) if context else None,
                       initializer=_worker_start, initargs=(initializer, initargs))
    try:
        yield ex
    except BaseException:
        stop_pool(ex)
        raise
    ex.shutdown(wait=True)


@contextlib.contextmanager
def spawn_pool(workers: int, initializer: Any = None, initargs: tuple[Any, ...] = ()) -> Iterator[Any]:
    """A :func:`pool` of ``workers`` spawned processes (:func:`capped` at the CPUs there are), each with
    one BLAS thread (:func:`one_thread_children`) and set up by ``initializer(*initargs)``: the pool
    the stages share (spawned, not forked, so a child never inherits a parent's threads)."""
    with one_thread_children(), pool(capped(workers), "spawn", initializer, initargs) as ex:
        yield ex


# --- idle pool processes lent to a stage ------------------------------------------------------------

_SPARE: Any = None
"""In a process of a pool made by :func:`log_pool`: the semaphore counting the pool's processes that have
no job left to take (None elsewhere)."""


def _share_spare(sem: Any) -> None:
    global _SPARE
    _SPARE = sem


@contextlib.contextmanager
def log_pool(workers: int, jobs: int, lend: bool = True) -> Iterator[tuple[Any, Callable[[], None]]]:
    """``(pool, finished)``: a :func:`spawn_pool` of ``min(workers, jobs)`` processes for ``jobs`` jobs
    submitted at once, and the function to call as each job finishes. The jobs' stages may take the
    processes nobody uses with :func:`spare_workers`: the ``workers − jobs`` never started, and, once no
    job is left queued, each process that finishes (``finished`` lends it to the jobs still running). So
    one log's shape models build in two processes while the other logs are done. ``lend`` False: none
    are lent (each job's stages keep their one process)."""
    import multiprocessing as mp

    workers = capped(workers)
    n = max(1, min(workers, jobs))
    spare = mp.get_context("spawn").Semaphore(max(0, workers - n) if lend else 0)
    queued = jobs - n

    def finished() -> None:
        nonlocal queued
        if queued > 0:
            queued -= 1            # the process takes the next job
        elif lend:
            spare.release()

    with spawn_pool(n, _share_spare, (spare,)) as pool:
        yield pool, finished


@contextlib.contextmanager
def spare_workers(workers: int) -> Iterator[int]:
    """``workers`` plus every idle process of this process's :func:`log_pool`, taken for the duration and
    then given back (outside such a pool: ``workers``). For stages that can spread their work over
    processes (shape models, percepts): the results do not depend on how many."""
    got = 0
    if _SPARE is not None:
        while _SPARE.acquire(block=False):
            got += 1
    try:
        yield workers + got
    finally:
        for _ in range(got):
            _SPARE.release()


def simulate_job(job: tuple[Any, ...]) -> Any:
    """``(seed, out, duration[, scenario[, overrides]])``: simulate the babbling scenario (or the named
    one, with the simulator's parameter ``overrides``) to ``out`` (overwriting it); returns ``out``. A
    process-pool job of the evaluation sections."""
    from simulator.scenario import simulate

    seed, out, duration = job[:3]
    simulate(job[3] if len(job) > 3 else "babbling", seed, out, duration=duration, force=True,
             overrides=job[4] if len(job) > 4 else None)
    return out
