"""``opal demo``: the main job on the built-in default scenario, as ``make demo`` runs it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from .app import RUNS, app, handled


@app.command(rich_help_panel=RUNS)
@handled
def demo(
    out: Path = typer.Option(Path("out/demo"), help="folder for the demo's artifacts"),
    scenario: str = typer.Option("discovery", help="scenario to run"),
    seed: int = typer.Option(1, help="random seed"),
    duration: float = typer.Option(None, help="simulated seconds at most: the log ends there or when the "
                                   "scenario's programme does (default: the scenario's duration)"),
    force: bool = typer.Option(False, help="overwrite earlier demo artifacts"),
) -> None:
    """The main job on the built-in default scenario: simulate, ingest, summarise, then discover
    objects (individuate, track, with Figs. 4.1 and 4.6) and evaluate discovery against the truth."""
    from stages.artifacts import artifact_file, earlier_outputs_kept_on_failure
    from stages.errors import OutputError

    log = out / f"{scenario}.mcap"
    table = out / artifact_file("scans")
    work = out / "discovery"
    for done in (log, table, work / artifact_file("snapshots"), out / "report" / "discovery" / "results.json"):
        if done.exists() and not force:     # an earlier demo's results: refused before any work
            raise OutputError(f"{done}: already exists (use --force to overwrite)")
    owned = (log, table, work, out / "report", out / "evaluation")     # what the steps write
    # a failed demo leaves none of its steps' outputs; one run again with --force that fails or is
    # interrupted leaves the earlier demo's whole (it left new snapshots beside the old tracks)
    with earlier_outputs_kept_on_failure(owned):
        _demo_steps(log, table, work, out, scenario, seed, duration, force)


def call_command(command: Callable[..., Any], **given: Any) -> Any:
    """Call a Typer command as a function. Typer fills a parameter it did not parse with its declared
    default only when it parses the command line. Called as a function, an old-style
    ``= typer.Option(...)`` parameter left out would arrive as the ``OptionInfo`` itself, which made
    ``opal demo`` fail twice when a command gained an option. Here every option not given takes its
    declared default."""
    import inspect

    from typer.models import ParameterInfo

    kwargs: dict[str, Any] = {}
    for name, p in inspect.signature(command).parameters.items():
        if name in given:
            kwargs[name] = given.pop(name)
        elif isinstance(p.default, ParameterInfo):
            kwargs[name] = p.default.default
    if given:
        raise TypeError(f"{command.__name__}() has no parameter {', '.join(sorted(given))}")
    return command(**kwargs)


def _demo_steps(log: Path, table: Path, work: Path, out: Path, scenario: str, seed: int, duration: float | None,
                force: bool) -> None:
    from stages.errors import InputError
    from stages.summary import demo_window_of, summarise

    from .cmd_discover import individuate
    from .cmd_evaluate import evaluate
    from .cmd_simulate import ingest, simulate
    from .cmd_track import track

    call_command(simulate, scenario=scenario, seed=seed, out=log, duration=duration, force=force)
    call_command(ingest, log=log, out=table, force=force)
    for line in summarise(table):
        typer.echo(line)
    # Fig. 4.1 at 75 s and Fig. 4.6 over 55-75 s show the two pedestrians passing each other
    scan, t_from, t_to = demo_window_of(table)
    if not t_to > t_from:
        raise InputError(f"{log}: {t_to:.1f} s of scans, too short for the demo's figures: give a longer --duration "
                         "(the default is the scenario's)")
    call_command(individuate, scans=table, out=work, force=force, overlay=work / "overlay.mcap", grid_period=5.0,
                 figure_scan=scan)
    call_command(track, folder=work, force=force, figure=work / "fig_4_6.png", t_from=t_from, t_to=t_to)
    if scenario == "discovery":
        call_command(evaluate, section="discovery", log_or_dir=log, out=out / "report", work=out / "evaluation",
                     force=force)
