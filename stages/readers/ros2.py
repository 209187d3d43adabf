"""ROS 2 logs: CDR messages in MCAP or rosbag2 SQLite files (a ``.mcap`` or ``.db3`` file, or a
rosbag2 folder of them).

The messages are walked with :class:`stages.mcap_io.McapReader` (linear, tolerant of a cut-off
file) or :class:`stages.readers.db3.Db3Reader` (the same interface, log-time order) and decoded by
hand with ``struct``:

* ``sensor_msgs/msg/LaserScan``: the hot path (``ranges`` with one ``np.frombuffer``), which is what
  makes an ingest of more than 20,000 scans/s possible;
* ``tf2_msgs/msg/TFMessage``, ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseWithCovarianceStamped``
  and ``PoseStamped``: only what the pose needs (stamp, frames, translation, rotation).

CDR rules (OMG DDS-XTypes 7.4, as ROS 2's rmw writes them): a 4-byte encapsulation header
(``00 00`` big-endian CDR, ``00 01`` little-endian CDR, ``00 06`` / ``00 07`` plain CDR2; two option
bytes), then the fields, each aligned to its own size (8-byte values to 4 in CDR2) relative to the
start of the data *after* the header; strings are a uint32 length that counts the closing NUL,
then the bytes; sequences a uint32 count, then the elements.
"""

from __future__ import annotations

import contextlib
import math
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..ingest import IngestParams, IngestReport
from ..mcap_io import McapReader, mcap_summary, schema_name
from . import POSE, SCAN, TF, TF_STATIC, RosSession, ros2_storage, rosbag2_metadata_topics
from .db3 import Db3Reader, db3_topics, is_db3
from .tf import yaw_of

_LE = (struct.Struct("<iII"), struct.Struct("<7fI"), struct.Struct("<I"), "<f4")
_BE = (struct.Struct(">iII"), struct.Struct(">7fI"), struct.Struct(">I"), ">f4")
_U32_LE = _LE[2]


def laserscan_cdr(b: bytes | memoryview) -> tuple[int, bytes, float, float, float, float, np.ndarray]:
    """``(stamp ns, frame_id bytes, angle_min, angle_increment, range_min, range_max, ranges)`` of a
    CDR ``sensor_msgs/msg/LaserScan`` (ranges: a float32 view of ``b``; angle_max, time_increment,
    scan_time and the intensities are checked for size and not returned). ValueError or
    struct.error for bytes that are not one."""
    kind = b[1]
    if b[0] != 0 or kind not in (0, 1, 6, 7):
        raise ValueError(f"unsupported CDR encapsulation {bytes(b[:2]).hex()}")
    head, floats, u32, f4 = _LE if kind & 1 else _BE
    sec, nsec, ln = head.unpack_from(b, 4)
    if ln == 0 or nsec >= 1_000_000_000:
        raise ValueError("bad header")
    o = 16 + ln
    frame = bytes(b[16:o - 1])
    o += -(o - 4) % 4
    a0, _a1, inc, _ti, _st, rmin, rmax, n = floats.unpack_from(b, o)
    o += 32
    end = o + 4 * n
    (m,) = u32.unpack_from(b, end)
    if end + 4 + 4 * m > len(b):
        raise ValueError(f"the ranges ({n}) and intensities ({m}) run past the message's {len(b)} bytes")
    ranges = np.frombuffer(b, dtype=f4, count=n, offset=o)
    return sec * 1_000_000_000 + nsec, frame, a0, inc, rmin, rmax, ranges


class _Cdr:
    """A small CDR cursor for the low-rate pose messages."""

    __slots__ = ("b", "o", "e", "a8")

    def __init__(self, b: bytes) -> None:
        if len(b) < 4 or b[0] != 0 or b[1] not in (0, 1, 6, 7):
            raise ValueError(f"unsupported CDR encapsulation {bytes(b[:2]).hex()}")
        self.b, self.o = b, 4
        self.e = "<" if b[1] & 1 else ">"
        self.a8 = 4 if b[1] >= 6 else 8

    def _align(self, n: int) -> None:
        self.o += -(self.o - 4) % n

    def u32(self) -> int:
        self._align(4)
        (v,) = struct.unpack_from(self.e + "I", self.b, self.o)
        self.o += 4
        return v

    def stamp(self) -> int:
        self._align(4)
        sec, nsec = struct.unpack_from(self.e + "iI", self.b, self.o)
        self.o += 8
        return sec * 1_000_000_000 + nsec

    def string(self) -> str:
        n = self.u32()
        if n == 0 or self.o + n > len(self.b):
            raise ValueError("a string runs past the message")
        s = self.b[self.o:self.o + n - 1].decode("utf-8")
        self.o += n
        return s

    def doubles(self, k: int) -> tuple[float, ...]:
        self._align(self.a8)
        v = struct.unpack_from(f"{self.e}{k}d", self.b, self.o)
        self.o += 8 * k
        return v

    def pose(self) -> tuple[float, float, float]:
        """geometry_msgs/Pose or Transform: (x, y, yaw)."""
        x, y, _z, qx, qy, qz, qw = self.doubles(7)
        return x, y, yaw_of(qx, qy, qz, qw)


_TF_HEAD = struct.Struct("<iII")
_TF_POSE = struct.Struct("<7d")
_FRAMES: dict[bytes, str] = {}  # frame id bytes → str: a log has few frames, decoded once each


def _frame(b: bytes) -> str:
    s = _FRAMES.get(b)
    if s is None:
        s = b.decode("utf-8")
        if len(_FRAMES) < 10_000:
            _FRAMES[b] = s
    return s


def tfmessage_cdr(b: bytes) -> list[tuple[int, str, str, float, float, float]]:
    """``(stamp ns, parent, child, x, y, yaw)`` of each transform of a CDR tf2_msgs/msg/TFMessage."""
    if len(b) < 8 or b[0] != 0 or b[1] != 1:
        return _tfmessage_general(b)
    # little-endian CDR (what rmw writes): a specialised walk, /tf can be as frequent as /scan
    (n,) = _U32_LE.unpack_from(b, 4)
    if n > len(b) // 60:  # a TransformStamped takes at least 60 bytes
        raise ValueError(f"{n} transforms do not fit in {len(b)} bytes")
    out = []
    o = 8
    for _ in range(n):
        o += -(o - 4) % 4
        sec, nsec, ln = _TF_HEAD.unpack_from(b, o)
        o += 12
        if ln == 0:
            raise ValueError("an empty string field")
        parent = _frame(b[o:o + ln - 1])
        o += ln
        o += -(o - 4) % 4
        (ln,) = _U32_LE.unpack_from(b, o)
        o += 4
        if ln == 0:
            raise ValueError("an empty string field")
        child = _frame(b[o:o + ln - 1])
        o += ln
        o += -(o - 4) % 8
        x, y, _z, qx, qy, qz, qw = _TF_POSE.unpack_from(b, o)
        o += 56
        out.append((sec * 1_000_000_000 + nsec, parent, child, x, y, yaw_of(qx, qy, qz, qw)))
    return out


_ONE_TF_LE = b"\x00\x01\x00\x00\x01\x00\x00\x00"  # little-endian CDR, one transform
_TF_LAYOUTS: dict[bytes, tuple[str, str, np.dtype] | None] = {}


def _tf_layout(key: bytes, size: int) -> tuple[str, str, np.dtype] | None:
    """Parent, child and a structured dtype of a one-transform TFMessage whose bytes from offset 16
    to the pose are ``key`` (None when the message is not laid out so)."""
    try:
        got = tfmessage_cdr(_ONE_TF_LE + bytes(8) + key + bytes(56))
    except (ValueError, IndexError, struct.error, UnicodeDecodeError):
        return None
    if len(got) != 1:
        return None
    o = size - 56
    dt = np.dtype({"names": ["sec", "nsec", "x", "y", "qx", "qy", "qz", "qw"],
                   "formats": ["<i4", "<u4"] + ["<f8"] * 6,
                   "offsets": [8, 12, o, o + 8, o + 24, o + 32, o + 40, o + 48], "itemsize": size})
    return got[0][1], got[0][2], dt


def tfmessages_batch(msgs: list[bytes]) -> list[tuple[str, str, np.ndarray, np.ndarray]] | None:
    """``(parent, child, stamps ns (K,), poses (K, 3))`` per edge of many one-transform, little-endian
    TFMessages (the usual /tf), decoded column-wise with one structured ``np.frombuffer`` per edge; None
    when some message is laid out otherwise (the caller then decodes them one by one)."""
    groups: dict[bytes, list[bytes]] = {}
    for b in msgs:
        if len(b) < 80 or b[:8] != _ONE_TF_LE:
            return None
        key = b[16:-56]
        g = groups.get(key)
        if g is None:
            g = groups[key] = []
        g.append(b)
    out = []
    for key, group in groups.items():
        size = len(group[0])
        lay = _TF_LAYOUTS.get(key, False)
        if lay is False:
            lay = _tf_layout(key, size)
            if len(_TF_LAYOUTS) < 1000:
                _TF_LAYOUTS[key] = lay
        if lay is None:
            return None
        parent, child, dt = lay
        a = np.frombuffer(b"".join(group), dtype=dt)
        if (a["nsec"] >= 1_000_000_000).any():
            raise ValueError("a transform's stamp has nanoseconds >= 1e9")
        t = a["sec"].astype(np.int64) * 1_000_000_000 + a["nsec"]
        with np.errstate(over="ignore", invalid="ignore"):  # a damaged quaternion: a NaN pose, dropped later
            yaw = np.arctan2(2.0 * (a["qw"] * a["qz"] + a["qx"] * a["qy"]),
                             1.0 - 2.0 * (a["qy"] ** 2 + a["qz"] ** 2))
        out.append((parent, child, t, np.column_stack([a["x"], a["y"], yaw])))
    return out


def _tfmessage_general(b: bytes) -> list[tuple[int, str, str, float, float, float]]:
    c = _Cdr(b)
    n = c.u32()
    if n > len(b) // 60:
        raise ValueError(f"{n} transforms do not fit in {len(b)} bytes")
    out = []
    for _ in range(n):
        t = c.stamp()
        parent = c.string()
        child = c.string()
        x, y, yaw = c.pose()
        out.append((t, parent, child, x, y, yaw))
    return out


def pose_msg_cdr(b: bytes, msgtype: str) -> tuple[int, str, str, tuple[float, float, float]]:
    """``(stamp ns, frame_id, child_frame_id or '', (x, y, yaw))`` of a CDR Odometry,
    PoseWithCovarianceStamped or PoseStamped."""
    c = _Cdr(b)
    t = c.stamp()
    frame = c.string()
    child = c.string() if msgtype.endswith("/Odometry") else ""
    return t, frame, child, c.pose()


# ---------------------------------------------------------------------------------------------


class _MessageZstd:
    """A reader whose messages' bytes are each zstd-compressed (rosbag2 ``compression_mode: message``),
    giving them decompressed."""

    def __init__(self, reader: McapReader | Db3Reader) -> None:
        import zstandard

        self.reader, self.info = reader, reader.info
        self._dctx = zstandard.ZstdDecompressor()
        self._error = zstandard.ZstdError
        self._content_size = zstandard.frame_content_size

    def messages(self, topics: set[str] | None = None) -> Iterator[tuple[Any, int, bytes]]:
        dctx = self._dctx
        for ch, t, data in self.reader.messages(topics):
            try:
                raw = bytes(data)
                # a frame that does not record its size (a streaming compressor's) is decoded as a stream
                plain = dctx.decompress(raw) if self._content_size(raw) >= 0 else dctx.decompressobj().decompress(raw)
                yield ch, t, plain
            except self._error as err:
                raise InputError(f"{self.reader.path}: a {ch.topic} message at log time {t} ns does not "
                                 f"zstd-decompress ({err}), though metadata.yaml says each message is "
                                 f"compressed") from err


@contextlib.contextmanager
def open_ros2_file(f: Path, compression: tuple[str, str] = ("", "")
                   ) -> Iterator[McapReader | Db3Reader | _MessageZstd]:
    """The reader of one ROS 2 storage file: SQLite (``.db3``) by its magic bytes, else MCAP, with its
    rosbag2 ``compression`` (:func:`stages.readers.ros2_storage`) undone: a file compressed whole
    is decompressed to a temporary file first (errors still name ``f``), a message-compressed one
    message by message."""
    mode, _fmt = compression
    if mode != "file":
        r = Db3Reader(f) if is_db3(f) else McapReader(f)
        yield _MessageZstd(r) if mode == "message" else r
        return
    import tempfile

    import zstandard

    with tempfile.TemporaryDirectory(prefix="opal-rosbag2-") as tmp:
        plain = Path(tmp) / f.name.removesuffix(".zstd")
        try:
            with f.open("rb") as src, plain.open("wb") as dst:
                zstandard.ZstdDecompressor().copy_stream(src, dst)
        except zstandard.ZstdError as err:
            raise InputError(f"{f}: does not zstd-decompress ({err}), though metadata.yaml says its files are "
                             f"compressed whole") from err
        except OSError as err:
            raise InputError(f"{f}: cannot decompress it to {tmp} ({err.strerror or err})") from err
        if plain.stat().st_size == 0:          # its frame cut off before any whole block
            raise InputError(f"{f}: its zstd stream decompresses to nothing ({f.stat().st_size} bytes, cut off?), "
                             "not an MCAP log")
        try:
            yield Db3Reader(plain) if is_db3(plain) else McapReader(plain)
        except InputError as err:
            raise InputError(str(err).replace(str(plain), str(f))) from err


def mcap_topics(path: Path) -> dict[str, tuple[str, str]] | None:
    """Topic → (schema name, message encoding) from an MCAP file's summary; None when it has none
    (a file cut off) or it cannot be read."""
    summary = mcap_summary(path)
    if summary is None or not summary.channels:
        return None
    return {c.topic: (schema_name(summary.schemas, c), c.message_encoding) for c in summary.channels.values()}


def declared_topics(path: Path, storage: tuple[list[Path], tuple[str, str]] | None = None
                    ) -> dict[str, str] | None:
    """Topic → message type of a ROS 2 ``.mcap`` or ``.db3`` file or rosbag2 folder, from the MCAP
    summaries or the SQLite ``topics`` tables (a folder whose files are compressed whole: from its
    metadata.yaml, so that nothing is decompressed to learn them); None when an MCAP has no summary
    (cut off) and only a walk would tell. ``storage``: :func:`stages.readers.ros2_storage` of
    ``path``, if the caller has it."""
    files, (mode, _) = storage if storage is not None else ros2_storage(path)
    if mode == "file":
        return rosbag2_metadata_topics(path)
    out: dict[str, str] = {}
    for f in files:
        t = db3_topics(f) if is_db3(f) else mcap_topics(f)
        if t is None:
            return None
        out.update({k: schema for k, (schema, _enc) in t.items()})
    return out


def read_ros2(path: str | Path, params: IngestParams, report: IngestReport) -> Iterator[dict[str, Any]]:
    """Stream scan-table batches from a ROS 2 MCAP file or rosbag2 folder (see the module doc and
    :class:`stages.readers.RosSession` for the rules)."""
    p = Path(path)
    files, compression = ros2_storage(p)
    report.format = "ros2"
    session = RosSession(p, params, report, declared_topics(p, (files, compression)))
    sb = session.sb
    add_scan = sb.add_scan
    check = None
    batch = params.batch_scans
    tf_buf: list[bytes] = []  # /tf messages waiting to be decoded together

    def flush_tf() -> None:
        if not tf_buf:
            return
        try:
            edges = tfmessages_batch(tf_buf)
            if edges is None:
                for b in tf_buf:
                    session.transforms(tfmessage_cdr(b), False)
            else:
                for parent, child, t_ns, poses in edges:
                    session.source.add_transform_arrays(t_ns, parent, child, poses)
        except (ValueError, IndexError, struct.error, UnicodeDecodeError) as err:
            raise InputError(f"{p}: malformed {params.tf_topic} message ({err})") from err
        tf_buf.clear()

    next_poll = batch
    for f in files:
        with open_ros2_file(f, compression) as reader:
            roles: dict[int, int] = {}
            info = reader.info
            for ch, log_t, data in reader.messages():
                role = roles.get(ch.id)
                if role is None:
                    role = session.role(ch.topic, schema_name(info.schemas, ch)) if ch.message_encoding == "cdr" else 0
                    roles[ch.id] = role
                if not role:
                    continue
                try:
                    if role == SCAN:
                        t_ns, frame, a0, inc, rmin, rmax, ranges = laserscan_cdr(data)
                        if check is None:
                            session.scan(t_ns or log_t, frame.decode("utf-8", "replace"), a0, inc, rmin, rmax, ranges)
                            check = session.geom.check  # type: ignore[union-attr]
                        else:
                            # the hot path: session.scan without its first-scan work
                            check(len(ranges), a0, inc)
                            add_scan(t_ns or log_t, a0, inc, ranges)
                            if len(sb._t) < next_poll:
                                continue
                    elif role == TF:
                        tf_buf.append(bytes(data))
                        if len(tf_buf) < batch:
                            continue
                        flush_tf()
                    elif role == TF_STATIC:
                        flush_tf()
                        session.transforms(tfmessage_cdr(bytes(data)), True)
                    elif role == POSE:
                        flush_tf()
                        t_ns, frame, child, pose = pose_msg_cdr(bytes(data), session.pose_topic_type)
                        if not all(math.isfinite(v) for v in pose):
                            continue
                        session.pose(t_ns or log_t, frame, child, pose)
                except (ValueError, IndexError, struct.error, UnicodeDecodeError) as err:
                    raise InputError(f"{f}: malformed {ch.topic} message at log time {log_t} ns ({err})") from err
                if len(sb._t) >= next_poll:
                    flush_tf()
                    yield from session.poll()
                    # scans still waiting (for later transforms): poll again after a few more
                    next_poll = max(batch, len(sb._t) + max(1, batch // 16))
            flush_tf()
            report.messages_read += info.messages
            if info.truncated:
                report.truncated = True
                report.problem = f"{f.name}: {info.problem}" if len(files) > 1 else info.problem
    yield from session.finish()
