"""ROS 2 logs in rosbag2's SQLite storage (``.db3``: the default of ROS 2 up to Humble).

A ``.db3`` file is an SQLite database (stdlib :mod:`sqlite3`, opened read-only) with, among others,

* ``topics(id, name, type, serialization_format, ...)`` — ``offered_qos_profiles`` from Foxy on,
  ``type_description_hash`` from Jazzy on (neither is read here);
* ``messages(id, topic_id, timestamp, data)`` — ``timestamp`` the log time in ns, ``data`` the
  serialised message (CDR, as in a ROS 2 MCAP).

:class:`Db3Reader` gives the messages with the interface of :class:`stages.mcap_io.McapReader`
(``messages(topics)`` yields ``(channel, log time ns, bytes)``; ``info`` holds the schemas, the
channels, the count and whether the file ended early), so that the ROS 2 reader and the command
reader walk either storage the same way. Messages come in log-time order, as ``ros2 bag play``
replays them. A file damaged in place part way (a row SQLite cannot read, or one of types no
recorder writes) yields the messages read before the damage and sets ``info.truncated``, as a
cut-off MCAP does. A file shorter than its header says (an incomplete copy), or whose tables cannot
be read at all, is an :class:`~stages.errors.InputError` naming the file: SQLite may read a cut-off
file without an error yet return rows from pages that are not there.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

from ..errors import InputError
from ..mcap_io import Channel, McapScan, Schema

SQLITE_MAGIC = b"SQLite format 3\x00"

_FETCH = 2048   # rows fetched at a time


def is_db3(path: Path) -> bool:
    """Whether ``path`` is a file that starts with SQLite's magic bytes."""
    try:
        with path.open("rb") as fh:
            return fh.read(len(SQLITE_MAGIC)) == SQLITE_MAGIC
    except OSError:
        return False


_FAILS = (sqlite3.Error, UnicodeDecodeError)
"""What reading a damaged file raises: SQLite's errors, and a UnicodeDecodeError when SQLite's own message
quotes a damaged schema's bytes (the sqlite3 module decodes its messages strictly)."""


def _say(err: Exception) -> str:
    """SQLite's message on one line (a damaged schema's message quotes its SQL, newlines and all)."""
    if isinstance(err, UnicodeDecodeError):
        return "damaged: SQLite's message about it is not text"
    text = " ".join(str(err).split())
    return text if len(text) <= 200 else text[:197] + "..."


def _cut_off(path: Path) -> str:
    """How a file shorter than its SQLite header says is cut off ("" when it is not, or the header does
    not say: its database size holds only when its version-valid-for number matches the change counter).
    SQLite may read such a file without an error and return rows from pages that are missing, so it is
    refused before anything is read."""
    try:
        with path.open("rb") as fh:
            head = fh.read(100)
        size = path.stat().st_size
    except OSError:
        return ""
    if len(head) < 100 or head[24:28] != head[92:96]:
        return ""
    page = int.from_bytes(head[16:18], "big")
    want = (65536 if page == 1 else page) * int.from_bytes(head[28:32], "big")
    if want <= size:
        return ""
    return (f"cut off: its header counts {want} bytes, the file holds {size} (an incomplete copy? sqlite3's "
            f".recover may save what is there)")


def _unreadable(path: Path, err: Exception) -> InputError:
    """The error for an SQLite file whose bag tables cannot be read."""
    return InputError(f"{path}: an SQLite file but not a rosbag2 bag that can be read ({_say(err)})")


def _connect(path: Path) -> sqlite3.Connection:
    """A read-only connection, after refusing a file that is cut off (:func:`_cut_off`)."""
    cut = _cut_off(path)
    if cut:
        raise InputError(f"{path}: an SQLite file, {cut}")
    # immutable: a bag is a closed file; no locks, no journal or WAL files made beside it
    uri = f"{path.resolve().as_uri()}?mode=ro&immutable=1"
    con = sqlite3.connect(uri, uri=True)
    con.text_factory = lambda b: b.decode("utf-8", "replace")    # a damaged name is no crash
    return con


def db3_topics(path: Path) -> dict[str, tuple[str, str]]:
    """Topic → (message type, serialisation format) of a rosbag2 SQLite file; InputError naming the file
    when it is not one."""
    try:
        con = _connect(path)
        try:
            rows = con.execute("SELECT name, type, serialization_format FROM topics").fetchall()
            con.execute("SELECT topic_id, timestamp, data FROM messages LIMIT 0")
        finally:
            con.close()
    except _FAILS as err:
        raise _unreadable(path, err) from err
    return {str(name): (str(typ), str(fmt)) for name, typ, fmt in rows}


def db3_message_counts(path: Path) -> list[tuple[str, str, int, int | None, int | None]]:
    """``(topic, message type, messages, first, last timestamp ns)`` of each topic of a rosbag2 SQLite
    file, from one query (the timestamps None for a topic with no message); InputError naming the file
    when it is not one."""
    try:
        con = _connect(path)
        try:
            rows = con.execute("SELECT t.name, t.type, COUNT(m.id), MIN(m.timestamp), MAX(m.timestamp) "
                               "FROM topics t LEFT JOIN messages m ON m.topic_id = t.id GROUP BY t.id").fetchall()
        finally:
            con.close()
    except _FAILS as err:
        raise _unreadable(path, err) from err
    return [(str(name), str(typ), int(n), lo if isinstance(lo, int) else None, hi if isinstance(hi, int) else None)
            for name, typ, n, lo, hi in rows]


def db3_has_messages(path: Path, topic: str) -> bool:
    """Whether a rosbag2 SQLite file holds a message on ``topic``: a query that stops at the first one
    (a count would pass over every message); InputError naming the file when it is not one."""
    try:
        con = _connect(path)
        try:
            (found,), = con.execute("SELECT EXISTS (SELECT 1 FROM messages m JOIN topics t ON m.topic_id = t.id "
                                    "WHERE t.name = ?)", (topic,)).fetchall()
        finally:
            con.close()
    except _FAILS as err:
        raise _unreadable(path, err) from err
    return bool(found)


class Db3Reader:
    """The messages of a rosbag2 SQLite file, as :class:`stages.mcap_io.McapReader` gives an MCAP's."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such file")
        if not is_db3(self.path):
            raise InputError(f"{self.path}: not an SQLite file (bad magic bytes)")
        self.info = McapScan()

    def messages(self, topics: set[str] | None = None) -> Iterator[tuple[Channel, int, bytes]]:
        info = self.info
        try:
            con = _connect(self.path)
        except _FAILS as err:
            raise InputError(f"{self.path}: cannot open as SQLite ({_say(err)})") from err
        try:
            try:
                rows = con.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
            except _FAILS as err:
                raise _unreadable(self.path, err) from err
            for tid, name, typ, fmt in rows:
                if not isinstance(tid, int):
                    raise InputError(f"{self.path}: damaged topics table (topic id {tid!r})")
                info.schemas[tid] = Schema(tid, str(typ), "ros2msg", b"")
                info.channels[tid] = Channel(tid, tid, str(name), str(fmt), {})
            wanted = [c.id for c in info.channels.values() if topics is None or c.topic in topics]
            if not wanted:
                return
            query = "SELECT topic_id, timestamp, data FROM messages"
            if topics is not None:
                query += f" WHERE topic_id IN ({','.join('?' * len(wanted))})"
            query += " ORDER BY timestamp, id"
            channels = info.channels
            try:
                cur = con.execute(query, wanted if topics is not None else ())
                while batch := cur.fetchmany(_FETCH):
                    for tid, t_ns, data in batch:
                        ch = channels.get(tid)
                        if ch is None or not isinstance(t_ns, int) or not isinstance(data, bytes):
                            # a row no recorder writes: the file is damaged here
                            raise sqlite3.DatabaseError(f"a message row of types {type(tid).__name__}, "
                                                        f"{type(t_ns).__name__}, {type(data).__name__}")
                        info.messages += 1
                        yield ch, t_ns, data
            except _FAILS as err:     # damaged part way: what came before stands
                info.truncated = True
                info.problem = f"the database is damaged after {info.messages} messages ({_say(err)})"
        finally:
            con.close()
