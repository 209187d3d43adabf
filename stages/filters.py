r"""The perceptual filters of Fig. 6.1, one row per learning step, from a babbling log (thesis §6.5).

The pure core, :func:`compute_percepts`, takes in-memory tables — the scan table (laser poses, ranges),
the snapshots and their trackers, the motor commands and the trials — and returns the percepts table
that :func:`stages.learn_actions.PerceptSequence.from_columns` reads (via :func:`percept_sequence`).
The shell, :func:`extract_percepts`, runs ingest → individuate → track where needed and writes
``percepts.parquet``.

Filters (Fig. 6.1, §6.5, §6.7.2)
--------------------------------
* ``robot_location`` (m, map) and ``robot_heading`` (unit vector): the robot's *base* pose, derived
  from the scan table's laser pose with the base→laser mount read from the log's ``/tf``
  (``base_link → laser``): :math:`\theta_b = \theta_L - \theta_m`,
  :math:`x_b = x_L - R(\theta_b)\,(x_m, y_m)`. A log without that transform uses the laser pose as the
  robot's (recorded in the metadata as ``robot_pose``).
* ``robot_theta`` (rad, [−π, π)): the base heading — a distractor (§6.7.2).
* ``distance`` (m): :math:`\min\{z_t(i) \mid i \in Supp_t(\tau)\}` (eq. 6.14), the support being the
  beams of the object's snapshot.
* ``angle`` (the thesis's beam-index degrees, 90 straight ahead):
  :math:`\mathrm{mean}\{i \mid i \in Supp_t(\tau)\}` (eq. 6.13), computed for any laser as
  :math:`90 + \deg(\theta_{min} + \bar{i}\,\Delta\theta)` — exactly the mean beam index for the
  thesis's 181-beam, 1° laser starting at −90°.
* ``location`` (m, map) and ``heading`` (unit vector): "Object localization, described in the previous
  chapter, provides the position and heading of the object" (§6.5). Each step's scan of the object is
  localised against the object's structural shape model (:func:`stages.recognize.localise`, §5.4): the
  model the robot learned before babbling by circling the object (chapter 5;
  :func:`stages.execute.object_model`, the one the tasks executive localises against), for the object
  the log's metadata names (``babbling.object``: the experimenter's choice of object, not its pose).
  location is the model's hull centroid in the map, heading the model frame's x axis. A trial's first
  fix tries ``localise_starts`` headings about the snapshot's centre; later ones start from the last
  fix's frame moved with the snapshot's centre (and fall back to the headings). BV constrains only the
  silhouette (every point within the other scans' bound rays), not the ranges, so a scan of one face and
  its rounded corners (13–19 beams of the bin at 1.2 m) has BV = 0 over a quarter radian of headings
  (measured: starts converged to fixes 0.25 rad apart, all with BV ≈ 1e-19), and the first start won.
  The ranges do determine it: fitting the scan's points to the model's surface, point to plane (the
  model's points smoothed over ``localise_surface_radius``, a normal from each neighbourhood), brings
  every zero-BV start to within 2° of the true heading on the same scans; BV is then minimised again
  from the fitted pose (it stays where BV is already zero). Among the fixes whose BV is within
  ``localise_bv_tolerance`` of the least, the one whose points lie closest to the surface wins (ours,
  an ICP-style step on top of §5.4's localisation). A fix is accepted when
  its exterior error is at most ``localise_max_exterior`` and its centre within ``localise_max_shift`` of
  the snapshot's centre; otherwise, and when the scan has no usable bound (occluded, or the object cut by
  both edges of the view), location and heading are ⊥ at that step. A scan in which the object runs on
  past one edge of the 180° view (the bin beside the bumper) lacks that bound, and the thesis ignores
  such scans (§5.3); with ``localise_open_edge`` (ours) it is localised from the last fix by the error
  vectors that need no bound or silhouette on the cut side (:func:`stages.align.pack`), the range fit as
  above: on babbling seeds 1–5 it localises 99 % of the perceived steps instead of 84 %, and the new
  fixes' step changes are within 3.1–3.8 cm (median) of the true ones, as the others' (2.8–3.1 cm).
  Why not the snapshot's centre: when the robot drives past the bin at its side the visible part of
  the bin changes and the snapshot's centre moves by 0.13–0.34 m while the bin stays still (measured
  on babbling logs against the simulator's truth), so side passes looked like pushes and V could learn
  no angle constraint; the localised centre's change is within 3 cm (median) of the true change. With
  ``location_from = "snapshot_centre"`` (or a log that names no object) the snapshot's centre stands in
  and heading is ⊥.
  The source is written into the artifact's metadata (``location_source``, ``heading_source``).
  A log's trials are localised side by side (each from its own fresh start, as if alone): every round's
  localisations of all trials, and the heading starts of one scan, in one batched Levenberg–Marquardt
  (:func:`stages.recognize.localise_many`), and their range fits in one batched trust-region solve
  (:meth:`stages.recognize.SurfaceFit.fit_many`); on babbling seed 1 the percepts take 6 s instead of
  17 s, the fixes the same to 1e-9 m.
* ``object_theta`` (rad, [−π, π)): the distractor is drawn from the snapshot, defined whenever the
  object is perceived (a distractor that is ⊥ where localisation fails would tell where the object
  is, at the edge of the view): the doubled direction in the map of the principal axis of the
  snapshot's points, :math:`2\varphi` wrapped (the axis is defined modulo π; doubling makes it a
  continuous angle). Like the thesis's object-theta it is irrelevant to every action.

⊥ (NaN) whenever the object is not perceived (``valid`` False).

Which tracker is the object (no ground truth)
---------------------------------------------
Per trial: the *seed* tracker is, among the trackers holding a snapshot no larger than
``max_radius`` within the first ``start_window_s`` of the trial (the experimenter placed the object
in view), the one with most snapshots in the trial. Trackers end and restart (occlusion, the object
leaving the field of view, pose-jump resets), so the chain continues with the earliest tracker that
starts after the chain's current tracker's last scan and whose first snapshot's centre lies within
``chain_gate`` of the chain's last seen centre (the object stays still when not perceived: only a
push, which needs it in front of the laser, moves it); ties go to the tracker with more snapshots.

Steps
-----
One step every ``step_s`` (1 s: the thesis's "approximately one observation per second") from each
trial's start, so with the babbling hold of 2 s every step interval [t_k, t_k + step_s] lies inside
one hold. The step's percepts are those of the first scan at or after t_k; its command ``(v, omega)``
is the command in effect (the log's ``active_v``, ``active_w``) at the interval's midpoint, so
δ_t = f_{t+1} − f_t is paired with the command that produced it. ``segment`` is the trial number
(from the ``place`` events of ``/events``); steps before the first trial (the empty-room spin) are
dropped.

ROS logs
--------
A ROS 1 bag or ROS 2 log of a robot driven by velocity commands is read too (:func:`ros_log_inputs`,
:mod:`stages.readers.commands`): v and ω from ``geometry_msgs/Twist`` (or ``TwistStamped``) on
``command_topic``, on the scans' clock, each held until the next; the trials are the runs of commands
without a pause of more than ``trial_gap_s``, and since nothing tells where the object was set down,
the seed tracker may appear anywhere in its trial and the chain is followed back from it as well as
forward. The object names no catalogue model, so location(τ) is the snapshot's centre and heading(τ) ⊥,
unless the object's structural model is given (:func:`built_shape`: a folder `opal build-models`
wrote from a log of the robot circling the object, `opal learn-actions --object-model`), against which
each step's scan is localised as above. ``commands_source`` in the artifact's metadata says which
topic and clock were used.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .artifacts import artifact_file, made_from, read_metadata, read_table, write_table
from .errors import InputError, OutputError, ParameterError
from .params import field, to_dict, validate

PERCEPTS_FILE = artifact_file("percepts")
ROBOT_POSE_BASE = "base pose: the laser pose with the base_link→laser mount of /tf removed"
ROBOT_POSE_LASER = "laser pose taken as the robot's (the log has no base_link→laser transform)"
LOCATION_SOURCE = "snapshot centre (no localisation against an object model)"
HEADING_SOURCE = "⊥ throughout (not computed: no localisation)"
LOCATION_MODEL = ("the {name}'s shape model (ch. 5, learned by circling it) localised in each step's scan: "
                  "its hull centroid in the map (a scan cut by one edge of the view localised from the last "
                  "fix); ⊥ when the scan has no usable bound or no fix")
HEADING_MODEL = "the localised {name} shape model's heading (unit vector; the model frame's x axis)"
LOCATION_BUILT = ("{name} (ch. 5, by `opal build-models`) localised in each step's scan: its hull centroid in the "
                  "map (a scan cut by one edge of the view localised from the last fix); ⊥ when the scan has no "
                  "usable bound or no fix")
HEADING_BUILT = "the heading of the localised {name} (unit vector; the model frame's x axis)"
OBJECT_THETA_SOURCE = "distractor: 2·(principal-axis direction of the snapshot's points in the map), wrapped"

_VEC = pa.list_(pa.float64(), 2)
PERCEPTS_SCHEMA = pa.schema([
    pa.field("time_ns", pa.int64(), nullable=False),
    pa.field("scan_index", pa.int64(), nullable=False),
    pa.field("segment", pa.int64(), nullable=False),
    pa.field("v", pa.float64(), nullable=False),          # m/s, in effect over the step
    pa.field("omega", pa.float64(), nullable=False),      # rad/s
    pa.field("valid", pa.bool_(), nullable=False),        # the object is perceived
    pa.field("tracker_id", pa.int64(), nullable=False),   # −1 when not perceived
    pa.field("distance", pa.float64()),                   # m, eq. 6.14
    pa.field("angle", pa.float64()),                      # beam-index degrees, 90 ahead, eq. 6.13
    pa.field("robot_theta", pa.float64(), nullable=False),   # rad; the robot's pose: never ⊥
    pa.field("object_theta", pa.float64()),               # rad (distractor, see module docstring)
    pa.field("location", _VEC),                           # m, map
    pa.field("heading", _VEC),                            # unit vector (⊥ here)
    pa.field("robot_location", _VEC, nullable=False),     # m, map
    pa.field("robot_heading", _VEC, nullable=False),      # unit vector
])
"""The percepts table: one row per step."""

FILTER_COLUMNS = ("distance", "angle", "robot_theta", "object_theta",
                  "location", "heading", "robot_location", "robot_heading")


@dataclass(frozen=True)
class FilterParams:
    """How the percepts are sampled and which tracker is the object (§6.5; every number is ours)."""

    step_s: float = field(1.0, unit="s", lo=0.01, hi=600.0,
                          doc="time between steps ('approximately one observation per second', §6.5)")
    start_window_s: float = field(2.0, unit="s", lo=0.0, hi=600.0,
                                  doc="the seed tracker holds a snapshot this soon after the trial starts")
    max_radius: float = field(0.6, unit="m", lo=0.01, hi=10.0,
                              doc="snapshots larger than this are not the object (walls misread as dynamic)")
    chain_gate: float = field(0.5, unit="m", lo=0.0, hi=10.0,
                              doc="a successor tracker starts within this of the chain's last seen centre")
    scan_tolerance_s: float = field(0.5, unit="s", lo=0.0, hi=60.0,
                                    doc="a step with no scan this close after its time is dropped")
    location_from: str = field("shape_model", doc="location(τ), heading(τ): shape_model (each step's scan "
                               "localised against the object's structural shape model, §5.4, §6.5) or "
                               "snapshot_centre (the snapshot's centre; heading ⊥)")
    localise_starts: int = field(8, unit="starts", lo=1, hi=360,
                                 doc="object headings tried when a trial's object is first localised, or "
                                     "when tracking the last fix fails (ours)")
    localise_max_shift: float = field(0.2, unit="m", lo=0.01, hi=2.0,
                                      doc="a localisation whose centre is farther than this from the snapshot's "
                                          "centre is rejected (ours; the bin's centre is ≤ 0.16 m from any of its "
                                          "visible faces)")
    localise_max_exterior: float = field(0.03, unit="m", lo=0.001, hi=1.0,
                                         doc="a localisation with a larger exterior error (scan points outside "
                                             "the model) is rejected (ours)")
    localise_surface_radius: float = field(0.03, unit="m", lo=0.0, hi=0.5,
                                           doc="the model's surface for the range fit: its points averaged over "
                                               "this radius, with the neighbourhood's normal (ours; 0 = no range "
                                               "fit, BV alone, the first start with the least BV wins)")
    localise_open_edge: bool = field(True, doc="a scan in which the object runs on past one edge of the 180° "
                                     "view is localised too, from the last fix only, by the error vectors "
                                     "that need no bound there (ours; the thesis ignores such scans, §5.3)")
    localise_bv_tolerance: float = field(1e-4, unit="m²", lo=0.0, hi=1.0,
                                         doc="fixes whose BV is within this of the least are told apart by the "
                                             "range fit (ours; one 1 cm error vector)")
    command_topic: str = field("", doc="ROS logs: the velocity-command topic (geometry_msgs Twist or "
                               "TwistStamped); empty: the only one, or /cmd_vel among several")
    trial_gap_s: float = field(5.0, unit="s", lo=0.01, hi=1e6,
                               doc="ROS logs: a pause of more than this in the commands ends a trial (ours; "
                                   "a ROS log has no trial markers; at least 10 ms, or every command would be "
                                   "a trial of its own)")

    def __post_init__(self) -> None:
        validate(self)
        if self.location_from not in LOCATION_CHOICES:
            raise ParameterError(f"unknown location_from {self.location_from!r}; valid: {', '.join(LOCATION_CHOICES)}")


LOCATION_CHOICES = ("shape_model", "snapshot_centre")


@dataclass(frozen=True)
class ObjectShape:
    """The object's structural shape model (``model``, a :class:`stages.align.ShapeModel`) and the
    model-frame pose ``ref`` (3,) reported as location(τ)/heading(τ) (its hull centroid, heading 0)."""

    name: str
    model: Any
    ref: np.ndarray
    built: bool = False    # read from a models artifact (`opal build-models`), not the catalogue's

    def sources(self) -> tuple[str, str]:
        """What location(τ) and heading(τ) are computed from (the percepts' metadata)."""
        if self.built:
            return LOCATION_BUILT.format(name=self.name), HEADING_BUILT.format(name=self.name)
        return LOCATION_MODEL.format(name=self.name), HEADING_MODEL.format(name=self.name)


def built_shape(folder: str | Path, model_id: int | None = None) -> ObjectShape:
    """The object's structural shape model from a folder that `opal build-models` wrote
    (``models.parquet`` beside its ``scans.parquet``): model ``model_id``, or the one with most scans
    used (the robot circled the object before babbling, chapter 5, as :func:`object_shape` simulates
    for a catalogue object). InputError naming the folder when it has no such model."""
    from .recognize import hull
    from .structural import MODELS_FILE, load_models

    d = Path(folder)
    if not (d / MODELS_FILE).exists():
        raise InputError(f"{d}: no {MODELS_FILE} (make one with `opal build-models` from a log of the object)")
    table, models = load_models(d)
    ids = table["model_id"].to_pylist()
    used = table["n_scans_used"].to_pylist()
    if not ids:
        raise InputError(f"{d / MODELS_FILE}: no models")
    if model_id is None:
        k = max(range(len(ids)), key=lambda i: (used[i], -ids[i]))
    elif model_id in ids:
        k = ids.index(model_id)
    else:
        raise InputError(f"{d / MODELS_FILE}: no model {model_id}; models there: {', '.join(map(str, ids))}")
    if used[k] == 0:
        raise InputError(f"{d / MODELS_FILE}: model {ids[k]} has no usable scan")
    c = hull(models[k]).centroid
    return ObjectShape(f"shape model {ids[k]} of {d / MODELS_FILE}", models[k], np.array([c[0], c[1], 0.0]),
                       built=True)


def object_shape(name: str) -> ObjectShape:
    """The shape model of catalogue object ``name`` the robot learned before babbling by circling it
    (chapter 5): :func:`stages.execute.object_model`, the model the tasks executive localises against."""
    from .execute import ExecParams, object_model

    model, ref = object_model(name, ExecParams())
    return ObjectShape(name, model, np.asarray(ref, dtype=np.float64))


@dataclass
class Trials:
    """The experimenter's trials: ``number`` (k,), ``start_ns`` and ``end_ns`` (k,) log times.
    ``placed_at_start``: the object was set down in view as each trial began (a simulated log's
    ``place`` events), so the seed tracker shows up within ``start_window_s``; False (a ROS log,
    whose trials are cut at pauses in the commands) lets the seed show up anywhere in the trial."""

    number: np.ndarray
    start_ns: np.ndarray
    end_ns: np.ndarray
    placed_at_start: bool = True


@dataclass
class Commands:
    """Motor commands in effect: ``time_ns`` (n,) sorted, ``v`` (n,) m/s, ``omega`` (n,) rad/s."""

    time_ns: np.ndarray
    v: np.ndarray
    omega: np.ndarray

    def at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The last command at or before each time (NaN before the first)."""
        i = np.searchsorted(self.time_ns, t_ns, side="right") - 1
        ok = i >= 0
        v = np.where(ok, self.v[np.clip(i, 0, None)], np.nan) if self.v.size else np.full(len(t_ns), np.nan)
        w = np.where(ok, self.omega[np.clip(i, 0, None)], np.nan) if self.v.size else np.full(len(t_ns), np.nan)
        return v, w


# --------------------------------------------------------------------------------------------------
# Pure core
# --------------------------------------------------------------------------------------------------

def base_pose(laser_pose: np.ndarray, mount: Sequence[float] | None) -> np.ndarray:
    """Base poses (K, 3) from laser poses (K, 3) and the base→laser mount ``(x, y, θ)`` (None: the
    laser pose itself)."""
    p = np.asarray(laser_pose, dtype=np.float64).reshape(-1, 3)
    if mount is None:
        return p.copy()
    mx, my, mt = (float(m) for m in mount)
    th = (p[:, 2] - mt + np.pi) % (2 * np.pi) - np.pi
    c, s = np.cos(th), np.sin(th)
    return np.column_stack([p[:, 0] - (c * mx - s * my), p[:, 1] - (s * mx + c * my), th])


def support_distance(ranges: np.ndarray, beams: np.ndarray) -> float:
    """distance(τ) = min{z(i) | i ∈ Supp(τ)} (eq. 6.14), m; ⊥ (NaN) for an empty or rangeless support."""
    r = np.asarray(ranges, dtype=np.float64)[np.asarray(beams, dtype=np.intp)]
    r = r[np.isfinite(r)]
    return float(r.min()) if r.size else math.nan


def support_angle(beams: np.ndarray, angle_min: float, angle_increment: float) -> float:
    """angle(τ) = mean{i | i ∈ Supp(τ)} (eq. 6.13) in the thesis's degrees (90 ahead):
    ``90 + deg(angle_min + mean(i)·angle_increment)``; ⊥ for an empty support."""
    b = np.asarray(beams, dtype=np.float64)
    if b.size == 0:
        return math.nan
    return 90.0 + math.degrees(angle_min + float(b.mean()) * angle_increment)


def axis_theta(xs: np.ndarray, ys: np.ndarray) -> float:
    """The object-theta distractor: 2φ wrapped into [−π, π), φ the direction of the principal axis of
    the points; ⊥ for fewer than two points."""
    x, y = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    if x.size < 2:
        return math.nan
    x, y = x - x.mean(), y - y.mean()
    sxx, syy, sxy = float(x @ x), float(y @ y), float(x @ y)
    two_phi = math.atan2(2 * sxy, sxx - syy)
    return (two_phi + math.pi) % (2 * math.pi) - math.pi


def object_chain(snap_scan: np.ndarray, snap_tracker: np.ndarray, snap_time_ns: np.ndarray,
                 snap_xy: np.ndarray, snap_radius: np.ndarray, start_ns: int, end_ns: int,
                 params: FilterParams, placed_at_start: bool = True) -> dict[int, int]:
    """The trackers following the object in one trial: ``{scan_index: row of the snapshot}``.

    Arrays describe the snapshots (one row each): scan index, tracker id (−1 untracked), log time
    (ns), centre (n, 2) m, radius m. The rule is the module docstring's (no ground truth); without
    ``placed_at_start`` the seed is the tracker with most snapshots in the whole trial.
    """
    inw = (snap_time_ns >= start_ns) & (snap_time_ns < end_ns) & (snap_tracker >= 0) & \
        (snap_radius <= params.max_radius)
    rows = np.flatnonzero(inw)
    if rows.size == 0:
        return {}
    order = rows[np.lexsort((snap_scan[rows], snap_tracker[rows]))]
    trk = snap_tracker[order]
    cut = np.flatnonzero(np.diff(trk)) + 1
    groups = np.split(order, cut)       # per tracker: its rows in scan order
    first_t = np.array([snap_time_ns[g[0]] for g in groups])
    first_scan = np.array([snap_scan[g[0]] for g in groups])
    size = np.array([g.size for g in groups])
    seeds = np.flatnonzero(first_t <= start_ns + int(params.start_window_s * 1e9)) if placed_at_start \
        else np.arange(len(groups))
    if seeds.size == 0:
        return {}
    cur = int(seeds[np.argmax(size[seeds])])
    out: dict[int, int] = {}
    used = {cur}
    if not placed_at_start:   # the object was in view before the seed too: follow the chain back
        last_scan_of = np.array([snap_scan[g[-1]] for g in groups])
        k = cur
        while True:
            first_xy = snap_xy[groups[k][0]]
            cand = [j for j in range(len(groups)) if j not in used and last_scan_of[j] < first_scan[k] and
                    float(np.hypot(*(snap_xy[groups[j][-1]] - first_xy))) <= params.chain_gate]
            if not cand:
                break
            k = max(cand, key=lambda j: (last_scan_of[j], size[j]))
            used.add(k)
            for r in groups[k]:
                out.setdefault(int(snap_scan[r]), int(r))
    while True:
        g = groups[cur]
        for r in g:
            out.setdefault(int(snap_scan[r]), int(r))
        last_scan, last_xy = int(snap_scan[g[-1]]), snap_xy[g[-1]]
        cand = [k for k in range(len(groups)) if k not in used and first_scan[k] > last_scan and
                float(np.hypot(*(snap_xy[groups[k][0]] - last_xy))) <= params.chain_gate]
        if not cand:
            return out
        cur = min(cand, key=lambda k: (first_scan[k], -size[k]))
        used.add(cur)


def step_times(trials: Trials, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Step times (ns) and their trial numbers: every ``step_s`` from each trial's start."""
    ts, seg = [], []
    step_ns = int(round(step_s * 1e9))
    for k, a, b in zip(trials.number, trials.start_ns, trials.end_ns):
        t = np.arange(int(a), int(b), step_ns, dtype=np.int64)
        ts.append(t)
        seg.append(np.full(t.size, int(k), dtype=np.int64))
    if not ts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(ts), np.concatenate(seg)


def _localiser(shape: ObjectShape, p: FilterParams) -> Any:
    """The trial-long localiser of the object's scans (:class:`stages.recognize.LastFixLocaliser`):
    from the last fix, moved by the change of the snapshot's centre since, else from
    ``localise_starts`` headings about the snapshot's centre; each start's BV fix refined by the range
    fit (see the module docstring); a fix accepted if its exterior error and its distance from the
    snapshot's centre are small (:class:`FilterParams`)."""
    from .recognize import LastFixLocaliser, SurfaceFit

    surf = SurfaceFit(shape.model, p.localise_surface_radius) if p.localise_surface_radius > 0 else None
    return LastFixLocaliser(shape.model, shape.ref, starts=p.localise_starts, max_exterior=p.localise_max_exterior,
                            max_shift=p.localise_max_shift, open_edge=p.localise_open_edge, surface=surf,
                            bv_tolerance=p.localise_bv_tolerance)


_Request = tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""A step's scan to localise: (step, ranges, the object's beams, beam angles, laser pose, snapshot centre)."""

_WORKER_LOCALISER: Any = None


def _start_worker(shape: ObjectShape, p: FilterParams) -> None:
    global _WORKER_LOCALISER
    _WORKER_LOCALISER = _localiser(shape, p)


def _localise_group(trials: list[list[_Request]], localiser: Any = None) -> list[list[tuple[int, np.ndarray | None]]]:
    """Some trials' scans, each trial localised in order from a fresh start, the trials side by side
    (:meth:`stages.recognize.LastFixLocaliser.locate_sequences`; the worker's localiser if none given).
    Each scan's outcome: the object's pose (x, y, θ) in the map, or None (no usable bounds, or no fix)."""
    from .recognize import scan_of_reading

    lf = localiser if localiser is not None else _WORKER_LOCALISER
    seqs = [[(scan_of_reading(rng, beams, angles), laser, centre) for _, rng, beams, angles, laser, centre in t]
            for t in trials]
    got = lf.locate_sequences(seqs)
    return [[(req[0], None if g is None else g[1]) for req, g in zip(t, gt)] for t, gt in zip(trials, got)]


def _localise_trials(shape: ObjectShape, p: FilterParams, trials: list[list[_Request]], workers: int
                     ) -> list[tuple[int, np.ndarray | None]]:
    """Every trial's scans localised (:func:`_localise_group`), the trials shared among ``workers``
    processes if > 1 (by their numbers of scans, greedily)."""
    if not trials:
        return []
    if workers > 1 and len(trials) > 1:
        from .workers import spawn_pool

        n = min(workers, len(trials))
        groups: list[list[int]] = [[] for _ in range(n)]
        load = [0] * n
        for k in sorted(range(len(trials)), key=lambda k: -len(trials[k])):
            g = load.index(min(load))
            groups[g].append(k)
            load[g] += len(trials[k])
        with spawn_pool(n, _start_worker, (shape, p)) as ex:
            parts = list(ex.map(_localise_group, [[trials[k] for k in g] for g in groups]))
        done: list[list[tuple[int, np.ndarray | None]]] = [[] for _ in trials]
        for g, part in zip(groups, parts):
            for k, res in zip(g, part):
                done[k] = res
    else:
        done = _localise_group(trials, _localiser(shape, p))
    return [x for trial in done for x in trial]


def compute_percepts(scans: pa.Table, snaps: pa.Table, tracks: pa.Table, commands: Commands, trials: Trials,
                     mount: Sequence[float] | None, params: FilterParams | None = None,
                     shape: ObjectShape | None = None, workers: int = 1) -> pa.Table:
    """The percepts table (:data:`PERCEPTS_SCHEMA`), one row per step.

    ``scans``: time_ns, pose_x/y/theta (the laser's), angle_min, angle_increment, ranges.
    ``snaps``: snapshot_id, scan_index, time_ns, center_x, center_y, radius, beams, xs, ys.
    ``tracks``: tracker_id, snapshot_id. ``mount``: base→laser (x, y, θ), or None. ``shape``: the
    object's shape model, for location(τ)/heading(τ) by localisation (``location_from =
    "shape_model"``; without it, or with ``snapshot_centre``, location is the snapshot's centre and
    heading ⊥). ``workers`` > 1: the trials' scans are localised in that many processes (a trial's
    localisation starts afresh, so the table is the same).
    """
    p = params or FilterParams()
    t_scan = scans["time_ns"].to_numpy()
    n_scans = t_scan.size
    pose = base_pose(np.column_stack([scans[c].to_numpy() for c in ("pose_x", "pose_y", "pose_theta")]), mount)
    amin, ainc = scans["angle_min"].to_numpy(), scans["angle_increment"].to_numpy()
    # snapshots and their trackers
    sid = snaps["snapshot_id"].to_numpy()
    tr_of = np.full(sid.size, -1, dtype=np.int64)
    if tracks.num_rows and sid.size:
        order = np.argsort(sid)
        tsid = tracks["snapshot_id"].to_numpy()
        pos = np.clip(np.searchsorted(sid[order], tsid), 0, sid.size - 1)
        hit = sid[order][pos] == tsid
        tr_of[order[pos[hit]]] = tracks["tracker_id"].to_numpy()[hit]
    s_scan = snaps["scan_index"].to_numpy()
    s_time = snaps["time_ns"].to_numpy()
    s_xy = np.column_stack([snaps["center_x"].to_numpy(), snaps["center_y"].to_numpy()]) if sid.size \
        else np.zeros((0, 2))
    s_rad = snaps["radius"].to_numpy()
    # steps
    t_step, seg = step_times(trials, p.step_s)
    si = np.searchsorted(t_scan, t_step, side="left")
    ok = si < n_scans
    ok[ok] &= (t_scan[si[ok]] - t_step[ok]) <= int(p.scan_tolerance_s * 1e9)
    t_step, seg, si = t_step[ok], seg[ok], si[ok]
    v, w = commands.at(t_step + int(round(p.step_s * 0.5e9)))
    keep = np.isfinite(v) & np.isfinite(w)
    t_step, seg, si, v, w = t_step[keep], seg[keep], si[keep], v[keep], w[keep]
    T = t_step.size
    # the object per trial
    chain: dict[int, int] = {}
    for a, b in zip(trials.start_ns, trials.end_ns):
        chain.update(object_chain(s_scan, tr_of, s_time, s_xy, s_rad, int(a), int(b), p, trials.placed_at_start))
    nan2 = np.full((T, 2), np.nan)
    dist, ang, oth = np.full(T, np.nan), np.full(T, np.nan), np.full(T, np.nan)
    loc, valid, trk = nan2.copy(), np.zeros(T, bool), np.full(T, -1, np.int64)
    beams_col, xs_col, ys_col = snaps["beams"], snaps["xs"], snaps["ys"]
    ranges_col = scans["ranges"]
    head = nan2.copy()
    loc_by_model = shape is not None and p.location_from == "shape_model"
    laser_pose = np.column_stack([scans[c].to_numpy() for c in ("pose_x", "pose_y", "pose_theta")])
    scans_of: dict[int, list[_Request]] = {}   # trial → its steps' scans to localise, in order
    for j in range(T):
        r = chain.get(int(si[j]))
        if r is None:
            continue
        beams = np.asarray(beams_col[r].values.to_numpy(zero_copy_only=False))
        rng = np.asarray(ranges_col[int(si[j])].values.to_numpy(zero_copy_only=False))
        d = support_distance(rng, beams)
        if not math.isfinite(d):
            continue
        valid[j], trk[j] = True, tr_of[r]
        dist[j] = d
        ang[j] = support_angle(beams, float(amin[si[j]]), float(ainc[si[j]]))
        if not loc_by_model:
            loc[j] = s_xy[r]
        else:
            k = int(si[j])
            angles = float(amin[k]) + float(ainc[k]) * np.arange(rng.size, dtype=np.float64)
            scans_of.setdefault(int(seg[j]), []).append((j, rng, beams, angles, laser_pose[k], s_xy[r]))
        oth[j] = axis_theta(xs_col[r].values.to_numpy(zero_copy_only=False),
                            ys_col[r].values.to_numpy(zero_copy_only=False))
    if loc_by_model:
        for j, pose_j in _localise_trials(shape, p, list(scans_of.values()), workers):
            if pose_j is not None:
                loc[j] = pose_j[:2]
                head[j] = (math.cos(pose_j[2]), math.sin(pose_j[2]))
    bp = pose[si] if T else np.zeros((0, 3))
    cols = {
        "time_ns": t_step, "scan_index": si.astype(np.int64), "segment": seg, "v": v, "omega": w,
        "valid": valid, "tracker_id": trk, "distance": dist, "angle": ang, "robot_theta": bp[:, 2],
        "object_theta": oth, "location": loc, "heading": head,
        "robot_location": bp[:, :2], "robot_heading": np.column_stack([np.cos(bp[:, 2]), np.sin(bp[:, 2])]),
    }
    arrays = []
    for f in PERCEPTS_SCHEMA:
        a = cols[f.name]
        if f.type == _VEC:
            flat = pa.array(np.ascontiguousarray(a, dtype=np.float64).reshape(-1), type=pa.float64())
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, 2).cast(_VEC))
        else:
            arrays.append(pa.array(a, type=f.type, from_pandas=True))
    return pa.Table.from_arrays(arrays, schema=PERCEPTS_SCHEMA)


def percept_sequence(table: pa.Table) -> Any:
    """A :class:`~stages.learn_actions.PerceptSequence` of the percepts table's filters (the
    bookkeeping columns time_ns, scan_index, tracker_id are left out)."""
    from .learn_actions import PerceptSequence

    cols = {n: table[n] for n in ("segment", "v", "omega", "valid", *FILTER_COLUMNS)}
    return PerceptSequence.from_columns(cols)


def concat_percepts(tables: Sequence[pa.Table]) -> pa.Table:
    """Percepts of several logs in one table, segments renumbered so no two logs share one."""
    out, offset = [], 0
    for t in tables:
        seg = t["segment"].to_numpy()
        t = t.set_column(t.schema.get_field_index("segment"), "segment",
                         pa.array(seg - (seg.min() if seg.size else 0) + offset, type=pa.int64()))
        offset += int(seg.max() - seg.min() + 1) if seg.size else 0
        out.append(t)
    return pa.concat_tables(out) if out else PERCEPTS_SCHEMA.empty_table()


# --------------------------------------------------------------------------------------------------
# Reading the log: trials, commands, mount
# --------------------------------------------------------------------------------------------------

SIM_COMMANDS = "/cmd (the command in effect, recorded by `opal simulate`); trials from /events"
ROS_COMMANDS = ("{topic} ({msgtype}: linear.x as v, angular.z as omega; {clock}); one trial per run of commands "
                "without a pause of more than {gap:g} s")


def read_log_inputs(log: str | Path, params: FilterParams | None = None
                    ) -> tuple[Trials, Commands, tuple[float, float, float] | None, str]:
    """The trials, the commands in effect, the base→laser mount and where the commands came from
    (for the artifact's metadata), of a simulated babbling log (``/events``, ``/cmd``, ``/tf``) or a
    ROS 1 / ROS 2 log (:func:`ros_log_inputs`)."""
    from .readers import detect_format

    if detect_format(log) in ("ros1", "ros2"):
        return ros_log_inputs(log, params or FilterParams())
    return (*sim_log_inputs(log), SIM_COMMANDS)


def ros_log_inputs(log: str | Path, params: FilterParams
                   ) -> tuple[Trials, Commands, tuple[float, float, float] | None, str]:
    """:func:`read_log_inputs` of a ROS log: its velocity commands
    (:func:`stages.readers.commands.read_ros_commands`), cut into trials wherever they pause for more
    than ``trial_gap_s``, each trial running from its first command to one command period after its
    last; the object may come into view anywhere in a trial (``placed_at_start`` False)."""
    from .readers.commands import read_ros_commands

    rc = read_ros_commands(log, params.command_topic)
    t = rc.time_ns
    dt, gap = np.diff(t), int(params.trial_gap_s * 1e9)
    cut = np.flatnonzero(dt > gap) + 1
    first, last = np.r_[0, cut], np.r_[cut, t.size] - 1
    inside = dt[dt <= gap]
    if dt.size and np.median(dt) > gap:
        # most commands a trial of their own: the learner then said only that no filter is ever
        # defined at two successive steps of one trial
        raise InputError(f"{log}: --trial-gap {params.trial_gap_s:g} s is shorter than most pauses between the "
                         f"commands on {rc.topic} (they come every {np.median(dt) / 1e9:.3g} s), so most commands "
                         "would be trials of their own: give a --trial-gap above that")
    period = int(np.median(inside)) if inside.size else int(params.step_s * 1e9)
    trials = Trials(np.arange(1, first.size + 1, dtype=np.int64), t[first].astype(np.int64),
                    (t[last] + max(period, 1)).astype(np.int64), placed_at_start=False)
    clock = ("stamped" if rc.msgtype.endswith("TwistStamped") else
             f"log time − {rc.clock_offset_ns / 1e9:.6g} s, the scans' median log-time lead over their stamps")
    src = ROS_COMMANDS.format(topic=rc.topic, msgtype=rc.msgtype, clock=clock, gap=params.trial_gap_s)
    return trials, Commands(t, rc.v, rc.omega), rc.mount, src


def sim_log_inputs(log: str | Path) -> tuple[Trials, Commands, tuple[float, float, float] | None]:
    """The trials (``/events``), the commands in effect (``/cmd``) and the base→laser mount (``/tf``)
    of a simulated babbling log."""
    from . import mcap_io

    reader = mcap_io.McapReader(log)
    events: list[tuple[int, dict[str, Any]]] = []
    ct, cv, cw = [], [], []
    mount: tuple[float, float, float] | None = None
    for ch, t_ns, data in reader.messages({"/events", "/cmd", "/tf"}):
        if ch.topic == "/tf":
            if mount is None:
                try:
                    for _, parent, child, x, y, yaw in mcap_io.frame_transforms(bytes(data)):
                        if parent == "base_link" and child == "laser":
                            mount = (x, y, yaw)
                except ValueError:
                    pass
            continue
        try:
            msg = json.loads(bytes(data))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"{log}: malformed {ch.topic} message at {t_ns} ns ({err})") from err
        if ch.topic == "/events":
            events.append((t_ns, msg))
        else:
            ct.append(t_ns)
            cv.append(float(msg.get("active_v", msg.get("v", math.nan))))
            cw.append(float(msg.get("active_w", msg.get("w", math.nan))))
    if not ct:
        raise InputError(f"{log}: no /cmd messages: not a babbling log (the motor commands are needed)")
    order = np.argsort(np.asarray(ct, dtype=np.int64), kind="stable")
    commands = Commands(np.asarray(ct, dtype=np.int64)[order], np.asarray(cv)[order], np.asarray(cw)[order])
    starts = [(t, int(m["trial"])) for t, m in events if m.get("event") == "place" and "trial" in m]
    if not starts:
        raise InputError(f"{log}: no trials: /events has no 'place' event with a trial number "
                         "(is this a babbling log?)")
    ends = sorted(t for t, m in events if m.get("event") in ("remove", "teleport_robot"))
    last = int(commands.time_ns[-1])
    st, en, num = [], [], []
    for t, k in starts:
        nxt = [e for e in ends if e > t]
        st.append(t)
        en.append(min(nxt[0], last + 1) if nxt else last + 1)
        num.append(k)
    return Trials(np.asarray(num, np.int64), np.asarray(st, np.int64), np.asarray(en, np.int64)), commands, mount


# --------------------------------------------------------------------------------------------------
# Shell
# --------------------------------------------------------------------------------------------------

def percepts_of_folder(folder: Path, log: Path, params: FilterParams | None = None) -> pa.Table:
    """Compute (not write) the percepts of a prepared folder."""
    return _percepts(folder, log, params or FilterParams())[0]


def _check_robot_pose(scans: Path, log: Path, poses: np.ndarray) -> None:
    """Raise :class:`InputError` for a ROS log whose laser pose never changes (``poses`` (N, 3), the
    scans'): read with the laser fixed (no tf to it, nor to the robot), or through a tf tree that
    holds only the robot's own frames (``/tf_static`` base_link → laser and no ``/tf``). A babbling
    robot moves, and with its pose constant the robot-location and location filters are wrong and the
    actions learned from them too (learn-actions exited 0)."""
    from .readers import detect_format

    if detect_format(log) not in ("ros1", "ros2") or len(poses) < 2:
        return
    if float(np.ptp(poses, axis=0).max()) > STILL_POSE:
        return
    pose = str((read_metadata(scans).get("params") or {}).get("pose", ""))
    how = (f"with the laser fixed at {pose}" if pose.startswith("static:") else
           f"with the pose {pose or '?'}, which never changes")
    raise InputError(f"{log}: no robot pose: its scans were read {how}; a babbling robot moves, so learning "
                     "actions needs its pose: record /tf (map or odom → base_link → laser)")


#: m or rad: a laser pose that spans no more than this over a log has not moved (:func:`_check_robot_pose`)
STILL_POSE = 1e-6


def _percepts(folder: Path, log: Path, p: FilterParams, workers: int = 1, shape: ObjectShape | None = None
              ) -> tuple[pa.Table, tuple[float, float, float] | None, ObjectShape | None, str]:
    """The percepts of a prepared folder, the log's base→laser mount, the object's shape model
    localised against (``shape``, else the catalogue's for the object a simulated log names; None: the
    snapshot's centre stands in) and the commands' source, each log input read once."""
    from .individuate import read_snapshots
    from .ingest import read_scans
    from .perceive_shapes import check_folder_made_together
    from .track import read_tracks

    check_folder_made_together(folder, folder / artifact_file("scans"))
    scans = read_scans(folder / artifact_file("scans"), columns=["time_ns", "pose_x", "pose_y", "pose_theta",
                                                                 "angle_min", "angle_increment", "ranges"])
    _check_robot_pose(folder / artifact_file("scans"), log,
                      np.column_stack([scans[c].to_numpy() for c in ("pose_x", "pose_y", "pose_theta")]))
    snaps = read_snapshots(folder / artifact_file("snapshots"),
                           columns=["snapshot_id", "scan_index", "time_ns", "center_x", "center_y", "radius", "beams",
                                    "xs", "ys"])
    trials, commands, mount, source = read_log_inputs(log, p)
    if shape is not None and p.location_from != "shape_model":
        raise ParameterError(f"an object model is given but location_from is {p.location_from!r}")
    if shape is None and p.location_from == "shape_model":
        name = babbling_object(log)
        shape = object_shape(name) if name else None
    return (compute_percepts(scans, snaps, read_tracks(folder), commands, trials, mount, p, shape, workers),
            mount, shape, source)


def babbling_params(log: str | Path) -> dict[str, Any]:
    """The ``babbling`` table of a simulated log's scenario (its ``opal`` metadata), ``{}`` if none."""
    from .mcap_io import opal_metadata

    return dict(json.loads(opal_metadata(log).get("params", "{}")).get("babbling", {}))


def babbling_object(log: str | Path) -> str | None:
    """The catalogue name of the object babbled with (the log's ``opal`` metadata, ``babbling.object``),
    or None: which object the experimenter set down, so that its shape model can be localised against.
    A ROS log names none (its object is not in our catalogue): the snapshot's centre stands in."""
    from .readers import detect_format

    try:
        if detect_format(log) != "sim_mcap":
            return None
        name = babbling_params(log).get("object")
    except (InputError, ValueError, AttributeError):  # no metadata: the snapshot's centre stands in (recorded)
        return None
    return str(name) if name else None


def location_sources(shape: ObjectShape | None) -> tuple[str, str]:
    """What location(τ) and heading(τ) are computed from (the artifact's metadata), given the object's
    shape model localised against (None: none, the snapshot's centre)."""
    return shape.sources() if shape is not None else (LOCATION_SOURCE, HEADING_SOURCE)


def _babbling_summary(p: Path) -> tuple[set[str] | None, int | None]:
    """From an MCAP's summary and metadata, without a pass over its messages: the channels' topics
    (None when the file has no summary) and the babbling trials its ``opal`` metadata's scenario
    names (None when it has no ``opal`` metadata; 0 when the scenario has no babbling or says
    nothing readable). Raises what the ``mcap`` library raises on a file it cannot read."""
    from mcap.reader import make_reader

    with p.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()} if summary is not None else None
        for rec in reader.iter_metadata():
            if rec.name == "opal":
                try:
                    return topics, int(json.loads(rec.metadata.get("params", "{}")).get("babbling", {})
                                       .get("trials", 0))
                except (ValueError, TypeError, AttributeError):
                    return topics, 0
    return topics, None


def has_trials(log: str | Path, warn_unreadable: bool = False) -> bool:
    """Whether ``log`` is a simulated babbling log (an MCAP whose ``opal`` metadata names a scenario
    with babbling trials, and which has ``/cmd`` and ``/events``): read from the summary, cheaply.
    ``warn_unreadable``: warn when a simulated log's summary cannot be read (it is cut off), since
    whether it is a babbling log then cannot be told, and no actions are learned from it."""
    p = Path(log)
    if not p.is_file():
        return False
    from .readers import MCAP_MAGIC

    try:
        with p.open("rb") as fh:
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return False
        topics, trials = _babbling_summary(p)
    except Exception:  # noqa: BLE001 - a log we cannot read this way is no babbling log; ingest says why
        if warn_unreadable and _is_simulated(p) and _first_time(p):
            warnings.warn(f"{p}: its MCAP summary is unreadable (is it cut off?), so whether it is a babbling "
                          "log cannot be told: no percepts or actions are learned from it (that needs the "
                          "whole log)", stacklevel=2)
        return False
    return {"/cmd", "/events"} <= (topics or set()) and (trials or 0) > 0


_WARNED_UNREADABLE: set[tuple[str, str, int]] = set()


def forget_warnings() -> None:
    """Start a new run: the warnings :func:`_first_time` held back are said again."""
    _WARNED_UNREADABLE.clear()


def _first_time(p: Path, what: str = "unreadable") -> bool:
    """Whether the warning ``what`` for ``p`` (as it is now: its size) has not been given in this run
    (:func:`forget_warnings` starts one): the plan and the run both ask, and the warning was printed
    twice."""
    key = (what, str(p.resolve()), p.stat().st_size if p.is_file() else 0)
    if key in _WARNED_UNREADABLE:
        return False
    _WARNED_UNREADABLE.add(key)
    return True


def _is_simulated(p: Path) -> bool:
    """Whether ``p`` reads as a log of `opal simulate` (not a ROS 2 MCAP), even cut off."""
    from .readers import detect_format

    try:
        return detect_format(p) == "sim_mcap"
    except (InputError, OSError):
        return False


def check_ros_babbling_log(log: Path, command_topic: str = "") -> None:
    """Raise :class:`InputError` naming ``log`` unless the ROS log has a velocity-command topic
    (:func:`stages.readers.commands.pick_command_topic`) with messages, from its summary or index; a
    log cut off before either is taken, and its messages tell later."""
    from .readers import rosbag2_metadata_counts
    from .readers.commands import log_topics, pick_command_topic
    from .readers.db3 import db3_has_messages, is_db3
    from .readers.info import log_info

    topics = log_topics(log)[1]
    if topics is not None:
        topic = pick_command_topic(log, topics, command_topic)
        # whether it has messages, from a ROS 1 bag's index, an MCAP file's summary, a rosbag2 folder's
        # metadata.yaml or a query on a .db3 that stops at the first (cheap; the plan asks on every run):
        # an empty topic was found only after ingest, individuate and track had run. A folder without a
        # metadata.yaml is left to the reader (a compressed file would have to be decompressed)
        p = Path(log)
        if p.is_dir():
            count = (rosbag2_metadata_counts(p) or {}).get(topic)
        elif is_db3(p):
            count = int(db3_has_messages(p, topic))
        else:
            count = log_info(p)["topics"].get(topic, {}).get("messages")
        if count == 0:
            raise InputError(f"{log}: no messages on the command topic {topic}: not a babbling log (learning "
                             "actions needs the motor commands)")


def check_babbling_log(log: str | Path, command_topic: str = "") -> None:
    """Raise :class:`InputError` naming ``log`` unless it can be a babbling log: an MCAP recorded by
    `opal simulate` with its motor commands (``/cmd``) and trials (``/events``), or a ROS 1 / ROS 2 log
    with a velocity-command topic (``command_topic``, or the one there). Cheap (the format from the
    file's head, the channels and the scenario from the MCAP summary, :func:`_babbling_summary`, a bag's
    index); what the messages hold is checked when they are read (:func:`read_log_inputs`)."""
    from .mcap_io import opal_metadata
    from .readers import FORMAT_NAMES, detect_format

    need = ("learning actions needs the motor commands (/cmd) and the trials (/events) that `opal simulate` "
            "records")
    p = Path(log)
    fmt = detect_format(p)
    if fmt in ("ros1", "ros2"):
        check_ros_babbling_log(p, command_topic)
        return
    if fmt != "sim_mcap":
        raise InputError(f"{p}: a {FORMAT_NAMES.get(fmt, fmt)}, not a babbling log: learning actions needs motor "
                         "commands, which a CARMEN log does not record (a ROS log's velocity commands, or "
                         "/cmd of `opal simulate`, are read)")
    try:
        topics, trials = _babbling_summary(p)
    except Exception as err:  # noqa: BLE001 - the mcap library raises several kinds on a bad file
        raise InputError(f"{p}: unreadable MCAP summary ({err}): is the log cut off? Learning actions needs the "
                         "whole log, its trials and commands (`opal ingest` recovers the scans of a cut-off log)"
                         ) from err
    missing = [t for t in ("/cmd", "/events") if topics is not None and t not in topics]
    if missing == ["/events"] and trials:
        # a babbling scenario's log that ends before its first trial sets the object down
        raise InputError(f"{p}: no trial starts in this babbling log (no /events message: it ends before the "
                         "first trial sets the object down): simulate it for longer")
    if missing:
        raise InputError(f"{p}: no {' and no '.join(missing)} channel: not a babbling log ({need})")
    if trials is not None and trials <= 0:
        scenario = opal_metadata(p).get("scenario", "unnamed")
        raise InputError(f"{p}: its scenario ({scenario}) has no babbling trials: not a babbling log ({need})")


def write_percepts(folder: str | Path, log: str | Path, dest: str | Path, params: FilterParams | None = None,
                   workers: int = 1, shape: ObjectShape | None = None) -> Path:
    """Compute the percepts of a prepared folder and write them to ``dest`` (atomically); ``workers``:
    processes localising its trials (:func:`compute_percepts`); ``shape``: the object's shape model
    (default: the catalogue's, for the object a simulated log names)."""
    p = params or FilterParams()
    folder, log = Path(folder), Path(log)
    table, mount, shape, commands = _percepts(folder, log, p, workers, shape)
    loc_src, head_src = location_sources(shape)
    write_table(table, dest, PERCEPTS_SCHEMA, "percepts", params=to_dict(p),
                source={"log": str(log), **made_from("tracks", folder / artifact_file("tracks"))},
                extra={"robot_pose": ROBOT_POSE_BASE if mount is not None else ROBOT_POSE_LASER,
                       "mount": list(mount) if mount is not None else None,
                       "location_source": loc_src, "heading_source": head_src,
                       "localised": int(np.sum(np.isfinite(table["heading"].combine_chunks().flatten()
                                                           .to_numpy(zero_copy_only=False))) // 2),
                       "object_theta_source": OBJECT_THETA_SOURCE, "commands_source": commands,
                       "steps": table.num_rows, "perceived": int(np.sum(table["valid"].to_numpy()))},
                force=True)
    return Path(dest)


def extract_percepts(dir_or_log: str | Path, out: str | Path | None = None, params: FilterParams | None = None,
                     *, work: str | Path | None = None, force: bool = False, workers: int = 1,
                     shape: ObjectShape | None = None) -> Path:
    """Run what a babbling log needs (ingest → individuate → track) and write its percepts table.

    ``dir_or_log``: a log (artifacts go to ``work``) or a folder of artifacts beside its log. ``out``
    defaults to ``FOLDER/percepts.parquet``; ``workers``: processes localising its trials; ``shape``
    as :func:`write_percepts`. Returns the path written.
    """
    from .pipeline import prepare_discovery

    folder, log = prepare_discovery(dir_or_log, work, force=force)
    dest = Path(out) if out is not None else folder / PERCEPTS_FILE
    return write_percepts(folder, log, dest, params, workers, shape)


def read_percepts(path: str | Path) -> pa.Table:
    """Read a percepts table, checking its schema."""
    return read_table(path, PERCEPTS_SCHEMA, "percepts")


def percepts_metadata(path: str | Path) -> dict[str, Any]:
    return read_metadata(path)


# --------------------------------------------------------------------------------------------------
# Learning from logs (the shell behind `opal learn-actions`)
# --------------------------------------------------------------------------------------------------

OBJECT_ACTIONS = (("angle", "inc"), ("angle", "dec"), ("distance", "inc"), ("distance", "dec"),
                  ("location", "dir"), ("heading", "dir"))
"""The object's filter/behaviour pairs the learner is asked for (Fig. 6.1's object filters)."""


def explain_unlearned(seq: Any, learned: Sequence[Any], params: Any,
                      wanted: Sequence[tuple[str, str]] = OBJECT_ACTIONS) -> list[str]:
    """One line per wanted action that was not learned, saying why (⊥ throughout, no change, one
    motor command only, too few examples of the effect, utility too low)."""
    from .learn_actions import examples, learn_action, parzen_threshold, threshold_samples

    have = {(a.filter, "dir" if a.behaviour.startswith("dir") else a.behaviour) for a in learned}
    out: list[str] = []
    n_cmd = len(seq.commands())
    for f, b in wanted:
        if (f, b) in have:
            continue
        what = f"{f} {b}"
        if f not in seq.scalars and f not in seq.vectors:
            out.append(f"{what}: no such filter in the percepts")
            continue
        vals = seq.values(f)
        fin = np.isfinite(vals) if vals.ndim == 1 else np.all(np.isfinite(vals), axis=1)
        if not fin.any():
            out.append(f"{what}: {f} is ⊥ at every step (the object is never perceived, or the filter is "
                       "not computed)")
            continue
        ex = examples(seq, f, params.motor_lag)
        if ex.t.size == 0:
            out.append(f"{what}: {f} is never defined at two successive steps of one trial, so it has no change δ")
            continue
        mag = ex.delta if ex.delta.ndim == 1 else np.linalg.norm(ex.delta, axis=1)
        if np.all(np.abs(mag) <= 1e-12):
            out.append(f"{what}: {f} never changes ({ex.t.size} changes, all zero)")
            continue
        if n_cmd < 2:
            out.append(f"{what}: the log holds one motor command only ({n_cmd}), so no command can be told "
                       "apart from another (babbling needs several)")
            continue
        a = learn_action(seq, f, b, params)
        if a is None:
            eps = parzen_threshold(threshold_samples(ex.delta, b), params).epsilon
            out.append(f"{what}: fewer than {params.min_support} examples of the effect (ε = {eps:.3g}) "
                       f"among {ex.t.size} changes")
        elif a.counts.n_true_positive < params.min_support:
            out.append(f"{what}: best action keeps {a.counts.n_true_positive} true positives, fewer than "
                       f"{params.min_support} ({a.description()}; utility {a.utility:.2f})")
        elif a.utility < params.min_utility:
            out.append(f"{what}: best action's utility {a.utility:.2f} is below {params.min_utility} "
                       f"({a.description()}; {a.counts.n_true_positive} true positives)")
        else:  # pragma: no cover - learned after all (different search)
            out.append(f"{what}: learned only when asked alone ({a.description()})")
    return out


@dataclass
class LearnResult:
    """What `opal learn-actions` did: the actions, the percepts, per-log notes and the unlearned."""

    actions: list[Any]
    percepts: pa.Table
    notes: list[str]
    unlearned: list[str]
    path: Path | None


def percepts_job(job: tuple[Any, ...]) -> tuple[str, list[str]]:
    """``(log or folder, work or None, force, filter params[, workers[, object shape]])`` → (the
    percepts written, the warnings raised meanwhile): :func:`extract_percepts` as a process-pool job
    (warnings do not cross processes, so they come back as text). The object shape is an
    :class:`ObjectShape` to localise against (:func:`built_shape`), or None."""
    import warnings

    log, work, force, fp, *rest = job
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = extract_percepts(log, params=fp, work=work, force=force, workers=int(rest[0]) if rest else 1,
                                shape=rest[1] if len(rest) > 1 else None)
    return str(path), [str(w.message) for w in caught]


def learn_from_logs(logs: Sequence[str | Path], out: str | Path, *, work: str | Path | None = None,
                    utility: str = "u", force: bool = False, filter_params: FilterParams | None = None,
                    params: Any = None, workers: int = 1, object_model: tuple[str | Path, int | None] | None = None
                    ) -> LearnResult:
    """Percepts of every log (``logs``: logs, folders of logs, or folders of a log's artifacts
    holding its ``scans.parquet``; each log's in ``work/<log stem>``, default beside ``out``; ``workers``
    processes take a log each, or a single log's trials), concatenated (trials of different logs are
    different segments), actions learned and written to ``out``.

    ``object_model``: ``(folder, model id or None)`` of a structural model to localise the object
    against in every log (:func:`built_shape`; default: the catalogue's for a simulated log's object,
    the snapshot's centre for a ROS log).

    Logs in which the object is never perceived are left out with a note. Raises
    :class:`InputError` (writing nothing) when no action at all can be learned, naming why for each.
    """
    from .artifacts import check_distinct, check_writable
    from .learn_actions import ActionLearningParams
    from .pipeline import FILES, check_distinct_logs, find_logs, log_of_folder
    from .readers import is_log

    if workers < 1:
        raise ParameterError(f"--workers must be at least 1, not {workers}")
    dest = check_writable(out, force)         # before the work the actions cost
    p = params if params is not None else ActionLearningParams(utility=utility)
    if params is not None and utility != p.utility:
        p = ActionLearningParams(**{**to_dict(p), "utility": utility})
    base = Path(work) if work is not None else dest.parent / (dest.stem + "-work")
    if dest.resolve().is_relative_to(base.resolve()):
        raise OutputError(f"{dest}: lies in the work folder {base}, whose artifacts the stages write; write the "
                          "actions elsewhere")
    if not logs:
        raise ParameterError("no logs given")
    cmd_topic = filter_params.command_topic if filter_params is not None else ""
    shape = None
    if object_model is not None:       # read once, before any work
        fp0 = filter_params or FilterParams()
        if fp0.location_from != "shape_model":
            raise ParameterError(f"an object model is given but location_from is {fp0.location_from!r}")
        shape = built_shape(*object_model)
    # every log checked before any work, so a wrong one costs nothing; a folder without a scan table
    # is a folder of logs (as opal run takes it): its other logs are left out, a named one is refused
    given: list[tuple[Path, bool]] = []
    refused: list[str] = []
    for log in logs:
        lp = Path(log)
        if not lp.exists():
            raise InputError(f"{lp}: no such file or folder")
        if lp.is_dir() and not is_log(lp) and not (lp / FILES["scans"]).exists():
            found, why = [], []
            for q in find_logs([lp]):
                try:
                    check_babbling_log(q, cmd_topic)
                    found.append((q, True))
                except InputError as err:
                    why.append(str(err))
            if not found:
                raise InputError(f"{lp}: no babbling log in this folder ({'; '.join(why)})")
            given += found
            refused += why
        else:
            one = is_log(lp)
            check_babbling_log(lp if one else log_of_folder(lp), cmd_topic)
            given.append((lp, one))
    sources = [lp if one else log_of_folder(lp) for lp, one in given]    # the log behind each argument
    check_distinct([dest], sources)
    check_distinct_logs(sources, [lp for lp, _ in given])    # the same log twice would count its steps twice
    jobs = []
    stems: dict[str, int] = {}
    for lp, one in given:
        name = lp.stem if lp.is_file() else lp.name
        stems[name] = stems.get(name, 0) + 1
        sub = base / (name if stems[name] == 1 else f"{name}-{stems[name]}")
        jobs.append((str(lp), str(sub) if one else None, force, filter_params))
    if workers > 1 and len(jobs) > 1:
        from .workers import capped, pool

        with pool(capped(min(workers, len(jobs)))) as ex:
            done = list(ex.map(percepts_job, [(*j, 1, shape) for j in jobs]))
    else:           # one log: its trials localised in the workers
        done = [percepts_job((*j, workers, shape)) for j in jobs]
    import warnings

    for _, caught in done:
        for w in caught:
            warnings.warn(w, stacklevel=2)
    res = learn_from_percepts([Path(d[0]) for d in done], [lp for lp, _ in given], dest, p, force=force)
    res.notes[:0] = [f"{r}; left out" for r in refused]
    gap = filter_params.trial_gap_s if filter_params is not None else FilterParams().trial_gap_s
    ros_only = [f"--command-topic {cmd_topic}" if cmd_topic else "",
                f"--trial-gap {gap:g}" if gap != FilterParams().trial_gap_s else ""]
    if any(ros_only):           # a simulated log's commands are its /cmd and its trials numbered, whatever is given
        from .readers import detect_format

        said = " and ".join(o for o in ros_only if o)
        res.notes += [f"{lp}: a simulated log, its commands read from /cmd and its trials from /events ({said} "
                      f"{'is' if ' and ' not in said else 'are'} for ROS logs)"
                      for (lp, _), src in zip(given, sources) if detect_format(src) == "sim_mcap"]
    return res


def learn_from_percepts(percepts: Sequence[Path], logs: Sequence[Path], dest: str | Path, params: Any,
                        force: bool = False) -> LearnResult:
    """Learn the object's actions from percept tables (one per log, named by ``logs``) and write
    them to ``dest``; the cross-log step of `opal learn-actions` and `opal run`."""
    from .learn_actions import learn_actions, write_actions

    p = params
    tables, notes, used, unusable = [], [], [], []
    for pp, lp in zip(percepts, logs):
        t = read_percepts(pp)
        n_valid = int(np.sum(t["valid"].to_numpy()))
        if t.num_rows == 0:
            unusable.append(f"{lp}: no steps (no trial with motor commands)")
        elif n_valid == 0:
            unusable.append(f"{lp}: the object is never perceived in its {t.num_rows} steps (no tracker follows "
                            "an object placed in view at a trial's start)")
        else:
            notes.append(f"{lp}: {t.num_rows} steps, object perceived at {n_valid}, "
                         f"{len(np.unique(t['segment'].to_numpy()))} trials")
            tables.append(t)
            used.append(str(lp))
            continue
        notes.append(f"{unusable[-1]}; left out")
    if not tables:
        raise InputError("no action can be learned: " + "; ".join(unusable))
    meta = [read_metadata(pp) for pp, t in zip(percepts, logs) if str(t) in used]
    loc_src = "; ".join(dict.fromkeys(str(m.get("location_source", LOCATION_SOURCE)) for m in meta))
    head_src = "; ".join(dict.fromkeys(str(m.get("heading_source", HEADING_SOURCE)) for m in meta))
    table = concat_percepts(tables)
    seq = percept_sequence(table)
    cmds = seq.commands()
    if len(cmds) < 2:
        raise InputError(f"{', '.join(used)}: no action can be learned: the babbling holds one motor command only "
                         f"({', '.join(f'{c:g}' for c in cmds[0]) if len(cmds) else 'none'}), so no command can be "
                         "told apart from another; the object's actions (angle, distance, location) need several")
    targets = [f for f in dict.fromkeys(f for f, _ in OBJECT_ACTIONS) if f in seq.filters]
    actions = learn_actions(seq, p, targets=targets)
    unlearned = explain_unlearned(seq, actions, p)
    if not actions:
        raise InputError("no action could be learned; " + "; ".join(unlearned))
    write_actions(dest, actions, p, source={"logs": used, "steps": table.num_rows,
                                            "filters": {"location": loc_src, "heading": head_src,
                                                        "object_theta": OBJECT_THETA_SOURCE}},
                  force=force)
    return LearnResult(actions, table, notes, unlearned, dest)
