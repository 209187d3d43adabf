"""Structural shape models from discovery output (Modayil thesis §5.3, §5.5.1).

A shape model ``M = {(S, p_S)}`` (:class:`stages.align.ShapeModel`) is built for every *observation*
of a still object: the scans in which the object was tracked, each with its support (the beams of
the object's snapshots in that scan) and the laser pose of the scan table (the localisation pose).
The model is then aligned by minimising the boundary violation BV (eq. 5.4, :func:`stages.align.align`).

Pure core
---------
:func:`observations` groups tracker histories into observations:

1. *Still segments.* A tracker's snapshots in scan order; the object is taken to have moved at a
   snapshot whose centre ``μ`` lies farther than ``r_a + r + move_tolerance`` from the segment's
   anchor ``(μ_a, r_a)`` (its first snapshot): for a still object both centres of mass lie inside
   the object, so they are never farther apart than the two snapshots' radii (our rule). The
   segment ends there and a new one starts, anchored at that snapshot. A segment also ends where
   the tracker went unseen for longer than ``merge_gap_s``: a tracker that tolerates breaks of any
   length while its object is still (``stages.track``'s object permanence) cannot tell an object
   from another put in its place while the robot looked away (the ``circling`` scenario swaps
   objects at one spot), so a long break is treated like the end of a tracker, as the thesis's
   tracker (two missing frames) would have it.
2. *Merging trackers of one observation.* A tracker ends when the object leaves the field of view
   (the laser sees ±90°) and a new one starts when it comes back, so one observation is often
   covered by several trackers (and an object with separate parts, a chair's legs, by several at
   once). Segments are taken in order of their first scan; a segment joins the group whose disc
   (median snapshot centre ``c_g``, median snapshot radius ``r_g``) overlaps its own, ``‖c_s − c_g‖
   < r_s + r_g + merge_distance``, nearest first, provided the group's last scan is at most
   ``merge_gap_s`` before the segment's first (the trackers overlap in location while the object is
   still, and follow one another in time). Otherwise it founds a new group. Two observations of
   objects placed at the same spot are kept apart by the time between them: the robot leaves, the
   object is removed and the next one placed. In the ``circling`` scenario (a square path, seed 1)
   the object is out of view for at most 6 s within an observation (the second half of each side,
   where it is behind the robot's left) but for at least 10.7 s between two observations; three
   breaks of 11–20 s within one (of 142) split that observation in two.
3. *Support per scan.* The union of the beams of the group's snapshots in that scan.

:func:`build_model` turns a group into a :class:`ShapeModel` and aligns it. Scans are checked first:
a scan with a NaN pose is dropped (counted), one whose support lacks a bound (the object at the edge
of the field of view) or whose bound is occluded is *ignored* by BV (counted, §5.3). Deviations from
the thesis, all ours and all parameters:

* *Porous objects.* When at least ``porous_share`` of the scans have a gap inside their support (a
  chair's legs, a wheelchair's tubes), a scan is usable only if ``align.bound_margin`` (7) beams
  exist beyond each bound beam: a porous object cut off by the field of view's edge has a "bound"
  that passes through a gap between its parts while more of it lies beyond the last beam. Solid
  objects keep the thesis's rule (the bound beam exists).
* *Which scans.* Of the usable scans at most ``max_scans`` (32) are kept, spread over the bearings of
  the laser around the object (:func:`spread_views`; BV has a term per ordered pair of scans, so its
  cost grows with the square of their number), starting from the scan with the most beams on the
  object and, of scans from nearly one bearing, preferring more beams (``view_quality_weight``).
  Spread in time instead, the turns in place at the corners of the robot's square gave most of a
  model's scans from one place; started from the first scan, the sampling took the robot's approach
  from 2 m, where an office chair showed 4 beams and BV left that scan free to slide 8-10 cm into the
  chair's hull (a porous object's points may lie anywhere inside the others' bounds). With 16 scans
  instead of 32, the porous models saw fewer sides (big chair: perimeter σ 3.6 cm against 1.5 cm).
* *Headings.* ``align.heading_prior`` (0.01 m) pulls each heading towards its localisation value
  (:class:`stages.align.AlignParams`): BV is flat along a turn of a scan about the object, and on the
  porous chairs the headings drifted (5-15 cm pose errors on circling seeds 1-2).
* *Interior errors from one line of sight.* ``align.interior_min_angle`` (20°) keeps e_I (eq. 5.3)
  only between scans whose lines of sight to the silhouette differ by at least that much: from
  nearly the same bearing the other scan's 1° beams miss the one-beam sliver between the object and
  bound rays about half the time, so the thesis's "improbable" does not hold there. On the
  wheelchair's models (most scans from a few bearings) such e_I carried 90-98 % of BV at the true
  poses, and minimising them moved scans 1-2 cm off (perimeter σ 2.61 cm on circling seed 1).
* *Inconsistent scans.* The simulated laser's rays are thin: a part narrower than the gap between
  two beams (an office chair's 2 cm arm post end-on, a wheelchair's 2.5 cm tubes at 1.4 m) can be
  missed, and the bound ray of that scan then passes through the object, violated even at the true
  poses; or, when the missed part forms another scan's silhouette, no point of that scan comes near
  the other's silhouette ray. After alignment, while the largest exterior error exceeds
  ``reject_tolerance`` or the largest interior error ``reject_interior_tolerance``, up to
  ``reject_rounds`` rounds drop the scans whose bound rays carry exterior errors, or whose points
  carry interior errors, of at least ``reject_share`` of the largest (in units of the two
  tolerances; or the worst alone, if that would leave fewer than ``min_scans``) and re-align.
* *Moving groups.* Rule 1 lets a snapshot centre wander ``r_a + r + move_tolerance`` (about 0.6 m for
  a pair of legs) and rule 2 joins the pieces, so a person walking past a fixed laser made "still"
  groups 1-1.4 m long, aligned by moving the laser metres. Before alignment, a group is refused
  when later scans see through at least ``max_see_through`` of its earlier endpoints
  (:func:`see_through_share`): the beams towards where the object was pass beyond it, or, from the
  same place, meet it nearer or farther. A still object is never seen through, but at its silhouette
  under pose error.
* *Flung scans.* An aligned pose more than ``max_pose_shift`` from its localisation pose (after the
  rigid fit) makes the model re-aligned with a weak prior to the localisation poses, kept only if
  it stays as consistent. A pose still that far from its localisation pose then (``refuse_flung``)
  leaves the group without a model: localisation errs by centimetres, and a pedestrian's scans a
  fixed laser saw while they walked were "aligned" by moving the laser 2.5 m.

A group with fewer than ``min_scans`` usable scans, or whose hull is degenerate, yields no model: it
is counted among the skipped groups with a reason, never a crash or a NaN.

Shell
-----
:func:`build_models` reads ``DIR/scans.parquet``, ``DIR/snapshots.parquet`` and ``DIR/tracks.parquet``
and writes ``DIR/models.parquet`` (:data:`MODEL_SCHEMA`); :func:`load_models` reads it back and
rebuilds the :class:`ShapeModel` objects (raw or aligned poses) from the scan table.

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor Experience*,
PhD thesis, University of Texas at Austin, 2007, §5.3, §5.5.1.
"""

from __future__ import annotations

import math
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dataclasses import replace

from .align import AlignParams, Scan, ShapeModel, align, error_vectors, pose_errors
from .artifacts import (artifact_file, check_destination, check_made_from, made_from, read_metadata, read_table,
                        require_folder, write_table)
from .errors import InputError, ParameterError
from .params import field, to_dict, validate

MODELS_FILE = artifact_file("models")

_F64L = pa.list_(pa.float64())
MODEL_SCHEMA = pa.schema([
    pa.field("model_id", pa.int64(), nullable=False),
    pa.field("tracker_ids", pa.list_(pa.int64()), nullable=False),
    pa.field("scan_index", pa.list_(pa.int64()), nullable=False),       # the scans kept, in time order
    pa.field("support", pa.list_(pa.list_(pa.int32())), nullable=False),  # beams per kept scan
    pa.field("used", pa.list_(pa.bool_()), nullable=False),               # took part in BV
    pa.field("raw_x", _F64L, nullable=False),                             # m, localisation poses
    pa.field("raw_y", _F64L, nullable=False),
    pa.field("raw_theta", _F64L, nullable=False),                         # rad
    pa.field("aligned_x", _F64L, nullable=False),                         # m, after align()
    pa.field("aligned_y", _F64L, nullable=False),
    pa.field("aligned_theta", _F64L, nullable=False),
    pa.field("true_x", _F64L),                                            # m, simulated logs only
    pa.field("true_y", _F64L),
    pa.field("true_theta", _F64L),
    pa.field("start_time_ns", pa.int64(), nullable=False),
    pa.field("end_time_ns", pa.int64(), nullable=False),
    pa.field("center_x", pa.float64(), nullable=False),                   # m, median snapshot centre
    pa.field("center_y", pa.float64(), nullable=False),
    pa.field("bv_before", pa.float64(), nullable=False),                  # m², eq. 5.4
    pa.field("bv_after", pa.float64(), nullable=False),
    pa.field("max_exterior_before", pa.float64(), nullable=False),        # m
    pa.field("max_exterior_after", pa.float64(), nullable=False),
    pa.field("hull_area", pa.float64(), nullable=False),                  # m², aligned model
    pa.field("hull_perimeter", pa.float64(), nullable=False),             # m
    pa.field("hull_area_raw", pa.float64(), nullable=False),              # m², raw poses
    pa.field("hull_perimeter_raw", pa.float64(), nullable=False),         # m
    pa.field("solver", pa.string(), nullable=False),
    pa.field("converged", pa.bool_(), nullable=False),
    pa.field("align_seconds", pa.float64(), nullable=False),
    pa.field("n_scans_tracked", pa.int32(), nullable=False),              # scans with a snapshot
    pa.field("n_scans_used", pa.int32(), nullable=False),
    pa.field("n_scans_no_bound", pa.int32(), nullable=False),
    pa.field("n_scans_occluded", pa.int32(), nullable=False),
    pa.field("n_scans_bad_pose", pa.int32(), nullable=False),
    pa.field("n_scans_thinned", pa.int32(), nullable=False),              # usable, left out (max_scans)
    pa.field("n_scans_inconsistent", pa.int32(), nullable=False),         # rejected (reject_tolerance)
    pa.field("entity_id", pa.int64()),                                    # beam_labels majority (sim)
    pa.field("entity_purity", pa.float64()),                              # share of beams on it
])


@dataclass(frozen=True)
class StructuralParams:
    """How observations are cut from tracker histories and turned into shape models (ours, §5.3)."""

    move_tolerance: float = field(0.10, unit="m", lo=0.0, hi=10.0,
                                  doc="the object moved when a snapshot centre is farther than r_a + r + "
                                      "this from the still segment's anchor")
    merge_distance: float = field(0.30, unit="m", lo=0.0, hi=10.0,
                                  doc="trackers of one observation: discs (median centre, median radius) "
                                      "closer than this")
    merge_gap_s: float = field(8.0, unit="s", lo=0.0, hi=1e6,
                               doc="one observation: at most this long between a tracker's end and the next "
                                   "one's start, or unseen within one tracker")
    min_support: int = field(3, unit="beams", lo=1, hi=100_000,
                             doc="a scan whose support has fewer beams is dropped")
    min_scans: int = field(8, unit="scans", lo=2, hi=100_000,
                           doc="a group with fewer usable scans yields no model")
    max_scans: int = field(32, unit="scans", lo=2, hi=100_000,
                           doc="at most this many usable scans per model, spread over the bearings of "
                               "the laser around the object (spread_views)")
    # ours: a radial approach gives many scans from one bearing, the first from far away with a few
    # beams on the object (4 beams of an office chair at 2.2 m: weakly constrained by BV, flung 10 cm)
    view_quality_weight: float = field(0.05, unit="rad", lo=0.0, hi=10.0,
                                       doc="spread_views: the bearing distance (0.05 rad ≈ 3°) worth the "
                                           "largest support (beams on the object); 0 = bearings alone, "
                                           "from the first scan")
    # ours: the simulator's thin rays miss thin parts (chair legs, 1.25-2.5 cm) between 1° beams; a scan
    # that missed one at its edge has a bound ray through the object, violated even at the true poses
    reject_tolerance: float = field(0.01, unit="m", lo=0.0, hi=10.0,
                                    doc="after alignment, a largest exterior error (max ‖e_L‖, ‖e_R‖, eq. 5.1–5.2) "
                                        "above this starts a round of rejecting inconsistent scans (1 cm: the "
                                        "sensor's precision, §5.5.1)")
    # ours: a scan that missed a thin part (a 2.5 cm tube between 1° beams at 1.7 m) has no point near
    # another scan's silhouette ray when that part forms the silhouette; its e_I stays long at the
    # optimum. Circling seed 1: the first scan of wheelchair#2 (24 beams, 1.7 m; its neighbours 32-41)
    # missed the left footrest tube, e_I 1.3 cm in its model (every other model ≤ 0.9 cm) and 7-9 cm
    # against wheelchair#4's scans from the other side, f_C 0.015 m² (0.0009 without that scan)
    reject_interior_tolerance: float = field(0.01, unit="m", lo=0.0, hi=10.0,
                                             doc="after alignment, an interior error e_I,S,T (eq. 5.3) longer than "
                                                 "this also starts a round of rejection, charged to T "
                                                 "(the scan whose points miss S's silhouette, ours)")
    reject_rounds: int = field(8, unit="rounds", lo=0, hi=100,
                               doc="rounds of rejection; each drops the scans whose bound rays carry "
                                   "exterior errors at least reject_share of the largest, then re-aligns")
    reject_replace: bool = field(False, doc="rejected scans are replaced by other usable scans of the "
                                 "observation (spread_views again) instead of leaving the model smaller")
    reject_share: float = field(0.5, lo=0.0, hi=1.0,
                                doc="a round drops every scan whose bound rays carry an exterior error at "
                                    "least this share of the largest (1: only the worst scan)")
    max_pose_shift: float = field(0.20, unit="m", lo=0.0, hi=100.0,
                                  doc="an aligned pose farther than this from its localisation pose (after "
                                      "the rigid fit) makes the model re-aligned with a weak prior")
    fallback_prior_weight: float = field(1e-2, unit="m", lo=0.0, hi=1.0,
                                         doc="AlignParams.lm_prior_weight of that re-alignment")
    # ours: a pose known to a few cm moved by metres is no alignment (people walking past a fixed
    # laser, whose pose is exact, were "aligned" by moving it 2.5 m and their hulls grew sixfold)
    refuse_flung: bool = field(True, doc="a group whose aligned poses still lie more than max_pose_shift "
                               "from their localisation poses after that re-alignment yields no model "
                               "(skipped as flung)")
    # ours: rule 1 lets a snapshot centre wander r_a + r + move_tolerance, about 0.6 m for a pair of
    # legs, and rule 2 joins the pieces: people walking past a fixed laser (positive_1, the
    # stationary demo bag) made "still" groups spanning 1-1.4 m, aligned by moving the laser metres.
    # Measured share (30 scans, 20 endpoints each, the group's laser poses): still objects 0-0.065
    # (discovery seeds 1-2, 40 groups) and 0-0.014 (circling seed 1, 50); pedestrians median 0.63
    # (66 groups, 64 at 0.3 or more). A fixed 2° window alone gave still objects up to 0.23 (near
    # ones under pose error) and refused two at 8 cm of localisation error
    max_see_through: float = field(0.3, lo=0.0, hi=1.0,
                                   doc="a group whose later scans see through at least this share of its "
                                       "earlier endpoints (see_through_share) moved, and yields no model "
                                       "(ours: a still object is never seen through; 1 = no test)")
    see_through_margin: float = field(0.15, unit="m", lo=0.0, hi=10.0,
                                      doc="an endpoint is seen through when a later scan's beams towards it "
                                          "all read at least this much farther (or no return)")
    see_through_halfwidth: float = field(math.radians(2.0), unit="rad", lo=0.0, hi=0.5,
                                         doc="... every beam within this angle of its bearing, so that a "
                                             "silhouette endpoint shifted by the pose error is not one")
    see_through_lateral: float = field(0.15, unit="m", lo=0.0, hi=10.0,
                                       doc="... and every beam within this of it across the line of sight at its "
                                           "range: a pose error's angle grows as the object nears")
    see_through_same_view: float = field(0.10, unit="m", lo=-1.0, hi=10.0,
                                         doc="... and, for two scans taken within this of each other, when "
                                             "the later one sees the object along the endpoint's beam more "
                                             "than see_through_margin nearer or farther (it moved along the "
                                             "line of sight; < 0: never)")
    porous_share: float = field(0.25, lo=0.0, hi=1.0,
                                doc="an observation is porous when at least this share of its scans have a "
                                    "gap inside the support; only porous ones get align.bound_margin (ours)")
    # ours: 7 beams = 7°, about the gaps between a big chair's legs and boards seen from ~1 m. On
    # circling seeds 1 and 2 (chairs and wheelchair, 20 models each) margins of 0/5/6/7/10 beams give
    # 10-16/19/18-20/20/20 models with a largest exterior error < 1 cm; the wider the margin the fewer
    # sides a big porous object is seen from with both bounds (10: several models from one side, which
    # f_C cannot tell from a bigger or smaller chair). Applied to porous observations only: on solid
    # objects the margin costs the views that cover their far sides
    # ours: heading_prior 0.01 m (the sensor's precision) holds BV's flat direction, a turn of a scan
    # about the object (porous chairs: 5-15 cm pose errors without it on circling seeds 1-2)
    # ours: interior_min_angle 20° (every object): e_I only between scans whose lines of sight to the
    # silhouette differ by 20° or more (AlignParams.interior_min_angle). build_model on the 50 models of
    # circling seeds 1 / 2 (with reject_interior_tolerance): 10° gave pose error medians 0.93 / 0.97 cm
    # and wheelchair perimeter σ 2.03 / 2.44 cm, 20° gives 0.95 / 0.97 cm and σ 1.61 / 0.70 (largest
    # σ of any object 1.61 / 1.39); the thesis's e_I (0°, without the interior rejection) gave 1.00 /
    # 1.43 cm (wheelchairs alone on seed 2) and σ 2.61 / 10.3. Wheelchair σ at 15° / 20° / 30°: 2.10 /
    # 1.61 / 1.81 (seed 1), 1.11 / 0.70 / 1.46 (seed 2)
    align: AlignParams = field(AlignParams(bound_margin=7, heading_prior=0.01,
                                           interior_min_angle=math.radians(20.0)),
                               doc="BV alignment (solver, error vectors; bound_margin 7 beams: a porous object "
                                   "cut off by the field of view's edge has a bound ray through a gap between "
                                   "its parts; heading_prior 0.01 m: the localisation's headings are accurate, "
                                   "§5.5.1; interior_min_angle 20°: e_I only where S and T see S's silhouette "
                                   "from lines of sight at least 20° apart)")

    def __post_init__(self) -> None:
        validate(self)
        if self.max_scans < self.min_scans:
            raise ParameterError(f"StructuralParams.max_scans = {self.max_scans} is below min_scans = "
                                 f"{self.min_scans}")


class StructuralWarning(UserWarning):
    """A group of snapshots that yielded no model, or scans that were dropped."""


# --- pure core: observations ---------------------------------------------------------------------------

@dataclass
class Observation:
    """Snapshots of one still object: ``tracker_ids``; ``scans`` (n,) sorted scan indices; ``support``
    the beams per scan (union over the group's snapshots); ``centre`` (2,) m the median snapshot centre;
    ``times_ns`` (n,) the scans' times."""

    tracker_ids: list[int]
    scans: np.ndarray
    support: list[np.ndarray]
    centre: np.ndarray
    times_ns: np.ndarray


@dataclass
class _Segment:
    tracker: int
    rows: list[int] = dc_field(default_factory=list)


def spread_views(positions: np.ndarray, centre: np.ndarray, k: int, quality: np.ndarray | None = None,
                 quality_weight: float = 0.0) -> np.ndarray:
    """Indices (sorted) of at most ``k`` of the laser ``positions`` (n, 2) spread as evenly as possible
    over the bearings around ``centre``: farthest-point sampling on the circle of bearings (ours). A
    robot that turns in place in front of an object takes many scans from one place; spreading in time
    would give that place most of a model's scans.

    With ``quality`` (n,) (e.g. the support's size) the sampling starts from the best scan and scores
    each candidate by its bearing distance (rad) plus ``quality_weight · quality / max(quality)``: of
    scans from nearly one bearing (a radial approach) the better is taken. Without it, it starts from
    the first and time order breaks ties."""
    n = len(positions)
    if n <= k:
        return np.arange(n)
    b = np.arctan2(positions[:, 1] - centre[1], positions[:, 0] - centre[0])
    bonus = np.zeros(n)
    first = 0
    if quality is not None and quality_weight > 0:
        q = np.asarray(quality, dtype=np.float64)
        bonus = quality_weight * q / max(float(q.max()), 1e-12)
        first = int(np.argmax(q))
    sel = [first]
    d = np.abs((b - b[first] + np.pi) % (2 * np.pi) - np.pi)
    d[first] = -np.inf
    for _ in range(k - 1):
        j = int(np.argmax(d + bonus))  # the first of the best (time order breaks ties)
        sel.append(j)
        d = np.minimum(d, np.abs((b - b[j] + np.pi) % (2 * np.pi) - np.pi))
        d[j] = -np.inf
    return np.sort(np.asarray(sel, dtype=np.intp))


def still_segments(scan: np.ndarray, cx: np.ndarray, cy: np.ndarray, radius: np.ndarray,
                   move_tolerance: float, times_ns: np.ndarray | None = None,
                   max_gap_s: float = math.inf) -> list[np.ndarray]:
    """Cut one tracker's snapshots (given in scan order) where the object moved, or where the tracker
    went unseen for longer than ``max_gap_s`` (``times_ns`` given; rule 1 of the module docstring).
    Returns index arrays into the inputs."""
    n = len(scan)
    if n == 0:
        return []
    cuts = [0]
    a = 0
    gap_ns = max_gap_s * 1e9
    for i in range(1, n):
        d = math.hypot(cx[i] - cx[a], cy[i] - cy[a])
        broke = times_ns is not None and float(times_ns[i] - times_ns[i - 1]) > gap_ns
        if broke or d > radius[a] + radius[i] + move_tolerance:
            cuts.append(i)
            a = i
    cuts.append(n)
    return [np.arange(cuts[k], cuts[k + 1]) for k in range(len(cuts) - 1)]


def observations(snapshots: pa.Table, tracks: pa.Table, params: StructuralParams | None = None
                 ) -> list[Observation]:
    """Group tracker histories into observations of still objects (rules 1–3 of the module docstring).

    ``snapshots``: snapshot_id, scan_index, time_ns, center_x, center_y, radius, beams;
    ``tracks``: tracker_id, snapshot_id. Snapshots no tracker holds are ignored.
    """
    p = params or StructuralParams()
    need_s = ["snapshot_id", "scan_index", "time_ns", "center_x", "center_y", "radius", "beams"]
    for name, t, need in (("snapshots", snapshots, need_s), ("tracks", tracks, ["tracker_id", "snapshot_id"])):
        lack = [c for c in need if c not in t.column_names]
        if lack:
            raise InputError(f"{name}: missing column(s) {', '.join(lack)}; found {', '.join(t.column_names)}")
    sid = snapshots["snapshot_id"].to_numpy()
    order = np.argsort(sid, kind="stable")
    t_sid = tracks["snapshot_id"].to_numpy()
    pos = np.searchsorted(sid[order], t_sid)
    pos = np.clip(pos, 0, max(len(sid) - 1, 0))
    if len(t_sid) and (len(sid) == 0 or np.any(sid[order][pos] != t_sid)):
        raise InputError("tracks refer to snapshots that the snapshot table does not hold")
    row = order[pos] if len(t_sid) else np.zeros(0, dtype=np.int64)
    tid = tracks["tracker_id"].to_numpy()
    scan = snapshots["scan_index"].to_numpy().astype(np.int64)
    tns = snapshots["time_ns"].to_numpy().astype(np.int64)
    cx, cy = snapshots["center_x"].to_numpy(), snapshots["center_y"].to_numpy()
    rad = snapshots["radius"].to_numpy()
    beams = snapshots["beams"].to_pylist()

    # 1. still segments per tracker
    segs: list[np.ndarray] = []
    seg_tracker: list[int] = []
    o = np.lexsort((scan[row], tid))
    tid_o, row_o = tid[o], row[o]
    bounds = np.flatnonzero(np.r_[True, tid_o[1:] != tid_o[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        r = row_o[a:b]
        ok = np.isfinite(cx[r]) & np.isfinite(cy[r]) & np.isfinite(rad[r])
        r = r[ok]
        for s in still_segments(scan[r], cx[r], cy[r], rad[r], p.move_tolerance, tns[r], p.merge_gap_s):
            segs.append(r[s])
            seg_tracker.append(int(tid_o[a]))
    # 2. merge segments of one observation
    segs_order = sorted(range(len(segs)), key=lambda k: (int(scan[segs[k][0]]), seg_tracker[k]))
    groups: list[dict[str, Any]] = []
    gap_ns = p.merge_gap_s * 1e9
    for k in segs_order:
        r = segs[k]
        c = np.array([np.median(cx[r]), np.median(cy[r])])
        rs = float(np.median(rad[r]))
        best, best_d = None, math.inf
        for g in groups:
            if tns[r[0]] - g["end_ns"] > gap_ns:
                continue
            d = float(np.hypot(*(g["centre"] - c)))
            if d < rs + g["radius"] + p.merge_distance and d < best_d:
                best, best_d = g, d
        if best is None:
            groups.append({"rows": [r], "trackers": [seg_tracker[k]], "end_ns": int(tns[r[-1]]), "centre": c,
                           "radius": rs})
        else:
            best["rows"].append(r)
            if seg_tracker[k] not in best["trackers"]:
                best["trackers"].append(seg_tracker[k])
            best["end_ns"] = max(best["end_ns"], int(tns[r[-1]]))
            allr = np.concatenate(best["rows"])
            best["centre"] = np.array([np.median(cx[allr]), np.median(cy[allr])])
            best["radius"] = float(np.median(rad[allr]))
    # 3. support per scan
    out = []
    for g in groups:
        allr = np.concatenate(g["rows"])
        sc = scan[allr]
        uniq = np.unique(sc)
        sup = []
        times = np.empty(len(uniq), dtype=np.int64)
        for i, s in enumerate(uniq):
            rr = allr[sc == s]
            sup.append(np.unique(np.concatenate([np.asarray(beams[j], dtype=np.int32) for j in rr])))
            times[i] = tns[rr[0]]
        out.append(Observation(sorted(g["trackers"]), uniq, sup, g["centre"], times))
    return out


# --- pure core: one model ------------------------------------------------------------------------------

@dataclass
class ScanData:
    """What a model needs from the scan table, for a set of scans (rows aligned with ``index``):
    ``ranges`` list of (n_beams,) arrays, ``angle_min``, ``angle_increment`` (rad), ``pose`` (n, 3),
    ``true_pose`` (n, 3) or None, ``labels`` list of arrays or None."""

    index: np.ndarray
    ranges: list[np.ndarray]
    angle_min: np.ndarray
    angle_increment: np.ndarray
    pose: np.ndarray
    true_pose: np.ndarray | None
    labels: list[np.ndarray | None] | None

    def row(self, scan_index: int) -> int:
        return int(np.searchsorted(self.index, scan_index))


@dataclass
class BuiltModel:
    """A built and aligned model: its :class:`Observation`, the scans kept (``scans`` indices into the
    scan table, ``support``), ``raw`` and ``aligned`` poses (n, 3), ``true`` poses or None, the
    :class:`stages.align.AlignResult` figures and the counts; ``entity_id`` and ``entity_purity``
    from the beam labels (None without labels)."""

    obs: Observation
    scans: np.ndarray
    support: list[np.ndarray]
    used: np.ndarray
    raw: np.ndarray
    aligned: np.ndarray
    true: np.ndarray | None
    result: Any
    hull_area: float
    hull_perimeter: float
    hull_area_raw: float
    hull_perimeter_raw: float
    n_tracked: int
    n_no_bound: int
    n_occluded: int
    n_bad_pose: int
    n_thinned: int
    n_inconsistent: int
    entity_id: int | None
    entity_purity: float | None

    def model(self, aligned: bool = True, data: ScanData | None = None) -> ShapeModel:
        return self.result.model if aligned else self.result.model.with_poses(self.raw)


SEE_THROUGH_SCANS = 30
SEE_THROUGH_POINTS = 20
""":func:`see_through_share` samples at most this many of a group's scans, evenly in time, and this
many endpoints of each, evenly over its support."""


def see_through_share(ranges: Sequence[np.ndarray], support: Sequence[np.ndarray], pose: np.ndarray,
                      angle_min: np.ndarray, angle_increment: np.ndarray, margin: float = 0.15,
                      halfwidth: float = math.radians(2.0), same_view: float = 0.1, lateral: float = 0.15
                      ) -> tuple[float, int]:
    """How often later scans see through earlier endpoints of one object (ours; rows in time order).

    For scans ``i < j`` of those sampled (:data:`SEE_THROUGH_SCANS`, :data:`SEE_THROUGH_POINTS`), each
    endpoint of scan ``i``'s support (at its laser ``pose``) that lies within scan ``j``'s field of view
    is a trial; it is *seen through* when every beam of ``j`` within ``halfwidth`` of its bearing, and
    within ``lateral`` (m) of it at its range, reads more than ``margin`` beyond it (or no return):
    the space the object filled is empty; or, when the two laser positions lie within ``same_view`` of
    each other, when ``j`` sees the object along the endpoint's beam more than ``margin`` nearer or
    farther (it moved along the line of sight). A fan of a full turn wraps. Returns (share, trials);
    (0, 0) with no trial. A still object blocks those beams (but where a pose error moves its
    silhouette by more than the window: the window's ``lateral`` part keeps that error's angle, which
    grows as the object nears); one that moved away leaves them free."""
    n = len(ranges)
    pick = np.unique(np.linspace(0, n - 1, min(SEE_THROUGH_SCANS, n)).round().astype(int)) if n else np.zeros(0, int)
    pts = []
    for i in pick:
        sup = np.asarray(support[i])
        sup = sup[np.linspace(0, sup.size - 1, min(SEE_THROUGH_POINTS, sup.size)).round().astype(int)] if sup.size \
            else sup
        r = np.asarray(ranges[i], dtype=np.float64)[sup]
        a = pose[i, 2] + angle_min[i] + sup * angle_increment[i]
        pts.append(np.c_[pose[i, 0] + r * np.cos(a), pose[i, 1] + r * np.sin(a)][np.isfinite(r)])
    seen = trials = 0
    for k, i in enumerate(pick[:-1]):
        p = pts[k]
        if not len(p):
            continue
        for j in pick[k + 1:]:
            r_j = np.asarray(ranges[j], dtype=np.float64)
            nb, inc = r_j.size, float(angle_increment[j])
            if not inc or not nb:
                continue
            dx, dy = p[:, 0] - pose[j, 0], p[:, 1] - pose[j, 1]
            dist = np.hypot(dx, dy)
            # the beam towards each endpoint, counted from angle_min the way the fan turns (mod a turn)
            off = ((np.arctan2(dy, dx) - pose[j, 2] - angle_min[j]) * np.sign(inc)) % (2 * np.pi)
            b = np.round(off / abs(inc)).astype(np.int64)
            full = nb * abs(inc) >= 2 * np.pi - 1e-9
            half = np.maximum(halfwidth, np.arctan2(lateral, np.maximum(dist, 1e-9)))
            w = np.floor(half / abs(inc)).astype(np.int64)
            if full:
                b %= nb
                ok = np.ones(len(p), dtype=bool)
            else:
                ok = (b - w >= 0) & (b + w < nb)
            if not ok.any():
                continue
            wmax = int(w[ok].max())
            steps = np.arange(-wmax, wmax + 1)[None, :]
            idx = b[ok][:, None] + steps
            window = r_j[idx % nb if full else np.clip(idx, 0, nb - 1)]
            window = np.where(np.isnan(window) | (np.abs(steps) > w[ok][:, None]), np.inf, window)
            trials += int(ok.sum())
            moved = window.min(axis=1) > dist[ok] + margin
            if math.hypot(pose[j, 0] - pose[i, 0], pose[j, 1] - pose[i, 1]) <= same_view:
                # from (nearly) the same place the object, where j sees it, lies where i saw it: an
                # object that moved along the line of sight is not seen through, but is met elsewhere
                on = np.isin(b[ok] % nb, np.asarray(support[j]))
                moved |= on & (np.abs(r_j[b[ok] % nb] - dist[ok]) > margin)
            seen += int(np.count_nonzero(moved))
    return (seen / trials if trials else 0.0), trials


def build_model(obs: Observation, data: ScanData, params: StructuralParams | None = None
                ) -> tuple[BuiltModel | None, str]:
    """Build and align the shape model of one observation. Returns ``(model, "")`` or ``(None, reason)``
    when the group yields no model (see the module docstring)."""
    from .recognize import hull

    p = params or StructuralParams()
    cand: list[tuple[int, Scan, np.ndarray, np.ndarray | None]] = []
    n_bad = n_nb = n_occ = 0
    usable: list[bool] = []
    for s, sup in zip(obs.scans, obs.support):
        i = data.row(int(s))
        if i >= len(data.index) or data.index[i] != s:
            raise InputError(f"scan {int(s)} of tracker(s) {obs.tracker_ids} is not in the scan table")
        pose = data.pose[i]
        if not np.all(np.isfinite(pose)):
            n_bad += 1
            continue
        r = data.ranges[i]
        sup = sup[(sup >= 0) & (sup < r.size)]
        sup = sup[np.isfinite(r[sup])]
        if sup.size < p.min_support:
            continue
        sc = Scan.from_fan(r, sup, float(data.angle_min[i]), float(data.angle_increment[i]))
        tp = data.true_pose[i] if data.true_pose is not None else None
        cand.append((int(s), sc, pose, tp))
    # porous (ours): a gap inside the support in at least porous_share of the scans; only then may a
    # bound beam pass through a gap between parts, and only then is AlignParams.bound_margin applied
    gaps = [bool(np.any(np.diff(c[1].support) > 1)) for c in cand]
    porous = bool(cand) and float(np.mean(gaps)) >= p.porous_share
    ap = p.align if porous else replace(p.align, bound_margin=0)
    for c in cand:
        why = c[1].unusable(ap.skip_occluded_bounds, ap.bound_margin)
        n_nb += why == "no_bound"
        n_occ += why == "occluded"
        usable.append(not why)
    u = np.flatnonzero(np.array(usable, dtype=bool))
    if u.size < p.min_scans:
        return None, (f"{u.size} usable scans (< min_scans {p.min_scans}; {n_nb} without a bound, {n_occ} "
                      f"occluded, {n_bad} with a NaN pose)")
    # moving (ours): tested on the groups that would otherwise be built
    if p.max_see_through < 1.0:
        rows = [data.row(c[0]) for c in cand]
        share, trials = see_through_share([data.ranges[i] for i in rows], [c[1].support for c in cand],
                                          np.array([c[2] for c in cand], dtype=np.float64),
                                          data.angle_min[rows], data.angle_increment[rows],
                                          p.see_through_margin, p.see_through_halfwidth, p.see_through_same_view,
                                          p.see_through_lateral)
        if share >= p.max_see_through:
            return None, (f"moving: later scans see through its earlier endpoints ({share * 100:.0f} %, ≥ "
                          f"max_see_through {p.max_see_through:g}; {trials} trials)")

    def spread(idx: np.ndarray) -> np.ndarray:
        """At most max_scans of the candidates ``idx``, spread over the bearings (spread_views)."""
        return idx[spread_views(np.array([cand[k][2][:2] for k in idx]).reshape(-1, 2), obs.centre, p.max_scans,
                                np.array([cand[k][1].support.size for k in idx]), p.view_quality_weight)]

    keep = spread(u)
    n_thin = int(u.size - keep.size)
    kept = [cand[k] for k in keep]
    model = ShapeModel(tuple(c[1] for c in kept), np.array([c[2] for c in kept], dtype=np.float64))
    res = align(model, ap)
    n_incons = 0
    rejected = np.zeros(len(cand), dtype=bool)
    for _ in range(p.reject_rounds):
        ev = error_vectors(res.model, ap)
        # the scan owning the bound ray that others' points cross (eq. 5.1-5.2: e_{L,S,T} is S's point
        # beyond T's ray): a scan that missed a thin part at its edge has a ray through the object; and
        # the scan T whose points miss S's silhouette ray (eq. 5.3: e_{I,S,T}), in units of the tolerances
        ext = np.maximum(np.linalg.norm(ev.e_L, axis=-1), np.linalg.norm(ev.e_R, axis=-1)).max(axis=0)
        inter = np.linalg.norm(ev.e_I, axis=-1).max(axis=0)
        worst = np.maximum(ext / max(p.reject_tolerance, 1e-12), inter / max(p.reject_interior_tolerance, 1e-12))
        if worst.size == 0 or float(worst.max()) <= 1.0:
            break
        bad = ev.index[worst >= p.reject_share * float(worst.max())]
        if len(kept) - bad.size < p.min_scans:   # too many to drop at once: the worst alone
            bad = ev.index[[int(np.argmax(worst))]]
        if len(kept) - bad.size < p.min_scans:
            break
        keep_mask = np.ones(len(kept), dtype=bool)
        keep_mask[bad] = False
        n_incons += int(bad.size)
        rejected[keep[bad]] = True
        if p.reject_replace:
            keep = spread(u[~rejected[u]])
        else:
            keep = keep[keep_mask]
        kept = [cand[k] for k in keep]
        model = ShapeModel(tuple(c[1] for c in kept), np.array([c[2] for c in kept], dtype=np.float64))
        res = align(model, ap)
    if float(pose_errors(res.model.poses, model.poses)[0].max()) > p.max_pose_shift:
        # BV is flat in more than the gauge; with few scans left a zero-BV solution may fling scans
        # apart, so pull weakly towards the localisation poses (ours; counted as a fallback)
        # kept only if it stays consistent (the prior must not buy poses with exterior errors)
        fb = align(model, replace(ap, lm_prior_weight=p.fallback_prior_weight))
        if fb.max_exterior_after <= max(p.reject_tolerance, res.max_exterior_after):
            res = fb
        shift = float(pose_errors(res.model.poses, model.poses)[0].max())
        if p.refuse_flung and shift > p.max_pose_shift:
            return None, (f"flung (alignment moves a scan {shift:.2f} m from its localisation pose, more than "
                          f"max_pose_shift {p.max_pose_shift:g} m with the prior too: a moving group, or scans "
                          "that do not fit together)")
    scans = np.array([c[0] for c in kept], dtype=np.int64)
    raw = model.poses.copy()
    h, h0 = hull(res.model), hull(model)
    if h.degenerate or h0.degenerate or not (math.isfinite(h.area) and math.isfinite(h.perimeter)):
        return None, "degenerate hull (every endpoint on a line)"
    if not all(math.isfinite(v) for v in (res.bv_before, res.bv_after, res.max_exterior_after)):
        return None, "alignment produced a non-finite BV"
    true = None
    if data.true_pose is not None:
        t = np.array([c[3] for c in kept], dtype=np.float64)
        true = t if np.all(np.isfinite(t)) else None
    eid = purity = None
    if data.labels is not None:
        cnt: Counter[int] = Counter()
        for c in kept:
            lab = data.labels[data.row(c[0])]
            if lab is None:
                continue
            cnt.update(int(v) for v in lab[c[1].support])
        if cnt:
            eid, top = cnt.most_common(1)[0]
            purity = top / sum(cnt.values())
    return BuiltModel(obs, scans, [c[1].support.astype(np.int32) for c in kept], res.used, raw,
                      res.model.poses.copy(), true, res, h.area, h.perimeter, h0.area, h0.perimeter,
                      len(obs.scans), n_nb, n_occ, n_bad, n_thin, n_incons, eid, purity), ""


@dataclass
class BuildReport:
    """The outcome of :func:`build_models`: ``models``; ``skipped`` (tracker ids, reason) of the groups
    that yielded none; the number of ``groups``."""

    models: list[BuiltModel]
    skipped: list[tuple[list[int], str]]
    groups: int

    def counts(self) -> dict[str, int]:
        return {"groups": self.groups, "models": len(self.models), "skipped": len(self.skipped)}


_WORKER: tuple[ScanData, StructuralParams] | None = None


def _start_worker(data: ScanData, params: StructuralParams) -> None:
    global _WORKER
    _WORKER = (data, params)


def _build_job(obs: Observation) -> tuple[BuiltModel | None, str]:
    assert _WORKER is not None
    return build_model(obs, *_WORKER)


def _build_in_processes(obs: list[Observation], data: ScanData, p: StructuralParams, workers: int,
                        done: Callable[[], None]) -> list[tuple[BuiltModel | None, str]]:
    """:func:`build_model` of every observation in ``workers`` processes (each with one BLAS thread),
    the largest groups first so that no process is left with a big one at the end; results in the
    order of ``obs``, ``done()`` called as each arrives. Each group's model is built as in one process
    (the same numbers)."""
    from .workers import spawn_pool

    cost = [min(len(o.scans), p.max_scans) ** 2 for o in obs]      # align's pairs, the bulk of the time
    order = sorted(range(len(obs)), key=lambda k: -cost[k])
    out: list[tuple[BuiltModel | None, str]] = [(None, "")] * len(obs)
    with spawn_pool(min(workers, len(obs)), _start_worker, (data, p)) as ex:
        for k, res in zip(order, ex.map(_build_job, [obs[k] for k in order])):
            out[k] = res
            done()
    return out


def build_all(snapshots: pa.Table, tracks: pa.Table, data: ScanData, params: StructuralParams | None = None,
              warn: bool = True, workers: int = 1, progress: Callable[[int, int], None] | None = None,
              where: str = "") -> BuildReport:
    """Every observation's model (pure: tables in, models out; with ``workers`` > 1 the observations
    are shared among that many processes, the same models). Skipped groups are counted and, with
    ``warn``, reported by one :class:`StructuralWarning` naming how many and why (and ``where``, the
    tables' file or folder, when given). ``progress(done, total)`` is called with the number of groups
    built so far, 0 first."""
    p = params or StructuralParams()
    if workers < 1:
        raise ParameterError(f"--workers must be at least 1, not {workers}")
    obs = observations(snapshots, tracks, p)
    count = 0

    def done() -> None:
        nonlocal count
        count += 1
        if progress is not None:
            progress(count, len(obs))

    if progress is not None:
        progress(0, len(obs))
    if workers > 1 and len(obs) > 1:
        built = _build_in_processes(obs, data, p, workers, done)
    else:
        built = []
        for o in obs:
            built.append(build_model(o, data, p))
            done()
    models, skipped = [], []
    for o, (m, why) in zip(obs, built):
        if m is None:
            skipped.append((o.tracker_ids, why))
        else:
            models.append(m)
    if warn and skipped:
        reasons = Counter(w.split(" (")[0] if "usable" not in w else "too few usable scans" for _, w in skipped)
        warnings.warn(f"{where + ': ' if where else ''}{len(skipped)} of {len(obs)} snapshot groups yielded no "
                      "shape model: "
                      + ", ".join(f"{n} × {r}" for r, n in reasons.items()), StructuralWarning, stacklevel=2)
    return BuildReport(models, skipped, len(obs))


# --- shell ---------------------------------------------------------------------------------------------

def read_scan_data(path: str | Path, scan_indices: np.ndarray | None = None) -> ScanData:
    """The scan table's rows ``scan_indices`` (all when None) as :class:`ScanData`."""
    from .ingest import read_scans

    cols = ["pose_x", "pose_y", "pose_theta", "angle_min", "angle_increment", "ranges",
            "true_pose_x", "true_pose_y", "true_pose_theta", "beam_labels"]
    t = read_scans(path, columns=cols)
    n = t.num_rows
    idx = np.arange(n, dtype=np.int64) if scan_indices is None else np.unique(np.asarray(scan_indices, np.int64))
    if idx.size and (idx[0] < 0 or idx[-1] >= n):
        raise InputError(f"{path}: scan index {int(idx[-1])} out of range (the table has {n} scans)")
    t = t.take(pa.array(idx))
    pose = np.c_[t["pose_x"].to_numpy(), t["pose_y"].to_numpy(), t["pose_theta"].to_numpy()]
    true = None  # a scan without a true pose or labels (before the first ground-truth message) is NaN/None
    if t.num_rows and t["true_pose_x"].null_count < t.num_rows:
        true = np.c_[[t[c].to_numpy(zero_copy_only=False).astype(np.float64)
                      for c in ("true_pose_x", "true_pose_y", "true_pose_theta")]].T.copy()
    labels = None
    if t.num_rows and t["beam_labels"].null_count < t.num_rows:
        labels = [None if v is None else np.asarray(v, dtype=np.int64) for v in t["beam_labels"].to_pylist()]
    ranges = [np.asarray(v, dtype=np.float64) for v in t["ranges"].to_pylist()]
    return ScanData(idx, ranges, t["angle_min"].to_numpy(), t["angle_increment"].to_numpy(), pose, true, labels)


def _needed_scans(tracks: pa.Table, snapshots: pa.Table) -> np.ndarray:
    held = np.isin(snapshots["snapshot_id"].to_numpy(), tracks["snapshot_id"].to_numpy())
    return np.unique(snapshots["scan_index"].to_numpy()[held])


def models_table(models: list[BuiltModel]) -> pa.Table:
    """The :data:`MODEL_SCHEMA` table of built models (``model_id`` = position in the list)."""
    def col(f: Any) -> list[Any]:
        return [f(m) for m in models]

    def tr(m: BuiltModel, k: int) -> list[float] | None:
        return None if m.true is None else m.true[:, k].tolist()

    return pa.table({
        "model_id": pa.array(range(len(models)), pa.int64()),
        "tracker_ids": pa.array(col(lambda m: m.obs.tracker_ids), pa.list_(pa.int64())),
        "scan_index": pa.array(col(lambda m: m.scans.tolist()), pa.list_(pa.int64())),
        "support": pa.array(col(lambda m: [s.tolist() for s in m.support]), pa.list_(pa.list_(pa.int32()))),
        "used": pa.array(col(lambda m: m.used.tolist()), pa.list_(pa.bool_())),
        **{f"raw_{a}": pa.array(col(lambda m, k=k: m.raw[:, k].tolist()), _F64L) for k, a in enumerate("xy")},
        "raw_theta": pa.array(col(lambda m: m.raw[:, 2].tolist()), _F64L),
        **{f"aligned_{a}": pa.array(col(lambda m, k=k: m.aligned[:, k].tolist()), _F64L)
           for k, a in enumerate("xy")},
        "aligned_theta": pa.array(col(lambda m: m.aligned[:, 2].tolist()), _F64L),
        "true_x": pa.array(col(lambda m: tr(m, 0)), _F64L),
        "true_y": pa.array(col(lambda m: tr(m, 1)), _F64L),
        "true_theta": pa.array(col(lambda m: tr(m, 2)), _F64L),
        "start_time_ns": pa.array(col(lambda m: int(m.obs.times_ns[0])), pa.int64()),
        "end_time_ns": pa.array(col(lambda m: int(m.obs.times_ns[-1])), pa.int64()),
        "center_x": pa.array(col(lambda m: float(m.obs.centre[0])), pa.float64()),
        "center_y": pa.array(col(lambda m: float(m.obs.centre[1])), pa.float64()),
        "bv_before": pa.array(col(lambda m: m.result.bv_before), pa.float64()),
        "bv_after": pa.array(col(lambda m: m.result.bv_after), pa.float64()),
        "max_exterior_before": pa.array(col(lambda m: m.result.max_exterior_before), pa.float64()),
        "max_exterior_after": pa.array(col(lambda m: m.result.max_exterior_after), pa.float64()),
        "hull_area": pa.array(col(lambda m: m.hull_area), pa.float64()),
        "hull_perimeter": pa.array(col(lambda m: m.hull_perimeter), pa.float64()),
        "hull_area_raw": pa.array(col(lambda m: m.hull_area_raw), pa.float64()),
        "hull_perimeter_raw": pa.array(col(lambda m: m.hull_perimeter_raw), pa.float64()),
        "solver": pa.array(col(lambda m: m.result.solver), pa.string()),
        "converged": pa.array(col(lambda m: bool(m.result.converged)), pa.bool_()),
        "align_seconds": pa.array(col(lambda m: float(m.result.seconds)), pa.float64()),
        "n_scans_tracked": pa.array(col(lambda m: m.n_tracked), pa.int32()),
        "n_scans_used": pa.array(col(lambda m: int(m.used.sum())), pa.int32()),
        "n_scans_no_bound": pa.array(col(lambda m: m.n_no_bound), pa.int32()),
        "n_scans_occluded": pa.array(col(lambda m: m.n_occluded), pa.int32()),
        "n_scans_bad_pose": pa.array(col(lambda m: m.n_bad_pose), pa.int32()),
        "n_scans_thinned": pa.array(col(lambda m: m.n_thinned), pa.int32()),
        "n_scans_inconsistent": pa.array(col(lambda m: m.n_inconsistent), pa.int32()),
        "entity_id": pa.array(col(lambda m: m.entity_id), pa.int64()),
        "entity_purity": pa.array(col(lambda m: m.entity_purity), pa.float64()),
    })


def build_models(folder: str | Path, params: StructuralParams | None = None, force: bool = False,
                 workers: int = 1, progress: Callable[[int, int], None] | None = None,
                 scans: str | Path | None = None) -> BuildReport:
    """Read ``DIR/snapshots.parquet``, ``DIR/tracks.parquet`` and the scan table (``scans``, else
    :func:`stages.perceive_shapes.scans_path`'s); write ``DIR/models.parquet`` (refusing to
    overwrite without ``force``); ``workers`` processes build the models, ``progress`` is told how
    many groups are done (:func:`build_all`). A folder whose artifacts were not made from each other
    is refused (:func:`stages.perceive_shapes.discovery_folder_inputs`)."""
    from .track import TRACKS_FILE

    d = require_folder(folder)
    p = params or StructuralParams()
    dest = check_destination(d / MODELS_FILE, force)
    rep, scan_file = _build_folder(d, p, workers, progress, scans)
    if rep.groups == 0:
        warnings.warn(f"{d / TRACKS_FILE}: no snapshot groups (no tracker holds a still segment: rule 1 of "
                      "stages.structural), so no shape models", StructuralWarning, stacklevel=2)
    write_table(models_table(rep.models), dest, MODEL_SCHEMA, "models", params=to_dict(p),
                source={**made_from("scans", scan_file), **made_from("snapshots", d / artifact_file("snapshots")),
                        **made_from("tracks", d / TRACKS_FILE)},
                extra={"counts": rep.counts(), "skipped": [{"trackers": t, "reason": r} for t, r in rep.skipped]},
                force=True)
    return rep


def _build_folder(d: Path, p: StructuralParams, workers: int = 1, progress: Callable[[int, int], None] | None = None,
                  scans: str | Path | None = None) -> tuple[BuildReport, Path]:
    """:func:`build_all` on folder ``d``'s tables (nothing written), and the scan table it read."""
    from .individuate import read_snapshots
    from .perceive_shapes import discovery_folder_inputs
    from .track import TRACKS_FILE, read_tracks

    scan_file = discovery_folder_inputs(d, scans)
    snaps = read_snapshots(d / artifact_file("snapshots"),
                           columns=["snapshot_id", "scan_index", "time_ns", "center_x", "center_y", "radius", "beams"])
    tracks = read_tracks(d)
    data = read_scan_data(scan_file, _needed_scans(tracks, snaps))
    try:
        return build_all(snaps, tracks, data, p, workers=workers, progress=progress, where=str(d)), scan_file
    except InputError as err:      # the core's errors name the tables, not the files
        if str(err).startswith(str(d)):
            raise
        raise InputError(f"{d / TRACKS_FILE}: {err}") from err


def build_folder_models(folder: str | Path, params: StructuralParams | None = None, workers: int = 1
                        ) -> BuildReport:
    """The models :func:`build_models` would write for ``folder``, built in memory only (an evaluation's
    variant of the parameters beside the models written)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StructuralWarning)
        return _build_folder(require_folder(folder), params or StructuralParams(), workers)[0]


def read_models(path: str | Path) -> pa.Table:
    """``models.parquet`` (schema checked)."""
    return read_table(path, MODEL_SCHEMA, "models")


def models_scans_path(folder: Path) -> Path:
    """The scan table of ``folder``'s models, chosen as :func:`stages.perceive_shapes.scans_path`
    chooses the snapshots': of ``folder/scans.parquet`` and the one ``models.parquet`` records, the
    one with the id it records."""
    from .perceive_shapes import recorded_input

    return recorded_input(folder / artifact_file("scans"), read_metadata(folder / MODELS_FILE).get("source"),
                          "scans")


def load_models(folder: str | Path, aligned: bool = True) -> tuple[pa.Table, list[ShapeModel]]:
    """``DIR/models.parquet`` and its shape models rebuilt from their scan table
    (:func:`models_scans_path`; refused when it is not the one they were made from), with aligned or
    raw poses. Model ``k`` of the list is row ``k`` of the table."""
    d = Path(folder)
    t = read_models(d / MODELS_FILE)
    idx = np.unique(np.concatenate([np.asarray(v, np.int64) for v in t["scan_index"].to_pylist()]
                                   or [np.zeros(0, np.int64)]))
    scan_file = models_scans_path(d)
    if scan_file.exists():
        check_made_from(d / MODELS_FILE, "scans", scan_file, "re-run `opal build-models` on the folder")
    data = read_scan_data(scan_file, idx)
    pre = "aligned_" if aligned else "raw_"
    out = []
    for sc, sup, x, y, th in zip(t["scan_index"].to_pylist(), t["support"].to_pylist(), t[pre + "x"].to_pylist(),
                                 t[pre + "y"].to_pylist(), t[pre + "theta"].to_pylist()):
        scans = []
        for s, b in zip(sc, sup):
            i = data.row(s)
            scans.append(Scan.from_fan(data.ranges[i], np.asarray(b), float(data.angle_min[i]),
                                       float(data.angle_increment[i])))
        out.append(ShapeModel(tuple(scans), np.c_[x, y, th]))
    return t, out


def models_params(path: str | Path) -> dict[str, Any]:
    """The parameters recorded in a models artifact."""
    return read_metadata(path).get("params", {})
