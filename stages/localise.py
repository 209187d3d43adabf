"""Scan-to-map pose refinement: each scan's laser pose corrected against a map of the log's own scans.

Why (ours)
----------
The thesis's robot takes its pose from a SLAM module whose "translation can be off by a few
centimetres" (§5.5.1); the simulator reproduces that (``simulator.localisation``: σ = 4 cm per axis,
correlated over τ = 5 s, and 0.5° of heading). Every later stage puts readings into the map through
that pose, so the snapshots of one object taken seconds apart are offset from each other by a few
cm. ε of d_D (0.10 m) reads those offsets as shape: on the ``discovery_pairs`` logs a second
instance of a known kind was given a new class in 6 of 16 cases (d_C 0.34–0.41 against δ_C = 0.33),
while the same logs simulated without localisation error recognised all 15 (d_C ≤ 0.21).

A laser scan also sees the walls and the furniture, and those lie still. The error of one pose is
independent enough of the others' (it decorrelates within seconds) that the readings of the whole
log, each put into the map through its own pose, pile up into a surface blurred by the error but
centred on the truth. Matching each scan to that surface's centre line recovers most of its own
pose error (on ``discovery_pairs`` seed 1: translation error rms 5.5 → 1.1 cm, heading σ 0.49° →
0.09°).

How
---
1. **The map** (:class:`MapAccumulator`, streaming: its memory grows with the area seen, not with
   the log's length). Every finite reading below ``range_max`` of every scan, in the map frame
   through the scan's pose, is counted in a ``voxel`` grid with the sum of its coordinates; a cell
   of at least ``min_count`` readings is a map point at its readings' mean.
2. **The surface** (:func:`build_surface`). For each map point, the count-weighted mean and
   covariance of the map points within ``normal_radius``; the smaller eigenvector is the surface's
   normal there. A point whose neighbourhood is not thin (smaller eigenvalue above ``planarity``
   times the larger: a corner, a leg, clutter) gets no normal and is never matched. The point is
   moved along its normal onto the neighbourhood's mean: the centre line of the blurred surface
   (point-to-plane ICP against the blurred points themselves pulls nowhere, since any offset within
   the blur finds a point at zero distance).
3. **The refinement** (:func:`refine_poses`, vectorised over the scans of a batch and their
   readings). Gauss–Newton on the maximum a posteriori pose: the point-to-plane residuals of the
   scan's readings within ``gate`` of a surface point (σ ``sigma_match``, Huber-weighted beyond
   ``huber`` so a reading of a passer-by or of a moved object counts little), and the source's pose
   as the prior (σ ``trans_sigma`` per axis, ``heading_sigma``). Where the scan barely constrains a
   direction (a corridor's long axis, a scan seeing one wall) the prior keeps the source's pose in
   it (``degenerate_ratio``). A scan with fewer than ``min_matches`` matched readings keeps its
   pose. The refined heading is wrapped into (−π, π].

The refinement is a step of ingest (``IngestParams.refine_poses = "map"``; off by default). The
scan table's ``pose_*`` columns then hold the refined poses (the source's are in the log); its
metadata's ``report.refined`` records the shifts, and for a simulated log the error against the
true pose before and after. A fixed laser (``pose = "static:..."``) is not refined: it has no pose
error (a note says so when the refinement was asked for).

References
----------
P. J. Besl, N. D. McKay, "A method for registration of 3-D shapes", IEEE PAMI 14(2), 1992 (ICP).
Y. Chen, G. Medioni, "Object modelling by registration of multiple range images", Image and Vision
Computing 10(3), 1992 (point-to-plane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .params import field, validate

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


MAX_LOOKUP_CELLS = 2_000_000
"""Cells of :class:`NearestGrid` at most (its build holds ~25 bytes a cell for a moment: ~50 MB)."""

PAIRS_PER_CHUNK = 200_000
"""Neighbour pairs :func:`build_surface` handles at once (2,000,000 Python neighbour lists made the
Freiburg CARMEN log's ingest peak at 577 MB, 200,000 at 350 MB; the pairs are arrays now)."""


@dataclass(frozen=True)
class RefineParams:
    """Parameters of the scan-to-map refinement (ours; the thesis takes the SLAM pose as it is)."""

    voxel: float = field(0.02, unit="m", lo=0.002, hi=1.0,
                         doc="cell of the map's reading counts (twice the laser's 1 cm precision)")
    min_count: int = field(3, unit="readings", lo=1, hi=1_000_000,
                           doc="a cell with fewer readings is no map point (a passer-by's trail is sparse)")
    normal_radius: float = field(0.2, unit="m", lo=0.01, hi=5.0,
                                 doc="neighbourhood of a map point for its normal and centre line (several "
                                     "times the blur of the pose error, σ 4 cm)")
    planarity: float = field(0.35, unit="", lo=0.0, hi=1.0,
                             doc="a map point has a normal when the smaller eigenvalue of its "
                                 "neighbourhood's covariance is below this times the larger")
    gate: float = field(0.12, unit="m", lo=0.005, hi=5.0,
                        doc="a reading is matched to a surface point within this (three σ of the pose error)")
    huber: float = field(0.02, unit="m", lo=0.001, hi=5.0,
                         doc="residuals beyond this are down-weighted (Huber)")
    sigma_match: float = field(0.015, unit="m", lo=1e-4, hi=1.0,
                               doc="σ of a matched reading's point-to-plane residual (range noise and what "
                                   "is left of the surface's blur)")
    trans_sigma: float = field(0.04, unit="m", lo=1e-4, hi=10.0,
                               doc="σ per axis of the source's translation error: the prior (SPEC §0: "
                                   "0.03–0.05 m; the simulator's trans_sigma)")
    heading_sigma: float = field(0.5, unit="deg", lo=1e-3, hi=45.0,
                                 doc="σ of the source's heading error: the prior (the simulator's heading_sigma)")
    iterations: int = field(10, unit="", lo=1, hi=100, doc="Gauss–Newton iterations at most")
    min_matches: int = field(10, unit="readings", lo=3, hi=100_000,
                             doc="a scan with fewer matched readings keeps the source's pose")
    degenerate_ratio: float = field(0.005, unit="", lo=0.0, hi=1.0,
                                    doc="a direction of the pose whose information from the readings is below "
                                        "this share of the best-constrained direction's is left to the prior "
                                        "(0: none is). A corridor seen without its ends gives 0.002 along it; "
                                        "on discovery_pairs seed 1, 0.005 changes no pose measurably and 0.01 "
                                        "already leaves some scans' weak directions at the source's error")
    lever: float = field(1.0, unit="m", lo=0.01, hi=100.0,
                         doc="the heading's scale against the translation when directions are compared "
                             "(a turn of 1 rad as a shift of this many metres)")

    def __post_init__(self) -> None:
        validate(self)


# ---------------------------------------------------------------------------------------------
# readings


def scan_points(pose_x: FloatArray, pose_y: FloatArray, pose_theta: FloatArray, angle_min: FloatArray,
                angle_increment: FloatArray, range_max: FloatArray, offsets: IntArray, ranges: NDArray[np.floating]
                ) -> tuple[IntArray, FloatArray, FloatArray]:
    """The usable readings of a batch of scans: ``(scan, lx, ly)``, the scan each belongs to and its
    point in the laser frame (m). Usable: finite, positive and below the scan's ``range_max``
    (ranges flat, scan ``i``'s in ``ranges[offsets[i]:offsets[i + 1]]``)."""
    n = len(offsets) - 1
    counts = np.diff(offsets)
    scan = np.repeat(np.arange(n, dtype=np.int64), counts)
    beam = np.arange(len(ranges), dtype=np.int64) - np.repeat(offsets[:-1], counts)
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0.0) & (r < np.asarray(range_max, dtype=np.float64)[scan])
    scan, beam, r = scan[ok], beam[ok], r[ok]
    a = np.asarray(angle_min, dtype=np.float64)[scan] + beam * np.asarray(angle_increment, dtype=np.float64)[scan]
    return scan, r * np.cos(a), r * np.sin(a)


def to_map(poses: FloatArray, scan: IntArray, lx: FloatArray, ly: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Laser-frame points of ``scan`` into the map through ``poses`` (n × 3: x, y, θ)."""
    c, s = np.cos(poses[scan, 2]), np.sin(poses[scan, 2])
    return poses[scan, 0] + c * lx - s * ly, poses[scan, 1] + s * lx + c * ly


# ---------------------------------------------------------------------------------------------
# the map


class MapAccumulator:
    """Reading counts and coordinate sums per ``voxel`` cell, batch by batch."""

    def __init__(self, voxel: float) -> None:
        self.voxel = voxel
        self.keys = np.zeros(0, dtype=np.int64)
        self.n = np.zeros(0, dtype=np.int64)
        self.sx = np.zeros(0)
        self.sy = np.zeros(0)

    def add(self, x: FloatArray, y: FloatArray) -> None:
        if len(x) == 0:
            return
        ix = np.floor(x / self.voxel).astype(np.int64)
        iy = np.floor(y / self.voxel).astype(np.int64)
        keys = np.concatenate([self.keys, (ix << 32) + (iy & 0xFFFFFFFF)])
        u, inv = np.unique(keys, return_inverse=True)
        ones = np.ones(len(x), dtype=np.int64)
        self.n = np.bincount(inv, np.concatenate([self.n, ones]), len(u)).astype(np.int64)
        self.sx = np.bincount(inv, np.concatenate([self.sx, x]), len(u))
        self.sy = np.bincount(inv, np.concatenate([self.sy, y]), len(u))
        self.keys = u

    def points(self, min_count: int) -> tuple[FloatArray, FloatArray]:
        """The map points (k × 2, m) and their reading counts."""
        keep = self.n >= min_count
        n = self.n[keep].astype(np.float64)
        return np.c_[self.sx[keep] / n, self.sy[keep] / n], n


@dataclass
class Surface:
    """Map points moved onto their surface's centre line, with unit normals; ``usable`` marks
    those with a normal (a thin neighbourhood)."""

    points: FloatArray
    normals: FloatArray
    usable: NDArray[np.bool_]
    lookup: NearestGrid | None

    @property
    def n_usable(self) -> int:
        return int(self.usable.sum())


@dataclass
class NearestGrid:
    """For each cell of a grid over the surface, the index of the surface point nearest to the
    cell's centre (−1 beyond ``reach``): a look-up in place of a k-d tree query per reading. On
    discovery_pairs seed 1 (5,246 scans, 0.84 M readings) the refinement took 3.8 s with
    ``cKDTree.query`` and takes 1.1 s so; with cells of half the map's ``voxel`` the error came out
    1.08 cm rms against the tree's 1.13 (cells of a whole voxel: 1.27). Coarsened when the area would
    need more than :data:`MAX_LOOKUP_CELLS` cells."""

    x0: float
    y0: float
    cell: float
    nearest: NDArray[np.int32]     # rows along y, columns along x

    @classmethod
    def build(cls, points: FloatArray, cell: float, reach: float) -> NearestGrid:
        from scipy.ndimage import distance_transform_edt

        lo, hi = points.min(axis=0) - reach, points.max(axis=0) + reach
        cell = max(cell, math.sqrt(float(np.prod(hi - lo)) / MAX_LOOKUP_CELLS))
        cols, rows = (int(v) + 1 for v in np.ceil((hi - lo) / cell))
        c = np.clip(((points[:, 0] - lo[0]) / cell).astype(np.int64), 0, cols - 1)
        r = np.clip(((points[:, 1] - lo[1]) / cell).astype(np.int64), 0, rows - 1)
        owner = np.full((rows, cols), -1, dtype=np.int32)
        owner[r, c] = np.arange(len(points), dtype=np.int32)
        dist, (ri, ci) = distance_transform_edt(owner < 0, return_indices=True)
        nearest = owner[ri, ci]
        nearest[dist * cell > reach + cell] = -1
        return cls(float(lo[0]), float(lo[1]), cell, nearest)

    def query(self, x: FloatArray, y: FloatArray) -> IntArray:
        """The surface point nearest to each (x, y)'s cell, −1 for none (or outside the grid)."""
        rows, cols = self.nearest.shape
        c = np.floor((x - self.x0) / self.cell)
        r = np.floor((y - self.y0) / self.cell)
        inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        out = np.full(len(x), -1, dtype=np.int64)
        out[inside] = self.nearest[r[inside].astype(np.int64), c[inside].astype(np.int64)]
        return out


def build_surface(points: FloatArray, counts: FloatArray, params: RefineParams) -> Surface:
    """Normals and centre-line points of the map (step 2 of the module's docstring)."""
    k = len(points)
    if k == 0:
        return Surface(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=bool), None)
    tree = cKDTree(points)
    neighbours = np.asarray(tree.query_ball_point(points, params.normal_radius, return_length=True), dtype=np.int64)
    # the moments about each point's own position (then shifted to its neighbourhood's mean), a
    # chunk of points at a time, so that memory holds at most ~PAIRS_PER_CHUNK neighbour pairs
    m = np.zeros((6, k))
    ends = np.searchsorted(np.cumsum(neighbours), np.arange(1, 1 + neighbours.sum() // PAIRS_PER_CHUNK)
                           * PAIRS_PER_CHUNK)
    for lo_, hi_ in zip(np.r_[0, ends], np.r_[ends, k]):
        if hi_ <= lo_:
            continue
        # the chunk's neighbour pairs as arrays (query_ball_point's lists are a Python object per point)
        pairs = cKDTree(points[lo_:hi_]).sparse_distance_matrix(tree, params.normal_radius, output_type="ndarray")
        i, j = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        w = counts[j]
        dx, dy = points[j, 0] - points[lo_ + i, 0], points[j, 1] - points[lo_ + i, 1]
        n_ = hi_ - lo_
        for row, v in enumerate((w, w * dx, w * dy, w * dx * dx, w * dx * dy, w * dy * dy)):
            m[row, lo_:hi_] = np.bincount(i, v, n_)
    s0 = m[0]
    ex, ey = m[1] / s0, m[2] / s0
    mx, my = points[:, 0] + ex, points[:, 1] + ey
    a = m[3] / s0 - ex * ex
    b = m[4] / s0 - ex * ey
    c = m[5] / s0 - ey * ey
    half = np.hypot(0.5 * (a - c), b)
    lo, hi = 0.5 * (a + c) - half, 0.5 * (a + c) + half
    phi = 0.5 * np.arctan2(2.0 * b, a - c)          # the major axis
    normals = np.c_[-np.sin(phi), np.cos(phi)]
    usable = (neighbours >= 4) & (hi > 0.0) & (lo < params.planarity * hi)
    off = (points[:, 0] - mx) * normals[:, 0] + (points[:, 1] - my) * normals[:, 1]
    centre = points - off[:, None] * normals
    return Surface(centre, normals, usable, NearestGrid.build(centre, 0.5 * params.voxel, params.gate))


# ---------------------------------------------------------------------------------------------
# the refinement


@dataclass
class RefineResult:
    """Refined poses (n × 3) and, per scan, the matched readings of the last iteration (0: the
    source's pose was kept)."""

    poses: FloatArray
    matched: IntArray


def refine_poses(poses: FloatArray, scan: IntArray, lx: FloatArray, ly: FloatArray, surface: Surface,
                 params: RefineParams) -> RefineResult:
    """Each scan's MAP pose given its readings ``(scan, lx, ly)`` (laser frame) and the prior
    ``poses`` (n × 3), by Gauss–Newton (step 3 of the module's docstring)."""
    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    est = poses.copy()
    matched = np.zeros(n, dtype=np.int64)
    if n == 0 or surface.lookup is None or surface.n_usable == 0:
        return RefineResult(est, matched)
    prior = np.array([params.trans_sigma, params.trans_sigma, math.radians(params.heading_sigma)]) ** -2.0
    active = np.ones(n, dtype=bool)
    w_match = params.sigma_match ** -2.0
    for _ in range(params.iterations):
        sel = active[scan]
        s, qx, qy = scan[sel], *to_map(est, scan[sel], lx[sel], ly[sel])
        j = surface.lookup.query(qx, qy)
        hit = j >= 0
        s, qx, qy, j = s[hit], qx[hit], qy[hit], j[hit]
        hit = surface.usable[j] & (np.hypot(qx - surface.points[j, 0], qy - surface.points[j, 1]) <= params.gate)
        s, qx, qy, j = s[hit], qx[hit], qy[hit], j[hit]
        nx, ny = surface.normals[j, 0], surface.normals[j, 1]
        r = (qx - surface.points[j, 0]) * nx + (qy - surface.points[j, 1]) * ny
        jt = nx * -(qy - est[s, 1]) + ny * (qx - est[s, 0])
        w = w_match / np.maximum(1.0, np.abs(r) / params.huber)
        cols = (nx, ny, jt)
        A = np.zeros((n, 3, 3))
        g = np.zeros((n, 3))
        for u in range(3):
            g[:, u] = np.bincount(s, -w * cols[u] * r, n)
            for v in range(u, 3):
                A[:, u, v] = A[:, v, u] = np.bincount(s, w * cols[u] * cols[v], n)
        cnt = np.bincount(s, minlength=n)
        go = active & (cnt >= params.min_matches)
        matched[active] = cnt[active]
        if not go.any():
            break
        A, g = A[go], g[go]
        if params.degenerate_ratio > 0.0:
            A, g = _constrained_part(A, g, params)
        dev = (est - poses)[go]
        A[:, [0, 1, 2], [0, 1, 2]] += prior
        g -= prior * dev
        step = np.linalg.solve(A, g[:, :, None])[:, :, 0]
        est[go] += step
        still = np.zeros(n, dtype=bool)
        still[np.flatnonzero(go)] = np.abs(step).max(axis=1) >= 1e-5
        active = still
    keep = matched < params.min_matches
    est[keep] = poses[keep]
    matched[keep] = 0
    est[:, 2] = np.angle(np.exp(1j * est[:, 2]))      # (−π, π], as the readers write headings
    return RefineResult(est, matched)


def _constrained_part(A: FloatArray, g: FloatArray, params: RefineParams) -> tuple[FloatArray, FloatArray]:
    """The data terms of each scan's normal equations (``A`` k × 3 × 3, ``g`` k × 3) kept only along
    the directions the readings constrain: an eigenvalue of ``A`` (in m, with the heading scaled by
    ``lever`` metres) below ``degenerate_ratio`` of the largest is a direction the scan barely sees
    (along a corridor, or along the one wall in view), and there a slight tilt of the map's normals
    would pull the pose by decimetres; along it only the prior acts (solution remapping, Zhang,
    Kaess and Singh 2016)."""
    S = np.array([1.0, 1.0, 1.0 / params.lever])
    As = A * S[None, :, None] * S[None, None, :]
    lam, V = np.linalg.eigh(As)
    keep = lam >= params.degenerate_ratio * lam[:, -1:]
    P = np.einsum("kij,kj,klj->kil", V, keep.astype(np.float64), V)   # projector onto the kept directions
    As = np.einsum("kij,kj,klj->kil", V, lam * keep, V)
    gs = np.einsum("kij,kj->ki", P, g * S)
    return As / (S[None, :, None] * S[None, None, :]), gs / S
