"""Structural shape models from discovery output (stages.structural) and the shapes evaluation
section, on a short circling run (2 objects × 2 observations) and on hand-built tables."""

from __future__ import annotations

import json
import math
import re
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stages.errors import OutputError, ParameterError
from stages.structural import (MODELS_FILE, Observation, ScanData, StructuralParams, StructuralWarning,
                               build_all, build_model, build_models, load_models, observations, read_models,
                               spread_views, still_segments)

SCENARIO = """
[scenario]
name = "circling-small"
duration = 1500.0
robot_start = [4.0, 1.6, 1.5708]

[[wall]]
points = [[0.0, 0.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0]]
closed = true
[[furniture]]
poly = [[0.1, 6.6], [1.3, 6.6], [1.3, 7.9], [0.1, 7.9]]

[circling]
objects = ["recycle-bin", "dell-box"]
observations = 2
center = [4.0, 4.0]
jitter = 0.25
clearance = [0.75, 1.15]
sides = 8
laps = 1.0

[[step]]
type = "spin"
angle = 6.2832
"""


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from simulator.scenario import simulate
    from stages.evaluate import prepare_discovery

    d = tmp_path_factory.mktemp("circ")
    toml = d / "small.toml"
    toml.write_text(SCENARIO)
    log = d / "small.mcap"
    simulate(str(toml), 1, log)
    folder, _ = prepare_discovery(log, d / "work")
    return folder, log


def test_params_validate() -> None:
    with pytest.raises(ParameterError, match="max_scans"):
        StructuralParams(min_scans=10, max_scans=5)
    with pytest.raises(ParameterError, match="move_tolerance"):
        StructuralParams(move_tolerance=-1.0)


def test_still_segments_cut_where_the_object_moved() -> None:
    cx = np.r_[np.zeros(5), np.full(5, 2.0)]
    segs = still_segments(np.arange(10), cx, np.zeros(10), np.full(10, 0.2), 0.1)
    assert [s.tolist() for s in segs] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]
    assert still_segments(np.arange(0), np.zeros(0), np.zeros(0), np.zeros(0), 0.1) == []


def test_still_segments_cut_at_a_long_break() -> None:
    # a tracker that linked across a break (object permanence) may hold two objects put at one spot
    t = np.r_[np.arange(5), 20 + np.arange(5)] * 1_000_000_000
    segs = still_segments(np.arange(10), np.zeros(10), np.zeros(10), np.full(10, 0.2), 0.1, t, 8.0)
    assert [s.tolist() for s in segs] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]
    assert len(still_segments(np.arange(10), np.zeros(10), np.zeros(10), np.full(10, 0.2), 0.1, t, 30.0)) == 1


def test_spread_views_covers_the_bearings_not_the_time() -> None:
    # 40 scans from one place (a turn in place), then one from each of three other sides
    a = np.r_[np.full(40, 0.0), [math.pi / 2, math.pi, -math.pi / 2]]
    pos = np.c_[np.cos(a), np.sin(a)] * 1.2
    sel = spread_views(pos, np.zeros(2), 4)
    assert (sorted(np.round(a[sel], 3).tolist())
            == sorted(np.round([0.0, math.pi / 2, math.pi, -math.pi / 2], 3).tolist()))
    assert spread_views(pos[:3], np.zeros(2), 4).tolist() == [0, 1, 2]


def test_spread_views_prefers_scans_with_more_beams_on_the_object() -> None:
    # a radial approach: five scans from (nearly) one bearing, the first far away with few beams, then
    # three other sides; without quality the far first scan is taken, with it the nearest
    a = np.r_[np.linspace(0.0, 0.01, 5), [math.pi / 2, math.pi, -math.pi / 2]]
    r = np.r_[[2.2, 1.9, 1.6, 1.3, 1.1], [1.2, 1.2, 1.2]]
    pos = np.c_[np.cos(a), np.sin(a)] * r[:, None]
    beams = np.r_[[4, 8, 12, 16, 20], [15, 15, 15]]
    plain = spread_views(pos, np.zeros(2), 4)
    best = spread_views(pos, np.zeros(2), 4, beams, 0.05)
    assert plain.tolist() == [0, 5, 6, 7]
    assert best.tolist() == [4, 5, 6, 7]
    assert spread_views(pos, np.zeros(2), 4, beams, 0.0).tolist() == plain.tolist()


def _tables(rows: list[tuple[int, int, float, float]]) -> tuple[pa.Table, pa.Table]:
    """(tracker, scan, centre x, centre y) rows → snapshot and track tables (10 Hz scans, beams 40..49)."""
    snaps = pa.table({"snapshot_id": pa.array(range(len(rows)), pa.int64()),
                      "scan_index": pa.array([r[1] for r in rows], pa.int64()),
                      "time_ns": pa.array([r[1] * 100_000_000 for r in rows], pa.int64()),
                      "center_x": [r[2] for r in rows], "center_y": [r[3] for r in rows],
                      "radius": [0.1] * len(rows), "beams": pa.array([list(range(40, 50))] * len(rows),
                                                                     pa.list_(pa.int32()))})
    tracks = pa.table({"tracker_id": pa.array([r[0] for r in rows], pa.int64()),
                       "snapshot_id": pa.array(range(len(rows)), pa.int64())})
    return snaps, tracks


def test_trackers_of_one_observation_merge_by_location_and_time() -> None:
    # tracker 1 and 2: same place, 1 s apart → one observation; tracker 3: same place 60 s later → another
    rows = [(1, s, 1.0, 1.0) for s in range(0, 10)] + [(2, s, 1.05, 1.0) for s in range(20, 30)] \
        + [(3, s, 1.0, 1.0) for s in range(600, 610)] + [(4, s, 3.0, 3.0) for s in range(20, 30)]
    obs = observations(*_tables(rows))
    groups = sorted(o.tracker_ids for o in obs)
    assert groups == [[1, 2], [3], [4]]
    o12 = next(o for o in obs if o.tracker_ids == [1, 2])
    assert o12.scans.size == 20 and all(s.tolist() == list(range(40, 50)) for s in o12.support)


def _scan_data(n: int, nan_pose: bool = False, edge: bool = False) -> tuple[ScanData, Observation]:
    """A disc of radius 0.15 m at the origin seen from n poses on a 1.2 m circle (181 beams over π)."""
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams

    lp = LaserParams()
    laser = Laser(lp)
    rng = np.random.default_rng(0)
    shapes = load_catalogue()["yoga-ball"].shapes((0.0, 0.0, 0.0), 1)
    ranges, sup, poses = [], [], []
    for k in range(n):
        phi = 2 * math.pi * k / n
        pose = (1.2 * math.cos(phi), 1.2 * math.sin(phi), phi + math.pi + (1.5 if edge else 0.0))
        r, lab, _ = laser.scan(pose, shapes, rng)
        ranges.append(np.asarray(r, dtype=np.float64))
        sup.append(np.flatnonzero(np.asarray(lab) == 1).astype(np.int32))
        poses.append(pose)
    P = np.array(poses)
    if nan_pose:
        P[0, 0] = np.nan
    noisy = P + np.c_[rng.normal(0, 0.02, (n, 2)), np.zeros(n)]
    data = ScanData(np.arange(n), ranges, np.full(n, lp.angles[0]), np.full(n, lp.angles[1] - lp.angles[0]),
                    noisy, P, None)
    obs = Observation([7], np.arange(n), sup, np.zeros(2), np.arange(n) * 100_000_000)
    return data, obs


def test_build_model_aligns_and_counts() -> None:
    data, obs = _scan_data(12, nan_pose=True)
    m, why = build_model(obs, data, StructuralParams(min_scans=4))
    assert m is not None, why
    assert m.n_bad_pose == 1 and m.scans.size == 11
    assert m.result.bv_after <= m.result.bv_before
    assert m.result.max_exterior_after < 0.01
    assert math.isfinite(m.hull_area) and m.hull_area > 0


def test_too_few_usable_scans_are_skipped_with_a_warning() -> None:
    data, obs = _scan_data(12, edge=True)  # the object at the edge of the field of view: no bounds
    m, why = build_model(obs, data, StructuralParams(min_scans=4))
    assert m is None and "usable scans" in why
    snaps, tracks = _tables([(7, s, 0.0, 0.0) for s in range(12)])
    with pytest.warns(StructuralWarning, match="yielded no shape model"):
        rep = build_all(snaps, tracks, data, StructuralParams(min_scans=4))
    assert rep.counts() == {"groups": 1, "models": 0, "skipped": 1}


def _wheelchair_ring(n: int, radius: float, seed: int) -> tuple[ScanData, Observation]:
    """The catalogue's wheelchair (two rims, six 1.25 cm tubes) at the origin, heading 0.3 rad, seen
    from n poses on a circle; localisation errors of 2 cm."""
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams

    lp = LaserParams()
    laser = Laser(lp)
    rng = np.random.default_rng(seed)
    shapes = load_catalogue()["wheelchair"].shapes((0.0, 0.0, 0.3), 1)
    ranges, sup, poses = [], [], []
    for k in range(n):
        phi = 2 * math.pi * k / n
        pose = (radius * math.cos(phi), radius * math.sin(phi), phi + math.pi)
        r, lab, _ = laser.scan(pose, shapes, rng)
        ranges.append(np.asarray(r, dtype=np.float64))
        sup.append(np.flatnonzero(np.asarray(lab) == 1).astype(np.int32))
        poses.append(pose)
    P = np.array(poses)
    noisy = P + np.c_[rng.normal(0, 0.02, (n, 2)), np.zeros(n)]
    data = ScanData(np.arange(n), ranges, np.full(n, lp.angles[0]), np.full(n, lp.angles[1] - lp.angles[0]),
                    noisy, P, None)
    return data, Observation([7], np.arange(n), sup, np.zeros(2), np.arange(n) * 100_000_000)


def test_interior_errors_left_after_alignment_start_a_rejection_round() -> None:
    # thin tubes missed between 1° beams leave scans whose points miss another's silhouette ray; with
    # e_I between lines of sight 10° apart and the interior rule off (a tolerance of 10 m) a 3.7 mm e_I
    # stays, with a 2 mm tolerance it is rejected
    from dataclasses import replace

    from stages.align import error_vectors

    data, obs = _wheelchair_ring(24, 1.8, 1)
    ap = replace(StructuralParams().align, interior_min_angle=math.radians(10.0))
    out = {}
    for tol in (10.0, 0.002):
        p = StructuralParams(min_scans=4, reject_interior_tolerance=tol, align=ap)
        m, why = build_model(obs, data, p)
        assert m is not None, why
        ev = error_vectors(m.result.model, p.align)
        out[tol] = (float(np.linalg.norm(ev.e_I, axis=-1).max()), ev.max_exterior, m.n_inconsistent)
    assert out[10.0][0] > 0.003
    assert out[0.002][0] <= 0.002 and out[0.002][1] <= 0.01 and out[0.002][2] >= 1


def test_build_models_from_tracks(small_run: tuple[Path, Path]) -> None:
    folder, _ = small_run
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", StructuralWarning)
        rep = build_models(folder, force=True)
        with pytest.raises(OutputError, match="already exists"):
            build_models(folder)
    assert not [w for w in said if "yielded no shape model" in str(w.message)] and not rep.skipped
    # skipped groups are said of this folder (a stage command's warning named none)
    with pytest.warns(StructuralWarning, match=rf"^{re.escape(str(folder))}: 4 of 4 snapshot groups yielded no "):
        build_models(folder, StructuralParams(min_support=10_000), force=True)
    build_models(folder, force=True)
    t = read_models(folder / MODELS_FILE)
    objects = [e for e in t["entity_id"].to_pylist() if e is not None and e >= 1]
    assert sorted(objects) == [1, 2, 3, 4]  # one model per observation
    assert len(rep.models) == t.num_rows
    for col in ("bv_after", "max_exterior_after", "hull_area", "hull_perimeter"):
        assert np.all(np.isfinite(t[col].to_numpy()))
    tab, models = load_models(folder)
    assert len(models) == tab.num_rows
    k = objects and t["entity_id"].to_pylist().index(objects[0])
    assert np.allclose(models[k].poses[:, 0], t["aligned_x"][k].as_py())


def test_models_built_in_processes_are_the_same(small_run: tuple[Path, Path]) -> None:
    from stages.structural import _needed_scans, build_all, models_table, read_scan_data
    from stages.track import read_tracks

    folder, _ = small_run
    snaps = pq.read_table(folder / "snapshots.parquet",
                          columns=["snapshot_id", "scan_index", "time_ns", "center_x", "center_y", "radius", "beams"])
    tracks = read_tracks(folder)
    data = read_scan_data(folder / "scans.parquet", _needed_scans(tracks, snaps))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StructuralWarning)
        told: dict[int, list[tuple[int, int]]] = {1: [], 2: []}
        one, two = (build_all(snaps, tracks, data, workers=w, progress=lambda d, t, w=w: told[w].append((d, t)))
                    for w in (1, 2))
    # progress: 0 first, then one more group at a time up to all of them, in either way of working
    for w in (1, 2):
        assert told[w] == [(k, one.groups) for k in range(one.groups + 1)]
    assert one.groups == two.groups and one.skipped == two.skipped and len(one.models) == len(two.models) >= 4
    a, b = (models_table(r.models).drop_columns(["align_seconds"]) for r in (one, two))
    assert a.equals(b)
    with pytest.raises(ParameterError, match="workers must be at least 1"):
        build_all(snaps, tracks, data, workers=0)


def test_evaluate_shapes_small(small_run: tuple[Path, Path], tmp_path: Path) -> None:
    from stages.evaluate import SECTIONS, ShapesEvalParams, run_section

    assert "shapes" in SECTIONS
    folder, _ = small_run
    ev = ShapesEvalParams(folds=2, repeats=2, fc_scans=4, nm_models=1, nm_scans=4, jobs=1)
    res = run_section("shapes", folder, tmp_path, ev=ev, force=True)
    saved = json.loads((tmp_path / "shapes" / "results.json").read_text())
    for key in ("max_exterior_error_m", "median_pose_error_aligned_m", "median_pose_error_raw_m",
                "perimeter_sigma_max_cm", "table_5_2_separable_except_bins", "localisation_error_median_m",
                "localisation_error_max_m", "nn_accuracy_fc_aligned", "nn_accuracy_fc_unaligned",
                "symbolic_accuracy_fc_aligned", "ttest_p_nn", "fast_vs_nm_speedup", "n_models", "seed"):
        assert key in saved, key
    assert res["n_models"] == 4 and saved["seed"] == 1
    assert (tmp_path / "shapes" / "report.md").read_text().startswith("# Structural shape models")
    assert (tmp_path / "shapes" / "fig_5_10_dendrogram_fc.png").exists()


# --- rules 1-3 of observations, and build_model's choices, on exact hand-built cases -----------------------

def test_still_segments_allow_both_snapshots_radii() -> None:
    # anchor radius 0.2, a later snapshot of radius 0.5 whose centre is 0.7 m away: both centres may lie
    # inside one still object (0.7 < 0.2 + 0.5 + 0.1); 0.85 m is beyond that
    r = np.array([0.2, 0.5, 0.5])
    segs = still_segments(np.arange(3), np.array([0.0, 0.7, 0.7]), np.zeros(3), r, 0.1)
    assert [s.tolist() for s in segs] == [[0, 1, 2]]
    segs = still_segments(np.arange(3), np.array([0.0, 0.85, 0.85]), np.zeros(3), r, 0.1)
    assert [s.tolist() for s in segs] == [[0], [1, 2]]


def test_still_segments_measure_a_break_between_consecutive_snapshots() -> None:
    # a tracker seen at 10 Hz for 20 s without a break is one segment however long it lasts
    t = np.arange(200) * 100_000_000
    segs = still_segments(np.arange(200), np.zeros(200), np.zeros(200), np.full(200, 0.2), 0.1, t, 8.0)
    assert [s.tolist() for s in segs] == [list(range(200))]


def _tables_beams(rows: list[tuple[int, int, float, float, list[int]]]) -> tuple[pa.Table, pa.Table]:
    """(tracker, scan, centre x, centre y, beams) rows → snapshot and track tables (10 Hz scans)."""
    snaps, tracks = _tables([r[:4] for r in rows])
    snaps = snaps.set_column(snaps.schema.get_field_index("beams"), "beams",
                             pa.array([r[4] for r in rows], pa.list_(pa.int32())))
    return snaps, tracks


def test_trackers_merge_when_their_discs_overlap_and_join_the_nearest_group() -> None:
    # radii 0.1: discs closer than 0.1 + 0.1 + merge_distance 0.3 = 0.5 m merge. Trackers 1 (x = 0) and
    # 2 (x = 0.6) are two groups; tracker 3 at x = 0.45 (1 s later) reaches both and joins 2, the nearer;
    # tracker 4 at x = 0.15 reaches both and joins 1
    rows = [(1, s, 0.0, 0.0) for s in range(0, 10)] + [(2, s, 0.6, 0.0) for s in range(0, 10)] \
        + [(3, s, 0.45, 0.0) for s in range(20, 30)] + [(4, s, 0.15, 0.0) for s in range(40, 50)]
    obs = observations(*_tables(rows))
    assert sorted(o.tracker_ids for o in obs) == [[1, 4], [2, 3]]
    # 0.55 m apart: beyond 0.5, two observations
    rows = [(1, s, 0.0, 0.0) for s in range(0, 10)] + [(2, s, 0.55, 0.0) for s in range(20, 30)]
    assert sorted(o.tracker_ids for o in observations(*_tables(rows))) == [[1], [2]]


def test_support_per_scan_is_the_union_of_the_groups_snapshots() -> None:
    # a chair's two legs, each its own tracker, in the same scans: one observation, the beams of both
    rows = [(1, s, 0.0, 0.0, [40, 41, 42]) for s in range(10)] + [(2, s, 0.1, 0.0, [45, 46]) for s in range(10)]
    obs = observations(*_tables_beams(rows))
    assert len(obs) == 1 and obs[0].tracker_ids == [1, 2]
    assert obs[0].scans.tolist() == list(range(10))
    assert all(s.tolist() == [40, 41, 42, 45, 46] for s in obs[0].support)


def test_snapshots_without_a_finite_centre_are_left_out() -> None:
    rows = [(1, s, (math.nan if s == 5 else 1.0), 1.0) for s in range(10)]
    obs = observations(*_tables(rows))
    assert len(obs) == 1
    assert obs[0].scans.tolist() == [0, 1, 2, 3, 4, 6, 7, 8, 9]
    assert np.allclose(obs[0].centre, [1.0, 1.0])


def _wheelchair_ring_half_at_the_edge():
    """The wheelchair (a gap inside the support in most scans) from 16 poses; every other scan turned so
    that the object's last beam lies 3 beams from the end of the fan (the same geometry: ranges rolled,
    heading turned back by as many beams): those 8 lack the 7-beam bound margin."""
    data, obs = _wheelchair_ring(16, 1.8, 1)
    ranges, sup, pose = list(data.ranges), list(obs.support), data.pose.copy()
    inc, n = float(data.angle_increment[0]), ranges[0].size
    for k in range(0, 16, 2):
        sh = n - 1 - 3 - int(sup[k].max())
        ranges[k], sup[k] = np.roll(ranges[k], sh), sup[k] + sh
        pose[k, 2] -= sh * inc
    data = ScanData(data.index, ranges, data.angle_min, data.angle_increment, pose, None, None)
    return data, Observation(obs.tracker_ids, obs.scans, sup, obs.centre, obs.times_ns)


def test_porous_observations_need_the_bound_margin() -> None:
    data, obs = _wheelchair_ring_half_at_the_edge()
    porous, _ = build_model(obs, data, StructuralParams(min_scans=4))
    solid, _ = build_model(obs, data, StructuralParams(min_scans=4, porous_share=1.0))  # 15 of 16 gappy
    assert porous is not None and solid is not None
    assert (porous.n_no_bound, porous.scans.size) == (8, 8)
    assert (solid.n_no_bound, solid.scans.size) == (0, 16)


def test_flung_poses_fall_back_to_a_weak_prior_only_if_it_stays_consistent() -> None:
    from stages.align import pose_errors

    data, obs = _scan_data(12)          # localisation errors of 2 cm
    shift = {}
    for name, p in (("aligned", StructuralParams(min_scans=4)),
                    # every model "flung" (a shift above 0 m), the prior strong: the localisation poses stay
                    ("fallback", StructuralParams(min_scans=4, max_pose_shift=0.0, fallback_prior_weight=1.0,
                                                  reject_tolerance=1.0, reject_interior_tolerance=1.0,
                                                  refuse_flung=False)),
                    # the same, but the fallback's exterior errors (cm) exceed reject_tolerance: refused
                    ("refused", StructuralParams(min_scans=4, max_pose_shift=0.0, fallback_prior_weight=1.0,
                                                 refuse_flung=False))):
        m, why = build_model(obs, data, p)
        assert m is not None, why
        shift[name] = float(pose_errors(m.aligned, m.raw)[0].max())
    assert shift["aligned"] > 0.01 and shift["refused"] > 0.01
    assert shift["fallback"] < 0.002
    # a pose still more than max_pose_shift from its localisation pose after the fallback: no model
    m, why = build_model(obs, data, StructuralParams(min_scans=4, max_pose_shift=0.005, fallback_prior_weight=1.0))
    assert m is None and why.startswith("flung (alignment moves a scan 0.0") and "max_pose_shift 0.005 m" in why
    assert build_model(obs, data, StructuralParams(min_scans=4, max_pose_shift=shift["refused"] + 1e-3,
                                                   fallback_prior_weight=1.0))[0] is not None


def _labelled(data: ScanData, obs: Observation, n_other: Callable[[int], int]) -> ScanData:
    """``data`` with beam labels: entity 1 on each scan's support, but for its first ``n_other(k)``
    beams in scan k, labelled with entity 0 (another entity, a lower id); -1 elsewhere."""
    from dataclasses import replace as dc_replace

    labels = []
    for k, (r, s) in enumerate(zip(data.ranges, obs.support)):
        lab = np.full(r.size, -1, dtype=np.int64)
        lab[s] = 1
        lab[s[:n_other(k)]] = 0
        labels.append(lab)
    return dc_replace(data, labels=labels)


def test_entity_and_purity_come_from_the_beam_labels_of_the_kept_scans() -> None:
    data, obs = _scan_data(12)
    # one beam of the first scan labelled with another entity
    m, why = build_model(obs, _labelled(data, obs, lambda k: int(k == 0)), StructuralParams(min_scans=4))
    assert m is not None, why
    n_beams = sum(s.size for s in m.support)
    assert m.entity_id == 1
    assert m.entity_purity == pytest.approx((n_beams - 1) / n_beams)


# --- mutation-audit additions: exact boundaries of rules 1-3 and build_model's counts --------------------

def test_still_segments_boundaries_are_exclusive() -> None:
    # a break of exactly max_gap_s is not longer than it: one segment; a centre exactly r_a + r + tol
    # from the anchor (0.25 + 0.25 + 0.5 = 1.0 m) is not farther: one segment
    t = np.r_[np.arange(5), 12 + np.arange(5)] * 1_000_000_000
    segs = still_segments(np.arange(10), np.zeros(10), np.zeros(10), np.full(10, 0.2), 0.1, t, 8.0)
    assert [s.tolist() for s in segs] == [list(range(10))]
    segs = still_segments(np.arange(3), np.array([0.0, 1.0, 1.0]), np.zeros(3), np.full(3, 0.25), 0.5)
    assert [s.tolist() for s in segs] == [[0, 1, 2]]


def test_still_segments_measure_a_slow_drift_from_the_anchor() -> None:
    # 5 cm per scan: never 0.3 m between consecutive snapshots, but 0.35 m from the anchor at snapshot 7
    cx = 0.05 * np.arange(10)
    segs = still_segments(np.arange(10), cx, np.zeros(10), np.full(10, 0.1), 0.1)
    assert [s.tolist() for s in segs] == [[0, 1, 2, 3, 4, 5, 6], [7, 8, 9]]


def test_a_tracker_s_long_break_cuts_its_observation_whatever_the_table_order() -> None:
    # one tracker at one place, seen in scans 0-9 and 200-209 (a 19 s break, beyond merge_gap_s): two
    # observations; the same with the snapshot table's rows in reverse order
    rows = [(1, s, 1.0, 1.0) for s in list(range(10)) + list(range(200, 210))]
    for rr in (rows, rows[::-1]):
        obs = observations(*_tables(rr))
        assert sorted(o.scans.tolist() for o in obs) == [list(range(10)), list(range(200, 210))]


def test_segments_join_groups_in_the_order_of_their_first_scan() -> None:
    # tracker 1 at x = 0 (scans 0-9), tracker 3 at x = 0.05 (scans 20-29), tracker 2 at x = 0.05 sixty
    # seconds later (600-609): taken in time order, 3 joins 1 (2 does not exist yet); 2 founds its own
    rows = [(1, s, 0.0, 0.0) for s in range(10)] + [(2, s, 0.05, 0.0) for s in range(600, 610)] \
        + [(3, s, 0.05, 0.0) for s in range(20, 30)]
    assert sorted(o.tracker_ids for o in observations(*_tables(rows))) == [[1, 3], [2]]


def test_a_group_s_gap_is_measured_from_its_latest_end() -> None:
    # tracker 1 ends at 0.9 s; tracker 2 starts exactly merge_gap_s (8 s) later: it joins; 8.1 s: it does not
    for start, want in ((89, [[1, 2]]), (90, [[1], [2]])):
        rows = [(1, s, 0.0, 0.0) for s in range(10)] + [(2, s, 0.0, 0.0) for s in range(start, start + 10)]
        assert sorted(o.tracker_ids for o in observations(*_tables(rows))) == want
    # tracker 1 lasts to 9.9 s, tracker 2 (scans 5-14) joins and ends earlier; tracker 3 starting at 15 s
    # is within 8 s of the group's last scan (tracker 1's), so it joins too
    rows = [(1, s, 0.0, 0.0) for s in range(100)] + [(2, s, 0.0, 0.0) for s in range(5, 15)] \
        + [(3, s, 0.0, 0.0) for s in range(150, 160)]
    assert [o.tracker_ids for o in observations(*_tables(rows))] == [[1, 2, 3]]


def test_an_observation_s_centre_trackers_support_and_times() -> None:
    # tracker 5 (x = 0, scans 0-9, beams 40-42) and tracker 2 (x = 0.1, the same scans, beams 42-43):
    # one observation, ids sorted, centre the median of all 20 snapshot centres, support the union
    # without repeats, one time per scan
    rows = [(5, s, 0.0, 0.0, [40, 41, 42]) for s in range(10)] + [(2, s, 0.1, 0.0, [42, 43]) for s in range(10)]
    obs = observations(*_tables_beams(rows))
    assert len(obs) == 1 and obs[0].tracker_ids == [2, 5]
    assert np.allclose(obs[0].centre, [0.05, 0.0])
    assert all(s.tolist() == [40, 41, 42, 43] for s in obs[0].support)
    assert obs[0].times_ns.tolist() == [s * 100_000_000 for s in range(10)]
    # ids sorted also when the higher id comes first
    rows = [(5, s, 0.0, 0.0) for s in range(10)] + [(2, s, 0.05, 0.0) for s in range(20, 30)]
    assert [o.tracker_ids for o in observations(*_tables(rows))] == [[2, 5]]
    # a tracker that moved 0.4 m (a new still segment) within reach of its group: listed once
    rows = [(1, s, 0.0, 0.0) for s in range(10)] + [(1, s, 0.4, 0.0) for s in range(10, 20)]
    obs = observations(*_tables(rows))
    assert len(obs) == 1 and obs[0].tracker_ids == [1] and obs[0].scans.tolist() == list(range(20))


def test_snapshots_without_a_finite_y_are_left_out() -> None:
    rows = [(1, s, 1.0, (math.nan if s == 5 else 1.0)) for s in range(10)]
    obs = observations(*_tables(rows))
    assert len(obs) == 1 and obs[0].scans.tolist() == [0, 1, 2, 3, 4, 6, 7, 8, 9]


def test_build_model_boundaries_of_min_support_and_min_scans() -> None:
    data, obs = _scan_data(12)
    assert {s.size for s in obs.support} == {31}
    # a support of exactly min_support beams is kept; with one beam more every scan is dropped
    m, why = build_model(obs, data, StructuralParams(min_scans=4, min_support=31))
    assert m is not None, why
    assert m.scans.size == 12
    m, why = build_model(obs, data, StructuralParams(min_scans=4, min_support=32))
    assert m is None and why.startswith("0 usable scans")
    # exactly min_scans usable scans make a model
    m, why = build_model(obs, data, StructuralParams(min_scans=12, max_scans=12))
    assert m is not None, why
    assert m.scans.size == 12


def test_build_model_keeps_max_scans_spread_over_the_bearings_and_counts_the_rest() -> None:
    # 12 poses evenly round the object, scan 4 from 0.9 m (the others 1.2 m): the most beams on the
    # object. At most 4 kept: one every quarter turn, starting from scan 4; the 8 others thinned
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams

    data, obs = _scan_data(12)
    lp = LaserParams()
    phi = 2 * math.pi * 4 / 12
    pose = (0.9 * math.cos(phi), 0.9 * math.sin(phi), phi + math.pi)
    r, lab, _ = Laser(lp).scan(pose, load_catalogue()["yoga-ball"].shapes((0.0, 0.0, 0.0), 1), np.random.default_rng(0))
    data.ranges[4] = np.asarray(r, dtype=np.float64)
    data.pose[4] = pose
    obs.support[4] = np.flatnonzero(np.asarray(lab) == 1).astype(np.int32)
    assert int(np.argmax([s.size for s in obs.support])) == 4 and obs.support[4].size > obs.support[0].size
    m, why = build_model(obs, data, StructuralParams(min_scans=4, max_scans=4))
    assert m is not None, why
    assert m.scans.tolist() == [1, 4, 7, 10]
    assert m.n_thinned == 8 and m.n_tracked == 12


def test_an_observation_exactly_at_porous_share_is_porous() -> None:
    data, obs = _wheelchair_ring_half_at_the_edge()       # 15 of 16 scans have a gap in their support
    sup = obs.support
    gappy = sum(bool(np.any(np.diff(s) > 1)) for s in sup)
    m, why = build_model(obs, data, StructuralParams(min_scans=4, porous_share=gappy / 16))
    assert m is not None, why
    assert (m.n_no_bound, m.scans.size) == (8, 8)


def replace_params(p: StructuralParams, **kw: object) -> StructuralParams:
    from dataclasses import replace

    return replace(p, **kw)


def _interior_case(**kw) -> tuple[Observation, ScanData, StructuralParams]:
    """The wheelchair ring of test_interior_errors_left_after_alignment_start_a_rejection_round, with
    e_I between lines of sight 10° apart and a 2 mm interior tolerance (rejection happens)."""
    from dataclasses import replace

    data, obs = _wheelchair_ring(24, 1.8, 1)
    ap = replace(StructuralParams().align, interior_min_angle=math.radians(10.0))
    return obs, data, StructuralParams(**{"min_scans": 4, "reject_interior_tolerance": 0.002, "align": ap, **kw})


def test_rejection_counts_every_dropped_scan_and_stops_at_min_scans() -> None:
    obs, data, p = _interior_case()
    m, why = build_model(obs, data, replace_params(p, reject_rounds=0))
    assert m is not None, why
    usable = m.scans.size                    # nothing thinned (max_scans 32)
    m, why = build_model(obs, data, p)
    assert m is not None, why
    assert m.n_inconsistent >= 1 and m.n_inconsistent == usable - m.scans.size
    # min_scans = the usable scans: no scan may go, however inconsistent
    m, why = build_model(obs, data, replace_params(p, min_scans=usable))
    assert m is not None, why
    assert m.n_inconsistent == 0 and m.scans.size == usable


def test_reject_share_one_drops_the_worst_scan_as_share_zero_does() -> None:
    # share 1: only the worst scan each round; share 0: all of them, too many at once, so the worst alone
    obs, data, p = _interior_case()
    one, why = build_model(obs, data, replace_params(p, reject_share=1.0))
    assert one is not None, why
    zero, why = build_model(obs, data, replace_params(p, reject_share=0.0))
    assert zero is not None, why
    assert one.n_inconsistent >= 1
    assert zero.scans.tolist() == one.scans.tolist() and zero.n_inconsistent == one.n_inconsistent


def test_replacing_rejected_scans_without_thinning_keeps_them_out() -> None:
    # with every usable scan kept (no thinning) there is nothing to replace them by: the same model
    obs, data, p = _interior_case()
    plain, why = build_model(obs, data, p)
    assert plain is not None, why
    repl, why = build_model(obs, data, replace_params(p, reject_replace=True))
    assert repl is not None, why
    assert plain.n_inconsistent >= 1
    assert repl.scans.tolist() == plain.scans.tolist() and repl.n_inconsistent == plain.n_inconsistent


def test_the_hulls_are_of_the_aligned_and_of_the_raw_poses() -> None:
    from stages.recognize import hull

    data, obs = _scan_data(12)
    m, why = build_model(obs, data, StructuralParams(min_scans=4))
    assert m is not None, why
    assert m.hull_area == hull(m.model(aligned=True)).area
    assert m.hull_area_raw == hull(m.model(aligned=False)).area
    assert m.hull_area != m.hull_area_raw


def test_entity_purity_counts_the_kept_scans_only() -> None:
    data, obs = _scan_data(12)
    # k % 3 beams of scan k labelled with another entity
    m, why = build_model(obs, _labelled(data, obs, lambda k: k % 3), StructuralParams(min_scans=4, max_scans=4))
    assert m is not None, why
    n_beams = sum(s.size for s in m.support)
    other = sum(int(k) % 3 for k in m.scans)
    assert m.scans.size == 4 and m.entity_id == 1 and other != 4     # not the share over all 12 scans
    assert m.entity_purity == pytest.approx((n_beams - other) / n_beams)


# --- see_through_share: a moving object is seen through, a still one is not ------------------------

def _box_scans(box_centres, laser_poses, half=0.2, fan=(-math.pi / 2, math.pi / 180, 181)):
    """Scans (``fan`` = angle_min, increment, beams: 181 over 180°; 8 m) of a 0.4 m box at each of
    ``box_centres`` in a 10 m room, from the laser at each of ``laser_poses``: ranges, the box's support
    and the fan."""
    from simulator.geometry import Part, Shapes
    from simulator.raycast import cast
    room = Part.poly([[-5, -5], [5, -5], [5, 5], [-5, 5]])
    a0, da, nb = fan
    ranges, support = [], []
    for (cx, cy), (x, y, th) in zip(box_centres, laser_poses):
        box = Part.poly([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half],
                         [cx - half, cy + half]])
        shapes = Shapes.concat([Shapes.from_parts([room], (0, 0, 0), 0), Shapes.from_parts([box], (0, 0, 0), 1)])
        d, ids = cast((x, y), th + a0 + da * np.arange(nb), shapes, 8.0)
        ranges.append(np.where(np.isfinite(d), d, np.inf))
        support.append(np.flatnonzero(ids == 1))
    n = len(laser_poses)
    return ranges, support, np.asarray(laser_poses, dtype=float), np.full(n, a0), np.full(n, da)


def test_see_through_share_of_a_still_box_is_zero_from_one_place_and_from_around_it():
    from stages.structural import see_through_share
    fixed = [(0.0, 0.0, 0.0)] * 12
    share, trials = see_through_share(*_box_scans([(2.0, 0.5)] * 12, fixed))
    assert share == 0.0 and trials > 500
    # a laser walking a half circle around it, facing it, pose exact
    around = [(2.0 - 1.5 * math.cos(a), 0.5 - 1.5 * math.sin(a), a) for a in np.linspace(-1.5, 1.5, 12)]
    share, trials = see_through_share(*_box_scans([(2.0, 0.5)] * 12, around))
    assert share < 0.05 and trials > 300


def test_see_through_share_of_a_box_that_moves_sideways_or_along_the_line_of_sight():
    from stages.structural import see_through_share
    fixed = [(0.0, 0.0, 0.0)] * 12
    # sideways 0.1 m a scan: the space it left is seen through
    share, _ = see_through_share(*_box_scans([(2.0, -0.6 + 0.1 * k) for k in range(12)], fixed))
    assert share > 0.5
    # straight away from the laser, 0.1 m a scan: its old place is seen through (the beams reach it,
    # farther); straight at the laser it comes in front of its old place, which is never seen through,
    # but from the same place it is met nearer along the same beams
    away = _box_scans([(1.5 + 0.1 * k, 0.0) for k in range(12)], fixed)
    toward = _box_scans([(2.6 - 0.1 * k, 0.0) for k in range(12)], fixed)
    assert see_through_share(*away, same_view=-1.0)[0] > 0.5
    assert see_through_share(*toward, same_view=-1.0)[0] == 0.0       # only the views from one place tell
    assert see_through_share(*toward)[0] > 0.5 and see_through_share(*away)[0] > 0.5


def test_build_model_refuses_a_moving_group_and_keeps_a_still_one():
    from stages.structural import Observation, ScanData, StructuralParams, build_model
    fixed = [(0.0, 0.0, 0.0)] * 12
    for centres, moving in (([(2.0, 0.5)] * 12, False), ([(2.0, -0.6 + 0.1 * k) for k in range(12)], True)):
        ranges, support, pose, a0, da = _box_scans(centres, fixed)
        idx = np.arange(12)
        obs = Observation([1], idx, support, np.array(centres[6]), idx * 100_000_000)
        data = ScanData(idx, ranges, a0, da, pose, None, None)
        model, why = build_model(obs, data, StructuralParams(min_scans=4))
        if moving:
            assert model is None and why.startswith("moving: later scans see through its earlier endpoints (")
            off, why_off = build_model(obs, data, StructuralParams(min_scans=4, max_see_through=1.0))
            assert not why_off.startswith("moving")
        else:
            assert model is not None, why


@pytest.mark.parametrize("fan", [(-math.pi, math.pi / 180, 360), (0.0, math.pi / 180, 360),
                                 (0.0, -math.pi / 180, 360), (math.pi / 2, -math.pi / 180, 181)])
def test_see_through_share_on_any_fan(fan):
    """A full turn starting anywhere, either way round, and a half turn counted clockwise: a box moving
    sideways on the laser's right is seen through, a still one is not (a 360° fan starting at 0 used to
    try no endpoint at a negative bearing)."""
    from stages.structural import see_through_share
    fixed = [(0.0, 0.0, 0.0)] * 12
    moving, trials = see_through_share(*_box_scans([(1.0 + 0.1 * k, -2.0) for k in range(12)], fixed, fan=fan))
    assert moving > 0.5 and trials > 300
    still, trials = see_through_share(*_box_scans([(2.0, -1.0)] * 12, fixed, fan=fan))
    assert still == 0.0 and trials > 300


def test_see_through_share_of_a_near_still_box_under_pose_error():
    """A still box 0.8 m away, scanned from the origin, the scans' poses off by 8 cm and 1° (noisy
    localisation, each scan's error drawn afresh): its silhouette shifts by about 6° between scans.
    The window's lateral part (see_through_lateral, 0.15 m at the endpoint's range) keeps that from
    reading as seen through;
    a fixed 2° window alone read it so (a still object refused as moving)."""
    from stages.structural import see_through_share
    rng = np.random.default_rng(3)
    ranges, support, _, a0, da = _box_scans([(0.8, 0.3)] * 16, [(0.0, 0.0, 0.0)] * 16)
    noisy = np.c_[rng.normal(0, 0.08, (16, 2)), rng.normal(0, math.radians(1.0), 16)]
    share, trials = see_through_share(ranges, support, noisy, a0, da)
    assert share < 0.15 and trials > 500                    # 0.11; 0.30 (at the refusal) without it
    assert see_through_share(ranges, support, noisy, a0, da, lateral=0.0)[0] > share + 0.1
