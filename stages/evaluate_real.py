"""The ``real`` evaluation section: the discovery stages on real laser logs (no simulator).

``opal evaluate real DIR`` (DIR = the real-data folder, ``/work/shared/data/real`` laid out as its
README says; default ``$OPAL_REAL_DATA``, else ``REPO/../shared/data/real``) runs ingest →
individuate → track on the logs below. Parameters: ``--params`` for every log if given; else the
fixed-laser profile ``data/params/stationary.toml`` (:func:`stationary_params`) for the leg_tracker
logs, whose laser does not move, and the thesis's values (:func:`thesis_params`) for the moving
robots' CARMEN logs.

* ``leg_tracker/positive_1_sequence.bag`` (``right_scan``, stationary laser: ``static:0,0,0``),
  scored against the hand annotations of ``positive_1_annotated.bag``: each ``/training_scan``
  is an exact copy of a sequence scan (its timestamps were rewritten), so it is matched to the
  sequence scan with identical ranges; the ``/leg_cluster_positions`` PoseArray recorded just
  before it (the i-th PoseArray belongs to the i-th annotated scan) gives the legs in the laser
  frame, which is the map frame of a laser at the identity pose. The legs of a scan are grouped
  into *people* (:func:`people_of`: legs nearer than :data:`LEG_PAIRING_M`, 0.8 m, belong to one
  person, leg_tracker's own pairing distance); a person is the mean of their legs. (Ten scans hold
  a second person; the issue's "mean of the annotated legs" is this wherever one person is
  annotated, and its literal reading is reported beside, ``recall_legs_mean``.)

  - *recall*: the share of annotated people (one per person per annotated scan) with a *tracked*
    snapshot (one that belongs to a tracker in ``tracks.parquet``) whose centre lies within
    ``gate`` (0.5 m) of them;
  - *false tracked snapshots per scan*: the tracked snapshots of the annotated scans farther than
    ``gate`` from every person of their scan, divided by the number of annotated scans;
  - *person trackers*: the distinct trackers holding a snapshot within ``gate`` of a person;
  - *misses* by cause (:func:`miss_causes`): the legs' readings not dynamic, a snapshot but no
    tracker, dynamic readings but no snapshot centre within the gate.

  The thesis's labelling is online: a reading is dynamic only where the grid has already seen the
  cell unoccupied, so a stationary laser can call the person dynamic only where the person has
  been seen through before. The hindsight labelling (``hindsight = true``: every reading labelled
  with the final grid) is run as a named alternative and reported beside the online one, and so
  are the thesis's values and the project's defaults.
* ``leg_tracker/demo_stationary_simple_environment.bag`` and its rosbag2 twin
  ``ros2/demo_stationary_simple_environment/`` (``/scan``, ``static:0,0,0``): scans, snapshots,
  trackers and the dynamic share of each, and whether the scan, label, snapshot and track tables
  are identical (data only; the metadata names different source files).
* ``carmen/freiburg-079-corrected.log.gz`` and ``carmen/intel-corrected.log.gz`` (corrected
  poses): the dynamic share, the trackers, Fig. 4.1 for the scan with the most tracked readings
  and Fig. 4.6 for the 10 s window with the most tracked snapshots.

*Dynamic share*: readings labelled dynamic among the readings with a return.

Writes ``OUT/real/report.md``, ``OUT/real/results.json`` (flat) and the PNGs; the stages'
artifacts go to ``OUT/real/work/<log>/``. When ``OUT`` is the (read-only) data folder itself,
the report goes to ``reports/real`` in the working directory instead.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from .artifacts import artifact_file, atomic_path, check_destination, make_folder, write_results_json
from .data_files import DATA_DIR
from .errors import InputError
from .evaluate import section
from .track import tracked_snapshots

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("OPAL_REAL_DATA") or REPO.parent / "shared" / "data" / "real")
"""The real-data folder the section and the reproduction read without DIR: ``$OPAL_REAL_DATA`` if set
(an installed opal has no ``../shared`` beside it), else the one beside the repository."""
GATE_M = 0.5
TIGHT_GATE_M = 0.2
"""m: recall is also given at this gate. The 0.5 m gate forgives a frame error of 0.3 m or 5°
(recall 0.952-0.976 with the annotations so moved, as a review measured); annotated legs lie a median
1.3 cm from a reading of their scan, so a tight gate tells a right frame from a wrong one."""
LEG_PAIRING_M = 0.8
"""m: two annotated legs of one scan belong to one person when nearer than this (single linkage).
It is leg_tracker's own ``max_leg_pairing_dist`` (default 0.8 m, "the maximum distance between a
pair of legs for them to be considered as belonging to the same individual"), the package whose
training annotations these are. In positive_1 the legs of one person lie at most 0.42 m apart; in
sequence scans 368–377 a second person is annotated 1.2–3.0 m from the first."""
WINDOW_S = 10.0

POSITIVE_SEQ = "leg_tracker/positive_1_sequence.bag"
POSITIVE_ANN = "leg_tracker/positive_1_annotated.bag"
DEMO_ROS1 = "leg_tracker/demo_stationary_simple_environment.bag"
DEMO_ROS2 = "ros2/demo_stationary_simple_environment"
CARMEN = {"freiburg": "carmen/freiburg-079-corrected.log.gz", "intel": "carmen/intel-corrected.log.gz"}


def _section_logs(parts: Sequence[str]) -> list[str]:
    """The logs (paths in the real-data folder) the chosen ``parts`` read."""
    need = {"positive1": [POSITIVE_SEQ, POSITIVE_ANN], "demo": [DEMO_ROS1, DEMO_ROS2]}
    return [lg for part in parts for lg in need.get(part, [CARMEN[part]] if part in CARMEN else [])]


# ---------------------------------------------------------------------------------------------
# annotations


def _stamp(m: Any) -> int:
    return int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)


def read_bag_ranges(bag: str | Path, topic: str) -> list[np.ndarray]:
    """The ranges (float32) of every LaserScan on ``topic`` of a ROS 1 bag, in bag order."""
    from rosbags.rosbag1 import Reader

    from .readers.ros1 import laserscan_ros1

    out: list[np.ndarray] = []
    with Reader(Path(bag)) as r:
        conns = [c for c in r.connections if c.topic == topic]
        if not conns:
            raise InputError(f"{bag}: no topic {topic!r}")
        for _c, _t, raw in r.messages(connections=conns):
            out.append(np.array(laserscan_ros1(raw)[6], dtype=np.float32))
    return out


def read_annotations(bag: str | Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """``(ranges, legs)`` of the annotated bag: per ``/training_scan`` its ranges (float32) and the
    (K, 2) leg positions of the ``/leg_cluster_positions`` PoseArray paired with it (the i-th of
    each topic in bag order: each PoseArray is recorded just before its scan)."""
    from rosbags.typesys import Stores, get_typestore

    from .readers.ros1 import bag_index, laserscan_ros1

    ts = get_typestore(Stores.ROS1_NOETIC)
    ranges: list[np.ndarray] = []
    legs: list[np.ndarray] = []
    if not Path(bag).is_file():
        raise InputError(f"{bag}: {'a folder' if Path(bag).is_dir() else 'no such file'}, not the annotated bag")
    want = {"/training_scan": "sensor_msgs/msg/LaserScan", "/leg_cluster_positions": "geometry_msgs/msg/PoseArray"}
    with bag_index(Path(bag)) as (r, why):
        if r is None:
            raise InputError(f"{bag}: not a readable ROS 1 bag ({why})")
        have = {c.topic: c.msgtype for c in r.connections}
        wrong = [f"{t} ({m})" for t, m in want.items() if have.get(t) != m]
        if wrong:
            raise InputError(f"{bag}: not the annotated bag: it lacks {', '.join(wrong)}; its topics: "
                             f"{', '.join(f'{t} ({m})' for t, m in sorted(have.items())) or 'none'}")
        conns = [c for c in r.connections if c.topic in want]
        try:
            for c, _t, raw in r.messages(connections=conns):
                if c.topic == "/training_scan":
                    ranges.append(np.array(laserscan_ros1(raw)[6], dtype=np.float32))
                else:
                    m = ts.deserialize_ros1(raw, c.msgtype)
                    legs.append(np.array([(p.position.x, p.position.y) for p in m.poses], dtype=np.float64
                                         ).reshape(-1, 2))
        except InputError:
            raise
        except Exception as err:  # noqa: BLE001 - rosbags and the decoders raise many kinds on damaged data
            raise InputError(f"{bag}: a message does not decode after {len(ranges) + len(legs)} "
                             f"({type(err).__name__}: {err})") from err
    if len(ranges) != len(legs):
        raise InputError(f"{bag}: {len(ranges)} annotated scans but {len(legs)} leg annotations")
    return ranges, legs


def match_scans(annotated: list[np.ndarray], sequence: list[np.ndarray]) -> np.ndarray:
    """For each annotated scan, the index of the sequence scan with bit-identical ranges (−1: none;
    the first such scan when several are identical)."""
    first: dict[bytes, int] = {}
    for i, r in enumerate(sequence):
        first.setdefault(np.ascontiguousarray(r, dtype=np.float32).tobytes(), i)
    return np.array([first.get(np.ascontiguousarray(r, dtype=np.float32).tobytes(), -1) for r in annotated],
                    dtype=np.int64)


def people_of(legs: np.ndarray, pairing: float = LEG_PAIRING_M) -> np.ndarray:
    """The people (K, 2) of one scan's annotated legs (L, 2): the legs are grouped by single linkage
    (two legs nearer than ``pairing`` belong to one person) and each person is the mean of its legs.
    No legs: no people."""
    legs = np.asarray(legs, dtype=np.float64).reshape(-1, 2)
    n = len(legs)
    group = np.arange(n)
    for i in range(n):
        for j in range(i + 1, n):
            if math.hypot(*(legs[i] - legs[j])) < pairing and group[i] != group[j]:
                group[group == group[j]] = group[i]
    return np.array([legs[group == g].mean(axis=0) for g in np.unique(group)]).reshape(-1, 2)


def person_scores(people: Any, scan_of: np.ndarray, snap_scan: np.ndarray, snap_xy: np.ndarray,
                  snap_tracker: np.ndarray, gate: float = GATE_M) -> dict[str, Any]:
    """Score tracked snapshots against the annotated people.

    ``people``: per annotated scan ``a`` the (K_a, 2) people in it (map frame; an (A, 2) array means
    one person per scan), ``scan_of`` (A,): its scan index (−1 unmatched: not scored; a scan with
    no person is not scored either); ``snap_scan`` (T,), ``snap_xy`` (T, 2), ``snap_tracker`` (T,):
    the tracked snapshots (scan index, centre, tracker id).

    Returns ``recall`` (the share of the scored people, one per person per scored scan, with a
    tracked snapshot within ``gate``), ``false_tracked_per_scan`` (tracked snapshots of the scored
    scans farther than ``gate`` from every person of their scan, per scored scan), ``person_trackers``
    (the distinct trackers holding a snapshot within ``gate`` of a person) and per-scan details:
    ``hit`` (every person of the scan covered), ``false``, ``nearest`` (the largest, over the scan's
    people, distance to the nearest tracked snapshot; inf when the scan has none)."""
    if isinstance(people, np.ndarray) and people.ndim == 2:
        people = [row[None, :] for row in people]
    people = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in people]
    people = [p[np.isfinite(p).all(axis=1)] for p in people]
    scan_of = np.asarray(scan_of, dtype=np.int64)
    snap_scan = np.asarray(snap_scan, dtype=np.int64)
    snap_xy = np.asarray(snap_xy, dtype=np.float64).reshape(-1, 2)
    snap_tracker = np.asarray(snap_tracker, dtype=np.int64)
    A = len(people)
    scored = np.flatnonzero((scan_of >= 0) & (np.array([len(p) for p in people], dtype=np.int64) > 0))
    hit = np.zeros(A, dtype=bool)
    false = np.zeros(A, dtype=np.int64)
    nearest = np.full(A, np.inf)
    covered = 0
    trackers: set[int] = set()
    order = np.argsort(snap_scan, kind="stable")
    ss = snap_scan[order]
    for a in scored.tolist():
        lo, hi = np.searchsorted(ss, scan_of[a], "left"), np.searchsorted(ss, scan_of[a], "right")
        k = order[lo:hi]
        if len(k) == 0:
            continue
        # d[i, j]: person i of the scan to tracked snapshot j
        d = np.hypot(snap_xy[k, 0][None, :] - people[a][:, 0:1], snap_xy[k, 1][None, :] - people[a][:, 1:2])
        near = d <= gate
        per_person = near.any(axis=1)
        covered += int(per_person.sum())
        hit[a] = bool(per_person.all())
        false[a] = int((~near.any(axis=0)).sum())
        nearest[a] = float(d.min(axis=1).max())
        trackers.update(int(t) for t in snap_tracker[k[near.any(axis=0)]].tolist())
    n = len(scored)
    n_people = int(sum(len(people[a]) for a in scored.tolist()))
    return {"scored_scans": n, "scored_people": n_people,
            "recall": covered / n_people if n_people else math.nan,
            "false_tracked_per_scan": float(false[scored].sum() / n) if n else math.nan,
            "person_trackers": len(trackers), "trackers": sorted(trackers), "hit": hit, "false": false,
            "nearest": nearest}


# ---------------------------------------------------------------------------------------------
# running the stages


def run_stages(log: Path, folder: Path, params: Any, ingest_params: Any = None) -> dict[str, Any]:
    """ingest → individuate → track into ``folder`` (overwriting); counts and the dynamic share."""
    from .background import DYNAMIC, NO_RETURN
    from .individuate import individuate
    from .ingest import ingest
    from .track import track

    make_folder(folder)
    t0 = time.perf_counter()
    rep = ingest(log, folder / artifact_file("scans"), ingest_params, force=True)   # warns of a log cut off
    individuate(folder / artifact_file("scans"), folder, params, force=True)
    track(folder, params, force=True)
    lab = pq.read_table(folder / artifact_file("labels"), columns=["labels"])["labels"].combine_chunks().values
    lab = lab.to_numpy(zero_copy_only=False)
    returns = int((lab != NO_RETURN).sum())
    tracks = pq.read_table(folder / artifact_file("tracks"), columns=["tracker_id", "snapshot_id"])
    seconds = time.perf_counter() - t0
    return {"scans": pq.ParquetFile(folder / artifact_file("scans")).metadata.num_rows,
            "readings": returns, "dynamic_readings": int((lab == DYNAMIC).sum()),
            # NaN, negative or below range_min: a laser's error codes (IngestParams.bad_reading)
            "bad_reading_share": ((rep.invalid_ranges + rep.below_range_min) / rep.readings if rep.readings
                                  else math.nan),
            "dynamic_share": float((lab == DYNAMIC).sum() / returns) if returns else math.nan,
            "dynamic_on_final_map_share": dynamic_on_final_map(folder, lab),
            "snapshots": pq.ParquetFile(folder / artifact_file("snapshots")).metadata.num_rows,
            "tracked_snapshots": tracks.num_rows,
            "trackers": int(len(np.unique(tracks["tracker_id"].to_numpy()))),
            "seconds": seconds}


def dynamic_on_final_map(folder: Path, labels: np.ndarray | None = None) -> float:
    """The share of the readings labelled dynamic whose endpoint lies in a cell the final grid holds
    occupied (log-odds > 0): structure still there at the end of the log. Without ground truth, a
    high share says the dynamic readings are mostly walls read through a pose error, not movers
    (a person's cells end free); NaN without dynamic readings. ``labels``: the flattened per-beam
    labels of ``labels.parquet`` when already read."""
    from .background import DYNAMIC
    from .individuate import read_batches, read_grid

    g = read_grid(folder / artifact_file("grid"))
    if labels is None:
        labels = pq.read_table(folder / artifact_file("labels"), columns=["labels"])["labels"].combine_chunks()
        labels = labels.values.to_numpy(zero_copy_only=False)
    occupied = (g.log_odds > 0).reshape(-1)
    on = total = start = 0
    for b, _ in read_batches(folder / artifact_file("scans"), 256):
        lab = labels[start:start + b.n_beams]
        start += b.n_beams
        dyn = (lab == DYNAMIC) & b.hit
        cell = g.spec.cell_of(b.x[dyn], b.y[dyn])
        on += int(np.count_nonzero(occupied[cell[cell >= 0]]))
        total += int(dyn.sum())
    if start != len(labels):
        raise InputError(f"{folder / artifact_file('labels')}: {len(labels)} beam labels for {start} beams of the "
                         "scan table")
    return on / total if total else math.nan


def _tables_equal(a: Path, b: Path, names: tuple[str, ...]) -> dict[str, bool]:
    out = {}
    for n in names:
        ta, tb = pq.read_table(a / n), pq.read_table(b / n)
        out[n] = bool(ta.replace_schema_metadata(None).equals(tb.replace_schema_metadata(None)))
    return out


# ---------------------------------------------------------------------------------------------
# the parts


def evaluate_positive1(data: Path, work: Path, params: Any, gate: float = GATE_M,
                       bad_reading: str = "no_return") -> dict[str, Any]:
    """The positive_1 part for one parameter set (see the module docstring); ``bad_reading`` is
    :attr:`~stages.ingest.IngestParams.bad_reading` (the bag's Hokuyo codes below range_min)."""
    from .ingest import IngestParams

    seq, ann = data / POSITIVE_SEQ, data / POSITIVE_ANN
    for p in (seq, ann):
        if not p.exists():
            raise InputError(f"{p}: no such file")
    a_ranges, legs = read_annotations(ann)      # the ground truth first: a damaged bag costs no work
    res = run_stages(seq, work, params, IngestParams(scan_topic="right_scan", pose="static:0,0,0",
                                                     bad_reading=bad_reading))
    seq_ranges = read_bag_ranges(seq, "right_scan")
    if len(seq_ranges) != res["scans"]:
        raise InputError(f"{seq}: {len(seq_ranges)} scans in the bag, {res['scans']} in the scan table")
    scan_of = match_scans(a_ranges, seq_ranges)
    people = [people_of(lg) for lg in legs]
    s_scan, s_xy, s_tr, _n = tracked_snapshots(work)
    sc = person_scores(people, scan_of, s_scan, s_xy, s_tr, gate)
    # the literal reading, one person per scan at the mean of all its annotated legs
    # (wrong where two people are annotated: their mean lies between them); reported beside
    legs_mean = np.array([lg.mean(axis=0) if len(lg) else (np.nan, np.nan) for lg in legs]).reshape(-1, 2)
    lit = person_scores(legs_mean, scan_of, s_scan, s_xy, s_tr, gate)
    # why misses happen: the person's readings labelled dynamic at all (any snapshot, tracked or not)
    snaps = pq.read_table(work / artifact_file("snapshots"), columns=["scan_index", "center_x", "center_y"])
    sn_scan = snaps["scan_index"].to_numpy()
    sn_xy = np.c_[snaps["center_x"].to_numpy(), snaps["center_y"].to_numpy()]
    any_sc = person_scores(people, scan_of, sn_scan, sn_xy, np.zeros(snaps.num_rows, dtype=np.int64), gate)
    causes = miss_causes(work, people, legs, scan_of, s_scan, s_xy, sn_scan, sn_xy, gate)
    tight = person_scores(people, scan_of, s_scan, s_xy, s_tr, min(gate, TIGHT_GATE_M))
    blind = motion_blind_scores(work, people, scan_of, params, gate)
    scored = (scan_of >= 0) & np.array([len(p) > 0 for p in people])
    matched = scan_of[scan_of >= 0]
    hit_scans = scan_of[sc["hit"] & scored]
    res.update({"annotated_scans": len(a_ranges), "matched_scans": int((scan_of >= 0).sum()),
                "annotated_first_scan": int(matched.min()) if len(matched) else -1,
                "annotated_last_scan": int(matched.max()) if len(matched) else -1,
                "first_hit_scan": int(hit_scans.min()) if len(hit_scans) else -1,
                "annotated_people": sc["scored_people"],
                "two_person_scans": int(sum(len(p) >= 2 for p, ok in zip(people, scored) if ok)),
                "recall": sc["recall"], "false_tracked_per_scan": sc["false_tracked_per_scan"],
                "person_trackers": sc["person_trackers"], "person_tracker_ids": sc["trackers"],
                "snapshot_recall": any_sc["recall"],
                "recall_legs_mean": lit["recall"], "false_tracked_per_scan_legs_mean": lit["false_tracked_per_scan"],
                "annotated_range_min_m": _people_range(people, scored, np.min),
                "annotated_range_max_m": _people_range(people, scored, np.max),
                "misses": causes, "recall_tight_gate": tight["recall"],
                "baseline_recall": blind["recall"], "baseline_false_per_scan": blind["false_tracked_per_scan"],
                "legs_per_scan_mean": float(np.mean([len(lg) for lg in legs])) if legs else math.nan})
    for c in MISS_CAUSES:
        res[f"misses_{c}"] = sum(1 for m in causes if m["cause"] == c)
    return res


def _people_range(people: list[np.ndarray], scored: np.ndarray, fn: Any) -> float:
    """``fn`` (min or max) of the scored people's distances from the laser (at the origin), m."""
    d = [np.hypot(p[:, 0], p[:, 1]) for p, ok in zip(people, scored) if ok and len(p)]
    return float(fn(np.concatenate(d))) if d else math.nan


def motion_blind_scores(work: Path, people: list[np.ndarray], scan_of: np.ndarray, params: Any,
                        gate: float = GATE_M) -> dict[str, Any]:
    """The scores of a segmenter with no background model, for reference: every return of each
    scored scan taken as dynamic, cut into snapshots as the individuation cuts dynamic readings
    (:func:`stages.individuate.snapshots_of`, δ_I), those of at least ``min_points`` readings
    counted as tracked. Recall alone does not tell it from the pipeline: its false snapshots do."""
    from .individuate import read_batches, snapshots_of

    want = np.unique(scan_of[scan_of >= 0])
    xs, ys, sc, bm = [], [], [], []
    for b, _ in read_batches(work / artifact_file("scans"), 512):
        sel = b.hit & np.isin(b.scan_index[b.scan], want)
        xs.append(b.x[sel]), ys.append(b.y[sel]), sc.append(b.scan_index[b.scan[sel]]), bm.append(b.beam[sel])
    cat = (lambda v, dt: np.concatenate(v).astype(dt) if v else np.zeros(0, dt))  # noqa: E731
    snaps = snapshots_of(cat(sc, np.int64), cat(bm, np.int32), cat(xs, np.float64), cat(ys, np.float64),
                         float(params.delta_I))
    keep = snaps.n_points >= int(params.min_points)
    return person_scores(people, scan_of, snaps.scan[keep], snaps.center[keep], np.zeros(int(keep.sum()), np.int64),
                         gate)


MISS_CAUSES = ("no_readings", "not_dynamic", "snapshot_off", "not_tracked")
"""Why an annotated person has no tracked snapshot within the gate (:func:`miss_causes`)."""

LEG_READINGS_M = 0.2
"""m: the readings of an annotated leg are the endpoints within this of its annotated position (a
leg's cross-section at the laser's height is 0.1–0.2 m across; the annotation is its cluster's
centre). Only for telling the causes of misses apart."""


def miss_causes(work: Path, people: list[np.ndarray], legs: list[np.ndarray], scan_of: np.ndarray,
                s_scan: np.ndarray, s_xy: np.ndarray, sn_scan: np.ndarray, sn_xy: np.ndarray,
                gate: float = GATE_M) -> list[dict[str, Any]]:
    """One record per annotated person with no tracked snapshot within ``gate``: the sequence scan,
    the person, the labels of the readings of its legs (within :data:`LEG_READINGS_M` of one of the
    scan's annotated legs nearer to this person than to another), the nearest snapshot and tracked
    snapshot, and the cause, the first that applies of

    * ``no_readings``: no reading near its annotated legs;
    * ``not_dynamic``: none of those readings is labelled dynamic (the background model explains
      them: cells never seen unoccupied, or rim cells around permanent ones);
    * ``snapshot_off``: some are dynamic but no snapshot's centre lies within the gate (the legs'
      readings are clustered with other dynamic readings, or split);
    * ``not_tracked``: a snapshot lies within the gate but no tracker holds it.
    """
    from .background import DYNAMIC, NEITHER, STATIC

    sc = pq.read_table(work / artifact_file("scans"), columns=["pose_x", "pose_y", "pose_theta", "angle_min",
                                                                "angle_increment", "ranges"])
    lab = pq.read_table(work / artifact_file("labels"), columns=["labels"])["labels"]
    out: list[dict[str, Any]] = []
    for a, (pp, lg) in enumerate(zip(people, legs)):
        s = int(scan_of[a])
        if s < 0 or len(pp) == 0:
            continue
        ks = np.flatnonzero(s_scan == s)
        kn = np.flatnonzero(sn_scan == s)
        for q in pp:
            dt = np.hypot(*(s_xy[ks] - q).T) if len(ks) else np.array([np.inf])
            if dt.min() <= gate:
                continue
            dn = np.hypot(*(sn_xy[kn] - q).T) if len(kn) else np.array([np.inf])
            r = np.asarray(sc["ranges"][s].as_py(), dtype=np.float64)
            th = float(sc["pose_theta"][s].as_py())
            ang = th + float(sc["angle_min"][s].as_py()) + float(sc["angle_increment"][s].as_py()) * np.arange(len(r))
            with np.errstate(invalid="ignore"):
                x = float(sc["pose_x"][s].as_py()) + r * np.cos(ang)
                y = float(sc["pose_y"][s].as_py()) + r * np.sin(ang)
            # this person's legs: the annotated legs nearer to it than to any other person of the scan
            own = [leg for leg in lg if np.argmin(np.hypot(*(pp - leg).T)) == np.argmin(np.hypot(*(pp - q).T))]
            near = np.zeros(len(r), dtype=bool)
            for leg in own:
                with np.errstate(invalid="ignore"):
                    near |= np.hypot(x - leg[0], y - leg[1]) < LEG_READINGS_M
            lb = np.asarray(lab[s].as_py(), dtype=np.int8)[near]
            counts = {"static": int((lb == STATIC).sum()), "dynamic": int((lb == DYNAMIC).sum()),
                      "neither": int((lb == NEITHER).sum())}
            if not near.any():
                cause = "no_readings"
            elif counts["dynamic"] == 0:
                cause = "not_dynamic"
            elif dn.min() > gate:
                cause = "snapshot_off"
            else:
                cause = "not_tracked"
            out.append({"scan": s, "x": float(q[0]), "y": float(q[1]), "legs": len(own), **counts,
                        "nearest_snapshot_m": float(dn.min()), "nearest_tracked_m": float(dt.min()),
                        "cause": cause})
    return out


def evaluate_demo(data: Path, work: Path, params: Any) -> dict[str, Any]:
    from .ingest import IngestParams

    ip = IngestParams(scan_topic="/scan", pose="static:0,0,0")
    r1 = run_stages(data / DEMO_ROS1, work / "demo_ros1", params, ip)
    r2 = run_stages(data / DEMO_ROS2, work / "demo_ros2", params, ip)
    eq = _tables_equal(work / "demo_ros1", work / "demo_ros2",
                       tuple(map(artifact_file, ("scans", "labels", "snapshots", "tracks"))))
    return {"ros1": r1, "ros2": r2, "equal": eq, "identical": all(eq.values())}


def evaluate_carmen(data: Path, work: Path, sec: Path, name: str, params: Any) -> dict[str, Any]:
    from .figures import busiest_figures
    from .ingest import IngestParams

    folder = work / name
    res = run_stages(data / CARMEN[name], folder, params, IngestParams())
    res.update(busiest_figures(folder, sec / f"{name}_fig_4_1.png", sec / f"{name}_fig_4_6.png", WINDOW_S))
    return res


# ---------------------------------------------------------------------------------------------
# the section

THESIS_OVERRIDES = {"rim_width": 1}
"""The thesis's values where the project's defaults differ: footnote 1 of §4.2.1 asks the 8
neighbours of a transient cell to have been unoccupied (rim_width 1); the project's default 3 absorbs
the *simulator's* localisation error. The section runs the moving robots' CARMEN logs with these
(and reports the project defaults beside); chosen from the thesis, not from the annotations."""

STATIONARY_PARAMS = DATA_DIR / "params" / "stationary.toml"
"""The profile for a laser that does not move (rim_width 1 and two passes to unoccupied; the file
says why): the section runs the leg_tracker logs, all from a fixed laser, with it."""


def thesis_params() -> Any:
    from .discovery_params import load_params

    return load_params(overrides=THESIS_OVERRIDES)


def stationary_params() -> Any:
    from .discovery_params import load_params

    return load_params(STATIONARY_PARAMS)


def _report_dir(data: Path, out: str | Path | None) -> Path:
    if out is None or Path(out).resolve() == data.resolve():
        return Path("reports") / "real"
    return Path(out) / "real"


POSITIVE1_KEYS = ("recall", "false_tracked_per_scan", "person_trackers", "snapshot_recall", "recall_legs_mean",
                  "false_tracked_per_scan_legs_mean", "annotated_people", "two_person_scans", "scans",
                  "annotated_scans", "matched_scans", "snapshots", "trackers", "dynamic_share", "first_hit_scan",
                  "annotated_first_scan", "annotated_last_scan", "recall_tight_gate", "baseline_recall",
                  "baseline_false_per_scan", "annotated_range_min_m", "annotated_range_max_m",
                  "dynamic_on_final_map_share", "bad_reading_share") + tuple(f"misses_{c}" for c in MISS_CAUSES)
RUN_KEYS = ("scans", "readings", "bad_reading_share", "snapshots", "tracked_snapshots", "trackers", "dynamic_share",
            "dynamic_on_final_map_share", "seconds")
"""The figures of every log's run (:func:`run_stages`) that results.json carries."""


@section("real")
def evaluate_real(log_or_dir: str | Path | None = None, out: str | Path | None = None, *,
                  work: str | Path | None = None, params: Any = None, force: bool = False,
                  parts: tuple[str, ...] = ("positive1", "demo", "freiburg", "intel"),
                  gate: float = GATE_M) -> dict[str, Any]:
    """Run the discovery stages on the real logs of ``log_or_dir`` and write the report (see the
    module docstring). ``params`` (e.g. ``--params``) serve every log; by default the fixed-laser
    logs get :func:`stationary_params` and the CARMEN logs :func:`thesis_params`. ``parts`` selects
    what runs (tests run ``("positive1",)``)."""
    from .params import to_dict
    from .track import default_params

    data = Path(log_or_dir) if log_or_dir is not None else DEFAULT_DATA
    if not data.is_dir():
        what = "a file, not a folder" if data.exists() else "no such folder"
        raise InputError(f"{data}: {what} (the real section reads the real-data folder, see its README.md; "
                         "give it as DIR or as $OPAL_REAL_DATA)")
    missing = [str(lg) for lg in _section_logs(parts) if not (data / lg).exists()]
    if missing:
        raise InputError(f"{data}: not the real-data folder (no {', '.join(missing)}; see its README.md)")
    fixed = params if params is not None else stationary_params()
    moving = params if params is not None else thesis_params()
    sec = _report_dir(data, out)
    check_destination(sec / "results.json", force)
    check_destination(sec / "report.md", force)
    make_folder(sec)
    wk = Path(work) if work is not None else sec / "work"
    t0 = time.perf_counter()
    results: dict[str, Any] = {"data": str(data), "gate_m": gate, "leg_pairing_m": LEG_PAIRING_M,
                               "params_given": int(params is not None)}
    detail: dict[str, Any] = {}
    if "positive1" in parts:
        base, thesis = default_params(), thesis_params()
        runs = {"positive1": replace(fixed, hindsight=False),
                "positive1_hindsight": replace(fixed, hindsight=True),
                "positive1_thesis": replace(thesis, hindsight=False),
                "positive1_thesis_hindsight": replace(thesis, hindsight=True),
                "positive1_project": replace(base, hindsight=False),
                "positive1_project_hindsight": replace(base, hindsight=True)}
        for pre, pp in runs.items():
            detail[pre] = evaluate_positive1(data, wk / pre, pp, gate)
            detail[pre]["rim_width"] = pp.rim_width
            detail[pre]["l_free"] = pp.l_free
        # the bag's readings below range_min (Hokuyo codes) discarded, where they clear their beams above
        pre = "positive1_no_reading"
        detail[pre] = evaluate_positive1(data, wk / pre, runs["positive1"], gate, bad_reading="no_reading")
        detail[pre]["rim_width"], detail[pre]["l_free"] = runs["positive1"].rim_width, runs["positive1"].l_free
        for pre in (*runs, "positive1_no_reading"):
            for k in POSITIVE1_KEYS:
                results[f"{pre}_{k}"] = detail[pre][k]
    if "demo" in parts:
        d = evaluate_demo(data, wk, fixed)
        detail["demo"] = d
        for tag in ("ros1", "ros2"):
            for k in RUN_KEYS:
                results[f"demo_{tag}_{k}"] = d[tag][k]
        results["demo_tables_identical"] = int(d["identical"])
    for name in ("freiburg", "intel"):
        if name in parts:
            r = evaluate_carmen(data, wk, sec, name, moving)
            detail[name] = r
            for k in (*RUN_KEYS, "fig_4_1_scan", "fig_4_6_from_s", "fig_4_6_to_s"):
                results[f"{name}_{k}"] = r[k]
            # the project's defaults (rim_width 3: made for localisation error, which a moving robot's
            # corrected poses have), for comparison; no figures
            pr = run_stages(data / CARMEN[name], wk / f"{name}_project", default_params(), None)
            detail[f"{name}_project"] = pr
            for k in RUN_KEYS:
                results[f"{name}_project_{k}"] = pr[k]
    results["seconds_total"] = time.perf_counter() - t0
    for tag, pp in (("fixed", fixed), ("moving", moving)):
        for k, v in to_dict(pp).items():
            results[f"params.{tag}.{k}"] = v
    write_real_report(sec, results, detail)
    return results


def _f(v: Any) -> str:
    if isinstance(v, float):
        return "–" if not math.isfinite(v) else (f"{v:.4f}" if abs(v) < 10 else f"{v:.1f}")
    return str(v)


def write_real_report(sec: Path, res: dict[str, Any], detail: dict[str, Any]) -> None:
    given = bool(res.get("params_given"))
    L = ["# Discovery on real logs", "", f"Data folder `{res['data']}`. Parameters: "
         + ("the `--params` file for every log." if given else
            "the fixed-laser profile `data/params/stationary.toml` for the leg_tracker logs, the thesis's "
            "values (rim_width 1) for the CARMEN logs; both listed at the end.")
         + " Readings: beams with a return; dynamic share = the readings the background model labels dynamic.", ""]
    if "positive1" in detail:
        on, hs = detail["positive1"], detail["positive1_hindsight"]
        cols = [("positive1", "online"), ("positive1_hindsight", "hindsight"),
                ("positive1_thesis", "thesis's parameters, online"),
                ("positive1_thesis_hindsight", "thesis's parameters, hindsight"),
                ("positive1_project", "project defaults, online"),
                ("positive1_project_hindsight", "project defaults, hindsight"),
                ("positive1_no_reading", "fixed-laser profile, online, readings below range_min discarded")]
        L += ["## positive_1 (leg_tracker): people walking past a stationary laser", "",
              f"{on['annotated_scans']} annotated scans, {on['matched_scans']} matched to sequence scans by identical "
              f"ranges (sequence scans {on['annotated_first_scan']}–{on['annotated_last_scan']} of {on['scans']}), "
              f"{on['legs_per_scan_mean']:.2f} annotated legs per scan. The legs of one scan are grouped into people "
              f"(legs nearer than {res['leg_pairing_m']} m belong to one person: leg_tracker's own "
              f"`max_leg_pairing_dist`); a person is the mean of their legs. {on['annotated_people']} annotated "
              f"people in all: {on['two_person_scans']} scans (sequence 368–377) hold a second person 1.2–3.0 m "
              f"from the first, whom the mean of all the scan's legs would put between the two. "
              f"Gate {res['gate_m']} m.",
              "",
              "Columns: " + ("the `--params` file" if given else "the fixed-laser profile") + f" (rim_width "
              f"{on['rim_width']}, l_free {on['l_free']}) online as in the thesis and with hindsight labelling (ours, "
              f"a named alternative); the thesis's values (rim_width {detail['positive1_thesis']['rim_width']}, "
              f"l_free {detail['positive1_thesis']['l_free']}); the project's defaults (rim_width "
              f"{detail['positive1_project']['rim_width']}); the fixed-laser profile online with the bag's "
              f"readings below range_min (Hokuyo error codes, {_f(on['bad_reading_share'])} of its readings) "
              "discarded (`[ingest] bad_reading = \"no_reading\"`, as ROS's costmap_2d drops them; gmapping "
              "reads them as range_max) where the other columns read them as no return, clearing their beams.", "",
              "| figure | " + " | ".join(c for _, c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for k, what in (("recall", "recall: annotated people with a tracked snapshot within the gate (target ≥ 0.9)"),
                        ("recall_tight_gate", f"… within {TIGHT_GATE_M} m"),
                        ("baseline_recall", "recall of a segmenter with no background model (every reading dynamic)"),
                        ("baseline_false_per_scan", "… its false snapshots per annotated scan"),
                        ("snapshot_recall", "… with any snapshot (tracked or not) within the gate"),
                        ("recall_legs_mean", "recall with one person per scan at the mean of all its legs"),
                        ("false_tracked_per_scan", "false tracked snapshots per annotated scan (farther than the "
                                                   "gate from every person)"),
                        ("false_tracked_per_scan_legs_mean", "… with one person per scan at the mean of its legs"),
                        ("person_trackers", "trackers covering an annotated person"),
                        ("first_hit_scan", "first sequence scan with every person covered"),
                        ("misses_not_dynamic", "misses: no reading of the legs dynamic"),
                        ("misses_not_tracked", "misses: a snapshot within the gate, not tracked"),
                        ("misses_snapshot_off", "misses: dynamic legs, no snapshot centre within the gate"),
                        ("misses_no_readings", "misses: no reading near the annotated legs"),
                        ("snapshots", "snapshots (all scans)"), ("trackers", "trackers (all scans)"),
                        ("dynamic_share", "dynamic share (all scans)"),
                        ("bad_reading_share", "readings NaN, negative or below range_min"),
                        ("dynamic_on_final_map_share", "dynamic readings ending in a cell the final grid holds "
                                                       "occupied")):
            L.append(f"| {what} | " + " | ".join(_f(detail[c][k]) for c, _ in cols) + " |")
        met = on["recall"] >= 0.9
        L += ["", f"Target recall ≥ 0.9 with the online labelling: **{'met' if met else 'not met'}** "
              f"({_f(on['recall'])}); with hindsight: {'met' if hs['recall'] >= 0.9 else 'not met'} "
              f"({_f(hs['recall'])}). Recall says the person is not lost among the static world; a segmenter "
              f"with no background model has it too ({_f(on['baseline_recall'])}), at "
              f"{_f(on['baseline_false_per_scan'])} false snapshots per scan against the pipeline's "
              f"{_f(on['false_tracked_per_scan'])}: what the background model buys is in the false ones. The "
              f"annotations cover people {_f(on['annotated_range_min_m'])}–{_f(on['annotated_range_max_m'])} m "
              "from the laser; the person tracked nearer or farther, and a second person beyond the annotated "
              "range, count only as false snapshots.", "",
              "Misses (online, first column): the person's readings are those within "
              f"{LEG_READINGS_M} m of their annotated legs.", "",
              "| sequence scan | person x, y (m) | legs | readings static / dynamic / neither | nearest snapshot (m) | "
              "nearest tracked snapshot (m) | cause |", "|---|---|---|---|---|---|---|"]
        for m in on["misses"]:
            L.append(f"| {m['scan']} | {m['x']:.2f}, {m['y']:.2f} | {m['legs']} | {m['static']} / {m['dynamic']} / "
                     f"{m['neither']} | {_f(m['nearest_snapshot_m'])} | {_f(m['nearest_tracked_m'])} | {m['cause']} |")
        L += ([] if not given else ["", "(The notes below are of the section's own profile's run: the misses "
                                        "above, with `--params`, may differ.)"])
        L += ["", "Why people are missed, and what the profile changes:", "",
              "* *Not yet seen free.* Online, a reading is dynamic only once the grid has seen its cell unoccupied. "
              "The person walks into view at the log's third scan (sequence scan 2) onto floor the laser has "
              "crossed twice; the default l_free (−0.4) needs four passes, so they read static until they move "
              "on (the thesis column: sequence scans 2–9). The fixed-laser profile's l_free needs two. Hindsight "
              "labelling finds them from the start with either.",
              "* *Annotated door frame.* In sequence scans 352–357 the annotation puts a leg at (1.04, 0.1–0.2), "
              "the end of the door frame, a static cluster cut off from its wall by the shadow of the person, who "
              "is 0.4–0.7 m nearer the laser (tracked there); where that is the only annotated leg, the scan "
              "counts as a miss whatever the labelling, unless the person's own snapshot falls within the gate "
              "of it (sequence scan 355, a hit on a wrong annotation).",
              "* *Rim at the edge of a shadow.* In sequence scans 373–377 the first person stands at (2.5, −0.67), "
              "at the edge of what the laser sees through the doorway; the cells beyond were never observed, so "
              "with footnote 1's rim their neighbours are never transient and the person reads *neither*. "
              "`rim_of_hits = true` lets only cells readings have ended in hold the rim and finds them too, at "
              "the price of a thin static object read dynamic (see `data/params/stationary.toml`).",
              "", "The fixed-laser profile was made after the thesis's values missed this log's people in sequence "
              "scans 2–9 (recall 0.898 then, before the legs were grouped into people); its values are argued "
              "from the fixed laser (see the file), but the annotations prompted it. The thesis's values, "
              f"untuned, meet the target too ({_f(detail['positive1_thesis']['recall'])}).", "",
              "Readings below range_min: the bag's Hokuyo writes error codes of 0–15 mm (and −inf) for "
              f"{_f(on['bad_reading_share'])} of its readings, most of them ahead, across the floor the people "
              "walk. Read as no return (the default, as gmapping reads them) they clear their beams and that "
              f"floor is seen free: recall {_f(on['recall'])}, {_f(on['false_tracked_per_scan'])} false tracked "
              "snapshots per scan. Discarded (last column, as costmap_2d drops them), it is seen free only by "
              f"the beams that return beyond it: recall {_f(detail['positive1_no_reading']['recall'])}, "
              f"{_f(detail['positive1_no_reading']['false_tracked_per_scan'])} false. Which is right is the "
              "laser's to say (its codes tell \"no echo\" from \"too close\" and a dazzled beam); opal does "
              "not read vendor codes.", ""]
    if "demo" in detail:
        d = detail["demo"]
        L += ["## demo_stationary_simple_environment: ROS 1 bag and its ROS 2 (MCAP) twin", "",
              "| figure | ROS 1 | ROS 2 |", "|---|---|---|"]
        for k in RUN_KEYS:
            L.append(f"| {k} | {_f(d['ros1'][k])} | {_f(d['ros2'][k])} |")
        L += ["", "Tables identical (data, not metadata): " + ", ".join(
            f"`{k}` {'yes' if v else 'NO'}" for k, v in d["equal"].items()) + ".", ""]
    for name in ("freiburg", "intel"):
        if name in detail:
            r = detail[name]
            pr = detail.get(f"{name}_project", {})
            L += [f"## CARMEN {name} (corrected poses)", "",
                  "| figure | section parameters | project defaults (rim_width 3) |", "|---|---|---|"]
            for k in RUN_KEYS:
                L.append(f"| {k} | {_f(r[k])} | {_f(pr.get(k, math.nan))} |")
            L += ["", f"Fig. 4.1 (`{name}_fig_4_1.png`): scan {r['fig_4_1_scan']}, the scan with the most tracked "
                  f"readings. Fig. 4.6 (`{name}_fig_4_6.png`): {r['fig_4_6_from_s']:g}–{r['fig_4_6_to_s']:g} s "
                  "after the "
                  f"first scan, the {WINDOW_S:g} s window with the most tracked snapshots "
                  f"({r['fig_4_6_trackers']} trackers drawn).", "",
                  "No ground truth. Of the readings labelled dynamic, "
                  f"{_f(r.get('dynamic_on_final_map_share', math.nan))} (project defaults "
                  f"{_f(pr.get('dynamic_on_final_map_share', math.nan))}) end in cells the final grid holds "
                  "occupied (`dynamic_on_final_map_share`): structure still there at the end, most of it walls "
                  "read dynamic where the corrected poses err by more than the rim absorbs (a person's cells end "
                  "free; the fixed lasers' logs: "
                  + ", ".join(f"{n} {_f(v.get('dynamic_on_final_map_share', math.nan))}"
                              for n, v in (("positive_1", detail.get("positive1")),
                                           ("demo", detail.get("demo", {}).get("ros1"))) if v)
                  + f"). The wider rim takes the dynamic share from {_f(r['dynamic_share'])} to "
                  f"{_f(pr.get('dynamic_share', math.nan))}, but not that proportion. So the scan with the most "
                  "tracked readings, drawn as Fig. 4.1, is where the most structure reads dynamic: these figures "
                  "show the failure under pose error more than objects.", ""]
    L += [f"Wall time: {res['seconds_total']:.1f} s.", "", "## Parameters", "",
          "| parameter | fixed-laser logs | CARMEN logs |", "|---|---|---|"]
    L += [f"| `{k[13:]}` | {v} | {res.get('params.moving.' + k[13:])} |" for k, v in res.items()
          if k.startswith("params.fixed.")]
    L += ["", "## All figures", "", "| figure | value |", "|---|---|"]
    L += [f"| `{k}` | {_f(v)} |" for k, v in sorted(res.items()) if not k.startswith("params.")]
    with atomic_path(sec / "report.md") as tmp:
        tmp.write_text("\n".join(L) + "\n")
    write_results_json(sec / "results.json", res)
