"""``opal track``: trackers over the snapshots of a discovery folder (thesis §4.2.2, §4.3.1)."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import STAGES, app, handled, output_file, warn


@app.command(rich_help_panel=STAGES)
@handled
def track(
    folder: Path = typer.Argument(..., help="a folder holding snapshots.parquet (from `opal individuate`)"),
    params: Path = typer.Option(None, "--params", help="TOML file overriding the discovery parameters"),
    force: bool = typer.Option(False, help="overwrite existing tracks"),
    overlay: Path = typer.Option(None, "--overlay", parser=output_file, metavar="<path>",
                                 help="also write the trackers as a Foxglove MCAP overlay"),
    figure: Path = typer.Option(None, "--figure", parser=output_file, metavar="<path>",
                                 help="also draw Fig. 4.6 (tracker paths) as a PNG"),
    t_from: float = typer.Option(None, "--from", help="figure window start, s since the log's first scan"),
    t_to: float = typer.Option(None, "--to", help="figure window end, s since the log's first scan"),
) -> None:
    """Follow unique clear successors through the snapshots; write tracks.parquet and
    track_relations.parquet (merge/split relations) into FOLDER."""
    from stages.artifacts import check_writable
    from stages.errors import ParameterError
    from stages.track import (check_figure_window, check_track_outputs, load_params, plot_tracks, track as run,
                              write_overlay)

    if figure is not None and (t_from is None or t_to is None):
        raise ParameterError("--figure needs --from and --to (seconds)")
    if figure is None and (t_from is not None or t_to is not None):
        raise ParameterError("--from and --to set Fig. 4.6's window: give --figure PNG too")
    check_track_outputs(folder, overlay, figure)
    if figure is not None and figure.suffix.lower() != ".png":
        raise ParameterError(f"--figure {figure}: Fig. 4.6 is written as a PNG; name it .png")
    if figure is not None:   # before the work: a window the log does not reach fails here
        check_figure_window(folder, t_from, t_to)
    for view in (overlay, figure):   # and so does a view that could not be written
        if view is not None:
            check_writable(view, force)
    p = load_params(params)
    res = run(folder, p, force=force)
    for w in res.warnings:
        warn(w)
    c = res.counts()
    typer.echo(f"{folder}: {c['trackers']} trackers over {c['assignments']} snapshots, "
               f"{c['merges']} merges, {c['splits']} splits"
               + (f", {c['resets']} pose-jump resets" if c["resets"] else ""))
    if overlay is not None:
        n = write_overlay(folder, overlay, force=force)
        typer.echo(f"{overlay}: {n} overlay messages (/opal/trackers, /opal/track_relations)")
    if figure is not None:
        drawn = plot_tracks(folder, figure, t_from, t_to, force=force)
        typer.echo(f"{figure}: {drawn['trackers']} trackers, {drawn['merges']} merges, {drawn['splits']} splits "
                   f"between {t_from:g} s and {t_to:g} s")
