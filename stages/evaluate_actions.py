"""The ``actions`` section of ``opal evaluate``: actions learned from babbling logs beside the thesis's
Fig. 6.2 and Table 6.3 (thesis §6.5, §6.7.2).

Registered in :data:`stages.evaluate.SECTIONS` when :mod:`stages.evaluate` is imported.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .artifacts import atomic_path, make_folder, write_results_json
from .errors import InputError
from .evaluate import check_simulated, section, section_folders  # noqa: F401

# ---------------------------------------------------------------------------------------------
# the actions section (thesis §6.5, Fig. 6.2, §6.7.2 Table 6.3)

ACTION_NAMES = {("angle", "inc"): "I", ("angle", "dec"): "II", ("distance", "inc"): "III",
                ("distance", "dec"): "IV", ("location", "dir"): "V"}
"""The five actions of Fig. 6.2 by (filter, behaviour kind)."""

THESIS_FIG_6_2 = {
    "I": ("⟨angle, inc, δ > 12⟩", "∅", "(0.0 m/s, -0.4 rad/s)", "73 %"),
    "II": ("⟨angle, dec, -δ > 12⟩", "∅", "(0.0 m/s, 0.4 rad/s)", "74 %"),
    "III": ("⟨distance, inc, δ > .19⟩", "∅", "(-0.2 m/s, 0.0 rad/s)", "69 %"),
    "IV": ("⟨distance, dec, -δ > .19⟩", "(distance ≥ 0.43) ∧ (angle ≤ 132) ∧ (angle ≥ 69)", "(0.2 m/s, 0.0 rad/s)",
           "61 %"),
    "V": ("⟨location, dir[robot-heading], ‖δ‖ > .21 ∧ ε' = .13⟩", "(distance ≤ 0.22) ∧ (angle ≥ 68) ∧ (angle ≤ 103)",
          "(0.2 m/s, 0.0 rad/s)", "65 %"),
}
THESIS_EPSILON = {("angle", "inc"): 12.0, ("angle", "dec"): 12.0, ("distance", "inc"): 0.19,
                  ("distance", "dec"): 0.19, ("location", "dir"): 0.21}
"""Fig. 6.2's minimum effects (°, m; for location ‖δ‖), for the diagnosis that learns with them instead
of the Parzen ε."""
THESIS_TABLE_6_3 = {"u": "YYYYY", "u_no_repeatability": "NYYNN", "f_measure": "NYNNN", "accuracy": "NNNNN",
                    "weighted_accuracy": "YYYYN"}

# What the simulator knows makes each effect possible (the experimenter's knowledge of §6.7.2).
SIM_LASER_TO_BUMPER = 0.14  # m: bumper front face at x = 0.24 m of the base, laser at x = 0.10 m
SIM_PUSH_HALF_ANGLE = 27.0  # deg: object centre (≈0.30 m from the laser at contact) within the 0.30 m bumper


PROBE_BEARINGS_DEG = tuple(range(0, 85, 5))
PROBE_HEADINGS = 8
"""Object headings per probed bearing, evenly over [0, π): every heading the probes' objects can show (the
catalogue's rounded rectangles and discs repeat every half turn). Over [0, π/2) (four headings, as first
written) the probes missed the mirror images of the headings they tried, which a bearing of the same sign
does not give."""


@functools.lru_cache(maxsize=4)
def push_probe(obj: str = "recycle-bin", v: float = 0.2, step_s: float = 1.0
               ) -> tuple[tuple[int, float, float], ...]:
    """What the simulator's physics does to ``obj`` touching the robot at each bearing (from the laser,
    of the object's centre; 0 = ahead) when the robot drives ``v`` straight for one step: rows
    ``(bearing°, median ‖δ‖ m, median cos(δ, heading))`` over ``PROBE_HEADINGS`` object headings.

    The object is set down on the ray at the bearing, 5 mm beyond the nearest point where it overlaps
    the robot (disc and bumper), then the pymunk world of the simulator is stepped. Symmetric in the
    bearing's sign (the robot is). This is the experimenter's knowledge behind V's required angles.
    """
    from simulator.catalogue import load_catalogue
    from simulator.laser import LaserParams
    from simulator.robot import RobotParams

    model = load_catalogue()[obj]
    rp, lx = RobotParams(), LaserParams().mount_x
    rows = []
    for b_deg in PROBE_BEARINGS_DEG:
        b = math.radians(b_deg)
        ns, cs = [], []
        for th in np.linspace(0.0, math.pi, PROBE_HEADINGS, endpoint=False):
            for r in np.arange(0.05, 1.0, 0.005):
                w, overlaps = _placed((rp, lx, model), float(r), b, float(th))
                if not overlaps:
                    break
            p0 = np.array(w.pose(1)[:2])
            w.set_robot_velocity(v, 0.0)
            w.step(int(round(step_s * 120)))
            d = np.array(w.pose(1)[:2]) - p0
            n = float(np.linalg.norm(d))
            ns.append(n)
            cs.append(float(d[0] / n) if n > 1e-9 else -1.0)
        rows.append((b_deg, float(np.median(ns)), float(np.median(cs))))
    return tuple(rows)


TRIAL_BEARINGS_DEG = tuple(range(-60, 61, 10))
TRIAL_GAPS = (0.005, 0.05, 0.10, 0.15)
"""Where :func:`heading_trial` sets the object down: its centre's bearing from the laser (deg) and the free
space between it and the robot's disc and bumper (m), at :data:`PROBE_HEADINGS` headings each."""


def _placed(w_args: tuple[Any, ...], r: float, bearing: float, heading: float) -> tuple[Any, bool]:
    """A fresh pymunk world of the simulator with the robot at the origin and ``obj`` at ``heading``,
    its centre ``r`` m from the laser along ``bearing`` rad; and whether the object overlaps the robot
    (disc and bumper). ``w_args``: (RobotParams, the laser's mount x, the catalogue model)."""
    from simulator.physics import PhysicsWorld

    rp, lx, model = w_args
    w = PhysicsWorld(dt=1 / 120)
    w.add_robot(rp, (0.0, 0.0, 0.0))
    before = set(w.space.shapes)
    w.add_object(1, list(model.parts), model.mass, model.friction,
                 (lx + r * math.cos(bearing), r * math.sin(bearing), heading))
    return w, any(w.space.shape_query(sh) for sh in w.space.shapes if sh not in before)


def _contact_range(w_args: tuple[Any, ...], bearing: float, heading: float) -> float:
    """The least range (m, from the laser, along ``bearing`` rad) at which ``obj`` at ``heading`` clears
    the robot (disc and bumper), to 1 mm, by bisection over fresh worlds (:func:`_placed`)."""
    lo, hi = 0.0, 1.5
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _placed(w_args, mid, bearing, heading)[1] else (lo, mid)
    return hi


def heading_trial(action: Any, obj: str = "recycle-bin", step_s: float = 1.0) -> dict[str, Any]:
    """Evidence whether a learned heading action works: ``action`` (``heading``, ``dir[robot_heading]``)
    executed for one step of ``step_s`` in the simulator's physics from every placement of ``obj`` that
    meets its context (ours; §6.5 gives no such test).

    The object is set down at :data:`TRIAL_BEARINGS_DEG` × :data:`TRIAL_GAPS` × :data:`PROBE_HEADINGS`
    headings before the robot (at the origin, heading 0). distance(τ) and angle(τ) are read from the
    simulator's laser without noise (eq. 6.13–6.14); a placement is in the context when every constraint
    on those holds (constraints on other variables, such as the distractor robot_theta, which the physics
    does not depend on, are listed in ``unchecked``).
    Then the control law's command runs for one step and heading(τ) is the body's true heading (the
    model frame's x axis; the best a localiser could report): the effect holds when ‖δ‖ > ε and
    cos(δ, robot-heading) > 1 − ε'. Returns placements, in_context, succeeded, rate (None if no
    placement is in the context), turned (in the context, rotated by more than ε's angle either way),
    median_turn_deg (|rotation| in the context) and unchecked.
    """
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams
    from simulator.physics import PhysicsWorld
    from simulator.robot import RobotParams

    if action.filter != "heading" or action.direction != "robot_heading":
        raise InputError(f"heading trial: {action.filter} {action.behaviour} is not a heading action "
                         "in the robot's heading")
    model = load_catalogue()[obj]
    rp, lp = RobotParams(), LaserParams()
    laser, rng = Laser(lp), np.random.default_rng(0)
    checked = {"distance", "angle"}
    unchecked = sorted({c.variable for c in action.context} - checked)
    ctx = [c for c in action.context if c.variable in checked]
    v, w_cmd = (tuple(action.control) + (0.0, 0.0))[:2]
    eps, cos_min = float(action.epsilon), 1.0 - float(action.epsilon_prime or 0.0)
    turn_eps = math.degrees(2.0 * math.asin(min(1.0, eps / 2.0)))   # ‖δ‖ of a unit vector turned by φ: 2 sin(φ/2)
    n = n_in = n_ok = n_turned = 0
    turns: list[float] = []
    for b_deg in TRIAL_BEARINGS_DEG:
        b = math.radians(b_deg)
        for th in np.linspace(0.0, math.pi, PROBE_HEADINGS, endpoint=False):
            r0 = _contact_range((rp, lp.mount_x, model), b, float(th))
            for gap in TRIAL_GAPS:
                n += 1
                pose0 = (lp.mount_x + (r0 + gap) * math.cos(b), (r0 + gap) * math.sin(b), float(th))
                _, lab, true = laser.scan((lp.mount_x, 0.0, 0.0), model.shapes(pose0, 1), rng)
                hit = np.flatnonzero((lab == 1) & np.isfinite(true))
                if not hit.size:
                    continue
                z = {"distance": float(true[hit].min()),
                     "angle": 90.0 + math.degrees(lp.angle_min + float(hit.mean()) * lp.angle_increment)}
                if not all(bool(c.holds(np.array([z[c.variable]]))[0]) for c in ctx):
                    continue
                n_in += 1
                world = PhysicsWorld(dt=1 / 120)
                world.add_robot(rp, (0.0, 0.0, 0.0))
                world.add_object(1, list(model.parts), model.mass, model.friction, pose0)
                world.set_robot_velocity(float(v), float(w_cmd))
                world.step(int(round(step_s * 120)))
                th1 = float(world.pose(1)[2])
                d = np.array([math.cos(th1) - math.cos(th), math.sin(th1) - math.sin(th)])
                norm = float(np.linalg.norm(d))
                turn = abs(math.degrees(math.atan2(math.sin(th1 - th), math.cos(th1 - th))))
                turns.append(turn)
                n_turned += turn > turn_eps
                n_ok += bool(norm > eps and d[0] / norm > cos_min)     # the robot's heading is the x axis
    return {"placements": n, "in_context": n_in, "succeeded": int(n_ok), "rate": n_ok / n_in if n_in else None,
            "turned": int(n_turned), "median_turn_deg": float(np.median(turns)) if turns else None,
            "unchecked": unchecked}


APPROACH_DISTANCES = (0.5, 0.75, 1.0, 1.5)


@functools.lru_cache(maxsize=4)
def approach_probe(obj: str = "recycle-bin", v: float = 0.2, step_s: float = 1.0
                   ) -> tuple[tuple[int, float], ...]:
    """What one straight step at ``v`` does to distance(τ) of ``obj`` standing free ahead of the robot:
    rows ``(bearing°, median −δ m)`` over the object's centre at ``APPROACH_DISTANCES`` m from the
    laser and ``PROBE_HEADINGS`` object headings. −δ is the change of the least exact range over the
    beams that hit the object (eq. 6.14) between the simulator's laser before and after the step; the
    robot's motion is the simulator's physics (acceleration included). The experimenter's knowledge
    behind IV's required angles (the bearing beyond which the approach cannot close the distance by ε)."""
    from simulator.catalogue import load_catalogue
    from simulator.laser import Laser, LaserParams
    from simulator.physics import PhysicsWorld
    from simulator.robot import RobotParams

    model = load_catalogue()[obj]
    rp, lp = RobotParams(), LaserParams()
    w = PhysicsWorld(dt=1 / 120)
    w.add_robot(rp, (0.0, 0.0, 0.0))
    w.set_robot_velocity(v, 0.0)
    w.step(int(round(step_s * 120)))
    x1, y1, th1 = w.robot_pose()
    laser = Laser(lp)
    rng = np.random.default_rng(0)
    poses = [(lp.mount_x, 0.0, 0.0), (x1 + lp.mount_x * math.cos(th1), y1 + lp.mount_x * math.sin(th1), th1)]
    rows = []
    for b_deg in PROBE_BEARINGS_DEG:
        b = math.radians(b_deg)
        out = []
        for d in APPROACH_DISTANCES:
            for th in np.linspace(0.0, math.pi, PROBE_HEADINGS, endpoint=False):
                shapes = model.shapes((lp.mount_x + d * math.cos(b), d * math.sin(b), float(th)), 1)
                near = []
                for pose in poses:
                    _, lab, true = laser.scan(pose, shapes, rng)
                    hit = (lab == 1) & np.isfinite(true)
                    near.append(float(true[hit].min()) if hit.any() else math.nan)
                out.append(near[0] - near[1])
        rows.append((b_deg, float(np.nanmedian(out)) if np.isfinite(out).any() else math.nan))
    return tuple(rows)


def _half_angle(probe: Sequence[tuple[Any, ...]], ok: Any) -> float:
    """The largest probed bearing (deg, the rows' first column, ascending) up to which every row
    satisfies ``ok(row)``; 0 if not even the first does."""
    half = 0.0
    for row in probe:
        if not ok(row):
            break
        half = float(row[0])
    return half


def approach_half_angle(epsilon: float, probe: Sequence[tuple[int, float]]) -> float:
    """The largest bearing (deg) up to which the probed approach (median) closes distance(τ) by more
    than ``epsilon`` in one step; 0 if not even straight ahead."""
    return _half_angle(probe, lambda r: r[1] > epsilon)


def push_half_angle(epsilon: float, epsilon_prime: float, probe: Sequence[tuple[int, float, float]]) -> float:
    """The largest bearing (deg) up to which the probed push (median over headings) gives q_dir
    (‖δ‖ > ε, cos > 1 − ε'); 0 if not even a push straight ahead does."""
    return _half_angle(probe, lambda r: r[1] > epsilon and r[2] > 1.0 - epsilon_prime)


def simulator_adequacy(epsilon_distance: float, v: float = 0.2, step_s: float = 1.0,
                       push: tuple[float, float] | None = None) -> dict[tuple[str, str], Any]:
    """Adequacy specs for actions I–V from the simulated robot (ours; cf. THESIS_ADEQUACY).

    IV (approach): the object must be ahead within the bearing at which driving ``v`` for one step
    closes the distance by more than ε (:func:`approach_probe`, :func:`approach_half_angle`: the
    simulator's laser and robot, the object free at 0.5–1.5 m), and farther than the bumper plus ε.
    V (push): the object must touch the bumper: distance ≤ laser-to-bumper + 0.11 m (0.25 m),
    and lie within the half-angle at which the simulator's physics pushes it along the heading by more
    than the action's ε within its ε' (``push`` = (ε, ε') of the learned V: :func:`push_probe`,
    :func:`push_half_angle`; without it, the bumper's ±27°). Tolerances: 20° on angles, 0.15 m (IV) /
    0.1 m (V) on distances.
    """
    from .learn_actions import AdequacySpec, Requirement

    irr = frozenset({"robot_theta", "object_theta"})
    push_half = (SIM_PUSH_HALF_ANGLE if push is None
                 else push_half_angle(push[0], push[1], push_probe(v=v, step_s=step_s)))
    half = approach_half_angle(epsilon_distance, approach_probe(v=v, step_s=step_s))
    return {
        ("angle", "inc"): AdequacySpec(irrelevant=irr, control="turn_cw"),
        ("angle", "dec"): AdequacySpec(irrelevant=irr, control="turn_ccw"),
        ("distance", "inc"): AdequacySpec(irrelevant=irr, control="backward"),
        ("distance", "dec"): AdequacySpec(
            required=(Requirement("distance", ">=", SIM_LASER_TO_BUMPER + epsilon_distance, 0.15),
                      Requirement("angle", ">=", 90.0 - half, 20.0), Requirement("angle", "<=", 90.0 + half, 20.0)),
            irrelevant=irr, control="forward"),
        ("location", "dir[robot_heading]"): AdequacySpec(
            required=(Requirement("distance", "<=", 0.25, 0.1), Requirement("angle", ">=", 90 - push_half, 20.0),
                      Requirement("angle", "<=", 90 + push_half, 20.0)),
            irrelevant=irr, control="forward"),
    }


def _step_diagnosis(table: Any, seq: Any) -> dict[str, float]:
    """What one learning step is made of (the measurements behind the thresholds' report): the step
    length (s), the robot's displacement per step while driving (|v| = 0.2 m/s), the distance change per
    step driving straight forward (v > 0, ω = 0; median of −δ), the robot's turn per step while turning
    (deg), and the Parzen ε of distance dec and angle inc as fractions of those full-step changes."""
    from .learn_actions import ActionLearningParams, deltas, parzen_threshold

    t_ns = table["time_ns"].to_numpy()
    seg = table["segment"].to_numpy()
    same = seg[1:] == seg[:-1]
    step = float(np.median(np.diff(t_ns)[same]) / 1e9) if same.any() else math.nan
    v, w = seq.motor[:, 0], seq.motor[:, 1]
    t, d = deltas(seq, "robot_location")
    drive = np.abs(v[t]) > 0
    robot_step = float(np.median(np.linalg.norm(d[drive], axis=1))) if drive.any() else math.nan
    t, th = deltas(seq, "robot_theta")
    turn = np.abs(w[t]) > 0
    turn_step = float(np.degrees(np.median(np.abs(th[turn])))) if turn.any() else math.nan
    t, dd = deltas(seq, "distance")
    fwd = (v[t] > 0) & (w[t] == 0)
    approach = float(np.median(-dd[fwd])) if fwd.any() else math.nan
    p = ActionLearningParams()
    e_d = parzen_threshold(-dd, p).epsilon if dd.size else math.nan
    t, da = deltas(seq, "angle")
    e_a = parzen_threshold(da, p).epsilon if da.size else math.nan
    return {"step_s": step, "robot_step_m": robot_step, "turn_step_deg": turn_step, "approach_step_m": approach,
            "eps_distance_over_robot_step": e_d / robot_step if robot_step else math.nan,
            "eps_angle_over_turn_step": e_a / turn_step if turn_step else math.nan}


LITERAL_MINIMUM = {"parzen_min_mode_mass": 0.0, "parzen_min_depth": 0.0}
"""§6.4's "first local minimum above zero" as such: every local minimum ends the valley (a diagnosis)."""
THRESHOLD_VARIANTS = (("ours (Silverman h, first valley)", {}),
                      ("Scott h", {"parzen_bandwidth_rule": "scott"}),
                      ("2 × h", {"parzen_bandwidth_scale": 2.0}),
                      ("4 × h", {"parzen_bandwidth_scale": 4.0}),
                      ("Silverman h, the first local minimum as such (no mass or depth test)", LITERAL_MINIMUM))


def _threshold_variants(seq: Any) -> dict[str, float]:
    """Diagnosis of §6.4's threshold on one log: ε of angle inc, distance dec and location ‖δ‖ under
    other kernel widths and the first local minimum as such (:data:`THRESHOLD_VARIANTS`) and under
    the one-σ fallback alone (mean + σ),
    so the report can say which reading, if any, gives the thesis's figures."""
    from .learn_actions import ActionLearningParams, deltas, parzen_threshold

    out: dict[str, float] = {}
    for name, f, sign in (("angle", "angle", 1.0), ("distance", "distance", -1.0), ("location", "location", 0.0)):
        _, d = deltas(seq, f)
        x = np.linalg.norm(d, axis=1) if d.ndim == 2 else sign * d
        x = x[np.isfinite(x)]
        if x.size < 2:
            continue
        for k, (_, kw) in enumerate(THRESHOLD_VARIANTS):
            thr = parzen_threshold(x, ActionLearningParams(**kw))
            out[f"eps_{name}_variant{k}"] = thr.epsilon
            out[f"eps_{name}_variant{k}_rule"] = thr.rule
        out[f"eps_{name}_sigma"] = max(0.0, float(x.mean() + x.std(ddof=1)))
    return out


def _babbling_hold(log: Path) -> float:
    """The babbling hold (s) of a simulated log, from its ``opal`` metadata (NaN if absent)."""
    from .filters import babbling_params

    try:
        return float(babbling_params(log).get("hold", math.nan))
    except (InputError, TypeError, ValueError):  # a diagnostic only
        return math.nan


def _thresholds_per_hold(table: Any, every_s: float = 2.0) -> dict[str, float]:
    """Counterfactual (a diagnosis, not the figure judged): the Parzen ε of angle inc, distance dec and
    location ‖δ‖ when the same log is sampled once every ``every_s`` s instead of once per second: the
    steps of the 1 s table that fall on a multiple of ``every_s`` from their trial's start (the same
    scans such a sampling would take), so no percept is computed twice."""
    from .filters import percept_sequence
    from .learn_actions import ActionLearningParams, deltas, parzen_threshold

    hold = every_s
    if table.num_rows == 0:
        return {}
    t = table["time_ns"].to_numpy()
    seg = table["segment"].to_numpy()
    first = np.r_[True, seg[1:] != seg[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(t.size), 0))
    hold_ns = int(round(hold * 1e9))
    keep = ((t - t[start]) % hold_ns) == 0
    seq = percept_sequence(table.filter(pa.array(keep)))
    p = ActionLearningParams()
    out = {}
    for name, f, sign in (("angle", "angle", 1.0), ("distance", "distance", -1.0), ("location", "location", 0.0)):
        _, d = deltas(seq, f)
        x = np.linalg.norm(d, axis=1) if d.ndim == 2 else sign * d
        out[f"eps_{name}_per_2s"] = parzen_threshold(x, p).epsilon if x.size else math.nan
    return out


def _repeat_failures(seq: Any, action: Any) -> tuple[int, int, int]:
    """For a learned action on its log: (steps in its context, those whose next percept leaves the
    context, those of them under a turning command ω ≠ 0), eq. 6.8's repeatability broken down."""
    from .learn_actions import constraint_mask, examples

    ex = examples(seq, action.filter, 0, True)
    n = ex.t.size
    c = constraint_mask(action.context, ex.xt, n) & constraint_mask(action.motor, ex.u, n)
    out = c & ~(constraint_mask(action.context, ex.xn, n) & ex.next_ok())
    turning = np.abs(ex.u.get("omega", np.zeros(n))) > 0
    return int(c.sum()), int(out.sum()), int((out & turning).sum())


def required_value(spec: Any, variable: str, op: str) -> float:
    """The value of the constraint ``variable op value`` an adequacy spec requires."""
    return next(r.value for r in spec.required if r.variable == variable and r.op == op)


def required_window(spec: Any) -> tuple[float, float]:
    """The angle window ``(lo, hi)`` an adequacy spec requires (V's, IV's)."""
    return required_value(spec, "angle", ">="), required_value(spec, "angle", "<=")


def push_window_evidence(seq: Any, action: Any, spec: Any) -> dict[str, int]:
    """What V's data hold for the angle window ``spec`` requires (:func:`simulator_adequacy`).

    The examples in the action's context but for its angle constraints, and in its motor set, inside
    the window and outside it, with how many fail q_mag (‖δ‖ > ε: the labels the search sees, §6.4) and
    how many fail the action's q_dir (its effect): an angle bound can raise the search's utility only
    by taking out examples that fail q_mag. And the steps that drove within the motor set with the
    object within the required distance but outside the window, with how many had no location (⊥:
    no example at all). Keys: ``inside``, ``inside_failing_mag``, ``inside_failing_dir``, ``outside``,
    ``outside_failing_mag``, ``outside_failing_dir``, ``outside_steps``, ``outside_steps_unlocalised``."""
    from .learn_actions import behaviour_labels, constraint_mask, examples

    lo, hi = required_window(spec)
    d_max = required_value(spec, "distance", "<=")
    ex = examples(seq, action.filter, 0, True)
    n = ex.t.size
    fail_mag = ~behaviour_labels(seq, ex, "mag", action.epsilon, None)
    fail_dir = ~behaviour_labels(seq, ex, action.behaviour, action.epsilon, action.epsilon_prime)
    c = (constraint_mask([k for k in action.context if k.variable != "angle"], ex.xt, n)
         & constraint_mask(action.motor, ex.u, n))
    ang = ex.xt["angle"]
    win = (ang >= lo) & (ang <= hi)
    ins, out = c & win, c & ~win
    a_all = seq.scalars["angle"]
    drove = constraint_mask(action.motor, {m: seq.motor[:, i] for i, m in enumerate(seq.motor_names)}, a_all.size)
    with np.errstate(invalid="ignore"):
        steps = drove & (seq.scalars["distance"] <= d_max) & ((a_all < lo) | (a_all > hi))
    loc = seq.values(action.filter)
    unloc = ~np.all(np.isfinite(loc), axis=1) if loc.ndim == 2 else ~np.isfinite(loc)
    return {"inside": int(ins.sum()), "inside_failing_mag": int((ins & fail_mag).sum()),
            "inside_failing_dir": int((ins & fail_dir).sum()), "outside": int(out.sum()),
            "outside_failing_mag": int((out & fail_mag).sum()), "outside_failing_dir": int((out & fail_dir).sum()),
            "outside_steps": int(steps.sum()), "outside_steps_unlocalised": int((steps & unloc).sum())}


WINDOW_VARIANTS = ("learned", "no_angle", "lower", "upper", "window")
"""The contexts :func:`window_counts` scores: the action's as learned; without its angle constraints; with
the required window's lower bound, its upper bound, or both in their place."""


def search_labels(seq: Any, action: Any) -> tuple[Any, np.ndarray]:
    """The examples of ``action``'s filter and their labels as the search sees them (§6.4): a scalar
    filter's own q at the action's ε, a vector filter's q_mag."""
    from .learn_actions import behaviour_labels, examples

    ex = examples(seq, action.filter, 0, True)
    vector = action.epsilon_prime is not None or action.behaviour.startswith("dir")
    return ex, behaviour_labels(seq, ex, "mag" if vector else action.behaviour, action.epsilon, None)


def window_counts(seq: Any, action: Any, spec: Any) -> dict[str, Any]:
    """The support (:class:`~stages.learn_actions.Counts`) of IV's or V's rule as the search scores it
    (§6.4: a scalar filter's own labels, a vector filter's q_mag at the action's ε) for each context of
    :data:`WINDOW_VARIANTS`, the motor constraints as learned. The greedy search adds one bound a round,
    so it reaches the window only if one of its bounds alone raises the utility."""
    from .learn_actions import Constraint, context_counts

    lo, hi = required_window(spec)
    rest = [k for k in action.context if k.variable != "angle"]
    low, high = Constraint("angle", ">=", lo), Constraint("angle", "<=", hi)
    contexts = dict(zip(WINDOW_VARIANTS, (list(action.context), rest, rest + [low], rest + [high],
                                          rest + [low, high])))
    ex, y = search_labels(seq, action)
    return {k: context_counts(ex, y, ctx, action.motor) for k, ctx in contexts.items()}


def window_utilities(seq: Any, action: Any, spec: Any, utility: str = "u") -> dict[str, float]:
    """``utility`` of each of :func:`window_counts`' contexts."""
    return {k: c.utility(utility) for k, c in window_counts(seq, action, spec).items()}


def window_gains(utilities: dict[int, dict[str, float]]) -> tuple[int, int]:
    """Over seeds' :func:`window_utilities`: on how many both bounds score above the learned context,
    and on how many one bound alone raises the utility over the context without angle constraints."""
    better = sum(w["window"] > w["learned"] for w in utilities.values())
    single = sum(max(w["lower"], w["upper"]) > w["no_angle"] for w in utilities.values())
    return better, single


FAMILY_ANGLE_STEP = 2.5
"""°: the grid of angle bounds :func:`family_optimum` tries (the beam spacing is 1°; ours)."""
FAMILY_DISTANCE_STEP = 0.01
"""m: the grid of distance bounds :func:`family_optimum` tries (ours)."""


def _bounds_grid(lo: float, hi: float, step: float) -> np.ndarray:
    return np.round(np.arange(math.floor(lo / step) * step, hi + step / 2, step), 6)


def family_optimum(seq: Any, action: Any, spec: Any, utility: str = "u", *, min_support: int = 5,
                   angle_step: float = FAMILY_ANGLE_STEP, distance_step: float = FAMILY_DISTANCE_STEP
                   ) -> dict[str, Any]:
    """The best rule of IV's or V's family by ``utility``, found exhaustively rather than greedily (§6.4).

    The family: a context of at most one distance bound (the op ``spec`` requires: ≥ for IV, ≤ for V),
    an angle lower bound below 90 and an upper bound above 90 (each optional), on grids of
    ``distance_step`` and ``angle_step``; the motor constraints as learned, alone or with ω ≤ 0, ω ≥ 0
    or both (straight only: no arcs). Every rule is scored as the search scores it (eq. 6.7–6.8; a
    vector filter's q_mag at the action's ε) and must keep ``min_support`` true positives. Whether the
    greedy search misses an adequate rule that U prefers, or U itself prefers an inadequate one, is
    then read off: ``optimum`` and ``best_adequate`` (the best rule meeting ``spec``'s required
    constraints), each ``(utility, context, motor, Counts)`` or None; ``learned`` the action's
    utility so scored; ``rules`` the number scored.
    """
    from .learn_actions import Constraint, Counts, constraint_mask, context_counts, utility_values

    ex, y = search_labels(seq, action)
    n, n_pos, nxt = ex.t.size, int(y.sum()), ex.next_ok()
    reqs = spec.required
    d_op = next(r.op for r in reqs if r.variable == "distance")
    dist_t, dist_n = ex.xt["distance"], ex.xn["distance"]
    fin = dist_t[np.isfinite(dist_t)]
    d_grid = _bounds_grid(float(fin.min()), float(fin.max()), distance_step) if fin.size else np.zeros(0)
    # only bounds that exclude an observed distance: a bound beyond every value is no constraint (and
    # would meet a requirement whose tolerance reaches past the data), the no-bound rule is there already
    d_grid = d_grid[(d_grid > fin.min()) & (d_grid < fin.max())] if fin.size else d_grid
    lo_grid = _bounds_grid(0.0, 90.0 - angle_step, angle_step)
    hi_grid = _bounds_grid(90.0 + angle_step, 180.0, angle_step)
    lo_b = [None] + [Constraint("angle", ">=", float(a)) for a in lo_grid]
    hi_b = [None] + [Constraint("angle", "<=", float(a)) for a in hi_grid]

    def meets(c: Any) -> np.ndarray:        # which requirements the one constraint ``c`` meets
        return np.array([c is not None and r.met_by([c]) for r in reqs], dtype=bool)

    met_lo = np.array([meets(c) for c in lo_b]).reshape(len(lo_b), len(reqs))     # (L + 1, R)
    met_hi = np.array([meets(c) for c in hi_b]).reshape(len(hi_b), len(reqs))     # (H + 1, R)
    # rows: no bound, then each bound; columns: examples (at t, and at t + 1 for z_{t+1} ∈ C); NaN holds none
    with np.errstate(invalid="ignore"):
        no = np.ones((1, n), dtype=bool)
        lo_t = np.vstack([no, ex.xt["angle"][None, :] >= lo_grid[:, None]])
        lo_n = np.vstack([no, ex.xn["angle"][None, :] >= lo_grid[:, None]])
        hi_t = np.vstack([no, ex.xt["angle"][None, :] <= hi_grid[:, None]])
        hi_n = np.vstack([no, ex.xn["angle"][None, :] <= hi_grid[:, None]])
    hi_t_f, hi_tn_f = hi_t.astype(np.float64).T, (hi_t & hi_n).astype(np.float64).T
    omega_options = ([], [Constraint("omega", "<=", 0.0)], [Constraint("omega", ">=", 0.0)],
                     [Constraint("omega", "<=", 0.0), Constraint("omega", ">=", 0.0)])
    found: dict[str, tuple[float, list[Any], list[Any], Any] | None] = {"optimum": None, "best_adequate": None}
    rules = 0
    for extra in omega_options:
        motor = list(action.motor) + [k for k in extra if not any(m.variable == k.variable and m.op == k.op
                                                                  for m in action.motor)]
        m = constraint_mask(motor, ex.u, n)
        met_m = np.array([r.met_by(motor) for r in reqs], dtype=bool)
        for d in [None, *d_grid]:
            dc = None if d is None else Constraint("distance", d_op, float(d))
            base_t = m if dc is None else m & dc.holds(dist_t)
            base_n = nxt if dc is None else nxt & dc.holds(dist_n)
            a_c = lo_t & base_t
            cp = a_c.astype(np.float64) @ hi_t_f
            tp = (a_c & y).astype(np.float64) @ hi_t_f
            rep = (a_c & lo_n & base_n).astype(np.float64) @ hi_tn_f
            u = utility_values(utility, tp, cp - tp, n_pos - tp, (n - n_pos) - (cp - tp), rep)
            u = np.where(tp >= min_support, u, -np.inf)
            rules += u.size
            adequate = np.all(met_lo[:, None, :] | met_hi[None, :, :] | (meets(dc) | met_m), axis=2)
            for key, cand in (("optimum", u), ("best_adequate", np.where(adequate, u, -np.inf))):
                i, j = np.unravel_index(int(np.argmax(cand)), cand.shape)   # the first (loosest) of ties
                val, cur = float(cand[i, j]), found[key]
                if np.isfinite(val) and (cur is None or val > cur[0]):
                    ctx = [k for k in (dc, lo_b[i], hi_b[j]) if k is not None]
                    found[key] = (val, ctx, motor, Counts(n, n_pos, int(cp[i, j]), int(tp[i, j]), int(rep[i, j])))
    learned = context_counts(ex, y, action.context, action.motor)
    return {**found, "learned": learned.utility(utility), "rules": rules}


def _rule_text(rule: tuple[float, list[Any], list[Any], Any] | None) -> str:
    if rule is None:
        return "none"
    u, ctx, motor, c = rule
    return (f"{' ∧ '.join(str(k) for k in ctx + motor)}: {u:.3f} ({c.precision:.2f} / {c.recall:.2f} / "
            f"{c.repeatability:.2f})")


def _family_lines(per: dict[int, Any], seqs: dict[int, Any], specs: dict[str, dict[int, Any]],
                  results: dict[str, Any]) -> list[str]:
    """The report's table of :func:`family_optimum` for U's IV and V, and its results keys."""
    lines = ["Is the greedy search (§6.4) the limit? IV's and V's best rules by U found exhaustively over their "
             f"family (a distance bound, an angle bound below and above 90, on a {FAMILY_DISTANCE_STEP * 100:.0f} cm "
             f"× {FAMILY_ANGLE_STEP}° grid; the motor constraints as learned, alone or with ω ≤ 0, ω ≥ 0 or both), "
             "scored as the search scores them; U (precision / recall / repeatability):", "",
             "| seed | action | learned U | U's optimum | adequate | best adequate rule |", "|---|---|---|---|---|---|"]
    n_opt = {"IV": 0, "V": 0}
    n_seeds = {"IV": 0, "V": 0}
    gaps: dict[str, list[float]] = {"IV": [], "V": []}
    n_omega = 0
    n_tie = {"IV": 0, "V": 0}
    for s in per:
        for name in ("IV", "V"):
            if name not in per[s]["u"] or s not in specs[name]:
                lines.append(f"| {s} | {name} | not learned | | | |")
                continue
            spec = specs[name][s]
            f = family_optimum(seqs[s], per[s]["u"][name][0], spec)
            opt, best = f["optimum"], f["best_adequate"]
            key = name.lower()
            results[f"{key}_family_learned_u_seed{s}"] = f["learned"]
            if opt is None:
                lines.append(f"| {s} | {name} | {f['learned']:.3f} | none | | |")
                continue
            ok = all(r.met_by(opt[1] + opt[2]) for r in spec.required)
            n_omega += any(k.variable == "omega" for k in opt[2])
            n_seeds[name] += 1
            n_opt[name] += ok
            results[f"{key}_family_optimum_u_seed{s}"] = opt[0]
            results[f"{key}_family_optimum_adequate_seed{s}"] = int(ok)
            if best is not None:
                results[f"{key}_family_best_adequate_u_seed{s}"] = best[0]
                gaps[name].append(opt[0] - best[0])
            tie = not ok and best is not None and best[0] >= opt[0] - 1e-12
            n_tie[name] += tie
            lines.append(f"| {s} | {name} | {f['learned']:.3f} | {_rule_text(opt)} | "
                         f"{'yes' if ok else 'no (an adequate rule ties it)' if tie else 'no'} | "
                         f"{'(the optimum)' if ok else _rule_text(best)} |")
    for name in ("IV", "V"):
        results[f"{name.lower()}_family_optimum_adequate_seeds"] = n_opt[name]
        results[f"{name.lower()}_family_adequate_ties_seeds"] = n_tie[name]
        if gaps[name]:
            results[f"{name.lower()}_family_adequate_gap_median"] = float(np.median(gaps[name]))
    need = math.ceil(0.8 * len(per))      # the target's 4 of 5 seeds
    reach = [name for name in ("IV", "V") if n_opt[name] + n_tie[name] >= need]
    verdict = (f"a search that found U's optimum would make {' and '.join(reach)} adequate on at least {need} of "
               f"{len(per)} seeds: there the greedy search is the limit" if reach else
               f"a search that found U's optimum would not make IV or V adequate on {need} of {len(per)} seeds: on "
               "these logs the limit is what U prefers, not the greedy search")
    gap = {k: (f"{results[f'{k.lower()}_family_adequate_gap_median']:.3f}"
               if f"{k.lower()}_family_adequate_gap_median" in results else "–") for k in ("IV", "V")}
    lines += ["", f"U's own optimum in the family is adequate for IV on {n_opt['IV']} of {n_seeds['IV']} seeds and "
              f"for V on {n_opt['V']} of {n_seeds['V']} (an adequate rule ties it on {n_tie['IV']} and "
              f"{n_tie['V']} more); the best adequate rule scores a median {gap['IV']} (IV) and {gap['V']} (V) "
              f"below it. So {verdict}. U's optimum constrains ω (no arcs, or arcs one way only) in {n_omega} of "
              f"{n_seeds['IV'] + n_seeds['V']} cases.", ""]
    return lines


def _trial_text(action: Any, results: dict[str, Any], tag: str) -> str:
    """:func:`heading_trial` of a learned heading action as the report's line, its figures put in
    ``results`` as ``heading_trial_*_{tag}``; a heading action in another direction is not tried."""
    if action.direction != "robot_heading":
        return f"not tried (its direction is {action.direction}; the trial moves the robot along its heading)"
    t = heading_trial(action)
    for k in ("in_context", "succeeded", "rate", "turned", "median_turn_deg"):
        results[f"heading_trial_{k}_{tag}"] = t[k]
    if not t["in_context"]:
        return f"none of the {t['placements']} placements meets its context"
    text = (f"from {t['in_context']} of {t['placements']} placements in its context the heading changed as "
            f"described in {t['succeeded']} ({t['rate'] * 100:.0f} %, against its training precision "
            f"{action.precision:.2f}); the bin turned by more than ε either way in {t['turned']}, by a median "
            f"{t['median_turn_deg']:.1f}°")
    return text + (f" (constraints on {', '.join(t['unchecked'])} not checked)" if t["unchecked"] else "")


def _trial_verdict(results: dict[str, Any]) -> str:
    """The report's sentence on the heading trials in ``results`` (none tried: nothing)."""
    rates = sorted(v for k, v in results.items() if k.startswith("heading_trial_rate_") and v is not None)
    if not rates:
        return ""
    span = f"{rates[0] * 100:.0f} %" if len(rates) == 1 else f"{rates[0] * 100:.0f}–{rates[-1] * 100:.0f} %"
    how = ("none is reliable, as the thesis found" if rates[-1] < 0.5
           else "at least one works from most placements of its context")
    return f" Executed so, the learned heading actions do what they describe from {span} of them; {how}."


def _heading_turns(table: Any, min_deg: float = 10.0) -> int:
    """Steps at which the localised heading(τ) turned by more than ``min_deg`` while the robot drove
    forward (v > 0) with the object at the bumper (distance ≤ 0.25 m): examples of turning the object."""
    h = np.asarray(table["heading"].combine_chunks().flatten().to_numpy(zero_copy_only=False)).reshape(-1, 2)
    if h.shape[0] < 2:
        return 0
    seg = table["segment"].to_numpy()
    dist, v = table["distance"].to_numpy(), table["v"].to_numpy()
    th = np.arctan2(h[:, 1], h[:, 0])
    d = np.abs((th[1:] - th[:-1] + math.pi) % (2 * math.pi) - math.pi)
    ok = (seg[1:] == seg[:-1]) & np.isfinite(d) & (dist[:-1] <= 0.25) & (v[:-1] > 0)
    return int(np.sum(ok & (d > math.radians(min_deg))))


def judged_actions(seq: Any, utility: str, targets: Sequence[str] = ("angle", "distance", "location", "heading"),
                   params: Any = None
                   ) -> tuple[list[Any], dict[str, tuple[Any, Any]], float, tuple[float, float] | None]:
    """The actions learned from ``seq`` with ``utility`` (and the rest of ``params``, default
    :class:`ActionLearningParams`) and their §6.7.2 verdicts, by Fig. 6.2's numeral, against
    :func:`simulator_adequacy` set by the learned IV's ε (0.19 m when there is none) and V's (ε, ε').
    Returns ``(actions, verdicts, ε of IV, (ε, ε') of V or None)``."""
    from dataclasses import replace

    from .learn_actions import ActionLearningParams, learn_actions

    p = replace(params if params is not None else ActionLearningParams(), utility=utility)
    acts = learn_actions(seq, p, targets=list(targets))
    e_d = next((a.epsilon for a in acts if a.filter == "distance" and a.behaviour == "dec"), 0.19)
    v_act = next((a for a in acts if a.filter == "location" and a.epsilon_prime is not None), None)
    push = (v_act.epsilon, v_act.epsilon_prime) if v_act is not None else None
    return acts, _verdicts(acts, simulator_adequacy(e_d, push=push)), e_d, push


def positive_rates(seq: Any, epsilons: dict[tuple[str, str], float]) -> dict[str, float]:
    """By Fig. 6.2's numeral, the share of each action's examples labelled positive (q(δ_t); for V
    q_mag, the labels its search sees) at the given minimum effects ``{(filter, inc|dec|dir): ε}``."""
    from .learn_actions import rule_counts

    out = {}
    for (f, b), e in epsilons.items():
        c = rule_counts(seq, f, "mag" if b == "dir" else b, e)
        out[ACTION_NAMES[(f, b)]] = c.n_positive / c.n_examples if c.n_examples else math.nan
    return out


def thesis_epsilon_verdicts(seq: Any, utility: str) -> dict[str, tuple[Any, Any]]:
    """Actions I–V learned with ``utility`` and Fig. 6.2's ε (:data:`THESIS_EPSILON`) in place of the
    Parzen ε, judged against :func:`simulator_adequacy` at those ε (IV's window for 0.19 m, V's for
    0.21 m and its ε'); by numeral, the learned ones only (a diagnosis of the utility study)."""
    from .learn_actions import ActionLearningParams, learn_action

    p = ActionLearningParams(utility=utility)
    acts = [a for (f, b), e in THESIS_EPSILON.items() if (a := learn_action(seq, f, b, p, epsilon=e)) is not None]
    v_act = next((a for a in acts if a.filter == "location" and a.epsilon_prime is not None), None)
    push = (v_act.epsilon, v_act.epsilon_prime) if v_act is not None else None
    return _verdicts(acts, simulator_adequacy(THESIS_EPSILON[("distance", "dec")], push=push))


def _verdicts(actions: list[Any], specs: dict[tuple[str, str], Any]) -> dict[str, tuple[Any, Any]]:
    from .learn_actions import Verdict, check_adequacy

    out: dict[str, tuple[Any, Any]] = {}
    for a in actions:
        kind = "dir" if a.behaviour.startswith("dir") else a.behaviour
        name = ACTION_NAMES.get((a.filter, kind))
        if name is None:
            continue
        spec = specs.get((a.filter, a.behaviour))
        v = check_adequacy(a, spec) if spec is not None else Verdict(False, (f"direction {a.behaviour}, not "
                                                                              "dir[robot_heading]",))
        out[name] = (a, v)
    return out


@section("actions")
def evaluate_actions(log_or_dir: str | Path, out: str | Path | None = None, *, work: str | Path | None = None,
                     force: bool = False, seeds: tuple[int, ...] = (1, 2, 3, 4, 5), duration: float | None = None,
                     workers: int = 2, **_: Any) -> dict[str, Any]:
    """Learn the object's actions from babbling logs, one per seed, and compare with Fig. 6.2 and
    Table 6.3 (§6.5, §6.7.2).

    ``log_or_dir``: one babbling log, or a folder of ``babbling_seed<N>.mcap`` (missing seeds are
    simulated into it). Artifacts go to ``work`` (default ``OUT/actions/work``).
    """
    from .workers import pool

    from .filters import (LOCATION_SOURCE, HEADING_SOURCE, OBJECT_THETA_SOURCE, FilterParams, check_babbling_log,
                          percept_sequence, percepts_job, percepts_metadata, read_percepts, explain_unlearned)
    from .figures_actions import adequacy_figure, threshold_figure, threshold_panels
    from .learn_actions import (UTILITIES, ActionLearningParams, check_adequacy, format_control, learn_action,
                                render_actions)
    from .params import to_dict
    from .readers import is_log
    from .workers import simulate_job

    src = Path(log_or_dir)
    one = is_log(src)     # a log (a rosbag2 folder too: never a folder to simulate into)
    logs = {int(seeds[0]): src} if one else {s: src / f"babbling_seed{s}.mcap" for s in seeds}
    for p in logs.values():          # before any work
        if one or p.exists():
            check_simulated(p, "the actions section")    # adequacy is judged against the simulator's physics
            check_babbling_log(p)
    sec_dir, work = section_folders("actions", out, work, force)
    if not one:
        make_folder(src)
        missing = [(s, str(p), duration) for s, p in logs.items() if not p.exists()]
        if missing:
            with pool(max(1, min(workers, len(missing)))) as ex:
                list(ex.map(simulate_job, missing))
    jobs = [(str(p), str(work / f"seed{s}"), force, None) for s, p in logs.items()]
    with pool(max(1, min(workers, len(jobs)))) as ex:
        paths = {s: path for s, (path, _) in zip(logs, ex.map(percepts_job, jobs))}
    results: dict[str, Any] = {"scenario": "babbling", "seeds": ",".join(str(s) for s in logs)}
    # the defaults every seed's percepts and learning ran with (each utility in turn replaces ``utility``)
    # (flattened into params.filters.*, params.actions.* when written)
    results["params.filters"] = to_dict(FilterParams())
    results["params.actions"] = {k: v for k, v in to_dict(ActionLearningParams()).items() if k != "utility"}
    per: dict[int, dict[str, dict[str, tuple[Any, Any]]]] = {}
    eps: dict[str, list[float]] = {"angle": [], "distance": [], "location": []}
    unlearned: dict[int, list[str]] = {}
    stats: dict[int, dict[str, Any]] = {}
    heading_acts: dict[int, list[Any]] = {}
    seqs: dict[int, Any] = {}
    v_specs: dict[int, Any] = {}     # U's V requirement per seed (its window from V's own ε, ε')
    iv_specs: dict[int, Any] = {}    # U's IV requirement per seed (its window from IV's own ε)
    at_thesis_eps: dict[int, dict[str, dict[str, tuple[Any, Any]]]] = {}
    at_literal: dict[int, dict[str, dict[str, tuple[Any, Any]]]] = {}   # ε at the first local minimum as such
    rates: dict[int, dict[str, float]] = {}   # positive rates at the thesis's ε; ours: own_rates
    own_rates: dict[int, dict[str, float]] = {}
    for s, pth in paths.items():
        table = read_percepts(pth)
        seq = percept_sequence(table)
        seqs[s] = seq
        valid = table["valid"].to_numpy()
        cmd = np.column_stack([table["v"].to_numpy(), table["omega"].to_numpy()])
        dist = table["distance"].to_numpy()
        head = np.asarray(table["heading"].combine_chunks().flatten().to_numpy(zero_copy_only=False)).reshape(-1, 2)
        stats[s] = {"steps": table.num_rows, "perceived": int(valid.sum()),
                    "localised": int(np.sum(np.all(np.isfinite(head), axis=1))), **_step_diagnosis(table, seq),
                    **_threshold_variants(seq), **_thresholds_per_hold(table), "hold_s": _babbling_hold(Path(logs[s])),
                    "heading_turns": _heading_turns(table),
                    "contact_steps": int(np.sum(dist <= 0.25)),
                    "forward_contact_steps": int(np.sum((dist <= 0.25) & (cmd[:, 0] > 0) & (cmd[:, 1] == 0)))}
        per[s] = {}
        at_thesis_eps[s] = {u: thesis_epsilon_verdicts(seq, u) for u in UTILITIES}
        at_literal[s] = {u: judged_actions(seq, u, params=ActionLearningParams(**LITERAL_MINIMUM))[1]
                         for u in UTILITIES}
        rates[s] = positive_rates(seq, THESIS_EPSILON)
        for u in UTILITIES:
            acts, per[s][u], e_d, push = judged_actions(seq, u)
            if u == "u":
                results[f"push_half_angle_seed{s}"] = (push_half_angle(push[0], push[1], push_probe())
                                                        if push is not None else SIM_PUSH_HALF_ANGLE)
                results[f"approach_half_angle_seed{s}"] = approach_half_angle(e_d, approach_probe())
                specs = simulator_adequacy(e_d, push=push)
                v_specs[s] = specs[("location", "dir[robot_heading]")]
                iv_specs[s] = specs[("distance", "dec")]
                heading_acts[s] = [a for a in acts if a.filter == "heading"]
                unlearned[s] = explain_unlearned(seq, acts, ActionLearningParams(utility=u))
                for a in acts:
                    if a.filter in eps and a.behaviour in ("inc", "dir[robot_heading]", "dir[robot_location]"):
                        eps[a.filter].append(a.epsilon)
                own_rates[s] = positive_rates(seq, {(a.filter, "dir" if a.behaviour.startswith("dir") else
                                                     a.behaviour): a.epsilon for a, _ in per[s][u].values()})
    names = ["I", "II", "III", "IV", "V"]
    for s in per:
        for u in UTILITIES:
            results[f"actions_adequate_{u}_seed{s}"] = sum(per[s][u].get(n, (None, None))[1] is not None and
                                                         per[s][u][n][1].adequate for n in names)
            # each action as the report's tables give it: learned, adequate, utility and its three measures
            for n in names:
                a, v = per[s][u].get(n, (None, None))
                results[f"{u}_action_{n}_learned_seed{s}"] = int(a is not None)
                results[f"{u}_action_{n}_adequate_seed{s}"] = int(v is not None and v.adequate)
                for m in ("utility", "precision", "recall", "repeatability"):
                    results[f"{u}_action_{n}_{m}_seed{s}"] = float(getattr(a, m)) if a is not None else math.nan
        for k, v in stats[s].items():
            results[f"{k}_seed{s}"] = v
    ns = len(per)
    for n in names:
        results[f"action_{n}_learned_rate"] = sum(n in per[s]["u"] for s in per) / ns
        results[f"action_{n}_adequate_rate"] = sum(n in per[s]["u"] and per[s]["u"][n][1].adequate for s in per) / ns
    for u in UTILITIES:
        results[f"{u}_adequate_count"] = float(np.mean([results[f"actions_adequate_{u}_seed{s}"] for s in per]))
        for n in names:
            results[f"{u}_action_{n}_adequate_rate"] = sum(n in per[s][u] and per[s][u][n][1].adequate
                                                           for s in per) / ns
        for s in per:
            results[f"thesis_eps_adequate_{u}_seed{s}"] = sum(v.adequate for _, v in at_thesis_eps[s][u].values())
        results[f"thesis_eps_{u}_adequate_count"] = float(np.mean([results[f"thesis_eps_adequate_{u}_seed{s}"]
                                                                   for s in per]))
        for s in per:
            results[f"literal_minimum_adequate_{u}_seed{s}"] = sum(v.adequate for _, v in at_literal[s][u].values())
        results[f"literal_minimum_{u}_adequate_count"] = float(np.mean(
            [results[f"literal_minimum_adequate_{u}_seed{s}"] for s in per]))
    def median(xs: list[float]) -> float:
        xs = [x for x in xs if math.isfinite(x)]
        return float(np.median(xs)) if xs else math.nan

    for n in names:
        results[f"positive_rate_{n}"] = median([own_rates[s].get(n, math.nan) for s in per])
        results[f"thesis_eps_positive_rate_{n}"] = median([rates[s][n] for s in per])
    results["epsilon_angle_deg"] = float(np.median(eps["angle"])) if eps["angle"] else math.nan
    results["epsilon_distance_m"] = float(np.median(eps["distance"])) if eps["distance"] else math.nan
    results["epsilon_location_m"] = float(np.median(eps["location"])) if eps["location"] else math.nan
    results["seeds_all_adequate_u"] = sum(results[f"actions_adequate_u_seed{s}"] == 5 for s in per)
    results["thesis_eps_u_at_least_as_adequate"] = all(
        results["thesis_eps_u_adequate_count"] >= results[f"thesis_eps_{u}_adequate_count"] for u in UTILITIES)
    results["u_at_least_as_adequate"] = all(results["u_adequate_count"] >= results[f"{u}_adequate_count"]
                                            for u in UTILITIES)
    meta = [percepts_metadata(pth) for pth in paths.values()]
    loc_src = "; ".join(dict.fromkeys(str(m.get("location_source", LOCATION_SOURCE)) for m in meta))
    head_src = "; ".join(dict.fromkeys(str(m.get("heading_source", HEADING_SOURCE)) for m in meta))
    results["filters.location"] = loc_src
    results["filters.heading"] = head_src
    results["filters.object_theta"] = OBJECT_THETA_SOURCE
    # each action's ε per seed and what set it (the report's figure and table)
    panels = {s: {pn.name: pn for pn in threshold_panels(seqs[s], THESIS_EPSILON, ACTION_NAMES)} for s in per}
    for n in names:
        for s in per:
            results[f"epsilon_{n}_seed{s}"] = panels[s][n].choice.epsilon if n in panels[s] else math.nan
        results[f"epsilon_{n}_fallback_seeds"] = sum(n in panels[s] and panels[s][n].choice.rule == "sigma"
                                                     for s in per)
    if sec_dir is None:
        return results
    s1 = min(per)
    holds = sorted({stats[s]["hold_s"] for s in per if math.isfinite(stats[s]["hold_s"])})
    hold_txt = (f"each babbling command held {', '.join(f'{h:g}' for h in holds)} s; ") if holds else ""
    lines = ["# Actions learned from motor babbling (thesis §6.5, Fig. 6.2, §6.7.2)", "",
             f"Logs: babbling, seeds {results['seeds']} (one per seed, each learned alone). Percepts: one step per "
             f"second ({hold_txt}the command in effect over the step), segments = trials. "
             f"location = {loc_src}; heading = {head_src}; object_theta = {OBJECT_THETA_SOURCE}.", "",
             "| seed | steps | object perceived | object localised | steps with distance ≤ 0.25 m | of which forward "
             "drive |", "|---|---|---|---|---|---|"]
    for s in per:
        st = stats[s]
        lines.append(f"| {s} | {st['steps']} | {st['perceived']} | {st['localised']} | {st['contact_steps']} | "
                     f"{st['forward_contact_steps']} |")
    lines += ["", "What one step is made of (medians; ε as a fraction of the full-step change):", "",
              "| seed | step (s) | robot travel per step driving (m) | distance change per step, straight "
              "forward (m) | turn per step (°) | ε(distance dec) / travel | ε(angle inc) / turn |",
              "|---|---|---|---|---|---|---|"]
    for s in per:
        st = stats[s]
        lines.append(f"| {s} | {st['step_s']:.2f} | {st['robot_step_m']:.3f} | {st['approach_step_m']:.3f} | "
                     f"{st['turn_step_deg']:.1f} | {st['eps_distance_over_robot_step']:.2f} | "
                     f"{st['eps_angle_over_turn_step']:.2f} |")
    thesis_eps = {"angle": 12.0, "distance": 0.19, "location": 0.21}
    readings = [(f"Parzen, {name}", f"variant{k}") for k, (name, _) in enumerate(THRESHOLD_VARIANTS)]
    readings += [("one σ from the mean (the fallback alone)", "sigma"),
                 ("Parzen (ours), one observation per 2 s", "per_2s")]
    lines += ["", "The Parzen ε is the first local minimum above zero of the density of δ: the valley between the "
              "mode of no change (commands that do not move the percept) and the mode of a full step of the "
              "command that does. At one observation per second with 0.2 m/s and 0.4 rad/s a full step is about "
              "0.2 m and 23°, so the valley lies near half of it. The thesis's 12° is about half a 1 s turn, but "
              "its 0.19 m (distance) and 0.21 m (location) are a whole 1 s step at 0.2 m/s, which no valley "
              "below the full-step mode can reach at this rate. Readings of §6.4 on the same logs, each on every "
              "step's change (angle increases, distance decreases, location ‖δ‖; diagnosis only: the figures "
              "judged are the learned actions' ε, in 'Thresholds ε' below, which the learner chooses on its own "
              "examples of I, III and V; median over seeds, * within ±25 % of the thesis):", "",
              "| reading | angle (°) | distance (m) | location (m) |", "|---|---|---|---|"]
    for label, key in readings:
        cells = []
        for f in ("angle", "distance", "location"):
            vals = [stats[s].get(f"eps_{f}_{key}", math.nan) for s in per]
            med = float(np.nanmedian(vals)) if np.isfinite(vals).any() else math.nan
            results[f"epsilon_{f}_{key}"] = med
            star = " *" if math.isfinite(med) and abs(med - thesis_eps[f]) <= 0.25 * thesis_eps[f] else ""
            cells.append((f"{med:.1f}" if f == "angle" else f"{med:.3f}") + star)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("| thesis (Fig. 6.2) | 12 | 0.19 | 0.21 |")
    all_three = [label for label, key in readings
                 if all(abs(results[f"epsilon_{f}_{key}"] - thesis_eps[f]) <= 0.25 * thesis_eps[f]
                        for f in thesis_eps if math.isfinite(results[f"epsilon_{f}_{key}"]))
                 and all(math.isfinite(results[f"epsilon_{f}_{key}"]) for f in thesis_eps)]
    lines += ["", ("Readings that give all three thesis thresholds: " + ", ".join(all_three) + ".") if all_three else
              "No reading gives all three thesis thresholds on these logs."]
    threshold_figure(sec_dir / "fig_6_2_thresholds.png", list(panels[s1].values()),
                     f"The threshold ε of each action (§6.4), seed {s1}: samples, Parzen density, ours, the thesis's")
    lines += ["", "![thresholds](fig_6_2_thresholds.png)", "",
              f"Seed {s1}: the samples each action's ε is chosen on (δ, −δ or ‖δ‖ over the learner's examples), the "
              "Parzen density with the kernel width the learner used, our ε (solid) and Fig. 6.2's (dashed). Per "
              "seed, each action's ε and what set it (min: the first valley; σ: one standard deviation from the "
              "mean, where no bump after a local minimum holds parzen_min_mode_mass of the samples and rises "
              "parzen_min_depth above it, a test of ours: a local minimum as such may still be there, and "
              "§6.4's first local minimum taken as such is the diagnosis above):", "",
              "| seed | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for s in per:
        cells = []
        for n in names:
            pn = panels[s].get(n)
            cells.append(f"{pn.choice.epsilon:{'.1f' if pn.unit == '°' else '.3f'}} "
                         f"({'min' if pn.choice.rule == 'minimum' else 'σ'})" if pn else "–")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("| thesis | " + " | ".join(f"{THESIS_EPSILON[k]:g}" for k in ACTION_NAMES) + " |")
    lines += ["", f"## Learned actions, seed {s1}, utility U (beside Fig. 6.2)", "", "```"]
    acts1 = [per[s1]["u"][n][0] for n in names if n in per[s1]["u"]]
    lines.append(render_actions(acts1, verdicts=[per[s1]["u"][n][1] for n in names if n in per[s1]["u"]],
                                details=True).rstrip())
    lines += ["```", "", "| action | ours: description | ours: context | ours: control | ours: utility | "
              "thesis: description |"
              " thesis: context | thesis: control | thesis: utility |", "|---|---|---|---|---|---|---|---|---|"]
    for n in names:
        th = THESIS_FIG_6_2[n]
        if n in per[s1]["u"]:
            a = per[s1]["u"][n][0]
            ctx = " ∧ ".join(f"({c})" for c in a.context) or "∅"
            ours = (a.description(), ctx, format_control(a.control, a.motor_names), f"{a.utility * 100:.0f} %")
        else:
            ours = ("not learned", "", "", "")
        lines.append(f"| {n} | " + " | ".join(ours) + " | " + " | ".join(th) + " |")
    if unlearned.get(s1):
        lines += ["", f"Not learned (seed {s1:d}): " + "; ".join(unlearned[s1])]
    lines += ["", f"## Table 6.3, seed {s1} (Y adequate, N not, – not learned; thesis in brackets)", "",
              "| utility | I | II | III | IV | V | reasons |", "|---|---|---|---|---|---|---|"]
    for u in UTILITIES:
        cells, why = [], []
        for i, n in enumerate(names):
            t = THESIS_TABLE_6_3[u][i]
            if n not in per[s1][u]:
                cells.append(f"– ({t})")
                why.append(f"{n}: not learned")
            else:
                v = per[s1][u][n][1]
                cells.append(f"{'Y' if v.adequate else 'N'} ({t})")
                if not v.adequate:
                    why.append(f"{n}: " + "; ".join(v.reasons))
        lines.append(f"| {u} | " + " | ".join(cells) + " | " + "<br>".join(why) + " |")
    lines += ["", "## Stability over seeds (adequate actions I–V per seed)", "",
              "| utility | " + " | ".join(f"seed {s}" for s in per) + " | mean |", "|---|" + "---|" * (ns + 1)]
    for u in UTILITIES:
        lines.append(f"| {u} | " + " | ".join(str(results[f"actions_adequate_{u}_seed{s}"]) for s in per)
                     + f" | {results[f'{u}_adequate_count']:.1f} |")
    lines += ["", "| action | learned rate (U) | adequate rate (U) |", "|---|---|---|"]
    for n in names:
        lines.append(f"| {n} | {results[f'action_{n}_learned_rate']:.1f} | "
                     f"{results[f'action_{n}_adequate_rate']:.1f} |")
    adequacy_figure(sec_dir / "table_6_3_seeds.png",
                    {u: [round(results[f"{u}_action_{n}_adequate_rate"] * ns) for n in names] for u in UTILITIES},
                    ns, names, THESIS_TABLE_6_3, f"Table 6.3 over seeds {results['seeds']}: seeds on which each "
                    "action is learned and adequate (thesis's verdict)")
    lines += ["", "![Table 6.3 over seeds](table_6_3_seeds.png)", "",
              "Each cell: the seeds on which the action is learned and adequate with that utility "
              "(`<utility>_action_<N>_adequate_rate` × seeds), the thesis's Table 6.3 verdict in brackets."]
    lines += ["", "## The utilities at the thesis's thresholds (diagnosis)", "",
              "The same search with Fig. 6.2's ε (12°, 0.19 m, 0.21 m) in place of the Parzen ε, judged against the "
              "requirements those ε imply (IV's and V's windows narrow to the bearings at which one step still "
              "makes the effect). Adequate actions of I–V per seed:", "",
              "| utility | " + " | ".join(f"seed {s}" for s in per) + " | mean | at the Parzen ε (mean) | thesis "
              "(Table 6.3) |", "|---|" + "---|" * (ns + 3)]
    for u in UTILITIES:
        lines.append(f"| {u} | " + " | ".join(str(results[f"thesis_eps_adequate_{u}_seed{s}"]) for s in per)
                     + f" | {results[f'thesis_eps_{u}_adequate_count']:.1f} | {results[f'{u}_adequate_count']:.1f} | "
                     f"{THESIS_TABLE_6_3[u].count('Y')} |")
    lines += ["", "The same with ε at the Parzen density's first local minimum above zero as such (§6.4's words; "
              "`parzen_min_mode_mass` = `parzen_min_depth` = 0, so a wiggle of the density may end the valley), "
              "judged as the Parzen ε's actions are. Adequate actions of I–V per seed:", "",
              "| utility | " + " | ".join(f"seed {s}" for s in per) + " | mean | at the Parzen ε (mean) |",
              "|---|" + "---|" * (ns + 2)]
    for u in UTILITIES:
        lines.append(f"| {u} | " + " | ".join(str(results[f"literal_minimum_adequate_{u}_seed{s}"]) for s in per)
                     + f" | {results[f'literal_minimum_{u}_adequate_count']:.1f} | "
                     f"{results[f'{u}_adequate_count']:.1f} |")
    def pct(x: float) -> str:
        return f"{x * 100:.0f} %" if math.isfinite(x) else "–"

    lines += ["", "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
              "| examples labelled positive, Parzen ε (median over seeds) | "
              + " | ".join(pct(results[f"positive_rate_{n}"]) for n in names) + " |",
              "| the same at the thesis's ε | " + " | ".join(pct(results[f"thesis_eps_positive_rate_{n}"])
                                                           for n in names) + " |"]
    why = [f"{n}: " + ("not learned" if n not in at_thesis_eps[s1]["accuracy"] else
                       "; ".join(at_thesis_eps[s1]["accuracy"][n][1].reasons))
           for n in names if not (n in at_thesis_eps[s1]["accuracy"] and at_thesis_eps[s1]["accuracy"][n][1].adequate)]
    lines += ["", f"Accuracy counts the true negatives too: it finds {results['accuracy_adequate_count']:.1f} adequate "
              f"actions per seed at the Parzen ε and {results['thesis_eps_accuracy_adequate_count']:.1f} at the "
              f"thesis's, where the effects are rarer (the second row); U finds "
              f"{results['thesis_eps_u_adequate_count']:.1f} there. Accuracy's inadequate actions at the thesis's ε, "
              f"seed {s1}: " + ("; ".join(why) or "none") + ".", ""]
    lines += ["", "IV and V with U and with U without repeatability (context; precision, recall, repeatability):", "",
              "| seed | action | U: context | U: P / R / Rep | U w/o rep.: context | U w/o rep.: P / R / Rep |",
              "|---|---|---|---|---|---|"]
    for s in per:
        for n in ("IV", "V"):
            cells = []
            for u in ("u", "u_no_repeatability"):
                if n in per[s][u]:
                    a, v = per[s][u][n]
                    k, out, arcs = _repeat_failures(seqs[s], a)
                    cells += [(" ∧ ".join(str(c) for c in a.context) or "∅") + ("" if v.adequate else " (N)"),
                              f"{a.precision:.2f} / {a.recall:.2f} / {a.repeatability:.2f} (leave: {out} of {k}, "
                              f"{arcs} turning)"]
                    results[f"{u}_{n}_leave_seed{s}"] = out
                    results[f"{u}_{n}_leave_turning_seed{s}"] = arcs
                else:
                    cells += ["not learned", ""]
            lines.append(f"| {s} | {n} | " + " | ".join(cells) + " |")
    lines += ["", "(leave: steps in the context whose next percept is outside it, and how many of those were "
              "under a turning command.) Where U's IV or V lacks the angle window that U without repeatability "
              "finds, the window raises precision but lowers repeatability: the motor constraint v ≥ 0.2 keeps "
              "the arcs (0.2 m/s, ±0.4 rad/s), which approach and push too but turn the view by about 23° a step, "
              "so the object leaves an angle window at the next step.", ""]
    lines += ["V with U: the evidence for the angle window it lacks. Examples in V's context but for angle, and "
              "in its motor set, inside and outside the required window, with how many fail q_mag (‖δ‖ > ε, the "
              "labels the search sees) / the action's q_dir; and the steps that drove so with the object within "
              "the required distance but outside the window, with how many had no location; and the rule's "
              "utility as the search scores it (q_mag) with V's context as learned, without angle constraints, "
              "with the window's lower bound, its upper bound, and both:", "",
              "| seed | required window | inside: examples (fail mag / dir) | outside: examples (fail mag / dir) | "
              "outside: steps (no location) | U: learned / no angle / lower / upper / window |",
              "|---|---|---|---|---|---|"]
    window_u: dict[int, dict[str, float]] = {}
    keys = ("inside", "inside_failing_mag", "inside_failing_dir", "outside", "outside_failing_mag",
            "outside_failing_dir", "outside_steps", "outside_steps_unlocalised")
    for s in per:
        if "V" not in per[s]["u"]:
            lines.append(f"| {s} | V not learned | | | | |")
            continue
        spec = v_specs[s]
        ev = push_window_evidence(seqs[s], per[s]["u"]["V"][0], spec)
        for k in keys:
            results[f"v_window_{k}_seed{s}"] = ev[k]
        wu = window_utilities(seqs[s], per[s]["u"]["V"][0], spec)
        for k, u in wu.items():
            results[f"v_window_u_{k}_seed{s}"] = u
        window_u[s] = wu
        lo, hi = required_window(spec)
        lines.append(f"| {s} | {lo:.0f} ≤ angle ≤ {hi:.0f} | {ev['inside']} ({ev['inside_failing_mag']} / "
                     f"{ev['inside_failing_dir']}) | {ev['outside']} ({ev['outside_failing_mag']} / "
                     f"{ev['outside_failing_dir']}) | {ev['outside_steps']} ({ev['outside_steps_unlocalised']}) | "
                     + " / ".join(f"{wu[k]:.2f}" for k in WINDOW_VARIANTS) + " |")
    tot = {k: sum(results.get(f"v_window_{k}_seed{s}", 0) for s in per) for k in keys}
    n_better, n_single = window_gains(window_u)
    results["v_window_beats_learned_seeds"] = n_better
    results["v_window_single_bound_gains_seeds"] = n_single
    for k, v in tot.items():
        results[f"v_window_{k}_total"] = v
    lines += ["", f"Over the seeds where V is learned, {tot['outside']} examples lie outside the required window and "
              f"{tot['inside']} inside. Of the {tot['outside_steps']} steps that drove with the object at the bumper "
              f"outside it, {tot['outside_steps_unlocalised']} had no location (no fix; the bin cut by one edge of "
              "the 180° view is localised from the last fix, `localise_open_edge`), so they are no examples. The "
              "search labels by magnitude (§6.4): outside "
              f"the window {tot['outside_failing_mag']} of {tot['outside']} examples fail ‖δ‖ > ε (inside "
              f"{tot['inside_failing_mag']} of {tot['inside']}), while {tot['outside_failing_dir']} fail the "
              "direction, which only α (eq. 6.9) sees after the search: an off-centre push still moves the bin "
              "farther than ε, sideways, so to the search a window takes out "
              f"{tot['outside'] - tot['outside_failing_mag']} successes with its {tot['outside_failing_mag']} "
              "failures (recall falls as precision rises) and costs "
              "repeatability (a push turns the bin's bearing out of the window). With both bounds the window "
              f"scores above V's learned context on {n_better} of {len(window_u)} seeds; one bound alone raises "
              f"the utility over the context without angle constraints on {n_single}, and the greedy search "
              "(§6.4) adds one bound a round.", ""]
    lines += ["IV with U: its rule as the search scores it with IV's context as learned, without angle "
              "constraints, with the required window's lower bound, its upper bound, and both; U (precision / "
              "recall / repeatability):", "",
              "| seed | required window | " + " | ".join(k.replace("_", " ") for k in WINDOW_VARIANTS) + " |",
              "|---|---|" + "---|" * len(WINDOW_VARIANTS)]
    iv_window: dict[int, dict[str, Any]] = {}
    for s in per:
        if "IV" not in per[s]["u"]:
            lines.append(f"| {s} | IV not learned |" + " |" * len(WINDOW_VARIANTS))
            continue
        wc = iv_window[s] = window_counts(seqs[s], per[s]["u"]["IV"][0], iv_specs[s])
        for k, c in wc.items():
            for m in ("precision", "recall", "repeatability"):
                results[f"iv_window_{m}_{k}_seed{s}"] = getattr(c, m)
            results[f"iv_window_u_{k}_seed{s}"] = c.utility("u")
        lo, hi = required_window(iv_specs[s])
        lines.append(f"| {s} | {lo:.0f} ≤ angle ≤ {hi:.0f} | " + " | ".join(
            f"{c.utility('u'):.2f} ({c.precision:.2f} / {c.recall:.2f} / {c.repeatability:.2f})"
            for c in wc.values()) + " |")
    iv_better, iv_single = window_gains({s: {k: c.utility("u") for k, c in w.items()} for s, w in iv_window.items()})
    results["iv_window_beats_learned_seeds"] = iv_better
    results["iv_window_single_bound_gains_seeds"] = iv_single
    lines += ["", f"The required window scores above IV's learned context on {iv_better} of {len(iv_window)} seeds; "
              f"one bound alone raises the utility over the context without angle constraints on {iv_single}. "
              "Against no angle constraint the window's precision gain is paid in recall (approaches from "
              "bearings outside it, arcs turning towards the object) and repeatability (near its edges a near "
              "object's bearing drifts out of the window as the robot closes on it, and the arcs turn it "
              "out).", ""]
    lines += _family_lines(per, seqs, {"IV": iv_specs, "V": v_specs}, results)
    lines += ["IV with U when its minimum effect is the thesis's ε = 0.19 m (a full 1 s step) instead of the Parzen "
              "ε (diagnosis only; judged against the requirements that ε implies):", "",
              "| seed | context | P / R / Rep | U | adequate |", "|---|---|---|---|---|"]
    spec19 = simulator_adequacy(0.19)[("distance", "dec")]
    for s in per:
        a19 = learn_action(seqs[s], "distance", "dec", ActionLearningParams(), epsilon=0.19)
        if a19 is None:
            lines.append(f"| {s} | not learned | | | |")
            continue
        v19 = check_adequacy(a19, spec19)
        results[f"iv_eps019_utility_seed{s}"] = a19.utility
        results[f"iv_eps019_angle_window_seed{s}"] = int({("angle", ">="), ("angle", "<=")} <=
                                                         {(c.variable, c.op) for c in a19.context})
        results[f"iv_eps019_angle_constraint_seed{s}"] = int(any(c.variable == "angle" for c in a19.context))
        lines.append(f"| {s} | {' ∧ '.join(str(c) for c in a19.context) or '∅'} | {a19.precision:.2f} / "
                     f"{a19.recall:.2f} / {a19.repeatability:.2f} | {a19.utility * 100:.0f} % | {v19} |")
    n_ang = sum(results.get(f"iv_eps019_angle_constraint_seed{s}", 0) for s in per)
    n_win = sum(results.get(f"iv_eps019_angle_window_seed{s}", 0) for s in per)
    lines += ["", "With a minimum effect of a full step only the straight, head-on approaches are positives: v ≥ 0.2 "
              f"alone loses its precision, the search takes an angle constraint on {n_ang} of {len(per)} seeds "
              f"(both bounds on {n_win}; and the utilities fall to the thesis's magnitude, 61 % for its IV), but the "
              "same ε narrows the required window to the bearings at which one straight step closes 0.19 m.", ""]
    lines += ["", "## Thresholds ε (median over seeds, U)", "",
              f"* angle: {results['epsilon_angle_deg']:.1f}° (thesis 12°)",
              f"* distance: {results['epsilon_distance_m']:.3f} m (thesis 0.19 m)",
              f"* location: {results['epsilon_location_m']:.3f} m (thesis 0.21 m)", "",
              "## Required constraints (how Table 6.3's verdicts are set)", "",
              "Irrelevant everywhere: robot_theta, object_theta. I: turning clockwise only (ω < 0); II: "
              "counter-clockwise only (ω > 0); III: driving backward only. "
              f"IV: distance ≥ {SIM_LASER_TO_BUMPER} m + ε (±0.15), angle within 90 ± the approach half-angle "
              "(±20°): the largest bearing of the object's centre at which one straight step at 0.2 m/s (the "
              "simulator's robot and laser, the object free at 0.5–1.5 m) closes distance(τ) by more than IV's "
              "ε; driving forward. Per seed: "
              + ", ".join(f"seed {s}: {results.get(f'approach_half_angle_seed{s}', math.nan):g}°" for s in per) + ". "
              f"V: distance ≤ 0.25 m (±0.1; the bumper is {SIM_LASER_TO_BUMPER} m in front of the laser), "
              "angle within 90 ± the push half-angle (±20°): the largest bearing of the object's centre at which "
              "the simulator's physics, driving 0.2 m/s straight for one step from contact, moves it by more than "
              f"V's ε within V's ε' of the heading (median over {PROBE_HEADINGS} object headings over a half turn; "
              f"{SIM_PUSH_HALF_ANGLE:g}°, the bumper's width, when no V is learned); driving forward. Per seed: "
              + ", ".join(f"seed {s}: {results.get(f'push_half_angle_seed{s}', math.nan):g}°" for s in per) + ".",
              "", "The approach probe (recycle-bin free ahead, one step straight at 0.2 m/s; median −δ of "
              "distance(τ)):",
              "", "| bearing (°) | " + " | ".join(str(b) for b, _ in approach_probe()) + " |",
              "|---|" + "---|" * len(approach_probe()),
              "| −δ (m) | " + " | ".join(f"{n:.3f}" for _, n in approach_probe()) + " |",
              "", "The push probe (recycle-bin touching the robot, one step straight at 0.2 m/s):", "",
              "| bearing (°) | " + " | ".join(str(b) for b, _, _ in push_probe()) + " |",
              "|---|" + "---|" * len(push_probe()),
              "| ‖δ‖ (m) | " + " | ".join(f"{n:.3f}" for _, n, _ in push_probe()) + " |",
              "| cos(δ, heading) | " + " | ".join(f"{c:.2f}" for _, _, c in push_probe()) + " |",
              "", "## The object's heading", ""]
    head_lines = []
    for s in per:
        acts_h = heading_acts.get(s, [])
        if acts_h:
            head_lines += [f"* seed {s}: " + "; ".join(
                f"{a.description()}, context {' ∧ '.join(str(c) for c in a.context) or '∅'}, control "
                f"{format_control(a.control, a.motor_names)}, U {a.utility * 100:.0f} % (precision {a.precision:.2f}, "
                f"recall {a.recall:.2f}, {a.counts.n_true_positive} true positives)" for a in acts_h)]
            for k, a in enumerate(acts_h):
                head_lines.append("  * executed: " + _trial_text(a, results, f"seed{s}" + (f"_{k + 1}" if k else "")))
        else:
            why = [u for u in unlearned.get(s, []) if u.startswith("heading")]
            head_lines.append(f"* seed {s}: none learned" + (f" ({'; '.join(why)})" if why else ""))
        results[f"heading_actions_seed{s}"] = len(acts_h)
        results[f"heading_turns_seed{s}"] = stats[s].get("heading_turns", 0)
    lines += [f"heading(τ) = {head_src}. Steps at which the localised heading turned by more than 10° while the "
              "robot drove forward with the object at the bumper (distance ≤ 0.25 m): "
              + ", ".join(f"seed {s}: {stats[s].get('heading_turns', 0)}" for s in per)
              + ". Actions learned for heading(τ) with U:", ""] + head_lines + [
              "", "The thesis (§6.5) found no reliable action for the object's heading: pushes off-centre slide the "
              "bin off the bumper, so there are few examples of turning it. The bin's shape (a rounded rectangle) "
              "has a half-turn symmetry, so its heading is known only modulo 180° and a fix from fresh starts "
              "can jump by a half turn; a heading action, where one is listed, is not judged in Table 6.3 "
              "(the thesis has none to compare with). Whether a listed one works is tried in the simulator's "
              "physics (ours): its command for one step from every placement of the bin that meets its context "
              f"(centre at bearings {TRIAL_BEARINGS_DEG[0]}° to {TRIAL_BEARINGS_DEG[-1]}° from the laser, "
              f"{', '.join(f'{g * 100:g}' for g in TRIAL_GAPS)} cm from the robot, {PROBE_HEADINGS} headings over a "
              "half turn; distance and angle read from the laser without noise), judged on the body's true "
              "heading by the action's own ‖δ‖ > ε and ε'." + _trial_verdict(results), ""]
    make_folder(sec_dir)
    with atomic_path(sec_dir / "report.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    write_results_json(sec_dir / "results.json", results)
    return results


