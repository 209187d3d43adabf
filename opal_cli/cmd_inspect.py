"""``opal inspect``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from .app import app, fail, handled


@app.command()
@handled
def inspect(
    paths: Annotated[list[Path], typer.Argument(help="artifacts (Parquet, actions.json) or folders of them")],
    details: Annotated[bool, typer.Option(help="columns, parameters, source and metadata of the artifacts found "
                                               "in folders too (always shown for a file named directly)")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON list of the records instead")] = False,
) -> None:
    """What each artifact is, from its footer alone: the artifact and opal version that wrote it, rows,
    columns checked against the declared schema, the parameters and source that made it. Exits 2
    when an artifact's columns differ from its declared schema."""
    from stages.artifacts import describe_all, render_description

    records = describe_all(paths)
    if as_json:
        typer.echo(json.dumps(records, indent=2, ensure_ascii=False, default=str))
    else:
        named = {str(p) for p in paths if not p.is_dir()}
        for d in records:
            typer.echo(render_description(d, details=details or d["path"] in named))
    bad = [d for d in records if d.get("schema_check") == "differs"]
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        fail(f"{bad[0]['path']}: columns differ from the declared {bad[0]['artifact']} schema{more}")
