"""The actions section's adequacy specs (stages/evaluate_actions.py)."""

from __future__ import annotations

import math

from stages.evaluate_actions import SIM_PUSH_HALF_ANGLE, push_half_angle, simulator_adequacy

PROBE = ((0, 0.19, 0.99), (5, 0.19, 0.99), (10, 0.18, 0.97), (15, 0.15, 0.90), (20, 0.12, 0.80), (25, 0.05, 0.5))


def test_push_half_angle_is_the_last_bearing_of_the_contiguous_effect():
    assert push_half_angle(0.11, 0.13, PROBE) == 15.0      # 20°: cos 0.80 < 0.87
    assert push_half_angle(0.11, 0.25, PROBE) == 20.0
    assert push_half_angle(0.185, 0.13, PROBE) == 5.0
    assert push_half_angle(0.2, 0.13, PROBE) == 0.0       # not even straight ahead


def test_simulator_adequacy_derives_the_required_constraints():
    spec = simulator_adequacy(0.1)
    iv = spec[("distance", "dec")]
    half = math.degrees(math.acos(0.1 / 0.2))
    assert {(r.variable, r.op): r.value for r in iv.required}[("angle", ">=")] == 90.0 - half
    v = spec[("location", "dir[robot_heading]")]
    assert {(r.variable, r.op): r.value for r in v.required}[("angle", "<=")] == 90.0 + SIM_PUSH_HALF_ANGLE
    assert v.control == "forward" and "robot_theta" in v.irrelevant
