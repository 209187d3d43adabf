"""Artifacts: declared schemas, metadata that records what made them, atomic writes.

Every Parquet artifact is written to a temporary file beside its destination and renamed into
place, so an interrupted run never leaves half an artifact. Its key/value metadata holds
``opal:artifact`` (the artifact name), ``opal:version``, ``opal:params`` (JSON) and
``opal:source`` (JSON: what it was made from). Reading checks the schema and names the file and
the missing or mistyped columns.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .errors import InputError, OutputError

OPAL_VERSION = "0.1.0"


#: folders :func:`make_folder` created during the current command, outermost first
_MADE: list[Path] = []


def make_folder(path: str | Path) -> Path:
    """``mkdir -p``, remembering each folder it creates, so that a command that then fails can
    remove them while they are still empty (:func:`remove_made_folders`)."""
    p = Path(path)
    missing = []
    q = p
    while not q.exists() and q != q.parent:
        missing.append(q)
        q = q.parent
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{p}: cannot create folder ({err.strerror})") from err
    _MADE.extend(reversed(missing))
    return p


def forget_made_folders() -> None:
    """Start a command's record of the folders it made afresh (the earlier ones are kept)."""
    _MADE.clear()


def remove_made_folders() -> None:
    """Remove, deepest first, the folders made during this command that are still empty; a failed
    command leaves no empty output folders behind (folders holding anything are kept)."""
    for q in reversed(_MADE):
        with contextlib.suppress(OSError):
            q.rmdir()
    _MADE.clear()


def check_destination(path: str | Path, force: bool) -> Path:
    """Refuse to overwrite an existing result unless ``force``; make the parent folder."""
    p = Path(path)
    if p.exists() and not force:
        raise OutputError(f"{p}: already exists (use --force to overwrite)")
    make_folder(p.parent)
    return p


def _free_name_beside(p: Path, suffix: str) -> Path:
    """A fresh hidden name in ``p``'s folder (the file made to claim it is removed again); an
    :class:`OutputError` naming ``p`` when no file can be made there (missing, read-only, /proc)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=suffix, dir=p.parent)
    except OSError as err:
        raise OutputError(f"{p}: cannot write there ({err.strerror or err})") from err
    os.close(fd)
    os.unlink(tmp)
    return Path(tmp)


def check_writable(path: str | Path, force: bool) -> Path:
    """:func:`check_destination`, and a file can be made beside ``path``: for a command's second
    output, checked before the work its first output costs."""
    p = check_destination(path, force)
    _free_name_beside(p, ".probe")
    return p


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it into place only if the block succeeds."""
    p = Path(path)
    tmp_path = _free_name_beside(p, ".tmp")  # writers that refuse existing files (foxglove's MCAP writer)
    try:
        yield tmp_path
        os.replace(tmp_path, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def metadata(name: str, params: Any = None, source: Any = None, extra: dict[str, Any] | None = None
             ) -> dict[bytes, bytes]:
    """Parquet key/value metadata for an artifact."""
    md = {
        "opal:artifact": name,
        "opal:version": OPAL_VERSION,
        "opal:params": json.dumps(params if params is not None else {}, sort_keys=True, default=str),
        "opal:source": json.dumps(source if source is not None else {}, sort_keys=True, default=str),
    }
    for k, v in (extra or {}).items():
        md[f"opal:{k}"] = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
    return {k.encode(): v.encode() for k, v in md.items()}


def parquet_options(schema: pa.Schema) -> dict[str, Any]:
    """Writer options: zstd; dictionary encoding and statistics only where they pay.

    Float lists (ranges, endpoints) are noise to a dictionary and their min/max statistics are
    never used; skipping both makes a scan table write about 30 % faster. Integer and string
    columns (labels, ids, kinds) keep dictionaries.
    """
    floats = (pa.float32(), pa.float64())
    dict_cols = [f.name for f in schema if not (f.type in floats or (pa.types.is_list(f.type)
                                                                      and f.type.value_type in floats))]
    stat_cols = [f.name for f in schema if not pa.types.is_list(f.type)]
    return {"compression": "zstd", "use_dictionary": dict_cols, "write_statistics": stat_cols}


def write_table(table: pa.Table, path: str | Path, schema: pa.Schema, name: str, *, params: Any = None,
                source: Any = None, extra: dict[str, Any] | None = None, force: bool = False) -> Path:
    """Cast ``table`` to ``schema`` and write it atomically with opal metadata."""
    p = check_destination(path, force)
    table = table.select(schema.names).cast(schema)
    table = table.replace_schema_metadata(metadata(name, params, source, extra))
    with atomic_path(p) as tmp:
        pq.write_table(table, tmp, **parquet_options(schema))
    return p


class TableWriter:
    """Streaming, atomic Parquet writer for artifacts too long to hold in memory.

    Use as a context manager; batches go to a temporary file renamed into place on success.
    """

    def __init__(self, path: str | Path, schema: pa.Schema, name: str, *, params: Any = None,
                 source: Any = None, extra: dict[str, Any] | None = None, force: bool = False) -> None:
        self.path = check_destination(path, force)
        self.schema = schema.with_metadata(metadata(name, params, source, extra))
        self._ctx = atomic_path(self.path)
        self._writer: pq.ParquetWriter | None = None

    def __enter__(self) -> TableWriter:
        tmp = self._ctx.__enter__()
        self._writer = pq.ParquetWriter(tmp, self.schema, **parquet_options(self.schema))
        return self

    def write(self, columns: dict[str, Any]) -> None:
        assert self._writer is not None
        batch = pa.RecordBatch.from_pydict(columns, schema=self.schema)
        self._writer.write_batch(batch)

    def add_metadata(self, values: dict[str, Any]) -> None:
        """Metadata known only at the end of a streamed write (counts, warnings): ``opal:KEY``."""
        assert self._writer is not None
        self._writer.add_key_value_metadata(
            {f"opal:{k}": v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
             for k, v in values.items()})

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        assert self._writer is not None
        self._writer.close()
        self._ctx.__exit__(exc_type, exc, tb)


def parquet_file(path: str | Path) -> pq.ParquetFile:
    """``path`` opened as Parquet; an :class:`InputError` naming it when it is not one."""
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(f"{path}: not a Parquet file ({err})") from err


def read_table(path: str | Path, schema: pa.Schema, name: str | None = None,
               columns: list[str] | None = None) -> pa.Table:
    """Read a Parquet artifact and check it has ``schema``'s columns with compatible types."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    pf = parquet_file(p)
    found = pf.schema_arrow
    missing = [f.name for f in schema if f.name not in found.names]
    if missing:
        raise InputError(
            f"{p}: not {'a ' + name + ' table' if name else 'the expected table'}: missing column(s) "
            f"{', '.join(missing)}; expected {', '.join(schema.names)}; found {', '.join(found.names)}")
    wrong = [f"{f.name} ({found.field(f.name).type}, expected {f.type})" for f in schema
             if not found.field(f.name).type.equals(f.type)]
    if wrong:
        raise InputError(f"{p}: column type mismatch: {', '.join(wrong)}")
    want = columns if columns is not None else schema.names
    try:
        return pf.read(columns=want)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(f"{p}: cannot read ({err})") from err


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The opal metadata of an artifact, JSON values decoded (keys added at the end of a streamed
    write override those written at its start)."""
    p = Path(path)
    md = dict(parquet_file(p).metadata.metadata or {})
    out: dict[str, Any] = {}
    for k, v in md.items():
        key = k.decode()
        if not key.startswith("opal:"):
            continue
        try:
            out[key[5:]] = json.loads(v)
        except json.JSONDecodeError:
            out[key[5:]] = v.decode()
    return out


def write_results_json(path: str | Path, results: dict[str, Any]) -> None:
    """An evaluation's flat ``results.json`` (figure name → value), atomically; NaN and ±inf
    become null so any JSON reader opens it."""
    import math

    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in results.items()}
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(clean, indent=1, sort_keys=True, default=str) + "\n")
