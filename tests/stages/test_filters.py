"""Perceptual filters of Fig. 6.1 (stages.filters): formulas on hand-built scans, ⊥, steps, segments."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from stages.errors import InputError, ParameterError
from stages.filters import (Commands, FilterParams, Trials, axis_theta, base_pose, compute_percepts,
                            concat_percepts, extract_percepts, percept_sequence, read_percepts,
                            support_angle, support_distance)

NS = 1_000_000_000


def test_distance_is_min_range_over_support() -> None:
    r = np.array([5.0, 1.2, 0.9, 1.1, 0.3, np.inf])
    assert support_distance(r, np.array([1, 2, 3])) == pytest.approx(0.9)
    assert math.isnan(support_distance(r, np.array([5])))
    assert math.isnan(support_distance(r, np.array([], dtype=int)))


def test_angle_is_mean_beam_index_in_thesis_degrees() -> None:
    # the thesis's laser: 181 beams from −90°, 1° apart: angle = mean beam index
    assert support_angle(np.array([80, 81, 85]), -math.pi / 2, math.radians(1.0)) == pytest.approx(82.0)
    # another laser: 90 + bearing in degrees (beam 0 at −45°, 0.5° apart: beam 90 is straight ahead)
    assert support_angle(np.array([88, 92]), -math.pi / 4, math.radians(0.5)) == pytest.approx(90.0)
    assert math.isnan(support_angle(np.array([]), 0.0, 0.01))


def test_base_pose_removes_the_mount() -> None:
    laser = np.array([[1.1, 0.0, 0.0], [0.0, 1.1, math.pi / 2]])
    b = base_pose(laser, (0.1, 0.0, 0.0))
    assert np.allclose(b, [[1.0, 0.0, 0.0], [0.0, 1.0, math.pi / 2]])
    assert np.allclose(base_pose(laser, None), laser)


def test_base_pose_inverts_a_mount_with_a_side_offset_and_a_turn() -> None:
    # a laser 0.1 m ahead, 0.05 m left, turned 30° on a base at (1, 2, 0.3): laser = base ∘ mount
    mx, my, mt = 0.1, 0.05, math.pi / 6
    bases = np.array([[1.0, 2.0, 0.3], [-0.5, 0.25, 3.0]])
    c, s = np.cos(bases[:, 2]), np.sin(bases[:, 2])
    laser = np.column_stack([bases[:, 0] + c * mx - s * my, bases[:, 1] + s * mx + c * my, bases[:, 2] + mt])
    got = base_pose(laser, (mx, my, mt))
    assert np.allclose(got[:, :2], bases[:, :2])
    assert np.allclose(np.cos(got[:, 2] - bases[:, 2]), 1.0)        # the heading, up to wrapping


def test_base_pose_heading_is_wrapped_into_minus_pi_pi() -> None:
    # a laser turned 30° on a base heading 3.0 rad: the log's laser heading 3.0 + π/6 wraps to −2.76, and
    # the base's robot_theta is 3.0 again (a scalar filter the search puts bounds on), not −3.28
    laser = np.array([[0.0, 0.0, 3.0 + math.pi / 6 - 2 * math.pi]])
    assert base_pose(laser, (0.0, 0.0, math.pi / 6))[0, 2] == pytest.approx(3.0)


def test_commands_at_takes_the_last_command_at_or_before_each_time() -> None:
    cmds = Commands(np.array([10, 20], dtype=np.int64), np.array([0.1, 0.2]), np.array([0.3, -0.4]))
    v, w = cmds.at(np.array([5, 10, 15, 20, 25], dtype=np.int64))
    assert math.isnan(v[0]) and math.isnan(w[0])                    # before the first command
    assert v[1:].tolist() == [0.1, 0.1, 0.2, 0.2] and w[1:].tolist() == [0.3, 0.3, -0.4, -0.4]


def test_axis_theta_doubles_the_principal_axis() -> None:
    x = np.linspace(-1, 1, 5)
    assert axis_theta(x, 0 * x) == pytest.approx(0.0)
    assert abs(axis_theta(0 * x, x)) == pytest.approx(math.pi)
    assert math.isnan(axis_theta(np.array([1.0]), np.array([1.0])))


def _tables(n_scans: int = 41, hz: float = 4.0) -> tuple[pa.Table, pa.Table, pa.Table]:
    """Scans at ``hz``; the object (beams 89–91, range 1 m − 0.01 m per scan) seen in every scan but
    scans 12–19; tracker 7 for scans 0–11, tracker 8 from scan 20 on."""
    t = (np.arange(n_scans) * NS / hz).astype(np.int64)
    ranges = [np.full(181, 8.0, dtype=np.float32) for _ in range(n_scans)]
    rows = []
    for i in range(n_scans):
        if 12 <= i < 20:
            continue
        ranges[i][89:92] = np.float32(1.0 - 0.01 * i)
        rows.append(i)
    scans = pa.table({"time_ns": t, "pose_x": np.zeros(n_scans), "pose_y": np.zeros(n_scans),
                      "pose_theta": np.zeros(n_scans), "angle_min": np.full(n_scans, -math.pi / 2),
                      "angle_increment": np.full(n_scans, math.radians(1.0)),
                      "ranges": pa.array([r.tolist() for r in ranges], type=pa.list_(pa.float32()))})
    k = len(rows)
    snaps = pa.table({"snapshot_id": np.arange(k), "scan_index": np.array(rows), "time_ns": t[rows],
                      "center_x": np.full(k, 1.1), "center_y": np.zeros(k), "radius": np.full(k, 0.15),
                      "beams": pa.array([[89, 90, 91]] * k, type=pa.list_(pa.int32())),
                      "xs": pa.array([[1.0, 1.0, 1.0]] * k), "ys": pa.array([[-0.02, 0.0, 0.02]] * k)})
    tracker = np.where(np.array(rows) < 12, 7, 8)
    tracks = pa.table({"tracker_id": tracker, "snapshot_id": np.arange(k)})
    return scans, snaps, tracks


def test_compute_percepts_steps_segments_and_bottom() -> None:
    scans, snaps, tracks = _tables()
    # two trials: [0 s, 5 s) and [5 s, 10.5 s); commands change every 2 s
    trials = Trials(np.array([1, 2]), np.array([0, 5 * NS]), np.array([5 * NS, 10 * NS + NS // 2]))
    ct = np.arange(0, 11 * NS, NS // 4, dtype=np.int64)
    v = np.where((ct // (2 * NS)) % 2 == 0, 0.2, -0.2)
    cmds = Commands(ct, v, np.zeros(ct.size))
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, (0.1, 0.0, 0.0), FilterParams(step_s=1.0))
    assert tab.num_rows == 11                                      # 0..4 s and 5..10 s, one a second
    assert tab["segment"].to_pylist() == [1] * 5 + [2] * 6
    assert tab["scan_index"].to_pylist() == [0, 4, 8, 12, 16, 20, 24, 28, 32, 36, 40]
    valid = tab["valid"].to_numpy()
    assert valid.tolist() == [True, True, True, False, False, True, True, True, True, True, True]
    d = tab["distance"].to_numpy()
    assert np.allclose(d[valid], 1.0 - 0.01 * tab["scan_index"].to_numpy()[valid], atol=1e-6)
    assert np.all(np.isnan(d[~valid]))
    assert np.allclose(tab["angle"].to_numpy()[valid], 90.0)
    # the command in effect at the step's midpoint (t + 0.5 s)
    assert tab["v"].to_pylist()[:5] == [0.2, 0.2, -0.2, -0.2, 0.2]
    # the robot's base is 0.1 m behind the laser
    loc = np.asarray(tab["robot_location"].to_pylist())
    assert np.allclose(loc, [[-0.1, 0.0]] * 11)
    assert all(np.isnan(h).all() for h in np.asarray(tab["heading"].to_pylist(), dtype=float))
    # the chain follows tracker 7 then tracker 8 (its first snapshot within the gate)
    assert set(tab["tracker_id"].to_numpy()[valid]) == {7, 8}
    seq = percept_sequence(tab)
    assert set(seq.scalars) == {"distance", "angle", "robot_theta", "object_theta"}
    assert len(seq) == 11


def test_steps_take_the_command_at_their_midpoint_and_need_a_scan_soon_after() -> None:
    scans, snaps, tracks = _tables()
    trials = Trials(np.array([1]), np.array([0]), np.array([5 * NS]))
    # the command changes at 2.25 s: the step at 2 s (interval 2-3 s, midpoint 2.5 s) is under the new one
    cmds = Commands(np.array([0, 9 * NS // 4], dtype=np.int64), np.array([0.2, -0.2]), np.zeros(2))
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, None)
    assert tab["v"].to_pylist() == [0.2, 0.2, -0.2, -0.2, -0.2]
    # steps at 0.1 s, 1.1 s, ...: the next scan (4 Hz) comes 0.15 s later, too late for a 0.1 s tolerance
    late = Trials(np.array([1]), np.array([NS // 10]), np.array([5 * NS]))
    assert compute_percepts(scans, snaps, tracks, cmds, late, None, FilterParams(scan_tolerance_s=0.2)).num_rows == 5
    assert compute_percepts(scans, snaps, tracks, cmds, late, None, FilterParams(scan_tolerance_s=0.1)).num_rows == 0


def test_a_support_without_a_finite_range_is_not_perceived() -> None:
    scans, snaps, tracks = _tables()
    ranges = scans["ranges"].to_pylist()
    ranges[4][89:92] = [math.inf] * 3          # scan 4 (the step at 1 s): the object's beams returned nothing
    scans = scans.set_column(scans.schema.get_field_index("ranges"), "ranges",
                             pa.array(ranges, type=pa.list_(pa.float32())))
    trials = Trials(np.array([1]), np.array([0]), np.array([3 * NS]))
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, None)
    assert tab["valid"].to_pylist() == [True, False, True]
    assert np.isnan(tab["distance"].to_numpy()[1]) and np.isnan(tab["angle"].to_numpy()[1])     # ⊥


def test_chain_gate_rejects_a_far_tracker() -> None:
    scans, snaps, tracks = _tables()
    cx = snaps["center_x"].to_numpy().copy()
    cx[snaps["scan_index"].to_numpy() >= 20] = 3.0   # tracker 8 is 1.9 m away: not the object
    snaps = snaps.set_column(snaps.schema.get_field_index("center_x"), "center_x", pa.array(cx))
    trials = Trials(np.array([1]), np.array([0]), np.array([10 * NS + 1]))
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, None)
    assert set(tab["tracker_id"].to_numpy()[tab["valid"].to_numpy()]) == {7}


def test_object_chain_without_a_placement_follows_the_chain_back() -> None:
    """A ROS log's trial (no placement at its start): the seed is the tracker with most snapshots
    anywhere, and the trackers before it that end within the chain gate of its start are the object too."""
    from stages.filters import FilterParams, object_chain

    # tracker 1: scans 0-3 near (1, 0); tracker 2: scans 5-14 from (1.1, 0); tracker 3: scans 16-17 far away
    scan = np.r_[0:4, 5:15, 16:18]
    trk = np.r_[[1] * 4, [2] * 10, [3] * 2]
    xy = np.r_[[[1.0, 0.0]] * 4, [[1.1, 0.0]] * 10, [[4.0, 4.0]] * 2]
    t = scan * NS
    rad = np.full(scan.size, 0.2)
    p = FilterParams()
    late = object_chain(scan, trk, t, xy, rad, 3 * NS, 20 * NS, p)       # placed at 3 s: seed 2, chained on only
    assert set(late) == set(range(5, 15))
    anywhere = object_chain(scan, trk, t, xy, rad, 3 * NS, 20 * NS, p, placed_at_start=False)
    assert set(anywhere) == {3} | set(range(5, 15))                    # tracker 1's snapshot in the trial too
    whole = object_chain(scan, trk, t, xy, rad, 0, 20 * NS, p, placed_at_start=False)
    assert set(whole) == set(range(0, 4)) | set(range(5, 15))           # seed 2, chained back to 1, not 3
    seeded = object_chain(scan, trk, t, xy, rad, 0, 20 * NS, p)          # placed: seed 1, chained on to 2
    assert set(seeded) == set(whole)


def test_no_seed_tracker_means_bottom_throughout() -> None:
    scans, snaps, tracks = _tables()
    trials = Trials(np.array([1]), np.array([3 * NS + NS // 2]), np.array([4 * NS + NS // 2]))  # nothing seen then
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.0]), np.array([0.4]))
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, None)
    assert tab.num_rows == 1 and not tab["valid"].to_numpy().any()


def test_concat_percepts_keeps_segments_distinct() -> None:
    scans, snaps, tracks = _tables()
    trials = Trials(np.array([1, 2]), np.array([0, 5 * NS]), np.array([5 * NS, 10 * NS]))
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    a = compute_percepts(scans, snaps, tracks, cmds, trials, None)
    both = concat_percepts([a, a])
    assert sorted(set(both["segment"].to_pylist())) == [0, 1, 2, 3]


def test_extract_percepts_on_a_short_babbling_log(tmp_path) -> None:
    from simulator.scenario import simulate

    log = tmp_path / "b.mcap"
    simulate("babbling", 3, log, duration=32.0)
    p = extract_percepts(log, work=tmp_path / "w")
    t = read_percepts(p)
    seg = t["segment"].to_numpy()
    assert t.num_rows > 10 and seg.min() >= 1
    dt = np.diff(t["time_ns"].to_numpy())[np.diff(seg) == 0]
    assert np.allclose(dt, NS)                                      # one step a second within a trial
    assert t["valid"].to_numpy().any()
    assert set(t["v"].to_numpy()) <= {-0.2, 0.0, 0.2}
    # the robot's filters are never ⊥, and the file's schema says so (they were marked nullable)
    import pyarrow.parquet as pq

    written = pq.read_schema(p)
    for c in ("robot_theta", "robot_location", "robot_heading"):
        assert not written.field(c).nullable and t[c].null_count == 0, c
    assert written.field("distance").nullable and t["distance"].null_count == (~t["valid"].to_numpy()).sum()


def test_extract_percepts_needs_a_babbling_log(tmp_path) -> None:
    from simulator.scenario import simulate

    log = tmp_path / "t.mcap"
    simulate("tasks", 2, log, duration=2.0)
    with pytest.raises(InputError, match="no trials|not a babbling log"):
        extract_percepts(log, work=tmp_path / "w")


def _bin_scans(obj_pose: tuple[float, float, float], laser_poses: list[tuple[float, float, float]]
               ) -> tuple[pa.Table, pa.Table, pa.Table]:
    """The simulator's laser scanning the recycle-bin at ``obj_pose`` from each laser pose, one scan a
    second; every scan's object beams are one snapshot of tracker 1 (no noise in the poses)."""
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams

    lp = LaserParams()
    laser = Laser(lp)
    shapes = load_catalogue()["recycle-bin"].shapes(obj_pose, 1)
    rng = np.random.default_rng(0)
    n = len(laser_poses)
    ranges, beams, xs, ys = [], [], [], []
    for pose in laser_poses:
        r, lab, _ = laser.scan(pose, shapes, rng)
        b = np.flatnonzero(lab == 1)
        a = pose[2] + lp.angles[b]
        ranges.append(np.asarray(r, np.float32).tolist())
        beams.append(b.tolist())
        xs.append((pose[0] + r[b] * np.cos(a)).tolist())
        ys.append((pose[1] + r[b] * np.sin(a)).tolist())
    t = np.arange(n, dtype=np.int64) * NS
    P = np.asarray(laser_poses, dtype=np.float64)
    scans = pa.table({"time_ns": t, "pose_x": P[:, 0], "pose_y": P[:, 1], "pose_theta": P[:, 2],
                      "angle_min": np.full(n, lp.angle_min), "angle_increment": np.full(n, lp.angle_increment),
                      "ranges": pa.array(ranges, type=pa.list_(pa.float32()))})
    snaps = pa.table({"snapshot_id": np.arange(n), "scan_index": np.arange(n), "time_ns": t,
                      "center_x": [float(np.mean(x)) for x in xs], "center_y": [float(np.mean(y)) for y in ys],
                      "radius": np.full(n, 0.2), "beams": pa.array(beams, type=pa.list_(pa.int32())),
                      "xs": pa.array(xs), "ys": pa.array(ys)})
    tracks = pa.table({"tracker_id": np.ones(n, dtype=np.int64), "snapshot_id": np.arange(n)})
    return scans, snaps, tracks


def test_location_and_heading_by_localising_the_shape_model() -> None:
    from stages.filters import object_shape

    obj = (1.2, 0.3, 0.4)
    # the laser drives past the bin: its visible faces change from step to step
    poses = [(0.0 + 0.2 * k, -0.1, 0.05 * k) for k in range(7)]
    scans, snaps, tracks = _bin_scans(obj, poses)
    trials = Trials(np.array([1]), np.array([0]), np.array([7 * NS]))
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    shape = object_shape("recycle-bin")
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, None, FilterParams(), shape)
    loc = np.asarray(tab["location"].to_pylist(), dtype=float)
    head = np.asarray(tab["heading"].to_pylist(), dtype=float)
    ok = np.all(np.isfinite(loc), axis=1)
    assert ok.sum() >= 5
    # the bin stands still: its localised centre stays on the truth (the model's hull centroid is
    # within 2 cm of the bin's centre), and its heading agrees modulo the bin's half-turn symmetry (a
    # rounded rectangle), from the first step on: the first scans see one face and its corners, whose
    # silhouette (BV) leaves the heading free over a quarter radian; the ranges fix it
    assert np.max(np.hypot(loc[ok, 0] - obj[0], loc[ok, 1] - obj[1])) < 0.03
    th = np.arctan2(head[ok, 1], head[ok, 0])
    off = (th - obj[2] + math.pi / 2) % math.pi - math.pi / 2
    assert np.max(np.abs(off)) < math.radians(4.0)
    # the snapshot's centre (the visible faces' centroid) is biased towards the laser and moves with it
    tab_c = compute_percepts(scans, snaps, tracks, cmds, trials, None, FilterParams(location_from="snapshot_centre"),
                             shape)
    centre = np.asarray(tab_c["location"].to_pylist(), dtype=float)
    assert np.all(np.isnan(np.asarray(tab_c["heading"].to_pylist(), dtype=float)))
    assert np.min(np.hypot(centre[:, 0] - obj[0], centre[:, 1] - obj[1])) > 0.05


def test_trials_localised_in_processes_give_the_same_table() -> None:
    """Each trial's localisation starts afresh, so its scans may be localised in another process:
    two trials in two processes give the table one process gives, value for value."""
    from stages.filters import object_shape

    poses = [(0.0 + 0.2 * k, -0.1, 0.05 * k) for k in range(8)]
    scans, snaps, tracks = _bin_scans((1.2, 0.3, 0.4), poses)
    trials = Trials(np.array([1, 2]), np.array([0, 4 * NS]), np.array([4 * NS, 8 * NS]))
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    shape = object_shape("recycle-bin")
    one = compute_percepts(scans, snaps, tracks, cmds, trials, None, FilterParams(), shape)
    two = compute_percepts(scans, snaps, tracks, cmds, trials, None, FilterParams(), shape, workers=2)
    assert sorted(set(one["segment"].to_pylist())) == [1, 2]
    loc = np.asarray(one["location"].to_pylist(), dtype=float)
    assert np.isfinite(loc[np.asarray(one["segment"].to_pylist()) == 2]).all()   # the second trial localised
    assert repr(one.to_pydict()) == repr(two.to_pydict())                          # NaN for NaN


def test_location_from_must_be_known() -> None:
    with pytest.raises(ParameterError, match="location_from"):
        FilterParams(location_from="guess")


def test_babbling_trials_set_the_bin_down_free_and_touching() -> None:
    """The babbling scenario's placements: odd trials leave 0.3–2 m of free space between the bin and
    the robot's outline, even trials 0.5–5 cm (touching the bumper, within ±0.5 rad of the heading)."""
    from simulator.scenario import Simulation, load_scenario

    sc = load_scenario("babbling", seed=2, duration=50.0)
    sim = Simulation(sc)
    o = sim.by_label["recycle-bin"]
    got: dict[int, tuple[float, float]] = {}

    def on_tick(tk) -> None:
        for ev in tk.events:
            if ev.get("event") == "place" and "trial" in ev:
                pose = tuple(ev["pose"])
                rx, ry, rth = sim.phys.robot_pose()
                bearing = (math.atan2(pose[1] - ry, pose[0] - rx) - rth + math.pi) % (2 * math.pi) - math.pi
                got[int(ev["trial"])] = (sim._robot_gap(o, pose), bearing)

    sim.run(on_tick)
    assert {1, 2} <= set(got)
    assert 0.3 - 0.003 <= got[1][0] <= 2.0 + 0.003 and abs(got[1][1]) <= 0.8 + 1e-9
    assert 0.005 - 0.003 <= got[2][0] <= 0.05 + 0.003 and abs(got[2][1]) <= 0.5 + 1e-9


def test_axis_theta_is_twice_the_principal_axis_direction_wrapped() -> None:
    # points along a 30° axis away from the origin: 2φ = 60°, whatever the points' offset
    t = np.linspace(-1, 1, 5)
    phi = math.pi / 6
    assert axis_theta(3.0 + t * math.cos(phi), -1.0 + t * math.sin(phi)) == pytest.approx(math.pi / 3)
    # a vertical axis: 2φ = π, wrapped into [−π, π) as −π
    assert axis_theta(0 * t, t) == pytest.approx(-math.pi)


def _chain(trackers: list[tuple], start_s: int, end_s: int, placed: bool = True) -> dict[int, int]:
    """:func:`object_chain` of hand-built trackers, one scan a second: each ``(tracker id, scans, centre)``
    or ``(tracker id, scans, centre, radius)`` (radius 0.2 m by default); returns {scan: tracker id}."""
    from stages.filters import object_chain

    rows = [(k, s, c, rest[0] if rest else 0.2) for k, scans, c, *rest in trackers for s in scans]
    trk = np.array([r[0] for r in rows])
    scan = np.array([r[1] for r in rows])
    xy = np.array([r[2] for r in rows], dtype=float)
    rad = np.array([r[3] for r in rows], dtype=float)
    got = object_chain(scan, trk, scan * NS, xy, rad, start_s * NS, end_s * NS, FilterParams(),
                       placed_at_start=placed)
    return {s: int(trk[r]) for s, r in got.items()}


def test_the_seed_is_the_tracker_with_most_small_snapshots_in_the_trial() -> None:
    # untracked snapshots (tracker −1) are no tracker, however many
    assert _chain([(-1, range(10), (1.0, 0.0)), (5, range(3), (1.0, 0.0))], 0, 20) == {0: 5, 1: 5, 2: 5}
    # snapshots larger than max_radius are not the object
    assert _chain([(9, range(10), (1.0, 0.0), 1.0), (5, range(3), (1.0, 0.0))], 0, 20) == {0: 5, 1: 5, 2: 5}
    # two trackers seen in the same scans: the one with more snapshots, each scan its own
    assert _chain([(3, range(5), (1.3, 0.0)), (5, range(10), (1.0, 0.0))], 0, 20) == {s: 5 for s in range(10)}
    # a snapshot at the trial's end belongs to the next trial
    assert _chain([(1, range(5), (1.0, 0.0)), (2, [5], (1.0, 0.0))], 0, 5) == {s: 1 for s in range(5)}


def test_the_chain_goes_on_with_the_earliest_tracker_starting_after_it_within_the_gate() -> None:
    near = [(1, range(5), (1.0, 0.0)), (2, range(6, 9), (1.1, 0.0)), (3, range(10, 15), (1.1, 0.0))]
    assert _chain(near, 0, 20) == {**{s: 1 for s in range(5)}, 6: 2, 7: 2, 8: 2, **{s: 3 for s in range(10, 15)}}
    # two successors starting in the same scan: the one with more snapshots
    tie = [(1, range(5), (1.0, 0.0)), (2, range(6, 8), (1.1, 0.0)), (3, range(6, 11), (1.0, 0.1))]
    assert _chain(tie, 0, 20) == {**{s: 1 for s in range(5)}, **{s: 3 for s in range(6, 11)}}
    # a tracker starting in the chain's last scan does not start after it
    assert _chain([(1, range(5), (1.0, 0.0)), (2, range(4, 9), (1.0, 0.0))], 0, 20) == {s: 1 for s in range(5)}


def test_without_a_placement_the_chain_goes_back_to_the_latest_tracker_ending_before_it() -> None:
    back = [(1, range(3), (1.0, 0.0)), (2, range(4, 7), (1.05, 0.0)), (3, range(8, 21), (1.1, 0.0))]
    assert _chain(back, 0, 30, placed=False) == {**{s: 1 for s in range(3)}, **{s: 2 for s in range(4, 7)},
                                                 **{s: 3 for s in range(8, 21)}}
    # not one beyond the gate, nor one ending in the seed's first scan
    assert _chain([(1, range(4), (4.0, 4.0)), (2, range(5, 15), (1.0, 0.0))], 0, 30, placed=False) == \
        {s: 2 for s in range(5, 15)}
    assert _chain([(1, range(6), (1.0, 0.0)), (2, range(5, 15), (1.0, 0.0))], 0, 30, placed=False) == \
        {s: 2 for s in range(5, 15)}


def test_a_step_keeps_a_scan_exactly_the_tolerance_after_it() -> None:
    scans, snaps, tracks = _tables()
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    late = Trials(np.array([1]), np.array([NS // 10]), np.array([5 * NS]))     # the next scan 0.15 s after
    assert compute_percepts(scans, snaps, tracks, cmds, late, None, FilterParams(scan_tolerance_s=0.15)).num_rows == 5


def test_steps_without_a_command_in_effect_are_dropped() -> None:
    scans, snaps, tracks = _tables()
    trials = Trials(np.array([1]), np.array([0]), np.array([5 * NS]))
    # the first command at 1.6 s; from 3 s the turn rate is unknown (a /cmd without it)
    cmds = Commands(np.array([16 * NS // 10, 3 * NS], dtype=np.int64), np.array([0.2, 0.2]), np.array([0.0, np.nan]))
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, None)
    assert tab["time_ns"].to_pylist() == [2 * NS]                  # its midpoint, 2.5 s, under the first command
    assert tab["v"].to_pylist() == [0.2] and tab["omega"].to_pylist() == [0.0]


def test_a_trial_without_a_placement_finds_its_object_anywhere_in_it() -> None:
    """A ROS log's trial (``placed_at_start`` False): the object's tracker may first show up after the
    start window; with a placement, no tracker there is the object."""
    scans, snaps, tracks = _tables()
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    start, end = np.array([29 * NS // 10]), np.array([10 * NS + NS // 2])    # tracker 8 from 5 s on only
    ros = compute_percepts(scans, snaps, tracks, cmds, Trials(np.array([1]), start, end, placed_at_start=False), None)
    assert ros["valid"].to_pylist() == [False, False] + [True] * 6
    assert set(ros["tracker_id"].to_numpy()[2:]) == {8}
    placed = compute_percepts(scans, snaps, tracks, cmds, Trials(np.array([1]), start, end), None)
    assert placed.num_rows == 8 and not placed["valid"].to_numpy().any()


def test_angle_uses_each_scans_own_beam_angles() -> None:
    scans, snaps, tracks = _tables()
    amin = scans["angle_min"].to_numpy().copy()
    amin[4] += math.radians(2.0)                    # scan 4 (the step at 1 s) starts 2° further left
    scans = scans.set_column(scans.schema.get_field_index("angle_min"), "angle_min", pa.array(amin))
    trials = Trials(np.array([1]), np.array([0]), np.array([3 * NS]))
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    assert compute_percepts(scans, snaps, tracks, cmds, trials, None)["angle"].to_pylist() == \
        pytest.approx([90.0, 92.0, 90.0])


def test_location_object_theta_and_the_robot_filters_of_each_step() -> None:
    """location(τ) is the step's snapshot's centre (no shape model), object_theta its points' doubled
    axis, and the robot's filters the base pose: the laser pose (heading 0.2 rad) with the mount (0.1 m
    ahead, turned 0.3 rad) removed."""
    scans, snaps, tracks = _tables()
    si = snaps["scan_index"].to_numpy()
    snaps = snaps.set_column(snaps.schema.get_field_index("center_x"), "center_x", pa.array(1.0 + 0.01 * si))
    scans = scans.set_column(scans.schema.get_field_index("pose_theta"), "pose_theta", pa.array(np.full(41, 0.2)))
    trials = Trials(np.array([1]), np.array([0]), np.array([10 * NS + NS // 2]))
    cmds = Commands(np.array([0], dtype=np.int64), np.array([0.2]), np.array([0.0]))
    tab = compute_percepts(scans, snaps, tracks, cmds, trials, (0.1, 0.0, 0.3))
    valid = tab["valid"].to_numpy()
    assert valid.tolist() == [True, True, True, False, False] + [True] * 6
    step_scan = tab["scan_index"].to_numpy()
    loc = np.asarray(tab["location"].to_pylist(), dtype=float)
    assert np.allclose(loc[valid], np.column_stack([1.0 + 0.01 * step_scan[valid], np.zeros(valid.sum())]))
    assert np.isnan(loc[~valid]).all()
    oth = tab["object_theta"].to_numpy()
    assert np.allclose(oth[valid], -math.pi) and np.isnan(oth[~valid]).all()   # the points lie along map y
    assert np.allclose(tab["robot_theta"].to_numpy(), -0.1)
    assert np.allclose(np.asarray(tab["robot_heading"].to_pylist()), [[math.cos(-0.1), math.sin(-0.1)]] * 11)
    assert np.allclose(np.asarray(tab["robot_location"].to_pylist()),
                       [[-0.1 * math.cos(-0.1), -0.1 * math.sin(-0.1)]] * 11)


def test_sim_log_inputs_read_the_trials_the_commands_in_effect_and_the_mount(tmp_path) -> None:
    """From a hand-written log: a trial runs from its ``place`` event to the next ``remove`` (the last to
    just after the last command), the commands are those in effect (``active_v``, ``active_w``, not the
    issued ones) and the mount is base_link → laser of /tf."""
    from simulator.record import LogWriter
    from stages.filters import sim_log_inputs

    log = tmp_path / "hand.mcap"
    with LogWriter(log, laser_meta={}, metadata={}) as w:
        w.tf(0, (0.5, 0.5, 1.0), (0.1, 0.02, 0.05))
        for k in range(9):
            w.command(k * NS, 0.3, 0.5, 0.1, -0.2)
        w.event(1 * NS, {"event": "place", "trial": 1, "label": "recycle-bin", "pose": [1.0, 0.0, 0.0]})
        w.event(4 * NS, {"event": "remove", "label": "recycle-bin"})
        w.event(5 * NS, {"event": "place", "trial": 2, "label": "recycle-bin", "pose": [1.0, 0.0, 0.0]})
    trials, cmds, mount = sim_log_inputs(log)
    assert trials.number.tolist() == [1, 2]
    assert trials.start_ns.tolist() == [1 * NS, 5 * NS] and trials.end_ns.tolist() == [4 * NS, 8 * NS + 1]
    assert cmds.time_ns.tolist() == [k * NS for k in range(9)]
    assert cmds.v.tolist() == [0.1] * 9 and cmds.omega.tolist() == [-0.2] * 9
    assert mount == pytest.approx((0.1, 0.02, 0.05))
