"""``opal inspect``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from .app import LOGS, app, fail, handled


@app.command(rich_help_panel=LOGS)
@handled
def inspect(
    paths: Annotated[list[Path], typer.Argument(help="artifacts (Parquet, actions.json), logs (any format ingest "
                                                     "reads), or folders of them")],
    details: Annotated[bool, typer.Option(help="an artifact's columns, parameters, source and metadata, a log's "
                                               "topics, for what is found in folders too (always shown for a path "
                                               "named directly)")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON list of the records instead")] = False,
    verify: Annotated[bool, typer.Option("--verify", help="also read every byte and check it: each Parquet page "
                                                          "with its CRC, each MCAP chunk with its CRC, gzip and "
                                                          "zstd to the end, SQLite's integrity check, every "
                                                          "message of a ROS 1 bag")] = False,
) -> None:
    """What each artifact or log is, from its footer, header or index: an artifact's name and the opal
    version that wrote it, rows, columns checked against its declared schema, the parameters and source
    that made it; a log's format, topics with their types and message counts, and time span. Exits 2
    when an artifact's columns differ from its declared schema, or when a file cannot be read (each
    other file is still described, the damaged one by its error in its place). With `--verify` a file
    whose content fails its check (a damaged page, a chunk's CRC) counts as unreadable."""
    from stages.artifacts import count_text
    from stages.inspect import inspect_all, render

    records = inspect_all(paths, verify=verify)
    errors = [d for d in records if d.get("kind") == "error"]
    if len(records) == 1 and errors:
        fail(errors[0]["error"])
    if as_json:
        typer.echo(json.dumps(records, indent=2, ensure_ascii=False, default=str))
    else:
        named = {str(p) for p in paths}
        for d in records:
            typer.echo(render(d, details=details or d["path"] in named))
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        fail(f"{len(errors)} of {count_text(len(records), 'file')} unreadable: {errors[0]['error']}{more}")
    bad = [d for d in records if d.get("schema_check") == "differs"]
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        fail(f"{bad[0]['path']}: columns differ from the declared {bad[0]['artifact']} schema{more}")
