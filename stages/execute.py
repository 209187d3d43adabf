r"""The executive: runs the planner's reactive plans in closed loop in the simulator (thesis §6.6–§6.7).

Each scan (12 Hz) it senses with the scenario's noisy laser, localisation error and 2 s motor
latency, computes the percepts from the scan alone (:func:`percepts_from_scan`: the object is the
run of beams whose endpoints fall outside the occupied cells of the background grid that the
robot built while spinning at the start), asks the :class:`~stages.plan.Planner` what to do and
issues a command. Ground truth is never used to decide; it is only recorded for the evaluation.

Percepts (as the filters of §6.3): ``distance`` the least range over the object's beams (m),
``angle`` their mean beam index in the thesis's degrees (90 ahead), ``location`` the object's
centre, ``robot_location``/``robot_heading``/``robot_theta`` from the believed pose. The object's
readings are those farther than ``background_margin`` from the background grid's occupied cells,
in a run no longer than ``max_object_extent``. ``location``: "object localization, described in the
previous chapter, provides the position and heading of the object" (§6.5), so one scan in
``localise_every`` is localised against the object's structural shape model (ch. 5, built by
circling it before the tasks: :func:`object_model`) with :func:`stages.recognize.localise`, and the
location is the model's hull centroid; in between, the centroid of the readings plus the offset
that the last localisation found (:class:`ObjectLocaliser`). A scan in which the object runs on past
one edge of the 180° view keeps the last location, or, with ``localise_open_edge`` (ours, as the
percepts of :mod:`stages.filters` do), is localised from the last fix by the errors that need no bound
on the open side. Without a model: the centroid moved ``object_depth`` away from the laser.

Latency: the executive keeps a copy of the commands it issued that have not yet taken effect and
predicts the believed pose after them (:func:`predict_pose`); the change of the percepts over that
motion is the ``latency_prediction`` of eq. 6.11 (the object is carried along by the forward travel
left once the gap to the bumper is closed, :func:`predicted_change`). The planner decides on these
predicted percepts, and the pose search starts from the predicted pose.

Control laws (:data:`LAWS`): ``constant`` — the thesis's H = s(g, τ)·m (eq. 6.10–6.12, via
:class:`~stages.learn_actions.ControlLaw`); its pushes must start on a line through the goal
(:attr:`~stages.plan.PlanParams.dir_requirement` ``line``). ``closed`` — the thesis's suggestion
(§6.7.1), "a closed loop correction on the angular constraints": turning, a proportional law on the
predicted angle; approaching, the constant drive speed with a turn rate that keeps the object at
90; pushing, a turn rate that steers the push at the goal (the goal's offset across the heading
seen from ``push_lookahead`` ahead) and re-centres the object on the bumper beyond
``push_deadband``, the speed scaled by the distance left along the heading; its pushes need the goal
only within a cone (``cone``).

Monitoring: the plan is re-decided every scan; an action that stops improving its term is blocked;
once the goal holds, the last action runs on while it still improves (:func:`_finishing`); "goal
achieved" waits while a queued turn would sweep the object touching the bumper. A norm goal on the
location is worked on ``location_margin`` inside its radius (:func:`working_goal`: the location is in
the map frame through the believed pose, a few cm off), and it is not judged while the robot drives
to a searched pose (the object lies still then; each scan would be a new look through the drifting
pose error), only on arrival.

Go-to-pose: A* over the background grid (obstacles and the object inflated by the robot's radius)
to a pre-pose behind the searched pose, then straight in; a pose within ``near_pose`` is driven to
directly (backwards when just behind); a pure-pursuit follower on the predicted pose, within
0.2 m/s and 0.4 rad/s.
"""

from __future__ import annotations

import heapq
import json
import math
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np

from simulator.geometry import Shapes, compose, rotation, wrap_angle
from simulator.raycast import cast
from simulator.robot import unicycle_step

from .errors import ParameterError
from .filters import support_angle
from .learn_actions import Action
from .params import field, validate
from .plan import Decision, Goal, Planner, PlanParams, PlanStep, Pose, Term, search_pose, thesis_actions

LAWS = ("constant", "closed")


@dataclass(frozen=True)
class ExecParams:
    """Executive parameters (ours)."""

    law: str = field("constant", doc="control law: constant (eq. 6.10–6.12) or closed (§6.7.1)")
    time_limit: float = field(400.0, unit="s", lo=1.0, hi=1e5, doc="give up after this long")
    lost_timeout: float = field(20.0, unit="s", lo=0.5, hi=1e4, doc="object unseen this long → fail")
    progress_window: float = field(6.0, unit="s", lo=0.5, hi=1e3,
                                   doc="an action that does not improve its term over this long is blocked")
    max_replans: int = field(40, unit="searches", lo=1, hi=10_000, doc="pose searches before giving up")
    object_depth: float = field(0.10, unit="m", lo=0.0, hi=1.0,
                                doc="centre of the object behind the centroid of its readings")
    contact_slack: float = field(0.04, unit="m", lo=0.0, hi=1.0,
                                 doc="the object counts as touching the bumper within this of the contact range")
    sweep_tolerance: float = field(3.0, unit="deg", lo=0.0, hi=90.0,
                                   doc="a queued turn larger than this while touching the object defers "
                                       "'goal achieved' until the queue is clear")
    background_margin: float = field(0.10, unit="m", lo=0.0, hi=1.0,
                                     doc="a reading within this of an occupied cell of the background grid "
                                         "is background (the grid and the pose each carry a few cm of "
                                         "localisation error)")
    max_object_extent: float = field(0.8, unit="m", lo=0.05, hi=10.0,
                                     doc="a run of non-background readings longer than this end to end is "
                                         "not the object")
    object_radius: float = field(0.16, unit="m", lo=0.01, hi=2.0,
                                 doc="radius of the object's perceived shape (pose search, A*)")
    grid_res: float = field(0.05, unit="m", lo=0.01, hi=1.0, doc="background grid cell")
    path_res: float = field(0.1, unit="m", lo=0.02, hi=1.0, doc="A* grid cell")
    clearance: float = field(0.26, unit="m", lo=0.0, hi=2.0, doc="robot centre to obstacles on a path")
    lookahead: float = field(0.3, unit="m", lo=0.05, hi=3.0, doc="pure-pursuit lookahead")
    pose_tol: float = field(0.05, unit="m", lo=0.005, hi=1.0, doc="go-to-pose position tolerance")
    heading_tol: float = field(1.5, unit="deg", lo=0.1, hi=90.0, doc="go-to-pose heading tolerance")
    k_angle: float = field(1.2, unit="1/s", lo=0.0, hi=20.0,
                           doc="closed law: turn rate per rad of angle error (times face_gain for an action on "
                               "the angle itself)")
    face_gain: float = field(1.5, lo=0.0, hi=20.0,
                             doc="closed law: factor on k_angle when the action changes the angle (facing; ours)")
    w_max: float = field(0.4, unit="rad/s", lo=0.01, hi=10.0,
                         doc="closed law: the turn rate its commands are clamped to (the robot's limit, "
                             "RobotParams.w_max; the babbling's largest command, §6.5)")
    k_goal: float = field(1.2, unit="1/s", lo=0.0, hi=20.0, doc="closed law: turn rate per rad of push heading error")
    push_deadband: float = field(10.0, unit="deg", lo=0.0, hi=90.0,
                                 doc="closed law, pushing: the angle is corrected towards 90 only beyond this "
                                     "(a small offset on the bumper is harmless; steering at the goal wins)")
    reverse_max: float = field(0.3, unit="m", lo=0.0, hi=2.0,
                               doc="go-to-pose: a goal behind the robot and nearer than this is reached backwards")
    settle: float = field(2.5, unit="s", lo=0.0, hi=60.0, doc="after success, time run on to let the robot stop")
    push_lookahead: float = field(0.5, unit="m", lo=0.05, hi=5.0,
                                  doc="closed law: the push heading error is the bearing of the goal's "
                                      "lateral offset seen from at least this far along the push")
    finish_fraction: float = field(0.2, unit="", lo=0.0, hi=1.0,
                                   doc="once a norm goal holds, its action runs on until the predicted "
                                       "location is this fraction of the goal radius from the centre, or "
                                       "stops nearing it")
    location_margin: float = field(0.05, unit="m", lo=0.0, hi=1.0,
                                   doc="a norm goal on the location is worked on, and judged achieved, "
                                       "this much inside its bound (at most half the radius): the location "
                                       "is in the map frame through the believed pose, whose error is a few "
                                       "cm (the localisation's sigma 4 cm, slowly varying), so an object "
                                       "believed just inside the radius is often truly outside it")
    judge_en_route: bool = field(False, doc="judge the goal at every scan while driving to a searched pose "
                                            "too (the object lies still then, and each scan is a new look "
                                            "through a fluctuating pose error: the run stops at the first "
                                            "that favours the goal); False: judged on arrival")
    near_pose: float = field(0.15, unit="m", lo=0.0, hi=2.0,
                             doc="a searched pose this near is driven to directly (no A* detour behind it)")
    localise_model: bool = field(True, doc="locate the object by localising its scans against its "
                                           "structural shape model (ch. 5) instead of the centroid alone "
                                           "(for goals on the object's location; the other goals and "
                                           "their actions do not read it)")
    localise_every: int = field(6, unit="scans", lo=1, hi=1000,
                                doc="localise one scan in this many (between them, the centroid plus the "
                                    "last localisation's offset)")
    localise_open_edge: bool = field(True, doc="a scan in which the object runs on past one edge of the "
                                     "view is localised from the last fix by the errors that need no bound on "
                                     "that side (as the percepts do: FilterParams.localise_open_edge; ours); "
                                     "False: it keeps the last location")
    localise_starts: int = field(8, unit="starts", lo=1, hi=360,
                                 doc="object headings tried when the object is first localised")
    localise_max_shift: float = field(0.2, unit="m", lo=0.01, hi=2.0,
                                      doc="a localisation farther than this from the centroid estimate is rejected")
    localise_max_exterior: float = field(0.03, unit="m", lo=0.001, hi=1.0,
                                         doc="a localisation with a larger exterior error is rejected")
    model_views: int = field(16, unit="scans", lo=2, hi=360,
                             doc="scans of the shape model (the robot circling the object, ch. 5)")
    model_radius: float = field(1.0, unit="m", lo=0.2, hi=8.0, doc="radius of the circle of the model's scans")
    model_pose_sigma: float = field(0.04, unit="m", lo=0.0, hi=1.0,
                                    doc="localisation error of the model's scan poses before alignment")

    def __post_init__(self) -> None:
        validate(self)
        if self.law not in LAWS:
            raise ParameterError(f"ExecParams.law = {self.law!r}; valid: {', '.join(LAWS)}")


# ---------------------------------------------------------------------------------------------
# the believed world


@dataclass
class BeliefMap:
    """The static background: occupied cells of a grid built from the start-up spin."""

    res: float
    ox: float
    oy: float
    occ: np.ndarray            # (rows, cols) bool, occupied (dilated by one cell)
    free: np.ndarray           # (rows, cols) bool, seen free
    shapes: Shapes = dc_field(default_factory=Shapes.empty)

    def cell(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = np.floor((np.asarray(x) - self.ox) / self.res).astype(np.int64)
        r = np.floor((np.asarray(y) - self.oy) / self.res).astype(np.int64)
        inside = (r >= 0) & (r < self.occ.shape[0]) & (c >= 0) & (c < self.occ.shape[1])
        return r, c, inside

    def occupied(self, x: Any, y: Any, margin: float = 0.0) -> np.ndarray:
        """Whether (x, y) falls in an occupied cell, or within ``margin`` m of one; outside the grid
        counts as occupied."""
        r, c, inside = self.cell(x, y)
        out = np.ones(np.shape(r), dtype=bool)
        out[inside] = self.near(margin)[r[inside], c[inside]]
        return out

    def near(self, margin: float) -> np.ndarray:
        """The occupied cells dilated by ``margin`` m (cached)."""
        k = int(math.ceil(max(0.0, margin) / self.res - 1e-9))
        cache = self.__dict__.setdefault("_near", {})
        if k not in cache:
            m = self.occ.copy()
            for dr in range(-k, k + 1):
                for dc in range(-k, k + 1):
                    if dr * dr + dc * dc <= k * k:
                        m |= np.roll(np.roll(self.occ, dr, 0), dc, 1)
            cache[k] = m
        return cache[k]

    def is_free(self, x: float, y: float) -> bool:
        r, c, inside = self.cell(np.array([x]), np.array([y]))
        return bool(inside[0] and self.free[r[0], c[0]] and not self.occ[r[0], c[0]])


def build_map(poses: list[Pose], scans: list[np.ndarray], angles: np.ndarray, res: float,
              extent: tuple[float, float, float, float] = (-4.0, 9.0, -5.0, 7.0)) -> BeliefMap:
    """Hits → occupied, rays → free, from laser poses (believed) and ranges."""
    x0, x1, y0, y1 = extent
    cols, rows = int(math.ceil((x1 - x0) / res)), int(math.ceil((y1 - y0) / res))
    hits = np.zeros((rows, cols), np.int32)
    free = np.zeros((rows, cols), bool)
    for (px, py, th), r in zip(poses, scans):
        ok = np.isfinite(r)
        a = angles + th
        rr = np.where(ok, r, 8.0)
        for frac in np.linspace(0.0, 0.97, 60):
            fx, fy = px + frac * rr * np.cos(a), py + frac * rr * np.sin(a)
            c = np.floor((fx - x0) / res).astype(int)
            rw = np.floor((fy - y0) / res).astype(int)
            m = (c >= 0) & (c < cols) & (rw >= 0) & (rw < rows)
            free[rw[m], c[m]] = True
        hx, hy = px + r[ok] * np.cos(a[ok]), py + r[ok] * np.sin(a[ok])
        c = np.floor((hx - x0) / res).astype(int)
        rw = np.floor((hy - y0) / res).astype(int)
        m = (c >= 0) & (c < cols) & (rw >= 0) & (rw < rows)
        np.add.at(hits, (rw[m], c[m]), 1)
    occ = hits >= 2
    dil = occ.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            dil |= np.roll(np.roll(occ, dr, 0), dc, 1)
    rr_, cc_ = np.nonzero(occ)
    centres = np.stack([x0 + (cc_ + 0.5) * res, y0 + (rr_ + 0.5) * res], axis=1)
    z2 = np.zeros((0, 2))
    shapes = Shapes(z2, z2, np.zeros(0, np.int32), centres, np.full(len(centres), res * 0.6),
                    np.zeros(len(centres), np.int32))
    return BeliefMap(res, x0, y0, dil, free & ~dil, shapes)


# ---------------------------------------------------------------------------------------------
# percepts


def percepts_from_scan(ranges: np.ndarray, angles: np.ndarray, laser_pose: Pose, base_pose: Pose,
                       bmap: BeliefMap, prev_location: np.ndarray | None, params: ExecParams,
                       offset: np.ndarray | None = None) -> dict[str, Any]:
    """The percepts of §6.3 from one scan (see the module docstring); ⊥ (NaN) when no object.

    ``angles`` are the beams' directions in the laser frame (rad, evenly spaced); ``angle`` is
    :func:`stages.filters.support_angle` of the support, as the learned actions' contexts were (it was
    the bare mean beam index, the same for the thesis's laser, 181 beams from −90° at 1°, but 405 for
    an object ahead of an 811-beam laser from −135°). ``location`` is the centroid of the object's
    readings (``centroid``) moved ``object_depth`` m away from the laser, or, given ``offset`` (m,
    laser frame), moved by that vector."""
    lx, ly, lth = laser_pose
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r)
    a = angles + lth
    px, py = lx + np.where(ok, r, 0) * np.cos(a), ly + np.where(ok, r, 0) * np.sin(a)
    cand = ok & ~bmap.occupied(px, py, params.background_margin)
    z: dict[str, Any] = {"robot_location": np.array(base_pose[:2]), "robot_theta": float(base_pose[2]),
                         "robot_heading": np.array([math.cos(base_pose[2]), math.sin(base_pose[2])]),
                         "distance": math.nan, "angle": math.nan, "location": np.array([math.nan, math.nan]),
                         "support": np.zeros(0, np.int64)}
    idx = np.flatnonzero(cand)
    if len(idx) == 0:
        return z
    cut = np.flatnonzero((np.diff(idx) > 2) | (np.abs(np.diff(r[idx])) > 0.15))
    groups = np.split(idx, cut + 1)
    best, best_key = None, None
    for g in groups:
        if len(g) < 2 or math.hypot(px[g[-1]] - px[g[0]], py[g[-1]] - py[g[0]]) > params.max_object_extent:
            continue       # a single reading, or longer than an object (a stretch of wall the map missed)
        c = np.array([px[g].mean(), py[g].mean()])
        key = float(np.linalg.norm(c - prev_location)) if prev_location is not None else -len(g)
        if prev_location is not None and key > 0.8:
            continue
        if best_key is None or key < best_key:
            best, best_key = g, key
    if best is None:
        return z
    g = best
    raw = np.array([px[g].mean(), py[g].mean()])
    d = raw - np.array([lx, ly])
    if offset is None:
        c = raw + params.object_depth * d / max(float(np.linalg.norm(d)), 1e-9)
    else:
        c = raw + rotation(lth) @ np.asarray(offset, dtype=np.float64)
    cut = bool(g.min() <= 1 or g.max() >= len(r) - 2)
    if cut and prev_location is not None:
        c = np.asarray(prev_location, dtype=np.float64)   # cut by the edge of the view: keep the last centre
    step = float(angles[1] - angles[0]) if len(angles) > 1 else 0.0
    z.update(distance=float(r[g].min()), angle=support_angle(g, float(angles[0]), step), location=c,
             support=g, centroid=raw, cut=cut)
    return z


# ---------------------------------------------------------------------------------------------
# the object's location from its structural shape model (thesis §6.5: "Object localization,
# described in the previous chapter, provides the position and heading of the object")


_MODELS: dict[tuple[Any, ...], tuple[Any, np.ndarray]] = {}


def object_model(name: str, params: ExecParams, laser: Any = None, seed: int = 0) -> tuple[Any, np.ndarray]:
    """The structural shape model (ch. 5) of catalogue object ``name`` and its hull centroid (the
    model-frame point reported as ``location``), cached per process.

    Built the way chapter 5 builds one: ``model_views`` scans of the object from a circle of
    ``model_radius`` m (the robot circling it, :func:`simulator.views.ring_views`), the object's
    support being the beams with a return (nothing else is in view), scan poses perturbed by a
    localisation error of ``model_pose_sigma`` m, then aligned (:func:`stages.align.align`). The robot
    learns the model before the tasks (it is prior experience, as in the thesis); no ground truth of
    the task is used.
    """
    from simulator.laser import LaserParams
    from simulator.views import ring_views

    from .align import Scan, ShapeModel, align
    from .recognize import hull

    lp = laser or LaserParams()
    key = (name, params.model_views, params.model_radius, params.model_pose_sigma, seed, lp)
    if key not in _MODELS:
        rng = np.random.default_rng(seed)
        T, ranges, _ = ring_views(name, params.model_views, params.model_radius, 0.0, rng, lp)
        angles = lp.angles
        scans = tuple(Scan(np.asarray(r, np.float64), np.flatnonzero(np.isfinite(r)), angles) for r in ranges)
        noisy = np.array(T, dtype=np.float64)
        noisy[:, :2] += params.model_pose_sigma * rng.standard_normal((len(T), 2))
        model = align(ShapeModel(scans, noisy)).model
        c = hull(model).centroid
        _MODELS[key] = (model, np.array([c[0], c[1], 0.0]))
    return _MODELS[key]


class ObjectLocaliser:
    """Refines the ``location`` percept by localising the object's scan against its shape model
    (:class:`stages.recognize.LastFixLocaliser`: from the last fix, else, or when that fix is refused,
    from ``localise_starts`` headings) one scan in ``localise_every``; in between, the location is
    the centroid of the readings plus the offset (in the laser frame) that the last localisation
    found between the centroid and the model's centre (a scan cut by the view's edge: localised from
    the last fix, ``localise_open_edge``, its centroid no base for the offset). The model's heading is
    only carried from one fix to the next (it is not a percept: a rectangular bin's is ambiguous by a
    half turn)."""

    def __init__(self, model: Any, ref: np.ndarray, angles: np.ndarray, params: ExecParams) -> None:
        from .recognize import LastFixLocaliser

        self.angles, self.p = angles, params
        self.fix = LastFixLocaliser(model, ref, starts=params.localise_starts,
                                    max_exterior=params.localise_max_exterior, max_shift=params.localise_max_shift,
                                    open_edge=params.localise_open_edge)
        self.offset: np.ndarray | None = None      # laser-frame vector centroid → centre
        self.k = 0
        self.fresh_k = -1
        self.calls = 0
        self.fixes = 0
        self.wall_s = 0.0

    def update(self, z: dict[str, Any], ranges: np.ndarray, laser_pose: Pose, force: bool = False) -> bool:
        """Refine ``z['location']`` (in place) for this scan; ``force`` localises it now (again, for
        the same scan). Returns whether the location comes from a localisation of this scan."""
        if "centroid" not in z or not math.isfinite(z["distance"]):
            return False
        if not force:
            self.k += 1
        due = force or self.offset is None or self.k % self.p.localise_every == 0
        cut = bool(z.get("cut", False))
        if due and (not cut or self.p.localise_open_edge):
            t0 = time.perf_counter()
            laser = np.asarray(laser_pose, dtype=np.float64)
            got = self.fix.locate_ranges(ranges, np.asarray(z["support"]), self.angles, laser,
                                         np.asarray(z["location"], np.float64))
            self.calls += 1
            self.wall_s += time.perf_counter() - t0
            if got is not None:
                pose = got[1]
                if cut:                    # the centroid of a cut scan is no base for an offset
                    z["location"] = pose[:2].copy()
                else:
                    self.offset = rotation(-float(laser[2])) @ (pose[:2] - np.asarray(z["centroid"]))
                self.fixes += 1
                self.fresh_k = self.k
        if self.offset is not None and not cut:
            z["location"] = np.asarray(z["centroid"]) + rotation(float(laser_pose[2])) @ self.offset
        return self.fresh_k == self.k

    @property
    def fresh(self) -> bool:
        """Whether the last scan's location came from its own localisation."""
        return self.fresh_k == self.k


def predict_pose(pose: Pose, pending: list[tuple[float, float]], dt: float) -> Pose:
    """The pose after the ``pending`` commands (one per ``dt`` s), unicycle model."""
    p = pose
    for v, w in pending:
        p = unicycle_step(p, v, w, dt)
    return p


def predicted_change(z: dict[str, Any], pose: Pose, pred: Pose, mount: Pose,
                     contact_range: float | None = None) -> dict[str, Any]:
    """Change of distance, angle and location expected when the robot goes from ``pose`` to ``pred``.

    The object stays still, except that, ahead of the robot, it is carried along by the part of the
    forward travel left once the gap ``distance − contact_range`` (the range at which the bumper
    touches it, m) is closed. ``contact_range`` None: never carried."""
    loc = np.asarray(z["location"], dtype=np.float64)
    L0, L1 = compose(pose, mount), compose(pred, mount)
    fwd = np.array([math.cos(pose[2]), math.sin(pose[2])])
    step = np.array(pred[:2]) - np.array(pose[:2])
    travel = float(np.dot(step, fwd))
    carried = 0.0
    ahead = abs(float(z.get("angle", math.nan)) - 90.0) < 45.0
    if contact_range is not None and travel > 0.0 and ahead and math.isfinite(float(z["distance"])):
        carried = max(0.0, travel - max(0.0, float(z["distance"]) - contact_range))
    moved = loc + carried * fwd

    def bearing(L: Pose, c: np.ndarray) -> float:
        return math.degrees(float(wrap_angle(math.atan2(c[1] - L[1], c[0] - L[0]) - L[2])))

    def dist(L: Pose, c: np.ndarray) -> float:
        return float(math.hypot(c[0] - L[0], c[1] - L[1]))

    return {"angle": bearing(L1, moved) - bearing(L0, loc), "distance": dist(L1, moved) - dist(L0, loc),
            "location": moved - loc}


# ---------------------------------------------------------------------------------------------
# go to a pose: A* + pure pursuit


def astar(bmap: BeliefMap, start: tuple[float, float], goal: tuple[float, float], res: float,
          clearance: float, obstacles: list[tuple[float, float, float]] = ()) -> list[tuple[float, float]] | None:
    """Shortest 8-connected path on a ``res`` grid avoiding occupied cells and the discs
    ``obstacles`` (x, y, r), all inflated by ``clearance``. None when there is none.

    A start inside the inflation (the robot at the object it was pushing, or at a wall) may leave it
    by cells each less deep in it than the last (depth: how far the clearance is short, m), so the
    path backs out and never closes in on what it starts against."""
    x0, y0 = bmap.ox, bmap.oy
    H, W = bmap.occ.shape
    rows, cols = int(H * bmap.res / res), int(W * bmap.res / res)
    cx = x0 + (np.arange(cols) + 0.5) * res
    cy = y0 + (np.arange(rows) + 0.5) * res
    X, Y = np.meshgrid(cx, cy)
    # distance to the nearest occupied fine cell, where it is within clearance (else inf)
    occ_r, occ_c = np.nonzero(bmap.occ & ~_dilate_once(bmap.occ, invert=True))
    near = np.full((rows, cols), np.inf)
    ox_, oy_ = x0 + (occ_c + 0.5) * bmap.res, y0 + (occ_r + 0.5) * bmap.res
    k = int(math.ceil(clearance / res)) + 1
    for px, py in zip(ox_, oy_):
        c, r = int((px - x0) / res), int((py - y0) / res)
        r0, r1, c0, c1 = max(0, r - k), min(rows, r + k + 1), max(0, c - k), min(cols, c + k + 1)
        d2 = (X[r0:r1, c0:c1] - px) ** 2 + (Y[r0:r1, c0:c1] - py) ** 2
        np.minimum(near[r0:r1, c0:c1], np.sqrt(d2), out=near[r0:r1, c0:c1])
    depth = clearance - near          # > 0: blocked
    for (qx, qy, qr) in obstacles:
        np.maximum(depth, qr + clearance - np.hypot(X - qx, Y - qy), out=depth)
    blocked = depth > 0.0

    def rc(p: tuple[float, float]) -> tuple[int, int]:
        return (min(max(int((p[1] - y0) / res), 0), rows - 1), min(max(int((p[0] - x0) / res), 0), cols - 1))

    s, g = rc(start), rc(goal)
    if blocked[g]:
        return None
    openq = [(0.0, s)]
    came: dict[tuple[int, int], tuple[int, int]] = {}
    cost = {s: 0.0}
    nbrs = [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0), (1, 1, 1.414), (1, -1, 1.414),
            (-1, 1, 1.414), (-1, -1, 1.414)]
    while openq:
        _, u = heapq.heappop(openq)
        if u == g:
            break
        for dr, dc, w in nbrs:
            v = (u[0] + dr, u[1] + dc)
            if not (0 <= v[0] < rows and 0 <= v[1] < cols) or (blocked[v] and depth[v] >= depth[u]):
                continue
            nc = cost[u] + w
            if nc < cost.get(v, math.inf):
                cost[v] = nc
                came[v] = u
                heapq.heappush(openq, (nc + math.hypot(v[0] - g[0], v[1] - g[1]), v))
    if g not in cost:
        return None
    path = [g]
    while path[-1] != s:
        path.append(came[path[-1]])
    path.reverse()
    pts = [(float(cx[c]), float(cy[r])) for r, c in path]
    pts[-1] = (float(goal[0]), float(goal[1]))
    return pts


def _dilate_once(m: np.ndarray, invert: bool = False) -> np.ndarray:
    # cells of ``m`` all of whose neighbours are in ``m`` (the interior), to thin the inflation loop
    out = m.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            out &= np.roll(np.roll(m, dr, 0), dc, 1)
    return out if invert else ~out


def pursue(pose: Pose, path: list[tuple[float, float]], heading: float | None, params: ExecParams,
           v_max: float = 0.2, w_max: float = 0.4) -> tuple[tuple[float, float], bool]:
    """Pure-pursuit command from the (predicted) ``pose`` along ``path``; ends turning to
    ``heading``. Returns (command, arrived)."""
    x, y, th = pose
    gx, gy = path[-1]
    dgoal = math.hypot(gx - x, gy - y)
    if dgoal < params.pose_tol:
        if heading is None:
            return (0.0, 0.0), True
        e = float(wrap_angle(heading - th))
        if abs(math.degrees(e)) < params.heading_tol:
            return (0.0, 0.0), True
        return (0.0, max(-w_max, min(w_max, 1.5 * e))), False
    # the lookahead point: the first path point at least `lookahead` away, else the goal
    tgt = path[-1]
    pts = np.array(path)
    d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
    i0 = int(np.argmin(d))
    for j in range(i0, len(path)):
        if d[j] >= params.lookahead:
            tgt = path[j]
            break
    alpha = float(wrap_angle(math.atan2(tgt[1] - y, tgt[0] - x) - th))
    if dgoal < params.reverse_max and abs(alpha) > math.radians(120):
        # a little behind: back up to it, steering the tail
        beta = float(wrap_angle(alpha - math.pi))
        v = -min(v_max, 0.8 * dgoal + 0.02)
        return (v, max(-w_max, min(w_max, -1.0 * beta))), False
    if abs(alpha) > math.radians(35):
        return (0.0, math.copysign(w_max, alpha) * min(1.0, abs(alpha) / 0.5)), False
    ld = max(math.hypot(tgt[0] - x, tgt[1] - y), 1e-3)
    v = min(v_max, 0.8 * dgoal + 0.02)
    w = 2.0 * v * math.sin(alpha) / ld
    if abs(w) > w_max:
        v *= w_max / abs(w)
        w = math.copysign(w_max, w)
    return (v, w), False


# ---------------------------------------------------------------------------------------------
# control laws


def law_command(step: PlanStep, z: dict[str, Any], change: dict[str, Any], law: str,
                params: ExecParams, pred_heading: float) -> tuple[float, float]:
    """(v, ω) for ``step`` from percepts ``z`` and the latency prediction ``change``."""
    a: Action = step.action
    cl = a.control_law
    f = z[a.filter]
    pred = change.get(a.filter)
    cmd = cl.command(f, step.target, pred)
    v, w = float(cmd[0]), float(cmd[1])
    if law == "constant":
        return v, w
    ang_pred = float(z["angle"]) + float(change["angle"])
    e_ang = math.radians(ang_pred - 90.0)   # > 0: object to the left

    def clamp(rate: float) -> float:
        return max(-params.w_max, min(params.w_max, rate))
    if a.filter == "angle":
        g = float(step.target)
        e = math.radians(ang_pred - g)
        return 0.0, clamp(params.k_angle * params.face_gain * e) if abs(w) > 0 or abs(e) > 0.02 else 0.0
    if a.filter == "distance" and v > 0:
        return v, clamp(params.k_angle * e_ang)
    if a.direction is not None:
        # steer the push at the goal: the goal's offset across the (predicted) heading seen from at
        # least push_lookahead m along it, and keep the object centred on the bumper
        loc = np.asarray(z["location"]) + np.asarray(change["location"])
        d = np.asarray(step.term.center, dtype=np.float64) - loc
        hx, hy = math.cos(pred_heading), math.sin(pred_heading)
        along, lateral = float(d[0] * hx + d[1] * hy), float(hx * d[1] - hy * d[0])
        e_goal = math.atan2(lateral, max(along, params.push_lookahead))
        v = float(a.control[0]) * min(1.0, max(0.0, along) / a.epsilon)
        db = math.radians(params.push_deadband)
        e_c = math.copysign(max(0.0, abs(e_ang) - db), e_ang)
        return v, clamp(params.k_angle * e_c + params.k_goal * e_goal)
    return v, w


# ---------------------------------------------------------------------------------------------
# the run


@dataclass
class RunResult:
    success_robot: bool
    reason: str
    time_s: float
    search_s: float
    searches: int
    final: dict[str, float]
    truth: dict[str, float]
    trajectory: np.ndarray            # (T, 5): t, robot x, y (true), object x, y (true)
    log: list[tuple[float, str]]
    replans: int = 0
    localise_s: float = 0.0           # wall-clock seconds spent localising the object's scans
    localisations: int = 0            # scans localised against the shape model (accepted)
    time_rest_s: float = math.nan     # from the start to the last motion of robot or object after 'goal achieved'
    at_rest: bool = False             # the robot and the object were still at the end of the settle
    truth_at_done: dict[str, float] = dc_field(default_factory=dict)   # world.truth() at 'goal achieved'


class TaskWorld:
    """The tasks scenario stepped by hand: physics, laser, localisation error and latency queue."""

    def __init__(self, seed: int, object_theta: float = 0.0, object_pose: tuple[float, float] | None = None,
                 scenario: str = "tasks") -> None:
        from simulator.scenario import Simulation, load_scenario

        sc = load_scenario(scenario, seed=seed)
        self.sc = sc
        self.sim = Simulation(sc)
        self.tasks = sc.extra.get("tasks", {})
        self.label = str(self.tasks.get("object", sc.objects[0].label))
        self.obj = self.sim.by_label[self.label]
        self.obj_xy = tuple(object_pose or self.tasks.get("object_position", self.obj.pose[:2]))
        self.obj_theta = float(object_theta)
        self.start: Pose = sc.robot_start
        self.k = 0
        self.dt = self.sim.period_s
        self.angles = self.sim.laser.angles

    @property
    def t(self) -> float:
        return self.k * self.dt

    def place_object(self) -> None:
        self.sim._place(self.obj, (float(self.obj_xy[0]), float(self.obj_xy[1]), self.obj_theta))

    def sense(self) -> tuple[np.ndarray, Pose, Pose, Pose]:
        """(ranges, believed base, believed laser pose, true base)."""
        true_base = self.sim.phys.robot_pose()
        true_laser = compose(true_base, self.sim.mount)
        ranges, labels, _ = self.sim.laser.scan(true_laser, self.sim.shapes(self.t), self.sim.noise_rng)
        self.labels = labels
        believed = self.sim.loc.believed(true_base)
        return ranges, believed, compose(believed, self.sim.mount), true_base

    def act(self, v: float, w: float) -> tuple[float, float]:
        t_ns = int(round(self.t * 1e9))
        cmd = self.sim.queue.push(t_ns, v, w)
        sub = self.sc.sim.substeps
        dts = self.dt / sub
        for j in range(sub):
            self.sim.phys.set_robot_velocity(*self.sim.queue.active(t_ns + int(round(j * dts * 1e9))))
            self.sim.phys.step(1)
        self.sim.loc.step(self.dt)
        self.k += 1
        return cmd

    def truth(self) -> dict[str, float]:
        """Ground-truth percepts: the object's true centre, bearing and nearest distance."""
        ox, oy, _ = self.sim.phys.pose(self.obj.entity_id)
        L = compose(self.sim.phys.robot_pose(), self.sim.mount)
        shapes = self.sim.shapes(self.t)
        d, ids = cast(L[:2], self.angles + L[2], shapes, 8.0)
        on = ids == self.obj.entity_id
        return {"x": ox, "y": oy, "distance": float(d[on].min()) if on.any() else math.nan,
                "angle": math.degrees(float(wrap_angle(math.atan2(oy - L[1], ox - L[0]) - L[2]))) + 90.0}


def spin_map(world: TaskWorld, params: ExecParams, log_writer: Any = None) -> BeliefMap:
    """Spin in place once (the scenario's start-up programme), build the background grid, put the
    robot back at the start and the object in place."""
    poses, scans = [], []
    turned, last = 0.0, world.sim.phys.robot_pose()[2]
    while turned < 2 * math.pi + 0.05 and world.t < 40.0:
        r, bel, lp, tb = world.sense()
        poses.append(lp)
        scans.append(np.asarray(r, np.float64))
        _act(log_writer, world, r, bel, tb, (0.0, 0.4))
        th = world.sim.phys.robot_pose()[2]
        turned += abs(float(wrap_angle(th - last)))
        last = th
    for _ in range(int(round(world.sc.robot.latency / world.dt)) + 2):
        world.act(0.0, 0.0)
    bmap = build_map(poses, scans, world.angles, params.grid_res)
    world.sim.phys.set_robot_pose(world.start)
    return bmap


def _act(log: Any, world: TaskWorld, ranges: np.ndarray, believed: Pose, true_base: Pose,
         cmd: tuple[float, float]) -> tuple[float, float]:
    """Send ``cmd`` (:meth:`TaskWorld.act`: one scan period) and record the step as `opal simulate`
    records a tick: what was sensed at time t (the scan, the believed and true poses, the objects and
    the bumper), all stamped t, and the command sent then. Returns the command as sent."""
    t_ns = int(round(world.t * 1e9))
    if log is not None:
        lp = world.sc.laser
        log.tf(t_ns, believed, world.sim.mount)
        log.truth(t_ns, true_base)
        log.scan(t_ns, lp.angle_min, lp.angle_max, ranges, world.labels)
        world.sim._entity_updates(world.t)
        log.entities(t_ns, world.sim.changed, world.sim.removed)
        world.sim.changed, world.sim.removed = [], []
        log.bumper(t_ns, world.sim.phys.bumper_pressed())
    sent = world.act(*cmd)
    if log is not None:
        log.command(t_ns, sent[0], sent[1], *world.sim.queue.active(t_ns))
    return sent


def run_task(goal: Goal, *, seed: int = 1, object_theta: float = 0.0, law: str = "constant",
             actions: list[Action] | None = None, params: ExecParams | None = None,
             plan_params: PlanParams | None = None, bmap: BeliefMap | None = None,
             mcap: str | Path | None = None, object_pose: tuple[float, float] | None = None,
             hide_object_after: float | None = None) -> RunResult:
    """Run ``goal`` from the tasks start state in closed loop; returns the run's record.

    ``bmap`` reuses a background grid (else the robot spins to build one); ``mcap`` records the
    run (scans, poses, commands, truth, and the plan as /plan log messages);
    ``hide_object_after`` (s, for tests) removes the object from the world then.
    """
    p = params or ExecParams(law=law)
    if p.law != law:
        p = ExecParams(**{**p.__dict__, "law": law})
    world = TaskWorld(seed, object_theta, object_pose)
    if plan_params is None:   # a constant push must start on a line through the goal; a steering law
        plan_params = PlanParams(dir_requirement="line" if law == "constant" else "cone")  # only near it
    planner = Planner(actions if actions is not None else thesis_actions(world.dt), plan_params)
    localiser = None
    if p.localise_model and any(t.percept == "location" for t in goal.terms):
        model, ref = object_model(world.obj.model.name, p, world.sc.laser)
        localiser = ObjectLocaliser(model, ref, world.angles, p)
    logw = None
    if mcap is not None:
        logw = _open_log(mcap, world, goal, law)
    try:
        return _run(goal, world, planner, p, bmap, logw, hide_object_after, localiser)
    finally:
        if logw is not None:
            logw.close()


def _open_log(path: str | Path, world: TaskWorld, goal: Goal, law: str) -> Any:
    from simulator.record import LogWriter

    lp = world.sc.laser
    return _PlanLog(LogWriter(path, laser_meta={"range_min": lp.range_min, "range_max": lp.range_max},
                              metadata={"scenario": world.sc.name, "seed": str(world.sc.seed), "goal": goal.text,
                                        "law": law,
                                        "entities": [{"entity_id": world.obj.entity_id, "label": world.label,
                                                      "name": world.obj.model.name, "kind": "object"}]}))


class _PlanLog:
    """A LogWriter plus a /plan channel of foxglove Log messages (the plan and its steps)."""

    def __init__(self, w: Any) -> None:
        from foxglove.channels import LogChannel

        self.w = w
        self.plan = LogChannel("/plan", context=w._ctx)

    def __getattr__(self, k: str) -> Any:
        return getattr(self.w, k)

    def note(self, t_ns: int, text: str) -> None:
        from foxglove.messages import Log, LogLevel

        from simulator.record import timestamp

        self.plan.log(Log(timestamp=timestamp(t_ns), level=LogLevel.Info, message=text, name="opal.plan"),
                      log_time=t_ns)

    def close(self) -> None:
        self.w.close()


def _finishing(step: PlanStep, goal: Goal, z: dict[str, Any], zp: dict[str, Any], change: dict[str, Any],
               p: ExecParams, pred: Pose) -> tuple[float, float] | None:
    """Once the goal holds, the command that keeps improving on it, or None to stop.

    A scalar action runs on until its scaled command dies out (eq. 6.11 reaches the goal value); a
    dir[f_k] action on a norm goal runs on while its predicted location still nears the centre
    along the heading and is farther than ``finish_fraction`` of the radius from it."""
    if not any(step.term is t for t in goal.terms):
        return None
    c = law_command(step, z, change, p.law, p, pred[2])
    if step.action.direction is not None and step.term.kind == "norm":
        loc = np.asarray(zp["location"], dtype=np.float64)
        d = np.asarray(step.term.center, dtype=np.float64) - loc
        along = float(d[0] * math.cos(pred[2]) + d[1] * math.sin(pred[2]))
        near = float(np.linalg.norm(d)) <= p.finish_fraction * step.term.written_bound
        if along <= 0.005 or near or c[0] <= 0.005:
            return None
        return c
    if abs(c[0]) < 0.02 and abs(c[1]) < 0.04:
        return None
    return c


def working_goal(goal: Goal, p: ExecParams) -> Goal:
    """The goal the executive works on: each norm term on ``location`` moved ``location_margin``
    inside its bound (at most half the radius: ``< r`` becomes ``< r − m``, ``> r`` becomes
    ``> r + m``); the other terms (robot-relative percepts, unaffected by the pose error) unchanged."""
    terms = []
    for t in goal.terms:
        if t.kind == "norm" and t.percept == "location" and p.location_margin > 0.0:
            m = min(p.location_margin, 0.5 * t.bound) if t.upper else p.location_margin
            t = Term(t.percept, t.kind, t.op, t.bound - m if t.upper else t.bound + m, t.center, outer=t.bound)
        terms.append(t)
    return Goal(tuple(terms), goal.text)


def _run(goal: Goal, world: TaskWorld, planner: Planner, p: ExecParams, bmap: BeliefMap | None,
         logw: Any, hide_after: float | None, localiser: ObjectLocaliser | None = None) -> RunResult:
    notes: list[tuple[float, str]] = []

    def note(text: str) -> None:
        notes.append((world.t - t_start if t_start is not None else 0.0, text))
        if logw is not None:
            logw.note(int(round(world.t * 1e9)), text)

    t_start: float | None = None
    planner.check_goal(goal)
    if bmap is None:
        bmap = spin_map(world, p, logw)
    else:
        world.sim.phys.set_robot_pose(world.start)
    world.place_object()
    t_start = world.t
    lat_steps = int(round(world.sc.robot.latency / world.dt))
    issued: list[tuple[float, float]] = []
    mount = world.sim.mount
    contact = world.sc.robot.bumper_front - mount[0]    # range at which the bumper touches (m)
    prev_loc: np.ndarray | None = None
    last_seen = world.t
    traj: list[tuple[float, ...]] = []
    mode: dict[str, Any] = {"kind": None}
    search_s, searches, replans, no_path = 0.0, 0, 0, 0
    progress: dict[str, Any] = {"key": None, "best": math.inf, "since": world.t}
    last_desc = ""
    z: dict[str, Any] = {}
    reason = ""
    success = False
    for t in goal.terms:
        if t.kind == "norm" and t.percept == "location" and t.center is not None:
            cx, cy = t.center[0], t.center[1]
            if not bmap.is_free(cx, cy):
                note(f"goal {t}: ({cx:g}, {cy:g}) is not free space in the map: unreachable")
                return _finish(world, False, f"unreachable: goal location ({cx:g}, {cy:g}) is not free space",
                               t_start, 0.0, 0, {}, traj, notes, 0, p)
    note(f"goal {goal}")
    work = working_goal(goal, p)
    if work != goal:
        note(f"working on {work} (location_margin {p.location_margin:g} m inside the goal)")
    goal = work
    while True:
        if hide_after is not None and world.t - t_start >= hide_after and world.obj.entity_id in world.sim.present:
            world.sim._remove(world.obj)
        ranges, bel, lp, tb = world.sense()
        ox, oy, _ = (world.sim.phys.pose(world.obj.entity_id) if world.obj.entity_id in world.sim.present
                     else (math.nan,) * 3)
        traj.append((world.t - t_start, tb[0], tb[1], ox, oy))
        z = percepts_from_scan(ranges, world.angles, lp, bel, bmap, prev_loc, p)
        if localiser is not None:
            localiser.update(z, ranges, lp)
        seen = math.isfinite(z["distance"])
        if seen:
            prev_loc = np.asarray(z["location"])
            last_seen = world.t
        pending = issued[-lat_steps:] if lat_steps else []
        pred = predict_pose(bel, pending, world.dt)
        cmd = (0.0, 0.0)
        if world.t - t_start > p.time_limit:
            reason = f"time limit {p.time_limit:g} s reached"
            break
        if not seen:
            if world.t - last_seen > p.lost_timeout:
                reason = f"object lost from view for {p.lost_timeout:g} s"
                note(reason)
                break
            if mode.get("kind") == "goto":   # keep going: the object's last location is known
                cmd, arrived = pursue(pred, mode["path"], mode["heading"], p)
                if arrived or world.t - mode["t0"] > mode["budget"]:
                    mode = {"kind": None}
            else:
                mode = {"kind": None}
                turn = 1.0
                if prev_loc is not None:     # turn towards where it was last seen
                    turn = math.copysign(1.0, float(wrap_angle(math.atan2(prev_loc[1] - pred[1], prev_loc[0] - pred[0])
                                                               - pred[2])))
                cmd = (0.0, 0.4 * turn)
        else:
            change = predicted_change(z, bel, pred, mount, contact)
            zp = dict(z)
            for k in ("angle", "distance", "location"):
                zp[k] = np.asarray(z[k]) + np.asarray(change[k]) if k == "location" else z[k] + change[k]
            zp.update(robot_location=np.array(pred[:2]), robot_theta=float(pred[2]),
                      robot_heading=np.array([math.cos(pred[2]), math.sin(pred[2])]))
            finishing = False
            # on the way to a searched pose the object lies still: judging it at every scan would stop
            # at the first look whose pose error favours the goal; it is judged on arrival instead
            judge = mode.get("kind") != "goto" or p.judge_en_route
            verify = (judge and goal.holds(z) and goal.holds(zp) and localiser is not None
                      and not localiser.fresh)
            if verify and not localiser.update(z, ranges, lp, force=True):
                # the location is judged on a scan localised on its own, not on the offset carried
                # over from an earlier view: turn the object fully into view and judge again
                mode = {"kind": None} if mode.get("kind") == "goto" else mode
                e = float(z["angle"]) - 90.0
                cmd = (0.0, 0.4 * math.copysign(min(1.0, abs(e) / 30.0), e))
                cmd = _act(logw, world, ranges, bel, tb, cmd)
                issued.append(cmd)
                continue
            if verify:
                zp["location"] = np.asarray(z["location"]) + np.asarray(change["location"])
            if judge and goal.holds(z) and goal.holds(zp):
                c = _finishing(mode["step"], goal, z, zp, change, p, pred) if mode.get("kind") == "act" else None
                # a turn still queued while the bumper touches the object sweeps it (the prediction
                # only carries it forward): hold still until the queue is clear, then judge again
                sweeping = (float(z["distance"]) <= contact + p.contact_slack
                            and abs(sum(w for _, w in pending)) * world.dt > math.radians(p.sweep_tolerance))
                if c is None and not sweeping:
                    success = True
                    note("goal achieved")
                    break
                cmd, finishing = (c if c is not None else (0.0, 0.0)), True
            if mode.get("kind") == "goto" and not finishing:
                cmd, arrived = pursue(pred, mode["path"], mode["heading"], p)
                if arrived:   # the planner decides on the predicted percepts: no need to wait
                    note("reached the searched pose")
                    mode = {"kind": None}
                elif world.t - mode["t0"] > mode["budget"]:
                    note("go-to-pose timed out; re-planning")
                    mode = {"kind": None}
            if mode.get("kind") != "goto" and not finishing:
                dec: Decision = planner.decide(goal, zp)
                desc = dec.describe()
                if desc != last_desc:
                    note(desc)
                    last_desc = desc
                if dec.kind == "fail":
                    reason = dec.reason
                    break
                if dec.kind == "done":
                    cmd = (0.0, 0.0)
                elif dec.kind == "pose":
                    step = dec.steps[0]
                    replans += 1
                    if replans > p.max_replans:
                        reason = f"gave up after {p.max_replans} pose searches"
                        break
                    res, path = _search_and_path(step, zp, pred, bmap, planner, p, world)
                    search_s += res.wall_s
                    searches += 1
                    note(f"pose search: {res.evaluations} observations, error {res.error:.3f}, "
                         f"pose ({res.pose[0]:.2f}, {res.pose[1]:.2f}, {math.degrees(res.pose[2]):.0f}°)"
                         + ("" if path else ": no path"))
                    if path is None:
                        no_path += 1
                        if no_path > 3:
                            reason = "no reachable pose satisfies the context of " + str(step)
                            break
                        cmd = (-0.1, 0.0)
                    else:
                        no_path = 0
                        d_path = sum(math.dist(a, b) for a, b in zip(path[:-1], path[1:]))
                        mode = {"kind": "goto", "path": path, "heading": res.pose[2], "t0": world.t,
                                "budget": 20.0 + 2.0 * d_path / 0.2}
                        cmd, _ = pursue(pred, path, res.pose[2], p)
                else:
                    step = dec.steps[0]
                    mode = {"kind": "act", "step": step}
                    key = (step.action.filter, step.action.behaviour, str(step.term))
                    m = step.term.violation(planner.evaluate(z, step.action, step.term))
                    if progress["key"] != key:
                        progress = {"key": key, "best": m, "since": world.t}
                    elif m < progress["best"] - 1e-3:
                        progress["best"], progress["since"] = m, world.t
                    elif world.t - progress["since"] > p.progress_window + world.sc.robot.latency:
                        note(f"no progress on {step}; blocking it and re-planning")
                        planner.blocked.add(planner.actions.index(step.action))
                        progress = {"key": None, "best": math.inf, "since": world.t}
                    cmd = law_command(step, z, change, p.law, p, pred[2])
                    if step.action.direction is None and step.action.filter == "location":
                        cmd = (0.0, 0.0)
        cmd = _act(logw, world, ranges, bel, tb, cmd)
        issued.append(cmd)
    t_done = world.t
    truth_done = world.truth() if world.obj.entity_id in world.sim.present else {}
    # let the pipeline drain (the commands still queued behind the latency run now), then measure at
    # rest; the last step in which the robot or the object moved ends the time to rest
    final_z = z
    t_rest, before = t_done, _motion_state(world)
    for _ in range(int(round(p.settle / world.dt))):
        ranges, bel, lp, tb = world.sense()
        zz = percepts_from_scan(ranges, world.angles, lp, bel, bmap, prev_loc, p)
        if localiser is not None:
            localiser.update(zz, ranges, lp)
        if math.isfinite(zz["distance"]):
            final_z = zz
        _act(logw, world, ranges, bel, tb, (0.0, 0.0))     # recorded: success and accuracy are judged here
        after = _motion_state(world)
        if np.max(np.abs(after - before), initial=0.0) > REST_TOLERANCE:
            t_rest = world.t
        before = after
    final = {k: float(final_z[k]) for k in ("distance", "angle") if k in final_z}
    if "location" in final_z:
        final["location_x"], final["location_y"] = (float(v) for v in final_z["location"])
    res = _finish(world, success, reason, t_start, search_s, searches, final, traj, notes, replans, p)
    res.time_s = t_done - t_start
    res.time_rest_s = t_rest - t_start
    res.at_rest = t_rest < world.t - 0.5 * world.dt
    res.truth_at_done = truth_done
    if localiser is not None:
        res.localise_s, res.localisations = localiser.wall_s, localiser.fixes
    return res


REST_TOLERANCE = 1e-4
"""m or rad: a step of one scan period that moves the robot's or the object's true pose by more than
this is motion (the time to rest ends after the last such step)."""


def _motion_state(world: TaskWorld) -> np.ndarray:
    """The robot's and (when present) the object's true poses, for telling motion from rest."""
    poses = [world.sim.phys.robot_pose()]
    if world.obj.entity_id in world.sim.present:
        poses.append(world.sim.phys.pose(world.obj.entity_id))
    return np.asarray(poses, dtype=np.float64).reshape(-1)


def pending_motion(pending: list[tuple[float, float]]) -> bool:
    return any(abs(v) > 1e-6 or abs(w) > 1e-6 for v, w in pending)


def _finish(world: TaskWorld, success: bool, reason: str, t_start: float | None, search_s: float, searches: int,
            final: dict[str, float], traj: list[tuple[float, ...]], notes: list[tuple[float, str]], replans: int,
            p: ExecParams) -> RunResult:
    truth = world.truth() if world.obj.entity_id in world.sim.present else {}
    return RunResult(success, reason, world.t - (t_start or 0.0), search_s, searches, final, truth,
                     np.array(traj, dtype=np.float64).reshape(-1, 5), notes, replans)


def _search_and_path(step: PlanStep, z: dict[str, Any], start: Pose, bmap: BeliefMap, planner: Planner,
                     p: ExecParams, world: TaskWorld) -> tuple[Any, list[tuple[float, float]] | None]:
    """Pose search with simulated observations of the believed world, then a path there.

    ``z`` and ``start`` are the percepts and pose predicted for when the next command takes effect.
    A pose within ``near_pose`` is driven to directly; a farther one by A* to a pre-pose behind it
    (avoiding the object), then straight in along its heading."""
    loc = np.asarray(z["location"], dtype=np.float64)
    sim = make_observer(bmap, loc, p.object_radius, world.sim.mount, world.angles)
    # calibrate the simulated observations on the real ones at the start pose: the object is not
    # the disc the simulation draws, so distance and angle get the offset measured here
    z0 = sim(start)
    corr = {k: float(z[k]) - float(z0[k]) for k in ("distance", "angle")
            if math.isfinite(float(z.get(k, math.nan))) and math.isfinite(float(z0[k]))}

    def obs(pose: Pose) -> dict[str, Any]:
        zz = sim(pose)
        for k, c in corr.items():
            zz[k] = zz[k] + c
        return zz

    def derive(zz: dict[str, Any]) -> dict[str, Any]:
        return planner.evaluate(zz, step.action, step.term)

    def collision(pose: Pose) -> float:
        gap = math.hypot(pose[0] - loc[0], pose[1] - loc[1]) - (p.object_radius + 0.2)
        over = max(0.0, -gap)
        if bmap.occupied(np.array([pose[0]]), np.array([pose[1]]))[0]:
            over += 0.3
        return over

    res = search_pose(step.search_terms, obs, start, around=loc, collision=collision, params=planner.params,
                      rng=np.random.default_rng(int(world.t * 1000) % 2**31), derive=derive)
    gx, gy, gth = res.pose
    if math.hypot(gx - start[0], gy - start[1]) <= p.near_pose:
        return res, [(float(start[0]), float(start[1])), (gx, gy)]
    pre = (gx - 0.35 * math.cos(gth), gy - 0.35 * math.sin(gth))
    path = astar(bmap, start[:2], pre, p.path_res, p.clearance, [(float(loc[0]), float(loc[1]), p.object_radius)])
    if path is None:
        return res, None
    return res, path + [(gx, gy)]


def make_observer(bmap: BeliefMap, loc: np.ndarray, radius: float, mount: Pose, angles: np.ndarray) -> Any:
    """The observation function of the pose search: ray-cast the believed world (background cells
    and the object as a disc of ``radius`` at ``loc``) from a robot pose and compute the percepts."""
    z2 = np.zeros((0, 2))
    obj = Shapes(z2, z2, np.zeros(0, np.int32), np.array([loc]), np.array([radius]), np.array([1], np.int32))
    near = np.hypot(bmap.shapes.circ_c[:, 0] - loc[0], bmap.shapes.circ_c[:, 1] - loc[1]) < 3.0
    bg = Shapes(z2, z2, np.zeros(0, np.int32), bmap.shapes.circ_c[near], bmap.shapes.circ_r[near],
                bmap.shapes.circ_id[near])
    world_shapes = Shapes.concat([bg, obj])

    def observe(pose: Pose) -> dict[str, Any]:
        L = compose(pose, mount)
        d, ids = cast(L[:2], angles + L[2], world_shapes, 8.0)
        on = np.flatnonzero(ids == 1)
        z: dict[str, Any] = {"robot_location": np.array(pose[:2]), "robot_theta": pose[2],
                             "robot_heading": np.array([math.cos(pose[2]), math.sin(pose[2])]), "location": loc}
        if len(on) == 0:
            z.update(distance=math.nan, angle=math.nan)
        else:
            z.update(distance=float(d[on].min()), angle=float(on.mean()))
        return z

    return observe


def result_json(r: RunResult) -> str:
    return json.dumps({"success": r.success_robot, "reason": r.reason, "time_s": r.time_s,
                       "search_s": r.search_s, "final": r.final, "truth": r.truth}, default=float)


__all__ = ["ExecParams", "LAWS", "RunResult", "run_task", "working_goal", "percepts_from_scan", "build_map",
           "astar", "pursue", "make_observer", "TaskWorld", "spin_map", "time"]
