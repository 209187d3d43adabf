"""Scan alignment by angular constraints (thesis §5.3, eq. 5.1–5.4): every error vector on hand-built
cases with their zero cases, a loop-by-loop reference implementation of the equations against the
vectorised core, the analytic Jacobian, BV's invariance to a common rigid motion, and both solvers
on simulated scans of the recycle-bin seen from a circle around it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator.laser import Laser, LaserParams
from ring_models import circle_model
from stages import align as A
from stages.align import (
    AlignParams,
    Scan,
    ShapeModel,
    align,
    apply_rigid_motion,
    boundary_violation,
    compose_pose,
    error_vectors,
    fit_rigid_motion,
    invert_pose,
    max_exterior_error,
    pose_errors,
)
from stages.errors import InputError, ParameterError

DEG = math.pi / 180
FAN = np.array([-10 * DEG, 0.0, 10 * DEG])  # three beams: RightBound, the object, LeftBound


def one_beam(r: float, fan: np.ndarray = FAN) -> Scan:
    """A scan whose middle beam hits the object at range ``r``: LO = RO = 0°, LB = +10°, RB = −10°."""
    ranges = np.full(fan.size, np.inf)
    ranges[fan.size // 2] = r
    return Scan(ranges, [fan.size // 2], fan)


def aimed(laser_xy, points, spread: float = 5 * DEG) -> tuple[Scan, tuple[float, float, float]]:
    """A scan from a laser at ``laser_xy`` facing +x whose object endpoints are ``points`` (given in the
    order of their bearings), each bound beam ``spread`` beyond the object, and the laser's pose."""
    o = np.asarray(laser_xy, dtype=float)
    ang = [math.atan2(q[1] - o[1], q[0] - o[0]) for q in points]
    fan = np.array([ang[0] - spread, *ang, ang[-1] + spread])
    r = np.array([np.inf, *(math.hypot(q[0] - o[0], q[1] - o[1]) for q in points), np.inf])
    return Scan(r, np.arange(1, len(points) + 1), fan), (float(o[0]), float(o[1]), 0.0)


# --- the data model --------------------------------------------------------------------------------------

def test_object_and_bound_beams_follow_the_angles_not_the_indices() -> None:
    r = np.full(7, np.inf)
    r[2:5] = 1.0
    up = Scan.from_fan(r, [2, 3, 4], -0.3, 0.1)
    assert (up.left_object, up.right_object, up.left_bound, up.right_bound) == (4, 2, 5, 1)
    down = Scan.from_fan(r, [2, 3, 4], 0.3, -0.1)       # a clockwise fan: index 0 is the leftmost
    assert (down.left_object, down.right_object, down.left_bound, down.right_bound) == (2, 4, 1, 5)
    edge = Scan.from_fan(np.ones(7), [0, 1], -0.3, 0.1)
    assert edge.right_bound is None and edge.left_bound == 2
    assert np.allclose(up.endpoints((1.0, 2.0, math.pi / 2)),
                       [[1 + math.cos(math.pi / 2 - 0.1), 2 + math.sin(math.pi / 2 - 0.1)],
                        [1.0, 3.0], [1 + math.cos(math.pi / 2 + 0.1), 2 + math.sin(math.pi / 2 + 0.1)]])


def test_scan_from_labels_takes_the_entitys_beams() -> None:
    s = Scan.from_labels([1.0, 2.0, 3.0, np.inf], [0, 4, 4, -1], 4, [-0.1, 0.0, 0.1, 0.2])
    assert s.support.tolist() == [1, 2]


@pytest.mark.parametrize("ranges, support, angles, match", [
    ([1.0, 1.0], [], [0.0, 0.1], "support is empty"),
    ([1.0, 1.0], [2], [0.0, 0.1], "outside 0..1"),
    ([1.0, np.inf], [1], [0.0, 0.1], "beam 1 has range inf"),
    ([1.0, 1.0, 1.0], [1], [0.0, 0.2, 0.1], "strictly monotonic"),
    ([1.0, 1.0], [0], [0.0, 0.1, 0.2], "2 ranges but 3 beam angles"),
])
def test_bad_scans_are_refused(ranges, support, angles, match) -> None:
    with pytest.raises(InputError, match=match):
        Scan(np.array(ranges), np.array(support, dtype=int), np.array(angles))


def test_bad_models_and_parameters_are_refused() -> None:
    with pytest.raises(InputError, match=r"2 scans need \(2, 3\) poses"):
        ShapeModel((one_beam(1.0), one_beam(1.0)), np.zeros((3, 3)))
    with pytest.raises(ParameterError, match="solver = 'simplex' is unknown; valid: lm, nelder-mead"):
        AlignParams(solver="simplex")
    with pytest.raises(ParameterError, match="interior_rule"):
        AlignParams(interior_rule="both")
    with pytest.raises(ParameterError, match="pose_sigma_xy"):
        AlignParams(pose_sigma_xy=0.0)


def test_a_bound_beam_as_far_as_the_object_does_not_occlude_it() -> None:
    # "a bound beam whose return is nearer than the adjacent object beam": an equal range (a flat
    # surface running on, or the range quantum) hides nothing
    r = np.array([1.0, 1.0, 1.0, 1.0, np.inf])
    S = Scan(r, [1, 2], np.array([-0.2, -0.1, 0.0, 0.1, 0.2]))
    assert not S.bounds_occluded() and S.unusable() == ""
    nearer = Scan(np.array([0.99, 1.0, 1.0, 1.0, np.inf]), [1, 2], S.angles)
    assert nearer.bounds_occluded() and nearer.unusable() == "occluded"


# --- exterior errors (eq. 5.1–5.2) ------------------------------------------------------------------------

def test_exterior_error_is_the_vector_to_the_violated_bound_ray() -> None:
    # T at the origin facing +x bounds the object by rays at ±10°; S's one endpoint lands at (1, 0.5),
    # 26.6° from T's axis: beyond T's left bound. vec = the foot of the perpendicular on the ray − q.
    T = one_beam(1.0)
    S = one_beam(1.0)
    M = ShapeModel((S, T), [(1.0, 1.5, -math.pi / 2), (0.0, 0.0, 0.0)])
    ev = error_vectors(M)
    q = np.array([1.0, 0.5])
    d = np.array([math.cos(10 * DEG), math.sin(10 * DEG)])
    expected = (q @ d) * d - q
    assert np.allclose(ev.e_L[0, 1], expected)
    assert np.allclose(expected, [0.05535, -0.31391], atol=1e-5)
    assert np.allclose(ev.e_R[0, 1], 0.0)
    # the mirror image violates the right bound instead
    Mr = ShapeModel((S, T), [(1.0, -1.5, math.pi / 2), (0.0, 0.0, 0.0)])
    evr = error_vectors(Mr)
    assert np.allclose(evr.e_R[0, 1], expected * [1, -1]) and np.allclose(evr.e_L[0, 1], 0.0)
    # and the largest exterior error counts that right-bound vector (0.31875 m by hand)
    assert max_exterior_error(Mr) == pytest.approx(float(np.linalg.norm(expected)), rel=1e-9)
    assert max_exterior_error(Mr) == pytest.approx(0.31875, abs=1e-4) == max_exterior_error(M)


def test_exterior_error_is_zero_inside_the_bounds_and_the_longest_wins() -> None:
    T = one_beam(1.0)
    inside = ShapeModel((one_beam(1.0), T), [(1.0, 1.1, -math.pi / 2), (0.0, 0.0, 0.0)])  # q = (1, 0.1)
    assert np.allclose(error_vectors(inside).e_L[0, 1], 0.0)                       # U = {(0, 0)}
    # S with three endpoints beyond T's left bound: the farthest from the ray is e_L
    fan = np.array([-5, 0, 5, 10, 15]) * DEG
    r = np.array([np.inf, 1.0, 1.2, 1.4, np.inf])
    S = Scan(r, [1, 2, 3], fan)
    M = ShapeModel((S, T), [(1.0, 2.0, -math.pi / 2), (0.0, 0.0, 0.0)])
    pts = S.endpoints(M.poses[0])
    d = np.array([math.cos(10 * DEG), math.sin(10 * DEG)])
    vecs = (pts @ d)[:, None] * d - pts
    assert np.allclose(error_vectors(M).e_L[0, 1], vecs[np.argmax(np.linalg.norm(vecs, axis=1))])


def test_exterior_error_behind_the_laser_points_to_the_rays_origin() -> None:
    # q = (−1, 0.5) is 153° left of T's axis: beyond the left bound, behind the ray's origin
    M = ShapeModel((one_beam(1.0), one_beam(1.0)), [(-1.0, 1.5, -math.pi / 2), (0.0, 0.0, 0.0)])
    assert np.allclose(error_vectors(M).e_L[0, 1], [1.0, -0.5])


def test_exterior_error_counts_the_part_behind_the_rays_origin_when_choosing_the_longest() -> None:
    # two points of S beyond T's left bound: (0.5, 0.8) is 0.70 m beside the ray, (−1, 0.5) only 0.67 m
    # from the ray's line but behind its origin, 1.12 m from the ray itself: that one is e_L
    S, pS = aimed((0.0, 3.0), [(-1.0, 0.5), (0.5, 0.8)])
    ev = error_vectors(ShapeModel((S, one_beam(1.0)), [pS, (0.0, 0.0, 0.0)]))
    assert np.allclose(ev.e_L[0, 1], [1.0, -0.5]) and np.allclose(ev.e_R[0, 1], 0.0)


def test_a_point_straight_behind_the_laser_violates_one_bound_only() -> None:
    # behind T, 6° right of straight back (bearing −174°): beyond the right bound (through the branch
    # cut opposite the object), not the left one, though it lies on the left of the left bound's line
    right = ShapeModel((one_beam(1.0), one_beam(1.0)), [(-1.0, 0.9, -math.pi / 2), (0.0, 0.0, 0.0)])
    ev = error_vectors(right)                                  # S's point (−1, −0.1)
    assert np.allclose(ev.e_R[0, 1], [1.0, 0.1]) and np.allclose(ev.e_L[0, 1], 0.0)
    left = ShapeModel((one_beam(1.0), one_beam(1.0)), [(-1.0, 1.1, -math.pi / 2), (0.0, 0.0, 0.0)])
    ev = error_vectors(left)                                   # (−1, 0.1), bearing +174°
    assert np.allclose(ev.e_L[0, 1], [1.0, -0.1]) and np.allclose(ev.e_R[0, 1], 0.0)


def test_exterior_jacobian_matches_finite_differences() -> None:
    # e_L of the first exterior case: the derivatives with respect to both poses, heading included
    # (∂vec/∂φ = t n + h d), against central differences of the error vector itself
    M = ShapeModel((one_beam(1.0), one_beam(1.0)), [(1.0, 1.5, -math.pi / 2), (0.0, 0.0, 0.0)])
    pk = A.pack(M.scans)
    a, b = np.array([0]), np.array([1])
    poses = np.array(M.poses)
    E, Ja, Jb = A.block_errors(pk, poses, a, b, jacobian=True)
    assert np.linalg.norm(E[0, 0]) > 0.3
    eps = 1e-7
    for J, who in ((Ja, 0), (Jb, 1)):
        for k in range(3):
            d = np.zeros_like(poses)
            d[who, k] = eps
            fd = (A.block_errors(pk, poses + d, a, b)[0] - A.block_errors(pk, poses - d, a, b)[0]) / (2 * eps)
            assert np.allclose(J[0, 0, :, k], fd[0, 0], atol=1e-6)


# --- interior errors (eq. 5.3) ----------------------------------------------------------------------------

def test_interior_error_right_side() -> None:
    # S at the origin facing +x sees the object along 0° (RO = LO = 0°, bounds ±10°). T stands at
    # (1, −1), 45° right of S's axis, clockwise of S's right bound, facing +y.
    S = one_beam(1.0)
    far = ShapeModel((S, one_beam(1.3)), [(0.0, 0.0, 0.0), (1.0, -1.0, math.pi / 2)])  # x_T = (1, 0.3)
    # no point of x_T at or clockwise of S's right object ray: move T's point onto that ray
    assert np.allclose(error_vectors(far).e_I[0, 1], [0.0, -0.3])
    near = ShapeModel((S, one_beam(0.8)), [(0.0, 0.0, 0.0), (1.0, -1.0, math.pi / 2)])  # x_T = (1, −0.2)
    assert np.allclose(error_vectors(near).e_I[0, 1], 0.0)                        # W ≠ ∅


def test_interior_error_left_side_mirrors_the_right() -> None:
    S = one_beam(1.0)
    far = ShapeModel((S, one_beam(1.3)), [(0.0, 0.0, 0.0), (1.0, 1.0, -math.pi / 2)])  # x_T = (1, −0.3)
    assert np.allclose(error_vectors(far).e_I[0, 1], [0.0, 0.3])
    near = ShapeModel((S, one_beam(0.8)), [(0.0, 0.0, 0.0), (1.0, 1.0, -math.pi / 2)])
    assert np.allclose(error_vectors(near).e_I[0, 1], 0.0)


def test_interior_min_angle_drops_e_I_seen_from_nearly_s_line_of_sight() -> None:
    # T stands 2 m behind S, 0.1 m to its right (clockwise of S's right bound), and sees the object at
    # (1, 0.05), left of S's right object ray (0°): e_I = (0, −0.05). The lines of sight of S and T to
    # S's silhouette endpoint (1, 0) are 2.9° apart: T's beams could have missed S's one-beam sliver.
    S = one_beam(1.0)
    th = math.atan2(0.15, 2.0)
    M = ShapeModel((S, one_beam(math.hypot(2.0, 0.15))), [(0.0, 0.0, 0.0), (-1.0, -0.1, th)])
    assert np.allclose(error_vectors(M).e_I[0, 1], [0.0, -0.05])
    assert np.allclose(error_vectors(M, AlignParams(interior_min_angle=2.5 * DEG)).e_I[0, 1], [0.0, -0.05])
    assert np.allclose(error_vectors(M, AlignParams(interior_min_angle=5 * DEG)).e_I[0, 1], 0.0)
    # T 45° around (the right-side case above: lines of sight 90° apart) keeps its e_I under a 10° gate
    far = ShapeModel((S, one_beam(1.3)), [(0.0, 0.0, 0.0), (1.0, -1.0, math.pi / 2)])
    assert np.allclose(error_vectors(far, AlignParams(interior_min_angle=10 * DEG)).e_I[0, 1], [0.0, -0.3])
    # the objective and its Jacobian use the same gate (LM and the error vectors agree)
    ap = AlignParams(interior_min_angle=5 * DEG)
    assert boundary_violation(M, ap) == pytest.approx(0.0)
    assert align(M, ap).bv_before == pytest.approx(0.0) and align(M).bv_before == pytest.approx(0.05 ** 2)


def test_interior_min_angle_lowers_bv_at_the_true_poses_of_a_ring() -> None:
    # ring views of the recycle-bin 2π/24 apart: neighbours see each silhouette within 15°; at the true
    # poses the gate removes interior errors without touching the exterior ones
    truth, _ = circle_model(n=24, sigma_xy=0.0)
    full, gated = error_vectors(truth), error_vectors(truth, AlignParams(interior_min_angle=20 * DEG))
    assert np.array_equal(full.e_L, gated.e_L) and np.array_equal(full.e_R, gated.e_R)
    assert 0 < np.sum(gated.e_I ** 2) < 0.8 * np.sum(full.e_I ** 2)
    assert np.all((np.linalg.norm(gated.e_I, axis=-1) == 0) | np.isclose(gated.e_I, full.e_I).all(axis=-1))


def test_interior_min_angle_gate_works_on_the_left_side_too() -> None:
    # the mirror image of the right-side case: the lines of sight (from S and from T to S's left
    # silhouette point) are 90° apart, turning the other way; the gate measures the angle, not its sign
    far = ShapeModel((one_beam(1.0), one_beam(1.3)), [(0.0, 0.0, 0.0), (1.0, 1.0, -math.pi / 2)])
    assert np.allclose(error_vectors(far, AlignParams(interior_min_angle=10 * DEG)).e_I[0, 1], [0.0, 0.3])


def test_interior_error_from_behind_s_takes_the_side_through_the_branch_cut() -> None:
    # T stands behind S at bearing +174° (left of S's left bound past the cut opposite the object),
    # so it must see S's left silhouette; its one point (1, −0.3) lies right of S's object ray
    T, pT = aimed((-1.0, 0.1), [(1.0, -0.3)])
    ev = error_vectors(ShapeModel((one_beam(1.0), T), [(0.0, 0.0, 0.0), pT]))
    assert np.allclose(ev.e_I[0, 1], [0.0, 0.3])


def wide_object_seen_from_the_right() -> ShapeModel:
    """S at the origin sees an object from 0° (RightObject, endpoint (1, 0)) to 45° (LeftObject), its
    bounds at −10° and 90°; T at (√3, −1), 30° right of S's axis, sees (1.2, 0.3), left of S's right
    object ray, and (−1, −0.2), behind S's laser (bearing 191°, counter-clockwise past LeftBound)."""
    S = Scan(np.array([np.inf, 1.0, 1.0, np.inf]), [1, 2], np.array([-10, 0, 45, 90]) * DEG)
    T, pT = aimed((math.sqrt(3.0), -1.0), [(1.2, 0.3), (-1.0, -0.2)])
    return ShapeModel((S, T), [(0.0, 0.0, 0.0), pT])


def test_interior_error_of_a_wide_object_takes_the_nearest_point_onto_the_right_object_ray() -> None:
    # neither of T's points is at or clockwise of S's right object ray: the one behind S's laser is
    # 0.2 m from the ray's line but 1.02 m from the ray; e_I moves (1.2, 0.3) onto the ray
    M = wide_object_seen_from_the_right()
    assert np.allclose(error_vectors(M).e_I[0, 1], [0.0, -0.3])
    # the gate measures the lines of sight at S's right silhouette point (1, 0): 126° apart there
    # (at the left one, (cos 45°, sin 45°), they are 76° apart)
    assert np.allclose(error_vectors(M, AlignParams(interior_min_angle=100 * DEG)).e_I[0, 1], [0.0, -0.3])
    assert np.allclose(error_vectors(M, AlignParams(interior_min_angle=130 * DEG)).e_I[0, 1], 0.0)


def test_interior_error_between_the_bounds_depends_on_the_rule() -> None:
    # T behind the object, inside S's bound wedge, facing S; its point (1, −0.05) is 2.9° right of S's
    # axis. Symmetric reading: T sees neither of S's silhouettes, no interior error. Literal reading
    # ("Otherwise ... the left boundaries"): T must reach S's left object ray.
    M = ShapeModel((one_beam(1.0), one_beam(1.0)), [(0.0, 0.0, 0.0), (2.0, -0.05, math.pi)])
    assert np.allclose(error_vectors(M).e_I[0, 1], 0.0)
    assert np.allclose(error_vectors(M, AlignParams(interior_rule="literal")).e_I[0, 1], [0.0, 0.05])


def test_literal_rule_penalises_the_true_poses_of_a_circling_robot() -> None:
    # Why "symmetric" is the default: a robot that circles the object sees it from behind, where the
    # literal reading asks for points that cannot be seen.
    truth, _ = circle_model(n=8, sigma_xy=0.0)
    sym = error_vectors(truth)
    lit = error_vectors(truth, AlignParams(interior_rule="literal"))
    assert lit.bv > 20 * sym.bv
    assert np.max(np.linalg.norm(lit.e_I, axis=-1)) > 0.01 > np.max(np.linalg.norm(sym.e_I, axis=-1))


def test_a_reversed_fan_gives_the_same_errors() -> None:
    truth, noisy = circle_model(n=5, sigma_xy=0.05, seed=3)
    flipped = tuple(Scan(s.ranges[::-1], s.ranges.size - 1 - s.support, s.angles[::-1]) for s in noisy.scans)
    a, b = error_vectors(noisy), error_vectors(ShapeModel(flipped, noisy.poses))
    assert np.allclose(a.e_L, b.e_L) and np.allclose(a.e_R, b.e_R) and np.allclose(a.e_I, b.e_I)


def square_seen_from_two_sides() -> ShapeModel:
    """A 0.4 m square at the origin, scanned without noise from (−1.5, 0) facing +x (S) and from
    (0, −1.5) facing +y (T), 90° apart around it: S sees the face x = −0.2, T the face y = −0.2."""
    from simulator.geometry import Part, Shapes

    lp = LaserParams(noise_sigma=0.0, quantum=0.0)
    laser = Laser(lp)
    square = Shapes.from_parts([Part.poly([[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]])], (0, 0, 0), 1)
    poses = [(-1.5, 0.0, 0.0), (0.0, -1.5, math.pi / 2)]
    scans = []
    for pose in poses:
        r, lab, _ = laser.scan(pose, square, np.random.default_rng(0))
        scans.append(Scan.from_labels(r, lab, 1, lp.angles))
    return ShapeModel(tuple(scans), poses)


def test_a_square_seen_from_two_sides() -> None:
    M = square_seen_from_two_sides()
    S, T = M.scans
    assert np.allclose(S.endpoints(M.poses[0])[:, 0], -0.2) and np.allclose(T.endpoints(M.poses[1])[:, 1], -0.2)
    # the true poses violate nothing: every point inside the other's bounds, and T (right of S's right
    # bound) sees past S's right object ray, S (left of T's left bound) past T's left object ray
    ev = error_vectors(M)
    assert ev.bv == 0.0
    # slide T by 15 cm along its face (+x, T's right): T's points all fall left of S's right object
    # ray, so e_I,S,T takes T's nearest point onto it; S's face now sticks out beyond T's left bound
    P = M.poses.copy()
    P[1, 0] += 0.15
    moved = M.with_poses(P)
    ev = error_vectors(moved)
    xT = T.endpoints(P[1])
    ro = S.angles[S.right_object]
    d = np.array([math.cos(ro), math.sin(ro)])
    o = P[0, :2]
    vecs = [o + max((q - o) @ d, 0.0) * d - q for q in xT]
    assert np.allclose(ev.e_I[0, 1], min(vecs, key=np.linalg.norm))
    assert np.linalg.norm(ev.e_I[0, 1]) > 0.003
    assert ev.e_L[0, 1, 0] > 0.1 and np.allclose(ev.e_R[0, 1], 0.0)
    res = align(moved, AlignParams(gauge="first"))
    assert res.bv_after < 1e-12 and res.max_exterior_after < 1e-6
    assert abs(res.model.poses[1, 0] - M.poses[1, 0]) < 0.15


# --- a loop-by-loop reference implementation of eq. 5.1–5.3 ------------------------------------------------

def _psi(pose, q, mid):
    """ψ_p(q) in the laser frame, in [mid − π, mid + π)."""
    a = math.atan2(q[1] - pose[1], q[0] - pose[0]) - pose[2] - mid
    return mid + (a + math.pi) % (2 * math.pi) - math.pi


def _vec(q, pose, angle):
    """vec(q, ray): the shortest vector from q to the ray from ``pose`` at laser angle ``angle``."""
    o = np.array(pose[:2])
    d = np.array([math.cos(pose[2] + angle), math.sin(pose[2] + angle)])
    t = max(float((q - o) @ d), 0.0)
    return o + t * d - q


def reference_errors(model: ShapeModel, rule: str = "symmetric"):
    scans, poses = model.scans, model.poses
    m = len(scans)
    eL, eR, eI = (np.zeros((m, m, 2)) for _ in range(3))
    for s in range(m):
        for t in range(m):
            if s == t:
                continue
            S, T, pS, pT = scans[s], scans[t], poses[s], poses[t]
            aT = T.angles
            midT = 0.5 * (aT[T.left_object] + aT[T.right_object])
            U_L, U_R = [np.zeros(2)], [np.zeros(2)]
            for q in S.endpoints(pS):                                         # eq. 5.1
                if _psi(pT, q, midT) > aT[T.left_bound]:
                    U_L.append(_vec(q, pT, aT[T.left_bound]))
                if _psi(pT, q, midT) < aT[T.right_bound]:
                    U_R.append(_vec(q, pT, aT[T.right_bound]))
            eL[s, t] = max(U_L, key=np.linalg.norm)                           # eq. 5.2
            eR[s, t] = max(U_R, key=np.linalg.norm)
            aS = S.angles
            midS = 0.5 * (aS[S.left_object] + aS[S.right_object])
            side = _psi(pS, pT[:2], midS)
            xT = T.endpoints(pT)
            if side < aS[S.right_bound]:                                      # eq. 5.3
                RO = aS[S.right_object]
                V = [_vec(q, pS, RO) for q in xT if _psi(pS, q, midS) > RO]
                W = [q for q in xT if _psi(pS, q, midS) <= RO]
            elif side > aS[S.left_bound] or rule == "literal":
                LO = aS[S.left_object]
                V = [_vec(q, pS, LO) for q in xT if _psi(pS, q, midS) < LO]
                W = [q for q in xT if _psi(pS, q, midS) >= LO]
            else:
                V, W = [], [None]
            eI[s, t] = min(V, key=np.linalg.norm) if not W else np.zeros(2)
    return eL, eR, eI


@pytest.mark.parametrize("rule", ["symmetric", "literal"])
def test_vectorised_errors_match_the_reference_implementation(rule: str) -> None:
    truth, noisy = circle_model(n=6, sigma_xy=0.06, sigma_theta=0.03, seed=11)
    rng = np.random.default_rng(2)
    for model in (truth, noisy, noisy.with_poses(noisy.poses + rng.normal(0, [0.1, 0.1, 0.2], (6, 3)))):
        ev = error_vectors(model, AlignParams(interior_rule=rule))
        eL, eR, eI = reference_errors(model, rule)
        assert np.allclose(ev.e_L, eL, atol=1e-12)
        assert np.allclose(ev.e_R, eR, atol=1e-12)
        assert np.allclose(ev.e_I, eI, atol=1e-12)
        assert ev.bv == pytest.approx(float(np.sum(eL ** 2) + np.sum(eR ** 2) + np.sum(eI ** 2)))
    assert np.any(np.linalg.norm(ev.e_I, axis=-1) > 0) and np.any(np.linalg.norm(ev.e_L, axis=-1) > 0)


def test_analytic_normal_equations_match_finite_differences() -> None:
    _, noisy = circle_model(n=6, sigma_xy=0.04, seed=4)
    pk = A.pack(noisy.scans)
    obj = A._Objective(pk, noisy.poses.copy(), "symmetric")
    x = np.random.default_rng(1).normal(0, 0.01, 3 * (pk.m - 1))
    F, derivatives = obj.normal(x)
    H, g = derivatives()
    eps = 1e-7
    J = np.stack([(obj.residuals(x + eps * e) - obj.residuals(x - eps * e)) / (2 * eps)
                  for e in np.eye(x.size)], axis=1)
    r = obj.residuals(x)
    assert F == pytest.approx(float(r @ r))
    assert np.allclose(H, J.T @ J, atol=1e-5 * np.abs(H).max())
    assert np.allclose(g, J.T @ r, atol=1e-6)


def test_normal_equations_are_the_block_sums_in_order() -> None:
    """H and g equal, to the bit, the 3×3 blocks einsum sums over each pair's residuals, scattered
    a–a, b–b, a–b, b–a (so the assembly can change without changing an alignment), also when a third
    of the pairs have zero derivatives."""
    m = 7
    a, b = A.all_pairs(m)
    rng = np.random.default_rng(3)
    r, Ja, Jb = rng.normal(size=(a.size, 6)), rng.normal(size=(a.size, 6, 3)), rng.normal(size=(a.size, 6, 3))
    Ja[::3], Jb[::3] = 0.0, 0.0      # pairs without an error vector (left out of the sums)
    n = 3 * m
    u = np.arange(3)
    ia, ib = 3 * a[:, None] + u, 3 * b[:, None] + u
    blocks = [np.einsum("pki,pkj->pij", Ja, Ja), np.einsum("pki,pkj->pij", Jb, Jb),
              np.einsum("pki,pkj->pij", Ja, Jb)]
    idx = [ia[:, :, None] * n + ia[:, None, :], ib[:, :, None] * n + ib[:, None, :],
           ia[:, :, None] * n + ib[:, None, :], ib[:, :, None] * n + ia[:, None, :]]
    vals = [*blocks, np.swapaxes(blocks[2], 1, 2)]
    H0 = np.bincount(np.concatenate([i.ravel() for i in idx]), np.concatenate([v.ravel() for v in vals]),
                     minlength=n * n).reshape(n, n)
    g0 = np.bincount(np.concatenate([ia.ravel(), ib.ravel()]),
                     np.concatenate([np.einsum("pki,pk->pi", J, r).ravel() for J in (Ja, Jb)]), minlength=n)
    for lay in (None, A.normal_layout(a, b, m)):
        H, g = A.normal_equations(r, Ja, Jb, a, b, m, lay)
        assert np.array_equal(H, H0) and np.array_equal(g, g0)
    assert np.allclose(H0, H0.T)


# --- BV (eq. 5.4) -----------------------------------------------------------------------------------------

def test_bv_is_invariant_to_a_common_rigid_motion() -> None:
    _, noisy = circle_model(n=8, sigma_xy=0.05, seed=6)
    bv = boundary_violation(noisy)
    assert bv > 1e-3
    for motion, centre in (((0.7, -2.0, 1.1), (0, 0)), ((-3.0, 0.5, -2.9), (4.0, 1.0))):
        moved = noisy.moved(motion, centre)
        assert boundary_violation(moved) == pytest.approx(bv, rel=1e-9)
        assert max_exterior_error(moved) == pytest.approx(max_exterior_error(noisy), rel=1e-9)


def test_scans_without_a_bound_or_with_an_occluded_bound_are_ignored_and_counted() -> None:
    truth, _ = circle_model(n=4, sigma_xy=0.0)
    r = np.full(181, np.inf)
    r[0:5] = 1.0                                              # touches the right edge of the fan
    edge = Scan(r, np.arange(5), LaserParams().angles)
    occ = truth.scans[0].ranges.copy()
    occ[truth.scans[0].left_bound] = 0.2                      # something in front of the left bound
    occluded = Scan(occ, truth.scans[0].support, truth.scans[0].angles)
    M = ShapeModel(truth.scans + (edge, occluded), np.vstack([truth.poses, truth.poses[:2]]))
    res = align(M)
    assert (res.n_no_bound, res.n_occluded) == (1, 1)
    assert res.used.tolist() == [True] * 4 + [False, False]
    assert error_vectors(M).index.tolist() == [0, 1, 2, 3]
    assert A.pack(M.scans, skip_occluded_bounds=False).n_occluded == 0


def test_bound_margin_ignores_objects_near_the_edge_of_the_fan() -> None:
    ang = np.radians(np.arange(-90.0, 91.0))
    r = np.full(181, np.inf)
    r[160:175] = 1.0                                   # bound beam 175, then 5 more beams (176..180)
    S = A.Scan(r, np.arange(160, 175), ang)
    assert S.unusable() == "" and S.unusable(bound_margin=5) == ""
    assert S.unusable(bound_margin=6) == "no_bound"
    assert A.pack([S, S], bound_margin=6).n_no_bound == 2 and A.pack([S, S], bound_margin=5).m == 2


def test_a_scan_cut_by_the_edge_of_the_fan_keeps_the_errors_of_its_known_side() -> None:
    # T's fan ends at its object's beam: its right bound would lie outside the fan (open), its left bound
    # is the beam at +10°. S's endpoint at (1, 0.5) lies beyond T's left bound ray, at (1, -0.5) beyond
    # where T's right bound ray would be: only the first is an error once T is kept open on the right
    T = Scan(np.array([1.0, np.inf]), [0], np.array([0.0, 10 * DEG]))
    assert T.open_sides() == (False, True) and T.unusable() == "no_bound"
    S = one_beam(1.0)
    assert A.pack([S, T]).m == 1 and A.pack([S, T]).n_no_bound == 1
    pk = A.pack([S, T], open_edge={1})
    assert pk.m == 2 and pk.n_no_bound == 0
    assert pk.open_l.tolist() == [False, False] and pk.open_r.tolist() == [False, True]
    full = A.pack([S, one_beam(1.0)])                      # T with both bounds, for comparison
    a, b = np.array([0]), np.array([1])                    # S's points against T's rays
    left = np.array([(1.0, 1.5, -math.pi / 2), (0.0, 0.0, 0.0)])
    right = np.array([(1.0, -1.5, math.pi / 2), (0.0, 0.0, 0.0)])
    q = np.array([1.0, 0.5])
    d = np.array([math.cos(10 * DEG), math.sin(10 * DEG)])
    E, _, _ = A.block_errors(pk, left, a, b)
    assert np.allclose(E[0, 0], (q @ d) * d - q) and np.allclose(E[0, 1], 0.0)
    E_open, _, _ = A.block_errors(pk, right, a, b)
    E_full, _, _ = A.block_errors(full, right, a, b)
    assert np.linalg.norm(E_full[0, 1]) > 0.3 and np.allclose(E_open[0, :2], 0.0)
    # both sides open (the object fills the fan) is never kept
    assert A.pack([S, Scan(np.array([1.0]), [0], np.array([0.0]))], open_edge={1}).m == 1


def test_fewer_than_two_usable_scans_is_nothing_to_align() -> None:
    truth, _ = circle_model(n=1, sigma_xy=0.0)
    res = align(truth)
    assert res.bv_before == res.bv_after == 0.0 and "nothing to align" in res.message
    assert np.array_equal(res.model.poses, truth.poses)


# --- rigid motions ----------------------------------------------------------------------------------------

def test_rigid_motion_helpers() -> None:
    rng = np.random.default_rng(0)
    P = np.c_[rng.normal(0, 1, (6, 2)), rng.uniform(-3, 3, 6)]
    g = np.array([0.4, -1.2, 2.5])
    Q = apply_rigid_motion(P, g)
    assert np.allclose(fit_rigid_motion(P, Q), g)
    pe, he = pose_errors(Q, P)
    assert np.allclose(pe, 0, atol=1e-12) and np.allclose(he, 0, atol=1e-12)
    a = np.array([1.0, 2.0, 0.7])
    assert np.allclose(compose_pose(a, invert_pose(a)), 0.0, atol=1e-12)
    assert np.allclose(compose_pose(g, P[0]), Q[0])


def test_fit_rigid_motion_fits_the_headings_too() -> None:
    # one pose: the positions say nothing about the turn, the heading says it all
    assert np.allclose(fit_rigid_motion([(0.0, 0.0, 0.0)], [(0.0, 0.0, 1.0)]), [0.0, 0.0, 1.0])
    assert np.allclose(fit_rigid_motion([(2.0, 0.0, 0.5)], [(2.0, 0.0, -0.3)]),
                       [2.0 - 2.0 * math.cos(-0.8), -2.0 * math.sin(-0.8), -0.8])


# --- alignment --------------------------------------------------------------------------------------------

def test_alignment_removes_a_known_offset() -> None:
    # a round object's boundary pins each laser's position: the 5.8 cm offset is removed to < 1 cm
    truth, _ = circle_model(name="garbage-can", n=8, sigma_xy=0.0, seed=1)
    P = truth.poses.copy()
    P[3, :2] += (0.05, -0.03)
    res = align(truth.with_poses(P), AlignParams(gauge="first"))
    assert res.bv_before > 1e-3 and res.bv_after < 1e-8 and res.max_exterior_after < 1e-4
    assert np.array_equal(res.model.poses[0], P[0])           # the anchor did not move
    assert np.linalg.norm(res.model.poses[3, :2] - truth.poses[3, :2]) < 0.01
    # flat faces (the rounded-rectangle recycle-bin) leave a slide along a face at zero BV: the
    # violation is removed and the offset shrinks, but BV alone does not say where along the face
    truth, _ = circle_model(n=8, sigma_xy=0.0, seed=1)
    P = truth.poses.copy()
    P[3, :2] += (0.05, -0.03)
    res = align(truth.with_poses(P), AlignParams(gauge="first"))
    assert res.bv_before > 1e-3 and res.bv_after < 1e-8 and res.max_exterior_after < 1e-4
    assert np.linalg.norm(res.model.poses[3, :2] - truth.poses[3, :2]) < 0.5 * math.hypot(0.05, 0.03)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_alignment_of_a_circled_recycle_bin(seed: int) -> None:
    truth, noisy = circle_model(n=8, sigma_xy=0.04, seed=seed)
    res = align(noisy)
    assert res.converged and res.solver == "lm"
    assert res.max_exterior_before > 0.03
    assert res.bv_after < 1e-3 * res.bv_before and res.max_exterior_after < 0.01
    before, _ = pose_errors(noisy.poses, truth.poses)
    after, heading = pose_errors(res.model.poses, truth.poses)
    assert np.median(after) < 0.01 and np.max(after) < 0.02 < np.max(before)
    assert np.max(heading) < 0.02
    # the gauge keeps the model where localisation put it
    g = fit_rigid_motion(res.model.poses, noisy.poses)
    assert np.linalg.norm(g[:2]) < 0.02 and abs(g[2]) < 0.01


def test_fast_solver_matches_or_beats_nelder_mead() -> None:
    truth, noisy = circle_model(n=6, sigma_xy=0.04, sigma_theta=0.0087, seed=5)
    lm = align(noisy)
    nm = align(noisy, AlignParams(solver="nelder-mead", nm_maxfev_per_dim=200))
    assert nm.solver == "nelder-mead" and nm.bv_after < 0.01 * nm.bv_before
    assert lm.bv_after <= nm.bv_after + 1e-9
    assert lm.max_exterior_after < 0.01 and nm.max_exterior_after < 0.01
    assert lm.n_evaluations * 20 < nm.n_evaluations


def test_heading_prior_keeps_a_porous_chair_from_turning_along_bvs_flat_direction() -> None:
    # the red chair's legs and rim arcs leave BV zero over a wide region of poses: BV alone lets the
    # headings drift (a turn of a scan about the chair); the heading prior pulls them to the
    # localisation's accurate headings (§5.5.1) and the positions follow within about a centimetre
    drift = []
    for seed in (0, 1, 2):
        truth, noisy = circle_model("red-chair", n=10, sigma_xy=0.04, sigma_theta=0.0087, seed=seed)
        free = align(noisy)
        held = align(noisy, AlignParams(heading_prior=0.01))
        turn = np.abs(A._wrap(held.model.poses[:, 2] - noisy.poses[:, 2]))
        assert held.max_exterior_after < 0.01 and held.bv_after < 0.01 * held.bv_before
        assert np.max(turn) < 0.02
        pos, head = pose_errors(held.model.poses, truth.poses)
        assert np.median(pos) < 0.015 and np.median(head) < 0.01
        drift.append(float(np.max(np.abs(A._wrap(free.model.poses[:, 2] - noisy.poses[:, 2])))))
    assert max(drift) > 0.05      # the flat direction the prior resolves


def test_heading_prior_is_the_same_objective_for_both_solvers() -> None:
    truth, noisy = circle_model("red-chair", n=5, sigma_xy=0.04, sigma_theta=0.0087, seed=3)
    p = AlignParams(heading_prior=0.01)
    lm = align(noisy, p)
    nm = align(noisy, AlignParams(heading_prior=0.01, solver="nelder-mead", nm_maxfev_per_dim=200))
    prior = A._prior(p, 5)
    assert prior is not None and prior.shape == (12,)
    assert np.allclose(prior[2::3], 0.01 / p.pose_sigma_theta) and np.allclose(prior[0::3], 0.0)
    assert A._prior(AlignParams(), 5) is None
    for r in (lm, nm):
        turn = np.abs(A._wrap(r.model.poses[:, 2] - noisy.poses[:, 2]))
        assert np.max(turn) < 0.02 and r.bv_after < 0.1 * r.bv_before


def test_pairs_split_by_width_give_the_same_error_vectors(monkeypatch) -> None:
    """block_errors evaluates many pairs of scans of very different widths in two calls, the narrow
    ones padded less: the error vectors and their Jacobians are exactly those of one call."""
    calls = []
    one_call = A._block_errors
    monkeypatch.setattr(A, "_block_errors", lambda pk, *args: calls.append(pk.r.shape[1]) or one_call(pk, *args))
    near, _ = circle_model(n=12, radius=0.35, sigma_xy=0.0)
    far, _ = circle_model(n=12, radius=1.8, sigma_xy=0.0, heading=0.1)
    pk = A.pack(near.scans + far.scans)
    widths = pk.valid.sum(axis=1)
    assert widths.max() > 2 * widths.min()
    poses = np.vstack([near.poses, far.poses])[pk.index] + 0.01 * np.random.default_rng(0).standard_normal((pk.m, 3))
    a, b = A.all_pairs(pk.m)
    assert a.size * pk.r.shape[1] >= A._SPLIT_MIN_CELLS
    for jac in (False, True):
        for angle in (0.0, 0.349):
            calls.clear()
            split = A.block_errors(pk, poses, a, b, jacobian=jac, interior_min_angle=angle)
            assert len(calls) == (2 if angle == 0 else 1) and max(calls) == pk.r.shape[1]
            E1, chosen = one_call(pk, poses, a, b, "symmetric", jac, angle)
            whole = (E1, *(chosen.jacobian() if chosen is not None else (None, None)))
            for x, y in zip(split, whole):
                assert (x is None and y is None) or np.array_equal(x, y)
            assert np.any(split[0] != 0)
            # the Jacobians asked for later are the same numbers
            E2, later = A.deferred_block_errors(pk, poses, a, b, interior_min_angle=angle)
            assert np.array_equal(E2, split[0])
            full = whole[1:] if jac else A.block_errors(pk, poses, a, b, "symmetric", True, angle)[1:]
            assert all(np.array_equal(x, y) for x, y in zip(later(), full))
            # and those of some pairs only, in order, from both calls of a split
            keep = np.random.default_rng(1).random(a.size) < 0.3
            assert all(np.array_equal(x, y[keep]) for x, y in zip(later(keep), full))


def test_lm_asks_for_derivatives_only_where_a_step_is_accepted() -> None:
    """Rosenbrock's residuals (10(y − x²), 1 − x) from (−1.2, 1): some steps are rejected, and
    derivatives are computed once at the start and once per accepted step."""
    asked, costs = [], []

    def evaluate(z: np.ndarray) -> tuple[float, A.Deferred]:
        r = np.array([10 * (z[1] - z[0] ** 2), 1 - z[0]])
        J = np.array([[-20 * z[0], 10.0], [-1.0, 0.0]])
        costs.append(float(r @ r))
        return costs[-1], lambda: asked.append(1) or (J.T @ J, J.T @ r)

    out = A.levenberg_marquardt(evaluate, np.array([-1.2, 1.0]), np.ones(2), max_iterations=200)
    assert out.converged and np.allclose(out.x, [1.0, 1.0], atol=1e-4)
    accepted = sum(1 for k in range(1, len(costs)) if costs[k] < min(costs[:k]))
    assert out.evaluations == len(costs) > len(asked) == 1 + accepted


def test_normal_equations_with_a_prior_are_those_of_bv_plus_the_prior() -> None:
    # F = BV + Σ (c_i x_i)²: H gains diag(c²) and g gains c² x (g is half F's gradient, as Jᵀr is BV's)
    _, noisy = circle_model(n=4, sigma_xy=0.04, seed=4)
    pk = A.pack(noisy.scans)
    obj = A._Objective(pk, noisy.poses.copy(), "symmetric")
    x = np.random.default_rng(1).normal(0, 0.01, 3 * (pk.m - 1))
    prior = A._prior(AlignParams(heading_prior=0.01, lm_prior_weight=0.1), pk.m)
    F0, d0 = obj.normal(x)
    F, derivatives = obj.normal(x, prior=prior)
    H0, g0 = d0()
    H, g = derivatives()
    assert F == pytest.approx(F0 + float(np.sum((prior * x) ** 2)))
    assert np.allclose(H, H0 + np.diag(prior ** 2)) and np.allclose(g, g0 + prior ** 2 * x)
    assert np.all(np.abs(prior ** 2 * x) > 1e-6)


def test_the_largest_exterior_error_leaves_the_interior_errors_out() -> None:
    # the nearly-in-line case of the interior gate: BV is one interior error of 5 cm, no exterior one
    S = one_beam(1.0)
    th = math.atan2(0.15, 2.0)
    M = ShapeModel((S, one_beam(math.hypot(2.0, 0.15))), [(0.0, 0.0, 0.0), (-1.0, -0.1, th)])
    res = align(M)
    assert res.bv_before == pytest.approx(0.05 ** 2)
    assert res.max_exterior_before == 0.0 == max_exterior_error(M)


def test_a_bound_beam_with_no_reading_makes_the_scan_unusable_for_bv():
    """A NaN bound (a bad reading ingested as no reading) told BV nothing, yet the scan was used (and
    the localiser read it as no return, free space): now it counts as "no_bound" (R21)."""
    from stages.recognize import scan_of_reading

    a = np.radians(np.arange(-10, 11))
    r = np.full(21, 3.0)
    r[8:13] = 1.0
    assert Scan(r, np.arange(8, 13), a).unusable() == ""
    for bound in (7, 13):
        rr = r.copy()
        rr[bound] = np.nan
        s = Scan(rr, np.arange(8, 13), a)
        assert s.bound_unread() and s.unusable() == "no_bound" and not s.bounds_occluded()
    assert np.array_equal(scan_of_reading([np.nan, 1.0, np.inf, -np.inf], [1], np.radians([0, 1, 2, 3])).ranges,
                          [np.nan, 1.0, np.inf, np.inf], equal_nan=True)
