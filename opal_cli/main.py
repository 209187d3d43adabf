"""Entry point of the ``opal`` console script.

Each ``cmd_*.py`` module registers its commands on the shared :data:`opal_cli.app.app`; this
module only imports them. Commands parse arguments and call stages, nothing else.
"""

from __future__ import annotations

import sys
import time
from typing import Any


def _interrupted() -> None:
    """Ctrl-C before a command has started (while Python imports opal's libraries, about 0.3 s, or
    while Typer parses the command line): one line and the shell's code for SIGINT, no traceback.
    No file has been written yet. Written without Typer, which may not be imported yet."""
    from .entry import BEFORE_START

    sys.stderr.write(f"opal: error: interrupted {BEFORE_START}\n")
    sys.stderr.flush()
    raise SystemExit(130)


try:
    # in the order `opal --help` lists them within each panel (logs; stages; whole runs)
    from . import cmd_simulate  # noqa: F401  (registers commands)
    from . import cmd_inspect  # noqa: F401  (registers commands)
    from . import cmd_discover  # noqa: F401  (registers commands)
    from . import cmd_track  # noqa: F401  (registers commands)
    from . import cmd_shapes  # noqa: F401  (registers commands)
    from . import cmd_structural  # noqa: F401  (registers commands)
    from . import cmd_actions  # noqa: F401  (registers commands)
    from . import cmd_run  # noqa: F401  (registers commands)
    from . import cmd_evaluate  # noqa: F401  (registers commands)
    from . import cmd_demo  # noqa: F401  (registers commands)
    from .app import app, run  # noqa: F401  (app: the Typer app, as tests and users import it)
except KeyboardInterrupt:
    _interrupted()


def main() -> None:
    """Run the command line with :mod:`opal_cli.interrupts`' handlers from before its parsing to its
    exit (once the command has finished, they ignore signals; so does :func:`exit_quietly`)."""
    from .app import error
    from .entry import before_start
    from .interrupts import on_signal, said_as, signals_raised_between_imports, unsaid_interrupt

    code: int | None = None
    try:
        with signals_raised_between_imports(replacing=before_start, leaving=on_signal):
            code = run()
    except KeyboardInterrupt as ex:   # outside a command (a command's own is :func:`~opal_cli.app.handled`'s)
        code = said_as(ex)[1]
    unsaid = unsaid_interrupt()
    if unsaid is not None:                  # before the command started: Typer made it a silent 130
        error(unsaid[0])
        code = unsaid[1]
    exit_quietly(code)


#: how long the interpreter's shutdown may take once the command has finished before it is ended [s]
EXIT_GRACE_S = 30.0


def exit_quietly(code: int | None) -> None:
    """Exit with ``code``, SIGINT and SIGTERM ignored meanwhile. The shutdown that follows (threads
    joined, modules freed: about 0.2 s after a track run) first takes Python's handlers away, and a
    signal then ended the finished process by its default action, with no word (−15 in 7 of 12 tries
    of SIGTERM in a track run's last 0.3 s). Ignored signals stay ignored through it; so that a
    shutdown that hangs can still be ended, a watchdog ends the process after EXIT_GRACE_S."""
    import os
    import signal
    import threading

    def watchdog() -> None:
        time.sleep(EXIT_GRACE_S)
        os.write(2, f"opal: error: still exiting {EXIT_GRACE_S:g} s after the command finished; ended\n".encode())
        os._exit(code if isinstance(code, int) else 1)

    default_hook = sys.unraisablehook

    def quiet(u: Any) -> None:
        # A signal that arrived just as its handler became SIG_IGN is reported by CPython as an
        # unraisable "OSError: Signal 15 ignored due to race condition", a traceback on stderr (5 of
        # 52 runs of tests/test_interrupts' shutdown test): it is a signal ignored, as asked.
        if isinstance(u.exc_value, OSError) and "ignored due to race condition" in str(u.exc_value):
            return
        default_hook(u)

    sys.unraisablehook = quiet
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(s) is signal.SIG_IGN:
            continue                # ignored already (nohup)
        while True:
            try:                    # (a pending signal is taken first, by the handler still there)
                signal.signal(s, signal.SIG_IGN)
                break
            except KeyboardInterrupt:
                pass
    threading.Thread(target=watchdog, name="opal-exit", daemon=True).start()
    sys.exit(code)


if __name__ == "__main__":
    main()
