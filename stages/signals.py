"""Signals held back over a short step that must not be cut in two (starting a pool's process,
renaming a command's outputs into place), then replayed."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM held back for the duration, in the main thread, and replayed after it.

    Blocked, so that a process started meanwhile inherits them blocked (:func:`stages.workers._worker_start` unblocks
    SIGTERM); and their Python handlers replaced by a recorder, since blocking them here does not keep
    their handlers out: the kernel gives a signal this thread blocks to another thread (a pool's
    manager thread, a queue's feeder), whose C handler marks it, and Python runs the handler in this
    thread at its next instruction. One did, between a process's start and its entry in the pool's
    table: the pool stopped without it, and it waited on its pipe for ever with no parent (5 of 36
    interrupted build-models runs; it also held the caller's stderr open). Also held while a command's
    outputs are renamed into place together (:func:`stages.artifacts.renamed_together`)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    got: list[int] = []
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    handlers: dict[int, Any] = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(s) is not None:         # None: a handler set outside Python, left alone
                handlers[s] = signal.signal(s, lambda signum, frame: got.append(signum))
        yield
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)         # (runs what is pending first: the recorder takes it)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        if got:
            signal.raise_signal(got[0])     # the real handler now, the step done
