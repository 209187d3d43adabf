"""Artifacts: declared schemas, metadata that records what made them, atomic writes.

Every Parquet artifact is written to a temporary file beside its destination and renamed into
place, so an interrupted run never leaves half an artifact. Its key/value metadata holds
``opal:artifact`` (the artifact name), ``opal:version``, ``opal:params`` (JSON) and
``opal:source`` (JSON: what it was made from) and ``opal:id``, the artifact's identity: a hash of its
name, opal's version, its parameters and its source, whose entries for the artifacts it was read from
carry their ids (``ROLE_id``). A stage that reads several artifacts of one folder checks with
:func:`check_made_from` that each was made from the others it names, so a folder whose artifacts
come from different runs is refused instead of joined. Reading checks the schema and names the file
and the missing or mistyped columns.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .errors import InputError, OutputError

OPAL_VERSION = "0.1.0"

ARTIFACTS: dict[str, tuple[str, str]] = {
    "scans": ("stages.ingest", "SCAN_SCHEMA"),
    "snapshots": ("stages.individuate", "SNAPSHOT_SCHEMA"),
    "labels": ("stages.individuate", "LABELS_SCHEMA"),
    "grid": ("stages.individuate", "GRID_SCHEMA"),
    "tracks": ("stages.track", "TRACKS_SCHEMA"),
    "track_relations": ("stages.track", "RELATIONS_SCHEMA"),
    "shapes": ("stages.perceive_shapes", "SHAPES_SCHEMA"),
    "shape_events": ("stages.perceive_shapes", "SHAPE_EVENTS_SCHEMA"),
    "models": ("stages.structural", "MODEL_SCHEMA"),
    "classes": ("stages.classify", "CLASSES_SCHEMA"),
    "assignments": ("stages.classify", "ASSIGNMENTS_SCHEMA"),
    "percepts": ("stages.filters", "PERCEPTS_SCHEMA"),
    "shape_distances": ("stages.pipeline", "distances_schema"),
}
"""Every Parquet artifact the stages write: its name (the file is ``NAME.parquet``, its
``opal:artifact`` metadata ``NAME``) → the module and attribute of its declared schema (a schema, or
a function that makes it), imported on demand so that this table costs no import. :func:`write_table`
and :class:`TableWriter` write only these names; the README's Artifacts section documents each
(checked by tests/test_readme.py) and ``opal inspect`` checks a file against its entry."""


def declared_schema(name: str) -> pa.Schema:
    """The declared schema of the artifact ``name`` (a key of :data:`ARTIFACTS`)."""
    import importlib

    module, attr = ARTIFACTS[name]
    schema = getattr(importlib.import_module(module), attr)
    return schema() if callable(schema) else schema


def artifact_file(name: str) -> str:
    """The file name of the declared artifact ``name`` (a key of :data:`ARTIFACTS`): ``NAME.parquet``."""
    _declared(name)
    return f"{name}.parquet"


def _declared(name: str) -> None:
    """A programming error unless ``name`` is a key of :data:`ARTIFACTS`."""
    if name not in ARTIFACTS:
        raise ValueError(f"artifact {name!r} is not declared in stages.artifacts.ARTIFACTS")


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
    except (FileExistsError, NotADirectoryError) as err:     # a file where it, or a parent, would go
        blocking = next((q for q in (p, *p.parents) if q.exists() and not q.is_dir()), p)
        raise OutputError(f"{p}: cannot create folder (a file is there{'' if blocking == p else f': {blocking}'})"
                          ) from err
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


def check_destination(path: str | Path, force: bool, make_parent: bool = True) -> Path:
    """Refuse to overwrite an existing result unless ``force``, and a folder always (a file is
    written there); make the parent folder (unless not ``make_parent``)."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{p}: is a folder; give a file name for this output")
    if p.exists() and not p.is_file():
        # a device, FIFO or socket: --force overwrites earlier results, and the rename would put a file
        # in its place (as root, /dev/null itself)
        raise OutputError(f"{p}: is not a regular file (a device, pipe or socket); give a file name for this "
                          "output")
    if p.exists() and not force:
        raise OutputError(f"{p}: already exists (use --force to overwrite)")
    if make_parent:
        make_folder(p.parent)
    return p


def check_distinct(outputs: Iterable[str | Path | None], inputs: Iterable[str | Path | None] = ()) -> None:
    """Refuse an output path that is one of the command's inputs, or another of its outputs (the
    same file once resolved; ``None`` entries are skipped): even ``--force`` overwrites only earlier
    results, never what the command reads."""
    seen: dict[Path, str] = {}
    for p in inputs:
        if p is not None:
            seen.setdefault(Path(p).resolve(), "input")
    for p in outputs:
        if p is None:
            continue
        key = Path(p).resolve()
        if seen.get(key) == "input":
            raise OutputError(f"{p}: is an input of this command; write the output elsewhere (--force "
                              "overwrites earlier results, never the inputs)")
        if key in seen:
            raise OutputError(f"{p}: is given for two of this command's outputs; give each its own path")
        seen[key] = "output"


SIDE_SUFFIXES = (".tmp", ".earlier")
"""The suffixes of the hidden names :func:`_free_name_beside` makes: a file being written
(:func:`atomic_path`) and an earlier output moved aside (:func:`earlier_outputs_kept_on_failure`)."""


def is_side_file(name: str) -> bool:
    """Whether ``name`` is one :func:`_free_name_beside` makes (``.NAME.XXXX`` and a suffix of
    :data:`SIDE_SUFFIXES`): what a run killed outright leaves beside its outputs."""
    return name.startswith(".") and name.endswith(SIDE_SUFFIXES) and name.count(".") >= 3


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
def new_files_removed_on_failure(paths: Iterable[str | Path]) -> Iterator[None]:
    """For a command of several steps, each writing its own outputs (``opal demo``): if the block
    fails, whichever of ``paths`` (files, or folders the command owns) it created, and what it added
    inside those folders, are removed, so a failed run leaves none of its steps' outputs behind.
    Only these paths are touched, never their neighbours; what was there before stays (a step that
    replaced it under ``--force`` replaced it whole)."""
    owned = [Path(p) for p in paths]

    def present() -> set[Path]:
        found: set[Path] = set()
        for p in owned:
            if p.exists() or p.is_symlink():
                found.add(p)
                if p.is_dir() and not p.is_symlink():
                    found.update(p.rglob("*"))
        return found

    before = present()
    try:
        yield
    except BaseException:
        for p in sorted(present() - before, key=lambda q: len(q.parts), reverse=True):   # the deepest first
            with contextlib.suppress(OSError):
                p.rmdir() if p.is_dir() and not p.is_symlink() else p.unlink()
        raise


@contextlib.contextmanager
def earlier_outputs_kept_on_failure(paths: Iterable[str | Path]) -> Iterator[None]:
    """For a command of several steps run again over its earlier outputs (``opal demo``): each of
    ``paths`` that exists is first moved aside (renamed beside itself); if the block fails or is
    interrupted, what it wrote there is removed (:func:`new_files_removed_on_failure`) and the earlier
    outputs are put back, so a cut-off re-run leaves the earlier set whole, never new snapshots
    beside old tracks and an old report. If it succeeds, every earlier file the block did not write
    again is moved back into place (another section's report, a user's notes in an owned folder:
    nothing but what the block rewrote is lost) and the rest is deleted. The renames are held against
    signals (:func:`stages.signals.signals_held`)."""
    import shutil

    from .signals import signals_held

    owned = [Path(p) for p in paths]
    aside: list[tuple[Path, Path]] = []

    def remove(p: Path) -> None:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        elif p.exists() or p.is_symlink():
            with contextlib.suppress(OSError):
                p.unlink()

    def put_back() -> None:
        for p, q in reversed(aside):
            remove(p)
            with contextlib.suppress(OSError):      # (best effort: the original error is the one to say)
                os.replace(q, p)

    def keep_the_rest() -> None:
        for p, q in aside:
            if q.is_dir() and not q.is_symlink():
                for f in sorted(q.rglob("*")):
                    dest = p / f.relative_to(q)
                    if (f.is_file() or f.is_symlink()) and not (dest.exists() or dest.is_symlink()):
                        with contextlib.suppress(OSError):
                            dest.parent.mkdir(parents=True, exist_ok=True)
                            os.replace(f, dest)
            elif not (p.exists() or p.is_symlink()):
                with contextlib.suppress(OSError):
                    os.replace(q, p)
            remove(q)

    with signals_held():
        try:
            for p in owned:
                if p.exists() or p.is_symlink():
                    q = _free_name_beside(p, SIDE_SUFFIXES[1])
                    os.replace(p, q)
                    aside.append((p, q))
        except BaseException:
            put_back()
            raise
    try:
        with new_files_removed_on_failure(owned):
            yield
    except BaseException:
        with signals_held():
            put_back()
        raise
    with signals_held():
        keep_the_rest()


_GROUP: contextvars.ContextVar[list[tuple[Path, Path]] | None] = contextvars.ContextVar("opal_renames", default=None)


@contextlib.contextmanager
def scratch_beside(path: str | Path) -> Iterator[Path]:
    """A hidden scratch file's path beside ``path`` (a side-file name, so inspect passes it by),
    removed when the block ends, however it ends."""
    tmp = _free_name_beside(Path(path), SIDE_SUFFIXES[0])
    try:
        yield tmp
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it into place only if the block succeeds (inside
    :func:`renamed_together`: when that block ends, with the others)."""
    p = Path(path)
    tmp_path = _free_name_beside(p, SIDE_SUFFIXES[0])  # writers that refuse existing files (foxglove's MCAP writer)
    group = _GROUP.get()
    try:
        yield tmp_path
        if group is None:
            os.replace(tmp_path, p)
        else:
            group.append((tmp_path, p))
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        full = write_failure(err)
        if full is not None:
            raise OutputError(f"{p}: cannot write ({full})") from err
        raise


#: the errors only a write gives: the disk or the quota is full, the file too large
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def write_failure(err: BaseException) -> str | None:
    """Why ``err`` is a failed write (the disk full, ...), or None. pyarrow's OSError carries the errno
    only in its text ("Error writing bytes to file. Detail: [errno 28] No space left on device")."""
    if not isinstance(err, OSError):
        return None
    code = err.errno if err.errno in _WRITE_ERRNOS else next(
        (c for c in _WRITE_ERRNOS if f"[errno {c}]" in str(err)), None)
    return os.strerror(code) if code is not None else None


@contextlib.contextmanager
def renamed_together() -> Iterator[None]:
    """The outputs of one command, all or none: every :func:`atomic_path` written inside the block is
    renamed into place when it ends, one after the other with SIGINT and SIGTERM held back
    (:func:`stages.signals.signals_held`), and removed if it fails. A command writing two files one
    after the other (tracks.parquet, track_relations.parquet) left, interrupted between them, the new
    first beside the earlier run's second. (An OS error in the renames, which the files' being
    written already makes unlikely, keeps those before it.) Nothing inside the block may read what
    it wrote there: the files are not in place before it ends."""
    from .signals import signals_held

    pending: list[tuple[Path, Path]] = []
    token = _GROUP.set(pending)
    done = 0
    try:
        try:
            yield
        finally:
            _GROUP.reset(token)
        with signals_held():
            for tmp, final in pending:
                os.replace(tmp, final)
                done += 1
    except BaseException:
        for tmp, _ in pending[done:]:       # (an OS error at a rename keeps the ones before it)
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        raise


def artifact_id(name: str, params: Any = None, source: Any = None) -> str:
    """An artifact's identity: what made it (its name, opal's version, its parameters and its source,
    which holds its inputs' ids) hashed. The same inputs and parameters give the same id, so a copied
    folder or a re-run that changed nothing stays consistent; anything else upstream changes it."""
    made = {"artifact": name, "version": OPAL_VERSION, "params": params if params is not None else {},
            "source": _made_of(source if source is not None else {})}
    return hashlib.sha256(json.dumps(made, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _made_of(source: Any) -> Any:
    """What of a source an id covers: not where the inputs were (a copied folder, the same log in
    another place), only what they were. An input with an id is that id (not its path nor its own
    source, which the id covers); a log is its size and hash."""
    if not isinstance(source, dict):
        return source
    ided = {k[:-3] for k, v in source.items() if k.endswith("_id") and v is not None}
    out = {}
    for k, v in source.items():
        if k in ided or (k.endswith("_source") and k[:-7] in ided) or (k == "path" and "sha256_first_mib" in source):
            continue
        out[k] = _made_of(v)
    return out


def metadata(name: str, params: Any = None, source: Any = None, extra: dict[str, Any] | None = None
             ) -> dict[bytes, bytes]:
    """Parquet key/value metadata for an artifact."""
    md = {
        "opal:artifact": name,
        "opal:version": OPAL_VERSION,
        "opal:params": json.dumps(params if params is not None else {}, sort_keys=True, default=str),
        "opal:source": json.dumps(source if source is not None else {}, sort_keys=True, default=str),
        "opal:id": artifact_id(name, params, source),
    }
    for k, v in (extra or {}).items():
        md[f"opal:{k}"] = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
    return {k.encode(): v.encode() for k, v in md.items()}


def parquet_options(schema: pa.Schema) -> dict[str, Any]:
    """Writer options: zstd; dictionary encoding and statistics only where they pay.

    Float lists (ranges, endpoints) are noise to a dictionary and their min/max statistics are
    never used; skipping both makes a scan table write about 30 % faster. Integer and string
    columns (labels, ids, kinds) keep dictionaries. Every page carries its CRC-32, which
    ``opal inspect --verify`` checks (:func:`stages.inspect.check_content`).
    """
    floats = (pa.float32(), pa.float64())
    dict_cols = [f.name for f in schema if not (f.type in floats or (pa.types.is_list(f.type)
                                                                      and f.type.value_type in floats))]
    stat_cols = [f.name for f in schema if not pa.types.is_list(f.type)]
    return {"compression": "zstd", "use_dictionary": dict_cols, "write_statistics": stat_cols,
            "write_page_checksum": True}


def write_table(table: pa.Table, path: str | Path, schema: pa.Schema, name: str, *, params: Any = None,
                source: Any = None, extra: dict[str, Any] | None = None, force: bool = False) -> Path:
    """Cast ``table`` to ``schema`` and write it atomically with opal metadata."""
    _declared(name)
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
        _declared(name)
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
        try:
            self._writer.close()
        except BaseException as err:
            # the footer's write failed (a full disk): the temporary file goes now, not when the
            # generator is collected (a failed command's empty folder was left for that)
            if exc is None:
                exc_type, exc, tb = type(err), err, err.__traceback__
            self._ctx.__exit__(exc_type, exc, tb)        # raises what atomic_path makes of it, or returns
            raise exc  # noqa: B904 - the block's own error, or the close's, as it was
        self._ctx.__exit__(exc_type, exc, tb)


def parquet_file(path: str | Path, **options: Any) -> pq.ParquetFile:
    """``path`` opened as Parquet (``options`` for :class:`pyarrow.parquet.ParquetFile`); an
    :class:`InputError` naming it when it is not one. Pages are checked against the checksums opal
    writes (:func:`parquet_options`; a file without them reads as before): a flipped byte in a page
    was read as other numbers, exit 0 (a scan table's time_ns, a snapshot table's shapes). The check
    costs nothing measurable (0.85 MB scan table: 9.7 ms either way, medians of 5)."""
    options.setdefault("page_checksum_verification", True)
    try:
        return pq.ParquetFile(path, **options)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(f"{path}: not a Parquet file ({err})") from err


def read_parquet(path: str | Path, **kwargs: Any) -> pa.Table:
    """:func:`pyarrow.parquet.read_table` with the pages checked against their checksums (see
    :func:`parquet_file`)."""
    kwargs.setdefault("page_checksum_verification", True)
    return pq.read_table(path, **kwargs)


def table_batches(pf: pq.ParquetFile, path: str | Path, **kwargs: Any) -> Iterator[pa.RecordBatch]:
    """``pf.iter_batches(**kwargs)``, a table damaged inside (a page that does not decompress, or whose
    checksum fails) said as an :class:`InputError` naming ``path`` and the rows read before it."""
    rows = 0
    batches = pf.iter_batches(**kwargs)
    while True:
        try:
            rb = next(batches)
        except StopIteration:
            return
        except (OSError, pa.ArrowException) as err:
            raise InputError(f"{path}: cannot read it after row {rows} ({err})") from err
        rows += rb.num_rows
        yield rb


def _schema_problems(found: pa.Schema, schema: pa.Schema) -> tuple[list[str], list[str]]:
    """``(missing, mistyped)`` columns of ``found`` against ``schema``: the names ``schema`` has and
    ``found`` lacks, and ``NAME (TYPE, expected TYPE)`` for those present with another type."""
    missing = [f.name for f in schema if f.name not in found.names]
    wrong = [f"{f.name} ({found.field(f.name).type}, expected {f.type})" for f in schema
             if f.name in found.names and not found.field(f.name).type.equals(f.type)]
    return missing, wrong


def read_table(path: str | Path, schema: pa.Schema, name: str | None = None,
               columns: list[str] | None = None) -> pa.Table:
    """Read a Parquet artifact and check it has ``schema``'s columns with compatible types."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    pf = parquet_file(p)
    found = pf.schema_arrow
    missing, wrong = _schema_problems(found, schema)
    if missing:
        made = _opal_metadata(pf).get("artifact") if name else None
        older = (f" (a {name} table from an earlier opal, whose {name} tables lack them: make it again with "
                 f"this one)" if made == name else "")
        raise InputError(
            f"{p}: not {'a ' + name + ' table' if name else 'the expected table'}: missing column(s) "
            f"{', '.join(missing)}{older}; expected {', '.join(schema.names)}; found {', '.join(found.names)}")
    if wrong:
        raise InputError(f"{p}: column type mismatch: {', '.join(wrong)}")
    want = columns if columns is not None else schema.names
    try:
        return pf.read(columns=want)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(f"{p}: cannot read ({err})") from err


def _opal_metadata(pf: pq.ParquetFile) -> dict[str, Any]:
    """The ``opal:`` key/value metadata of an open Parquet file, ``opal:`` stripped, JSON decoded."""
    out: dict[str, Any] = {}
    for k, v in (pf.metadata.metadata or {}).items():
        key = k.decode("utf-8", errors="replace")
        if not key.startswith("opal:"):
            continue
        try:
            out[key[5:]] = json.loads(v)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):   # kept as text (another writer's,
            out[key[5:]] = v.decode("utf-8", errors="replace")               # damaged, nested past reading)
    return out


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The opal metadata of an artifact, JSON values decoded (keys added at the end of a streamed
    write override those written at its start)."""
    return _opal_metadata(parquet_file(Path(path)))


def require_folder(path: str | Path) -> Path:
    """``path`` as a Path, or an :class:`InputError` saying it is no folder (missing, or a file)."""
    d = Path(path)
    if not d.is_dir():
        raise InputError(f"{d}: no such folder" if not d.exists() else f"{d}: not a folder")
    return d


def input_id(path: str | Path) -> str | None:
    """The ``opal:id`` of an artifact, None when it has none (written before opal recorded ids, or by
    another tool)."""
    v = read_metadata(path).get("id")
    return v if isinstance(v, str) else None


def made_from(role: str, path: str | Path) -> dict[str, Any]:
    """The source entries of one input: ``{ROLE: path, ROLE_id: its id}``, the path made absolute (not
    resolved through links) so that it names the same file from any working directory."""
    return {role: os.path.abspath(path), f"{role}_id": input_id(path)}


def check_made_from(child: str | Path, role: str, parent: str | Path, remedy: str) -> None:
    """Refuse ``child`` when its source names a ``role`` input whose id is not ``parent``'s: the two
    come from different runs (``remedy`` says what to re-run). Artifacts without ids pass."""
    src = read_metadata(child).get("source")
    want = src.get(f"{role}_id") if isinstance(src, dict) else None
    got = input_id(parent)
    if isinstance(want, str) and got is not None and want != got:
        raise InputError(f"{child}: made from another {role} table than {parent} ({remedy})")


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"a bare {name}, which JSON does not allow")


def _finite_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise ValueError(f"the number {text} overflows a double")
    return x


def strict_json(text: str) -> Any:
    """``json.loads``, refusing ``NaN`` and ``±Infinity`` (Python's extension, which other JSON readers
    reject and opal never writes) and numbers that overflow to infinity (``1e999``). A
    :class:`ValueError` (of which ``JSONDecodeError`` is one) on text that is not JSON, a
    :class:`RecursionError` on arrays or objects nested too deeply to read."""
    return json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)


def flat_results(results: dict[str, Any]) -> dict[str, Any]:
    """``results`` with every nested object's entries as dotted keys (``params.structural.align`` →
    ``params.structural.align.bound_margin``, ...) and a list's items joined by commas (a parameter
    such as ``eval.perturbation`` → ``"0.1,0.1,0.1"``, as the reproduction's index writes its own), so
    that the file is flat: every value a number, a string, a boolean or null."""
    out: dict[str, Any] = {}
    for k, v in results.items():
        if isinstance(v, dict):
            out.update(flat_results({f"{k}.{kk}": vv for kk, vv in v.items()}))
        elif isinstance(v, (list, tuple)):
            out[k] = ",".join(map(str, v))
        else:
            out[k] = v
    return out


def write_results_json(path: str | Path, results: dict[str, Any]) -> None:
    """An evaluation's flat ``results.json`` (figure name → value; a nested object's entries as dotted
    keys), atomically; NaN and ±inf become null so any JSON reader opens it."""
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in flat_results(results).items()}
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(clean, indent=1, sort_keys=True, default=str) + "\n")


# --------------------------------------------------------------------------------------------------
# What an artifact is (``opal inspect``)
# --------------------------------------------------------------------------------------------------

def type_name(t: pa.DataType) -> str:
    """An Arrow type as the README writes it: float64 (not double), list<float32>, float64[2]."""
    names = {"double": "float64", "float": "float32", "halffloat": "float16"}
    if pa.types.is_fixed_size_list(t):
        return f"{type_name(t.value_type)}[{t.list_size}]"
    if pa.types.is_list(t):
        return f"list<{type_name(t.value_type)}>"
    return names.get(str(t), str(t))


def describe(path: str | Path) -> dict[str, Any]:
    """What an artifact is, from its footer or header alone (no data is read).

    A Parquet file gives ``artifact`` (its ``opal:artifact``, ``None`` when it has no opal
    metadata), ``opal_version``, ``rows``, ``row_groups``, ``bytes``, ``columns`` (name → type, in order),
    ``schema_check`` (``"as declared"``, ``"differs"``, ``"not declared"`` or ``"no opal metadata"``)
    with ``schema_problems``, ``params`` and ``source`` (the JSON that made it) and ``metadata`` (its
    other ``opal:`` keys). An opal JSON document (``actions.json``) gives its ``format`` as
    ``artifact``, ``opal_version``, ``bytes``, ``params``, ``source`` and ``items`` (the length of each
    list it holds). Anything else is an :class:`InputError` naming the file.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: {'a folder' if p.is_dir() else 'no such file'}")
    if p.suffix == ".json":
        return describe_json(p)
    pf = parquet_file(p)
    md = _opal_metadata(pf)
    name = md.pop("artifact", None)
    found = pf.schema_arrow
    problems: list[str] = []
    if name is None:
        check = "no opal metadata"
    elif name not in ARTIFACTS:
        check = "not declared"
    else:
        declared = declared_schema(name)
        missing, wrong = _schema_problems(found, declared)
        extra = [n for n in found.names if n not in declared.names]
        problems = ([f"missing {m}" for m in missing] + [f"type of {w}" for w in wrong]
                    + [f"undeclared column {e}" for e in extra])
        check = "differs" if problems else "as declared"
    return {"path": str(p), "kind": "artifact", "artifact": name, "opal_version": md.pop("version", None),
            "rows": pf.metadata.num_rows, "row_groups": pf.metadata.num_row_groups, "bytes": p.stat().st_size,
            "columns": {f.name: type_name(f.type) for f in found}, "schema_check": check,
            "schema_problems": problems, "id": md.pop("id", None), "params": md.pop("params", {}),
            "source": md.pop("source", {}), "metadata": md}


def describe_json(p: Path) -> dict[str, Any]:
    """:func:`describe` of an opal JSON document."""
    try:
        doc = strict_json(p.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as err:
        raise InputError(f"{p}: not JSON ({err})") from err
    except RecursionError as err:
        raise InputError(f"{p}: JSON nested too deeply to read") from err
    except OSError as err:
        raise InputError(f"{p}: cannot read ({err.strerror or err})") from err
    fmt = doc.get("format") if isinstance(doc, dict) else None
    if fmt is None and p.name == "results.json" and isinstance(doc, dict) and all(map(_flat_value, doc.values())):
        return _describe_results(p, doc)
    if not (isinstance(fmt, str) and fmt.startswith("opal.")):
        raise InputError(f"{p}: not an opal document (no \"format\": \"opal.…\" tag)")
    return {"path": str(p), "kind": "document", "artifact": fmt, "opal_version": doc.get("opal_version"),
            "bytes": p.stat().st_size,
            "params": doc.get("params", {}), "source": doc.get("source", {}),
            "items": {k: len(v) for k, v in doc.items() if isinstance(v, list)}}


def _flat_value(v: Any) -> bool:
    """A value a flat ``results.json`` holds: a scalar, or a list of scalars (a parameter vector)."""
    return not isinstance(v, dict) and (not isinstance(v, list) or not any(isinstance(x, (dict, list)) for x in v))


def _describe_results(p: Path, doc: dict[str, Any]) -> dict[str, Any]:
    """:func:`describe` of an evaluation's flat ``results.json`` (figure name → value): how many
    figures are numbers, booleans (verdicts), null (not measured), text and lists; the text and list
    ones (parameters, seed lists, rule names) as its ``params``."""
    kinds = {"numbers": 0, "booleans": 0, "null": 0, "text": 0, "lists": 0}
    for v in doc.values():
        kinds["booleans" if isinstance(v, bool) else "numbers" if isinstance(v, (int, float))
              else "null" if v is None else "lists" if isinstance(v, list) else "text"] += 1
    return {"path": str(p), "kind": "document", "artifact": "evaluation figures (results.json)",
            "opal_version": None, "bytes": p.stat().st_size,
            "params": {k: v for k, v in sorted(doc.items()) if isinstance(v, (str, list))}, "source": {},
            "items": kinds}


def _flat(value: Any, prefix: str, depth: int = 0) -> list[tuple[str, Any]]:
    """Nested JSON objects as ``(dotted.key, value)`` pairs, in key order; below 32 levels the rest is
    one value (no artifact of ours nests so deep; a damaged one may)."""
    if isinstance(value, dict) and value and depth < 32:
        return [kv for k in sorted(value) for kv in _flat(value[k], f"{prefix}.{k}" if prefix else str(k), depth + 1)]
    return [(prefix, value)]


def count_text(n: int, what: str) -> str:
    """``1 row``, ``7,398 rows``."""
    return f"{n:,} {what}{'' if n == 1 else 's'}"


def of_text(k: int, n: int, what: str) -> str:
    """``0 of 1 log``, ``2 of 3 logs``: the noun agrees with the whole."""
    return f"{k:,} of {count_text(n, what)}"


def size_text(n: int) -> str:
    """A byte count as people read it: 14.6 kB, 2.8 MB."""
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


LONG_LIST = 8
"""Items of a list in an artifact's metadata that ``opal inspect`` shows before saying how many more
(a structural models table lists every skipped group: 481 of them made one line of 60 kB)."""


def _shown(v: Any) -> str:
    """A metadata value as JSON; a list longer than :data:`LONG_LIST`, its first items and its length."""
    if isinstance(v, list) and len(v) > LONG_LIST:
        head = ", ".join(json.dumps(x, ensure_ascii=False, default=str) for x in v[:LONG_LIST])
        return f"[{head}, … {len(v) - LONG_LIST} more] ({len(v)} items)"
    return json.dumps(v, ensure_ascii=False, default=str)


def render_description(d: dict[str, Any], details: bool = True) -> str:
    """:func:`describe`'s record as text: a head line, then (``details``) its columns, parameters,
    source and other metadata, one per line."""
    what = d["artifact"] or "not an opal artifact"
    version = f" (opal {d['opal_version']})" if d.get("opal_version") else ""
    if "rows" in d:
        head = (f"{d['path']}: {what}{version}, {count_text(d['rows'], 'row')} in "
                f"{count_text(d['row_groups'], 'row group')}, {size_text(d['bytes'])}; schema {d['schema_check']}")
        if d["schema_problems"]:
            head += ": " + "; ".join(d["schema_problems"])
    else:
        items = ", ".join(f"{k}: {n}" for k, n in d["items"].items())
        head = f"{d['path']}: {what}{version}, {size_text(d['bytes'])}" + (f"; {items}" if items else "")
    lines = [head]
    if not details:
        return head
    columns = d.get("columns", {})
    width = max(map(len, columns), default=0)
    lines += [f"  column  {c:<{width}}  {t}" for c, t in columns.items()]
    if d.get("id"):
        lines.append(f"  id  {d['id']}")
    for section in ("params", "source", "metadata"):
        for k, v in _flat(d.get(section, {}), ""):
            if k:
                lines.append(f"  {section}  {k} = {_shown(v)}")
            elif v not in ({}, None):      # damaged or another writer's: shown, not dropped
                lines.append(f"  {section} = {json.dumps(v, ensure_ascii=False, default=str)} (not a JSON object)")
    return "\n".join(lines)
