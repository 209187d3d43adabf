"""``opal inspect``: what each artifact or log is, from its footer, header or index.

Artifacts (Parquet tables, ``actions.json``) are described by :func:`stages.artifacts.describe`, logs
(every format ingest reads) by :func:`stages.readers.info.log_info`. A folder stands for what it holds:
its artifacts, opal JSON documents and logs, by name; a rosbag2 folder is one log.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .artifacts import count_text, describe, describe_json, render_description, size_text
from .errors import InputError
from .pipeline import LOG_SUFFIXES
from .readers import is_rosbag2_folder
from .readers.info import log_info


def inspect_path(path: str | Path) -> dict[str, Any]:
    """The record of one file or rosbag2 folder: an artifact (``.parquet``), an opal JSON document or
    an evaluation's ``results.json`` (``.json``), or a log (anything else ingest reads)."""
    p = Path(path)
    if p.suffix in (".parquet", ".json") and p.is_file():
        return describe(p)
    if p.is_file() or is_rosbag2_folder(p):
        return log_info(p)
    raise InputError(f"{p}: no such file")


def inspect_all(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    """:func:`inspect_path` of each path. A folder that is not a rosbag2 bag stands for what it holds,
    sub-folders too (an ``opal run`` output: the fleet's tables, then each log's folder): its Parquet
    files, opal JSON documents and evaluations' ``results.json`` (other JSON is passed over), logs (the files
    ``opal run`` takes for logs in a folder) and rosbag2 bags, files before sub-folders, each sorted by
    name; hidden folders (``.opal``, the stage manifests) are passed over. A folder holding none of them
    is an :class:`InputError`. A file that cannot be read is a record of kind ``error`` (``path``,
    ``error``: the one-line message), so one damaged file does not hide the others."""
    out: list[dict[str, Any]] = []
    for path in paths:
        p = Path(path)
        if not p.is_dir() or is_rosbag2_folder(p):
            out.append(_record(p))
            continue
        found = _folder(p)
        if not found:
            raise InputError(f"{p}: no artifacts, opal JSON documents or logs in this folder")
        out.extend(found)
    return out


def _folder(p: Path) -> list[dict[str, Any]]:
    """The records of what folder ``p`` holds (see :func:`inspect_all`)."""
    entries = sorted(p.iterdir())
    found = []
    for f in entries:
        if not f.is_file():
            continue
        if f.suffix == ".json":
            try:
                found.append(describe_json(f))
            except InputError:
                continue
        elif f.name.endswith((".parquet", *LOG_SUFFIXES)):
            found.append(_record(f))
    for d in entries:
        if d.is_dir() and not d.name.startswith("."):
            found.extend([_record(d)] if is_rosbag2_folder(d) else _folder(d))
    return found


def _record(p: Path) -> dict[str, Any]:
    """:func:`inspect_path`, or the error record of a file it cannot read."""
    try:
        return inspect_path(p)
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
    return render_log(d, details) if d.get("kind") == "log" else render_description(d, details)
