"""Structural shape models: scan alignment by angular constraints (Modayil thesis §5.3, eq. 5.1–5.4).

A *scan* ``S = (r_S, Supp_S)`` of an object holds the ranges over every beam angle ``Θ`` of the laser
and the beams that hit the object (its support). A *shape model* ``M = {(S, p_S)}`` holds scans with the
laser poses ``p_S = (x, y, θ)`` they were taken from. For a pose ``p`` the scan's object endpoints are

.. math::

    x_S(p) = \\{T(p, r_S(θ), θ) \\mid θ \\in Supp_S\\},\\qquad
    T((x, y, θ_1), r, θ_2) = (x + r\\cos(θ_1 + θ_2),\\; y + r\\sin(θ_1 + θ_2)).

The object's angular extent is bounded by ``LeftObject = max Supp``, ``RightObject = min Supp`` (beam
*angles*; "left" is counter-clockwise, larger angle), ``LeftBound`` = the next beam counter-clockwise of
``LeftObject``, ``RightBound`` = the next beam clockwise of ``RightObject``. A scan lacking either bound
(the object touches the edge of the field of view) is ignored and counted; ``bound_margin`` (ours,
0 = the thesis's rule) asks for that many further beams beyond each bound. Every point ``o`` of the
object satisfies ``LeftBound_S > ψ_{p_S}(o) > RightBound_S``, ``ψ_p(q)`` being the bearing of ``q`` seen
from ``p`` in the laser frame. Violations of these constraints between scans are error vectors, each
the shortest vector from a point of one scan to a ray of another:

* exterior (eq. 5.1–5.2): ``e_{L,S,T}`` is the longest of the vectors from the points of ``x_S(p_S)``
  lying counter-clockwise beyond ``T``'s left bound ray to that ray, ``(0, 0)`` if there is none;
  ``e_{R,S,T}`` likewise with the right bound;
* interior (eq. 5.3): when ``p_T`` lies clockwise of ``S``'s right bound ray (``ψ_{p_S}(p_T) <
  RightBound_S``), ``T`` must see ``S``'s right silhouette: if no point of ``x_T`` lies at or clockwise
  of ``S``'s right *object* ray, ``e_{I,S,T}`` is the shortest vector taking some point of ``x_T`` onto
  that ray; otherwise it is ``(0, 0)``. The left side is symmetric (see :class:`AlignParams`.
  ``interior_rule`` for the case where ``p_T`` lies between ``S``'s bound rays). ``interior_min_angle``
  (ours; 0 = the thesis) keeps ``e_{I,S,T}`` only where the lines of sight of ``S`` and ``T`` to
  ``S``'s silhouette endpoint differ by at least that angle: the thesis calls a ``T`` without a point
  between ``S``'s object and bound rays "improbable", but from nearly ``S``'s bearing ``T``'s beams
  miss that one-beam sliver about half the time.

The boundary-violation objective is

.. math::

    BV(M) = \\sum_{S} \\sum_{T \\neq S} \\|e_{L,S,T}\\|^2 + \\|e_{R,S,T}\\|^2 + \\|e_{I,S,T}\\|^2
    \\qquad \\text{(eq. 5.4, m²)}

(the ``T = S`` terms of the thesis's double sum are zero: a scan's own points lie inside its own bounds,
and ``ψ_{p_S}(p_S)`` is undefined, so they are left out). :func:`align` minimises it over the poses,
starting from the localisation poses, with the thesis's Nelder–Mead (``solver="nelder-mead"``) or with
our Levenberg–Marquardt solver on the analytic Jacobian (``solver="lm"``, the default).

Every error vector is a vector from a point of one scan (its *owner* ``a``) to a ray of another scan
(``b``): ``e_{L,a,b}``, ``e_{R,a,b}`` and ``e_{I,b,a}``. The core evaluates them in *blocks* of
(point owner, ray owner) pairs, vectorised over pairs and points, with their analytic Jacobian.

Gauge: BV only depends on the poses relative to one another (a common rigid motion of every pose moves
every point and ray alike and leaves the length of every error vector unchanged), so the optimum is a
three-dimensional family. The solvers hold the first usable scan fixed (which removes these three flat
directions: Nelder–Mead does not wander along them, and LM's normal equations lose their gauge null
space), then move the solution by the one rigid motion that best fits it to the initial poses
(:func:`fit_rigid_motion`, ``gauge="initial"``), which leaves BV unchanged and keeps the model where
the localisation put it.

BV's minimum is flat in more than the gauge: its constraints are one-sided (a point inside every
bound, an interior point past a silhouette ray), so BV is zero on a whole region of poses around the
truth, about a beam gap (1°, ~2 cm at 1.2 m) wide, chiefly along a turn of one scan about the object.
Which point of it a solver returns depends on its path: ours first moves the positions with the
headings held (localisation's headings are the accurate part, §5.5.1: "For fixed orientations, the
objective function is a piecewise smooth quadratic function"), then frees every variable, damping
steps in units of the expected pose error (``pose_sigma_xy``, ``pose_sigma_theta``). On a porous object
(a chair's legs) the flat region is wide: BV alone let the headings of a circled red chair drift by
0.1–0.2 rad (5–10 cm pose errors). ``heading_prior`` (ours; 0 = the thesis's objective) adds
``(w Δθ_S / σ_θ)²`` per scan, a pull towards the localisation's headings, which §5.5.1 calls accurate;
``StructuralParams`` uses ``w = 0.01 m``, the sensor's precision: a heading one ``σ_θ`` off costs as
much as a 1 cm error vector.

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor Experience*,
PhD thesis, University of Texas at Austin, 2007, §5.3 (eq. 5.1–5.4), §5.5.1.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import optimize

from .errors import InputError, ParameterError
from .params import field, validate

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]
# two arrays computed when called: (Ja, Jb) or (H, g); a batch's functions take a mask of the pairs
# or problems wanted
Deferred = Callable[..., tuple[FloatArray, FloatArray]]

SOLVERS = ("lm", "nelder-mead")
INTERIOR_RULES = ("symmetric", "literal")
GAUGES = ("initial", "first")
_COINCIDENT = 1e-9  # m: two laser positions closer than this do not define a bearing


# --- parameters --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AlignParams:
    """How the error vectors are defined and how BV is minimised (§5.3, §5.5)."""

    # "lm" (ours: Levenberg–Marquardt, analytic Jacobian) or "nelder-mead" (the thesis's, §5.5)
    solver: str = field("lm", doc="optimiser: 'lm' (ours, fast) or 'nelder-mead' (the thesis's scipy "
                        "optimiser, §5.5)")
    # which side of S the interior error e_I,S,T uses (eq. 5.3); "symmetric" is our reading
    interior_rule: str = field(
        "symmetric", symbol="e_I", doc="eq. 5.3 side rule: 'symmetric' = right side when ψ_S(p_T) < "
        "RightBound_S, left side when ψ_S(p_T) > LeftBound_S, no interior error in between (ours); "
        "'literal' = left side whenever not the right side (the thesis's 'Otherwise' read literally)")
    # ours: the interior constraint is a likelihood argument ("Although this object shape is possible
    # ..., it is improbable", §5.3). It holds when T sees S's silhouette from another direction; from
    # nearly S's line of sight T's 1° beams land in S's one-beam sliver (between the object and bound
    # rays) about half the time. At the true poses of circling seed 1, 38-48 % of the active e_I with
    # lines of sight < 5° apart are nonzero (wheelchair, chairs and bins alike), 20-40 % at 5-10°,
    # under 6 % at 60-180°; on the wheelchair's models (many scans from a few bearings) they carried
    # 90-98 % of BV at the true poses, and minimising them moved scans 1-2 cm off
    interior_min_angle: float = field(
        0.0, unit="rad", lo=0.0, hi=math.pi,
        doc="e_I (eq. 5.3) only where the lines of sight of S and T to S's silhouette point (its "
            "RightObject or LeftObject endpoint) differ by at least this angle (0 = the thesis's e_I; "
            "StructuralParams uses 20° = 0.349 rad, ours): seen from nearly S's bearing, T's beams "
            "miss S's one-beam sliver about half the time, so no point of T there is not improbable")
    # ours: a bound beam whose return is nearer than the object's edge beam may hide the object
    skip_occluded_bounds: bool = field(
        True, doc="ignore (and count) a scan whose bound beam returns nearer than the adjacent object "
        "beam: something in front may hide part of the object, so the ray bounds nothing (ours; the "
        "thesis only ignores missing bounds)")
    # ours: the thesis only asks for the bound beams to exist; a porous object (a chair's legs, a
    # wheelchair's tubes) cut off by the edge of the field of view has a "bound" that passes through
    # a gap between its parts while more of it lies beyond the last beam
    bound_margin: int = field(
        0, unit="beams", lo=0, hi=10_000,
        doc="a scan is ignored (counted as lacking a bound) unless this many beams exist beyond each "
            "bound beam, so that the object's extent is seen to end inside the field of view (0 = the "
            "thesis's rule: the bound beam exists; StructuralParams uses 7 on porous objects, ours)")
    # where the aligned model is put (BV is invariant to it)
    gauge: str = field("initial", doc="'initial': the solution is moved by the rigid motion that best "
                       "fits the initial poses; 'first': the first usable scan keeps its initial pose")
    # m: weight of the headings against the positions in that fit
    gauge_heading_length: float = field(1.0, unit="m", lo=0.0, hi=100.0,
                                        doc="in the gauge fit a heading counts as a unit vector this long")
    # m, rad: "accurate orientations, but ... visible errors in translation" (§5.5.1)
    pose_sigma_xy: float = field(0.04, unit="m", symbol="σ_xy", lo=1e-6, hi=10.0,
                                 doc="expected error of the initial positions: Nelder–Mead's initial "
                                     "simplex step and the unit of the LM damping")
    pose_sigma_theta: float = field(0.0087, unit="rad", symbol="σ_θ", lo=1e-8, hi=1.0,
                                    doc="expected error of the initial headings (0.5°), likewise")
    # Nelder–Mead (the thesis's scipy optimiser)
    nm_maxfev_per_dim: int = field(400, unit="evaluations", lo=1, hi=1_000_000,
                                   doc="Nelder–Mead: BV evaluations allowed per free variable "
                                       "(scipy's default is 200)")
    nm_xatol: float = field(1e-5, unit="m, rad", lo=0.0, hi=1.0,
                            doc="Nelder–Mead: simplex size at convergence (largest change of any pose offset: m "
                                "for x, y, rad for θ)")
    nm_fatol: float = field(1e-10, unit="m²", lo=0.0, hi=1.0,
                            doc="Nelder–Mead: spread of BV (eq. 5.4) over the simplex at convergence")
    nm_adaptive: bool = field(False, doc="Nelder–Mead: scipy's dimension-adapted coefficients (Gao & Han "
                              "2012) instead of the classic ones the thesis's scipy had")
    # Levenberg–Marquardt (ours)
    lm_max_iterations: int = field(100, unit="iterations", lo=1, hi=100_000,
                                   doc="LM: iterations allowed per stage")
    lm_ftol: float = field(1e-10, lo=0.0, hi=1.0, doc="LM: stop when a step lowers BV by less than this "
                           "fraction")
    lm_translation_first: bool = field(True, doc="LM: first align the positions with the headings held "
                                       "(coarse), then every pose variable (fine)")
    lm_prior_weight: float = field(0.0, unit="m", lo=0.0, hi=1.0,
                                   doc="LM: adds (w·Δ/σ)² per pose variable to BV (eq. 5.4, m²), a weak pull "
                                       "towards the localisation poses that resolves BV's flat directions (ours; 0 = "
                                       "pure BV, the thesis's objective)")
    # ours: "This yields accurate orientations, but can suffer from visible errors in translation"
    # (§5.5.1). BV is flat along a turn of one scan about the object (zero on a region about a beam gap
    # wide); without a pull the solver stops wherever it first reaches the region's edge
    heading_prior: float = field(0.0, unit="m", lo=0.0, hi=1.0,
                                 doc="adds (w·Δθ/σ_θ)² per heading to BV: w is the error-vector length "
                                     "(m) that costs as much as a heading one σ_θ from its localisation "
                                     "value (0 = pure BV, the thesis's objective; both solvers)")

    def __post_init__(self) -> None:
        validate(self)
        name = type(self).__name__
        for key, valid in (("solver", SOLVERS), ("interior_rule", INTERIOR_RULES), ("gauge", GAUGES)):
            v = getattr(self, key)
            if v not in valid:
                raise ParameterError(f"{name}.{key} = {v!r} is unknown; valid: {', '.join(valid)}")


# --- scans and shape models --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Scan:
    """One scan of an object: ``S = (r_S, Supp_S)`` (§5.3).

    ``ranges``  (n,) float64, m, over every beam (+inf = no return);
    ``support`` (k,) int, the sorted beam indices that hit the object (k >= 1, finite ranges);
    ``angles``  (n,) float64, rad, the beam directions in the laser frame, strictly monotonic (either
    sense). Arrays are copied and made read-only.
    """

    ranges: FloatArray
    support: IntArray
    angles: FloatArray

    def __post_init__(self) -> None:
        r = np.array(self.ranges, dtype=np.float64).reshape(-1)
        a = np.array(self.angles, dtype=np.float64).reshape(-1)
        s = np.unique(np.asarray(self.support).reshape(-1)).astype(np.intp)
        if r.shape != a.shape:
            raise InputError(f"scan: {r.size} ranges but {a.size} beam angles")
        if r.size == 0:
            raise InputError("scan: no beams")
        if s.size == 0:
            raise InputError("scan: the support is empty (no beam hits the object)")
        if s[0] < 0 or s[-1] >= r.size:
            raise InputError(f"scan: support beam index {int(s[0] if s[0] < 0 else s[-1])} is outside "
                             f"0..{r.size - 1}")
        if not np.all(np.isfinite(r[s])) or np.any(r[s] < 0):
            bad = int(s[~(np.isfinite(r[s]) & (r[s] >= 0))][0])
            raise InputError(f"scan: support beam {bad} has range {r[bad]} (must be finite and >= 0)")
        if np.any(np.isnan(a)) or (a.size > 1 and not (np.all(np.diff(a) > 0) or np.all(np.diff(a) < 0))):
            raise InputError("scan: beam angles must be strictly monotonic")
        for arr in (r, a, s):
            arr.setflags(write=False)
        object.__setattr__(self, "ranges", r)
        object.__setattr__(self, "angles", a)
        object.__setattr__(self, "support", s)

    @classmethod
    def from_labels(cls, ranges: Any, labels: Any, entity_id: int, angles: Any) -> Scan:
        """The scan of entity ``entity_id`` from per-beam ``labels`` (as the simulator and the logs give)."""
        support = np.nonzero(np.asarray(labels).reshape(-1) == entity_id)[0]
        return cls(np.asarray(ranges, dtype=np.float64), support, np.asarray(angles, dtype=np.float64))

    @classmethod
    def from_fan(cls, ranges: Any, support: Any, angle_min: float, angle_increment: float) -> Scan:
        """A scan whose beam ``i`` points at ``angle_min + i · angle_increment`` (rad)."""
        r = np.asarray(ranges, dtype=np.float64)
        return cls(r, np.asarray(support), angle_min + angle_increment * np.arange(r.size, dtype=np.float64))

    @property
    def _sense(self) -> int:
        """+1 when the beam index grows counter-clockwise, -1 otherwise."""
        return 1 if self.angles.size < 2 or self.angles[1] > self.angles[0] else -1

    @property
    def left_object(self) -> int:
        """Beam index of ``LeftObject_S = max{θ ∈ Supp_S}`` (the most counter-clockwise support beam)."""
        return int(self.support[-1] if self._sense > 0 else self.support[0])

    @property
    def right_object(self) -> int:
        """Beam index of ``RightObject_S = min{θ ∈ Supp_S}``."""
        return int(self.support[0] if self._sense > 0 else self.support[-1])

    @property
    def left_bound(self) -> int | None:
        """Beam index of ``LeftBound_S = successor(LeftObject_S, Θ)``, None at the edge of the fan."""
        i = self.left_object + self._sense
        return i if 0 <= i < self.ranges.size else None

    @property
    def right_bound(self) -> int | None:
        """Beam index of ``RightBound_S = predecessor(RightObject_S, Θ)``, None at the edge of the fan."""
        i = self.right_object - self._sense
        return i if 0 <= i < self.ranges.size else None

    def unusable(self, skip_occluded_bounds: bool = True, bound_margin: int = 0) -> str:
        """Why BV ignores this scan: ``"no_bound"`` (a bound beam, or one of the ``bound_margin`` beams
        beyond it, lies outside the fan, or a bound beam has no reading), ``"occluded"`` (with
        ``skip_occluded_bounds``, see :meth:`bounds_occluded`), or ``""`` if it is usable."""
        if any(self.open_sides(bound_margin)) or self.bound_unread():
            return "no_bound"
        if skip_occluded_bounds and self.bounds_occluded():
            return "occluded"
        return ""

    def open_sides(self, bound_margin: int = 0) -> tuple[bool, bool]:
        """(left, right): whether that side's bound beam, or one of the ``bound_margin`` beams beyond
        it, lies outside the fan (the object runs on past the edge of the field of view there)."""
        n = self.ranges.size
        return tuple(not 0 <= edge + step * (1 + bound_margin) < n          # type: ignore[return-value]
                     for edge, step in ((self.left_object, self._sense), (self.right_object, -self._sense)))

    def one_side_open(self, skip_occluded_bounds: bool = True, bound_margin: int = 0) -> bool:
        """Whether the object runs on past exactly one edge of the fan (:meth:`open_sides`), the other
        side's bound present and, with ``skip_occluded_bounds``, not occluded: the scans that
        :func:`pack`'s ``open_edge`` keeps."""
        return sum(self.open_sides(bound_margin)) == 1 and not (skip_occluded_bounds and self.bounds_occluded())

    def bound_unread(self) -> bool:
        """Whether a bound beam has no reading (NaN: a bad reading ingested with ``bad_reading =
        "no_reading"``): nothing is known past that side, as with a bound outside the fan."""
        return any(b is not None and math.isnan(float(self.ranges[b])) for b in (self.left_bound, self.right_bound))

    def bounds_occluded(self) -> bool:
        """Whether a bound beam returns nearer than its neighbouring object beam (something in front)."""
        for b, o in ((self.left_bound, self.left_object), (self.right_bound, self.right_object)):
            if b is not None and self.ranges[b] < self.ranges[o]:
                return True
        return False

    def endpoints(self, pose: Any) -> FloatArray:
        """(k, 2) ``x_S(p)``: the support's endpoints from laser pose ``p = (x, y, θ)`` (m, m, rad)."""
        x, y, th = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
        r, a = self.ranges[self.support], self.angles[self.support] + th
        return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)


@dataclass(frozen=True, eq=False)
class ShapeModel:
    """``M = {(S, p_S)}``: scans of one object with the laser poses they were taken from (§5.3).

    ``poses`` is (m, 3) float64 ``(x, y, θ)`` in m and rad, one row per scan, in the model's frame
    (the map, for a model built from localisation poses). Read-only.
    """

    scans: tuple[Scan, ...]
    poses: FloatArray

    def __post_init__(self) -> None:
        scans = tuple(self.scans)
        p = np.array(self.poses, dtype=np.float64)
        if p.ndim == 1 and p.size == 3 and len(scans) == 1:
            p = p.reshape(1, 3)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != len(scans):
            raise InputError(f"shape model: {len(scans)} scans need ({len(scans)}, 3) poses, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise InputError("shape model: poses must be finite")
        if not all(isinstance(s, Scan) for s in scans):
            raise InputError("shape model: every scan must be a Scan")
        p.setflags(write=False)
        object.__setattr__(self, "scans", scans)
        object.__setattr__(self, "poses", p)

    def __len__(self) -> int:
        return len(self.scans)

    def endpoints(self) -> FloatArray:
        """(K, 2) every scan's object endpoints at its pose, concatenated in scan order (m)."""
        if not self.scans:
            return np.zeros((0, 2))
        return np.concatenate([s.endpoints(p) for s, p in zip(self.scans, self.poses)])

    def with_poses(self, poses: Any) -> ShapeModel:
        """The same scans at other poses."""
        return ShapeModel(self.scans, poses)

    def moved(self, motion: Any, centre: Any = (0.0, 0.0)) -> ShapeModel:
        """``t(N, p)``: every pose moved by the rigid motion ``motion`` (see :func:`apply_rigid_motion`)."""
        return ShapeModel(self.scans, apply_rigid_motion(self.poses, motion, centre))

    def union(self, other: ShapeModel) -> ShapeModel:
        """``M ∪ N``: the scans of both, self's first."""
        return ShapeModel(self.scans + other.scans, np.concatenate([self.poses, other.poses]).reshape(-1, 3))


# --- rigid motions and the gauge ---------------------------------------------------------------------

def _wrap(a: Any) -> Any:
    """Angle(s) wrapped into [-π, π)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def apply_rigid_motion(poses: Any, motion: Any, centre: Any = (0.0, 0.0)) -> FloatArray:
    """Poses (m, 3) moved by the rigid motion ``motion = (dx, dy, dθ)`` (m, m, rad) of the plane.

    A point ``q`` goes to ``R(dθ)(q − c) + c + (dx, dy)`` with ``c = centre``; a heading turns by ``dθ``.
    With ``c = 0`` this is the composition ``motion ⊕ pose`` (the thesis's ``t(N, p)``, eq. 5.5).
    """
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    dx, dy, dth = (float(v) for v in np.asarray(motion, dtype=np.float64).reshape(3))
    c = np.asarray(centre, dtype=np.float64).reshape(2)
    co, si = math.cos(dth), math.sin(dth)
    rel = P[:, :2] - c
    out = np.empty_like(P)
    out[:, 0] = co * rel[:, 0] - si * rel[:, 1] + c[0] + dx
    out[:, 1] = si * rel[:, 0] + co * rel[:, 1] + c[1] + dy
    out[:, 2] = _wrap(P[:, 2] + dth)
    return out


def compose_pose(a: Any, b: Any) -> FloatArray:
    """``a ⊕ b``: pose ``b`` (given in the frame of pose ``a``) in ``a``'s parent frame, (3,)."""
    a = np.asarray(a, dtype=np.float64).reshape(3)
    b = np.asarray(b, dtype=np.float64).reshape(3)
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(_wrap(a[2] + b[2]))])


def invert_pose(a: Any) -> FloatArray:
    """``⊖a``: the pose of the parent frame seen from pose ``a``, so that ``a ⊕ ⊖a = 0``, (3,)."""
    a = np.asarray(a, dtype=np.float64).reshape(3)
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], float(_wrap(-a[2]))])


def fit_rigid_motion(source: Any, target: Any, heading_length: float = 1.0) -> FloatArray:
    """The rigid motion ``(dx, dy, dθ)`` (about the origin) that best maps poses ``source`` onto ``target``.

    Least squares over the positions and over each heading taken as a vector ``heading_length`` m long:
    minimises ``Σ ‖R s_i + t − t_i‖² + L² Σ ‖R u(θ_i) − u(θ'_i)‖²`` (Kabsch in 2-D, closed form). Used for
    the gauge of the aligned model and to compare poses with the truth up to a common rigid offset.
    """
    S = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    if S.shape != T.shape or S.shape[0] == 0:
        raise InputError(f"fit_rigid_motion: poses of shapes {S.shape} and {T.shape} do not match")
    cs, ct = S[:, :2].mean(axis=0), T[:, :2].mean(axis=0)
    a, b = S[:, :2] - cs, T[:, :2] - ct
    L = float(heading_length)
    ua = L * np.stack([np.cos(S[:, 2]), np.sin(S[:, 2])], axis=1)
    ub = L * np.stack([np.cos(T[:, 2]), np.sin(T[:, 2])], axis=1)
    A, B = np.concatenate([a, ua]), np.concatenate([b, ub])
    dth = math.atan2(float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])), float(np.sum(A * B)))
    co, si = math.cos(dth), math.sin(dth)
    t = ct - np.array([co * cs[0] - si * cs[1], si * cs[0] + co * cs[1]])
    return np.array([t[0], t[1], dth])


def pose_errors(estimate: Any, truth: Any, heading_length: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """Per-pose position (m) and heading (rad) errors of ``estimate`` against ``truth`` (both (m, 3)),
    after removing the common rigid offset that :func:`fit_rigid_motion` finds between them."""
    E = np.asarray(estimate, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    moved = apply_rigid_motion(E, fit_rigid_motion(E, T, heading_length))
    return np.linalg.norm(moved[:, :2] - T[:, :2], axis=1), np.abs(_wrap(moved[:, 2] - T[:, 2]))


# --- packed scans --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PackedScans:
    """The usable scans of a model as padded arrays, for vectorised error evaluation.

    ``index`` (m,) the scans' positions in the model; ``r``, ``alpha`` (m, K) support ranges (m) and
    beam angles (rad, laser frame), padded; ``valid`` (m, K); ``lo``, ``ro``, ``lb``, ``rb`` (m,) the
    angles of LeftObject, RightObject, LeftBound, RightBound (rad); ``mid`` (m,) the middle of the
    object's extent, the branch cut of the bearings is opposite it. ``n_no_bound`` scans lacked a bound
    (object at the edge of the field of view), ``n_occluded`` had an occluded bound. ``open_l``,
    ``open_r`` (m,) or None (none): scans kept although that side runs on past the edge of the fan
    (:func:`pack`'s ``open_edge``); their bound there is unknown, ``lb``/``rb`` hold the object ray.
    """

    index: IntArray
    r: FloatArray
    alpha: FloatArray
    valid: BoolArray
    lo: FloatArray
    ro: FloatArray
    lb: FloatArray
    rb: FloatArray
    mid: FloatArray
    n_no_bound: int
    n_occluded: int
    open_l: BoolArray | None = None
    open_r: BoolArray | None = None

    @property
    def m(self) -> int:
        return int(self.index.size)

    @cached_property
    def silhouette_points(self) -> tuple[IntArray, IntArray]:
        """(m,) each scan's padded column of its RightObject and of its LeftObject endpoint (the least
        and the greatest valid beam angle): where ``interior_min_angle`` measures the lines of sight."""
        al = np.where(self.valid, self.alpha, np.nan)
        return np.nanargmin(al, axis=1), np.nanargmax(al, axis=1)


def pack(scans: tuple[Scan, ...] | list[Scan], skip_occluded_bounds: bool = True, bound_margin: int = 0,
         open_edge: Collection[int] = ()) -> PackedScans:
    """Select the usable scans (:meth:`Scan.unusable`: both bounds present with ``bound_margin``
    beams beyond them, optionally not occluded) and pad them.

    ``open_edge`` (ours, beyond the thesis): positions of scans kept even when one side runs on past
    the edge of the fan (:meth:`Scan.open_sides`; the other side's bound present and, with
    ``skip_occluded_bounds``, not occluded). :func:`block_errors` then takes no error vector that
    needs the unknown bound or silhouette of that side."""
    keep, no_bound, occluded = [], 0, 0
    opened: dict[int, tuple[bool, bool]] = {}
    for i, s in enumerate(scans):
        why = s.unusable(skip_occluded_bounds, bound_margin)
        if why and i in open_edge and s.one_side_open(skip_occluded_bounds, bound_margin):
            opened[i] = s.open_sides(bound_margin)
            keep.append(i)
        elif why == "no_bound":
            no_bound += 1
        elif why == "occluded":
            occluded += 1
        else:
            keep.append(i)
    m = len(keep)
    K = max((scans[i].support.size for i in keep), default=1)
    r, alpha = np.zeros((m, K)), np.zeros((m, K))
    valid = np.zeros((m, K), dtype=bool)
    lo, ro, lb, rb = (np.zeros(m) for _ in range(4))
    open_l, open_r = np.zeros(m, dtype=bool), np.zeros(m, dtype=bool)
    for j, i in enumerate(keep):
        s = scans[i]
        k = s.support.size
        r[j, :k], alpha[j, :k], valid[j, :k] = s.ranges[s.support], s.angles[s.support], True
        lo[j], ro[j] = s.angles[s.left_object], s.angles[s.right_object]
        open_l[j], open_r[j] = opened.get(i, (False, False))
        lb[j] = s.angles[s.left_object if open_l[j] else s.left_bound]     # type: ignore[index]
        rb[j] = s.angles[s.right_object if open_r[j] else s.right_bound]   # type: ignore[index]
    return PackedScans(np.asarray(keep, dtype=np.intp), r, alpha, valid, lo, ro, lb, rb, 0.5 * (lo + ro),
                       no_bound, occluded, *((open_l, open_r) if opened else (None, None)))


def all_pairs(m: int) -> tuple[IntArray, IntArray]:
    """Every ordered pair ``(a, b)``, ``a ≠ b``, of ``m`` scans: (m(m−1),) point owners and ray owners."""
    a, b = np.nonzero(~np.eye(m, dtype=bool))
    return a.astype(np.intp), b.astype(np.intp)


def endpoints_packed(pk: PackedScans, poses: FloatArray) -> FloatArray:
    """(m, K, 2) the endpoints ``x_S(p_S)`` of the packed scans at ``poses`` (m, 3); padding is junk."""
    return np.stack(_endpoints_xy(pk, poses), axis=-1)


def _endpoints_xy(pk: PackedScans, poses: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`endpoints_packed` as its x and y (m, K) each."""
    ang = poses[:, 2, None] + pk.alpha
    return poses[:, 0, None] + pk.r * np.cos(ang), poses[:, 1, None] + pk.r * np.sin(ang)


# --- the error vectors ---------------------------------------------------------------------------------

def _vec_to_ray_jac(w: FloatArray, phi: FloatArray, rel: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Jacobians (P, 2, 3) of ``vec(q, ray)`` with respect to the point owner's pose ``(x_a, y_a, θ_a)``
    and the ray owner's pose ``(x_b, y_b, θ_b)``, for ``q = pos_a + rel`` (``rel`` = q − pos_a turns
    with θ_a), ray origin ``pos_b`` and direction ``phi = θ_b + const``. ``w = q − pos_b``, all (P, 2).

    Beside the ray (``t = w·d > 0``) ``vec = −h n`` with ``h = w·n``, ``d = (cos φ, sin φ)``,
    ``n = (−sin φ, cos φ)``: ``∂vec/∂q = −n nᵀ``, ``∂vec/∂o = n nᵀ``, ``∂vec/∂φ = t n + h d``. Behind
    its origin ``vec = o − q``: ``∂vec/∂q = −I``, ``∂vec/∂o = I``, ``∂vec/∂φ = 0``.
    """
    c, s = np.cos(phi), np.sin(phi)
    d = np.stack([c, s], axis=-1)
    n = np.stack([-s, c], axis=-1)
    t = np.einsum("pi,pi->p", w, d)
    h = np.einsum("pi,pi->p", w, n)
    ahead = (t > 0)[:, None, None]
    nn = n[:, :, None] * n[:, None, :]
    dq = np.where(ahead, -nn, -np.eye(2)[None])                # ∂vec/∂q
    dphi = np.where(ahead[:, :, 0], t[:, None] * n + h[:, None] * d, 0.0)
    perp = np.stack([-rel[:, 1], rel[:, 0]], axis=-1)          # ∂q/∂θ_a
    Ja = np.concatenate([dq, np.einsum("pij,pj->pi", dq, perp)[:, :, None]], axis=2)
    Jb = np.concatenate([-dq, dphi[:, :, None]], axis=2)       # ∂vec/∂o = −∂vec/∂q
    return Ja, Jb


def _cross(phi: FloatArray, wx: FloatArray, wy: FloatArray) -> FloatArray:
    """``h = d × w`` for rays at angles ``phi`` (P,) and points ``w = q − o`` (P, K): the signed distance
    from the ray's line, > 0 counter-clockwise of it."""
    return wy * np.cos(phi)[:, None] - wx * np.sin(phi)[:, None]


def _along(phi: FloatArray, wx: FloatArray, wy: FloatArray) -> FloatArray:
    """``t = w·d``: how far along the ray (P,) the points (P, K) project."""
    return wx * np.cos(phi)[:, None] + wy * np.sin(phi)[:, None]


def _farthest_beyond(beyond: BoolArray, h: FloatArray, phi: FloatArray, wx: FloatArray, wy: FloatArray
                     ) -> tuple[IntArray, FloatArray]:
    """Per pair (row), the point of ``beyond`` (P, K) with the longest vector to the ray ``phi`` (P,),
    ``h² + min(t, 0)²`` with ``h`` (P, K) = :func:`_cross`, and its ``min(t, 0)``; point 0 and 0 in a row
    without such a point. Only the rows with one are computed: in an alignment most pairs have none."""
    P = beyond.shape[0]
    k, tk = np.zeros(P, dtype=np.intp), np.zeros(P)
    on = np.flatnonzero(beyond.any(axis=1))
    if on.size:
        sub = slice(None) if on.size == P else on
        t = np.minimum(_along(phi[sub], wx[sub], wy[sub]), 0.0)
        hs = h[sub]
        ks = np.argmax((hs * hs + t * t + 1.0) * beyond[sub], axis=1)    # masked-out points score 0
        k[on], tk[on] = ks, t[np.arange(on.size), ks]
    return k, tk


def block_errors(pk: PackedScans, poses: FloatArray, a: IntArray, b: IntArray, rule: str = "symmetric",
                 jacobian: bool = False, interior_min_angle: float = 0.0
                 ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """Error vectors between the points of scans ``a`` and the rays of scans ``b`` (:func:`_block_errors`),
    with their Jacobians if ``jacobian``."""
    E, jac = _split_block_errors(pk, poses, a, b, rule, jacobian, interior_min_angle)
    if jac is None:
        return E, None, None
    return (E, *jac())


def deferred_block_errors(pk: PackedScans, poses: FloatArray, a: IntArray, b: IntArray, rule: str = "symmetric",
                          interior_min_angle: float = 0.0) -> tuple[FloatArray, Deferred]:
    """:func:`block_errors`' ``E`` now, and a function that gives its ``(Ja, Jb)`` when called
    (``jac(keep)`` with a (P,) mask: those of the pairs kept, in order). A Levenberg–Marquardt step
    that is rejected never needs them (about a quarter of the steps of the models stage on a real
    log), and they come from the points this call selected, so they are the same numbers
    :func:`block_errors` would give."""
    E, jac = _split_block_errors(pk, poses, a, b, rule, True, interior_min_angle)
    assert jac is not None
    return E, jac


def _split_block_errors(pk: PackedScans, poses: FloatArray, a: IntArray, b: IntArray, rule: str,
                        jacobian: bool, interior_min_angle: float) -> tuple[FloatArray, Deferred | None]:
    """:func:`_block_errors`, and the Jacobians' function if ``jacobian``.

    Many pairs whose point scans differ much in width (a batch of localisations pads a model's narrow
    scans to the widest scan in view) are evaluated in two calls, the narrow ones padded only to
    their widest; the padding is masked out, so this changes nothing but the time (not with
    ``interior_min_angle``, which needs the ray scans' silhouette columns)."""
    P, K = a.size, pk.r.shape[1]
    if P * K >= _SPLIT_MIN_CELLS and interior_min_angle == 0:    # (that measures at b's widest columns)
        w = pk.valid.sum(axis=1)[a]
        ws = np.sort(w)
        # padded cells with the narrow group up to each candidate width, the rest at K
        cand = np.unique(ws)
        n_le = np.searchsorted(ws, cand, side="right")
        cells = n_le * cand + (P - n_le) * K
        k = int(np.argmin(cells))
        if cells[k] <= (1.0 - _SPLIT_MIN_SAVING) * P * K and n_le[k] < P:
            narrow = w <= cand[k]
            E = np.empty((P, 3, 2))
            parts: list[tuple[IntArray, _Selected]] = []
            for sel, width in ((np.flatnonzero(narrow), int(cand[k])), (np.flatnonzero(~narrow), K)):
                cut = pk if width == K else replace(pk, r=pk.r[:, :width], alpha=pk.alpha[:, :width],
                                                    valid=pk.valid[:, :width])
                E[sel], chosen = _block_errors(cut, poses, a[sel], b[sel], rule, jacobian, interior_min_angle)
                if chosen is not None:
                    parts.append((sel, chosen))
            if not jacobian:
                return E, None

            def merged(keep: BoolArray | None = None) -> tuple[FloatArray, FloatArray]:
                n = P if keep is None else int(np.count_nonzero(keep))
                Ja, Jb = np.empty((n, 3, 2, 3)), np.empty((n, 3, 2, 3))
                at = np.arange(P) if keep is None else np.cumsum(keep) - 1     # each pair's output row
                for sel, chosen in parts:
                    k = None if keep is None else keep[sel]
                    dst = at[sel] if k is None else at[sel[k]]
                    Ja[dst], Jb[dst] = chosen.jacobian(k)
                return Ja, Jb
            return E, merged
    E, chosen = _block_errors(pk, poses, a, b, rule, jacobian, interior_min_angle)
    return E, (chosen.jacobian if chosen is not None else None)


_SPLIT_MIN_CELLS = 20_000     # pairs × width below which one call costs less than two (seed-1 percepts:
_SPLIT_MIN_SAVING = 0.3       # the share of padded cells a split must save        6.0 s against 6.8 s)


@dataclass(frozen=True)
class _Selected:
    """The point :func:`_block_errors` selected for each of its 3P error vectors (rows ``j·P + p``,
    ``j`` = L, R, I): the point ``q`` (3P, 2), the ray's angle ``phi`` (3P,), whether the vector is
    there at all (``has``), and the pairs' ray and point owners' positions ``ob``, ``oa`` (P, 2)."""

    q: FloatArray
    phi: FloatArray
    has: BoolArray
    ob: FloatArray
    oa: FloatArray

    def jacobian(self, keep: BoolArray | None = None) -> tuple[FloatArray, FloatArray]:
        """``(Ja, Jb)`` (P, 3, 2, 3): the error vectors' derivatives with respect to the pairs' poses
        (with a (P,) mask ``keep``: of the pairs kept only, in order)."""
        P = self.ob.shape[0]
        if keep is not None:
            idx = np.flatnonzero(keep)
            rows = (np.arange(3)[:, None] * P + idx).ravel()
            return _Selected(self.q[rows], self.phi[rows], self.has[rows], self.ob[idx], self.oa[idx]).jacobian()
        # only the vectors that are there (about a quarter of them in an alignment); the rest are zero
        there = np.flatnonzero(self.has)
        pair = there % P
        q = self.q[there]
        ja, jb = np.zeros((3 * P, 2, 3)), np.zeros((3 * P, 2, 3))
        ja[there], jb[there] = _vec_to_ray_jac(q - self.ob[pair], self.phi[there], q - self.oa[pair])
        return ja.reshape(3, P, 2, 3).transpose(1, 0, 2, 3), jb.reshape(3, P, 2, 3).transpose(1, 0, 2, 3)


def _block_errors(pk: PackedScans, poses: FloatArray, a: IntArray, b: IntArray, rule: str = "symmetric",
                  jacobian: bool = False, interior_min_angle: float = 0.0) -> tuple[FloatArray, _Selected | None]:
    """Error vectors between the points of scans ``a`` and the rays of scans ``b`` (P pairs, ``a ≠ b``).

    Returns ``E`` (P, 3, 2), m: ``E[:, 0] = e_{L,a,b}`` and ``E[:, 1] = e_{R,a,b}`` (eq. 5.1–5.2: the
    longest vector from a point of ``x_a`` beyond ``b``'s left/right bound ray to that ray), and
    ``E[:, 2] = e_{I,b,a}`` (eq. 5.3: the interior error of ``S = b``, ``T = a``). With ``jacobian``,
    also the selected points, whose :meth:`_Selected.jacobian` gives ``Ja``, ``Jb`` (P, 3, 2, 3): the
    derivatives with respect to ``poses[a]`` and ``poses[b]`` (exact away from the kinks where the
    selected point or the active side changes).

    ``interior_min_angle`` (rad, ours; 0 = eq. 5.3) drops ``e_I`` where the lines of sight from ``b``'s
    and ``a``'s lasers to ``b``'s silhouette endpoint (at RightObject or LeftObject) differ by less.

    ``vec(q, ray)``, the shortest vector from ``q`` to a ray from ``o`` along ``d`` (left normal ``n``),
    is ``−(h n + min(t, 0) d)`` with ``t = (q − o)·d``, ``h = (q − o)·n``, and its squared length is
    ``h² + min(t, 0)²``. Bearings are compared through the signs of ``h``, not through angles: with
    ``δ = ψ_{p_b}(q) − mid_b`` taken in [−π, π) (the branch cut opposite b's object) and
    ``β = LeftBound_b − mid_b ∈ (0, π)``, ``δ > β`` holds exactly when ``q`` is counter-clockwise of
    both the left bound ray and the middle ray.
    """
    P = a.size
    rows = np.arange(P)
    ex, ey = _endpoints_xy(pk, poses)                           # (m, K) each
    ob, thb = poses[b, :2], poses[b, 2]
    wx, wy = ex[a] - ob[:, 0, None], ey[a] - ob[:, 1, None]     # (P, K): x_a − o_b
    va = pk.valid[a]
    phiL, phiR, phiM = thb + pk.lb[b], thb + pk.rb[b], thb + pk.mid[b]
    hM = _cross(phiM, wx, wy)

    # exterior (eq. 5.1–5.2): points beyond b's left (right) bound ray; the longest vector wins
    hL, hR = _cross(phiL, wx, wy), _cross(phiR, wx, wy)
    left = va & (hL > 0) & (hM > 0)
    right = va & (hR < 0) & (hM < 0)
    if pk.open_l is not None and pk.open_r is not None:    # no bound ray on a side cut by the fan's edge
        left &= ~pk.open_l[b][:, None]
        right &= ~pk.open_r[b][:, None]
    kL, tkL = _farthest_beyond(left, hL, phiL, wx, wy)
    kR, tkR = _farthest_beyond(right, hR, phiR, wx, wy)
    hasL, hasR = left[rows, kL], right[rows, kR]

    # interior (eq. 5.3) of S = b, T = a: on which side of b's bound rays does a's laser stand?
    dab = poses[a, :2] - ob
    cL = np.cos(phiL) * dab[:, 1] - np.sin(phiL) * dab[:, 0]
    cR = np.cos(phiR) * dab[:, 1] - np.sin(phiR) * dab[:, 0]
    cM = np.cos(phiM) * dab[:, 1] - np.sin(phiM) * dab[:, 0]
    rside = (cR < 0) & (cM < 0)                                 # ψ_{p_S}(p_T) < RightBound_S
    lside = ~rside if rule == "literal" else (cL > 0) & (cM > 0)
    active = (rside | lside) & (np.hypot(dab[:, 0], dab[:, 1]) > _COINCIDENT)
    if pk.open_l is not None and pk.open_r is not None:
        # S's silhouette on a cut side is unknown; T cut by the fan's edge may miss S's silhouette
        # for want of beams, not of alignment
        active &= ~np.where(rside, pk.open_r[b], pk.open_l[b]) & ~(pk.open_l[a] | pk.open_r[a])
    if interior_min_angle > 0:
        # ours: the angle at b's silhouette endpoint between the lines of sight of b and a
        iro, ilo = pk.silhouette_points
        ib = np.where(rside, iro[b], ilo[b])
        X_b = np.stack([ex[b, ib], ey[b, ib]], axis=-1)           # (P, 2)
        u1, u2 = ob - X_b, poses[a, :2] - X_b
        gam = np.abs(np.arctan2(u1[:, 0] * u2[:, 1] - u1[:, 1] * u2[:, 0], np.einsum("pi,pi->p", u1, u2)))
        active &= gam >= interior_min_angle
    phiI = thb + np.where(rside, pk.ro[b], pk.lo[b])
    # only the active pairs (about a third in the models stage) can have e_I: the rest keep point 0
    kI, hkI, tkI = np.zeros(P, dtype=np.intp), np.zeros(P), np.zeros(P)
    hasI = np.zeros(P, dtype=bool)
    on = np.flatnonzero(active)
    if on.size:
        sub = slice(None) if on.size == P else on
        wxs, wys, vas = wx[sub], wy[sub], va[sub]
        hI = _cross(phiI[sub], wxs, wys)
        tI = np.minimum(_along(phiI[sub], wxs, wys), 0.0)
        # W: points of x_T at or beyond S's object ray on that side (ψ ≤ RightObject, or ψ ≥ LeftObject)
        rs, hMs = rside[sub, None], hM[sub]
        beyond = (rs & (hI <= 0) & (hMs <= 0)) | (~rs & (hI >= 0) & (hMs >= 0))
        V = vas & ~beyond
        k = np.argmin(hI * hI + tI * tI + 1e30 * ~V, axis=1)
        j = np.arange(on.size)
        kI[on], hkI[on], tkI[on] = k, hI[j, k], tI[j, k]
        hasI[on] = ~(vas & beyond).any(axis=1) & V[j, k]

    # the three selected vectors (L, R, I) at once: rows j·P + p of (3P, ...) arrays
    has = np.concatenate([hasL, hasR, hasI])
    hk = np.concatenate([hL[rows, kL], hR[rows, kR], hkI]) * has
    tk = np.concatenate([tkL, tkR, tkI]) * has
    phi = np.concatenate([phiL, phiR, phiI])
    c, s = np.cos(phi), np.sin(phi)
    E = np.empty((P, 3, 2))
    E[:, :, 0] = (hk * s - tk * c).reshape(3, P).T             # −(h n + min(t, 0) d), n = (−s, c)
    E[:, :, 1] = (-hk * c - tk * s).reshape(3, P).T
    if not jacobian:
        return E, None
    k3 = np.concatenate([kL, kR, kI])
    a3 = np.tile(a, 3)
    q = np.stack([ex[a3, k3], ey[a3, k3]], axis=-1)             # (3P, 2)
    return E, _Selected(q, phi, has, ob, poses[a, :2])


@dataclass(frozen=True)
class ErrorVectors:
    """Every pairwise error vector of a shape model's usable scans (m, m, 2), m, indexed ``[S, T]``:
    ``e_L[S, T] = e_{L,S,T}``, ``e_R`` likewise, ``e_I[S, T] = e_{I,S,T}``; the diagonal is zero.
    ``index`` (m,) maps the usable scans to the model's scans."""

    e_L: FloatArray
    e_R: FloatArray
    e_I: FloatArray
    index: IntArray

    @property
    def bv(self) -> float:
        """``BV(M)`` (eq. 5.4), m²."""
        return float(np.sum(self.e_L ** 2) + np.sum(self.e_R ** 2) + np.sum(self.e_I ** 2))

    @property
    def max_exterior(self) -> float:
        """The largest ``‖e_L‖`` or ``‖e_R‖`` over all pairs, m (0 for fewer than two scans)."""
        if self.e_L.size == 0:
            return 0.0
        return float(max(np.max(np.linalg.norm(self.e_L, axis=-1)), np.max(np.linalg.norm(self.e_R, axis=-1))))


def error_vectors(model: ShapeModel, params: AlignParams | None = None) -> ErrorVectors:
    """The error vectors of eq. 5.1–5.3 between every ordered pair of the model's usable scans."""
    p = params or AlignParams()
    pk = pack(model.scans, p.skip_occluded_bounds, p.bound_margin)
    m = pk.m
    eL, eR, eI = (np.zeros((m, m, 2)) for _ in range(3))
    if m >= 2:
        a, b = all_pairs(m)
        E, _, _ = block_errors(pk, model.poses[pk.index], a, b, p.interior_rule,
                               interior_min_angle=p.interior_min_angle)
        eL[a, b], eR[a, b], eI[b, a] = E[:, 0], E[:, 1], E[:, 2]
    return ErrorVectors(eL, eR, eI, pk.index)


def boundary_violation(model: ShapeModel, params: AlignParams | None = None) -> float:
    """``BV(M)`` (eq. 5.4), m², over the model's usable scans."""
    return error_vectors(model, params).bv


def max_exterior_error(model: ShapeModel, params: AlignParams | None = None) -> float:
    """The largest exterior error ``max ‖e_L‖, ‖e_R‖`` over all pairs of usable scans, m (Fig. 5.5)."""
    return error_vectors(model, params).max_exterior


# --- alignment ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AlignResult:
    """The outcome of :func:`align`.

    ``model``: the aligned model (every scan; an ignored scan moves with the gauge only);
    ``used`` (n,) bool: the scans that took part; ``n_no_bound``, ``n_occluded``: scans ignored for a
    missing or an occluded bound; ``bv_before``, ``bv_after`` (m², eq. 5.4); ``max_exterior_before``,
    ``max_exterior_after`` (m); ``solver``; ``n_evaluations`` of BV or of the residuals; ``seconds``
    of wall time; ``converged`` and the optimiser's ``message``.
    """

    model: ShapeModel
    used: BoolArray
    n_no_bound: int
    n_occluded: int
    bv_before: float
    bv_after: float
    max_exterior_before: float
    max_exterior_after: float
    solver: str
    n_evaluations: int
    seconds: float
    converged: bool
    message: str


@dataclass(frozen=True)
class NormalLayout:
    """Where :func:`normal_equations` puts each pair's blocks: ``h_index`` into the flattened
    (3m, 3m) ``H`` (the a–a, b–b, a–b, b–a 3×3 blocks of every pair, in that order), ``g_index``
    into ``g`` (a's, then b's three rows). It depends on the pairs only, so an objective makes it once."""

    n: int
    h_index: IntArray
    g_index: IntArray


def normal_layout(a: IntArray, b: IntArray, m: int) -> NormalLayout:
    n = 3 * m
    u = np.arange(3)
    ia, ib = 3 * a[:, None] + u, 3 * b[:, None] + u             # (P, 3) rows of each pose
    h = [ia[:, :, None] * n + ia[:, None, :], ib[:, :, None] * n + ib[:, None, :],
         ia[:, :, None] * n + ib[:, None, :], ib[:, :, None] * n + ia[:, None, :]]
    return NormalLayout(n, np.concatenate([i.ravel() for i in h]), np.concatenate([ia.ravel(), ib.ravel()]))


def normal_equations(r: FloatArray, Ja: FloatArray, Jb: FloatArray, a: IntArray, b: IntArray, m: int,
                     layout: NormalLayout | None = None) -> tuple[FloatArray, FloatArray]:
    """``H = JᵀJ`` (3m, 3m) and ``g = Jᵀr`` (3m,) for residual blocks that each depend on two poses.

    ``r`` (P, R) residuals of pair ``p``; ``Ja``, ``Jb`` (P, R, 3) their derivatives with respect to
    ``poses[a[p]]`` and ``poses[b[p]]``. Assembled from 3×3 blocks with ``bincount`` (no dense
    Jacobian: it would have 6m(m−1) rows). ``layout``: :func:`normal_layout` of ``(a, b, m)``, if the
    caller keeps it. Each pair's products are summed over its R residuals in order (as
    ``einsum("pki,pkj->pij")`` sums them), so H and g do not depend on how they are computed. Pairs
    whose derivatives are all zero (about half of an alignment's: no error vector) add only zeros, so
    they are left out of the sums.
    """
    lay = layout if layout is not None else normal_layout(a, b, m)
    J = np.concatenate([Ja, Jb], axis=2)                       # (P, R, 6): both poses' columns
    h_index, g_index = lay.h_index, lay.g_index
    P = J.shape[0]
    on = np.flatnonzero(J.reshape(P, -1).any(axis=1))
    if on.size < P:
        J, r = J[on], r[on]
        h_index = h_index.reshape(4, P, 9)[:, on].ravel()
        g_index = g_index.reshape(2, P, 3)[:, on].ravel()
    B = J[:, 0, :, None] * J[:, 0, None, :]                    # (P, 6, 6) Σ_k J_kᵀ J_k, k in order
    G = J[:, 0, :] * r[:, 0, None]
    for k in range(1, J.shape[1]):
        B += J[:, k, :, None] * J[:, k, None, :]
        G += J[:, k, :] * r[:, k, None]
    ab = B[:, :3, 3:]
    vals = np.concatenate([B[:, :3, :3].ravel(), B[:, 3:, 3:].ravel(), ab.ravel(), np.swapaxes(ab, 1, 2).ravel()])
    H = np.bincount(h_index, vals, minlength=lay.n * lay.n).reshape(lay.n, lay.n)
    g = np.bincount(g_index, np.concatenate([G[:, :3].ravel(), G[:, 3:].ravel()]), minlength=lay.n)
    return H, g


@dataclass
class LMOutcome:
    """The outcome of :func:`levenberg_marquardt`: the minimiser ``x``, its ``cost`` ``F(x)``, the
    ``iterations`` and ``evaluations`` it took, whether it ``converged`` and why it stopped."""

    x: FloatArray
    cost: float
    iterations: int
    evaluations: int
    converged: bool
    message: str


def levenberg_marquardt(evaluate: Any, x0: FloatArray, scale: FloatArray, max_iterations: int = 100,
                        ftol: float = 1e-10, xtol: float = 1e-10, cost_floor: float = 1e-18) -> LMOutcome:
    """Minimise a sum of squares ``F(x) = ‖r(x)‖²`` by Levenberg–Marquardt on the normal equations.

    ``evaluate(x) -> (F, derivatives)`` with ``derivatives() -> (H, g)``, ``H = JᵀJ`` and ``g = Jᵀr``:
    they are asked for only at the start and where a step is accepted. Steps solve
    ``(H + λ D) δ = −g`` with ``D = diag(1 / scale²)``: the damping measures a step in units of
    ``scale`` (the expected error of each variable), so a damped step prefers the variables that are
    least certain. ``λ`` follows Nielsen's gain-ratio rule. Stops when ``F ≤ cost_floor``, when an
    accepted step lowers ``F`` by less than ``ftol·F``, when a step is shorter than ``xtol`` (in units
    of ``scale``), or after ``max_iterations``.

    References: K. Madsen, H. B. Nielsen, O. Tingleff, *Methods for Non-Linear Least Squares Problems*,
    2nd ed., IMM DTU, 2004, Algorithm 3.16.
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    D = 1.0 / np.asarray(scale, dtype=np.float64) ** 2
    F, derivatives = evaluate(x)
    H, g = derivatives()
    nev, lam, nu = 1, 1e-3 * float(np.max(np.diag(H) / D, initial=1e-12)), 2.0
    msg, ok = f"{max_iterations} iterations reached", False
    it = 0
    while it < max_iterations:
        it += 1
        if F <= cost_floor:
            msg, ok = "BV reached zero", True
            break
        try:
            delta = np.linalg.solve(H + lam * np.diag(D), -g)
        except np.linalg.LinAlgError:
            lam, nu = lam * nu, nu * 2.0
            continue
        if float(np.sqrt(np.sum(delta * delta * D))) < xtol:
            msg, ok = "step below xtol", True
            break
        F1, derivatives = evaluate(x + delta)
        nev += 1
        predicted = float(-g @ delta + lam * np.sum(D * delta * delta))
        rho = (F - F1) / predicted if predicted > 0 else -1.0
        if rho > 0:
            x, gain = x + delta, F - F1
            F, (H, g) = F1, derivatives()
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if gain <= ftol * (F + gain):
                msg, ok = "relative reduction below ftol", True
                break
        else:
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e16:
                msg, ok = "no descent direction (λ overflow)", True
                break
    return LMOutcome(x, F, it, nev, ok, msg)


class _Objective:
    """BV (eq. 5.4) and its normal equations as functions of offsets ``x`` (3(m−1),) from the initial
    poses of every usable scan but the anchor (the first, held fixed: the gauge)."""

    def __init__(self, pk: PackedScans, poses0: FloatArray, rule: str, interior_min_angle: float = 0.0) -> None:
        self.pk, self.poses0, self.rule = pk, poses0, rule
        self.min_angle = interior_min_angle
        self.a, self.b = all_pairs(pk.m)
        self.layout = normal_layout(self.a, self.b, pk.m)
        self.nfev = 0

    def poses(self, x: FloatArray) -> FloatArray:
        P = self.poses0.copy()
        P[1:] += x.reshape(-1, 3)
        return P

    def residuals(self, x: FloatArray) -> FloatArray:
        """(6·m(m−1),) the stacked error vectors."""
        self.nfev += 1
        E, _, _ = block_errors(self.pk, self.poses(x), self.a, self.b, self.rule,
                               interior_min_angle=self.min_angle)
        return E.reshape(-1)

    def bv(self, x: FloatArray) -> float:
        r = self.residuals(x)
        return float(r @ r)

    def normal(self, x: FloatArray, free: BoolArray | None = None, prior: FloatArray | None = None
               ) -> tuple[float, Deferred]:
        """``(BV, derivatives)`` with ``derivatives() -> (H, g)`` over the free variables (mask over
        ``x``), computed when called (:func:`levenberg_marquardt`); ``prior`` adds ``Σ (prior_i x_i)²``."""
        self.nfev += 1
        E, jac = deferred_block_errors(self.pk, self.poses(x), self.a, self.b, self.rule, self.min_angle)
        P = self.a.size
        r = E.reshape(P, 6)
        F = float(np.sum(r * r))
        if prior is not None:
            F += float(np.sum((prior * x) ** 2))

        def derivatives() -> tuple[FloatArray, FloatArray]:
            Ja, Jb = jac()
            H, g = normal_equations(r, Ja.reshape(P, 6, 3), Jb.reshape(P, 6, 3), self.a, self.b, self.pk.m,
                                    self.layout)
            H, g = H[3:, 3:], g[3:]                               # the anchor is fixed
            if prior is not None:
                H = H + np.diag(prior ** 2)
                g = g + prior ** 2 * x
            if free is not None:
                H, g = H[np.ix_(free, free)], g[free]
            return H, g
        return F, derivatives


def _solve_lm(obj: _Objective, p: AlignParams) -> tuple[FloatArray, bool, str]:
    """Ours: Levenberg–Marquardt with the analytic Jacobian, headings first held at their localisation
    values (for fixed orientations BV is piecewise quadratic in the positions, §5.5.1), then free.

    The normal equations are assembled from 3×3 blocks (:func:`normal_equations`), so an iteration
    costs one error evaluation and a (3m−3)² solve. scipy's ``least_squares`` (trf) on the same
    residuals and Jacobian needs as many iterations but takes an SVD of the dense 6m(m−1) × 3(m−1)
    Jacobian in each: 24 scans, 0.13 s per iteration here against 8 ms.
    """
    m = obj.pk.m
    scale = np.tile([p.pose_sigma_xy, p.pose_sigma_xy, p.pose_sigma_theta], m - 1)
    prior = _prior(p, m)
    x = np.zeros(3 * (m - 1))
    stages = [np.tile([True, True, False], m - 1)] if p.lm_translation_first else []
    stages.append(np.ones(3 * (m - 1), dtype=bool))
    ok, msgs = True, []
    for free in stages:
        def evaluate(z: FloatArray, free: BoolArray = free, x: FloatArray = x
                     ) -> tuple[float, Deferred]:
            full = x.copy()
            full[free] = z
            return obj.normal(full, free, prior)
        out = levenberg_marquardt(evaluate, x[free], scale[free], p.lm_max_iterations, p.lm_ftol)
        x = x.copy()
        x[free] = out.x
        ok, msgs = ok and out.converged, msgs + [f"{out.message} after {out.iterations} iterations"]
    return x, ok, "; ".join(msgs)


def _prior(p: AlignParams, m: int) -> FloatArray | None:
    """(3(m−1),) the weights ``c`` of the prior term ``Σ (c_i x_i)²`` on the pose offsets, or None:
    ``lm_prior_weight / σ`` on every variable, and ``heading_prior / σ_θ`` on the headings."""
    if p.lm_prior_weight <= 0 and p.heading_prior <= 0:
        return None
    scale = np.tile([p.pose_sigma_xy, p.pose_sigma_xy, p.pose_sigma_theta], m - 1)
    c2 = (p.lm_prior_weight / scale) ** 2
    c2[2::3] += (p.heading_prior / p.pose_sigma_theta) ** 2
    return np.sqrt(c2)


def _solve_nm(obj: _Objective, p: AlignParams) -> tuple[FloatArray, bool, str]:
    """The thesis's optimiser (§5.5): scipy's Nelder–Mead over every free pose offset (on BV plus the
    same prior terms as LM when they are set)."""
    n = 3 * (obj.pk.m - 1)
    x0 = np.zeros(n)
    steps = np.tile([p.pose_sigma_xy, p.pose_sigma_xy, p.pose_sigma_theta], obj.pk.m - 1)
    simplex = np.vstack([x0, np.diag(steps)])
    prior = _prior(p, obj.pk.m)
    fun = obj.bv if prior is None else (lambda x: obj.bv(x) + float(np.sum((prior * x) ** 2)))
    sol = optimize.minimize(fun, x0, method="Nelder-Mead",
                            options={"initial_simplex": simplex, "xatol": p.nm_xatol, "fatol": p.nm_fatol,
                                     "maxfev": p.nm_maxfev_per_dim * n, "maxiter": p.nm_maxfev_per_dim * n,
                                     "adaptive": p.nm_adaptive})
    return np.asarray(sol.x), bool(sol.success), str(sol.message)


def align(model: ShapeModel, params: AlignParams | None = None) -> AlignResult:
    """Minimise ``BV(M)`` (eq. 5.4) over the poses of the model's usable scans, from their given poses.

    Fewer than two usable scans leave the model as it is. See the module docstring for the gauge.
    """
    p = params or AlignParams()
    t0 = time.perf_counter()
    pk = pack(model.scans, p.skip_occluded_bounds, p.bound_margin)
    used = np.zeros(len(model), dtype=bool)
    used[pk.index] = True
    poses_all = model.poses.copy()
    if pk.m < 2:
        ev = error_vectors(model, p)
        return AlignResult(model, used, pk.n_no_bound, pk.n_occluded, ev.bv, ev.bv, ev.max_exterior,
                           ev.max_exterior, p.solver, 0, time.perf_counter() - t0, True,
                           "fewer than two usable scans: nothing to align")
    poses0 = poses_all[pk.index]
    obj = _Objective(pk, poses0, p.interior_rule, p.interior_min_angle)
    r0 = obj.residuals(np.zeros(3 * (pk.m - 1)))
    bv0, mx0 = float(r0 @ r0), _max_ext(r0)
    x, ok, msg = (_solve_lm if p.solver == "lm" else _solve_nm)(obj, p)
    r1 = obj.residuals(x)
    bv1, mx1 = float(r1 @ r1), _max_ext(r1)
    if bv1 > bv0:  # never return worse than the start
        x, bv1, mx1 = np.zeros_like(x), bv0, mx0
    solved = obj.poses(x)
    poses_all[pk.index] = solved
    if p.gauge == "initial":
        g = fit_rigid_motion(solved, poses0, p.gauge_heading_length)
        poses_all = apply_rigid_motion(poses_all, g)
    return AlignResult(model.with_poses(poses_all), used, pk.n_no_bound, pk.n_occluded, bv0, bv1, mx0, mx1,
                       p.solver, obj.nfev, time.perf_counter() - t0, ok, msg)


def _max_ext(res: FloatArray) -> float:
    """The largest exterior error in a stacked (P·6,) residual vector."""
    E = res.reshape(-1, 3, 2)
    return float(np.max(np.linalg.norm(E[:, :2], axis=-1))) if E.size else 0.0
