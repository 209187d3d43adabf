"""Shape models and standard shape images (stages.perceive_shapes, thesis §4.2.3)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stages.errors import InputError, OutputError, ParameterError
from stages.perceive_shapes import (EVENT_KINDS, SHAPE_EVENTS_FILE, SHAPES_FILE, SNAPSHOTS_FILE, Observation, ScanView,
                                    ShapeModelBuilder, ShapeParams, apply_transform, build_shape_models,
                                    contradicted_points, d_D, entropy_rotation, image_snapshots, learn_shapes,
                                    load_params, min_enclosing_circle, projection_entropy, read_shape_events,
                                    read_shapes, standard_image, view_bucket)

NO_SCAN = ScanView((0.0, 0.0, 0.0), -math.pi / 2, math.pi / 180, 8.0, np.zeros(0))  # no evidence


# --- d_D -------------------------------------------------------------------------------------------

def test_d_D_hand_computed():
    S_new = np.array([[0.0, 0.0], [0.03, 0.0], [1.0, 1.0]])
    S_old = np.array([[0.0, 0.0]])
    # per point: 0, 0.03/0.05 = 0.6, min(1, ...) = 1  → mean 1.6/3
    assert d_D(S_new, S_old, 0.05) == pytest.approx(1.6 / 3)
    assert d_D(S_old, S_new, 0.05) == 0.0  # non-symmetric: the old point is in the new set
    assert d_D(S_new, S_new, 0.05) == 0.0
    assert d_D(np.zeros((0, 2)), S_old, 0.05) == 0.0
    assert d_D(S_new, np.zeros((0, 2)), 0.05) == 1.0
    with pytest.raises(ValueError, match="shape"):
        d_D(np.zeros((3, 3)), S_old, 0.05)


def test_view_bucket():
    assert view_bucket(0.0, 6) == 0
    assert view_bucket(math.radians(59.9), 6) == 0
    assert view_bucket(math.radians(60.1), 6) == 1
    assert view_bucket(-math.radians(1), 6) == 5
    assert view_bucket(math.radians(359.99), 6) == 5
    assert view_bucket(7 * math.pi, 6) == 3


# --- the standard shape image ---------------------------------------------------------------------

def rectangle_outline(w: float, h: float, step: float = 0.01) -> np.ndarray:
    """Points on the outline of a w (along x) × h (along y) rectangle centred at the origin."""
    xs = np.arange(-w / 2, w / 2 + 1e-9, step)
    ys = np.arange(-h / 2, h / 2 + 1e-9, step)
    return np.concatenate([np.c_[xs, np.full_like(xs, -h / 2)], np.c_[xs, np.full_like(xs, h / 2)],
                           np.c_[np.full_like(ys, -w / 2), ys], np.c_[np.full_like(ys, w / 2), ys]])


def test_projection_entropy_of_a_line():
    pts = np.c_[np.zeros(50), np.linspace(0, 1, 50)]  # along y: its x projection is one value
    e = projection_entropy(pts, [0.0, math.pi / 2], 0.02)
    assert e[0] == pytest.approx(0.0, abs=1e-12)
    assert e[1] > 3.0


@pytest.mark.parametrize("beta", [0.0, 0.3, 1.2, 2.0, -0.7])
def test_entropy_rotation_aligns_long_axis_with_y(beta):
    pts = apply_transform(rectangle_outline(0.6, 0.2), beta, 1.5, -2.0)  # long axis at angle beta
    alpha = entropy_rotation(pts, 0.02)
    assert 0.0 <= alpha < math.pi
    # the long axis now points along ±y: alpha + beta ≡ π/2 (mod π)
    err = (alpha + beta - math.pi / 2) % math.pi
    assert min(err, math.pi - err) < math.radians(0.5)
    rot = apply_transform(pts, alpha, 0.0, 0.0)
    ext = rot.max(axis=0) - rot.min(axis=0)
    assert ext[0] == pytest.approx(0.2, abs=0.01) and ext[1] == pytest.approx(0.6, abs=0.01)


@pytest.mark.parametrize("deg", [30.7, 120.8])
def test_entropy_rotation_refines_on_both_sides_of_the_coarse_best(deg):
    # A segment at π/2 − α collapses onto x = 0 when rotated by α. α = 30.7°: the 1° grid picks 31°,
    # so the best lies below it and only a refinement on both sides reaches it (to 0.05°).
    a = math.radians(deg)
    t = np.linspace(-0.5, 0.5, 41)
    pts = np.c_[t * math.cos(math.pi / 2 - a), t * math.sin(math.pi / 2 - a)]
    assert entropy_rotation(pts, 0.05) == pytest.approx(a, abs=math.radians(0.03))


def test_min_enclosing_circle_known_sets():
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, math.sqrt(3) / 2]])
    c, r = min_enclosing_circle(tri)
    assert np.allclose(c, [0.5, math.sqrt(3) / 6]) and r == pytest.approx(1 / math.sqrt(3))  # circumcentre
    c, r = min_enclosing_circle([[1.0, 2.0], [3.0, 6.0]])
    assert np.allclose(c, [2.0, 4.0]) and r == pytest.approx(math.sqrt(5))  # midpoint
    c, r = min_enclosing_circle([[0.0, 0.0], [4.0, 0.0], [2.0, 0.5]])  # obtuse: the longest side's midpoint
    assert np.allclose(c, [2.0, 0.0]) and r == pytest.approx(2.0)
    c, r = min_enclosing_circle([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])  # collinear
    assert np.allclose(c, [1.5, 1.5]) and r == pytest.approx(1.5 * math.sqrt(2))
    c, r = min_enclosing_circle([[5.0, 5.0]] * 3)
    assert np.allclose(c, [5.0, 5.0]) and r == 0.0
    sq = rectangle_outline(1.0, 1.0, 0.1) + [3.0, -1.0]
    c, r = min_enclosing_circle(sq)
    assert np.allclose(c, [3.0, -1.0]) and r == pytest.approx(math.sqrt(0.5))
    with pytest.raises(ValueError, match="no points"):
        min_enclosing_circle(np.zeros((0, 2)))


def _brute_circle(p: np.ndarray) -> float:
    """The smallest radius over every circle through 2 or 3 of the points that encloses them all."""
    best = math.inf
    for a, b in itertools.combinations(range(len(p)), 2):
        c = (p[a] + p[b]) / 2
        r = np.linalg.norm(p[a] - c)
        if np.all(np.linalg.norm(p - c, axis=1) <= r + 1e-9):
            best = min(best, r)
    for a, b, k in itertools.combinations(range(len(p)), 3):
        A = 2 * np.array([p[b] - p[a], p[k] - p[a]])
        if abs(np.linalg.det(A)) < 1e-12:
            continue
        c = np.linalg.solve(A, [p[b] @ p[b] - p[a] @ p[a], p[k] @ p[k] - p[a] @ p[a]])
        r = np.linalg.norm(p[a] - c)
        if np.all(np.linalg.norm(p - c, axis=1) <= r + 1e-9):
            best = min(best, r)
    return best


def test_min_enclosing_circle_against_brute_force():
    rng = np.random.default_rng(5)
    for _ in range(30):
        p = rng.normal(size=(int(rng.integers(2, 12)), 2))
        c, r = min_enclosing_circle(p)
        assert np.all(np.linalg.norm(p - c, axis=1) <= r + 1e-9)
        assert r == pytest.approx(_brute_circle(p), rel=1e-9)


def test_standard_image_is_pose_invariant():
    base = rectangle_outline(0.5, 0.3)
    snaps = [base[:40], base[40:]]
    im = standard_image(snaps)
    assert len(im.snapshots) == 2 and [len(s) for s in im.snapshots] == [40, len(base) - 40]
    assert np.allclose(im.apply(np.concatenate(snaps)), im.points)
    assert np.allclose(im.invert(im.points), np.concatenate(snaps))
    c, r = min_enclosing_circle(im.points)
    assert np.allclose(c, 0.0, atol=1e-9) and r == pytest.approx(im.radius)
    moved = [apply_transform(s, 0.9, 2.0, -1.0) for s in snaps]
    im2 = standard_image(moved)
    # the same image up to its residual half turn
    a, b = im.points, im2.points
    assert np.allclose(a, b, atol=2e-3) or np.allclose(a, -b, atol=2e-3)
    ext = im.points.max(axis=0) - im.points.min(axis=0)
    assert ext[0] == pytest.approx(0.3, abs=0.01) and ext[1] == pytest.approx(0.5, abs=0.01)


# --- the incompatibility test ---------------------------------------------------------------------

def _reference_contradicted(p: np.ndarray, scan: ScanView, lateral: float, depth: float) -> np.ndarray:
    """Loop reference of contradicted_points (laser facing +x, positive increment, narrow FOV)."""
    r = np.minimum(scan.ranges, scan.range_max)
    n = len(r)
    out = np.zeros(len(p), bool)
    x, y, th = scan.pose
    for k, q in enumerate(p):
        rho = math.hypot(q[0] - x, q[1] - y)
        phi = math.atan2(q[1] - y, q[0] - x) - th
        f = (phi - scan.angle_min) / scan.angle_increment
        lo, hi = math.floor(f), math.ceil(f)
        if lo < 0 or hi >= n:
            continue
        beams = {lo, hi} | {i for i in range(n)
                            if rho * abs(math.sin(phi - scan.angle_min - i * scan.angle_increment)) <= lateral
                            and math.cos(phi - scan.angle_min - i * scan.angle_increment) > 0}
        out[k] = all(r[i] > rho + depth for i in beams)
    return out


def test_contradicted_points_matches_reference():
    rng = np.random.default_rng(2)
    for _ in range(20):
        ranges = rng.uniform(0.5, 4.0, 91)
        ranges[rng.random(91) < 0.2] = np.inf
        scan = ScanView((0.3, -0.2, 0.1), -math.pi / 4, math.pi / 180, 4.5, ranges)
        p = rng.uniform([-1.0, -3.0], [4.0, 3.0], size=(200, 2))
        got = contradicted_points(p, scan, 0.1, 0.15)
        assert np.array_equal(got, _reference_contradicted(p, scan, 0.1, 0.15))


def _wall_scan(x_wall: float, half: float, far: float = 5.0) -> ScanView:
    """181 beams from the origin facing +x: a segment x = x_wall, |y| ≤ half, nothing else up to ``far``."""
    a = -math.pi / 2 + math.pi / 180 * np.arange(181)
    r = np.full(181, far)
    hit = (np.cos(a) > 0) & (np.abs(x_wall * np.tan(a)) <= half)
    r[hit] = x_wall / np.cos(a[hit])
    return ScanView((0.0, 0.0, 0.0), -math.pi / 2, math.pi / 180, 8.0, r)


def test_contradicted_points_on_a_wall():
    scan = _wall_scan(2.0, 0.3)
    on_wall = np.c_[np.full(5, 2.0), np.linspace(-0.2, 0.2, 5)]
    behind = on_wall + [0.5, 0.0]                 # hidden by the wall: no evidence
    free = np.c_[np.full(5, 1.0), np.linspace(-0.05, 0.05, 5)]   # in front of the wall: seen empty
    beside = np.c_[np.full(3, 2.0), [0.9, 1.0, 1.1]]             # beams passed beside the wall
    edge = np.array([[2.0, 0.35]])                # just outside the silhouette: a beam within 0.15 m hit
    behind_laser = np.array([[-1.0, 0.0]])
    assert not contradicted_points(on_wall, scan, 0.15, 0.15).any()
    assert not contradicted_points(behind, scan, 0.15, 0.15).any()
    assert contradicted_points(free, scan, 0.15, 0.15).all()
    assert contradicted_points(beside, scan, 0.15, 0.15).all()
    assert not contradicted_points(edge, scan, 0.15, 0.15).any()
    assert contradicted_points(edge, scan, 0.01, 0.15).all()
    assert not contradicted_points(behind_laser, scan, 0.15, 0.15).any()
    far = np.array([[7.95, 0.0]])               # beyond range_max − depth: no evidence
    assert not contradicted_points(far, ScanView((0, 0, 0), -math.pi / 2, math.pi / 180, 8.0, np.full(181, np.inf)),
                                   0.15, 0.15).any()


# --- the shape model ------------------------------------------------------------------------------

def arc(centre, bearing: float, r: float = 0.2, n: int = 15, half: float = math.radians(80)) -> np.ndarray:
    """Points of a circle of radius r around centre, on the side facing ``bearing``."""
    a = bearing + np.linspace(-half, half, n)
    return np.asarray(centre) + r * np.c_[np.cos(a), np.sin(a)]


def obs_from(sid: int, t_s: float, pts: np.ndarray, laser_xy, scan: ScanView | None = None) -> Observation:
    s = scan or dataclasses.replace(NO_SCAN, pose=(float(laser_xy[0]), float(laser_xy[1]), 0.0))
    return Observation(sid, int(t_s * 1e9), pts, s)


def test_bucket_completeness_and_new_bucket_snapshots():
    p = ShapeParams()
    b = ShapeModelBuilder(7, p)
    c = np.array([1.0, 2.0])
    # a round object circled in 10° steps: each view shows only 10° of new outline, not distinctive
    # (d_D < δ_N), so the model grows by the views that reach an empty bucket
    degs = list(range(5, 360, 10))
    first_in_bucket5 = next(k for k, d in enumerate(degs) if d >= 300)
    for k, deg in enumerate(degs):
        bear = math.radians(deg)
        laser = c + 1.5 * np.array([math.cos(bear), math.sin(bear)])
        b.observe(obs_from(k, k, arc(c, bear, n=33), laser))
        m = b.current
        assert m is not None and m.complete == (k >= first_in_bucket5)
    m = b.current
    assert len(b.models) == 1 and m.buckets.all() and m.complete_ns == first_in_bucket5 * 10**9
    assert {s.bucket for s in m.snapshots} == {0, 1, 2, 3, 4, 5}
    seen: set[int] = set()
    for e in (e for e in b.events if e.kind == "added"):
        if e.detail == "first":
            assert e.snapshot_id == 0
        elif e.detail == "distinct":
            assert e.value > p.delta_N
        else:
            assert e.detail == "new-bucket" and e.value <= p.delta_N and e.bucket not in seen
        seen.add(e.bucket)
    assert sum(e.detail == "new-bucket" for e in b.events) >= 1
    # a repeated view adds nothing
    n = len(m.snapshots)
    b.observe(obs_from(99, 99, arc(c, math.radians(355), n=33), c + 1.5 * np.array([math.cos(math.radians(355)),
                                                                                   math.sin(math.radians(355))])))
    assert len(b.current.snapshots) == n
    b.finish()
    assert b.models[0].end_reason == "track-ended" and b.models[0].end_ns == 99 * 10**9


def test_a_model_made_incomplete_by_removals_keeps_its_last_complete_state(tmp_path: Path):
    """A round object circled in 10° steps gives a complete model (no scan evidence). Then, 0.1 s
    after the last view (successive, the same points: no move), a scan from the opposite side
    whose beams all pass 8 m through the object contradicts the snapshots facing it: buckets 1 and
    3 are emptied, and the model is incomplete at its end. It keeps the snapshots it held when last
    complete (and that time), which classification uses (§4.2.4), through shapes.parquet too."""
    from stages.classify import images_from_shapes
    from stages.perceive_shapes import learn_shapes_core, shapes_table

    p = ShapeParams()
    b = ShapeModelBuilder(7, p)
    c = np.array([1.0, 2.0])
    degs = list(range(5, 360, 10))
    for k, deg in enumerate(degs):
        bear = math.radians(deg)
        b.observe(obs_from(k, k, arc(c, bear, n=33), c + 1.5 * np.array([math.cos(bear), math.sin(bear)])))
    m = b.current
    assert m.complete and m.lost_complete is None and m.complete_snapshots == m.snapshots
    held, last_t = list(m.snapshots), (len(degs) - 1) * 10**9
    bear = math.radians(175.0)
    laser = c + 1.5 * np.array([math.cos(bear), math.sin(bear)])
    through = ScanView((float(laser[0]), float(laser[1]), bear + math.pi), -math.pi / 2, math.pi / 180, 8.0,
                       np.full(181, 8.0))
    b.observe(Observation(99, last_t + 10**8, m.snapshots[-1].points.copy(), through))
    assert any(e.kind == "removed-incompatible" for e in b.events)
    assert not m.complete and not m.buckets[1] and not m.buckets[3]
    assert m.lost_complete == held and m.lost_complete_ns == last_t and m.complete_snapshots == held
    assert m.complete_ns >= 0 and m.complete_ns < last_t
    # through the table: classified by the last complete state, as complete, at complete_ns
    b.finish()
    res = learn_shapes_core(b.models, b.events, p)
    assert res.counts()["complete"] == 1 and res.counts()["complete_once"] == 1
    t = shapes_table(res)
    assert t["complete"][0].as_py() is False and t["lost_complete_ns"][0].as_py() == last_t
    assert t["lost_complete_sizes"][0].as_py() == [len(q.points) for q in held]
    im = images_from_shapes(t)[0]
    assert im.complete and im.time_ns == m.complete_ns and len(im.snapshots) == len(held)
    assert im.n_buckets == p.n_buckets
    ref = standard_image([q.points for q in held], p)
    assert np.allclose(np.concatenate(im.snapshots), ref.points)
    # a model complete at its end writes no lost state
    b2 = ShapeModelBuilder(8, p)
    for k, deg in enumerate(degs):
        bear = math.radians(deg)
        b2.observe(obs_from(k, k, arc(c, bear, n=33), c + 1.5 * np.array([math.cos(bear), math.sin(bear)])))
    res2 = learn_shapes_core(b2.models, b2.events, p)
    assert res2.counts()["complete"] == 1 and res2.counts()["complete_once"] == 0
    t2 = shapes_table(res2)
    assert t2["lost_complete_ns"][0].as_py() == -1 and t2["lost_complete_xs"][0].as_py() == []
    assert images_from_shapes(t2)[0].time_ns == b2.models[0].complete_ns


def test_model_discarded_on_a_move_and_rebuilt():
    p = ShapeParams()
    c = np.array([0.0, 0.0])
    laser = np.array([1.5, 0.0])
    c2 = c + [0.0, 0.6]  # the object jumped 0.6 m
    # without scan evidence (no beams) the move is not confirmed: the model is kept
    blind = [obs_from(k, k * 0.1, arc(c, 0.0) + [0.0, 0.002 * k], laser) for k in range(5)]
    blind += [obs_from(5 + k, 0.5 + k * 0.1, arc(c2, math.radians(20 * k)), laser) for k in range(4)]
    models, events = build_shape_models([(3, blind)], p)
    assert [m.end_reason for m in models] == ["track-ended"]
    assert [e.snapshot_id for e in events if e.kind == "move-unconfirmed"][0] == 5
    # the scans see through where the object was: confirmed
    obs = [obs_from(k, k * 0.1, arc(c, 0.0) + [0.0, 0.002 * k], laser, _ray_scan(laser, c, 0.2, math.pi))
           for k in range(5)]
    obs += [obs_from(5 + k, 0.5 + k * 0.1, arc(c2, math.radians(20 * k)), laser, _ray_scan(laser, c2, 0.2, math.pi))
            for k in range(4)]
    models, events = build_shape_models([(3, obs)], p)
    assert [m.end_reason for m in models] == ["moved", "track-ended"]
    assert models[0].snapshot_ids == [0] and models[0].end_ns == 5 * 10**8
    kinds = [(e.kind, e.snapshot_id) for e in events]
    assert ("discarded-moved", 5) in kinds
    disc = next(e for e in events if e.kind == "discarded-moved")
    assert disc.value > p.delta_M and disc.model_id == models[0].model_id and disc.n_snapshots == 0
    assert models[1].snapshot_ids[0] == 5 and models[1].start_ns == 5 * 10**8
    assert len(models[1].snapshots) >= 2            # rebuilt from the new views
    assert [m.model_id for m in models] == [0, 1] and all(m.tracker_id == 3 for m in models)


def test_growing_snapshot_is_not_a_move():
    # the object enters the field of view: the first snapshot is a small part of the next
    c = np.array([0.0, 0.0])
    laser = np.array([1.5, 0.0])
    full = arc(c, 0.0, n=20)
    obs = [obs_from(0, 0.0, full[:4], laser), obs_from(1, 0.1, full, laser)]
    models, events = build_shape_models([(1, obs)], ShapeParams())
    assert len(models) == 1 and not any(e.kind == "discarded-moved" for e in events)
    models, events = build_shape_models([(1, obs)], ShapeParams(move_both_ways=False, move_confirm=False))
    assert len(models) == 2  # the thesis's one-way test calls it a move


def test_far_and_tiny_snapshots_are_ignored():
    c = np.array([0.0, 0.0])
    far = np.array([4.0, 0.0])
    obs = [obs_from(0, 0.0, arc(c, 0.0), far), obs_from(1, 0.1, arc(c, 0.0)[:2], [1.5, 0.0])]
    models, events = build_shape_models([(1, obs)], ShapeParams())
    assert models == [] and events == []


def test_incompatible_snapshot_removed():
    p = ShapeParams()
    wall = np.c_[np.full(9, 2.0), np.linspace(-0.2, 0.2, 9)]
    blob = np.c_[np.full(6, 2.0), np.linspace(0.5, 0.6, 6)]   # something beside it, gone later
    s1 = np.concatenate([wall, blob])
    # while the blob was there the scan saw it: nothing contradicts s1
    scan1 = _wall_scan(2.0, 0.62)
    scan2 = _wall_scan(2.0, 0.25)                         # now the beams pass through the blob
    b = ShapeModelBuilder(1, p)
    b.observe(Observation(10, 0, s1, scan1))
    b.observe(Observation(11, 10**8, wall + [0.0, 0.004], scan2))
    kinds = [(e.kind, e.snapshot_id) for e in b.events]
    assert kinds == [("added", 10), ("removed-incompatible", 10), ("added", 11)]
    rem = b.events[1]
    assert rem.value == pytest.approx(6 / 15) and rem.n_snapshots == 0
    assert b.events[2].detail == "first"
    assert b.current.snapshot_ids == [11] and len(b.models) == 1
    # the same snapshots under a scan that still sees the blob: nothing removed
    b2 = ShapeModelBuilder(1, p)
    b2.observe(Observation(10, 0, s1, scan1))
    b2.observe(Observation(11, 10**8, wall + [0.0, 0.004], scan1))
    assert not any(e.kind == "removed-incompatible" for e in b2.events)


def test_snapshots_out_of_time_order_rejected():
    b = ShapeModelBuilder(1, ShapeParams())
    b.observe(obs_from(0, 1.0, arc((0, 0), 0.0), (1.5, 0.0)))
    with pytest.raises(InputError, match="before the previous"):
        b.observe(obs_from(1, 0.5, arc((0, 0), 0.0), (1.5, 0.0)))


def test_params_validated_and_loaded(tmp_path: Path):
    with pytest.raises(ParameterError, match="delta_M"):
        ShapeParams(delta_M=1.5)
    with pytest.raises(ParameterError, match="integer"):
        ShapeParams(n_buckets=6.0)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="min_buckets_incomplete"):
        ShapeParams(n_buckets=2, min_buckets_incomplete=3)
    f = tmp_path / "p.toml"
    f.write_text("[shapes]\nepsilon = 0.08\nn_buckets = 8\n")
    p = load_params(f)
    assert p.epsilon == 0.08 and p.n_buckets == 8 and p.delta_N == 0.1
    f.write_text("delta_C = 0.3\n")
    assert load_params(f).delta_C == 0.3
    f.write_text("bogus = 1\n")
    with pytest.raises(ParameterError, match="unknown parameter.*bogus"):
        load_params(f)


# --- realistic: the recycle-bin circled in the simulator ------------------------------------------

def circle_views(name: str, obj_pose, n_views: int = 144, seed: int = 0, loc_sigma: float = 0.02,
                 sid0: int = 0, t0_ns: int = 0, period_s: float = 36.0):
    """Scans of one catalogue object from a laser circling it once at 0.9 m from its bounding
    circle, facing it; a slowly varying localisation error (σ ``loc_sigma`` m per axis, τ = 5 s).
    Returns Observations (the object's endpoints in the believed map frame, the full scan)."""
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams

    rng = np.random.default_rng(seed)
    obj = load_catalogue()[name]
    shapes = obj.shapes(obj_pose, 1)
    laser = Laser(LaserParams())
    R = obj.radius + 0.9
    dt = period_s / n_views
    keep = math.exp(-dt / 5.0)
    err = rng.normal(0.0, loc_sigma, 2)
    out = []
    for k in range(n_views):
        a = 2 * math.pi * k / n_views + 0.3 * seed
        lx, ly = obj_pose[0] + R * math.cos(a), obj_pose[1] + R * math.sin(a)
        th = a + math.pi + rng.normal(0.0, 0.1)
        ranges, labels, _ = laser.scan((lx, ly, th), shapes, rng)
        err = keep * err + math.sqrt(1 - keep * keep) * rng.normal(0.0, loc_sigma, 2)
        bx, by = lx + err[0], ly + err[1]
        ang = laser.angles + th
        m = labels == 1
        pts = np.c_[bx + ranges[m] * np.cos(ang[m]), by + ranges[m] * np.sin(ang[m])]
        scan = ScanView((bx, by, th), laser.params.angle_min, laser.params.angle_increment,
                        laser.params.range_max, ranges.astype(np.float64))
        out.append(Observation(sid0 + k, t0_ns + int(k * dt * 1e9), pts, scan))
    return out


def test_recycle_bin_circled_gives_a_complete_model():
    obs = circle_views("recycle-bin", (2.0, 1.0, 0.3), seed=1)
    models, events = build_shape_models([(1, obs)], ShapeParams())
    assert len(models) == 1, [e for e in events if e.kind == "discarded-moved"]
    m = models[0]
    assert m.complete and m.complete_ns > 0 and 6 <= len(m.snapshots) < len(obs) / 2
    im = standard_image([s.points for s in m.snapshots])
    # a 37.2 x 26.8 cm rounded rectangle: its enclosing circle's radius is about half its diagonal
    assert 0.19 < im.radius < 0.25
    # its sides are aligned with the axes: the bin's heading 0.3 rad is undone, up to a quarter turn
    err = (im.rotation + 0.3) % (math.pi / 2)
    assert min(err, math.pi / 2 - err) < math.radians(3)
    ext = np.sort(im.points.max(axis=0) - im.points.min(axis=0))
    assert np.all(np.abs(ext - [0.268, 0.372]) < 0.08), ext  # range noise and the localisation error widen it


def test_object_creeping_away_loses_its_old_snapshots():
    # the bin slides 2 cm per scan (below δ_M every step) for 0.5 m: snapshots where it no longer is
    # are contradicted by beams passing through them
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams

    obj = load_catalogue()["recycle-bin"]
    laser = Laser(LaserParams())
    rng = np.random.default_rng(3)
    pose = (0.0, 0.0, 0.0)
    obs = []
    for k in range(40):
        y = 0.0 if k < 10 else 0.02 * (k - 10)
        lp = (1.3 * math.cos(0.05 * k), -1.3 * math.sin(0.05 * k) + 0.0, 0.0)
        lp = (lp[0], lp[1], math.atan2(y - lp[1], -lp[0]))
        ranges, labels, _ = laser.scan(lp, obj.shapes((0.0, y, 0.0), 1), rng)
        ang = laser.angles + lp[2]
        mk = labels == 1
        pts = np.c_[lp[0] + ranges[mk] * np.cos(ang[mk]), lp[1] + ranges[mk] * np.sin(ang[mk])]
        obs.append(Observation(k, k * 10**8, pts, ScanView(lp, laser.params.angle_min, laser.params.angle_increment,
                                                           8.0, ranges.astype(float))))
    del pose
    models, events = build_shape_models([(1, obs)], ShapeParams())
    removed = [e for e in events if e.kind == "removed-incompatible"]
    assert removed and min(e.snapshot_id for e in removed) < 10
    final = models[-1]
    assert all(s.snapshot_id >= 10 for s in final.snapshots)


# --- the shell ------------------------------------------------------------------------------------

def write_folder(folder: Path, tracks: list[tuple[int, list[Observation]]], *, with_tracks: bool = True,
                 bad_snapshot: bool = False) -> None:
    """snapshots.parquet, tracks.parquet and scans.parquet for the given observations (one scan
    per observation, scan_index = its row)."""
    from stages.ingest import SCAN_SCHEMA

    from stages.artifacts import write_table

    snaps: dict[str, list] = {k: [] for k in ("snapshot_id", "scan_index", "time_ns", "center_x", "center_y",
                                                "radius", "n_points", "beams", "xs", "ys", "reset")}
    tr: dict[str, list] = {k: [] for k in ("tracker_id", "snapshot_id", "scan_index", "time_ns")}
    scans: dict[str, list] = {f.name: [] for f in SCAN_SCHEMA}
    row = 0
    for tid, obs in tracks:
        for o in obs:
            c = o.points.mean(axis=0) if len(o.points) else np.zeros(2)
            snaps["snapshot_id"].append(o.snapshot_id)
            snaps["scan_index"].append(row)
            snaps["time_ns"].append(o.time_ns)
            snaps["center_x"].append(float(c[0]))
            snaps["center_y"].append(float(c[1]))
            snaps["radius"].append(float(np.max(np.linalg.norm(o.points - c, axis=1))) if len(o.points) else 0.0)
            snaps["n_points"].append(len(o.points))
            snaps["beams"].append(list(range(len(o.points))))
            snaps["xs"].append(o.points[:, 0].tolist())
            snaps["ys"].append(o.points[:, 1].tolist())
            snaps["reset"].append(False)
            tr["tracker_id"].append(tid)
            tr["snapshot_id"].append(o.snapshot_id + (10**6 if bad_snapshot and row == 3 else 0))
            tr["scan_index"].append(row)
            tr["time_ns"].append(o.time_ns)
            s = o.scan
            for k, v in (("time_ns", o.time_ns), ("pose_x", s.pose[0]), ("pose_y", s.pose[1]),
                         ("pose_theta", s.pose[2]), ("angle_min", s.angle_min),
                         ("angle_increment", s.angle_increment), ("range_max", s.range_max),
                         ("ranges", np.asarray(s.ranges, np.float32).tolist()), ("true_pose_x", None),
                         ("true_pose_y", None), ("true_pose_theta", None), ("beam_labels", None)):
                scans[k].append(v)
            row += 1
    # scans must be in time order in a scan table: sort rows by time, remapping scan_index
    order = np.argsort(scans["time_ns"], kind="stable")
    remap = np.empty(len(order), np.int64)
    remap[order] = np.arange(len(order))
    scans = {k: [v[i] for i in order] for k, v in scans.items()}
    snaps["scan_index"] = remap[snaps["scan_index"]].tolist()
    tr["scan_index"] = remap[tr["scan_index"]].tolist()
    snap_schema = pa.schema([("snapshot_id", pa.int64()), ("scan_index", pa.int64()), ("time_ns", pa.int64()),
                             ("center_x", pa.float64()), ("center_y", pa.float64()), ("radius", pa.float64()),
                             ("n_points", pa.int32()), ("beams", pa.list_(pa.int32())),
                             ("xs", pa.list_(pa.float64())), ("ys", pa.list_(pa.float64())), ("reset", pa.bool_())])
    folder.mkdir(parents=True, exist_ok=True)
    write_table(pa.table(snaps, schema=snap_schema), folder / "snapshots.parquet", snap_schema, "snapshots",
                source={"scans": str(folder / "scans.parquet")}, force=True)
    write_table(pa.table(scans, schema=SCAN_SCHEMA), folder / "scans.parquet", SCAN_SCHEMA, "scans", force=True)
    if with_tracks:
        ts = pa.schema([("tracker_id", pa.int64()), ("snapshot_id", pa.int64()), ("scan_index", pa.int64()),
                        ("time_ns", pa.int64())])
        write_table(pa.table(tr, schema=ts), folder / "tracks.parquet", ts, "tracks", force=True)


@pytest.fixture(scope="module")
def bin_views() -> list[Observation]:
    return circle_views("recycle-bin", (2.0, 1.0, 0.3), n_views=96, seed=2)


def test_learn_shapes_round_trip(tmp_path: Path, bin_views):
    ped = [obs_from(1000 + k, k * 0.05, arc((5.0 + 0.08 * k, 5.0), math.pi, r=0.06, n=5), (5.0, 3.5))
           for k in range(20)]
    write_folder(tmp_path, [(4, bin_views), (9, ped)])
    res = learn_shapes(tmp_path)
    t = read_shapes(tmp_path / SHAPES_FILE)
    rows = t.to_pylist()
    assert len(rows) == len(res.models) and {r["tracker_id"] for r in rows} == {4, 9}
    binm = [r for r in rows if r["tracker_id"] == 4]
    assert len(binm) == 1 and binm[0]["complete"] and binm[0]["buckets"] == [True] * 6
    r = binm[0]
    assert r["n_snapshots"] == len(r["snapshot_ids"]) == len(r["snapshot_sizes"]) == len(r["snapshot_buckets"])
    assert sum(r["snapshot_sizes"]) == len(r["xs"]) == len(r["ys"])
    snaps = image_snapshots(r)
    m = next(m for m in res.models if m.tracker_id == 4)
    assert np.allclose(np.concatenate(snaps), apply_transform(m.points, r["rotation"], r["tx"], r["ty"]))
    assert r["end_reason"] == "track-ended" and r["complete_ns"] >= r["start_ns"]
    assert all(not x["complete"] for x in rows if x["tracker_id"] == 9)
    ev = read_shape_events(tmp_path / SHAPE_EVENTS_FILE).to_pylist()
    assert len(ev) == len(res.events)
    assert {e["event"] for e in ev} <= set(EVENT_KINDS)
    assert sum(e["event"] == "added" and e["tracker_id"] == 4 for e in ev) >= r["n_snapshots"]
    md = pq.ParquetFile(tmp_path / SHAPES_FILE).metadata.metadata
    assert b"opal:params" in md and b"epsilon" in md[b"opal:params"]
    with pytest.raises(OutputError, match="already exists"):
        learn_shapes(tmp_path)
    learn_shapes(tmp_path, force=True)
    from stages.figures_shapes import fig_4_3

    drawn = fig_4_3(tmp_path, tmp_path / "f.png")
    assert drawn["tracker_id"] == 4 and drawn["complete"] and drawn["added"] >= r["n_snapshots"]
    assert (tmp_path / "f.png").stat().st_size > 1000
    with pytest.raises(InputError, match="no shape model of tracker 5; trackers with models: 4, 9"):
        fig_4_3(tmp_path, tmp_path / "g.png", tracker_id=5)


def test_cli_learn_shapes(tmp_path: Path, bin_views):
    from typer.testing import CliRunner

    from opal_cli.main import app

    write_folder(tmp_path, [(4, bin_views)])
    r = CliRunner().invoke(app, ["learn-shapes", str(tmp_path), "--figure"])
    assert r.exit_code == 0, r.output
    assert "1 shape models of 1 trackers, 1 complete" in r.output and (tmp_path / "fig_4_3.png").exists()
    r = CliRunner().invoke(app, ["learn-shapes", str(tmp_path)])
    assert r.exit_code == 2 and "already exists" in r.output and "Traceback" not in r.output


def test_learn_shapes_errors(tmp_path: Path, bin_views):
    obs = bin_views[:10]
    a = tmp_path / "a"
    write_folder(a, [(1, obs)], with_tracks=False)
    with pytest.raises(InputError, match="tracks.parquet: no such file.*no tracks.*opal track"):
        learn_shapes(a)
    assert not (a / SHAPES_FILE).exists() and not (a / SHAPE_EVENTS_FILE).exists()
    b = tmp_path / "b"
    write_folder(b, [(1, obs)], bad_snapshot=True)
    with pytest.raises(InputError, match="1 snapshot.*that the snapshots table does not have: 1000003"):
        learn_shapes(b)
    assert not (b / SHAPES_FILE).exists() and not (b / SHAPE_EVENTS_FILE).exists()
    with pytest.raises(InputError, match="no such folder"):
        learn_shapes(tmp_path / "nowhere")
    c = tmp_path / "c"
    write_folder(c, [(1, obs)])
    (c / "scans.parquet").unlink()
    with pytest.raises(InputError, match="scans.parquet: no such file"):
        learn_shapes(c)
    # a scan table too short for the snapshots' scan indices
    d = tmp_path / "d"
    write_folder(d, [(1, obs)])
    t = pq.read_table(d / "scans.parquet")
    pq.write_table(t.slice(0, 5), d / "short.parquet")
    with pytest.raises(InputError, match=f"{d / SNAPSHOTS_FILE}: snapshot .* names scan 5, but the scan table has 5"):
        learn_shapes(d, scans=d / "short.parquet")
    # a point that is not finite, and xs and ys of different lengths: both named in the snapshots table
    t = pq.read_table(d / SNAPSHOTS_FILE)
    xs = t["xs"].to_pylist()
    xs[3][1] = float("inf")
    col = t.schema.get_field_index("xs")
    pq.write_table(t.set_column(col, "xs", pa.array(xs, t.schema.field("xs").type)), d / SNAPSHOTS_FILE)
    sid = t["snapshot_id"][3].as_py()
    with pytest.raises(InputError, match=f"{d / SNAPSHOTS_FILE}: snapshot {sid}: a point is not finite"):
        learn_shapes(d)
    xs[3] = xs[3][:-1]
    pq.write_table(t.set_column(col, "xs", pa.array(xs, t.schema.field("xs").type)), d / SNAPSHOTS_FILE)
    with pytest.raises(InputError, match=f"{d / SNAPSHOTS_FILE}: snapshot {sid}: xs and ys differ in length"):
        learn_shapes(d)
    assert not (d / SHAPES_FILE).exists() and not (d / SHAPE_EVENTS_FILE).exists()


def _ray_scan(laser, centre, radius: float, heading: float = 0.0, far: float = 6.0) -> ScanView:
    """181 beams from ``laser`` facing ``heading`` (rad, map frame), hitting a disc of ``radius``
    about ``centre`` (exact ray casting) and ``far`` elsewhere."""
    a = heading - math.pi / 2 + math.pi / 180 * np.arange(181)
    d = np.c_[np.cos(a), np.sin(a)]
    oc = np.asarray(laser, float) - np.asarray(centre, float)
    b = d @ oc
    disc = b * b - (oc @ oc - radius * radius)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    r = np.where((disc >= 0) & (t > 0), t, far)
    return ScanView((float(laser[0]), float(laser[1]), heading), -math.pi / 2, math.pi / 180, 8.0, r)


def test_a_break_is_judged_by_the_current_scan_not_by_successive_snapshots():
    p = ShapeParams()
    c = np.array([2.0, 0.0])
    laser = np.array([0.5, 0.0])
    # seen from the laser's side, then after a 3 s break (> successive_s) from the far side only:
    # the two snapshots barely overlap (d_D > δ_M both ways), but the scan still sees the object
    before = [obs_from(k, k * 0.1, arc(c, math.pi, r=0.2), laser, _ray_scan(laser, c, 0.2)) for k in range(5)]
    far_side = arc(c, 0.0, r=0.2)
    after = [obs_from(10 + k, 3.4 + k * 0.1, far_side, laser, _ray_scan(laser, c, 0.2)) for k in range(3)]
    assert min(d_D(far_side, before[-1].points, p.epsilon), d_D(before[-1].points, far_side, p.epsilon)) > p.delta_M
    models, events = build_shape_models([(1, before + after)], p)
    assert len(models) == 1 and not any(e.kind == "discarded-moved" for e in events)
    assert 10 in models[0].snapshot_ids
    # the same snapshots in successive scans: the move test fires, but the scans do not confirm it
    quick = [dataclasses.replace(o, time_ns=int((0.5 + 0.1 * k) * 1e9)) for k, o in enumerate(after)]
    models, events = build_shape_models([(1, before + quick)], p)
    assert any(e.kind == "move-unconfirmed" for e in events) and len(models) == 1
    models, events = build_shape_models([(1, before + quick)], dataclasses.replace(p, move_confirm=False))
    assert any(e.kind == "discarded-moved" and e.detail == "" for e in events)
    # after the break the scan sees through where the object was: it moved while unseen
    c2 = c + [0.0, 0.7]
    moved = [obs_from(10 + k, 3.4 + k * 0.1, arc(c2, math.pi, r=0.2), laser, _ray_scan(laser, c2, 0.2))
             for k in range(3)]
    models, events = build_shape_models([(1, before + moved)], p)
    disc = [e for e in events if e.kind == "discarded-moved"]
    assert len(disc) == 1 and disc[0].detail == "unseen" and disc[0].value > p.incompat_fraction
    assert [m.end_reason for m in models] == ["moved", "track-ended"] and models[1].snapshot_ids[0] == 10


def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, bin_views):
    """The issue's bad input through the CLI: snapshots without tracks, tracks naming snapshots
    that do not exist: exit code 2, one line naming the file, no traceback, no output."""
    from typer.testing import CliRunner

    from opal_cli.main import app

    obs = bin_views[:10]
    for name, kw, want in (("a", {"with_tracks": False}, "tracks.parquet: no such file"),
                           ("b", {"bad_snapshot": True}, "snapshots table does not have: 1000003")):
        d = tmp_path / name
        write_folder(d, [(1, obs)], **kw)
        r = CliRunner().invoke(app, ["learn-shapes", str(d)])
        assert r.exit_code == 2 and want in r.output and "Traceback" not in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1 and r.output.startswith("opal: error:")
        assert not (d / SHAPES_FILE).exists() and not (d / SHAPE_EVENTS_FILE).exists()


# --- edge cases and boundaries ----------------------------------------------------------------------

def test_d_D_against_an_empty_prebuilt_tree():
    from scipy.spatial import cKDTree

    assert d_D([[0.0, 0.0]], None, 0.1, tree=cKDTree(np.zeros((0, 2)))) == 1.0   # as against an empty S_old
    assert d_D(np.zeros((0, 2)), None, 0.1, tree=cKDTree(np.zeros((0, 2)))) == 0.0


def test_entropy_rotation_of_one_point_is_zero():
    assert entropy_rotation([[1.0, 2.0]], 0.02) == 0.0


def test_contradicted_points_of_a_one_beam_scan():
    scan = ScanView((0.0, 0.0, 0.0), 0.0, math.pi / 180, 8.0, np.array([5.0]))
    # on the beam; behind the laser (on the beam's line, not its ray); 0.2 m beside it; near its end
    pts = np.array([[1.0, 0.0], [-1.0, 0.0], [1.0, 0.2], [4.9, 0.0]])
    assert contradicted_points(pts, scan, 0.15, 0.15).tolist() == [True, False, False, False]


def test_a_point_on_a_beam_is_bracketed_by_that_beam_alone():
    # beams at 0° (5 m) and 10° (0.5 m); a point on the 0° beam at 1 m: the 10° beam passes 0.17 m
    # from it, outside the 0.15 m window, so only the 0° beam counts
    scan = ScanView((0.0, 0.0, 0.0), 0.0, math.radians(10), 8.0, np.array([5.0, 0.5]))
    assert contradicted_points([[1.0, 0.0]], scan, 0.15, 0.15).tolist() == [True]
    assert contradicted_points([[1.0, 0.0]], scan, 0.2, 0.15).tolist() == [False]


def test_contradicted_points_with_a_negative_angle_increment():
    # the same beams swept clockwise from the other end: the same evidence
    rng = np.random.default_rng(5)
    ranges = rng.uniform(0.5, 4.0, 91)
    ranges[rng.random(91) < 0.2] = np.inf
    fwd = ScanView((0.3, -0.2, 0.1), -math.pi / 4, math.pi / 180, 4.5, ranges)
    rev = ScanView((0.3, -0.2, 0.1), -math.pi / 4 + 90 * math.pi / 180, -math.pi / 180, 4.5, ranges[::-1])
    p = rng.uniform([-1.0, -3.0], [4.0, 3.0], size=(300, 2))
    got = contradicted_points(p, rev, 0.1, 0.15)
    assert got.sum() >= 5 and np.array_equal(got, contradicted_points(p, fwd, 0.1, 0.15))


def test_viewing_direction_is_from_the_centroid_of_the_model_and_the_snapshot():
    laser = (0.5, 1.0)
    a = np.c_[[0.0, 0.02, 0.04], np.zeros(3)]
    b = ShapeModelBuilder(1, ShapeParams())
    b.observe(obs_from(0, 0.0, a, laser))
    b.observe(obs_from(1, 0.1, a + [0.5, 0.0], laser))   # a move by d_D, unconfirmed (no beams); distinct
    s0, s1 = b.current.snapshots
    assert s0.bearing == pytest.approx(math.atan2(1.0, 0.5 - 0.02))
    assert s1.bearing == pytest.approx(math.atan2(1.0, 0.5 - 0.27))   # centroid of all six points: (0.27, 0)


def test_view_range_is_the_median_range():
    near = np.array([[1.0, 0.0], [1.0, 0.05], [4.0, 0.0]])    # median range 1 m, though one point is 4 m away
    far = np.array([[1.0, 0.0], [4.0, 0.05], [4.0, 0.0]])     # median range 4 m > max_view_range
    assert len(build_shape_models([(1, [obs_from(0, 0.0, near, (0.0, 0.0))])], ShapeParams())[0]) == 1
    assert build_shape_models([(1, [obs_from(0, 0.0, far, (0.0, 0.0))])], ShapeParams())[0] == []


def _at_range(laser_xy, bearings, r: float) -> np.ndarray:
    """Points ``r`` from the laser along ``bearings``, as a scan's endpoints are made (pose + r·(cos, sin))."""
    b = np.asarray(bearings)
    return np.c_[laser_xy[0] + r * np.cos(b), laser_xy[1] + r * np.sin(b)]


def test_a_bound_met_exactly_is_met_whatever_the_rounding():
    """Ranges come in whole centimetres, so a snapshot's median range is often exactly max_view_range
    (3 m), but recomputed from its map coordinates it reads 3 ± 4e−16 m, depending on the pose: the
    Freiburg log's ROS 2 copy and its CARMEN original gave 801 and 800 shape models. Within
    perceive_shapes.TIE the bound counts as met, on both sides of it; the same for a reading exactly
    ``depth`` beyond a point."""
    def median_range(laser, pts):
        return float(np.median(np.hypot(pts[:, 0] - laser[0], pts[:, 1] - laser[1])))

    cases = [((-9.45, 5.07), 0.23), ((6.55, -1.82), 0.3)]
    snaps = [(laser, _at_range(laser, b + np.array([-0.01, 0.0, 0.01]), 3.0)) for laser, b in cases]
    assert median_range(*snaps[0]) > 3.0 > median_range(*snaps[1])        # the rounding, each way
    for laser, pts in snaps:
        models, _ = build_shape_models([(1, [obs_from(0, 0.0, pts, laser)])], ShapeParams(max_view_range=3.0))
        assert len(models) == 1
    # a point at 3 m on beam 0 and a reading there 3.1 m: exactly depth (0.1 m) beyond, not beyond it
    for (laser, b), (_, pts) in zip(cases, snaps):
        scan = ScanView((laser[0], laser[1], b), 0.0, math.radians(1.0), 8.0, np.array([3.1, 3.1]))
        assert not contradicted_points(pts[1:2], scan, 0.01, 0.1).any()
        assert contradicted_points(pts[1:2], scan, 0.01, 0.1 - 1e-4).all()
        # ranges as the scan table stores them, float32: 3.15f reads 9.5e-8 m beyond 3 m + 0.15 m
        f32 = dataclasses.replace(scan, ranges=np.array([3.15, 3.15], dtype=np.float32).astype(np.float64))
        assert float(f32.ranges[0]) > 3.0 + 0.15
        assert not contradicted_points(pts[1:2], f32, 0.01, 0.15).any()
        assert contradicted_points(pts[1:2], f32, 0.01, 0.15 - 1e-4).all()


def test_snapshots_exactly_successive_s_apart_are_successive():
    scan = dataclasses.replace(NO_SCAN, pose=(1.5, 0.0, 0.0))
    a = arc((0.0, 0.0), 0.0)
    for gap_ns, kinds in ((500_000_000, ["move-unconfirmed"]), (500_000_001, [])):
        b = ShapeModelBuilder(1, ShapeParams())
        b.observe(Observation(0, 0, a, scan))
        b.observe(Observation(1, gap_ns, a + [0.0, 0.6], scan))   # d_D = 1 both ways
        assert [e.kind for e in b.events if e.kind != "added"] == kinds


def test_a_growing_snapshot_is_not_a_move_even_without_confirmation():
    laser = np.array([1.5, 0.0])
    full = arc((0.0, 0.0), 0.0, n=20)
    obs = [obs_from(0, 0.0, full[:4], laser), obs_from(1, 0.1, full, laser)]
    assert d_D(full, full[:4], 0.1) > 0.5 and d_D(full[:4], full, 0.1) == 0.0
    models, events = build_shape_models([(1, obs)], ShapeParams(move_confirm=False))
    assert len(models) == 1 and not any(e.kind in ("discarded-moved", "move-unconfirmed") for e in events)


def test_a_snapshot_exactly_delta_N_from_the_model_is_not_distinct():
    laser = (0.0, -2.0)
    s1 = np.c_[np.linspace(0.0, 0.09, 10), np.zeros(10)]
    for n_new, added in ((1, False), (2, True)):
        s2 = np.concatenate([s1[n_new:], np.c_[np.full(n_new, 0.045), 0.5 + 0.01 * np.arange(n_new)]])
        assert d_D(s2, s1, 0.1) == n_new / 10                 # 0.1 = δ_N exactly, then 0.2
        b = ShapeModelBuilder(1, ShapeParams())
        b.observe(obs_from(0, 0.0, s1, laser))
        b.observe(obs_from(1, 0.1, s2, laser))                # the same bucket
        assert b.current.snapshot_ids == ([0, 1] if added else [0])


def _fan_scan(far_from_deg: int) -> ScanView:
    """61 beams from the origin facing +x at −30°..30°: 1 m (on ARC20) below ``far_from_deg``, 5 m from it on."""
    deg = np.arange(-30, 31)
    return ScanView((0.0, 0.0, 0.0), math.radians(-30), math.radians(1), 8.0, np.where(deg >= far_from_deg, 5.0, 1.0))


#: 20 points 1 m from the origin at bearings −9.5°, −8.5°, ..., 9.5°: each between two beams of _fan_scan
ARC20 = np.c_[np.cos(np.radians(np.arange(-10, 10) + 0.5)), np.sin(np.radians(np.arange(-10, 10) + 0.5))]


@pytest.mark.parametrize("far_from, n_bad", [(7, 3), (4, 6)])
def test_fraction_and_count_both_decide_incompatibility(far_from, n_bad):
    # with no lateral tolerance a point is judged by its two bracketing beams: 3 of 20 points (0.15,
    # not above incompat_fraction, though incompat_min_points) or 6 of 20 (0.3) are seen through
    p = ShapeParams(incompat_lateral=0.0, confirm_lateral=0.0)
    scan = _fan_scan(far_from)
    assert contradicted_points(ARC20, scan, 0.0, p.incompat_depth).sum() == n_bad
    blind = dataclasses.replace(NO_SCAN, pose=(0.0, 0.0, 0.0))
    many = n_bad / 20 > p.incompat_fraction
    # removal: the same snapshot again, 0.1 s later
    b = ShapeModelBuilder(1, p)
    b.observe(Observation(0, 0, ARC20, blind))
    b.observe(Observation(1, 10**8, ARC20, scan))
    assert any(e.kind == "removed-incompatible" for e in b.events) == many
    # after a break (1 s): the object moved while unseen
    b = ShapeModelBuilder(1, p)
    b.observe(Observation(0, 0, ARC20, blind))
    b.observe(Observation(1, 10**9, ARC20, scan))
    assert [e.detail for e in b.events if e.kind == "discarded-moved"] == (["unseen"] if many else [])
    # a move by d_D is confirmed when the current scan sees through the previous snapshot
    b = ShapeModelBuilder(1, p)
    b.observe(Observation(0, 0, ARC20, blind))
    b.observe(Observation(1, 10**8, ARC20 + [0.0, 0.6], scan))
    assert [e.kind for e in b.events if e.kind != "added"] == (["discarded-moved"] if many else ["move-unconfirmed"])


def test_a_move_is_confirmed_by_the_two_beams_bracketing_each_point():
    # the previous snapshot lay within ±1.5° at 1 m; now beams within ±2° pass through it, the
    # beams beside them hit at 1 m: within confirm_lateral (0.02 m) only the bracketing beams count
    prev = np.c_[np.cos(np.radians([-1.5, -0.5, 0.5, 1.5])), np.sin(np.radians([-1.5, -0.5, 0.5, 1.5]))]
    deg = np.arange(-30, 31)
    scan = ScanView((0.0, 0.0, 0.0), math.radians(-30), math.radians(1), 8.0, np.where(np.abs(deg) <= 2, 5.0, 1.0))
    p = ShapeParams()
    assert contradicted_points(prev, scan, p.confirm_lateral, p.incompat_depth).all()
    assert not contradicted_points(prev, scan, p.incompat_lateral, p.incompat_depth).any()
    b = ShapeModelBuilder(1, p)
    b.observe(Observation(0, 0, prev, dataclasses.replace(NO_SCAN, pose=(0.0, 0.0, 0.0))))
    b.observe(Observation(1, 10**8, prev + [0.0, 0.6], scan))
    assert [(e.kind, e.snapshot_id) for e in b.events if e.kind != "added"] == [("discarded-moved", 1)]
    assert [m.end_reason for m in b.models] == ["moved", "open"]


def test_a_snapshot_is_judged_distinct_against_what_the_removals_left():
    p = ShapeParams(delta_M=1.0)                      # no moves
    a = np.c_[[0.0, 0.02, 0.04, 0.06], np.zeros(4)]
    blind = ScanView((0.5, -2.0, 0.0), 0.0, math.pi / 180, 20.0, np.zeros(0))
    # beams at 95°..115° from the laser see through where a lay (bearing ~104°) and miss a + 1 m (~76°)
    through_a = ScanView((0.5, -2.0, 0.0), math.radians(95), math.radians(1), 20.0, np.full(21, 10.0))
    b = ShapeModelBuilder(1, p)
    for sid, (pts, scan) in enumerate([(a, blind), (a + [1.0, 0.0], blind), (a, blind), (a, through_a)]):
        b.observe(Observation(sid, sid * 10**8, pts, scan))
    assert [(e.kind, e.snapshot_id, e.detail) for e in b.events] == [
        ("added", 0, "first"), ("added", 1, "distinct"), ("removed-incompatible", 0, ""), ("added", 3, "distinct")]
    assert b.current.snapshot_ids == [1, 3]


def test_model_ids_count_up_across_trackers():
    obs = [obs_from(0, 0.0, arc((0.0, 0.0), 0.0), (1.5, 0.0))]
    models, events = build_shape_models([(4, obs), (9, obs)], ShapeParams())
    assert [(m.model_id, m.tracker_id) for m in models] == [(0, 4), (1, 9)]
    assert [(e.model_id, e.tracker_id) for e in events] == [(0, 4), (1, 9)]


def test_entropy_rotation_of_coincident_points_is_zero():
    # every α ties: the smallest, 0, not π − 1° (the fine grid's first entry, −1°, wrapped)
    assert entropy_rotation([[1.0, 2.0], [1.0, 2.0]], 0.02) == 0.0


def test_entropy_rotation_keeps_a_best_just_below_a_half_turn():
    # a segment at 0.3° to the y axis: its x-projection is narrowest when rotated back to vertical,
    # by −0.3° ≡ 179.7°; the fine grid around the coarse best 0 reaches it as −0.3°, wrapped, which
    # must stay (not be taken for 0)
    a = math.radians(0.3)
    t = np.linspace(-0.5, 0.5, 41)
    pts = np.c_[t * -math.sin(a), t * math.cos(a)]
    got = entropy_rotation(pts, 0.02)
    assert abs(got - (math.pi - a)) < math.radians(0.05), math.degrees(got)
