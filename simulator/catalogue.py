"""The movable-object catalogue: the ten objects of the thesis as outline parts at laser height.

The catalogue lives in ``data/objects.toml`` (one ``[[object]]`` table per object, documented in the
file). Each outline is the object's cross-section 40 cm above the floor, where the thesis's laser
scanned (Modayil thesis, §5.5, Fig. 5.4), in the object's body frame (m, +x is the object's front).
Porous objects (chairs, the wheelchair) are several small parts with gaps that beams pass through.

The convex hull of an outline is what the thesis measures for recognition (§5.3: "hull(M)", its area
and perimeter, Table 5.1); :attr:`ObjectModel.hull_area` and :attr:`ObjectModel.hull_perimeter` give it
for the true outline, and :func:`load_reference_table_5_1` reads the thesis's real-robot values.

Every problem with either file is a one-line :class:`stages.errors.InputError` naming the file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from stages.data_files import DATA_DIR
from stages.errors import InputError
from stages.params import load_toml

from .geometry import FloatArray, Part, Shapes, hull_area_perimeter, parts_sample_points

DEFAULT_CATALOGUE = DATA_DIR / "objects.toml"
DEFAULT_TABLE_5_1 = DATA_DIR / "reference" / "table_5_1.toml"

KINDS = ("bin", "chair", "ball", "box", "robot", "wheelchair")
PART_TYPES = ("poly", "circle")
MAX_POLY_VERTS = 24          # the ray caster's cost grows with the number of segments
FRICTION_RANGE = (0.0, 2.0)  # open interval of the Coulomb coefficient μ

_OBJECT_KEYS = {"name", "kind", "description", "mass", "friction", "porous", "parts"}
_PART_KEYS = {"poly": {"type", "verts"}, "circle": {"type", "center", "r"}}
_REFERENCE_KEYS = ("area_cm2", "area_sigma_cm2", "perimeter_cm", "perimeter_sigma_cm")
_SAMPLE_STEP = 0.005         # m, spacing of boundary samples (as in geometry.parts_sample_points)


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One movable object of the catalogue.

    ``mass`` in kg; ``friction`` is the floor's Coulomb coefficient μ; ``porous`` says beams pass
    between its parts; ``parts`` is its cross-section at laser height in the body frame (m).
    Equality is identity (the parts hold numpy arrays).
    """

    name: str
    kind: str
    description: str
    mass: float
    friction: float
    porous: bool
    parts: tuple[Part, ...]

    def shapes(self, pose: tuple[float, float, float] | FloatArray, entity_id: int) -> Shapes:
        """The outline placed at ``pose = (x, y, theta)`` (m, m, rad), tagged with ``entity_id`` (>= 1)."""
        if entity_id < 1:
            raise ValueError(f"a movable object's entity id must be >= 1, got {entity_id}")
        return Shapes.from_parts(list(self.parts), pose, entity_id)

    def hull_points(self) -> FloatArray:
        """(K, 2) points densely sampled on every part's boundary (m, body frame).

        Circles are sampled as in :func:`geometry.parts_sample_points`; polygon edges are sampled at
        the same spacing (the extra points lie on the edges, so the hull is unchanged).
        """
        return self._hull_points

    @property
    def hull_area(self) -> float:
        """Area of the outline's convex hull (m²)."""
        return self._hull[0]

    @property
    def hull_perimeter(self) -> float:
        """Perimeter of the outline's convex hull (m)."""
        return self._hull[1]

    @property
    def radius(self) -> float:
        """Bounding radius: the largest distance of any part's boundary from the body origin (m)."""
        return self._radius

    def outline(self) -> FloatArray:
        """(K, 2) the convex hull's vertices in counter-clockwise order (m, body frame), for drawing.

        Closed implicitly, as a ``Part.poly`` is: the last vertex joins the first (not repeated).
        """
        return self._outline.copy()

    # --- cached geometry ---------------------------------------------------------------------------

    @cached_property
    def _hull_points(self) -> FloatArray:
        pts = [parts_sample_points(list(self.parts), step=_SAMPLE_STEP)]
        for p in self.parts:
            if p.kind == "poly":
                assert p.verts is not None
                a, b = p.verts, np.roll(p.verts, -1, axis=0)
                for pa, pb in zip(a, b):
                    n = int(np.ceil(np.linalg.norm(pb - pa) / _SAMPLE_STEP))
                    if n > 1:
                        t = np.linspace(0.0, 1.0, n, endpoint=False)[1:, None]
                        pts.append(pa + t * (pb - pa))
        out = np.concatenate(pts)
        out.setflags(write=False)
        return out

    @cached_property
    def _hull(self) -> tuple[float, float]:
        return hull_area_perimeter(parts_sample_points(list(self.parts), step=_SAMPLE_STEP))

    @cached_property
    def _outline(self) -> FloatArray:
        from scipy.spatial import ConvexHull

        pts = self._hull_points
        return np.asarray(pts[ConvexHull(pts).vertices], dtype=np.float64)  # CCW in 2-D

    @cached_property
    def _radius(self) -> float:
        r = 0.0
        for p in self.parts:
            if p.kind == "circle":
                assert p.center is not None
                r = max(r, float(np.linalg.norm(p.center)) + p.radius)
            else:
                assert p.verts is not None
                r = max(r, float(np.max(np.linalg.norm(p.verts, axis=1))))
        return r


# --- loading ----------------------------------------------------------------------------------------

def load_catalogue(path: str | Path | None = None) -> dict[str, ObjectModel]:
    """Read and validate the object catalogue (default ``data/objects.toml``), keyed by name.

    Checks unique names, known kinds and part types, no unknown keys, convex polygons of at most
    :data:`MAX_POLY_VERTS` vertices, positive masses and radii, friction in (0, 2).
    Raises :class:`InputError` (one line, naming the file, the object and the problem).
    """
    p = Path(path) if path is not None else DEFAULT_CATALOGUE
    doc = load_toml(p)
    extra = sorted(set(doc) - {"object"})
    if extra:
        raise InputError(f"{p}: unknown top-level key(s) {', '.join(extra)}; expected [[object]] tables")
    objs = doc.get("object")
    if not isinstance(objs, list) or not objs:
        raise InputError(f"{p}: no [[object]] tables")
    out: dict[str, ObjectModel] = {}
    for i, raw in enumerate(objs):
        model = _parse_object(p, i, raw)
        if model.name in out:
            raise InputError(f"{p}: object '{model.name}': duplicate name")
        out[model.name] = model
    return out


def load_reference_table_5_1(path: str | Path | None = None) -> dict[str, dict[str, float]]:
    """The thesis's Table 5.1 (real-robot hull area and perimeter), keyed by object name.

    Each value holds ``area_cm2``, ``area_sigma_cm2`` (cm²), ``perimeter_cm``, ``perimeter_sigma_cm``
    (cm). Default file ``data/reference/table_5_1.toml``. Raises :class:`InputError` naming the file.
    """
    p = Path(path) if path is not None else DEFAULT_TABLE_5_1
    doc = load_toml(p)
    if not doc:
        raise InputError(f"{p}: no objects")
    out: dict[str, dict[str, float]] = {}
    for name, row in doc.items():
        if not isinstance(row, dict):
            raise InputError(f"{p}: '{name}' must be a table of {', '.join(_REFERENCE_KEYS)}")
        missing = [k for k in _REFERENCE_KEYS if k not in row]
        unknown = sorted(set(row) - set(_REFERENCE_KEYS))
        if missing or unknown:
            raise InputError(f"{p}: '{name}': missing {missing or 'nothing'}, unknown {unknown or 'nothing'}; "
                             f"expected {', '.join(_REFERENCE_KEYS)}")
        vals: dict[str, float] = {}
        for k in _REFERENCE_KEYS:
            v = row[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise InputError(f"{p}: '{name}'.{k} = {v!r} is not a finite non-negative number")
            vals[k] = float(v)
        if vals["area_cm2"] <= 0 or vals["perimeter_cm"] <= 0:
            raise InputError(f"{p}: '{name}': area and perimeter must be positive")
        out[name] = vals
    return out


def _parse_object(p: Path, i: int, raw: Any) -> ObjectModel:
    where = f"{p}: object #{i + 1}"
    if not isinstance(raw, dict):
        raise InputError(f"{where}: must be a table")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise InputError(f"{where}: 'name' must be a non-empty string")
    where = f"{p}: object '{name}'"
    missing = sorted(_OBJECT_KEYS - set(raw))
    if missing:
        raise InputError(f"{where}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(raw) - _OBJECT_KEYS)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: {', '.join(sorted(_OBJECT_KEYS))}")
    kind = raw["kind"]
    if kind not in KINDS:
        raise InputError(f"{where}: unknown kind {kind!r}; valid: {', '.join(KINDS)}")
    description = raw["description"]
    if not isinstance(description, str) or "\n" in description:
        raise InputError(f"{where}: 'description' must be a one-line string")
    mass = _number(where, "mass", raw["mass"])
    if mass <= 0:
        raise InputError(f"{where}: mass = {mass} kg must be positive")
    friction = _number(where, "friction", raw["friction"])
    lo, hi = FRICTION_RANGE
    if not lo < friction < hi:
        raise InputError(f"{where}: friction = {friction} is outside ({lo}, {hi})")
    porous = raw["porous"]
    if not isinstance(porous, bool):
        raise InputError(f"{where}: 'porous' must be true or false, got {porous!r}")
    parts_raw = raw["parts"]
    if not isinstance(parts_raw, list) or not parts_raw:
        raise InputError(f"{where}: 'parts' must be a non-empty array of inline tables")
    parts = tuple(_parse_part(f"{where}: part {j + 1}", q) for j, q in enumerate(parts_raw))
    return ObjectModel(name=name, kind=kind, description=description, mass=mass, friction=friction,
                       porous=porous, parts=parts)


def _parse_part(where: str, raw: Any) -> Part:
    if not isinstance(raw, dict):
        raise InputError(f"{where}: must be an inline table {{ type = ..., ... }}")
    typ = raw.get("type")
    if typ not in PART_TYPES:
        raise InputError(f"{where}: unknown part type {typ!r}; valid: {', '.join(PART_TYPES)}")
    keys = _PART_KEYS[typ]
    missing, unknown = sorted(keys - set(raw)), sorted(set(raw) - keys)
    if missing or unknown:
        raise InputError(f"{where}: a {typ} needs exactly the keys {', '.join(sorted(keys))}"
                         f" (missing: {', '.join(missing) or 'none'}; unknown: {', '.join(unknown) or 'none'})")
    if typ == "circle":
        center = xy_pairs(where, "center", [raw["center"]])[0]
        r = _number(where, "r", raw["r"])
        if r <= 0:
            raise InputError(f"{where}: circle radius r = {r} m must be positive")
        return Part.circle(center, r)
    verts = xy_pairs(where, "verts", raw["verts"])
    if not 3 <= len(verts) <= MAX_POLY_VERTS:
        raise InputError(f"{where}: a polygon needs 3 to {MAX_POLY_VERTS} vertices, got {len(verts)}")
    problem = convexity_problem(verts)
    if problem:
        raise InputError(f"{where}: polygon is not convex ({problem})")
    return Part.poly(verts)


def convexity_problem(verts: FloatArray, tol: float = 1e-12) -> str | None:
    """Why the closed polygon ``verts`` (K, 2) is not strictly convex and simple, or None if it is.

    Either orientation is accepted. Repeated vertices, collinear vertices, turns of both signs and
    polygons that wind more than once are problems.
    """
    v = np.asarray(verts, dtype=np.float64)
    e = np.roll(v, -1, axis=0) - v                      # edge i: v[i] -> v[i+1]
    lengths = np.linalg.norm(e, axis=1)
    if np.any(lengths <= tol):
        k = int(np.argmax(lengths <= tol))
        return f"vertex {k + 1} repeats the next one"
    e_prev = np.roll(e, 1, axis=0)                      # edge arriving at vertex i
    cross = e_prev[:, 0] * e[:, 1] - e_prev[:, 1] * e[:, 0]
    scale = tol * float(np.max(lengths)) ** 2
    sign = 1.0 if float(np.sum(cross)) > 0 else -1.0
    bad = np.nonzero(sign * cross <= scale)[0]
    if bad.size:
        k = int(bad[0])
        turn = "is collinear with its neighbours" if abs(cross[k]) <= scale else "turns the wrong way"
        return f"vertex {k + 1} {turn}"
    turning = float(np.sum(np.arctan2(cross, np.einsum("ij,ij->i", e_prev, e))))
    if abs(abs(turning) - 2 * math.pi) > 1e-6:
        return f"it winds {abs(turning) / (2 * math.pi):.0f} times (self-intersecting)"
    return None


def _number(where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where}: '{key}' must be a finite number, got {v!r}")
    return float(v)


def xy_pairs(where: str, key: str, v: Any) -> FloatArray:
    """``v`` as (n, 2) float64 when it is a list of [x, y] pairs of finite numbers (m), else
    :class:`InputError` naming ``where`` and ``key`` (the catalogue's and the scenarios' checks)."""
    ok = isinstance(v, list) and all(
        isinstance(q, list) and len(q) == 2
        and all(not isinstance(c, bool) and isinstance(c, (int, float)) and math.isfinite(c) for c in q)
        for q in v)
    if not ok:
        raise InputError(f"{where}: '{key}' must be [x, y] pairs of finite numbers (m)")
    return np.asarray(v, dtype=np.float64).reshape(-1, 2)
