"""Top-down rigid-body physics for pushing objects with the robot's bumper (pymunk / Chipmunk2D).

The world is seen from above, so the space has no gravity. Floor friction uses pymunk's "tank"
technique: every movable object is tied to the static body by a :class:`pymunk.PivotJoint` with
``max_bias = 0`` and ``max_force = μ m g`` (Coulomb friction against translation) and a
:class:`pymunk.GearJoint` with ``max_bias = 0`` and ``max_force = μ m g k`` (``k`` the radius of
gyration: friction against rotation). The joints only cancel velocity, never correct position, and
give way once the push exceeds the friction force, so an object at rest stays put and a pushed one
slides. While an object slides, the two caps are coupled each step on an ellipsoidal limit surface
(see :meth:`PhysicsWorld._update_floor_friction`), so an off-centre push turns it and it slides off
the bumper instead of being carried along as if glued.

The robot is one dynamic body (its disc and its bumper box) tied the same way to a kinematic control
body that moves at the commanded velocity; its joints are strong (``drive_force``, ``drive_torque``),
so the robot pushes objects but stalls against walls.

Units are SI; poses are ``(x, y, theta)`` of each body's frame, the frame its parts are given in.
Everything is iterated in insertion order (lists and dicts), so identical call sequences give
identical results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymunk

from .geometry import STATIC_ID, Part, polygon_signed_area, wrap_angle
from .robot import RobotParams

Pose = tuple[float, float, float]

ROBOT_ID = -2  # internal key of the robot in contact reports; not a beam label


@dataclass
class _Entity:
    body: pymunk.Body
    shapes: list[pymunk.Shape]
    joints: list[pymunk.Constraint] = field(default_factory=list)
    f_max: float = 0.0    # N: Coulomb floor friction against translation, μ m g
    tau_max: float = 0.0  # N m: against rotation about the centre of mass, μ m g k


def _is_convex(verts: np.ndarray) -> bool:
    d = np.roll(verts, -1, axis=0) - verts
    cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12))


def _poly_centroid(verts: np.ndarray) -> np.ndarray:
    x, y = verts[:, 0], verts[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    c = x * yn - xn * y
    a = 0.5 * c.sum()
    return np.array([((x + xn) * c).sum(), ((y + yn) * c).sum()]) / (6.0 * a)


class PhysicsWorld:
    """A pymunk space holding walls, movable objects and the robot.

    ``dt`` is the fixed step (s); ``gravity`` (m/s²) only scales the floor friction forces.
    ``iterations`` is the solver's iteration count; ``contact_friction`` the contact friction
    coefficient given to walls and objects (pymunk multiplies the two shapes' coefficients);
    ``wall_radius`` the least thickness (m) of wall segments; ``collision_slop`` the overlap (m) the
    solver tolerates between resting shapes.
    """

    def __init__(self, dt: float = 1 / 60, gravity: float = 9.81, *, iterations: int = 30,
                 contact_friction: float = 0.5, wall_radius: float = 0.01,
                 collision_slop: float = 0.001) -> None:
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        if wall_radius < 0.01:
            raise ValueError(f"wall_radius must be at least 0.01 m, got {wall_radius}")
        self.dt = float(dt)
        self.gravity = float(gravity)
        self.contact_friction = float(contact_friction)
        self.wall_radius = float(wall_radius)
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.iterations = int(iterations)
        self.space.collision_slop = float(collision_slop)
        self.space.damping = 1.0
        self.steps = 0
        self._stick_eps = 1e-5  # m/s: below this an object sticks (both friction caps at full)
        self._static_shapes: list[pymunk.Shape] = []
        self._objects: dict[int, _Entity] = {}
        self._robot: _Entity | None = None
        self._robot_params: RobotParams | None = None
        self._control: pymunk.Body | None = None
        self._bumper: pymunk.Shape | None = None
        self._cmd = (0.0, 0.0)
        self._shape_owner: dict[pymunk.Shape, int] = {}

    # ---- construction -----------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated time since construction (s)."""
        return self.steps * self.dt

    @property
    def object_ids(self) -> list[int]:
        """Entity ids of the movable objects, in insertion order."""
        return list(self._objects)

    def add_static(self, parts: list[Part]) -> None:
        """Add walls and furniture; ``parts`` are in the map frame (segments, polys, circles)."""
        sb = self.space.static_body
        new: list[pymunk.Shape] = []
        for p in parts:
            if p.kind == "segment":
                assert p.verts is not None
                s: pymunk.Shape = pymunk.Segment(sb, tuple(p.verts[0]), tuple(p.verts[1]),
                                                 max(self.wall_radius, p.radius))
            elif p.kind == "poly":
                assert p.verts is not None
                s = pymunk.Poly(sb, [tuple(v) for v in p.verts])
            elif p.kind == "circle":
                assert p.center is not None
                s = pymunk.Circle(sb, p.radius, tuple(p.center))
            else:  # pragma: no cover
                raise ValueError(f"unknown part kind {p.kind!r}")
            s.friction = self.contact_friction
            s.elasticity = 0.0
            new.append(s)
            self._shape_owner[s] = STATIC_ID
        self.space.add(*new)
        self._static_shapes.extend(new)

    def add_object(self, entity_id: int, parts: list[Part], mass: float, friction: float,
                   pose: Pose | np.ndarray) -> None:
        """Add a movable object of ``mass`` kg and floor friction coefficient ``friction`` at ``pose``.

        ``parts`` (convex polys, circles, segments) are in the object's frame; the mass is spread
        over them by area, and the floor friction acts at the resulting centre of mass.
        """
        if entity_id in self._objects or entity_id in (STATIC_ID, ROBOT_ID):
            raise ValueError(f"entity id {entity_id} is taken")
        if mass <= 0 or not parts:
            raise ValueError("an object needs a positive mass and at least one part")
        if friction < 0:
            raise ValueError(f"friction must be non-negative, got {friction}")
        # Areas and centroids of the parts, to place the centre of mass and split the mass.
        areas, cents = [], []
        for p in parts:
            if p.kind == "poly":
                assert p.verts is not None
                if not _is_convex(p.verts):
                    raise ValueError(f"object {entity_id}: physics needs convex polygons")
                areas.append(polygon_signed_area(p.verts))
                cents.append(_poly_centroid(p.verts))
            elif p.kind == "circle":
                assert p.center is not None
                areas.append(math.pi * p.radius ** 2)
                cents.append(np.asarray(p.center, dtype=float))
            elif p.kind == "segment":
                assert p.verts is not None
                r = self.wall_radius
                areas.append(float(np.linalg.norm(p.verts[1] - p.verts[0])) * 2 * r + math.pi * r * r)
                cents.append(p.verts.mean(axis=0))
        a = np.asarray(areas)
        cog = (a[:, None] * np.asarray(cents)).sum(axis=0) / a.sum()
        masses = mass * a / a.sum()
        moment = 0.0
        for p, m in zip(parts, masses):
            off = (-float(cog[0]), -float(cog[1]))
            if p.kind == "poly":
                assert p.verts is not None
                moment += pymunk.moment_for_poly(float(m), [tuple(v) for v in p.verts], off)
            elif p.kind == "circle":
                assert p.center is not None
                moment += pymunk.moment_for_circle(float(m), 0.0, p.radius,
                                                   (float(p.center[0]) + off[0], float(p.center[1]) + off[1]))
            else:
                assert p.verts is not None
                moment += pymunk.moment_for_segment(float(m), tuple(p.verts[0] - cog),
                                                    tuple(p.verts[1] - cog), self.wall_radius)
        body = pymunk.Body(float(mass), float(moment))
        body.center_of_gravity = (float(cog[0]), float(cog[1]))
        # Angle before position: Chipmunk rotates about the centre of gravity, so setting the
        # angle last would move the body's origin away from the pose asked for.
        body.angle = float(pose[2])
        body.position = (float(pose[0]), float(pose[1]))
        shapes = [self._make_shape(body, p) for p in parts]
        for s in shapes:
            s.friction = self.contact_friction
            s.elasticity = 0.0
            self._shape_owner[s] = entity_id
        # Floor friction (Coulomb): cancel velocity with at most μ m g, and spin with μ m g k.
        normal = mass * self.gravity
        k = math.sqrt(moment / mass)
        sb = self.space.static_body
        pivot = pymunk.PivotJoint(sb, body, (0.0, 0.0), (float(cog[0]), float(cog[1])))
        pivot.max_bias = 0.0
        pivot.max_force = friction * normal
        gear = pymunk.GearJoint(sb, body, 0.0, 1.0)
        gear.max_bias = 0.0
        gear.max_force = friction * normal * k
        self.space.add(body, *shapes, pivot, gear)
        self._objects[entity_id] = _Entity(body, shapes, [pivot, gear], pivot.max_force, gear.max_force)

    def _make_shape(self, body: pymunk.Body, p: Part) -> pymunk.Shape:
        if p.kind == "poly":
            assert p.verts is not None
            return pymunk.Poly(body, [tuple(v) for v in p.verts])
        if p.kind == "circle":
            assert p.center is not None
            return pymunk.Circle(body, p.radius, tuple(p.center))
        assert p.verts is not None
        return pymunk.Segment(body, tuple(p.verts[0]), tuple(p.verts[1]), self.wall_radius)

    def remove_object(self, entity_id: int) -> None:
        """Take object ``entity_id`` out of the world."""
        e = self._objects.pop(entity_id)
        for s in e.shapes:
            del self._shape_owner[s]
        self.space.remove(*e.joints, *e.shapes, e.body)

    def add_robot(self, params: RobotParams, pose: Pose | np.ndarray) -> None:
        """Add the robot (disc + bumper on one body) at ``pose``, driven by a kinematic control body."""
        if self._robot is not None:
            raise ValueError("the world already has a robot")
        moment = pymunk.moment_for_circle(params.mass, 0.0, params.radius)
        body = pymunk.Body(params.mass, moment)
        body.position = (float(pose[0]), float(pose[1]))
        body.angle = float(pose[2])
        disc = pymunk.Circle(body, params.radius)
        disc.friction = params.body_friction
        bumper_part = params.bumper_part()
        assert bumper_part.verts is not None
        bumper = pymunk.Poly(body, [tuple(v) for v in bumper_part.verts])
        bumper.friction = params.bumper_friction
        for s in (disc, bumper):
            s.elasticity = 0.0
            self._shape_owner[s] = ROBOT_ID
        control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        control.position = body.position
        control.angle = body.angle
        pivot = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))
        pivot.max_bias = 0.0
        pivot.max_force = params.drive_force
        gear = pymunk.GearJoint(control, body, 0.0, 1.0)
        gear.max_bias = 0.0
        gear.max_force = params.drive_torque
        self.space.add(body, disc, bumper, control, pivot, gear)
        self._robot = _Entity(body, [disc, bumper], [pivot, gear])
        self._robot_params = params
        self._control = control
        self._bumper = bumper
        self._cmd = (0.0, 0.0)

    # ---- driving and stepping ----------------------------------------------------------------

    def set_robot_velocity(self, v: float, w: float) -> None:
        """Command the robot's forward speed ``v`` (m/s) and turn rate ``w`` (rad/s), clipped to
        its limits; held until the next call."""
        p = self._require_robot()
        self._cmd = (min(max(float(v), -p.v_max), p.v_max), min(max(float(w), -p.w_max), p.w_max))

    def _require_robot(self) -> RobotParams:
        if self._robot_params is None:
            raise ValueError("the world has no robot")
        return self._robot_params

    def _update_floor_friction(self) -> None:
        """Couple the translational and rotational friction limits of the sliding objects.

        Two independent caps (``μ m g`` and ``μ m g k``) let an object resist a force and a torque
        at full strength together, so an off-centre push would translate it without turning it.
        Real Coulomb friction of a sliding body lies on a limit surface; with its ellipsoidal
        approximation, ``(f / f_max)² + (τ / τ_max)² = 1`` and the motion ``(v, ω)`` is normal to
        it: ``f = f_max² v / s``, ``τ = τ_max² ω / s``, ``s = sqrt(f_max² v² + τ_max² ω²)``. An
        object at rest keeps both caps at full strength (sticking).
        """
        for e in self._objects.values():
            pivot, gear = e.joints
            b = e.body
            fv = e.f_max * float(b.velocity.length)
            tw = e.tau_max * abs(float(b.angular_velocity))
            s = math.hypot(fv, tw)
            if s <= self._stick_eps * max(e.f_max, 1e-12):
                pivot.max_force, gear.max_force = e.f_max, e.tau_max
            else:
                pivot.max_force = e.f_max * fv / s
                gear.max_force = e.tau_max * tw / s

    def step(self, n: int = 1) -> None:
        """Advance the world by ``n`` steps of ``dt``."""
        for _ in range(int(n)):
            self._update_floor_friction()
            if self._robot is not None and self._control is not None:
                body, ctl = self._robot.body, self._control
                v, w = self._cmd
                # Chipmunk moves a body with the velocity its joints solved in the step before, so
                # the velocity solved now carries the robot through the next step: aim at that step's
                # mid-heading, 1.5·w·dt ahead, and the robot follows the unicycle's arc (with one
                # step of latency, and the drive's acceleration limit at the start).
                mid = body.angle + 1.5 * w * self.dt
                ctl.position = body.position
                ctl.angle = body.angle
                ctl.velocity = (v * math.cos(mid), v * math.sin(mid))
                ctl.angular_velocity = w
            self.space.step(self.dt)
            self.steps += 1

    # ---- state ------------------------------------------------------------------------------

    @staticmethod
    def _pose_of(body: pymunk.Body) -> Pose:
        return (float(body.position.x), float(body.position.y), float(wrap_angle(body.angle)))

    def pose(self, entity_id: int) -> Pose:
        """Pose ``(x, y, theta)`` of object ``entity_id``'s frame."""
        return self._pose_of(self._objects[entity_id].body)

    def velocity(self, entity_id: int) -> tuple[float, float, float]:
        """World-frame velocity ``(vx, vy, omega)`` of object ``entity_id``'s centre of mass."""
        b = self._objects[entity_id].body
        return (float(b.velocity.x), float(b.velocity.y), float(b.angular_velocity))

    def robot_pose(self) -> Pose:
        """Pose ``(x, y, theta)`` of the robot's base."""
        self._require_robot()
        assert self._robot is not None
        return self._pose_of(self._robot.body)

    def robot_velocity(self) -> tuple[float, float]:
        """The robot's actual forward speed (m/s, along its heading) and turn rate (rad/s)."""
        self._require_robot()
        assert self._robot is not None
        b = self._robot.body
        rv = b.rotation_vector
        return (float(b.velocity.dot(rv)), float(b.angular_velocity))

    def overlaps(self, entity_id: int, depth: float) -> dict[int, float]:
        """The owners (``STATIC_ID`` for walls and furniture, ``ROBOT_ID``, object ids) whose shapes
        penetrate those of ``entity_id`` (an object id or ``ROBOT_ID``) by more than ``depth`` m, with
        the deepest penetration of each: bodies the solver would push apart at once."""
        if entity_id == ROBOT_ID:
            self._require_robot()
            assert self._robot is not None
            shapes = self._robot.shapes
        else:
            shapes = self._objects[entity_id].shapes
        out: dict[int, float] = {}
        for shape in shapes:
            for hit in self.space.shape_query(shape):
                owner = self._shape_owner.get(hit.shape)
                if owner is None or owner == entity_id:
                    continue
                # the query reports only overlapping pairs; its distances' sign is not to be relied on
                # (negative for a circle in a segment, positive for a polygon in one, pymunk 7.4)
                d = max((abs(q.distance) for q in hit.contact_point_set.points), default=0.0)
                if d > depth:
                    out[owner] = max(out.get(owner, 0.0), d)
        return out

    def set_pose(self, entity_id: int, pose: Pose | np.ndarray) -> None:
        """Teleport object ``entity_id`` to ``pose`` and stop it."""
        b = self._objects[entity_id].body
        b.angle = float(pose[2])  # angle first: see add_object
        b.position = (float(pose[0]), float(pose[1]))
        b.velocity = (0.0, 0.0)
        b.angular_velocity = 0.0
        self.space.reindex_shapes_for_body(b)

    def set_robot_pose(self, pose: Pose | np.ndarray) -> None:
        """Teleport the robot to ``pose`` and stop it (the command is kept)."""
        self._require_robot()
        assert self._robot is not None and self._control is not None
        for b in (self._robot.body, self._control):
            b.angle = float(pose[2])  # angle first: see add_object
            b.position = (float(pose[0]), float(pose[1]))
            b.velocity = (0.0, 0.0)
            b.angular_velocity = 0.0
        self.space.reindex_shapes_for_body(self._robot.body)

    def bumper_contacts(self, tolerance: float = 0.002) -> list[int]:
        """Entity ids touching the bumper (``0`` for walls and furniture), each once, sorted.

        A shape touches when the solver holds a contact with it whose gap is below ``tolerance`` m.
        """
        if self._robot is None or self._bumper is None:
            return []
        bumper = self._bumper
        found: list[int] = []

        def visit(arb: pymunk.Arbiter) -> None:
            a, b = arb.shapes
            if a is bumper:
                other = b
            elif b is bumper:
                other = a
            else:
                return
            owner = self._shape_owner.get(other)
            if owner is None or owner == ROBOT_ID:
                return
            pts = arb.contact_point_set.points
            if pts and min(p.distance for p in pts) < tolerance and owner not in found:
                found.append(owner)

        self._robot.body.each_arbiter(visit)
        return sorted(found)

    def bumper_pressed(self) -> bool:
        """Whether any object or wall is in contact with the bumper."""
        return bool(self.bumper_contacts())
