"""The ``classes`` section of ``opal evaluate``: perceptual shape models and online shape classes
(thesis §4.2.3, §4.2.4, §4.3) against the simulator's ground truth.

Registered in :data:`stages.evaluate.SECTIONS` when :mod:`stages.evaluate` is imported.

``opal evaluate classes LOG_OR_DIR``: ``LOG_OR_DIR`` is a discovery log (one log is evaluated),
or a folder, into which the discovery scenario's seeds (``ClassesEvalParams.seeds``, 1–5), the
two-recycle-bin scenario ``discovery_twins`` (seed ``twins_seed``) and ``discovery_pairs`` (seeds
``pairs_seeds``, 1–5: two instances of each of three kinds, all circled, and a box moved while the robot
watches it) are simulated as ``discovery_seed<N>.mcap``, ``discovery_twins_seed<N>.mcap`` and
``discovery_pairs_seed<N>.mcap`` when missing. On the discovery seeds each class holds the tracker
that founded it alone and the garbage-can is moved out of view, so class purity, classes per kind
and "no model spans a move" hold there by construction; the pairs log is what tests them. Every log runs
ingest → individuate → track (``stages.evaluate.prepare_discovery``) → shape models → classes;
the artifacts go to ``WORK/<log stem>/`` (default ``OUT/classes/work``).

Ground truth (ours: the thesis has no evaluation protocol)
---------------------------------------------------------
* *Identity* of a snapshot: the entity most of its beams hit (0 the static world), from the scan
  table's ``beam_labels``; of a tracker or a model: the identity most of its snapshots have. The
  *kind* of an identity: the catalogue name of an object (``recycle-bin``), ``pedestrian``, or
  ``background``.
* *Still periods* of an object: the intervals between its ground-truth moves (an update of
  ``/ground_truth/objects`` that changes its position by more than ``move_m``).
* *Circled*: a still period in which the object was visible (≥ ``visible_beams`` beams) from every
  one of the ``n_buckets`` viewing-direction buckets within ``max_view_range`` of the laser's true
  position (the shape parameters' values): what a complete model needs. A circled period *gets a
  complete model* when some complete model has that identity and all its snapshots lie in the
  period. A *complete model* is one complete at its end, or once complete and then made incomplete
  by the removal of incompatible snapshots: its last complete state (its snapshots then) is what it
  is classified by and judged on (``ShapeModel.complete_snapshots``).
* *Moves*: a model *spans* a move when it holds snapshots of the moved object from before and
  after it; the move is *rebuilt* when a model of the object holds snapshots only from after it;
  it is *in view* when the object is visible in the last scan before it and the first at or after
  it (only then can the move test δ_M see it: an unseen move is caught, if at all, by the scans
  seeing through the old model).

Figures
-------
Per log: ``circled`` and ``circled_complete``; ``pedestrian_models_complete``; ``moves``,
``moves_in_view``, ``moves_spanned`` and ``moves_rebuilt``; over the trackers with a class (``class_id`` ≥ 0):
``class_purity`` = Σ_c max_k n_ck / Σ_c n_c (n_ck: trackers of kind k in class c),
``classes_per_kind`` = the mean over object kinds with a classified tracker of the number of
classes their trackers fall into, ``pedestrians_classified``; and ``second_instances`` /
``second_instances_recognised``: entities of a kind whose earlier entity founded a class, and those
of them classified into that class (``matched`` or ``matched-incomplete``) rather than given a new
one, and ``second_instances_nearest_distance_max``: the largest, over those entities, of their
distance (d_C, or d' for an incomplete model) to the nearest class, to set against δ_C. With
several logs each figure appears as ``<log stem>.<figure>`` and the targets use the aggregates
over every log (``class_purity_min``, ``classes_per_kind_mean``, the ``*_total`` counts and their
shares).

Parameter sensitivity (§4.3: "similar results arise when the parameters are varied by twenty
percent"): every numeric shape parameter (:class:`~stages.perceive_shapes.ShapeParams`) and every
tracking parameter (δ_I, δ_T, δ_R, missing frames, min points, the permanence windows) at 0.8× and
1.2× its value (integers rounded; a value that rounds back to itself is not run), reporting the
class purity of each run, on the first pairs log when one is evaluated (where classes hold more
than one tracker), else on the first log. The sweep reuses what the varied parameter
does not change: δ_I re-runs individuation; the other tracking parameters re-track the stored
snapshots; shape-model parameters rebuild the models from the stored tracks; image parameters
(``entropy_bin``, rotation steps) recompute the standard images; classification parameters (δ_C,
``image_rotations``, ``min_buckets_incomplete``, ``icp_iterations``, ``polish_iterations``) only
re-classify. ``sweep_params`` restricts it (tests use two parameters).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .artifacts import artifact_file, atomic_path, make_folder, read_metadata, write_results_json
from .errors import InputError, ParameterError
from .params import field, validate
from .evaluate import (_fmt, check_simulated, check_targets, labelled_beams, prepare_discovery, read_ground_truth,
                       section, section_folders, snapshot_identities)


@dataclass(frozen=True)
class ClassesEvalParams:
    """How the classes section judges and what it runs (ours)."""

    visible_beams: int = field(3, unit="beams", lo=1, hi=10_000,
                               doc="an entity is visible in a scan when this many beams hit it")
    move_m: float = field(0.05, unit="m", lo=0.0, hi=100.0,
                          doc="a ground-truth update moving an object farther is a move")
    seeds: tuple[int, ...] = field((1, 2, 3, 4, 5), lo=0, hi=2**32 - 1,
                                   doc="discovery seeds simulated into a folder")
    twins_seed: int | None = field(1, doc="discovery_twins seed (None: not run)")
    pairs_seeds: tuple[int, ...] = field((1, 2, 3, 4, 5), lo=0, hi=2**32 - 1,
                                         doc="discovery_pairs seeds simulated into a folder (two instances of each of "
                                             "three kinds, and a move in view; empty: none)")
    pairs_exact: bool = field(True, doc="also simulate each pairs seed without localisation error "
                                        "(discovery_pairs_exact_seed<N>: a diagnosis of what that error costs, "
                                        "reported as exact_* and not judged by the targets)")
    duration: float | None = field(None, unit="s", doc="simulated duration (None: the scenario's)")
    refine_poses: str = field("map", doc="IngestParams.refine_poses of the logs' ingest: 'map' corrects each "
                                         "scan's pose against a map of the log's scans (stages.localise), "
                                         "'none' keeps the localiser's")
    sweep: bool = field(True, doc="run the ±20 % sweep (§4.3) on the discovery_pairs log, else on the first log")
    sweep_params: tuple[str, ...] | None = field(None, doc="only these parameters (None: all)")
    sweep_factors: tuple[float, ...] = field((0.8, 1.2), lo=0.0, hi=100.0,
                                             doc="the factors each swept parameter is multiplied by: ±20 %, as "
                                                 "§4.3 varies every parameter")

    def __post_init__(self) -> None:
        from .ingest import REFINE_POSES

        validate(self)
        if self.refine_poses not in REFINE_POSES:
            raise ParameterError(f"ClassesEvalParams.refine_poses = {self.refine_poses!r}; valid: "
                                 f"{', '.join(REFINE_POSES)}")


#: tracking parameters the sweep varies (DiscoveryParams fields)
TRACK_SWEEP = ("delta_I", "delta_T", "delta_R", "missing_frames", "min_points", "still_s", "still_min_s",
               "still_margin")
#: shape parameters that change only the classification / only the standard images
CLASSIFY_ONLY = ("delta_C", "image_rotations", "min_buckets_incomplete", "icp_iterations", "polish_iterations")
IMAGE_ONLY = ("entropy_bin", "rotation_step", "rotation_refine_step")

TARGETS = [  # (figure, comparison, threshold, what)
    ("class_purity_min", ">=", 0.9, "class purity ≥ 0.9 on every log"),
    ("classes_per_kind_mean", "<=", 1.5, "≤ 1.5 classes per object kind on average"),
    ("pedestrians_classified_total", "<=", 0, "no pedestrian classified"),
    ("circled_complete_share", ">=", 1.0, "every still object circled gets a complete model"),
    ("pedestrian_models_complete_total", "<=", 0, "no pedestrian model complete"),
    ("moves_spanned_total", "<=", 0, "no model spans an object's move"),
    ("moves_rebuilt_share", ">=", 1.0, "a moved object's model is rebuilt after the move"),
    ("second_instances_recognised_share", ">=", 1.0, "a second instance of a known kind is recognised"),
    ("sweep_purity_min", ">=", 0.8, "±20 % sweep: class purity ≥ 0.8 everywhere"),
]


# ---------------------------------------------------------------------------------------------
# one log: the stages, in memory where the sweep needs it


@dataclass
class LogData:
    """What the figures of one log need: the folder's tables (scans with beam labels, snapshots
    with points and beams), the ground truth, and the pipeline's outputs."""

    folder: Path
    log: Path
    scans: pa.Table
    snapshots: pa.Table
    truth: Any
    tracks: pa.Table | None = None
    models: list[Any] | None = None
    images: list[Any] | None = None
    lost_images: list[Any] | None = None
    classes: Any = None
    derived: tuple[pa.Table, Any] | None = None    # (the snapshots it was derived from, Truth)


def _read_folder(folder: Path, log: Path) -> LogData:
    from .perceive_shapes import SCAN_INPUT_SCHEMA, scans_path

    cols = SCAN_INPUT_SCHEMA.names + ["true_pose_x", "true_pose_y", "beam_labels"]
    scans = pq.read_table(scans_path(folder), columns=cols)
    if scans["beam_labels"].null_count:
        raise InputError(f"{scans_path(folder)}: no beam labels: the classes evaluation needs a simulated log")
    return LogData(folder, log, scans, _read_snapshots(folder), read_ground_truth(log))


def _read_snapshots(folder: Path) -> pa.Table:
    return pq.read_table(folder / artifact_file("snapshots"),
                         columns=["snapshot_id", "scan_index", "time_ns", "center_x", "center_y", "radius",
                                  "n_points", "beams", "xs", "ys"])


def _track_in_memory(data: LogData, dparams: Any) -> pa.Table:
    from .track import Snapshots, link_still_trackers, reset_scans, _n_scans, track_snapshots
    from .artifacts import read_metadata

    src = data.folder / artifact_file("snapshots")
    md = read_metadata(src)
    sn = Snapshots.from_table(data.snapshots)
    resets = reset_scans(src, md)
    res = track_snapshots(sn, dparams, resets=resets, n_scans=_n_scans(md))
    if getattr(dparams, "permanence", False):
        res = link_still_trackers(res, sn, dparams, resets=resets)
    return pa.table({"tracker_id": res.tracker_id, "snapshot_id": res.snapshot_id, "scan_index": res.scan_index,
                     "time_ns": res.time_ns})


def _build(data: LogData, sparams: Any) -> None:
    from .perceive_shapes import build_shape_models, observations_from_tables

    obs = observations_from_tables(data.snapshots, data.tracks, data.scans, folder=data.folder)
    data.models, _ = build_shape_models(obs, sparams)


def _images(data: LogData, sparams: Any) -> None:
    """The standard images (and those of lost complete states) as ``opal learn-shapes`` makes them."""
    from .perceive_shapes import learn_shapes_core

    res = learn_shapes_core(data.models, [], sparams)
    data.images, data.lost_images = res.images, res.lost_images


def _classify(data: LogData, sparams: Any) -> None:
    """Classify in memory as ``opal classify`` does from shapes.parquet (:func:`classify.model_image`)."""
    from .classify import classify_images, model_image

    lost = data.lost_images if data.lost_images is not None else [None] * len(data.models)
    ims = [model_image(m.model_id, m.tracker_id, m.complete, m.complete_ns, m.end_ns, m.buckets.tolist(),
                       tuple(im.snapshots), tuple(li.snapshots) if li is not None else None)
           for m, im, li in zip(data.models, data.images, lost) if m.snapshots]
    data.classes = classify_images(ims, sparams)


# ---------------------------------------------------------------------------------------------
# ground truth


@dataclass
class Truth:
    """Identities and visibility derived once per log."""

    snap_identity: dict[int, int]       # snapshot id -> entity (0 static, -1 none)
    visible: np.ndarray                 # (scans, E + 1) bool
    kind_of: dict[int, str]             # entity -> kind name
    moves: dict[int, list[int]]         # object entity -> move times (ns)


def derive_truth(data: LogData, ev: ClassesEvalParams) -> Truth:
    scans, snaps, gt = data.scans, data.snapshots, data.truth
    beams = labelled_beams(scans, ev.visible_beams)
    visible = beams.visible
    ident, _, _, _ = snapshot_identities(snaps, beams)
    kind_of = {0: "background", -1: "none"}
    catalogue = catalogue_names(data.log)
    for e in gt.kind:
        kind_of[e] = "pedestrian" if gt.kind[e] == "pedestrian" else catalogue.get(e, gt.name.get(e, str(e)))
    moves: dict[int, list[int]] = {}
    for e, (times, xy, _, _) in gt.updates.items():
        if gt.kind.get(e) != "object" or len(times) < 2:
            continue
        ok = np.all(np.isfinite(xy), axis=1)
        t_ok, xy_ok = times[ok], xy[ok]
        step = np.hypot(*(np.diff(xy_ok, axis=0)).T) if len(xy_ok) > 1 else np.zeros(0)
        moves[e] = [int(t) for t in t_ok[1:][step > ev.move_m]]
    return Truth(dict(zip(snaps["snapshot_id"].to_numpy().tolist(), ident.tolist())), visible, kind_of, moves)


def catalogue_names(log: Path) -> dict[int, str]:
    """entity id -> catalogue name of every object, from the simulated log's ``opal`` metadata
    (the ground-truth entities carry the scenario's label, which tells two instances apart)."""
    from .mcap_io import opal_metadata

    meta = opal_metadata(log)
    try:
        return {int(e["entity_id"]): str(e["name"]) for e in json.loads(meta.get("entities", "[]"))
                if e.get("kind") == "object"}
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(f"{log}: unreadable opal metadata ({err})") from err


def _majority(values: list[int]) -> int:
    if not values:
        return -1
    c = Counter(values)
    best = max(c.values())
    return min(v for v, k in c.items() if k == best)


def circled_periods(data: LogData, truth: Truth, sparams: Any) -> list[tuple[int, int, int]]:
    """(entity, start_ns, end_ns) of every still period in which the object was seen from every
    viewing-direction bucket within ``max_view_range``."""
    from .perceive_shapes import view_bucket

    scans, gt = data.scans, data.truth
    t = scans["time_ns"].to_numpy()
    tx = scans["true_pose_x"].to_numpy(zero_copy_only=False).astype(np.float64)
    ty = scans["true_pose_y"].to_numpy(zero_copy_only=False).astype(np.float64)
    if np.any(~np.isfinite(tx)):
        tx, ty = scans["pose_x"].to_numpy(), scans["pose_y"].to_numpy()
    out = []
    for e, kind in gt.kind.items():
        if kind != "object" or e >= truth.visible.shape[1]:
            continue
        edges = [int(t[0]) - 1] + truth.moves.get(e, []) + [int(t[-1]) + 1]
        pos = gt.positions(t, e)
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (t >= a) & (t < b) & truth.visible[:, e] & np.all(np.isfinite(pos), axis=1)
            if not sel.any():
                continue
            dx, dy = tx[sel] - pos[sel, 0], ty[sel] - pos[sel, 1]
            near = np.hypot(dx, dy) <= sparams.max_view_range
            buckets = {view_bucket(math.atan2(y, x), sparams.n_buckets) for x, y in zip(dx[near], dy[near])}
            if len(buckets) == sparams.n_buckets:
                out.append((int(e), int(a), int(b)))
    return out


# ---------------------------------------------------------------------------------------------
# the figures of one log


def log_figures(data: LogData, truth: Truth, sparams: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """(figures, tables) of one evaluated log (see the module docstring)."""
    from .classify import NO_CLASS, UNCERTAIN

    sid_ident = truth.snap_identity
    res: dict[str, Any] = {}
    tables: dict[str, Any] = {}
    # trackers' identities
    tr_snaps: dict[int, list[int]] = {}
    for tid, sid in zip(data.tracks["tracker_id"].to_pylist(), data.tracks["snapshot_id"].to_pylist()):
        tr_snaps.setdefault(int(tid), []).append(sid_ident.get(int(sid), -1))
    tr_ident = {tid: _majority(v) for tid, v in tr_snaps.items()}
    models = data.models
    # a model's identity from the snapshots it is classified by (its last complete state, if it lost it)
    m_ident = [_majority([sid_ident.get(s.snapshot_id, -1) for s in (m.complete_snapshots or m.snapshots)])
               for m in models]
    # complete models (complete at their end, or once: ShapeModel.complete_snapshots), circled objects
    complete = [(m, e) for m, e in zip(models, m_ident) if m.complete_snapshots is not None]
    res["models"] = len(models)
    res["models_complete"] = len(complete)
    res["pedestrian_models"] = sum(truth.kind_of.get(e) == "pedestrian" for e in m_ident)
    res["pedestrian_models_complete"] = sum(truth.kind_of.get(e) == "pedestrian" for _, e in complete)
    circled = circled_periods(data, truth, sparams)
    got = []
    for e, a, b in circled:
        ok = any(me == e and all(a <= s.time_ns < b for s in m.complete_snapshots) for m, me in complete)
        got.append(ok)
        tables.setdefault("circled", []).append({"entity": e, "kind": truth.kind_of.get(e, "?"), "from_s": a / 1e9,
                                                 "to_s": b / 1e9, "complete_model": ok})
    res["circled"] = len(circled)
    res["circled_complete"] = int(sum(got))
    # moves
    n_moves = spanned = rebuilt = in_view = 0
    scan_t = data.scans["time_ns"].to_numpy()
    def states(m: Any) -> list[list[Any]]:
        """The snapshot lists a model is judged by: its own, and the last complete state it is
        classified by when it lost completeness (a model spans a move if either does)."""
        return [q for q in (m.snapshots, m.complete_snapshots) if q]

    for e, times in truth.moves.items():
        for tm in times:
            mine = [m for m, me in zip(models, m_ident) if me == e and m.snapshots]
            before_after = [m for m in mine if any(q[0].time_ns < tm <= q[-1].time_ns for q in states(m))]
            after = [m for m in mine if all(q[0].time_ns >= tm for q in states(m))]
            # visible in the last scan before the move and the first at or after it
            i = int(np.searchsorted(scan_t, tm, side="left"))
            seen = bool(0 < i < len(scan_t) and e < truth.visible.shape[1] and truth.visible[i - 1, e]
                        and truth.visible[i, e])
            n_moves += 1
            spanned += bool(before_after)
            rebuilt += bool(after)
            in_view += seen
            tables.setdefault("moves", []).append({"entity": e, "kind": truth.kind_of.get(e, "?"), "time_s": tm / 1e9,
                                                   "in_view": seen, "models_spanning": len(before_after),
                                                   "models_after": len(after),
                                                   "complete_after": sum(m.complete_snapshots is not None
                                                                         for m in after)})
    res["moves"], res["moves_spanned"], res["moves_rebuilt"] = n_moves, spanned, rebuilt
    res["moves_in_view"] = in_view
    # classes
    asg = data.classes.assignments
    classified = [a for a in asg if a.class_id >= 0]
    res["trackers_with_model"] = len(asg)
    res["classified"] = len(classified)
    res["uncertain"] = sum(a.class_id == UNCERTAIN for a in asg)
    res["amorphous"] = sum(a.class_id == NO_CLASS for a in asg)
    res["classes"] = len(data.classes.classes)
    per_class: dict[int, list[str]] = {}
    for a in classified:
        per_class.setdefault(a.class_id, []).append(truth.kind_of.get(tr_ident.get(a.tracker_id, -1), "none"))
    if classified:
        res["class_purity"] = sum(max(Counter(v).values()) for v in per_class.values()) / len(classified)
    else:
        res["class_purity"] = float("nan")
    # trackers classified into a class another tracker founded: with none, purity is 1 by construction
    res["trackers_joining_a_class"] = len(classified) - len(per_class)
    kinds: dict[str, set[int]] = {}
    for a in classified:
        k = truth.kind_of.get(tr_ident.get(a.tracker_id, -1), "none")
        if k not in ("pedestrian", "background", "none"):
            kinds.setdefault(k, set()).add(a.class_id)
    res["object_kinds_classified"] = len(kinds)
    res["classes_per_kind"] = float(np.mean([len(v) for v in kinds.values()])) if kinds else float("nan")
    res["pedestrians_classified"] = sum(truth.kind_of.get(tr_ident.get(a.tracker_id, -1)) == "pedestrian"
                                        for a in classified)
    # second instances: entities of a kind after the first, in the order they were classified
    founder = {c.class_id: tr_ident.get(c.prototype.tracker_id, -1) for c in data.classes.classes}
    seen: dict[str, list[int]] = {}
    n2 = rec2 = 0
    nearest2: list[float] = []
    for a in sorted(classified, key=lambda a: a.time_ns):
        e = tr_ident.get(a.tracker_id, -1)
        k = truth.kind_of.get(e, "none")
        if k in ("pedestrian", "background", "none"):
            continue
        prev = seen.setdefault(k, [])
        if e in prev:
            continue
        if prev:
            n2 += 1
            ok = a.decision in ("matched", "matched-incomplete") and founder.get(a.class_id) in prev
            rec2 += ok
            if a.distances:
                nearest2.append(min(a.distances))
            tables.setdefault("second", []).append({"entity": e, "kind": k, "decision": a.decision,
                                                    "class_id": a.class_id, "recognised": ok,
                                                    "distances": ", ".join(f"{d:.3f}" for d in a.distances)})
        prev.append(e)
    res["second_instances"], res["second_instances_recognised"] = n2, rec2
    # how near the threshold the hardest second instance came: its distance to the nearest class
    res["second_instances_nearest_distance_max"] = max(nearest2) if nearest2 else float("nan")
    rows = []
    for a in asg:
        e = tr_ident.get(a.tracker_id, -1)
        rows.append({"tracker": a.tracker_id, "entity": e, "kind": truth.kind_of.get(e, "none"), "decision": a.decision,
                     "class_id": a.class_id, "complete": a.complete,
                     "distances": ", ".join(f"{d:.3f}" for d in a.distances)})
    tables["assignments"] = rows
    return res, tables


# ---------------------------------------------------------------------------------------------
# the sweep


def _scaled(value: Any, factor: float) -> Any:
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        v = int(round(value * factor))
        return v if v != value else None
    return float(value) * factor


def sweep_items(dparams: Any, sparams: Any, ev: ClassesEvalParams) -> list[tuple[str, str, float, Any]]:
    """(group, name, factor, value) of every run of the sweep: group ``track`` (DiscoveryParams) or
    ``shape`` (ShapeParams); parameters whose scaled value rounds back are left out."""
    out = []
    wanted = set(ev.sweep_params) if ev.sweep_params is not None else None
    for group, obj, names in (("track", dparams, TRACK_SWEEP),
                              ("shape", sparams, [f.name for f in dataclasses.fields(sparams)])):
        for name in names:
            if wanted is not None and name not in wanted:
                continue
            base = getattr(obj, name)
            for f in ev.sweep_factors:
                v = _scaled(base, f)
                if v is not None:
                    out.append((group, name, f, v))
    if wanted is not None:
        known = set(TRACK_SWEEP) | {f.name for f in dataclasses.fields(sparams)}
        unknown = wanted - known
        if unknown:
            raise ParameterError(f"sweep parameter(s) {', '.join(sorted(unknown))} unknown; valid: "
                                 f"{', '.join(sorted(known))}")
    return out


def run_sweep(base: LogData, dparams: Any, sparams: Any, ev: ClassesEvalParams, work: Path, workers: int = 1
              ) -> list[dict[str, Any]]:
    """Purity (and the other per-log figures) of every sweep run on one log, reusing ``base``'s
    upstream results where the varied parameter is downstream of them; with ``workers`` > 1 the runs
    are shared among that many processes (the same rows, in the same order; ``cpu_s`` is each run's
    own process time either way)."""
    items = sweep_items(dparams, sparams, ev)
    if workers <= 1 or len(items) < 2:
        return [_sweep_row(base, dparams, sparams, ev, work, it) for it in items]
    from .workers import spawn_pool

    with spawn_pool(min(workers, len(items)), _start_sweep_worker, (base, dparams, sparams, ev, work)) as ex:
        return list(ex.map(_sweep_job, items))


_SWEEP: tuple[Any, ...] | None = None


def _start_sweep_worker(*args: Any) -> None:
    global _SWEEP
    _SWEEP = args


def _sweep_job(item: tuple[str, str, float, Any]) -> dict[str, Any]:
    assert _SWEEP is not None
    return _sweep_row(*_SWEEP, item)


def _sweep_row(base: LogData, dparams: Any, sparams: Any, ev: ClassesEvalParams, work: Path,
               item: tuple[str, str, float, Any]) -> dict[str, Any]:
    """One sweep run: ``item`` = (group, parameter, factor, value)."""
    from .errors import OpalError

    group, name, f, v = item
    t0 = time.process_time()
    sp = dataclasses.replace(sparams, **{name: v}) if group == "shape" else sparams
    data = dataclasses.replace(base)
    try:
        if group == "track":
            dp = dataclasses.replace(dparams, **{name: v})
            if name == "delta_I":
                from . import individuate as ind

                sub = work / f"sweep_{name}_{f:g}"
                make_folder(sub)
                ind.individuate(base.folder / artifact_file("scans"), sub, dp, force=True)
                data = LogData(sub, base.log, base.scans, _read_snapshots(sub), base.truth)
            data.tracks = _track_in_memory(data, dp)
        if group == "track" or name not in CLASSIFY_ONLY:
            if group == "track" or name not in IMAGE_ONLY:
                _build(data, sp)
            _images(data, sp)
        _classify(data, sp)
        fig, _ = log_figures(data, derived_truth(data, ev), sp)
        err = ""
    except OpalError as e:  # a parameter combination the stages refuse: reported, not fatal
        fig, err = {}, str(e)
    return {"group": group, "param": name, "factor": f, "value": v, "cpu_s": time.process_time() - t0,
            "error": err, **{k: fig.get(k, float("nan")) for k in
                             ("class_purity", "classes", "classified", "classes_per_kind",
                              "pedestrians_classified", "models_complete", "circled_complete", "circled")}}


def derived_truth(data: LogData, ev: ClassesEvalParams) -> Truth:
    """The log's :class:`Truth`, derived once per snapshots table."""
    if data.derived is None or data.derived[0] is not data.snapshots:
        data.derived = (data.snapshots, derive_truth(data, ev))
    return data.derived[1]


# ---------------------------------------------------------------------------------------------
# the section


#: the pairs logs' diagnosis: the same scene with the localisation error off (simulator overrides)
EXACT = {"localisation": {"trans_sigma": 0.0, "heading_sigma": 0.0}}
EXACT_PREFIX = "discovery_pairs_exact_seed"


def _logs(src: Path, ev: ClassesEvalParams) -> list[tuple[str, Path, bool]]:
    """(name, log, judged: its figures count toward the targets) of the logs to evaluate, each that
    exists checked to be a simulated log (an exact pairs log, to be simulated without localisation
    error); a folder's missing ones are for :func:`_simulate_missing`."""
    from .readers import is_log

    if not src.exists():
        raise InputError(f"{src}: no such file or folder")
    if is_log(src):       # a log (a rosbag2 folder too: never a folder to simulate into)
        check_simulated(src, "the classes section")
        return [(src.stem, src, True)]
    out = [(f"discovery_seed{s}", src / f"discovery_seed{s}.mcap", True) for s in ev.seeds]
    if ev.twins_seed is not None:
        out.append((f"discovery_twins_seed{ev.twins_seed}", src / f"discovery_twins_seed{ev.twins_seed}.mcap", True))
    out += [(f"discovery_pairs_seed{s}", src / f"discovery_pairs_seed{s}.mcap", True) for s in ev.pairs_seeds]
    if ev.pairs_exact:
        out += [(f"{EXACT_PREFIX}{s}", src / f"{EXACT_PREFIX}{s}.mcap", False) for s in ev.pairs_seeds]
    for name, p, _ in out:
        if p.exists():
            check_simulated(p, "the classes section")
            if name.startswith(EXACT_PREFIX):
                _check_exact(p)
    return out


def _check_exact(log: Path) -> None:
    """An exact pairs log must have been simulated with :data:`EXACT`'s overrides (InputError)."""
    from .mcap_io import opal_metadata

    try:
        got = json.loads(opal_metadata(log).get("overrides", "{}"))
    except ValueError:
        got = None
    if got != EXACT:
        raise InputError(f"{log}: not simulated without localisation error (its scenario overrides: {got}; "
                         f"expected {EXACT}): remove it, and the section simulates it again")


def _simulate_missing(logs: list[tuple[str, Path, bool]], ev: ClassesEvalParams, workers: int = 1) -> None:
    from .workers import simulate_job

    def job(name: str, p: Path) -> tuple[Any, ...]:
        """simulate_job's (seed, out, duration, scenario, overrides) of the log ``name``."""
        scenario, seed = name.rsplit("_seed", 1)
        exact = name.startswith(EXACT_PREFIX)
        return int(seed), p, ev.duration, "discovery_pairs" if exact else scenario, EXACT if exact else None

    jobs = [job(name, p) for name, p, _ in logs if not p.exists()]
    if workers > 1 and len(jobs) > 1:
        from .workers import pool

        with pool(min(workers, len(jobs))) as ex:
            list(ex.map(simulate_job, jobs))
    else:
        for j in jobs:
            simulate_job(j)


def evaluate_log(log: Path, folder: Path, dparams: Any, sparams: Any, ev: ClassesEvalParams, *, write: bool = True
                 ) -> tuple[LogData, dict[str, Any], dict[str, Any]]:
    """Run the stages on one log into ``folder`` and compute its figures. With ``write`` the
    shape and class artifacts are written there too (``opal learn-shapes`` / ``opal classify``
    would make the same)."""
    from .classify import classify
    from .perceive_shapes import learn_shapes

    from .ingest import IngestParams

    make_folder(folder)
    prepare_discovery(log, folder, dparams, True, ingest=IngestParams(refine_poses=ev.refine_poses))
    data = _read_folder(folder, log)
    data.tracks = pq.read_table(folder / artifact_file("tracks"), columns=["tracker_id", "snapshot_id", "scan_index",
                                                                           "time_ns"])
    if write:
        res = learn_shapes(folder, sparams, force=True)
        data.models, data.images, data.lost_images = res.models, res.images, res.lost_images
        data.classes = classify(folder, sparams, force=True)
    else:
        _build(data, sparams)
        _images(data, sparams)
        _classify(data, sparams)
    truth = derived_truth(data, ev)
    fig, tables = log_figures(data, truth, sparams)
    fig.update(pose_error_figures(folder / artifact_file("scans"), data.scans))
    return data, fig, tables


def pose_error_figures(scans_file: Path, scans: pa.Table) -> dict[str, float]:
    """The scan table's laser-pose error against the true pose (rms, m), and with ``refine_poses``
    the source's error before the refinement (from the ingest's report)."""
    tx, ty = (scans[c].to_numpy(zero_copy_only=False) for c in ("true_pose_x", "true_pose_y"))
    px, py = (scans[c].to_numpy() for c in ("pose_x", "pose_y"))
    e = np.hypot(px - tx, py - ty)
    e = e[np.isfinite(e)]
    out = {"pose_error_rms_m": float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")}
    refined = read_metadata(scans_file).get("report", {}).get("refined") or {}
    out["source_pose_error_rms_m"] = float(refined.get("true_error_rms_source_m", out["pose_error_rms_m"]))
    return out


@section("classes")
def evaluate_classes(log_or_dir: str | Path, out: str | Path | None = None, *, work: str | Path | None = None,
                     params: Any = None, shape_params: Any = None, ev: ClassesEvalParams | None = None,
                     force: bool = False, workers: int = 1, **_: Any) -> dict[str, Any]:
    """Shape models and classes on discovery logs against the ground truth, and the ±20 % sweep
    (the missing logs simulated, and the sweep's runs made, in ``workers`` processes).
    Writes ``OUT/classes/report.md``, ``results.json`` and, per log, Fig. 4.4 (the learned classes)
    and Fig. 4.5(d) (the scene when the last tracker was classified) as PNGs; returns the flat
    results."""
    from .params import to_dict
    from .perceive_shapes import ShapeParams
    from .track import default_params

    ev = ev or ClassesEvalParams()
    dparams = params if params is not None else default_params()
    sparams = shape_params if shape_params is not None else ShapeParams()
    logs = _logs(Path(log_or_dir), ev)      # every log checked before any work
    sec_dir, work = section_folders("classes", out, work, force)
    t_start = time.perf_counter()
    _simulate_missing(logs, ev, workers)
    results: dict[str, Any] = {}
    per: dict[str, dict[str, Any]] = {}
    tables: dict[str, dict[str, Any]] = {}
    first: LogData | None = None
    # the sweep's log: the first pairs log, whose classes hold more than their founders, else the first log
    sweep_name = next((n for n, _, _ in logs if n.startswith("discovery_pairs_seed")), logs[0][0] if logs else "")
    sweep_data: LogData | None = None
    for name, log, _ in logs:
        data, fig, tab = evaluate_log(log, work / name, dparams, sparams, ev)
        per[name], tables[name] = fig, tab
        if sec_dir is not None:
            from .figures_shapes import fig_4_4, fig_4_5

            make_folder(sec_dir)
            fig_4_4(work / name / artifact_file("classes"), sec_dir / f"fig_4_4_{name}.png")
            fig_4_5(work / name, sec_dir / f"fig_4_5_{name}.png")
        if first is None:
            first = data
        if name == sweep_name:
            sweep_data = data
        for k, v in fig.items():
            results[f"{name}.{k}" if len(logs) > 1 else k] = v
        if len(logs) > 1 and data.truth is not None:
            results[f"{name}.seed"] = data.truth.seed
    gt0 = first.truth if first is not None else None
    results["scenario"] = gt0.scenario if len(logs) == 1 and gt0 is not None else "discovery"
    results["seed"] = gt0.seed if len(logs) == 1 and gt0 is not None else None
    results["logs"] = ",".join(n for n, _, _ in logs)
    if len(logs) > 1:       # one seed per log (the section's "seed" is a single log's)
        results["seeds"] = ",".join(str(results.get(f"{n}.seed")) for n, _, _ in logs)

    def agg(key: str, fn: Any, names: list[str]) -> float:
        vals = [per[n][key] for n in names if _measured(per[n].get(key))]
        return float(fn(vals)) if vals else float("nan")

    # the target's figure: a seed that classified nothing shows no purity, so the minimum is not measured
    every = [n for n, _, judged in logs if judged]
    purities = [per[n].get("class_purity") for n in every]
    results["class_purity_unmeasured_logs"] = sum(not _measured(v) for v in purities)
    results["class_purity_min"] = _min_of_all(purities)
    results["trackers_joining_a_class_total"] = int(sum(per[n]["trackers_joining_a_class"] for n in every))
    results["class_purity_mean"] = agg("class_purity", np.mean, every)
    results["classes_per_kind_mean"] = agg("classes_per_kind", np.mean, every)
    results["classes_per_kind_max"] = agg("classes_per_kind", max, every)
    # the same over the pairs logs alone (on the other logs each kind has one class by construction)
    pairs = [n for n in every if n.startswith("discovery_pairs_seed")]
    results["pairs_classes_per_kind_mean"] = agg("classes_per_kind", np.mean, pairs)
    results["pedestrians_classified_total"] = int(sum(per[n]["pedestrians_classified"] for n in every))
    results["pedestrian_models_complete_total"] = int(sum(per[n]["pedestrian_models_complete"] for n in every))
    c, cc = sum(per[n]["circled"] for n in every), sum(per[n]["circled_complete"] for n in every)
    results["circled_total"], results["circled_complete_total"] = int(c), int(cc)
    results["circled_complete_share"] = cc / c if c else float("nan")
    mv, ms, mr = (sum(per[n][k] for n in every) for k in ("moves", "moves_spanned", "moves_rebuilt"))
    results["moves_total"], results["moves_spanned_total"], results["moves_rebuilt_total"] = int(mv), int(ms), int(mr)
    results["moves_in_view_total"] = int(sum(per[n].get("moves_in_view", 0) for n in every))
    results["moves_rebuilt_share"] = mr / mv if mv else float("nan")
    def second_instances(names: list[str], prefix: str = "") -> None:
        """The second-instance figures over the logs ``names``, named ``prefix`` + the figure."""
        s2, r2 = (sum(per[n][k] for n in names) for k in ("second_instances", "second_instances_recognised"))
        results[f"{prefix}second_instances_total"] = int(s2)
        results[f"{prefix}second_instances_recognised_total"] = int(r2)
        results[f"{prefix}second_instances_recognised_share"] = r2 / s2 if s2 else float("nan")
        results[f"{prefix}second_instances_nearest_distance_max"] = agg("second_instances_nearest_distance_max",
                                                                        max, names)

    second_instances(every)
    results["pose_error_rms_m_max"] = agg("pose_error_rms_m", max, every)
    results["source_pose_error_rms_m_max"] = agg("source_pose_error_rms_m", max, every)
    # per kind, over the judged logs: which kinds a second instance of is recognised
    by_kind: dict[str, list[int]] = {}
    for n in every:
        for r in tables[n].get("second", []):
            c = by_kind.setdefault(str(r["kind"]), [0, 0])
            c[0] += 1
            c[1] += bool(r["recognised"])
    for kind, (tot, ok) in sorted(by_kind.items()):
        results[f"second_instances_by_kind.{kind}.total"] = tot
        results[f"second_instances_by_kind.{kind}.recognised"] = ok
        results[f"second_instances_by_kind.{kind}.recognised_share"] = ok / tot
    # the diagnosis: the pairs scene without localisation error
    exact = [n for n in per if n.startswith(EXACT_PREFIX)]
    if exact:
        second_instances(exact, "exact_")
        results["exact_classes_per_kind_mean"] = agg("classes_per_kind", np.mean, exact)
        results["exact_class_purity_min"] = _min_of_all([per[n].get("class_purity") for n in exact])
    sweep_rows: list[dict[str, Any]] = []
    if ev.sweep and sweep_data is not None:
        sweep_rows = run_sweep(sweep_data, dparams, sparams, ev, work / sweep_name, workers)
        results["sweep_log"] = sweep_name
        for r in sweep_rows:
            results[f"sweep.{r['param']}.{r['factor']:g}.class_purity"] = r["class_purity"]
        pur = [r["class_purity"] for r in sweep_rows]
        results["sweep_runs"] = len(sweep_rows)
        # a run that classified nothing (or failed) shows no purity: the minimum over every run is then
        # not measured, rather than the minimum of the others
        results["sweep_runs_without_purity"] = sum(not _measured(v) for v in pur)
        results["sweep_purity_min"] = _min_of_all(pur)
        results["sweep_errors"] = sum(bool(r["error"]) for r in sweep_rows)
    results["eval_s"] = time.perf_counter() - t_start
    for k, v in to_dict(dparams).items():
        results[f"params.{k}"] = v
    for k, v in to_dict(sparams).items():
        results[f"params.shapes.{k}"] = v
    for k, v in dataclasses.asdict(ev).items():
        results[f"eval.{k}"] = ",".join(map(str, v)) if isinstance(v, tuple) else v
    if sec_dir is not None:
        write_report(sec_dir, results, per, tables, sweep_rows, logs, work)
    return results


def target_status(results: dict[str, Any]) -> list[tuple[str, float, bool | None]]:
    return check_targets(results, TARGETS)


def _measured(v: Any) -> bool:
    """A figure that was measured: a finite number (NaN, None or missing is not)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _min_of_all(values: list[Any]) -> float:
    """The least of ``values`` when every one was measured, else NaN (not measured): a minimum over
    the measured ones alone could meet a target that an unmeasured one fails."""
    return float(min(values)) if values and all(_measured(v) for v in values) else float("nan")


def write_report(sec_dir: Path, results: dict[str, Any], per: dict[str, dict[str, Any]],
                 tables: dict[str, dict[str, Any]], sweep_rows: list[dict[str, Any]],
                 logs: list[tuple[str, Path, bool]], work: Path) -> None:
    """``report.md`` (tables) and ``results.json`` (flat), both written atomically."""
    make_folder(sec_dir)
    L = ["# Shape models and classes (thesis §4.2.3–§4.2.4, §4.3)", "",
         f"Logs: {', '.join(f'`{p}`' for _, p, _ in logs)}; artifacts in `{work}`; "
         f"{results['eval_s']:.0f} s.", "",
         "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for what, v, ok in target_status(results):
        L.append(f"| {what} | {_fmt(v)} | {'yes' if ok else ('no' if ok is False else '–')} |")
    keys = ["models", "models_complete", "pedestrian_models", "pedestrian_models_complete", "circled",
            "circled_complete", "moves", "moves_in_view", "moves_spanned", "moves_rebuilt", "trackers_with_model",
            "classified",
            "uncertain", "amorphous", "classes", "class_purity", "trackers_joining_a_class", "object_kinds_classified",
            "classes_per_kind",
            "pedestrians_classified", "second_instances", "second_instances_recognised",
            "second_instances_nearest_distance_max"]
    names = list(per)
    L += ["", "## Per log", "", "| figure | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in keys:
        L.append(f"| `{k}` | " + " | ".join(_fmt(per[n].get(k, float('nan'))) for n in names) + " |")
    L += ["", f"Trackers classified into a class another tracker founded: {results['trackers_joining_a_class_total']} "
          "over these logs; where there is none, each class holds its founder alone and its purity is 1 by "
          "construction.", ""]
    kinds = sorted({k.split(".")[1] for k in results if k.startswith("second_instances_by_kind.")})
    if kinds:
        L += ["Second instances by kind, over the judged logs:", "", "| kind | second instances | recognised |",
              "|---|---|---|"]
        L += [f"| {k} | {results[f'second_instances_by_kind.{k}.total']} | "
              f"{results[f'second_instances_by_kind.{k}.recognised']} |" for k in kinds]
        L += [""]
    if "exact_second_instances_total" in results:
        L += ["Diagnosis, not judged by the targets: the pairs logs simulated again without localisation error "
              f"(`{EXACT_PREFIX}<N>`, scenario overrides {EXACT}): second instances recognised "
              f"{results['exact_second_instances_recognised_total']} of {results['exact_second_instances_total']} "
              f"(`exact_second_instances_recognised_share` {_fmt(results['exact_second_instances_recognised_share'])}, "
              f"against {_fmt(results['second_instances_recognised_share'])} on the judged logs), the largest "
              f"distance to the nearest class {_fmt(results['exact_second_instances_nearest_distance_max'])} "
              f"(δ_C {_fmt(results.get('params.shapes.delta_C'))}), classes per kind "
              f"{_fmt(results['exact_classes_per_kind_mean'])}: what the localisation error costs (it offsets "
              "the snapshots of one model from each other) when it is not taken out.", ""]
    if _measured(results.get("pose_error_rms_m_max")):
        refined = results.get("eval.refine_poses") == "map"
        L += [("Poses: each scan's pose refined at ingest against a map of the log's own scans "
               "(`refine_poses = \"map\"`, `stages.localise`): " if refined else
               "Poses: the localiser's, as ingested (`refine_poses = \"none\"`): ")
              + f"laser-pose error rms at most {_fmt(results['pose_error_rms_m_max'])} m on a judged log "
              f"(`pose_error_rms_m_max`; the localiser's own at most {_fmt(results['source_pose_error_rms_m_max'])} m, "
              "`source_pose_error_rms_m_max`; per log `NAME.pose_error_rms_m`, `NAME.source_pose_error_rms_m`)."
              + (" On the exact logs, whose source poses are true, the refinement leaves "
                 + ", ".join(sorted({_fmt(results[f"{n}.pose_error_rms_m"]) for n in per if n.startswith(EXACT_PREFIX)
                                     and f"{n}.pose_error_rms_m" in results}))
                 + " m rms: its own floor." if refined else ""), ""]
    L += [
          "The thesis reports no such figures: it shows four learned classes (Fig. 4.4) and says "
          "results were similar with every parameter varied by 20 % (§4.3).", "",
          "Figures, per log: " + "; ".join(f"`fig_4_4_{n}.png` (its classes, Fig. 4.4), `fig_4_5_{n}.png` "
                                           "(Fig. 4.5)" for n in names) + "."]
    for n in names:
        t = tables[n]
        L += ["", f"### {n}", "",
              "| tracker | entity | kind | decision | class | complete | distances to the prototypes |",
              "|---|---|---|---|---|---|---|"]
        for r in t.get("assignments", []):
            if r["decision"] == "amorphous" and r["kind"] == "pedestrian":
                continue
            L.append(f"| {r['tracker']} | {r['entity']} | {r['kind']} | {r['decision']} | {r['class_id']} | "
                     f"{r['complete']} | {r['distances']} |")
        if t.get("circled"):
            L += ["", "| circled entity | kind | still from (s) | to (s) | complete model |", "|---|---|---|---|---|"]
            L += [f"| {r['entity']} | {r['kind']} | {r['from_s']:.1f} | {r['to_s']:.1f} | {r['complete_model']} |"
                  for r in t["circled"]]
        if t.get("moves"):
            L += ["", "| moved entity | kind | at (s) | in view | models spanning the move | models after | "
                      "complete after |", "|---|---|---|---|---|---|---|"]
            L += [f"| {r['entity']} | {r['kind']} | {r['time_s']:.1f} | {'yes' if r['in_view'] else 'no'} | "
                  f"{r['models_spanning']} | {r['models_after']} | {r['complete_after']} |" for r in t["moves"]]
        if t.get("second"):
            L += ["", "| second instance | kind | decision | class | recognised | distances |",
                  "|---|---|---|---|---|---|"]
            L += [f"| {r['entity']} | {r['kind']} | {r['decision']} | {r['class_id']} | {r['recognised']} | "
                  f"{r['distances']} |" for r in t["second"]]
    if sweep_rows:
        L += ["", f"## ±20 % sweep ({results.get('sweep_log', logs[0][0])})", "",
              "| group | parameter | factor | value | class purity | classes | classified | classes per kind | "
              "pedestrians classified | complete models | CPU s | error |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sweep_rows:
            L.append(f"| {r['group']} | `{r['param']}` | {r['factor']:g} | {_fmt(r['value'])} | "
                     f"{_fmt(r['class_purity'])} | "
                     f"{r['classes']} | {r['classified']} | {_fmt(r['classes_per_kind'])} | "
                     f"{r['pedestrians_classified']} | {r['models_complete']} | {r['cpu_s']:.1f} | {r['error']} |")
    params = {k[7:]: v for k, v in results.items() if k.startswith("params.")}
    L += ["", "## Parameters", "", "| parameter | value |", "|---|---|"]
    L += [f"| `{k}` | {v} |" for k, v in params.items()]
    with atomic_path(sec_dir / "report.md") as tmp:
        tmp.write_text("\n".join(L) + "\n")
    write_results_json(sec_dir / "results.json", results)
