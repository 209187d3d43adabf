"""``opal inspect``: what each artifact or log is, from its footer, header or index.

Artifacts (Parquet tables, ``actions.json``) are described by :func:`stages.artifacts.describe`, logs
(every format ingest reads) by :func:`stages.readers.info.log_info`. A folder stands for what it holds:
its artifacts, opal JSON documents and logs, by name; a rosbag2 folder is one log. With ``verify``
every byte of each file is read and checked as far as its format can be (:func:`check_content`).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .artifacts import count_text, describe, describe_json, is_side_file, render_description, size_text
from .errors import InputError
from .pipeline import LOG_SUFFIXES
from .readers import is_rosbag2_folder
from .readers.info import log_info


def inspect_path(path: str | Path, verify: bool = False) -> dict[str, Any]:
    """The record of one file or rosbag2 folder: an artifact (``.parquet``), an opal JSON document or
    an evaluation's ``results.json`` (``.json``), or a log (anything else ingest reads); with
    ``verify``, also ``verified`` (:func:`check_content`)."""
    p = Path(path)
    if p.suffix in (".parquet", ".json") and p.is_file():
        rec = describe(p)
    elif p.is_file() or is_rosbag2_folder(p):
        rec = log_info(p)
    else:
        raise InputError(f"{p}: no such file")
    if verify:
        rec["verified"] = check_content(p)
    return rec


def check_content(path: str | Path) -> str:
    """Read all of a file (every file of a rosbag2 folder) and check it as far as its format can be
    checked; what was checked, or an :class:`InputError` naming the file and the first fault.

    Parquet: every page decompressed and decoded, and its CRC-32 compared where the writer stored one
    (opal's do: :func:`stages.artifacts.parquet_options`). MCAP: every record read and every chunk's
    CRC compared (the ``mcap`` library's reader). gzip (CARMEN ``.gz``): decompressed to the end, which
    checks its CRC-32. zstd (a rosbag2 file compressed whole): decompressed to the end (frame checksums
    where written). SQLite (``.db3``): ``PRAGMA integrity_check``. ROS 1 bag: every message read (its
    chunks decompressed; the format has no checksums). JSON was read whole already. Plain CARMEN text
    and ``metadata.yaml`` have nothing to check."""
    p = Path(path)
    files = sorted(f for f in p.iterdir() if f.is_file()) if p.is_dir() else [p]
    return "; ".join(f"{f.name}: {_verify_file(f)}" if p.is_dir() else _verify_file(f) for f in files)


def _verify_file(p: Path) -> str:
    import contextlib

    if p.suffix == ".json":
        return "read whole"
    if p.suffix == ".parquet":
        from .artifacts import parquet_file, table_batches

        pf = parquet_file(p, page_checksum_verification=True)
        rows = sum(rb.num_rows for rb in table_batches(pf, p, batch_size=65_536))
        if rows != pf.metadata.num_rows:
            raise InputError(f"{p}: {rows} rows read where its footer counts {pf.metadata.num_rows}")
        return f"every page read, CRCs checked where written ({count_text(rows, 'row')})"
    with open(p, "rb") as fh:
        head = fh.read(16)
    from .readers import GZIP_MAGIC, MCAP_MAGIC, ROSBAG_MAGIC, ZSTD_MAGIC
    from .readers.db3 import SQLITE_MAGIC

    try:
        if head.startswith(MCAP_MAGIC):
            from mcap.reader import make_reader

            from .mcap_io import McapReader

            # our reader first: a file cut off is said so (the mcap library's error for it reads as a
            # record length of exabytes), and a chunk that fails its CRC-32 by its byte offset
            rd = McapReader(p)
            for _ in rd.messages():
                pass
            if rd.info.truncated:
                raise InputError(f"{p}: damaged ({rd.info.problem})")
            with open(p, "rb") as fh:
                n = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False))
            return f"every chunk's CRC checked ({count_text(n, 'message')})"
        if head.startswith(GZIP_MAGIC):
            import gzip

            n = 0
            with gzip.open(p, "rb") as z:       # raises at a cut-off end or a CRC or length that fails
                while chunk := z.read(1 << 20):
                    n += len(chunk)
            return f"decompressed to the end ({size_text(n)}, CRC-32 checked)"
        if head.startswith(ZSTD_MAGIC):
            return f"decompressed to the end ({size_text(_zstd_frames(p))})"
        if head.startswith(SQLITE_MAGIC):
            import sqlite3

            with contextlib.closing(sqlite3.connect(f"file:{p}?mode=ro", uri=True)) as db:
                found = [r[0] for r in db.execute("PRAGMA integrity_check")]
            if found != ["ok"]:
                raise InputError(f"{p}: SQLite integrity check failed ({'; '.join(found[:3])})")
            return "SQLite integrity check ok"
        if head.startswith(ROSBAG_MAGIC):
            from rosbags.rosbag1 import Reader

            with Reader(p) as bag:
                n = sum(1 for _ in bag.messages())
            return f"every message read ({count_text(n, 'message')}; the format has no checksums)"
    except InputError:
        raise
    except Exception as err:    # each library's own error for a damaged file: said as the file's fault
        raise InputError(f"{p}: damaged ({type(err).__name__}: {err})") from err
    if _is_text_log(p):
        if _last_byte(p) not in b"\n\r":
            raise InputError(f"{p}: cut off (its last line has no line end)")
        return "nothing to check (no checksums in this format; its last line ends)"
    return "nothing to check (no checksums in this format)"


def _is_text_log(p: Path) -> bool:
    """A plain CARMEN log (a line-based text format)."""
    from .readers import detect_format

    try:
        return p.stat().st_size > 0 and detect_format(p) == "carmen"
    except (InputError, OSError):
        return False


def _last_byte(p: Path) -> bytes:
    with open(p, "rb") as fh:
        fh.seek(-1, 2)
        return fh.read(1)


def _zstd_frames(p: Path) -> int:
    """Decompress every zstd frame of ``p`` (each frame's checksum checked where written); the bytes
    it holds. A file cut off inside a frame is an :class:`InputError`: zstandard's stream reader
    stops there without a word."""
    import zstandard

    dctx = zstandard.ZstdDecompressor()
    obj, fed, n = dctx.decompressobj(), False, 0
    with open(p, "rb") as fh:
        while chunk := fh.read(1 << 20):
            while chunk:
                n += len(obj.decompress(chunk))
                fed = True
                if not obj.eof:
                    break
                chunk = obj.unused_data        # the next frame's first bytes
                obj, fed = dctx.decompressobj(), False
    if fed and not obj.eof:
        raise InputError(f"{p}: cut off inside a zstd frame ({size_text(n)} decompressed before the end)")
    return n


def inspect_all(paths: Iterable[str | Path], verify: bool = False) -> list[dict[str, Any]]:
    """:func:`inspect_path` of each path. A folder that is not a rosbag2 bag stands for what it holds,
    sub-folders too (an ``opal run`` output: the fleet's tables, then each log's folder): its Parquet
    files, opal JSON documents and evaluations' ``results.json`` (other JSON is passed over), logs (the files
    ``opal run`` takes for logs in a folder) and rosbag2 bags, files before sub-folders, each sorted by
    name; hidden folders (``.opal``, the stage manifests) are passed over. A folder holding none of them
    is an :class:`InputError`. A file that cannot be read (or, with ``verify``, fails its check) is a
    record of kind ``error`` (``path``, ``error``: the one-line message), so one damaged file does not
    hide the others."""
    out: list[dict[str, Any]] = []
    for path in paths:
        p = Path(path)
        if not p.is_dir() or is_rosbag2_folder(p):
            out.append(_record(p, verify))
            continue
        try:
            found = _folder(p, verify)
        except OSError as err:
            raise InputError(f"{p}: cannot read this folder ({err.strerror or type(err).__name__})") from err
        if not found:
            raise InputError(f"{p}: no artifacts, opal JSON documents or logs in this folder")
        out.extend(found)
    return out


def _folder(p: Path, verify: bool = False) -> list[dict[str, Any]]:
    """The records of what folder ``p`` holds (see :func:`inspect_all`)."""
    entries = sorted(p.iterdir())
    found = []
    _say_stray(p, entries)
    for f in entries:
        if not f.is_file():
            continue
        if f.suffix == ".json":
            try:
                rec = describe_json(f)
            except InputError:
                continue
            found.append({**rec, "verified": check_content(f)} if verify else rec)
        elif f.name.endswith((".parquet", *LOG_SUFFIXES)):
            found.append(_record(f, verify))
    for d in entries:
        if d.is_dir() and not d.name.startswith("."):
            try:
                found.extend([_record(d, verify)] if is_rosbag2_folder(d) else _folder(d, verify))
            except OSError as err:  # one unreadable sub-folder does not hide the rest
                found.append({"path": str(d), "kind": "error",
                              "error": f"{d}: cannot read this folder ({err.strerror or type(err).__name__})"})
    return found


def _say_stray(folder: Path, entries: list[Path]) -> None:
    """Warn of the hidden temporary files an opal command makes beside its outputs (``.NAME.XXXX.tmp``,
    and ``.NAME.XXXX.earlier`` of ``opal demo``) found in ``folder``: a run killed outright (SIGKILL,
    a power cut) leaves them, and no later run removes them (or a run is writing them now)."""
    import warnings

    stray = [f for f in entries if is_side_file(f.name)]
    if stray:
        def size(f: Path) -> int:
            try:
                return f.stat().st_size if f.is_file() else sum(q.stat().st_size for q in f.rglob("*") if q.is_file())
            except OSError:
                return 0
        names = ", ".join(f"{f.name} ({size_text(size(f))})" for f in stray[:3])
        more = f" and {len(stray) - 3} more" if len(stray) > 3 else ""
        warnings.warn(f"{folder}: {count_text(len(stray), 'temporary file')} of opal's left beside the outputs: "
                      f"{names}{more}; a run killed outright leaves them (the outputs beside them are the "
                      "earlier ones), unless one is writing them now: remove them", stacklevel=3)


def _record(p: Path, verify: bool = False) -> dict[str, Any]:
    """:func:`inspect_path`, or the error record of a file it cannot read."""
    try:
        return inspect_path(p, verify)
    except InputError as err:
        return {"path": str(p), "kind": "error", "error": str(err)}


def _when(ns: int | None) -> str:
    """An epoch time in UTC, to the second; log-relative times (before 1980) as seconds."""
    if ns is None:
        return "–"
    if ns < 315_532_800 * 10**9:
        return f"{ns / 1e9:.3f} s"
    return dt.datetime.fromtimestamp(ns / 1e9, dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def render_log(d: dict[str, Any], details: bool = True) -> str:
    """A log's record as text: a head line (format, size, messages, time span, where the figures come
    from), then (``details``) one line per topic with its type, count and mean rate."""
    what = d["format_name"]
    if d.get("scenario"):
        what += f" ({d['scenario']}, seed {d['seed']})"
    span = (f" over {d['duration_s']:.1f} s, {_when(d['start_ns'])} to {_when(d['end_ns'])}"
            if d["duration_s"] is not None else "")
    head = (f"{d['path']}: {what}, {size_text(d['bytes'])}, {count_text(d['messages'], 'message')} in "
            f"{count_text(len(d['topics']), 'topic')}{span} (from {d['read_from']})")
    if not details:
        return head
    width = max(map(len, d["topics"]), default=0)
    type_width = max((len(t["type"]) for t in d["topics"].values()), default=0)
    lines = [head]
    for name, t in d["topics"].items():
        rate = f", {t['messages'] / d['duration_s']:.2f} Hz" if d["duration_s"] and t["messages"] > 2 else ""
        lines.append(f"  topic  {name:<{width}}  {t['type']:<{type_width}}  {count_text(t['messages'], 'message')}"
                     f"{rate}")
    return "\n".join(lines)


def render(d: dict[str, Any], details: bool = True) -> str:
    """Any record of :func:`inspect_all` as text (an error record: its message, which names the file)."""
    if d.get("kind") == "error":
        return str(d["error"])
    text = render_log(d, details) if d.get("kind") == "log" else render_description(d, details)
    if "verified" not in d:
        return text
    head, _, rest = text.partition("\n")
    return f"{head}\n  verified  {d['verified']}" + (f"\n{rest}" if rest else "")
