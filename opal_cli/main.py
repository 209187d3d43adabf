"""Entry point of the ``opal`` console script.

Each ``cmd_*.py`` module registers its commands on the shared :data:`opal_cli.app.app`; this
module only imports them. Commands parse arguments and call stages, nothing else.
"""

from __future__ import annotations

import sys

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


def main() -> None:
    sys.exit(run())


if __name__ == "__main__":
    main()
