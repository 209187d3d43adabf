"""What a log holds, for ``opal inspect``: its format, each topic's message type and count, and the
times of its first and last messages, read from the log's own index where it has one.

Per format, the cheapest source that is exact:

* MCAP (ours, ROS 2): the summary's statistics (message count per channel, first and last log time);
  a file cut off before its summary is walked (:class:`~stages.mcap_io.McapReader`, every complete
  message).
* rosbag2 SQLite (``.db3``): one ``GROUP BY`` over the ``messages`` table.
* rosbag2 folder: the above for each storage file, added up (files compressed whole are decompressed
  to a temporary file first, as ingest does).
* ROS 1 bag: its index (``rosbags``: connections' message counts, start and end time); a bag without a
  readable index (cut off mid-write) is walked (:class:`~stages.readers.ros1.BagWalk`).
* CARMEN: a walk of the lines (a text log has no index); a "topic" is a message type (``FLASER``,
  ``ODOM``, ...), the span that of the laser, odometry and true-pose lines' ``ipc_timestamp``.

Times are nanoseconds since the Unix epoch, as the logs give them.
"""

from __future__ import annotations

import zlib
from collections import Counter
from pathlib import Path
from typing import Any

from ..errors import InputError
from . import FORMAT_NAMES, detect_format, normalize_msgtype, open_text_log, ros2_storage


class _Tally:
    """Topic → (type, count) and the first and last time seen, added up over files."""

    def __init__(self) -> None:
        self.types: dict[str, str] = {}
        self.counts: Counter[str] = Counter()
        self.start: int | None = None
        self.end: int | None = None
        self.sources: list[str] = []

    def add(self, topic: str, typ: str, n: int) -> None:
        self.types.setdefault(topic, typ)
        self.counts[topic] += n

    def span(self, start: int | None, end: int | None) -> None:
        if start is not None:
            self.start = start if self.start is None else min(self.start, start)
        if end is not None:
            self.end = end if self.end is None else max(self.end, end)


def _walked(what: str, why: str) -> str:
    return f"a walk of its {what}" + (f": {why}" if why else "")


def _mcap(path: Path, tally: _Tally) -> None:
    """An MCAP file: its summary's statistics, else a walk."""
    from ..mcap_io import McapReader, mcap_summary, schema_name

    summary = mcap_summary(path)
    st = summary.statistics if summary is not None else None
    if summary is not None and st is not None and summary.channels:
        for cid, ch in summary.channels.items():
            tally.add(ch.topic, normalize_msgtype(schema_name(summary.schemas, ch)),
                      int(st.channel_message_counts.get(cid, 0)))
        if st.message_count:
            tally.span(int(st.message_start_time), int(st.message_end_time))
        tally.sources.append("its summary")
        return
    r = McapReader(path)
    counts: Counter[int] = Counter()
    for ch, t, _ in r.messages():
        counts[ch.id] += 1
        tally.span(t, t)
    for cid, ch in r.info.channels.items():
        tally.add(ch.topic, normalize_msgtype(schema_name(r.info.schemas, ch)), counts[cid])
    tally.sources.append(_walked("messages", r.info.problem if r.info.truncated else "no summary"))


def _db3(path: Path, tally: _Tally) -> None:
    """A rosbag2 SQLite file: one query."""
    from .db3 import db3_message_counts

    for name, typ, n, lo, hi in db3_message_counts(path):
        tally.add(name, normalize_msgtype(typ), n)
        tally.span(lo, hi)
    tally.sources.append("its SQLite tables")


def _ros2(path: Path, tally: _Tally) -> None:
    from .db3 import is_db3
    from .ros2 import open_ros2_file

    files, compression = ros2_storage(path)
    for f in files:
        if compression[0] == "file":
            with open_ros2_file(f, compression) as reader:
                (_db3 if is_db3(reader.path) else _mcap)(reader.path, tally)
        else:
            (_db3 if is_db3(f) else _mcap)(f, tally)


def _ros1(path: Path, tally: _Tally) -> None:
    from .ros1 import BagWalk, bag_index

    with bag_index(path) as (reader, _why):
        if reader is not None:
            for c in reader.connections:
                tally.add(c.topic, normalize_msgtype(c.msgtype), int(c.msgcount))
            if reader.message_count:
                # rosbags' end_time is one past the last message's stamp
                tally.span(int(reader.start_time), int(reader.end_time) - 1)
            tally.sources.append("its index")
            return
    walk = BagWalk(path)                     # no readable index (cut off): walk every complete message
    for c, t, _ in walk:
        tally.add(c.topic, normalize_msgtype(c.msgtype), 1)
        tally.span(t, t)
    tally.sources.append(_walked("messages", walk.problem if walk.truncated else "no readable index"))


_TIMED = (b"FLASER", b"RLASER", b"ROBOTLASER1", b"ROBOTLASER2", b"ODOM", b"TRUEPOS")
"""CARMEN messages whose ``ipc_timestamp`` gives the log's span (PARAM lines carry the wall clock of
the logger's start, other lines, such as NEFF, no time at all)."""


def _carmen(path: Path, tally: _Tally) -> None:
    from .carmen import ipc_stamp

    try:
        fh = open_text_log(path)
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror or err})") from err
    problem = ""
    with fh:
        try:
            for line in fh:
                tok = line.split()
                if not tok or tok[0].startswith(b"#"):
                    continue
                tally.add(tok[0].decode("ascii", "replace"), "", 1)
                if tok[0] in _TIMED and len(tok) >= 4:
                    try:
                        t = ipc_stamp(tok)
                    except (ValueError, UnicodeDecodeError):
                        continue
                    tally.span(t, t)
        except (EOFError, OSError, zlib.error) as err:   # a gzip stream cut off or damaged: what came before counts
            problem = str(err) or type(err).__name__
    tally.sources.append(_walked("lines", problem))


_READERS = {"sim_mcap": _mcap, "ros2": _ros2, "ros1": _ros1, "carmen": _carmen}


def log_info(path: str | Path) -> dict[str, Any]:
    """What the log at ``path`` holds (see the module doc), as a record: ``path``, ``format`` (one of
    :data:`~stages.readers.FORMATS`) and ``format_name``, ``bytes`` (all its files), ``messages``,
    ``start_ns`` and ``end_ns`` (None when it has no message), ``duration_s``, ``topics`` (topic →
    ``{"type", "messages"}``, sorted by name; a CARMEN message's type is ""), ``read_from`` (where the
    figures come from: "its summary", "its index", "a walk of its messages: no summary", ...), ``kind``
    "log" and, for a simulated log, ``scenario`` and ``seed``. An :class:`InputError` naming the file
    when it is not a log opal reads."""
    p = Path(path)
    fmt = detect_format(p)
    tally = _Tally()
    _READERS[fmt](p, tally)
    size = sum(f.stat().st_size for f in p.iterdir() if f.is_file()) if p.is_dir() else p.stat().st_size
    out: dict[str, Any] = {
        "path": str(p), "kind": "log", "format": fmt, "format_name": FORMAT_NAMES[fmt], "bytes": size,
        "messages": int(sum(tally.counts.values())), "start_ns": tally.start, "end_ns": tally.end,
        "duration_s": (tally.end - tally.start) / 1e9 if tally.start is not None and tally.end is not None else None,
        "topics": {t: {"type": tally.types[t], "messages": int(tally.counts[t])} for t in sorted(tally.types)},
        "read_from": ", ".join(dict.fromkeys(tally.sources)),
    }
    if fmt == "sim_mcap":
        from ..mcap_io import opal_metadata

        try:
            md = opal_metadata(p)
        except InputError:      # a log cut off before its metadata record
            md = {}
        out["scenario"] = md.get("scenario")
        out["seed"] = int(md["seed"]) if md.get("seed", "").isdigit() else md.get("seed")
        if not out["scenario"]:      # no simulation record: one of the stages' Foxglove overlays?
            t = out["topics"]
            if "/opal/trackers" in t:
                out["format_name"] = "opal track overlay (MCAP for Foxglove)"
            elif "/grid" in t and "/snapshots" in t:
                out["format_name"] = "opal individuate overlay (MCAP for Foxglove)"
    return out
