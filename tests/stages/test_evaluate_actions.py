"""The actions section's adequacy specs (stages/evaluate_actions.py)."""

from __future__ import annotations

import math

from stages.evaluate_actions import (SIM_PUSH_HALF_ANGLE, approach_half_angle, approach_probe, push_half_angle,
                                     simulator_adequacy)

PROBE = ((0, 0.19, 0.99), (5, 0.19, 0.99), (10, 0.18, 0.97), (15, 0.15, 0.90), (20, 0.12, 0.80), (25, 0.05, 0.5))


def test_push_half_angle_is_the_last_bearing_of_the_contiguous_effect():
    assert push_half_angle(0.11, 0.13, PROBE) == 15.0      # 20°: cos 0.80 < 0.87
    assert push_half_angle(0.11, 0.25, PROBE) == 20.0
    assert push_half_angle(0.185, 0.13, PROBE) == 5.0
    assert push_half_angle(0.2, 0.13, PROBE) == 0.0       # not even straight ahead


def test_approach_probe_follows_the_geometry_of_one_step():
    probe = approach_probe()
    d = dict(probe)
    # straight ahead one step closes the distance by the robot's travel (0.2 m/s for 1 s, minus the
    # acceleration); off-axis by less, roughly travel·cos(bearing) and less for near objects
    assert 0.18 < d[0] <= 0.2
    assert all(a >= b - 0.005 for (_, a), (_, b) in zip(probe[:-1], probe[1:]))
    assert d[60] < 0.2 * math.cos(math.radians(60)) and d[80] < 0.02
    assert approach_half_angle(0.1, probe) < math.degrees(math.acos(0.1 / 0.2))


def test_approach_half_angle_is_the_last_bearing_of_the_contiguous_effect():
    probe = ((0, 0.19), (5, 0.18), (10, 0.12), (15, 0.2))
    assert approach_half_angle(0.15, probe) == 5.0
    assert approach_half_angle(0.195, probe) == 0.0


def test_simulator_adequacy_derives_the_required_constraints():
    spec = simulator_adequacy(0.1)
    iv = spec[("distance", "dec")]
    half = approach_half_angle(0.1, approach_probe())
    req = {(r.variable, r.op): r.value for r in iv.required}
    assert req[("angle", ">=")] == 90.0 - half and req[("angle", "<=")] == 90.0 + half
    assert req[("distance", ">=")] == 0.14 + 0.1
    v = spec[("location", "dir[robot_heading]")]
    assert {(r.variable, r.op): r.value for r in v.required}[("angle", "<=")] == 90.0 + SIM_PUSH_HALF_ANGLE
    assert v.control == "forward" and "robot_theta" in v.irrelevant
