"""SIGINT, SIGTERM and SIGHUP in opal's main process.

While a command runs, Ctrl-C raises :class:`KeyboardInterrupt` and SIGTERM or SIGHUP (a terminal or
ssh session closed; left alone under ``nohup``, which ignores it)
:class:`~stages.errors.Terminated` (a kind of it), so that each unwinds the command: files being
written are removed, worker pools are stopped (:mod:`stages.workers`), and
:func:`opal_cli.app.handled` says so in one line. Python's default for SIGTERM is to die on the spot,
leaving the workers running with no parent and temporary files behind.

Neither is raised in the middle of an import. An import cut short leaves extension modules half made,
and a C library may lose the exception: pyarrow imports pandas from C++ on its first conversion of a
Python list (0.4 s) and drops any error of that import, so Ctrl-C then was ignored (the run went on to
exit 0) or ended later in pandas' "partially initialized module" traceback. A signal that comes
during an import is raised once the imports have finished (at most 5 s later). One that comes within
a second of the first is the same request and is not raised again; a later one is raised at once.

The console script (:mod:`opal_cli.entry`, :func:`opal_cli.main.main`) holds these handlers from
before the command line is parsed to its exit: a signal before the command started is said as such
(Typer turned one while it parsed into a silent exit 130), and one after the command finished is
ignored, the outputs being complete (:func:`opal_cli.main.exit_quietly` then ignores both through
the interpreter's shutdown, whose first step takes Python's handlers away).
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
from stages.signals import deferred

from .entry import BEFORE_START, SIGNAL_WORDS

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
DEFAULTS: dict[int, Any] = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL,
                            signal.SIGHUP: signal.SIG_DFL}

#: a signal that comes within this many seconds of the first is the same request and changes nothing:
#: ``timeout`` sends its signal to the command and to its process group, so the command got two, and
#: the second cut the first's clean-up short (or an import the first had waited for); a double Ctrl-C
#: does the same. Later ones are raised at once, deferred or not. [s]
REPEAT_S = 1.0


class _State:
    """What the handlers know of the current invocation."""

    def __init__(self) -> None:
        self.resend: threading.Thread | None = None  # raises a deferred signal once the imports are done
        self.resending = False                       # set by that thread just before it raises the signal
        self.seen_at: float | None = None            # monotonic time of the first signal
        self.raised: int | None = None               # the signal raised as an exception, if one was
        self.started = False                         # a command (opal_cli.app.handled) has started
        self.done = False                            # ... and has finished: later signals are ignored
        self.said = False                            # handled has said the interrupt in its line


_state = _State()


def importing() -> bool:
    """Some module's code is running its import in this process (importlib marks the module's spec
    ``_initializing`` while it does; ``__main__`` aside, which a ``python -c`` never finishes)."""
    return any(getattr(getattr(m, "__spec__", None), "_initializing", False)
               for name, m in list(sys.modules.items()) if name != "__main__")


def on_signal(signum: int, frame: Any) -> None:
    """The handler of SIGINT and SIGTERM (see the module doc)."""
    if deferred(signum):                        # a step that must not be cut in two is running
        return
    st = _state
    now = time.monotonic()
    if st.done:                                 # the command has finished: nothing to stop
        return
    if st.resending:                            # the deferred signal, its imports done
        st.resend, st.resending = None, False
    elif st.seen_at is not None and now - st.seen_at < REPEAT_S:
        return
    elif st.seen_at is None and importing():
        st.seen_at = now
        st.resend = threading.Thread(target=_raise_after_imports, args=(signum,), name="opal-signal", daemon=True)
        st.resend.start()
        return
    else:
        st.resend = None
        st.seen_at = now if st.seen_at is None else st.seen_at
    st.raised = signum
    raise KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def _raise_after_imports(signum: int) -> None:
    deadline = time.monotonic() + 5.0
    while importing() and time.monotonic() < deadline:
        time.sleep(0.01)
    if _state.resend is threading.current_thread():     # not raised already by a later signal
        _state.resending = True
        signal.raise_signal(signum)                     # the main thread runs :func:`on_signal` again


@contextlib.contextmanager
def signals_raised_between_imports(replacing: Any = None, leaving: Any = None) -> Iterator[None]:
    """SIGINT and SIGTERM raised as exceptions, never inside an import, for the duration: in the main
    thread, and only in place of Python's default handlers or of ``replacing`` (a handler someone else
    set is left alone). A signal still deferred when the body ends is raised here. Afterwards Python's
    defaults again, or ``leaving`` (the console script keeps :func:`on_signal` to its end)."""
    st = _state
    mine = [s for s in SIGNALS if threading.current_thread() is threading.main_thread()
            and (signal.getsignal(s) is DEFAULTS[s] or (replacing is not None and signal.getsignal(s) is replacing))]
    if not mine:
        yield
        return
    _state.__init__()                           # type: ignore[misc]  # a fresh invocation
    for s in mine:
        signal.signal(s, on_signal)
    try:
        yield
    finally:
        raised: BaseException | None = None
        if st.resend is not None:
            try:
                st.resend.join(6.0)     # its signal is pending then: the handler takes it next
            except KeyboardInterrupt as ex:
                raised = ex             # taken already, while joining
        for s in mine:
            while True:
                try:                    # signal.signal() runs pending handlers first: ours may raise
                    signal.signal(s, DEFAULTS[s] if leaving is None else leaving)
                    break
                except KeyboardInterrupt as ex:
                    raised = ex
        st.resend, st.resending = None, False
        if raised is not None:
            raise raised


def command_started() -> None:
    """The outermost command has started (:func:`opal_cli.app.handled`)."""
    _state.started = True


def interrupt_said() -> None:
    """A command has said the interrupt in its line (:func:`opal_cli.app.handled`, at any depth)."""
    _state.said = True


def command_finished() -> None:
    """The outermost command has finished: a signal from now on ends nothing (see the module doc)."""
    _state.done = True


def unsaid_interrupt() -> tuple[str, int] | None:
    """The line and exit code of a signal raised in this invocation that no command has said (one
    that came before the command started, while Typer parsed its line), else None."""
    st = _state
    if st.raised is None or st.said:
        return None
    what, code = SIGNAL_WORDS.get(st.raised, SIGNAL_WORDS[signal.SIGINT])
    if st.started:
        return f"{what}; no file was left half-written", code
    return f"{what} {BEFORE_START}", code


def said_as(ex: KeyboardInterrupt) -> tuple[str, int]:
    """How an interrupt raised here is said and the code it exits with: ("terminated", 143) for
    :class:`~stages.errors.Terminated`, ("interrupted", 130) for Ctrl-C."""
    return SIGNAL_WORDS[getattr(ex, "signum", signal.SIGTERM) if isinstance(ex, Terminated) else signal.SIGINT]
