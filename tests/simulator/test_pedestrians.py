import math

import numpy as np
import pytest

from simulator.pedestrians import Pedestrian, PedestrianParams
from stages.errors import ParameterError

P = PedestrianParams()


def test_speed_along_the_path_matches_waypoint_speed():
    ped = Pedestrian([(0.0, 0.0, 1.2, 0.0), (6.0, 0.0, 0.7, 0.0), (6.0, 3.0, 1.0, 0.0)], start_time_s=1.0)
    # First segment at 1.2 m/s, second at 0.7 m/s.
    for t0, t1, v in [(1.5, 5.5, 1.2), (6.5, 9.5, 0.7)]:
        _, a, _ = ped.state(t0)
        _, b, _ = ped.state(t1)
        speed = math.hypot(b[0] - a[0], b[1] - a[1]) / (t1 - t0)
        assert speed == pytest.approx(v, rel=0.02)
    _, pose, _ = ped.state(1.0 + 6.0 / 1.2 + 1.5)
    assert pose == pytest.approx((6.0, 1.5 * 0.7, math.pi / 2))


def test_legs_alternate_with_the_gait_period():
    v = 1.0
    ped = Pedestrian([(0.0, 0.0, v, 0.0), (12.0, 0.0, v, 0.0)])  # 12 m = 20 steps of 0.6 m
    period = 2 * P.step_length / v
    ts = 0.005 + 0.01 * np.arange(1190)  # never exactly on a crossing
    diff = []
    for t in ts:
        _, pose, legs = ped.state(t)
        fwd = np.array([math.cos(pose[2]), math.sin(pose[2])])
        diff.append(float((legs[0] - legs[1]) @ fwd))
        # Legs at ± hip half-width across the path.
        left = np.array([-fwd[1], fwd[0]])
        assert (legs[0] - legs[1]) @ left == pytest.approx(2 * P.hip_half_width)
    diff = np.asarray(diff)
    assert np.abs(diff).max() == pytest.approx(2 * P.swing_amplitude, rel=0.01)
    crossings = ts[1:][np.sign(diff[1:]) != np.sign(diff[:-1])]
    gaps = np.diff(crossings)
    assert gaps == pytest.approx(np.full(len(gaps), period / 2), abs=0.02)
    # Half a period later the legs have swapped: the offset changes sign.
    _, _, a = ped.state(2.0)
    _, _, b = ped.state(2.0 + period / 2)
    assert np.sign((a[0] - a[1])[0]) == -np.sign((b[0] - b[1])[0])


def test_dwell_keeps_body_and_legs_still_side_by_side():
    ped = Pedestrian([(0.0, 0.0, 1.0, 0.0), (3.0, 0.0, 1.0, 4.0), (3.0, 3.0, 1.0, 0.0)])
    _, p0, l0 = ped.state(3.1)
    _, p1, l1 = ped.state(6.9)
    assert p0 == pytest.approx(p1) and p0[:2] == pytest.approx((3.0, 0.0))
    np.testing.assert_allclose(l0, l1)
    fwd = np.array([math.cos(p0[2]), math.sin(p0[2])])
    assert (l0[0] - l0[1]) @ fwd == pytest.approx(0.0, abs=1e-9)
    _, p2, _ = ped.state(7.5)
    assert p2[:2] == pytest.approx((3.0, 0.5))


def test_inactive_before_start_and_after_end():
    ped = Pedestrian([(0.0, 0.0, 1.0, 1.0), (2.0, 0.0, 1.0, 0.5)], start_time_s=10.0)
    assert ped.end_time_s == pytest.approx(13.5)
    assert not ped.state(9.99)[0]
    assert ped.state(10.0)[0] and ped.state(13.4)[0]
    assert not ped.state(13.5)[0] and not ped.state(100.0)[0]
    s = ped.shapes(5.0, 7)
    assert len(s.circ_r) == 0 and len(s.seg_a) == 0


def test_shapes_are_two_leg_circles():
    ped = Pedestrian([(0.0, 0.0, 1.0, 0.0), (5.0, 0.0, 1.0, 0.0)])
    s = ped.shapes(1.3, 7)
    assert s.circ_c.shape == (2, 2) and len(s.seg_a) == 0
    np.testing.assert_allclose(s.circ_r, [P.leg_radius] * 2)
    assert list(s.circ_id) == [7, 7]
    np.testing.assert_allclose(s.circ_c, ped.state(1.3)[2])


def test_pure_function_of_time():
    ped = Pedestrian([(0.0, 0.0, 1.0, 0.5), (2.0, 1.0, 1.4, 0.0), (4.0, -1.0, 0.5, 1.0)])
    a = [ped.state(t)[2].copy() for t in (3.0, 0.2, 5.0)]
    b = [ped.state(t)[2] for t in (3.0, 0.2, 5.0)]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_speed_out_of_range_is_rejected():
    with pytest.raises(ParameterError, match=r"waypoint 0: speed 2\.0 m/s is outside \[0\.5, 1\.4\]"):
        Pedestrian([(0.0, 0.0, 2.0, 0.0), (1.0, 0.0, 1.0, 0.0)])
    with pytest.raises(ParameterError, match="at least two waypoints"):
        Pedestrian([(0.0, 0.0, 1.0, 0.0)])


def test_segment_steps_are_the_nearest_whole_number():
    # 1 m at 0.6 m a step: round(1.67) = 2 steps of 0.5 m (floor would give one 1 m step). The legs
    # are side by side after each whole step (0.5 m in) and fully apart a quarter cycle in (0.25 m).
    ped = Pedestrian([(0.0, 0.0, 1.0, 0.0), (1.0, 0.0, 1.0, 0.0)])
    _, pose, legs = ped.state(0.5)
    assert pose[:2] == pytest.approx((0.5, 0.0))
    assert (legs[0] - legs[1])[0] == pytest.approx(0.0, abs=1e-12)
    _, _, legs = ped.state(0.25)
    assert (legs[0] - legs[1])[0] == pytest.approx(2 * P.swing_amplitude)


def test_dwelling_pedestrian_faces_the_way_it_came():
    # At a corner (east, then north) it stands facing east, as at the end of its path, and turns
    # north only when it sets off: left leg at +y, right at -y during the dwell.
    ped = Pedestrian([(0.0, 0.0, 1.0, 0.0), (3.0, 0.0, 1.0, 4.0), (3.0, 3.0, 1.0, 0.0)])
    _, pose, legs = ped.state(5.0)
    assert pose == pytest.approx((3.0, 0.0, 0.0))
    np.testing.assert_allclose(legs, [[3.0, P.hip_half_width], [3.0, -P.hip_half_width]], atol=1e-12)
    assert ped.state(7.0 + 1e-6)[1][2] == pytest.approx(math.pi / 2)


def test_negative_dwell_is_rejected():
    with pytest.raises(ParameterError, match="dwell times must be non-negative"):
        Pedestrian([(0.0, 0.0, 1.0, -0.5), (1.0, 0.0, 1.0, 0.0)])
