"""Perceptual shape models and standard shape images (thesis §4.2.3, Fig. 4.3, Fig. 4.4).

Pure core
---------
An *object snapshot* is the set of readings (map-frame endpoints, m) a tracker holds at one scan.
The perceptual *shape model* of tracker ``k`` is a subset of its past snapshots (eq. 4.1),
``M_k(t) ⊂ {T_k(t') | t' ≤ t}``. Both the detection of motion and the distinctiveness of a
snapshot use the non-symmetric dissimilarity

.. math::

    d_D(S_{new}, S_{old}) = \\frac{1}{|S_{new}|} \\sum_{s \\in S_{new}}
        \\min\\Big(1, \\frac{1}{\\epsilon} \\min_{t \\in S_{old}} \\lVert s - t \\rVert\\Big)

(:func:`d_D`). :class:`ShapeModelBuilder` updates one tracker's model snapshot by snapshot:

1. **moved** — when successive snapshots differ by more than δ_M the object has moved: the model
   is discarded and ``S_t`` starts a new one. "Differ" is taken both ways (ours, ``move_both_ways``):
   ``min(d_D(S_t, S_{t−1}), d_D(S_{t−1}, S_t)) > δ_M``. A snapshot that grows or shrinks because the
   object enters the field of view or is partly occluded is then not a move (one direction stays
   small), while a real move makes both large. On the discovery scenario this halves the false
   moves of still objects within 3 m (1.1 → 0.4 % of scans at 1–2 m) and keeps nearly as many of
   the pedestrians' steps as moves (47–77 % against 49–79 % one way). A move must then be
   *confirmed* by the scans (ours, ``move_confirm``): the current scan sees through more than
   ``incompat_fraction`` of S_{t−1}'s points (the object left that place), or the previous scan
   saw through as many of S_t's (it came to a place seen empty), judged by the two beams bracketing
   each point (``confirm_lateral`` = 0.02 m). An unconfirmed move is logged (``move-unconfirmed``)
   and the model kept. On discovery seeds 1 and 2, every one of the 9 and 13 moves d_D found for
   still objects was unconfirmed (one of them discarded a dell-box model that covered five of the
   six buckets), while 57 and 53 of the pedestrians' ~130 stayed confirmed, so their models are
   still discarded every few steps. A *break* — successive snapshots of the tracker more than
   ``successive_s`` apart (the object was out of view, or ignored) — is not judged by d_D: the
   object moved while unseen when the current scan contradicts more than ``incompat_fraction`` of
   the whole model (``discarded-moved`` with detail ``unseen``);
2. **incompatible** — every model snapshot contradicted by the full current scan is removed
   (:func:`contradicted_points`: every current beam passing within ``incompat_lateral`` of a model
   point saw beyond it, so the space where the point lay is empty now; more than
   ``incompat_fraction`` of the snapshot's points, and at least ``incompat_min_points``);
3. **added** — ``S_t`` joins the model when ``d_D(S_t, ⋃M) > δ_N`` (it is distinctive), or when
   its viewing direction falls in a pose bucket that holds no model snapshot yet (ours, below).

The thesis lists the removal last; we remove before adding so that a snapshot is judged distinctive
against points the current scan does not contradict (a model emptied by the removal takes the
current snapshot). Each snapshot's viewing direction is the bearing, in the map frame, from the
centroid of the model's points (with the new snapshot's) to the laser. The model is *complete*
when each of ``n_buckets`` (6) 60° buckets holds a snapshot (thesis footnote 3); until then it is
*amorphous*. A snapshot from an empty bucket is added even when it is not distinctive: otherwise a
model whose points already cover an outline (a round ball seen from three sides) could never become
complete, although the thesis's condition — a snapshot in every bucket — is observed. Snapshots of
fewer than ``min_snapshot_points`` points, or farther than ``max_view_range`` (3 m, median range),
are ignored: 1° beams sample a far object more sparsely than ε, so d_D mistakes resampling for
change (on the discovery scenario, successive snapshots of still objects beyond 4 m "move" in 10 %
of scans, within 1 m in 0.1 %).

Our parameter values (the thesis gives only δ_M, δ_N, δ_C and the buckets)
------------------------------------------------------------------------------
**ε = 0.10 m.** With the thesis's thresholds d_D must read a rescan of the same surface as "not
distinct" (below δ_N = 0.1) and two models of one object as "one class" (below δ_C = 0.33). Two
scans of a still recycle-bin from the same pose (range noise σ = 5 mm, 1 cm quantum) differ by
d_D = 0.11 at ε = 0.05 m, 0.056 at ε = 0.10 m; with the simulator's localisation error (σ = 4 cm
per axis, τ = 5 s) two complete models of one object are d_C = 0.36–0.48 apart at ε = 0.05 m and
0.18–0.40 (mean 0.26) at ε = 0.10 m, while ten catalogue objects stay apart (except the three
waste bins, and the dell-box and ATRV-Jr, whose outlines differ by less than ε). So ε is ten times
the sensor's precision and about twice the localisation error between views.

**Incompatibility: lateral 0.15 m, depth 0.15 m, fraction 0.25.** A model snapshot misregistered
by the localisation error (a face seen edge-on poking out of the current silhouette) must not count
as contradicted: with lateral 0.10 m, 3 of 16 simulated circlings (σ = 4 cm) lost a whole bucket to
removals and never completed; with 0.15 m, none did. An object that really left (pushed, or a
snapshot that held something else) is contradicted once it is ~0.15 m away.

Every change is logged as a :class:`ShapeEvent` (``added``, ``discarded-moved``,
``removed-incompatible``, ``move-unconfirmed``) for the evaluation and Fig. 4.3.

Standard shape image
--------------------
:func:`standard_image` rotates all the model's points by the angle ``α`` that minimises the
entropy of their projection onto the x axis (so the primary axis lies along y), searched over a
grid on [0, π) and refined on a finer grid around the best (:func:`entropy_rotation`), then
translates them by ``t = −c``, ``c`` the centre of the smallest enclosing circle (the minimax
centre: the translation minimising the largest distance of any point from the origin,
:func:`min_enclosing_circle`, Welzl's algorithm). A point ``p`` of the map maps to
``R(α) p + t``.

The histogram uses bins of ``entropy_bin`` = 0.02 m (ours), with linear binning (each point
shares its unit mass between the two nearest bin centres) so the entropy is continuous in α.
0.02 m is twice the sensor's precision and four range-noise σ: a face seen edge-on falls into one
or two bins, while an object of 0.3–0.8 m still spans 15–40 bins, enough to tell a face from a
spread of points. The choice is not critical: over 30 simulated complete models, bins of 0.01,
0.02, 0.03 and 0.05 m gave the same mean same-object d_C (0.26) within 0.003.

Shell
-----
:func:`learn_shapes` reads ``DIR/snapshots.parquet``, ``DIR/tracks.parquet`` and the scan table
(the one the snapshots were made from, as their metadata records, else ``DIR/scans.parquet``) and
writes ``DIR/shapes.parquet`` (:data:`SHAPES_SCHEMA`, one row per model, discarded ones too) and
``DIR/shape_events.parquet`` (:data:`SHAPE_EVENTS_SCHEMA`), all or none.

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor
Experience*, PhD thesis, §4.2.3 (eq. 4.1, d_D, footnote 3), §4.3 (δ_M = 0.5, δ_N = 0.1).
E. Welzl, "Smallest enclosing disks (balls and ellipsoids)", LNCS 555, 1991.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .artifacts import (artifact_file, check_destination, check_made_from, input_id, made_from, read_metadata,
                        read_table, renamed_together, require_folder, write_table)
from .errors import InputError, ParameterError
from .params import field, from_dict, load_toml, to_dict, validate

FloatArray = NDArray[np.float64]

SNAPSHOTS_FILE = artifact_file("snapshots")
TRACKS_FILE = artifact_file("tracks")
SCANS_FILE = artifact_file("scans")
SHAPES_FILE = artifact_file("shapes")
SHAPE_EVENTS_FILE = artifact_file("shape_events")

EVENT_KINDS = ("added", "discarded-moved", "removed-incompatible", "move-unconfirmed")
ADD_REASONS = ("first", "distinct", "new-bucket")


# ---------------------------------------------------------------------------------------------
# parameters


@dataclass(frozen=True)
class ShapeParams:
    """Parameters of shape learning (§4.2.3) and classification (§4.2.4).

    The thesis gives δ_M, δ_N, δ_C (§4.3) and the six 60° buckets (footnote 3); every other value
    is ours.
    """

    # m, ε of d_D (§4.2.3); not given by the thesis (ours: see the module docstring)
    epsilon: float = field(0.10, unit="m", symbol="ε", lo=1e-4, hi=10.0,
                           doc="distance at which a point counts as wholly unexplained in d_D (ours: 0.10 m, "
                               "not SPEC §4's 0.05 m; why: the module docstring)")
    # 1, δ_M (§4.2.3, §4.3)
    delta_M: float = field(0.5, unit="1", symbol="δ_M", lo=0.0, hi=1.0,
                           doc="d_D between successive snapshots above which the object moved")
    # 1, δ_N (§4.2.3, §4.3)
    delta_N: float = field(0.1, unit="1", symbol="δ_N", lo=0.0, hi=1.0,
                           doc="d_D from the model's points above which a snapshot is distinctive")
    # 1, δ_C (§4.2.4, §4.3)
    delta_C: float = field(0.33, unit="1", symbol="δ_C", lo=0.0, hi=1.0,
                           doc="d_C (eq. 4.2) below which a shape image is in a prototype's class")
    # buckets, footnote 3 of §4.2.3
    n_buckets: int = field(6, unit="buckets", symbol="", lo=1, hi=360,
                           doc="viewing-direction buckets around the object; complete = all hold a snapshot "
                               "(six 60° buckets, §4.2.3)")
    # ours
    move_both_ways: bool = field(True, doc="the object moved when successive snapshots differ by more than δ_M "
                                           "both ways, min(d_D(S_t, S_t−1), d_D(S_t−1, S_t)); False: d_D(S_t, "
                                           "S_t−1) only (ours: a snapshot that grows or shrinks as the object "
                                           "enters the field of view or is occluded is not a move)")
    # ours
    move_confirm: bool = field(True, doc="a move found by δ_M must be confirmed by the scans: the current scan sees "
                                         "through the previous snapshot, or the previous scan saw through the "
                                         "current one (incompat_* thresholds); else it is logged as "
                                         "move-unconfirmed and the model kept (ours: d_D alone mistakes a partial "
                                         "view's resampling for a move, and a false move discards a model that was "
                                         "nearly complete)")
    # m, ours
    confirm_lateral: float = field(0.02, unit="m", lo=0.0, hi=1.0,
                                   doc="lateral tolerance of the move confirmation (as incompat_lateral, for the "
                                       "previous and current snapshots of a tracker, which share their "
                                       "localisation error; ours)")
    # s, ours
    successive_s: float = field(0.5, unit="s", lo=0.0, hi=1e6,
                                doc="snapshots of a tracker further apart than this are not successive (the "
                                    "object was out of view or ignored in between): the move test δ_M is not "
                                    "applied across the break; the object moved while unseen when the current "
                                    "scan contradicts more than incompat_fraction of the model's points (ours)")
    # m, ours
    max_view_range: float = field(3.0, unit="m", lo=0.0, hi=1000.0,
                                  doc="snapshots whose median range from the laser is beyond this are ignored: "
                                      "1° beams sample them more sparsely than ε, so d_D mistakes resampling for "
                                      "change (ours)")
    # snapshot points; ours
    min_snapshot_points: int = field(3, unit="points", lo=1, hi=100_000,
                                     doc="snapshots with fewer points are ignored (ours)")
    # m, ours: bin width of the projection histogram (see the module docstring)
    entropy_bin: float = field(0.02, unit="m", lo=1e-4, hi=1.0,
                               doc="bin width of the x-projection histogram whose entropy is minimised (ours)")
    # rad, ours
    rotation_step: float = field(math.pi / 180, unit="rad", lo=1e-4, hi=0.5,
                                 doc="step of the coarse rotation grid over [0, π) (ours)")
    # rad, ours
    rotation_refine_step: float = field(math.pi / 3600, unit="rad", lo=1e-6, hi=0.5,
                                        doc="step of the fine grid within one coarse step of the best (ours)")
    # m, ours: lateral tolerance of the incompatibility test
    incompat_lateral: float = field(0.15, unit="m", lo=0.0, hi=1.0,
                                    doc="a model point is contradicted when every current beam passing within this "
                                        "distance of it (and the two bracketing it) saw beyond it (ours)")
    # m, ours
    incompat_depth: float = field(0.15, unit="m", lo=0.0, hi=10.0,
                                  doc="and it measures a range beyond the point by more than this (ours)")
    # 1, ours
    incompat_fraction: float = field(0.25, unit="1", lo=0.0, hi=1.0,
                                     doc="a model snapshot is incompatible when more than this fraction of "
                                         "its points is contradicted (ours)")
    # points, ours
    incompat_min_points: int = field(3, unit="points", lo=1, hi=100_000,
                                     doc="... and at least this many (ours)")
    # rotations, ours: residual symmetry of a standard image
    image_rotations: int = field(4, unit="rotations", lo=1, hi=64,
                                 doc="d_C is the least over W's standard image turned by k·2π/n, k < n: the "
                                     "entropy criterion cannot tell a shape from its half turn (n = 2), nor a "
                                     "nearly square one from its quarter turn (n = 4) (ours)")
    # buckets, ours: incomplete models (§4.2.4)
    min_buckets_incomplete: int = field(3, unit="buckets", lo=1, hi=360,
                                        doc="an incomplete model is compared with the prototypes (by d') only "
                                            "if it covers this many buckets; fewer = amorphous (ours)")
    # iterations, ours
    icp_iterations: int = field(20, unit="iterations", lo=0, hi=1000,
                                doc="rigid ICP steps aligning an incomplete model to a prototype (ours)")

    # evaluations, ours
    polish_iterations: int = field(100, unit="evaluations", lo=0, hi=100_000,
                                   doc="Nelder–Mead evaluations of d' polishing that alignment (ours)")

    def __post_init__(self) -> None:
        validate(self)
        for name in ("polish_iterations", "n_buckets", "min_snapshot_points", "incompat_min_points", "image_rotations",
                     "min_buckets_incomplete", "icp_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ParameterError(f"ShapeParams.{name} = {v!r} must be an integer")
        if self.rotation_refine_step > self.rotation_step:
            raise ParameterError(f"ShapeParams.rotation_refine_step = {self.rotation_refine_step} rad must not "
                                 f"exceed rotation_step = {self.rotation_step} rad")
        if self.min_buckets_incomplete > self.n_buckets:
            raise ParameterError(f"ShapeParams.min_buckets_incomplete = {self.min_buckets_incomplete} exceeds "
                                 f"n_buckets = {self.n_buckets}")


def load_params(path: str | Path | None) -> ShapeParams:
    """ShapeParams from a TOML file (its ``[shapes]`` table, or the top level), defaults otherwise."""
    if path is None:
        return ShapeParams()
    doc = load_toml(path)
    values = doc.get("shapes", doc) if isinstance(doc.get("shapes"), dict) else doc
    return from_dict(ShapeParams, values, source=str(path))


# ---------------------------------------------------------------------------------------------
# d_D


def as_points(a: Any, name: str = "points") -> FloatArray:
    """``a`` as (N, 2) float64 points ((0, 2) when empty); ValueError naming ``name`` otherwise."""
    p = np.asarray(a, dtype=np.float64)
    if p.size == 0:
        return np.zeros((0, 2))
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {p.shape}")
    return p


def d_D(S_new: Any, S_old: Any, epsilon: float, tree: cKDTree | None = None) -> float:
    """The thesis's snapshot dissimilarity d_D(S_new, S_old) (§4.2.3), in [0, 1].

    ``S_new`` (N, 2) and ``S_old`` (M, 2) are points in m; ``epsilon`` (m) is ε. ``tree`` may be a
    prebuilt ``cKDTree(S_old)``. Conventions (ours): an empty ``S_new`` has nothing unexplained
    (0); a non-empty ``S_new`` against an empty ``S_old`` is wholly unexplained (1).
    """
    new = as_points(S_new, "S_new")
    if len(new) == 0:
        return 0.0
    if tree is None:
        old = as_points(S_old, "S_old")
        if len(old) == 0:
            return 1.0
        tree = cKDTree(old)
    elif tree.n == 0:
        return 1.0
    # beyond ε every point counts 1, so the search can stop there
    dist, _ = tree.query(new, k=1, distance_upper_bound=epsilon)
    return float(np.mean(np.minimum(1.0, dist / epsilon)))


# ---------------------------------------------------------------------------------------------
# the incompatibility test


@dataclass(frozen=True)
class ScanView:
    """The full scan at a snapshot's time: the laser's pose in the map ``(x, y, θ)`` (m, rad),
    beam 0's angle and the step between beams in the laser frame (rad), the maximum range (m) and
    the ``ranges`` (B,) in m, +inf = no return."""

    pose: tuple[float, float, float]
    angle_min: float
    angle_increment: float
    range_max: float
    ranges: FloatArray


#: m: a distance within this of its bound counts as at the bound. Ranges come rounded (to whole
#: centimetres, CARMEN's and our simulator's) and are stored as float32, so a point's range recomputed
#: from its map coordinates, or a reading exactly ``depth`` beyond a point, often meets a bound exactly
#: but for rounding: in the last bits of a float64, which differ with how the pose was composed (the
#: Freiburg log's ROS 2 copy and its CARMEN original gave 801 and 800 shape models from the same scans,
#: a median range of 3.0 m read as 3 − 4e−16 in one and 3 + 4e−16 in the other), and in float32's
#: step, about 1e−7 of the range (3.15f − 3.0f reads 9.5e−8 m beyond a depth of 0.15 m, 1.15f − 1.0f
#: 2.4e−8 short of it). 10 µm is above float32's step to 80 m and far below any range's resolution.
TIE = 1e-5

#: the same for d_D (unitless): its ties are counts (k of n points unexplained) plus rounding
TIE_D = 1e-9


def scan_endpoints(scan: ScanView) -> FloatArray:
    """The map-frame endpoints (K, 2) of the scan's returns (finite ranges), m."""
    r = np.asarray(scan.ranges, dtype=np.float64)
    a = float(scan.angle_min) + float(scan.angle_increment) * np.arange(len(r)) + float(scan.pose[2])
    m = np.isfinite(r)
    return np.c_[float(scan.pose[0]) + r[m] * np.cos(a[m]), float(scan.pose[1]) + r[m] * np.sin(a[m])]


def contradicted_points(points: Any, scan: ScanView, lateral: float, depth: float) -> NDArray[np.bool_]:
    """Which of ``points`` (N, 2, map frame, m) the full current ``scan`` contradicts (N,) bool.

    A point ``p`` at range ρ and bearing φ from the laser is contradicted when the space around it
    is seen empty now: every beam whose ray passes within ``lateral`` m of ``p`` (perpendicular
    distance ρ·|sin(φ − θ_i)| ≤ lateral), and at least the two beams bracketing φ, measured a range
    beyond ``ρ + depth``. No return (+inf) counts as the maximum range: the beam met nothing up to
    there. Points outside the field of view, or farther than ``range_max − depth``, get no evidence
    and are not contradicted.

    The lateral window is what keeps a snapshot misregistered by the localisation error (a few
    centimetres between views taken seconds apart) from counting: a face seen edge-on that pokes out
    of the object's current silhouette by less than ``lateral`` still has a beam that hit the object
    beside it. Vectorised over the points, looping only over the window's beam offsets (ours; the
    thesis only says "incompatible with the full set of current readings").
    """
    p = as_points(points)
    r = np.asarray(scan.ranges, dtype=np.float64)
    n = len(r)
    out = np.zeros(len(p), dtype=bool)
    if len(p) == 0 or n == 0:
        return out
    x, y, th = (float(v) for v in scan.pose)
    dx, dy = p[:, 0] - x, p[:, 1] - y
    rho = np.hypot(dx, dy)
    phi = np.arctan2(dy, dx) - th  # bearing in the laser frame
    inc, a0 = float(scan.angle_increment), float(scan.angle_min)
    meas = np.minimum(r, float(scan.range_max))  # +inf (no return) reads as the maximum range
    if n == 1 or inc == 0.0:
        d = np.abs(np.sin(phi - a0)) * rho
        return (np.cos(phi - a0) > 0) & (d <= lateral + TIE) & (meas[0] > rho + depth + TIE)
    step = abs(inc)
    # angle past beam 0 in the sweep's sense, wrapped to [-π, π), in beams
    f = (np.mod(np.sign(inc) * (phi - a0) + math.pi, 2 * math.pi) - math.pi) / step
    lo = np.floor(f).astype(np.int64)
    hi = np.where(f - lo < 1e-9, lo, lo + 1)  # a point on a beam is bracketed by that beam alone
    out = (lo >= 0) & (hi < n) & (rho > 0)
    if not out.any():
        return out
    # the window: the bracketing beams and every beam whose ray passes within `lateral` of p
    half = np.arcsin(np.minimum(1.0, lateral / np.maximum(rho, 1e-12))) / step
    first = np.clip(np.minimum(lo, np.ceil(f - half - 1e-9)).astype(np.int64), 0, n - 1)
    last = np.clip(np.maximum(hi, np.floor(f + half + 1e-9)).astype(np.int64), 0, n - 1)
    out &= _range_min(meas, first, last) > rho + depth + TIE
    return out


def _range_min(values: FloatArray, first: NDArray[np.int64], last: NDArray[np.int64]) -> FloatArray:
    """min(values[first_j : last_j + 1]) for every j (first ≤ last), by a sparse table:
    O(n log n) to build, O(1) per query, vectorised over the queries."""
    table = [values]
    width = 1
    while 2 * width <= len(values):
        prev = table[-1]
        table.append(np.minimum(prev[:-width], prev[width:]))
        width *= 2
    length = last - first + 1
    k = np.floor(np.log2(np.maximum(length, 1))).astype(np.int64)
    out = np.empty(len(first))
    for level in np.unique(k):
        m = k == level
        t = table[level]
        out[m] = np.minimum(t[first[m]], t[last[m] - (1 << level) + 1])
    return out


# ---------------------------------------------------------------------------------------------
# the shape model


@dataclass(frozen=True)
class Observation:
    """One snapshot of a tracker, as the shape model sees it: its id, time (ns), its points (N, 2,
    map frame, m) and the full scan it comes from."""

    snapshot_id: int
    time_ns: int
    points: FloatArray
    scan: ScanView


@dataclass(frozen=True)
class ModelSnapshot:
    """A snapshot in a shape model: id, time (ns), points (N, 2, map, m), viewing direction
    (bearing from the model's centroid to the laser, map frame, rad) and its bucket."""

    snapshot_id: int
    time_ns: int
    points: FloatArray
    bearing: float
    bucket: int


@dataclass(frozen=True)
class ShapeEvent:
    """One change of a shape model (``kind`` in :data:`EVENT_KINDS`).

    ``detail``: for ``added`` the reason (:data:`ADD_REASONS`), else empty. ``value``: the d_D that
    decided (``added``: d_D(S, ⋃M), NaN for the first; ``discarded-moved`` and
    ``move-unconfirmed``: d_D(S, S_prev)) or the contradicted fraction (``removed-incompatible``;
    ``discarded-moved`` with detail ``unseen``: of the whole model). ``snapshot_id``: the snapshot added, the one
    that revealed the move, or the one removed. ``n_snapshots``: the model's size afterwards (0 for
    a discarded model). ``bucket``: the snapshot's bucket (−1 for a discard).
    """

    tracker_id: int
    model_id: int
    snapshot_id: int
    time_ns: int
    kind: str
    detail: str
    value: float
    bucket: int
    n_snapshots: int


@dataclass
class ShapeModel:
    """The perceptual shape model M_k of one tracker over one still period (eq. 4.1).

    ``end_reason``: ``"moved"`` (discarded because the object moved), ``"track-ended"`` or
    ``"open"`` (still being built). ``complete_ns``: when it first became complete, −1 if never.
    ``lost_complete``: the snapshots it held when it was last complete, kept when a removal of
    incompatible snapshots (§4.2.3) emptied a bucket of a complete model, so that a model once
    complete is still classified as complete (§4.2.4: "when the shape model is complete, the agent
    creates a standard shape image ... [and] must classify it"); ``lost_complete_ns``: the time of
    the last observation it was complete at (−1: it never lost completeness).
    """

    model_id: int
    tracker_id: int
    n_buckets: int
    start_ns: int
    end_ns: int
    snapshots: list[ModelSnapshot] = dc_field(default_factory=list)
    complete_ns: int = -1
    end_reason: str = "open"
    lost_complete: list[ModelSnapshot] | None = None
    lost_complete_ns: int = -1

    @property
    def buckets(self) -> NDArray[np.bool_]:
        """(n_buckets,) which buckets hold a snapshot."""
        b = np.zeros(self.n_buckets, dtype=bool)
        for s in self.snapshots:
            b[s.bucket] = True
        return b

    @property
    def complete(self) -> bool:
        return bool(self.snapshots) and bool(self.buckets.all())

    @property
    def complete_snapshots(self) -> list[ModelSnapshot] | None:
        """The snapshots of its last complete state: its own when it is complete at its end, those
        it held before a removal made it incomplete (:attr:`lost_complete`), None if never complete."""
        if self.complete:
            return self.snapshots
        return self.lost_complete

    @property
    def points(self) -> FloatArray:
        """All the model's points (K, 2), map frame, m."""
        if not self.snapshots:
            return np.zeros((0, 2))
        return np.concatenate([s.points for s in self.snapshots])

    @property
    def snapshot_ids(self) -> list[int]:
        return [s.snapshot_id for s in self.snapshots]


def view_bucket(bearing: float, n_buckets: int) -> int:
    """The bucket (0 … n−1) of a viewing direction ``bearing`` (rad, map frame): bucket ``b``
    holds [b·2π/n, (b+1)·2π/n)."""
    a = math.fmod(bearing, 2 * math.pi)
    if a < 0:
        a += 2 * math.pi
    return min(int(a / (2 * math.pi / n_buckets)), n_buckets - 1)


class ShapeModelBuilder:
    """Builds the shape models of one tracker from its snapshots, in time order (§4.2.3).

    Call :meth:`observe` with each snapshot; :meth:`finish` when the tracker ends. ``models`` holds
    every model built (discarded ones too, ``end_reason="moved"``) and ``events`` every change.
    Model ids are ``next_model_id``, ``next_model_id + 1``, ...
    """

    def __init__(self, tracker_id: int, params: ShapeParams, next_model_id: int = 0) -> None:
        self.tracker_id = int(tracker_id)
        self.params = params
        self.next_model_id = int(next_model_id)
        self.models: list[ShapeModel] = []
        self.events: list[ShapeEvent] = []
        self.current: ShapeModel | None = None
        self._prev: FloatArray | None = None
        self._prev_tree: cKDTree | None = None
        self._prev_scan: ScanView | None = None
        self._tree: cKDTree | None = None  # over the current model's points, rebuilt on change
        self._last_ns: int | None = None

    # -- helpers -----------------------------------------------------------------------------------

    def _event(self, m: ShapeModel, sid: int, t: int, kind: str, detail: str, value: float, bucket: int
               ) -> None:
        self.events.append(ShapeEvent(self.tracker_id, m.model_id, int(sid), int(t), kind, detail,
                                      float(value), int(bucket), len(m.snapshots)))

    def _new_model(self, t: int) -> ShapeModel:
        m = ShapeModel(self.next_model_id, self.tracker_id, self.params.n_buckets, int(t), int(t))
        self.next_model_id += 1
        self.models.append(m)
        self.current = m
        self._tree = None
        return m

    def _model_tree(self, m: ShapeModel) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(m.points)
        return self._tree

    def _add(self, m: ShapeModel, obs: Observation, bearing: float, bucket: int, reason: str, value: float
             ) -> None:
        m.snapshots.append(ModelSnapshot(int(obs.snapshot_id), int(obs.time_ns), obs.points, bearing, bucket))
        self._tree = None
        self._event(m, obs.snapshot_id, obs.time_ns, "added", reason, value, bucket)

    def _bearing(self, m: ShapeModel, pts: FloatArray, scan: ScanView) -> tuple[float, int]:
        allp = np.concatenate([m.points, pts]) if m.snapshots else pts
        c = allp.mean(axis=0)
        b = math.atan2(float(scan.pose[1]) - c[1], float(scan.pose[0]) - c[0])
        return b, view_bucket(b, self.params.n_buckets)

    # -- the update --------------------------------------------------------------------------------

    def observe(self, obs: Observation) -> None:
        """Update the model with one snapshot (see the module docstring for the rule)."""
        p = self.params
        pts = as_points(obs.points, f"snapshot {obs.snapshot_id}")
        if self._last_ns is not None and obs.time_ns < self._last_ns:
            raise InputError(f"tracker {self.tracker_id}: snapshot {obs.snapshot_id} at {obs.time_ns} ns comes "
                             f"before the previous one at {self._last_ns} ns")
        if len(pts) < p.min_snapshot_points:
            return
        rng = np.hypot(pts[:, 0] - float(obs.scan.pose[0]), pts[:, 1] - float(obs.scan.pose[1]))
        if float(np.median(rng)) > p.max_view_range + TIE:
            return
        prev_ns, self._last_ns = self._last_ns, int(obs.time_ns)
        obs = dataclasses.replace(obs, points=pts)
        m = self.current
        if m is None:
            m = self._new_model(obs.time_ns)
            b, k = self._bearing(m, pts, obs.scan)
            self._add(m, obs, b, k, "first", math.nan)
        else:
            successive = prev_ns is None or obs.time_ns - prev_ns <= int(p.successive_s * 1e9)
            if successive:
                moved = d_D(pts, self._prev, p.epsilon, tree=self._prev_tree)
                if p.move_both_ways and moved > p.delta_M + TIE_D:
                    moved = min(moved, d_D(self._prev, None, p.epsilon, tree=cKDTree(pts)))
                is_moved, how = moved > p.delta_M + TIE_D, ""
                if is_moved and p.move_confirm and not self._seen_through(pts, obs.scan):
                    is_moved = False
                    self.events.append(ShapeEvent(self.tracker_id, m.model_id, int(obs.snapshot_id),
                                                  int(obs.time_ns), "move-unconfirmed", "", moved, -1,
                                                  len(m.snapshots)))
            else:
                # across a break the snapshots are not successive: the object moved while unseen
                # when the current scan contradicts the model as a whole
                bad = contradicted_points(m.points, obs.scan, p.incompat_lateral, p.incompat_depth)
                moved = float(bad.mean()) if len(bad) else 0.0
                is_moved, how = moved > p.incompat_fraction and int(bad.sum()) >= p.incompat_min_points, "unseen"
            if is_moved:
                m.end_reason = "moved"
                m.end_ns = int(obs.time_ns)
                self.events.append(ShapeEvent(self.tracker_id, m.model_id, int(obs.snapshot_id), int(obs.time_ns),
                                              "discarded-moved", how, moved, -1, 0))
                m = self._new_model(obs.time_ns)
                b, k = self._bearing(m, pts, obs.scan)
                self._add(m, obs, b, k, "first", math.nan)
            else:
                self._remove_incompatible(m, obs)
                b, k = self._bearing(m, pts, obs.scan)
                if not m.snapshots:
                    self._add(m, obs, b, k, "first", math.nan)
                else:
                    dist = d_D(pts, None, p.epsilon, tree=self._model_tree(m))
                    if dist > p.delta_N + TIE_D:
                        self._add(m, obs, b, k, "distinct", dist)
                    elif not m.buckets[k]:
                        self._add(m, obs, b, k, "new-bucket", dist)
        m.end_ns = int(obs.time_ns)
        if m.complete_ns < 0 and m.complete:
            m.complete_ns = int(obs.time_ns)
        self._prev = pts
        self._prev_tree = cKDTree(pts)
        self._prev_scan = obs.scan

    def _seen_through(self, pts: FloatArray, scan: ScanView) -> bool:
        """Whether the scans confirm a move between the previous snapshot and ``pts``: the current
        ``scan`` sees through more than ``incompat_fraction`` (and at least ``incompat_min_points``)
        of the previous snapshot's points (the object left that place), or the previous scan saw
        through as many of the current snapshot's (it came to a place seen empty)."""
        p = self.params
        for q, sc in ((self._prev, scan), (pts, self._prev_scan)):
            if q is None or sc is None or len(q) == 0:
                continue
            bad = contradicted_points(q, sc, p.confirm_lateral, p.incompat_depth)
            if bad.mean() > p.incompat_fraction and int(bad.sum()) >= p.incompat_min_points:
                return True
        return False

    def _remove_incompatible(self, m: ShapeModel, obs: Observation) -> None:
        p = self.params
        if not m.snapshots:
            return
        sizes = [len(s.points) for s in m.snapshots]
        bad = contradicted_points(m.points, obs.scan, p.incompat_lateral, p.incompat_depth)
        counts = np.add.reduceat(bad.astype(np.int64), np.r_[0, np.cumsum(sizes)[:-1]])
        frac = counts / np.asarray(sizes, dtype=np.float64)
        drop = (frac > p.incompat_fraction) & (counts >= p.incompat_min_points)
        if not drop.any():
            return
        before, was_complete = m.snapshots, m.complete    # (only when something goes: this runs every step)
        keep = [s for s, d in zip(m.snapshots, drop) if not d]
        gone = [(s, f) for s, d, f in zip(m.snapshots, drop, frac) if d]
        m.snapshots = keep                      # a new list: ``before`` stays as it was
        if was_complete and not m.complete:     # complete up to the previous observation (m.end_ns)
            m.lost_complete, m.lost_complete_ns = before, int(m.end_ns)
        for s, f in gone:
            self._event(m, s.snapshot_id, obs.time_ns, "removed-incompatible", "", f, s.bucket)
        self._tree = None

    def finish(self) -> None:
        """The tracker ended: close its open model."""
        if self.current is not None and self.current.end_reason == "open":
            self.current.end_reason = "track-ended"
        self.current = None


def build_shape_models(observations: Iterable[tuple[int, Sequence[Observation]]], params: ShapeParams
                       ) -> tuple[list[ShapeModel], list[ShapeEvent]]:
    """Shape models of every tracker: ``observations`` yields ``(tracker_id, snapshots in time
    order)``. Model ids count up from 0 in the order of the trackers given."""
    models: list[ShapeModel] = []
    events: list[ShapeEvent] = []
    next_id = 0
    for tid, obs in observations:
        b = ShapeModelBuilder(tid, params, next_id)
        for o in obs:
            b.observe(o)
        b.finish()
        next_id = b.next_model_id
        models.extend(b.models)
        events.extend(b.events)
    return models, events


# ---------------------------------------------------------------------------------------------
# the standard shape image


def projection_entropy(points: Any, angles: Any, bin_width: float) -> FloatArray:
    """Entropy (nats) of the projection onto x of ``points`` (N, 2) rotated by each of ``angles``
    (A,) rad, with linearly binned histograms of ``bin_width`` m. Returns (A,).

    Rotating by α maps ``(x, y)`` to ``x' = x cos α − y sin α``. Linear binning gives each point's
    unit mass to the two bin centres around ``x'/bin_width`` in proportion to its nearness, which
    makes the entropy continuous in α.
    """
    p = as_points(points)
    a = np.atleast_1d(np.asarray(angles, dtype=np.float64))
    if len(p) == 0:
        return np.zeros(len(a))
    u = (np.cos(a)[:, None] * p[None, :, 0] - np.sin(a)[:, None] * p[None, :, 1]) / bin_width  # (A, N)
    lo = np.floor(u)
    w_hi = u - lo
    k = (lo - lo.min(axis=1, keepdims=True)).astype(np.int64)
    nb = int(k.max()) + 2
    rows = (np.arange(len(a)) * nb)[:, None]
    h = np.bincount((k + rows).ravel(), weights=(1.0 - w_hi).ravel(), minlength=len(a) * nb)
    h += np.bincount((k + 1 + rows).ravel(), weights=w_hi.ravel(), minlength=len(a) * nb)
    q = h.reshape(len(a), nb) / len(p)
    with np.errstate(divide="ignore", invalid="ignore"):
        ent = -np.where(q > 0, q * np.log(q), 0.0).sum(axis=1)
    return ent


def entropy_rotation(points: Any, bin_width: float, step: float = math.pi / 180,
                     refine_step: float = math.pi / 3600) -> float:
    """The rotation α ∈ [0, π) (rad) minimising the entropy of the x-projection of ``points``
    rotated by α (§4.2.3): a grid of ``step`` over [0, π), then a grid of ``refine_step`` within
    one step either side of the best. The projection of a shape and of its half turn are mirror
    images with the same entropy, so [0, π) covers every orientation. Ties go to the smallest α."""
    p = as_points(points)
    if len(p) < 2:
        return 0.0
    p = p - p.mean(axis=0)
    coarse = np.arange(0.0, math.pi, step)
    e = projection_entropy(p, coarse, bin_width)
    a0 = float(coarse[int(np.argmin(e))])
    k = int(round(step / refine_step))
    fine = a0 + refine_step * np.arange(-k, k + 1)  # a0 itself exactly at the centre
    e2 = projection_entropy(p, fine, bin_width)
    # the fine grid can reach below 0: wrap it into [0, π) (a rounding error short of π is 0), then
    # take the smallest of the tied best
    wrapped = np.mod(fine, math.pi)
    wrapped[wrapped > math.pi - 0.5 * refine_step] = 0.0
    return float(wrapped[e2 == e2.min()].min())


def _circle2(a: FloatArray, b: FloatArray) -> tuple[FloatArray, float]:
    c = 0.5 * (a + b)
    return c, float(np.hypot(*(a - c)))


def _circle3(a: FloatArray, b: FloatArray, c: FloatArray) -> tuple[FloatArray, float] | None:
    bx, by = b - a
    cx, cy = c - a
    d = 2.0 * (bx * cy - by * cx)
    if abs(d) < 1e-18:
        return None  # collinear
    b2, c2 = bx * bx + by * by, cx * cx + cy * cy
    ux = (cy * b2 - by * c2) / d
    uy = (bx * c2 - cx * b2) / d
    centre = a + np.array([ux, uy])
    return centre, float(math.hypot(ux, uy))


def _farthest_pair_circle(pts: FloatArray) -> tuple[FloatArray, float]:
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    return _circle2(pts[i], pts[j])


def min_enclosing_circle(points: Any, seed: int = 0) -> tuple[FloatArray, float]:
    """Centre (2,) and radius (m) of the smallest circle enclosing ``points`` (N, 2).

    Its centre is the minimax point: the translation ``−c`` minimises the largest distance of any
    point from the origin. Welzl's randomised incremental algorithm (expected linear time), run on
    the convex hull's vertices, in an order shuffled by a generator seeded with ``seed`` (the
    result does not depend on it, beyond rounding).
    """
    p = as_points(points)
    if len(p) == 0:
        raise ValueError("min_enclosing_circle: no points")
    p = np.unique(p, axis=0)
    if len(p) == 1:
        return p[0].copy(), 0.0
    if len(p) > 3:
        from scipy.spatial import ConvexHull, QhullError

        try:
            p = p[ConvexHull(p).vertices]
        except QhullError:  # collinear: the two extremes decide
            pass
    p = p[np.random.default_rng(seed).permutation(len(p))]
    scale = float(np.max(np.abs(p - p[0]))) or 1.0
    tol = 1e-12 * scale

    def inside(c: FloatArray, r: float, q: FloatArray) -> bool:
        return float(np.hypot(*(q - c))) <= r + tol

    c, r = p[0].copy(), 0.0
    for i in range(1, len(p)):
        if inside(c, r, p[i]):
            continue
        c, r = p[i].copy(), 0.0
        for j in range(i):
            if inside(c, r, p[j]):
                continue
            c, r = _circle2(p[i], p[j])
            for k in range(j):
                if inside(c, r, p[k]):
                    continue
                cc = _circle3(p[i], p[j], p[k])
                c, r = cc if cc is not None else _farthest_pair_circle(np.array([p[i], p[j], p[k]]))
    return c, r


@dataclass(frozen=True)
class StandardImage:
    """A model's snapshots in the canonical frame: ``snapshots`` is a list of (N_i, 2) arrays (m);
    a map point ``p`` maps to ``R(rotation) p + (tx, ty)``; ``radius`` is the enclosing circle's
    (m), centred at the origin."""

    snapshots: list[FloatArray]
    rotation: float
    tx: float
    ty: float
    radius: float

    @property
    def points(self) -> FloatArray:
        return np.concatenate(self.snapshots) if self.snapshots else np.zeros((0, 2))

    def apply(self, points: Any) -> FloatArray:
        """Map-frame points (N, 2) into this image's frame."""
        return apply_transform(points, self.rotation, self.tx, self.ty)

    def invert(self, points: Any) -> FloatArray:
        """Image-frame points (N, 2) back to the map frame."""
        q = as_points(points) - np.array([self.tx, self.ty])
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        return q @ np.array([[c, -s], [s, c]])


def apply_transform(points: Any, rotation: float, tx: float, ty: float) -> FloatArray:
    """``R(rotation) p + (tx, ty)`` for every row ``p`` of ``points`` (N, 2)."""
    p = as_points(points)
    c, s = math.cos(rotation), math.sin(rotation)
    return p @ np.array([[c, s], [-s, c]]) + np.array([tx, ty])


def standard_image(snapshots: Sequence[Any], params: ShapeParams | None = None) -> StandardImage:
    """The standard shape image of a model given by its snapshots (list of (N_i, 2) map points, m):
    rotate by the entropy-minimising α (:func:`entropy_rotation`), then translate the minimax centre
    (:func:`min_enclosing_circle`) to the origin (§4.2.3, Fig. 4.4)."""
    p = params or ShapeParams()
    snaps = [as_points(s) for s in snapshots]
    allp = np.concatenate(snaps) if snaps else np.zeros((0, 2))
    if len(allp) == 0:
        return StandardImage([], 0.0, 0.0, 0.0, 0.0)
    alpha = entropy_rotation(allp, p.entropy_bin, p.rotation_step, p.rotation_refine_step)
    rot = apply_transform(allp, alpha, 0.0, 0.0)
    c, r = min_enclosing_circle(rot)
    tx, ty = -float(c[0]), -float(c[1])
    return StandardImage([apply_transform(s, alpha, tx, ty) for s in snaps], alpha, tx, ty, r)


# ---------------------------------------------------------------------------------------------
# artifacts

SNAPSHOT_INPUT_SCHEMA = pa.schema([
    pa.field("snapshot_id", pa.int64()),
    pa.field("scan_index", pa.int64()),
    pa.field("time_ns", pa.int64()),
    pa.field("xs", pa.list_(pa.float64())),
    pa.field("ys", pa.list_(pa.float64())),
])

TRACKS_INPUT_SCHEMA = pa.schema([
    pa.field("tracker_id", pa.int64()),
    pa.field("snapshot_id", pa.int64()),
    pa.field("scan_index", pa.int64()),
    pa.field("time_ns", pa.int64()),
])

SCAN_INPUT_SCHEMA = pa.schema([
    pa.field("time_ns", pa.int64()),
    pa.field("pose_x", pa.float64()),
    pa.field("pose_y", pa.float64()),
    pa.field("pose_theta", pa.float64()),
    pa.field("angle_min", pa.float64()),
    pa.field("angle_increment", pa.float64()),
    pa.field("range_max", pa.float64()),
    pa.field("ranges", pa.list_(pa.float32())),
])

#: ``shapes.parquet``: one row per shape model (discarded ones too).
SHAPES_SCHEMA = pa.schema([
    pa.field("model_id", pa.int64(), nullable=False),
    pa.field("tracker_id", pa.int64(), nullable=False),
    pa.field("start_ns", pa.int64(), nullable=False),       # its first snapshot's time
    pa.field("end_ns", pa.int64(), nullable=False),         # the last snapshot it saw
    pa.field("complete_ns", pa.int64(), nullable=False),    # when it first became complete; -1 never
    pa.field("end_reason", pa.string(), nullable=False),    # "moved" | "track-ended"
    pa.field("complete", pa.bool_(), nullable=False),       # every bucket holds a snapshot, at the end
    pa.field("buckets", pa.list_(pa.bool_()), nullable=False),  # per bucket b: [b·60°, (b+1)·60°)
    pa.field("n_snapshots", pa.int32(), nullable=False),
    pa.field("snapshot_ids", pa.list_(pa.int64()), nullable=False),
    pa.field("snapshot_times_ns", pa.list_(pa.int64()), nullable=False),
    pa.field("snapshot_sizes", pa.list_(pa.int32()), nullable=False),   # points per snapshot, in xs order
    pa.field("snapshot_buckets", pa.list_(pa.int32()), nullable=False),
    pa.field("snapshot_bearings", pa.list_(pa.float64()), nullable=False),  # rad, map frame
    pa.field("xs", pa.list_(pa.float64()), nullable=False),  # standard-image points, m
    pa.field("ys", pa.list_(pa.float64()), nullable=False),
    pa.field("rotation", pa.float64(), nullable=False),      # rad: image = R(rotation)·map + (tx, ty)
    pa.field("tx", pa.float64(), nullable=False),            # m
    pa.field("ty", pa.float64(), nullable=False),            # m
    pa.field("radius", pa.float64(), nullable=False),        # m, enclosing circle of the image
    # a model complete once but not at its end (a removal emptied a bucket): the standard image of its
    # last complete state, which classification uses; -1 and empty lists otherwise
    pa.field("lost_complete_ns", pa.int64(), nullable=False),
    pa.field("lost_complete_sizes", pa.list_(pa.int32()), nullable=False),
    pa.field("lost_complete_xs", pa.list_(pa.float64()), nullable=False),
    pa.field("lost_complete_ys", pa.list_(pa.float64()), nullable=False),
])

#: ``shape_events.parquet``: every change of every shape model, in order.
SHAPE_EVENTS_SCHEMA = pa.schema([
    pa.field("tracker_id", pa.int64(), nullable=False),
    pa.field("model_id", pa.int64(), nullable=False),
    pa.field("snapshot_id", pa.int64(), nullable=False),
    pa.field("time_ns", pa.int64(), nullable=False),
    pa.field("event", pa.string(), nullable=False),     # EVENT_KINDS
    pa.field("detail", pa.string(), nullable=False),    # ADD_REASONS for "added"
    pa.field("value", pa.float64(), nullable=False),    # d_D or contradicted fraction; NaN for "first"
    pa.field("bucket", pa.int32(), nullable=False),
    pa.field("n_snapshots", pa.int32(), nullable=False),
])


@dataclass
class ShapesResult:
    """What :func:`learn_shapes_core` returns: the models, their standard images (same order) and
    the event log; ``lost_images``: per model, the standard image of its last complete state when
    it is not complete at its end (:attr:`ShapeModel.lost_complete`), else None."""

    models: list[ShapeModel]
    images: list[StandardImage]
    events: list[ShapeEvent]
    warnings: list[str] = dc_field(default_factory=list)
    lost_images: list[StandardImage | None] | None = None

    def counts(self) -> dict[str, int]:
        kinds = [e.kind for e in self.events]
        # complete: complete at its end, or once (a removal made it incomplete: classified by that state)
        return {"models": len(self.models), "complete": sum(m.complete_snapshots is not None for m in self.models),
                "complete_once": sum(not m.complete and m.complete_snapshots is not None for m in self.models),
                "trackers": len({m.tracker_id for m in self.models}),
                "added": kinds.count("added"), "discarded_moved": kinds.count("discarded-moved"),
                "removed_incompatible": kinds.count("removed-incompatible"),
                "moves_unconfirmed": kinds.count("move-unconfirmed")}


def learn_shapes_core(models: list[ShapeModel], events: list[ShapeEvent], params: ShapeParams) -> ShapesResult:
    """Standard images of built models (and of the last complete state of those that lost it)."""
    return ShapesResult(models, [standard_image([s.points for s in m.snapshots], params) for m in models], events,
                        lost_images=lost_complete_images(models, params))


def lost_complete_images(models: Sequence[ShapeModel], params: ShapeParams) -> list[StandardImage | None]:
    """Per model, the standard image of its last complete state when it is not complete at its end
    (:attr:`ShapeModel.lost_complete`), else None."""
    return [standard_image([s.points for s in m.lost_complete], params)
            if not m.complete and m.lost_complete else None for m in models]


def shapes_table(res: ShapesResult) -> pa.Table:
    """The ``shapes.parquet`` rows of a :class:`ShapesResult`."""
    rows: dict[str, list[Any]] = {f.name: [] for f in SHAPES_SCHEMA}
    lost = res.lost_images if res.lost_images is not None else [None] * len(res.models)
    for m, im, lim in zip(res.models, res.images, lost):
        pts = im.points
        rows["model_id"].append(m.model_id)
        rows["tracker_id"].append(m.tracker_id)
        rows["start_ns"].append(m.start_ns)
        rows["end_ns"].append(m.end_ns)
        rows["complete_ns"].append(m.complete_ns)
        rows["end_reason"].append(m.end_reason)
        rows["complete"].append(m.complete)
        rows["buckets"].append(m.buckets.tolist())
        rows["n_snapshots"].append(len(m.snapshots))
        rows["snapshot_ids"].append([s.snapshot_id for s in m.snapshots])
        rows["snapshot_times_ns"].append([s.time_ns for s in m.snapshots])
        rows["snapshot_sizes"].append([len(s.points) for s in m.snapshots])
        rows["snapshot_buckets"].append([s.bucket for s in m.snapshots])
        rows["snapshot_bearings"].append([s.bearing for s in m.snapshots])
        rows["xs"].append(pts[:, 0].tolist())
        rows["ys"].append(pts[:, 1].tolist())
        rows["rotation"].append(im.rotation)
        rows["tx"].append(im.tx)
        rows["ty"].append(im.ty)
        rows["radius"].append(im.radius)
        lp = lim.points if lim is not None else np.zeros((0, 2))
        rows["lost_complete_ns"].append(m.lost_complete_ns if lim is not None else -1)
        rows["lost_complete_sizes"].append([len(q) for q in lim.snapshots] if lim is not None else [])
        rows["lost_complete_xs"].append(lp[:, 0].tolist())
        rows["lost_complete_ys"].append(lp[:, 1].tolist())
    return pa.table(rows, schema=SHAPES_SCHEMA)


def events_table(events: list[ShapeEvent]) -> pa.Table:
    cols = {f.name: [getattr(e, f.name if f.name != "event" else "kind") for e in events]
            for f in SHAPE_EVENTS_SCHEMA}
    return pa.table(cols, schema=SHAPE_EVENTS_SCHEMA)


def list_values(col: pa.ChunkedArray, dtype: Any) -> tuple[np.ndarray, np.ndarray]:
    """Flattened values and (n+1,) offsets of a list column."""
    arr = col.combine_chunks()
    if isinstance(arr, pa.ChunkedArray):  # an empty table
        arr = pa.array([], type=col.type)
    offsets = np.asarray(arr.offsets.to_numpy(), dtype=np.int64)
    values = np.asarray(arr.values.to_numpy(zero_copy_only=False), dtype=dtype)
    return values[offsets[0]:offsets[-1]], offsets - offsets[0]


def check_finite_points(xs: np.ndarray, ys: np.ndarray, offsets: np.ndarray, ids: Sequence[Any], where: str) -> None:
    """:class:`InputError` ``"{where}{ids[row]}: a point is not finite ..."`` for the first row of a
    list-column pair (``xs``, ``ys``: :func:`list_values`, sharing ``offsets``) holding NaN or inf:
    every stage that compares points needs them all."""
    bad = ~(np.isfinite(xs) & np.isfinite(ys))
    if bad.any():
        row = int(np.searchsorted(offsets, int(np.argmax(bad)), side="right") - 1)
        raise InputError(f"{where}{ids[row]}: a point is not finite (NaN or inf in xs or ys)")


def observations_from_tables(snapshots: pa.Table, tracks: pa.Table, scans: pa.Table, *,
                             folder: str | Path | None = None) -> list[tuple[int, list[Observation]]]:
    """Join the three tables into ``(tracker_id, observations in time order)`` per tracker.

    Raises :class:`InputError` (naming the table in ``folder`` at fault, when given) when the tracks
    name snapshots that do not exist, or a snapshot names a scan the scan table does not have, or a
    snapshot's xs and ys differ in length or hold a point that is not finite.
    """
    def where(file: str) -> str:
        return f"{Path(folder) / file}: " if folder is not None else ""

    sid = snapshots["snapshot_id"].to_numpy()
    scan_idx = snapshots["scan_index"].to_numpy()
    times = snapshots["time_ns"].to_numpy()
    xs, offs = list_values(snapshots["xs"], np.float64)
    ys, offs_y = list_values(snapshots["ys"], np.float64)
    if not np.array_equal(offs, offs_y):
        bad = int(sid[np.flatnonzero(np.diff(offs) != np.diff(offs_y))[0]])
        raise InputError(f"{where(SNAPSHOTS_FILE)}snapshot {bad}: xs and ys differ in length")
    check_finite_points(xs, ys, offs, sid.tolist(), f"{where(SNAPSHOTS_FILE)}snapshot ")
    if len(np.unique(sid)) != len(sid):
        raise InputError(f"{where(SNAPSHOTS_FILE)}snapshot ids are not unique")
    order = np.argsort(sid, kind="stable")
    t_tid = tracks["tracker_id"].to_numpy()
    t_sid = tracks["snapshot_id"].to_numpy()
    pos = np.searchsorted(sid[order], t_sid)
    pos_c = np.clip(pos, 0, max(len(sid) - 1, 0))
    found = (pos < len(sid)) & (sid[order][pos_c] == t_sid) if len(sid) else np.zeros(len(t_sid), bool)
    if not np.all(found):
        missing = np.unique(t_sid[~found])
        shown = ", ".join(str(int(v)) for v in missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise InputError(f"{where(TRACKS_FILE)}the tracks name {len(missing)} snapshot(s) that the snapshots "
                         f"table does not have: {shown}")
    rows = order[pos_c]
    n_scans = scans.num_rows
    need = scan_idx[rows]
    if len(need) and (need.min() < 0 or need.max() >= n_scans):
        j = int(np.flatnonzero((need < 0) | (need >= n_scans))[0])
        raise InputError(f"{where(SNAPSHOTS_FILE)}snapshot {int(t_sid[j])} names scan {int(need[j])}, but the "
                         f"scan table has {n_scans} scans")
    px, py, pth = (scans[c].to_numpy() for c in ("pose_x", "pose_y", "pose_theta"))
    a_min, a_inc, rmax = (scans[c].to_numpy() for c in ("angle_min", "angle_increment", "range_max"))
    rv, roffs = list_values(scans["ranges"], np.float64)
    views: dict[int, ScanView] = {}

    def view(i: int) -> ScanView:
        v = views.get(i)
        if v is None:
            v = ScanView((float(px[i]), float(py[i]), float(pth[i])), float(a_min[i]), float(a_inc[i]),
                         float(rmax[i]), rv[roffs[i]:roffs[i + 1]])
            views[i] = v
        return v

    per: dict[int, list[Observation]] = {}
    for tid, r in zip(t_tid.tolist(), rows.tolist()):
        pts = np.c_[xs[offs[r]:offs[r + 1]], ys[offs[r]:offs[r + 1]]]
        per.setdefault(int(tid), []).append(
            Observation(int(sid[r]), int(times[r]), pts, view(int(scan_idx[r]))))
    out = []
    for tid in sorted(per):
        obs = sorted(per[tid], key=lambda o: (o.time_ns, o.snapshot_id))
        out.append((tid, obs))
    return out


def _require(path: Path, what: str) -> None:
    if not path.exists():
        raise InputError(f"{path}: no such file ({what})")


def scans_path(folder: Path, scans: str | Path | None = None) -> Path:
    """The scan table of a discovery folder: ``scans`` if given, else of ``folder/scans.parquet`` and
    the table the snapshots record they were made from, the one whose id they record (else the first
    that exists, which :func:`check_folder_made_together` then refuses, else ``folder/scans.parquet``)."""
    if scans is not None:
        return Path(scans)
    snap = folder / SNAPSHOTS_FILE
    src = read_metadata(snap).get("source") if snap.exists() else None
    return recorded_input(folder / SCANS_FILE, src, "scans")


def recorded_input(here: Path, source: Any, role: str) -> Path:
    """Of ``here`` and the ``role`` input a ``source`` records, the one with the id it records, else the
    first that exists, else ``here``: a folder's own copy is found after the folder moved, the recorded
    table when the folder has none (the README's ``out/scans.parquet`` beside ``out/disc``)."""
    cands = [here]
    if isinstance(source, dict) and isinstance(source.get(role), str):
        cands.append(Path(source[role]))
    there = [c for c in cands if c.exists()]
    want = source.get(f"{role}_id") if isinstance(source, dict) else None
    for c in there:
        if want is not None and input_id(c) == want:
            return c
    return there[0] if there else here


def discovery_folder_inputs(folder: Path, scans: str | Path | None = None) -> Path:
    """Check that a discovery folder holds its snapshots and tracks and that its scan table
    (:func:`scans_path`) is there, all made together (:func:`check_folder_made_together`); returns
    the scan table's path. The inputs of learn-shapes and build-models."""
    _require(folder / SNAPSHOTS_FILE, f"run `opal individuate SCANS --out {folder}` first")
    _require(folder / TRACKS_FILE, f"the snapshots have no tracks: run `opal track {folder}` first")
    scan_file = scans_path(folder, scans)
    if scans is None and not scan_file.exists():
        src = read_metadata(folder / SNAPSHOTS_FILE).get("source")
        there = src.get("scans") if isinstance(src, dict) and isinstance(src.get("scans"), str) else None
        other = there is not None and os.path.abspath(there) != os.path.abspath(scan_file)
        raise InputError(f"{scan_file}: no such file" + (f", nor {there}," if other else "")
                         + " (the scan table the snapshots were made from; pass it with --scans)")
    _require(scan_file, "the scan table given with --scans")
    check_folder_made_together(folder, scan_file)
    return scan_file


def check_folder_made_together(folder: Path, scan_file: Path) -> None:
    """Refuse a discovery folder whose tracks were not made from its snapshots, or whose snapshots
    were not made from ``scan_file`` (a stage re-run upstream and not below it, or another log's
    scan table)."""
    check_made_from(folder / TRACKS_FILE, "snapshots", folder / SNAPSHOTS_FILE,
                    f"run `opal track {folder} --force` after individuate")
    check_made_from(folder / SNAPSHOTS_FILE, "scans", scan_file,
                    "give the scan table they were made from with --scans, or re-run individuate")


def write_pair(tables: list[tuple[pa.Table, Path, pa.Schema, str]], *, params: Any, source: Any,
               extra: dict[str, Any], force: bool) -> None:
    """Write several artifacts all or none: each goes to a temporary file beside its destination
    and all are renamed into place together only when every one was written
    (:func:`~stages.artifacts.renamed_together`)."""
    for _, path, _, _ in tables:
        check_destination(path, force)
    with renamed_together():
        for t, path, schema, name in tables:
            write_table(t, path, schema, name, params=params, source=source, extra=extra, force=force)


def shown_ids(ids: Sequence[int], most: int = 10) -> str:
    """The distinct ``ids`` in order, the first ``most`` of them, for a message ("none" if empty)."""
    valid = sorted(set(ids))
    return ", ".join(str(v) for v in valid[:most]) + (", ..." if len(valid) > most else "") or "none"


def learn_shapes(folder: str | Path, params: ShapeParams | None = None, force: bool = False, *,
                 scans: str | Path | None = None, model_of: int | None = None) -> ShapesResult:
    """Read ``folder``'s snapshots and tracks and the scan table (:func:`scans_path`); write
    ``shapes.parquet`` and ``shape_events.parquet`` (all or none; an existing result needs
    ``force``).

    Raises :class:`InputError` when an input is missing or malformed, when the snapshots have no
    tracks, or when the tracks name snapshots (or the snapshots scans) that do not exist; and,
    writing nothing, when ``model_of`` (a tracker a figure is to show) has no model.
    """
    d = require_folder(folder)
    params = params or ShapeParams()
    check_destination(d / SHAPES_FILE, force)
    check_destination(d / SHAPE_EVENTS_FILE, force)
    scan_file = discovery_folder_inputs(d, scans)
    snaps = read_table(d / SNAPSHOTS_FILE, SNAPSHOT_INPUT_SCHEMA, "snapshots", columns=SNAPSHOT_INPUT_SCHEMA.names)
    tracks = read_table(d / TRACKS_FILE, TRACKS_INPUT_SCHEMA, "tracks", columns=TRACKS_INPUT_SCHEMA.names)
    scan_t = read_table(scan_file, SCAN_INPUT_SCHEMA, "scan", columns=SCAN_INPUT_SCHEMA.names)
    obs = observations_from_tables(snaps, tracks, scan_t, folder=d)
    models, events = build_shape_models(obs, params)
    res = learn_shapes_core(models, events, params)
    if tracks.num_rows == 0:
        res.warnings.append(f"{d / TRACKS_FILE}: no tracks (no tracker followed a snapshot), so no shape models")
    if model_of is not None and all(m.tracker_id != model_of for m in res.models):
        raise InputError(f"{d / TRACKS_FILE}: tracker {model_of} yields no shape model (trackers with models: "
                         f"{shown_ids([m.tracker_id for m in res.models])}); nothing written")
    source = {**made_from("snapshots", d / SNAPSHOTS_FILE), **made_from("tracks", d / TRACKS_FILE),
              **made_from("scans", scan_file), "scans_source": read_metadata(scan_file).get("source", {})}
    write_pair([(shapes_table(res), d / SHAPES_FILE, SHAPES_SCHEMA, "shapes"),
                (events_table(res.events), d / SHAPE_EVENTS_FILE, SHAPE_EVENTS_SCHEMA, "shape_events")],
               params=to_dict(params), source=source, extra={"counts": res.counts(), "warnings": res.warnings},
               force=force)
    return res


def read_shapes(path: str | Path) -> pa.Table:
    return read_table(path, SHAPES_SCHEMA, "shapes")


def read_shape_events(path: str | Path) -> pa.Table:
    return read_table(path, SHAPE_EVENTS_SCHEMA, "shape_events")


def image_snapshots(row: dict[str, Any]) -> list[FloatArray]:
    """The standard-image snapshots (list of (N_i, 2)) of one ``shapes.parquet`` row (a dict)."""
    xs, ys = np.asarray(row["xs"], np.float64), np.asarray(row["ys"], np.float64)
    cuts = np.cumsum(np.asarray(row["snapshot_sizes"], np.int64))[:-1]
    return [np.c_[a, b] for a, b in zip(np.split(xs, cuts), np.split(ys, cuts))] if len(xs) else []
