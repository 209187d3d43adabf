"""Signals held back over a short step that must not be cut in two (starting a pool's process,
stopping a pool, renaming a command's outputs into place), then replayed.

Blocking SIGINT and SIGTERM in the main thread does not keep their Python handlers out: the kernel
gives a signal this thread blocks to another thread (a pool's manager thread, a queue's feeder),
whose C handler marks it, and Python runs the handler in the main thread at its next instruction.
One did, between a process's start and its entry in the pool's table: the pool stopped without it,
and it waited on its pipe for ever with no parent (5 of 36 interrupted build-models runs; it also
held the caller's stderr open). Swapping the handlers for a recorder and back cannot be made safe
either: between putting back one and the other, the first may run and raise, and the second stays
swapped. So opal's own handlers (:func:`opal_cli.interrupts.on_signal`,
:func:`stages.workers._on_terminate`) ask :func:`deferred` first, and while a step is held they
only note the signal; it is raised again when the last held step ends. Handlers of others (Python's
default, in a test) are not held back.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

_held = 0                   # held steps running in the main thread
_noted: list[int] = []      # signals that came meanwhile, to raise again when the last one ends


def forget_held() -> None:
    """In a forked child: no step is held there, though its parent was holding one when it forked
    (a pool starts its processes in a held step), and nothing is noted. Without this a forked pool
    process deferred every SIGTERM for ever: stop_pool's, and its own on its parent's death."""
    global _held
    _held = 0
    _noted.clear()


def deferred(signum: int) -> bool:
    """For opal's handlers: whether a step is held now, in which case ``signum`` is noted to be raised
    again after it and the handler should return at once."""
    if _held:
        if signum not in _noted:
            _noted.append(signum)
        return True
    return False


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM held back for the duration (in the main thread; elsewhere nothing is held):
    blocked, so that a process started meanwhile inherits them blocked
    (:func:`stages.workers._worker_start` unblocks SIGTERM), and noted by opal's handlers instead of
    raised (:func:`deferred`); then the first noted raised again. "First" is the order the handlers
    ran in: while the main thread is blocked in a call (a join, a process start), signals another
    thread received wait, and Python then runs their handlers in signal-number order, so SIGINT
    (2) is noted before a SIGTERM (15) that came earlier."""
    global _held
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _held += 1
    mask = None
    try:
        if hasattr(signal, "pthread_sigmask"):
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM, signal.SIGHUP})
        yield
    finally:
        try:
            if mask is not None:    # (what was blocked reaches the handlers now, which note it)
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        finally:
            _held -= 1
            if not _held and _noted:
                first = _noted[0]
                _noted.clear()
                signal.raise_signal(first)      # its handler now, the step done
