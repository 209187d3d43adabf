"""ROS 1 bags (format 2.0).

An intact bag is read with ``rosbags`` (:class:`rosbags.rosbag1.Reader`: its index gives the topics
before the messages, and the messages come in time order). A bag whose index cannot be read (cut
off, never closed by ``rosbag record``, damaged) is walked record by record instead (the layout of
http://wiki.ros.org/Bags/Format/2.0): every complete message before the damage is read, and the
report says the bag was cut off.

``sensor_msgs/LaserScan`` is decoded by hand (ROS 1 serialisation: little-endian, no padding,
strings and arrays as a uint32 length then the items); the low-rate pose messages (tf, Odometry,
PoseWithCovarianceStamped) go through rosbags' typestore deserialisers, with the types the bag
defines registered when the typestore lacks them (``tf2_msgs/TFMessage`` is not in ROS 1 Noetic's
store).
"""

from __future__ import annotations

import bz2
import contextlib
import math
import mmap
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..ingest import IngestParams, IngestReport
from . import POSE, SCAN, TF_STATIC, RosSession, normalize_msgtype
from .tf import yaw_of

_HEAD = struct.Struct("<4I")
_FLOATS = struct.Struct("<7fI")
_U32 = struct.Struct("<I")

OP_MSG_DATA, OP_BAG_HEADER, OP_INDEX_DATA, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 2, 3, 4, 5, 6, 7


def laserscan_ros1(b: bytes | memoryview) -> tuple[int, bytes, float, float, float, float, np.ndarray]:
    """``(stamp ns, frame_id bytes, angle_min, angle_increment, range_min, range_max, ranges)`` of a
    ROS 1 ``sensor_msgs/LaserScan`` (ranges: a float32 view of ``b``)."""
    _seq, sec, nsec, ln = _HEAD.unpack_from(b, 0)
    if nsec >= 1_000_000_000:
        raise ValueError("bad header stamp")
    o = 16 + ln
    frame = bytes(b[16:o])
    a0, _a1, inc, _ti, _st, rmin, rmax, n = _FLOATS.unpack_from(b, o)
    o += 32
    end = o + 4 * n
    (m,) = _U32.unpack_from(b, end)
    if end + 4 + 4 * m > len(b):
        raise ValueError(f"the ranges ({n}) and intensities ({m}) run past the message's {len(b)} bytes")
    return sec * 1_000_000_000 + nsec, frame, a0, inc, rmin, rmax, np.frombuffer(b, "<f4", n, o)


class _Decoder:
    """rosbags' typestore (made on first use), with the bag's own message definitions registered
    when the store lacks a type."""

    def __init__(self) -> None:
        self._ts: Any = None

    def decode(self, raw: bytes, msgtype: str, msgdef: str) -> Any:
        if self._ts is None:
            from rosbags.typesys import Stores, get_typestore

            self._ts = get_typestore(Stores.ROS1_NOETIC)
        ts = self._ts
        if msgtype not in ts.types:
            from rosbags.typesys import get_types_from_msg

            try:
                types = get_types_from_msg(msgdef, msgtype)
                ts.register({k: v for k, v in types.items() if k not in ts.types})
            except Exception as err:  # noqa: BLE001 - a definition rosbags cannot parse
                raise ValueError(f"cannot use the bag's definition of {msgtype} ({err})") from err
        return ts.deserialize_ros1(raw, msgtype)


def _stamp(h: Any) -> int:
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)


def _pose_of(p: Any) -> tuple[float, float, float]:
    q = p.orientation
    return float(p.position.x), float(p.position.y), yaw_of(q.x, q.y, q.z, q.w)


def tf_items(msg: Any) -> list[tuple[int, str, str, float, float, float]]:
    out = []
    for tr in msg.transforms:
        t, q = tr.transform.translation, tr.transform.rotation
        out.append((_stamp(tr.header), tr.header.frame_id, tr.child_frame_id, float(t.x), float(t.y),
                    yaw_of(q.x, q.y, q.z, q.w)))
    return out


def pose_item(msg: Any, msgtype: str) -> tuple[int, str, str, tuple[float, float, float]]:
    if msgtype.endswith("/Odometry"):
        return _stamp(msg.header), msg.header.frame_id, msg.child_frame_id, _pose_of(msg.pose.pose)
    if msgtype.endswith("/PoseWithCovarianceStamped"):
        return _stamp(msg.header), msg.header.frame_id, "", _pose_of(msg.pose.pose)
    return _stamp(msg.header), msg.header.frame_id, "", _pose_of(msg.pose)


# ---------------------------------------------------------------------------------------------
# the linear walk of a bag without a usable index


@dataclass
class BagConnection:
    id: int
    topic: str
    msgtype: str
    msgdef: str


def _fields(buf: bytes | mmap.mmap, off: int, end: int) -> dict[bytes, bytes]:
    out: dict[bytes, bytes] = {}
    while off + 4 <= end:
        (n,) = _U32.unpack_from(buf, off)
        off += 4
        if off + n > end:
            raise ValueError("a header field runs past its header")
        name, eq, value = bytes(buf[off:off + n]).partition(b"=")
        if not eq:
            raise ValueError("a header field without '='")
        out[name] = value
        off += n
    return out


class BagWalk:
    """Every complete message record of a ROS 1 bag, in file order, without its index."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.connections: dict[int, BagConnection] = {}
        self.truncated = False
        self.problem = ""
        self.messages = 0

    def __iter__(self) -> Iterator[tuple[BagConnection, int, bytes]]:
        with self.path.open("rb") as fh:
            size = self.path.stat().st_size
            magic = fh.readline(64)
            if not magic.startswith(b"#ROSBAG V2.0"):
                raise InputError(f"{self.path}: not a ROS 1 bag of format 2.0 ({magic[:16]!r})")
            start = len(magic)
            if size <= start:
                self.truncated, self.problem = True, "nothing after the bag's first line"
                return
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                yield from self._records(mm, start, size, top=True)
            finally:
                mm.close()

    def _cut(self, problem: str) -> None:
        self.truncated = True
        if not self.problem:
            self.problem = problem

    def _records(self, buf: bytes | mmap.mmap, off: int, end: int, top: bool
                 ) -> Iterator[tuple[BagConnection, int, bytes]]:
        where = "the file" if top else "a chunk"
        while off < end:
            try:
                if off + 4 > end:
                    raise ValueError("cut inside a record header")
                (hlen,) = _U32.unpack_from(buf, off)
                h0 = off + 4
                if h0 + hlen + 4 > end:
                    self._cut(f"record at byte {off} of {where} runs past its end")
                    return
                head = _fields(buf, h0, h0 + hlen)
                (dlen,) = _U32.unpack_from(buf, h0 + hlen)
                d0 = h0 + hlen + 4
                op = head.get(b"op", b"\xff")[:1]
                opc = op[0] if op else 0xFF
                if d0 + dlen > end:
                    self._cut(f"record at byte {off} of {where} runs past its end")
                    if opc == OP_CHUNK and top:  # a chunk cut off: read its complete records
                        comp = head.get(b"compression", b"none").decode("ascii", "replace")
                        raw, _problem = _decompress(comp, bytes(buf[d0:end]))
                        yield from self._records(raw, 0, len(raw), top=False)
                    return
                off = d0 + dlen
                if opc == OP_MSG_DATA:
                    cid = _U32.unpack_from(head[b"conn"])[0]
                    sec, nsec = struct.unpack_from("<II", head[b"time"])
                    self.messages += 1
                    conn = self.connections.get(cid)
                    if conn is not None:
                        yield conn, sec * 1_000_000_000 + nsec, bytes(buf[d0:d0 + dlen])
                elif opc == OP_CONNECTION:
                    cid = _U32.unpack_from(head[b"conn"])[0]
                    info = _fields(buf, d0, d0 + dlen)
                    topic = head.get(b"topic", info.get(b"topic", b"")).decode("utf-8")
                    self.connections.setdefault(cid, BagConnection(
                        cid, topic, normalize_msgtype(info.get(b"type", b"").decode("utf-8")),
                        info.get(b"message_definition", b"").decode("utf-8", "replace")))
                elif opc == OP_CHUNK and top:
                    comp = head.get(b"compression", b"none").decode("ascii", "replace")
                    raw, problem = _decompress(comp, bytes(buf[d0:d0 + dlen]))
                    yield from self._records(raw, 0, len(raw), top=False)
                    if problem:
                        self._cut(f"chunk at byte {h0 - 4}: {problem}")
                        return
                # bag header, index data, chunk info: nothing to read
            except (ValueError, KeyError, struct.error, UnicodeDecodeError) as err:
                self._cut(f"malformed record near byte {off} of {where} ({err})")
                return


def _decompress(comp: str, data: bytes) -> tuple[bytes, str]:
    """The chunk's records (as much as decompresses) and what went wrong ('' when nothing)."""
    if comp == "none":
        return data, ""
    try:
        if comp == "bz2":
            d = bz2.BZ2Decompressor()
            out = d.decompress(data)
            return out, "" if d.eof else "its bz2 data is cut off"
        if comp == "lz4":
            import lz4.frame

            dl = lz4.frame.LZ4FrameDecompressor()
            out = dl.decompress(data)
            return out, "" if dl.eof else "its lz4 data is cut off"
    except Exception as err:  # noqa: BLE001 - corrupt compressed data: keep the records before it
        return b"", f"it does not decompress ({err})"
    return b"", f"unsupported chunk compression {comp!r}"


# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def bag_index(path: Path) -> Iterator[tuple[Any, str]]:
    """``(reader, "")``: rosbags' reader of the bag, opened on its index (closed after), or ``(None, why)``
    when the bag has no readable index (cut off mid-write, damaged): only a walk of its records
    (:class:`BagWalk`) reads it then."""
    from rosbags.rosbag1 import Reader

    reader: Any = Reader(path)
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001 - rosbags raises ReaderError, AssertionError, ... on a bad index
        # rosbags words some as "...: ('Header could not be read from file.',)": the args tuple's text
        yield None, re.sub(r"\('([^']*)',\)", r"\1", str(err).strip()) or type(err).__name__
        return
    try:
        yield reader, ""
    finally:
        reader.close()


def read_ros1(path: str | Path, params: IngestParams, report: IngestReport) -> Iterator[dict[str, Any]]:
    """Stream scan-table batches from a ROS 1 bag (see the module doc and
    :class:`stages.readers.RosSession` for the rules)."""
    p = Path(path)
    report.format = "ros1"
    decoder = _Decoder()
    with bag_index(p) as (reader, why):
        if reader is not None:
            topics = {c.topic: c.msgtype for c in reader.connections}
            session = RosSession(p, params, report, topics)
            conns = [c for c in reader.connections if session.role(c.topic, c.msgtype)]
            defs = {c.id: c.msgdef.data for c in reader.connections}
            items = _rosbags_messages(reader, conns, report)
            yield from _feed(p, session, decoder, ((c.id, c.topic, c.msgtype, t, raw) for c, t, raw in items), defs)
    if reader is None:
        walk = BagWalk(p)
        session = RosSession(p, params, report, None)
        defs: dict[int, str] = {}

        def walked() -> Iterator[tuple[int, str, str, int, bytes]]:
            for c, t, raw in walk:
                defs.setdefault(c.id, c.msgdef)
                yield c.id, c.topic, c.msgtype, t, raw

        yield from _feed(p, session, decoder, walked(), defs)
        report.messages_read = walk.messages
        report.truncated = True
        report.problem = (f"no readable index ({why}), records read in file order"
                          + (f"; {walk.problem}" if walk.problem else ""))
    yield from session.finish()


def _rosbags_messages(reader: Any, conns: list[Any], report: IngestReport) -> Iterator[tuple[Any, int, bytes]]:
    """rosbags' messages of ``conns``; damaged data ends the iteration (counted as a cut-off bag)."""
    if not conns:
        return
    it = reader.messages(connections=conns)
    n = 0
    while True:
        try:
            item = next(it)
        except StopIteration:
            break
        except Exception as err:  # noqa: BLE001 - rosbags' errors on damaged chunks vary
            report.truncated = True
            report.problem = f"damaged data after {n} messages ({str(err).strip() or type(err).__name__})"
            break
        n += 1
        yield item
    report.messages_read = n


def _feed(p: Path, session: RosSession, decoder: _Decoder, items: Iterator[tuple[int, str, str, int, bytes]],
          defs: dict[int, str]) -> Iterator[dict[str, Any]]:
    roles: dict[int, int] = {}
    for cid, topic, msgtype, log_t, raw in items:
        role = roles.get(cid)
        if role is None:
            role = roles[cid] = session.role(topic, msgtype)
        if not role:
            continue
        try:
            if role == SCAN:
                t_ns, frame, a0, inc, rmin, rmax, ranges = laserscan_ros1(raw)
                session.scan(t_ns or log_t, frame.decode("utf-8", "replace"), a0, inc, rmin, rmax, ranges)
            else:
                try:
                    msg = decoder.decode(raw, msgtype, defs.get(cid, ""))
                    if role == POSE:
                        t_ns, frame, child, pose = pose_item(msg, msgtype)
                    else:
                        tfs = tf_items(msg)
                except ValueError:
                    raise
                except Exception as err:  # noqa: BLE001 - rosbags' deserialisers on bad bytes
                    raise ValueError(f"{type(err).__name__}: {err}") from err
                if role == POSE:
                    if all(math.isfinite(v) for v in pose):
                        session.pose(t_ns or log_t, frame, child, pose)
                else:
                    session.transforms(tfs, role == TF_STATIC)
        except (ValueError, IndexError, struct.error, UnicodeDecodeError) as err:
            raise InputError(f"{p}: malformed {topic} message at log time {log_t} ns ({err})") from err
        yield from session.poll()
