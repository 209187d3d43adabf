"""The discovery evaluation: ground truth from a simulated log, the figures on hand-built tables
(identities, purity, completeness, CLEAR MOT through py-motmetrics, merges), the report, and one
end-to-end run ingest → individuate → track → evaluate on a short seeded log."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from stages.errors import InputError, ParameterError
from stages.evaluate import (SECTIONS, DiscoveryInputs, EvalParams, GroundTruth, _runs, discovery_figures,
                             read_ground_truth, run_section)

T = 100_000_000  # 10 Hz scans


def scan_table(labels: list[list[int]], ranges: float = 1.0) -> pa.Table:
    """Scans at the origin, heading 0, beams 0.1 rad apart from 0 rad, every range ``ranges``."""
    n = len(labels)
    nb = len(labels[0])
    return pa.table({
        "time_ns": pa.array(np.arange(n) * T, pa.int64()),
        "pose_x": np.zeros(n), "pose_y": np.zeros(n), "pose_theta": np.zeros(n),
        "angle_min": np.zeros(n), "angle_increment": np.full(n, 0.1),
        "ranges": pa.array([[ranges] * nb] * n, pa.list_(pa.float32())),
        "beam_labels": pa.array(labels, pa.list_(pa.int32())),
    })


def snap_table(rows: list[tuple[int, list[int], float, float]]) -> pa.Table:
    """(scan, beams, centre x, centre y) rows, ids in order."""
    return pa.table({
        "snapshot_id": pa.array(range(len(rows)), pa.int64()),
        "scan_index": pa.array([r[0] for r in rows], pa.int64()),
        "center_x": pa.array([r[2] for r in rows], pa.float64()),
        "center_y": pa.array([r[3] for r in rows], pa.float64()),
        "radius": pa.array([0.1] * len(rows), pa.float64()),
        "beams": pa.array([r[1] for r in rows], pa.list_(pa.int32())),
    })


def track_table(rows: list[tuple[int, int, int]]) -> pa.Table:
    """(tracker, snapshot, scan) rows."""
    return pa.table({"tracker_id": pa.array([r[0] for r in rows], pa.int64()),
                     "snapshot_id": pa.array([r[1] for r in rows], pa.int64()),
                     "scan_index": pa.array([r[2] for r in rows], pa.int64()),
                     "time_ns": pa.array([r[2] * T for r in rows], pa.int64())})


def relation_table(rows: list[tuple[str, int, int, int]]) -> pa.Table:
    return pa.table({"kind": pa.array([r[0] for r in rows], pa.string()),
                     "from_tracker": pa.array([r[1] for r in rows], pa.int64()),
                     "to_tracker": pa.array([r[2] for r in rows], pa.int64()),
                     "time_ns": pa.array([r[3] for r in rows], pa.int64())})


def truth(entities: dict[int, tuple[str, list[tuple[int, float, float]]]], legs: dict | None = None) -> GroundTruth:
    gt = GroundTruth()
    for eid, (kind, ups) in entities.items():
        gt.kind[eid], gt.name[eid] = kind, f"{kind}-{eid}"
        lg = None if not legs or eid not in legs else np.asarray(legs[eid], dtype=float)
        gt.updates[eid] = (np.array([u[0] for u in ups], np.int64), np.array([u[1:] for u in ups], float), lg,
                           0.06 if lg is not None else 0.0)
    return gt


def test_ground_truth_entity_deleted_and_replaced_in_one_message_is_present():
    # foxglove.SceneUpdate applies a message's deletions before its entities: a deletion at the time of an
    # update (one message) re-places the entity; a deletion after the last update removes it
    gt = truth({1: ("object", [(10, 0.0, 0.0), (20, 1.0, 2.0)])})
    gt.deleted[1] = np.array([20, 30], np.int64)
    p = gt.positions(np.array([5, 15, 20, 25, 30, 35], np.int64), 1)
    assert np.all(np.isnan(p[0])) and np.allclose(p[1], [0.0, 0.0])
    assert np.allclose(p[2:4], [[1.0, 2.0], [1.0, 2.0]]) and np.all(np.isnan(p[4:]))


def test_sections_are_registered_by_name():
    assert "discovery" in SECTIONS
    with pytest.raises(ParameterError, match="unknown evaluation section .nope.; valid: .*discovery"):
        run_section("nope", "x")


def test_runs_join_short_gaps():
    m = np.array([0, 1, 1, 0, 1, 0, 0, 0, 1, 1], bool)
    assert _runs(m, 0) == [(1, 2), (4, 4), (8, 9)]
    assert _runs(m, 1) == [(1, 4), (8, 9)]
    assert _runs(np.zeros(4, bool), 3) == []


def test_figures_on_hand_built_tables():
    """Entity 1 (object) on beams 0-3, entity 2 (pedestrian) on beams 6-8, static 4, 5, 9; six scans.
    Snapshot A = beams 0-3 (pure), B = beams 5-8 (identity 2, purity 0.75, complete). Tracker 1
    follows entity 1; entity 2 is followed by tracker 2, then tracker 3 (one identity switch)."""
    labels = [[1, 1, 1, 1, 0, 0, 2, 2, 2, 0]] * 6
    rows, tr = [], []
    for s in range(6):
        rows.append((s, [0, 1, 2, 3], 1.0, 0.1))
        rows.append((s, [5, 6, 7, 8], 0.8, 0.6))
        tr.append((1, 2 * s, s))
        tr.append((2 if s < 3 else 3, 2 * s + 1, s))
    gt = truth({1: ("object", [(0, 1.0, 0.2)]), 2: ("pedestrian", [(0, 0.8, 0.6)])})
    dyn = np.zeros(60, bool)
    dyn[[4, 14]] = True                   # two static beams labelled dynamic out of 18 static beams
    # readings 5 m out: the two entities' nearest readings are 1.5 m apart (not merged)
    res, tables = discovery_figures(DiscoveryInputs(scan_table(labels, ranges=5.0), snap_table(rows),
                                                    track_table(tr), relation_table([]), gt, dyn))
    assert res["snapshots"] == 12 and res["snapshots_entity"] == 12 and res["snapshots_static"] == 0
    assert res["snapshot_purity_mean"] == pytest.approx((1.0 + 0.75) / 2)
    assert res["snapshot_completeness_mean"] == pytest.approx(1.0)
    assert res["false_dynamic_rate"] == pytest.approx(2 / 18)
    # CLEAR MOT: 12 ground-truth detections, all matched, one switch
    assert res["gt_detections"] == 12 and res["matches"] == 11 and res["misses"] == 0  # a switch is no match
    assert res["false_positives"] == 0 and res["id_switches"] == 1
    assert res["mota"] == pytest.approx(1 - 1 / 12)
    assert res["motp_m"] == pytest.approx(0.1 / 2)          # 0.1 m for entity 1, 0 for entity 2
    assert res["idf1"] == pytest.approx(2 * 9 / (2 * 9 + 3 + 3))
    assert res["mota_objects"] == pytest.approx(1.0) and res["id_switches_pedestrians"] == 1
    assert res["object_tracked_share_min"] == pytest.approx(1.0)
    assert tables["objects"][0]["visible_unmerged_scans"] == 6
    # the identity timeline: both entities, covered by trackers 1, 2 and 3
    tl = tables["timeline"]
    assert tl["entities"] == [1, 2] and tl["t_s"][0] == 0.0 and tl["visible"][:, 1:].all()
    assert sorted(zip(tl["tr_scan"].tolist(), tl["tr_ident"].tolist(), tl["tr_id"].tolist()))[:4] == \
        [(0, 1, 1), (0, 2, 2), (1, 1, 1), (1, 2, 2)]
    # the same scans, but snapshot A of scan 5 covers only beams 0-1 of entity 1's four, and scan 4
    # has no tracker row for entity 1 (its snapshot is there, untracked). Completeness = the snapshot's
    # beams on its identity / the entity's beams in that scan: eleven snapshots at 1, A5 at 2/4, so
    # the mean is (11 + 0.5) / 12. Purity: A5 is still pure, the mean unchanged. Entity 1 is visible
    # and unmerged in 6 scans, tracked in 5: its tracked share, the only object's, is 5/6. CLEAR MOT:
    # one more miss (scan 4), so MOTA = 1 - (1 miss + 1 switch) / 12.
    rows2 = [(s, [0, 1] if (s == 5 and b == [0, 1, 2, 3]) else b, x, y) for s, b, x, y in rows]
    tr2 = [r for r in tr if r != (1, 8, 4)]
    assert len(tr2) == len(tr) - 1
    res2, tables2 = discovery_figures(DiscoveryInputs(scan_table(labels, ranges=5.0), snap_table(rows2),
                                                      track_table(tr2), relation_table([]), gt, dyn))
    assert res2["snapshot_completeness_mean"] == pytest.approx((11 + 2 / 4) / 12)
    assert res2["snapshot_purity_mean"] == pytest.approx((1.0 + 0.75) / 2)
    assert res2["object_tracked_share_min"] == pytest.approx(5 / 6)
    assert res2["object_tracked_share_mean"] == pytest.approx(5 / 6)
    assert tables2["objects"][0]["visible_unmerged_scans"] == 6
    assert tables2["objects"][0]["tracked_share"] == pytest.approx(5 / 6)
    assert res2["misses"] == 1 and res2["id_switches"] == 1 and res2["mota"] == pytest.approx(1 - 2 / 12)


def test_identity_timeline_draws_who_tracked_whom(tmp_path: Path):
    from stages.errors import OutputError
    from stages.figures import identity_timeline

    t = np.arange(6) * 0.5
    visible = np.zeros((6, 3), bool)
    visible[:, 1] = True
    visible[2:, 2] = True
    # entity 1 by tracker 4 then 9 (a switch); entity 2 missed at scan 2, then tracker 5; a snapshot of
    # the static world (identity 0) is not drawn
    tr_scan = np.array([0, 1, 2, 3, 4, 5, 3, 4, 5, 1])
    tr_ident = np.array([1, 1, 1, 1, 1, 1, 2, 2, 2, 0])
    tr_id = np.array([4, 4, 4, 9, 9, 9, 5, 5, 5, 7])
    out = tmp_path / "tl.png"
    drawn = identity_timeline(out, t, visible, [1, 2], {1: "bin (1)", 2: "walker (2)"}, tr_scan, tr_ident, tr_id)
    assert drawn == {"entities": 2, "trackers": 3}
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(OutputError, match="already exists"):
        identity_timeline(out, t, visible, [1, 2], {}, tr_scan, tr_ident, tr_id, force=False)


def test_identity_gating_misses_and_false_positives():
    """A tracker on a static-world snapshot is a false positive; an entity without a tracker is
    missed; a tracker on an entity hit by fewer than 3 beams is ignored; the object's tracked share
    counts only scans where it is visible and not merged."""
    labels = [[1, 1, 1, 0, 0, 0, 2, 2, 0, 0]] * 4
    rows = [(s, [3, 4, 5], 5.0, 5.0) for s in range(4)] + [(s, [6, 7], 0.5, 0.5) for s in range(4)]
    tr = [(7, s, s) for s in range(4)] + [(8, 4 + s, s) for s in range(4)]
    gt = truth({1: ("object", [(0, 0.9, 0.1)]), 2: ("pedestrian", [(0, 0.5, 0.5)])})
    res, tables = discovery_figures(DiscoveryInputs(scan_table(labels), snap_table(rows), track_table(tr),
                                                    relation_table([]), gt))
    assert res["gt_detections"] == 4 and res["misses"] == 4 and res["false_positives"] == 4
    assert res["mota"] == pytest.approx(1 - 8 / 4)
    assert res["snapshots_static"] == 4 and math.isnan(res["false_dynamic_rate"])
    # the object is 0.1 rad (0.1 m) from the pedestrian's readings: merged everywhere, share undefined
    assert tables["objects"][0]["visible_unmerged_scans"] == 0 and math.isnan(res["object_tracked_share_min"])


def test_merges_of_pedestrians_against_relations():
    """Two pedestrians (3, 4) approach, their legs come within δ_I for scans 4-6, then part. Trackers
    1 (3) and 2 (4) merge into tracker 5 at scan 4; at scan 7 tracker 5 splits into 6 and 7."""
    n = 11
    xa = [0.0, 0.3, 0.6, 0.9, 1.2, 1.3, 1.2, 0.9, 0.6, 0.3, 0.0]
    legs_a = [[(x, 0.0), (x, 0.1)] for x in xa]
    legs_b = [[(2.4 - x, 0.0), (2.4 - x, 0.1)] for x in xa]
    ups = lambda xs: [(s * T, xs[s], 0.05) for s in range(n)]  # noqa: E731
    gt = truth({3: ("pedestrian", ups(xa)), 4: ("pedestrian", ups([2.4 - x for x in xa]))},
               legs={3: legs_a, 4: legs_b})
    labels = [[3, 3, 3, 0, 0, 0, 4, 4, 4, 0]] * n
    rows, tr = [], []
    for s in range(n):
        if 4 <= s <= 6:
            rows.append((s, [0, 1, 2, 6, 7, 8], 1.2, 0.05))
        else:
            rows.append((s, [0, 1, 2], xa[s], 0.05))
            rows.append((s, [6, 7, 8], 2.4 - xa[s], 0.05))
    sid = 0
    for s in range(n):
        if 4 <= s <= 6:
            tr.append((5, sid, s))
            sid += 1
        else:
            tr.append((1 if s < 4 else 6, sid, s))
            tr.append((2 if s < 4 else 7, sid + 1, s))
            sid += 2
    rel = relation_table([("merge", 1, 5, 4 * T), ("merge", 2, 5, 4 * T), ("split", 5, 6, 7 * T),
                          ("split", 5, 7, 7 * T)])
    inp = DiscoveryInputs(scan_table(labels), snap_table(rows), track_table(tr), rel, gt)
    ev = EvalParams(context_s=0.3, bridge_s=0.0)
    res, tables = discovery_figures(inp, ev)
    assert res["merges_true"] == 1 and res["merges_true_found"] == 1
    assert res["splits_true"] == 1 and res["splits_true_found"] == 1
    assert res["merges_found"] == 2 and res["merge_events_found"] == 1 and res["splits_found"] == 2
    assert tables["merges"][0]["merge"] == "found" and tables["merges"][0]["split"] == "found"
    # without the relations both are missed
    res, tables = discovery_figures(DiscoveryInputs(inp.scans, inp.snapshots, inp.tracks, relation_table([]), gt), ev)
    assert res["merges_true_found"] == 0 and tables["merges"][0]["merge"] == "missed"


def _two_pedestrians(xa: list[float], labels: list[list[int]]) -> DiscoveryInputs:
    """Pedestrians 3 and 4 walking towards each other along y = 0 (3 at xa, 4 at 2.4 − xa), one
    tracker on 3's snapshots, no relations: what counts as a real merge is the truth's alone."""
    n = len(xa)
    ups = lambda xs: [(s * T, xs[s], 0.05) for s in range(n)]  # noqa: E731
    gt = truth({3: ("pedestrian", ups(xa)), 4: ("pedestrian", ups([2.4 - x for x in xa]))},
               legs={3: [[(x, 0.0), (x, 0.1)] for x in xa], 4: [[(2.4 - x, 0.0), (2.4 - x, 0.1)] for x in xa]})
    rows = [(s, [0, 1, 2], xa[s], 0.05) for s in range(n)]
    return DiscoveryInputs(scan_table(labels), snap_table(rows), track_table([(1, s, s) for s in range(n)]),
                           relation_table([]), gt)


def test_a_real_merge_needs_both_seen_within_context_s_before_it():
    """Legs within δ_I at scans 4–6; pedestrian 4 unseen at scans 2 and 3, so both are seen together
    last at scan 1, 0.3 s before: a real merge with context_s 0.3 s, none with 0.1 s."""
    xa = [0.0, 0.3, 0.6, 0.9, 1.2, 1.3, 1.2, 0.9, 0.6, 0.3, 0.0]
    labels = [[3, 3, 3, 0, 0, 0] + [0 if s in (2, 3) else 4] * 3 + [0] for s in range(len(xa))]
    res, _ = discovery_figures(_two_pedestrians(xa, labels), EvalParams(context_s=0.3, bridge_s=0.0))
    assert res["merges_true"] == 1
    res, _ = discovery_figures(_two_pedestrians(xa, labels), EvalParams(context_s=0.1, bridge_s=0.0))
    assert res["merges_true"] == 0


def test_close_runs_apart_by_at_most_bridge_s_are_one_episode():
    """Legs within δ_I at scans 4–5 and 7–8, 1.2 m apart at scan 6: one merge and one split with
    bridge_s 0.1 s (one scan), two of each with none."""
    xa = [0.0, 0.3, 0.6, 0.9, 1.2, 1.2, 0.6, 1.2, 1.2, 0.9, 0.6, 0.3, 0.0]
    labels = [[3, 3, 3, 0, 0, 0, 4, 4, 4, 0]] * len(xa)
    res, _ = discovery_figures(_two_pedestrians(xa, labels), EvalParams(context_s=0.3, bridge_s=0.1))
    assert res["merges_true"] == 1 and res["splits_true"] == 1
    res, _ = discovery_figures(_two_pedestrians(xa, labels), EvalParams(context_s=0.3, bridge_s=0.0))
    assert res["merges_true"] == 2 and res["splits_true"] == 2


def test_figures_refuse_a_log_without_labels():
    t = scan_table([[0, 0]]).set_column(7, "beam_labels", pa.nulls(1, pa.list_(pa.int32())))
    with pytest.raises(InputError, match="no beam labels"):
        discovery_figures(DiscoveryInputs(t, snap_table([]), track_table([]), relation_table([]), GroundTruth()))
    with pytest.raises(InputError, match="snapshot 3, which the snapshots table lacks"):
        discovery_figures(DiscoveryInputs(scan_table([[1, 1, 1]]), snap_table([(0, [0, 1, 2], 0, 0)]),
                                          track_table([(1, 3, 0)]), relation_table([]),
                                          truth({1: ("object", [(0, 0.0, 0.0)])})))


def test_a_scan_table_with_one_unlabelled_scan_is_refused_naming_it(discovery_log: Path, tmp_path: Path):
    """A simulated log cut off after its last scan but before that scan's labels: ingest keeps the
    scan (labels null); the evaluation names the table, the log, the count and the first row."""
    import pyarrow.parquet as pq

    from stages.evaluate import load_discovery_inputs
    from stages.pipeline import prepare_discovery

    folder, log = prepare_discovery(discovery_log, tmp_path / "w")
    path = folder / "scans.parquet"
    t = pq.read_table(path)
    labels = t["beam_labels"].to_pylist()
    labels[-1] = None
    col = t.schema.get_field_index("beam_labels")
    pq.write_table(t.set_column(col, "beam_labels", pa.array(labels, pa.list_(pa.int32()))), path)
    with pytest.raises(InputError, match=rf"scans.parquet \(from .*\): 1 of {t.num_rows} scans have no beam labels, "
                                         rf"the first at row {t.num_rows - 1}"):
        load_discovery_inputs(folder, log)


def test_ground_truth_from_a_simulated_log(discovery_log: Path):
    gt = read_ground_truth(discovery_log)
    assert gt.scenario == "discovery" and gt.seed == 1
    objects = sorted(e for e, k in gt.kind.items() if k == "object")
    assert [gt.name[e] for e in objects] == ["recycle-bin", "big-chair", "dell-box", "garbage-can", "red-chair"]
    t = np.array([0, 17_000_000_000, 29_000_000_000], np.int64)
    p = gt.positions(t, objects[0])
    assert np.all(np.isnan(p[0])) and np.allclose(p[1:], [3.0, 6.2])   # placed at 16.5 s
    peds = [e for e, k in gt.kind.items() if k == "pedestrian"]
    assert len(peds) == 1
    legs = gt.legs(t, peds[0])
    assert np.all(np.isnan(legs[:2])) and np.all(np.isfinite(legs[2]))  # walking from 28 s
    assert gt.updates[peds[0]][3] == pytest.approx(0.06)
    with pytest.raises(InputError, match="no such file"):
        read_ground_truth(discovery_log.parent / "missing.mcap")


# ---------------------------------------------------------------------------------------------
# end to end: simulate → ingest → individuate → track → evaluate


@pytest.fixture(scope="module")
def log90(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """90 s of the discovery scenario, seed 1: objects placed at 16.5 s, a pedestrian at 28-40 s,
    two pedestrians passing each other closely at about 65 s (a merge, then a split)."""
    from simulator.scenario import simulate

    out = tmp_path_factory.mktemp("e2e") / "discovery90.mcap"
    simulate("discovery", 1, out, duration=90.0)
    return out


def test_end_to_end_discovery(log90: Path, tmp_path: Path):
    from typer.testing import CliRunner

    from opal_cli.main import app

    out = tmp_path / "report"
    r = CliRunner().invoke(app, ["evaluate", "discovery", str(log90), "--out", str(out)])
    assert r.exit_code == 0, r.output
    sec = out / "discovery"
    res = json.loads((sec / "results.json").read_text())
    work = sec / "work"
    for name in ("scans.parquet", "snapshots.parquet", "labels.parquet", "tracks.parquet", "track_relations.parquet"):
        assert (work / name).exists(), name
    for key in ("mota", "motp_m", "idf1", "id_switches", "fragmentations", "false_dynamic_rate",
                "snapshot_purity_mean", "snapshot_completeness_mean", "merges_true", "merges_found",
                "splits_found", "object_tracked_share_min", "params.delta_T", "params.min_points"):
        assert key in res, key
    assert res["scenario"] == "discovery" and res["seed"] == 1 and res["scans"] == 1080
    assert res["gt_entities"] == 8                     # 5 objects and 3 pedestrians were visible
    # the individuation separates entities well and every placed object is tracked
    assert res["snapshot_purity_mean"] >= 0.95 and res["snapshot_completeness_mean"] >= 0.9
    assert res["object_tracked_share_min"] >= 0.9 and res["mota_objects"] >= 0.9
    # the one real merge of two pedestrians (about 65 s) and the split after it are relations
    assert res["merges_true"] == 1 and res["merges_true_found"] == 1
    assert res["splits_true"] == 1 and res["splits_true_found"] == 1
    # the background model: about 2e-5 of the static readings labelled dynamic on this log (the
    # target is ≤ 1 %), and nearly every reading of an entity (0.999) labelled dynamic
    assert res["false_dynamic_rate"] < 0.002 and res["entity_dynamic_rate"] >= 0.95
    assert 0.0 < res["motp_m"] < 0.5
    # the thesis's tracker alone on the same snapshots: no fewer trackers or switches than with
    # permanence (the robot's circling brings objects back into view under new trackers)
    assert res["trackers_without_permanence"] >= res["trackers"]
    assert res["id_switches_without_permanence"] >= res["id_switches"]
    report = (sec / "report.md").read_text()
    assert "| MOTA of the pedestrians alone ≥ 0.85 |" in report and "`idf1_without_permanence`" in report
    assert "| every real merge found as a merge relation | 1.0000 | yes |" in report
    assert "Per placed object" in report and "recycle-bin" in report
    for png in ("fig_identity_timeline.png", "fig_4_1.png", "fig_4_6.png"):
        assert f"]({png})" in report and (sec / png).read_bytes()[:4] == b"\x89PNG", png
    assert res["timeline_entities"] == res["gt_entities"] and res["timeline_trackers"] >= res["gt_entities"]
    assert 0 <= res["fig_4_1_scan"] < res["scans"] and res["fig_4_6_to_s"] - res["fig_4_6_from_s"] == 10
    assert res["fig_4_6_trackers"] >= 1
    lines = r.output.splitlines()
    assert "  ok   every real merge found as a merge relation: 1.0000" in lines, r.output
    assert "  ok   every real split found as a split relation: 1.0000" in lines, r.output
    # the folder mode reads the artifacts (and finds the log from the scan table's metadata)
    res2 = run_section("discovery", work, tmp_path / "again")
    assert res2["mota"] == pytest.approx(res["mota"]) and res2["merges_true_found"] == 1
    # an existing report is refused without --force
    r = CliRunner().invoke(app, ["evaluate", "discovery", str(work), "--out", str(tmp_path / "again")])
    assert r.exit_code == 2 and "already exists" in r.output


def test_evaluate_errors(tmp_path: Path):
    with pytest.raises(InputError, match="no such file or folder"):
        run_section("discovery", tmp_path / "missing.mcap", tmp_path / "r")
    with pytest.raises(InputError, match="cannot find the log"):
        run_section("discovery", tmp_path, tmp_path / "r")


@pytest.mark.parametrize("section", ["discovery", "shapes", "classes", "actions"])
def test_a_simulated_log_in_which_nothing_appears_is_refused_before_any_work(section: str, tmp_path: Path):
    """The discovery scenario's room is empty for its first 20 s: a 5 s log has no entity to compare with."""
    from simulator.scenario import simulate

    log = tmp_path / "d.mcap"
    simulate("discovery", 1, log, duration=5.0)
    with pytest.raises(InputError, match="no object or pedestrian appears in this simulated log"):
        run_section(section, log, tmp_path / "r")
    assert not (tmp_path / "r").exists()
    with pytest.raises(InputError, match="no object or pedestrian appears"):    # the same from the reader
        read_ground_truth(log)


@pytest.mark.parametrize("section", ["discovery", "shapes", "classes", "actions"])
@pytest.mark.parametrize("name", ["leg_tracker/positive_1_sequence.bag", "ros2/demo_stationary_simple_environment"])
def test_sections_refuse_a_real_log_before_any_work(section: str, name: str, tmp_path: Path):
    # the sections compare with a simulated log's ground truth (real logs: the real section); a
    # rosbag2 folder is a log, never a folder of artifacts to write into or of logs to simulate into
    from tests.conftest import REAL

    log = REAL / name
    if not log.exists():
        pytest.skip(f"{log} not here")
    folder = log if log.is_dir() else log.parent
    before = sorted(p.name for p in folder.iterdir())
    # actions too: `opal learn-actions` reads a ROS log's velocity commands, but the section judges
    # adequacy against the simulator's physics
    with pytest.raises(InputError, match="not a simulated one") as err:
        run_section(section, log, tmp_path / "r")
    assert str(log) in str(err.value)
    assert sorted(p.name for p in folder.iterdir()) == before
    assert not any((tmp_path / "r").rglob("*.parquet"))


def test_identity_ties_go_to_the_smaller_label_and_purity_counts_static_snapshots():
    """One scan: entity 1 on beams 0-1, entity 2 on beams 2-4, static 5-9, beam 9 read no return.
    A = beams 0-3 (1, 1, 2, 2): a tie, identity 1; B = beams 4-5 (2, 0): a tie, identity 0 (the
    static world); C = beams 6-8, static and pure. Purity is over every snapshot with beams:
    (2/4 + 1/2 + 1) / 3, the entity snapshots alone 1/2. The false dynamic rate counts the static
    beams that returned (5-8; beam 9 is a no-return): beam 5 dynamic, 1/4."""
    t = scan_table([[1, 1, 2, 2, 2, 0, 0, 0, 0, 0]], ranges=5.0)
    t = t.set_column(6, "ranges", pa.array([[5.0] * 9 + [math.inf]], pa.list_(pa.float32())))
    snaps = snap_table([(0, [0, 1, 2, 3], 4.9, 0.4), (0, [4, 5], 4.6, 2.2), (0, [6, 7, 8], 3.8, 3.3)])
    gt = truth({1: ("object", [(0, 5.0, 0.2)]), 2: ("pedestrian", [(0, 4.9, 0.9)])})
    dyn = np.zeros(10, bool)
    dyn[[5, 9]] = True                     # beam 9, a no-return, is no static reading
    res, _ = discovery_figures(DiscoveryInputs(t, snaps, track_table([]), relation_table([]), gt, dyn))
    assert res["snapshots_entity"] == 1 and res["snapshots_static"] == 2
    assert res["snapshot_purity_mean"] == pytest.approx((0.5 + 0.5 + 1.0) / 3)
    assert res["snapshot_purity_mean_entity"] == pytest.approx(0.5)
    assert res["snapshot_completeness_mean"] == pytest.approx(1.0)    # A holds both of entity 1's beams
    assert res["false_dynamic_rate"] == pytest.approx(1 / 4)


def test_object_tracked_share_min_is_the_worst_object():
    # objects 1 (beams 0-2) and 2 (beams 7-9), 5 m out and 2.5 m apart (never merged), four scans:
    # object 1 tracked in all four, object 2 in one; min 1/4, mean (1 + 1/4) / 2
    labels = [[1, 1, 1, 0, 0, 0, 0, 2, 2, 2]] * 4
    rows = [(s, [0, 1, 2], 5.0, 0.5) for s in range(4)] + [(0, [7, 8, 9], 3.8, 3.9)]
    tr = [(1, s, s) for s in range(4)] + [(2, 4, 0)]
    gt = truth({1: ("object", [(0, 5.0, 0.5)]), 2: ("object", [(0, 3.8, 3.9)])})
    res, tables = discovery_figures(DiscoveryInputs(scan_table(labels, ranges=5.0), snap_table(rows),
                                                    track_table(tr), relation_table([]), gt))
    assert [r["tracked_share"] for r in tables["objects"]] == pytest.approx([1.0, 0.25])
    assert res["object_tracked_share_min"] == pytest.approx(0.25)
    assert res["object_tracked_share_mean"] == pytest.approx(0.625)


def test_a_tracker_on_an_entity_before_its_first_ground_truth_update_still_matches():
    # entity 1 is labelled in scans 0-2 but /ground_truth/objects places it from scan 1 on: the
    # identity decides, the unknown distance counts 0, so the three detections are three matches
    labels = [[1, 1, 1, 0]] * 3
    rows = [(s, [0, 1, 2], 1.0, 0.1) for s in range(3)]
    gt = truth({1: ("object", [(T, 1.0, 0.0)])})
    res, _ = discovery_figures(DiscoveryInputs(scan_table(labels), snap_table(rows),
                                               track_table([(1, s, s) for s in range(3)]), relation_table([]), gt))
    assert res["matches"] == 3 and res["misses"] == 0 and res["false_positives"] == 0
    assert res["mota"] == pytest.approx(1.0) and res["motp_m"] == pytest.approx((0 + 0.1 + 0.1) / 3)


def test_discovery_targets_at_their_thresholds_and_unmeasured():
    from stages.evaluate import target_status

    # a figure equal to its threshold meets it; NaN is not measured (None), not "not met"; one of two
    # real merges found does not meet "every real merge found"; no real split: not measured
    # the pedestrians' own MOTA (0.84) fails where the pooled one would not
    status = target_status({"false_dynamic_rate": 0.01, "snapshot_purity_mean": 0.95, "mota": math.nan,
                            "mota_pedestrians": 0.84, "object_tracked_share_min": 0.89, "merges_true": 2,
                            "merges_true_found": 1, "splits_true": 0, "splits_true_found": 0})
    assert [ok for _, _, ok in status] == [True, True, None, False, False, False, None]
    assert status[3][0] == "MOTA of the pedestrians alone ≥ 0.85"
    assert status[5][1] == pytest.approx(0.5) and math.isnan(status[6][1])


def pair_in_contact(labels: list[list[int]], tr: list[list[tuple[int, list[int]]]],
                    rel: list[tuple[str, int, int, int]]) -> tuple[dict, dict]:
    """Pedestrians 3 (beams 0-2) and 4 (beams 6-8), twelve scans: 4's legs 2 m from 3's, then
    0.6, 0.3, 0.3, 0.6 m (scans 4-7), then 2 m again. Leg radius 0.06, so the surface gap is the
    centre distance less 0.12: 0.48 < δ_I at scans 4 and 7, an episode 0.4-0.7 s, its least gap 0.18.
    ``tr``: per scan, its (tracker, beams) snapshots; context 0.3 s (three scans), no bridging."""
    xb = [2.0] * 4 + [0.6, 0.3, 0.3, 0.6] + [2.0] * 4
    n = len(xb)
    gt = truth({3: ("pedestrian", [(s * T, 0.0, 0.05) for s in range(n)]),
                4: ("pedestrian", [(s * T, xb[s], 0.05) for s in range(n)])},
               legs={3: [[(0.0, 0.0), (0.0, 0.1)]] * n, 4: [[(x, 0.0), (x, 0.1)] for x in xb]})
    rows, trs = [], []
    for s, held in enumerate(tr):
        for k, b in held:
            trs.append((k, len(rows), s))
            rows.append((s, b, 0.0, 0.05))
    inp = DiscoveryInputs(scan_table(labels), snap_table(rows), track_table(trs), relation_table(rel), gt)
    return discovery_figures(inp, EvalParams(context_s=0.3, bridge_s=0.0))


SEEN = [[3, 3, 3, 0, 0, 0, 4, 4, 4, 0]] * 12
APART = [(1, [0, 1, 2]), (2, [6, 7, 8])]
AFTER = [(6, [0, 1, 2]), (7, [6, 7, 8])]


def test_merge_and_split_relations_within_the_context_of_the_episode_are_found():
    # trackers 1 and 2 merge into 5 at scan 2, two scans before the legs come within δ_I (inside the
    # 0.3 s before the episode); 5 splits into 6 and 7 at scan 6, a scan before the episode ends
    tr = [APART] * 2 + [[(5, [0, 1, 2, 6, 7, 8])]] * 4 + [AFTER] * 6
    rel = [("merge", 1, 5, 2 * T), ("merge", 2, 5, 2 * T), ("split", 5, 6, 6 * T), ("split", 5, 7, 6 * T)]
    res, tables = pair_in_contact(SEEN, tr, rel)
    assert res["merges_true"] == 1 and res["merges_true_found"] == 1
    assert res["splits_true"] == 1 and res["splits_true_found"] == 1
    row = tables["merges"][0]
    assert (row["start_s"], row["end_s"]) == pytest.approx((0.4, 0.7)) and row["min_gap_m"] == pytest.approx(0.18)
    # tracker 1 absorbs tracker 2 at scan 4; its merged snapshot is mostly 4's readings (identity 4),
    # but its identity before the merge (3) names the other pedestrian: found
    tr = [APART] * 4 + [[(1, [0, 1, 6, 7, 8])]] * 2 + [AFTER] * 6
    res, _ = pair_in_contact(SEEN, tr, [("merge", 2, 1, 4 * T)])
    assert res["merges_true"] == 1 and res["merges_true_found"] == 1


def test_close_pedestrians_are_a_real_merge_only_when_seen_apart_just_before_and_one_seen_during():
    tr = [APART] * 12
    # neither pedestrian is visible during the episode (scans 4-7): no real merge, no real split
    hidden = [[0] * 10 if 4 <= s <= 7 else SEEN[s] for s in range(12)]
    res, tables = pair_in_contact(hidden, tr, [])
    assert res["merges_true"] == 0 and res["splits_true"] == 0 and tables["merges"] == []
    # both visible at scan 0 only, pedestrian 4 hidden in the three scans (0.3 s) before the episode:
    # not a real merge; both visible after it: a real split
    late = [[3, 3, 3, 0, 0, 0, 0, 0, 0, 0] if 1 <= s <= 3 else SEEN[s] for s in range(12)]
    res, tables = pair_in_contact(late, tr, [])
    assert res["merges_true"] == 0 and res["splits_true"] == 1 and tables["merges"][0]["merge"] == "-"


def test_a_section_cut_short_leaves_its_report_folder_as_it_was(discovery_log: Path, tmp_path: Path, monkeypatch):
    """A section interrupted after its figures and before its report: the figures it wrote are removed;
    with --force the report, results and figures it was replacing are put back (not half old, half new)."""
    import json

    import stages.evaluate as ev_mod

    out, sec = tmp_path / "r", tmp_path / "r" / "discovery"
    real_write = ev_mod.write_report

    def cut(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev_mod, "write_report", cut)
    with pytest.raises(KeyboardInterrupt):
        ev_mod.SECTIONS["discovery"](discovery_log, out)
    assert sec.is_dir() and not [q.name for q in sec.iterdir() if q.is_file()]      # the work folder stays
    monkeypatch.setattr(ev_mod, "write_report", real_write)
    ev_mod.SECTIONS["discovery"](discovery_log, out)
    (sec / "fig_identity_timeline.png").write_bytes(b"the earlier figure")    # told apart from a redraw
    files = {q.name: q.read_bytes() for q in sec.iterdir() if q.is_file()}
    assert {"report.md", "results.json", "fig_identity_timeline.png"} <= set(files)
    monkeypatch.setattr(ev_mod, "write_report", cut)
    with pytest.raises(KeyboardInterrupt):
        ev_mod.SECTIONS["discovery"](discovery_log, out, force=True)
    assert {q.name: q.read_bytes() for q in sec.iterdir() if q.is_file()} == files
    assert not [q for q in sec.iterdir() if q.name.startswith(".previous")]
    assert json.loads(files["results.json"])["scenario"] == "discovery"


def test_figures_without_permanence_score_the_thesis_trackers_on_the_same_snapshots(tmp_path: Path):
    """One object seen in six scans: the tracks as made (one tracker) and the thesis's tracker alone
    (a new tracker after scan 2, as an object back in view gets without permanence): one switch, two
    trackers and IDF1 1/2 for the latter, the published figures unchanged. With permanence off in the
    parameters that made the tracks there is nothing to re-track."""
    from stages.evaluate import tracks_without_permanence

    labels = [[1, 1, 1, 0]] * 6
    snaps = snap_table([(s, [0, 1, 2], 0.0, 0.0) for s in range(6)])
    gt = truth({1: ("object", [(0, 0.0, 0.0)])})
    made = track_table([(1, s, s) for s in range(6)])
    alone = track_table([(1 if s < 3 else 2, s, s) for s in range(6)])
    inp = DiscoveryInputs(scan_table(labels), snaps, made, relation_table([]), gt, tracks_without_permanence=alone)
    res, _ = discovery_figures(inp, EvalParams())
    assert res["id_switches"] == 0 and res["idf1"] == pytest.approx(1.0) and res["trackers"] == 1
    assert res["id_switches_without_permanence"] == 1 and res["trackers_without_permanence"] == 2
    assert res["idf1_without_permanence"] == pytest.approx(0.5) and res["mota_without_permanence"] == pytest.approx(
        1 - 1 / 6)
    inp.tracks_without_permanence = None
    assert "idf1_without_permanence" not in discovery_figures(inp, EvalParams())[0]
    assert tracks_without_permanence(tmp_path, {"permanence": False}) is None


def test_the_section_says_how_the_poses_were_ingested(discovery_log: Path, tmp_path: Path):
    from stages.evaluate import evaluate_discovery
    from stages.ingest import IngestParams

    plain = evaluate_discovery(discovery_log, tmp_path / "a", work=tmp_path / "wa")
    refined = evaluate_discovery(discovery_log, tmp_path / "b", work=tmp_path / "wb",
                                 ingest=IngestParams(refine_poses="map"))
    assert plain["ingest.refine_poses"] == "none" and refined["ingest.refine_poses"] == "map"
    assert "| `ingest.refine_poses` | map (the scan table's poses: refined against a map of the log's scans) |" in (
        tmp_path / "b" / "discovery" / "report.md").read_text()
    import pyarrow.parquet as pq

    xa, xb = (pq.read_table(tmp_path / w / "scans.parquet", columns=["pose_x"])["pose_x"].to_numpy()
              for w in ("wa", "wb"))
    assert np.median(np.abs(xa - xb)) > 0.005        # the section ran on the refined poses
