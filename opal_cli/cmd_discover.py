"""``opal individuate``: background model and individuation of a scan table (thesis §4.2.1)."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import STAGES, app, handled, output_file, warn


@app.command(rich_help_panel=STAGES)
@handled
def individuate(
    scans: Path = typer.Argument(..., help="a scan table (from `opal ingest`)"),
    out: Path = typer.Option(..., "--out", "-o", help="folder for grid.parquet, snapshots.parquet, labels.parquet"),
    params: Path = typer.Option(None, "--params", help="TOML file overriding the discovery parameters"),
    hindsight: bool = typer.Option(False, "--hindsight",
                                   help="label readings with the final grid (default: online, the grid as it "
                                        "stood at each scan)"),
    force: bool = typer.Option(False, "--force", help="overwrite existing artifacts"),
    overlay: Path = typer.Option(None, "--overlay", parser=output_file, metavar="<path>",
                                 help="also write an MCAP overlay for the Foxglove app"),
    grid_period: float = typer.Option(None, "--grid-period", show_default="5.0",
                                      help="seconds between grids in the overlay (at least 0.1)"),
    figure_scan: int = typer.Option(None, "--figure-scan",
                                    help="also draw Fig. 4.1 for this scan (row of the scan table) into "
                                         "`OUT/fig_4_1_scan<N>.png`"),
) -> None:
    """Classify every reading static or dynamic against the occupancy grid and cluster each scan's
    dynamic readings into object snapshots."""
    from stages.discovery_params import load_params
    from stages.individuate import GRID_FILE, SNAPSHOTS_FILE, individuate as run

    if grid_period is not None:
        import math

        from stages.errors import ParameterError

        if not (math.isfinite(grid_period) and grid_period >= 0.1):   # NaN fails every comparison: said so
            raise ParameterError(f"--grid-period {grid_period:g}: give a number of seconds, at least 0.1")
        if overlay is None:
            raise ParameterError("--grid-period sets the overlay's grids: give --overlay OUT.mcap too")
    p = load_params(params, {"hindsight": True} if hindsight else None)
    fig = out / f"fig_4_1_scan{figure_scan}.png" if figure_scan is not None else None
    if fig is not None:   # before the work: a scan the table lacks, or a figure there, fails here
        from stages.artifacts import check_destination
        from stages.figures import check_scan_index

        check_scan_index(scans, figure_scan)
        check_destination(fig, force)
    rep = run(scans, out, p, force=force, overlay=overlay, grid_period=5.0 if grid_period is None else grid_period)
    for w in rep.warnings:
        warn(w)
    typer.echo(f"{out}: {rep.summary()}")
    if overlay is not None:
        typer.echo(f"{overlay}: overlay for the Foxglove app")
    if fig is not None:
        from stages.figures import fig_4_1

        fig_4_1(scans, out / GRID_FILE, out / SNAPSHOTS_FILE, figure_scan, fig, force=True)
        typer.echo(f"{fig}: Fig. 4.1 for scan {figure_scan}")
