"""Error classes of opal.

Every error a user can cause (bad input file, bad parameter, unknown name) is an :class:`OpalError`;
the CLI turns it into one line on stderr and a non-zero exit, never a traceback.
"""

from __future__ import annotations


class OpalError(Exception):
    """Base class of every error opal reports to its user."""


class InputError(OpalError):
    """An input file is missing, unreadable, truncated or has the wrong content."""


class ParameterError(OpalError, ValueError):
    """A parameter is out of range, of the wrong type or unknown."""


class OutputError(OpalError):
    """An output cannot be written (exists without --force, unwritable folder)."""


class SectionSkipped(OpalError):
    """A reproduction section cannot run on this machine for a reason that is not an error of the run
    (the real-data folder is not beside the repository and ``$OPAL_REAL_DATA`` is unset): the section
    is reported as skipped, its targets as not measured, and the command still succeeds."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a CI job's time limit, ``timeout``) or SIGHUP (the terminal or the ssh
    session closed) while a command runs: handled as Ctrl-C is, so that every file being written is
    removed and every worker process stopped, and said as "terminated" (143) or "hung up" (129), the
    shell's codes. ``signum`` is the signal."""

    def __init__(self, signum: int = 15) -> None:
        super().__init__()
        self.signum = signum
