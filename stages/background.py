"""The background model: an occupancy grid of the local map with transient/permanent cell labels
(thesis §4.2.1).

The grid
--------
A square-cell grid (``resolution``, 0.1 m, §5.6) over the map frame, rows along y, columns along
x, cell ``(row, col)`` covering ``[origin_x + col·res, origin_x + (col+1)·res) × [origin_y + row·res,
...)``; flat index ``row · cols + col``. Each cell holds a log-odds ``L`` (0 = unknown, p = 0.5).
Every scan updates it at the scan's laser pose:

* the cell a beam ends in gets ``l_occ`` (an occupied observation);
* every other cell the beam passes through gets ``l_free``;
* within one scan a cell gets at most one update, and an end cell wins over a passed-through cell
  (so a wall cell is not cleared by a grazing beam of the same scan);
* ``L`` is clamped to ``[l_min, l_max]`` after every update.

A no-return beam (+inf) clears the cells along it up to the scan's ``range_max`` (but at most
``no_return_range``, 8 m) when ``free_on_no_return`` (ROS REP 117: nothing was within range),
else it changes nothing. A finite range above the scan's ``range_max`` is treated as no return. A
NaN range (a bad reading ingested with ``bad_reading = "no_reading"``) is no reading: it changes nothing.

The cells a beam passes through are those of a DDA line walk: one cell per column crossed along
the beam's major axis (per row for steep beams), namely the cell holding the beam's point on that
column's centre line, with the laser's own cell first and the end cell last. That is the usual
Bresenham-style traversal of occupancy-grid mapping: every cell it names does meet the beam, but
where the beam only clips the corner of a cell that cell is left out. (Ours: the thesis does not
say how the grid is updated; the full "supercover" costs 40 % more cells per beam and was slower
than our throughput target, see ``benchmarks/discover.py``.)

Log-odds are held exactly as ``int16`` multiples of :data:`LOG_ODDS_UNIT` (0.001), so a batch of
scans updated at once gives bit for bit the grid that scan-by-scan updates give.

Cell labels (§4.2.1)
--------------------
A cell is *unoccupied* while its occupancy probability is below ``p_free``, i.e. ``L < logit(p_free)``.
``free_since[c]`` records the index of the first scan after whose update cell ``c`` was unoccupied
(:data:`NEVER` if it never was). A cell is

* *transient* once it has ever been unoccupied; with ``rim`` (footnote 1 of §4.2.1, default on)
  it also needs each of its neighbours to have been unoccupied at some time (our reading of "all
  of its neighbour cells are unoccupied": each cell has been seen empty, not all at the same
  moment), so a thin rim of unlabelled cells is left around permanent cells. The neighbours are
  those within ``rim_width`` cells: 1 gives the footnote's 8 neighbours; our default is 3 (see
  :class:`~stages.discovery_params.DiscoveryParams`), because the simulated localisation error
  moves wall readings by more than one cell;
* *permanent* while it has never been unoccupied.

Which neighbours hold the rim (``rim_of_hits``, ours, off by default): read literally (off), every
neighbour must have been unoccupied, so a cell beside never-observed cells is never transient:
every cell at the edge of the observed region (the edge of a shadow, of the field of view through
a doorway) is a rim cell for good, and so is a person standing there. On, only a neighbour that a
reading has ended in and that has not yet been unoccupied withholds the transient label: a cell no
reading ever ended in shows no static world whose readings could have been displaced into it.
Off is the default because the never-observed inside of a wall is what keeps the rim in front of
the wall where a moving robot's localisation error has made the wall's own cells unoccupied (see
:class:`~stages.discovery_params.DiscoveryParams` for the measured cost of each).
``hit_since[c]`` is the first scan with a reading in ``c``; at scan ``t`` a neighbour ``n``
withholds the label while ``hit_since[n] < t ≤ free_since[n]``.

``transient_since[c]`` (the latest ``free_since`` over the neighbourhood) is kept up to date as
cells become unoccupied, so labelling a reading costs two look-ups; with ``rim_of_hits`` the
readings that this literal test leaves in the rim (a small share) are checked against their
neighbours' ``hit_since`` and ``free_since``.

Grid label codes: :data:`UNKNOWN` (never unoccupied and not more likely occupied than free: never
updated or barely seen), :data:`PERMANENT`, :data:`TRANSIENT`, :data:`RIM` (unoccupied once, but a
neighbour never was).

Readings (§4.2.1)
-----------------
A reading is labelled by the cell its real-valued endpoint falls in: :data:`STATIC` in a
permanent cell (a never-updated cell counts as permanent: it has never been unoccupied),
:data:`DYNAMIC` in a transient cell, :data:`NEITHER` in a rim cell, :data:`NO_RETURN` for +inf.
*Online* (the thesis's semantics, our default): scan ``t``'s readings are labelled with the grid
as it stood just before scan ``t``'s own update, i.e. after scans ``0 .. t−1``; so an object placed
where the robot saw empty floor is dynamic from its very first scan, and a reading can never make
its own cell transient. *Hindsight* (a named extra): every reading is labelled with the final
grid.

How it is computed
------------------
Scans are processed ``batch_scans`` at a time, vectorised over beams and scans: all beams of the
batch are walked at once; a cell whose log-odds already sit at ``l_min`` and that no beam of the
batch ends in can only receive no-op free updates, so only the other cells visited (the
"interesting" ones) are updated, exactly and in scan order, with a (scans × cells) event matrix.
Memory is the grid (about 15 bytes per cell) plus one batch.

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor
Experience*, PhD thesis, §4.2.1 (individuation, Fig. 4.1), §5.6 (grid resolution).
H. Moravec and A. Elfes, "High resolution maps from wide angle sonar", ICRA 1985 (log-odds grids).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .discovery_params import DiscoveryParams, logit
from .errors import InputError

#: log-odds are stored as int16 multiples of this (exact, batch-independent arithmetic)
LOG_ODDS_UNIT = 1e-3
#: ``free_since`` of a cell that has never been unoccupied
NEVER = np.iinfo(np.int32).max

# grid cell labels
UNKNOWN, PERMANENT, TRANSIENT, RIM = 0, 1, 2, 3
# reading labels
NO_RETURN, NEITHER, STATIC, DYNAMIC = -1, 0, 1, 2

_SENTINEL = np.int16(np.iinfo(np.int16).max)   # marks the batch's end cells while filtering
_MARGIN = 2                                     # cells beyond the farthest reach (room for the rim test)


# ---------------------------------------------------------------------------------------------
# geometry of the grid


@dataclass(frozen=True)
class GridSpec:
    """Where the grid lies: cell side (m), the map position of cell (0, 0)'s lower-left corner (m),
    and the number of rows (along y) and columns (along x)."""

    resolution: float
    origin_x: float
    origin_y: float
    rows: int
    cols: int

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    @classmethod
    def covering(cls, x_lo: float, x_hi: float, y_lo: float, y_hi: float, reach: float,
                 resolution: float, max_cells: int, margin: int = _MARGIN) -> GridSpec:
        """The grid holding every point within ``reach`` (m) of the box ``[x_lo, x_hi] × [y_lo, y_hi]``
        (the laser's positions), plus a margin of ``margin`` cells (at least the rim width + 1)."""
        res = float(resolution)
        ox = math.floor((x_lo - reach) / res - margin) * res
        oy = math.floor((y_lo - reach) / res - margin) * res
        cols = int(math.ceil((x_hi + reach - ox) / res)) + margin + 1
        rows = int(math.ceil((y_hi + reach - oy) / res)) + margin + 1
        if rows * cols > max_cells:
            raise InputError(
                f"the grid would have {rows} × {cols} = {rows * cols:,} cells (laser path "
                f"{x_hi - x_lo:.1f} m × {y_hi - y_lo:.1f} m ± {reach:.1f} m range at {res} m), more than "
                f"max_cells = {max_cells:,}; raise max_cells or the resolution")
        return cls(res, ox, oy, rows, cols)

    def grid_coords(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous cell coordinates (u along columns, v along rows) of map points."""
        inv = 1.0 / self.resolution
        return (np.asarray(x) - self.origin_x) * inv, (np.asarray(y) - self.origin_y) * inv

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat cell index of map points (int64); points outside the grid give −1."""
        u, v = self.grid_coords(x, y)
        with np.errstate(invalid="ignore"):
            iu = np.floor(u)
            iv = np.floor(v)
            inside = (iu >= 0) & (iu < self.cols) & (iv >= 0) & (iv < self.rows)
        out = np.full(np.shape(u), -1, dtype=np.int64)
        out[inside] = iv[inside].astype(np.int64) * self.cols + iu[inside].astype(np.int64)
        return out

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x (cols,) and y (rows,) of the cell centres."""
        r = self.resolution
        return (self.origin_x + (np.arange(self.cols) + 0.5) * r,
                self.origin_y + (np.arange(self.rows) + 0.5) * r)


# ---------------------------------------------------------------------------------------------
# beams of a batch of scans


@dataclass
class ScanBatch:
    """The beams of ``B`` consecutive scans in the map frame (M beams in all, scan-major).

    ``scan_index`` (B,) rows of the scan table; per beam: ``scan`` (M,) position in the batch,
    ``beam`` (M,) beam index within its scan, ``r`` (M,) range (m, +inf none), ``hit`` (M,) a usable
    return, ``x``, ``y`` (M,) the endpoint in the map (m; for a no-return beam the point at the
    scan's range_max, NaN if that is unknown), ``offsets`` (B+1,) first beam of each scan.
    ``pose`` (B, 3) the laser's pose per scan, ``angle_min``, ``angle_increment`` (B,) rad,
    ``range_max`` (B,) m (NaN unknown).
    """

    scan_index: np.ndarray
    time_ns: np.ndarray
    pose: np.ndarray
    angle_min: np.ndarray
    angle_increment: np.ndarray
    range_max: np.ndarray
    offsets: np.ndarray
    scan: np.ndarray
    beam: np.ndarray
    r: np.ndarray
    hit: np.ndarray
    x: np.ndarray
    y: np.ndarray

    @property
    def n_scans(self) -> int:
        return len(self.scan_index)

    @property
    def n_beams(self) -> int:
        return len(self.r)

    def slice(self, a: int, b: int) -> ScanBatch:
        """Scans ``a .. b−1`` of the batch."""
        o0, o1 = int(self.offsets[a]), int(self.offsets[b])
        return ScanBatch(self.scan_index[a:b], self.time_ns[a:b], self.pose[a:b], self.angle_min[a:b],
                         self.angle_increment[a:b], self.range_max[a:b],
                         self.offsets[a:b + 1] - o0, self.scan[o0:o1] - a, self.beam[o0:o1],
                         self.r[o0:o1], self.hit[o0:o1], self.x[o0:o1], self.y[o0:o1])


def scan_batch(first_index: int, time_ns: np.ndarray, pose_x: np.ndarray, pose_y: np.ndarray,
               pose_theta: np.ndarray, angle_min: np.ndarray, angle_increment: np.ndarray,
               range_max: np.ndarray, ranges: np.ndarray, offsets: np.ndarray,
               reach: float = math.inf) -> ScanBatch:
    """Beams of ``B`` scans from scan-table columns: per scan arrays (B,), the ranges of all scans
    concatenated (M,) and their offsets (B+1,). Works for any beam count per scan, any field of
    view and a negative ``angle_increment``.

    Beam ``i`` of scan ``s`` points at ``pose_theta[s] + angle_min[s] + i · angle_increment[s]``; its
    endpoint is the laser position plus ``r`` along it. A beam is a *hit* when its range is finite,
    non-negative and at most its scan's range_max (``reach`` when range_max is unknown).
    """
    B = len(time_ns)
    offsets = np.asarray(offsets, dtype=np.int64)
    offsets = offsets - offsets[0]
    lens = np.diff(offsets)
    M = int(offsets[-1])
    r = np.asarray(ranges, dtype=np.float64)
    scan = np.repeat(np.arange(B, dtype=np.int32), lens)
    beam = (np.arange(M, dtype=np.int64) - np.repeat(offsets[:-1], lens)).astype(np.int32)
    rmax = np.asarray(range_max, dtype=np.float64)
    rmax_eff = np.where(np.isfinite(rmax) & (rmax > 0), rmax, reach)
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(r) & (r >= 0) & (r <= rmax_eff[scan])
    a0 = np.asarray(angle_min, dtype=np.float64)
    inc = np.asarray(angle_increment, dtype=np.float64)
    th = np.asarray(pose_theta, dtype=np.float64)
    px = np.asarray(pose_x, dtype=np.float64)
    py = np.asarray(pose_y, dtype=np.float64)
    # the far point of a no-return beam is at range_max (NaN when unknown: not traced)
    # and a NaN range is no reading at all: its endpoint NaN, not traced
    rr = np.where(hit, r, np.where(np.isfinite(rmax), rmax, np.nan)[scan])
    rr[np.isnan(r)] = np.nan
    if B and np.all(lens == lens[0]) and np.all(a0 == a0[0]) and np.all(inc == inc[0]):
        # one laser geometry: rotate a table of beam directions instead of B·n cos/sin
        n = int(lens[0])
        ang = a0[0] + np.arange(n) * inc[0]
        ca, sa = np.cos(ang), np.sin(ang)
        ct, st = np.cos(th), np.sin(th)
        cb = (ct[:, None] * ca[None, :] - st[:, None] * sa[None, :]).reshape(-1)
        sb = (st[:, None] * ca[None, :] + ct[:, None] * sa[None, :]).reshape(-1)
    else:
        ang = th[scan] + a0[scan] + beam * inc[scan]
        cb, sb = np.cos(ang), np.sin(ang)
    x = px[scan] + rr * cb
    y = py[scan] + rr * sb
    pose = np.stack([px, py, th], axis=1) if B else np.zeros((0, 3))
    return ScanBatch(np.arange(first_index, first_index + B, dtype=np.int64),
                     np.asarray(time_ns, dtype=np.int64), pose, a0, inc, rmax, offsets, scan, beam, r, hit, x, y)


def scan_batch_from_arrays(poses: Any, ranges: Any, angle_min: float, angle_increment: float,
                           range_max: float, first_index: int = 0, time_ns: Any = None) -> ScanBatch:
    """Convenience for tests and scripts: ``poses`` (B, 3), ``ranges`` (B, n), one laser geometry."""
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    R = np.asarray(ranges, dtype=np.float64).reshape(len(P), -1)
    B, n = R.shape
    t = np.arange(B, dtype=np.int64) * 83_333_333 if time_ns is None else np.asarray(time_ns, np.int64)
    return scan_batch(first_index, t, P[:, 0], P[:, 1], P[:, 2], np.full(B, angle_min),
                      np.full(B, angle_increment), np.full(B, range_max), R.reshape(-1),
                      np.arange(B + 1) * n, reach=range_max)


# ---------------------------------------------------------------------------------------------
# traversal


@dataclass
class Walk:
    """The cells visited by a set of beams: ``cells`` (N,) int32 in runs, one run per beam; run ``j``
    belongs to beam ``run_beam[j]`` (an index into the walk's input) and owns
    ``cells[starts[j] : starts[j + 1]]``."""

    cells: np.ndarray
    run_beam: np.ndarray
    starts: np.ndarray

    def beam_of(self, visit: np.ndarray) -> np.ndarray:
        """The beam of each visit index."""
        return self.run_beam[np.searchsorted(self.starts, visit, side="right") - 1]

    def tag_of(self, visit: np.ndarray, tag: np.ndarray) -> np.ndarray:
        """``tag[beam_of(visit)]`` for a per-beam ``tag`` (such as the scan) that changes rarely
        along the runs: looked up in the (short) table of runs of equal tag."""
        t = tag[self.run_beam]
        if len(t) == 0:
            return np.zeros(len(visit), dtype=tag.dtype)
        head = np.concatenate([[0], np.flatnonzero(t[1:] != t[:-1]) + 1])
        return t[head][np.searchsorted(self.starts[head], visit, side="right") - 1]


def dda_walk(u0: np.ndarray, v0: np.ndarray, u1: np.ndarray, v1: np.ndarray, cols: int,
             drop_last: np.ndarray | None = None) -> Walk:
    """Cells of the segments ``(u0, v0) → (u1, v1)`` (continuous cell coordinates, all ≥ 0) on a
    grid of ``cols`` columns: per segment one cell per column crossed along its major axis (per row
    for a steep segment): the start cell, the cell holding the segment's point on each
    intermediate column's centre line, and the end cell, which is left out where ``drop_last``
    (bool per segment) is set. Vectorised over segments; about a dozen array passes per cell.
    """
    u0 = np.asarray(u0, dtype=np.float64)
    v0 = np.asarray(v0, dtype=np.float64)
    u1 = np.asarray(u1, dtype=np.float64)
    v1 = np.asarray(v1, dtype=np.float64)
    du, dv = u1 - u0, v1 - v0
    xmaj = np.abs(du) >= np.abs(dv)
    # major axis a, minor axis b
    a0 = np.where(xmaj, u0, v0)
    b0 = np.where(xmaj, v0, u0)
    da = np.where(xmaj, du, dv)
    db = np.where(xmaj, dv, du)
    ia0 = a0.astype(np.int64)
    ia1 = np.where(xmaj, u1, v1).astype(np.int64)
    ib0 = b0.astype(np.int32)
    ib1 = np.where(xmaj, v1, u1).astype(np.int32)
    neg = ia1 < ia0
    n = np.abs(ia1 - ia0) + 1
    keep_last = np.ones(len(n), dtype=bool) if drop_last is None else ~np.asarray(drop_last, dtype=bool)
    m = n - ~keep_last      # cells walked
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(da != 0, db / da, 0.0)
    # the minor coordinate on column k's centre line is c + k·e (k = 0 .. n−1 along the beam)
    c = b0 + (ia0 + 0.5 - a0) * slope
    e = np.where(neg, -slope, slope)
    # families (major axis, direction), so that no per-visit sign or axis arrays are needed
    fam = (~xmaj).astype(np.int8) * 2 + neg
    order = np.argsort(fam, kind="stable")
    fb = np.searchsorted(fam[order], np.arange(5))
    counts = m[order]
    starts = np.zeros(len(order) + 1, dtype=np.int64)
    np.cumsum(counts, out=starts[1:])
    cells = np.empty(int(starts[-1]), dtype=np.int32)
    for f in range(4):
        sel = order[fb[f]:fb[f + 1]]
        if len(sel) == 0:
            continue
        lo, hi = int(starts[fb[f]]), int(starts[fb[f + 1]])
        nn = m[sel]
        gst = (starts[fb[f]:fb[f + 1]] - lo).astype(np.int32)
        k = np.arange(hi - lo, dtype=np.int32)
        k -= np.repeat(gst, nn)
        vb = np.repeat(e[sel], nn)
        vb *= k
        vb += np.repeat(c[sel], nn)
        ib = vb.astype(np.int32)
        some = nn > 0
        ib[gst[some]] = ib0[sel][some]
        kl = keep_last[sel]
        ib[(gst + (nn - 1).astype(np.int32))[kl]] = ib1[sel][kl]
        ia = np.repeat(ia0[sel].astype(np.int32), nn)
        if f % 2 == 0:
            ia += k
        else:
            ia -= k
        out = cells[lo:hi]
        if f < 2:       # x-major: a = column, b = row
            np.multiply(ib, cols, out=out)
            out += ia
        else:           # y-major: a = row, b = column
            np.multiply(ia, cols, out=out)
            out += ib
    return Walk(cells, order, starts)


# ---------------------------------------------------------------------------------------------
# the grid and its update


@dataclass(frozen=True)
class _Quantised:
    l_free: int
    l_occ: int
    l_min: int
    l_max: int
    thr: int          # unoccupied iff L < thr

    @classmethod
    def of(cls, p: DiscoveryParams) -> _Quantised:
        q = lambda v: int(round(v / LOG_ODDS_UNIT))  # noqa: E731
        thr = math.ceil(logit(p.p_free) / LOG_ODDS_UNIT)  # L·unit < logit(p_free)  ⇔  L < thr
        return cls(q(p.l_free), q(p.l_occ), q(p.l_min), q(p.l_max), thr)


def transient_since(free_since: np.ndarray, rim: bool, width: int = 1) -> np.ndarray:
    """Per cell of a (rows, cols) ``free_since`` grid, the first scan after which the cell was
    transient: its own ``free_since``, or with ``rim`` the latest ``free_since`` within ``width``
    cells (a separable max filter; cells beyond the border count as never unoccupied)."""
    f = np.asarray(free_since, dtype=np.int32)
    if not rim:
        return f
    R, C = f.shape
    pad = np.full((R + 2 * width, C), NEVER, dtype=np.int32)
    pad[width:width + R] = f
    m = f.copy()
    for d in range(2 * width + 1):
        np.maximum(m, pad[d:d + R], out=m)
    pad = np.full((R, C + 2 * width), NEVER, dtype=np.int32)
    pad[:, width:width + C] = m
    out = m.copy()
    for d in range(2 * width + 1):
        np.maximum(out, pad[:, d:d + C], out=out)
    return out


def _dilate(mask: np.ndarray, width: int) -> np.ndarray:
    """Boolean (rows, cols) mask grown by ``width`` cells (Chebyshev distance; a separable max filter)."""
    m = np.asarray(mask, dtype=bool)
    R, C = m.shape
    pad = np.zeros((R + 2 * width, C), dtype=bool)
    pad[width:width + R] = m
    a = m.copy()
    for d in range(2 * width + 1):
        a |= pad[d:d + R]
    pad = np.zeros((R, C + 2 * width), dtype=bool)
    pad[:, width:width + C] = a
    out = a.copy()
    for d in range(2 * width + 1):
        out |= pad[:, d:d + C]
    return out


def cell_labels(free_since: np.ndarray, known: np.ndarray, rim: bool, width: int = 1, before: int = NEVER,
                transient: np.ndarray | None = None, hit_since: np.ndarray | None = None) -> np.ndarray:
    """Grid labels (same shape as ``free_since``) as the grid stood before scan ``before``:
    :data:`UNKNOWN` where not ``known``, else :data:`PERMANENT`, :data:`TRANSIENT` or :data:`RIM`.
    With ``hit_since`` (``rim_of_hits``, see the module docstring) only neighbours hit and not yet
    unoccupied before ``before`` hold the rim."""
    tf = np.asarray(free_since)
    if rim and hit_since is not None:
        hs = np.asarray(hit_since).reshape(tf.shape)
        held = _dilate((hs < before) & (tf >= before), width)
        lab = np.where(tf >= before, PERMANENT, np.where(held, RIM, TRANSIENT)).astype(np.int8)
    else:
        tt = transient_since(tf, rim, width) if transient is None else np.asarray(transient).reshape(tf.shape)
        lab = np.where(tf >= before, PERMANENT, np.where(tt < before, TRANSIENT, RIM)).astype(np.int8)
    lab[~np.asarray(known, dtype=bool)] = UNKNOWN
    return lab


class OccupancyGrid:
    """The grid's state: ``log_odds`` (int16, units of :data:`LOG_ODDS_UNIT`), ``free_since`` (int32,
    first scan after which the cell was unoccupied, :data:`NEVER`), ``hit_since`` (int32, the first
    scan with a reading in the cell, :data:`NEVER`), ``seen`` (bool), all flat (rows·cols,), row-major."""

    def __init__(self, spec: GridSpec) -> None:
        self.spec = spec
        self.log_odds = np.zeros(spec.n_cells, dtype=np.int16)
        self.free_since = np.full(spec.n_cells, NEVER, dtype=np.int32)
        self.hit_since = np.full(spec.n_cells, NEVER, dtype=np.int32)
        self.seen = np.zeros(spec.n_cells, dtype=bool)

    def log_odds_float(self) -> np.ndarray:
        """Log-odds (rows, cols) float32."""
        return (self.log_odds.astype(np.float32) * np.float32(LOG_ODDS_UNIT)).reshape(self.spec.rows, self.spec.cols)

    def probability(self) -> np.ndarray:
        """Occupancy probability (rows, cols) float32."""
        return (1.0 / (1.0 + np.exp(-self.log_odds_float()))).astype(np.float32)

    def transient_since(self, rim: bool, width: int = 1) -> np.ndarray:
        """Per cell (flat), the first scan after which the cell was transient (:data:`NEVER`)."""
        f = self.free_since.reshape(self.spec.rows, self.spec.cols)
        return transient_since(f, rim, width).reshape(-1)

    def labels(self, rim: bool, before: int = NEVER, width: int = 1,
               transient_since: np.ndarray | None = None, of_hits: bool = False) -> np.ndarray:
        """Cell labels (rows, cols) int8 of the grid as it stood before scan ``before`` (the final
        grid by default): :data:`UNKNOWN`, :data:`PERMANENT`, :data:`TRANSIENT`, :data:`RIM`.
        ``of_hits``: only neighbours that readings have ended in hold the rim (``rim_of_hits``, see
        the module docstring).

        A cell that has never been unoccupied is *unknown* unless it is now more likely occupied
        than free (``L > 0``): never updated, or only seen through a few times, too few to be
        unoccupied. (Readings in such a cell are static all the same: it has never been unoccupied.)
        ``known`` is judged on the current log-odds, so an earlier ``before`` is approximate there."""
        shape = (self.spec.rows, self.spec.cols)
        known = self.seen & ((self.log_odds > 0) | (self.free_since != NEVER))
        return cell_labels(self.free_since.reshape(shape), known.reshape(shape), rim, width, before,
                           transient_since, self.hit_since if of_hits else None)


class BackgroundModel:
    """The occupancy grid updated scan by scan (batch by batch), and the labelling of readings.

    ``update(batch)`` applies every scan of the batch in order; ``label(batch)`` labels the batch's
    readings with the grid as it stood before each reading's scan (call it after ``update`` of the
    same batch: ``free_since`` holds exact scan indices, so the order within a batch is kept).
    """

    def __init__(self, spec: GridSpec, params: DiscoveryParams) -> None:
        self.spec = spec
        self.params = params
        self.grid = OccupancyGrid(spec)
        self.q = _Quantised.of(params)
        self._pos = np.zeros(spec.n_cells, dtype=np.int32)   # scratch for deduplication
        c, w = spec.cols, params.rim_width
        if spec.rows <= 4 * w + 3 or spec.cols <= 4 * w + 3:
            raise InputError(f"a grid of {spec.rows} × {spec.cols} cells is too small for rim_width {w}")
        self._nbr = np.array([dr * c + dc for dr in range(-w, w + 1) for dc in range(-w, w + 1)],
                             dtype=np.int64)
        self._border = 2 * w + 1 if params.rim else 1   # room for the neighbourhoods of the rim
        self._lut = np.array([0, self.q.l_free, self.q.l_occ], dtype=np.int32)
        # per cell, the first scan after which it was transient (the rim's max over the
        # neighbourhood of free_since), kept up to date as cells become unoccupied
        self.transient_since = (np.full(spec.n_cells, NEVER, dtype=np.int32) if params.rim
                                else self.grid.free_since)
        self.scans_done = 0

    # -- update

    def update(self, batch: ScanBatch) -> None:
        """Apply the batch's scans to the grid, in order (exact; see the module docstring)."""
        B = batch.n_scans
        if B == 0:
            return
        spec, q, g = self.spec, self.q, self.grid
        L = g.log_odds
        # beams walked: hits, and no-returns with a known far point (cut to no_return_range)
        walked = batch.hit | (self.params.free_on_no_return & np.isfinite(batch.x))
        scan_w = batch.scan[walked]
        hit_w = batch.hit[walked]
        px, py = batch.pose[scan_w, 0], batch.pose[scan_w, 1]
        xe, ye = batch.x[walked], batch.y[walked]
        if not hit_w.all():
            rm = batch.range_max[scan_w]
            with np.errstate(invalid="ignore", divide="ignore"):
                f = np.where(hit_w, 1.0, np.minimum(1.0, self.params.no_return_range / rm))
            xe, ye = px + (xe - px) * f, py + (ye - py) * f
        u1, v1 = spec.grid_coords(xe, ye)
        u0, v0 = spec.grid_coords(px, py)
        if len(u1):
            lo, hi_u, hi_v = self._border, spec.cols - self._border, spec.rows - self._border
            if u1.min() < lo or v1.min() < lo or u1.max() >= hi_u or v1.max() >= hi_v:
                raise InputError(
                    f"scans {batch.scan_index[0]}..{batch.scan_index[-1]}: beam endpoints beyond the grid "
                    f"[{spec.origin_x:.2f}, {spec.origin_x + spec.cols * spec.resolution:.2f}] × "
                    f"[{spec.origin_y:.2f}, {spec.origin_y + spec.rows * spec.resolution:.2f}] m less "
                    f"{self._border} cells (its extent must cover every pose ± the longest range)")
        end_cell = (v1[hit_w].astype(np.int32) * spec.cols + u1[hit_w].astype(np.int32))
        end_scan = scan_w[hit_w]
        # a hit's own end cell needs no visit: its occupied update wins within the scan
        walk = dda_walk(u0, v0, u1, v1, spec.cols, drop_last=hit_w)
        # a cell at l_min that no beam of the batch ends in can only get no-op free updates: keep
        # the other visited cells (the end cells are marked for the test)
        saved = L[end_cell]
        L[end_cell] = _SENTINEL
        vis = np.flatnonzero(np.take(L, walk.cells) != q.l_min)
        L[end_cell] = saved
        free_cell = walk.cells[vis]
        free_scan = walk.tag_of(vis, scan_w)
        # compact ids of the cells involved (deduplicated without sorting)
        allc = np.concatenate([free_cell, end_cell])
        pos = self._pos
        ar = np.arange(len(allc), dtype=np.int32)
        pos[allc] = ar
        uniq = allc[pos[allc] == ar]
        pos[uniq] = np.arange(len(uniq), dtype=np.int32)
        cid = pos[allc]
        K = len(uniq)
        # event matrix: 1 = passed through, 2 = ended in (written last: it wins within a scan)
        E = np.zeros((B, K), dtype=np.int8)
        E[free_scan, cid[:len(free_cell)]] = 1
        E[end_scan, cid[len(free_cell):]] = 2
        D = self._lut[E]
        # X[s] = the cells' log-odds after scan s; each update is a clamp of L + D (an occupied
        # update cannot fall below l_min nor a free one rise above l_max, so one clip serves both)
        X = np.empty((B, K), dtype=np.int32)
        L_old = L[uniq]
        prev = L_old.astype(np.int32)
        for s in range(B):
            x = X[s]
            np.add(prev, D[s], out=x)
            np.maximum(x, q.l_min, out=x)
            np.minimum(x, q.l_max, out=x)
            prev = x
        # the first scan with a reading in each end cell not hit before (few, once the grid has seen
        # its surroundings)
        fresh = np.flatnonzero(np.take(g.hit_since, end_cell) == NEVER)
        if len(fresh):
            np.minimum.at(g.hit_since, end_cell[fresh], (int(batch.scan_index[0]) + end_scan[fresh]).astype(np.int32))
        tf = g.free_since[uniq]
        new = np.flatnonzero(tf == NEVER)
        if len(new):
            below = X[:, new] < q.thr
            first = np.argmax(below, axis=0)
            hit_any = below[first, np.arange(len(new))]
            tf[new[hit_any]] = int(batch.scan_index[0]) + first[hit_any]
        L[uniq] = X[-1].astype(np.int16)
        g.free_since[uniq] = tf
        g.seen[uniq] = True
        if self.params.rim and len(new):
            self._rim_update(uniq[new[hit_any]])
        self.scans_done = int(batch.scan_index[-1]) + 1

    def _rim_update(self, newly: np.ndarray) -> None:
        """Recompute ``transient_since`` around cells that have just become unoccupied."""
        if len(newly) == 0:
            return
        near = (newly[:, None].astype(np.int64) + self._nbr[None, :]).reshape(-1)
        pos = self._pos
        ar = np.arange(len(near), dtype=np.int32)
        pos[near] = ar
        near = near[pos[near] == ar]
        f = self.grid.free_since
        self.transient_since[near] = np.take(f, near[:, None] + self._nbr[None, :]).max(axis=1)

    # -- labelling

    def label_cells(self, cells: np.ndarray, scan: np.ndarray | int) -> np.ndarray:
        """Reading labels (int8) of endpoints in ``cells`` (flat, at least ``rim_width`` cells inside
        the grid's border) read at ``scan`` (a scan index per reading, or :data:`NEVER` for the final
        grid): STATIC in a permanent cell, DYNAMIC in a transient one, else NEITHER."""
        cells = np.asarray(cells)
        s = np.asarray(scan, dtype=np.int64)
        tf = np.take(self.grid.free_since, cells)
        tt = np.take(self.transient_since, cells)
        out = np.where(tf >= s, STATIC, NEITHER).astype(np.int8)
        out[tt < s] = DYNAMIC
        if self.params.rim and self.params.rim_of_hits:
            # the literal test left these in the rim: held only by a neighbour hit and not yet
            # unoccupied before the reading's scan
            k = np.flatnonzero(out == NEITHER)
            if len(k):
                nb = cells[k].astype(np.int64)[:, None] + self._nbr[None, :]
                sk = np.broadcast_to(s, out.shape)[k][:, None]
                held = ((np.take(self.grid.hit_since, nb) < sk) & (np.take(self.grid.free_since, nb) >= sk)).any(axis=1)
                out[k[~held]] = DYNAMIC
        return out

    def cell_labels(self, before: int = NEVER) -> np.ndarray:
        """Cell labels (rows, cols) int8 of the grid as it stood before scan ``before`` (the final
        grid by default), with this model's rim parameters (:meth:`OccupancyGrid.labels`)."""
        p = self.params
        return self.grid.labels(p.rim, before=before, width=p.rim_width, transient_since=self.transient_since,
                                of_hits=p.rim_of_hits)

    def label(self, batch: ScanBatch, hindsight: bool = False) -> np.ndarray:
        """Labels (M,) int8 of the batch's readings (:data:`NO_RETURN` for beams without a usable
        return): online, with the grid as it stood before each reading's scan was applied (call
        after :meth:`update` of the same batch), or with the grid as it stands now (``hindsight``)."""
        out = np.full(batch.n_beams, NO_RETURN, dtype=np.int8)
        h = np.flatnonzero(batch.hit)
        if len(h):
            u, v = self.spec.grid_coords(batch.x[h], batch.y[h])
            cells = v.astype(np.int64) * self.spec.cols + u.astype(np.int64)
            scan = NEVER if hindsight else batch.scan_index[batch.scan[h]]
            out[h] = self.label_cells(cells, scan)
        return out
