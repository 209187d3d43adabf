"""The scan table: a round trip from the simulator's ticks through MCAP to Parquet, and every bad
input path (missing, not MCAP, cut off, no /scan, no /tf, NaN and negative ranges, time going back)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from simulator.geometry import compose
from simulator.record import LogWriter
from simulator.scenario import Simulation, load_scenario
from stages.artifacts import read_metadata
from stages.errors import InputError, OutputError, ParameterError
from stages.ingest import SCAN_SCHEMA, IngestParams, ingest, read_scans


def _record(path: Path, scenario: str = "discovery", seed: int = 5, duration: float = 6.0,
            mutate=None) -> list:
    """Simulate into ``path`` keeping every tick in memory; ``mutate(tick)`` may edit a tick."""
    sc = load_scenario(scenario, seed=seed, duration=duration)
    sim = Simulation(sc)
    ticks = []
    lp = sc.laser
    with LogWriter(path, laser_meta={"range_min": lp.range_min, "range_max": lp.range_max},
                   metadata={"scenario": sc.name, "seed": str(seed)}) as log:
        def on_tick(tk):
            if mutate is not None:
                tk = mutate(tk)
                if tk is None:
                    return
            ticks.append(tk)
            log.tf(tk.t_ns, tk.believed_base, sim.mount)
            log.truth(tk.t_ns, tk.true_base)
            log.scan(tk.t_ns, lp.angle_min, lp.angle_max, tk.ranges, tk.labels)
        sim.run(on_tick)
    return ticks


def test_round_trip(tmp_path: Path):
    log, out = tmp_path / "a.mcap", tmp_path / "scans.parquet"
    ticks = _record(log)
    rep = ingest(log, out, IngestParams(batch_scans=16))  # several row groups
    t = read_scans(out)
    assert rep.scans == len(ticks) == t.num_rows
    assert t.schema.equals(SCAN_SCHEMA, check_metadata=False)
    assert pq.ParquetFile(out).num_row_groups > 1
    mount = (0.10, 0.0, 0.0)
    for i in (0, len(ticks) // 2, len(ticks) - 1):
        tk, row = ticks[i], t.slice(i, 1).to_pylist()[0]
        assert row["time_ns"] == tk.t_ns
        assert np.array_equal(np.array(row["ranges"], dtype=np.float32), tk.ranges)
        assert np.array_equal(row["beam_labels"], tk.labels)
        assert np.allclose([row["pose_x"], row["pose_y"], row["pose_theta"]],
                           compose(tk.believed_base, mount), atol=1e-9)
        assert np.allclose([row["true_pose_x"], row["true_pose_y"], row["true_pose_theta"]], tk.true_laser, atol=1e-9)
        assert row["angle_min"] == pytest.approx(-np.pi / 2) and row["angle_increment"] == pytest.approx(np.pi / 180)
        assert row["range_max"] == 8.0
    # every scan keeps its labels and true pose, the last of each batch too (its labels follow it in the log)
    assert t["beam_labels"].null_count == 0
    assert all(np.array_equal(lab, tk.labels) for lab, tk in zip(t["beam_labels"].to_pylist(), ticks))
    assert np.allclose(np.column_stack([t[c].to_numpy() for c in ("true_pose_x", "true_pose_y", "true_pose_theta")]),
                       [tk.true_laser for tk in ticks], atol=1e-9)
    md = read_metadata(out)
    assert md["artifact"] == "scans" and md["params"]["scan_topic"] == "/scan"
    assert md["source"]["scenario"] == "discovery" and md["source"]["size"] == log.stat().st_size
    assert md["report"]["scans"] == len(ticks)


def test_a_simulated_log_takes_its_pose_from_tf_only(tmp_path: Path, discovery_log: Path):
    for spec in ("", "tf", "tf:map"):
        rep = ingest(discovery_log, tmp_path / f"ok{len(spec)}.parquet", IngestParams(pose=spec))
        assert rep.pose_source == "tf:map" and rep.scans == 30 * 12
    for spec in ("odom", "/odom", "static:0,0,0", "tf:odom"):   # were ignored: the table said tf:map
        with pytest.raises(ParameterError, match=r"simulated MCAP log gives the laser's pose from its /tf tree"):
            ingest(discovery_log, tmp_path / "no.parquet", IngestParams(pose=spec))
        assert not (tmp_path / "no.parquet").exists()


def test_simulated_log_ingests(discovery_scans: Path):
    t = read_scans(discovery_scans)
    assert t.num_rows == 30 * 12
    err = np.hypot(t["pose_x"].to_numpy() - t["true_pose_x"].to_numpy(),
                   t["pose_y"].to_numpy() - t["true_pose_y"].to_numpy())
    assert 0.005 < np.median(err) < 0.12  # the SLAM-like translation error is there, a few cm


def test_missing_and_not_mcap(tmp_path: Path):
    with pytest.raises(InputError, match="no such file"):
        ingest(tmp_path / "nope.mcap", tmp_path / "o.parquet")
    bad = tmp_path / "bad.mcap"
    bad.write_text("this is not a log\n")
    with pytest.raises(InputError, match="not an MCAP file"):
        ingest(bad, tmp_path / "o.parquet")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty file"):
        ingest(empty, tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()


def test_truncated_log_recovers_complete_messages(tmp_path: Path):
    log = tmp_path / "a.mcap"
    ticks = _record(log, duration=20.0)
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    rep = ingest(cut, tmp_path / "o.parquet")
    assert rep.truncated and 0 < rep.scans < len(ticks)
    assert any("cut off" in w and "recovered" in w for w in rep.warnings(str(cut)))
    t = read_scans(tmp_path / "o.parquet")
    assert t["time_ns"].to_pylist() == [tk.t_ns for tk in ticks[: t.num_rows]]


def test_no_scan_or_no_tf_names_the_topics(tmp_path: Path):
    import foxglove
    from foxglove.channels import FrameTransformsChannel, LaserScanChannel
    from foxglove.messages import FrameTransform, FrameTransforms, LaserScan

    only_tf = tmp_path / "tf.mcap"
    ctx = foxglove.Context()
    with foxglove.open_mcap(str(only_tf), context=ctx):
        FrameTransformsChannel("/tf", context=ctx).log(FrameTransforms(transforms=[FrameTransform(
            parent_frame_id="map", child_frame_id="base_link")]), log_time=1)
    with pytest.raises(InputError, match=r"no /scan topic; topics there: /tf \(foxglove.FrameTransforms\)"):
        ingest(only_tf, tmp_path / "o.parquet")
    only_scan = tmp_path / "scan.mcap"
    ctx = foxglove.Context()
    with foxglove.open_mcap(str(only_scan), context=ctx):
        LaserScanChannel("/scan", context=ctx).log(LaserScan(start_angle=-1, end_angle=1, ranges=[1.0, 2.0]),
                                                   log_time=1)
    with pytest.raises(InputError, match=r"no /tf topic .*topics there: /scan \(foxglove.LaserScan\)"):
        ingest(only_scan, tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()


def test_bad_readings_are_no_return_or_no_reading(tmp_path: Path):
    """NaN, negative, −inf and below range_min (0.02 m in our logs; a Hokuyo's error codes) are bad
    readings: no return (+inf, they clear their beam) by default, no reading (NaN) with
    bad_reading = "no_reading"; either way counted and warned of. Beyond range_max is no return."""
    import warnings

    from stages.ingest import IngestParams

    def mutate(tk):
        tk.ranges = tk.ranges.copy()
        tk.ranges[:7] = [np.nan, -1.0, -0.5, -np.inf, 0.0, 0.006, 0.019]
        tk.ranges[7] = 50.0                      # beyond range_max
        return tk

    log = tmp_path / "a.mcap"
    ticks = _record(log, duration=2.0, mutate=mutate)
    n = len(ticks)
    rep = ingest(log, tmp_path / "o.parquet")
    assert (rep.invalid_ranges, rep.below_range_min) == (4 * n, 3 * n)
    beams = len(read_scans(tmp_path / "o.parquet")["ranges"][0])
    assert rep.readings == n * beams
    said = [w for w in rep.warnings("x") if "bad readings" in w]
    assert said == [f"x: {7 * n:,} bad readings ({100 * 7 / beams:.1f} % of {n * beams:,}; {3 * n:,} below range_min; "
                    f"{4 * n:,} NaN or negative): read as no return, each clearing its beam (with --bad-reading "
                    "no_reading, for opal run [ingest] bad_reading, none does)"], said
    r = read_scans(tmp_path / "o.parquet")["ranges"].to_pylist()
    assert all(np.isposinf(row[:8]).all() for row in r)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = ingest(log, tmp_path / "n.parquet", IngestParams(bad_reading="no_reading"))
    assert rep.warnings("x")[0].endswith("): read as no reading (NaN), none clears its beam")
    rn = read_scans(tmp_path / "n.parquet")["ranges"].to_pylist()
    assert all(np.isnan(row[:7]).all() and np.isposinf(row[7]) for row in rn)
    assert [row[8:] for row in rn] == [row[8:] for row in r]     # the good readings as they were
    with pytest.raises(ParameterError, match=r"bad_reading = 'drop'; valid: no_return, no_reading"):
        IngestParams(bad_reading="drop")


def test_time_going_backwards_is_dropped_and_counted(tmp_path: Path):
    def mutate(tk):
        if tk.scan_index == 10:
            tk.t_ns = 1  # earlier than the scan before it
        return tk

    log = tmp_path / "a.mcap"
    ticks = _record(log, duration=2.0, mutate=mutate)
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.dropped_time_backwards == 1 and rep.scans == len(ticks) - 1
    t = read_scans(tmp_path / "o.parquet")["time_ns"].to_numpy()
    assert np.all(np.diff(t) > 0)


def test_refuses_to_overwrite(tmp_path: Path, discovery_log: Path):
    out = tmp_path / "o.parquet"
    out.write_bytes(b"earlier")
    with pytest.raises(OutputError, match="already exists"):
        ingest(discovery_log, out)
    assert out.read_bytes() == b"earlier"


def test_wrong_table_is_named(tmp_path: Path):
    import pyarrow as pa

    p = tmp_path / "other.parquet"
    pq.write_table(pa.table({"a": [1]}), p)
    with pytest.raises(InputError, match="missing column"):
        read_scans(p)


def test_removals_reach_the_ground_truth(tmp_path: Path):
    """LogWriter.entities → read_ground_truth: two objects placed at 1 s, both removed at 2 s in a
    message with no entity (a removal alone is still sent), one placed again at 3 s."""
    from simulator.record import EntityState
    from stages.evaluate import read_ground_truth

    log = tmp_path / "gt.mcap"
    sq = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    a, b = (EntityState(k, "object", f"box-{k}", (float(k), 2.0 * k, 0.0), outline=sq) for k in (1, 2))
    with LogWriter(log, laser_meta={"range_min": 0.0, "range_max": 8.0}, metadata={"seed": "3"}) as w:
        w.entities(1_000_000_000, [a, b], [])
        w.entities(2_000_000_000, [], [1, 2])
        w.entities(3_000_000_000, [b], [])
    gt = read_ground_truth(log)
    t = np.array([1_500_000_000, 2_500_000_000, 3_500_000_000], np.int64)
    p1, p2 = gt.positions(t, 1), gt.positions(t, 2)
    assert np.allclose(p1[0], [1.0, 2.0]) and np.all(np.isnan(p1[1:]))
    assert np.allclose(p2[0], [2.0, 4.0]) and np.all(np.isnan(p2[1])) and np.allclose(p2[2], [2.0, 4.0])


def _hand_log(path: Path, tfs: list, scans: list[int], mount=(0.0, 0.0, 0.0)) -> None:
    """A log of ``tfs`` [(t_ns, base pose)] and two-beam scans at ``scans`` (t_ns), in time order.
    Poses are interpolated only across gaps of at most twice pose_tolerance (0.4 s)."""
    with LogWriter(path, laser_meta={"range_min": 0.0, "range_max": 8.0}, metadata={}) as log:
        events = [(t, 0, base) for t, base in tfs] + [(t, 1, None) for t in scans]
        for t, kind, base in sorted(events, key=lambda e: (e[0], e[1])):
            if kind == 0:
                log.tf(t, base, mount)
            else:
                log.scan(t, -0.5, 0.5, np.array([1.0, 2.0]), np.array([0, 0], np.int32))


S = 1_000_000_000


def test_laser_pose_turns_the_mount_offset_with_the_heading(tmp_path: Path):
    # Base at (1, 2) facing +y; laser mounted 0.1 m ahead and 0.2 m to the left: (1 - 0.2, 2 + 0.1).
    log = tmp_path / "a.mcap"
    _hand_log(log, [(9 * S // 10, (1.0, 2.0, np.pi / 2)), (11 * S // 10, (1.0, 2.0, np.pi / 2))], [S],
              mount=(0.1, 0.2, 0.0))
    ingest(log, tmp_path / "o.parquet")
    row = read_scans(tmp_path / "o.parquet").to_pylist()[0]
    assert (row["pose_x"], row["pose_y"], row["pose_theta"]) == pytest.approx((0.8, 2.1, np.pi / 2), abs=1e-12)


def test_heading_interpolates_the_short_way_across_pi(tmp_path: Path):
    # From π - 0.1 to -π + 0.1 is a 0.2 rad turn through π: halfway the heading is ±π, not 0.
    log = tmp_path / "a.mcap"
    _hand_log(log, [(9 * S // 10, (0.0, 0.0, np.pi - 0.1)), (11 * S // 10, (2.0, 0.0, -np.pi + 0.1))], [S])
    ingest(log, tmp_path / "o.parquet")
    row = read_scans(tmp_path / "o.parquet").to_pylist()[0]
    assert row["pose_x"] == pytest.approx(1.0) and abs(row["pose_theta"]) == pytest.approx(np.pi, abs=1e-9)


def test_scans_at_equal_times_are_kept(tmp_path: Path):
    # Equal stamps are not time going backwards: both scans at 2 s stay, none is counted as dropped.
    log = tmp_path / "a.mcap"
    _hand_log(log, [(k * S // 5, (k / 5, 0.0, 0.0)) for k in range(16)], [S, 2 * S, 2 * S])
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.scans == 3 and rep.dropped_time_backwards == 0
    assert read_scans(tmp_path / "o.parquet")["time_ns"].to_pylist() == [S, 2 * S, 2 * S]


def test_a_nan_pose_drops_its_scan(tmp_path: Path):
    # The tf sample at 2 s is NaN: the scan at 1 s takes the exact sample there; the scan at 2 s has
    # only the corrupt one (the sample before is 1 s away) and is dropped and counted.
    log = tmp_path / "a.mcap"
    _hand_log(log, [(S, (1.0, 0.0, 0.0)), (2 * S, (np.nan, 0.0, 0.0))], [S, 2 * S])
    rep = ingest(log, tmp_path / "o.parquet")
    assert rep.scans == 1 and rep.dropped_no_pose == 1
    row = read_scans(tmp_path / "o.parquet").to_pylist()[0]
    assert row["time_ns"] == S and row["pose_x"] == 1.0


def test_pose_track_add_and_extend_agree_on_repeated_times():
    # The tf readers add() samples one by one, the simulator's reader extend()s: a repeated time is
    # kept by both (and an earlier one dropped), so past the end the later of the two serves.
    from stages.ingest import PoseTrack

    samples = [(0, (0.0, 0.0, 0.0)), (10, (1.0, 0.0, 0.0)), (10, (2.0, 0.0, 0.0)), (5, (9.0, 9.0, 0.0))]
    a, b = PoseTrack(), PoseTrack()
    for t, p in samples:
        a.add(t, p)
    b.extend(np.array([t for t, _ in samples]), np.array([p for _, p in samples]))
    assert a.t == b.t == [0, 10, 10]
    q = np.array([5, 10, 15])
    pa_, oka = a.interpolate(q, 100)
    pb_, okb = b.interpolate(q, 100)
    assert np.array_equal(pa_, pb_) and oka.all() and okb.all()
    assert pa_[2, 0] == 2.0


def test_mcap_reader_reads_lz4_chunks_and_names_an_empty_file(tmp_path: Path):
    # The simulator writes zstd; other writers use lz4 (the mcap library's default).
    from mcap.writer import CompressionType, Writer

    from stages.mcap_io import McapReader

    path = tmp_path / "lz4.mcap"
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.LZ4)
        w.start()
        cid = w.register_channel("/x", "json", w.register_schema("s", "jsonschema", b"{}"))
        for k in range(3):
            w.add_message(cid, log_time=k, data=b'{"k": %d}' % k, publish_time=k)
        w.finish()
    got = [(ch.topic, t, bytes(d)) for ch, t, d in McapReader(path).messages()]
    assert got == [("/x", k, b'{"k": %d}' % k) for k in range(3)]
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty file \(0 bytes\), not an MCAP log"):
        McapReader(empty)


def test_at_a_stamp_held_twice_the_later_sample_serves():
    # samples at 0, 10 and again at 10 (a re-sent, corrected transform): at 10 and after it the later,
    # x = 2; approaching 10 from before, the pose runs to the first, x = 1 (at 5: 0.5)
    from stages.ingest import PoseTrack

    tr = PoseTrack()
    tr.extend(np.array([0, 10, 10]), np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    p, ok = tr.interpolate(np.array([5, 10, 11]), 100)
    assert ok.all() and p[:, 0].tolist() == [0.5, 2.0, 2.0]


def test_a_range_at_exactly_range_min_or_range_max_is_a_return(tmp_path: Path):
    """The laser reads a too-close hit as range_min (0.02 m), stored as float32: 0.0199999996 < 0.02 in
    float64, so it became no return (+inf) with its beam still labelled by the entity (37 beams of a
    pedestrian at the robot in discovery seed 1). The limits are compared at the ranges' precision."""
    log = tmp_path / "limits.mcap"
    with LogWriter(log, laser_meta={"range_min": 0.02, "range_max": 8.0}, metadata={}) as w:
        for k in range(3):
            t = (k + 1) * 100_000_000
            w.tf(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            w.scan(t, -0.5, 0.5, np.array([0.02, 8.0, 0.019, 8.01, 3.0], np.float32),
                   np.array([6, 0, 6, 0, 0], np.int32))
        w.tf(400_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    ingest(log, tmp_path / "s.parquet")
    r = np.asarray(read_scans(tmp_path / "s.parquet")["ranges"][0].as_py())
    assert r[[0, 1, 4]] == pytest.approx([0.02, 8.0, 3.0]) and np.isinf(r[[2, 3]]).all()
