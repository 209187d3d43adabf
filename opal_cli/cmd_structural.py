"""``opal build-models``: structural shape models from a discovery folder (thesis §5.3)."""

from __future__ import annotations

import warnings
from pathlib import Path

import typer

from .app import STAGES, Progress, app, handled, warn


@app.command("build-models", rich_help_panel=STAGES)
@handled
def build_models(
    folder: Path = typer.Argument(..., help="a folder holding snapshots.parquet and tracks.parquet"),
    scans: Path = typer.Option(None, "--scans", help="the scan table the snapshots were made from (default: the "
                                                      "one they record, else FOLDER/scans.parquet)"),
    force: bool = typer.Option(False, help="overwrite an existing models.parquet"),
    workers: int = typer.Option(1, "--workers", help="processes building the models (the same models)"),
) -> None:
    """Group the trackers of each still object's observation, align its scans by BV (eq. 5.4) and
    write FOLDER/models.parquet."""
    from stages.structural import StructuralWarning, build_models as run

    bar = Progress("build-models", 0, "snapshot groups", speed=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", StructuralWarning)
        try:
            rep = run(folder, force=force, workers=workers, progress=bar, scans=scans)
        finally:
            bar.close()
    for w in caught:
        warn(str(w.message))
    c = rep.counts()
    typer.echo(f"{folder / 'models.parquet'}: {c['models']} models from {c['groups']} snapshot groups "
               f"({c['skipped']} skipped)")
