import math

import numpy as np
import pytest

from simulator.geometry import Part, Shapes
from simulator.laser import Laser, LaserParams
from stages.errors import ParameterError
from stages.params import from_dict


def wall_at(x: float, entity_id: int = 0) -> Shapes:
    """A long wall across the laser's view at distance ``x`` ahead (the map's x axis)."""
    return Shapes.from_parts([Part.segment([x, -1000.0], [x, 1000.0])], (0.0, 0.0, 0.0), entity_id)


def test_defaults_and_beam_geometry():
    p = LaserParams()
    assert (p.n_beams, p.rate_hz, p.range_max, p.range_min, p.quantum, p.noise_sigma) == \
        (181, 12.0, 8.0, 0.02, 0.01, 0.005)
    assert p.mount == (0.10, 0.0, 0.0) and p.period == pytest.approx(1 / 12)
    a = p.angles
    assert a.shape == (181,) and a[0] == pytest.approx(-math.pi / 2)
    assert a[90] == pytest.approx(0.0, abs=1e-15)  # beam 90 straight ahead
    assert p.angle_max == pytest.approx(math.pi / 2) and a[-1] == pytest.approx(p.angle_max)
    assert np.allclose(np.diff(a), math.pi / 180)


def test_wide_laser():
    w = LaserParams.wide()
    assert w.n_beams == 811 and len(w.angles) == 811
    assert w.angle_min == pytest.approx(math.radians(-135))
    assert w.angle_max == pytest.approx(math.radians(135))
    assert w.angle_increment == pytest.approx(math.radians(1 / 3))
    assert LaserParams.wide(range_max=12.0).range_max == 12.0
    assert Laser(w).scan((0.0, 0.0, 0.0), Shapes.empty(), np.random.default_rng(0))[0].shape == (811,)


def test_parameter_validation():
    with pytest.raises(ParameterError, match=r"LaserParams\.range_max = -1\.0 is below its minimum"):
        LaserParams(range_max=-1.0)
    with pytest.raises(ParameterError, match=r"LaserParams\.range_min = 9\.0 m must be below range_max"):
        LaserParams(range_min=9.0)  # not below range_max
    with pytest.raises(ParameterError, match=r"LaserParams\.n_beams = 0 is below its minimum 1"):
        LaserParams(n_beams=0)
    with pytest.raises(ParameterError, match=r"LaserParams\.n_beams = 181\.0 must be an integer"):
        LaserParams(n_beams=181.0)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match=r"LaserParams\.noise_sigma = -0\.001 is below its minimum"):
        LaserParams(noise_sigma=-0.001)
    with pytest.raises(ParameterError, match=r"LaserParams\.angle_increment is 0"):
        LaserParams(angle_increment=0.0)
    with pytest.raises(ParameterError, match=r"LaserParams: 400 beams .* span more than 2π"):
        LaserParams(n_beams=400, angle_increment=math.pi / 180)  # more than a full turn
    with pytest.raises(ParameterError, match=r"LaserParams\.rate_hz is NaN"):
        LaserParams(rate_hz=float("nan"))
    assert from_dict(LaserParams, {"range_max": 10, "n_beams": 361}).range_max == 10.0


def test_exact_ranges_without_noise_or_quantisation():
    laser = Laser(LaserParams(noise_sigma=0.0, quantum=0.0))
    ranges, labels, true_dist = laser.scan((0.0, 0.0, 0.0), wall_at(3.0, entity_id=4),
                                           np.random.default_rng(0))
    assert ranges.dtype == np.float32 and labels.dtype == np.int32 and true_dist.dtype == np.float64
    seen = np.abs(laser.angles) < math.acos(3.0 / 8.0)  # beyond that angle the wall is farther than 8 m
    assert np.allclose(true_dist[seen], 3.0 / np.cos(laser.angles[seen]), rtol=1e-12)
    assert np.allclose(ranges[seen], true_dist[seen], rtol=1e-6)
    assert (labels[seen] == 4).all() and (labels[~seen] == -1).all() and np.isinf(ranges[~seen]).all()


def test_laser_frame_is_rotated_by_the_pose():
    laser = Laser(LaserParams(noise_sigma=0.0))
    wall = Shapes.from_parts([Part.segment([-100.0, 2.5], [100.0, 2.5])], (0.0, 0.0, 0.0), 1)
    ranges, labels, _ = laser.scan((1.0, 0.5, math.pi / 2), wall, np.random.default_rng(0))
    assert ranges[90] == pytest.approx(2.0) and labels[90] == 1  # beam 90 points along +y now
    assert laser.pose_in_map((1.0, 2.0, math.pi / 2)) == pytest.approx((1.0, 2.1, math.pi / 2))


def test_ranges_are_quantised_to_whole_centimetres():
    laser = Laser(LaserParams())
    rng = np.random.default_rng(5)
    for x in (1.234, 2.0, 5.555):
        ranges, _, _ = laser.scan((0.0, 0.0, 0.0), wall_at(x), rng)
        r = ranges[np.isfinite(ranges)].astype(np.float64)
        assert r.size > 50
        assert np.allclose(r / 0.01, np.round(r / 0.01), atol=1e-4)


def errors(laser: Laser, rng: np.random.Generator, n_scans: int = 200) -> np.ndarray:
    """Measured minus true range (m) of every return over ``n_scans`` scans of a wall 3 m ahead."""
    out = []
    for _ in range(n_scans):
        ranges, _, true_dist = laser.scan((0.0, 0.0, 0.0), wall_at(3.0), rng)
        ok = np.isfinite(ranges)
        out.append(ranges[ok] - true_dist[ok])
    return np.concatenate(out)


def test_noise_statistics_over_many_scans():
    rng = np.random.default_rng(11)
    raw = Laser(LaserParams(quantum=0.0))
    err = errors(raw, rng)
    assert err.size > 20_000
    # With ~30000 samples the standard error of the std is ~0.4 %: 3 % is a safe band.
    assert abs(err.mean()) < 2e-4
    assert err.std() == pytest.approx(0.005, rel=0.03)
    # With the 1 cm quantum the error also gets the rounding's q²/12 (Sheppard), still unbiased.
    quant = Laser(LaserParams())
    errq = errors(quant, rng)
    assert abs(errq.mean()) < 2e-4
    assert errq.std() == pytest.approx(math.sqrt(0.005 ** 2 + 0.01 ** 2 / 12), rel=0.04)


def test_same_seed_same_scan_and_noise_stream_independent_of_geometry():
    laser = Laser(LaserParams())
    scene = Shapes.concat([wall_at(4.0), Shapes.from_parts([Part.circle([2.0, 0.3], 0.2)], (0, 0, 0), 3)])
    a = laser.scan((0.1, 0.0, 0.2), scene, np.random.default_rng(42))
    b = laser.scan((0.1, 0.0, 0.2), scene, np.random.default_rng(42))
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    c = laser.scan((0.1, 0.0, 0.2), scene, np.random.default_rng(43))
    assert not np.array_equal(a[0], c[0])
    # the stream advances by one normal per beam whatever is (or is not) in view
    r1, r2 = np.random.default_rng(9), np.random.default_rng(9)
    laser.scan((0.0, 0.0, 0.0), scene, r1)
    laser.scan((0.0, 0.0, 0.0), Shapes.empty(), r2)
    assert r1.normal() == r2.normal()


def test_beyond_range_max_is_no_return():
    laser = Laser(LaserParams())
    ranges, labels, true_dist = laser.scan((0.0, 0.0, 0.0), wall_at(9.0), np.random.default_rng(0))
    assert np.isinf(ranges).all() and (labels == -1).all() and np.isinf(true_dist).all()
    # a wall right at range_max: returns never read more than range_max
    ranges, labels, true_dist = laser.scan((0.0, 0.0, 0.0), wall_at(7.995), np.random.default_rng(1))
    fin = np.isfinite(ranges)
    assert 0 < fin.sum() < 181
    assert (ranges[fin] <= 8.0).all() and (labels[fin] == 0).all() and (labels[~fin] == -1).all()


def test_hits_closer_than_range_min_read_range_min():
    # the laser sits inside a 2 cm box: every beam hits it closer than range_min
    box = Shapes.from_parts([Part.poly([[-0.01, -0.01], [0.01, -0.01], [0.01, 0.01], [-0.01, 0.01]])],
                            (0.0, 0.0, 0.0), 2)
    ranges, labels, true_dist = Laser(LaserParams(noise_sigma=0.0)).scan((0.0, 0.0, 0.0), box,
                                                                         np.random.default_rng(0))
    assert (true_dist < 0.02).all()
    assert np.all(ranges == np.float32(0.02)) and (labels == 2).all()
    # with noise, some are pushed above range_min, and none reads less (even a negative noisy range)
    noisy = Laser(LaserParams(noise_sigma=0.02))
    ranges, labels, _ = noisy.scan((0.0, 0.0, 0.0), box, np.random.default_rng(0))
    assert np.all(ranges >= np.float32(0.02)) and np.any(ranges > np.float32(0.02)) and (labels == 2).all()


def test_angles_are_read_only():
    laser = Laser(LaserParams())
    with pytest.raises(ValueError, match="read-only"):
        laser.angles[0] = 1.0


def test_a_hit_that_noise_carries_beyond_range_max_is_no_return():
    """No return is judged on the measured (noisy) range, not the true distance: a wall 1 cm inside
    range_max with 5 cm of noise reads +inf wherever true + σ·n exceeds range_max (the noise stream
    is one normal per beam, so n is the generator's first 181 normals)."""
    p = LaserParams(noise_sigma=0.05, quantum=0.0)
    ranges, labels, true_dist = Laser(p).scan((0.0, 0.0, 0.0), wall_at(7.99), np.random.default_rng(5))
    n = np.random.default_rng(5).normal(size=p.n_beams)
    seen = np.isfinite(true_dist)                                      # within 8 m: the beams near ahead
    beyond = seen & (true_dist + p.noise_sigma * n > p.range_max)
    assert beyond.any() and (seen & ~beyond).any()
    assert np.isinf(ranges[beyond]).all() and (labels[beyond] == -1).all()
    assert np.isfinite(ranges[seen & ~beyond]).all()
    assert np.isinf(ranges[~seen]).all()


def test_range_min_equal_to_range_max_is_refused():
    with pytest.raises(ParameterError, match=r"LaserParams\.range_min = 8\.0 m must be below range_max = 8\.0 m"):
        LaserParams(range_min=8.0)


def test_two_beams_need_a_non_zero_increment():
    with pytest.raises(ParameterError, match=r"LaserParams\.angle_increment is 0 with 2 beams"):
        LaserParams(n_beams=2, angle_increment=0.0)
    assert LaserParams(n_beams=1, angle_increment=0.0).angles.tolist() == [-math.pi / 2]


def test_a_range_quantised_onto_range_max_is_in_range():
    """3 · 0.1 is 0.30000000000000004 in floating point, an ulp above a 0.3 m range_max: still a return."""
    p = LaserParams(range_max=0.3, range_min=0.02, quantum=0.1, noise_sigma=0.0)
    ranges, labels, true_dist = Laser(p).scan((0.0, 0.0, 0.0), wall_at(0.28, entity_id=3), np.random.default_rng(0))
    assert true_dist[90] == pytest.approx(0.28, abs=1e-15)
    assert ranges[90] == np.float32(0.3) and labels[90] == 3


def test_mount_offset_to_the_left():
    p = LaserParams(mount_x=0.10, mount_y=0.05, mount_theta=0.2)
    assert p.mount == (0.10, 0.05, 0.2)
    # base at (1, 2) facing +y: the robot's left (+y in its frame) is the map's −x
    assert Laser(p).pose_in_map((1.0, 2.0, math.pi / 2)) == pytest.approx((0.95, 2.1, math.pi / 2 + 0.2), abs=1e-12)
