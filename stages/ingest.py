"""The scan table: one row per laser scan, whatever the log format.

Every later stage reads this table. Columns (:data:`SCAN_SCHEMA`):

=====================  ===================  ======================================================
column                 type                 meaning
=====================  ===================  ======================================================
``time_ns``            int64                the scan's time stamp (ns)
``pose_x``, ``pose_y``  float64             the laser's position in the map (m), from the pose
``pose_theta``         float64              source at the scan's time, interpolated; heading (rad)
``angle_min``          float64              angle of beam 0 in the laser frame (rad)
``angle_increment``    float64              angle between beams (rad)
``range_max``          float64              the sensor's maximum range (m)
``ranges``             list<float32>        ranges (m); +inf = no return, NaN = no reading (a bad
                                            reading, with ``bad_reading = "no_reading"``)
``true_pose_x/y/theta`` float64 (nullable)  the laser's true pose, simulated logs only
``beam_labels``        list<int32> (null.)  entity hit by each beam (0 static, −1 none), simulated
=====================  ===================  ======================================================

The shell :func:`ingest` streams a log into the table in batches (memory does not grow with the
log's length) and writes it atomically. Parameters and the source file's identity (path, size,
SHA-256 of its first MiB, and for simulated logs the scenario and seed) go into the metadata.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field as dc_field
import struct
import warnings
from struct import error as struct_error
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from . import mcap_io, pb_columnar
from .artifacts import TableWriter, check_destination, check_distinct, read_table
from .errors import InputError, OutputError, ParameterError
from .params import field, to_dict, validate

SCAN_SCHEMA = pa.schema([
    pa.field("time_ns", pa.int64(), nullable=False),
    pa.field("pose_x", pa.float64(), nullable=False),
    pa.field("pose_y", pa.float64(), nullable=False),
    pa.field("pose_theta", pa.float64(), nullable=False),
    pa.field("angle_min", pa.float64(), nullable=False),
    pa.field("angle_increment", pa.float64(), nullable=False),
    pa.field("range_max", pa.float64(), nullable=False),
    pa.field("ranges", pa.list_(pa.float32()), nullable=False),
    pa.field("true_pose_x", pa.float64()),
    pa.field("true_pose_y", pa.float64()),
    pa.field("true_pose_theta", pa.float64()),
    pa.field("beam_labels", pa.list_(pa.int32())),
])


BAD_READINGS = ("no_return", "no_reading")
"""The choices of :attr:`IngestParams.bad_reading`."""

REFINE_POSES = ("none", "map")
"""The choices of :attr:`IngestParams.refine_poses`."""
REFINE_CHUNK = 512
"""Scans refined at once (:func:`_write_refined`): their readings and the work arrays stay ~20 MB."""


@dataclass(frozen=True)
class IngestParams:
    """How a log becomes a scan table.

    Logs: our simulator's MCAP (foxglove.LaserScan), ROS 2 MCAP (a ``.mcap`` file or a rosbag2
    folder), ROS 1 bags and CARMEN logs (see :mod:`stages.readers`).
    """

    scan_topic: str = field("", doc="topic of the laser scans: a ROS LaserScan topic, or for CARMEN logs the "
                                    "message type (FLASER, RLASER, ROBOTLASER1, ROBOTLASER2); '' = the only "
                                    "one in the log (simulator logs: /scan)")
    pose: str = field("", doc="where the laser's pose comes from (ROS logs): 'tf:FRAME' = the tf tree with FRAME "
                              "as the fixed frame ('tf' alone: the root of the laser frame's tree), a topic of "
                              "nav_msgs/Odometry or geometry_msgs/PoseWithCovarianceStamped, or "
                              "'static:x,y,theta' (m, m, rad) for a fixed laser; CARMEN logs: 'corrected' (the "
                              "pose on the laser line, as the robot's), 'laser' (the same, as the laser's: "
                              "CARMEN's own reading), 'odom' (the raw odometry on the line) or static; '' = tf "
                              "if the log has a tf tree with a path to the laser frame, else static:0,0,0 with a "
                              "warning (CARMEN: corrected)")
    tf_topic: str = field("/tf", doc="topic of the transforms (map → base_link → laser)")
    tf_static_topic: str = field("/tf_static", doc="topic of the static transforms (ROS logs)")
    map_frame: str = field("map", doc="the fixed frame poses are expressed in (simulator logs)")
    base_frame: str = field("base_link", doc="the robot's frame: the frame a PoseWithCovarianceStamped "
                                             "(e.g. /amcl_pose) gives the pose of")
    laser_frame: str = field("laser", doc="frame of the laser (LaserScan.frame_id overrides it)")
    pose_tolerance: float = field(0.2, unit="s", lo=0.0, hi=60.0,
                                  doc="a scan whose time is farther than this from every pose sample "
                                      "is dropped and counted (no extrapolation)")
    carmen_range_max: float = field(80.0, unit="m", lo=0.1, hi=1000.0,
                                    doc="CARMEN logs: longer readings are no return (SICK scanners report "
                                        "81.91 m for no echo); PARAM robot_front_laser_max overrides it")
    bad_reading: str = field("no_return", doc="a reading that is NaN, negative or below the laser's range_min "
                                             "(a laser's error codes: a Hokuyo writes 1-20 mm codes, most for no "
                                             "echo): 'no_return' (+inf, the beam clears the cells it crosses, as "
                                             "a reading beyond range_max does; gmapping reads them as range_max) "
                                             "or 'no_reading' (NaN, it clears nothing; costmap_2d drops them)")
    batch_scans: int = field(4096, unit="scans", lo=1, hi=1_000_000,
                             doc="scans per Parquet row group (bounds the memory of a streaming ingest)")
    refine_poses: str = field("none", doc="'map': correct each scan's pose against a map of the log's own "
                                          "scans (:mod:`stages.localise`; ours: the SLAM pose's translation "
                                          "is off by a few cm, §5.5.1); 'none': the source's pose as it is. "
                                          "A static pose is never refined")
    refine_trans_sigma: float = field(0.04, unit="m", lo=1e-4, hi=10.0,
                                      doc="refine_poses: σ per axis of the source's translation error (the "
                                          "prior; SPEC §0: 0.03–0.05 m)")
    refine_heading_sigma: float = field(0.5, unit="deg", lo=1e-3, hi=45.0,
                                        doc="refine_poses: σ of the source's heading error (the prior)")
    refine_gate: float = field(0.12, unit="m", lo=0.005, hi=5.0,
                               doc="refine_poses: a reading is matched to the map's surface within this")

    def __post_init__(self) -> None:
        validate(self)
        if self.bad_reading not in BAD_READINGS:
            raise ParameterError(f"IngestParams.bad_reading = {self.bad_reading!r}; valid: {', '.join(BAD_READINGS)}")
        if self.refine_poses not in REFINE_POSES:
            raise ParameterError(f"IngestParams.refine_poses = {self.refine_poses!r}; valid: "
                                 f"{', '.join(REFINE_POSES)}")
        from .readers.tf import parse_pose_spec

        parse_pose_spec(self.pose)  # a ParameterError for a malformed spec


@dataclass
class IngestReport:
    """Counts and warnings of one ingest, printed by the CLI and kept in the table's metadata."""

    scans: int = 0
    dropped_no_pose: int = 0
    dropped_time_backwards: int = 0
    invalid_ranges: int = 0
    below_range_min: int = 0  # readings in [0, range_min) (a laser's error codes), as IngestParams.bad_reading says
    readings: int = 0  # readings in the scans kept
    bad_reading: str = "no_return"  # what the bad readings became (IngestParams.bad_reading)
    truncated: bool = False
    messages_read: int = 0
    problem: str = ""
    skipped_lines: int = 0  # CARMEN lines with the wrong number of fields or unparsable numbers
    first_skipped_line: int = 0
    format: str = ""  # sim_mcap, ros2, ros1, carmen
    scan_topic: str = ""  # the scan topic (CARMEN: message type) actually read
    pose_source: str = ""  # the pose spec actually used (tf:FRAME, a topic, static:x,y,theta, ...)
    refined: dict[str, Any] = dc_field(default_factory=dict)  # refine_poses: what the refinement did
    notes: list[str] = dc_field(default_factory=list)  # further warnings, one line each
    source: dict[str, Any] = dc_field(default_factory=dict)

    def warnings(self, path: str) -> list[str]:
        out = []
        if self.truncated:
            out.append(f"{path}: log is cut off or damaged ({self.problem}); recovered {self.messages_read} complete "
                       f"messages, {self.scans} scans")
        bad = self.invalid_ranges + self.below_range_min
        if bad:
            kinds = "; ".join(f"{n:,} {w}" for n, w in ((self.below_range_min, "below range_min"),
                                                       (self.invalid_ranges, "NaN or negative")) if n)
            share = f"{100 * bad / self.readings:.1f} % of {self.readings:,}; " if self.readings else ""
            out.append(f"{path}: {bad:,} bad readings ({share}{kinds}): " + (
                "read as no reading (NaN), none clears its beam" if self.bad_reading == "no_reading" else
                "read as no return, each clearing its beam (with --bad-reading no_reading, for opal run [ingest] "
                "bad_reading, none does)"))
        if self.dropped_time_backwards:
            out.append(f"{path}: {self.dropped_time_backwards} scans dropped because their time went backwards")
        if self.dropped_no_pose:
            out.append(f"{path}: {self.dropped_no_pose} scans dropped: no pose within the tolerance")
        if self.skipped_lines:
            out.append(f"{path}: {self.skipped_lines} malformed lines skipped (the first at line "
                       f"{self.first_skipped_line})")
        out.extend(f"{path}: {n}" for n in self.notes)
        return out


# ---------------------------------------------------------------------------------------------
# poses


def _yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


class PoseTrack:
    """Time series of a planar pose with linear interpolation (headings unwrapped)."""

    def __init__(self) -> None:
        self.t: list[int] = []
        self.p: list[tuple[float, float, float]] = []

    def add(self, t_ns: int, pose: tuple[float, float, float]) -> None:
        if self.t and t_ns < self.t[-1]:
            return  # out-of-order pose samples are ignored
        self.t.append(t_ns)
        self.p.append(pose)

    def extend(self, t_ns: np.ndarray, poses: np.ndarray) -> None:
        """Append samples (times ascending within the call); out-of-order ones are dropped."""
        last = self.t[-1] if self.t else None
        t_list = np.asarray(t_ns, dtype=np.int64).tolist()
        p_list = [tuple(r) for r in np.asarray(poses, dtype=np.float64).tolist()]
        for t, p in zip(t_list, p_list):
            if last is not None and t < last:
                continue
            self.t.append(t)
            self.p.append(p)  # type: ignore[arg-type]
            last = t

    def __len__(self) -> int:
        return len(self.t)

    def latest_ns(self) -> int | None:
        """Time of the latest sample (None when empty): scans up to it can be resolved."""
        return self.t[-1] if self.t else None

    def interpolate(self, t_ns: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Poses (K, 3) at ``t_ns`` (K,) and a mask of which could be resolved within ``tol_ns``."""
        t_q = np.asarray(t_ns, dtype=np.int64)
        out = np.full((len(t_q), 3), np.nan)
        if not self.t:
            return out, np.zeros(len(t_q), bool)
        T = np.asarray(self.t, dtype=np.int64)
        P = np.asarray(self.p, dtype=np.float64)
        th = np.unwrap(P[:, 2])
        i = np.searchsorted(T, t_q, side="left")
        lo = np.clip(i - 1, 0, len(T) - 1)
        hi = np.clip(i, 0, len(T) - 1)
        # at a stamp held twice (a transform re-sent with a correction) the later sample serves, as it
        # does past it; approaching it from before, the pose runs to the first
        j = np.clip(np.searchsorted(T, t_q, side="right") - 1, 0, len(T) - 1)
        exact = T[j] == t_q
        lo = np.where(exact, j, lo)
        hi = np.where(exact, j, hi)
        d_lo = np.abs(t_q - T[lo])
        d_hi = np.abs(T[hi] - t_q)
        inside = (T[lo] <= t_q) & (t_q <= T[hi]) & (hi != lo)
        span = np.maximum(T[hi] - T[lo], 1).astype(np.float64)
        a = np.where(inside, (t_q - T[lo]) / span, 0.0)
        # inside a gap wider than twice the tolerance there is no trustworthy pose
        ok = np.where(inside, (T[hi] - T[lo]) <= 2 * tol_ns + 1, np.minimum(d_lo, d_hi) <= tol_ns) | exact
        near = np.where(d_lo <= d_hi, lo, hi)
        xy = np.where(inside[:, None], P[lo, :2] * (1 - a)[:, None] + P[hi, :2] * a[:, None], P[near, :2])
        tt = np.where(inside, th[lo] * (1 - a) + th[hi] * a, th[near])
        out[:, :2] = xy
        out[:, 2] = (tt + np.pi) % (2 * np.pi) - np.pi
        return out, ok


def _compose(base: np.ndarray, mount: tuple[float, float, float]) -> np.ndarray:
    """Laser poses (K, 3) from base poses (K, 3) and the base→laser mount."""
    c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
    out = np.empty_like(base)
    out[:, 0] = base[:, 0] + c * mount[0] - s * mount[1]
    out[:, 1] = base[:, 1] + s * mount[0] + c * mount[1]
    out[:, 2] = (base[:, 2] + mount[2] + np.pi) % (2 * np.pi) - np.pi
    return out


# ---------------------------------------------------------------------------------------------
# reading our simulator's MCAP (foxglove schemas)


@dataclass
class _RawScan:
    t_ns: int
    angle_min: float
    angle_inc: float
    ranges: np.ndarray


def _decode_beam_labels(data: memoryview) -> tuple[int, np.ndarray]:
    """opal.BeamLabels: ``0x09`` + fixed64 time, ``0x12`` + varint length + sfixed32 array
    (the layout :func:`simulator.record.encode_beam_labels` writes); other layouts walk the fields."""
    if len(data) > 10 and data[0] == 0x09 and data[9] == 0x12:
        (t,) = _U64.unpack_from(data, 1)
        ln, off = pb_columnar.varint(data, 10)
        return int(t), np.frombuffer(data[off:off + ln], dtype="<i4")
    f = mcap_io.pb_fields(data)
    t = f.get(1)
    return (int(np.frombuffer(t, "<u8")[0]) if t is not None else 0), mcap_io.pb_packed(f.get(2), "<i4")


_U64 = struct.Struct("<Q")


def source_identity(path: Path) -> dict[str, Any]:
    """What a table was made from: path, size and a SHA-256 of the file's first MiB."""
    with path.open("rb") as fh:
        head = fh.read(1 << 20)
    return {"path": str(path), "size": path.stat().st_size, "sha256_first_mib": hashlib.sha256(head).hexdigest()}


def list_column(arrays: list[np.ndarray], dtype: Any) -> pa.ListArray:
    """A list<dtype> Arrow column from per-row numpy arrays, built from one concatenation."""
    lengths = np.fromiter((len(a) for a in arrays), dtype=np.int32, count=len(arrays))
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    values = np.concatenate(arrays).astype(dtype, copy=False) if arrays else np.zeros(0, dtype)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values))


class ScanBatcher:
    """Collects raw scans, resolves their poses and emits scan-table column batches.

    Shared by every log reader: a reader calls :meth:`add_scan` and feeds poses into
    :attr:`base` (a :class:`PoseTrack`, or any object with its ``latest_ns()`` and
    ``interpolate()``, such as the tf-tree pose source of :mod:`stages.readers.tf`); scans wait
    until a later base pose exists (so they can be interpolated, never extrapolated), then go out
    in batches of ``params.batch_scans``. Range clean-up (above range_max → no return; NaN,
    negative and below range_min → as ``params.bad_reading`` says, and counted) is vectorised over the batch.
    """

    def __init__(self, params: IngestParams, report: IngestReport) -> None:
        self.params, self.report = params, report
        self.tol_ns = int(params.pose_tolerance * 1e9)
        self.base = PoseTrack()
        self.truth = PoseTrack()
        self.mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.has_truth = False
        self.labels: dict[int, np.ndarray] = {}
        self.labels_latest: int | None = None  # time of the latest beam labels read (simulated logs)
        self.range_min, self.range_max = 0.0, float("nan")
        self._t: list[int] = []
        self._a0: list[float] = []
        self._inc: list[float] = []
        self._r: list[np.ndarray] = []
        self._last_t = -1
        self._ready = 0  # scans [0, _ready) have a later base pose

    def add_scan(self, t_ns: int, angle_min: float, angle_increment: float, ranges: np.ndarray) -> None:
        if t_ns < self._last_t:
            self.report.dropped_time_backwards += 1
            return
        self._last_t = t_ns
        self._t.append(t_ns)
        self._a0.append(angle_min)
        self._inc.append(angle_increment)
        self._r.append(ranges)

    def poll(self, final: bool = False) -> list[dict[str, Any]]:
        """Batches that are complete now (all remaining scans when ``final``)."""
        latest = self.base.latest_ns()
        # a simulated log writes a scan's beam labels (and may write its true pose) after the scan:
        # a scan waits for those too, or the last scan of a batch would go out without them
        if latest is not None and self.labels_latest is not None:
            latest = min(latest, self.labels_latest)
        if latest is not None and self.has_truth:
            truth = self.truth.latest_ns()
            latest = None if truth is None else min(latest, truth)
        if final:
            self._ready = len(self._t)
        elif latest is not None:
            while self._ready < len(self._t) and self._t[self._ready] <= latest:
                self._ready += 1
        out = []
        while self._ready >= self.params.batch_scans or (final and self._ready > 0):
            k = min(self._ready, self.params.batch_scans)
            out.append(self._emit(k))
        return out

    def _emit(self, k: int) -> dict[str, Any]:
        t = np.asarray(self._t[:k], dtype=np.int64)
        a0, inc, rr = self._a0[:k], self._inc[:k], self._r[:k]
        del self._t[:k], self._a0[:k], self._inc[:k], self._r[:k]
        self._ready -= k
        poses, ok = self.base.interpolate(t, self.tol_ns)
        ok &= np.isfinite(poses).all(axis=1)  # a corrupt (NaN) pose is no pose
        self.report.dropped_no_pose += int((~ok).sum())
        keep = np.flatnonzero(ok)
        lp = _compose(poses[keep], self.mount)
        kept = [rr[i] for i in keep]
        with np.errstate(invalid="ignore"):  # a signalling NaN in a damaged log is still NaN
            col = list_column(kept, np.float64)
        vals = col.values.to_numpy(zero_copy_only=False)
        bad = np.isnan(vals) | (vals < 0)
        n_bad = int(bad.sum())
        if n_bad:
            self.report.invalid_ranges += n_bad
        # the limits at either precision: a float32 range equal to range_min (a laser's ranges and limits
        # are float32 in ROS; ours reads a too-close hit as range_min) is float32(0.02) < 0.02 in float64,
        # and a float64 range (CARMEN's text) equal to range_max may lie above float32(range_max)
        lo = min(self.range_min, float(np.float32(self.range_min)))
        hi = max(self.range_max, float(np.float32(self.range_max)))
        with np.errstate(invalid="ignore"):
            below = ~bad & (vals < lo)
            beyond = vals > hi if np.isfinite(hi) else np.zeros(vals.shape, bool)
        self.report.below_range_min += int(below.sum())
        self.report.readings += int(vals.size)
        # beyond range_max: no return (+inf, the beam clears what it crosses); a bad reading (NaN,
        # negative, below range_min) the same, or with bad_reading = "no_reading" none at all (NaN: it
        # clears nothing)
        void = np.nan if self.params.bad_reading == "no_reading" else np.inf
        vals = np.where(bad | below, void, np.where(beyond, np.inf, vals)).astype(np.float32)
        ranges = pa.ListArray.from_arrays(col.offsets, pa.array(vals))
        cols: dict[str, Any] = {
            "time_ns": t[keep], "pose_x": lp[:, 0], "pose_y": lp[:, 1], "pose_theta": lp[:, 2],
            "angle_min": np.asarray(a0)[keep], "angle_increment": np.asarray(inc)[keep],
            "range_max": np.full(len(keep), self.range_max), "ranges": ranges,
        }
        if self.has_truth:
            tp, tok = self.truth.interpolate(t[keep], self.tol_ns)
            tl = _compose(tp, self.mount)
            tl[~tok] = np.nan
            cols["true_pose_x"], cols["true_pose_y"], cols["true_pose_theta"] = tl[:, 0], tl[:, 1], tl[:, 2]
            labs = [self.labels.pop(int(ti), None) for ti in t[keep]]
            if all(x is not None for x in labs):
                cols["beam_labels"] = list_column(labs, np.int32)  # type: ignore[arg-type]
            else:
                cols["beam_labels"] = pa.array([None if x is None else x.tolist() for x in labs],
                                               pa.list_(pa.int32()))
        else:
            nulls = pa.nulls(len(keep), pa.float64())
            cols["true_pose_x"] = cols["true_pose_y"] = cols["true_pose_theta"] = nulls
            cols["beam_labels"] = pa.nulls(len(keep), pa.list_(pa.int32()))
        for ti in t:
            self.labels.pop(int(ti), None)
        self.report.scans += len(keep)
        return cols


_TF_ITEMS = 4  # transforms per /tf message decoded column-wise; longer messages take the walk


def _tf_columns() -> tuple[dict[str, tuple[int, ...]], dict[str, tuple[int, ...]]]:
    # every absent leaf is 0, the quaternion's w too: proto3 leaves out a w of exactly 0 (a half turn
    # written as (0, 0, 1, 0)), and an absent rotation, (0, 0, 0, 0), still gives yaw 0 (the identity's)
    paths: dict[str, tuple[int, ...]] = {}
    strings: dict[str, tuple[int, ...]] = {}
    for i in range(_TF_ITEMS):
        paths.update({f"sec{i}": (1, i, 1, 0, 1), f"ns{i}": (1, i, 1, 0, 2), f"x{i}": (1, i, 4, 0, 1),
                      f"y{i}": (1, i, 4, 0, 2), f"qx{i}": (1, i, 5, 0, 1), f"qy{i}": (1, i, 5, 0, 2),
                      f"qz{i}": (1, i, 5, 0, 3), f"qw{i}": (1, i, 5, 0, 4)})
        strings.update({f"parent{i}": (1, i, 2), f"child{i}": (1, i, 3)})
    return paths, strings


_TF_PATHS, _TF_STRINGS = _tf_columns()


def _stamps(sec: np.ndarray, ns: np.ndarray) -> np.ndarray:
    """int64 nanosecond stamps from the float64 columns of a timestamp's seconds and nanoseconds."""
    return sec.astype(np.int64) * 1_000_000_000 + ns.astype(np.int64)


def _yaw_v(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def decode_frame_transforms(messages: list[bytes]
                            ) -> list[tuple[np.ndarray, str, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """foxglove.FrameTransforms messages → per (parent, child) pair, in message order:
    ``(order keys, parent, child, stamp ns, x, y, yaw)`` arrays. Column-wise for messages of up to
    four transforms (see :mod:`stages.pb_columnar`), a walk for longer ones."""
    cols = pb_columnar.decode_columns(messages, pb_columnar.FRAME_TRANSFORMS, _TF_PATHS,
                                      strings=_TF_STRINGS, count=1)
    n = len(messages)
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    msg = np.arange(n, dtype=np.int64)
    short = cols["#1"] <= _TF_ITEMS
    for i in range(_TF_ITEMS):
        has = short & (cols["#1"] > i)
        if not has.any():
            continue
        yaw = _yaw_v(cols[f"qx{i}"], cols[f"qy{i}"], cols[f"qz{i}"], cols[f"qw{i}"])
        t = _stamps(cols[f"sec{i}"], cols[f"ns{i}"])
        rows.append((msg[has] * 1024 + i, cols[f"parent{i}"][has], cols[f"child{i}"][has], t[has],
                     cols[f"x{i}"][has], cols[f"y{i}"][has], yaw[has]))
    for j in np.flatnonzero(~short):
        for i, (t_ns, parent, child, x, y, yaw_j) in enumerate(mcap_io.frame_transforms(messages[j])):
            rows.append((np.array([j * 1024 + i]), np.array([parent], object), np.array([child], object),
                         np.array([t_ns]), np.array([x]), np.array([y]), np.array([yaw_j])))
    if not rows:
        return []
    key, parent, child, t, x, y, yaw = (np.concatenate([r[k] for r in rows]) for k in range(7))
    order = np.argsort(key, kind="stable")
    key, parent, child, t, x, y, yaw = key[order], parent[order], child[order], t[order], x[order], y[order], yaw[order]
    out = []
    pairs = {(p_, c_) for p_, c_ in zip(parent.tolist(), child.tolist())}
    for p_, c_ in sorted(pairs):
        m = (parent == p_) & (child == c_)
        out.append((key[m], p_, c_, t[m], x[m], y[m], yaw[m]))
    return out


def read_sim_mcap(path: str | Path, params: IngestParams, report: IngestReport
                  ) -> Iterator[dict[str, Any]]:
    """Stream batches of scan-table columns from an MCAP written by our simulator (or any MCAP with
    foxglove.LaserScan on ``scan_topic`` and foxglove.FrameTransforms on ``tf_topic``).

    The scan's laser pose is map→base_link (interpolated at the scan's time) composed with
    base_link→laser (the latest seen). Messages are gathered per topic and decoded a batch at a
    time, column-wise (:mod:`stages.pb_columnar`): that is what makes ingest fast.
    """
    p = Path(path)
    reader = mcap_io.McapReader(p)
    sb = ScanBatcher(params, report)
    mount: tuple[float, float, float] | None = None
    children: set[str] = set()
    frames: set[str] = set()
    range_known = False
    raw: dict[str, list[bytes]] = {"scan": [], "tf": [], "truth": []}

    def consume() -> None:
        nonlocal mount
        if raw["tf"]:
            for _key, parent, child, t, x, y, yaw in decode_frame_transforms(raw["tf"]):
                frames.update((parent, child))
                if parent == params.map_frame and child == "base_link":
                    sb.base.extend(t, np.c_[x, y, yaw])
                elif parent == "base_link":
                    children.add(child)
                    if child == params.laser_frame:
                        mount = (float(x[-1]), float(y[-1]), float(yaw[-1]))
                        sb.mount = mount
        if raw["truth"]:
            sb.truth.extend(*decode_truth(raw["truth"]))
        if raw["scan"]:
            c = pb_columnar.decode_columns(raw["scan"], pb_columnar.LASER_SCAN, _SCAN_PATHS, arrays={"ranges": (6,)})
            t = _stamps(c["sec"], c["ns"])
            for k in range(len(t)):
                r = c["ranges"][k]
                n = len(r)
                sb.add_scan(int(t[k]), float(c["a0"][k]), (c["a1"][k] - c["a0"][k]) / (n - 1) if n > 1 else 0.0, r)
        for v in raw.values():
            v.clear()

    topics = {params.scan_topic, params.tf_topic, "/ground_truth/robot", "/ground_truth/beam_labels"}
    try:
        for ch, _log_t, data in reader.messages(topics):
            topic = ch.topic
            if topic == params.scan_topic:
                if not range_known:
                    sb.range_max = float(ch.metadata.get("range_max", "nan"))
                    sb.range_min = float(ch.metadata.get("range_min", "0"))
                    range_known = True
                raw["scan"].append(bytes(data))
                if len(raw["scan"]) >= params.batch_scans:
                    consume()
                    yield from sb.poll()
            elif topic == params.tf_topic:
                raw["tf"].append(bytes(data))
            elif topic == "/ground_truth/robot":
                sb.has_truth = True
                raw["truth"].append(bytes(data))
            elif topic == "/ground_truth/beam_labels":
                t_ns, lab = _decode_beam_labels(data)
                sb.labels[t_ns] = lab
                sb.labels_latest = t_ns if sb.labels_latest is None else max(sb.labels_latest, t_ns)
        consume()
    except (ValueError, IndexError, struct_error) as err:
        raise InputError(f"{p}: malformed message ({err})") from err
    report.truncated = reader.info.truncated
    report.problem = reader.info.problem
    report.messages_read = reader.info.messages
    topics_there = reader.info.topics()
    there = ", ".join(f"{k} ({v})" for k, v in sorted(topics_there.items())) or "none"
    if params.scan_topic not in topics_there:
        raise InputError(f"{p}: no {params.scan_topic} topic; topics there: {there}")
    if params.tf_topic not in topics_there:
        raise InputError(f"{p}: no {params.tf_topic} topic (no poses for the scans); topics there: {there}")
    if not sb.base.t:
        raise InputError(f"{p}: {params.tf_topic} has no {params.map_frame}→base_link transform; "
                         f"frames there: {', '.join(sorted(frames | children)) or 'none'}")
    if mount is None:
        raise InputError(f"{p}: {params.tf_topic} has no base_link→{params.laser_frame} transform; "
                         f"children of base_link: {', '.join(sorted(children)) or 'none'}")
    yield from sb.poll(final=True)
    md = reader.info.metadata.get("opal", {})
    report.source.update({k: md[k] for k in ("scenario", "seed", "opal_version") if k in md})


_TRUTH_PATHS = {"sec": (1, 0, 1), "ns": (1, 0, 2), "x": (3, 0, 1, 0, 1), "y": (3, 0, 1, 0, 2),
                "qx": (3, 0, 2, 0, 1), "qy": (3, 0, 2, 0, 2), "qz": (3, 0, 2, 0, 3), "qw": (3, 0, 2, 0, 4)}
_SCAN_PATHS = {"sec": (1, 0, 1), "ns": (1, 0, 2), "a0": (4,), "a1": (5,)}


def decode_truth(messages: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """foxglove.PoseInFrame messages (``/ground_truth/robot``) → ``(stamp ns, (n, 3) x, y, yaw)``,
    column-wise; absent leaves are 0 (see :func:`_tf_columns`)."""
    c = pb_columnar.decode_columns(messages, pb_columnar.POSE_IN_FRAME, _TRUTH_PATHS)
    t = _stamps(c["sec"], c["ns"])
    return t, np.c_[c["x"], c["y"], _yaw_v(c["qx"], c["qy"], c["qz"], c["qw"])]


def ingest(log: str | Path, out: str | Path, params: IngestParams | None = None, *,
           force: bool = False) -> IngestReport:
    """Read ``log`` (any format :func:`stages.readers.detect_format` knows) and write its scan table
    to ``out`` (atomically: nothing is written when reading fails). Returns the report; its
    warnings (a log cut off, scans dropped) are also issued as :mod:`warnings`, so every caller (the
    CLI, the stage cache, the sections) says them."""
    from .readers import _rosbag2_metadata, read_log, source_file

    params = params or IngestParams()
    p = Path(log)
    report = IngestReport(bad_reading=params.bad_reading)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    data_file = source_file(p)
    check_distinct([out], [p, data_file])
    if p.is_dir() and p.resolve() in Path(out).resolve().parents:
        # a table written into a rosbag2 folder changes the log (and a later run's key of it)
        raise OutputError(f"{out}: inside the log {p} itself; write the scan table elsewhere")
    check_destination(out, force)      # before reading: a folder, or a result kept without force
    report.source = source_identity(data_file) if data_file is not None else {}
    report.source["path"] = str(p)
    if p.is_dir() and (text := _rosbag2_metadata(p)) is not None and "rosbag2_bagfile_information" not in text:
        report.notes.append(f"{p / 'metadata.yaml'}: not a rosbag2 metadata file (no rosbag2_bagfile_information); "
                            "the folder's storage files are read without it")
    try:
        _write(p, out, params, report, read_log(p, params, report), force)
    except InputError as err:
        why = str(err) if str(p) in str(err) else f"{p}: {err}"   # every message names the file
        if report.truncated and "cut off" not in why:   # what is missing may lie beyond the cut
            why += f" (the log is cut off or damaged: {report.problem or 'it ends early'})"
        if why == str(err):
            raise
        raise InputError(why) from err
    for w in report.warnings(str(p)):
        warnings.warn(w, stacklevel=2)
    return report


def _write(p: Path, out: str | Path, params: IngestParams, report: IngestReport,
           batches: Iterator[dict[str, Any]], force: bool) -> None:
    first = next(batches, None)
    if first is None or len(first["time_ns"]) == 0:
        # consume the generator fully so its checks (missing topics) run
        for _ in batches:
            pass
        if report.scans == 0:
            raise InputError(f"{p}: no scan could be read" + (f" ({report.problem})" if report.problem else ""))
    used = to_dict(params)
    # the table records what was actually read: the scan topic and pose source chosen by default
    used["scan_topic"] = report.scan_topic or used["scan_topic"]
    used["pose"] = report.pose_source or used["pose"]
    everything = itertools.chain([first] if first is not None else [], batches)
    refine = params.refine_poses == "map" and not report.pose_source.startswith("static")
    if params.refine_poses == "map" and not refine:
        report.notes.append(f"refine_poses: the laser's pose is fixed ({report.pose_source}): nothing to refine, "
                            "the poses are the source's")
    with TableWriter(out, SCAN_SCHEMA, "scans", params=used, source=report.source, force=force) as w:
        if refine:
            _write_refined(Path(out), w, everything, params, report)
        else:
            for cols in everything:
                w.write(cols)
        # known only once the whole log was read (the source gains a simulated log's scenario and seed;
        # the id, from the file's size and hash, already covers them)
        w.add_metadata({"report": {k: v for k, v in report.__dict__.items() if k != "source"},
                        "source": report.source})


def refine_params(params: IngestParams) -> Any:
    """The :class:`stages.localise.RefineParams` that ``params``' ``refine_*`` fields give."""
    from .localise import RefineParams

    return RefineParams(trans_sigma=params.refine_trans_sigma, heading_sigma=params.refine_heading_sigma,
                        gate=params.refine_gate)


def _poses_of(cols: Any) -> np.ndarray:
    """A batch's laser poses (n × 3: x, y, θ)."""
    return np.column_stack([np.asarray(cols[c], dtype=np.float64) for c in ("pose_x", "pose_y", "pose_theta")])


def _points_of(cols: Any) -> tuple[np.ndarray, Any]:
    """A batch's poses (n × 3) and its usable readings (:func:`stages.localise.scan_points`)."""
    from .localise import scan_points

    poses = _poses_of(cols)
    rg = cols["ranges"]
    if isinstance(rg, pa.ChunkedArray):
        rg = rg.combine_chunks()
    offs = rg.offsets.to_numpy().astype(np.int64)
    vals = rg.values.to_numpy(zero_copy_only=False)[offs[0]:offs[-1]]
    pts = scan_points(poses[:, 0], poses[:, 1], poses[:, 2], np.asarray(cols["angle_min"]),
                      np.asarray(cols["angle_increment"]), np.asarray(cols["range_max"]), offs - offs[0], vals)
    return poses, pts


def _write_refined(out: Path, w: TableWriter, batches: Iterator[dict[str, Any]], params: IngestParams,
                   report: IngestReport) -> None:
    """Two passes over the log's scans (:mod:`stages.localise`): the batches go to a scratch table beside
    ``out`` while the map gathers their readings; then each batch is read back, its poses refined
    against the map's surface and written to ``w``. Memory holds one batch and the map."""
    import pyarrow.parquet as pq

    from .artifacts import scratch_beside
    from .localise import MapAccumulator, RefineResult, build_surface, refine_poses, to_map

    rp = refine_params(params)
    acc = MapAccumulator(rp.voxel)
    with scratch_beside(out) as tmp:
        with pq.ParquetWriter(tmp, SCAN_SCHEMA) as sw:
            for cols in batches:
                sw.write_batch(pa.RecordBatch.from_pydict(cols, schema=SCAN_SCHEMA))
                poses, (scan, lx, ly) = _points_of(cols)
                acc.add(*to_map(poses, scan, lx, ly))
        surface = build_surface(*acc.points(rp.min_count), rp)
        moved: list[np.ndarray] = []
        turned: list[np.ndarray] = []
        errors: list[tuple[np.ndarray, np.ndarray]] = []    # against the true pose (simulated logs)
        kept = 0
        for rb in pq.ParquetFile(tmp).iter_batches(batch_size=params.batch_scans):
            cols = {name: rb.column(name) for name in SCAN_SCHEMA.names}
            parts = []
            for k in range(0, rb.num_rows, REFINE_CHUNK):      # bounds the readings held at once
                poses, (scan, lx, ly) = _points_of({c: v.slice(k, REFINE_CHUNK) for c, v in cols.items()})
                parts.append(refine_poses(poses, scan, lx, ly, surface, rp))
            poses = _poses_of(cols)
            res = RefineResult(np.concatenate([r.poses for r in parts]), np.concatenate([r.matched for r in parts]))
            kept += int((res.matched == 0).sum())
            moved.append(np.hypot(res.poses[:, 0] - poses[:, 0], res.poses[:, 1] - poses[:, 1]))
            turned.append(np.abs(np.angle(np.exp(1j * (res.poses[:, 2] - poses[:, 2])))))   # across ±π too
            tx, ty = (cols[c].to_numpy(zero_copy_only=False) for c in ("true_pose_x", "true_pose_y"))
            known = np.isfinite(tx) & np.isfinite(ty)
            errors.append((np.hypot(poses[known, 0] - tx[known], poses[known, 1] - ty[known]),
                           np.hypot(res.poses[known, 0] - tx[known], res.poses[known, 1] - ty[known])))
            for k, name in enumerate(("pose_x", "pose_y", "pose_theta")):
                cols[name] = pa.array(res.poses[:, k])
            w.write(cols)
    d = np.concatenate(moved) if moved else np.zeros(0)
    a = np.degrees(np.concatenate(turned)) if turned else np.zeros(0)
    report.refined = {"scans": int(len(d)), "kept": kept, "map_points": int(len(surface.points)),
                      "surface_points": surface.n_usable,
                      "shift_median_m": float(np.median(d)) if len(d) else 0.0,
                      "shift_max_m": float(d.max()) if len(d) else 0.0,
                      "turn_median_deg": float(np.median(a)) if len(a) else 0.0}
    before = np.concatenate([e[0] for e in errors]) if errors else np.zeros(0)
    if len(before):
        after = np.concatenate([e[1] for e in errors])
        report.refined["true_error_rms_source_m"] = float(np.sqrt(np.mean(before ** 2)))
        report.refined["true_error_rms_m"] = float(np.sqrt(np.mean(after ** 2)))
    if len(d) and kept == len(d):
        report.notes.append(f"refine_poses: no scan matched the map's surface ({surface.n_usable} surface points): "
                            "every pose is the source's")


def read_scans(path: str | Path, columns: list[str] | None = None) -> pa.Table:
    """Read a scan table, checking its schema."""
    return read_table(path, SCAN_SCHEMA, "scan", columns=columns)
