import math
import warnings

import numpy as np
import pytest

import simulator.raycast as raycast
from simulator.geometry import Part, Shapes
from simulator.raycast import cast


def segs(*pairs, ids=None) -> Shapes:
    """Shapes holding only the segments ``((ax, ay), (bx, by)), ...``."""
    a = np.array([p[0] for p in pairs], dtype=float).reshape(-1, 2)
    b = np.array([p[1] for p in pairs], dtype=float).reshape(-1, 2)
    sid = np.zeros(len(a), np.int32) if ids is None else np.asarray(ids, np.int32)
    z2 = np.zeros((0, 2))
    return Shapes(a, b, sid, z2, np.zeros(0), np.zeros(0, np.int32))


def circles(*specs, ids=None) -> Shapes:
    """Shapes holding only the circles ``((cx, cy), r), ...``."""
    c = np.array([s[0] for s in specs], dtype=float).reshape(-1, 2)
    r = np.array([s[1] for s in specs], dtype=float)
    cid = np.zeros(len(c), np.int32) if ids is None else np.asarray(ids, np.int32)
    z2 = np.zeros((0, 2))
    return Shapes(z2, z2.copy(), np.zeros(0, np.int32), c, r, cid)


def reference_cast(origin, angles, shapes, max_range):
    """Brute force, one beam and one shape at a time, straight from the textbook formulas."""
    ox, oy = map(float, origin)
    dist = np.full(len(angles), np.inf)
    ids = np.full(len(angles), -1, np.int32)
    for i, th in enumerate(angles):
        dx, dy = math.cos(th), math.sin(th)
        best, best_id = math.inf, -1
        for (ax, ay), (bx, by), sid in zip(shapes.seg_a, shapes.seg_b, shapes.seg_id):
            ex, ey = bx - ax, by - ay
            wx, wy = ax - ox, ay - oy
            den = dx * ey - dy * ex
            if den == 0.0:
                continue
            t = (wx * ey - wy * ex) / den
            s = (wx * dy - wy * dx) / den
            if t >= 0.0 and 0.0 <= s <= 1.0 and t < best:
                best, best_id = t, int(sid)
        for (cx, cy), r, cid in zip(shapes.circ_c, shapes.circ_r, shapes.circ_id):
            mx, my = ox - cx, oy - cy
            c = mx * mx + my * my - r * r
            if c <= 0.0:
                continue  # origin inside (or on): ignored
            b = dx * mx + dy * my
            disc = b * b - c
            if disc < 0.0:
                continue
            t = -b - math.sqrt(disc)
            if t >= 0.0 and t < best:
                best, best_id = t, int(cid)
        if best <= max_range:
            dist[i], ids[i] = best, best_id
    return dist, ids


def random_scene(rng: np.random.Generator, n_seg: int = 150, n_circ: int = 40, size: float = 9.0) -> Shapes:
    a = rng.uniform(-size, size, (n_seg, 2))
    b = a + rng.uniform(-1.5, 1.5, (n_seg, 2))
    return Shapes(a, b, rng.integers(0, 50, n_seg).astype(np.int32),
                  rng.uniform(-size, size, (n_circ, 2)), rng.uniform(0.02, 0.4, n_circ),
                  rng.integers(50, 100, n_circ).astype(np.int32))


def test_wall_perpendicular_and_oblique_beams(cull):
    wall = segs(((2.0, -50.0), (2.0, 50.0)), ids=[7])
    angles = np.radians(np.linspace(-80, 80, 161))
    dist, ids = cast((0.0, 0.0), angles, wall, 100.0)
    assert dist.dtype == np.float64 and ids.dtype == np.int32
    assert np.allclose(dist, 2.0 / np.cos(angles), rtol=1e-12)
    assert (ids == 7).all()
    assert dist[80] == pytest.approx(2.0, abs=1e-15)  # the beam straight at the wall


def test_horizontal_wall_from_an_offset_origin():
    wall = segs(((-100.0, 3.0), (100.0, 3.0)), ids=[4])
    angles = np.radians(np.linspace(20, 160, 57))
    dist, ids = cast((1.5, -1.0), angles, wall, 1000.0)
    assert np.allclose(dist, 4.0 / np.sin(angles), rtol=1e-12)
    assert (ids == 4).all()


def test_circle_head_on_off_axis_and_tangent(cull):
    circ = circles(((5.0, 0.0), 0.5), ids=[3])
    dist, ids = cast((0.0, 0.0), [0.0], circ, 10.0)
    assert dist[0] == pytest.approx(4.5, abs=1e-12) and ids[0] == 3
    # off axis: the first crossing of the quadratic
    th = 0.05
    dist, _ = cast((0.0, 0.0), [th], circ, 10.0)
    b = -5.0 * math.cos(th)
    assert dist[0] == pytest.approx(-b - math.sqrt(b * b - (25.0 - 0.25)), rel=1e-12)
    # tangent: the ray grazes the circle at (5, 0)
    tangent = circles(((5.0, 1.0), 1.0), ids=[2])
    dist, ids = cast((0.0, 0.0), [0.0], tangent, 10.0)
    assert dist[0] == pytest.approx(5.0, abs=1e-9) and ids[0] == 2
    # just past the tangent: a miss
    dist, ids = cast((0.0, 0.0), [-1e-6], tangent, 10.0)
    assert dist[0] == np.inf and ids[0] == -1


def test_circle_behind_or_beside_is_missed(cull):
    circ = circles(((-3.0, 0.0), 0.5), ((0.0, 4.0), 0.5))
    dist, ids = cast((0.0, 0.0), [0.0, -math.pi / 2, 0.3], circ, 10.0)
    assert np.all(dist == np.inf) and np.all(ids == -1)


def test_beam_that_misses_everything(cull):
    scene = Shapes.concat([segs(((2.0, 1.0), (2.0, 2.0)), ids=[1]), circles(((0.0, 3.0), 0.3), ids=[2])])
    dist, ids = cast((0.0, 0.0), [0.0, math.pi, -math.pi / 2], scene, 8.0)
    assert np.all(np.isinf(dist)) and np.all(dist > 0) and np.all(ids == -1)


def test_nearest_of_two_overlapping_shapes_wins(cull):
    # A circle of radius 1 at (4, 0) with a wall through it at x = 3.5 (the wall is inside the circle
    # on the beam axis, so the circle is nearer there; at 30° the circle is missed and the wall is hit).
    scene = Shapes.concat([segs(((3.5, -3.0), (3.5, 3.0)), ids=[5]), circles(((4.0, 0.0), 1.0), ids=[3])])
    angles = [0.0, math.radians(30.0)]
    dist, ids = cast((0.0, 0.0), angles, scene, 10.0)
    assert dist[0] == pytest.approx(3.0) and ids[0] == 3
    assert dist[1] == pytest.approx(3.5 / math.cos(math.radians(30.0))) and ids[1] == 5
    # two overlapping boxes: the nearer front face wins, whichever is listed first
    near = Shapes.from_parts([Part.poly([[2, -1], [3, -1], [3, 1], [2, 1]])], (0, 0, 0), 11)
    far = Shapes.from_parts([Part.poly([[2.5, -2], [4, -2], [4, 2], [2.5, 2]])], (0, 0, 0), 12)
    for scene in (Shapes.concat([near, far]), Shapes.concat([far, near])):
        dist, ids = cast((0.0, 0.0), [0.0, 0.1], scene, 10.0)
        assert np.allclose(dist, [2.0, 2.0 / math.cos(0.1)]) and (ids == 11).all()


def test_segment_end_points_are_hit(cull):
    seg = segs(((2.0, 0.0), (2.0, 1.0)), ids=[9])
    top = math.atan2(1.0, 2.0)
    dist, ids = cast((0.0, 0.0), [0.0, top, top + 1e-6, -1e-6], seg, 10.0)
    assert dist[0] == pytest.approx(2.0, abs=1e-15) and ids[0] == 9
    assert dist[1] == pytest.approx(math.sqrt(5.0), rel=1e-12) and ids[1] == 9
    assert np.isinf(dist[2:]).all() and (ids[2:] == -1).all()


def test_beams_through_polygon_vertices_do_not_leak(cull):
    rng = np.random.default_rng(3)
    for _ in range(20):
        verts = rng.uniform(-1, 1, (7, 2))
        centre = rng.uniform(3, 6, 2)
        hull = verts[np.argsort(np.arctan2(verts[:, 1], verts[:, 0]))] * 0.8 + centre
        poly = Shapes.from_parts([Part.poly(hull)], (0, 0, 0), 1)
        # aim exactly at every vertex; a leak would give +inf
        angles = np.arctan2(hull[:, 1], hull[:, 0])
        dist, ids = cast((0.0, 0.0), angles, poly, 20.0)
        assert np.all(np.isfinite(dist)) and np.all(ids == 1)
        assert np.all(dist <= np.hypot(hull[:, 0], hull[:, 1]) * (1 + 1e-12))


def test_parallel_and_collinear_rays_do_not_hit(cull):
    scene = segs(((1.0, 1.0), (3.0, 1.0)), ((1.0, 0.0), (3.0, 0.0)))
    dist, ids = cast((0.0, 0.0), [0.0], scene, 10.0)
    assert dist[0] == np.inf and ids[0] == -1


def test_max_range_cut_off(cull):
    wall = segs(((5.0, -1.0), (5.0, 1.0)), ids=[1])
    circ = circles(((0.0, 5.0), 0.5), ids=[2])
    scene = Shapes.concat([wall, circ])
    angles = [0.0, math.pi / 2]
    d, i = cast((0.0, 0.0), angles, scene, 4.4)
    assert np.isinf(d).all() and (i == -1).all()
    d, i = cast((0.0, 0.0), angles, scene, 4.6)
    assert np.isinf(d[0]) and i[0] == -1 and d[1] == pytest.approx(4.5) and i[1] == 2
    d, i = cast((0.0, 0.0), angles, scene, 5.1)
    assert np.allclose(d, [5.0, 4.5]) and list(i) == [1, 2]
    d, i = cast((0.0, 0.0), angles, scene, np.inf)
    assert np.allclose(d, [5.0, 4.5])


def test_origin_inside_a_circle_ignores_it(cull):
    scene = Shapes.concat([circles(((0.2, 0.0), 1.0), ids=[6]), segs(((3.0, -5.0), (3.0, 5.0)), ids=[0])])
    dist, ids = cast((0.0, 0.0), [0.0, 0.5], scene, 10.0)
    assert np.allclose(dist, [3.0, 3.0 / math.cos(0.5)]) and (ids == 0).all()


def test_origin_on_a_segment_is_at_distance_zero(cull):
    scene = Shapes.concat([segs(((-1.0, 0.0), (1.0, 0.0)), ids=[8]), segs(((0.0, 2.0), (1.0, 2.0)), ids=[1])])
    dist, ids = cast((0.0, 0.0), [math.pi / 2, -math.pi / 2, 0.0], scene, 10.0)
    assert list(dist[:2]) == [0.0, 0.0] and list(ids[:2]) == [8, 8]
    assert dist[2] == np.inf and ids[2] == -1  # along the segment: parallel, no hit


def test_empty_inputs(cull):
    wall = segs(((2.0, -1.0), (2.0, 1.0)))
    d, i = cast((0.0, 0.0), np.zeros(0), wall, 8.0)
    assert d.shape == (0,) and i.shape == (0,) and d.dtype == np.float64 and i.dtype == np.int32
    d, i = cast((0.0, 0.0), np.linspace(-1, 1, 5), Shapes.empty(), 8.0)
    assert np.isinf(d).all() and (i == -1).all() and i.dtype == np.int32
    d, _ = cast((0.0, 0.0), [0.0], wall, 8.0)  # N > 0, M = 0
    assert d[0] == pytest.approx(2.0)
    d, _ = cast((0.0, 0.0), [0.0], circles(((3.0, 0.0), 1.0)), 8.0)  # N = 0, M > 0
    assert d[0] == pytest.approx(2.0)


def test_no_numpy_warnings(cull):
    # collinear (1), through the origin (2), and a point segment (3); a circle around the origin (4),
    # one ahead (5); the same scene without segment 2
    collinear, through, point = ((1.0, 0.0), (3.0, 0.0)), ((0.0, -1.0), (0.0, 1.0)), ((2.0, 2.0), (2.0, 2.0))
    circ = (((0.0, 0.0), 0.5), ((2.0, 0.0), 0.5))
    scene = Shapes.concat([segs(collinear, through, point, ids=[1, 2, 3]), circles(*circ, ids=[4, 5])])
    rest = Shapes.concat([segs(collinear, point, ids=[1, 3]), circles(*circ, ids=[4, 5])])
    angles = np.linspace(-math.pi, math.pi, 361)              # 1° apart, angles[180] = 0
    got = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name, sc in (("scene", scene), ("rest", rest)):
            for max_range in (8.0, np.inf):
                got[name, max_range] = cast((0.0, 0.0), angles, sc, max_range)
    for max_range in (8.0, np.inf):
        # the origin lies on segment 2: every beam (none exactly along it) hits it at distance 0
        d, i = got["scene", max_range]
        assert (d == 0.0).all() and (i == 2).all()
        # without it: only circle 5, within asin(0.5 / 2) = 14.5° of the x axis, 1.5 m ahead at 0°; the
        # collinear segment is parallel, the point segment never hit, the circle around the origin ignored
        d, i = got["rest", max_range]
        assert np.flatnonzero(i == 5).tolist() == list(range(180 - 14, 180 + 15))
        assert (i[i != 5] == -1).all() and np.isinf(d[i == -1]).all()
        assert d[180] == pytest.approx(1.5) and np.all((d[i == 5] >= 1.5) & (d[i == 5] < 2.0))
        for name in ("scene", "rest"):
            rd, ri = reference_cast((0.0, 0.0), angles, scene if name == "scene" else rest, max_range)
            d, i = got[name, max_range]
            fin = np.isfinite(rd)
            assert np.array_equal(i, ri) and np.array_equal(fin, np.isfinite(d))
            assert np.allclose(d[fin], rd[fin], rtol=1e-9, atol=1e-12)


@pytest.fixture(params=["auto", "always", "never"])
def cull(request, monkeypatch):
    """Run a test with the size-dependent culls as shipped, forced on, or off."""
    if request.param != "auto":
        n = 0 if request.param == "always" else 10**9
        monkeypatch.setattr(raycast, "_CULL_MIN_SEGMENTS", n)
        monkeypatch.setattr(raycast, "_CULL_MIN_CIRCLES", n)
    return request.param


@pytest.mark.parametrize("fan", ["laser180", "laser270", "narrow", "full", "random"])
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_brute_force_and_the_cull_changes_nothing(fan, seed, cull):
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    origin = rng.uniform(-2, 2, 2)
    heading = rng.uniform(-math.pi, math.pi)
    angles = {
        "laser180": heading + np.radians(np.arange(-90, 91, 1.0)),
        "laser270": heading + np.linspace(-0.75 * math.pi, 0.75 * math.pi, 271),
        "narrow": heading + np.linspace(-0.2, 0.2, 41),
        "full": np.linspace(-math.pi, math.pi, 360, endpoint=False),
        "random": rng.uniform(-10, 10, 200),
    }[fan]
    max_range = 8.0
    dist, ids = cast(origin, angles, scene, max_range)
    ref_d, ref_i = reference_cast(origin, angles, scene, max_range)
    assert np.array_equal(np.isinf(dist), np.isinf(ref_d))
    fin = np.isfinite(ref_d)
    assert fin.sum() > len(angles) // 4  # the scene is dense enough to test something
    assert np.allclose(dist[fin], ref_d[fin], rtol=1e-9, atol=1e-12)
    assert np.array_equal(ids, ref_i)
    # without the range cull (huge max_range), cut off afterwards: the same answer
    far_d, far_i = cast(origin, angles, scene, 1e9)
    far_i = np.where(far_d <= max_range, far_i, -1)
    far_d = np.where(far_d <= max_range, far_d, np.inf)
    assert np.array_equal(np.isinf(dist), np.isinf(far_d))
    assert np.allclose(dist[fin], far_d[fin], rtol=1e-12, atol=0.0) and np.array_equal(ids, far_i)


def test_beam_order_and_unsorted_angles_do_not_matter():
    rng = np.random.default_rng(7)
    scene = random_scene(rng)
    angles = np.radians(np.arange(-90, 91, 1.0))
    perm = rng.permutation(len(angles))
    d, i = cast((0.3, -0.2), angles, scene, 8.0)
    dp, ip = cast((0.3, -0.2), angles[perm], scene, 8.0)
    assert np.array_equal(d[perm], dp) and np.array_equal(i[perm], ip)


def test_origin_on_a_circle_rim_ignores_it(cull):
    # the origin lies on the rim of the unit circle round (1, 0): |C|² − r² = 0 exactly
    scene = Shapes.concat([circles(((1.0, 0.0), 1.0), ids=[6]), segs(((3.0, -5.0), (3.0, 5.0)), ids=[2])])
    dist, ids = cast((0.0, 0.0), [0.0, 0.5], scene, 10.0)
    assert np.allclose(dist, [3.0, 3.0 / math.cos(0.5)], rtol=1e-12) and (ids == 2).all()


def test_long_wall_with_both_ends_out_of_range_is_hit(cull):
    # both end points are 50.2 m away, the wall's nearest point 5 m: within range, whatever the cull
    wall = segs(((5.0, -50.0), (5.0, 50.0)), ids=[4])
    dist, ids = cast((0.0, 0.0), [0.0, 0.3], wall, 6.0)
    assert np.allclose(dist, [5.0, 5.0 / math.cos(0.3)], rtol=1e-12) and (ids == 4).all()
    dist, ids = cast((0.0, 0.0), [0.0, 0.3], wall, 4.9)
    assert np.isinf(dist).all() and (ids == -1).all()


def test_hit_exactly_at_max_range_is_returned(cull):
    # circle of radius 1 at (3, 0): the beam along x hits at t = 2 exactly (score (3 + 1) / 8 = 1/2)
    circ = circles(((3.0, 0.0), 1.0), ids=[5])
    dist, ids = cast((0.0, 0.0), [0.0], circ, 2.0)
    assert dist[0] == 2.0 and ids[0] == 5
    dist, ids = cast((0.0, 0.0), [0.0], circ, 1.999)
    assert np.isinf(dist[0]) and ids[0] == -1


def test_origin_at_a_segment_end_point_is_at_distance_zero(cull):
    # the origin is the end point A of segment 3: closed segments contain their end points
    scene = segs(((0.0, 0.0), (1.0, 0.0)), ((-5.0, 4.0), (5.0, 4.0)), ids=[3, 1])
    dist, ids = cast((0.0, 0.0), [math.pi / 2, -math.pi / 2, math.pi / 4], scene, 10.0)
    assert list(dist) == [0.0, 0.0, 0.0] and list(ids) == [3, 3, 3]
    dist, ids = cast((0.0, 0.0), [0.0], scene, 10.0)  # along the segment: parallel, no hit
    assert np.isinf(dist[0]) and ids[0] == -1


def test_circle_straddling_the_edge_of_the_fan_is_hit(cull):
    # the 180° fan looks along +x; the circle's centre is behind the origin (x = −0.3) but its rim
    # reaches into the fan: the beam at +90° hits it at y = 2 − √(0.5² − 0.3²) = 1.6
    circ = circles(((-0.3, 2.0), 0.5), ids=[7])
    angles = np.radians(np.arange(-90, 91, 1.0))
    dist, ids = cast((0.0, 0.0), angles, circ, 10.0)
    assert dist[180] == pytest.approx(1.6, abs=1e-12) and ids[180] == 7
    assert np.isinf(dist[:170]).all() and (ids[:170] == -1).all()


def test_wrap_angle_scalars_and_arrays():
    from simulator.geometry import wrap_angle

    assert wrap_angle(1.5 * math.pi) == pytest.approx(-0.5 * math.pi, abs=1e-15)
    assert wrap_angle(math.pi) == -math.pi and wrap_angle(0.5) == 0.5
    got = wrap_angle(np.array([1.5 * math.pi, -1.5 * math.pi, math.pi, 7.0, 0.5]))
    assert isinstance(got, np.ndarray)
    assert np.allclose(got, [-0.5 * math.pi, 0.5 * math.pi, -math.pi, 7.0 - 2 * math.pi, 0.5], atol=1e-15)
