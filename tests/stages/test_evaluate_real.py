"""The ``real`` evaluation section (stages/evaluate_real.py) on the shared real logs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from stages import evaluate_real as er
from stages.evaluate import SECTIONS

DATA = er.DEFAULT_DATA


def _need_data() -> None:
    if not (DATA / er.POSITIVE_SEQ).exists() or not (DATA / er.POSITIVE_ANN).exists():
        pytest.skip(f"the shared real-data folder {DATA} is missing")


def test_section_registered() -> None:
    assert SECTIONS["real"] is er.evaluate_real


def test_the_default_data_folder_is_written_without_dot_dot() -> None:
    # the report and results.json name it: the repository's sibling `shared`, not `REPO/../shared`
    if os.environ.get("OPAL_REAL_DATA"):
        assert DATA == Path(os.environ["OPAL_REAL_DATA"])
    else:
        assert ".." not in DATA.parts and DATA.parent.parent.parent == er.REPO.parent


def test_the_default_data_folder_from_the_environment(tmp_path: Path) -> None:
    """$OPAL_REAL_DATA names the folder an installed opal reads without DIR (the reproduction's real
    section); one that is missing is refused before anything runs, with a line naming it."""
    import subprocess
    import sys

    missing = tmp_path / "no-real-data"
    env = {**os.environ, "OPAL_REAL_DATA": str(missing)}
    r = subprocess.run([sys.executable, "-m", "opal_cli.main", "evaluate", "--quick", "--sections", "real",
                        "--out", str(tmp_path / "r")], capture_output=True, text=True, env=env, cwd=tmp_path,
                       timeout=120)
    assert r.returncode == 2 and r.stderr == (f"opal: error: $OPAL_REAL_DATA = {missing}: no such folder (the real "
                                              "section's data; unset it to skip the section)\n"), r.stderr
    assert not (tmp_path / "r").exists()
    # with the data folder as OUT (read-only), the report goes to reports/real in the working directory
    assert er._report_dir(tmp_path, tmp_path) == Path("reports") / "real"



def test_a_folder_that_is_not_the_real_data_folder_is_named_before_any_work(tmp_path: Path) -> None:
    from stages.errors import InputError

    log = tmp_path / "intel.log"
    log.write_text("FLASER 0\n")
    with pytest.raises(InputError, match=r"intel.log: a file, not a folder \(the real section reads"):
        er.evaluate_real(log, tmp_path / "r1")
    (tmp_path / "leg_tracker").mkdir()
    (tmp_path / er.POSITIVE_SEQ).write_bytes(b"")
    # each chosen part's logs are looked for: here the annotated bag is missing, the rest not read
    with pytest.raises(InputError, match=r"not the real-data folder \(no leg_tracker/positive_1_annotated.bag;"):
        er.evaluate_real(tmp_path, tmp_path / "r2", parts=("positive1",))
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()

def test_match_scans_by_ranges_small() -> None:
    seq = [np.array([1.0, 2.0], np.float32), np.array([1.0, np.inf], np.float32), np.array([3.0, 3.0], np.float32)]
    ann = [np.array([3.0, 3.0], np.float32), np.array([1.0, np.inf], np.float32), np.array([9.0, 9.0], np.float32)]
    assert er.match_scans(ann, seq).tolist() == [2, 1, -1]
    # two identical sequence scans (a laser seeing nothing move): the first is the match
    assert er.match_scans(ann[:1], seq + [seq[2].copy()]).tolist() == [2]


def test_annotated_scans_all_match() -> None:
    _need_data()
    ranges, legs = er.read_annotations(DATA / er.POSITIVE_ANN)
    seq = er.read_bag_ranges(DATA / er.POSITIVE_SEQ, "right_scan")
    assert len(seq) == 400 and len(ranges) == 197
    idx = er.match_scans(ranges, seq)
    assert (idx >= 0).sum() == 197
    assert len(np.unique(idx)) == 197
    assert all(1 <= len(lg) <= 4 for lg in legs)


def test_a_damaged_annotated_bag_is_one_line_naming_it(tmp_path: Path) -> None:
    from stages.errors import InputError

    _need_data()
    good = (DATA / er.POSITIVE_ANN).read_bytes()
    cases = {"empty.bag": (b"", "not a readable ROS 1 bag"),
             "cut.bag": (good[:5000], "not a readable ROS 1 bag"),
             "text.bag": (b"a README, not a bag\n" * 50, "not a readable ROS 1 bag"),
             "sequence.bag": ((DATA / er.POSITIVE_SEQ).read_bytes(),
                              r"not the annotated bag: it lacks /training_scan \(sensor_msgs/msg/LaserScan\)")}
    for name, (data, why) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match=f"{name}: {why}") as info:
            er.read_annotations(tmp_path / name)
        assert "\n" not in str(info.value)
    (tmp_path / "dir.bag").mkdir()
    with pytest.raises(InputError, match="dir.bag: a folder, not the annotated bag"):
        er.read_annotations(tmp_path / "dir.bag")


def test_person_scores_hand_built() -> None:
    # person in 3 scored scans (scan 5, 6, 7) and one unmatched annotation
    person = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [0.0, 0.0]])
    scan_of = np.array([5, 6, 7, -1])
    # scan 5: a snapshot 0.3 m away (hit, tracker 1) and one 2 m away (false);
    # scan 6: only a snapshot 0.6 m away (miss, false); scan 7: 0.5 m exactly (hit, tracker 2)
    snap_scan = np.array([5, 5, 6, 7, 9])
    snap_xy = np.array([[1.3, 0.0], [1.0, 2.0], [2.0, 0.6], [3.0, 0.5], [0.0, 0.0]])
    snap_tr = np.array([1, 3, 1, 2, 4])
    sc = er.person_scores(person, scan_of, snap_scan, snap_xy, snap_tr, gate=0.5)
    assert sc["scored_scans"] == 3
    assert sc["recall"] == pytest.approx(2 / 3)
    assert sc["false_tracked_per_scan"] == pytest.approx(2 / 3)
    assert sc["person_trackers"] == 2 and sc["trackers"] == [1, 2]
    assert sc["nearest"][:3] == pytest.approx([0.3, 0.6, 0.5])


def test_people_of_groups_legs_by_pairing_distance() -> None:
    one = er.people_of(np.array([[1.0, 0.0], [1.3, 0.2]]))
    assert one.shape == (1, 2) and one[0] == pytest.approx([1.15, 0.1])
    two = er.people_of(np.array([[1.0, 0.0], [1.3, 0.0], [3.0, 0.0], [3.2, 0.1]]))
    assert sorted(map(tuple, np.round(two, 3))) == [(1.15, 0.0), (3.1, 0.05)]
    # single linkage: a chain of legs each within 0.8 m of the next is one person
    assert len(er.people_of(np.array([[0.0, 0.0], [0.7, 0.0], [1.4, 0.0]]))) == 1
    # "nearer than" 0.8 m: legs exactly 0.8 m apart are two people
    assert len(er.people_of(np.array([[0.0, 0.0], [0.8, 0.0]]))) == 2
    assert er.people_of(np.zeros((0, 2))).shape == (0, 2)


def test_person_scores_with_two_people_in_a_scan() -> None:
    people = [np.array([[1.0, 0.0], [4.0, 0.0]]), np.array([[1.0, 0.0]])]
    scan_of = np.array([3, 4])
    # scan 3: snapshots on both people and one between them (false); scan 4: on the person
    sc = er.person_scores(people, scan_of, np.array([3, 3, 3, 4]),
                          np.array([[1.1, 0.0], [4.2, 0.0], [2.5, 0.0], [1.0, 0.3]]), np.array([1, 2, 5, 1]))
    assert sc["scored_scans"] == 2 and sc["scored_people"] == 3
    assert sc["recall"] == pytest.approx(1.0) and sc["hit"].tolist() == [True, True]
    assert sc["false_tracked_per_scan"] == pytest.approx(0.5)
    assert sc["trackers"] == [1, 2]
    # only the snapshot between them: neither person covered
    sc = er.person_scores(people[:1], scan_of[:1], np.array([3]), np.array([[2.5, 0.0]]), np.array([5]))
    assert sc["recall"] == 0.0 and sc["false_tracked_per_scan"] == 1.0 and sc["nearest"][0] == pytest.approx(1.5)
    # only the first of two people covered: recall 1/2, the scan not hit, and its nearest distance is
    # the uncovered person's (2.9 m to the snapshot at (1.1, 0)), the largest over its people
    sc = er.person_scores(people[:1], scan_of[:1], np.array([3]), np.array([[1.1, 0.0]]), np.array([1]))
    assert sc["recall"] == 0.5 and sc["hit"].tolist() == [False] and sc["nearest"][0] == pytest.approx(2.9)
    # a scan without people is not scored
    sc = er.person_scores([np.zeros((0, 2))], np.array([3]), np.array([3]), np.array([[0.0, 0.0]]), np.array([1]))
    assert sc["scored_scans"] == 0 and np.isnan(sc["recall"])


def test_stationary_profile() -> None:
    p = er.stationary_params()
    assert p.rim and p.rim_width == 1 and p.l_free == pytest.approx(-0.75) and not p.hindsight
    from stages.discovery_params import logit
    # two passes make a cell unoccupied, and a cell hit as often as crossed stays occupied
    assert 2 * p.l_free < logit(p.p_free) < p.l_free and -p.l_free < p.l_occ


def test_positive1_part(tmp_path: Path) -> None:
    _need_data()
    with pytest.warns(UserWarning, match=r"positive_1_sequence.bag: 50,337 bad readings \(16.4 % of 307,200; "
                                          r"50,073 below range_min; 264 NaN or negative\): read as no return"):
        res = er.evaluate_real(DATA, tmp_path, parts=("positive1",))   # ingest's warnings are said here too
    for k in ("positive1_recall", "positive1_false_tracked_per_scan", "positive1_person_trackers",
              "positive1_hindsight_recall", "positive1_thesis_recall", "positive1_recall_legs_mean",
              "positive1_misses_not_dynamic"):
        assert k in res
    assert res["positive1_matched_scans"] == 197
    assert res["positive1_annotated_people"] == 207 and res["positive1_two_person_scans"] == 10
    # the target, online, with the fixed-laser profile
    assert res["positive1_recall"] >= 0.9
    assert res["positive1_hindsight_recall"] >= 0.9
    assert res["positive1_first_hit_scan"] == res["positive1_annotated_first_scan"] == 2
    # measured with the fixed-laser profile: 0.71 false tracked snapshots per scan, 6 trackers on the
    # person, recall 0.93 with the thesis's values and 0.94 at the mean of all legs, 7 misses, every one
    # with no dynamic reading of the legs
    assert res["positive1_false_tracked_per_scan"] < 1.0
    assert 1 <= res["positive1_person_trackers"] <= 10
    assert res["positive1_thesis_recall"] >= 0.85
    assert res["positive1_recall_legs_mean"] >= 0.88
    misses = round(res["positive1_annotated_people"] * (1 - res["positive1_recall"]))
    causes = sum(res[f"positive1_misses_{c}"] for c in ("no_readings", "not_dynamic", "snapshot_off", "not_tracked"))
    assert causes == misses <= 15 and res["positive1_misses_not_dynamic"] <= 15
    # a segmenter with no background model finds the people as often (recall says little alone), at many
    # times the false snapshots (measured: 0.966 at 17.3 per scan against 0.71); a 0.2 m gate keeps
    # most hits (0.947: annotated legs lie about 1 cm from a reading), people are annotated 0.7-5 m away
    assert res["positive1_baseline_recall"] >= res["positive1_recall"] - 0.02
    assert res["positive1_baseline_false_per_scan"] > 10 * res["positive1_false_tracked_per_scan"]
    assert 0.9 <= res["positive1_recall_tight_gate"] <= res["positive1_recall"]
    assert 0.5 < res["positive1_annotated_range_min_m"] < res["positive1_annotated_range_max_m"] < 5.5
    # a person's cells end free: few dynamic readings end in the final grid's occupied cells (0.079)
    assert 0.0 < res["positive1_dynamic_on_final_map_share"] < 0.2
    # the bag's Hokuyo codes below range_min (and -inf), 16.4 % of its readings: read as no return they
    # clear the floor the people walk, discarded they do not (measured: recall 0.754 at 0.244 false
    # per scan, against 0.966 at 0.71)
    assert res["positive1_bad_reading_share"] == res["positive1_no_reading_bad_reading_share"] \
        == pytest.approx(50337 / 307200)
    assert res["positive1_no_reading_recall"] < res["positive1_recall"] - 0.1
    assert res["positive1_no_reading_false_tracked_per_scan"] < 0.5 * res["positive1_false_tracked_per_scan"]
    out = json.loads((tmp_path / "real" / "results.json").read_text())
    assert out["positive1_recall"] == pytest.approx(res["positive1_recall"])
    assert (tmp_path / "real" / "report.md").read_text().startswith("# Discovery on real logs")


def test_miss_causes_on_a_hand_built_scan(tmp_path: Path) -> None:
    """One scan from the origin, four beams at 0, π/2, π and 3π/2 rad; one leg per person. A at (1, 0):
    its beam reads static (not_dynamic); B at (0, 2): dynamic, no snapshot within the gate
    (snapshot_off); C at (−1, 0): dynamic, an untracked snapshot on it (not_tracked); D at (0, −3): its
    beam has no return (no_readings); E at (3, 3) has a tracked snapshot: no miss. Each person's
    readings are those near their own legs only (A's are not B's or C's dynamic ones)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from stages.background import DYNAMIC, NO_RETURN, STATIC

    pq.write_table(pa.table({"pose_x": [0.0], "pose_y": [0.0], "pose_theta": [0.0], "angle_min": [0.0],
                             "angle_increment": [np.pi / 2],
                             "ranges": pa.array([[1.0, 2.0, 1.0, np.inf]], pa.list_(pa.float32()))}),
                   tmp_path / "scans.parquet")
    pq.write_table(pa.table({"labels": pa.array([[STATIC, DYNAMIC, DYNAMIC, NO_RETURN]], pa.list_(pa.int8()))}),
                   tmp_path / "labels.parquet")
    legs = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0], [0.0, -3.0], [3.0, 3.0]])
    people = [er.people_of(legs)]
    out = er.miss_causes(tmp_path, people, [legs], np.array([0]), np.array([0]), np.array([[3.0, 3.0]]),
                         np.array([0, 0]), np.array([[-1.0, 0.0], [3.0, 3.0]]))
    assert [(m["x"], m["y"], m["cause"]) for m in out] == [
        (1.0, 0.0, "not_dynamic"), (0.0, 2.0, "snapshot_off"), (-1.0, 0.0, "not_tracked"), (0.0, -3.0, "no_readings")]
    assert [(m["legs"], m["static"], m["dynamic"]) for m in out] == [(1, 1, 0), (1, 0, 1), (1, 0, 1), (1, 0, 0)]


def test_dynamic_share_counts_readings_with_a_return(tmp_path: Path) -> None:
    # positive_1 has 50,337 bad readings (264 NaN or negative, the rest below range_min; read as no return):
    # they are no readings, so the dynamic share's denominator is the labels that are not NO_RETURN
    import pyarrow.parquet as pq

    from stages.background import DYNAMIC, NO_RETURN
    from stages.ingest import IngestParams

    _need_data()
    with pytest.warns(UserWarning, match="50,073 below range_min; 264 NaN or negative"):
        r = er.run_stages(DATA / er.POSITIVE_SEQ, tmp_path, er.stationary_params(),
                          IngestParams(scan_topic="right_scan", pose="static:0,0,0"))
    lab = pq.read_table(tmp_path / "labels.parquet")["labels"].combine_chunks().values.to_numpy(zero_copy_only=False)
    assert r["readings"] == int((lab != NO_RETURN).sum()) <= len(lab) - 50337
    assert r["bad_reading_share"] == pytest.approx(50337 / len(lab))
    assert r["dynamic_readings"] == int((lab == DYNAMIC).sum()) > 0
    assert r["dynamic_share"] == pytest.approx(r["dynamic_readings"] / r["readings"])
