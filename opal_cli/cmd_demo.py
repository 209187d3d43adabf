"""``opal demo``: the main job on the built-in default scenario, as ``make demo`` runs it."""

from __future__ import annotations

from pathlib import Path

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


def _demo_steps(log: Path, table: Path, work: Path, out: Path, scenario: str, seed: int, duration: float | None,
                force: bool) -> None:
    from stages.errors import InputError
    from stages.summary import demo_window_of, summarise

    from .cmd_discover import individuate
    from .cmd_evaluate import evaluate
    from .cmd_simulate import ingest, simulate
    from .cmd_track import track

    simulate(scenario=scenario, seed=seed, out=log, duration=duration, force=force, set_=[])
    ingest(log=log, out=table, scan_topic="", pose="", pose_tolerance=0.2, bad_reading="no_return",
           refine_poses="none", force=force)
    for line in summarise(table):
        typer.echo(line)
    # Fig. 4.1 at 75 s and Fig. 4.6 over 55-75 s show the two pedestrians passing each other
    scan, t_from, t_to = demo_window_of(table)
    if not t_to > t_from:
        raise InputError(f"{log}: {t_to:.1f} s of scans, too short for the demo's figures: give a longer --duration "
                         "(the default is the scenario's)")
    individuate(scans=table, out=work, params=None, hindsight=False, force=force, overlay=work / "overlay.mcap",
                grid_period=5.0, figure_scan=scan)
    track(folder=work, params=None, force=force, overlay=None, figure=work / "fig_4_6.png", t_from=t_from, t_to=t_to)
    if scenario == "discovery":
        # every option given: a Typer command called as a function gets its OptionInfo defaults otherwise
        evaluate(section="discovery", log_or_dir=log, out=out / "report", work=out / "evaluation", params=None,
                 refine_poses=None, quick=False, sections=None, force=force)
