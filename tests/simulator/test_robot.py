import math

import pytest

from simulator.robot import NS_PER_S, CommandQueue, RobotParams, unicycle_step
from stages.errors import ParameterError


def test_defaults_and_bumper_geometry():
    p = RobotParams()
    assert p.radius == 0.20 and p.v_max == 0.2 and p.w_max == 0.4 and p.latency == 0.0
    assert p.bumper_front == pytest.approx(0.24)
    verts = p.bumper_part().verts
    assert verts[:, 0].min() == pytest.approx(0.20) and verts[:, 0].max() == pytest.approx(0.24)
    assert verts[:, 1].min() == pytest.approx(-0.15) and verts[:, 1].max() == pytest.approx(0.15)
    with pytest.raises(ParameterError, match=r"RobotParams\.radius = -1\.0 is below its minimum"):
        RobotParams(radius=-1.0)


def test_latency_delays_command_by_two_seconds():
    q = CommandQueue(RobotParams(latency=2.0))
    q.push(0, 0.1, 0.2)
    assert q.active(0) == (0.0, 0.0)
    assert q.active(2 * NS_PER_S - 1) == (0.0, 0.0)
    assert q.active(2 * NS_PER_S) == (0.1, 0.2)
    q.push(1 * NS_PER_S, -0.05, 0.0)
    assert q.active(2 * NS_PER_S + 500_000_000) == (0.1, 0.2)
    assert q.active(3 * NS_PER_S) == (-0.05, 0.0)


def test_zero_latency_and_same_time_later_push_wins():
    q = CommandQueue(RobotParams())
    q.push(5, 0.1, 0.0)
    q.push(5, 0.15, 0.1)
    assert q.active(4) == (0.0, 0.0)
    assert q.active(5) == (0.15, 0.1)


def test_commands_are_clipped():
    q = CommandQueue(RobotParams())
    assert q.push(0, 1.0, -3.0) == (0.2, -0.4)
    assert q.active(0) == (0.2, -0.4)
    assert q.push(1, -1.0, 3.0) == (-0.2, 0.4)


def test_unicycle_straight_line():
    x, y, th = unicycle_step((1.0, 2.0, math.pi / 2), 0.2, 0.0, 5.0)
    assert (x, y, th) == pytest.approx((1.0, 3.0, math.pi / 2))


def test_unicycle_pure_rotation():
    x, y, th = unicycle_step((1.0, 2.0, 0.0), 0.0, 0.4, 1.0)
    assert (x, y, th) == pytest.approx((1.0, 2.0, 0.4))
    _, _, th = unicycle_step((0.0, 0.0, 3.0), 0.0, 0.4, 1.0)
    assert th == pytest.approx(3.4 - 2 * math.pi)  # wrapped


def test_unicycle_quarter_circle():
    # radius v / w = 0.5 m, quarter turn counter-clockwise from heading +x: ends at (0.5, 0.5).
    x, y, th = unicycle_step((0.0, 0.0, 0.0), 0.2, 0.4, (math.pi / 2) / 0.4)
    assert (x, y, th) == pytest.approx((0.5, 0.5, math.pi / 2), abs=1e-12)
    # Clockwise from heading +y.
    x, y, th = unicycle_step((0.0, 0.0, math.pi / 2), 0.2, -0.4, (math.pi / 2) / 0.4)
    assert (x, y, th) == pytest.approx((0.5, 0.5, 0.0), abs=1e-12)


def test_unicycle_composes_exactly():
    p = (0.3, -0.2, 1.0)
    once = unicycle_step(p, 0.15, -0.3, 2.0)
    twice = unicycle_step(unicycle_step(p, 0.15, -0.3, 1.2), 0.15, -0.3, 0.8)
    assert once == pytest.approx(twice, abs=1e-12)


def test_unicycle_tiny_turn_keeps_the_arc_sagitta():
    # w·dt = 1e-10 takes the small-turn branch; over 1000 m the arc still bends by the sagitta
    # v·dt·(w·dt)/2 = 5e-8 m (a chord along the start heading would give y = 0).
    x, y, th = unicycle_step((0.0, 0.0, 0.0), 1.0, 1e-13, 1000.0)
    assert x == pytest.approx(1000.0, rel=1e-15)
    assert y == pytest.approx(5e-8, rel=1e-9) and th == pytest.approx(1e-10, rel=1e-12)


def test_latency_is_rounded_to_the_nanosecond():
    # 1.001 * 1e9 is 1000999999.9999999 in floating point: truncating would make the command
    # active one nanosecond early.
    q = CommandQueue(RobotParams(latency=1.001))
    assert q.latency_ns == 1_001_000_000
    q.push(0, 0.1, 0.0)
    assert q.active(1_000_999_999) == (0.0, 0.0)
    assert q.active(1_001_000_000) == (0.1, 0.0)


def test_stop_cancels_the_commands_in_flight():
    q = CommandQueue(RobotParams(latency=2.0))
    q.push(0, 0.0, 0.4)
    q.push(1 * NS_PER_S, 0.2, 0.0)
    q.stop(2 * NS_PER_S)                       # lifted at 2 s: the command of 1 s never acts
    assert q.active(2 * NS_PER_S) == (0.0, 0.0) and q.active(3 * NS_PER_S) == (0.0, 0.0)
    q.push(2 * NS_PER_S, -0.2, 0.0)            # issued at the stop: acts 2 s later, as any command
    assert q.active(4 * NS_PER_S - 1) == (0.0, 0.0) and q.active(4 * NS_PER_S) == (-0.2, 0.0)


def test_planned_pose_integrates_the_commands_in_flight():
    q = CommandQueue(RobotParams(latency=2.0))
    assert q.planned((1.0, 2.0, 0.5), 0) == (1.0, 2.0, 0.5)          # nothing in flight
    q.push(0, 0.2, 0.0)                                                # acts over [2, 3] s
    q.push(1 * NS_PER_S, 0.0, 0.4)                                     # acts from 3 s
    # at 1 s, after the latency (3 s): 1 s of (0, 0) then 1 s straight at 0.2 m/s
    assert q.planned((0.0, 0.0, 0.0), NS_PER_S) == pytest.approx((0.2, 0.0, 0.0))
    # at 2.5 s: 0.5 s straight, then 1.5 s turning in place at 0.4 rad/s
    assert q.planned((0.0, 0.0, 0.0), 2 * NS_PER_S + NS_PER_S // 2) == pytest.approx((0.1, 0.0, 0.6))
    # without latency the pose is the robot's own, untouched
    q0 = CommandQueue(RobotParams())
    q0.push(0, 0.2, 0.4)
    assert q0.planned((1.0, 2.0, 0.5), 0) == (1.0, 2.0, 0.5)
