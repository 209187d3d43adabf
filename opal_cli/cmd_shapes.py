"""``opal learn-shapes`` and ``opal classify``: shape models and online classes (thesis §4.2.3–§4.2.4)."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import STAGES, app, handled, warn


@app.command("learn-shapes", rich_help_panel=STAGES)
@handled
def learn_shapes(
    folder: Path = typer.Argument(..., help="a folder holding snapshots.parquet and tracks.parquet"),
    scans: Path = typer.Option(None, "--scans", help="the scan table (default: the one the snapshots were made "
                                                     "from, else FOLDER/scans.parquet)"),
    params: Path = typer.Option(None, "--params", help="TOML file overriding the shape parameters"),
    force: bool = typer.Option(False, help="overwrite existing shapes"),
    figure: bool = typer.Option(False, "--figure", help="also draw Fig. 4.3 into FOLDER/fig_4_3.png"),
    tracker: int = typer.Option(None, "--tracker", help="the tracker Fig. 4.3 shows (default: the largest "
                                                        "complete model's)"),
) -> None:
    """Build every tracker's perceptual shape model and standard shape image; write shapes.parquet
    and shape_events.parquet into FOLDER."""
    from stages.artifacts import check_destination
    from stages.errors import ParameterError
    from stages.figures_shapes import check_figure_tracker
    from stages.perceive_shapes import learn_shapes as run, load_params

    if tracker is not None and not figure:
        raise ParameterError("--tracker picks the tracker Fig. 4.3 shows: give --figure too")
    if figure:                           # before the work: a figure there is not overwritten unasked,
        check_destination(folder / "fig_4_3.png", force)
        if tracker is not None:          # and a tracker the folder lacks fails here
            check_figure_tracker(folder, tracker)
    res = run(folder, load_params(params), force=force, scans=scans, model_of=tracker if figure else None)
    for w in res.warnings:
        warn(w)
    c = res.counts()
    once = (f" ({c['complete_once']} of them complete only once: removals made them incomplete; classified by their "
            f"last complete state)" if c["complete_once"] else "")
    typer.echo(f"{folder}: {c['models']} shape models of {c['trackers']} trackers, {c['complete']} complete{once}; "
               f"{c['added']} snapshots added, {c['discarded_moved']} models discarded (moved), "
               f"{c['removed_incompatible']} snapshots removed (incompatible)")
    if figure:
        from stages.figures_shapes import fig_4_3

        out = folder / "fig_4_3.png"
        d = fig_4_3(folder, out, tracker, force=True)
        typer.echo(f"{out}: Fig. 4.3, tracker {d['tracker_id']} model {d['model_id']}, {d['added']} snapshots")


@app.command(rich_help_panel=STAGES)
@handled
def classify(
    folder: Path = typer.Argument(..., help="a folder holding shapes.parquet (from `opal learn-shapes`)"),
    classes: Path = typer.Option(None, "--classes", help="classes.parquet of an earlier run: seeds the class set"),
    params: Path = typer.Option(None, "--params", help="TOML file overriding the shape parameters"),
    force: bool = typer.Option(False, help="overwrite existing classes and assignments"),
    figure: bool = typer.Option(False, "--figure", help="also draw Fig. 4.4 into FOLDER/fig_4_4.png"),
    workers: int = typer.Option(1, "--workers", help="processes computing each model's distances to the "
                                                     "prototypes (the same classes with any number)"),
) -> None:
    """Classify every tracker's standard shape image online against the known classes (new classes
    from complete models); write classes.parquet and assignments.parquet into FOLDER."""
    from stages.artifacts import check_destination
    from stages.classify import CLASSES_FILE, classify as run
    from stages.perceive_shapes import load_params

    if figure:                           # before the work: a figure there is not overwritten unasked
        check_destination(folder / "fig_4_4.png", force)
    res = run(folder, load_params(params), classes_file=classes, force=force, workers=workers)
    for w in res.warnings:
        warn(w)
    c = res.counts()
    typer.echo(f"{folder}: {c['trackers']} trackers → {c['classes']} classes; {c['new_class']} new, "
               f"{c['matched']} matched, {c['matched_incomplete']} matched while incomplete, "
               f"{c['uncertain']} uncertain, {c['amorphous']} amorphous")
    if figure:
        from stages.figures_shapes import fig_4_4

        out = folder / "fig_4_4.png"
        n = fig_4_4(folder / CLASSES_FILE, out, force=True)
        typer.echo(f"{out}: Fig. 4.4, {n} classes")
