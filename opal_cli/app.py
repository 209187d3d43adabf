"""The shared Typer app of the ``opal`` console script, and its error handling.

Every :class:`~stages.errors.OpalError` becomes one line on stderr (``opal: error: ...``) and exit
code 2; warnings are one line each (``opal: warning: ...``), those the stages raise with
:func:`warnings.warn` too. No traceback reaches the user unless ``OPAL_DEBUG=1`` is set. A usage
error (an unknown option or command, a missing argument, a value that does not parse) is one such
line too, from :func:`run` (the console script), not Typer's boxed panel.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import typer
import typer.main

from stages.artifacts import forget_made_folders, remove_made_folders
from stages.errors import InputError, OpalError

from .interrupts import command_finished, command_started, interrupt_said, said_as, signals_raised_between_imports

# Markdown, not Typer's default Rich markup: that takes "[ingest]" for a tag and keeps a docstring's line breaks
app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  rich_markup_mode="markdown", help="opal: objects, shapes, classes and actions from 2D laser logs.")

#: the panels of `opal --help`: commands in the order of the work they do
LOGS = "Logs"
STAGES = "Stages, one at a time"
RUNS = "The whole pipeline and the reproduction"

F = TypeVar("F", bound=Callable[..., Any])
T = TypeVar("T")


def _show_version(value: bool) -> None:
    if value:
        from stages.artifacts import OPAL_VERSION

        typer.echo(f"opal {OPAL_VERSION}")
        raise typer.Exit()


@app.callback()
def _options(version: bool = typer.Option(False, "--version", callback=_show_version, is_eager=True,
                                          help="print opal's version and exit")) -> None:
    pass


def warn(msg: str) -> None:
    typer.echo(f"opal: warning: {msg}", err=True)


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    """:func:`warnings.showwarning` while a command runs: the message alone, as :func:`warn` prints it
    (not Python's two lines of file, line number and source)."""
    warn(str(message))


def error(msg: str) -> None:
    """The one line of an error on stderr (:func:`fail` and :func:`run` print every error with it)."""
    typer.echo(f"opal: error: {msg}", err=True)


def fail(msg: str, code: int = 2) -> None:
    """Say ``msg`` as one line (a library's message may hold line breaks) and exit with ``code``."""
    error("; ".join(part.strip() for part in str(msg).splitlines() if part.strip()) or str(msg))
    raise typer.Exit(code)


def from_options(cls: type[T], options: dict[str, str], **values: Any) -> T:
    """``cls(**values)`` for a command whose options set those fields, a refused value said by its
    option: ``--pose-tolerance -1.0 is below its minimum 0.0 s``, not ``IngestParams.pose_tolerance =
    -1.0 ...``, which names a field the user never typed. ``options``: field → option name."""
    from stages.errors import ParameterError

    try:
        return cls(**values)
    except ParameterError as err:
        text = str(err)
        for field, option in options.items():
            for head in (f"{cls.__name__}.{field} = ", f"{cls.__name__}.{field} "):
                if text.startswith(head):
                    raise ParameterError(f"{option} {text[len(head):]}") from None
        raise


def output_file(text: str) -> Path:
    """The ``parser`` of an option that names a file to write: a path, refused when it names a folder
    by its spelling: it ends in a separator, ``.`` or ``..`` (:class:`~pathlib.Path` drops a trailing
    ``/`` or ``/.``, so ``-o newdir/`` would write a file named ``newdir``), or it is empty."""
    last = text.replace(os.sep, "/").rsplit("/", 1)[-1]
    if not text.strip():
        raise typer.BadParameter("an empty path; give a file name for this output")
    if last in ("", ".", ".."):
        raise typer.BadParameter(f"{text}: names a folder; give a file name for this output")
    return Path(text)


_depth = 0      # handled commands running (``opal demo`` calls ``simulate`` and others)


def _not_utf8(values: Any) -> str | None:
    """The first path among a command's arguments whose name is not valid UTF-8 (bytes the file system
    holds, which Python keeps as surrogates): pyarrow cannot open such a path."""
    for v in values:
        for q in (v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(q, Path):
                try:
                    str(q).encode("utf-8")
                except UnicodeEncodeError:
                    return os.fsencode(q).decode("utf-8", "backslashreplace")
    return None


def handled(fn: F) -> F:
    """Turn OpalError (and a few OS errors) into one line on stderr and a non-zero exit; a command
    that fails removes the output folders it made that are still empty."""
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        global _depth
        if _depth == 0:
            forget_made_folders()
        _depth += 1
        ok = False
        try:
            bad = _not_utf8(list(args) + list(kwargs.values()))
            if bad is not None:
                raise InputError(f"{bad}: a name that is not valid UTF-8; opal's table library cannot use "
                                 "it: rename it")
            outer = _depth == 1
            with warnings.catch_warnings(), signals_raised_between_imports() if outer else contextlib.nullcontext():
                if outer:
                    warnings.showwarning = _show_warning
                    command_started()       # (inside: installing the handlers starts their state afresh)
                out = fn(*args, **kwargs)
            ok = True
            return out
        except typer.Exit as ex:
            ok = ex.exit_code == 0
            raise
        except OpalError as err:
            if os.environ.get("OPAL_DEBUG"):
                raise
            fail(str(err))
        except KeyboardInterrupt as ex:
            what, code = said_as(ex)
            interrupt_said()
            fail(f"{what}; no file was left half-written", code)
        except MemoryError as err:
            if os.environ.get("OPAL_DEBUG"):
                raise
            # numpy says how much it wanted ("Unable to allocate 327. MiB for an array ..."); a parameter
            # in range can still ask for more than the machine has (a fine grid over a large map)
            fail(f"out of memory ({' '.join(str(err).split()) or 'MemoryError'}): this machine has not enough for "
                 "these inputs and parameters")
        except BrokenPipeError:
            # the reader of our output went away (``opal inspect DIR | head``): stop quietly, as other
            # tools do, with the shell's code for a pipe closed under a writer (128 + SIGPIPE)
            _silence_stdout()
            raise typer.Exit(141) from None
        except OSError as err:
            if os.environ.get("OPAL_DEBUG"):
                raise
            fail(f"{err.filename or ''}: {err.strerror or err}".lstrip(": "))
        finally:
            _depth -= 1
            if _depth == 0:
                if not ok:
                    remove_made_folders()
                forget_made_folders()
                command_finished()
    return wrapper  # type: ignore[return-value]


#: the base class of the usage errors Typer's parser raises. Typer 0.29 vendors click as a private
#: module, older ones use click itself; either way its public ``BadParameter`` derives from it.
_CLICK_EXCEPTION: type[Exception] = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def usage_line(err: Exception, args: list[str]) -> str:
    """One line for a usage error of Typer's parser on the command line ``args``: the command it
    concerns, click's message with its whitespace folded, and where to read the command's usage."""
    ctx = getattr(err, "ctx", None)
    if ctx is not None:
        command = ctx.command_path.partition(" ")[2]     # "opal run" → "run"; "opal" → ""
    else:                                               # an option's missing value has no context: the
        commands = typer.main.get_command(app).commands  # command is the first word that names one
        command = next((a for a in args if not a.startswith("-")), "")
        command = command if command in commands else ""
    path = f"opal {command}".strip()
    msg = " ".join(err.format_message().split()).rstrip(".")
    if msg[:1].isupper() and msg[1:2].islower():
        msg = msg[0].lower() + msg[1:]                  # "No such option" → "no such option"
    return f"{command + ': ' if command else ''}{msg}; see '{path} --help'"


def run(args: list[str] | None = None) -> int:
    """Run the app on ``args`` (default: ``sys.argv[1:]``) and return the exit code. As Typer's own
    standalone mode, but a usage error is one line on stderr (``opal: error: run: no such option:
    --bogus; see 'opal run --help'``), exit 2, as every other error of opal is."""
    args = sys.argv[1:] if args is None else list(args)
    try:
        code = app(args=args, prog_name="opal", standalone_mode=False)
    except _CLICK_EXCEPTION as err:
        if type(err).__name__ == "NoArgsIsHelpError":     # `opal` alone: the help, as standalone mode shows it
            text = err.format_message()                     # (Rich has printed it already; plain click has not)
            if text.strip():
                typer.echo(text, err=True)
        else:
            error(usage_line(err, args))
        return int(getattr(err, "exit_code", 2))
    except typer.Abort:
        error("aborted")
        return 1
    except SystemExit as ex:        # Typer's own exit on a closed pipe (help cut short by its reader): 1
        if isinstance(ex.__context__, BrokenPipeError):
            _silence_stdout()
            return 141              # as a command's output cut short ends (:func:`handled`)
        raise
    return code if isinstance(code, int) else 0        # a command's return value is not an exit code


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush at exit finds no closed pipe."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass                # a stdout with no file descriptor (a test's capture): nothing to flush


class Progress:
    """A one-line progress display on stderr (only when stderr is a terminal). ``speed``: also show
    ``done`` per second of wall time as a factor (simulated seconds: the real-time factor)."""

    def __init__(self, label: str, total: float, unit: str, speed: bool = True) -> None:
        self.label, self.total, self.unit, self.speed = label, total, unit, speed
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()

    def __call__(self, done: float, total: float | None = None) -> None:
        """Show ``done`` of the total (``total`` replaces it, for work counted only once started)."""
        if total is not None:
            self.total = total
        if not self.tty:
            return
        frac = min(1.0, done / self.total) if self.total > 0 else 1.0
        bar = "#" * int(30 * frac)
        count = f"{done:8.1f}/{self.total:.0f}" if self.speed else f"{done:.0f}/{self.total:.0f}"
        rate = f" ({done / max(time.monotonic() - self.t0, 1e-9):.0f}×)" if self.speed else ""
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {count} {self.unit}{rate}")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


