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
    try:
        code = run()
    except KeyboardInterrupt:   # outside a command (a command's own is :func:`~opal_cli.app.handled`'s)
        _interrupted()
    sys.exit(code)


if __name__ == "__main__":
    main()
