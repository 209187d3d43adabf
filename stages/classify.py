"""Online shape classes from standard shape images (thesis §4.2.4, eq. 4.2, Fig. 4.4, Fig. 4.5).

Pure core
---------
Two aligned shape images ``V`` and ``W`` (sets of snapshots in their standard frames, see
:mod:`stages.perceive_shapes`) are compared snapshot by snapshot:

.. math::

    d'(V, W) = \\frac{1}{|V|} \\sum_{v \\in V} \\min_{w \\in W} d_D(v, w), \\qquad
    d_C(V, W) = \\max(d'(V, W), d'(W, V)) \\quad \\text{(eq. 4.2)}.

``d'(V, W) = 0`` when ``V ⊂ W`` (every snapshot of ``V`` is one of ``W``), which is what makes an
incomplete model comparable with complete ones. :func:`d_prime` and :func:`d_C` are the thesis's
functions; :func:`d_C` can also take the least over ``W`` turned by ``k·2π/n`` about the origin
(``ShapeParams.image_rotations``, ours): the entropy criterion fixes the primary axis but not its
sense, nor — for a nearly square outline — which of two perpendicular axes is primary.

Classes (:func:`classify_images`) are formed online, in the order the models become complete
(thesis: "since the object observations come in incrementally, the agent must add new classes
incrementally"). A class is a prototype shape image; an image is compared with every prototype:

* a **complete** model, by d_C: within δ_C of exactly one prototype → that class (``matched``);
  of several → ``uncertain``; of none → it founds a new class (``new-class``);
* an **incomplete** model, by ``d'(V, W)`` (our reading of the thesis's "suitable for comparing an
  incomplete model of an instance V with complete models that are already known"): exactly one
  prototype within δ_C → ``matched-incomplete``; several → ``uncertain``; none → ``amorphous``.
  An incomplete model never founds a class: while incomplete it is amorphous (§4.2.3), and a class
  founded on a partial view would absorb every later partial view of anything. Its standard frame
  is not the frame of a complete model of the same object (its minimax centre and primary axis
  come from part of the outline), so ``d'`` is taken after aligning ``V`` to ``W``: from each of
  ``image_rotations`` turns of its standard image, a trimmed rigid ICP, then Nelder–Mead on ``d'``
  itself from the best start (:func:`align_partial`, ours). Only incomplete models covering at
  least ``min_buckets_incomplete`` (3 of 6) buckets are compared; a tracker whose models are all
  smaller (a pedestrian's, discarded at every step) is amorphous.

A tracker keeps its class once classified (§4.2.4): the first decisive model (matched, new class,
matched-incomplete) settles it and later models of the tracker are not classified. A tracker whose
complete models were all uncertain stays uncertain; only trackers without a complete model are
tried with their best incomplete model (most buckets, then most snapshots), at that model's end.
A prototype is the model that founded the class; it does not change as members join. A model
that was complete but lost a bucket to the removal of incompatible snapshots (§4.2.3) is
classified as complete by its last complete state (``lost_complete_*`` in ``shapes.parquet``,
:func:`model_image`): the thesis classifies a model when it becomes complete.

Measured on the simulator (complete models from one circling each, localisation error σ = 4 cm,
τ = 5 s; ε = 0.10 m, four residual turns): same-object d_C 0.18–0.40 (mean 0.26; the porous
wheelchair and big-chair are the loosest); between objects 0.42–0.97, except the three waste bins
(0.21–0.27 apart: the thesis too found the recycle bin and the black garbage bin "nearly the same
shape") and the dell-box and ATRV-Jr (0.23–0.26: 66 × 64 cm against 78 × 64 cm).

Shell
-----
:func:`classify` reads ``DIR/shapes.parquet`` (and, with ``classes_file``, the classes of an earlier
run, which seed the class set: their ids are kept and new classes count on from the largest) and
writes ``DIR/classes.parquet`` (:data:`CLASSES_SCHEMA`) and ``DIR/assignments.parquet``
(:data:`ASSIGNMENTS_SCHEMA`). The classes file carries ``opal:classes_format``
(:data:`CLASSES_FORMAT`); a file of another format is refused with a clear error.

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor
Experience*, PhD thesis, §4.2.4 (eq. 4.2), §4.3 (δ_C = 0.33).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .artifacts import (artifact_file, check_destination, check_distinct, made_from, read_metadata, read_table,
                        require_folder, write_table)
from .errors import InputError, ParameterError
from .heap import reusable_heap
from .params import to_dict
from .perceive_shapes import (SHAPES_FILE, SHAPES_SCHEMA, FloatArray, ShapeParams, list_values, as_points,
                              check_finite_points, write_pair)

CLASSES_FILE = artifact_file("classes")
ASSIGNMENTS_FILE = artifact_file("assignments")
#: Format of ``classes.parquet``; bump it whenever its columns or their meaning change.
CLASSES_FORMAT = 1

UNCERTAIN = -1   #: class id of an uncertain classification
NO_CLASS = -2    #: class id of an amorphous tracker (no class found, none founded)
DECISIONS = ("new-class", "matched", "matched-incomplete", "uncertain", "amorphous")


# ---------------------------------------------------------------------------------------------
# distances


Image = Sequence[FloatArray]  # a shape image: its snapshots, each (N_i, 2), m


def rotate_image(V: Image, angle: float) -> list[FloatArray]:
    """Every snapshot of ``V`` turned by ``angle`` (rad) about the origin."""
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, s], [-s, c]])
    return [as_points(v) @ R for v in V]


def _flat(V: Image) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """All points of an image (N, 2), the snapshot of each point (N,), the snapshot sizes."""
    Vp = [as_points(v) for v in V]
    sizes = np.array([len(v) for v in Vp], dtype=np.int64)
    pts = np.concatenate(Vp) if Vp else np.zeros((0, 2))
    return pts, np.repeat(np.arange(len(Vp)), sizes), sizes


_CHUNK = 1 << 22  # point pairs a block of d_D_matrices can have at most (64 MiB as a sparse matrix)


def d_D_matrices(V: Image, W: Image, epsilon: float) -> tuple[FloatArray, FloatArray]:
    """``(A, B)`` with ``A[a, b] = d_D(V_a, W_b)`` (|V|, |W|) and ``B[b, a] = d_D(W_b, V_a)``.

    Only point pairs closer than ε cost less than 1, so both come from the sparse distance matrix
    of those pairs (KD-trees; in blocks of V's snapshots that bound the pairs a block can have to
    :data:`_CHUNK`): per point its least cost against each snapshot of the other image, then the
    mean over the contiguous points of each snapshot with ``add.reduceat``. An empty snapshot has
    d_D 0 against anything; anything has d_D 1 against an empty snapshot.
    """
    Vp = [as_points(v) for v in V]
    Wp = [as_points(w) for w in W]
    A = np.zeros((len(Vp), len(Wp)))
    B = np.zeros((len(Wp), len(Vp)))
    iv = [k for k, v in enumerate(Vp) if len(v)]
    iw = [k for k, w in enumerate(Wp) if len(w)]
    ew = [k for k in range(len(Wp)) if not len(Wp[k])]
    ev = [k for k in range(len(Vp)) if not len(Vp[k])]
    A[np.ix_(iv, ew)] = 1.0  # a non-empty snapshot against an empty one: wholly unexplained
    B[np.ix_(iw, ev)] = 1.0
    if not iv or not iw:
        A[np.ix_(iv, iw)] = 1.0
        B[np.ix_(iw, iv)] = 1.0
        return A, B
    pw = np.concatenate([Wp[k] for k in iw])
    nw = np.array([len(Wp[k]) for k in iw])
    snap_w = np.repeat(np.arange(len(iw)), nw)
    tree_w = cKDTree(pw)
    cost_w = np.ones((len(pw), len(Vp)))  # per W point, its least cost against each V snapshot
    i = 0
    while i < len(iv):
        j, rows = i, 0
        while j < len(iv) and (rows == 0 or (rows + len(Vp[iv[j]])) * len(pw) <= _CHUNK):
            rows += len(Vp[iv[j]])
            j += 1
        block = iv[i:j]
        pv = np.concatenate([Vp[k] for k in block])
        nv = np.array([len(Vp[k]) for k in block])
        snap_v = np.asarray(block)[np.repeat(np.arange(len(block)), nv)]
        pairs = cKDTree(pv).sparse_distance_matrix(tree_w, epsilon, output_type="ndarray")
        c = pairs["v"] / epsilon
        cost_v = np.ones((len(pv), len(iw)))  # per point of the block, against each W snapshot
        # on flat indices: numpy's fast path for ufunc.at takes one 1-D index
        np.minimum.at(cost_v.reshape(-1), pairs["i"] * len(iw) + snap_w[pairs["j"]], c)
        np.minimum.at(cost_w.reshape(-1), pairs["j"] * len(Vp) + snap_v[pairs["i"]], c)
        A[np.ix_(block, iw)] = np.add.reduceat(cost_v, np.r_[0, np.cumsum(nv)[:-1]], axis=0) / nv[:, None]
        i = j
    B[np.ix_(iw, iv)] = (np.add.reduceat(cost_w, np.r_[0, np.cumsum(nw)[:-1]], axis=0) / nw[:, None])[:, iv]
    return A, B


def _d_prime_of(M: FloatArray, sizes_cols: NDArray[np.int64]) -> float:
    """d' from a d_D matrix (rows: the snapshots of V, columns: those of W; empty W columns
    excluded)."""
    if M.shape[0] == 0:
        return 0.0
    cols = sizes_cols > 0
    if not cols.any():
        return 1.0
    return float(M[:, cols].min(axis=1).mean())


class DPrimeWork:
    """The arrays :func:`d_prime_points` fills, kept for the many evaluations of one alignment (the
    same V sizes, the same W): a fresh megabyte-sized array per evaluation costs page faults, most of
    all where freed memory goes straight back to the system (Dask's workers run with
    ``MALLOC_TRIM_THRESHOLD_=65536``: there the alignment took twice as long, before the pipeline
    lifted glibc's thresholds around each stage, :mod:`stages.heap`)."""

    def __init__(self, n_points: int, sizes_v: NDArray[np.int64], snap_w: NDArray[np.int64], n_w: int) -> None:
        self.cost = np.empty((n_points, n_w))                   # per V point, its least cost per W snapshot
        self.ne = sizes_v > 0
        self.starts = np.r_[0, np.cumsum(sizes_v)[:-1]][self.ne]
        self.sizes = sizes_v[self.ne][:, None].astype(np.float64)
        self.sums = np.empty((len(self.starts), n_w))
        self.per = np.zeros((len(sizes_v), n_w))               # d_D(v_a, w_b); an empty v_a: 0
        self.has = np.bincount(snap_w, minlength=n_w) > 0       # the W snapshots with points
        self._flat = np.empty(0, dtype=np.int64)
        self._snap = np.empty(0, dtype=np.int64)
        self._cost = np.empty(0)

    def pair_arrays(self, n: int) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]:
        """Room for ``n`` point pairs: their flat cell index, their W snapshot and their cost."""
        if n > self._cost.size:
            m = max(n, 2 * self._cost.size)
            self._flat, self._snap, self._cost = np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m)
        return self._flat[:n], self._snap[:n], self._cost[:n]


def d_prime_points(pts_v: FloatArray, sizes_v: NDArray[np.int64], tree_w: cKDTree, snap_w: NDArray[np.int64],
                   n_w: int, epsilon: float, work: DPrimeWork | None = None) -> float:
    """d'(V, W) from V's points (N, 2) with its snapshot sizes (|V|,), a KD-tree over W's points
    and the snapshot (0 … n_w − 1) of each: the same value as :func:`d_prime`, from the point
    pairs closer than ε only (a sparse distance matrix), which is what the alignment's many
    evaluations need (``work``: their arrays, made for these sizes; None: made here)."""
    if len(sizes_v) == 0:
        return 0.0
    if tree_w.n == 0:
        return 1.0
    w = work if work is not None else DPrimeWork(len(pts_v), sizes_v, snap_w, n_w)
    cost = w.cost
    cost.fill(1.0)
    if len(pts_v):
        pairs = cKDTree(pts_v).sparse_distance_matrix(tree_w, epsilon, output_type="ndarray")
        if len(pairs):
            # on the flat index: numpy's fast path for ufunc.at is one 1-D index (~6x the 2-D one)
            flat, snap, c = w.pair_arrays(len(pairs))
            np.multiply(pairs["i"], n_w, out=flat)
            np.take(snap_w, pairs["j"], out=snap)
            np.add(flat, snap, out=flat)
            np.divide(pairs["v"], epsilon, out=c)
            np.minimum.at(cost.reshape(-1), flat, c)
    if w.ne.any():
        np.add.reduceat(cost, w.starts, axis=0, out=w.sums)
        np.divide(w.sums, w.sizes, out=w.sums)
        w.per[w.ne] = w.sums
    return float(np.minimum.reduce(w.per, axis=1, where=w.has, initial=np.inf).mean())


def d_prime(V: Image, W: Image, epsilon: float) -> float:
    """The asymmetric image dissimilarity d'(V, W) = (1/|V|) Σ_v min_w d_D(v, w) (§4.2.4).

    ``V``, ``W``: lists of snapshots (N_i, 2), m, in a common frame; ``epsilon`` (m) the ε of d_D.
    An empty ``V`` gives 0; a non-empty ``V`` against an empty ``W`` gives 1 (ours).
    """
    A, _ = d_D_matrices(V, W, epsilon)
    return _d_prime_of(A, _flat(W)[2])


def d_C(V: Image, W: Image, epsilon: float, rotations: int = 1) -> float:
    """The symmetric class distance d_C(V, W) = max(d'(V, W), d'(W, V)) (eq. 4.2).

    With ``rotations`` = n > 1, the least of it over ``W`` turned by k·2π/n, k = 0 … n−1, about the
    origin (ours: the residual symmetry of standard images).
    """
    nv, nw = _flat(V)[2], _flat(W)[2]
    best = math.inf
    for k in range(max(1, int(rotations))):
        Wk = rotate_image(W, 2 * math.pi * k / rotations) if k else W
        A, B = d_D_matrices(V, Wk, epsilon)
        best = min(best, max(_d_prime_of(A, nw), _d_prime_of(B, nv)))
    return float(best)


def _kabsch(src: FloatArray, dst: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotation R (2×2) and translation t with ``R @ src_i + t ≈ dst_i`` in least squares."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def align_partial(V: Image, W: Image, params: ShapeParams) -> tuple[float, float, FloatArray]:
    """Align an incomplete image ``V`` to a prototype ``W`` and return ``(d'(T V, W), angle, t)``.

    From each of ``params.image_rotations`` turns of ``V`` about the origin, a trimmed rigid ICP
    (``params.icp_iterations`` steps; pairs farther than max(3ε, 0.1 m) are ignored) moves ``V``'s
    points onto ``W``'s; from the start with the least d', Nelder–Mead over (angle, t) minimises d'
    itself (``params.polish_iterations`` evaluations; only when that start's d' is below 2δ_C, the
    others cannot come within δ_C). The transform is ``p ↦ R(angle) p + t`` (ours).
    """
    eps = params.epsilon
    Vp = [as_points(v) for v in V]
    src_all = np.concatenate(Vp) if Vp else np.zeros((0, 2))
    dst_all, _, nw = _flat(W)
    if len(src_all) == 0 or len(dst_all) == 0:
        return (0.0 if len(src_all) == 0 else 1.0), 0.0, np.zeros(2)
    tree = cKDTree(dst_all)
    trim = max(3 * eps, 0.1)
    starts = []
    n = max(1, params.image_rotations)
    for k in range(n):
        a0 = 2 * math.pi * k / n
        c, s = math.cos(a0), math.sin(a0)
        R = np.array([[c, -s], [s, c]])
        t = np.zeros(2)
        for _ in range(params.icp_iterations):
            cur = src_all @ R.T + t
            dist, idx = tree.query(cur, k=1, distance_upper_bound=trim)
            ok = np.isfinite(dist)
            if ok.sum() < 3:
                break
            dR, dt = _kabsch(cur[ok], dst_all[idx[ok]])
            R, t = dR @ R, dR @ t + dt
            if np.linalg.norm(dt) < 1e-5 and abs(math.atan2(dR[1, 0], dR[0, 0])) < 1e-6:
                break
        starts.append(np.array([math.atan2(R[1, 0], R[0, 0]), t[0], t[1]]))

    sizes_v = np.array([len(v) for v in Vp], dtype=np.int64)
    _, w_snap, _ = _flat(W)
    work = DPrimeWork(len(src_all), sizes_v, w_snap, len(nw))

    def cost(x: FloatArray) -> float:
        c, s = math.cos(x[0]), math.sin(x[0])
        R = np.array([[c, -s], [s, c]])
        return d_prime_points(src_all @ R.T + x[1:], sizes_v, tree, w_snap, len(nw), eps, work)

    # ICP minimises squared distances; d' itself is then polished from the best start
    scored = sorted(((cost(x), i) for i, x in enumerate(starts)))
    x0 = starts[scored[0][1]]
    # a prototype far beyond δ_C stays beyond it: polish only the plausible ones
    if params.polish_iterations > 0 and 0 < scored[0][0] < 2 * params.delta_C:
        from scipy.optimize import minimize

        simplex = np.array([x0, x0 + [0.05, 0, 0], x0 + [0, eps / 2, 0], x0 + [0, 0, eps / 2]])
        r = minimize(cost, x0, method="Nelder-Mead",
                     options={"initial_simplex": simplex, "maxfev": params.polish_iterations, "xatol": 1e-4,
                              "fatol": 1e-4})
        if r.fun < scored[0][0]:
            return float(r.fun), float(r.x[0]), np.asarray(r.x[1:], dtype=np.float64)
    return float(scored[0][0]), float(x0[0]), x0[1:].copy()


# ---------------------------------------------------------------------------------------------
# classes


@dataclass(frozen=True)
class ShapeImage:
    """A model's standard shape image with what classification needs.

    ``snapshots``: (N_i, 2) arrays in the standard frame, m. ``time_ns``: when it is classified
    (when it became complete, or for an incomplete model its end). ``n_buckets``: how many
    viewing-direction buckets its snapshots cover.
    """

    model_id: int
    tracker_id: int
    complete: bool
    n_buckets: int
    time_ns: int
    snapshots: tuple[FloatArray, ...]

    @property
    def n_points(self) -> int:
        return int(sum(len(s) for s in self.snapshots))


@dataclass
class ShapeClass:
    """A shape class: its prototype image (the model that founded it) and its member count.
    ``origin``: the run (folder) where the prototype was learned."""

    class_id: int
    prototype: ShapeImage
    n_members: int = 1
    origin: str = ""


@dataclass(frozen=True)
class Assignment:
    """The class of one tracker and how it was decided (``decision`` in :data:`DECISIONS`).

    ``class_id`` ≥ 0, or :data:`UNCERTAIN` (−1), or :data:`NO_CLASS` (−2, amorphous).
    ``metric``: ``"d_C"`` (a complete model), ``"d'"`` (an incomplete one) or ``""`` (none was
    compared). ``candidates``/``distances``: every prototype known when it was decided and its
    distance.
    """

    tracker_id: int
    model_id: int
    class_id: int
    decision: str
    complete: bool
    time_ns: int
    metric: str
    candidates: tuple[int, ...] = ()
    distances: tuple[float, ...] = ()


@dataclass
class ClassifyResult:
    classes: list[ShapeClass]
    assignments: list[Assignment]
    warnings: list[str] = dc_field(default_factory=list)

    def counts(self) -> dict[str, int]:
        dec = [a.decision for a in self.assignments]
        out = {"classes": len(self.classes), "trackers": len(self.assignments)}
        out.update({d.replace("-", "_"): dec.count(d) for d in DECISIONS})
        return out


#: ``map_fn(f, xs)``: ``f`` applied to each of ``xs``, results in order (builtin ``map``, or an
#: executor's ``map`` that spreads them over processes)
MapFn = Callable[[Callable[[Any], float], Iterable[Any]], Iterator[float]]


def _ready() -> None:
    """A job that does nothing: sent to a new process, it makes it import this module."""


def _distance(job: tuple[ShapeImage, ShapeImage, ShapeParams]) -> float:
    """One prototype's distance (:func:`distances_to`), a job another process can run."""
    image, proto, params = job
    with reusable_heap():
        if image.complete:
            return d_C(image.snapshots, proto.snapshots, params.epsilon, params.image_rotations)
        return align_partial(image.snapshots, proto.snapshots, params)[0]


def distances_to(image: ShapeImage, classes: Sequence[ShapeClass], params: ShapeParams,
                 map_fn: MapFn | None = None) -> list[float]:
    """The distance of ``image`` to each prototype: d_C (complete) or aligned d' (incomplete).
    ``map_fn`` (:data:`MapFn`) computes them, one job per prototype; None: one after another here."""
    jobs = [(image, c.prototype, params) for c in classes]
    if map_fn is None or len(jobs) < 2:
        return [_distance(j) for j in jobs]
    return [float(d) for d in map_fn(_distance, jobs)]


def classify_images(images: Sequence[ShapeImage], params: ShapeParams | None = None,
                    classes: Sequence[ShapeClass] = (), origin: str = "", map_fn: MapFn | None = None
                    ) -> ClassifyResult:
    """Classify the trackers of ``images`` online (see the module docstring for the rule).

    ``classes`` seeds the class set (copied, not changed). Returns the classes (seeded ones first,
    member counts updated) and one :class:`Assignment` per tracker, in tracker order. ``map_fn``:
    how each image's distances to the prototypes are computed (:func:`distances_to`); the result
    is the same with any.
    """
    p = params or ShapeParams()
    cls = [ShapeClass(c.class_id, c.prototype, c.n_members, c.origin) for c in classes]
    next_id = max((c.class_id for c in cls), default=-1) + 1
    by_tracker: dict[int, list[ShapeImage]] = {}
    for im in images:
        by_tracker.setdefault(int(im.tracker_id), []).append(im)
    items: list[tuple[int, int, int, ShapeImage]] = []
    for tid, ims in by_tracker.items():
        comp = [im for im in ims if im.complete and im.snapshots]
        if comp:
            items.extend((im.time_ns, tid, im.model_id, im) for im in comp)
        else:
            inc = [im for im in ims if im.snapshots and im.n_buckets >= p.min_buckets_incomplete]
            if inc:
                best = max(inc, key=lambda im: (im.n_buckets, len(im.snapshots), im.n_points, -im.model_id))
                items.append((best.time_ns, tid, best.model_id, best))
    items.sort(key=lambda x: (x[0], x[1], x[2]))
    decided: dict[int, Assignment] = {}
    for t, tid, _, im in items:
        prev = decided.get(tid)
        if prev is not None and prev.class_id >= 0:
            continue  # a tracker keeps its class
        dist = distances_to(im, cls, p, map_fn)
        within = [i for i, d in enumerate(dist) if d < p.delta_C]
        metric = "d_C" if im.complete else "d'"
        if len(within) == 1:
            c = cls[within[0]]
            c.n_members += 1
            cid, how = c.class_id, "matched" if im.complete else "matched-incomplete"
        elif len(within) > 1:
            cid, how = UNCERTAIN, "uncertain"
        elif im.complete:
            cls.append(ShapeClass(next_id, im, 1, origin))
            cid, how = next_id, "new-class"
            next_id += 1
        else:
            cid, how = NO_CLASS, "amorphous"
        decided[tid] = Assignment(tid, im.model_id, cid, how, im.complete, int(t), metric,
                                  tuple(c.class_id for c in cls[:len(dist)]), tuple(float(d) for d in dist))
    out = []
    for tid in sorted(by_tracker):
        if tid in decided:
            out.append(decided[tid])
            continue
        ims = by_tracker[tid]
        best = max(ims, key=lambda im: (im.n_buckets, len(im.snapshots), im.n_points, -im.model_id))
        out.append(Assignment(tid, best.model_id, NO_CLASS, "amorphous", best.complete, int(best.time_ns), ""))
    return ClassifyResult(cls, out)


# ---------------------------------------------------------------------------------------------
# artifacts

#: ``classes.parquet``: one row per class, its prototype's standard image.
CLASSES_SCHEMA = pa.schema([
    pa.field("class_id", pa.int64(), nullable=False),
    pa.field("n_members", pa.int64(), nullable=False),         # trackers classified into it, every run
    pa.field("prototype_model_id", pa.int64(), nullable=False),
    pa.field("prototype_tracker_id", pa.int64(), nullable=False),
    pa.field("origin", pa.string(), nullable=False),           # the run (folder) the prototype comes from
    pa.field("founded_ns", pa.int64(), nullable=False),        # when the prototype became complete
    pa.field("n_buckets", pa.int32(), nullable=False),
    pa.field("n_snapshots", pa.int32(), nullable=False),
    pa.field("snapshot_sizes", pa.list_(pa.int32()), nullable=False),  # points per snapshot, in xs order
    pa.field("xs", pa.list_(pa.float64()), nullable=False),    # standard-image points, m
    pa.field("ys", pa.list_(pa.float64()), nullable=False),
])

#: ``assignments.parquet``: one row per tracker that has a shape model (trackers whose every
#: snapshot was ignored — too small or too far — have none and no row).
ASSIGNMENTS_SCHEMA = pa.schema([
    pa.field("tracker_id", pa.int64(), nullable=False),
    pa.field("model_id", pa.int64(), nullable=False),          # the model classified (−1: none)
    pa.field("class_id", pa.int64(), nullable=False),          # ≥ 0, −1 uncertain, −2 amorphous
    pa.field("decision", pa.string(), nullable=False),         # DECISIONS
    pa.field("complete", pa.bool_(), nullable=False),
    pa.field("time_ns", pa.int64(), nullable=False),
    pa.field("metric", pa.string(), nullable=False),           # "d_C", "d'" or ""
    pa.field("candidate_class_ids", pa.list_(pa.int64()), nullable=False),
    pa.field("candidate_distances", pa.list_(pa.float64()), nullable=False),
])

_COMPARED_PARAMS = ("epsilon", "entropy_bin", "image_rotations")


def _split(xs: np.ndarray, ys: np.ndarray, sizes: Sequence[int]) -> tuple[FloatArray, ...]:
    cuts = np.cumsum(np.asarray(sizes, np.int64))[:-1]
    if len(xs) == 0:
        return tuple(np.zeros((0, 2)) for _ in sizes)
    return tuple(np.c_[a, b] for a, b in zip(np.split(xs, cuts), np.split(ys, cuts)))


def model_image(model_id: int, tracker_id: int, complete: bool, complete_ns: int, end_ns: int, buckets: Sequence[bool],
                snapshots: tuple[FloatArray, ...], lost: tuple[FloatArray, ...] | None = None) -> ShapeImage:
    """The image a model is classified by: its standard image when it is complete at its end
    (decided at ``complete_ns``); when it was complete once but a removal of incompatible snapshots
    emptied a bucket, the image of its last complete state (``lost``, decided at ``complete_ns``:
    §4.2.4 classifies a model when it is complete, and the tracker keeps the class); else its
    incomplete image at ``end_ns``."""
    if complete:
        return ShapeImage(model_id, tracker_id, True, int(sum(bool(b) for b in buckets)),
                          int(complete_ns if complete_ns >= 0 else end_ns), snapshots)
    if lost and complete_ns >= 0:
        return ShapeImage(model_id, tracker_id, True, len(buckets), int(complete_ns), lost)
    return ShapeImage(model_id, tracker_id, False, int(sum(bool(b) for b in buckets)), int(end_ns), snapshots)


def _list_points(t: pa.Table, xs_col: str, ys_col: str, sizes_col: str, where: str) -> list[tuple[FloatArray, ...]]:
    """Per row, the snapshots of a pair of point-list columns split by a sizes column."""
    xs, offs = list_values(t[xs_col], np.float64)
    ys, offs_y = list_values(t[ys_col], np.float64)
    ids = t["model_id"].to_pylist()
    if len(xs) == len(ys):
        check_finite_points(xs, ys, offs, ids, f"{where}: model ")
    out = []
    for i, sizes in enumerate(t[sizes_col].to_pylist()):
        if sum(sizes) != offs[i + 1] - offs[i] or offs[i + 1] - offs[i] != offs_y[i + 1] - offs_y[i]:
            raise InputError(f"{where}: model {ids[i]}: {sizes_col} sum to {sum(sizes)}, but it has "
                             f"{offs[i + 1] - offs[i]} {xs_col} and {offs_y[i + 1] - offs_y[i]} {ys_col}")
        out.append(_split(xs[offs[i]:offs[i + 1]], ys[offs_y[i]:offs_y[i + 1]], sizes))
    return out


def images_from_shapes(t: pa.Table, *, where: str = "shapes") -> list[ShapeImage]:
    """The :class:`ShapeImage` of every row of a ``shapes.parquet`` table (:func:`model_image`)."""
    own = _list_points(t, "xs", "ys", "snapshot_sizes", where)
    lost = _list_points(t, "lost_complete_xs", "lost_complete_ys", "lost_complete_sizes", where)
    cols = {c: t[c].to_pylist() for c in ("model_id", "tracker_id", "complete", "complete_ns", "end_ns",
                                          "buckets", "lost_complete_ns")}
    return [model_image(int(cols["model_id"][i]), int(cols["tracker_id"][i]), bool(cols["complete"][i]),
                        int(cols["complete_ns"][i]), int(cols["end_ns"][i]), cols["buckets"][i], own[i],
                        lost[i] if cols["lost_complete_ns"][i] >= 0 else None)
            for i in range(t.num_rows)]


def classes_table(classes: Sequence[ShapeClass]) -> pa.Table:
    rows: dict[str, list[Any]] = {f.name: [] for f in CLASSES_SCHEMA}
    for c in classes:
        im = c.prototype
        pts = np.concatenate(im.snapshots) if im.snapshots else np.zeros((0, 2))
        rows["class_id"].append(c.class_id)
        rows["n_members"].append(c.n_members)
        rows["prototype_model_id"].append(im.model_id)
        rows["prototype_tracker_id"].append(im.tracker_id)
        rows["origin"].append(c.origin)
        rows["founded_ns"].append(im.time_ns)
        rows["n_buckets"].append(im.n_buckets)
        rows["n_snapshots"].append(len(im.snapshots))
        rows["snapshot_sizes"].append([len(s) for s in im.snapshots])
        rows["xs"].append(pts[:, 0].tolist())
        rows["ys"].append(pts[:, 1].tolist())
    return pa.table(rows, schema=CLASSES_SCHEMA)


def assignments_table(assignments: Sequence[Assignment]) -> pa.Table:
    return pa.table({
        "tracker_id": [a.tracker_id for a in assignments],
        "model_id": [a.model_id for a in assignments],
        "class_id": [a.class_id for a in assignments],
        "decision": [a.decision for a in assignments],
        "complete": [a.complete for a in assignments],
        "time_ns": [a.time_ns for a in assignments],
        "metric": [a.metric for a in assignments],
        "candidate_class_ids": [list(a.candidates) for a in assignments],
        "candidate_distances": [list(a.distances) for a in assignments],
    }, schema=ASSIGNMENTS_SCHEMA)


def write_classes(classes: Sequence[ShapeClass], path: str | Path, params: ShapeParams, *, source: Any = None,
                  extra: dict[str, Any] | None = None, force: bool = False) -> Path:
    """Write a classes artifact (with ``opal:classes_format``)."""
    ex = {"classes_format": CLASSES_FORMAT, **(extra or {})}
    return write_table(classes_table(classes), path, CLASSES_SCHEMA, "classes", params=to_dict(params),
                       source=source, extra=ex, force=force)


def read_classes(path: str | Path, params: ShapeParams | None = None) -> tuple[list[ShapeClass], list[str]]:
    """The classes of a classes artifact, and warnings (parameters that differ from ``params``).

    Raises :class:`InputError` when the file is missing, not a classes artifact, or of another
    :data:`CLASSES_FORMAT`.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    md = read_metadata(p)        # InputError when it is not Parquet
    if md.get("artifact") != "classes":
        raise InputError(f"{p}: not a classes file (its artifact is {md.get('artifact', 'unnamed')!r}; "
                         f"`opal classify` writes one)")
    fmt = md.get("classes_format")
    if fmt != CLASSES_FORMAT:
        raise InputError(f"{p}: classes format {fmt!r} (written by opal {md.get('version', '?')}); this opal reads "
                         f"format {CLASSES_FORMAT}: re-run `opal classify` to make a compatible file")
    t = read_table(p, CLASSES_SCHEMA, "classes")
    xs, offs = list_values(t["xs"], np.float64)
    ys, _ = list_values(t["ys"], np.float64)
    if len(xs) == len(ys):
        check_finite_points(xs, ys, offs, t["class_id"].to_pylist(), f"{p}: class ")
    cols = t.to_pydict()
    out = []
    for i in range(t.num_rows):
        sizes = cols["snapshot_sizes"][i]
        if sum(sizes) != offs[i + 1] - offs[i]:
            raise InputError(f"{p}: class {cols['class_id'][i]}: snapshot_sizes sum to {sum(sizes)}, but it has "
                             f"{offs[i + 1] - offs[i]} points")
        im = ShapeImage(int(cols["prototype_model_id"][i]), int(cols["prototype_tracker_id"][i]), True,
                        int(cols["n_buckets"][i]), int(cols["founded_ns"][i]),
                        _split(xs[offs[i]:offs[i + 1]], ys[offs[i]:offs[i + 1]], sizes))
        out.append(ShapeClass(int(cols["class_id"][i]), im, int(cols["n_members"][i]), str(cols["origin"][i])))
    ids = [c.class_id for c in out]
    if len(set(ids)) != len(ids):
        raise InputError(f"{p}: class ids are not unique")
    warnings = []
    if params is not None:
        made = md.get("params", {}) if isinstance(md.get("params"), dict) else {}
        now = to_dict(params)
        for k in _COMPARED_PARAMS:
            if k in made and made[k] != now[k]:
                warnings.append(f"{p}: classes were made with {k} = {made[k]}, now {now[k]}")
    return out, warnings


def classify(folder: str | Path, params: ShapeParams | None = None, classes_file: str | Path | None = None,
             force: bool = False, origin: str | None = None, map_fn: MapFn | None = None,
             workers: int = 1) -> ClassifyResult:
    """Read ``folder/shapes.parquet`` (and seed classes from ``classes_file``); write
    ``folder/classes.parquet`` and ``folder/assignments.parquet`` atomically. New classes record
    ``origin`` (default: the folder's path) as where they were founded. ``map_fn``: see
    :func:`classify_images`; without one, ``workers`` > 1 spreads the distances over that many
    spawned processes, at most one per model and seed class (the same result)."""
    d = require_folder(folder)
    params = params or ShapeParams()
    if workers < 1:
        raise ParameterError(f"--workers must be at least 1, not {workers}")
    # the inputs first (a bad --classes file is the error to report), then the outputs, then the work
    seed: list[ShapeClass] = []
    warnings: list[str] = []
    if classes_file is not None:
        seed, warnings = read_classes(classes_file, params)
    src = d / SHAPES_FILE
    if not src.exists():
        raise InputError(f"{src}: no such file (run `opal learn-shapes {d}` first)")
    shapes = read_table(src, SHAPES_SCHEMA, "shapes")
    check_distinct([d / CLASSES_FILE, d / ASSIGNMENTS_FILE], [src, classes_file])   # --classes DIR/classes.parquet
    check_destination(d / CLASSES_FILE, force)
    check_destination(d / ASSIGNMENTS_FILE, force)
    images = images_from_shapes(shapes, where=str(src))
    with contextlib.ExitStack() as stack:
        # a pool only when some image has a prototype to be compared with (one image and no seed: none)
        if map_fn is None and workers > 1 and len(images) + len(seed) >= 2 and images:
            from .workers import spawn_pool

            n = min(workers, len(images) + len(seed))    # no more processes than prototypes to compare with
            pool = stack.enter_context(spawn_pool(n))
            for _ in range(n):          # the processes start and import this module while this one compares
                pool.submit(_ready)
            map_fn = pool.map
        res = classify_images(images, params, seed, origin=str(d) if origin is None else origin, map_fn=map_fn)
    res.warnings.extend(warnings)
    if not images:
        res.warnings.append(f"{src}: no shape models, so no tracker to classify")
    source = {**made_from("shapes", src), "classes_seed": str(classes_file) if classes_file is not None else None,
              "shapes_source": read_metadata(src).get("source", {})}
    extra = {"counts": res.counts(), "warnings": res.warnings, "classes_format": CLASSES_FORMAT}
    write_pair([(classes_table(res.classes), d / CLASSES_FILE, CLASSES_SCHEMA, "classes"),
                (assignments_table(res.assignments), d / ASSIGNMENTS_FILE, ASSIGNMENTS_SCHEMA, "assignments")],
               params=to_dict(params), source=source, extra=extra, force=force)
    return res


def read_assignments(path: str | Path) -> pa.Table:
    return read_table(path, ASSIGNMENTS_SCHEMA, "assignments")
