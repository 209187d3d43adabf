"""CARMEN logs: text lines, one message each, gzipped or not.

Laser lines read (``--scan-topic`` names the message type; default: the only laser type there):

``FLASER n r1 … rn x y theta odom_x odom_y odom_theta ipc_ts host logger_ts`` (and ``RLASER``, the
rear laser, same fields)
    n + 11 fields. The beams start at −90° with CARMEN's own increment for n readings
    (:func:`flaser_increment`, as ``readlog.c``'s ``carmen_laser_guess_angle_increment``: 1° for 180 or
    181, 0.5° for 360 or 361, 0.25° for 400 or 401, else π/(n − 1)). ``odom_*`` is the robot's raw
    odometry. ``x y theta`` is read as the robot's corrected pose by default (``--pose corrected``, what
    the README of the shared real logs says of them), the laser at ``PARAM robot_frontlaser_offset``
    (``robot_rearlaser_offset`` for RLASER, which faces backwards: +π) along the robot's x axis. CARMEN's
    own writer puts the laser's pose there (offset and +π applied), and its ``readlog.c``, GMapping and
    MRPT read it so: ``--pose laser`` takes it as it is. (With a zero offset, FLASER reads the same
    either way.)

``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r1 … rn m e1 … em
laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv forward_safety side_safety turn_axis
ipc_ts host logger_ts`` (and ``ROBOTLASER2``)
    n + m + 24 fields; beam i at ``start_angle + i · resolution``; the laser's pose is on the line.

The scan's time is ``ipc_ts`` (decimal seconds, converted exactly to ns). ``PARAM
robot_front_laser_max`` (``robot_rear_laser_max`` for RLASER) sets the range limit (else
``IngestParams.carmen_range_max``; ROBOTLASER lines carry their own): longer readings are no return.
A line with the wrong number of fields or a field that is not a number is skipped and counted (the
report names the first line numbers); a gzip stream that ends early or is damaged ends the log there
(warned).
"""

from __future__ import annotations

import math
import zlib
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..ingest import IngestParams, IngestReport, ScanBatcher
from . import BeamGeometry, open_text_log
from .tf import FAR_FUTURE, parse_pose_spec

LASER_TYPES = (b"FLASER", b"RLASER", b"ROBOTLASER1", b"ROBOTLASER2")
_MAX_NOTED = 3


def stamp_ns(tok: bytes) -> int:
    """Decimal seconds → integer ns without float rounding (``1071078718.462310`` stays exact)."""
    s = tok.decode("ascii")
    ip, dot, fp = s.partition(".")
    if ip.isdigit() and (not dot or fp.isdigit()):
        return int(ip) * 1_000_000_000 + int((fp + "000000000")[:9] or "0")
    v = float(s)
    if not math.isfinite(v):
        raise ValueError(f"timestamp {s!r}")
    return round(v * 1e9)


def flaser_increment(n: int) -> float:
    """The beam increment (rad) CARMEN's ``readlog.c`` gives an FLASER/RLASER line of ``n`` readings
    (``carmen_laser_guess_angle_increment``); the first beam is at −π/2."""
    if n in (180, 181):
        return math.pi / 180
    if n in (360, 361):
        return math.pi / 360
    if n in (400, 401):
        return math.pi / 720
    return math.pi / (n - 1) if n > 1 else math.pi


def ipc_stamp(tokens: list[bytes]) -> int:
    """A message line's ``ipc_timestamp`` in ns: every timed CARMEN line ends ``ipc_ts host logger_ts``,
    so it is the third token from the end (``FLASER``'s ``8 + n``, ``ROBOTLASER1``'s ``n + m + 21``)."""
    return stamp_ns(tokens[-3])


class _LinePoses:
    """``ScanBatcher.base`` for poses given on each scan's own line: a queue in scan order (exact,
    even for two scans with the same stamp)."""

    def __init__(self) -> None:
        self.q: deque[tuple[float, float, float]] = deque()

    def latest_ns(self) -> int:
        return FAR_FUTURE

    def interpolate(self, t_ns: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
        k = len(t_ns)
        out = np.array([self.q.popleft() for _ in range(k)], dtype=np.float64).reshape(k, 3)
        return out, np.ones(k, dtype=bool)


def _compose(pose: tuple[float, float, float], mount: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    t = th + mount[2]
    return x + c * mount[0] - s * mount[1], y + s * mount[0] + c * mount[1], (t + math.pi) % (2 * math.pi) - math.pi


def read_carmen(path: str | Path, params: IngestParams, report: IngestReport) -> Iterator[dict[str, Any]]:
    """Stream scan-table batches from a CARMEN log (see the module doc)."""
    p = Path(path)
    report.format = "carmen"
    spec = parse_pose_spec(params.pose)
    if spec.kind == "auto" or (spec.kind == "topic" and spec.topic.lower() == "corrected"):
        use, static = "corrected", None
    elif spec.kind == "topic" and spec.topic.lower() in ("odom", "laser"):
        use, static = spec.topic.lower(), None
    elif spec.kind == "static":
        use, static = "static", spec.pose
    else:
        raise InputError(f"{p}: --pose {params.pose!r} is not available for a CARMEN log (it has no tf tree or "
                         f"topics): use corrected, laser, odom or static:x,y,theta")
    report.pose_source = str(spec) if static is not None else use
    want = params.scan_topic.strip().upper().encode()
    if want and want not in LASER_TYPES:
        raise InputError(f"{p}: --scan-topic {params.scan_topic!r}: a CARMEN log's laser messages are "
                         f"{', '.join(t.decode() for t in LASER_TYPES)}")
    chosen = want
    sb = ScanBatcher(params, report)
    poses = _LinePoses()
    sb.base = poses
    sb.range_min, sb.range_max = 0.0, params.carmen_range_max
    offsets = {b"FLASER": 0.0, b"RLASER": 0.0}
    limits: dict[bytes, float] = {}      # PARAM robot_front_laser_max / robot_rear_laser_max
    counts: dict[bytes, int] = {}
    geom: BeamGeometry | None = None
    batch = params.batch_scans

    def skip(lineno: int, why: str) -> None:
        report.skipped_lines += 1
        if report.skipped_lines == 1:
            report.first_skipped_line = lineno
        if report.skipped_lines <= _MAX_NOTED:
            report.notes.append(f"line {lineno} skipped: {why}")

    try:
        fh = open_text_log(p)
    except OSError as err:
        raise InputError(f"{p}: cannot read ({err.strerror or err})") from err
    with fh:
        it = iter(fh)
        lineno = 0
        last = b""
        while True:
            try:
                raw = next(it)
            except StopIteration:
                break
            except (EOFError, OSError, zlib.error) as err:  # a gzip stream cut off or damaged
                report.truncated = True
                report.problem = f"the compressed data ends or breaks after line {lineno} ({err})"
                break
            lineno += 1
            last = raw
            parts = raw.split()
            if not parts or parts[0].startswith(b"#"):       # blank, or a comment
                continue
            w = parts[0]
            counts[w] = counts.get(w, 0) + 1
            if w == b"PARAM":
                if len(parts) >= 3:
                    name = parts[1]
                    try:
                        if name == b"robot_frontlaser_offset":
                            offsets[b"FLASER"] = float(parts[2])
                        elif name == b"robot_rearlaser_offset":
                            offsets[b"RLASER"] = float(parts[2])
                        elif name in (b"robot_front_laser_max", b"robot_rear_laser_max") and geom is None:
                            v = float(parts[2])
                            if math.isfinite(v) and v > 0:
                                limits[b"FLASER" if name == b"robot_front_laser_max" else b"RLASER"] = v
                    except ValueError:
                        skip(lineno, f"PARAM {name.decode('ascii', 'replace')} is not a number")
                continue
            if w not in LASER_TYPES:
                continue
            if not chosen:
                chosen = w
            elif w != chosen:
                if want:
                    continue
                raise InputError(f"{p}: several laser message types ({chosen.decode()}, {w.decode()} at line "
                                 f"{lineno}): choose one with --scan-topic")
            cut = not raw.endswith(b"\n")
            try:
                if w in (b"FLASER", b"RLASER"):
                    n = int(parts[1])
                    if len(parts) != n + 11 or n <= 0:
                        raise ValueError(f"{w.decode()} with {n} readings needs {n + 11} fields, has {len(parts)}")
                    ranges = np.array(parts[2:2 + n], dtype=np.float64)
                    vals = [float(v) for v in parts[2 + n:8 + n]]
                    t_ns = ipc_stamp(parts)
                    a0, inc = -math.pi / 2, flaser_increment(n)
                    if use == "laser":       # as it stands (its heading into [−π, π), as _compose's)
                        pose = (vals[0], vals[1], (vals[2] + math.pi) % (2 * math.pi) - math.pi)
                    else:
                        robot = tuple(vals[3:6]) if use == "odom" else tuple(vals[0:3])
                        mount = (offsets[w], 0.0, math.pi if w == b"RLASER" else 0.0)
                        pose = _compose(robot, mount)  # type: ignore[arg-type]
                else:
                    n = int(parts[8])
                    if n <= 0 or len(parts) < n + 24:
                        raise ValueError(f"{w.decode()} with {n} readings needs at least {n + 24} fields, "
                                         f"has {len(parts)}")
                    m = int(parts[9 + n])
                    if len(parts) != n + m + 24 or m < 0:
                        raise ValueError(f"{w.decode()} with {n} readings and {m} remissions needs {n + m + 24} "
                                         f"fields, has {len(parts)}")
                    a0, _fov, inc, rmax = (float(v) for v in parts[2:6])
                    ranges = np.array(parts[9:9 + n], dtype=np.float64)
                    o = 10 + n + m
                    if use == "odom":
                        raise InputError(f"{p}: --pose odom: {w.decode()} lines carry no raw odometry (line "
                                         f"{lineno}); use corrected (the laser's pose on the line) or static")
                    pose = tuple(float(v) for v in parts[o:o + 3])  # type: ignore[assignment]
                    t_ns = ipc_stamp(parts)
                    if geom is None and math.isfinite(rmax) and rmax > 0:
                        sb.range_max = rmax
                if static is not None:
                    pose = static
                if not all(math.isfinite(v) for v in pose):
                    raise ValueError("the pose is not finite")
            except (ValueError, IndexError, UnicodeDecodeError) as err:
                if cut:  # the last line of a file cut off mid-line: not a message read
                    counts[w] -= 1
                    report.truncated = True
                    report.problem = f"line {lineno} is cut off"
                    break
                skip(lineno, str(err))
                continue
            if geom is None:
                geom = BeamGeometry(p, chosen.decode())
                if chosen in limits:
                    sb.range_max = limits[chosen]
            geom.check(len(ranges), a0, inc)
            before = len(sb._t)
            sb.add_scan(t_ns, a0, inc, ranges)
            if len(sb._t) > before:
                poses.q.append(pose)  # type: ignore[arg-type]
                if len(sb._t) >= batch:
                    yield from sb.poll()
    if lineno and not report.truncated and not last.endswith(b"\n"):
        # a CARMEN logger ends every line: a last line without its end (of a message type passed over,
        # or one that still parsed) may be where the log was cut off
        report.notes.append(f"line {lineno}, the last, has no line end: the log may have been cut off there")
    report.messages_read = sum(counts.values())
    report.scan_topic = chosen.decode()
    if not counts.get(chosen or b"FLASER"):
        there = ", ".join(f"{k.decode('ascii', 'replace')} ({v})" for k, v in sorted(counts.items())) or "nothing"
        what = chosen.decode() if chosen else "laser (FLASER, RLASER, ROBOTLASER1, ROBOTLASER2)"
        raise InputError(f"{p}: no {what} lines; message types there: {there}")
    yield from sb.poll(final=True)
