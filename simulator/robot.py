"""The simulated robot: an iRobot Magellan Pro (thesis §6.1, §6.7.1).

A 0.40 m disc with differential drive (max 0.2 m/s, 0.4 rad/s) and a small foam bumper across its
front for pushing objects. Motor commands take effect after a fixed latency (2 s in the thesis's
task experiments, §6.7.1), modelled by :class:`CommandQueue`. :func:`unicycle_step` integrates the
kinematic model exactly for planners and tests; the physics engine (:mod:`simulator.physics`)
integrates the real motion, contacts included.

Poses are ``(x, y, theta)`` in m and rad; the base frame has x forward and y to the left.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from stages.params import field, validate

from .geometry import Part, wrap_angle

Pose = tuple[float, float, float]

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class RobotParams:
    """Geometry, limits and drive of the Magellan Pro."""

    # m: the base is a disc of 0.40 m diameter (thesis §6.1).
    radius: float = field(0.20, unit="m", symbol="r_robot", lo=0.05, hi=1.0,
                          doc="radius of the robot's disc (about 0.40 m across, as SPEC §0 gives the Magellan Pro; "
                              "the thesis gives no size)")
    # kg
    mass: float = field(25.0, unit="kg", symbol="m_robot", lo=1.0, hi=500.0,
                        doc="mass of the robot (the disc carries all of it; the bumper is massless)")
    # m/s: §6.7.1.
    v_max: float = field(0.2, unit="m/s", symbol="v_max", lo=0.0, hi=5.0,
                         doc="largest forward/backward speed; commands are clipped to ±v_max (§6.7.1)")
    # rad/s: §6.7.1.
    w_max: float = field(0.4, unit="rad/s", symbol="omega_max", lo=0.0, hi=10.0,
                         doc="largest turn rate; commands are clipped to ±w_max (§6.7.1)")
    # s: 0 by default; the task scenario sets 2.0 (§6.7.1).
    latency: float = field(0.0, unit="s", symbol="t_latency", lo=0.0, hi=60.0,
                           doc="motor latency: a command issued at t takes effect at t + latency "
                               "(default 0, an ideal drive: ours; the thesis's robot has 2 s in its task "
                               "experiments, §6.7.1, which data/scenarios/tasks.toml sets)")
    # m: extent of the bumper along the robot's x axis.
    bumper_depth: float = field(0.04, unit="m", symbol="", lo=0.001, hi=0.5,
                                doc="thickness of the foam bumper along the robot's x axis")
    # m: extent of the bumper across the robot.
    bumper_width: float = field(0.30, unit="m", symbol="", lo=0.01, hi=2.0,
                                doc="width of the bumper across the front of the robot")
    # m: centre of the bumper box on the robot's x axis; its front face is at bumper_x + depth/2.
    bumper_x: float = field(0.22, unit="m", symbol="", lo=0.0, hi=1.5,
                            doc="x of the bumper box's centre in the base frame (front face at "
                                "bumper_x + bumper_depth/2)")
    # Contact friction coefficient of the bumper's foam (multiplied by the other shape's).
    bumper_friction: float = field(0.5, unit="", symbol="", lo=0.0, hi=2.0,
                                   doc="contact friction coefficient of the bumper (pymunk multiplies "
                                       "it by the other shape's coefficient)")
    # Contact friction coefficient of the disc's shell.
    body_friction: float = field(0.3, unit="", symbol="", lo=0.0, hi=2.0,
                                 doc="contact friction coefficient of the robot's shell")
    # N: the drive can push with this force at most, then it stalls.
    drive_force: float = field(200.0, unit="N", symbol="", lo=1.0, hi=1e5,
                               doc="largest force the drive applies to make the base follow the "
                                   "commanded velocity (beyond it the robot stalls)")
    # N·m
    drive_torque: float = field(50.0, unit="N m", symbol="", lo=0.1, hi=1e5,
                                doc="largest torque the drive applies to follow the commanded turn rate")

    def __post_init__(self) -> None:
        validate(self)

    @property
    def bumper_front(self) -> float:
        """x of the bumper's front face in the base frame (m)."""
        return self.bumper_x + 0.5 * self.bumper_depth

    def bumper_part(self) -> Part:
        """The bumper as a body-frame rectangle."""
        x0, x1 = self.bumper_x - 0.5 * self.bumper_depth, self.bumper_x + 0.5 * self.bumper_depth
        hw = 0.5 * self.bumper_width
        return Part.poly([[x0, -hw], [x1, -hw], [x1, hw], [x0, hw]])

    def parts(self) -> list[Part]:
        """The robot's outline in its base frame: the disc and the bumper."""
        return [Part.circle([0.0, 0.0], self.radius), self.bumper_part()]


class CommandQueue:
    """Motor latency: a velocity command issued at ``t`` becomes active at ``t + latency``.

    Times are integer nanoseconds. Commands are clipped to ±v_max, ±w_max when pushed. Pushes may
    arrive in any order; at equal times the later push wins.
    """

    def __init__(self, params: RobotParams) -> None:
        self.params = params
        self.latency_ns = int(round(params.latency * NS_PER_S))
        self._times: list[int] = []
        self._cmds: list[tuple[float, float]] = []

    def push(self, t_ns: int, v: float, w: float) -> tuple[float, float]:
        """Record the command ``(v, w)`` (m/s, rad/s) issued at ``t_ns``; returns it clipped."""
        p = self.params
        cmd = (min(max(float(v), -p.v_max), p.v_max), min(max(float(w), -p.w_max), p.w_max))
        i = bisect.bisect_right(self._times, int(t_ns))
        self._times.insert(i, int(t_ns))
        self._cmds.insert(i, cmd)
        return cmd

    def active(self, t_ns: int) -> tuple[float, float]:
        """The command in force at ``t_ns``: the latest issued at or before ``t_ns - latency``,
        or ``(0, 0)`` when none is."""
        i = bisect.bisect_right(self._times, int(t_ns) - self.latency_ns)
        return self._cmds[i - 1] if i > 0 else (0.0, 0.0)

    def stop(self, t_ns: int) -> None:
        """Cancel the commands still in flight at ``t_ns`` and stop the robot from then (someone lifted
        it: a teleport); a command issued at ``t_ns`` or later takes effect as usual."""
        cut = int(t_ns) - self.latency_ns
        i = bisect.bisect_right(self._times, cut)
        del self._times[i:], self._cmds[i:]
        self._times.append(cut)
        self._cmds.append((0.0, 0.0))

    def planned(self, pose: Pose, t_ns: int) -> Pose:
        """Where the robot at ``pose`` at ``t_ns`` will be when a command issued now takes effect: the
        commands in flight integrated as a unicycle over the latency (contacts aside). ``pose`` itself
        when there is no latency, so a controller that steers on it steers on the pose it acts from."""
        if self.latency_ns <= 0:
            return pose
        t0, t1 = int(t_ns), int(t_ns) + self.latency_ns
        # the commands taking effect inside (t0, t1): issued in (t0 − latency, t0), by bisection (a
        # log's queue holds every command so far, and this runs at every control step)
        lo, hi = bisect.bisect_right(self._times, t0 - self.latency_ns), bisect.bisect_left(self._times, t0)
        edges = [t0] + [t + self.latency_ns for t in self._times[lo:hi]] + [t1]
        out = pose
        for a, b in zip(edges[:-1], edges[1:]):
            if b > a:
                out = unicycle_step(out, *self.active(a), (b - a) / NS_PER_S)
        return out

    def __len__(self) -> int:
        return len(self._times)


def unicycle_step(pose: Pose | np.ndarray, v: float, w: float, dt: float) -> Pose:
    """Exact integration of the unicycle ``(v, w)`` held for ``dt`` s from ``pose``.

    Moves along a circular arc of radius ``v / w`` (a straight line when ``w`` is 0).
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    dth = w * dt
    if abs(dth) < 1e-9:
        # Second-order expansion of the arc: exact to rounding for tiny turns.
        mid = th + 0.5 * dth
        return (x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), float(wrap_angle(th + dth)))
    r = v / w
    return (x + r * (math.sin(th + dth) - math.sin(th)),
            y - r * (math.cos(th + dth) - math.cos(th)),
            float(wrap_angle(th + dth)))
