"""The process pools: idle processes lent to the stages still running (:func:`stages.workers.log_pool`,
:func:`stages.workers.spare_workers`), counted exactly, given back after use."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest

import stages.workers as w
from opal_cli.interrupts import signals_raised_between_imports
from tests.handlers import default_handlers


def _wait_for_signal(seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        time.sleep(0.01)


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


# --- SIGTERM: a job unwinds, the processes it started stop with it ------------------------------------


def _sigterm_blocked(_: int) -> bool:
    return signal.SIGTERM in signal.pthread_sigmask(signal.SIG_BLOCK, set())


def _grandchild(pid_file: str) -> None:
    import os

    Path(pid_file).write_text(str(os.getpid()))
    time.sleep(120.0)


def _writes_and_waits(folder: str) -> None:
    """A job that is writing an artifact (a temporary file beside it) and waits on a pool of its own."""
    from stages.artifacts import atomic_path

    with atomic_path(Path(folder) / "out.bin") as tmp:
        tmp.write_bytes(b"half")
        with w.spawn_pool(1) as inner:
            inner.submit(_grandchild, str(Path(folder) / "grandchild.pid")).result()


def _gone(pid: int) -> bool:
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")    # a zombie has stopped
    except (FileNotFoundError, ProcessLookupError):
        return True


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_a_stopped_pool_unwinds_its_jobs_removing_their_files_and_their_own_pools(tmp_path: Path):
    """SIGTERM (from stop_pool, or ``timeout`` and ``kill``) killed a pool's processes on the spot: a job's
    temporary file stayed, and the processes of the job's own pool ran on with no parent. Now the job
    unwinds and the process exits with 143 (not -15, killed by the signal)."""
    with w.spawn_pool(1) as ex:
        assert not any(ex.map(_sigterm_blocked, range(2)))     # blocked while started, then not
    assert not _sigterm_blocked(0)
    pid_file = tmp_path / "grandchild.pid"
    with pytest.raises(KeyboardInterrupt):
        with w.spawn_pool(1) as ex:
            fut = ex.submit(_writes_and_waits, str(tmp_path))
            deadline = time.monotonic() + 120
            while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
                time.sleep(0.05)
            procs = list(ex._processes.values())
            raise KeyboardInterrupt
    assert pid_file.exists(), fut
    grandchild = int(pid_file.read_text())
    assert [p.exitcode for p in procs] == [143]
    deadline = time.monotonic() + 30
    while not _gone(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(grandchild)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grandchild.pid"]    # no out.bin, no .out.bin.*.tmp


class _Stuck:
    """A pool process that ignores SIGTERM: each join waits its whole timeout on a fake ``clock`` (if
    one is given), after calling ``on_join`` the first time (if given)."""

    def __init__(self, clock: list[float] | None = None, on_join: Any = None) -> None:
        self.clock, self.on_join, self.killed, self.waits = clock, on_join, False, []

    def is_alive(self) -> bool:
        return not self.killed

    def terminate(self) -> None:
        pass

    def kill(self) -> None:
        self.killed = True

    def join(self, timeout: float) -> None:
        self.waits.append(timeout)
        if self.on_join is not None:
            hook, self.on_join = self.on_join, None
            hook()
        if not self.killed and self.clock is not None:
            self.clock[0] += timeout


def _executor(procs: list[_Stuck]) -> Any:
    """What :func:`stages.workers.stop_pool` reads of a pool: its processes, no manager thread."""
    class _Executor:
        _processes = dict(enumerate(procs))
        _executor_manager_thread = None

        def shutdown(self, wait: bool, cancel_futures: bool) -> None:
            pass
    return _Executor()


def test_stop_pool_gives_stuck_processes_one_deadline_not_one_each(monkeypatch):
    """Three processes that ignore SIGTERM: stop_pool waited 2 s for each in turn (6 s before the
    first SIGKILL, 2 s + 10 s per process at worst); now the three share the 2 s grace."""
    clock = [0.0]
    monkeypatch.setattr(w, "_clock", lambda: clock[0])
    procs = [_Stuck(clock) for _ in range(3)]
    w.stop_pool(_executor(procs))
    assert clock[0] == pytest.approx(w._TERM_GRACE_S)
    assert all(p.killed for p in procs)
    assert [p.waits[0] for p in procs] == pytest.approx([w._TERM_GRACE_S, 0.0, 0.0])


_PARENT = """
import sys, time
from pathlib import Path
import stages.workers as w
from tests.stages.test_workers import _writes_and_waits

folder = Path(sys.argv[1])
with (w.spawn_pool(2) if sys.argv[2] == "spawn" else w.pool(2, "fork")) as ex:
    ex.submit(_writes_and_waits, str(folder))        # one process busy, the other idle
    ex.submit(time.sleep, 0.01).result()
    while not (folder / "grandchild.pid").exists():
        time.sleep(0.05)
    time.sleep(0.5)
    (folder / "pool.pids").write_text(" ".join(str(p) for p in ex._processes))
    time.sleep(120)
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("context", ["spawn", "fork"])
def test_a_pool_whose_parent_is_killed_outright_unwinds_and_exits(tmp_path: Path, context: str):
    """SIGKILL of the parent left its pool's processes running for ever (they hold both ends of their
    queues' pipes, so they never saw it go): the busy one finished its job into a folder a re-run
    could be writing, the idle one waited. Now each sees its parent's sentinel close, unwinds its job
    (its temporary file removed, its own pool stopped) and exits. A forked process also forgets the
    held step it was forked in (it deferred every SIGTERM for ever)."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", _PARENT, str(tmp_path), context], cwd=root,
                            env={**os.environ, "PYTHONPATH": str(root)}, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "pool.pids").exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        pids = [int(p) for p in (tmp_path / "pool.pids").read_text().split()]
        grandchild = int((tmp_path / "grandchild.pid").read_text())
        assert len(pids) == 2 and not any(_gone(p) for p in pids)
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 30
    while not all(_gone(p) for p in [*pids, grandchild]) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [p for p in [*pids, grandchild] if not _gone(p)]
    for p in left:
        os.kill(p, 9)
    assert not left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grandchild.pid", "pool.pids"]   # no .out.bin.*.tmp


# --- from a mutation audit -------------------------------------------------------------------------------

def _unwinds_slowly(folder: str) -> None:
    Path(folder, "started").write_text("1")
    try:
        time.sleep(60)
    finally:
        time.sleep(0.5)
        Path(folder, "unwound").write_text("1")


def test_a_second_sigterm_does_not_cut_a_jobs_unwinding_short(tmp_path: Path):
    """`timeout` signals the process group, then stop_pool signals each process again."""
    with w.spawn_pool(1) as ex:
        ex.submit(_unwinds_slowly, str(tmp_path))
        deadline = time.monotonic() + 60
        while not (tmp_path / "started").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        (proc,) = ex._processes.values()
        os.kill(proc.pid, signal.SIGTERM)
        time.sleep(0.2)
        os.kill(proc.pid, signal.SIGTERM)
        proc.join(30)
    assert proc.exitcode == 143
    assert (tmp_path / "unwound").exists()


def _ctrl_c_again() -> None:
    """Ctrl-C again while stop_pool waits for its processes."""
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.05)


@default_handlers
def test_a_signal_while_stop_pool_waits_is_taken_after_every_process_is_ended():
    procs = [_Stuck(on_join=_ctrl_c_again), _Stuck()]
    with pytest.raises(KeyboardInterrupt):
        with signals_raised_between_imports():
            w.stop_pool(_executor(procs))
            _wait_for_signal(2.0)
    assert all(p.killed for p in procs)


def _write_later(path: str) -> None:
    time.sleep(0.5)
    Path(path).write_text("done")


def test_a_pool_left_normally_waits_for_its_jobs_and_ends_its_processes(tmp_path: Path):
    with w.spawn_pool(1) as ex:
        ex.submit(_write_later, str(tmp_path / "done"))
        procs = list(ex._processes.values())
    assert (tmp_path / "done").read_text() == "done"
    assert procs and not any(p.is_alive() for p in procs)


def test_the_parent_watch_signals_the_main_thread_once_the_sentinel_is_ready():
    """A parent that died while the process was still starting (its pid then another's parent) is
    still seen: the watch waits on multiprocessing's sentinel, ready once the parent has gone."""
    import threading

    got: list[str] = []
    r, wfd = os.pipe()
    os.close(wfd)                                   # the parent already gone
    old = signal.signal(signal.SIGTERM, lambda *_: got.append(threading.current_thread().name))
    try:
        t = threading.Thread(target=w._watch_parent, args=(r,), daemon=True)
        t.start()
        t.join(10)
        _wait_for_signal(0.5)
    finally:
        signal.signal(signal.SIGTERM, old)
        os.close(r)
    assert not t.is_alive() and got == ["MainThread"]
