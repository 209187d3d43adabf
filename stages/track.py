"""Object tracking (thesis §4.2.2) with merge/split relations between trackers (§4.3.1).

Pure core: :func:`track_snapshots` turns a table of object snapshots (one row per snapshot: scan,
time, centre of mass μ, radius r, number of readings) into tracker assignments and relations.
Shell: :func:`track` reads ``DIR/snapshots.parquet`` and writes ``DIR/tracks.parquet`` and
``DIR/track_relations.parquet``.

Tracking rule (thesis §4.2.2)
-----------------------------
The dissimilarity of two snapshots is

.. math:: d_S(S_i, S_j) = \\lVert \\mu_i - \\mu_j \\rVert + |r_i - r_j| .

``S'`` at ``t'`` is the *unique clear successor* of ``S`` at ``t`` when

.. math::
    d_S(S, S') < \\delta_T, \\quad
    \\forall S''_{t'} \\ne S':\\ d_S(S, S'') > d_S(S, S') + \\delta_R, \\quad
    \\forall S''_{t} \\ne S:\\ d_S(S'', S') > d_S(S, S') + \\delta_R .

A tracker follows unique clear successors from scan to scan. It tolerates ``missing_frames`` (2)
consecutive scans without one; the next miss (the third) ends it. Unexplained snapshots (the clear
successor of no tracker) of at least ``min_points`` readings start new trackers; smaller ones are
noise. The two last conditions make a clear successor a strict mutual nearest neighbour (with the
margin δ_R), so no two trackers can claim the same snapshot.

Our generalisation to missed frames (the thesis is silent): at scan ``t'`` the *predecessors* are
the last snapshot of every live tracker (for a tracker inside its tolerated gap, the snapshot
from before the gap) together with every snapshot of scan ``t' − 1`` that belongs to no tracker.
The third condition is checked over all of them, so a stale or untracked snapshot that explains
``S'`` as well as ``S`` does (within δ_R) blocks it, as the thesis's frame ``t`` snapshots do.
A scan is a row of the scan table (``scan_index``); scans with no snapshot are missed frames.

Merge and split relations (the thesis's proposed extension, §4.3.1; our rule)
-----------------------------------------------------------------------------
Nearest neighbours are taken by d_S and count only when *clear*: nearer than the runner-up by more
than δ_R (the first two conditions of the clear successor, without the third, which is what a
merge or a split breaks). A predecessor ``P`` and a snapshot ``S`` are *compatible* when
``d_S(P, S) < δ_T`` and their discs overlap, ``‖μ_P − μ_S‖ < r_P + r_S`` (the readings of ``P``
could lie inside ``S``: this keeps a tracker lost behind an unrelated object from "merging" into
it). At scan ``t'``:

* **merge** — the *claimants* of ``S`` are the trackers whose predecessor has ``S`` as its clear
  nearest snapshot at ``t'`` and is compatible with it, and that either were not continued at
  ``t'`` or were continued onto ``S``. When ``S`` has two or more claimants, their snapshots
  merged into ``S``. The *target* is the tracker that owns ``S`` afterwards: the claimant that
  continued onto it (one tracker still explains the merged snapshot clearly) or the new tracker
  started on it (none does: Fig. 4.6b, "each of the original trackers can explain the merged
  snapshot"). ``merge A → target`` is recorded for every other claimant ``A`` once ``A`` has
  really ended (its third missed frame); if ``A`` is continued again within its tolerated gap, the
  relation is dropped. A tracker never merges into one of its own split-offs (a tracker whose
  snapshot split, left in its gap, is nearest to its offspring). The relation's time is the
  merged snapshot's scan.
* **split** — a snapshot ``S`` at ``t'`` that no tracker explains *descends* from tracker ``M``
  when ``M``'s predecessor is ``S``'s clear nearest predecessor (among all predecessors, tracked or
  not), within δ_T, and ``M``'s snapshot became several: ``M`` went on with another snapshot at
  ``t'`` (Fig. 4.6b: "one snapshot is the only clear successor for the merged tracker and a new
  tracker is formed for the second") or ``M``'s predecessor has another such offspring. A part
  too small to start a tracker (``min_points``) passes its descent on to its clear nearest
  successor for up to ``missing_frames + 1`` scans after the split (people seen by two or three
  beams grow into a trackable snapshot a scan or two later). ``split M → N`` is recorded when a
  new tracker ``N`` starts on a snapshot descending from ``M``; its time is ``N``'s first scan.

Relation times are always scans at which the ``to_tracker`` holds a snapshot.
Relations never cross a pose-jump reset: at a flagged scan every tracker ends and pending merges
are dropped.

Object permanence for still objects (ours; the thesis's "object permanence", §4.2.2, §4.3.1)
-------------------------------------------------------------------------------------------
The thesis calls object permanence "the ability of an object tracker to tolerate breaks in the
sequence of frames" and tolerates two missing frames. A robot circling an object with a 180°
laser loses it from the field of view every few seconds, and every break ends the tracker: the
snapshots of one still object end up spread over many trackers, none of which sees it from every
side. :func:`link_still_trackers` (applied by :func:`track` when ``permanence`` is on;
:func:`track_snapshots` itself keeps the thesis's rule) lets a tracker tolerate a break of any
length *while its object is still*: a tracker ``B`` that starts after tracker ``A`` ended
continues ``A`` (takes its id) when

* ``A`` was still over its last ``still_s`` seconds and ``B`` is still over its first ``still_s``
  (each window spans at least ``still_min_s`` of tracking): every centre of the window lies within
  ``r_max + still_margin`` of the window's median centre, ``r_max`` the largest snapshot radius of
  the tracker (the object's extent as seen: the centre of mass of a partly seen still object slides
  within it as the field of view sweeps over it, a walker's leaves it within a second);
* the two windows' places — median centre μ, median radius r — are closer than δ_T by d_S, and
  ``A`` is the clear nearest (by δ_R) of the ended, still trackers not yet continued, and ``B`` the
  clear nearest to ``A`` of the still trackers starting at ``B``'s scan (the clear-successor rule
  of §4.2.2 applied across the break).

Trackers are taken in the order they start, so a chain ``A → B → C`` forms as the object is lost
and found again; a chain's id is its first tracker's. Relations are renamed (a relation inside
one chain is dropped) and the counts report ``reappearances``. On the discovery scenario (seeds 1,
2), over 2 s windows the centres of still objects stay within r_max + 0.11 m at a tracker's end
and r_max + 0.01 m at its start; those of pedestrians leave r_max + 0.13 m. An object moved while
unseen by more than δ_T starts a new identity; a smaller unseen move keeps it, and the shape
stage, which sees the break, tests the model against the current scan instead
(:mod:`stages.perceive_shapes`).

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor
Experience*, PhD thesis, §4.2.2 (tracking), §4.3.1 (tracking limitations, Fig. 4.6).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .artifacts import (ARTIFACTS, artifact_file, check_destination, check_distinct, made_from, parquet_file,
                        read_metadata, read_parquet, read_table, renamed_together, require_folder, write_table)
from .discovery_params import TRACK_FIELDS
from .errors import InputError, ParameterError
from .params import to_dict

SNAPSHOTS_FILE = artifact_file("snapshots")
TRACKS_FILE = artifact_file("tracks")
RELATIONS_FILE = artifact_file("track_relations")

#: The columns tracking needs from ``snapshots.parquet`` (the individuation stage writes more).
SNAPSHOT_INPUT_SCHEMA = pa.schema([
    pa.field("snapshot_id", pa.int64()),
    pa.field("scan_index", pa.int64()),
    pa.field("time_ns", pa.int64()),
    pa.field("center_x", pa.float64()),
    pa.field("center_y", pa.float64()),
    pa.field("radius", pa.float64()),
    pa.field("n_points", pa.int32()),
])

#: ``tracks.parquet``: which snapshot each tracker holds at each scan (one row per pair).
TRACKS_SCHEMA = pa.schema([
    pa.field("tracker_id", pa.int64(), nullable=False),
    pa.field("snapshot_id", pa.int64(), nullable=False),
    pa.field("scan_index", pa.int64(), nullable=False),
    pa.field("time_ns", pa.int64(), nullable=False),
])

#: ``track_relations.parquet``: merge and split relations between trackers.
RELATIONS_SCHEMA = pa.schema([
    pa.field("kind", pa.string(), nullable=False),          # "merge" | "split"
    pa.field("from_tracker", pa.int64(), nullable=False),
    pa.field("to_tracker", pa.int64(), nullable=False),
    pa.field("time_ns", pa.int64(), nullable=False),
])

#: Metadata keys under which the individuation stage may list the scans that follow a pose jump.
RESET_KEYS = ("reset_scans", "pose_jumps", "resets", "pose_jump_scans")


@dataclass
class Snapshots:
    """Object snapshots as column arrays (N snapshots).

    ``center`` is (N, 2) in the map frame (m), ``radius`` (N,) m, ``scan_index`` the row of the
    scan table the snapshot comes from, ``time_ns`` that scan's time.
    """

    snapshot_id: np.ndarray
    scan_index: np.ndarray
    time_ns: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    n_points: np.ndarray

    def __post_init__(self) -> None:
        self.snapshot_id = np.asarray(self.snapshot_id, dtype=np.int64).reshape(-1)
        n = len(self.snapshot_id)
        self.scan_index = np.asarray(self.scan_index, dtype=np.int64).reshape(-1)
        self.time_ns = np.asarray(self.time_ns, dtype=np.int64).reshape(-1)
        self.center = np.asarray(self.center, dtype=np.float64).reshape(-1, 2)
        self.radius = np.asarray(self.radius, dtype=np.float64).reshape(-1)
        self.n_points = np.asarray(self.n_points, dtype=np.int64).reshape(-1)
        for name in ("scan_index", "time_ns", "center", "radius", "n_points"):
            if len(getattr(self, name)) != n:
                raise InputError(f"snapshots: column {name} has {len(getattr(self, name))} rows, "
                                 f"snapshot_id has {n}")
        if n and not (np.all(np.isfinite(self.center)) and np.all(np.isfinite(self.radius))):
            raise InputError("snapshots: non-finite centre or radius")

    def __len__(self) -> int:
        return len(self.snapshot_id)

    @classmethod
    def from_table(cls, t: pa.Table) -> Snapshots:
        def col(name: str) -> np.ndarray:
            return t[name].to_numpy()
        return cls(col("snapshot_id"), col("scan_index"), col("time_ns"),
                   np.c_[col("center_x"), col("center_y")] if t.num_rows else np.zeros((0, 2)),
                   col("radius"), col("n_points"))


@dataclass
class TrackResult:
    """What :func:`track_snapshots` returns.

    ``tracker_id``, ``snapshot_id``, ``scan_index``, ``time_ns`` (K,): one row per tracker and
    scan, in scan order. ``relations``: ``(kind, from_tracker, to_tracker, time_ns)`` tuples in the
    order they were confirmed. ``warnings``: one line each.
    """

    tracker_id: np.ndarray
    snapshot_id: np.ndarray
    scan_index: np.ndarray
    time_ns: np.ndarray
    relations: list[tuple[str, int, int, int]] = dc_field(default_factory=list)
    warnings: list[str] = dc_field(default_factory=list)
    n_trackers: int = 0
    resets: int = 0
    reappearances: int | None = None   # links made by :func:`link_still_trackers`; None: not applied

    def counts(self) -> dict[str, int]:
        kinds = [r[0] for r in self.relations]
        out = {"trackers": self.n_trackers, "assignments": len(self.tracker_id),
               "merges": kinds.count("merge"), "splits": kinds.count("split"), "resets": self.resets}
        if self.reappearances is not None:
            out["reappearances"] = self.reappearances
        return out


# ---------------------------------------------------------------------------------------------
# the pure core


def dissimilarity(mu_a: np.ndarray, r_a: np.ndarray, mu_b: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """d_S between every snapshot of A and every snapshot of B (thesis §4.2.2).

    ``mu_a`` (A, 2), ``r_a`` (A,), ``mu_b`` (B, 2), ``r_b`` (B,), metres. Returns (A, B):
    ``‖μ_a − μ_b‖ + |r_a − r_b|``.
    """
    d = mu_a[:, None, :] - mu_b[None, :, :]
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2) + np.abs(r_a[:, None] - r_b[None, :])


def clear_successors(D: np.ndarray, delta_T: float, delta_R: float) -> np.ndarray:
    """For each predecessor (row of the (P, C) d_S matrix ``D``), the column of its unique clear
    successor, or −1 (thesis §4.2.2, the three conditions). Vectorised over the matrix."""
    P, C = D.shape
    out = np.full(P, -1, dtype=np.int64)
    if P == 0 or C == 0:
        return out
    rows = np.arange(P)
    j = D.argmin(axis=1)
    d = D[rows, j]
    # the runner-up in the row: every other successor must be worse by more than δ_R
    row_2nd = np.partition(D, 1, axis=1)[:, 1] if C > 1 else np.full(P, np.inf)
    # the best other predecessor of the same successor
    col_arg = D.argmin(axis=0)
    col_min = D[col_arg, np.arange(C)]
    col_2nd = np.partition(D, 1, axis=0)[1] if P > 1 else np.full(C, np.inf)
    other = np.where(col_arg[j] == rows, col_2nd[j], col_min[j])
    ok = (d < delta_T) & (row_2nd > d + delta_R) & (other > d + delta_R)
    out[ok] = j[ok]
    return out


def _params_tuple(params: Any) -> tuple[float, float, int, int]:
    try:
        return (float(params.delta_T), float(params.delta_R), int(params.missing_frames),
                int(params.min_points))
    except AttributeError as err:
        raise ParameterError(f"tracking parameters lack a field ({err})") from err


def _segment_first_two(D: np.ndarray, seg_starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For values ``D`` laid out in contiguous segments starting at ``seg_starts``: per segment the
    index of its smallest value (the first on a tie), that value and the second smallest (inf when
    the segment has one value). Three ``reduceat`` passes, no sort."""
    total = len(D)
    lengths = np.diff(np.r_[seg_starts, total])
    v1 = np.minimum.reduceat(D, seg_starts)
    idx = np.arange(total)
    arg = np.minimum.reduceat(np.where(D == np.repeat(v1, lengths), idx, total), seg_starts)
    D2 = D.copy()
    D2[arg] = np.inf
    v2 = np.minimum.reduceat(D2, seg_starts)
    return arg, v1, v2


def _block_pairs(starts_a: np.ndarray, n_a: np.ndarray, starts_b: np.ndarray, n_b: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """All (a, b) row pairs of blocks a ∈ [starts_a, starts_a + n_a) × b ∈ [starts_b, starts_b + n_b),
    block after block, ``a`` the slow index (so pairs come in contiguous segments of equal a)."""
    sizes = n_a * n_b
    total = int(sizes.sum())
    blk = np.repeat(np.arange(len(sizes)), sizes)
    k = np.arange(total) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    nb = n_b[blk]
    return starts_a[blk] + k // nb, starts_b[blk] + k % nb


def consecutive_pairs(scan: np.ndarray, mu: np.ndarray, r: np.ndarray, delta_T: float, delta_R: float
                      ) -> dict[str, np.ndarray]:
    """The clear-successor relation between every pair of consecutive scans, in one vectorised
    pass over all snapshot pairs (i at scan s, j at scan s + 1).

    ``scan`` (N,) sorted, ``mu`` (N, 2), ``r`` (N,). Returns arrays over the N rows:
    ``succ`` (the row of i's unique clear successor at s + 1, or −1, when the predecessors are
    all snapshots of scan s), ``near_next`` / ``near_next_ok`` (i's nearest snapshot at s + 1 and
    whether it is clear and compatible: the merge test), ``near_prev`` / ``near_prev_ok`` (j's
    nearest at s − 1 and whether it is clear and within δ_T: the split test).
    """
    n = len(scan)
    succ = np.full(n, -1, dtype=np.int64)
    near_next = np.full(n, -1, dtype=np.int64)
    near_prev = np.full(n, -1, dtype=np.int64)
    nn_ok = np.zeros(n, bool)
    np_ok = np.zeros(n, bool)
    out = {"succ": succ, "near_next": near_next, "near_next_ok": nn_ok,
           "near_prev": near_prev, "near_prev_ok": np_ok}
    if n < 2:
        return out
    starts = np.flatnonzero(np.r_[True, scan[1:] != scan[:-1]])
    counts = np.diff(np.r_[starts, n])
    g_scan = scan[starts]
    # group g pairs with group g + 1 when their scans are consecutive
    g = np.flatnonzero(g_scan[1:] == g_scan[:-1] + 1)
    if len(g) == 0:
        return out
    n_a, n_b = counts[g], counts[g + 1]
    sa, sb = starts[g], starts[g + 1]

    def d_s(pi: np.ndarray, pj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dm = mu[pi] - mu[pj]
        cdist = np.sqrt(dm[:, 0] ** 2 + dm[:, 1] ** 2)
        return cdist + np.abs(r[pi] - r[pj]), cdist

    # the pairs twice: grouped by predecessor (rows), then grouped by successor (columns)
    pi, pj = _block_pairs(sa, n_a, sb, n_b)
    D, cdist = d_s(pi, pj)
    seg = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    row_arg, row_min, row_2nd = _segment_first_two(D, seg)
    qj, qi = _block_pairs(sb, n_b, sa, n_a)
    Dq, cq = d_s(qi, qj)
    segq = np.flatnonzero(np.r_[True, qj[1:] != qj[:-1]])
    col_arg, col_min, col_2nd = _segment_first_two(Dq, segq)
    i = pi[seg]
    j = pj[row_arg]
    d = row_min
    cpos = np.empty(n, dtype=np.int64)      # row of the table -> its column segment
    cpos[qj[segq]] = np.arange(len(segq))
    c = cpos[j]
    other = np.where(qi[col_arg[c]] == i, col_2nd[c], col_min[c])
    ok = (d < delta_T) & (row_2nd > d + delta_R) & (other > d + delta_R)
    succ[i[ok]] = j[ok]
    near_next[i] = j
    nn_ok[i] = (d < delta_T) & (cdist[row_arg] < r[i] + r[j]) & (row_2nd > d + delta_R)
    jj = qj[segq]
    ii = qi[col_arg]
    near_prev[jj] = ii
    np_ok[jj] = (col_min < delta_T) & (col_2nd > col_min + delta_R)
    return out


def track_snapshots(snaps: Snapshots, params: Any, *, resets: Any = (), n_scans: int | None = None,
                    period: float | None = None) -> TrackResult:
    """Track snapshots through the scans (thesis §4.2.2) and find merge/split relations (§4.3.1).

    ``params`` supplies ``delta_T`` (m, δ_T), ``delta_R`` (m, δ_R), ``missing_frames`` and
    ``min_points`` (the discovery stage's :class:`~stages.discovery_params.DiscoveryParams`).
    ``resets``: scan indices after a pose jump, where every tracker ends. ``n_scans``: the number
    of scans in the log (so a tracker still inside its tolerated gap at the end is not taken as
    ended); default the last snapshot's scan + 1. ``period``: the log's median seconds between scans
    (the snapshot table's ``scan_period_s``), for the warning of a log too sparse to track
    (:func:`sparse_scans`). See the module docstring for the rules.

    The d_S matrices of all consecutive scan pairs are computed in one vectorised pass
    (:func:`consecutive_pairs`); only a scan where some tracker is inside a tolerated gap (its
    predecessor is older than the previous scan) gets its own (P, C) matrix.
    """
    delta_T, delta_R, missing, min_points = _params_tuple(params)
    n = len(snaps)
    if n == 0:
        e = np.zeros(0, np.int64)
        return TrackResult(e, e.copy(), e.copy(), e.copy(),
                           warnings=["no snapshots: no trackers were started"])
    if len(np.unique(snaps.snapshot_id)) != n:
        raise InputError("snapshots: snapshot_id is not unique")
    order = np.lexsort((snaps.snapshot_id, snaps.scan_index))
    scan = snaps.scan_index[order]
    mu = snaps.center[order]
    r = snaps.radius[order]
    pre = consecutive_pairs(scan, mu, r, delta_T, delta_R)
    succ_l = pre["succ"].tolist()
    nn_l = pre["near_next"].tolist()
    nn_ok_l = pre["near_next_ok"].tolist()
    np_l = pre["near_prev"].tolist()
    np_ok_l = pre["near_prev_ok"].tolist()
    big = (snaps.n_points[order] >= min_points).tolist()
    cx, cy, rad = mu[:, 0].tolist(), mu[:, 1].tolist(), r.tolist()
    starts = np.flatnonzero(np.r_[True, scan[1:] != scan[:-1]])
    ends = np.r_[starts[1:], n].tolist()
    scans = scan[starts].tolist()
    t_first = snaps.time_ns[order][starts].tolist()
    starts_l = starts.tolist()
    reset_set = {int(x) for x in np.asarray(list(resets), dtype=np.int64).tolist()}
    last_scan_total = int(n_scans - 1) if n_scans is not None else int(scan[-1])
    horizon = missing + 1   # scans since the last snapshot at which a tracker has missed too many

    out_tracker: list[int] = []
    out_row: list[int] = []
    relations: list[tuple[str, int, int, int]] = []
    split_pairs: set[tuple[int, int]] = set()
    warnings: list[str] = []
    live: dict[int, tuple[int, int]] = {}      # tracker id -> (last row, last scan)
    pending: dict[int, tuple[int, int]] = {}   # tracker id -> (merge target, time_ns), kept if it ends
    next_id = 1
    n_resets = 0
    prev_scan = -(1 << 62)
    prev_lo = prev_hi = 0
    n_at_prev = 0      # trackers whose last snapshot is from the previous scan
    frag: dict[int, tuple[int, int]] = {}   # untracked split-off parts of the previous scan -> (tracker, scan)

    def finish(tid: int) -> None:
        p = pending.pop(tid, None)
        if p is not None:
            relations.append(("merge", tid, p[0], p[1]))

    for k, s in enumerate(scans):
        lo, hi = starts_l[k], ends[k]
        t_now = t_first[k]
        if s in reset_set:
            if live:
                warnings.append(f"scan {s}: pose jump, {len(live)} tracker(s) reset")
            n_resets += 1
            live.clear()
            pending.clear()
            prev_scan = -(1 << 62)
            n_at_prev = 0
            frag = {}
        if live and s - prev_scan > 1:
            for tid in [tid for tid, st in live.items() if s - st[1] > horizon]:
                del live[tid]
                finish(tid)
        tids = list(live)
        fast = prev_scan == s - 1 and len(live) == n_at_prev
        if fast:
            # every predecessor is a snapshot of scan s - 1: the precomputed relation holds
            t_pred = [live[tid][0] for tid in tids]
            t_succ = [succ_l[p] for p in t_pred]
            t_near = [nn_l[p] if nn_ok_l[p] else -1 for p in t_pred]
            near_prev = np_l
            near_prev_ok = np_ok_l
        else:
            t_pred, t_succ, t_near, near_prev, near_prev_ok = _slow_scan(
                live, tids, s, prev_scan, prev_lo, prev_hi, lo, hi, cx, cy, rad, delta_T, delta_R)
        owner: dict[int, int] = {}
        for tid, j in zip(tids, t_succ):
            if j >= 0:
                live[tid] = (j, s)
                pending.pop(tid, None)
                owner[j] = tid
                out_tracker.append(tid)
                out_row.append(j)
        new: dict[int, int] = {}
        for j in range(lo, hi):
            if j not in owner and big[j]:
                live[next_id] = (j, s)
                new[j] = owner[j] = next_id
                out_tracker.append(next_id)
                out_row.append(j)
                next_id += 1
        if tids and (new or len(owner) - len(new) < len(tids)):
            # merges: trackers whose predecessors all lead to one snapshot
            claim: dict[int, list[int]] = {}
            for tid, j, jn in zip(tids, t_succ, t_near):
                if jn >= 0 and (j < 0 or j == jn):
                    claim.setdefault(jn, []).append(tid)
            for j, cl in claim.items():
                target = owner.get(j)
                if len(cl) < 2 or target is None:
                    continue
                for tid in cl:
                    if tid != target and tid not in pending and (tid, target) not in split_pairs:
                        pending[tid] = (target, t_now)
        if tids and hi - lo > len(owner) - len(new):
            # splits: unexplained snapshots that descend from a tracker whose snapshot became several
            tracker_of = dict(zip(t_pred, tids))
            kids: dict[int, int] = {}
            for j in range(lo, hi):
                p = near_prev[j]
                if p >= 0 and near_prev_ok[j] and p in tracker_of:
                    kids[p] = kids.get(p, 0) + 1
            frag_new: dict[int, tuple[int, int]] = {}
            for j in range(lo, hi):
                if j in owner and j not in new:
                    continue
                p = near_prev[j]
                if p < 0 or not near_prev_ok[j]:
                    continue
                if p in tracker_of:
                    m = tracker_of[p]
                    # m went on with another snapshot, or its snapshot has other offspring
                    if not (live[m][1] == s or kids[p] >= 2):
                        continue
                    origin = s
                elif p in frag and s - frag[p][1] <= horizon:
                    m, origin = frag[p]
                else:
                    continue
                if j in new:
                    if new[j] != m:
                        relations.append(("split", m, new[j], t_now))
                        split_pairs.add((m, new[j]))
                else:
                    frag_new[j] = (m, origin)
            frag = frag_new
        else:
            frag = {}
        if len(owner) < len(live):
            # trackers missing their third frame at this scan end now
            for tid in [tid for tid, st in live.items() if s - st[1] >= horizon]:
                del live[tid]
                finish(tid)
        prev_scan, prev_lo, prev_hi, n_at_prev = s, lo, hi, len(owner)

    for tid, st in list(live.items()):
        if last_scan_total - st[1] >= horizon:
            finish(tid)
    rows = np.asarray(out_row, dtype=np.int64)
    tr = np.asarray(out_tracker, dtype=np.int64)
    o = np.lexsort((tr, rows))
    src = order[rows[o]]
    if next_id == 1:
        warnings.append(f"{n} snapshots but none of at least {min_points} readings: no trackers were started")
    if (sparse := sparse_scans(snaps.scan_index, snaps.time_ns, delta_T, period)) is not None:
        warnings.append(sparse)
    return TrackResult(tr[o], snaps.snapshot_id[src], snaps.scan_index[src], snaps.time_ns[src],
                       relations=relations, warnings=warnings, n_trackers=next_id - 1, resets=n_resets)


WALKING_SPEED = 1.3
"""m/s: a person's walking pace, against which :func:`sparse_scans` judges a log's scan period."""


def scan_period(scan_index: np.ndarray, time_ns: np.ndarray) -> float:
    """The median seconds per scan over the snapshots' scans (consecutive scans that hold a
    snapshot, their time apart over their index apart); NaN below two such scans."""
    idx, first = np.unique(np.asarray(scan_index, np.int64), return_index=True)
    if len(idx) < 2:
        return math.nan
    t = np.asarray(time_ns, np.int64)[first]
    return float(np.median(np.diff(t) / np.diff(idx))) * 1e-9


def sparse_scans(scan_index: np.ndarray, time_ns: np.ndarray, delta_T: float,
                 period: float | None = None) -> str | None:
    """A warning when scans come too seldom to track (None otherwise): a person walking at
    :data:`WALKING_SPEED` moves farther than δ_T between two scans, so no moving object has a
    successor and each of its snapshots starts a tracker of its own (the thesis tracks at 12 Hz; the
    Intel CARMEN log has a scan every 3.36 s, the median). ``period``: the log's median seconds
    between scans, as individuation measured it over every scan; else :func:`scan_period` of the
    snapshots' scans (which leans on the scans that hold a snapshot)."""
    if period is None:
        period = scan_period(scan_index, time_ns)
    if not period > 0 or WALKING_SPEED * period <= delta_T:
        return None
    return (f"one scan every {period:.2f} s ({1 / period:.2g} Hz): a person walking at {WALKING_SPEED:g} m/s "
            f"moves {WALKING_SPEED * period:.1f} m between scans, beyond delta_T = {delta_T:g} m, so moving "
            f"objects have no successor and each of their snapshots is a tracker of its own (tracking wants "
            f"a scan every {delta_T / WALKING_SPEED:.2f} s or less)")


def _permanence_params(params: Any) -> tuple[bool, float, float, float]:
    return (bool(getattr(params, "permanence", False)), float(getattr(params, "still_s", 2.0)),
            float(getattr(params, "still_min_s", 1.0)), float(getattr(params, "still_margin", 0.1)))


def link_still_trackers(result: TrackResult, snaps: Snapshots, params: Any, *, resets: Any = ()) -> TrackResult:
    """Object permanence for still objects: a tracker that starts still at the place where a still
    tracker ended continues it (see the module docstring). Returns a new :class:`TrackResult` with
    the trackers of each chain under its first tracker's id and renamed relations; ``counts()``
    gains ``reappearances`` (the links made). ``params`` supplies ``delta_T``, ``delta_R`` and the
    permanence fields ``still_s`` (s), ``still_min_s`` (s), ``still_margin`` (m). No link crosses a
    pose-jump reset (``resets``: scan indices, as for :func:`track_snapshots`)."""
    delta_T, delta_R, _, _ = _params_tuple(params)
    _, still_s, still_min_s, margin = _permanence_params(params)
    tid = np.asarray(result.tracker_id, dtype=np.int64)
    if len(tid) == 0:
        return dataclasses.replace(result, relations=list(result.relations), warnings=list(result.warnings),
                                   reappearances=0)
    idx = np.argsort(snaps.snapshot_id, kind="stable")
    pos = idx[np.searchsorted(snaps.snapshot_id[idx], result.snapshot_id)]
    mu, rad = snaps.center[pos], snaps.radius[pos]
    t = np.asarray(result.time_ns, dtype=np.int64)
    scan = np.asarray(result.scan_index, dtype=np.int64)
    order = np.lexsort((scan, tid))
    cuts = np.flatnonzero(np.r_[True, tid[order][1:] != tid[order][:-1]])
    bounds = np.r_[cuts, len(order)]
    w_ns, min_ns = int(still_s * 1e9), int(still_min_s * 1e9)
    reset_arr = np.unique(np.asarray(list(resets), dtype=np.int64))

    def median(a: np.ndarray) -> np.ndarray:   # np.median's value, without its per-call overhead
        srt = np.sort(a, axis=0)
        n = len(a)
        return 0.5 * (srt[(n - 1) // 2] + srt[n // 2])

    def window(rows: np.ndarray, r_max: float) -> tuple[bool, np.ndarray, float]:
        p = mu[rows]
        c = median(p)
        span = int(t[rows[-1]] - t[rows[0]])        # rows are in time order
        d = p - c
        dev = float(np.sqrt((d * d).sum(axis=1).max()))
        return span >= min_ns and dev <= r_max + margin, c, float(median(rad[rows]))

    info = []   # (id, first scan, last scan, start still, start place, end still, end place)
    for a, b in zip(bounds[:-1], bounds[1:]):
        rows = order[a:b]
        tt = t[rows]
        r_max = float(rad[rows].max())
        s_ok, s_c, s_r = window(rows[tt <= tt[0] + w_ns], r_max)
        e_ok, e_c, e_r = window(rows[tt >= tt[-1] - w_ns], r_max)
        info.append((int(tid[rows[0]]), int(scan[rows[0]]), int(scan[rows[-1]]), s_ok, s_c, s_r, e_ok, e_c, e_r))
    info.sort(key=lambda x: (x[1], x[0]))
    chain: dict[int, int] = {}
    # dormant chains: chain id -> (last scan, end still, end centre, end radius)
    tail: dict[int, tuple[int, bool, np.ndarray, float]] = {}
    by_start: dict[int, list[int]] = {}
    for k, x in enumerate(info):
        by_start.setdefault(x[1], []).append(k)

    def d_s(c1: np.ndarray, r1: float, c2: np.ndarray, r2: float) -> float:
        return float(math.hypot(c1[0] - c2[0], c1[1] - c2[1]) + abs(r1 - r2))

    links = 0
    for k, (i, first, last, s_ok, s_c, s_r, e_ok, e_c, e_r) in enumerate(info):
        cid = i
        if s_ok:
            cands = sorted((d_s(c, r, s_c, s_r), ch) for ch, (end, ok, c, r) in tail.items()
                           if ok and end < first and not _reset_between(reset_arr, end, first))
            if cands and cands[0][0] < delta_T and (len(cands) < 2 or cands[1][0] > cands[0][0] + delta_R):
                d, ch = cands[0]
                _, _, c, r = tail[ch]
                rivals = [d_s(c, r, info[j][4], info[j][5]) for j in by_start[first] if j != k and info[j][3]]
                if all(v > d + delta_R for v in rivals):
                    cid = ch
                    links += 1
        chain[i] = cid
        prev = tail.get(cid)
        if prev is None or last > prev[0]:
            tail[cid] = (last, e_ok, e_c, e_r)
    keys = np.fromiter(chain.keys(), dtype=np.int64, count=len(chain))
    vals = np.fromiter(chain.values(), dtype=np.int64, count=len(chain))
    ko = np.argsort(keys)
    new_tid = vals[ko][np.searchsorted(keys[ko], tid)]
    o = np.lexsort((new_tid, scan))
    rel = []
    for kind, fr, to, tn in result.relations:
        a, b = chain.get(int(fr), int(fr)), chain.get(int(to), int(to))
        if a != b:
            rel.append((kind, a, b, tn))
    return dataclasses.replace(result, tracker_id=new_tid[o], snapshot_id=np.asarray(result.snapshot_id)[o],
                               scan_index=scan[o], time_ns=t[o], relations=rel, warnings=list(result.warnings),
                               n_trackers=len(set(chain.values())), reappearances=links)


def _reset_between(resets: np.ndarray, last: int, first: int) -> bool:
    """Whether a reset scan lies in (last, first]."""
    if len(resets) == 0:
        return False
    i = int(np.searchsorted(resets, last, side="right"))
    return i < len(resets) and int(resets[i]) <= first


def _slow_scan(live: dict[int, tuple[int, int]], tids: list[int], s: int, prev_scan: int, prev_lo: int,
               prev_hi: int, lo: int, hi: int, cx: list[float], cy: list[float], rad: list[float],
               delta_T: float, delta_R: float
               ) -> tuple[list[int], list[int], list[int], dict[int, int], dict[int, bool]]:
    """One scan's successors and nearest neighbours when some tracker is inside a gap.

    Predecessors: the live trackers' last snapshots, then the untracked snapshots of scan s − 1.
    Returns per tracker its predecessor row, clear successor row (−1) and clear, compatible nearest
    snapshot row (−1), and per snapshot row of this scan its nearest predecessor row and whether
    that one is clear and within δ_T. The same rules as :func:`clear_successors` and
    :func:`consecutive_pairs`, on a matrix of a few rows and columns: plain Python, which at this
    size is several times faster than a dozen numpy calls.
    """
    t_pred = [live[tid][0] for tid in tids]
    preds = list(t_pred)
    if prev_scan == s - 1:
        held = set(t_pred)
        preds += [p for p in range(prev_lo, prev_hi) if p not in held]
    nt = len(tids)
    C = hi - lo
    if not preds or C == 0:
        return t_pred, [-1] * nt, [-1] * nt, {}, {}
    inf = math.inf
    hyp = math.hypot
    cols = range(lo, hi)
    D = [[hyp(cx[p] - cx[q], cy[p] - cy[q]) + abs(rad[p] - rad[q]) for q in cols] for p in preds]
    P = len(preds)
    # per column: the best row (first on a tie), its value and the runner-up's
    c_arg, c_min, c_2nd = [0] * C, [inf] * C, [inf] * C
    for i in range(P):
        row = D[i]
        for j in range(C):
            d = row[j]
            if d < c_min[j]:
                c_2nd[j], c_min[j], c_arg[j] = c_min[j], d, i
            elif d < c_2nd[j]:
                c_2nd[j] = d
    t_succ = [-1] * nt
    t_near = [-1] * nt
    for i in range(nt):
        row = D[i]
        j = min(range(C), key=row.__getitem__)
        d = row[j]
        d2 = min([row[k] for k in range(C) if k != j], default=inf)
        if d2 <= d + delta_R:
            continue                      # not even the clear nearest
        p, q = preds[i], lo + j
        if d < delta_T and hyp(cx[p] - cx[q], cy[p] - cy[q]) < rad[p] + rad[q]:
            t_near[i] = q
        other = c_2nd[j] if c_arg[j] == i else c_min[j]
        if d < delta_T and other > d + delta_R:
            t_succ[i] = q
    near_prev = {lo + j: preds[c_arg[j]] for j in range(C)}
    near_prev_ok = {lo + j: c_min[j] < delta_T and c_2nd[j] > c_min[j] + delta_R for j in range(C)}
    return t_pred, t_succ, t_near, near_prev, near_prev_ok


# ---------------------------------------------------------------------------------------------
# the shell


def read_snapshots(path: str | Path) -> tuple[Snapshots, dict[str, Any]]:
    """The snapshot columns tracking needs, and the table's opal metadata."""
    t = read_table(path, SNAPSHOT_INPUT_SCHEMA, "snapshots", columns=SNAPSHOT_INPUT_SCHEMA.names)
    try:
        snaps = Snapshots.from_table(t)
    except InputError as err:
        raise InputError(f"{path}: {err}") from err
    return snaps, read_metadata(path)


def reset_scans(path: str | Path, md: dict[str, Any]) -> list[int]:
    """Scans after a pose jump, as the individuation stage flags them: a boolean ``reset`` column
    of the snapshots table, or a metadata list under one of :data:`RESET_KEYS`."""
    out: set[int] = set()
    for key in RESET_KEYS:
        v = md.get(key)
        if isinstance(v, list):
            out.update(int(x) for x in v)
        elif isinstance(v, dict):
            for k2 in ("scans", "scan_index", "scan_indices"):
                if isinstance(v.get(k2), list):
                    out.update(int(x) for x in v[k2])

    names = parquet_file(path).schema_arrow.names
    if "reset" in names:
        t = read_parquet(path, columns=["scan_index", "reset"])
        m = np.asarray(t["reset"].fill_null(False).to_numpy(zero_copy_only=False), dtype=bool)
        out.update(t["scan_index"].to_numpy()[m].tolist())
    return sorted(out)


def _n_scans(md: dict[str, Any]) -> int | None:
    for key in ("n_scans", "scans"):
        v = md.get(key)
        if isinstance(v, int) and not isinstance(v, bool):
            return v
    rep = md.get("report")
    if isinstance(rep, dict):
        for key in ("n_scans", "scans"):
            if isinstance(rep.get(key), int):
                return int(rep[key])
    return None


def default_params() -> Any:
    from .discovery_params import DiscoveryParams

    return DiscoveryParams()


def track_table(src: str | Path, params: Any) -> tuple[TrackResult, dict[str, Any], list[int]]:
    """Track the snapshot table ``src`` (with object permanence when ``params`` asks for it); nothing
    is written. Returns the result, the table's metadata and its reset scans."""
    snaps, md = read_snapshots(src)
    resets = reset_scans(src, md)
    try:
        period = md.get("scan_period_s")
        result = track_snapshots(snaps, params, resets=resets, n_scans=_n_scans(md),
                                 period=float(period) if isinstance(period, (int, float)) and period > 0 else None)
    except InputError as err:      # the core's errors name the table, not the file
        raise InputError(f"{src}: {err}") from err
    if _permanence_params(params)[0]:
        result = link_still_trackers(result, snaps, params, resets=resets)
    return result, md, resets


def track(folder: str | Path, params: Any = None, force: bool = False) -> TrackResult:
    """Read ``folder/snapshots.parquet``; write ``folder/tracks.parquet`` and
    ``folder/track_relations.parquet`` (atomically; an existing result needs ``force``).

    The resolved parameters go into both artifacts' metadata, with the counts and warnings.
    """
    d = require_folder(folder)
    params = params if params is not None else default_params()
    src = d / SNAPSHOTS_FILE
    # refuse before the work, not after it
    check_destination(d / TRACKS_FILE, force)
    check_destination(d / RELATIONS_FILE, force)
    result, md, resets = track_table(src, params)
    pd = to_dict(params) if dataclasses.is_dataclass(params) else dict(vars(params))
    # the parameters that made the tracks: tracking's own, and individuation's as the snapshots record
    # them (the [discovery] table given here may differ in those, which tracking does not read)
    made = md.get("params") if isinstance(md.get("params"), dict) else {}
    pd = {**pd, **made, **{k: pd[k] for k in TRACK_FIELDS if k in pd}}
    extra = {"counts": result.counts(), "warnings": result.warnings, "reset_scans": resets}
    source = {**made_from("snapshots", src), "snapshots_source": md.get("source", {})}
    rel = result.relations
    with renamed_together():        # the pair belongs together: both or neither
        write_table(pa.table({"tracker_id": result.tracker_id, "snapshot_id": result.snapshot_id,
                              "scan_index": result.scan_index, "time_ns": result.time_ns}),
                    d / TRACKS_FILE, TRACKS_SCHEMA, "tracks", params=pd, source=source, extra=extra, force=force)
        write_table(pa.table({"kind": pa.array([r[0] for r in rel], pa.string()),
                              "from_tracker": pa.array([r[1] for r in rel], pa.int64()),
                              "to_tracker": pa.array([r[2] for r in rel], pa.int64()),
                              "time_ns": pa.array([r[3] for r in rel], pa.int64())}),
                    d / RELATIONS_FILE, RELATIONS_SCHEMA, "track_relations", params=pd, source=source,
                    extra=extra, force=force)
    return result


def read_tracks(folder: str | Path) -> pa.Table:
    return read_table(Path(folder) / TRACKS_FILE, TRACKS_SCHEMA, "tracks")


def read_relations(folder: str | Path) -> pa.Table:
    return read_table(Path(folder) / RELATIONS_FILE, RELATIONS_SCHEMA, "track_relations")


# ---------------------------------------------------------------------------------------------
# views: a Foxglove overlay and the thesis's Fig. 4.6


def load_params(path: str | Path | None) -> Any:
    """The discovery parameters: defaults, overridden by a TOML file
    (:func:`stages.discovery_params.load_params`)."""
    from .discovery_params import load_params as load

    return load(path)


def _track_view(folder: Path, columns: list[str]) -> tuple[pa.Table, pa.Table, pa.Table, dict[str, Any]]:
    """Snapshots (with ``columns``), tracks and relations of a folder, and the tracks' metadata."""

    src = folder / SNAPSHOTS_FILE
    read_table(src, SNAPSHOT_INPUT_SCHEMA, "snapshots", columns=[])
    have = parquet_file(src).schema_arrow.names
    missing = [c for c in columns if c not in have]
    if missing:
        raise InputError(f"{src}: missing column(s) {', '.join(missing)}; found {', '.join(have)}")
    snaps = read_parquet(src, columns=list(dict.fromkeys(SNAPSHOT_INPUT_SCHEMA.names + columns)))
    return snaps, read_tracks(folder), read_relations(folder), read_metadata(folder / TRACKS_FILE)


def _colour(tid: int) -> tuple[float, float, float]:
    """A stable, well-spread colour per tracker id (golden-ratio hues)."""
    import colorsys

    return colorsys.hsv_to_rgb((tid * 0.618033988749895) % 1.0, 0.85, 0.9)


def write_overlay(folder: str | Path, out: str | Path, *, path_s: float = 5.0, force: bool = False) -> int:
    """Write the trackers of ``folder`` as an MCAP overlay for the Foxglove app; returns messages.

    Topic ``/opal/trackers`` (foxglove.SceneUpdate), one message per scan that has a tracked
    snapshot, at the scan's time: one entity ``tracker-K`` per tracker holding a snapshot there,
    with its bounding circle (LineLoop, radius r about μ), its path over the last ``path_s``
    seconds (LineStrip through the centres), and a text label ``τK``; entities live for the
    tolerated gap (missing_frames + 1 scans), so an ended tracker disappears on its own. Topic
    ``/opal/track_relations`` (foxglove.SceneUpdate): a text at each merge or split. Open it
    beside the log: times are the log's.
    """
    import math

    import foxglove

    from .mcap_io import close_foxglove
    from foxglove import Context
    from foxglove.channels import SceneUpdateChannel
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions
    from foxglove.messages import (Color, Duration, KeyValuePair, LinePrimitive, LinePrimitiveLineType,
                                   Point3, Pose, Quaternion, SceneEntity, SceneUpdate, TextPrimitive,
                                   Timestamp, Vector3)

    from .artifacts import atomic_path

    d = Path(folder)
    dest = check_destination(out, force)
    snaps, tracks, rel, md = _track_view(d, [])
    by_id = {int(k): i for i, k in enumerate(snaps["snapshot_id"].to_numpy().tolist())}
    cx, cy = snaps["center_x"].to_numpy(), snaps["center_y"].to_numpy()
    rad, npts = snaps["radius"].to_numpy(), snaps["n_points"].to_numpy()
    tid = tracks["tracker_id"].to_numpy()
    sid = tracks["snapshot_id"].to_numpy()
    t_ns = tracks["time_ns"].to_numpy()
    scan = tracks["scan_index"].to_numpy()
    try:
        row = np.array([by_id[int(s)] for s in sid.tolist()], dtype=np.int64)
    except KeyError as err:
        raise InputError(f"{d / TRACKS_FILE}: snapshot {err} is not in {d / SNAPSHOTS_FILE}") from err
    u_t = np.unique(t_ns)
    period = float(np.median(np.diff(u_t))) if len(u_t) > 1 else 1e8
    horizon = int(md.get("params", {}).get("missing_frames", 2)) + 1
    life_ns = int(period * (horizon + 0.5))
    life = Duration(sec=life_ns // 1_000_000_000, nsec=life_ns % 1_000_000_000)
    ident = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    ang = np.linspace(0.0, 2 * math.pi, 24, endpoint=False)
    cos_a, sin_a = np.cos(ang), np.sin(ang)
    path_ns = int(path_s * 1e9)

    def ts(t: int) -> Timestamp:
        return Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)

    # the path of each tracker so far: (time, x, y) in time order
    paths: dict[int, list[tuple[int, float, float]]] = {}
    order = np.lexsort((tid, scan))
    groups = np.flatnonzero(np.r_[True, scan[order][1:] != scan[order][:-1]]) if len(order) else []
    bounds = list(groups) + [len(order)]
    ctx = Context()
    n_msgs = 0
    with atomic_path(dest) as tmp:
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0)
        writer = foxglove.open_mcap(str(tmp), context=ctx, writer_options=opts)
        try:
            ch = SceneUpdateChannel("/opal/trackers", context=ctx)
            ch_rel = SceneUpdateChannel("/opal/track_relations", context=ctx)
            for a, b in zip(bounds[:-1], bounds[1:]):
                ents = []
                for k in order[a:b].tolist():
                    i, tr, t = int(row[k]), int(tid[k]), int(t_ns[k])
                    x, y, r = float(cx[i]), float(cy[i]), float(rad[i])
                    p = paths.setdefault(tr, [])
                    p.append((t, x, y))
                    while p and p[0][0] < t - path_ns:
                        p.pop(0)
                    c = _colour(tr)
                    col = Color(r=c[0], g=c[1], b=c[2], a=1.0)
                    circle = [Point3(x=x + r * float(ca), y=y + r * float(sa), z=0.4) for ca, sa in zip(cos_a, sin_a)]
                    lines = [LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=ident, thickness=0.02,
                                           scale_invariant=False, points=circle, color=col)]
                    if len(p) > 1:
                        lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=ident, thickness=0.03,
                                                   scale_invariant=False,
                                                   points=[Point3(x=px, y=py, z=0.4) for _, px, py in p], color=col))
                    label = TextPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=0.9),
                                                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                          billboard=True, font_size=14.0, scale_invariant=True, color=col,
                                          text=f"τ{tr}")
                    ents.append(SceneEntity(timestamp=ts(t), frame_id="map", id=f"tracker-{tr}", lifetime=life,
                                            metadata=[KeyValuePair(key="tracker_id", value=str(tr)),
                                                      KeyValuePair(key="snapshot_id", value=str(int(sid[k]))),
                                                      KeyValuePair(key="n_points", value=str(int(npts[i])))],
                                            lines=lines, texts=[label]))
                t0 = int(t_ns[order[a]])
                ch.log(SceneUpdate(entities=ents), log_time=t0)
                n_msgs += 1
            # relations: a text where the target tracker is at that time
            where = {(int(a_), int(b_)): k for k, (a_, b_) in enumerate(zip(tid.tolist(), t_ns.tolist()))}
            two_s = Duration(sec=2, nsec=0)
            for n_rel, (kind, fr, to, t) in enumerate(zip(rel["kind"].to_pylist(), rel["from_tracker"].to_pylist(),
                                                          rel["to_tracker"].to_pylist(), rel["time_ns"].to_pylist())):
                k = where.get((int(to), int(t)))
                x, y = (float(cx[row[k]]), float(cy[row[k]])) if k is not None else (0.0, 0.0)
                text = TextPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=1.3),
                                               orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                     billboard=True, font_size=14.0, scale_invariant=True,
                                     color=Color(r=1.0, g=1.0, b=1.0, a=1.0), text=f"{kind} τ{fr}→τ{to}")
                ch_rel.log(SceneUpdate(entities=[SceneEntity(timestamp=ts(int(t)), frame_id="map",
                                                             id=f"relation-{n_rel}", lifetime=two_s, texts=[text])]),
                           log_time=int(t))
                n_msgs += 1
        finally:
            close_foxglove(writer)
    return n_msgs


def plot_tracks(folder: str | Path, out: str | Path, t_from: float, t_to: float, *, every_s: float = 1.0,
                t0_ns: int | None = None, force: bool = False) -> dict[str, int]:
    """The thesis's Fig. 4.6 for a time window: tracker paths coloured by tracker, the readings of
    their snapshots every ``every_s`` seconds (+) inside their bounding circles, merges (×) and
    splits (▲) marked; map coordinates in metres. PNG via matplotlib's Agg backend.

    ``t_from``, ``t_to``: seconds since ``t0_ns`` (default: the first snapshot's scan time
    extrapolated back to scan 0 at the median scan period, which is the log's first scan for
    a table that starts at scan 0). Returns counts of what was drawn.
    """
    import matplotlib
    from matplotlib.patches import Circle

    from .figures import new_figure, save_png

    d = Path(folder)
    check_figure_window(d, t_from, t_to)
    dest = check_destination(out, force)
    snaps, tracks, rel, _ = _track_view(d, ["xs", "ys"])
    s_t = snaps["time_ns"].to_numpy()
    if t0_ns is None:
        t0_ns = time_origin_ns(snaps["scan_index"].to_numpy(), s_t)
    by_id = {int(k): i for i, k in enumerate(snaps["snapshot_id"].to_numpy().tolist())}
    tid = tracks["tracker_id"].to_numpy()
    t_ns = tracks["time_ns"].to_numpy()
    # the window clipped to the tracks (1 s margin), so an open end (--to inf) means "to the last"
    span = ((t_ns.min() - t0_ns) / 1e9 - 1.0, (t_ns.max() - t0_ns) / 1e9 + 1.0) if len(t_ns) else (0.0, 0.0)
    lo_ns, hi_ns = (t0_ns + int(s * 1e9) for s in np.clip([t_from, t_to], *span))
    sel = np.flatnonzero((t_ns >= lo_ns) & (t_ns <= hi_ns))
    cx, cy, rad = snaps["center_x"].to_numpy(), snaps["center_y"].to_numpy(), snaps["radius"].to_numpy()
    xs, ys = snaps["xs"], snaps["ys"]
    fig = new_figure(7, 7)
    ax = fig.add_subplot(1, 1, 1)
    drawn = {"trackers": 0, "snapshots": 0, "merges": 0, "splits": 0}
    pos: dict[tuple[int, int], tuple[float, float]] = {}
    palette = matplotlib.colormaps["tab10"].colors
    for n_tr, tr in enumerate(np.unique(tid[sel]).tolist()):
        k = sel[tid[sel] == tr]
        k = k[np.argsort(t_ns[k])]
        rows = [by_id[int(s)] for s in tracks["snapshot_id"].to_numpy()[k].tolist()]
        col = palette[n_tr % len(palette)]      # the window's trackers in order of id: distinct colours
        ax.plot(cx[rows], cy[rows], "-", color=col, lw=1.5, label=f"τ{tr}")
        for kk, i in zip(k.tolist(), rows):
            pos[(int(tr), int(t_ns[kk]))] = (float(cx[i]), float(cy[i]))
        # the readings at one-second intervals (the first snapshot of each interval)
        bucket = (t_ns[k] - lo_ns) // int(every_s * 1e9)
        first = np.r_[True, bucket[1:] != bucket[:-1]]
        for i in np.asarray(rows)[first].tolist():
            ax.plot(xs[i].values.to_numpy(), ys[i].values.to_numpy(), "+", color=col, ms=5, mew=1.0)
            ax.add_patch(Circle((cx[i], cy[i]), rad[i], fill=False, ec=col, lw=0.6, alpha=0.7))
            drawn["snapshots"] += 1
        drawn["trackers"] += 1
    for kind, fr, to, t in zip(rel["kind"].to_pylist(), rel["from_tracker"].to_pylist(),
                               rel["to_tracker"].to_pylist(), rel["time_ns"].to_pylist()):
        if not lo_ns <= t <= hi_ns or (int(to), int(t)) not in pos:
            continue
        x, y = pos[(int(to), int(t))]
        ax.plot([x], [y], "x" if kind == "merge" else "^", color="k", ms=10, mew=2, mfc="none")
        ax.annotate(f"{kind} τ{fr}→τ{to}", (x, y), textcoords="offset points", xytext=(6, 6), fontsize=7)
        drawn["merges" if kind == "merge" else "splits"] += 1
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"trackers {t_from:g}–{t_to:g} s (× merge, ▲ split; + readings every {every_s:g} s)")
    ax.grid(True, lw=0.3, alpha=0.5)
    if 0 < drawn["trackers"] <= 20:
        ax.legend(fontsize=7, loc="best", ncol=2)
    save_png(fig, dest, dpi=120)
    return drawn


def check_track_outputs(folder: str | Path, *views: str | Path | None) -> None:
    """Raise :class:`OutputError` when a view of `opal track` (overlay, figure) would overwrite an
    artifact of ``folder`` (its inputs, its tracks) or another view, even with ``--force``."""
    d = Path(folder)
    check_distinct([d / TRACKS_FILE, d / RELATIONS_FILE, *views],
                   [d / artifact_file(n) for n in ARTIFACTS if n not in ("tracks", "track_relations")])


def check_figure_window(folder: str | Path, t_from: float, t_to: float) -> None:
    """Raise :class:`ParameterError` unless ``t_from`` < ``t_to`` and the window (s since the log's
    first scan, :func:`time_origin_ns`; either end may be infinite) overlaps the folder's snapshots;
    cheap (two columns of ``snapshots.parquet``), so `opal track` checks its figure before tracking."""
    if not t_to > t_from:
        raise ParameterError(f"--to {t_to} s must be after --from {t_from} s")
    t = read_table(Path(folder) / SNAPSHOTS_FILE, SNAPSHOT_INPUT_SCHEMA, "snapshots", columns=["scan_index", "time_ns"])
    s_t = t["time_ns"].to_numpy()
    if len(s_t) == 0:
        return
    t0 = time_origin_ns(t["scan_index"].to_numpy(), s_t)
    lo, hi = (float(s_t.min()) - t0) / 1e9, (float(s_t.max()) - t0) / 1e9
    if t_from > hi or t_to < lo:
        raise ParameterError(f"--from {t_from:g} s --to {t_to:g} s: the snapshots of {folder} lie between "
                             f"{lo:.1f} s and {hi:.1f} s after the log's first scan")


def time_origin_ns(scan_index: np.ndarray, time_ns: np.ndarray) -> int:
    """The time of scan 0, from snapshots: the earliest snapshot's time less its scan index times
    the median scan period (exact for a log with a steady scan rate)."""
    if len(time_ns) == 0:
        return 0
    k = int(np.argmin(scan_index))
    u_s, idx = np.unique(scan_index, return_index=True)
    if len(u_s) > 1:
        period = np.median(np.diff(time_ns[idx]) / np.diff(u_s))
    else:
        period = 0.0
    return int(time_ns[k] - scan_index[k] * period)


def tracked_snapshots(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(scan_index, centre (T, 2), tracker_id, n_readings)`` of every tracked snapshot."""
    snaps = read_parquet(folder / artifact_file("snapshots"), columns=["snapshot_id", "center_x", "center_y", "beams"])
    tracks = read_parquet(folder / artifact_file("tracks"), columns=["tracker_id", "snapshot_id", "scan_index"])
    sid = snaps["snapshot_id"].to_numpy()
    order = np.argsort(sid)
    pos = order[np.searchsorted(sid[order], tracks["snapshot_id"].to_numpy())]
    xy = np.c_[snaps["center_x"].to_numpy()[pos], snaps["center_y"].to_numpy()[pos]]
    n = np.diff(snaps["beams"].combine_chunks().offsets.to_numpy())[pos]
    return tracks["scan_index"].to_numpy(), xy, tracks["tracker_id"].to_numpy(), n


def busiest_moment(folder: Path, window_s: float = 10.0) -> tuple[int, float, float, int]:
    """The scan with the most tracked readings, and the ``window_s`` window (s since the first scan)
    holding the most tracked snapshots, on whole seconds; with the t0 used (where Figs. 4.1 and 4.6
    are drawn)."""
    s_scan, _xy, _tr, n = tracked_snapshots(folder)
    t = read_parquet(folder / artifact_file("scans"), columns=["time_ns"])["time_ns"].to_numpy()
    if len(s_scan) == 0:
        return 0, 0.0, window_s, int(t[0]) if len(t) else 0
    per_scan = np.bincount(s_scan, weights=n, minlength=len(t))
    best = int(np.argmax(per_scan))
    ts = (t[s_scan] - t[0]) / 1e9
    starts = np.arange(0.0, max(float(ts.max()), 0.0) + 1e-9, 1.0)
    ts_sorted = np.sort(ts)
    counts = np.searchsorted(ts_sorted, starts + window_s, "right") - np.searchsorted(ts_sorted, starts, "left")
    a = float(starts[int(np.argmax(counts))])
    return best, a, a + window_s, int(t[0])
