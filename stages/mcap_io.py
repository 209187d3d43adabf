"""A fast, truncation-tolerant MCAP record reader and small protobuf wire-format helpers.

Why not only the ``mcap`` library: its reader builds a dataclass per record and iterates at about
66,000 messages/s here (measured on a 20,000-scan log); with four messages per scan that caps ingest
near 16,000 scans/s, below our 20,000 scans/s target. This module walks the file's records linearly
with ``struct.unpack_from`` over decompressed chunk buffers, which is several times faster, and as a
linear scan it also reads every complete message of a file cut off mid-write (no summary needed).
The ``mcap`` library remains what writes (through foxglove-sdk) and what tests read back with.

Record layout follows the MCAP specification (https://mcap.dev/spec): magic, then records of
``opcode u8, length u64, content``; chunks hold compressed records.
"""

from __future__ import annotations

import logging
import math
import mmap
import os
import re
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .pb_columnar import varint


class _SinkFailures(logging.Filter):
    """The foxglove SDK's MCAP writer logs one WARNING per message it could not write, every message
    after the first failure ("error logging message: McapError(...)": 711 lines for 20 s of a log on a
    full disk), and only its close raises, with "attempted another write after a write method
    failed". This keeps those lines off stderr and holds the first, the cause, for
    :func:`close_foxglove`."""

    def __init__(self) -> None:
        super().__init__()
        self.first: str | None = None

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if msg.startswith("error logging message:"):
            self.first = self.first or msg
            return False
        return True


_SINK_FAILURES = _SinkFailures()
logging.getLogger("foxglove.log_sink_set").addFilter(_SINK_FAILURES)


def close_foxglove(writer: Any, last: Callable[[], Any] | None = None) -> None:
    """Close a foxglove MCAP writer, after ``last()`` (its last writes, such as metadata); a write that
    failed is raised as the :class:`OSError` it was (its errno from the SDK's first failure:
    :func:`stages.artifacts.atomic_path` names the file and says why in one line), else as the SDK's
    error. The writer is closed whatever fails: one left to the interpreter's shutdown panics there."""
    failed: RuntimeError | None = None
    if last is not None:
        try:
            last()
        except RuntimeError as err:
            failed = err
    try:
        writer.close()
    except RuntimeError as err:
        failed = failed or err
    first, _SINK_FAILURES.first = _SINK_FAILURES.first, None
    if failed is None:
        return
    code = re.search(r"code: (\d+)", first or "")
    if code is not None:
        raise OSError(int(code.group(1)), os.strerror(int(code.group(1)))) from failed
    raise failed

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_METADATA, OP_DATA_END = 0x0C, 0x0F

_U8_U64 = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed_size, uncompressed_crc
_F64 = struct.Struct("<d")
_REC_MSG = struct.Struct("<BQHIQQ")  # record header + message header, read together


@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class McapScan:
    """What a linear scan of the file found, besides the messages it yields."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    messages: int = 0
    problem: str = ""

    def topics(self) -> dict[str, str]:
        """Topic → schema name of every channel seen so far."""
        return {c.topic: schema_name(self.schemas, c) for c in self.channels.values()}


def schema_name(schemas: Any, channel: Any) -> str:
    """The name of ``channel``'s schema among ``schemas`` (id → schema: an :class:`McapScan`'s, or the
    ``mcap`` library's summary's), "" when it has none there."""
    schema = schemas.get(channel.schema_id)
    return schema.name if schema is not None else ""


def mcap_summary(path: str | Path) -> Any:
    """The ``mcap`` library's summary of an MCAP file (schemas, channels, statistics), None when the file
    has none (cut off before it) or it cannot be read: a hint, which a linear walk replaces."""
    from mcap.reader import make_reader

    try:
        with Path(path).open("rb") as fh:
            return make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - the mcap library raises several kinds on a bad file
        return None


def mcap_profile(path: str | Path) -> str:
    """The profile its header record names (``ros2`` for a rosbag2 MCAP; empty for ours), read from the
    first bytes alone, so it is known however early the file is cut off; "" when there is no header."""
    with Path(path).open("rb") as fh:
        head = fh.read(1 << 12)
    if len(head) < 21 or head[:8] != MAGIC or head[8] != OP_HEADER:
        return ""
    n = int.from_bytes(head[17:21], "little")
    return head[21:21 + n].decode("utf-8", errors="replace") if 21 + n <= len(head) else ""


def opal_metadata(path: str | Path) -> dict[str, str]:
    """The ``opal`` metadata record a simulated log carries (``params``, ``entities``, … as JSON
    strings), ``{}`` when there is none; read through the ``mcap`` library's summary, without a
    pass over the messages. Raises :class:`InputError` on a file it cannot read."""
    from mcap.reader import make_reader

    try:
        with Path(path).open("rb") as fh:
            for rec in make_reader(fh).iter_metadata():
                if rec.name == "opal":
                    return dict(rec.metadata)
    except Exception as err:  # noqa: BLE001 - the mcap library raises several kinds on a bad file
        raise InputError(f"{path}: unreadable MCAP metadata ({err})") from err
    return {}


def _str(buf: bytes | memoryview | mmap.mmap, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    return bytes(buf[off:off + n]).decode("utf-8"), off + n


def _map(buf: bytes | memoryview | mmap.mmap, off: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    out: dict[str, str] = {}
    while off < end:
        k, off = _str(buf, off)
        v, off = _str(buf, off)
        out[k] = v
    return out, end


def _decompress(compression: str, data: bytes | memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise InputError(f"unsupported MCAP chunk compression {compression!r}")


class McapReader:
    """Iterate the messages of an MCAP file in file order.

    ``for channel, log_time_ns, data in reader.messages(topics)`` yields the channel record, the log
    time in integer nanoseconds and the message bytes (a memoryview, valid during the iteration
    step). ``reader.info`` (an :class:`McapScan`) fills in as the file is read: schemas, channels,
    metadata records, and whether the file ended early (``truncated``; every complete message
    before the cut is still yielded).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise InputError(f"{self.path}: no such file")
        if self.path.is_dir():
            raise InputError(f"{self.path}: is a folder, not an MCAP file")
        try:
            with self.path.open("rb") as fh:
                head = fh.read(len(MAGIC))
        except OSError as err:
            raise InputError(f"{self.path}: cannot read ({err.strerror})") from err
        if len(head) == 0:
            raise InputError(f"{self.path}: empty file (0 bytes), not an MCAP log")
        if head != MAGIC:
            raise InputError(f"{self.path}: not an MCAP file (bad magic bytes)")
        self.info = McapScan()

    def _records(self, buf: bytes | mmap.mmap, off: int, end: int, top: bool
                 ) -> Iterator[tuple[int, int, int]]:
        """(opcode, content offset, content length) of each complete record in buf[off:end]."""
        head = _U8_U64.size
        while off + head <= end:
            op, length = _U8_U64.unpack_from(buf, off)
            start = off + head
            if start + length > end:
                if top:
                    self.info.truncated = True
                    self.info.problem = f"record at byte {off} runs past the end of the file"
                else:
                    self.info.truncated = True
                    self.info.problem = f"chunk record at byte {off} is cut off"
                return
            yield op, start, length
            off = start + length
            if top and op in (OP_DATA_END, OP_FOOTER):
                return
        if top:
            # A whole file ends with a data-end record, its summary and footer: ending here, even
            # between two records (a recorder killed after writing a chunk), means it was cut off.
            self.info.truncated = True
            self.info.problem = (f"file ends inside a record header at byte {off}" if off < end
                                 else f"file ends at byte {off}, between records, without its data-end record")

    def messages(self, topics: set[str] | None = None
                 ) -> Iterator[tuple[Channel, int, memoryview]]:
        info = self.info
        try:
            fh = self.path.open("rb")
        except OSError as err:
            raise InputError(f"{self.path}: cannot read ({err.strerror})") from err
        with fh:
            size = self.path.stat().st_size
            if size <= len(MAGIC):
                info.truncated = True
                info.problem = "file holds nothing after the magic bytes"
                return
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                yield from self._walk(mm, len(MAGIC), size, topics, top=True)
            finally:
                mm.close()
            if not info.truncated and info.messages == 0 and not info.channels:
                info.problem = "no channels"

    def _chunk(self, raw: bytes, topics: set[str] | None) -> list[tuple[Channel, int, memoryview]]:
        """The wanted messages of one decompressed chunk.

        The hot loop of every ingest: message records are parsed with one ``unpack_from`` of the
        record header and message header together; other records go through :meth:`_walk`.
        """
        info = self.info
        channels = info.channels
        mv = memoryview(raw)
        end = len(raw)
        out: list[tuple[Channel, int, memoryview]] = []
        wanted: dict[int, Channel | None] = {}
        head, full = _U8_U64.size, _REC_MSG.size
        off = 0
        n_msgs = 0
        while off + head <= end:
            if raw[off] == OP_MESSAGE and off + full <= end:
                _op, length, cid, _seq, log_time, _pub = _REC_MSG.unpack_from(raw, off)
                start = off + head
                if start + length > end:
                    break
                n_msgs += 1
                ch = wanted.get(cid, False)
                if ch is False:
                    c = channels.get(cid)
                    ch = c if c is not None and (topics is None or c.topic in topics) else None
                    if c is not None:
                        wanted[cid] = ch
                if ch is not None:
                    out.append((ch, log_time, mv[start + _MSG_HEAD.size:start + length]))
                off = start + length
                continue
            op, length = _U8_U64.unpack_from(raw, off)
            start = off + head
            if start + length > end:
                break
            for item in self._walk(raw, off, start + length, topics, top=False):
                out.append(item)
            wanted.clear()  # a channel record may have been added
            off = start + length
        if off < end:
            info.truncated = True
            info.problem = "a chunk's records are cut off"
        info.messages += n_msgs
        return out

    def _walk(self, buf: bytes | mmap.mmap, off: int, end: int, topics: set[str] | None, top: bool
              ) -> Iterator[tuple[Channel, int, memoryview]]:
        info = self.info
        wanted: dict[int, bool] = {}
        # Decompressed chunks are bytes and are sliced without copying; the memory map is only
        # ever sliced into copies, so no view of it outlives the map.
        mv = memoryview(buf) if isinstance(buf, bytes) else buf
        try:
            for op, start, length in self._records(buf, off, end, top):
                if op == OP_MESSAGE:
                    cid, _seq, log_time, _pub = _MSG_HEAD.unpack_from(buf, start)
                    ok = wanted.get(cid)
                    if ok is None:
                        ch = info.channels.get(cid)
                        ok = ch is not None and (topics is None or ch.topic in topics)
                        if ch is not None:
                            wanted[cid] = ok
                    info.messages += 1
                    if ok:
                        yield info.channels[cid], log_time, memoryview(
                            mv[start + _MSG_HEAD.size:start + length])
                elif op == OP_CHUNK:
                    _s, _e, usize, crc = _CHUNK_HEAD.unpack_from(buf, start)
                    comp, p = _str(buf, start + _CHUNK_HEAD.size)
                    (n,) = _U64.unpack_from(buf, p)
                    p += 8
                    if p + n > start + length:
                        info.truncated = True
                        return
                    try:
                        raw = _decompress(comp, mv[p:p + n], usize)
                    except InputError as err:
                        raise InputError(f"{self.path}: {err}") from err
                    except Exception as err:  # noqa: BLE001 - a corrupt chunk: stop here, keep what was read
                        info.truncated = True
                        info.problem = f"chunk at byte {start} does not decompress ({err})"
                        return
                    if len(raw) != usize or (crc and zlib.crc32(raw) != crc):
                        # A damaged chunk (a flipped byte in an uncompressed one decompresses
                        # "fine"): stop before yielding any of it, as for one that does not decompress.
                        info.truncated = True
                        info.problem = (f"chunk at byte {start} fails its CRC-32 check" if len(raw) == usize
                                        else f"chunk at byte {start} holds {len(raw)} bytes, not the {usize} "
                                             "its header says")
                        return
                    yield from self._chunk(raw, topics)
                    wanted.clear()  # channels may have been added inside the chunk
                elif op == OP_SCHEMA:
                    (sid,) = _U16.unpack_from(buf, start)
                    name, p = _str(buf, start + 2)
                    enc, p = _str(buf, p)
                    (n,) = _U32.unpack_from(buf, p)
                    info.schemas[sid] = Schema(sid, name, enc, bytes(buf[p + 4:p + 4 + n]))
                elif op == OP_CHANNEL:
                    cid, sid = struct.unpack_from("<HH", buf, start)
                    topic, p = _str(buf, start + 4)
                    menc, p = _str(buf, p)
                    md, p = _map(buf, p)
                    info.channels[cid] = Channel(cid, sid, topic, menc, md)
                    wanted.pop(cid, None)
                elif op == OP_METADATA:
                    name, p = _str(buf, start)
                    md, p = _map(buf, p)
                    info.metadata[name] = md
        except (struct.error, UnicodeDecodeError) as err:
            info.truncated = True
            info.problem = f"malformed record ({err})"


# ---------------------------------------------------------------------------------------------
# protobuf wire format, just enough to pull fields out of small known messages quickly


def pb_fields(buf: bytes | memoryview) -> dict[int, int | float | memoryview | tuple[int, int]]:
    """Top-level fields of a protobuf message: number → value.

    Varints as int, fixed64 as the raw 8 bytes' offset pair ``(offset, 8)`` decoded by the caller,
    length-delimited as a memoryview. A repeated field keeps its last occurrence (callers use this
    only for singular fields and packed arrays).
    """
    out: dict[int, object] = {}
    off, n = 0, len(buf)
    mv = memoryview(buf)
    while off < n:
        key, off = varint(mv, off)
        num, wt = key >> 3, key & 7
        if wt == 0:
            out[num], off = varint(mv, off)
        elif wt == 1:
            out[num] = mv[off:off + 8]
            off += 8
        elif wt == 2:
            ln, off = varint(mv, off)
            out[num] = mv[off:off + ln]
            off += ln
        elif wt == 5:
            out[num] = mv[off:off + 4]
            off += 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wt}")
    return out  # type: ignore[return-value]


def laserscan_fields(buf: bytes | memoryview) -> tuple[int, float, float, np.ndarray]:
    """(stamp ns, start_angle, end_angle, ranges float64) from foxglove.LaserScan wire bytes.

    The per-message walk (the reference the columnar decoder of :mod:`stages.pb_columnar` is tested
    against). A walk specialised to LaserScan's top level (timestamp=1, frame_id=2, pose=3, start_angle=4,
    end_angle=5 doubles, ranges=6 packed doubles, intensities=7): the ranges come out in one
    ``np.frombuffer``, which is what makes ingest fast.
    """
    mv = memoryview(buf)
    off, n = 0, len(mv)
    t_ns, a0, a1, ranges = 0, 0.0, 0.0, None
    while off < n:
        key = mv[off]
        off += 1
        if key & 0x80:  # all LaserScan keys are one byte; be correct anyway
            key, off = varint(mv, off - 1)
        num, wt = key >> 3, key & 7
        if wt == 2:
            ln, off = varint(mv, off)
            if num == 6:
                ranges = np.frombuffer(mv[off:off + ln], dtype="<f8")
            elif num == 1:
                t_ns = pb_timestamp_ns(mv[off:off + ln])
            off += ln
        elif wt == 1:
            if num == 4:
                (a0,) = _F64.unpack_from(mv, off)
            elif num == 5:
                (a1,) = _F64.unpack_from(mv, off)
            off += 8
        elif wt == 0:
            _, off = varint(mv, off)
        elif wt == 5:
            off += 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wt}")
    return t_ns, a0, a1, (ranges if ranges is not None else np.zeros(0))


_D_AT = _F64.unpack_from




def _stamp_b(b: bytes, off: int, end: int) -> int:
    sec = nsec = 0
    while off < end:
        k = b[off]
        v, off = varint(b, off + 1)
        if k == 0x08:
            sec = v
        elif k == 0x10:
            nsec = v
    return sec * 1_000_000_000 + nsec


def _doubles_b(b: bytes, off: int, end: int, out: list[float]) -> list[float]:
    """foxglove.Vector3 / Quaternion: double fields 1..4 (proto3 omits zeros)."""
    while off < end:
        k = b[off]
        if k & 7 != 1 or not 1 <= k >> 3 <= len(out):
            raise ValueError("unexpected field in a vector or quaternion")
        out[(k >> 3) - 1] = _D_AT(b, off + 1)[0]
        off += 9
    return out


def _yaw(q: list[float]) -> float:
    qx, qy, qz, qw = q
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def frame_transforms(b: bytes) -> list[tuple[int, str, str, float, float, float]]:
    """``(stamp ns, parent, child, x, y, yaw)`` of each transform of a foxglove.FrameTransforms.

    A walk specialised to the schema (FrameTransform: timestamp=1, parent_frame_id=2,
    child_frame_id=3, translation=4, rotation=5): about 20 % faster than upb plus attribute access.
    """
    out = []
    off, n = 0, len(b)
    while off < n:
        if b[off] != 0x0A:
            raise ValueError("unexpected field in FrameTransforms")
        ln, off = varint(b, off + 1)
        end = off + ln
        t, parent, child = 0, "", ""
        tr, q = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]
        while off < end:
            k = b[off]
            l2, off = varint(b, off + 1)
            e2 = off + l2
            if k == 0x0A:
                t = _stamp_b(b, off, e2)
            elif k == 0x12:
                parent = b[off:e2].decode()
            elif k == 0x1A:
                child = b[off:e2].decode()
            elif k == 0x22:
                _doubles_b(b, off, e2, tr)
            elif k == 0x2A:
                q = _doubles_b(b, off, e2, [0.0, 0.0, 0.0, 0.0])
            off = e2
        if off != end:
            raise ValueError("a FrameTransform runs past its length")
        out.append((t, parent, child, tr[0], tr[1], _yaw(q)))
    return out


def pb_packed(v: memoryview | None, dtype: str) -> np.ndarray:
    """A packed repeated fixed-width field (``'<f8'`` doubles, ``'<i4'`` sfixed32) as an array."""
    if v is None:
        return np.zeros(0, dtype=dtype)
    return np.frombuffer(v, dtype=dtype).copy()


def pb_timestamp_ns(v: memoryview | None) -> int:
    """google.protobuf.Timestamp (seconds=1 varint, nanos=2 varint) → integer nanoseconds."""
    if v is None:
        return 0
    sec = nsec = 0
    off, n = 0, len(v)
    while off < n:
        key = v[off]
        if key & 7:  # not a varint field: fall back to the general walk
            f = pb_fields(v)
            return int(f.get(1, 0)) * 1_000_000_000 + int(f.get(2, 0))  # type: ignore[arg-type]
        val, off = varint(v, off + 1)
        if key == 0x08:
            sec = val
        elif key == 0x10:
            nsec = val
    return sec * 1_000_000_000 + nsec
