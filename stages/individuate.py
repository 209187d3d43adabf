"""Individuation (thesis §4.2.1): static and dynamic readings, and object snapshots.

Pure core
---------
:class:`Individuation` consumes :class:`~stages.background.ScanBatch` es in scan order: it updates
the background model (:mod:`stages.background`), labels each reading static, dynamic or neither
by the cell its endpoint falls in, and clusters each scan's dynamic endpoints into *snapshots*:
the connected components of

.. math:: \\mathrm{close}(x_i, x_j) \\equiv \\lVert x_i - x_j \\rVert < \\delta_I

over the dynamic endpoints of one scan, in map coordinates (:func:`snapshots_of`). A snapshot
has a centre of mass μ and a radius r, the distance from μ to its farthest reading (§4.2.2).
Every snapshot is kept, however small; tracking decides which are large enough to start a
tracker (``min_points``).

Shell
-----
:func:`individuate` streams a scan table (``opal ingest``) through the core in batches and writes,
atomically, into one folder:

``snapshots.parquet`` (:data:`SNAPSHOT_SCHEMA`), one row per snapshot
    ``snapshot_id`` (0, 1, ... in scan order, then by first beam), ``scan_index`` (row of the scan
    table), ``time_ns``, ``center_x``, ``center_y`` (m, map), ``radius`` (m), ``n_points``,
    ``beams`` (beam indices, ascending), ``xs``, ``ys`` (the endpoints, m, map), ``reset`` (the
    scan follows a pose jump).
``labels.parquet`` (:data:`LABELS_SCHEMA`), one row per scan
    ``scan_index``, ``time_ns``, ``reset``, the counts ``n_static``, ``n_dynamic``, ``n_neither``,
    ``n_no_return``, ``n_snapshots``, and ``labels`` (list<int8>, one per beam:
    −1 no return, 0 neither, 1 static, 2 dynamic; :mod:`stages.background` constants). With the
    scan table's ``beam_labels`` this gives, e.g., the false-dynamic rate of a simulated log.
``grid.parquet`` (:data:`GRID_SCHEMA`), one row: the final grid
    ``resolution``, ``origin_x``, ``origin_y`` (m, the lower-left corner of cell (0, 0)), ``rows``
    (along y), ``cols`` (along x), ``n_scans``, ``log_odds`` (list<float32>, rows·cols, row-major:
    index ``row · cols + col``), ``labels`` (list<int8>: 0 unknown, 1 permanent, 2 transient,
    3 rim; :meth:`~stages.background.BackgroundModel.cell_labels`), ``free_since`` (list<int32>: the
    first scan after which the cell was unoccupied, −1 never) and ``hit_since`` (list<int32>: the
    first scan with a reading in it, −1 never); with these the online
    label of any reading, and the grid's labels at any earlier time, can be recovered.

Every artifact's metadata holds the resolved :class:`~stages.discovery_params.DiscoveryParams`,
the source scan table, the counts, warnings, ``n_scans`` and ``reset_scans`` (the scans that
follow a pose jump, a move of more than ``jump_distance`` + ``jump_speed`` · Δt: tracking resets
there).

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor
Experience*, PhD thesis, §4.2.1 (individuation, Fig. 4.1), §4.2.2 (snapshot centre and radius).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .artifacts import (TableWriter, artifact_file, atomic_path, check_destination, check_distinct, count_text,
                        made_from, parquet_file, read_metadata, read_table, renamed_together, table_batches,
                        write_table)
from .background import (DYNAMIC, NEITHER, NEVER, NO_RETURN, STATIC, BackgroundModel, GridSpec,
                         ScanBatch, scan_batch)
from .discovery_params import DiscoveryParams
from .errors import InputError, ParameterError
from .ingest import SCAN_SCHEMA
from .params import to_dict

GRID_FILE = artifact_file("grid")
SNAPSHOTS_FILE = artifact_file("snapshots")
LABELS_FILE = artifact_file("labels")

SNAPSHOT_SCHEMA = pa.schema([
    pa.field("snapshot_id", pa.int64(), nullable=False),
    pa.field("scan_index", pa.int64(), nullable=False),
    pa.field("time_ns", pa.int64(), nullable=False),
    pa.field("center_x", pa.float64(), nullable=False),
    pa.field("center_y", pa.float64(), nullable=False),
    pa.field("radius", pa.float64(), nullable=False),
    pa.field("n_points", pa.int32(), nullable=False),
    pa.field("beams", pa.list_(pa.int32()), nullable=False),
    pa.field("xs", pa.list_(pa.float64()), nullable=False),
    pa.field("ys", pa.list_(pa.float64()), nullable=False),
    pa.field("reset", pa.bool_(), nullable=False),
])

LABELS_SCHEMA = pa.schema([
    pa.field("scan_index", pa.int64(), nullable=False),
    pa.field("time_ns", pa.int64(), nullable=False),
    pa.field("reset", pa.bool_(), nullable=False),
    pa.field("n_static", pa.int32(), nullable=False),
    pa.field("n_dynamic", pa.int32(), nullable=False),
    pa.field("n_neither", pa.int32(), nullable=False),
    pa.field("n_no_return", pa.int32(), nullable=False),
    pa.field("n_snapshots", pa.int32(), nullable=False),
    pa.field("labels", pa.list_(pa.int8()), nullable=False),
])

GRID_SCHEMA = pa.schema([
    pa.field("resolution", pa.float64(), nullable=False),
    pa.field("origin_x", pa.float64(), nullable=False),
    pa.field("origin_y", pa.float64(), nullable=False),
    pa.field("rows", pa.int32(), nullable=False),
    pa.field("cols", pa.int32(), nullable=False),
    pa.field("n_scans", pa.int64(), nullable=False),
    pa.field("log_odds", pa.list_(pa.float32()), nullable=False),
    pa.field("labels", pa.list_(pa.int8()), nullable=False),
    pa.field("free_since", pa.list_(pa.int32()), nullable=False),
    pa.field("hit_since", pa.list_(pa.int32()), nullable=False),
])

#: the scan-table columns individuation reads
SCAN_COLUMNS = ["time_ns", "pose_x", "pose_y", "pose_theta", "angle_min", "angle_increment", "range_max",
                "ranges"]


_NP_TYPES = {pa.float64(): np.float64, pa.float32(): np.float32, pa.int64(): np.int64, pa.int32(): np.int32,
             pa.int16(): np.int16, pa.int8(): np.int8}


def as_numpy(a: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """A numeric Arrow array as numpy, zero-copy where possible and without pyarrow's
    ``to_numpy`` (which imports pandas, half a second); nulls become NaN (floats) or raise."""
    if isinstance(a, pa.ChunkedArray):
        parts = [as_numpy(c) for c in a.chunks]
        return np.concatenate(parts) if parts else np.zeros(0, _NP_TYPES.get(a.type, np.float64))
    dt = np.dtype(_NP_TYPES[a.type])
    out = np.frombuffer(a.buffers()[1], dtype=dt, count=len(a), offset=a.offset * dt.itemsize)
    if a.null_count:
        if dt.kind != "f":
            raise InputError(f"unexpected nulls in a {a.type} column")
        out = np.where(np.asarray(a.is_null().to_pylist()), np.nan, out)
    return out


def list_parts(a: pa.ListArray) -> tuple[np.ndarray, np.ndarray]:
    """(values, offsets from 0) of a list array, zero-copy."""
    offs = np.frombuffer(a.buffers()[1], dtype=np.int32, count=len(a) + 1, offset=a.offset * 4)
    vals = as_numpy(a.values)
    return vals[offs[0]:offs[-1]], (offs - offs[0]).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# snapshots (pure)


@dataclass
class Snapshots:
    """Snapshots as arrays (S snapshots, P points in all, grouped by snapshot).

    Per snapshot: ``scan`` (S,) the scan (its index in the batch or the table), ``center`` (S, 2) m,
    ``radius`` (S,) m, ``n_points`` (S,), ``offsets`` (S+1,) into the per-point arrays ``beam`` (P,),
    ``x``, ``y`` (P,) m. Ordered by scan, then by first beam; points by beam.
    """

    scan: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    n_points: np.ndarray
    offsets: np.ndarray
    beam: np.ndarray
    x: np.ndarray
    y: np.ndarray

    def __len__(self) -> int:
        return len(self.scan)

    @classmethod
    def empty(cls) -> Snapshots:
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), np.zeros((0, 2)), z, np.zeros(0, np.int32), np.zeros(1, np.int64),
                   np.zeros(0, np.int32), z, z.copy())

    def points(self, i: int) -> np.ndarray:
        """The endpoints (n, 2) of snapshot ``i``."""
        a, b = self.offsets[i], self.offsets[i + 1]
        return np.stack([self.x[a:b], self.y[a:b]], axis=1)


def snapshots_of(scan: np.ndarray, beam: np.ndarray, x: np.ndarray, y: np.ndarray, delta_I: float
                 ) -> Snapshots:
    """Object snapshots (§4.2.1): the connected components of close(x_i, x_j) ≡ ‖x_i − x_j‖ < δ_I
    among the points of each scan. ``scan``, ``beam``, ``x``, ``y`` (P,): the dynamic endpoints of
    one or more scans, in any order. Centre μ = the mean of the points; radius = max ‖x_i − μ‖.

    All scans are clustered together in one k-d tree: the scan index is a third coordinate
    spaced 3 δ_I apart, so points of different scans are never close.
    """
    scan = np.asarray(scan, dtype=np.int64)
    beam = np.asarray(beam, dtype=np.int32)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    P = len(x)
    if P == 0:
        return Snapshots.empty()
    # points in (scan, beam) order, so components come out ordered by scan and first beam
    key = scan * (int(beam.max()) + 1) + beam
    if np.any(key[1:] < key[:-1]):
        o = np.argsort(key, kind="stable")
        scan, beam, x, y = scan[o], beam[o], x[o], y[o]
    z = (scan - scan[0]).astype(np.float64) * (3.0 * delta_I)
    tree = cKDTree(np.stack([x, y, z], axis=1))
    pairs = tree.query_pairs(delta_I, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        # query_pairs keeps distances ≤ δ_I; close is strict
        keep = (x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2 < delta_I * delta_I
        i, j = i[keep], j[keep]
        graph = coo_matrix((np.ones(len(i), dtype=np.int8), (i, j)), shape=(P, P)).tocsr()
        n_comp, comp = connected_components(graph, directed=False)
    else:
        n_comp, comp = P, np.arange(P)
    # number components by their first point (points are in scan, beam order)
    order = np.argsort(comp, kind="stable")
    n = np.bincount(comp, minlength=n_comp)
    first = order[np.cumsum(n) - n]
    if np.any(first[1:] < first[:-1]):
        rank = np.empty(n_comp, dtype=np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(n_comp)
        comp = rank[comp]
        order = np.argsort(comp, kind="stable")
    cid, scan, beam, x, y = comp[order], scan[order], beam[order], x[order], y[order]
    n = np.bincount(cid, minlength=n_comp)
    offsets = np.zeros(n_comp + 1, dtype=np.int64)
    np.cumsum(n, out=offsets[1:])
    cx = np.bincount(cid, weights=x, minlength=n_comp) / n
    cy = np.bincount(cid, weights=y, minlength=n_comp) / n
    d = np.hypot(x - cx[cid], y - cy[cid])
    radius = np.maximum.reduceat(d, offsets[:-1])
    return Snapshots(scan[offsets[:-1]], np.stack([cx, cy], axis=1), radius, n.astype(np.int32), offsets,
                     beam, x, y)


# ---------------------------------------------------------------------------------------------
# the streaming core


@dataclass
class BatchResult:
    """What individuation makes of one batch: per-beam ``labels`` (M,) int8 and the snapshots
    (their ``scan`` is the scan-table index)."""

    batch: ScanBatch
    labels: np.ndarray
    snapshots: Snapshots


class Individuation:
    """Background model + individuation, batch by batch, in scan order.

    Online (the default): :meth:`step` updates the grid with a batch and labels its readings.
    Hindsight: :meth:`update` every batch first, then :meth:`label` every batch again.
    A batch may be large: the grid is updated ``params.batch_scans`` scans at a time, and
    ``on_update(model, sub_batch)`` (optional) is called after each of those updates.

    Labelling a scan online needs only the cells' ``free_since`` and ``hit_since`` (each set once,
    to an exact scan index), so labelling after a whole batch's updates gives exactly the labels of
    labelling each scan just before its own update.
    """

    def __init__(self, spec: GridSpec, params: DiscoveryParams,
                 on_update: Callable[[BackgroundModel, ScanBatch], None] | None = None,
                 period_s: float | None = None) -> None:
        self.params = params
        self.model = BackgroundModel(spec, params)
        self.on_update = on_update
        self.period_ns = int(period_s * 1e9) if period_s else 0
        self._t0: int | None = None
        self._last_k: int | None = None      # the period of the last scan updated

    def _cuts(self, batch: ScanBatch) -> list[int]:
        """Where the batch's updates end: every ``batch_scans`` scans and, with ``period_s``, at the first
        scan of each period (counted from the first scan seen), so that ``on_update`` sees the grid as
        it stood at each period's start, whatever ``batch_scans`` is (the labels do not depend on it)."""
        n = batch.n_scans
        cuts = set(range(self.params.batch_scans, n, self.params.batch_scans)) | {n}
        if self.period_ns and n:
            t = np.asarray(batch.time_ns, dtype=np.int64)
            if self._t0 is None:
                self._t0 = int(t[0])
            k = (t - self._t0) // self.period_ns
            prev = np.r_[k[0] if self._last_k is None else self._last_k, k[:-1]]
            cuts |= {int(i) + 1 for i in np.flatnonzero(k > prev)}
            self._last_k = int(k[-1])
        return sorted(c for c in cuts if c > 0)

    def update(self, batch: ScanBatch) -> None:
        a = 0
        for b in self._cuts(batch):
            sub = batch.slice(a, b)
            a = b
            self.model.update(sub)
            if self.on_update is not None:
                self.on_update(self.model, sub)

    def label(self, batch: ScanBatch, hindsight: bool = False) -> BatchResult:
        labels = self.model.label(batch, hindsight=hindsight)
        dyn = np.flatnonzero(labels == DYNAMIC)
        snaps = snapshots_of(batch.scan_index[batch.scan[dyn]], batch.beam[dyn], batch.x[dyn], batch.y[dyn],
                             self.params.delta_I)
        return BatchResult(batch, labels, snaps)

    def step(self, batch: ScanBatch) -> BatchResult:
        self.update(batch)
        return self.label(batch)


def individuate_batches(batches: list[ScanBatch], spec: GridSpec, params: DiscoveryParams
                        ) -> tuple[list[BatchResult], BackgroundModel]:
    """In-memory run over a list of batches (online or, with ``params.hindsight``, hindsight)."""
    ind = Individuation(spec, params)
    if params.hindsight:
        for b in batches:
            ind.update(b)
        return [ind.label(b, hindsight=True) for b in batches], ind.model
    return [ind.step(b) for b in batches], ind.model


# ---------------------------------------------------------------------------------------------
# the survey: a first, cheap pass over the poses


#: the longest overlay grid period (s): 1e6 s, longer than any log (the simulator's limit too)
MAX_GRID_PERIOD_S = 1.0e6

#: the survey's faults, in the order they are reported: what the scans have, and why that is refused
SURVEY_FAULTS = {
    "no_pose": ("have no pose (NaN pose_x, pose_y or pose_theta)", "individuation needs the laser's pose in the map"),
    "far": ("have a pose more than {far:g} m from the map's origin (|pose_x| or |pose_y|)",
            "so far out the grid loses its precision: shift the map frame"),
    "no_bearing": ("have a non-finite angle_min or angle_increment, or an angle_increment of 0",
                   "individuation needs each beam's bearing")}

#: the largest |pose_x|, |pose_y| (m) individuation takes: 10 000 km, beyond any map frame (UTM's
#: northings included); farther out the beams' endpoints lose the precision of the grid's cells
MAX_MAP_COORD = 1.0e7


@dataclass
class Survey:
    """What the first pass over a scan table finds: how many scans, where the laser went, how
    far it sees, where its pose jumps."""

    n_scans: int = 0
    x_lo: float = math.inf
    x_hi: float = -math.inf
    y_lo: float = math.inf
    y_hi: float = -math.inf
    reach: float = 0.0
    range_max_known: bool = True
    #: scans that individuation cannot take, by fault (:data:`SURVEY_FAULTS`): (how many, the first row)
    faults: dict[str, tuple[int, int]] = dc_field(default_factory=dict)
    jumps: list[int] = dc_field(default_factory=list)
    n_beams_min: int = 0
    n_beams_max: int = 0
    #: seconds between consecutive scans, batch by batch
    gaps: list[np.ndarray] = dc_field(default_factory=list)

    @property
    def scan_period(self) -> float | None:
        """The median seconds between consecutive scans (None below two scans)."""
        g = np.concatenate(self.gaps) if self.gaps else np.zeros(0)
        return float(np.median(g)) if len(g) else None

    def count(self, fault: str, bad: np.ndarray, i0: int) -> bool:
        """Count the scans ``bad`` marks (a batch starting at row ``i0``) as having ``fault``; whether any."""
        if not bad.any():
            return False
        n, first = self.faults.get(fault, (0, i0 + int(np.argmax(bad))))
        self.faults[fault] = (n + int(bad.sum()), first)
        return True

    def grid_spec(self, params: DiscoveryParams) -> GridSpec:
        return GridSpec.covering(self.x_lo, self.x_hi, self.y_lo, self.y_hi, self.reach, params.resolution,
                                 params.max_cells, margin=2 * params.rim_width + 1)


def survey(path: Path, params: DiscoveryParams, batch_scans: int = 65536) -> Survey:
    """First pass over the scan table's pose columns: grid extent, reach, poses missing, pose
    jumps. Streams; nothing per scan is kept but the jump indices and the time between scans (8
    bytes a scan). The ranges are read only if some scan has no known range_max or it is longer
    than ``no_return_range`` (to find how far the returns reach); the beams per scan come from the
    Parquet metadata."""
    pf = parquet_file(path)
    sv = Survey()
    md = pf.metadata
    leaf = [md.schema.column(i).path for i in range(md.num_columns)].index("ranges.list.element")
    per_scan = [md.row_group(g).column(leaf).num_values / max(md.row_group(g).num_rows, 1)
                for g in range(md.num_row_groups)]
    sv.n_beams_max = int(math.ceil(max(per_scan))) if per_scan else 0
    sv.n_beams_min = int(min(per_scan)) if per_scan else 0
    last: tuple[float, float, int] | None = None
    cols = ["time_ns", "pose_x", "pose_y", "pose_theta", "range_max", "angle_min", "angle_increment"]
    for rb in table_batches(pf, path, batch_size=batch_scans, columns=cols):
        i0 = sv.n_scans
        a0, da = as_numpy(rb.column("angle_min")), as_numpy(rb.column("angle_increment"))
        sv.count("no_bearing", ~(np.isfinite(a0) & np.isfinite(da) & (da != 0)), i0)
        t = as_numpy(rb.column("time_ns"))
        px, py = as_numpy(rb.column("pose_x")), as_numpy(rb.column("pose_y"))
        th, rm = as_numpy(rb.column("pose_theta")), as_numpy(rb.column("range_max"))
        sv.n_scans += len(px)
        if (sv.count("no_pose", ~(np.isfinite(px) & np.isfinite(py) & np.isfinite(th)), i0)
                or sv.count("far", (np.abs(px) > MAX_MAP_COORD) | (np.abs(py) > MAX_MAP_COORD), i0)):
            continue
        sv.x_lo, sv.x_hi = min(sv.x_lo, float(px.min())), max(sv.x_hi, float(px.max()))
        sv.y_lo, sv.y_hi = min(sv.y_lo, float(py.min())), max(sv.y_hi, float(py.max()))
        ok = np.isfinite(rm) & (rm > 0)
        if ok.any():
            sv.reach = max(sv.reach, float(rm[ok].max()))
        if not ok.all():
            sv.range_max_known = False
        prev_x = np.concatenate([[px[0] if last is None else last[0]], px[:-1]])
        prev_y = np.concatenate([[py[0] if last is None else last[1]], py[:-1]])
        prev_t = np.concatenate([[t[0] if last is None else last[2]], t[:-1]])
        dt = np.abs(t - prev_t) * 1e-9
        sv.gaps.append(dt if last is not None else dt[1:])
        step = np.hypot(px - prev_x, py - prev_y)
        jump = np.flatnonzero(step > params.jump_distance + params.jump_speed * dt)
        sv.jumps.extend((i0 + jump).tolist())
        last = (float(px[-1]), float(py[-1]), int(t[-1]))
    if not ({"no_pose", "far"} & set(sv.faults)) and (not sv.range_max_known or sv.reach > params.no_return_range):
        # the grid need only reach the farthest return (and what no-return beams clear): with a
        # nominal range_max of 80 m, most of a grid sized by it would never be touched
        far = 0.0
        for rb in table_batches(pf, path, batch_size=batch_scans, columns=["range_max", "ranges"]):
            vals, offs = list_parts(rb.column("ranges"))
            rm = as_numpy(rb.column("range_max"))
            lim = np.repeat(np.where(np.isfinite(rm) & (rm > 0), rm, np.inf), np.diff(offs))
            ok = np.isfinite(vals) & (vals <= lim)
            if ok.any():
                far = max(far, float(vals[ok].max()))
        clear = min(sv.reach, params.no_return_range) if params.free_on_no_return else 0.0
        sv.reach = max(far, clear)
    return sv


# ---------------------------------------------------------------------------------------------
# the shell


@dataclass
class IndividuationReport:
    """Counts and warnings of one run (printed by the CLI, kept in the artifacts' metadata)."""

    scans: int = 0
    readings: int = 0
    static: int = 0
    dynamic: int = 0
    neither: int = 0
    no_return: int = 0
    no_reading: int = 0  # of the no_return beams, those with no reading at all (NaN: bad readings ingested so)
    snapshots: int = 0
    snapshot_points: int = 0
    pose_jumps: list[int] = dc_field(default_factory=list)
    grid: dict[str, Any] = dc_field(default_factory=dict)
    mode: str = "online"
    warnings: list[str] = dc_field(default_factory=list)

    def counts(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in ("warnings", "pose_jumps")}

    def summary(self) -> str:
        """One line: the labels as shares of the readings (beams with a return, the denominator of the
        real section's and the README's dynamic shares), then the beams with none (``readings`` in
        :meth:`counts` counts every beam)."""
        beams = max(self.readings, 1)
        r = max(self.readings - self.no_return, 1)
        none = (f"{100 * (self.no_return - self.no_reading) / beams:.1f} % no return, "
                f"{100 * self.no_reading / beams:.1f} % no reading" if self.no_reading
                else f"{100 * self.no_return / beams:.1f} % no return")
        return (f"{self.scans:,} scans, {self.readings - self.no_return:,} readings: {100 * self.static / r:.1f} % "
                f"static, {100 * self.dynamic / r:.1f} % dynamic, {100 * self.neither / r:.1f} % neither "
                f"(of {self.readings:,} beams {none}); {count_text(self.snapshots, 'snapshot')} ({self.mode})")


def chunk_scans(n_beams: int) -> int:
    """Scans read at once: about 130,000 beams (a few MB of working arrays, kept in cache)."""
    return int(max(16, min(4096, (1 << 17) // max(n_beams, 1))))


def read_batches(path: Path, batch_scans: int, reach: float = math.inf
                 ) -> Iterator[tuple[ScanBatch, pa.RecordBatch]]:
    """Stream a scan table as :class:`ScanBatch` es of ``batch_scans`` scans (with the raw columns);
    ``reach`` bounds the returns of scans whose range_max is unknown."""
    pf = parquet_file(path)
    first = 0
    for rb in table_batches(pf, path, batch_size=batch_scans, columns=SCAN_COLUMNS):
        if rb.num_rows == 0:
            continue
        col = {k: as_numpy(rb.column(k)) for k in SCAN_COLUMNS[:-1]}
        vals, offs = list_parts(rb.column("ranges"))
        b = scan_batch(first, col["time_ns"], col["pose_x"], col["pose_y"], col["pose_theta"], col["angle_min"],
                       col["angle_increment"], col["range_max"], vals, offs, reach=reach)
        first += rb.num_rows
        yield b, rb


def _list_column(values: np.ndarray, offsets: np.ndarray, typ: pa.DataType) -> pa.ListArray:
    return pa.ListArray.from_arrays(pa.array(np.asarray(offsets, dtype=np.int32)), pa.array(values, type=typ))


def snapshot_columns(s: Snapshots, first_id: int, time_ns: np.ndarray, reset: np.ndarray) -> dict[str, Any]:
    """``snapshots.parquet`` columns of ``s``; ``time_ns``/``reset`` are looked up per scan."""
    offs = s.offsets.astype(np.int64)
    return {
        "snapshot_id": np.arange(first_id, first_id + len(s), dtype=np.int64),
        "scan_index": s.scan.astype(np.int64),
        "time_ns": time_ns,
        "center_x": s.center[:, 0], "center_y": s.center[:, 1], "radius": s.radius,
        "n_points": s.n_points.astype(np.int32),
        "beams": _list_column(s.beam.astype(np.int32), offs, pa.int32()),
        "xs": _list_column(s.x, offs, pa.float64()),
        "ys": _list_column(s.y, offs, pa.float64()),
        "reset": reset,
    }


def individuate(scans: str | Path, out_dir: str | Path, params: DiscoveryParams | None = None, *,
                force: bool = False, overlay: str | Path | None = None, grid_period: float = 5.0,
                on_batch: Callable[[BatchResult, BackgroundModel], None] | None = None,
                on_update: Callable[[BackgroundModel, ScanBatch], None] | None = None) -> IndividuationReport:
    """Read a scan table, write ``out_dir/{grid,snapshots,labels}.parquet`` (atomically: all or none)
    and, with ``overlay``, an MCAP file for the Foxglove app (:class:`DiscoveryOverlay`; the grid
    every ``grid_period`` s).

    ``on_batch(result, model)`` (optional) sees every labelled batch in scan order, and
    ``on_update(model, sub_batch)`` every grid update (``batch_scans`` scans): the MCAP overlay
    uses them. Raises :class:`InputError` for a table that is not a scan table, is empty or has
    scans without a pose, :class:`OutputError` for existing artifacts without ``force``.
    """
    params = params or DiscoveryParams()
    src = Path(scans)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: not a folder")
    dests = [out / GRID_FILE, out / SNAPSHOTS_FILE, out / LABELS_FILE]
    if overlay is not None:
        dests.append(Path(overlay))
    read_table(src, SCAN_SCHEMA, "scan", columns=[])      # the schema check, reading no data (nor a folder made)
    check_distinct(dests, [src])
    for d in dests:
        check_destination(d, force)
    sv = survey(src, params)
    if sv.n_scans == 0:
        raise InputError(f"{src}: no scans")
    for fault, (what, why) in SURVEY_FAULTS.items():
        if fault in sv.faults:
            n, first = sv.faults[fault]
            raise InputError(f"{src}: {n} of {sv.n_scans} scans {what.format(far=MAX_MAP_COORD)}, the first at row "
                             f"{first}; {why}")
    try:
        spec = sv.grid_spec(params)
    except InputError as err:       # a grid too big for max_cells: the table's poses make it so
        raise InputError(f"{src}: {err}") from err
    rep = IndividuationReport(mode="hindsight" if params.hindsight else "online", pose_jumps=sv.jumps)
    rep.grid = {"resolution": spec.resolution, "origin_x": spec.origin_x, "origin_y": spec.origin_y,
                "rows": spec.rows, "cols": spec.cols}
    if sv.jumps:
        shown = ", ".join(str(j) for j in sv.jumps[:5]) + (", ..." if len(sv.jumps) > 5 else "")
        rep.warnings.append(f"{src}: {len(sv.jumps)} pose jump(s) of more than {params.jump_distance} m + "
                            f"{params.jump_speed} m/s · Δt between consecutive scans (before scans {shown}); "
                            f"flagged as resets for tracking")
    if not sv.range_max_known:
        rep.warnings.append(f"{src}: some scans have no range_max; their no-return beams clear nothing")
    jumps = np.asarray(sv.jumps, dtype=np.int64)
    src_md = read_metadata(src)
    pd = to_dict(params)
    source = {**made_from("scans", src), "scans_source": src_md.get("source", {})}
    base_md = {"n_scans": sv.n_scans, "reset_scans": sv.jumps, "grid": rep.grid, "scan_period_s": sv.scan_period}
    batch_n = chunk_scans(sv.n_beams_max)
    # everything is written to temporary files, renamed into place together only when all succeeded
    with renamed_together(), contextlib.ExitStack() as stack:
        grid_tmp = stack.enter_context(atomic_path(out / GRID_FILE))
        ov: DiscoveryOverlay | None = None
        if overlay is not None:
            ov = DiscoveryOverlay(stack.enter_context(atomic_path(Path(overlay))), grid_period)
            stack.callback(ov.close)     # on failure: close it before its temporary file goes
        w_snap = stack.enter_context(TableWriter(out / SNAPSHOTS_FILE, SNAPSHOT_SCHEMA, "snapshots", params=pd,
                                                 source=source, extra=base_md, force=force))
        w_lab = stack.enter_context(TableWriter(out / LABELS_FILE, LABELS_SCHEMA, "labels", params=pd,
                                                source=source, extra=base_md, force=force))

        def upd(model: BackgroundModel, sub: ScanBatch) -> None:
            if ov is not None and not params.hindsight:
                ov.on_update(model, sub)
            if on_update is not None:
                on_update(model, sub)

        ind = Individuation(spec, params, upd, grid_period if ov is not None and not params.hindsight else None)
        if params.hindsight:
            for b, _ in read_batches(src, batch_n, sv.reach):
                ind.update(b)
        for b, _ in read_batches(src, batch_n, sv.reach):
            res = ind.label(b, hindsight=True) if params.hindsight else ind.step(b)
            _write_batch(res, w_snap, w_lab, jumps, rep)
            if ov is not None:
                ov.on_batch(res, ind.model)
            if on_batch is not None:
                on_batch(res, ind.model)
        if rep.dynamic == 0 and rep.readings:
            rep.warnings.append(f"{src}: no dynamic readings, so no snapshots"
                                + (" (every beam is a no return)" if rep.no_return == rep.readings else ""))
        extra = {"counts": rep.counts(), "warnings": rep.warnings}
        w_snap.add_metadata(extra)
        w_lab.add_metadata(extra)
        write_grid(ind.model, grid_tmp, params=pd, source=source, extra={**base_md, **extra})
        if ov is not None:
            ov.close(ind.model)
    return rep


def _write_batch(res: BatchResult, w_snap: TableWriter, w_lab: TableWriter, jumps: np.ndarray,
                 rep: IndividuationReport) -> None:
    b, lab, s = res.batch, res.labels, res.snapshots
    B = b.n_scans
    reset = np.isin(b.scan_index, jumps)
    # columns: no return, neither, static, dynamic
    counts = np.bincount(b.scan.astype(np.int64) * 4 + (lab + 1), minlength=4 * B).reshape(B, 4)
    local = (s.scan - b.scan_index[0]).astype(np.int64)
    n_snap = np.bincount(local, minlength=B).astype(np.int32)
    w_lab.write({
        "scan_index": b.scan_index, "time_ns": b.time_ns, "reset": reset,
        "n_static": counts[:, 1 + STATIC].astype(np.int32), "n_dynamic": counts[:, 1 + DYNAMIC].astype(np.int32),
        "n_neither": counts[:, 1 + NEITHER].astype(np.int32),
        "n_no_return": counts[:, 1 + NO_RETURN].astype(np.int32), "n_snapshots": n_snap,
        "labels": _list_column(lab, b.offsets, pa.int8()),
    })
    if len(s):
        w_snap.write(snapshot_columns(s, rep.snapshots, b.time_ns[local], reset[local]))
    tot = counts.sum(axis=0)
    rep.scans += B
    rep.readings += b.n_beams
    rep.no_return += int(tot[1 + NO_RETURN])
    rep.no_reading += int(np.isnan(b.r).sum())
    rep.neither += int(tot[1 + NEITHER])
    rep.static += int(tot[1 + STATIC])
    rep.dynamic += int(tot[1 + DYNAMIC])
    rep.snapshots += len(s)
    rep.snapshot_points += int(s.n_points.sum())


def grid_columns(model: BackgroundModel) -> dict[str, Any]:
    """``grid.parquet``'s one row for the model's grid as it stands."""
    g, spec = model.grid, model.spec
    n = spec.n_cells
    offs = np.array([0, n], dtype=np.int32)
    fs = np.where(g.free_since == NEVER, -1, g.free_since).astype(np.int32)
    hs_ = np.where(g.hit_since == NEVER, -1, g.hit_since).astype(np.int32)
    return {
        "resolution": [spec.resolution], "origin_x": [spec.origin_x], "origin_y": [spec.origin_y],
        "rows": np.array([spec.rows], np.int32), "cols": np.array([spec.cols], np.int32),
        "n_scans": [model.scans_done],
        "log_odds": _list_column(g.log_odds_float().reshape(-1), offs, pa.float32()),
        "labels": _list_column(model.cell_labels().reshape(-1), offs, pa.int8()),
        "free_since": _list_column(fs, offs, pa.int32()),
        "hit_since": _list_column(hs_, offs, pa.int32()),
    }


def write_grid(model: BackgroundModel, path: Path, **kw: Any) -> None:
    write_table(pa.table(grid_columns(model)), path, GRID_SCHEMA, "grid", **kw)


@dataclass
class GridArtifact:
    """``grid.parquet`` read back: the spec, ``log_odds``, ``labels``, ``free_since`` and ``hit_since``
    (rows, cols) (the last two with :data:`~stages.background.NEVER` for never), and the metadata."""

    spec: GridSpec
    n_scans: int
    log_odds: np.ndarray
    labels: np.ndarray
    free_since: np.ndarray
    metadata: dict[str, Any]
    hit_since: np.ndarray | None = None


def read_grid(path: str | Path) -> GridArtifact:
    t = read_table(path, GRID_SCHEMA, "grid")
    if t.num_rows != 1:
        raise InputError(f"{path}: a grid table has one row, found {t.num_rows}")
    row = {k: t[k][0] for k in ("resolution", "origin_x", "origin_y", "rows", "cols", "n_scans")}
    spec = GridSpec(row["resolution"].as_py(), row["origin_x"].as_py(), row["origin_y"].as_py(),
                    int(row["rows"].as_py()), int(row["cols"].as_py()))
    shape = (spec.rows, spec.cols)

    def arr(name: str) -> np.ndarray:
        a = list_parts(t[name].combine_chunks())[0]
        if len(a) != spec.n_cells:
            raise InputError(f"{path}: {name} has {len(a)} cells, expected {spec.rows} × {spec.cols}")
        return a.reshape(shape)

    fs = arr("free_since").astype(np.int32)
    fs = np.where(fs < 0, NEVER, fs).astype(np.int32)
    hs = arr("hit_since").astype(np.int32)
    hs = np.where(hs < 0, NEVER, hs).astype(np.int32)
    return GridArtifact(spec, int(row["n_scans"].as_py()), arr("log_odds"), arr("labels"), fs, read_metadata(path),
                        hs)


def read_snapshots(path: str | Path, columns: list[str] | None = None) -> pa.Table:
    """A snapshots table (:data:`SNAPSHOT_SCHEMA` checked; ``columns``, default all, read)."""
    return read_table(path, SNAPSHOT_SCHEMA, "snapshots", columns=columns)


def read_labels(path: str | Path) -> pa.Table:
    return read_table(path, LABELS_SCHEMA, "labels")


# ---------------------------------------------------------------------------------------------
# the Foxglove overlay


class DiscoveryOverlay:
    """An MCAP log of the individuation for the Foxglove app (foxglove-sdk, its own Context).

    ==============  ======================  ==============================================
    topic           schema                  content
    ==============  ======================  ==============================================
    ``/scan``       foxglove.LaserScan      every scan, frame ``laser``
    ``/tf``         foxglove.FrameTransforms ``map`` → ``laser`` at every scan
    ``/grid``       foxglove.Grid           the grid as it stood, every ``grid_period`` s and
                                            at the end; fields ``occupancy`` (uint8, 0-100 %)
                                            and ``label`` (uint8: 0 unknown, 1 permanent,
                                            2 transient, 3 rim)
    ``/dynamic``    foxglove.PointCloud     the scan's dynamic endpoints, frame ``map``
    ``/snapshots``  foxglove.SceneUpdate    one cylinder (centre, radius) per snapshot
    ==============  ======================  ==============================================

    Write it to a temporary path (:func:`~stages.artifacts.atomic_path`); call :meth:`close`.
    """

    def __init__(self, path: str | Path, grid_period: float = 5.0) -> None:
        import foxglove
        from foxglove import Context
        from foxglove.channels import (FrameTransformsChannel, GridChannel, LaserScanChannel, PointCloudChannel,
                                       SceneUpdateChannel)
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        if not 0 < grid_period <= MAX_GRID_PERIOD_S:
            raise ParameterError(f"grid_period = {grid_period} s must be positive and at most {MAX_GRID_PERIOD_S:g} s")
        self._ctx = Context()
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0)
        self._writer = foxglove.open_mcap(str(path), context=self._ctx, writer_options=opts)
        ctx = self._ctx
        self._scan = LaserScanChannel("/scan", context=ctx)
        self._tf = FrameTransformsChannel("/tf", context=ctx)
        self._grid = GridChannel("/grid", context=ctx)
        self._dyn = PointCloudChannel("/dynamic", context=ctx)
        self._snap = SceneUpdateChannel("/snapshots", context=ctx)
        self.period_ns = int(grid_period * 1e9)
        self._next_grid: int | None = None
        self._snap_id = 0
        self._last_t = 0
        self.grids = 0

    @staticmethod
    def _ts(t_ns: int) -> Any:
        from foxglove.messages import Timestamp

        t_ns = int(t_ns)
        return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)

    @staticmethod
    def _quat(theta: float) -> Any:
        from foxglove.messages import Quaternion

        return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))

    @classmethod
    def _pose(cls, x: float, y: float, theta: float, z: float = 0.0) -> Any:
        from foxglove.messages import Pose, Vector3

        return Pose(position=Vector3(x=float(x), y=float(y), z=z), orientation=cls._quat(theta))

    def grid(self, model: BackgroundModel, t_ns: int, before: int) -> None:
        """Send the grid as it stands (labels as before scan ``before``) at time ``t_ns``."""
        from foxglove.messages import Grid, PackedElementField, PackedElementFieldNumericType, Vector2

        spec, g = model.spec, model.grid
        occ = np.rint(100.0 * g.probability()).astype(np.uint8)
        lab = model.cell_labels(before=before).astype(np.uint8)
        data = np.stack([occ, lab], axis=-1).tobytes()
        u8 = PackedElementFieldNumericType.Uint8
        origin = self._pose(spec.origin_x, spec.origin_y, 0.0)
        self._grid.log(Grid(timestamp=self._ts(t_ns), frame_id="map", pose=origin,
                            column_count=spec.cols, cell_size=Vector2(x=spec.resolution, y=spec.resolution),
                            row_stride=2 * spec.cols, cell_stride=2,
                            fields=[PackedElementField(name="occupancy", offset=0, type=u8),
                                    PackedElementField(name="label", offset=1, type=u8)],
                            data=data), log_time=int(t_ns))
        self.grids += 1

    def on_update(self, model: BackgroundModel, sub: ScanBatch) -> None:
        """After a grid update: send the grid when ``grid_period`` has passed."""
        t = int(sub.time_ns[-1])
        if self._next_grid is None:
            self._next_grid = int(sub.time_ns[0]) + self.period_ns
        if t >= self._next_grid:
            self.grid(model, t, int(sub.scan_index[-1]) + 1)
            while self._next_grid <= t:
                self._next_grid += self.period_ns

    def on_batch(self, res: BatchResult, model: BackgroundModel) -> None:
        """Per scan of a labelled batch: the scan, its transform, dynamic endpoints and snapshots."""
        from foxglove.messages import (Color, CylinderPrimitive, FrameTransform, FrameTransforms, LaserScan,
                                       PackedElementField, PackedElementFieldNumericType, PointCloud, SceneEntity,
                                       SceneEntityDeletion, SceneEntityDeletionType, SceneUpdate, TextPrimitive,
                                       Vector3, Duration)

        b, lab, s = res.batch, res.labels, res.snapshots
        f32 = PackedElementFieldNumericType.Float32
        fields = [PackedElementField(name=k, offset=4 * i, type=f32) for i, k in enumerate("xyz")]
        ident = self._pose(0.0, 0.0, 0.0)
        colour = Color(r=0.95, g=0.3, b=0.1, a=0.6)
        snap_bounds = np.searchsorted(s.scan, b.scan_index, side="left")
        snap_bounds = np.append(snap_bounds, len(s))
        for i in range(b.n_scans):
            t = int(b.time_ns[i])
            ts = self._ts(t)
            o0, o1 = int(b.offsets[i]), int(b.offsets[i + 1])
            n = o1 - o0
            a0, inc = float(b.angle_min[i]), float(b.angle_increment[i])
            px, py, th = (float(v) for v in b.pose[i])
            self._tf.log(FrameTransforms(transforms=[FrameTransform(
                timestamp=ts, parent_frame_id="map", child_frame_id="laser",
                translation=Vector3(x=px, y=py, z=0.0),
                rotation=self._quat(th))]), log_time=t)
            self._scan.log(LaserScan(timestamp=ts, frame_id="laser", pose=ident, start_angle=a0,
                                     end_angle=a0 + inc * max(n - 1, 0), ranges=b.r[o0:o1].tolist()), log_time=t)
            d = o0 + np.flatnonzero(lab[o0:o1] == DYNAMIC)
            pts = np.zeros((len(d), 3), dtype="<f4")
            pts[:, 0], pts[:, 1] = b.x[d], b.y[d]
            self._dyn.log(PointCloud(timestamp=ts, frame_id="map", pose=ident, point_stride=12, fields=fields,
                                     data=pts.tobytes()), log_time=t)
            ents = []
            for j in range(int(snap_bounds[i]), int(snap_bounds[i + 1])):
                cx, cy = float(s.center[j, 0]), float(s.center[j, 1])
                dia = 2.0 * float(s.radius[j]) + 0.05
                sid = str(self._snap_id + j)
                ents.append(SceneEntity(
                    timestamp=ts, frame_id="map", id=sid, lifetime=Duration(sec=0, nsec=0),
                    cylinders=[CylinderPrimitive(pose=self._pose(cx, cy, 0.0, 0.4), size=Vector3(x=dia, y=dia, z=0.02),
                                                 color=colour)],
                    texts=[TextPrimitive(pose=self._pose(cx, cy, 0.0, 0.6), billboard=True, font_size=12.0,
                                         scale_invariant=True, color=colour,
                                         text=f"{sid} ({int(s.n_points[j])})")]))
            self._snap.log(SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)],
                                       entities=ents), log_time=t)
            self._last_t = t
        self._snap_id += len(s)

    def close(self, model: BackgroundModel | None = None) -> None:
        """Send the final grid (if ``model``) and finish the file."""
        if self._writer is None:
            return
        from .mcap_io import close_foxglove

        if model is not None:
            self.grid(model, self._last_t, NEVER)
        close_foxglove(self._writer)
        self._writer = None
