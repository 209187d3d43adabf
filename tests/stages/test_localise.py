"""Scan-to-map pose refinement (stages.localise) and its place in ingest (IngestParams.refine_poses)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from stages.artifacts import read_metadata
from stages.errors import ParameterError
from stages.ingest import IngestParams, ingest, read_scans
from stages.localise import MapAccumulator, RefineParams, build_surface, refine_poses, scan_points, to_map

ROOM = (-3.0, 3.0, -2.0, 2.0)    # a 6 × 4 m room (x0, x1, y0, y1)
REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


def _ray_room(x: float, y: float, th: float, angles: np.ndarray, box=ROOM) -> np.ndarray:
    """Ranges from (x, y, θ) to the walls of an axis-aligned room (exact)."""
    a = th + angles
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (box[1] - x) / c, (box[0] - x) / c)
        ty = np.where(s > 0, (box[3] - y) / s, (box[2] - y) / s)
    tx = np.where(np.isfinite(tx) & (tx > 0), tx, np.inf)
    return np.minimum(tx, np.where(np.isfinite(ty) & (ty > 0), ty, np.inf))


def _scans(true: np.ndarray, box=ROOM, noise: float = 0.003, seed: int = 0):
    """Flat readings of 181-beam, 180° scans taken at the poses ``true`` in the room."""
    rng = np.random.default_rng(seed)
    angles = np.radians(np.arange(-90, 91, 1.0))
    ranges = [(_ray_room(*p, angles, box) + rng.normal(0.0, noise, len(angles))).astype(np.float32) for p in true]
    offsets = np.r_[0, np.cumsum([len(r) for r in ranges])].astype(np.int64)
    n = len(true)
    return np.full(n, -math.pi / 2), np.full(n, math.pi / 180), np.full(n, 8.0), offsets, np.concatenate(ranges)


def _refine(believed: np.ndarray, scans, params: RefineParams | None = None):
    p = params or RefineParams()
    a0, inc, rmax, offs, vals = scans
    scan, lx, ly = scan_points(believed[:, 0], believed[:, 1], believed[:, 2], a0, inc, rmax, offs, vals)
    acc = MapAccumulator(p.voxel)
    acc.add(*to_map(believed, scan, lx, ly))
    surface = build_surface(*acc.points(p.min_count), p)
    return refine_poses(believed, scan, lx, ly, surface, p), surface


def _tour(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """True poses over the room and believed ones off by independent errors (σ 4 cm, 0.5°)."""
    rng = np.random.default_rng(seed)
    true = np.c_[rng.uniform(-2.0, 2.0, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-math.pi, math.pi, n)]
    believed = true + np.c_[rng.normal(0, 0.04, (n, 2)), rng.normal(0, math.radians(0.5), n)]
    return true, believed


def test_scan_points_keep_the_usable_readings_in_the_laser_frame():
    offs = np.array([0, 3, 5])
    vals = np.array([1.0, np.inf, 2.0, np.nan, 9.0], dtype=np.float32)    # 9 m is beyond range_max 8 m
    scan, lx, ly = scan_points(np.zeros(2), np.zeros(2), np.zeros(2), np.array([0.0, math.pi / 2]),
                               np.array([math.pi / 2, 0.1]), np.array([8.0, 8.0]), offs, vals)
    assert scan.tolist() == [0, 0]
    assert np.allclose(np.c_[lx, ly], [[1.0, 0.0], [-2.0, 0.0]], atol=1e-6)   # beam 2 of scan 0 points at 180°


def test_the_map_is_the_walls_centre_line_with_their_normals():
    true, believed = _tour(300)
    _, surface = _refine(believed, _scans(true))
    # a point of the south wall (y = −2), away from the corners: on the line within a few mm, normal along y
    on = surface.usable & (np.abs(surface.points[:, 1] + 2.0) < 0.1) & (np.abs(surface.points[:, 0]) < 2.5)
    assert on.sum() > 50
    assert np.median(np.abs(surface.points[on, 1] + 2.0)) < 0.006
    assert np.all(np.abs(surface.normals[on, 1]) > 0.95)


def test_refinement_recovers_most_of_the_pose_error():
    true, believed = _tour(300)
    res, _ = _refine(believed, _scans(true))
    before = np.hypot(*(believed[:, :2] - true[:, :2]).T)
    after = np.hypot(*(res.poses[:, :2] - true[:, :2]).T)
    rms_b, rms_a = np.sqrt(np.mean(before ** 2)), np.sqrt(np.mean(after ** 2))
    assert rms_b > 0.045 and rms_a < 0.3 * rms_b, (rms_b, rms_a)
    turn_b = np.degrees(np.std(believed[:, 2] - true[:, 2]))
    turn_a = np.degrees(np.std(res.poses[:, 2] - true[:, 2]))
    assert turn_a < 0.5 * turn_b, (turn_b, turn_a)
    assert np.all(res.matched >= RefineParams().min_matches)
    assert np.all((res.poses[:, 2] > -math.pi) & (res.poses[:, 2] <= math.pi))    # wrapped, as the readers write


def test_the_refinement_wraps_the_heading():
    n = 40
    true = np.c_[np.linspace(-1, 1, n), np.zeros(n), np.full(n, -math.pi + 0.002)]     # just past +π
    sign = np.where(np.arange(n) % 2 == 0, -1.0, 1.0)
    believed = true + np.c_[np.zeros((n, 2)), 0.01 * sign]       # half believed at π − 0.008: across π
    believed[:, 2] = np.angle(np.exp(1j * believed[:, 2]))
    res, _ = _refine(believed, _scans(true), RefineParams(heading_sigma=2.0))
    assert np.all((res.poses[:, 2] > -math.pi) & (res.poses[:, 2] <= math.pi))
    err_b = np.abs(np.angle(np.exp(1j * (believed[:, 2] - true[:, 2]))))
    err_a = np.abs(np.angle(np.exp(1j * (res.poses[:, 2] - true[:, 2]))))
    crossed = sign < 0
    assert np.all(res.poses[crossed, 2] < 0) and np.median(err_a[crossed]) < 0.3 * np.median(err_b[crossed])


def test_a_direction_the_scans_do_not_constrain_keeps_the_source_pose():
    # a long corridor seen without its ends: along x nothing constrains the pose, so the prior keeps it
    box = (-50.0, 50.0, -1.0, 1.0)
    rng = np.random.default_rng(3)
    n = 200
    true = np.c_[rng.uniform(-3, 3, n), rng.uniform(-0.4, 0.4, n), rng.normal(0, 0.05, n)]
    believed = true + np.c_[rng.normal(0, 0.04, (n, 2)), np.zeros(n)]
    res, _ = _refine(believed, _scans(true, box))
    shift_x = res.poses[:, 0] - believed[:, 0]
    assert np.max(np.abs(shift_x)) < 0.01                        # along the corridor: the source's x
    err_y_b = np.sqrt(np.mean((believed[:, 1] - true[:, 1]) ** 2))
    err_y_a = np.sqrt(np.mean((res.poses[:, 1] - true[:, 1]) ** 2))
    assert err_y_a < 0.3 * err_y_b                               # across it: corrected


def test_a_scan_with_too_few_matches_keeps_its_pose():
    true, believed = _tour(100)
    a0, inc, rmax, offs, vals = _scans(true)
    vals = vals.copy()
    vals[offs[7]:offs[8] - 5] = np.inf           # scan 7 keeps 5 readings
    res, _ = _refine(believed, (a0, inc, rmax, offs, vals))
    assert res.matched[7] == 0 and np.array_equal(res.poses[7], believed[7])
    empty = refine_poses(believed, np.zeros(0, np.int64), np.zeros(0), np.zeros(0),
                         build_surface(np.zeros((0, 2)), np.zeros(0), RefineParams()), RefineParams())
    assert np.array_equal(empty.poses, believed) and not empty.matched.any()


def test_the_accumulator_merges_batches_exactly():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 1, 5000), rng.uniform(-1, 1, 5000)
    one, two = MapAccumulator(0.05), MapAccumulator(0.05)
    one.add(x, y)
    two.add(x[:1234], y[:1234])
    two.add(x[1234:], y[1234:])
    (p1, c1), (p2, c2) = one.points(1), two.points(1)
    assert np.array_equal(c1, c2) and np.allclose(p1, p2)
    assert c1.sum() == 5000


def test_ingest_refines_a_simulated_log_and_says_how_much(tmp_path: Path, discovery_log: Path):
    plain, refined = tmp_path / "plain.parquet", tmp_path / "refined.parquet"
    ingest(discovery_log, plain)
    rep = ingest(discovery_log, refined, IngestParams(refine_poses="map", batch_scans=100))   # several batches
    a, b = read_scans(plain), read_scans(refined)
    assert a.num_rows == b.num_rows == rep.refined["scans"]
    for c in ("time_ns", "ranges", "beam_labels", "true_pose_x", "angle_min"):
        assert a[c].equals(b[c])

    def errors(t):
        return np.c_[t["pose_x"].to_numpy() - t["true_pose_x"].to_numpy(),
                     t["pose_y"].to_numpy() - t["true_pose_y"].to_numpy()]

    def rms(e):
        return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))

    # 30 s hold few independent draws of an error correlated over 5 s: the map shares their mean, so
    # the poses become consistent with each other (what the shape models need) more than with the truth
    assert rms(errors(b) - errors(b).mean(0)) < 0.5 * rms(errors(a) - errors(a).mean(0))
    assert rms(errors(b)) < rms(errors(a))
    assert rep.refined["true_error_rms_source_m"] == pytest.approx(rms(errors(a)))
    assert rep.refined["true_error_rms_m"] == pytest.approx(rms(errors(b)))
    md = read_metadata(refined)
    assert md["params"]["refine_poses"] == "map" and md["report"]["refined"]["scans"] == a.num_rows
    assert pq.ParquetFile(refined).num_row_groups > 1
    assert sorted(os.listdir(tmp_path)) == ["plain.parquet", "refined.parquet"]    # no scratch file left


def test_chunks_and_batches_give_the_same_poses(tmp_path: Path, discovery_log: Path, monkeypatch):
    """The second pass refines REFINE_CHUNK scans at a time, from sliced list arrays (non-zero offsets)."""
    import stages.ingest as ingest_module

    whole = tmp_path / "whole.parquet"
    ingest(discovery_log, whole, IngestParams(refine_poses="map", batch_scans=100))
    monkeypatch.setattr(ingest_module, "REFINE_CHUNK", 37)     # 100-scan batches in chunks of 37, 26
    chunked = tmp_path / "chunked.parquet"
    ingest(discovery_log, chunked, IngestParams(refine_poses="map", batch_scans=100))
    a, b = read_scans(whole), read_scans(chunked)
    for c in ("pose_x", "pose_y", "pose_theta"):
        assert np.array_equal(a[c].to_numpy(), b[c].to_numpy()), c


def test_a_fixed_laser_is_not_refined_and_a_note_says_so(tmp_path: Path):
    bag = REAL / "leg_tracker" / "positive_1_sequence.bag"
    with pytest.warns(UserWarning, match=r"refine_poses: the laser's pose is fixed \(static:0,0,0\): nothing to "
                                         r"refine"):
        rep = ingest(bag, tmp_path / "s.parquet", IngestParams(pose="static:0,0,0", refine_poses="map"))
    t = read_scans(tmp_path / "s.parquet")
    assert rep.refined == {} and np.all(t["pose_x"].to_numpy() == 0.0) and np.all(t["pose_theta"].to_numpy() == 0.0)


def test_refine_poses_is_checked():
    with pytest.raises(ParameterError, match=r"IngestParams.refine_poses = 'icp'; valid: none, map"):
        IngestParams(refine_poses="icp")
    with pytest.raises(ParameterError, match=r"refine_trans_sigma"):
        IngestParams(refine_trans_sigma=0.0)


def test_the_nearest_grid_finds_the_nearest_surface_point_within_reach():
    from stages.localise import MAX_LOOKUP_CELLS, NearestGrid

    rng = np.random.default_rng(4)
    pts = rng.uniform(-2.0, 2.0, (400, 2))
    grid = NearestGrid.build(pts, 0.01, 0.12)
    q = rng.uniform(-2.2, 2.2, (3000, 2))
    got = grid.query(q[:, 0], q[:, 1])
    d = np.hypot(*(q[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    best = d.argmin(axis=1)
    near = d.min(axis=1) < 0.1
    # the point whose cell is nearest to the query's 1 cm cell: the true nearest, or one at most two
    # cell diagonals farther (the query and each point lie within half a diagonal of their cells' centres)
    found = got[near]
    assert np.all(found >= 0)
    slack = d[near, found] - d[near, best[near]]
    assert np.all(slack <= 2 * 0.01 * math.sqrt(2) + 1e-9) and np.mean(found == best[near]) > 0.9, slack.max()
    far = grid.query(np.array([50.0, -50.0]), np.array([0.0, 0.0]))
    assert far.tolist() == [-1, -1]                                 # outside the grid
    lonely = NearestGrid.build(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.01, 0.12)
    assert lonely.query(np.array([0.5]), np.array([0.0])).tolist() == [-1]   # beyond reach of both
    huge = NearestGrid.build(np.array([[0.0, 0.0], [1000.0, 1000.0]]), 0.01, 0.12)
    assert huge.nearest.size <= 1.01 * MAX_LOOKUP_CELLS and huge.cell > 0.4      # coarsened to fit


def test_readings_off_the_surface_count_little():
    """A fifth of each scan's readings fall 3-10 cm short of the wall (clutter, a passer-by's legs),
    within the gate: the poses still come out within about a centimetre (7.2 mm rms; 7.8 mm without
    the Huber weights, which this scene barely needs: the map's centre line shares the clutter)."""
    true, believed = _tour(300, seed=5)
    a0, inc, rmax, offs, vals = _scans(true)
    rng = np.random.default_rng(6)
    vals = vals.copy()
    for i in range(len(true)):
        k = rng.choice(np.arange(offs[i], offs[i + 1]), (offs[i + 1] - offs[i]) // 5, replace=False)
        vals[k] -= rng.uniform(0.03, 0.10, len(k)).astype(np.float32)
    res, _ = _refine(believed, (a0, inc, rmax, offs, vals))
    rms = np.sqrt(np.mean(np.sum((res.poses[:, :2] - true[:, :2]) ** 2, axis=1)))
    assert rms < 0.012, rms


def test_a_heading_no_reading_constrains_stays_the_source_heading():
    """At the centre of a round room a turn changes no reading: the heading is left to the prior
    (which moves it only with the translation it is confounded with off the centre; without the
    prior the normal equations are singular there)."""
    n, radius = 60, 3.0
    rng = np.random.default_rng(8)
    true = np.c_[np.zeros((n, 2)), rng.uniform(-math.pi, math.pi, n)]
    believed = true + np.c_[rng.normal(0, 0.04, (n, 2)), rng.normal(0, math.radians(0.5), n)]
    angles = np.radians(np.arange(-90, 91, 1.0))
    ranges = [np.full(len(angles), radius, dtype=np.float32) for _ in range(n)]
    offsets = np.r_[0, np.cumsum([len(r) for r in ranges])].astype(np.int64)
    scans = (np.full(n, -math.pi / 2), np.full(n, math.pi / 180), np.full(n, 8.0), offsets, np.concatenate(ranges))
    res, _ = _refine(believed, scans)
    turn = np.degrees(np.abs(res.poses[:, 2] - believed[:, 2]))
    assert np.all(np.isfinite(res.poses)) and turn.max() < 1.0, turn.max()
    before = np.sqrt(np.mean(np.sum((believed[:, :2] - true[:, :2]) ** 2, axis=1)))
    after = np.sqrt(np.mean(np.sum((res.poses[:, :2] - true[:, :2]) ** 2, axis=1)))
    assert after < 0.5 * before, (before, after)
