"""Log readers: every supported log format streamed into scan-table column batches.

=============  =======================================================  ==========================
format         what                                                     reader
=============  =======================================================  ==========================
``sim_mcap``   our simulator's MCAP (foxglove.LaserScan + FrameTransforms)  :func:`stages.ingest.read_sim_mcap`
``ros2``       ROS 2 (CDR ``sensor_msgs/msg/LaserScan``): a ``.mcap`` or    :func:`.ros2.read_ros2`
               ``.db3`` (rosbag2 SQLite, :mod:`.db3`) file, or a rosbag2
               folder (``metadata.yaml`` + its ``.mcap`` or ``.db3`` files,
               zstd-compressed by message or by file or not)
``ros1``       ROS 1 bag (``#ROSBAG V2.0``)                              :func:`.ros1.read_ros1`
``carmen``     CARMEN log (``FLASER`` / ``ROBOTLASER1`` lines), gzipped or not  :func:`.carmen.read_carmen`
=============  =======================================================  ==========================

:func:`detect_format` looks at the content (magic bytes, MCAP schemas, CARMEN keywords), not the
name. :func:`read_log` dispatches. Every reader raises :class:`~stages.errors.InputError` (one line,
naming the file) for input it cannot use, and for a file cut off reads what is intact and sets
``report.truncated``.

Shared rules of the ROS readers (:class:`RosSession`):

* the scan topic is ``params.scan_topic``, or the only LaserScan topic (several: an error listing
  them; none: an error listing the topics there);
* the scan's time is its header stamp (the log time when the stamp is zero);
* ranges above range_max and +inf are no return; NaN, negative (−inf: REP 117's "too close") and
  below range_min are bad readings, no return too or no reading (NaN) as ``params.bad_reading`` says
  (the first scan's range_min and range_max hold for the log); angle_min and angle_increment are kept
  as they are (a negative increment, 270–360° fields of view are fine);
* **the beam geometry must not change** (:class:`BeamGeometry`): a scan whose beam count, angle_min
  or angle_increment differs from the first scan's is an InputError naming the scan's index. The scan
  table could hold rows of different lengths, but every later stage (background model, per-beam
  statistics) assumes one beam geometry per log, so a mixed log would be wrong silently; it is
  better split or re-recorded;
* the laser's pose comes from :class:`.tf.LaserPoseSource` (``params.pose``).
"""

from __future__ import annotations

import dataclasses
import gzip
import math
import re
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, ParameterError
from ..ingest import IngestParams, IngestReport, ScanBatcher
from . import db3
from .tf import LaserPoseSource, parse_pose_spec

FORMATS = ("sim_mcap", "ros2", "ros1", "carmen")
FORMAT_NAMES = {"sim_mcap": "simulated MCAP log", "ros2": "ROS 2 log", "ros1": "ROS 1 bag", "carmen": "CARMEN log"}
"""How messages name each of :data:`FORMATS`."""

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG_MAGIC = b"#ROSBAG V"
GZIP_MAGIC = b"\x1f\x8b"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"     # a zstd frame (a rosbag2 file compressed whole)

LASERSCAN = "sensor_msgs/msg/LaserScan"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_TYPES = (ODOMETRY, POSE_COV, POSE_STAMPED)

CARMEN_WORDS = {"PARAM", "SYNC", "ODOM", "FLASER", "RLASER", "ROBOTLASER1", "ROBOTLASER2", "RAWLASER1",
                "RAWLASER2", "RAWLASER3", "RAWLASER4", "TRUEPOS", "NEFF", "LASER1", "LASER2", "LASER3",
                "LASER4", "GPSNMEA", "BASEVELOCITY"}


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/LaserScan`` (ROS 1) → ``sensor_msgs/msg/LaserScan`` (ROS 2 spelling)."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


# ---------------------------------------------------------------------------------------------
# format detection


def is_rosbag2_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder that is one log (a rosbag2 bag: ``metadata.yaml`` beside its MCAP
    files) rather than a folder of logs or of a log's artifacts."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def is_log(path: str | Path) -> bool:
    """Whether ``path`` names one log: a file, or a rosbag2 folder."""
    p = Path(path)
    return p.is_file() or is_rosbag2_folder(p)


def require_simulated(log: str | Path, refusal: str) -> None:
    """Raise :class:`InputError` ``"LOG: a <format>, <refusal>"`` unless ``log`` is an MCAP that
    `opal simulate` recorded (from the file's head: cheap, before any work)."""
    fmt = detect_format(log)
    if fmt != "sim_mcap":
        raise InputError(f"{log}: a {FORMAT_NAMES.get(fmt, fmt)}, {refusal}")


ROSBAG2_STORAGE = {"mcap": ".mcap", "sqlite3": ".db3"}
"""The rosbag2 storage plugins read (``storage_identifier`` → file suffix)."""


ROSBAG2_COMPRESSION = ("zstd",)
"""The rosbag2 compression formats undone (``compression_mode`` file or message)."""


def _rosbag2_metadata(folder: Path) -> str | None:
    """The text of a rosbag2 folder's ``metadata.yaml``; None when ``folder`` is a file or has none."""
    meta = folder / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        return meta.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise InputError(f"{meta}: cannot read ({err.strerror})") from err


def rosbag2_compression(path: Path, text: str | None = None) -> tuple[str, str]:
    """``(mode, format)`` of a rosbag2 folder's compression from its ``metadata.yaml`` (``text``, if read
    already): ``("", "")`` for none (a file, a folder without one), ``("message", "zstd")`` (each
    message's bytes compressed) or ``("file", "zstd")`` (each storage file compressed whole). An
    InputError for a mode or format rosbag2 does not write or we cannot undo."""
    meta = path / "metadata.yaml"
    if text is None:
        text = _rosbag2_metadata(path)
        if text is None:
            return "", ""
    m = re.search(r"^\s*compression_mode:\s*['\"]?(\w*)", text, re.M)
    mode = m.group(1).lower() if m else ""
    if mode in ("", "none"):
        return "", ""
    m = re.search(r"^\s*compression_format:\s*['\"]?(\w*)", text, re.M)
    fmt = m.group(1).lower() if m else ""
    if mode not in ("file", "message"):
        raise InputError(f"{meta}: unknown compression_mode {mode!r} (rosbag2 writes none, file or message)")
    if fmt not in ROSBAG2_COMPRESSION:
        raise InputError(f"{meta}: compression_format {fmt!r} is not supported, only "
                         f"{', '.join(ROSBAG2_COMPRESSION)}")
    return mode, fmt


def _rosbag2_topic_items(folder: Path) -> list[str] | None:
    """The items of a rosbag2 folder's ``metadata.yaml`` list ``topics_with_message_count``, each as its
    keys' lines with the list's indent and dash taken off (``topic_metadata``'s own keys, ``name``,
    ``type`` and so on, and ``message_count``, in either order, as rosbag2 and rosbags write them);
    None when it has no metadata.yaml or no such list."""
    text = _rosbag2_metadata(folder)
    m = re.search(r"^( *)topics_with_message_count:[ \t]*\n", text or "", re.M)
    if text is None or m is None:
        return None
    base, item_indent = len(m.group(1)), None
    items: list[list[str]] = []
    for line in text[m.end():].splitlines():
        body = line.lstrip(" ")
        indent = len(line) - len(body)
        if not body or body.startswith("#"):
            continue
        is_item = body == "-" or body.startswith("- ")
        if indent < base or (indent == base and not is_item):
            break                                  # the next key of rosbag2_bagfile_information
        if is_item and item_indent in (None, indent):
            item_indent = indent
            items.append([])
        if items:
            items[-1].append(body.removeprefix("- ") if is_item and indent == item_indent else body)
    return ["\n".join(item) for item in items]


def _item_value(item: str, key: str) -> str | None:
    m = re.search(rf"^{key}:\s*['\"]?([^'\"\s]+)", item, re.M)
    return m.group(1) if m else None


def rosbag2_metadata_topics(folder: Path) -> dict[str, str] | None:
    """Topic → message type from a rosbag2 folder's ``metadata.yaml`` (each ``topics_with_message_count``
    item's ``topic_metadata`` ``name`` and ``type``); None when it has no metadata.yaml or lists no topic."""
    items = _rosbag2_topic_items(folder) or []
    out = {name: typ for name, typ in ((_item_value(i, "name"), _item_value(i, "type")) for i in items)
           if name and typ}
    return out or None


def rosbag2_metadata_counts(folder: Path) -> dict[str, int] | None:
    """Topic → message count from a rosbag2 folder's ``metadata.yaml`` (each item's ``name`` and
    ``message_count``); None when it has no metadata.yaml or an item lacks either. The recorder writes
    the file when it closes the bag, so the counts are those of the whole bag."""
    out: dict[str, int] = {}
    for item in _rosbag2_topic_items(folder) or []:
        name, count = _item_value(item, "name"), _item_value(item, "message_count")
        if name is None or count is None or not count.isdigit():
            return None
        out[name] = int(count)
    return out or None


def rosbag2_files(folder: Path) -> list[Path]:
    """The MCAP or SQLite (``.db3``) files of a rosbag2 folder, in order (``metadata.yaml``'s
    ``relative_file_paths``, else the folder's ``*.mcap`` files, else its ``*.db3`` files, by their split
    index; ``*.mcap.zstd`` and ``*.db3.zstd`` when its files are compressed whole)."""
    return _rosbag2_layout(folder)[0]


def ros2_storage(path: Path) -> tuple[list[Path], tuple[str, str]]:
    """The storage files of a ROS 2 log (a file: itself; a rosbag2 folder: :func:`rosbag2_files`) and
    their rosbag2 compression (:func:`rosbag2_compression`), from one reading of its metadata.yaml."""
    return _rosbag2_layout(path) if path.is_dir() else ([path], ("", ""))


def _rosbag2_layout(folder: Path) -> tuple[list[Path], tuple[str, str]]:
    mode, fmt = "", ""
    files: list[Path] = []
    suffixes = (".mcap", ".db3")
    text = _rosbag2_metadata(folder)
    if text is not None:
        m = re.search(r"^\s*storage_identifier:\s*['\"]?([\w.-]*)", text, re.M)
        if m and m.group(1):
            if m.group(1) not in ROSBAG2_STORAGE:
                raise InputError(f"{folder}: rosbag2 storage {m.group(1)!r} is not supported, only "
                                 f"{' and '.join(ROSBAG2_STORAGE)} (convert it: ros2 bag convert)")
            suffixes = (ROSBAG2_STORAGE[m.group(1)],)
        mode, fmt = rosbag2_compression(folder, text)      # refuses a compression it cannot undo
        if mode == "file":
            suffixes = tuple(f"{x}.{fmt}" for x in suffixes)
        m = re.search(r"^( *)relative_file_paths:\s*\n((?:\1 *- .*\n?)+)", text, re.M)
        if m:
            for line in m.group(2).splitlines():
                name = line.strip()[1:].strip().strip("'\"")
                if name:
                    files.append(folder / name)
    if not files:
        def split_index(p: Path) -> tuple[int, str]:
            m = re.search(r"_(\d+)\.", p.name)
            return (int(m.group(1)) if m else -1, p.name)

        for suffix in suffixes:
            files = sorted(folder.glob(f"*{suffix}"), key=split_index)
            if files:
                break
        stems = {re.sub(r"_\d+$", "", f.name[:-len(suffix)]) if re.search(r"_\d+$", f.name[:-len(suffix)])
                 else None for f in files}
        if len(files) > 1 and (None in stems or len(stems) > 1):
            head = "no metadata.yaml" if text is None else "metadata.yaml lists no files"
            raise InputError(f"{folder}: {head}, and its {len(files)} {suffix} files are not the splits of "
                             f"one bag (NAME_0{suffix}, NAME_1{suffix}, ...): "
                             f"{', '.join(f.name for f in files[:5])}{', ...' if len(files) > 5 else ''}; "
                             "give one file, or the bag's metadata.yaml")
    if not files:
        there = ", ".join(sorted(p.name for p in folder.iterdir())[:20]) or "nothing"
        raise InputError(f"{folder}: a folder but not a rosbag2 bag (no metadata.yaml with MCAP or SQLite files, "
                         f"no .mcap or .db3 file); it holds: {there}")
    for f in files:
        if not f.is_file():
            raise InputError(f"{folder}: metadata.yaml lists {f.name}, which is missing")
    return files, (mode, fmt)


def source_file(path: Path) -> Path | None:
    """The file whose identity (size, hash) a table records: the log, or a rosbag2 folder's first MCAP."""
    if path.is_file():
        return path
    try:
        return rosbag2_files(path)[0]
    except (InputError, OSError):
        return None


def _carmen_head(head: bytes) -> bool:
    """Whether one of the first 50 message lines of ``head`` (comments and blank lines passed over: a
    CARMEN logger's header is some 40 comment lines) starts with a CARMEN message word."""
    text = head.decode("latin-1")
    lines = text.splitlines()
    if not text.endswith(("\n", "\r")) and len(lines) > 1:
        lines = lines[:-1]                  # a line the head cut off
    lines = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith("#")][:50]
    return any(ln.split()[0] in CARMEN_WORDS for ln in lines)


def _mcap_kind(path: Path) -> str:
    from . import ros2

    topics = ros2.mcap_topics(path)
    if topics is None:  # no summary: the first channels of a linear walk tell
        from ..mcap_io import McapReader, schema_name

        r = McapReader(path)
        for _ in r.messages():
            break
        topics = {c.topic: (schema_name(r.info.schemas, c), c.message_encoding) for c in r.info.channels.values()}
    if any(schema == "foxglove.LaserScan" for schema, _ in topics.values()):
        return "sim_mcap"
    if any(enc == "cdr" for _, enc in topics.values()):
        return "ros2"
    if not topics:      # cut off before its first channel: the header's profile still tells
        from ..mcap_io import mcap_profile

        if mcap_profile(path) == "ros2":
            return "ros2"
    return "sim_mcap"  # its reader names what is missing


def _signature(head: bytes) -> str | None:
    """Which format's signature the first bytes of a file carry: ``mcap``, ``sqlite``, ``ros1``, ``gzip``
    or ``carmen`` (text with CARMEN lines at its start); None for none, an empty head included."""
    for sig, magic in (("mcap", MCAP_MAGIC), ("sqlite", db3.SQLITE_MAGIC), ("ros1", ROSBAG_MAGIC),
                       ("gzip", GZIP_MAGIC)):
        if head.startswith(magic):
            return sig
    return "carmen" if head and b"\0" not in head[:4096] and _carmen_head(head) else None


def _unsigned(p: Path, head: bytes) -> str:
    """The refusal of a file whose ``head`` carries no format's signature (:func:`_signature`)."""
    if not head:
        return f"{p}: empty file (0 bytes), not a log"
    if p.suffix == ".mcap":
        return f"{p}: not an MCAP file (bad magic bytes)"
    if p.suffix == ".bag":
        return f"{p}: not a ROS 1 bag (no #ROSBAG header)"
    return f"{p}: not a log opal reads (expected MCAP, a ROS 1 bag, a rosbag2 folder or .db3 file, or a CARMEN log)"


def detect_format(path: str | Path) -> str:
    """One of :data:`FORMATS` from the content of ``path``; an InputError when it is none of them."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        rosbag2_files(p)
        return "ros2"
    try:
        with p.open("rb") as fh:
            head = fh.read(1 << 16)
    except OSError as err:
        raise InputError(f"{p}: cannot read ({err.strerror})") from err
    sig = _signature(head)
    if sig == "mcap":
        return _mcap_kind(p)
    if sig == "sqlite":
        db3.db3_topics(p)      # a rosbag2 bag's tables, or an InputError naming the file
        return "ros2"
    if sig in ("ros1", "carmen"):
        return sig
    if sig == "gzip":
        try:
            text = zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(head, 1 << 16)
        except zlib.error as err:
            raise InputError(f"{p}: a gzip file that does not decompress ({err})") from err
        if not text:
            raise InputError(f"{p}: a gzip file with nothing readable in it")
        if _carmen_head(text):
            return "carmen"
        raise InputError(f"{p}: a gzip file, but not a CARMEN log (no PARAM, ODOM, FLASER or ROBOTLASER1 lines "
                         f"at its start)")
    raise InputError(_unsigned(p, head))


def not_a_log(path: str | Path) -> str | None:
    """Why the file ``path`` is no log of any format at all (empty, or no format's signature at its
    start: a Parquet table, a text file), else None. A file with a log's signature that is damaged
    further on is a log: reading it says what is wrong (:func:`detect_format`)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(1 << 16)
    except OSError:
        return None             # said when it is read
    return None if _signature(head) else _unsigned(p, head)


def read_log(path: str | Path, params: IngestParams, report: IngestReport) -> Iterator[dict[str, Any]]:
    """Stream scan-table column batches from a log of any known format."""
    p = Path(path)
    fmt = detect_format(p)
    report.format = fmt
    if fmt == "sim_mcap":
        from ..ingest import read_sim_mcap

        # our simulator's logs: /scan unless named, the pose from its /tf (map → base_link → laser)
        from .tf import parse_pose_spec

        spec = parse_pose_spec(params.pose)
        if not (spec.kind == "auto" or (spec.kind == "tf" and spec.frame in ("", params.map_frame))):
            raise ParameterError(f"{p}: a simulated MCAP log gives the laser's pose from its /tf tree "
                                 f"({params.map_frame} → base_link → laser) only, not pose {params.pose!r} "
                                 f"(leave --pose, or a params file's [ingest] pose, out, or give "
                                 f"tf:{params.map_frame})")
        sim = params if params.scan_topic else dataclasses.replace(params, scan_topic="/scan")
        report.scan_topic, report.pose_source = sim.scan_topic, f"tf:{sim.map_frame}"
        return read_sim_mcap(p, sim, report)
    if fmt == "ros2":
        from .ros2 import read_ros2

        return read_ros2(p, params, report)
    if fmt == "ros1":
        from .ros1 import read_ros1

        return read_ros1(p, params, report)
    from .carmen import read_carmen

    return read_carmen(p, params, report)


def open_text_log(path: Path) -> Any:
    """A binary line iterator over a possibly gzipped text log."""
    with path.open("rb") as fh:
        magic = fh.read(2)
    return gzip.open(path, "rb") if magic == GZIP_MAGIC else path.open("rb")


# ---------------------------------------------------------------------------------------------
# shared by the readers


class BeamGeometry:
    """Checks that every scan of a log has the first scan's beam count and angles (see the module doc)."""

    def __init__(self, path: Path, topic: str) -> None:
        self.path, self.topic = path, topic
        self.count = 0
        self.n = -1
        self.a0 = self.inc = 0.0

    def check(self, n: int, a0: float, inc: float) -> None:
        self.count += 1
        if self.n == n and a0 == self.a0 and inc == self.inc:
            return
        k = self.count
        if not (math.isfinite(a0) and math.isfinite(inc)):
            raise InputError(f"{self.path}: {self.topic} scan {k} has a non-finite angle_min or angle_increment "
                             f"({a0}, {inc})")
        if self.n < 0:
            self.n, self.a0, self.inc = n, a0, inc
            return
        if n != self.n:
            raise InputError(f"{self.path}: {self.topic} changes its beam count at scan {k}: {n} beams, "
                             f"{self.n} in the scans before (later stages need one beam geometry per log; "
                             f"split the log there)")
        if abs(a0 - self.a0) > 1e-5 or abs(inc - self.inc) > 1e-7:
            raise InputError(f"{self.path}: {self.topic} changes its beam angles at scan {k}: angle_min "
                             f"{a0:.6f}, angle_increment {inc:.7f} rad after {self.a0:.6f}, {self.inc:.7f} "
                             f"(later stages need one beam geometry per log)")


def _topic_list(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({ty})" for t, ty in sorted(topics.items())) or "none"


def _same_topic(a: str, b: str) -> bool:
    return a.lstrip("/") == b.lstrip("/")


SCAN, TF, TF_STATIC, POSE = 1, 2, 3, 4


class RosSession:
    """What the ROS 1 and ROS 2 readers share: topic roles, scans, poses, the batcher, the checks.

    ``topics`` (topic → message type) is what the log declares before its messages are read (the MCAP
    summary, the bag's index); None when that is unknown (a file cut off), and the roles are decided
    as channels turn up.
    """

    def __init__(self, path: Path, params: IngestParams, report: IngestReport,
                 topics: dict[str, str] | None) -> None:
        self.path, self.params, self.report = path, params, report
        self.spec = parse_pose_spec(params.pose)
        self.seen: dict[str, str] = {}
        self.scan_topic = ""
        self.pose_topic_type = ""
        has_tf: bool | None = None
        if topics is not None:
            self.seen.update(topics)
            self.scan_topic = self._pick_scan_topic(topics)
            has_tf = any(ty in TF_TYPES and (_same_topic(t, params.tf_topic) or _same_topic(t, params.tf_static_topic))
                         for t, ty in topics.items())
            if self.spec.kind == "topic":
                self._check_pose_topic(topics, final=True)
        self.sb = ScanBatcher(params, report)
        self.source = LaserPoseSource(path, params, report, has_tf=has_tf)
        self.sb.base = self.source
        self.geom: BeamGeometry | None = None
        self.range_known = False

    # topics ----------------------------------------------------------------------------------

    def _pick_scan_topic(self, topics: dict[str, str]) -> str:
        scans = sorted(t for t, ty in topics.items() if ty == LASERSCAN)
        want = self.params.scan_topic
        if want:
            for t in scans:
                if _same_topic(t, want):
                    return t
            for t, ty in topics.items():
                if _same_topic(t, want):
                    raise InputError(f"{self.path}: topic {t} is {ty or 'of unknown type'}, not "
                                     f"sensor_msgs/msg/LaserScan")
            raise InputError(f"{self.path}: no LaserScan topic {want}; LaserScan topics there: "
                             f"{', '.join(scans) or 'none'}; topics there: {_topic_list(topics)}")
        if len(scans) == 1:
            return scans[0]
        if not scans:
            ours = "foxglove.LaserScan" in topics.values() and self.path.is_dir()
            raise InputError(f"{self.path}: no LaserScan topic (sensor_msgs/msg/LaserScan); topics there: "
                             f"{_topic_list(topics)}" + ("; it holds a simulated log, which is read as a file: "
                                                         "give its .mcap file, not the folder" if ours else ""))
        raise InputError(f"{self.path}: several LaserScan topics ({', '.join(scans)}): choose one with --scan-topic")

    def _check_pose_topic(self, topics: dict[str, str], final: bool) -> None:
        for t, ty in topics.items():
            if _same_topic(t, self.spec.topic):
                if ty not in POSE_TYPES:
                    raise InputError(f"{self.path}: pose topic {t} is {ty or 'of unknown type'}, expected "
                                     f"nav_msgs/msg/Odometry or geometry_msgs/msg/PoseWithCovarianceStamped")
                self.pose_topic_type = ty
                return
        if final:
            raise InputError(f"{self.path}: no pose topic {self.spec.topic}; topics there: {_topic_list(topics)}")

    def role(self, topic: str, msgtype: str) -> int:
        """SCAN, TF, TF_STATIC, POSE or 0 (ignored) for a channel; called once per channel."""
        self.seen.setdefault(topic, msgtype)
        p = self.params
        if msgtype == LASERSCAN:
            if self.scan_topic:
                return SCAN if topic == self.scan_topic else 0
            if p.scan_topic:
                if _same_topic(topic, p.scan_topic):
                    self.scan_topic = topic
                    return SCAN
                return 0
            self._pick_scan_topic({t: ty for t, ty in self.seen.items()})  # raises when there are several
            self.scan_topic = topic
            return SCAN
        if msgtype in TF_TYPES:
            if _same_topic(topic, p.tf_topic):
                return TF
            if _same_topic(topic, p.tf_static_topic):
                return TF_STATIC
            return 0
        if self.spec.kind == "topic" and _same_topic(topic, self.spec.topic):
            self._check_pose_topic({topic: msgtype}, final=True)
            return POSE
        return 0

    # messages --------------------------------------------------------------------------------

    def scan(self, t_ns: int, frame: str, a0: float, inc: float, rmin: float, rmax: float,
             ranges: np.ndarray) -> None:
        geom = self.geom
        if geom is None:
            geom = self.geom = BeamGeometry(self.path, self.scan_topic)
            self.source.set_laser_frame(frame)
            self.sb.range_min = float(rmin) if math.isfinite(rmin) and rmin > 0 else 0.0
            self.sb.range_max = float(rmax) if math.isfinite(rmax) and rmax > 0 else float("nan")
        geom.check(len(ranges), a0, inc)
        self.sb.add_scan(t_ns, a0, inc, ranges)

    def transforms(self, items: list[tuple[int, str, str, float, float, float]], static: bool) -> None:
        self.source.add_transforms(items, static)

    def pose(self, t_ns: int, frame: str, child: str, pose: tuple[float, float, float]) -> None:
        self.source.add_topic_pose(t_ns, frame, child, pose)

    def poll(self) -> list[dict[str, Any]]:
        return self.sb.poll() if len(self.sb._t) >= self.params.batch_scans else []

    def finish(self) -> list[dict[str, Any]]:
        """The last batches, after the end-of-log checks (which raise)."""
        self.report.scan_topic = self.scan_topic
        if not self.scan_topic:
            self._pick_scan_topic(self.seen)  # raises: none there (or the named one missing)
        if self.spec.kind == "topic" and not self.pose_topic_type:
            self._check_pose_topic(self.seen, final=True)
        self.source.finish()
        if self.source.tree.conflicts:
            self.report.notes.append(f"{self.source.tree.conflicts} transforms ignored: they gave a frame a "
                                     f"second parent")
        return self.sb.poll(final=True)
