"""Shape models for the tests: a catalogue object seen from a ring of laser poses (imported by the
test modules beside it; pytest puts this folder on the path)."""

from __future__ import annotations

import numpy as np

from simulator.laser import LaserParams
from simulator.views import ring_views
from stages.align import Scan, ShapeModel


def circle_model(name: str = "recycle-bin", n: int = 8, radius: float = 1.2, sigma_xy: float = 0.04,
                 sigma_theta: float = 0.0, seed: int = 0, heading: float = 0.3) -> tuple[ShapeModel, ShapeModel]:
    """(truth, noisy): ``n`` scans of a catalogue object at the origin from a circle of laser poses
    (radius m) facing it, the first at ``heading`` (rad); the noisy model's poses carry Gaussian errors
    (m, rad)."""
    rng = np.random.default_rng(seed)
    T, ranges, labels = ring_views(name, n, radius, heading, rng)
    scans = tuple(Scan.from_labels(r, lab, 1, LaserParams().angles) for r, lab in zip(ranges, labels))
    noisy = T.copy()
    noisy[:, :2] += sigma_xy * rng.standard_normal((n, 2))
    noisy[:, 2] += sigma_theta * rng.standard_normal(n)
    return ShapeModel(scans, T), ShapeModel(scans, noisy)
