"""Evaluation of the pipeline against the simulator's ground truth, one section per stage group.

Each section is a function registered in :data:`SECTIONS` (``name → function(log_or_dir, out,
**options) -> results``); ``opal evaluate SECTION LOG_OR_DIR`` runs one. A section writes
``REPORT_DIR/SECTION/report.md`` (tables) and ``REPORT_DIR/SECTION/results.json`` (a flat object:
figure name → number, plus ``scenario``, ``seed`` and the parameters as ``params.NAME``).

Discovery section (thesis §4.2.1–§4.2.2, §4.3.1)
-----------------------------------------------
Ground truth comes from the simulated log: ``beam_labels`` of the scan table (0 static world,
−1 no return, k ≥ 1 entity k) and the entities of ``/ground_truth/objects`` (kind, body pose,
pedestrians' leg circles).

* *Visible*: entity k is visible in a scan when at least ``visible_beams`` (3) beams hit it (a
  labelled beam whose noisy range fell beyond ``range_max`` reads no return and does not count).
* *Snapshot identity*: the label most of the snapshot's beams carry (0 = the static world: a
  snapshot made of misclassified background). *Purity*: the share of its beams with that label.
  *Completeness* (snapshots whose identity is an entity): the share of that entity's beams in the
  scan that lie in this one snapshot.
* *Tracking, CLEAR MOT and IDF1* (py-motmetrics): one frame per scan; objects = the visible
  entities; hypotheses = the trackers holding a snapshot in that scan (hypothesis id = tracker
  id). A tracker can only be associated with the entity its snapshot's identity names: the
  distance matrix holds ‖μ − p‖ (the snapshot's centre to the entity's true body position, m) for
  that pair and NaN (not associable) elsewhere; a tracker whose snapshot's identity is an entity
  seen by fewer than ``visible_beams`` beams is left out of that frame (neither a false positive
  nor a match: the entity is below the visibility bar, not absent). So MOTA, IDF1, switches and fragmentations judge
  identities, and MOTP is the mean centre error in metres over the matches. (A position gate
  instead would let a merged two-person snapshot match either person, and an object's centre of
  mass sits off its body origin by up to its radius when one side is seen, so a fixed gate is
  either too tight for big objects or too loose for people.) The per-kind figures keep only the
  trackers whose identity is of that kind, so a tracker on the static world counts in neither. When
  the tracks used object permanence (ours), the same snapshots tracked by the thesis's rule alone give
  ``*_without_permanence``.
* *Real merges*: two pedestrians whose leg circles come closer than δ_I (the surface gap, centre
  distance less the two leg radii, so the same scale as the individuation's closeness of
  readings). An episode is a run of such scans (gaps up to ``bridge_s`` closed); it is a *real
  merge* when both were visible apart in the ``context_s`` before it and one of them is visible
  during it, and a *real split* at its end when both are visible in the ``context_s`` after it.
  A real merge is *found* when merge relations in [start − context_s, end] into one tracker,
  together with that tracker's identity before the merge, name both pedestrians (identities of
  the trackers' snapshots); a real split likewise from split relations in
  [end − context_s, end + context_s].
* *False dynamic rate*: the share of beams on the static world (label 0) that the background
  model labels dynamic (the individuation's reading-labels artifact).
* *Objects*: for each placed object, the share of the scans in which it is visible and not merged
  (no reading of another entity within δ_I of one of its readings) in which some tracker's
  snapshot has its identity.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field as dc_field

from .params import field as pfield, validate
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .artifacts import artifact_file, atomic_path, check_destination, make_folder, read_metadata, write_results_json
from .errors import InputError, OpalError, ParameterError
from .pipeline import log_of_folder, prepare_discovery  # noqa: F401  (prepare_discovery: for the sections)

SECTIONS: dict[str, Callable[..., dict[str, Any]]] = {}


def section(name: str) -> Callable[[Callable[..., dict[str, Any]]], Callable[..., dict[str, Any]]]:
    """Register an evaluation section under ``name``, run as one transaction on its report folder
    ``OUT/NAME`` (:func:`_transaction`)."""
    def deco(fn: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
        import functools
        import inspect

        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def run(*args: Any, **kwargs: Any) -> dict[str, Any]:
            bound = sig.bind(*args, **kwargs)
            out, force = bound.arguments.get("out"), bool(bound.arguments.get("force", False))
            if out is None:
                return fn(*args, **kwargs)
            with _transaction(Path(out) / name, force):
                return fn(*args, **kwargs)

        SECTIONS[name] = run
        return run
    return deco


@contextlib.contextmanager
def _transaction(sec_dir: Path, force: bool) -> Iterator[None]:
    """A section's files in ``sec_dir`` (its top level: report, results, figures, run logs; not its
    work folder, the stage cache) all or none: a run that fails or is interrupted removes the files it
    wrote there and, with ``force``, puts back the ones it replaced, so the folder is never half old,
    half new. Without ``force`` an earlier report is refused first, as the section would."""
    refuse_earlier_report(sec_dir, force, make=False)   # the section's own refusal, before anything is made

    def state() -> dict[str, tuple[int, int, int]]:
        if not sec_dir.is_dir():
            return {}
        return {q.name: (st.st_ino, st.st_size, st.st_mtime_ns) for q in sec_dir.iterdir()
                if q.is_file() and not q.name.startswith(".") for st in [q.stat()]}

    before = state()
    keep = sec_dir / f".previous-{os.getpid()}"
    if before:
        keep.mkdir(exist_ok=True)
        for n in before:     # a link keeps the old file: every write replaces a file, never edits it
            try:
                os.link(sec_dir / n, keep / n)
            except OSError:
                shutil.copy2(sec_dir / n, keep / n)
    try:
        yield
    except BaseException:
        for n, st in state().items():
            if before.get(n) != st:                         # written by this run
                (sec_dir / n).unlink(missing_ok=True)
        for n in before:
            if not (sec_dir / n).exists():
                os.replace(keep / n, sec_dir / n)
        raise
    finally:
        shutil.rmtree(keep, ignore_errors=True)


def refuse_earlier_report(sec_dir: Path, force: bool, make: bool = True) -> None:
    """Refuse a section's report.md and results.json in ``sec_dir`` unless ``force`` (and a folder by
    either name always); ``make``: make ``sec_dir``."""
    for f in ("results.json", "report.md"):
        check_destination(sec_dir / f, force, make_parent=make)


def section_folders(name: str, out: str | Path | None, work: str | Path | None, force: bool,
                    needs_work: bool = True, what: str | None = None) -> tuple[Path | None, Path | None]:
    """``REPORT/NAME`` (``None`` without ``out``), refusing to overwrite its report.md and
    results.json without ``force``, and the work folder: ``work``, else ``REPORT/NAME/work`` when
    ``needs_work`` (an error naming ``what`` needs it when there is no report folder either)."""
    sec_dir = Path(out) / name if out is not None else None
    if sec_dir is not None:
        refuse_earlier_report(sec_dir, force)
    if work is None and needs_work:
        if sec_dir is None:
            raise ParameterError(f"{what or 'the ' + name + ' section'} needs an output folder (or a work folder)")
        work = sec_dir / "work"
    return sec_dir, Path(work) if work is not None else None


def check_section_params(name: str, params_file: str | Path) -> None:
    """Raise :class:`ParameterError` naming ``params_file`` unless section ``name`` takes the discovery
    parameters (a ``params`` keyword: discovery, classes, shapes, real)."""
    import inspect

    fn = SECTIONS.get(name)
    if fn is not None and "params" not in inspect.signature(fn).parameters:
        raise ParameterError(f"{params_file}: --params overrides the discovery parameters, which the {name} "
                             "section does not take (it runs with the stages' defaults)")


def run_section(name: str, log_or_dir: str | Path, out: str | Path | None = None, **options: Any
                ) -> dict[str, Any]:
    """Run the evaluation section ``name``; unknown names list the valid ones."""
    fn = SECTIONS.get(name)
    if fn is None:
        raise ParameterError(f"unknown evaluation section {name!r}; valid: {', '.join(sorted(SECTIONS))}")
    return fn(log_or_dir, out, **options)


# ---------------------------------------------------------------------------------------------
# ground truth from a simulated log


@dataclass
class GroundTruth:
    """The entities of ``/ground_truth/objects``, sampled at their update times.

    ``kind``/``name`` per entity id; ``updates[eid]`` = (times (U,), xy (U, 2), legs (U, 2, 2) or
    None, leg radius); ``deleted[eid]`` = sorted deletion times. ``scenario`` and ``seed`` from the
    log's metadata.
    """

    kind: dict[int, str] = dc_field(default_factory=dict)
    name: dict[int, str] = dc_field(default_factory=dict)
    updates: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None, float]] = dc_field(default_factory=dict)
    deleted: dict[int, np.ndarray] = dc_field(default_factory=dict)
    #: an object's heading (rad) at each of its updates (``theta`` of its metadata; NaN when absent)
    headings: dict[int, np.ndarray] = dc_field(default_factory=dict)
    scenario: str = ""
    seed: int | None = None

    def pose_at(self, t_ns: int, eid: int) -> np.ndarray:
        """``(x, y, θ)`` of ``eid`` by its last update at or before ``t_ns`` (NaN before its first)."""
        times, xy, _, _ = self.updates[eid]
        i = int(np.searchsorted(times, int(t_ns), side="right")) - 1
        if i < 0:
            return np.full(3, np.nan)
        return np.array([xy[i, 0], xy[i, 1], self.headings.get(eid, np.full(len(times), np.nan))[i]])

    def positions(self, t_ns: np.ndarray, eid: int) -> np.ndarray:
        """(S, 2) body position of ``eid`` at each time (NaN while absent: before its first update
        or after a deletion not followed by an update)."""
        return self._sample(t_ns, eid, legs=False)

    def legs(self, t_ns: np.ndarray, eid: int) -> np.ndarray:
        """(S, 2, 2) leg centres of pedestrian ``eid`` at each time (NaN while absent)."""
        return self._sample(t_ns, eid, legs=True)

    def _sample(self, t_ns: np.ndarray, eid: int, legs: bool) -> np.ndarray:
        t = np.asarray(t_ns, dtype=np.int64)
        times, xy, lg, _ = self.updates[eid]
        vals = lg if legs else xy
        if vals is None:
            return np.full((len(t), 2, 2), np.nan)
        i = np.searchsorted(times, t, side="right") - 1
        out = vals[np.clip(i, 0, None)].astype(np.float64, copy=True)
        absent = i < 0
        dels = self.deleted.get(eid)
        if dels is not None and len(dels):
            j = np.searchsorted(dels, t, side="right") - 1
            last_del = np.where(j >= 0, dels[np.clip(j, 0, None)], np.iinfo(np.int64).min)
            # a message's deletions come before its entities (foxglove.SceneUpdate): an entity deleted
            # and re-placed in one message (a babbling trial's new placement) is present from then on
            absent |= (j >= 0) & (last_del > times[np.clip(i, 0, None)])
        out[absent] = np.nan
        return out


def check_simulated(log_or_dir: str | Path, what: str) -> None:
    """Raise :class:`InputError` naming the log unless ``log_or_dir`` (a log, or a folder of a log's
    artifacts) is a simulated log in which some object or pedestrian appears, whose ground truth
    ``what`` compares with; before any work (the file's head and the MCAP summary's channels)."""
    from .mcap_io import mcap_summary
    from .readers import is_log, require_simulated

    p = Path(log_or_dir)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    log = p if is_log(p) else log_of_folder(p)
    require_simulated(log, f"not a simulated one: {what} compares with the ground truth `opal simulate` records "
                           "(real logs: `opal evaluate real`)")
    summary = mcap_summary(log)      # None for a log cut off before its summary: read_ground_truth says more
    if summary is not None and "/ground_truth/objects" not in {c.topic for c in summary.channels.values()}:
        raise InputError(no_entity_message(log))


def no_entity_message(log: Path) -> str:
    """The refusal of a simulated log with no ``/ground_truth/objects`` channel. The recorder sends an
    entity when it appears or moves, so such a log ended before any object or pedestrian appeared."""
    return (f"{log}: no object or pedestrian appears in this simulated log (no /ground_truth/objects message), "
            "so there is nothing to compare with: simulate it for longer")


def read_ground_truth(log: str | Path) -> GroundTruth:
    """Read the entities of a simulated log's ``/ground_truth/objects`` (foxglove.SceneUpdate)."""
    from mcap.records import Schema as McapSchema
    from mcap_protobuf.decoder import DecoderFactory

    from . import mcap_io

    p = Path(log)
    reader = mcap_io.McapReader(p)
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    gt = GroundTruth()
    raw: dict[int, list[tuple[int, float, float, Any]]] = {}
    leg_r: dict[int, float] = {}
    dels: dict[int, list[int]] = {}
    heads: dict[int, list[float]] = {}
    for ch, t_ns, data in reader.messages({"/ground_truth/objects"}):
        dec = decoders.get(ch.id)
        if dec is None:
            sc = reader.info.schemas.get(ch.schema_id)
            if sc is None:
                raise InputError(f"{p}: /ground_truth/objects has no schema")
            dec = factory.decoder_for(ch.message_encoding,
                                      McapSchema(id=sc.id, name=sc.name, encoding=sc.encoding, data=sc.data))
            if dec is None:
                raise InputError(f"{p}: /ground_truth/objects is not protobuf foxglove.SceneUpdate")
            decoders[ch.id] = dec
        try:
            msg = dec(bytes(data))
        except Exception as err:  # noqa: BLE001 - a malformed message names the file and time
            raise InputError(f"{p}: malformed /ground_truth/objects message at {t_ns} ns ({err})") from err
        for e in msg.entities:
            try:
                eid = int(e.id)
            except ValueError:
                continue
            md = {kv.key: kv.value for kv in e.metadata}
            gt.kind.setdefault(eid, md.get("kind", ""))
            gt.name.setdefault(eid, md.get("name", e.id))
            legs = None
            if e.cylinders:
                legs = [(c.pose.position.x, c.pose.position.y) for c in e.cylinders[:2]]
                leg_r[eid] = float(e.cylinders[0].size.x) / 2
            x = float(md.get("x", "nan"))
            y = float(md.get("y", "nan"))
            raw.setdefault(eid, []).append((int(t_ns), x, y, legs))
            heads.setdefault(eid, []).append(float(md.get("theta", "nan")))
        for d in msg.deletions:
            try:
                dels.setdefault(int(d.id), []).append(int(t_ns))
            except ValueError:
                continue
    if reader.info.truncated and not raw:
        raise InputError(f"{p}: log is cut off ({reader.info.problem}) before any ground truth")
    topics = reader.info.topics()
    if "/ground_truth/objects" not in topics:
        if any(t.startswith("/ground_truth/") for t in topics):    # simulated, but no entity ever appeared
            raise InputError(no_entity_message(p))
        raise InputError(f"{p}: no /ground_truth/objects topic: ground truth exists only for simulated logs")
    for eid, rows in raw.items():
        times = np.array([r[0] for r in rows], dtype=np.int64)
        xy = np.array([(r[1], r[2]) for r in rows], dtype=np.float64)
        has_legs = all(r[3] is not None and len(r[3]) == 2 for r in rows)
        legs = np.array([r[3] for r in rows], dtype=np.float64) if has_legs else None
        gt.updates[eid] = (times, xy, legs, leg_r.get(eid, 0.0))
        gt.headings[eid] = np.array(heads[eid], dtype=np.float64)
    gt.deleted = {k: np.array(sorted(v), dtype=np.int64) for k, v in dels.items()}
    md = reader.info.metadata.get("opal", {})
    gt.scenario = md.get("scenario", "")
    try:
        gt.seed = int(md["seed"]) if "seed" in md else None
    except ValueError:
        gt.seed = None
    return gt


# ---------------------------------------------------------------------------------------------
# the discovery figures: a pure function of in-memory tables


@dataclass(frozen=True)
class EvalParams:
    """How the discovery evaluation judges (ours: the thesis has no evaluation protocol)."""

    visible_beams: int = pfield(3, unit="beams", lo=1, hi=10_000,
                                doc="an entity is visible in a scan when this many beams hit it")
    bridge_s: float = pfield(0.5, unit="s", lo=0.0, hi=3600.0,
                             doc="close-pedestrian episodes separated by less are one episode")
    context_s: float = pfield(1.0, unit="s", lo=0.0, hi=3600.0,
                              doc="visibility window before and after an episode; the relations' time slack")
    delta_I: float = pfield(0.5, unit="m", symbol="δ_I", lo=1e-6, hi=100.0,
                            doc="closeness of readings and of pedestrians' legs (§4.2.1; set from the discovery "
                                "parameters that made the tracks)")

    def __post_init__(self) -> None:
        validate(self)


@dataclass
class DiscoveryInputs:
    """What the discovery figures are computed from (all in memory).

    ``scans``: the scan table (time_ns, pose_x, pose_y, pose_theta, angle_min, angle_increment,
    ranges, beam_labels). ``snapshots``: the snapshots table (snapshot_id, scan_index, center_x,
    center_y, radius, beams). ``tracks`` and ``relations``: the tracking artifacts.
    ``dynamic``: per beam of the scan table (flattened like ``ranges``) whether the background
    model labelled it dynamic, or None when unknown. ``tracks_without_permanence``: the same
    snapshots tracked by the thesis's rule alone, when ``tracks`` used object permanence (ours), else
    None (:func:`tracks_without_permanence`).
    """

    scans: pa.Table
    snapshots: pa.Table
    tracks: pa.Table
    relations: pa.Table
    truth: GroundTruth
    dynamic: np.ndarray | None = None
    tracks_without_permanence: pa.Table | None = None


def _flat(col: pa.ChunkedArray | pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """(values, offsets) of a list column."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr, pa.ChunkedArray):  # pragma: no cover - empty chunked arrays
        arr = pa.concat_arrays(arr.chunks) if arr.num_chunks else pa.array([], arr.type)
    offsets = np.asarray(arr.offsets.to_numpy(zero_copy_only=False), dtype=np.int64)
    values = arr.values.to_numpy(zero_copy_only=False)
    return values[offsets[0]:offsets[-1]], offsets - offsets[0]


@dataclass
class LabelledBeams:
    """The simulator's beam labels of a scan table (``beam_labels``: 0 static, ≥ 1 an entity).

    ``label`` per beam, −1 where the beam read no return (a noisy hit beyond range_max did not see
    its entity); ``offsets`` of each scan's beams; ``n_entities`` E, the largest label; ``count``
    (scans, E + 1) the beams on each label in each scan; ``visible`` where an entity has at least the
    visible-beams minimum (never the background, column 0)."""

    label: np.ndarray
    offsets: np.ndarray
    n_entities: int
    count: np.ndarray
    visible: np.ndarray


def labelled_beams(scans: pa.Table, visible_beams: int) -> LabelledBeams:
    """:class:`LabelledBeams` of a scan table with ``beam_labels`` and ``ranges``."""
    L, LO = _flat(scans["beam_labels"])
    R, _ = _flat(scans["ranges"])
    L = np.where(np.isfinite(R), L.astype(np.int64), -1)
    n = scans.num_rows
    E = int(L.max()) if len(L) else 0
    scan_of = np.repeat(np.arange(n), np.diff(LO))
    ent = L >= 1
    cnt = np.bincount(scan_of[ent] * (E + 1) + L[ent], minlength=n * (E + 1)).reshape(n, E + 1)
    visible = cnt >= visible_beams
    visible[:, 0] = False
    return LabelledBeams(L, LO, E, cnt, visible)


def snapshot_identities(snaps: pa.Table, beams: LabelledBeams
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each snapshot's identity, the label most of its beams carry (ties to the smaller label; −1
    for a snapshot without beams), and how many of its beams carry it; with the snapshots' scan
    indices and beam counts: ``(identity, top, scan_index, n_beams)``. Raises :class:`InputError`
    for snapshots that refer to scans or beams the table does not hold."""
    n_snap, n_scans = snaps.num_rows, len(beams.offsets) - 1
    L, LO, M = beams.label, beams.offsets, beams.n_entities + 2
    s_scan = snaps["scan_index"].to_numpy().astype(np.int64)
    if n_snap and (s_scan.min() < 0 or s_scan.max() >= n_scans):
        raise InputError(f"snapshots refer to scan {int(s_scan.max())}, the scan table has {n_scans} scans")
    B, BO = _flat(snaps["beams"])
    nb = np.diff(BO)
    rows = np.repeat(np.arange(n_snap), nb)
    if len(B) and (np.any(B < 0) or np.any(B >= np.diff(LO)[s_scan[rows]])):
        raise InputError("snapshots hold beam indices outside their scans")
    lab = L[LO[s_scan[rows]] + B.astype(np.int64)] if len(B) else np.zeros(0, np.int64)
    identity = np.full(n_snap, -1, dtype=np.int64)
    top = np.zeros(n_snap, dtype=np.int64)
    if len(lab):
        key, kc = np.unique(rows * M + (lab + 1), return_counts=True)
        krow, klab = key // M, key % M - 1
        o = np.lexsort((klab, -kc, krow))
        first = np.r_[True, krow[o][1:] != krow[o][:-1]]
        identity[krow[o][first]] = klab[o][first]
        top[krow[o][first]] = kc[o][first]
    return identity, top, s_scan, nb


def _runs(mask: np.ndarray, bridge: int) -> list[tuple[int, int]]:
    """Inclusive (start, end) index runs of True in ``mask``, joining runs whose gap is ≤ bridge."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return []
    cut = np.flatnonzero(np.diff(idx) > bridge + 1)
    starts = np.r_[idx[0], idx[cut + 1]]
    ends = np.r_[idx[cut], idx[-1]]
    return list(zip(starts.tolist(), ends.tolist()))


def discovery_figures(inp: DiscoveryInputs, ev: EvalParams = EvalParams()) -> tuple[dict[str, Any], dict[str, Any]]:
    """The discovery figures (see the module docstring). Returns (results, tables): ``results``
    maps figure names to numbers; ``tables`` holds per-object, per-merge and per-kind rows for the
    report."""
    scans, snaps, tracks, rel, gt = inp.scans, inp.snapshots, inp.tracks, inp.relations, inp.truth
    n_scans = scans.num_rows
    if scans["beam_labels"].null_count:
        raise InputError("scan table has no beam labels: the discovery evaluation needs a simulated log")
    t_scan = scans["time_ns"].to_numpy()
    beams = labelled_beams(scans, ev.visible_beams)
    L, LO, E = beams.label, beams.offsets, beams.n_entities
    cnt, visible, ent = beams.count, beams.visible, beams.label >= 1
    res: dict[str, Any] = {"scans": n_scans}
    tables: dict[str, Any] = {}

    # --- snapshots: identity, purity, completeness
    n_snap = snaps.num_rows
    identity, top, s_scan, nb = snapshot_identities(snaps, beams)
    with np.errstate(invalid="ignore", divide="ignore"):
        purity = np.where(nb > 0, top / np.maximum(nb, 1), np.nan)
    is_ent = identity >= 1
    comp = np.full(n_snap, np.nan)
    comp[is_ent] = top[is_ent] / np.maximum(cnt[s_scan[is_ent], identity[is_ent]], 1)
    res.update({
        "snapshots": n_snap,
        "snapshots_entity": int(is_ent.sum()),
        "snapshots_static": int((identity == 0).sum()),
        "snapshot_purity_mean": _mean(purity[nb > 0]),
        "snapshot_purity_mean_entity": _mean(purity[is_ent]),
        "snapshot_completeness_mean": _mean(comp[is_ent]),
    })

    # --- trackers per scan, their identities and positions
    sid_to_row = _index(snaps["snapshot_id"].to_numpy())

    def hypotheses(tracks: pa.Table) -> tuple[np.ndarray, ...]:
        """(tracker id, scan, identity, snapshot row) of every row of a tracks table."""
        tr_id = tracks["tracker_id"].to_numpy().astype(np.int64)
        tr_row = _lookup(sid_to_row, tracks["snapshot_id"].to_numpy(), "tracks", "snapshot")
        tr_scan = s_scan[tr_row] if len(tr_row) else np.zeros(0, np.int64)
        tr_ident = identity[tr_row] if len(tr_row) else np.zeros(0, np.int64)
        return tr_id, tr_scan, tr_ident, tr_row

    tr_id, tr_scan, tr_ident, tr_row = hypotheses(tracks)
    cx, cy = snaps["center_x"].to_numpy(), snaps["center_y"].to_numpy()
    entities = sorted(e for e in gt.updates if 1 <= e <= E) if E else []
    missing = sorted(set(np.unique(L[ent]).tolist()) - set(gt.updates))
    if missing:
        raise InputError(f"beam labels name entities {missing} that /ground_truth/objects never describes")
    pos = {e: gt.positions(t_scan, e) for e in entities}
    res["trackers"] = int(len(np.unique(tr_id)))

    # --- CLEAR MOT / IDF1
    kinds = {e: gt.kind.get(e, "") for e in entities}
    mot = _clear_mot(n_scans, visible, entities, tr_id, tr_scan, tr_ident, tr_row, cx, cy, pos, None)
    res.update(mot)
    for kind, label in (("object", "objects"), ("pedestrian", "pedestrians")):
        sub = [e for e in entities if kinds[e] == kind]
        if sub:
            m = _clear_mot(n_scans, visible, sub, tr_id, tr_scan, tr_ident, tr_row, cx, cy, pos, set(sub))
            res[f"mota_{label}"] = m["mota"]
            res[f"idf1_{label}"] = m["idf1"]
            for k in ("id_switches", "misses", "false_positives", "gt_detections", "motp_m"):
                res[f"{k}_{label}"] = m[k]
    if inp.tracks_without_permanence is not None:
        # what the thesis's tracker alone gives: identity is what object permanence (ours) buys
        t2 = inp.tracks_without_permanence
        m = _clear_mot(n_scans, visible, entities, *hypotheses(t2), cx, cy, pos, None)
        res["trackers_without_permanence"] = int(len(np.unique(t2["tracker_id"].to_numpy())))
        for k in ("mota", "idf1", "id_switches", "fragmentations"):
            res[f"{k}_without_permanence"] = m[k]

    # --- static/dynamic split
    if inp.dynamic is not None:
        dyn = np.asarray(inp.dynamic, dtype=bool)
        if len(dyn) != len(L):
            raise InputError(f"reading labels cover {len(dyn)} beams, the scan table has {len(L)}")
        static = L == 0
        res["false_dynamic_rate"] = float(dyn[static].mean()) if static.any() else float("nan")
        res["entity_dynamic_rate"] = float(dyn[ent].mean()) if ent.any() else float("nan")
    else:
        res["false_dynamic_rate"] = float("nan")

    # --- placed objects: tracked share while visible and not merged
    tracked = np.zeros((n_scans, E + 1), dtype=bool)
    ok = tr_ident >= 1
    tracked[tr_scan[ok], tr_ident[ok]] = True
    merged_obj = _merged_with_others(scans, L, LO, [e for e in entities if kinds[e] == "object"], ev.delta_I)
    rows_obj = []
    shares = []
    for e in entities:
        if kinds[e] != "object":
            continue
        base = visible[:, e] & ~merged_obj.get(e, np.zeros(n_scans, bool))
        n_base = int(base.sum())
        share = float(tracked[base, e].mean()) if n_base else float("nan")
        rows_obj.append({"entity": e, "name": gt.name.get(e, str(e)), "visible_scans": int(visible[:, e].sum()),
                         "visible_unmerged_scans": n_base, "tracked_share": share})
        if n_base:
            shares.append(share)
    tables["objects"] = rows_obj
    res["object_tracked_share_min"] = float(min(shares)) if shares else float("nan")
    res["object_tracked_share_mean"] = _mean(np.array(shares)) if shares else float("nan")

    # --- merges and splits: ground truth vs relations
    truth_rows, mres = _merges(gt, t_scan, visible, [e for e in entities if kinds[e] == "pedestrian"],
                               tr_id, tr_scan, tr_ident, t_scan[tr_scan] if len(tr_scan) else tr_scan, rel, ev)
    tables["merges"] = truth_rows
    res.update(mres)
    # who tracked whom, scan by scan (the report's identity timeline)
    tables["timeline"] = {"t_s": (t_scan - t_scan[0]) / 1e9 if n_scans else t_scan.astype(float),
                          "visible": visible, "entities": entities,
                          "labels": {e: f"{gt.name.get(e) or kinds[e]} ({e})" for e in entities},
                          "tr_scan": tr_scan, "tr_ident": tr_ident, "tr_id": tr_id}
    return res, tables


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def _index(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    o = np.argsort(ids, kind="stable")
    return ids[o], o


def _lookup(index: tuple[np.ndarray, np.ndarray], keys: np.ndarray, what: str, of: str) -> np.ndarray:
    sorted_ids, o = index
    if len(keys) == 0:
        return np.zeros(0, np.int64)
    i = np.searchsorted(sorted_ids, keys)
    bad = (i >= len(sorted_ids)) | (sorted_ids[np.clip(i, 0, len(sorted_ids) - 1)] != keys)
    if bad.any():
        raise InputError(f"{what} name {of} {int(keys[np.argmax(bad)])}, which the snapshots table lacks")
    return o[i]


def _motmetrics() -> Any:
    try:
        import motmetrics as mm
    except ImportError as err:  # pragma: no cover - an install without the test extras
        raise OpalError("the discovery evaluation needs py-motmetrics: pip install motmetrics") from err
    # motmetrics 1.4.0 calls np.asfarray (removed in numpy 2.0) in iou_matrix only; we pass our own
    # distance matrices and never call it, so no shim is needed (checked with numpy 2.4).
    return mm


def _clear_mot(n_scans: int, visible: np.ndarray, entities: list[int], tr_id: np.ndarray, tr_scan: np.ndarray,
               tr_ident: np.ndarray, tr_row: np.ndarray, cx: np.ndarray, cy: np.ndarray,
               pos: dict[int, np.ndarray], only: set[int] | None) -> dict[str, Any]:
    """CLEAR MOT and IDF1 over every scan (py-motmetrics), identity-gated distances in metres.

    ``only``: restrict to hypotheses whose identity is in this set (a per-kind figure)."""
    mm = _motmetrics()
    acc = mm.MOTAccumulator(auto_id=True)
    ents = np.asarray(entities, dtype=np.int64)
    vis = visible[:, ents] if len(ents) else np.zeros((n_scans, 0), bool)
    keep = np.ones(len(tr_id), bool) if only is None else np.isin(tr_ident, list(only))
    o = np.argsort(tr_scan[keep], kind="stable")
    h_scan = tr_scan[keep][o]
    h_id, h_ident, h_row = tr_id[keep][o], tr_ident[keep][o], tr_row[keep][o]
    bounds = np.searchsorted(h_scan, np.arange(n_scans + 1))
    nan = float("nan")
    for s in range(n_scans):
        objs = ents[vis[s]]
        a, b = bounds[s], bounds[s + 1]
        # a tracker on an entity seen by fewer than visible_beams beams is neither right nor wrong
        hj = [j for j in range(a, b) if not (h_ident[j] >= 1 and not visible[s, h_ident[j]])]
        D = np.full((len(objs), len(hj)), nan)
        if len(objs) and hj:
            for col, j in enumerate(hj):
                k = np.flatnonzero(objs == h_ident[j])
                if len(k):
                    p = pos[int(objs[k[0]])][s]
                    r = h_row[j]
                    d = math.hypot(cx[r] - p[0], cy[r] - p[1])
                    D[k[0], col] = d if math.isfinite(d) else 0.0
        acc.update(objs.tolist(), h_id[hj].tolist(), D)
    mh = mm.metrics.create()
    names = ["mota", "motp", "idf1", "idp", "idr", "num_switches", "num_fragmentations", "num_objects",
             "num_matches", "num_misses", "num_false_positives", "precision", "recall", "mostly_tracked",
             "partially_tracked", "mostly_lost", "num_unique_objects"]
    summ = mh.compute(acc, metrics=names, name="all")
    row = {k: summ[k].iloc[0] for k in names}

    def num(v: Any) -> float:
        v = float(v)
        return v if math.isfinite(v) else float("nan")

    return {"mota": num(row["mota"]), "motp_m": num(row["motp"]), "idf1": num(row["idf1"]),
            "idp": num(row["idp"]), "idr": num(row["idr"]),
            "id_switches": int(row["num_switches"]), "fragmentations": int(row["num_fragmentations"]),
            "gt_detections": int(row["num_objects"]), "matches": int(row["num_matches"]),
            "misses": int(row["num_misses"]), "false_positives": int(row["num_false_positives"]),
            "precision": num(row["precision"]), "recall": num(row["recall"]),
            "mostly_tracked": int(row["mostly_tracked"]), "partially_tracked": int(row["partially_tracked"]),
            "mostly_lost": int(row["mostly_lost"]), "gt_entities": int(row["num_unique_objects"])}


def _merged_with_others(scans: pa.Table, L: np.ndarray, LO: np.ndarray, objects: list[int], delta_I: float
                        ) -> dict[int, np.ndarray]:
    """Per object, per scan: whether a reading of another entity lies within δ_I of one of its
    readings (true labels, the scan's laser pose): the object's snapshot cannot be its own there."""
    from scipy.spatial import cKDTree

    n_scans = scans.num_rows
    out = {e: np.zeros(n_scans, bool) for e in objects}
    ent = np.flatnonzero(L >= 1)
    if not objects or len(ent) == 0:
        return out
    R, _ = _flat(scans["ranges"])
    s_of = np.searchsorted(LO, ent, side="right") - 1
    b = ent - LO[s_of]
    th = (scans["pose_theta"].to_numpy()[s_of] + scans["angle_min"].to_numpy()[s_of]
          + b * scans["angle_increment"].to_numpy()[s_of])
    r = R[ent].astype(np.float64)
    x = scans["pose_x"].to_numpy()[s_of] + r * np.cos(th)
    y = scans["pose_y"].to_numpy()[s_of] + r * np.sin(th)
    # scans far apart in a third coordinate: a neighbour query never crosses scans
    sep = 10.0 * (delta_I + 1.0)
    pts = np.c_[x, y, s_of * sep]
    lab = L[ent]
    for e in objects:
        mine = lab == e
        others = ~mine
        if not mine.any() or not others.any():
            continue
        d, _ = cKDTree(pts[others]).query(pts[mine], k=1, distance_upper_bound=delta_I)
        hit = np.isfinite(d) & (d < delta_I)
        out[e][s_of[mine][hit]] = True
    return out


def _merges(gt: GroundTruth, t_scan: np.ndarray, visible: np.ndarray, peds: list[int], tr_id: np.ndarray,
            tr_scan: np.ndarray, tr_ident: np.ndarray, tr_time: np.ndarray, rel: pa.Table, ev: EvalParams
            ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Real merges/splits of pedestrian pairs vs the merge/split relations (module docstring)."""
    n = len(t_scan)
    period = float(np.median(np.diff(t_scan))) if n > 1 else 1e8
    bridge = int(round(ev.bridge_s * 1e9 / period))
    ctx = max(1, int(round(ev.context_s * 1e9 / period)))
    ctx_ns = int(ev.context_s * 1e9)
    legs = {e: gt.legs(t_scan, e) for e in peds}
    kind = rel["kind"].to_pylist()
    r_from = rel["from_tracker"].to_pylist()
    r_to = rel["to_tracker"].to_pylist()
    r_t = rel["time_ns"].to_pylist()
    # identities of a tracker's snapshots in time order
    by_tr: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if len(tr_id):
        o = np.lexsort((tr_time, tr_id))
        ids, tt, idn = tr_id[o], tr_time[o], tr_ident[o]
        cut = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1], True])
        for a, b in zip(cut[:-1], cut[1:]):
            by_tr[int(ids[a])] = (tt[a:b], idn[a:b])

    def ident(tr: int, t: int, when: str) -> int | None:
        """Identity of tracker ``tr``'s snapshot: the last before t ('before'), the last at or
        before t ('upto'), or the one at t ('at')."""
        v = by_tr.get(tr)
        if v is None:
            return None
        tt, idn = v
        if when == "at":
            i = np.searchsorted(tt, t)
            return int(idn[i]) if i < len(tt) and tt[i] == t else None
        i = np.searchsorted(tt, t, side="left" if when == "before" else "right") - 1
        return int(idn[i]) if i >= 0 else None

    # merge events: (target, time) -> identities; split events: (source, time) -> identities
    merge_ev: dict[tuple[int, int], set[int]] = {}
    split_ev: dict[tuple[int, int], set[int]] = {}
    for k, fr, to, t in zip(kind, r_from, r_to, r_t):
        if k == "merge":
            s = merge_ev.setdefault((to, t), set())
            i_from = ident(fr, t, "upto")
            i_to = ident(to, t, "before")
            s.update(x for x in (i_from, i_to) if x is not None and x >= 1)
        elif k == "split":
            s = split_ev.setdefault((fr, t), set())
            i_to = ident(to, t, "at")
            i_from = ident(fr, t, "at")
            s.update(x for x in (i_to, i_from) if x is not None and x >= 1)
    rows: list[dict[str, Any]] = []
    n_merge = n_merge_found = n_split = n_split_found = 0
    matched_merge_ev: set[tuple[int, int]] = set()
    matched_split_ev: set[tuple[int, int]] = set()
    for ia, a in enumerate(peds):
        for b in peds[ia + 1:]:
            la, lb = legs[a], legs[b]
            ra, rb = gt.updates[a][3], gt.updates[b][3]
            d = np.linalg.norm(la[:, :, None, :] - lb[:, None, :, :], axis=3).reshape(n, 4)
            with np.errstate(invalid="ignore"):
                gap = np.nanmin(np.where(np.isfinite(d), d, np.inf), axis=1) - ra - rb
            close = np.isfinite(gap) & (gap < ev.delta_I)
            both = visible[:, a] & visible[:, b]
            either = visible[:, a] | visible[:, b]
            for s0, s1 in _runs(close, bridge):
                is_merge = bool(both[max(0, s0 - ctx):s0].any() and either[s0:s1 + 1].any())
                is_split = bool(both[s1 + 1:s1 + 1 + ctx].any() and either[s0:s1 + 1].any())
                if not (is_merge or is_split):
                    continue
                t0, t1 = int(t_scan[s0]), int(t_scan[s1])
                found_m = found_s = False
                if is_merge:
                    n_merge += 1
                    for key, ids in merge_ev.items():
                        if t0 - ctx_ns <= key[1] <= t1 and {a, b} <= ids:
                            found_m = True
                            matched_merge_ev.add(key)
                    n_merge_found += found_m
                if is_split:
                    n_split += 1
                    for key, ids in split_ev.items():
                        if t1 - ctx_ns <= key[1] <= t1 + ctx_ns and {a, b} <= ids:
                            found_s = True
                            matched_split_ev.add(key)
                    n_split_found += found_s
                rows.append({"a": a, "b": b, "start_s": t0 / 1e9, "end_s": t1 / 1e9,
                             "min_gap_m": float(np.min(gap[s0:s1 + 1])),
                             "merge": "found" if found_m else ("missed" if is_merge else "-"),
                             "split": "found" if found_s else ("missed" if is_split else "-")})
    n_merge_rel = kind.count("merge")
    n_split_rel = kind.count("split")
    return rows, {
        "merges_true": n_merge, "merges_true_found": n_merge_found,
        "splits_true": n_split, "splits_true_found": n_split_found,
        "merges_found": n_merge_rel, "splits_found": n_split_rel,
        "merge_events_found": len(merge_ev), "split_events_found": len(split_ev),
        "merge_events_matched": len(matched_merge_ev), "split_events_matched": len(matched_split_ev),
    }


# ---------------------------------------------------------------------------------------------
# the discovery section: run or read the stages, compute, write the report


def load_discovery_inputs(folder: Path, log: Path) -> DiscoveryInputs:
    """Read a prepared folder's tables and the log's ground truth; a folder whose tracks were not made
    from its snapshots, or its snapshots from its scan table, is refused (they come from other runs)."""
    from .ingest import read_scans
    from .individuate import read_snapshots
    from .perceive_shapes import check_folder_made_together
    from .track import read_relations, read_tracks

    check_folder_made_together(folder, folder / artifact_file("scans"))
    cols = ["time_ns", "pose_x", "pose_y", "pose_theta", "angle_min", "angle_increment", "ranges", "beam_labels"]
    scans = read_scans(folder / artifact_file("scans"), columns=cols)
    unlabelled = scans["beam_labels"].null_count
    if unlabelled:
        first = int(np.flatnonzero(scans["beam_labels"].is_null().to_numpy(zero_copy_only=False))[0])
        raise InputError(f"{folder / 'scans.parquet'} (from {log}): {unlabelled} of {scans.num_rows} scans have no "
                         f"beam labels, the first at row {first}: the discovery evaluation needs the simulator's "
                         "labels of every scan (a log cut off loses those of its last scan)")
    snaps = read_snapshots(folder / artifact_file("snapshots"),
                           columns=["snapshot_id", "scan_index", "center_x", "center_y", "radius", "beams"])
    return DiscoveryInputs(scans, snaps, read_tracks(folder), read_relations(folder), read_ground_truth(log),
                           _reading_dynamic(folder, scans))


def tracks_without_permanence(folder: Path, used: dict[str, Any]) -> pa.Table | None:
    """The folder's snapshots tracked again with the tracking parameters ``used`` but object
    permanence off (the thesis's tracker alone; in memory), or None when the tracks had none."""
    import dataclasses

    from .discovery_params import TRACK_FIELDS
    from .track import default_params, track_table

    if not used.get("permanence"):
        return None
    p = default_params()
    given = {k: used[k] for k in TRACK_FIELDS if k in used and hasattr(p, k)}
    r = track_table(folder / artifact_file("snapshots"), dataclasses.replace(p, **{**given, "permanence": False}))[0]
    return pa.table({"tracker_id": r.tracker_id, "snapshot_id": r.snapshot_id})


def _reading_dynamic(folder: Path, scans: pa.Table) -> np.ndarray | None:
    """Per beam (flattened like the scan table's ranges): labelled dynamic by the background model
    (the individuation's ``labels.parquet``); None when the folder has no reading labels."""
    from .background import DYNAMIC
    from .individuate import LABELS_FILE, read_labels

    path = folder / LABELS_FILE
    if not path.exists():
        return None
    t = read_labels(path)
    if t.num_rows != scans.num_rows:
        raise InputError(f"{path}: {t.num_rows} scans, the scan table has {scans.num_rows}")
    lab, _ = _flat(t["labels"])
    return lab == DYNAMIC


@section("discovery")
def evaluate_discovery(log_or_dir: str | Path, out: str | Path | None = None, *, work: str | Path | None = None,
                       params: Any = None, force: bool = False, ev: EvalParams | None = None,
                       ingest: Any = None) -> dict[str, Any]:
    """Evaluate individuation and tracking against the ground truth of a simulated log.

    ``log_or_dir``: a simulated MCAP log (the stages run into ``work``, default
    ``OUT/discovery/work``) or a folder of discovery artifacts beside its log. Writes
    ``OUT/discovery/report.md`` and ``results.json`` when ``out`` is given (refusing to overwrite
    without ``force``); returns the flat results.
    """
    from .params import to_dict
    from .readers import is_log
    from .track import default_params

    params = params if params is not None else default_params()
    check_simulated(log_or_dir, "the discovery section")
    sec_dir, work = section_folders("discovery", out, work, force, needs_work=is_log(log_or_dir),
                                    what="evaluating a log")
    folder, log = prepare_discovery(log_or_dir, work, params, force, ingest=ingest)
    # the parameters that made the tracks (a folder's artifacts may come from another run)
    used = read_metadata(folder / artifact_file("tracks")).get("params") or to_dict(params)
    scan_params = read_metadata(folder / artifact_file("scans")).get("params") or {}
    ev = ev or EvalParams(delta_I=float(used.get("delta_I", 0.5)))
    inp = load_discovery_inputs(folder, log)
    inp.tracks_without_permanence = tracks_without_permanence(folder, used)
    res, tables = discovery_figures(inp, ev)
    results: dict[str, Any] = {"scenario": inp.truth.scenario, "seed": inp.truth.seed, **res}
    for k, v in used.items():
        results[f"params.{k}"] = v
    for k, v in ev.__dict__.items():
        results[f"eval.{k}"] = v
    # how the scan table's poses were made (opal ingest --refine-poses; tables before it: none)
    results["ingest.refine_poses"] = str(scan_params.get("refine_poses", "none"))
    if sec_dir is not None:
        results.update(discovery_plots(sec_dir, folder, tables, results))
        write_report(sec_dir, results, tables, log, folder)
    return results


def discovery_plots(sec_dir: Path, folder: Path, tables: dict[str, Any], results: dict[str, Any]) -> dict[str, Any]:
    """The discovery report's figures, in ``sec_dir``: who tracked whom over the whole log
    (:func:`stages.figures.identity_timeline`), Fig. 4.1 at the scan with the most tracked readings and
    Fig. 4.6 over the 10 s holding the most tracked snapshots (as the real section draws them).
    Returns the figures' results: what they show."""
    from .figures import busiest_figures, identity_timeline

    make_folder(sec_dir)
    tl = tables["timeline"]
    drawn = identity_timeline(sec_dir / "fig_identity_timeline.png", tl["t_s"], tl["visible"], tl["entities"],
                              tl["labels"], tl["tr_scan"], tl["tr_ident"], tl["tr_id"],
                              f"Who tracked whom: {results.get('scenario')}, seed {results.get('seed')} "
                              f"(MOTA {results.get('mota', math.nan):.3f}, IDF1 {results.get('idf1', math.nan):.3f})")
    out: dict[str, Any] = {"timeline_entities": drawn["entities"], "timeline_trackers": drawn["trackers"]}
    out.update(busiest_figures(folder, sec_dir / "fig_4_1.png", sec_dir / "fig_4_6.png"))
    return out


TARGETS = [  # (figure, comparison, threshold, what)
    ("false_dynamic_rate", "<=", 0.01, "false dynamic rate ≤ 1 %"),
    ("snapshot_purity_mean", ">=", 0.95, "snapshot purity ≥ 0.95 mean"),
    ("mota", ">=", 0.85, "MOTA ≥ 0.85 (objects and pedestrians)"),
    # ours, beside the pooled MOTA: 94 % of the ground truth is still objects, so the pooled
    # figure stays above 0.85 with every pedestrian missed
    ("mota_pedestrians", ">=", 0.85, "MOTA of the pedestrians alone ≥ 0.85"),
    ("object_tracked_share_min", ">=", 0.90, "every object tracked ≥ 90 % of its visible, unmerged scans"),
]


_COMPARE = {"<": lambda v, t: v < t, "<=": lambda v, t: v <= t, ">=": lambda v, t: v >= t, ">": lambda v, t: v > t,
            "==": lambda v, t: v == t}


def check_targets(results: dict[str, Any], targets: list[tuple[str, str, float, str]]
                  ) -> list[tuple[str, float, bool | None]]:
    """(what, measured value, met?) per target; None when the figure is missing or not finite."""
    out: list[tuple[str, float, bool | None]] = []
    for key, cmp, thr, what in targets:
        v = results.get(key, float("nan"))
        known = isinstance(v, (int, float)) and math.isfinite(v)
        out.append((what, v, None if not known else bool(_COMPARE[cmp](v, thr))))
    return out


def target_status(results: dict[str, Any]) -> list[tuple[str, float, bool | None]]:
    out = check_targets(results, TARGETS)
    m, mf = results.get("merges_true", 0), results.get("merges_true_found", 0)
    s, sf = results.get("splits_true", 0), results.get("splits_true_found", 0)
    out.append(("every real merge found as a merge relation", float(mf) / m if m else float("nan"),
                (mf == m) if m else None))
    out.append(("every real split found as a split relation", float(sf) / s if s else float("nan"),
                (sf == s) if s else None))
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        return f"{v:.4f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def write_report(sec_dir: Path, results: dict[str, Any], tables: dict[str, Any], log: Path, folder: Path) -> None:
    """``report.md`` (tables) and ``results.json`` (flat), both written atomically."""
    make_folder(sec_dir)
    lines = [f"# Discovery evaluation: {results.get('scenario') or log.name}, seed {results.get('seed')}", "",
             f"Log `{log}`, artifacts in `{folder}`; {results['scans']} scans.", "",
             "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for what, v, ok in target_status(results):
        lines.append(f"| {what} | {_fmt(v)} | {'yes' if ok else ('no' if ok is False else '–')} |")
    lines += ["", "How tracking is scored (`stages.evaluate`): a tracker is paired only with the entity most of "
              "its snapshot's beams belong to, with no distance gate; a tracker on an entity seen by fewer than "
              f"{results.get('eval.visible_beams', '?')} beams is left out of that scan (neither a match nor a "
              "false positive); MOTP is the distance from the snapshot's centre to the entity's body origin; the "
              "per-kind figures leave out trackers on the static world. The pooled MOTA is mostly still objects, "
              "hence the pedestrians' own target. IDF1 and the switches are those of the tracks as made, with "
              "object permanence (ours) when it is on; `*_without_permanence` gives the thesis's tracker alone "
              "on the same snapshots."]
    groups = [
        ("Individuation", ["false_dynamic_rate", "entity_dynamic_rate", "snapshots", "snapshots_entity",
                           "snapshots_static", "snapshot_purity_mean", "snapshot_purity_mean_entity",
                           "snapshot_completeness_mean"]),
        ("Tracking (CLEAR MOT, IDF1; py-motmetrics)", [
            "trackers", "mota", "motp_m", "idf1", "idp", "idr", "id_switches", "fragmentations", "precision",
            "recall", "gt_detections", "matches", "misses", "false_positives", "gt_entities", "mostly_tracked",
            "partially_tracked", "mostly_lost"]
         + [f"{k}_{kind}" for kind in ("objects", "pedestrians")
            for k in ("mota", "idf1", "motp_m", "id_switches", "misses", "false_positives", "gt_detections")]
         + [f"{k}_without_permanence" for k in ("trackers", "mota", "idf1", "id_switches", "fragmentations")]),
        ("Merges and splits", ["merges_true", "merges_true_found", "splits_true", "splits_true_found",
                               "merges_found", "merge_events_found", "merge_events_matched", "splits_found",
                               "split_events_found", "split_events_matched"]),
        ("Objects", ["object_tracked_share_min", "object_tracked_share_mean"]),
    ]
    for title, keys in groups:
        lines += ["", f"## {title}", "", "| figure | value |", "|---|---|"]
        lines += [f"| `{k}` | {_fmt(results[k])} |" for k in keys if k in results]
    lines += ["", "### Per placed object", "",
              "| entity | name | visible scans | visible, unmerged | tracked share |", "|---|---|---|---|---|"]
    for r in tables.get("objects", []):
        lines.append(f"| {r['entity']} | {r['name']} | {r['visible_scans']} | {r['visible_unmerged_scans']} | "
                     f"{_fmt(r['tracked_share'])} |")
    lines += ["", "### Pedestrian pairs closer than δ_I", "",
              "| a | b | start (s) | end (s) | min leg gap (m) | merge relation | split relation |",
              "|---|---|---|---|---|---|---|"]
    for r in tables.get("merges", []):
        lines.append(f"| {r['a']} | {r['b']} | {r['start_s']:.2f} | {r['end_s']:.2f} | {r['min_gap_m']:.3f} | "
                     f"{r['merge']} | {r['split']} |")
    if "timeline_entities" in results:
        lines += ["", "## Figures", "", "![who tracked whom](fig_identity_timeline.png)", "",
                  f"Who tracked whom: each of the {results['timeline_entities']} entities at every scan where it is "
                  "visible, in the colour of the tracker whose snapshot is mostly its readings (its id wherever "
                  "the row's tracker changes), grey where none is. A change of colour along a row is an identity "
                  f"switch; {results['timeline_trackers']} trackers cover an entity.", "",
                  "![Fig. 4.1](fig_4_1.png)", "",
                  f"Fig. 4.1 at scan {results['fig_4_1_scan']}, the scan with the most tracked readings."]
        if "fig_4_6_trackers" in results:
            lines += ["", "![Fig. 4.6](fig_4_6.png)", "",
                      f"Fig. 4.6, {results['fig_4_6_from_s']:g}–{results['fig_4_6_to_s']:g} s, the 10 s with the most "
                      f"tracked snapshots ({results['fig_4_6_trackers']} trackers drawn)."]
    params = {k[7:]: v for k, v in results.items() if k.startswith("params.")}
    lines += ["", "## Parameters", "", "| parameter | value |", "|---|---|"]
    lines += [f"| `{k}` | {v} |" for k, v in params.items()]
    if "ingest.refine_poses" in results:
        lines += [f"| `ingest.refine_poses` | {results['ingest.refine_poses']} (the scan table's poses: "
                  + ("refined against a map of the log's scans" if results["ingest.refine_poses"] == "map"
                     else "the localiser's, as logged") + ") |"]
    with atomic_path(sec_dir / "report.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    write_results_json(sec_dir / "results.json", results)


# the other sections live in their own modules and register themselves on import
from . import evaluate_actions as _evaluate_actions  # noqa: E402,F401
from . import evaluate_classes as _evaluate_classes  # noqa: E402,F401
from . import evaluate_real as _evaluate_real  # noqa: E402,F401
from . import evaluate_shapes as _evaluate_shapes  # noqa: E402,F401
from . import evaluate_tasks as _evaluate_tasks  # noqa: E402,F401


def __getattr__(name: str) -> Any:
    """Names of the section modules stay importable from here (``stages.evaluate.ShapesEvalParams``)."""
    for mod in (_evaluate_shapes, _evaluate_actions, _evaluate_tasks, _evaluate_real, _evaluate_classes):
        if hasattr(mod, name):
            return getattr(mod, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
