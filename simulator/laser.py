"""A planar laser range-finder (SICK LMS-200 / PLS by default, thesis §3.1).

Beam ``i`` points at ``angle_min + i · angle_increment`` in the laser frame (beam 90 of the default 181
straight ahead, along the laser's x axis). A range is the exact ray-cast distance plus Gaussian noise,
quantised to the sensor's precision; anything beyond ``range_max`` is no return, written as +inf
(ROS REP 117) with label −1.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stages.errors import ParameterError
from stages.params import field, validate

from .geometry import NO_RETURN_ID, FloatArray, IntArray, Shapes, compose
from .raycast import cast

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class LaserParams:
    """Geometry, timing, precision and mounting of the laser."""

    # beams: 181, one per degree over 180° (thesis §3.1)
    n_beams: int = field(181, unit="beams", symbol="|Θ|", lo=1, hi=100_000,
                         doc="number of beams per scan (181: one per degree over 180°)")
    # rad: beam 0 points to the laser's right
    angle_min: float = field(-math.pi / 2, unit="rad", symbol="θ_min", lo=-2 * math.pi, hi=2 * math.pi,
                             doc="direction of beam 0 in the laser frame")
    # rad: 1°; negative for a laser that sweeps clockwise
    angle_increment: float = field(math.pi / 180, unit="rad", symbol="Δθ", lo=-math.pi, hi=math.pi,
                                   doc="angle from one beam to the next (non-zero; may be negative)")
    # Hz: 12 scans per second (thesis §4.2.1)
    rate_hz: float = field(12.0, unit="Hz", lo=0.1, hi=1000.0, doc="scans per second (12 Hz, §4.2.1)")
    # m: farthest range reported; a return beyond it is +inf
    range_max: float = field(8.0, unit="m", symbol="r_max", lo=0.01, hi=1000.0,
                             doc="largest range reported; beyond it the beam is no return (+inf)")
    # m: nearest range reported; closer hits are reported at it
    range_min: float = field(0.02, unit="m", symbol="r_min", lo=0.0, hi=100.0,
                             doc="smallest range reported; closer hits are clamped to it")
    # m: 1 cm, the SICK's range resolution (thesis §5.5)
    quantum: float = field(0.01, unit="m", lo=0.0, hi=1.0,
                           doc="range quantisation step (1 cm, the SICK's precision, §5.5); 0 = none")
    # m: standard deviation of the range noise
    noise_sigma: float = field(0.005, unit="m", symbol="σ_r", lo=0.0, hi=1.0,
                               doc="standard deviation of the Gaussian range noise")
    # m, m, rad: the laser's pose in the robot's base frame
    mount_x: float = field(0.10, unit="m", symbol="x_L", lo=-5.0, hi=5.0,
                           doc="laser position along the robot's x axis (forward)")
    mount_y: float = field(0.0, unit="m", symbol="y_L", lo=-5.0, hi=5.0,
                           doc="laser position along the robot's y axis (left)")
    mount_theta: float = field(0.0, unit="rad", symbol="θ_L", lo=-math.pi, hi=math.pi,
                               doc="laser heading relative to the robot's")

    def __post_init__(self) -> None:
        name = type(self).__name__
        if isinstance(self.n_beams, bool) or not isinstance(self.n_beams, (int, np.integer)):
            raise ParameterError(f"{name}.n_beams = {self.n_beams!r} must be an integer")
        validate(self)
        if self.range_min >= self.range_max:
            raise ParameterError(f"{name}.range_min = {self.range_min} m must be below "
                                 f"range_max = {self.range_max} m")
        if self.n_beams > 1 and self.angle_increment == 0.0:
            raise ParameterError(f"{name}.angle_increment is 0 with {self.n_beams} beams")
        # A fan wider than a full turn would give two beams the same direction.
        if abs(self.angle_increment) * (self.n_beams - 1) > 2 * math.pi + 1e-9:
            raise ParameterError(f"{name}: {self.n_beams} beams {self.angle_increment} rad apart "
                                 f"span more than 2π")

    @property
    def angles(self) -> FloatArray:
        """(n_beams,) beam directions in the laser frame, rad."""
        return self.angle_min + self.angle_increment * np.arange(self.n_beams, dtype=np.float64)

    @property
    def angle_max(self) -> float:
        """Direction of the last beam in the laser frame, rad."""
        return self.angle_min + self.angle_increment * (self.n_beams - 1)

    @property
    def period(self) -> float:
        """Time between scans, s."""
        return 1.0 / self.rate_hz

    @property
    def mount(self) -> Pose:
        """The laser's pose (x, y, theta) in the robot's base frame, m and rad."""
        return (self.mount_x, self.mount_y, self.mount_theta)

    @classmethod
    def wide(cls, **overrides: Any) -> LaserParams:
        """A 270° laser with 811 beams 1/3° apart, −135° … +135° (a Hokuyo UTM-30LX-like 40 Hz, 30 m
        sensor); keyword arguments override any field."""
        base = cls(n_beams=811, angle_min=-0.75 * math.pi, angle_increment=1.5 * math.pi / 810,
                   rate_hz=40.0, range_max=30.0)
        return dataclasses.replace(base, **overrides) if overrides else base


class Laser:
    """Simulates the scans of a :class:`LaserParams` laser."""

    def __init__(self, params: LaserParams) -> None:
        self.params = params
        # Read-only so that a caller cannot shift the beams of every later scan by accident.
        self._angles = params.angles
        self._angles.flags.writeable = False

    @property
    def angles(self) -> FloatArray:
        """(n_beams,) beam directions in the laser frame, rad (read-only)."""
        return self._angles

    def pose_in_map(self, base_pose: Pose) -> Pose:
        """The laser's pose (x, y, theta) in the map, given the robot base's pose there."""
        return compose(base_pose, self.params.mount)

    def scan(self, laser_pose: Pose, shapes: Shapes, rng: np.random.Generator
             ) -> tuple[NDArray[np.float32], IntArray, FloatArray]:
        """One scan from the laser at ``laser_pose = (x, y, theta)`` in the map (m, rad).

        Returns, each of shape (n_beams,):

        ``ranges``
            float32, m: the measured range, a multiple of ``quantum`` (a hit closer than
            ``range_min`` reads ``range_min``), never above ``range_max``; +inf for no return.
        ``labels``
            int32: the entity id the beam hit, −1 where ``ranges`` is +inf.
        ``true_dist``
            float64, m: the exact distance to the hit, before noise; +inf where nothing lies within
            ``range_max``. It can be finite where ``ranges`` is +inf, if the noise carried a hit
            near ``range_max`` beyond it.
        """
        p = self.params
        x, y, theta = float(laser_pose[0]), float(laser_pose[1]), float(laser_pose[2])
        true_dist, ids = cast((x, y), self._angles + theta, shapes, p.range_max)
        # One normal per beam on every call, whatever the beams hit: the noise of a beam then does not
        # depend on the geometry, so two runs that differ in one object stay comparable beam by beam.
        noise = rng.normal(size=p.n_beams)
        measured = true_dist + p.noise_sigma * noise  # inf stays inf
        if p.quantum > 0.0:
            measured = np.round(measured / p.quantum) * p.quantum
        # 1e-9 m of slack: k · quantum can land an ulp above a range_max that is itself a multiple of
        # the quantum, and such a range is in range.
        ret = measured <= p.range_max + 1e-9
        # A real laser reports a too-close hit rather than dropping it (its optics blur it), so a hit
        # inside range_min, or pushed below it by the noise, reads range_min.
        np.clip(measured, p.range_min, p.range_max, out=measured)
        ranges = np.where(ret, measured, np.inf).astype(np.float32)
        labels = np.where(ret, ids, NO_RETURN_ID).astype(np.int32)
        return ranges, labels, true_dist
