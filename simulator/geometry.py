"""Planar geometry shared by the simulator: poses, outline parts and the flat shape arrays the
ray caster reads.

Conventions: SI units, radians, poses are ``(x, y, theta)`` with theta measured counter-clockwise
from the map's x axis. Entity ids follow the beam-label convention of the logs: ``0`` is the static
world (walls, furniture), ``-1`` means no return, ``k >= 1`` is a movable object, pedestrian or
other robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int32]

STATIC_ID = 0
NO_RETURN_ID = -1


@dataclass(frozen=True)
class Part:
    """One rigid piece of an outline, in its body's frame.

    ``kind == "poly"``: ``verts`` is a (K, 2) array of a *closed* polygon's vertices in
    counter-clockwise order (the last edge joins the last vertex to the first); convex for bodies
    that take part in physics. ``kind == "segment"``: ``verts`` is (2, 2), an open line segment
    (a wall). ``kind == "circle"``: ``center`` (2,) and ``radius`` in m (a chair leg, a wheel).
    """

    kind: Literal["poly", "segment", "circle"]
    verts: FloatArray | None = None
    center: FloatArray | None = None
    radius: float = 0.0

    @staticmethod
    def poly(verts: FloatArray | list[list[float]]) -> Part:
        v = np.asarray(verts, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            raise ValueError(f"a polygon needs (K>=3, 2) vertices, got shape {v.shape}")
        if polygon_signed_area(v) < 0:
            v = v[::-1].copy()
        return Part("poly", verts=v)

    @staticmethod
    def segment(a: list[float] | FloatArray, b: list[float] | FloatArray) -> Part:
        return Part("segment", verts=np.array([a, b], dtype=np.float64))

    @staticmethod
    def circle(center: list[float] | FloatArray, radius: float) -> Part:
        if radius <= 0:
            raise ValueError(f"a circle needs a positive radius, got {radius}")
        return Part("circle", center=np.asarray(center, dtype=np.float64), radius=float(radius))


@dataclass(frozen=True)
class Shapes:
    """Flat arrays of every segment and circle in the map frame, each tagged with its entity id.

    ``seg_a``, ``seg_b``: (N, 2) end points; ``seg_id``: (N,) int32.
    ``circ_c``: (M, 2) centres; ``circ_r``: (M,) radii in m; ``circ_id``: (M,) int32.
    """

    seg_a: FloatArray
    seg_b: FloatArray
    seg_id: IntArray
    circ_c: FloatArray
    circ_r: FloatArray
    circ_id: IntArray

    @staticmethod
    def empty() -> Shapes:
        z2 = np.zeros((0, 2))
        return Shapes(z2, z2.copy(), np.zeros(0, np.int32), z2.copy(), np.zeros(0), np.zeros(0, np.int32))

    @staticmethod
    def concat(parts: list[Shapes]) -> Shapes:
        if not parts:
            return Shapes.empty()
        return Shapes(
            np.concatenate([p.seg_a for p in parts]).reshape(-1, 2),
            np.concatenate([p.seg_b for p in parts]).reshape(-1, 2),
            np.concatenate([p.seg_id for p in parts]).astype(np.int32),
            np.concatenate([p.circ_c for p in parts]).reshape(-1, 2),
            np.concatenate([p.circ_r for p in parts]),
            np.concatenate([p.circ_id for p in parts]).astype(np.int32),
        )

    @staticmethod
    def from_parts(parts: list[Part], pose: tuple[float, float, float] | FloatArray,
                   entity_id: int) -> Shapes:
        """Place body-frame ``parts`` at ``pose`` and tag them with ``entity_id``."""
        a_list, b_list, c_list, r_list = [], [], [], []
        for p in parts:
            if p.kind == "circle":
                assert p.center is not None
                c_list.append(transform_points(p.center[None, :], pose))
                r_list.append(p.radius)
            else:
                assert p.verts is not None
                v = transform_points(p.verts, pose)
                if p.kind == "segment":
                    a_list.append(v[:1])
                    b_list.append(v[1:2])
                else:
                    a_list.append(v)
                    b_list.append(np.roll(v, -1, axis=0))
        seg_a = np.concatenate(a_list) if a_list else np.zeros((0, 2))
        seg_b = np.concatenate(b_list) if b_list else np.zeros((0, 2))
        circ_c = np.concatenate(c_list) if c_list else np.zeros((0, 2))
        return Shapes(seg_a, seg_b, np.full(len(seg_a), entity_id, np.int32),
                      circ_c, np.asarray(r_list, dtype=np.float64), np.full(len(circ_c), entity_id, np.int32))


def moved(local: Shapes, pose: tuple[float, float, float] | FloatArray) -> Shapes:
    """A body-frame :class:`Shapes` placed at ``pose`` (same ids, radii)."""
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    R = np.array([[c, s], [-s, c]])  # transposed rotation: points are rows
    t = np.array([float(pose[0]), float(pose[1])])
    return Shapes(local.seg_a @ R + t, local.seg_b @ R + t, local.seg_id,
                  local.circ_c @ R + t, local.circ_r, local.circ_id)


def rotation(theta: float) -> FloatArray:
    """2×2 rotation matrix of angle ``theta`` (rad)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def transform_points(points: FloatArray, pose: tuple[float, float, float] | FloatArray) -> FloatArray:
    """Map (K, 2) body-frame points into the frame in which ``pose = (x, y, theta)`` is given."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    return np.asarray(points, dtype=np.float64) @ rotation(th).T + np.array([x, y])


def compose(a: tuple[float, float, float] | FloatArray, b: tuple[float, float, float] | FloatArray
            ) -> tuple[float, float, float]:
    """Pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame: a ⊕ b."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return (float(a[0] + c * b[0] - s * b[1]), float(a[1] + s * b[0] + c * b[1]), float(wrap_angle(a[2] + b[2])))


def wrap_angle(theta: float | FloatArray) -> float | FloatArray:
    """Angle(s) wrapped into [-pi, pi)."""
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi if isinstance(theta, np.ndarray) \
        else float((theta + np.pi) % (2 * np.pi) - np.pi)


def polygon_signed_area(verts: FloatArray) -> float:
    """Shoelace area, positive for counter-clockwise vertex order (m²)."""
    x, y = verts[:, 0], verts[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def part_contains(part: Part, p: FloatArray) -> bool:
    """Whether the point ``p`` (2,), in the part's frame, lies inside a closed part: a circle, or a
    polygon (crossing number); a segment has no inside."""
    if part.kind == "circle":
        assert part.center is not None
        return bool(np.hypot(*(p - part.center)) < part.radius)
    if part.kind != "poly":
        return False
    assert part.verts is not None
    a, b = part.verts, np.roll(part.verts, -1, axis=0)
    straddle = (a[:, 1] > p[1]) != (b[:, 1] > p[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (p[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return bool(np.count_nonzero(straddle & (p[0] < x_cross)) % 2)

def parts_sample_points(parts: list[Part], step: float = 0.005) -> FloatArray:
    """Points densely sampled on every part's boundary (m, body frame): for hulls and footprints."""
    pts = []
    for p in parts:
        if p.kind == "circle":
            assert p.center is not None
            n = max(16, int(np.ceil(2 * np.pi * p.radius / step)))
            a = np.linspace(0, 2 * np.pi, n, endpoint=False)
            pts.append(p.center + p.radius * np.c_[np.cos(a), np.sin(a)])
        else:
            assert p.verts is not None
            pts.append(p.verts)
    return np.concatenate(pts)


def hull_area_perimeter(points: FloatArray) -> tuple[float, float]:
    """Area (m²) and perimeter (m) of the convex hull of (K, 2) points."""
    from scipy.spatial import ConvexHull

    h = ConvexHull(points)
    return float(h.volume), float(h.area)  # in 2D, ConvexHull.volume is area and .area is perimeter
