"""SIGINT and SIGTERM while a command runs, in opal's main process.

Ctrl-C raises :class:`KeyboardInterrupt` and SIGTERM :class:`~stages.errors.Terminated` (a kind of
it), so that both unwind the command: files being written are removed, worker pools are stopped
(:mod:`stages.workers`), and :func:`opal_cli.app.handled` says so in one line. Python's default for
SIGTERM is to die on the spot, leaving the workers running with no parent and temporary files behind.

Neither is raised in the middle of an import. An import cut short leaves extension modules half made,
and a C library may lose the exception: pyarrow imports pandas from C++ on its first conversion of a
Python list (0.4 s) and drops any error of that import, so Ctrl-C then was ignored (the run went on to
exit 0) or ended later in pandas' "partially initialized module" traceback. A signal that comes
during an import is raised once the imports have finished (at most 5 s later). One that comes within
a second of the first is the same request and is not raised again; a later one is raised at once.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from stages.errors import Terminated

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_DEFAULTS = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}

_resend: threading.Thread | None = None     # raises a deferred signal once the imports are done
_resending = False                          # set by that thread just before it raises the signal
_seen_at: float | None = None               # monotonic time of the command's first signal

#: a signal that comes within this many seconds of the first is the same request and changes nothing:
#: ``timeout`` sends its signal to the command and to its process group, so the command got two, and
#: the second cut the first's clean-up short (or an import the first had waited for); a double Ctrl-C
#: does the same. Later ones are raised at once, deferred or not. [s]
REPEAT_S = 1.0


def importing() -> bool:
    """Some module's code is running its import in this process (importlib marks the module's spec
    ``_initializing`` while it does; ``__main__`` aside, which a ``python -c`` never finishes)."""
    return any(getattr(getattr(m, "__spec__", None), "_initializing", False)
               for name, m in list(sys.modules.items()) if name != "__main__")


def _on_signal(signum: int, frame: Any) -> None:
    global _resend, _resending, _seen_at
    now = time.monotonic()
    if _resending:                              # the deferred signal, its imports done
        _resend, _resending = None, False
    elif _seen_at is not None and now - _seen_at < REPEAT_S:
        return
    elif _seen_at is None and importing():
        _seen_at = now
        _resend = threading.Thread(target=_raise_after_imports, args=(signum,), name="opal-signal", daemon=True)
        _resend.start()
        return
    else:
        _resend, _seen_at = None, now if _seen_at is None else _seen_at
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _raise_after_imports(signum: int) -> None:
    global _resending
    deadline = time.monotonic() + 5.0
    while importing() and time.monotonic() < deadline:
        time.sleep(0.01)
    if _resend is threading.current_thread():   # not raised already by a later signal
        _resending = True
        signal.raise_signal(signum)             # the main thread runs :func:`_on_signal` again


@contextlib.contextmanager
def signals_raised_between_imports() -> Iterator[None]:
    """SIGINT and SIGTERM raised as exceptions, never inside an import, for the duration: in the main
    thread, and only in place of Python's default handlers (a handler someone else set is left
    alone). A signal still deferred when the body ends is raised here."""
    global _resend, _resending, _seen_at
    mine = [s for s in SIGNALS if threading.current_thread() is threading.main_thread()
            and signal.getsignal(s) is _DEFAULTS[s]]
    if not mine:
        yield
        return
    _resend, _resending, _seen_at = None, False, None
    for s in mine:
        signal.signal(s, _on_signal)
    try:
        yield
    finally:
        raised: BaseException | None = None
        if _resend is not None:
            try:
                _resend.join(6.0)       # its signal is pending then: the handler takes it next
            except KeyboardInterrupt as ex:
                raised = ex             # taken already, while joining
        for s in mine:
            while True:
                try:                    # signal.signal() runs pending handlers first: ours may raise
                    signal.signal(s, _DEFAULTS[s])
                    break
                except KeyboardInterrupt as ex:
                    raised = ex
        _resend, _resending, _seen_at = None, False, None
        if raised is not None:
            raise raised
