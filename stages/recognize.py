"""Recognition, model alignment, localisation and shape hierarchies with structural shape models
(Modayil thesis §5.4, §5.6, §5.7).

* :func:`hull`: ``hull(M)``, the convex hull of every object endpoint of a shape model, with its area,
  perimeter and centre of mass: coordinate-free properties for recognition without alignment (§5.4,
  Table 5.1).
* :func:`model_alignment`: ``f_C(M, N) = min_p BV(M ∪ t(N, p))`` (eq. 5.5), ``t`` moving every pose of
  ``N`` by the rigid motion ``p``. The motion turns ``N`` about the centre of mass of its hull, and
  starts with that centre on ``M``'s ("so only the angle needs optimization", §5.4); since the two
  models may be seen in unrelated frames, ``start_angles`` evenly spaced headings are tried, the best
  ``refine`` of them are refined by Levenberg–Marquardt over the whole motion, and the least BV wins.
  Only the cross terms between ``M`` and ``N`` depend on ``p``; ``BV(M)`` and ``BV(N)`` are added as
  the constants they are. :func:`distance_matrix` (:func:`batch_shape_distances`) solves many pairs
  at once with exactly these starts and this LM, vectorised over pairs, starts and scan pairs.
* :func:`localise`: a single scan's pose against a model, from an estimate (§5.4: "the optimization
  occurs over both the position and heading"), and :func:`object_pose` for the perceptual filters
  ``location(τ)``, ``heading(τ)``; :class:`LastFixLocaliser` localises an object scan after scan (from
  the last fix, else from heading starts; :class:`SurfaceFit` fixes the heading BV leaves flat by the
  ranges), for the percepts of :mod:`stages.filters` and the task executor of :mod:`stages.execute`.
  :func:`localise_many` and :meth:`SurfaceFit.fit_many` do the same for many scans at once (their
  LM, and scipy's trust-region loop, run side by side), and :meth:`LastFixLocaliser.locate_sequences`
  localises many sequences (a log's trials) side by side with them.
* :func:`nearest_neighbour`, :func:`form_classes`, :func:`classify_symbolic`: recognition from a
  distance matrix: the nearest labelled model, and the symbolic classes
  ``σ_{f,M} = {N | d(N, M) < δ}`` formed online around prototypes (§3.4, §5.6).
* :func:`minimum_spanning_tree`, :func:`shape_hierarchy`, :func:`dendrogram_figure`: the shape
  hierarchy, the minimum spanning tree of the distance graph drawn as a dendrogram (§5.7); single
  linkage merges clusters at exactly the MST's edge lengths.

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor Experience*,
PhD thesis, University of Texas at Austin, 2007, §5.4–§5.7 (eq. 5.5).
"""

from __future__ import annotations

import copy
import math
from collections import Counter
from collections.abc import Generator, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.cluster import hierarchy
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import squareform

from .align import (AlignParams, BoolArray, Deferred, FloatArray, IntArray, PackedScans, Scan, ShapeModel,
                    apply_rigid_motion, block_errors, boundary_violation, compose_pose, deferred_block_errors,
                    invert_pose, levenberg_marquardt, pack)
from .errors import InputError, ParameterError
from .params import field, validate


@dataclass(frozen=True)
class RecognizeParams:
    """Model alignment (eq. 5.5), localisation and symbolic classes."""

    # the error vectors' definitions (interior rule, occluded bounds) come from here
    align: AlignParams = field(AlignParams(), doc="error-vector settings shared with scan alignment")
    # f_C: "the initial value for p is selected so the center of mass of the hull of N coincides with
    # that of M, so only the angle needs optimization" (§5.4); the start angle is ours
    start_angles: int = field(12, unit="starts", lo=1, hi=3600,
                              doc="f_C: evenly spaced start headings of t(N, p) (every 30°)")
    refine: int = field(3, unit="starts", lo=1, hi=3600,
                        doc="f_C: the starts with the least BV that are refined by LM")
    fc_sigma_xy: float = field(0.05, unit="m", lo=1e-6, hi=10.0,
                               doc="f_C: unit of the LM damping of the motion's translation")
    fc_sigma_theta: float = field(0.2, unit="rad", lo=1e-6, hi=3.2,
                                  doc="f_C: unit of the LM damping of the motion's rotation")
    localise_sigma_xy: float = field(0.1, unit="m", lo=1e-6, hi=10.0,
                                     doc="localisation: expected error of the position estimate")
    localise_sigma_theta: float = field(0.1, unit="rad", lo=1e-6, hi=3.2,
                                        doc="localisation: expected error of the heading estimate")
    max_iterations: int = field(100, unit="iterations", lo=1, hi=100_000, doc="LM iterations per start")
    fc_ftol: float = field(1e-6, lo=0.0, hi=1.0, doc="f_C: LM stops when a step lowers the cross terms by "
                           "less than this fraction (ours; f_C is compared with thresholds of 0.01 m²)")
    # m²: "the sensor resolution of 0.01m for f_C function with aligned shape data" (§5.6)
    delta: float = field(0.01, unit="m²", symbol="δ", lo=0.0, hi=1e6,
                         doc="symbolic class threshold on f_C (eq. 5.5): class σ_M = {N | f_C(N, M) < δ}, "
                             "eq. 3.4 (0.01 aligned, 0.1 unaligned, §5.6; the thesis writes '0.01m', but f_C is "
                             "in m² like BV)")

    def __post_init__(self) -> None:
        validate(self)


# --- hull ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Hull:
    """``hull(M)``: ``vertices`` (V, 2) counter-clockwise (m), ``area`` (m²), ``perimeter`` (m),
    ``centroid`` (2,) its centre of mass (m). A ``degenerate`` hull (fewer than three points, or all on
    a line) has area 0, the perimeter of the segment traversed both ways and the segment's midpoint as
    centroid."""

    vertices: FloatArray
    area: float
    perimeter: float
    centroid: FloatArray
    degenerate: bool


def hull_of_points(points: Any) -> Hull:
    """The convex hull of (K, 2) points (m); see :class:`Hull` for the degenerate case."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        raise InputError("hull: no endpoints (the model has no scans)")
    if not np.all(np.isfinite(pts)):
        raise InputError("hull: endpoints must be finite")
    try:
        h = ConvexHull(pts)
    except (QhullError, ValueError):
        h = None
    if h is not None and h.volume > 0:
        v = pts[h.vertices]
        x, y = v[:, 0], v[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        A = 0.5 * float(np.sum(cross))
        c = np.array([np.sum((x + np.roll(x, -1)) * cross), np.sum((y + np.roll(y, -1)) * cross)]) / (6 * A)
        return Hull(v, float(h.volume), float(h.area), c, False)
    # all points on a line (or one point): the hull is a segment between the extreme points
    d = pts - pts.mean(axis=0)
    _, _, vt = np.linalg.svd(d, full_matrices=False)
    s = d @ vt[0]
    ends = pts[[int(np.argmin(s)), int(np.argmax(s))]]
    length = float(np.linalg.norm(ends[1] - ends[0]))
    return Hull(ends if length > 0 else ends[:1], 0.0, 2.0 * length, ends.mean(axis=0), True)


def hull(model: ShapeModel) -> Hull:
    """``hull(M) = ConvexHull(∪_S x_S(p_S))`` (§5.4) over every scan of the model."""
    return hull_of_points(model.endpoints())


@dataclass(frozen=True)
class HullTable:
    """Hull properties of several models: ``area`` (n,) m², ``perimeter`` (n,) m, ``centroid`` (n, 2)
    m, ``degenerate`` (n,) bool and their count ``n_degenerate`` (a warning: their area is 0)."""

    area: FloatArray
    perimeter: FloatArray
    centroid: FloatArray
    degenerate: BoolArray

    @property
    def n_degenerate(self) -> int:
        return int(self.degenerate.sum())


def hull_properties(models: Sequence[ShapeModel]) -> HullTable:
    """Area and perimeter of every model's hull, the recognition properties of Table 5.1."""
    hs = [hull(m) for m in models]
    return HullTable(np.array([h.area for h in hs]), np.array([h.perimeter for h in hs]),
                     np.array([h.centroid for h in hs]).reshape(-1, 2), np.array([h.degenerate for h in hs]))


# --- f_C: model alignment (eq. 5.5) ----------------------------------------------------------------------

def _motion_jacobian(Ja: FloatArray, Jb: FloatArray, a: IntArray, b: IntArray, inN: BoolArray, P: FloatArray,
                     centre: FloatArray, shift: FloatArray) -> FloatArray:
    """(n, 6, 3) the cross pairs' residual derivatives with respect to the motion ``p`` of ``N`` about
    its ``centre`` (``shift`` = ``p[:2]``; per pair, or one for all) from :func:`block_errors`'
    ``Ja``, ``Jb``: every cross pair has exactly one scan of ``N``, whose pose is chained through the
    motion, ``∂pose/∂p = [[1, 0, −rel_y], [0, 1, rel_x], [0, 0, 1]]`` with ``rel = R(dθ)(pos₀ − c)``."""
    n = a.size
    aN = inN[a]
    J = np.where(aN[:, None, None], Ja.reshape(n, 6, 3), Jb.reshape(n, 6, 3))
    rel = P[np.where(aN, a, b), :2] - centre - shift
    Jp = J.copy()
    Jp[:, :, 2] = J[:, :, 2] - J[:, :, 0] * rel[:, None, 1] + J[:, :, 1] * rel[:, None, 0]
    return Jp


class _CrossObjective:
    """The cross terms of ``BV(M ∪ t(N, p))`` as a function of the motion ``p = (dx, dy, dθ)`` of ``N``
    about ``centre``, with their normal equations (3 × 3)."""

    def __init__(self, M: ShapeModel, N: ShapeModel, centre: FloatArray, ap: AlignParams,
                 open_edge: bool = False) -> None:
        union = M.union(N)
        self.pk: PackedScans = pack(union.scans, ap.skip_occluded_bounds, ap.bound_margin,
                                    open_edge=range(len(M), len(union.scans)) if open_edge else ())
        self.rule = ap.interior_rule
        self.min_angle = ap.interior_min_angle
        self.poses_all = union.poses[self.pk.index].copy()
        self.inN = self.pk.index >= len(M)                         # (m,) usable scans of N
        self.base = self.poses_all[self.inN]
        self.centre = np.asarray(centre, dtype=np.float64)
        iM, iN = np.nonzero(~self.inN)[0], np.nonzero(self.inN)[0]
        a1, b1 = np.repeat(iM, iN.size), np.tile(iN, iM.size)     # points of M, rays of N
        self.a = np.concatenate([a1, b1]).astype(np.intp)          # and points of N, rays of M
        self.b = np.concatenate([b1, a1]).astype(np.intp)
        self.nfev = 0

    @property
    def empty(self) -> bool:
        return self.a.size == 0

    def poses(self, p: FloatArray) -> FloatArray:
        P = self.poses_all.copy()
        P[self.inN] = apply_rigid_motion(self.base, p, self.centre)
        return P

    def errors(self, p: FloatArray) -> FloatArray:
        self.nfev += 1
        E, _, _ = block_errors(self.pk, self.poses(p), self.a, self.b, self.rule,
                               interior_min_angle=self.min_angle)
        return E

    def cost(self, p: FloatArray) -> float:
        return float(np.sum(self.errors(p) ** 2))

    def normal(self, p: FloatArray) -> tuple[float, Deferred]:
        """``(cross, derivatives)`` with ``derivatives() -> (H, g)`` (3, 3), (3,), computed when called."""
        self.nfev += 1
        P = self.poses(p)
        E, jac = deferred_block_errors(self.pk, P, self.a, self.b, self.rule, self.min_angle)
        n = self.a.size
        r = E.reshape(n, 6)

        def derivatives() -> tuple[FloatArray, FloatArray]:
            Jp = _motion_jacobian(*jac(), self.a, self.b, self.inN, P, self.centre, p[:2])
            return np.einsum("pki,pkj->ij", Jp, Jp), np.einsum("pki,pk->i", Jp, r)
        return float(np.sum(r * r)), derivatives


@dataclass(frozen=True)
class ModelAlignment:
    """The outcome of :func:`model_alignment`.

    ``value``: ``f_C(M, N)`` (m²) = ``bv_m + bv_n + cross``; ``motion`` (3,) the best rigid motion
    ``(dx, dy, dθ)`` of ``N`` about ``centre`` (2,) (the centre of mass of ``N``'s hull);
    ``moved``: ``t(N, p)``; ``max_exterior``: the largest exterior error between ``M`` and ``N`` after
    alignment (m); ``evaluations`` of the cross terms.
    """

    value: float
    motion: FloatArray
    centre: FloatArray
    bv_m: float
    bv_n: float
    cross: float
    max_exterior: float
    moved: ShapeModel
    evaluations: int


def model_alignment(M: ShapeModel, N: ShapeModel, params: RecognizeParams | None = None) -> ModelAlignment:
    """``f_C(M, N) = min_p BV(M ∪ t(N, p))`` (eq. 5.5) and the motion that attains it."""
    p = params or RecognizeParams()
    cM, cN = hull(M).centroid, hull(N).centroid
    obj = _CrossObjective(M, N, cN, p.align)
    bv_m, bv_n = boundary_violation(M, p.align), boundary_violation(N, p.align)
    shift = cM - cN
    if obj.empty:
        motion = np.array([shift[0], shift[1], 0.0])
        cross = 0.0
    else:
        starts = [np.array([shift[0], shift[1], 2 * math.pi * k / p.start_angles]) for k in range(p.start_angles)]
        costs = np.array([obj.cost(s) for s in starts])
        scale = np.array([p.fc_sigma_xy, p.fc_sigma_xy, p.fc_sigma_theta])
        best, cross = starts[int(np.argmin(costs))], float(np.min(costs))
        for k in np.argsort(costs, kind="stable")[:p.refine]:
            out = levenberg_marquardt(obj.normal, starts[k], scale, p.max_iterations, p.fc_ftol)
            if out.cost < cross:
                best, cross = out.x, out.cost
        motion = best
    motion = np.array([motion[0], motion[1], (motion[2] + math.pi) % (2 * math.pi) - math.pi])
    mx = 0.0
    if not obj.empty:
        E = obj.errors(motion)
        mx = float(np.max(np.linalg.norm(E[:, :2], axis=-1)))
    return ModelAlignment(bv_m + bv_n + cross, motion, cN, bv_m, bv_n, cross, mx, N.moved(motion, cN), obj.nfev)


def shape_distance(M: ShapeModel, N: ShapeModel, params: RecognizeParams | None = None) -> float:
    """``f_C(M, N)`` (eq. 5.5), m²."""
    return model_alignment(M, N, params).value


def distance_matrix(models: Sequence[ShapeModel], params: RecognizeParams | None = None,
                    pairs: Sequence[tuple[int, int]] | None = None) -> FloatArray:
    """(n, n) ``f_C`` between every pair of models, m² (or only ``pairs`` (i, j), the rest NaN).
    ``f_C`` is symmetric (``BV`` of a union does not depend on which model moves), so each pair is
    aligned once (``M = models[i]``, ``N = models[j]``, ``i < j``); the diagonal is 0.

    Every pair is solved exactly as :func:`model_alignment` does (the same starts, the same LM), but
    many pairs at once (:class:`_BatchCross`): the error vectors of all pairs' scan pairs in one call,
    the 3 × 3 normal equations per pair summed with ``bincount``, and a Levenberg–Marquardt step per
    pair with its own damping. Python overhead per evaluation is then shared by hundreds of pairs
    instead of paid by each (the single-pair loop took 0.25 s per f_C of two 8-scan models)."""
    n = len(models)
    if pairs is None:
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        D = np.zeros((n, n))
    else:
        D = np.full((n, n), np.nan)
        np.fill_diagonal(D, 0.0)
    if not pairs:
        return D
    vals = batch_shape_distances(models, pairs, params)
    for (i, j), v in zip(pairs, vals):
        D[i, j] = D[j, i] = v
    return D


class _BatchCross:
    """The cross terms of ``BV(M_q ∪ t(N_q, p_q))`` for many problems ``q`` at once, as functions of
    the motions ``x`` (B, 3) of each ``N_q`` about its ``centre`` (B, 2), with their normal equations.

    The models' packed scans are laid side by side (*slots*): each problem has its own copy of its
    moving model ``N_q``, and the models held still are laid once, shared by their problems. One call
    of :func:`stages.align.block_errors` evaluates the scan pairs of every problem; ``qid`` names the
    problem of each scan pair. Scans packed with an open edge (:func:`stages.align.pack`) keep it."""

    def __init__(self, packs: list[PackedScans], poses: list[FloatArray], problems: Sequence[tuple[int, int]],
                 centres: FloatArray, rule: str, interior_min_angle: float = 0.0) -> None:
        rows_r, rows_a, rows_v, lo, ro, lb, rb, base, inN, slot_q = [], [], [], [], [], [], [], [], [], []
        op_l: list[BoolArray] = []
        op_r: list[BoolArray] = []
        A, Bv, Q = [], [], []
        used = {i for pr in problems for i in pr}
        K = max((int(packs[i].valid.sum(axis=1).max(initial=1)) for i in used), default=1)
        off = 0
        fixed: dict[int, int] = {}      # a model held still is packed once, shared by its problems
        slots = [(i, -1, poses[i], False) for i in dict.fromkeys(i for i, _ in problems)]
        slots += [(j, q, poses[j], True) for q, (_, j) in enumerate(problems)]
        for i, q, P, flag in slots:
            pk = packs[i]
            if not flag:
                fixed[i] = off
            k = min(pk.r.shape[1], K)
            rows_r.append(np.pad(pk.r[:, :k], ((0, 0), (0, K - k))))
            rows_a.append(np.pad(pk.alpha[:, :k], ((0, 0), (0, K - k))))
            rows_v.append(np.pad(pk.valid[:, :k], ((0, 0), (0, K - k))))
            lo.append(pk.lo), ro.append(pk.ro), lb.append(pk.lb), rb.append(pk.rb)
            no_side = np.zeros(pk.m, dtype=bool)
            op_l.append(no_side if pk.open_l is None else pk.open_l)
            op_r.append(no_side if pk.open_r is None else pk.open_r)
            base.append(P)
            inN.append(np.full(pk.m, flag))
            slot_q.append(np.full(pk.m, q))
            if flag:
                m_i, m_j = packs[problems[q][0]].m, pk.m
                iM = fixed[problems[q][0]] + np.arange(m_i)
                iN = off + np.arange(m_j)
                a1, b1 = np.repeat(iM, m_j), np.tile(iN, m_i)
                A += [a1, b1]
                Bv += [b1, a1]
                Q.append(np.full(2 * m_i * m_j, q))
            off += pk.m
        cat = (lambda v, dt=np.float64: np.concatenate(v).astype(dt) if v else np.zeros(0, dt))  # noqa: E731
        lo_, ro_ = cat(lo), cat(ro)
        self.pk = PackedScans(np.arange(off, dtype=np.intp),
                              np.concatenate(rows_r) if rows_r else np.zeros((0, K)),
                              np.concatenate(rows_a) if rows_a else np.zeros((0, K)),
                              np.concatenate(rows_v) if rows_v else np.zeros((0, K), bool),
                              lo_, ro_, cat(lb), cat(rb), 0.5 * (lo_ + ro_), 0, 0,
                              *((cat(op_l, bool), cat(op_r, bool)) if any(pk.open_l is not None for pk in packs)
                                else (None, None)))
        self.base = np.concatenate(base).reshape(-1, 3) if base else np.zeros((0, 3))
        self.inN = cat(inN, bool)
        self.slot_q = cat(slot_q, np.intp)
        self.a, self.b, self.qid = cat(A, np.intp), cat(Bv, np.intp), cat(Q, np.intp)
        self.centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        self.B = len(problems)
        self.rule = rule
        self.min_angle = interior_min_angle
        self.nfev = 0

    def poses(self, x: FloatArray) -> FloatArray:
        """Every slot's pose with ``N_q``'s scans moved by ``x[q]`` about ``centres[q]``."""
        P = self.base.copy()
        n = self.inN
        q = self.slot_q[n]
        c = self.centres[q]
        co, si = np.cos(x[q, 2]), np.sin(x[q, 2])
        rel = self.base[n, :2] - c
        P[n, 0] = co * rel[:, 0] - si * rel[:, 1] + c[:, 0] + x[q, 0]
        P[n, 1] = si * rel[:, 0] + co * rel[:, 1] + c[:, 1] + x[q, 1]
        P[n, 2] = self.base[n, 2] + x[q, 2]
        return P

    def _select(self, active: BoolArray | None) -> tuple[IntArray, IntArray, IntArray]:
        if active is None or active.all():
            return self.a, self.b, self.qid
        keep = active[self.qid]
        return self.a[keep], self.b[keep], self.qid[keep]

    def cost(self, x: FloatArray, active: BoolArray | None = None) -> FloatArray:
        """(B,) the cross terms of every problem (0 for inactive ones)."""
        self.nfev += 1
        a, b, q = self._select(active)
        E, _, _ = block_errors(self.pk, self.poses(x), a, b, self.rule, interior_min_angle=self.min_angle)
        return np.bincount(q, np.sum(E * E, axis=(1, 2)), minlength=self.B)

    def max_exterior(self, x: FloatArray) -> FloatArray:
        """(B,) the largest exterior error between each problem's two models (m)."""
        E, _, _ = block_errors(self.pk, self.poses(x), self.a, self.b, self.rule,
                               interior_min_angle=self.min_angle)
        out = np.zeros(self.B)
        np.maximum.at(out, self.qid, np.max(np.linalg.norm(E[:, :2], axis=-1), axis=1))
        return out

    def normal(self, x: FloatArray, active: BoolArray | None = None) -> tuple[FloatArray, Deferred]:
        """``(F (B,), derivatives)`` of every problem (0 for inactive ones); ``derivatives(keep)`` gives
        ``H`` (B, 3, 3) and ``g`` (B, 3) of the problems in the (B,) mask ``keep`` (None: all the
        active ones), zeros elsewhere, computed when called (:func:`batch_levenberg_marquardt`)."""
        self.nfev += 1
        a, b, q = self._select(active)
        P = self.poses(x)
        E, jac = deferred_block_errors(self.pk, P, a, b, self.rule, self.min_angle)
        r = E.reshape(a.size, 6)

        def derivatives(keep: BoolArray | None = None) -> tuple[FloatArray, FloatArray]:
            pairs = None if keep is None else keep[q]
            Ja, Jb = jac(pairs)
            aa, bb, qq, rr = (a, b, q, r) if pairs is None else (a[pairs], b[pairs], q[pairs], r[pairs])
            n = aa.size
            Jp = _motion_jacobian(Ja, Jb, aa, bb, self.inN, P, self.centres[qq], x[qq, :2])
            Hb = np.einsum("pki,pkj->pij", Jp, Jp).reshape(n, 9)
            gb = np.einsum("pki,pk->pi", Jp, rr)
            idx9 = (qq[:, None] * 9 + np.arange(9)).ravel()
            idx3 = (qq[:, None] * 3 + np.arange(3)).ravel()
            return (np.bincount(idx9, Hb.ravel(), minlength=9 * self.B).reshape(self.B, 3, 3),
                    np.bincount(idx3, gb.ravel(), minlength=3 * self.B).reshape(self.B, 3))
        return np.bincount(q, np.sum(r * r, axis=1), minlength=self.B), derivatives


@dataclass(frozen=True)
class BatchLMOutcome:
    """The outcome of :func:`batch_levenberg_marquardt` for each of B problems: the minimisers ``x``
    (B, 3), their costs ``F`` (B,), the ``iterations`` counted as :func:`stages.align.levenberg_marquardt`
    counts them, and whether each ``converged`` (stopped by a test, not by the iteration limit)."""

    x: FloatArray
    cost: FloatArray
    iterations: IntArray
    converged: BoolArray


def batch_levenberg_marquardt(obj: _BatchCross, x0: FloatArray, scale: FloatArray, max_iterations: int = 100,
                              ftol: float = 1e-10, xtol: float = 1e-10, cost_floor: float = 1e-18
                              ) -> BatchLMOutcome:
    """:func:`stages.align.levenberg_marquardt` run on every problem of ``obj`` at once: each
    problem has its own ``λ``, ``ν`` and stopping test (the same rules, Nielsen's gain-ratio update),
    and drops out of the evaluations once it has stopped."""
    x = np.array(x0, dtype=np.float64).reshape(-1, 3)
    B = x.shape[0]
    D = 1.0 / np.asarray(scale, dtype=np.float64) ** 2
    F, derivatives = obj.normal(x)
    H, g = derivatives()
    lam = 1e-3 * np.maximum(np.max(np.diagonal(H, axis1=1, axis2=2) / D, axis=1), 1e-12)
    nu = np.full(B, 2.0)
    active = F > cost_floor
    it = np.zeros(B, dtype=np.intp)
    stopped = np.zeros(B, dtype=bool)   # by a test other than the cost floor
    floor = ~active                     # at the cost floor (the sequential LM spends an iteration seeing it)
    eye = np.diag(D)
    while active.any():
        it[active] += 1
        ia = np.flatnonzero(active)
        A = H[ia] + lam[ia, None, None] * eye
        try:
            delta_a = np.linalg.solve(A, -g[ia][:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            delta_a = np.zeros((ia.size, 3))
            for k, row in enumerate(ia):
                try:
                    delta_a[k] = np.linalg.solve(A[k], -g[row])
                except np.linalg.LinAlgError:
                    delta_a[k] = np.nan
        bad = ~np.all(np.isfinite(delta_a), axis=1)
        if bad.any():
            lam[ia[bad]] *= nu[ia[bad]]
            nu[ia[bad]] *= 2.0
            delta_a[bad] = 0.0
        small = (np.sqrt(np.sum(delta_a * delta_a * D, axis=1)) < xtol) & ~bad
        active[ia[small]] = False
        stopped[ia[small]] = True
        delta = np.zeros_like(x)
        delta[ia] = delta_a
        trial = active.copy()
        trial[ia[bad]] = False
        if trial.any():
            F1, derivatives = obj.normal(x + delta, trial)
            it_t = np.flatnonzero(trial)
            d = delta[it_t]
            predicted = -np.sum(g[it_t] * d, axis=1) + lam[it_t] * np.sum(D * d * d, axis=1)
            rho = np.where(predicted > 0, (F[it_t] - F1[it_t]) / np.where(predicted > 0, predicted, 1.0), -1.0)
            acc = rho > 0
            ok, no = it_t[acc], it_t[~acc]
            gain = F[ok] - F1[ok]
            x[ok] += delta[ok]
            if ok.size:                  # the derivatives of the accepted steps only
                keep = np.zeros(B, dtype=bool)
                keep[ok] = True
                H1, g1 = derivatives(keep)
                F[ok], H[ok], g[ok] = F1[ok], H1[ok], g1[ok]
            lam[ok] *= np.maximum(1.0 / 3.0, 1.0 - (2.0 * rho[acc] - 1.0) ** 3)
            nu[ok] = 2.0
            done = ok[gain <= ftol * (F[ok] + gain)]
            at_floor = ok[(F[ok] <= cost_floor) & (gain > ftol * (F[ok] + gain))]
            active[done] = active[at_floor] = False
            stopped[done] = True
            floor[at_floor] = True
            lam[no] *= nu[no]
            nu[no] *= 2.0
            overflow = no[lam[no] > 1e16]
            active[overflow] = False
            stopped[overflow] = True
        active &= it < max_iterations
    # the sequential LM spends one more iteration noticing the floor, if it has one left
    floor_seen = floor & (it < max_iterations)
    return BatchLMOutcome(x, F, it + floor_seen, stopped | floor_seen)


def batch_shape_distances(models: Sequence[ShapeModel], pairs: Sequence[tuple[int, int]],
                          params: RecognizeParams | None = None, chunk_pairs: int = 60_000) -> FloatArray:
    """``f_C(models[i], models[j])`` (eq. 5.5), m², for every ``(i, j)`` of ``pairs``, each exactly as
    :func:`model_alignment` finds it (its starts and its LM), solved in batches of problems holding
    at most ``chunk_pairs`` scan pairs."""
    p = params or RecognizeParams()
    ap = p.align
    packs = [pack(M.scans, ap.skip_occluded_bounds, ap.bound_margin) for M in models]
    poses = [M.poses[pk.index] for M, pk in zip(models, packs)]
    cents = [hull(M).centroid for M in models]
    bvs = [boundary_violation(M, ap) for M in models]
    out = np.zeros(len(pairs))
    S = p.start_angles
    scale = np.array([p.fc_sigma_xy, p.fc_sigma_xy, p.fc_sigma_theta])
    # problems in order of their widest scan, so a batch pads its scans to a similar width
    width = [int(pk.valid.sum(axis=1).max(initial=0)) for pk in packs]
    todo = sorted((k for k, (i, j) in enumerate(pairs) if packs[i].m > 0 and packs[j].m > 0),
                  key=lambda k: max(width[pairs[k][0]], width[pairs[k][1]]))
    for k, (i, j) in enumerate(pairs):
        out[k] = bvs[i] + bvs[j]
    per = [2 * packs[pairs[k][0]].m * packs[pairs[k][1]].m for k in todo]
    start = 0
    while start < len(todo):
        stop, tot = start, 0
        while stop < len(todo) and (stop == start or tot + per[stop] * S <= chunk_pairs):
            tot += per[stop] * S
            stop += 1
        ks = todo[start:stop]
        start = stop
        probs = [pairs[k] for k in ks]
        # the starts: N's hull centre on M's, N turned by every start angle (as model_alignment)
        sp = [pr for pr in probs for _ in range(S)]
        cen = np.array([cents[j] for _, j in sp]).reshape(-1, 2)
        x0 = np.array([[*(cents[i] - cents[j]), 2 * math.pi * s / S] for i, j in probs for s in range(S)])
        obj = _BatchCross(packs, poses, sp, cen, ap.interior_rule, ap.interior_min_angle)
        costs = obj.cost(x0).reshape(len(probs), S)
        best = np.min(costs, axis=1)
        order = np.argsort(costs, axis=1, kind="stable")[:, :p.refine]
        rsel = (np.arange(len(probs))[:, None] * S + order).ravel()
        robj = _BatchCross(packs, poses, [sp[r] for r in rsel], cen[rsel], ap.interior_rule, ap.interior_min_angle)
        Fr = batch_levenberg_marquardt(robj, x0[rsel], scale, p.max_iterations, p.fc_ftol).cost
        best = np.minimum(best, Fr.reshape(len(probs), -1).min(axis=1))
        for k, v in zip(ks, best):
            out[k] += v
    return out


# --- localisation ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Localisation:
    """The outcome of :func:`localise`: ``pose`` (3,) the scan's laser pose in the model's frame;
    ``bv``: ``BV(M ∪ {(S, pose)})`` (m²), of which ``cross`` between the scan and the model;
    ``max_exterior`` (m) between them; ``converged`` and ``iterations`` of LM."""

    pose: FloatArray
    bv: float
    cross: float
    max_exterior: float
    converged: bool
    iterations: int


_NO_BOUND = "localise: the scan lacks a usable bound (object at the edge of the field of view, or occluded)"


def localisable(scan: Scan, params: RecognizeParams | None = None, open_edge: bool = False) -> bool:
    """Whether :func:`localise` takes ``scan``: both bounds usable, or with ``open_edge`` one side open."""
    ap = (params or RecognizeParams()).align
    return not scan.unusable(ap.skip_occluded_bounds, ap.bound_margin) or \
        (open_edge and scan.one_side_open(ap.skip_occluded_bounds, ap.bound_margin))


def localise(model: ShapeModel, scan: Scan, pose_estimate: Any, params: RecognizeParams | None = None,
             open_edge: bool = False, bv_model: float | None = None) -> Localisation:
    """Localise one scan against a shape model: minimise ``f_C(M, {(S, p)})`` over the scan's pose
    ``p`` (position and heading), from ``pose_estimate`` (3,) in the model's frame (§5.4, §5.5.3).

    The variables are the pose itself (a motion about the laser's position), damped in units of
    ``localise_sigma_xy`` and ``localise_sigma_theta``. BV's minimum is flat along a turn of the laser
    about the object (the scan's points slide along the surface within the 1° gaps between rays), so
    the laser pose can be off by centimetres while the object's pose in the robot's frame
    (:func:`object_pose`) is good to millimetres. Raises :class:`InputError` if the scan lacks a
    bound or the model has no usable scan.

    ``open_edge`` (ours, beyond the thesis, which ignores such scans): a scan whose object runs on past
    one edge of the fan is localised too, by the error vectors that do not need that side's bound or
    silhouette (:func:`stages.align.pack`); it still needs the other bound. ``bv_model``: ``BV(model)``
    if the caller has it (it does not depend on the scan), else computed here.
    """
    p = params or RecognizeParams()
    est = np.asarray(pose_estimate, dtype=np.float64).reshape(3)
    ap = p.align
    if not localisable(scan, p, open_edge):
        raise InputError(_NO_BOUND)
    N = ShapeModel((scan,), est.reshape(1, 3))
    centre = est[:2].copy()
    obj = _CrossObjective(model, N, centre, ap, open_edge=open_edge)
    if obj.empty:
        raise InputError("localise: the model has no usable scan")
    scale = np.array([p.localise_sigma_xy, p.localise_sigma_xy, p.localise_sigma_theta])
    out = levenberg_marquardt(obj.normal, np.zeros(3), scale, p.max_iterations)
    pose = apply_rigid_motion(est, out.x, centre)[0]
    E = obj.errors(out.x)
    bv_m = boundary_violation(model, p.align) if bv_model is None else bv_model
    return Localisation(pose, bv_m + out.cost, out.cost, float(np.max(np.linalg.norm(E[:, :2], axis=-1))),
                        out.converged, out.iterations)


def localise_many(model: ShapeModel, scans: Sequence[Scan], pose_estimates: Any,
                  params: RecognizeParams | None = None, open_edge: bool | Sequence[bool] = False,
                  bv_model: float | None = None) -> list[Localisation]:
    """:func:`localise` for many scans (or many starts of one scan) against one model at once: the
    problems' LMs run side by side (:func:`batch_levenberg_marquardt`, the same rules per problem),
    so one evaluation of the error vectors serves them all. ``pose_estimates`` (n, 3); ``open_edge``
    one flag, or one per scan. Raises :class:`InputError` as :func:`localise` does, for the first
    scan it would refuse."""
    p = params or RecognizeParams()
    ap = p.align
    n = len(scans)
    est = np.asarray(pose_estimates, dtype=np.float64).reshape(n, 3)
    opens = [bool(open_edge)] * n if isinstance(open_edge, (bool, np.bool_)) else [bool(o) for o in open_edge]
    if len(opens) != n:
        raise ParameterError(f"localise_many: {len(opens)} open_edge flags for {n} scans")
    for scan, o in zip(scans, opens):
        if not localisable(scan, p, o):
            raise InputError(_NO_BOUND)
    pm = pack(model.scans, ap.skip_occluded_bounds, ap.bound_margin)
    if pm.m == 0:
        raise InputError("localise: the model has no usable scan")
    if n == 0:
        return []
    packs = [pm] + [pack([scan], ap.skip_occluded_bounds, ap.bound_margin, open_edge=(0,) if o else ())
                    for scan, o in zip(scans, opens)]
    poses = [model.poses[pm.index]] + [e.reshape(1, 3) for e in est]
    obj = _BatchCross(packs, poses, [(0, q + 1) for q in range(n)], est[:, :2], ap.interior_rule,
                      ap.interior_min_angle)
    scale = np.array([p.localise_sigma_xy, p.localise_sigma_xy, p.localise_sigma_theta])
    out = batch_levenberg_marquardt(obj, np.zeros((n, 3)), scale, p.max_iterations)
    mx = obj.max_exterior(out.x)
    bv_m = boundary_violation(model, ap) if bv_model is None else bv_model
    return [Localisation(apply_rigid_motion(est[q], out.x[q], est[q, :2])[0], bv_m + float(out.cost[q]),
                         float(out.cost[q]), float(mx[q]), bool(out.converged[q]), int(out.iterations[q]))
            for q in range(n)]


def heading_starts(centre: Any, ref: Any, n: int) -> list[FloatArray]:
    """``n`` start frames for localising an object first seen near ``centre`` (2,) in the map: the
    model frame's map poses (x, y, θ) at headings 2πk/n that put the model-frame point ``ref`` on
    ``centre``."""
    out = []
    for h in np.linspace(0.0, 2 * math.pi, n, endpoint=False):
        c, s = math.cos(h), math.sin(h)
        out.append(np.array([centre[0] - (c * ref[0] - s * ref[1]), centre[1] - (s * ref[0] + c * ref[1]), h]))
    return out


def object_pose(laser_pose_map: Any, laser_pose_model: Any, reference: Any = (0.0, 0.0, 0.0)) -> FloatArray:
    """``(location(τ), heading(τ))`` as (x, y, θ) in the map: the pose of ``reference`` (a pose in the
    model's frame, e.g. its hull centroid with heading 0) when the laser stands at ``laser_pose_map``
    in the map and, as :func:`localise` found, at ``laser_pose_model`` in the model's frame. With
    ``laser_pose_map = (0, 0, 0)`` it is the object's pose in the robot's (laser's) frame, the pose
    whose error §5.5.3 measures."""
    map_from_model = compose_pose(laser_pose_map, invert_pose(laser_pose_model))
    return compose_pose(map_from_model, reference)


class SurfaceFit:
    """A shape model's surface for a range fit: its points (every scan's endpoints at its pose, model
    frame) averaged over ``radius`` (m), each with the unit normal of its neighbourhood (the
    eigenvector of the least spread); points with fewer than three neighbours are left out. BV's
    minimum is flat along a turn of the laser about the object (:func:`localise`); the ranges do fix
    it, point to plane (ours, beyond the thesis)."""

    def __init__(self, model: ShapeModel, radius: float) -> None:
        from scipy.spatial import cKDTree

        M = model.endpoints()
        tree = cKDTree(M)
        C, N = [], []
        for nb in tree.query_ball_point(M, radius):
            if len(nb) < 3:
                continue
            P = M[nb]
            c = P.mean(axis=0)
            _, vec = np.linalg.eigh(np.cov((P - c).T))
            C.append(c)
            N.append(vec[:, 0])
        self.ok = len(C) > 0
        self.centres = np.asarray(C).reshape(-1, 2)
        self.normals = np.asarray(N).reshape(-1, 2)
        self.tree = cKDTree(self.centres) if self.ok else None

    def residuals(self, q: FloatArray) -> FloatArray:
        """(k,) signed distance of each point (model frame) to the nearest smoothed surface point's plane."""
        _, j = self.tree.query(q)
        return np.sum((q - self.centres[j]) * self.normals[j], axis=1)

    def fit(self, scan: Scan, laser_pose: FloatArray) -> FloatArray:
        """The laser pose (model frame) that puts the scan's points on the surface (:meth:`fit_many`,
        by ``least_squares`` itself: its own loop costs less for one scan, 7.5 ms against 12 ms)."""
        return self.fit_many([scan], [laser_pose], alone=True)[0]

    def fit_many(self, scans: Sequence[Scan], laser_poses: Sequence[Any], alone: bool = False) -> list[FloatArray]:
        """Each scan's laser pose (model frame) that puts its points on the surface, from
        ``laser_poses``: robust least squares over a rigid motion of the points about their centroid,
        the residuals point to plane (the nearest smoothed surface point's, found anew at each step),
        the soft-L1 loss with scale 1 cm and the motion scaled by (1 cm, 1 cm, 0.05 rad). It is what
        ``scipy.optimize.least_squares(method="trf", loss="soft_l1", f_scale=0.01, x_scale=...)``
        finds for each scan alone (with ``alone``, a single scan by that call): :func:`_batch_trf`, a port
        of its loop run on all of them side by side (the two agree to 1e-15 m)."""
        if not scans:
            return []
        pts = [s.endpoints(lp) for s, lp in zip(scans, laser_poses)]
        # in a batch every scan is padded to the widest reading's beam count, not to the batch's widest
        # scan: a scan's sums then do not depend on the scans it is batched with (nor, then, do the
        # percepts on how the trials are shared among processes)
        B = len(pts)
        by_scipy = alone and B == 1
        K = len(pts[0]) if by_scipy else max(int(s.ranges.size) for s in scans)
        q0, valid = np.zeros((B, K, 2)), np.zeros((B, K), dtype=bool)
        for k, q in enumerate(pts):
            q0[k, :len(q)], valid[k, :len(q)] = q, True
        cen = np.array([q.mean(axis=0) for q in pts]).reshape(B, 2)

        def residuals(x: FloatArray, rows: IntArray) -> tuple[FloatArray, FloatArray]:
            # (r, K) signed distances to the nearest surface point's plane (0 on padding) and their
            # Jacobian (r, K, 3), the nearest point held: d r / d(dx, dy, dθ) = (n, n · perp(q − c − t))
            co, si = np.cos(x[:, 2])[:, None], np.sin(x[:, 2])[:, None]
            d = q0[rows] - cen[rows, None]
            q = np.stack([co * d[..., 0] - si * d[..., 1], si * d[..., 0] + co * d[..., 1]], axis=-1) \
                + cen[rows, None] + x[:, None, :2]
            v = valid[rows]
            j = np.zeros(v.shape, dtype=np.intp)
            j[v] = self.tree.query(q[v])[1]
            n = self.normals[j]
            f = np.sum((q - self.centres[j]) * n, axis=-1) * v
            rel = q - cen[rows, None] - x[:, None, :2]
            J = np.stack([n[..., 0], n[..., 1], n[..., 1] * rel[..., 0] - n[..., 0] * rel[..., 1]], axis=-1)
            return f, J * v[..., None]

        x_scale = np.array([0.01, 0.01, 0.05])
        x = _scipy_trf(residuals, x_scale, 0.01) if by_scipy else _batch_trf(residuals, valid, x_scale, 0.01)
        return [apply_rigid_motion(lp, x[k], cen[k])[0] for k, lp in enumerate(laser_poses)]

    def rms(self, scan: Scan, laser_pose: FloatArray) -> float:
        return float(np.sqrt(np.mean(self.residuals(scan.endpoints(laser_pose)) ** 2)))


_EPS = float(np.finfo(float).eps)


def _scipy_trf(residuals: Any, x_scale: FloatArray, f_scale: float) -> FloatArray:
    """:func:`_batch_trf` for one problem by ``scipy.optimize.least_squares`` itself (1, 3)."""
    from scipy.optimize import least_squares

    last: dict[bytes, tuple[FloatArray, FloatArray]] = {}    # the Jacobian is asked for where f was just had

    def at(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        key = x.tobytes()
        if key not in last:
            f, J = residuals(x.reshape(1, 3), np.zeros(1, dtype=np.intp))
            last.clear()
            last[key] = (f[0], J[0])
        return last[key]

    r = least_squares(lambda x: at(x)[0], np.zeros(3), jac=lambda x: at(x)[1], x_scale=x_scale, loss="soft_l1",
                      f_scale=f_scale)
    return r.x.reshape(1, 3)


def _batch_trf(residuals: Any, valid: BoolArray, x_scale: FloatArray, f_scale: float, ftol: float = 1e-8,
               xtol: float = 1e-8, gtol: float = 1e-8) -> FloatArray:
    """Robust nonlinear least squares for B problems of 3 variables at once, each as
    ``scipy.optimize.least_squares(fun, zeros(3), jac, method="trf", loss="soft_l1", f_scale=f_scale,
    x_scale=x_scale, ftol=ftol, xtol=xtol, gtol=gtol)`` solves it alone: the same steps of its loop
    for unbounded problems (``scipy/optimize/_lsq/trf.py``, ``trf_no_bounds``; the trust-region step
    from one SVD of the scaled Jacobian by Moré's iteration, ``common.solve_lsq_trust_region``; the
    robust loss by rescaling residuals and Jacobian, ``scale_for_robust_loss_function``), each
    problem with its own radius, λ, evaluation count (at most 300) and stopping tests. Ported for
    speed: a batch of localisations makes hundreds of small fits, and the loop's Python overhead
    dominated them.

    ``residuals(x (r, 3), rows (r,)) -> (f (r, K), J (r, K, 3))`` for the problems ``rows``, zero where
    ``valid`` (B, K) is False. Returns the minimisers (B, 3)."""
    B = valid.shape[0]
    m = valid.sum(axis=1)
    d, c2, max_nfev = np.asarray(x_scale, dtype=np.float64), f_scale ** 2, 300

    def robust(f: FloatArray, J: FloatArray, v: BoolArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        # soft_l1 ρ(z) = 2(√(1+z) − 1), z = (f/f_scale)²: the cost ½ f_scale² Σρ, and the residuals and
        # Jacobian rescaled so that the Gauss–Newton model of the cost holds
        t = 1.0 + (f / f_scale) ** 2
        rho1, rho2 = t ** -0.5, -0.5 * t ** -1.5 / c2
        cost = 0.5 * np.sum(2.0 * (t ** 0.5 - 1.0) * c2 * v, axis=-1)
        scale = rho1 + 2.0 * rho2 * f ** 2
        scale = np.where(scale < _EPS, _EPS, scale) ** 0.5
        return cost, J * scale[..., None], f * (rho1 / scale) * v

    def cost_only(f: FloatArray, v: BoolArray) -> FloatArray:
        return 0.5 * c2 * np.sum(2.0 * ((1.0 + (f / f_scale) ** 2) ** 0.5 - 1.0) * v, axis=-1)

    x = np.zeros((B, 3))
    cost, J, f = robust(*residuals(x, np.arange(B)), valid)
    g = np.einsum("bki,bk->bi", J, f)
    Delta, alpha = np.ones(B), np.zeros(B)      # Δ = ‖x0 / x_scale‖, or 1 if that is 0
    nfev = np.ones(B, dtype=np.intp)
    done = np.zeros(B, dtype=bool)
    top = np.ones(B, dtype=bool)                 # at the top of the outer loop: the tests, then an SVD
    S, V, uf = np.zeros((B, 3)), np.zeros((B, 3, 3)), np.zeros((B, 3))
    while True:
        new = np.flatnonzero(top & ~done)
        top[:] = False
        if new.size:
            stop = (np.max(np.abs(g[new]), axis=1) < gtol) | (nfev[new] == max_nfev)
            done[new[stop]] = True
            new = new[~stop]
        if new.size:
            U_, S[new], VT = np.linalg.svd(J[new] * d, full_matrices=False)
            V[new] = np.transpose(VT, (0, 2, 1))
            uf[new] = np.einsum("bki,bk->bi", U_, f[new])
        act = np.flatnonzero(~done)
        if act.size == 0:
            break
        step, alpha[act] = _trust_region_steps(uf[act], S[act], V[act], Delta[act], alpha[act], m[act])
        Js = np.einsum("bki,bi->bk", J[act] * d, step)
        predicted = -(0.5 * np.sum(Js * Js, axis=1) + np.sum(step * (d * g[act]), axis=1))
        x_new = x[act] + d * step
        f_new, J_new = residuals(x_new, act)
        nfev[act] += 1
        step_h_norm = np.linalg.norm(step, axis=1)
        cost_new = cost_only(f_new, valid[act])
        reduction = cost[act] - cost_new
        # the radius (common.update_tr_radius) and the termination tests (common.check_termination)
        De = Delta[act]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(predicted > 0, reduction / predicted,
                             np.where((predicted == 0) & (reduction == 0), 1.0, 0.0))
        De_new = np.where(ratio < 0.25, 0.25 * step_h_norm,
                          np.where((ratio > 0.75) & (step_h_norm > 0.95 * De), 2.0 * De, De))
        stopped = ((reduction < ftol * cost[act]) & (ratio > 0.25)) | \
            (np.linalg.norm(d * step, axis=1) < xtol * (xtol + np.linalg.norm(x[act], axis=1)))
        go = ~stopped
        alpha[act[go]] *= De[go] / De_new[go]
        Delta[act[go]] = De_new[go]
        better = reduction > 0
        ok = act[better]
        if ok.size:                                  # the step is taken (also on the last one)
            x[ok] = x_new[better]
            cost[ok], J[ok], f[ok] = cost_new[better], *robust(f_new[better], J_new[better], valid[ok])[1:]
            g[ok] = np.einsum("bki,bk->bi", J[ok], f[ok])
            top[ok] = True
        done[act[stopped]] = True
        worse = act[~better & go]
        top[worse[nfev[worse] >= max_nfev]] = True   # out of evaluations: the outer loop's test stops it
    return x


def _trust_region_steps(uf: FloatArray, s: FloatArray, V: FloatArray, Delta: FloatArray, alpha: FloatArray,
                        m: IntArray, rtol: float = 0.01, max_iter: int = 10) -> tuple[FloatArray, FloatArray]:
    """``scipy.optimize._lsq.common.solve_lsq_trust_region`` for B problems of 3 variables: the step
    (B, 3) minimising ``‖J p + f‖`` within ``‖p‖ ≤ Δ`` from ``J = U diag(s) Vᵀ`` and ``uf = Uᵀf``, and
    its λ (Moré 1977: Newton's iteration on ``‖p(λ)‖ − Δ``; the Gauss–Newton step if it fits)."""
    n = s.shape[1]
    suf = s * uf
    full = (m >= n) & (s[:, -1] > _EPS * m * s[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        p = -np.einsum("bij,bj->bi", V, uf / s)
    step, lam = np.zeros_like(uf), alpha.copy()
    gn = full & (np.linalg.norm(p, axis=1) <= Delta)
    step[gn], lam[gn] = p[gn], 0.0
    rest = np.flatnonzero(~gn)
    if rest.size == 0:
        return step, lam
    s, suf, De, V, full = s[rest], suf[rest], Delta[rest], V[rest], full[rest]

    def phi(a: FloatArray, rows: IntArray) -> tuple[FloatArray, FloatArray]:
        den = s[rows] ** 2 + a[:, None]
        p_norm = np.linalg.norm(suf[rows] / den, axis=1)
        return p_norm - De[rows], -np.sum(suf[rows] ** 2 / den ** 3, axis=1) / p_norm

    upper = np.linalg.norm(suf, axis=1) / De
    lower = np.zeros(rest.size)
    fr = np.flatnonzero(full)
    if fr.size:
        ph, dph = phi(np.zeros(fr.size), fr)
        lower[fr] = -ph / dph
    a = alpha[rest].copy()
    fresh = ~full & (a == 0)
    a[fresh] = np.maximum(0.001 * upper[fresh], (lower[fresh] * upper[fresh]) ** 0.5)
    going = np.arange(rest.size)
    for _ in range(max_iter):
        if going.size == 0:
            break
        ag = a[going]
        out = (ag < lower[going]) | (ag > upper[going])
        ag = np.where(out, np.maximum(0.001 * upper[going], (lower[going] * upper[going]) ** 0.5), ag)
        ph, dph = phi(ag, going)
        upper[going] = np.where(ph < 0, ag, upper[going])
        ratio = ph / dph
        lower[going] = np.maximum(lower[going], ag - ratio)
        a[going] = ag - (ph + De[going]) * ratio / De[going]
        going = going[np.abs(ph) >= rtol * De[going]]
    p = -np.einsum("bij,bj->bi", V, suf / (s ** 2 + a[:, None]))
    step[rest] = p * (De / np.linalg.norm(p, axis=1))[:, None]
    lam[rest] = a
    return step, lam


class LastFixLocaliser:
    """Localises an object's scans, one after another, against its shape model (ours: the thesis
    localises each scan on its own, §5.5.3). Each scan is localised from the last fix's model frame
    moved by the change of the caller's location guess since that fix; if there is no fix yet, or
    that start is refused, from ``starts`` headings about the guess (:func:`heading_starts`).

    ``open_edge``: the last fix's start may localise a scan cut by the view's edge (:func:`localise`);
    the heading starts never do, a cut scan being too ambiguous to localise from nothing.
    ``surface``: with a :class:`SurfaceFit`, every start's fix within ``bv_tolerance`` of the least BV
    is refined by the range fit and localised again, and among the refined fixes within
    ``bv_tolerance`` of the least BV the closest to the surface wins; without, the least BV (the first
    of equal BVs). A fix is accepted if its largest exterior error is at most ``max_exterior`` (m) and
    the object's reference point lies within ``max_shift`` (m) of the guess."""

    def __init__(self, model: ShapeModel, ref: Any, *, starts: int, max_exterior: float, max_shift: float,
                 open_edge: bool = True, surface: SurfaceFit | None = None, bv_tolerance: float = 0.0,
                 params: RecognizeParams | None = None) -> None:
        self.model, self.ref = model, np.asarray(ref, dtype=np.float64)
        self.starts, self.max_exterior, self.max_shift = starts, max_exterior, max_shift
        self.open_edge, self.bv_tolerance, self.params = open_edge, bv_tolerance, params
        self.surface = surface if surface is not None and surface.ok else None
        self.frame: FloatArray | None = None    # map pose of the model frame at the last fix
        self.guess_at_fix: FloatArray | None = None
        ap = (params or RecognizeParams()).align
        self.bv_model = boundary_violation(model, ap)
        self.model_usable = pack(model.scans, ap.skip_occluded_bounds, ap.bound_margin).m > 0

    def reset(self) -> None:
        """Forget the last fix (a new trial: the object may have been moved)."""
        self.frame = self.guess_at_fix = None

    def fork(self) -> LastFixLocaliser:
        """A localiser with this one's model, surface fit and settings, and no fix yet."""
        other = copy.copy(self)
        other.reset()
        return other

    def _best(self, scan: Scan, laser: FloatArray, frames: list[FloatArray], open_edge: bool) -> _Plan:
        fixes = yield _Localise(scan, [compose_pose(invert_pose(fr), laser) for fr in frames], open_edge)
        if not fixes:
            return None
        if self.surface is None:
            best = min(fixes, key=lambda L: L.bv)
        else:
            tol = self.bv_tolerance
            least = min(L.bv for L in fixes)
            near = [L for L in fixes if L.bv <= least + tol]
            starts = yield _Fit(scan, [L.pose for L in near])
            refined = yield _Localise(scan, starts, open_edge)
            cands = [(L2, self.surface.rms(scan, L2.pose)) for L2 in refined]
            least = min(L.bv for L, _ in cands)
            best = min((c for c in cands if c[0].bv <= least + tol), key=lambda c: c[1])[0]
        return best, compose_pose(laser, invert_pose(best.pose))

    def _plan(self, scan: Scan | None, laser: Any, guess: Any) -> _Plan:
        """:meth:`locate` as a plan: it yields the localisations it needs (:class:`_Localise`), is sent
        their :class:`Localisation` s, and returns the outcome."""
        if scan is None or not self.model_usable:
            return None
        laser = np.asarray(laser, dtype=np.float64)
        guess = np.asarray(guess, dtype=np.float64)
        tries = []
        if self.frame is not None and self.guess_at_fix is not None:
            fr = self.frame.copy()
            fr[:2] += guess - self.guess_at_fix
            tries.append(([fr], self.open_edge))
        tries.append((heading_starts(guess, self.ref, self.starts), False))
        for frames, open_edge in tries:
            if not localisable(scan, self.params, open_edge):
                return None       # the scan lacks a usable bound (edge of the view, or occluded)
            got = yield from self._best(scan, laser, frames, open_edge)
            if got is None:
                continue
            L, frame = got
            pose = compose_pose(frame, self.ref)
            if L.max_exterior <= self.max_exterior and float(np.hypot(*(pose[:2] - guess))) <= self.max_shift:
                self.frame, self.guess_at_fix = frame, guess.copy()
                return L, pose
        return None

    def locate_ranges(self, ranges: Any, support: Any, angles: Any, laser: Any, guess: Any
                      ) -> tuple[Localisation, FloatArray] | None:
        """:meth:`locate` for a laser reading: ``ranges`` (non-finite: no return), the object's beams
        ``support`` and the beams' ``angles``; None too if they make no scan (e.g. no object beam)."""
        return self.locate(scan_of_reading(ranges, support, angles), laser, guess)

    def locate(self, scan: Scan | None, laser: Any, guess: Any) -> tuple[Localisation, FloatArray] | None:
        """The accepted fix of ``scan`` and the object's pose (x, y, θ) in the map (the pose of
        ``ref``), or None: no start accepted, or the scan lacks a usable bound. ``laser``: the laser's
        map pose; ``guess``: the object's location (2,) in the map by other means (e.g. a centroid).
        The starts of one try are localised together (:func:`localise_many`), a single start on its
        own (:func:`localise`, which has less to keep track of; the two agree to about 1e-9 m), and
        likewise the range fits."""
        return _run_plans(self, [[self]], [[(scan, laser, guess)]], single=True)[0][0]

    def locate_sequences(self, sequences: Sequence[Sequence[tuple[Scan | None, Any, Any]]]
                         ) -> list[list[tuple[Localisation, FloatArray] | None]]:
        """Each sequence of ``(scan, laser, guess)`` located in order (:meth:`locate`) by its own
        :meth:`fork`, from no fix: what each sequence alone would get after :meth:`reset`. The sequences
        go side by side, every round's localisations of all of them in one :func:`localise_many` and
        their range fits in one :meth:`SurfaceFit.fit_many`."""
        forks = [self.fork() for _ in sequences]
        return _run_plans(self, [[f] * len(seq) for f, seq in zip(forks, sequences)], sequences)


@dataclass(frozen=True)
class _Localise:
    """A plan's request: ``scan`` localised from each of ``estimates`` (laser poses, model frame)."""

    scan: Scan
    estimates: list[FloatArray]
    open_edge: bool


@dataclass(frozen=True)
class _Fit:
    """A plan's request: the range fit (:meth:`SurfaceFit.fit_many`) of ``scan`` from each of ``laser_poses``."""

    scan: Scan
    laser_poses: list[FloatArray]


_Plan = Generator["_Localise | _Fit", Any, "tuple[Localisation, FloatArray] | None"]


def _run_plans(lf: LastFixLocaliser, who: Sequence[Sequence[LastFixLocaliser]],
               items: Sequence[Sequence[tuple[Scan | None, Any, Any]]], single: bool = False
               ) -> list[list[tuple[Localisation, FloatArray] | None]]:
    """Every sequence's items located in order, item ``k`` of sequence ``i`` by ``who[i][k]``'s plan;
    the sequences side by side, each round's requests of all of them served at once: the range fits
    in one :meth:`SurfaceFit.fit_many`, the localisations in one :func:`localise_many` (with
    ``single``, a round of one start by :func:`localise` and one fit by ``least_squares`` itself, which
    cost less alone; a batch's results do not depend on what else is in it, these may differ by 1e-9 m)."""
    out: list[list[tuple[Localisation, FloatArray] | None]] = [[None] * len(seq) for seq in items]
    pos = [0] * len(items)
    plans: dict[int, _Plan] = {}
    pending: dict[int, _Localise | _Fit] = {}    # each sequence's plan's open request

    def advance(i: int, reply: list[Localisation] | None) -> None:
        # send the reply to sequence i's plan; when a plan ends, record it and start the next item's
        while True:
            try:
                pending[i] = plans[i].send(reply)   # type: ignore[arg-type]
                return
            except StopIteration as stop:
                out[i][pos[i]] = stop.value
                pos[i] += 1
                pending.pop(i, None)
                if pos[i] == len(items[i]):
                    return
                plans[i], reply = who[i][pos[i]]._plan(*items[i][pos[i]]), None

    for i, seq in enumerate(items):
        if len(seq):
            plans[i] = who[i][0]._plan(*seq[0])
            advance(i, None)
    while pending:
        replies: dict[int, list[Any]] = {}
        fits = [(i, r) for i, r in pending.items() if isinstance(r, _Fit)]
        if fits:
            assert lf.surface is not None
            poses = lf.surface.fit_many([r.scan for _, r in fits for _ in r.laser_poses],
                                        [lp for _, r in fits for lp in r.laser_poses],
                                        alone=single and len(fits) == 1 and len(fits[0][1].laser_poses) == 1)
            replies.update(_share(poses, [(i, len(r.laser_poses)) for i, r in fits]))
        locs = [(i, r) for i, r in pending.items() if isinstance(r, _Localise)]
        if single and len(locs) == 1 and len(locs[0][1].estimates) == 1:
            i, r = locs[0]
            replies[i] = [localise(lf.model, r.scan, r.estimates[0], lf.params, open_edge=r.open_edge,
                                   bv_model=lf.bv_model)]
        elif locs:
            fixes = localise_many(lf.model, [r.scan for _, r in locs for _ in r.estimates],
                                  [e for _, r in locs for e in r.estimates], lf.params,
                                  [r.open_edge for _, r in locs for _ in r.estimates], lf.bv_model)
            replies.update(_share(fixes, [(i, len(r.estimates)) for i, r in locs]))
        for i, reply in replies.items():
            advance(i, reply)
    return out


def _share(results: list[Any], sizes: list[tuple[int, int]]) -> dict[int, list[Any]]:
    """``results`` cut into consecutive runs, one per ``(key, size)``."""
    out, start = {}, 0
    for key, n in sizes:
        out[key] = results[start:start + n]
        start += n
    return out


def scan_of_reading(ranges: Any, support: Any, angles: Any) -> Scan | None:
    """The :class:`Scan` of a laser reading (±inf: no return; NaN, a bad reading ingested as no
    reading, kept: it tells nothing, where +inf would say the beam met nothing) with the object's beams
    ``support``, or None if they make no scan (e.g. no object beam)."""
    r = np.asarray(ranges, dtype=np.float64)
    try:
        return Scan(np.where(np.isinf(r), np.inf, r), support, angles)
    except InputError:
        return None


# --- recognition from a distance matrix -------------------------------------------------------------------

def _distances(d: Any, name: str, square: bool = False) -> FloatArray:
    D = np.asarray(d, dtype=np.float64)
    if D.ndim != 2 or (square and D.shape[0] != D.shape[1]):
        raise InputError(f"{name}: need a {'square ' if square else ''}2-D distance matrix, got shape {D.shape}")
    if not np.all(np.isfinite(D)) or np.any(D < 0):
        raise InputError(f"{name}: distances must be finite and non-negative")
    return D


def nearest_neighbour(dist: Any, train_labels: Sequence[Hashable]) -> list[Hashable]:
    """The label of the nearest training model for each test model; ``dist`` (n_test, n_train)."""
    D = _distances(dist, "nearest_neighbour")
    if D.shape[1] != len(train_labels) or D.shape[1] == 0:
        raise InputError(f"nearest_neighbour: {D.shape[1]} training columns but {len(train_labels)} labels")
    return [train_labels[int(j)] for j in np.argmin(D, axis=1)]


@dataclass(frozen=True)
class SymbolicClasses:
    """Classes formed online (§5.6): ``prototypes`` (c,) the founding models' indices, ``assignment``
    (n,) each model's class (an index into ``prototypes``)."""

    prototypes: IntArray
    assignment: IntArray

    def __len__(self) -> int:
        return int(self.prototypes.size)


def form_classes(dist: Any, delta: float) -> SymbolicClasses:
    """Symbolic shape classes ``σ_{f,M} = {N | d(N, M) < δ}`` (§3.4, §5.6), formed in observation order:
    each model joins the class of its nearest prototype if that is closer than ``delta``, and otherwise
    founds a new class with itself as prototype. ``dist`` (n, n)."""
    D = _distances(dist, "form_classes", square=True)
    if delta < 0:
        raise ParameterError(f"form_classes: δ = {delta} must be non-negative")
    protos: list[int] = []
    assign = np.empty(D.shape[0], dtype=np.intp)
    for i in range(D.shape[0]):
        if protos:
            d = D[i, protos]
            k = int(np.argmin(d))
            if d[k] < delta:
                assign[i] = k
                continue
        protos.append(i)
        assign[i] = len(protos) - 1
    return SymbolicClasses(np.asarray(protos, dtype=np.intp), assign)


def classify_symbolic(dist_to_train: Any, classes: SymbolicClasses, train_labels: Sequence[Hashable],
                      delta: float) -> list[Hashable | None]:
    """Predict labels through symbolic classes (§5.6): a test model falls in the class of its nearest
    prototype closer than ``delta`` and gets "the label most frequently observed with the instances
    associated with the symbolic shape class" (ties: the label seen first); ``None`` if it would found
    a new class. ``dist_to_train`` (n_test, n_train), ``classes`` formed on the training models."""
    D = _distances(dist_to_train, "classify_symbolic")
    if D.shape[1] != len(train_labels) or classes.assignment.size != len(train_labels):
        raise InputError(f"classify_symbolic: {D.shape[1]} training columns, {classes.assignment.size} "
                         f"assignments and {len(train_labels)} labels must agree")
    majority = []
    for c in range(len(classes)):
        members = [train_labels[i] for i in np.nonzero(classes.assignment == c)[0]]
        majority.append(Counter(members).most_common(1)[0][0])
    out: list[Hashable | None] = []
    for row in D:
        if len(classes) == 0:
            out.append(None)
            continue
        d = row[classes.prototypes]
        k = int(np.argmin(d))
        out.append(majority[k] if d[k] < delta else None)
    return out


# --- hierarchy (§5.7) -------------------------------------------------------------------------------------

def minimum_spanning_tree(dist: Any) -> FloatArray:
    """(n−1, 3) edges ``(i, j, length)`` of the minimum spanning tree of the complete distance graph
    (Prim's algorithm, O(n²); zero distances are edges like any other), in the order they are added."""
    D = _distances(dist, "minimum_spanning_tree", square=True)
    n = D.shape[0]
    if n == 0:
        return np.zeros((0, 3))
    inside = np.zeros(n, dtype=bool)
    inside[0] = True
    best, parent = D[0].copy(), np.zeros(n, dtype=np.intp)
    edges = []
    for _ in range(n - 1):
        cand = np.where(inside, np.inf, best)
        j = int(np.argmin(cand))
        edges.append((float(parent[j]), float(j), float(best[j])))
        inside[j] = True
        closer = ~inside & (D[j] < best)
        best[closer], parent[closer] = D[j, closer], j
    return np.asarray(edges, dtype=np.float64).reshape(-1, 3)


def shape_hierarchy(dist: Any) -> FloatArray:
    """The shape hierarchy (§5.7) as a scipy linkage matrix (n−1, 4): single linkage, whose merge
    heights are the minimum spanning tree's edge lengths. ``dist`` (n, n) is symmetrised by averaging."""
    D = _distances(dist, "shape_hierarchy", square=True)
    if D.shape[0] < 2:
        raise InputError(f"shape_hierarchy: need at least two models, got {D.shape[0]}")
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0.0)
    return hierarchy.linkage(squareform(D, checks=False), method="single")


def dendrogram_figure(linkage: Any, labels: Sequence[str], title: str = "shape hierarchy (f_C)",
                      path: str | Path | None = None, unit: str = "m²") -> Any:
    """A matplotlib ``Figure`` (Agg canvas, no pyplot state) of the hierarchy as a horizontal dendrogram,
    the horizontal axis the link length (Fig. 5.10); saved to ``path`` (PNG, atomically) if given."""
    from .figures import new_figure, save_png

    Z = np.asarray(linkage, dtype=np.float64)
    if len(labels) != Z.shape[0] + 1:
        raise InputError(f"dendrogram_figure: {len(labels)} labels for {Z.shape[0] + 1} models")
    fig = new_figure(6.0, max(2.5, 0.25 * len(labels) + 1.0))
    ax = fig.add_subplot(1, 1, 1)
    hierarchy.dendrogram(Z, labels=list(labels), orientation="right", ax=ax, color_threshold=0,
                         above_threshold_color="k")
    ax.set_xlabel(f"link length ({unit})" if unit else "link length")
    ax.set_title(title)
    fig.tight_layout()
    if path is not None:
        save_png(fig, Path(path))
    return fig

