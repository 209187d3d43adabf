"""Tracking (thesis §4.2.2): unique clear successors, missed frames, min_points, merge/split
relations (§4.3.1), the vectorised d_S, and the artifact shell's error paths."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stages.artifacts import read_metadata
from stages.errors import InputError, OutputError, ParameterError
from stages.track import (RELATIONS_SCHEMA, TRACKS_SCHEMA, Snapshots, clear_successors, consecutive_pairs,
                          dissimilarity, read_relations, read_tracks, track, track_snapshots)

from stages.discovery_params import DiscoveryParams


def params(**kw) -> DiscoveryParams:
    """The thesis's tracking parameters (δ_T = 1 m, δ_R = 0.01 m, two missing frames) and ours
    (min_points = 3), with overrides."""
    return DiscoveryParams(**kw)


def build(frames: list[list[tuple[float, float, float, int]]], period_ns: int = 83_333_333) -> Snapshots:
    """Snapshots from frames: frame s holds (x m, y m, r m, n_points) tuples; ids in order."""
    rows = [(s, x, y, r, n) for s, fr in enumerate(frames) for (x, y, r, n) in fr]
    if not rows:
        return Snapshots([], [], [], np.zeros((0, 2)), [], [])
    a = np.array(rows, dtype=np.float64)
    return Snapshots(np.arange(len(rows)), a[:, 0], a[:, 0].astype(np.int64) * period_ns, a[:, 1:3], a[:, 3], a[:, 4])


def chains(res) -> dict[int, list[int]]:
    """tracker id -> the scans it holds a snapshot in."""
    out: dict[int, list[int]] = {}
    for tid, s in zip(res.tracker_id.tolist(), res.scan_index.tolist()):
        out.setdefault(tid, []).append(s)
    return out


# ---------------------------------------------------------------------------------------------
# the unique clear successor


def test_clear_successor_hand_built():
    dT, dR = 1.0, 0.01
    mu = lambda *p: np.array(p, dtype=float).reshape(-1, 2)  # noqa: E731
    # one predecessor, one successor 0.1 m away, same radius: clear successor
    D = dissimilarity(mu(0, 0), np.array([0.2]), mu(0.1, 0), np.array([0.2]))
    assert np.allclose(D, 0.1) and clear_successors(D, dT, dR).tolist() == [0]
    # radius change counts: 0.3 + |0.2 - 0.9| = 1.0 is not < δ_T
    D = dissimilarity(mu(0, 0), np.array([0.2]), mu(0.3, 0), np.array([0.9]))
    assert np.allclose(D, 1.0) and clear_successors(D, dT, dR).tolist() == [-1]
    # two successors, the second only 0.005 m worse (< δ_R): not clear
    D = dissimilarity(mu(0, 0), np.array([0.2]), mu((0.1, 0), (0, 0.105)), np.array([0.2, 0.2]))
    assert clear_successors(D, dT, dR).tolist() == [-1]
    # ... 0.02 m worse (> δ_R): clear
    D = dissimilarity(mu(0, 0), np.array([0.2]), mu((0.1, 0), (0, 0.12)), np.array([0.2, 0.2]))
    assert clear_successors(D, dT, dR).tolist() == [0]
    # two predecessors explain the successor equally well (third condition): neither has it
    D = dissimilarity(mu((0, 0), (0.2, 0)), np.array([0.2, 0.2]), mu(0.1, 0), np.array([0.2]))
    assert clear_successors(D, dT, dR).tolist() == [-1, -1]
    # a crossing pair: each has its own clear successor
    D = dissimilarity(mu((0, 0), (2, 0)), np.array([0.2, 0.2]), mu((1.9, 0.1), (0.1, 0.1)), np.array([0.2, 0.2]))
    assert clear_successors(D, dT, dR).tolist() == [1, 0]
    # empty sides
    assert clear_successors(np.zeros((0, 3)), dT, dR).tolist() == []
    assert clear_successors(np.zeros((2, 0)), dT, dR).tolist() == [-1, -1]


def test_dissimilarity_vectorised_matches_loop():
    rng = np.random.default_rng(7)
    mu_a, mu_b = rng.uniform(-3, 3, (9, 2)), rng.uniform(-3, 3, (6, 2))
    r_a, r_b = rng.uniform(0, 0.5, 9), rng.uniform(0, 0.5, 6)
    D = dissimilarity(mu_a, r_a, mu_b, r_b)
    loop = np.array([[np.linalg.norm(mu_a[i] - mu_b[j]) + abs(r_a[i] - r_b[j]) for j in range(6)]
                     for i in range(9)])
    assert D.shape == (9, 6) and np.allclose(D, loop)


def _loop_clear_successor(D, dT, dR):
    out = []
    for i in range(D.shape[0]):
        found = -1
        for j in range(D.shape[1]):
            d = D[i, j]
            if d < dT and all(D[i, k] > d + dR for k in range(D.shape[1]) if k != j) \
                    and all(D[m, j] > d + dR for m in range(D.shape[0]) if m != i):
                found = j
        out.append(found)
    return out


def test_consecutive_pairs_match_per_scan_matrices():
    """The all-scan-pairs vectorised pass agrees with a loop over each scan pair's matrix."""
    rng = np.random.default_rng(3)
    frames = [[(float(x), float(y), float(r), 5) for x, y, r in
               zip(rng.uniform(0, 2, k), rng.uniform(0, 2, k), rng.uniform(0.05, 0.4, k))]
              for k in rng.integers(0, 6, 60)]
    frames[10] = []
    sn = build(frames)
    pre = consecutive_pairs(sn.scan_index, sn.center, sn.radius, 1.0, 0.01)
    for s in range(len(frames) - 1):
        a = np.flatnonzero(sn.scan_index == s)
        b = np.flatnonzero(sn.scan_index == s + 1)
        if len(a) == 0 or len(b) == 0:
            assert np.all(pre["succ"][a] == -1)
            continue
        D = dissimilarity(sn.center[a], sn.radius[a], sn.center[b], sn.radius[b])
        want = [b[j] if j >= 0 else -1 for j in _loop_clear_successor(D, 1.0, 0.01)]
        assert pre["succ"][a].tolist() == want
        assert pre["near_next"][a].tolist() == b[D.argmin(axis=1)].tolist()
        assert pre["near_prev"][b].tolist() == a[D.argmin(axis=0)].tolist()


def test_gap_scan_path_matches_the_vectorised_rules():
    """The small-matrix path used when a tracker is inside its gap gives what the vectorised
    clear_successors and nearest neighbours give on the same predecessors."""
    from stages.track import _slow_scan

    rng = np.random.default_rng(11)
    for _ in range(200):
        n_prev, n_old, C = rng.integers(0, 5), rng.integers(1, 4), rng.integers(1, 6)
        mu = rng.uniform(0, 2, (n_old + n_prev + C, 2))
        r = rng.uniform(0.02, 0.4, len(mu))
        if rng.random() < 0.3:
            mu[-1], r[-1] = mu[-2], r[-2]               # exact ties
        old = list(range(n_old))                        # trackers in a gap (rows from scan s - 2)
        prev = list(range(n_old, n_old + n_prev))       # scan s - 1
        lo, hi = n_old + n_prev, len(mu)
        tracked_prev = prev[: len(prev) // 2]
        live = {k + 1: (row, 0) for k, row in enumerate(old)}
        live.update({100 + k: (row, 1) for k, row in enumerate(tracked_prev)})
        tids = list(live)
        t_pred, t_succ, t_near, near_prev, near_ok = _slow_scan(
            live, tids, 2, 1, n_old, n_old + n_prev, lo, hi, mu[:, 0].tolist(), mu[:, 1].tolist(), r.tolist(),
            1.0, 0.01)
        preds = [live[t][0] for t in tids] + [p for p in prev if p not in tracked_prev]
        D = dissimilarity(mu[preds], r[preds], mu[lo:hi], r[lo:hi])
        want = [lo + j if j >= 0 else -1 for j in clear_successors(D, 1.0, 0.01)[: len(tids)].tolist()]
        assert t_succ == want
        assert [near_prev[lo + j] for j in range(hi - lo)] == [preds[i] for i in D.argmin(axis=0).tolist()]
        s2 = np.sort(D, axis=0)
        ok = (s2[0] < 1.0) & ((s2[1] if len(preds) > 1 else np.inf) > s2[0] + 0.01)
        assert [near_ok[lo + j] for j in range(hi - lo)] == ok.tolist()


# ---------------------------------------------------------------------------------------------
# trackers


def test_tracker_follows_a_walker_and_a_still_object():
    frames = [[(0.1 * s, 0.0, 0.15, 6), (3.0, 3.0, 0.3, 20)] for s in range(20)]
    res = track_snapshots(build(frames), params())
    c = chains(res)
    assert res.n_trackers == 2 and sorted(map(len, c.values())) == [20, 20]
    assert res.relations == [] and res.warnings == []


def test_two_missed_frames_are_tolerated_the_third_ends_it():
    walker = lambda s: [(0.05 * s, 0.0, 0.15, 6)]  # noqa: E731
    # missing at scans 5 and 6: the tracker goes on at 7
    frames = [walker(s) if s not in (5, 6) else [] for s in range(12)]
    c = chains(track_snapshots(build(frames), params()))
    assert list(c.values()) == [[0, 1, 2, 3, 4, 7, 8, 9, 10, 11]]
    # missing at 5, 6 and 7: it ends at 7 and a new tracker starts at 8
    frames = [walker(s) if s not in (5, 6, 7) else [] for s in range(12)]
    c = chains(track_snapshots(build(frames), params()))
    assert list(c.values()) == [[0, 1, 2, 3, 4], [8, 9, 10, 11]]
    # the tolerance is a parameter
    c = chains(track_snapshots(build(frames), params(missing_frames=3)))
    assert len(c) == 1
    # a gap with other snapshots present (a distant object keeps every scan busy)
    frames = [(walker(s) if s not in (5, 6, 7) else []) + [(5.0, 5.0, 0.3, 9)] for s in range(12)]
    c = chains(track_snapshots(build(frames), params()))
    assert len(c) == 3


def test_min_points_starts_trackers_but_does_not_end_them():
    # a 2-reading snapshot starts nothing
    frames = [[(1.0, 1.0, 0.02, 2)] for _ in range(5)]
    res = track_snapshots(build(frames), params())
    assert res.n_trackers == 0 and "no trackers" in res.warnings[0]
    # a tracker started on a big snapshot follows it when it shrinks below min_points
    frames = [[(1.0 + 0.02 * s, 1.0, 0.1, 8 if s < 3 else 2)] for s in range(8)]
    c = chains(track_snapshots(build(frames), params()))
    assert list(c.values()) == [list(range(8))]
    assert track_snapshots(build(frames), params(min_points=9)).n_trackers == 0


def test_pose_jump_resets_every_tracker():
    frames = [[(0.05 * s, 0.0, 0.15, 6)] for s in range(10)]
    res = track_snapshots(build(frames), params(), resets=[4])
    assert list(chains(res).values()) == [[0, 1, 2, 3], [4, 5, 6, 7, 8, 9]]
    assert res.resets == 1 and "pose jump" in res.warnings[0] and "scan 4" in res.warnings[0]


def test_empty_snapshots_give_no_trackers():
    res = track_snapshots(build([]), params())
    assert res.n_trackers == 0 and len(res.tracker_id) == 0 and res.relations == []
    assert res.warnings == ["no snapshots: no trackers were started"]


def test_bad_parameters_and_ids():
    with pytest.raises(ParameterError, match="lack a field"):
        track_snapshots(build([[(0, 0, 0.1, 5)]]), object())
    sn = build([[(0, 0, 0.1, 5), (1, 1, 0.1, 5)]])
    sn.snapshot_id[:] = 4
    with pytest.raises(InputError, match="not unique"):
        track_snapshots(sn, params())
    with pytest.raises(InputError, match="non-finite"):
        Snapshots([0], [0], [0], [[np.nan, 0.0]], [0.1], [4])


# ---------------------------------------------------------------------------------------------
# merge and split relations


def _pass_by(merged_frames: range, n: int = 30, asym: float = 0.0):
    """Two walkers meeting at x = 1.5: while ``merged`` the individuation returns one snapshot
    (shifted by ``asym`` towards walker a)."""
    frames = []
    for s in range(n):
        a, b = (0.1 * s, 0.0), (3.0 - 0.1 * s, 0.3)
        if s in merged_frames:
            frames.append([((a[0] + b[0]) / 2 + asym, 0.15, 0.35, 12)])
        else:
            frames.append([(a[0], a[1], 0.15, 6), (b[0], b[1], 0.15, 6)])
    return frames


def test_merge_and_split_make_relations():
    """Fig. 4.6b: the merged snapshot has no clear successor, both trackers end, a new one starts;
    at the split two new trackers start. Relations: merge 1→3, 2→3, split 3→4, 3→5."""
    res = track_snapshots(build(_pass_by(range(12, 18))), params())
    c = chains(res)
    assert c[1] == c[2] == list(range(12)) and c[3] == list(range(12, 18))
    assert c[4] == c[5] == list(range(18, 30))
    t = 83_333_333
    assert sorted(res.relations) == [("merge", 1, 3, 12 * t), ("merge", 2, 3, 12 * t),
                                     ("split", 3, 4, 18 * t), ("split", 3, 5, 18 * t)]
    assert res.counts() == {"trackers": 5, "assignments": 54, "merges": 2, "splits": 2, "resets": 0}


def test_merge_into_a_continuing_tracker_and_split_off():
    """When one tracker still explains the merged snapshot clearly it goes on with it; the other
    tracker's relation is ``merge → that tracker``. At the split the merged tracker follows one
    snapshot and a new tracker takes the other: ``split``."""
    frames = []
    for s in range(30):
        a, b = (0.1 * s, 0.0), (3.0 - 0.1 * s, 0.3)
        if 12 <= s < 18:
            frames.append([((a[0] + b[0]) / 2 - 0.1, 0.1, 0.45, 12)])   # nearer walker a's track
        else:
            frames.append([(a[0], a[1], 0.15, 6), (b[0], b[1], 0.15, 6)])
    res = track_snapshots(build(frames), params(delta_T=1.0))
    c = chains(res)
    t = 83_333_333
    assert c[1][:12] == list(range(12)) and len(c[1]) > 12       # walker a's tracker goes on
    assert ("merge", 2, 1, 12 * t) in res.relations
    splits = [r for r in res.relations if r[0] == "split"]
    assert len(splits) == 1 and splits[0][1] == 1 and splits[0][3] == 18 * t


def _merge_then_split_frames(first_big: int) -> list[list[tuple[float, float, float, int]]]:
    """Two walkers meet (one snapshot over scans 10-13) and part; from scan 14 walker b is seen by two
    beams, and by four from ``first_big`` on."""
    out = []
    for s in range(24):
        a, b = (0.1 * s, 0.0), (2.4 - 0.1 * s, 0.3)
        if s < 10:
            out.append([(a[0], a[1], 0.15, 6), (b[0], b[1], 0.15, 6)])
        elif s < 14:
            out.append([((a[0] + b[0]) / 2, 0.15, 0.35, 12)])
        else:
            small = s < first_big
            out.append([(a[0], a[1], 0.15, 6), (b[0], b[1], 0.03 if small else 0.15, 2 if small else 4)])
    return out


def test_a_split_off_part_too_small_to_track_keeps_its_descent():
    """After a merge, the merged tracker follows one walker; the other walker is seen by two beams
    for two scans (no tracker), then by four: the new tracker is a split-off of the merged one."""
    frames = _merge_then_split_frames(16)
    res = track_snapshots(build(frames), params())
    splits = [r for r in res.relations if r[0] == "split"]
    merges = [r for r in res.relations if r[0] == "merge"]
    assert len(merges) == 2 and {m[2] for m in merges} == {3}
    assert len(splits) == 1 and splits[0][1] == 3 and splits[0][3] == 16 * 83_333_333
    # descent lasts missing_frames + 1 scans: with no tolerance the part is too late
    frames2 = [f if not 14 <= s < 17 else f[:1] + [(f[1][0], f[1][1], 0.03, 2)] for s, f in enumerate(frames)]
    res2 = track_snapshots(build(frames2), params(missing_frames=0))
    assert not [r for r in res2.relations if r[0] == "split"]
    # every relation's time is a scan in which its to_tracker holds a snapshot
    held = set(zip(res.tracker_id.tolist(), res.time_ns.tolist()))
    assert all((r[2], r[3]) in held for r in res.relations)


def test_a_merge_at_the_end_of_the_log_waits_for_the_tolerated_gap():
    """A merge two scans before the log ends is still pending (either walker may yet reappear within
    its two missed frames): no relation. When the log goes on without snapshots for longer than the
    gap (``n_scans``), the trackers have ended and both merges are reported."""
    frames = _pass_by(range(12, 18), n=14)          # merged in scans 12 and 13, the last of the log
    assert track_snapshots(build(frames), params()).relations == []
    t = 83_333_333
    res = track_snapshots(build(frames), params(), n_scans=20)
    assert sorted(res.relations) == [("merge", 1, 3, 12 * t), ("merge", 2, 3, 12 * t)]


def test_a_merge_flicker_is_not_a_merge():
    """Two trackers whose snapshots merge for one scan and come apart again, each continued within
    its tolerated gap, leave no merge relation (the pending relations are dropped)."""
    frames = [[(0.0, 0.0, 0.15, 6), (0.6, 0.0, 0.15, 6)] for _ in range(10)]
    frames[5] = [(0.3, 0.0, 0.45, 12)]
    res = track_snapshots(build(frames), params())
    c = chains(res)
    assert c[1] == c[2] == [0, 1, 2, 3, 4, 6, 7, 8, 9]
    assert res.relations == []


def test_a_tracker_lost_behind_an_unrelated_object_does_not_merge():
    """A walker vanishing 0.6 m from a still object: the object's snapshot is the walker's nearest
    but their discs do not overlap, so no merge relation."""
    frames = [[(2.0, 0.0, 0.2, 12)] + ([(2.0 - 0.6 - 0.05 * (9 - s), 0.6, 0.12, 5)] if s < 10 else [])
              for s in range(16)]
    res = track_snapshots(build(frames), params())
    assert res.n_trackers == 2 and res.relations == []


# ---------------------------------------------------------------------------------------------
# the artifact shell


def write_snapshots(path: Path, sn: Snapshots, drop: str | None = None, metadata: dict | None = None) -> None:
    cols = {"snapshot_id": pa.array(sn.snapshot_id, pa.int64()), "scan_index": pa.array(sn.scan_index, pa.int64()),
            "time_ns": pa.array(sn.time_ns, pa.int64()), "center_x": pa.array(sn.center[:, 0], pa.float64()),
            "center_y": pa.array(sn.center[:, 1], pa.float64()), "radius": pa.array(sn.radius, pa.float64()),
            "n_points": pa.array(sn.n_points, pa.int32()),
            "beams": pa.array([[0]] * len(sn), pa.list_(pa.int32())),
            "xs": pa.array([[float(x)] for x in sn.center[:, 0]], pa.list_(pa.float64())),
            "ys": pa.array([[float(y)] for y in sn.center[:, 1]], pa.list_(pa.float64()))}
    if drop:
        del cols[drop]
    t = pa.table(cols)
    if metadata:
        t = t.replace_schema_metadata({f"opal:{k}".encode(): __import__("json").dumps(v).encode()
                                       for k, v in metadata.items()})
    pq.write_table(t, path)


def test_track_shell_round_trip(tmp_path: Path):
    write_snapshots(tmp_path / "snapshots.parquet", build(_pass_by(range(12, 18))))
    res = track(tmp_path, params())
    tr, rel = read_tracks(tmp_path), read_relations(tmp_path)
    assert tr.schema.equals(TRACKS_SCHEMA, check_metadata=False)
    assert rel.schema.equals(RELATIONS_SCHEMA, check_metadata=False)
    assert tr.num_rows == 54 and rel.num_rows == 4
    assert sorted(rel["kind"].to_pylist()) == ["merge", "merge", "split", "split"]
    md = read_metadata(tmp_path / "tracks.parquet")
    assert md["artifact"] == "tracks" and md["params"]["delta_T"] == 1.0 and md["params"]["min_points"] == 3
    assert md["counts"] == res.counts()
    # no overwrite without force, then with it
    with pytest.raises(OutputError, match="already exists"):
        track(tmp_path, params())
    track(tmp_path, params(), force=True)


def test_track_shell_errors(tmp_path: Path):
    with pytest.raises(InputError, match="no such folder"):
        track(tmp_path / "nowhere", params())
    with pytest.raises(InputError, match="snapshots.parquet: no such file"):
        track(tmp_path, params())
    write_snapshots(tmp_path / "snapshots.parquet", build([[(0, 0, 0.1, 5)]]), drop="radius")
    with pytest.raises(InputError, match="missing column.*radius"):
        track(tmp_path, params())
    assert not (tmp_path / "tracks.parquet").exists()


def test_track_shell_empty_table(tmp_path: Path):
    write_snapshots(tmp_path / "snapshots.parquet", build([]))
    res = track(tmp_path, params())
    assert res.n_trackers == 0 and "no trackers" in res.warnings[0]
    assert read_tracks(tmp_path).num_rows == 0 and read_relations(tmp_path).num_rows == 0
    assert read_metadata(tmp_path / "tracks.parquet")["warnings"] == res.warnings


def test_track_shell_reads_pose_jumps(tmp_path: Path):
    frames = [[(0.05 * s, 0.0, 0.15, 6)] for s in range(10)]
    write_snapshots(tmp_path / "snapshots.parquet", build(frames), metadata={"reset_scans": [4]})
    res = track(tmp_path, params())
    assert res.n_trackers == 2 and res.resets == 1


def test_opal_runs_track_step_warns_as_opal_track_does_but_of_pose_jumps(tmp_path: Path):
    """`opal run` said nothing of tracking's warnings (a log too sparse to track, no snapshots); the
    pose jumps' lines, one per jump, individuate has said in one."""
    import warnings

    from stages import pipeline as pl

    frames = [[(4.0 * s, 0.0, 0.15, 6)] for s in range(10)]
    write_snapshots(tmp_path / "snapshots.parquet", build(frames, period_ns=3_000_000_000),
                    metadata={"reset_scans": [4]})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pl._run_track(tmp_path / "x.mcap", tmp_path, pl.load_run_params())
    said = [str(w.message) for w in caught]
    assert len(said) == 1 and said[0].startswith("one scan every 3.00 s"), said
    assert any("pose jump" in w for w in read_metadata(tmp_path / "tracks.parquet")["warnings"])


# ---------------------------------------------------------------------------------------------
# the CLI, the overlay and the figure


def test_cli_track_overlay_and_figure(tmp_path: Path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from typer.testing import CliRunner

    from opal_cli.main import app

    write_snapshots(tmp_path / "snapshots.parquet", build(_pass_by(range(12, 18))))
    runner = CliRunner()
    ov, fig = tmp_path / "overlay.mcap", tmp_path / "fig.png"
    r = runner.invoke(app, ["track", str(tmp_path), "--overlay", str(ov), "--figure", str(fig),
                            "--from", "0", "--to", "3"])
    assert r.exit_code == 0, r.output
    assert "5 trackers over 54 snapshots, 2 merges, 2 splits" in r.output
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "5 trackers, 2 merges, 2 splits" in r.output
    with ov.open("rb") as fh:
        msgs = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    trackers = [m for m in msgs if m[1].topic == "/opal/trackers"]
    assert len(trackers) == 30 and trackers[0][0].name == "foxglove.SceneUpdate"
    ents = trackers[20][3].entities                   # scan 20: trackers 4 and 5 after the split
    assert sorted(e.id for e in ents) == ["tracker-4", "tracker-5"]
    assert ents[0].texts[0].text in ("τ4", "τ5") and len(ents[0].lines) == 2     # circle + path
    rel = [m[3].entities[0].texts[0].text for m in msgs if m[1].topic == "/opal/track_relations"]
    assert sorted(rel) == ["merge τ1→τ3", "merge τ2→τ3", "split τ3→τ4", "split τ3→τ5"]
    # an existing result is refused without --force, in one line
    r = runner.invoke(app, ["track", str(tmp_path)])
    assert r.exit_code == 2 and "already exists" in r.output and r.output.strip().count("\n") == 0
    r = runner.invoke(app, ["track", str(tmp_path), "--force", "--figure", str(fig)])
    assert r.exit_code == 2 and "--figure needs --from and --to" in r.output
    r = runner.invoke(app, ["track", str(tmp_path), "--force", "--figure", str(tmp_path / "f2.png"),
                            "--from", "3", "--to", "1"])
    assert r.exit_code == 2 and "must be after" in r.output
    # a window the snapshots do not reach fails before tracking, which then writes nothing
    (tmp_path / "tracks.parquet").unlink()
    r = runner.invoke(app, ["track", str(tmp_path), "--figure", str(tmp_path / "f3.png"), "--from", "900",
                            "--to", "901"])
    assert r.exit_code == 2 and "the snapshots of" in r.output and "lie between" in r.output
    assert not (tmp_path / "tracks.parquet").exists() and not (tmp_path / "f3.png").exists()
    # so does an overlay or figure that exists (no --force) or cannot be made where it is asked for
    for args, why in ((["--overlay", str(ov)], f"{ov}: already exists"),
                      (["--figure", str(fig), "--from", "0", "--to", "3"], f"{fig}: already exists"),
                      (["--overlay", "/proc/opal-overlay.mcap"], "/proc/opal-overlay.mcap: cannot write there")):
        r = runner.invoke(app, ["track", str(tmp_path), *args])
        assert r.exit_code == 2 and why in r.output and r.output.strip().count("\n") == 0, r.output
        assert not (tmp_path / "tracks.parquet").exists()


# ---------------------------------------------------------------------------------------------
# object permanence for still objects (ours)


def test_a_still_object_keeps_its_identity_across_a_break():
    from stages.track import link_still_trackers

    # a still object seen for 3 s, out of view for 5 s, seen again for 3 s (12 Hz)
    frames = [[(2.0, 1.0, 0.2, 12)] if s < 36 or s >= 96 else [] for s in range(132)]
    sn = build(frames)
    res = track_snapshots(sn, params())
    assert len(chains(res)) == 2                       # the thesis's rule: the break ends the tracker
    linked = link_still_trackers(res, sn, params())
    assert len(chains(linked)) == 1 and linked.n_trackers == 1
    assert linked.counts()["reappearances"] == 1 and res.counts().get("reappearances") is None
    # its centre of mass slides within its extent as the view changes: still
    frames = [[(2.0 + 0.15 * np.sin(s / 5), 1.0, 0.2, 12)] if s < 36 or s >= 96 else [] for s in range(132)]
    sn = build(frames)
    assert len(chains(link_still_trackers(track_snapshots(sn, params()), sn, params()))) == 1
    # too far from where it was lost (moved while unseen), or a pose jump in between: a new identity
    frames = [[(2.0, 1.0, 0.2, 12)] if s < 36 else ([(3.2, 1.0, 0.2, 12)] if s >= 96 else []) for s in range(132)]
    sn = build(frames)
    assert len(chains(link_still_trackers(track_snapshots(sn, params()), sn, params()))) == 2
    frames = [[(2.0, 1.0, 0.2, 12)] if s < 36 or s >= 96 else [] for s in range(132)]
    sn = build(frames)
    res = track_snapshots(sn, params(), resets=[60])
    assert len(chains(link_still_trackers(res, sn, params(), resets=[60]))) == 2


def test_walkers_and_short_trackers_are_not_linked():
    from stages.track import link_still_trackers

    # a walker (0.8 m/s) leaves, another walks off from where it was lost: not still, not linked
    frames = [[(0.067 * s, 0.0, 0.15, 6)] if s < 30 else ([(2.0 + 0.067 * (s - 60), 0.0, 0.15, 6)] if s >= 60 else [])
              for s in range(90)]
    sn = build(frames)
    assert len(chains(link_still_trackers(track_snapshots(sn, params()), sn, params()))) == 2
    # a tracker shorter than still_min_s gives no evidence of stillness
    frames = [[(2.0, 1.0, 0.2, 12)] if s < 6 or s >= 60 else [] for s in range(96)]
    sn = build(frames)
    assert len(chains(link_still_trackers(track_snapshots(sn, params()), sn, params()))) == 2


def test_track_shell_applies_permanence_unless_off(tmp_path: Path):
    frames = [[(2.0, 1.0, 0.2, 12)] if s < 36 or s >= 96 else [] for s in range(132)]
    write_snapshots(tmp_path / "snapshots.parquet", build(frames))
    res = track(tmp_path, params())
    assert res.n_trackers == 1 and read_metadata(tmp_path / "tracks.parquet")["counts"]["reappearances"] == 1
    assert np.all(np.diff(read_tracks(tmp_path)["scan_index"].to_numpy()) >= 0)
    res = track(tmp_path, params(permanence=False), force=True)
    assert res.n_trackers == 2 and "reappearances" not in read_metadata(tmp_path / "tracks.parquet")["counts"]


# ---------------------------------------------------------------------------------------------
# mutation-audit additions: exact boundaries and rules the tests above leave unchecked


def test_a_snapshot_of_exactly_min_points_starts_a_tracker():
    frames = [[(1.0, 1.0, 0.1, 3)] for _ in range(4)]
    res = track_snapshots(build(frames), params(min_points=3))
    assert res.n_trackers == 1 and list(chains(res).values()) == [[0, 1, 2, 3]]
    assert track_snapshots(build(frames), params(min_points=4)).n_trackers == 0


def test_tracks_are_listed_in_scan_order_then_tracker():
    res = track_snapshots(build(_pass_by(range(12, 18))), params())
    key = list(zip(res.scan_index.tolist(), res.tracker_id.tolist()))
    assert key == sorted(key) and key[:4] == [(0, 1), (0, 2), (1, 1), (1, 2)]


def test_a_gap_ending_at_an_empty_scan_still_counts_every_missed_frame():
    # the walker misses scans 5, 6, 7 (its third miss ends it); scans 5 and 6 hold a distant object,
    # scan 7 holds nothing: at scan 8 the walker has ended and a new tracker starts
    frames = [[(0.05 * s, 0.0, 0.15, 6)] + [(5.0, 5.0, 0.3, 9)] if s not in (5, 6, 7)
              else ([(5.0, 5.0, 0.3, 9)] if s < 7 else []) for s in range(12)]
    c = chains(track_snapshots(build(frames), params()))
    assert sorted(c.values()) == [[0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11], [8, 9, 10, 11]]


def test_a_gap_s_predecessors_are_only_the_previous_scan_s_untracked_snapshots():
    # a still object missed at scans 5 and 6; scan 5 holds two 2-reading snapshots 5 mm either side of
    # it (no clear successor, too small to track), scan 6 nothing. At scan 7 those are two scans old:
    # they are not predecessors, so they cannot block the object's clear successor
    frames = [[(1.0, 1.0, 0.2, 12)] for _ in range(10)]
    frames[5] = [(0.995, 1.0, 0.2, 2), (1.005, 1.0, 0.2, 2)]
    frames[6] = []
    c = chains(track_snapshots(build(frames), params()))
    assert list(c.values()) == [[0, 1, 2, 3, 4, 7, 8, 9]]


def test_a_merge_at_the_end_of_the_log_is_reported_exactly_at_the_third_missed_frame():
    # merged in scans 12 and 13 (the last snapshots); both walkers were last seen at scan 11. A log of
    # 14 scans ends at 13: two missed frames, the merges still pending. A log of 15 ends at 14, the
    # walkers' third missed frame: they have ended, so both merges are reported
    frames = _pass_by(range(12, 18), n=14)
    t = 83_333_333
    assert track_snapshots(build(frames), params(), n_scans=14).relations == []
    res = track_snapshots(build(frames), params(), n_scans=15)
    assert sorted(res.relations) == [("merge", 1, 3, 12 * t), ("merge", 2, 3, 12 * t)]


def test_a_merge_flicker_leaves_no_relation_when_the_trackers_end_later():
    # as the flicker above, but both trackers end before the log does: their dropped pending merges
    # must not come back when they finish
    frames = [[(0.0, 0.0, 0.15, 6), (0.6, 0.0, 0.15, 6)] for _ in range(10)]
    frames[5] = [(0.3, 0.0, 0.45, 12)]
    res = track_snapshots(build(frames), params(), n_scans=20)
    assert chains(res)[1] == [0, 1, 2, 3, 4, 6, 7, 8, 9] and res.relations == []


def test_one_claimant_is_no_merge():
    # A (x = 0) and B (x = 0.5) are followed by S (x = 0.25, 0.25 m from both) and S2 (x = 0.6). B goes
    # on with S2; A's clear nearest is S, but B's predecessor explains S as well, so a new tracker N
    # takes S. At scan 5 A is S's only claimant: no merge yet; at scan 6 N, continued onto S, claims it
    # too: merge A → N at scan 6
    frames = [[(0.0, 0.0, 0.2, 6), (0.5, 0.0, 0.2, 6)] for _ in range(5)] \
        + [[(0.25, 0.0, 0.2, 6), (0.6, 0.0, 0.2, 6)] for _ in range(5)]
    res = track_snapshots(build(frames), params(), n_scans=15)
    c = chains(res)
    assert c == {1: [0, 1, 2, 3, 4], 2: list(range(10)), 3: [5, 6, 7, 8, 9]}
    assert res.relations == [("merge", 1, 3, 6 * 83_333_333)]


def test_a_claimant_whose_nearest_is_not_clear_does_not_merge():
    # A (x = 0) and B (x = 0.6) vanish; S (x = 0.3, r 0.45) and S' (x = -0.3, r 0.45) appear and start
    # trackers. S is 0.6 from both, S' 0.6 from A: A has no clear nearest, so at scan 5 S has one claimant
    # (B) and no merge is made; at scan 6 S's tracker, continued, claims it with B: merge B → it. A
    # never merges
    frames = [[(0.0, 0.0, 0.15, 6), (0.6, 0.0, 0.15, 6)] for _ in range(5)] \
        + [[(0.3, 0.0, 0.45, 12), (-0.3, 0.0, 0.45, 12)] for _ in range(5)]
    res = track_snapshots(build(frames), params(), n_scans=15)
    assert res.n_trackers == 4 and res.relations == [("merge", 2, 3, 6 * 83_333_333)]


def test_a_new_object_far_from_every_tracker_is_no_split_off():
    # a walker goes on; 3 m away a new object appears: its nearest predecessor is the walker's, but
    # beyond δ_T, so it descends from nobody
    frames = [[(0.05 * s, 0.0, 0.15, 6)] + ([(3.0, 3.0, 0.2, 9)] if s >= 5 else []) for s in range(10)]
    res = track_snapshots(build(frames), params())
    assert res.n_trackers == 2 and res.relations == []


def test_a_snapshot_without_a_clear_nearest_predecessor_is_nobody_s_offspring():
    # M (x = 0) and X (x = 1) vanish; S1 (x = -0.5) descends clearly from M, S2 (x = 0.5) lies 0.5 from
    # both. M did not go on and has one clear offspring: no split (S2, unclear, does not count)
    frames = [[(0.0, 0.0, 0.2, 6), (1.0, 0.0, 0.2, 6)] for _ in range(5)] \
        + [[(-0.5, 0.0, 0.2, 6), (0.5, 0.0, 0.2, 6)] for _ in range(5)]
    res = track_snapshots(build(frames), params())
    assert res.n_trackers == 4 and res.relations == []


def test_a_split_off_part_keeps_its_descent_for_exactly_missing_frames_plus_one_scans():
    # walker a's tracker goes on after the merge (scans 10-13); walker b comes back with two readings
    # from scan 14 and becomes trackable at 17 (3 scans after the split: a split) or 18 (4: none)
    frames = _merge_then_split_frames
    t = 83_333_333
    res = track_snapshots(build(frames(17)), params())
    splits = [r for r in res.relations if r[0] == "split"]
    assert len(splits) == 1 and splits[0][1] == 3 and splits[0][3] == 17 * t
    res = track_snapshots(build(frames(18)), params())
    assert not [r for r in res.relations if r[0] == "split"]


def test_a_tracker_does_not_merge_into_its_own_split_off():
    # M (x = 0, r 0.3) splits at scan 10 into A (x = -0.2) and B (x = 0.2), neither M's clear successor:
    # split M → A, M → B. At scan 11 A moves to x = -0.1: M, left in its gap, has A's snapshot as its
    # clear nearest while A goes on with it; M is not merged into its own offspring
    frames = [[(0.0, 0.0, 0.3, 20)] for _ in range(10)] + [[(-0.2, 0.0, 0.15, 10), (0.2, 0.0, 0.15, 10)]] \
        + [[(-0.1, 0.0, 0.15, 10), (0.2, 0.0, 0.15, 10)] for _ in range(5)]
    t = 83_333_333
    res = track_snapshots(build(frames), params())
    assert chains(res)[1] == list(range(10))
    assert sorted(res.relations) == [("split", 1, 2, 10 * t), ("split", 1, 3, 10 * t)]


def test_a_tracker_ambiguous_between_two_ended_still_trackers_is_not_linked():
    from stages.track import link_still_trackers

    # A (y = 1.0, scans 0-35) and A' (y = 1.3, scans 10-40) end; B starts at scan 96 at y = 1.15, as
    # near one as the other: no clear nearest, no link
    frames = [([(2.0, 1.0, 0.2, 12)] if s < 36 else []) + ([(2.0, 1.3, 0.2, 12)] if 10 <= s < 41 else [])
              + ([(2.0, 1.15, 0.2, 12)] if s >= 96 else []) for s in range(132)]
    sn = build(frames)
    res = track_snapshots(sn, params())
    assert res.n_trackers == 3
    linked = link_still_trackers(res, sn, params())
    assert linked.n_trackers == 3 and linked.reappearances == 0


def test_two_still_trackers_starting_together_near_one_that_ended_are_not_linked():
    from stages.track import link_still_trackers

    # A (y = 1.0) ends at scan 35; B1 (y = 0.85) and B2 (y = 1.15) start together at scan 96, each
    # 0.15 m from A's place: neither is the clear nearest to A, no link
    frames = [[(2.0, 1.0, 0.2, 12)] if s < 36 else ([(2.0, 0.85, 0.2, 12), (2.0, 1.15, 0.2, 12)] if s >= 96 else [])
              for s in range(132)]
    sn = build(frames)
    linked = link_still_trackers(track_snapshots(sn, params()), sn, params())
    assert linked.n_trackers == 3 and linked.reappearances == 0


def test_a_pose_jump_at_the_reappearance_scan_prevents_the_link():
    from stages.track import link_still_trackers

    frames = [[(2.0, 1.0, 0.2, 12)] if s < 36 or s >= 96 else [] for s in range(132)]
    sn = build(frames)
    res = track_snapshots(sn, params(), resets=[96])
    linked = link_still_trackers(res, sn, params(), resets=[96])
    assert linked.n_trackers == 2 and linked.reappearances == 0


def test_a_relation_inside_one_chain_is_dropped_and_the_others_renamed():
    from stages.track import link_still_trackers

    # a still object A (x = 2.0) and a walker W arriving from +x (at x = 2.4 at scan 59) merge at scan
    # 60 into a snapshot at x = 2.2 (r 0.3), as near to either: a new tracker N takes it and stays still.
    # merge A → N, W → N; N continues A (object permanence), so A → N is inside the chain and W → N
    # becomes W → A
    frames = [[(2.0, 1.0, 0.2, 12), (2.4 + 0.1 * (59 - s), 1.0, 0.2, 12)] if s < 60 else [(2.2, 1.0, 0.3, 20)]
              for s in range(132)]
    sn = build(frames)
    res = track_snapshots(sn, params())
    t = 83_333_333
    assert sorted(res.relations) == [("merge", 1, 3, 60 * t), ("merge", 2, 3, 60 * t)]
    linked = link_still_trackers(res, sn, params())
    assert linked.reappearances == 1 and sorted(chains(linked)) == [1, 2]
    assert linked.relations == [("merge", 2, 1, 60 * t)]


def test_a_log_whose_scans_come_too_seldom_to_track_is_warned_of():
    """A walker (1.3 m/s) 3 s apart moves 3.9 m between scans, beyond δ_T: every snapshot is a tracker
    of its own, and the result says why (the Intel CARMEN log, a scan every 3.36 s, said nothing)."""
    from stages.track import WALKING_SPEED, scan_period, sparse_scans

    walk = [[(WALKING_SPEED * 3.0 * s, 0.0, 0.2, 5)] for s in range(6)]
    res = track_snapshots(build(walk, period_ns=3_000_000_000), params())
    assert res.n_trackers == 6
    assert [w for w in res.warnings if w.startswith("one scan every 3.00 s (0.33 Hz): ")
            and "moves 3.9 m between scans, beyond delta_T = 1 m" in w], res.warnings
    # at 12 Hz the same walker is one tracker, and nothing is said
    walk = [[(WALKING_SPEED / 12 * s, 0.0, 0.2, 5)] for s in range(6)]
    res = track_snapshots(build(walk), params())
    assert res.n_trackers == 1 and res.warnings == []
    # the period is per scan: scans without snapshots between (index 0, 4, 5 at 0.5 s each) count
    assert scan_period(np.array([0, 4, 4, 5]), np.array([0, 2, 2, 2.5]) * 1e9) == pytest.approx(0.5)
    assert math.isnan(scan_period(np.array([3, 3]), np.array([0, 0])))
    # the bound: a walker's step between scans against δ_T
    assert sparse_scans(np.array([0, 1]), np.array([0, 0.76e9]), 1.0) is None
    assert sparse_scans(np.array([0, 1]), np.array([0, 0.78e9]), 1.0) is not None
    assert sparse_scans(np.array([0, 1]), np.array([0, 0.78e9]), 2.0) is None
    # the log's own period (individuation's median over every scan) wins over the snapshots' scans'
    assert sparse_scans(np.array([0, 1]), np.array([0, 0.78e9]), 1.0, period=0.5) is None
    res = track_snapshots(build(walk), params(), period=3.0)
    assert [w for w in res.warnings if w.startswith("one scan every 3.00 s")], res.warnings
