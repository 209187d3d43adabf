"""Motor commands of a ROS 1 bag or a ROS 2 log (MCAP or SQLite): what `opal learn-actions` needs besides the scans.

A babbling robot under ROS is driven by velocity commands, ``geometry_msgs/Twist`` (or
``TwistStamped``) on a topic such as ``/cmd_vel``; the learner reads ``linear.x`` as v (m/s) and
``angular.z`` as ω (rad/s), the thesis's two motor components (§6.5). Rules (ours):

* the topic is ``command_topic``, or the only Twist/TwistStamped topic of the log, or ``/cmd_vel``
  among several (otherwise an error listing them);
* a command holds from its time until the next one (as a robot's base controller applies it);
* a ``TwistStamped`` is timed by its header stamp (its log time when the stamp is zero). A ``Twist``
  has no stamp, so it is timed by its log time moved onto the scans' clock: the scan table times
  scans by their header stamps, and the median of (log time − stamp) over the log's first 1000
  LaserScan messages is subtracted (0 when the scans' stamps are zero). A bag recorded live has that offset
  near the transport latency; one replayed with simulated time, or recorded with a skewed clock,
  has it large, and it must be removed for each step's change to be paired with its command;
* the base→laser mount is read from ``/tf_static``: the chain of static transforms from
  ``base_link`` (or ``base_footprint``) to the scans' frame; an edge of that chain missing there is
  taken from its first message among the first 500 on ``/tf`` (ROS 1's ``static_transform_publisher``
  and older robots publish fixed joints there, over and over). Such an edge that moves among those
  messages by more than :data:`FIXED_TOLERANCE` is not a fixed joint (a laser on a pan unit, a
  mislabelled frame): it is not used, with a warning naming it. None when the log has no such chain
  (the percepts then take the laser's pose as the robot's, and say so).

Everything is decoded by hand with ``struct`` (CDR for ROS 2, the ROS 1 serialisation for bags), as
:mod:`.ros2` and :mod:`.ros1` do for the scans; each message is a few dozen bytes.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from . import LASERSCAN, TF_TYPES, _same_topic, _topic_list, detect_format, normalize_msgtype, ros2_storage

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
COMMAND_TYPES = (TWIST, TWIST_STAMPED)
DEFAULT_COMMAND_TOPIC = "/cmd_vel"
BASE_FRAMES = ("base_link", "base_footprint")
TF_STATIC_TOPIC = "/tf_static"
TF_TOPIC = "/tf"


@dataclass
class RosCommands:
    """The velocity commands of a ROS log on the scans' clock: ``time_ns`` (n,) sorted, ``v`` (n,) m/s,
    ``omega`` (n,) rad/s; the ``topic`` and its ``msgtype``; ``clock_offset_ns`` subtracted from the
    log times of unstamped commands; ``mount`` base→laser (x, y, θ) from /tf_static or None."""

    time_ns: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    topic: str
    msgtype: str
    clock_offset_ns: int
    mount: tuple[float, float, float] | None


def _ros1_topics(path: Path) -> dict[str, str] | None:
    from .ros1 import bag_index

    with bag_index(path) as (reader, _why):     # no readable index (a cut-off bag): unknown until walked
        return None if reader is None else {c.topic: normalize_msgtype(c.msgtype) for c in reader.connections}


def log_topics(path: str | Path) -> tuple[str, dict[str, str] | None]:
    """``(format, topic → message type)`` of a ROS log, from its summary or index (cheap); the topics are
    None when the file has neither (cut off) and only a walk would tell."""
    p = Path(path)
    fmt = detect_format(p)
    if fmt == "ros2":
        from .ros2 import declared_topics

        return fmt, declared_topics(p)
    if fmt == "ros1":
        return fmt, _ros1_topics(p)
    return fmt, None


def command_topics(topics: dict[str, str]) -> list[str]:
    """The topics of velocity-command type (Twist, TwistStamped), sorted."""
    return sorted(t for t, ty in topics.items() if ty in COMMAND_TYPES)


def pick_command_topic(path: Path, topics: dict[str, str], want: str = "") -> str:
    """The command topic of a log whose ``topics`` are known (see the module docstring); InputError
    naming the file and what is there otherwise."""
    cmds = command_topics(topics)
    if want:
        for t, ty in topics.items():
            if _same_topic(t, want):
                if ty not in COMMAND_TYPES:
                    raise InputError(f"{path}: command topic {t} is {ty or 'of unknown type'}, not "
                                     f"geometry_msgs/msg/Twist or TwistStamped")
                return t
        raise InputError(f"{path}: no command topic {want}; velocity-command topics there: "
                         f"{', '.join(cmds) or 'none'}")
    if len(cmds) == 1:
        return cmds[0]
    for t in cmds:
        if _same_topic(t, DEFAULT_COMMAND_TOPIC):
            return t
    if not cmds:
        raise InputError(f"{path}: no velocity-command topic (geometry_msgs/msg/Twist or TwistStamped): not a "
                         f"babbling log (learning actions needs the motor commands); topics there: "
                         f"{_topic_list(topics)}")
    raise InputError(f"{path}: several velocity-command topics ({', '.join(cmds)}): choose one with "
                     f"--command-topic")


# --- the messages -------------------------------------------------------------------------------

def _ros2_messages(path: Path, wanted: set[str] | None) -> Iterator[tuple[str, str, int, bytes, str]]:
    """``(topic, message type, log time ns, bytes, message definition)`` of the ``wanted`` topics
    (None: every one)."""
    from ..mcap_io import schema_name
    from .ros2 import open_ros2_file

    files, compression = ros2_storage(path)
    for f in files:
        with open_ros2_file(f, compression) as reader:
            info = reader.info
            for ch, log_t, data in reader.messages(wanted):
                yield ch.topic, normalize_msgtype(schema_name(info.schemas, ch)), log_t, bytes(data), ""


def _ros1_messages(path: Path, wanted: set[str] | None) -> Iterator[tuple[str, str, int, bytes, str]]:
    """As :func:`_ros2_messages`, for a ROS 1 bag (its index, or a walk of its records without one)."""
    from ..ingest import IngestReport
    from .ros1 import BagWalk, _rosbags_messages, bag_index

    with bag_index(path) as (reader, _why):
        if reader is not None:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            for c, t, raw in _rosbags_messages(reader, conns, IngestReport()):
                yield c.topic, normalize_msgtype(c.msgtype), t, bytes(raw), c.msgdef.data
            return
    for c, t, raw in BagWalk(path):         # no readable index: walk the records (every complete message)
        if wanted is None or c.topic in wanted:
            yield c.topic, normalize_msgtype(c.msgtype), t, bytes(raw), c.msgdef


def twist_cdr(b: bytes, stamped: bool) -> tuple[int, float, float]:
    """``(stamp ns or 0, linear.x, angular.z)`` of a CDR Twist / TwistStamped (ROS 2)."""
    from .ros2 import _Cdr

    c = _Cdr(b)
    t = 0
    if stamped:
        t = c.stamp()
        c.string()
    vals = c.doubles(6)
    return t, vals[0], vals[5]


_U32x3 = struct.Struct("<3I")
_U32 = struct.Struct("<I")
_SIX = struct.Struct("<6d")


def twist_ros1(b: bytes, stamped: bool) -> tuple[int, float, float]:
    """``(stamp ns or 0, linear.x, angular.z)`` of a ROS 1 Twist / TwistStamped (little-endian, no padding)."""
    o, t = 0, 0
    if stamped:
        _seq, sec, nsec = _U32x3.unpack_from(b, 0)
        (ln,) = _U32.unpack_from(b, 12)
        t, o = sec * 1_000_000_000 + nsec, 16 + ln
    vals = _SIX.unpack_from(b, o)
    return t, vals[0], vals[5]


def _scan_stamp(b: bytes, fmt: str) -> tuple[int, str]:
    if fmt == "ros2":
        from .ros2 import laserscan_cdr

        t, frame, *_ = laserscan_cdr(b)
    else:
        from .ros1 import laserscan_ros1

        t, frame, *_ = laserscan_ros1(b)
    return t, frame.decode("utf-8", "replace").strip().lstrip("/")


def _tf_edges(b: bytes, fmt: str, msgtype: str, msgdef: str, decoder: Any = None
              ) -> list[tuple[str, str, float, float, float]]:
    """``(parent, child, x, y, θ)`` of a TF message's transforms, frame names without a leading slash
    (``decoder``: the ROS 1 :class:`.ros1._Decoder` to reuse, its typestore made once)."""
    if fmt == "ros2":
        from .ros2 import tfmessage_cdr

        items = tfmessage_cdr(b)
    else:
        from .ros1 import _Decoder, tf_items

        try:
            items = tf_items((decoder or _Decoder()).decode(b, msgtype, msgdef))
        except ValueError:
            raise
        except Exception as err:  # noqa: BLE001 - rosbags' deserialisers on bad bytes
            raise ValueError(f"{type(err).__name__}: {err}") from err
    return [(p.strip().lstrip("/"), c.strip().lstrip("/"), x, y, th) for _, p, c, x, y, th in items]


_SCANS_FOR_CLOCK = 1000   # scans whose stamps give the clock offset and the laser frame
_TF_MESSAGES = 500    # /tf messages read for fixed joints: a publisher of them repeats within a second
FIXED_TOLERANCE = 1e-3
"""m and rad: how far an edge published on /tf may move among the first messages read and still be
taken as a fixed joint of the base→laser mount (float noise of a re-published transform is far below)."""


def static_mount(edges: dict[str, tuple[str, float, float, float]], laser_frame: str
                 ) -> tuple[float, float, float] | None:
    """The pose (x, y, θ) of ``laser_frame`` in the first of :data:`BASE_FRAMES` that the static
    ``edges`` (child → (parent, x, y, θ)) reach going up from it; None if none does."""
    from .tf import compose_poses, wrap

    pose = np.zeros((1, 3))
    frame, seen = laser_frame, set()
    while frame not in BASE_FRAMES:
        if frame in seen or frame not in edges:
            return None
        seen.add(frame)
        parent, *edge = edges[frame]
        pose = compose_poses(np.array([edge], dtype=np.float64), pose)   # in parent = parent→child ∘ in child
        frame = parent
    return float(pose[0, 0]), float(pose[0, 1]), float(wrap(pose[0, 2]))


#: ns by which a TwistStamped topic's recording lead over its stamps may differ from the scans' before
#: it is warned of: more is a clock of its own (ours: a recorder's queueing is tens of ms)
STAMP_SKEW_NS = 200_000_000


def read_ros_commands(path: str | Path, command_topic: str = "") -> RosCommands:
    """The velocity commands of a ROS 1 bag or ROS 2 log on the scans' clock, and the base→laser mount
    (see the module docstring). InputError naming the file for a log without commands or with
    malformed ones."""
    p = Path(path)
    fmt, topics = log_topics(p)
    if fmt not in ("ros1", "ros2"):
        raise InputError(f"{p}: not a ROS log")
    walk = _ros2_messages if fmt == "ros2" else _ros1_messages
    if topics is None:   # cut off: learn the types as the messages come
        topics = {t: ty for t, ty, *_ in walk(p, None)}
    topic = pick_command_topic(p, topics, command_topic)
    scan_topics = {t for t, ty in topics.items() if ty == LASERSCAN}
    static = {t for t, ty in topics.items() if ty in TF_TYPES and _same_topic(t, TF_STATIC_TOPIC)}
    dynamic = {t for t, ty in topics.items() if ty in TF_TYPES and _same_topic(t, TF_TOPIC)}
    ct, cv, cw, stamped_t = [], [], [], []
    offsets: list[int] = []
    frames: dict[str, int] = {}
    edges: dict[str, tuple[str, float, float, float]] = {}        # child → parent, pose: /tf_static
    first_tf: dict[str, tuple[str, float, float, float]] = {}     # the same from /tf, first seen
    moved: dict[str, float] = {}      # child → the farthest its /tf edge moved from its first value
    n_tf = n_scan = 0
    stamped = topics[topic] == TWIST_STAMPED
    decode = twist_cdr if fmt == "ros2" else twist_ros1
    if fmt == "ros1":
        from .ros1 import _Decoder

        tf_decoder: Any = _Decoder()
    else:
        tf_decoder = None
    for t, ty, log_t, raw, msgdef in walk(p, {topic} | scan_topics | static | dynamic):
        try:
            if t == topic:
                stamp, v, w = decode(raw, stamped)
                ct.append(log_t)
                stamped_t.append(stamp)
                cv.append(v)
                cw.append(w)
            elif t in scan_topics:
                n_scan += 1
                if n_scan > _SCANS_FOR_CLOCK:
                    continue
                stamp, frame = _scan_stamp(raw, fmt)
                if stamp:
                    offsets.append(log_t - stamp)
                frames[frame] = frames.get(frame, 0) + 1
            elif t in static:
                for parent, child, x, y, th in _tf_edges(raw, fmt, ty, msgdef, tf_decoder):
                    edges.setdefault(child, (parent, x, y, th))
            elif n_tf < _TF_MESSAGES:
                n_tf += 1
                for parent, child, x, y, th in _tf_edges(raw, fmt, ty, msgdef, tf_decoder):
                    par, x0, y0, th0 = first_tf.setdefault(child, (parent, x, y, th))
                    if parent == par:
                        d = max(abs(x - x0), abs(y - y0), abs(math.remainder(th - th0, 2 * math.pi)))
                        moved[child] = max(moved.get(child, 0.0), d)
        except (ValueError, IndexError, struct.error, UnicodeDecodeError) as err:
            raise InputError(f"{p}: malformed {t} message at log time {log_t} ns ({err})") from err
    if not ct:
        raise InputError(f"{p}: no messages on the command topic {topic}: not a babbling log (learning actions "
                         "needs the motor commands)")
    offset = int(np.median(offsets)) if offsets else 0
    tn = np.asarray(stamped_t, dtype=np.int64)
    times = np.where(tn > 0, tn, np.asarray(ct, dtype=np.int64) - offset)
    if (tn > 0).any():          # (scans without stamps are on the log's clock: offset 0)
        # stamps are trusted; but a clock of the robot's that differs from the laser's pairs commands
        # with the wrong scans, which the recorder's log times show (they lead both by the same)
        lead = int(np.median(np.asarray(ct, dtype=np.int64)[tn > 0] - tn[tn > 0]))
        if abs(lead - offset) > STAMP_SKEW_NS:
            import warnings

            warnings.warn(f"{p}: the stamps on {topic} are {(offset - lead) / 1e9:+.3g} s off the scans' clock "
                          f"(the commands' log times lead their stamps by {lead / 1e9:.3g} s, the scans' by "
                          f"{offset / 1e9:.3g} s); the stamps are used as they are, so each command goes with "
                          "the scans of its stamp", stacklevel=2)
    v, w = np.asarray(cv, dtype=np.float64), np.asarray(cw, dtype=np.float64)
    bad = ~(np.isfinite(v) & np.isfinite(w))
    if bad.all():
        raise InputError(f"{p}: every command on {topic} is NaN or infinite")
    keep = ~bad
    order = np.argsort(times[keep], kind="stable")
    laser = max(frames, key=frames.__getitem__) if frames else ""
    return RosCommands(times[keep][order], v[keep][order], w[keep][order], topic, topics[topic], offset,
                       _mount(p, laser, edges, first_tf, moved) if laser else None)


def _mount(path: Path, laser: str, static: dict[str, tuple[str, float, float, float]],
           first_tf: dict[str, tuple[str, float, float, float]], moved: dict[str, float]
           ) -> tuple[float, float, float] | None:
    """:func:`static_mount` over the /tf_static edges and those /tf edges that stayed put (warning of
    any on the laser's chain to the base that moved: that chain then ends there)."""
    import warnings

    edges = {**first_tf, **static}
    fixed = {c: e for c, e in edges.items() if c in static or moved.get(c, 0.0) <= FIXED_TOLERANCE}
    mount = static_mount(fixed, laser)
    if mount is None and static_mount(edges, laser) is not None:     # the chain is there, but moves
        frame, bad = laser, []
        while frame not in BASE_FRAMES:
            parent = edges[frame][0]
            if frame not in fixed:
                bad.append(f"{parent}→{frame} moved {moved[frame]:.3g} over the first {_TF_MESSAGES} /tf messages")
            frame = parent
        warnings.warn(f"{path}: the base→laser mount is not fixed on /tf ({'; '.join(bad)}); the percepts take the "
                      "laser's pose as the robot's", stacklevel=3)
    return mount

