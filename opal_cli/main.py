"""Entry point of the ``opal`` console script.

Each ``cmd_*.py`` module registers its commands on the shared :data:`opal_cli.app.app`; this
module only imports them. Commands parse arguments and call stages, nothing else.
"""

from __future__ import annotations

import sys


def _interrupted() -> None:
    """Ctrl-C before a command has started (while Python imports opal's libraries, about 0.3 s, or
    while Typer parses the command line): one line and the shell's code for SIGINT, no traceback.
    No file has been written yet. Written without Typer, which may not be imported yet."""
    sys.stderr.write("opal: error: interrupted before the command started; nothing was written\n")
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
    """Run the command line with :mod:`opal_cli.interrupts`' handlers from before its parsing to the
    process's end (then signals are ignored: the command has finished)."""
    import signal

    from .app import error
    from .entry import before_start
    from .interrupts import signals_raised_between_imports, unsaid_interrupt

    code: int | None = None
    try:
        with signals_raised_between_imports(replacing=before_start, leaving=signal.SIG_IGN):
            code = run()
    except KeyboardInterrupt as ex:   # outside a command (a command's own is :func:`~opal_cli.app.handled`'s)
        from stages.errors import Terminated

        code = 143 if isinstance(ex, Terminated) else 130
    unsaid = unsaid_interrupt()
    if unsaid is not None:                  # before the command started: Typer made it a silent 130
        error(unsaid[0])
        code = unsaid[1]
    sys.exit(code)


if __name__ == "__main__":
    main()
