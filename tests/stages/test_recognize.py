"""Recognition and localisation with structural shape models (thesis §5.4–§5.7): hull properties and
their degenerate case, f_C (eq. 5.5) of a model against itself, a moved copy, another observation and
other objects, localisation of a perturbed scan (§5.5.3), nearest-neighbour and symbolic-class
recognition, the minimum spanning tree and the dendrogram."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.sparse.csgraph import minimum_spanning_tree as scipy_mst

from simulator.catalogue import load_catalogue
from ring_models import circle_model
from stages.align import (AlignParams, Scan, ShapeModel, align, boundary_violation, compose_pose, error_vectors,
                          invert_pose, max_exterior_error)
from stages.errors import InputError, ParameterError
from stages.recognize import (
    LastFixLocaliser,
    RecognizeParams,
    SurfaceFit,
    batch_shape_distances,
    classify_symbolic,
    dendrogram_figure,
    distance_matrix,
    form_classes,
    hull,
    hull_of_points,
    hull_properties,
    localise,
    localise_many,
    minimum_spanning_tree,
    model_alignment,
    nearest_neighbour,
    object_pose,
    shape_distance,
    shape_hierarchy,
)


_CACHE: dict[tuple, ShapeModel] = {}


def aligned(name: str, n: int = 8, seed: int = 0, heading: float = 0.3, radius: float = 1.2) -> ShapeModel:
    key = (name, n, seed, heading, radius)
    if key not in _CACHE:
        _CACHE[key] = align(circle_model(name, n, radius, sigma_theta=0.0087, seed=seed, heading=heading)[1]).model
    return _CACHE[key]


# --- hull ---------------------------------------------------------------------------------------------------

def test_hull_of_a_square() -> None:
    pts = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 1], [0.5, 1.5]], dtype=float) + [3, -1]
    h = hull_of_points(pts)
    assert not h.degenerate
    assert h.area == pytest.approx(4.0) and h.perimeter == pytest.approx(8.0)
    assert np.allclose(h.centroid, [4.0, 0.0]) and len(h.vertices) == 4


def test_degenerate_hulls_are_flagged_not_nan() -> None:
    line = hull_of_points([[0, 0], [1, 1], [3, 3], [2, 2]])
    assert line.degenerate and line.area == 0.0
    assert line.perimeter == pytest.approx(2 * 3 * math.sqrt(2)) and np.allclose(line.centroid, [1.5, 1.5])
    point = hull_of_points([[1.0, 2.0], [1.0, 2.0]])
    assert point.degenerate and point.perimeter == 0.0 and np.allclose(point.centroid, [1, 2])
    with pytest.raises(InputError, match="no endpoints"):
        hull_of_points(np.zeros((0, 2)))


def test_hull_properties_of_models_count_the_degenerate() -> None:
    ranges = np.full(5, np.inf)
    ranges[2] = 1.0
    single = ShapeModel((Scan.from_fan(ranges, [2], -0.2, 0.1),), [(0.0, 0.0, 0.0)])  # one point
    bin_model = aligned("recycle-bin")
    table = hull_properties([bin_model, single])
    assert table.n_degenerate == 1 and table.degenerate.tolist() == [False, True]
    assert np.all(np.isfinite(table.area)) and np.all(np.isfinite(table.perimeter))
    # the recycle-bin is a 31 cm rounded square: its hull is close to the outline's
    outline = load_catalogue()["recycle-bin"]
    assert table.area[0] == pytest.approx(outline.hull_area, rel=0.25)
    assert table.perimeter[0] == pytest.approx(outline.hull_perimeter, rel=0.1)
    assert hull(bin_model).area == table.area[0]


# --- f_C (eq. 5.5) ------------------------------------------------------------------------------------------

def test_fc_of_a_model_with_itself_is_near_zero() -> None:
    M = aligned("recycle-bin")
    res = model_alignment(M, M)
    assert res.value < 1e-8 and res.value == pytest.approx(res.bv_m + res.bv_n + res.cross)
    assert res.max_exterior < 1e-3


def test_fc_undoes_a_rigid_motion_of_the_second_model() -> None:
    M = aligned("red-chair", radius=1.6, seed=1)
    N = M.moved((0.3, -0.2, 1.0))
    res = model_alignment(M, N)
    assert res.value < 1e-8
    assert np.allclose(res.moved.poses, M.poses, atol=1e-3)


def test_fc_separates_objects_but_not_observations() -> None:
    bin1 = aligned("recycle-bin", seed=0)
    bin2 = aligned("recycle-bin", seed=7, heading=1.3)        # another observation, turned
    box = aligned("dell-box", seed=2)
    can = aligned("garbage-can", seed=3)
    same = shape_distance(bin1, bin2)
    assert same < 0.01                                          # the thesis's δ for aligned f_C
    assert shape_distance(box, can) > 0.5 > 50 * same
    assert shape_distance(bin1, box) > 0.5
    D = distance_matrix([bin1, bin2, box])
    assert np.allclose(D, D.T) and np.all(np.diag(D) == 0) and D[0, 1] == pytest.approx(same)


def test_batched_fc_equals_the_single_pair_fc() -> None:
    # distance_matrix solves many pairs at once; every value must be model_alignment's
    models = [aligned("recycle-bin", seed=0), aligned("recycle-bin", seed=7, heading=1.3),
              aligned("garbage-can", seed=3), aligned("red-chair", radius=1.6, seed=1)]
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    batch = batch_shape_distances(models, pairs, chunk_pairs=500)      # several batches
    single = [model_alignment(models[i], models[j]).value for i, j in pairs]
    assert np.allclose(batch, single, rtol=1e-9, atol=1e-15)
    D = distance_matrix(models, pairs=[(0, 1)])
    assert D[0, 1] == pytest.approx(single[0]) and np.isnan(D[2, 3]) and D[2, 2] == 0
    # the interior gate (AlignParams.interior_min_angle) reaches both solvers alike; the default is the
    # thesis's e_I (f_C and localise unchanged unless it is set)
    assert RecognizeParams().align.interior_min_angle == 0.0
    gp = RecognizeParams(align=AlignParams(interior_min_angle=math.radians(10)))
    gb = batch_shape_distances(models, pairs, gp, chunk_pairs=500)
    gs = [model_alignment(models[i], models[j], gp).value for i, j in pairs]
    assert np.allclose(gb, gs, rtol=1e-9, atol=1e-15)
    assert not np.allclose(gb, batch)


# --- localisation (§5.4, §5.5.3) ----------------------------------------------------------------------------

def leave_one_out(name: str = "dell-box"):
    """(rest, scan, true pose, error) for every other scan of a 16-scan model: the model without the
    scan, the scan and its pose, and ``error(loc)``, the (position, heading) error of the object's pose
    in the robot's frame (the hull centre seen from the laser) that a localisation ``loc`` gives."""
    M = aligned(name, n=16, seed=4)
    c = hull(M).centroid
    ref = (c[0], c[1], 0.0)
    for i in range(0, 16, 2):
        rest = ShapeModel(M.scans[:i] + M.scans[i + 1:], np.delete(M.poses, i, axis=0))
        want = object_pose((0, 0, 0), M.poses[i], ref)

        def error(loc, want=want):
            got = object_pose((0, 0, 0), loc.pose, ref)
            return (float(np.linalg.norm(got[:2] - want[:2])),
                    abs((got[2] - want[2] + math.pi) % (2 * math.pi) - math.pi))
        yield rest, M.scans[i], M.poses[i], error


def test_localisation_of_a_perturbed_scan() -> None:
    # §5.5.3: perturb one scan's pose by (0.1 m, 0.1 m, 0.1 rad) and localise it against the model
    pos, head, exterior = [], [], []
    for rest, S, true_pose, error in leave_one_out():
        loc = localise(rest, S, true_pose + (0.1, 0.1, 0.1))
        e_pos, e_head = error(loc)
        pos.append(e_pos)
        head.append(e_head)
        exterior.append(loc.max_exterior)
        assert loc.converged and loc.bv >= loc.cross >= 0
        assert max_exterior_error(ShapeModel(rest.scans + (S,), np.vstack([rest.poses, loc.pose]))
                                  ) == pytest.approx(max(loc.max_exterior, max_exterior_error(rest)))
    assert np.median(pos) < 0.01 and max(pos) < 0.03           # Table 5.3: < 1 cm typically, never > 3 cm
    assert max(head) < 0.3
    assert max(exterior) < 0.01


def test_localisation_refuses_a_scan_without_bounds() -> None:
    M = aligned("dell-box")
    edge = Scan.from_fan(np.ones(5), [0, 1, 2], -0.2, 0.1)
    with pytest.raises(InputError, match="lacks a usable bound"):
        localise(M, edge, (0.0, 0.0, 0.0))


def test_localisation_of_scans_cut_by_the_edge_of_the_fan() -> None:
    # the same scans with a quarter of the object's beams cut off by the edge of the fan, on either side:
    # refused as the thesis does, localised with open_edge from the errors of the known side; BV is
    # flatter without one bound and silhouette (the fix can slide along a face), hence the looser bound
    pos, exterior = [], []
    for rest, S, true_pose, error in leave_one_out():
        sup = S.support
        for keep in (np.arange(sup[len(sup) // 4], S.ranges.size), np.arange(0, sup[3 * len(sup) // 4] + 1)):
            cut = Scan(S.ranges[keep], sup[np.isin(sup, keep)] - keep[0], S.angles[keep])
            assert sum(cut.open_sides()) == 1
            with pytest.raises(InputError, match="lacks a usable bound"):
                localise(rest, cut, true_pose)
            at_truth = localise(rest, cut, true_pose, open_edge=True)
            assert np.linalg.norm(at_truth.pose[:2] - true_pose[:2]) < 1e-3 and at_truth.cross < 1e-12
            loc = localise(rest, cut, true_pose + (0.05, 0.05, 0.05), open_edge=True)
            pos.append(error(loc)[0])
            exterior.append(loc.max_exterior)
            assert loc.converged
    assert np.median(pos) < 0.02 and max(pos) < 0.1
    assert max(exterior) < 0.01
    whole = Scan(np.ones(3), [0, 1, 2], np.array([-0.1, 0.0, 0.1]))     # both sides cut: never localised
    with pytest.raises(InputError, match="lacks a usable bound"):
        localise(rest, whole, (0.0, 0.0, 0.0), open_edge=True)


@pytest.mark.parametrize("surface", [False, True])
def test_last_fix_localiser_follows_an_object_and_recovers_from_a_bad_start(surface) -> None:
    """The model frame at (2, 1, 0.5) in the map; the guess 5 cm off, as a centroid would be. A first
    scan is found from the heading starts; a scan cut by the view's edge only from the last fix; a
    last-fix start turned 0.8 rad off is refused and the heading starts find the object again."""
    F = np.array([2.0, 1.0, 0.5])
    for n, (rest, S, P, _) in enumerate(leave_one_out()):
        if n > 1:
            break
        c = hull(rest).centroid
        ref = np.array([c[0], c[1], 0.0])
        laser = compose_pose(F, P)
        truth = compose_pose(F, ref)
        guess = truth[:2] + (0.03, -0.04)
        kw = dict(starts=8, max_exterior=0.03, max_shift=0.2,
                  surface=SurfaceFit(rest, 0.03) if surface else None, bv_tolerance=1e-4)
        lf = LastFixLocaliser(rest, ref, **kw)
        L, pose = lf.locate(S, laser, guess)
        assert np.linalg.norm(pose[:2] - truth[:2]) < 0.03 and L.max_exterior <= 0.03
        assert lf.frame is not None and np.allclose(lf.guess_at_fix, guess)
        sup = S.support
        keep = np.arange(sup[len(sup) // 4], S.ranges.size)
        cut = Scan(S.ranges[keep], sup[np.isin(sup, keep)] - keep[0], S.angles[keep])
        assert LastFixLocaliser(rest, ref, **kw).locate(cut, laser, guess) is None
        got = lf.locate(cut, laser, guess)
        assert got is not None and np.linalg.norm(got[1][:2] - truth[:2]) < 0.1
        closed = LastFixLocaliser(rest, ref, open_edge=False, **kw)
        assert closed.locate(S, laser, guess) is not None and closed.locate(cut, laser, guess) is None
        if n == 0 and not surface:     # LM comes back from most bad starts, not from this one
            lf.frame = lf.frame + (0.0, 0.0, 0.8)
            off = localise(rest, S, compose_pose(invert_pose(lf.frame), laser), open_edge=True)  # guess unmoved
            assert off.max_exterior > 0.03
        L, pose = lf.locate(S, laser, guess)
        assert np.linalg.norm(pose[:2] - truth[:2]) < 0.03
        lf.reset()
        assert lf.frame is None and lf.guess_at_fix is None


def test_localising_many_scans_at_once_agrees_with_one_at_a_time() -> None:
    """localise_many runs the problems' LMs side by side: each comes out as localise finds it alone,
    whole scans and a scan cut by the view's edge, from starts near and far; a refused scan raises."""
    rest, S, true_pose, _ = next(iter(leave_one_out()))
    sup = S.support
    keep = np.arange(sup[len(sup) // 4], S.ranges.size)
    cut = Scan(S.ranges[keep], sup[np.isin(sup, keep)] - keep[0], S.angles[keep])
    probs = [(S, true_pose + d, False) for d in ((0.1, 0.1, 0.1), (-0.05, 0.02, -0.3), (0.0, 0.0, 0.0))]
    probs += [(cut, true_pose + (0.05, 0.05, 0.05), True), (S, true_pose + (0.02, -0.03, 0.2), True)]
    many = localise_many(rest, [q[0] for q in probs], [q[1] for q in probs], open_edge=[q[2] for q in probs])
    assert len(many) == len(probs)
    for (scan, est, o), got in zip(probs, many):
        one = localise(rest, scan, est, open_edge=o)
        assert np.allclose(got.pose, one.pose, atol=1e-7)
        assert got.cross == pytest.approx(one.cross, rel=1e-6, abs=1e-15)
        assert got.bv == pytest.approx(one.bv, rel=1e-6)
        assert got.max_exterior == pytest.approx(one.max_exterior, abs=1e-7)
        assert got.converged == one.converged and abs(got.iterations - one.iterations) <= 2
    assert localise_many(rest, [], np.zeros((0, 3))) == []
    with pytest.raises(InputError, match="lacks a usable bound"):
        localise_many(rest, [S, cut], [true_pose, true_pose])


def test_last_fix_localiser_sequences_side_by_side_as_each_alone() -> None:
    """locate_sequences: each sequence gets what a fresh localiser locating it alone gets, although
    the sequences' localisations are batched together round by round (the fixes carry over within a
    sequence only); None items and refused scans stay None."""
    rest, S, P, _ = next(iter(leave_one_out()))
    c = hull(rest).centroid
    ref = np.array([c[0], c[1], 0.0])
    sup = S.support
    keep = np.arange(sup[len(sup) // 4], S.ranges.size)
    cut = Scan(S.ranges[keep], sup[np.isin(sup, keep)] - keep[0], S.angles[keep])
    kw = dict(starts=8, max_exterior=0.03, max_shift=0.2, surface=SurfaceFit(rest, 0.03), bv_tolerance=1e-4)
    seqs = []
    for F, first in (((2.0, 1.0, 0.5), S), ((-1.0, 0.5, 2.0), cut), ((0.3, -2.0, -1.0), None)):
        laser = compose_pose(np.array(F), P)
        guess = compose_pose(np.array(F), ref)[:2] + (0.03, -0.04)
        seqs.append([(first, laser, guess), (cut, laser, guess), (S, laser, guess + 0.01)])
    lf = LastFixLocaliser(rest, ref, **kw)
    together = lf.locate_sequences(seqs)
    assert lf.frame is None                      # the sequences' forks carry the fixes, not lf
    for seq, got in zip(seqs, together):
        alone = LastFixLocaliser(rest, ref, **kw)
        want = [alone.locate(*item) for item in seq]
        assert [g is None for g in got] == [w is None for w in want]
        for g, w in zip(got, want):
            if w is not None:
                assert np.allclose(g[1], w[1], atol=1e-7) and g[0].bv == pytest.approx(w[0].bv, rel=1e-9)
    assert together[0][0] is not None and together[1][0] is None      # a cut scan needs a last fix
    assert together[1][1] is None and together[0][1] is not None
    assert together[2][0] is None and together[2][2] is not None


def _scipy_surface_fit(sf: SurfaceFit, scan: Scan, laser_pose: np.ndarray) -> np.ndarray:
    """The range fit as scipy's least_squares (trf, soft-L1) does it, one scan at a time: the reference
    SurfaceFit.fit_many ports."""
    from scipy.optimize import least_squares

    from stages.align import apply_rigid_motion

    q0 = scan.endpoints(laser_pose)
    cen = q0.mean(axis=0)

    def moved(m):
        c, s = math.cos(m[2]), math.sin(m[2])
        d = q0 - cen
        q = np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]]) + cen + m[:2]
        return q, sf.tree.query(q)[1]

    def res(m):
        q, j = moved(m)
        return np.sum((q - sf.centres[j]) * sf.normals[j], axis=1)

    def jac(m):
        q, j = moved(m)
        n, rel = sf.normals[j], q - cen - m[:2]
        return np.column_stack([n[:, 0], n[:, 1], n[:, 1] * rel[:, 0] - n[:, 0] * rel[:, 1]])

    r = least_squares(res, np.zeros(3), jac=jac, x_scale=np.array([0.01, 0.01, 0.05]), loss="soft_l1",
                      f_scale=0.01)
    return apply_rigid_motion(laser_pose, r.x, cen)[0]


def test_range_fits_side_by_side_are_scipys_least_squares() -> None:
    """SurfaceFit.fit_many (a port of scipy's trf loop run on many scans at once) lands where scipy's
    least_squares lands for each scan alone, from starts near and far, for scans of different widths
    (one cut by the view's edge); and it brings a scan moved off its pose back onto the surface (as
    close to it as at the true pose)."""
    rest, S, true_pose, _ = next(iter(leave_one_out()))
    sup = S.support
    keep = np.arange(sup[len(sup) // 4], S.ranges.size)
    cut = Scan(S.ranges[keep], sup[np.isin(sup, keep)] - keep[0], S.angles[keep])
    sf = SurfaceFit(rest, 0.03)
    probs = [(S, true_pose + d) for d in ((0.0, 0.0, 0.0), (0.02, -0.01, 0.05), (-0.04, 0.03, -0.2), (0.1, 0.1, 0.1))]
    probs += [(cut, true_pose + (0.01, 0.02, -0.03))]
    got = sf.fit_many([q[0] for q in probs], [q[1] for q in probs])
    for (scan, start), pose in zip(probs, got):
        assert np.allclose(pose, _scipy_surface_fit(sf, scan, start), atol=1e-9)
        assert np.allclose(sf.fit(scan, start), pose, atol=1e-9)
    for (scan, start), pose in list(zip(probs, got))[1:4]:     # the whole scan, moved off: back on the surface
        assert sf.rms(scan, pose) <= sf.rms(scan, true_pose) < sf.rms(scan, start)
    assert sf.fit_many([], []) == []


def test_object_pose_from_a_localised_scan() -> None:
    # the model's frame sits at (2, 1, 0.5) in the map; a laser seen at pose q in the model's frame
    # stands at frame ⊕ q in the map
    frame, q = np.array([2.0, 1.0, 0.5]), np.array([-1.0, 0.3, 0.2])
    laser_map = compose_pose(frame, q)
    assert np.allclose(object_pose(laser_map, q), frame)
    ref = np.array([0.1, 0.0, 0.0])
    assert np.allclose(object_pose(laser_map, q, ref), compose_pose(frame, ref))


# --- recognition from distances -----------------------------------------------------------------------------

D_TRAIN = np.array([[0.000, 0.002, 0.500, 0.600, 0.004],
                    [0.002, 0.000, 0.550, 0.580, 0.003],
                    [0.500, 0.550, 0.000, 0.005, 0.520],
                    [0.600, 0.580, 0.005, 0.000, 0.610],
                    [0.004, 0.003, 0.520, 0.610, 0.000]])
LABELS = ["bin", "bin", "box", "box", "can"]


def test_nearest_neighbour() -> None:
    d = np.array([[0.001, 0.3, 0.6, 0.7, 0.2], [0.5, 0.6, 0.002, 0.01, 0.4]])
    assert nearest_neighbour(d, LABELS) == ["bin", "box"]
    with pytest.raises(InputError, match="5 training columns but 2 labels"):
        nearest_neighbour(d, ["a", "b"])


def test_symbolic_classes_form_online_around_prototypes() -> None:
    classes = form_classes(D_TRAIN, delta=0.01)
    assert classes.prototypes.tolist() == [0, 2] and classes.assignment.tolist() == [0, 0, 1, 1, 0]
    tight = form_classes(D_TRAIN, delta=0.001)
    assert len(tight) == 5
    test = np.array([[0.003, 0.001, 0.5, 0.6, 0.002],          # the bin class (2 bins, 1 can)
                     [0.6, 0.6, 0.004, 0.02, 0.6],             # the box class
                     [0.2, 0.2, 0.2, 0.2, 0.2]])               # novel
    assert classify_symbolic(test, classes, LABELS, 0.01) == ["bin", "box", None]
    with pytest.raises(ParameterError, match="δ = -1"):
        form_classes(D_TRAIN, delta=-1)
    with pytest.raises(InputError, match="square"):
        form_classes(D_TRAIN[:3], delta=0.01)
    with pytest.raises(InputError, match="finite and non-negative"):
        form_classes(-D_TRAIN, delta=0.01)


# --- hierarchy (§5.7) ---------------------------------------------------------------------------------------

def test_minimum_spanning_tree_on_a_known_matrix() -> None:
    D = np.array([[0, 1, 4, 5], [1, 0, 2, 6], [4, 2, 0, 3], [5, 6, 3, 0]], dtype=float)
    edges = minimum_spanning_tree(D)
    assert {(int(i), int(j)) for i, j, _ in edges} == {(0, 1), (1, 2), (2, 3)}
    assert edges[:, 2].sum() == pytest.approx(6.0) == scipy_mst(D).sum()
    Z = shape_hierarchy(D)
    assert np.allclose(np.sort(Z[:, 2]), [1, 2, 3])            # single linkage merges at MST edges
    # zero distances are edges too (scipy's sparse MST would drop them)
    Dz = np.array([[0, 0, 1], [0, 0, 2], [1, 2, 0]], dtype=float)
    assert minimum_spanning_tree(Dz)[:, 2].tolist() == [0.0, 1.0]


def test_hierarchy_of_random_points_matches_scipy() -> None:
    rng = np.random.default_rng(3)
    X = rng.normal(size=(12, 2))
    D = np.linalg.norm(X[:, None] - X[None], axis=-1)
    assert minimum_spanning_tree(D)[:, 2].sum() == pytest.approx(scipy_mst(D).sum())
    assert np.allclose(np.sort(shape_hierarchy(D)[:, 2]), np.sort(minimum_spanning_tree(D)[:, 2]))


def test_dendrogram_figure_is_written(tmp_path) -> None:
    Z = shape_hierarchy(D_TRAIN)
    out = tmp_path / "hierarchy.png"
    fig = dendrogram_figure(Z, [f"{lab}-{i}" for i, lab in enumerate(LABELS)], path=out)
    assert out.stat().st_size > 1000 and fig.axes[0].get_xlabel() == "link length (m²)"
    with pytest.raises(InputError, match="3 labels for 5 models"):
        dendrogram_figure(Z, ["a", "b", "c"])


def test_parameters_are_validated() -> None:
    with pytest.raises(ParameterError, match="start_angles = 0 is below its minimum 1"):
        RecognizeParams(start_angles=0)
    assert RecognizeParams(align=AlignParams(interior_rule="literal")).align.interior_rule == "literal"


def test_heading_starts_put_the_reference_point_on_the_centre():
    from stages.recognize import heading_starts

    centre, ref = np.array([2.0, -1.0]), np.array([0.3, 0.1])
    starts = heading_starts(centre, ref, 4)
    assert [s[2] for s in starts] == pytest.approx([0.0, math.pi / 2, math.pi, 3 * math.pi / 2])
    for s in starts:
        assert compose_pose(s, np.array([ref[0], ref[1], 0.0]))[:2] == pytest.approx(centre)
    # by hand at 90°: the frame's origin is the centre less ref turned by 90°, (−0.1, 0.3)
    assert starts[1][:2] == pytest.approx([2.1, -1.3])


def test_fc_adds_both_models_own_bv_and_the_batch_does_too() -> None:
    # f_C(M, N) = BV(M ∪ t(N, p)) = BV(M) + BV(N) + the cross terms: N unaligned has a BV of its own
    M = aligned("recycle-bin")
    _, N = circle_model("recycle-bin", n=6, sigma_xy=0.04, seed=2)
    bv_n = boundary_violation(N)
    assert bv_n > 1e-3
    res = model_alignment(M, N)
    assert res.bv_n == pytest.approx(bv_n) and res.bv_m == pytest.approx(boundary_violation(M))
    assert res.value == pytest.approx(res.bv_m + res.bv_n + res.cross) and res.value >= bv_n
    assert batch_shape_distances([M, N], [(0, 1)])[0] == pytest.approx(res.value, rel=1e-9)


def test_fc_max_exterior_is_the_largest_cross_error_after_alignment() -> None:
    M, N = aligned("recycle-bin"), aligned("dell-box", seed=2)
    res = model_alignment(M, N)
    ev = error_vectors(M.union(res.moved))
    m = len(M)
    cross = [ev.e_L[:m, m:], ev.e_L[m:, :m], ev.e_R[:m, m:], ev.e_R[m:, :m]]
    largest = [float(np.max(np.linalg.norm(e, axis=-1))) for e in cross]
    assert res.max_exterior == pytest.approx(max(largest))
    assert max(largest[2:]) > 0 and max(largest[:2]) > 0


def test_localisation_bv_is_that_of_the_model_with_the_scan() -> None:
    # "bv: BV(M ∪ {(S, pose)})": the model's own BV (unaligned here) plus the cross terms
    _, noisy = circle_model("dell-box", n=8, sigma_xy=0.04, seed=3)
    rest = ShapeModel(noisy.scans[1:], noisy.poses[1:])
    assert boundary_violation(rest) > 1e-3
    loc = localise(rest, noisy.scans[0], noisy.poses[0])
    union = rest.union(ShapeModel((noisy.scans[0],), loc.pose.reshape(1, 3)))
    assert loc.bv == pytest.approx(boundary_violation(union))
    assert loc.bv == pytest.approx(boundary_violation(rest) + loc.cross)


def test_a_distance_of_exactly_delta_founds_a_new_class() -> None:
    # σ = {N | d(N, M) < δ}: at d = δ the model is not in the class
    D = np.array([[0.0, 0.01, 0.5], [0.01, 0.0, 0.5], [0.5, 0.5, 0.0]])
    classes = form_classes(D, delta=0.01)
    assert classes.prototypes.tolist() == [0, 1, 2] and classes.assignment.tolist() == [0, 1, 2]
    labels = ["bin", "bin", "box"]
    assert classify_symbolic(np.array([[0.01, 0.2, 0.5], [0.009, 0.2, 0.5]]), classes, labels, 0.01) == [None, "bin"]


def test_hierarchy_of_an_asymmetric_matrix_averages_it() -> None:
    D = np.array([[0, 1, 5], [3, 0, 6], [5, 6, 0]], dtype=float)    # d(0, 1) is 1 one way, 3 the other
    assert np.allclose(shape_hierarchy(D)[:, 2], [2.0, 5.0])


def _last_fix_setup():
    """The first leave-one-out case with the model frame at F = (2, 1, 0.5) in the map: (rest, scan,
    the scan cut by the view's edge, ref, F, the laser's map pose, the object's true map pose, a guess
    5 cm off)."""
    rest, S, P, _ = next(leave_one_out())
    c = hull(rest).centroid
    ref = np.array([c[0], c[1], 0.0])
    F = np.array([2.0, 1.0, 0.5])
    sup = S.support
    keep = np.arange(sup[len(sup) // 4], S.ranges.size)
    cut = Scan(S.ranges[keep], sup[np.isin(sup, keep)] - keep[0], S.angles[keep])
    truth = compose_pose(F, ref)
    return rest, S, cut, P, ref, F, truth, truth[:2] + (0.03, -0.04)


def test_last_fix_localiser_takes_the_start_with_the_least_bv() -> None:
    # no surface fit: of the heading starts' fixes the least BV wins (LM cut to two iterations, so
    # that the starts end apart), and a fix farther than max_shift from the guess is refused
    from stages.recognize import heading_starts

    rest, S, _, P, ref, F, truth, guess = _last_fix_setup()
    laser = compose_pose(F, P)
    params = RecognizeParams(max_iterations=2)
    lf = LastFixLocaliser(rest, ref, starts=8, max_exterior=10.0, max_shift=10.0, params=params)
    L, _ = lf.locate(S, laser, guess)
    bvs = [localise(rest, S, compose_pose(invert_pose(fr), laser), params).bv for fr in heading_starts(guess, ref, 8)]
    assert L.bv == pytest.approx(min(bvs)) and max(bvs) > 10 * min(bvs)
    assert LastFixLocaliser(rest, ref, starts=8, max_exterior=0.03, max_shift=0.2).locate(S, laser, guess) is not None
    assert LastFixLocaliser(rest, ref, starts=8, max_exterior=0.03, max_shift=0.01).locate(S, laser, guess) is None


def test_last_fix_start_follows_the_change_of_the_guess() -> None:
    # the last fix put the model frame at F; the object has since moved 0.3 m, and the guess with it:
    # the start is F moved by the guess's change, here exactly the new frame, so the cut scan (which
    # only the last fix's start may localise) is found where it is
    rest, _, cut, P, ref, F, truth, guess = _last_fix_setup()
    lf = LastFixLocaliser(rest, ref, starts=8, max_exterior=0.03, max_shift=0.2)
    lf.frame, lf.guess_at_fix = F.copy(), guess.copy()
    F2 = F + (0.3, 0.0, 0.0)
    got = lf.locate(cut, compose_pose(F2, P), guess + (0.3, 0.0))
    assert got is not None and np.linalg.norm(got[1][:2] - compose_pose(F2, ref)[:2]) < 1e-6
    assert np.allclose(lf.frame, F2, atol=1e-6) and np.allclose(lf.guess_at_fix, guess + (0.3, 0.0))


def test_last_fix_localiser_with_a_surface_takes_the_refined_fix_nearest_the_surface() -> None:
    # every start's fix within bv_tolerance (here all) is refined by the range fit and localised again;
    # of the refined fixes the one with the least range residual wins
    from stages.recognize import heading_starts

    rest, S, _, P, ref, F, truth, guess = _last_fix_setup()
    laser = compose_pose(F, P)
    sf = SurfaceFit(rest, 0.03)
    params = RecognizeParams(max_iterations=2)
    lf = LastFixLocaliser(rest, ref, starts=4, max_exterior=10.0, max_shift=10.0, surface=sf, bv_tolerance=1e9,
                          params=params)
    L, _ = lf.locate(S, laser, guess)
    est = [compose_pose(invert_pose(fr), laser) for fr in heading_starts(guess, ref, 4)]
    fixes = localise_many(rest, [S] * 4, est, params)
    refined = localise_many(rest, [S] * 4, sf.fit_many([S] * 4, [x.pose for x in fixes]), params)
    rms = [sf.rms(S, x.pose) for x in refined]
    assert np.allclose(L.pose, refined[int(np.argmin(rms))].pose, atol=1e-9) and max(rms) > 1.5 * min(rms)
    assert np.linalg.norm(refined[int(np.argmax(rms))].pose[:2] - L.pose[:2]) > 1e-3


def test_surface_fit_leaves_out_points_with_fewer_than_three_neighbours() -> None:
    # five endpoints 1 cm apart on an arc of radius 1 m about the laser, and one 2 m away from them
    wall = Scan(np.ones(7) * np.r_[np.inf, np.ones(5), np.inf], [1, 2, 3, 4, 5], np.arange(-3, 4) * 0.01)
    lone = Scan(np.array([np.inf, 1.0, np.inf]), [1], np.array([-0.01, 0.0, 0.01]))
    sf = SurfaceFit(ShapeModel((wall, lone), [(0.0, 0.0, 0.0), (0.0, 2.0, 0.0)]), 0.025)
    assert sf.ok and len(sf.centres) == 5 and len(sf.normals) == 5
    assert np.all(sf.centres[:, 1] < 1.0)                       # none near (1, 2)
    assert np.allclose(np.abs(sf.normals[2]), [1.0, 0.0], atol=1e-6)   # the middle point's: radial
