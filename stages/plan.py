r"""Planning with goals (thesis §6.6): goals as constraints on percepts, backward chaining over the
contexts of learned actions, and a hill-climbing search over robot poses on the vector of
constraint violations, scored with simulated observations.

Goals
-----
A goal is a conjunction of terms, each a constraint on one percept (the thesis's examples, §6.7):

* ``abs(angle-90)<10`` — :math:`|\text{angle}(\tau) - 90| < 10` (angle in the thesis's beam-index
  degrees, 90 straight ahead);
* ``distance<1`` — :math:`\text{distance}(\tau) < 1` m;
* ``norm(location-(3,2))<0.15`` — :math:`\|\text{location}(\tau) - (3, 2)\| < 0.15` m.

:func:`parse_goal` reads that syntax (``value``, ``abs(f-c)``, ``norm(f-(x,y))`` compared with
``<``, ``<=``, ``>``, ``>=``; terms joined by ``and`` or ``∧``). A context constraint of an action
(``distance ≥ 0.43``) is a term of the same kind (:func:`term_of_constraint`).

Backward chaining (§6.6)
------------------------
"The planner uses backward chaining with the constraints provided in an action's context": to
satisfy a term, :meth:`Planner.decide` picks an action whose description changes the term's percept
in the needed direction (``inc``/``dec`` on a scalar; ``dir[f_k]`` on a vector). A ``dir[f_k]``
action moves ``f`` along :math:`f_k`, so it brings ``f`` into ``‖f − c‖ < r`` only when :math:`f_k`
points from ``f`` towards ``c``: that requirement, ours, is added to the action's context as a term on
a derived percept, in one of two forms (:attr:`PlanParams.dir_requirement`):

* ``line`` — ``miss ≤ β·r``: the line from ``f`` along :math:`f_k` passes within ``β·r`` of ``c``
  (``miss`` is the perpendicular distance of ``c`` from that ray, m). Right for a law that holds its
  command constant (eq. 6.10–6.12): a straight push ends no nearer to ``c`` than the line passes,
  and the miss stays the same all along a straight push, however near ``c`` the object gets.
* ``cone`` — ``misalignment ≤ min(tolerance, acos(1 − ε'))``: :math:`f_k` points at the disc of
  radius ``β·r`` about ``c`` within the action's learned directional spread (``misalignment`` is
  the angle between :math:`f_k` and the direction to ``c``, less the angle that disc subtends).
  Right for a law that keeps steering :math:`f_k` towards ``c`` while it runs (the closed-loop law of §6.7.1).

If the action's context holds, it runs; if one constraint fails, that constraint becomes the
sub-goal, recursively; "when more than one precondition is not satisfied ... the robot simulates
observations from possible robot poses to find a pose from which the perceptual context is
satisfied" (:func:`search_pose`), goes there, then runs the action. Sequential satisfaction also
fails, and the pose search is used, when a sub-goal would undo the constraint it serves (to reach
``distance ≤ 0.22`` the approach needs ``distance ≥ 0.43`` first: backing off to approach again
never gets inside 0.22) or when no chain satisfies the single failing constraint. The plan is
reactive: it is recomputed from the current percepts at every step, so a broken context (an object
that slid off the bumper) re-plans at once.

Pose search
-----------
"The algorithm creates an error vector, with one dimension per constraint. The value of each
component of the vector is the amount by which the corresponding constraint is violated. The
algorithm hill-climbs on the error vector length in the space of robot poses." The observation
function ``observe(pose) -> percepts`` is supplied by the caller (the thesis: "provided externally").
Components are divided by a per-percept scale (ours, :class:`PlanParams`) so metres and degrees
are comparable; a pose in collision adds its overlap. Hill climbing uses a compass search (step
halving) from the current pose and from ``restarts`` poses on a ring around the object.

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor Experience*,
PhD thesis, §6.6, §6.7, Fig. 6.2, Tables 6.1–6.2.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field as dc_field
from typing import Any

import numpy as np

from .errors import InputError, OpalError
from .learn_actions import Action, Constraint, Counts
from .params import field, validate

Pose = tuple[float, float, float]
Percepts = Mapping[str, Any]

MISALIGNMENT = "misalignment"
"""Derived percept (deg): angle between ``f_k`` of a ``dir[f_k]`` action and the goal direction."""
MISS = "miss"
"""Derived percept (m): distance of the goal centre from the ray from ``f`` along ``f_k`` (the
distance from ``f`` itself when the centre is behind)."""
DERIVED = (MISALIGNMENT, MISS)
DIR_REQUIREMENTS = ("line", "cone")


class PlanningError(OpalError):
    """A goal cannot be planned for (no action controls it, unreachable, malformed)."""


@dataclass(frozen=True)
class PlanParams:
    """Parameters of the planner (ours: the thesis gives none)."""

    max_depth: int = field(4, unit="levels", lo=1, hi=20, doc="depth of the backward chaining")
    scale_distance: float = field(1.0, unit="m", lo=1e-6, hi=100.0,
                                  doc="a violation of this many metres weighs 1 in the pose search")
    scale_angle: float = field(30.0, unit="deg", lo=1e-6, hi=360.0,
                               doc="a violation of this many (beam-index) degrees weighs 1")
    subgoal_margin_angle: float = field(6.0, unit="deg", lo=0.0, hi=90.0,
                                        doc="a sub-goal on angle aims this far inside its bound")
    subgoal_margin_distance: float = field(0.03, unit="m", lo=0.0, hi=5.0,
                                           doc="a sub-goal on distance aims this far inside its bound")
    dir_requirement: str = field("line", doc="how a dir[f_k] action must point at a norm goal: 'line' "
                                             "(its line passes within dir_miss_fraction of the goal "
                                             "radius: constant laws) or 'cone' (misalignment ≤ "
                                             "dir_tolerance: laws that steer while they run)")
    dir_miss_fraction: float = field(0.5, unit="", symbol="β", lo=0.01, hi=1.0,
                                     doc="line requirement: largest miss of the push line, as a fraction "
                                         "of the goal's radius r (miss ≤ β·r)")
    dir_tolerance: float = field(25.0, unit="deg", lo=0.5, hi=90.0,
                                 doc="cone requirement: largest misalignment of f_k with the direction "
                                     "to the goal's inner disc (radius β·r) (capped by the learned "
                                     "spread acos(1 − ε'))")
    search_aim_dir: float = field(0.3, unit="", lo=0.0, hi=1.0,
                                  doc="the pose search aims the alignment term at this fraction of its "
                                      "bound (so the pose still satisfies it after the go-to-pose's errors)")
    search_restarts: int = field(12, unit="starts", lo=0, hi=200, doc="ring starts of the pose search")
    search_ring: float = field(0.6, unit="m", lo=0.1, hi=5.0, doc="radius of the ring of starts")
    search_step: float = field(0.2, unit="m", lo=0.001, hi=2.0, doc="first step of the compass search")
    search_min_step: float = field(0.01, unit="m", lo=1e-4, hi=1.0, doc="search ends below this step")
    search_max_evals: int = field(3000, unit="observations", lo=10, hi=1_000_000, doc="observation budget")
    target_inside: float = field(0.25, unit="", lo=0.0, hi=1.0,
                                 doc="the pose search aims this fraction of the way inside a two-sided "
                                     "interval (so the pose still satisfies it after small errors)")

    def __post_init__(self) -> None:
        validate(self)
        if self.dir_requirement not in DIR_REQUIREMENTS:
            raise PlanningError(f"PlanParams.dir_requirement = {self.dir_requirement!r}; valid: "
                                f"{', '.join(DIR_REQUIREMENTS)}")


# ---------------------------------------------------------------------------------------------
# goals


_OPS = ("<=", ">=", "<", ">")


@dataclass(frozen=True)
class Term:
    """One constraint ``measure(f) op bound`` on percept ``percept``.

    ``kind``: ``value`` (measure = f), ``abs`` (|f − center|) or ``norm`` (‖f − center‖).
    """

    percept: str
    kind: str
    op: str
    bound: float
    center: tuple[float, ...] | None = None
    outer: float | None = None
    """The bound the goal was written with, when the executive works on it a margin inside it
    (``bound``): the alignment requirement of a push (:meth:`Planner.alignment_term`) stays scaled
    by the written radius, so a long push is not held to the tighter line."""

    def __post_init__(self) -> None:
        if self.kind not in ("value", "abs", "norm"):
            raise PlanningError(f"term on {self.percept}: unknown kind {self.kind!r}")
        if self.op not in _OPS:
            raise PlanningError(f"term on {self.percept}: unknown operator {self.op!r}; valid: {', '.join(_OPS)}")

    @property
    def upper(self) -> bool:
        return self.op in ("<", "<=")

    @property
    def written_bound(self) -> float:
        """The bound as the goal was written (``outer`` when the executive works a margin inside it):
        what scales a norm term's alignment requirement and the executive's finishing distance."""
        return self.outer if self.outer is not None else self.bound

    def measure(self, z: Percepts) -> float:
        """The term's measured quantity (NaN when the percept is ⊥)."""
        f = z.get(self.percept)
        if f is None:
            return math.nan
        f = np.asarray(f, dtype=np.float64)
        if np.any(~np.isfinite(f)):
            return math.nan
        if self.kind == "value":
            return float(f)
        c = np.asarray(self.center, dtype=np.float64)
        if self.kind == "abs":
            return float(np.abs(f.reshape(-1)[0] - c.reshape(-1)[0]))
        return float(np.linalg.norm(f.reshape(-1) - c.reshape(-1)))

    def violation(self, z: Percepts) -> float:
        """By how much the term is violated (0 when it holds, inf when the percept is ⊥)."""
        m = self.measure(z)
        if not math.isfinite(m):
            return math.inf
        if self.op == "<":
            return max(0.0, m - self.bound) + (1e-9 if m >= self.bound else 0.0)
        if self.op == "<=":
            return max(0.0, m - self.bound)
        if self.op == ">":
            return max(0.0, self.bound - m) + (1e-9 if m <= self.bound else 0.0)
        return max(0.0, self.bound - m)

    def holds(self, z: Percepts) -> bool:
        return self.violation(z) == 0.0

    def need(self, z: Percepts) -> str | None:
        """``inc``/``dec`` for a scalar percept that must grow/shrink, ``vec`` for a norm term."""
        if self.holds(z):
            return None
        if self.kind == "norm":
            return "vec" if self.upper else None
        if self.kind == "value":
            return "dec" if self.upper else "inc"
        f = float(np.asarray(z[self.percept]))
        c = float(np.asarray(self.center).reshape(-1)[0])
        if self.upper:
            return "inc" if f < c else "dec"
        return "dec" if f < c else "inc"

    def target(self, margin: float = 0.0) -> Any:
        """The value a control law aims at: the center, or the bound moved ``margin`` inside."""
        if self.kind in ("abs", "norm") and self.upper:
            c = np.asarray(self.center, dtype=np.float64)
            return float(c[0]) if self.kind == "abs" else c
        return self.bound - margin if self.upper else self.bound + margin

    def __str__(self) -> str:
        op = {"<=": "≤", ">=": "≥", "<": "<", ">": ">"}[self.op]
        if self.kind == "value":
            return f"{self.percept} {op} {self.bound:.4g}"
        c = ", ".join(f"{v:.4g}" for v in (self.center or ()))
        if self.kind == "abs":
            return f"|{self.percept} − {c}| {op} {self.bound:.4g}"
        return f"‖{self.percept} − ({c})‖ {op} {self.bound:.4g}"


@dataclass(frozen=True)
class Goal:
    """A conjunction of :class:`Term`\\ s; ``text`` is how the user wrote it."""

    terms: tuple[Term, ...]
    text: str = ""

    def holds(self, z: Percepts) -> bool:
        return all(t.holds(z) for t in self.terms)

    def violations(self, z: Percepts) -> np.ndarray:
        return np.array([t.violation(z) for t in self.terms])

    def percepts(self) -> set[str]:
        return {t.percept for t in self.terms}

    def __str__(self) -> str:
        return " ∧ ".join(str(t) for t in self.terms)


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NAME = r"[A-Za-z_][A-Za-z_0-9]*"
_OP = r"(<=|>=|<|>|≤|≥)"
_RE_VALUE = re.compile(rf"^({_NAME})\s*{_OP}\s*({_NUM})$")
_RE_ABS = re.compile(rf"^abs\(\s*({_NAME})\s*-\s*({_NUM})\s*\)\s*{_OP}\s*({_NUM})$")
_RE_NORM = re.compile(rf"^norm\(\s*({_NAME})\s*-\s*\(\s*({_NUM}(?:\s*,\s*{_NUM})*)\s*\)\s*\)\s*{_OP}\s*({_NUM})$")


def _op(s: str) -> str:
    return {"≤": "<=", "≥": ">="}.get(s, s)


def parse_goal(text: str) -> Goal:
    """Parse ``"abs(angle-90)<10"``, ``"distance<1"``, ``"norm(location-(3,2))<0.15"`` (terms joined
    by ``and``/``∧``) into a :class:`Goal`. Raises :class:`PlanningError` naming the bad term."""
    parts = [p.strip() for p in re.split(r"\band\b|∧|&&", str(text)) if p.strip()]
    if not parts:
        raise PlanningError(f"empty goal {text!r}")
    terms = []
    for p in parts:
        q = p.replace(" ", "") if not p.startswith("norm") else p
        if m := _RE_VALUE.match(q):
            terms.append(Term(m.group(1), "value", _op(m.group(2)), float(m.group(3))))
        elif m := _RE_ABS.match(q):
            terms.append(Term(m.group(1), "abs", _op(m.group(3)), float(m.group(4)), (float(m.group(2)),)))
        elif m := _RE_NORM.match(p.replace(" ", "")):
            c = tuple(float(v) for v in m.group(2).split(","))
            terms.append(Term(m.group(1), "norm", _op(m.group(3)), float(m.group(4)), c))
        else:
            raise PlanningError(f"cannot parse goal term {p!r}; forms: 'distance<1', 'abs(angle-90)<10', "
                                f"'norm(location-(3,2))<0.15'")
    return Goal(tuple(terms), str(text))


def term_of_constraint(c: Constraint) -> Term:
    return Term(c.variable, "value", c.op, float(c.value))


# ---------------------------------------------------------------------------------------------
# the hand-built action set of Fig. 6.2


def _hand_action(filter: str, behaviour: str, epsilon: float, context: Sequence[tuple[str, str, float]],
                 control: tuple[float, float], utility: float, mean_effect: tuple[float, ...],
                 epsilon_prime: float | None = None) -> Action:
    return Action(filter=filter, behaviour=behaviour, epsilon=epsilon,
                  context=tuple(Constraint(*c) for c in context), motor=(), control=control,
                  utility=utility, precision=math.nan, recall=math.nan, repeatability=math.nan,
                  counts=Counts(0, 0, 0, 0, 0), epsilon_prime=epsilon_prime, mean_effect=mean_effect,
                  threshold_rule="hand-built (Fig. 6.2)")


def thesis_actions(step_s: float = 1.0 / 12.0) -> list[Action]:
    """The five actions of Fig. 6.2, built by hand. ``mean_effect`` is the change per step of
    ``step_s`` s that the command would make (for the latency prediction of eq. 6.11)."""
    dw = math.degrees(0.4 * step_s)
    dv = 0.2 * step_s
    return [
        _hand_action("angle", "inc", 12.0, [], (0.0, -0.4), 0.73, (dw,)),
        _hand_action("angle", "dec", 12.0, [], (0.0, 0.4), 0.74, (-dw,)),
        _hand_action("distance", "inc", 0.19, [], (-0.2, 0.0), 0.69, (dv,)),
        _hand_action("distance", "dec", 0.19, [("distance", ">=", 0.43), ("angle", ">=", 69.0),
                                               ("angle", "<=", 132.0)], (0.2, 0.0), 0.61, (-dv,)),
        _hand_action("location", "dir[robot_heading]", 0.21, [("distance", "<=", 0.22), ("angle", ">=", 68.0),
                                                             ("angle", "<=", 103.0)], (0.2, 0.0), 0.65, (dv, 0.0),
                     epsilon_prime=0.13),
    ]


# ---------------------------------------------------------------------------------------------
# backward chaining


@dataclass(frozen=True)
class PlanStep:
    """Run ``action`` towards ``term`` (aiming at ``target``); ``via_pose`` when the robot must
    first reach a pose found by the pose search, whose constraints are ``search_terms``."""

    action: Action
    term: Term
    target: Any
    via_pose: bool = False
    search_terms: tuple[Term, ...] = ()

    def __str__(self) -> str:
        a = f"{self.action.filter} {self.action.behaviour} {format_command(self.action.control)}"
        s = f"{a} → {self.term}"
        return ("search pose [" + ", ".join(map(str, self.search_terms)) + "]; " + s) if self.via_pose else s


def format_command(c: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:+.2g}" for v in c) + ")"


@dataclass
class Decision:
    """What to do now: ``kind`` is ``done``, ``act`` (run ``steps[0]``), ``pose`` (search a pose
    for ``steps[0]`` then run it) or ``fail`` (with ``reason``). ``steps`` is the chain, first
    step first, last the step that achieves the goal term."""

    kind: str
    steps: list[PlanStep] = dc_field(default_factory=list)
    reason: str = ""

    def describe(self) -> str:
        if self.kind in ("done", "fail"):
            return self.kind + (f": {self.reason}" if self.reason else "")
        return " ⇐ ".join(str(s) for s in self.steps)


def _ray(z: Percepts, k: str, center: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """``(z[k], center − z['location'])`` as float arrays; None when either percept is missing or
    not finite."""
    try:
        fk = np.asarray(z[k], dtype=np.float64)
        loc = np.asarray(z["location"], dtype=np.float64)
    except KeyError:
        return None
    d = np.asarray(center, dtype=np.float64) - loc
    if not (np.all(np.isfinite(fk)) and np.all(np.isfinite(d))):
        return None
    return fk, d


def misalignment_deg(z: Percepts, k: str, center: Any, radius: float = 0.0) -> float:
    """Angle (deg) between the vector percept ``z[k]`` and the direction from ``z['location']``
    to ``center``, less the angle the disc of ``radius`` about ``center`` subtends (0 when ``z[k]``
    points into the disc, or the location is inside it); NaN when undefined."""
    ray = _ray(z, k, center)
    if ray is None:
        return math.nan
    fk, d = ray
    n1, n2 = float(np.linalg.norm(fk)), float(np.linalg.norm(d))
    if n1 < 1e-12 or n2 < 1e-12:
        return math.nan
    c = float(np.clip(np.dot(fk, d) / (n1 * n2), -1.0, 1.0))
    if radius >= n2:
        return 0.0
    return max(0.0, math.degrees(math.acos(c) - math.asin(radius / n2)))


def miss_distance(z: Percepts, k: str, center: Any) -> float:
    """Distance (m) of ``center`` from the ray from ``z['location']`` along ``z[k]``: how near a
    straight push along ``f_k`` brings the location to ``center`` (the distance from the location
    itself when ``center`` is behind it); NaN when undefined."""
    ray = _ray(z, k, center)
    if ray is None:
        return math.nan
    fk, d = ray
    n1 = float(np.linalg.norm(fk))
    if n1 < 1e-12:
        return math.nan
    u = fk / n1
    along = float(np.dot(d, u))
    if along <= 0.0:
        return float(np.linalg.norm(d))
    return float(abs(d[0] * u[1] - d[1] * u[0]))


class Planner:
    """Backward chaining over ``actions`` (see the module docstring)."""

    def __init__(self, actions: Sequence[Action], params: PlanParams | None = None) -> None:
        self.actions = list(actions)
        self.params = params or PlanParams()
        self.blocked: set[int] = set()   # indices of actions to avoid (no progress), cleared on success

    def controllable(self) -> set[str]:
        return {a.filter for a in self.actions}

    def check_goal(self, goal: Goal) -> None:
        """Raise :class:`PlanningError` if some goal term's percept no action controls."""
        have = self.controllable()
        for t in goal.terms:
            if t.percept not in have:
                raise PlanningError(f"no action controls percept {t.percept!r} (goal term {t}); "
                                    f"controlled: {', '.join(sorted(have))}")

    def _reduces(self, a: Action, term: Term, z: Percepts) -> bool:
        need = term.need(z)
        if need is None or a.filter != term.percept:
            return False
        if need == "vec":
            return a.direction is not None
        return a.behaviour == need

    def _margin(self, percept: str) -> float:
        p = self.params
        return p.subgoal_margin_angle if percept == "angle" else (
            p.subgoal_margin_distance if percept == "distance" else 0.0)

    def alignment_term(self, a: Action, term: Term) -> Term | None:
        """The requirement (ours) that a dir[f_k] action points at the centre of a norm goal term."""
        if a.direction is None or term.kind != "norm":
            return None
        p = self.params
        if p.dir_requirement == "line":
            return Term(MISS, "value", "<=", p.dir_miss_fraction * term.written_bound)
        cap = math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - (a.epsilon_prime or 1.0)))))
        return Term(MISALIGNMENT, "value", "<=", min(p.dir_tolerance, cap))

    def context_terms(self, a: Action, term: Term) -> list[Term]:
        """The action's context as terms, plus the alignment requirement of a dir[f_k] action."""
        ts = [term_of_constraint(c) for c in a.context]
        al = self.alignment_term(a, term)
        if al is not None:
            ts.append(al)
        return ts

    def evaluate(self, z: Percepts, a: Action, term: Term) -> dict[str, Any]:
        """Percepts extended with the derived misalignment and miss for (a, term)."""
        zz = dict(z)
        if a.direction is not None and term.kind == "norm":
            zz[MISALIGNMENT] = misalignment_deg(z, a.direction, term.center,
                                                self.params.dir_miss_fraction * term.written_bound)
            zz[MISS] = miss_distance(z, a.direction, term.center)
        return zz

    @staticmethod
    def _opposes(sub: Term, ancestors: Sequence[Term], z: Percepts) -> Term | None:
        """The ancestor term on the same percept that satisfying ``sub`` would undo (its need is the
        opposite direction), if any."""
        ns = sub.need(z)
        for t in ancestors:
            nt = t.need(z)
            if t.percept == sub.percept and ns in ("inc", "dec") and nt in ("inc", "dec") and ns != nt:
                return t
        return None

    def _chain(self, term: Term, z: Percepts, depth: int, seen: frozenset[tuple[str, str]],
               ancestors: tuple[Term, ...] = ()) -> tuple[list[PlanStep] | None, str, Term | None]:
        """Steps that achieve ``term``; or None, the reason and (when a sub-goal would undo an
        ancestor term) that ancestor term, so the action whose context holds it searches a pose."""
        cands = [(i, a) for i, a in enumerate(self.actions) if self._reduces(a, term, z)]
        if not cands:
            if term.percept not in self.controllable():
                return None, f"no action controls percept {term.percept!r}", None
            return None, f"no action changes {term.percept} the way {term} needs", None
        ranked = []
        for i, a in cands:
            zz = self.evaluate(z, a, term)
            fails = [c for c in self.context_terms(a, term) if not c.holds(zz)]
            ranked.append((i in self.blocked, len(fails), -a.utility, i, a, fails))
        ranked.sort(key=lambda r: r[:4])
        reason, conflict = "", None
        target = term.target(self._margin(term.percept))
        for _, nf, _, _i, a, fails in ranked:
            pose_step = PlanStep(a, term, target, via_pose=True, search_terms=tuple(self.context_terms(a, term)))
            if nf == 0:
                return [PlanStep(a, term, target)], "", None
            if nf > 1 or fails[0].percept in DERIVED:
                return [pose_step], "", None
            f = fails[0]
            undone = self._opposes(f, ancestors + (term,), z)
            if undone is not None:
                # backing off to approach again never satisfies `undone`: the action whose context
                # holds `undone` searches a pose (the caller's; here when `undone` is the goal term)
                if undone is term and depth == 0:
                    return [pose_step], "", None
                return None, f"sub-goal {f} would undo {undone}", undone
            key = (f.percept, f.op)
            if key in seen or depth >= self.params.max_depth:
                reason = f"cycle on {f}" if key in seen else f"chain deeper than {self.params.max_depth}"
                return [pose_step], "", None
            sub, why, clash = self._chain(f, z, depth + 1, seen | {key}, ancestors + (term,))
            if sub is not None:
                return sub + [PlanStep(a, term, target)], "", None
            if clash is not None and clash is not f and not (clash is term and depth == 0):
                return None, why, clash      # an ancestor's constraint: let its level decide
            # sequential satisfaction failed: find a pose that satisfies the whole context
            return [pose_step], "", None
        return None, reason or f"no plan for {term}", conflict

    def decide(self, goal: Goal, z: Percepts) -> Decision:
        """The reactive plan for ``goal`` from percepts ``z`` (recomputed at every step)."""
        if goal.holds(z):
            return Decision("done")
        for t in goal.terms:
            if not t.holds(z):
                if not math.isfinite(t.measure(z)):
                    return Decision("fail", reason=f"percept {t.percept} is not perceived (⊥)")
                steps, why, _ = self._chain(t, z, 0, frozenset({(t.percept, t.op)}))
                if steps is None:
                    return Decision("fail", reason=why)
                return Decision("pose" if steps[0].via_pose else "act", steps)
        return Decision("done")  # pragma: no cover


# ---------------------------------------------------------------------------------------------
# pose search


@dataclass
class PoseSearchResult:
    pose: Pose
    error: float                      # length of the scaled violation vector at ``pose``
    violations: dict[str, float]      # per term (unscaled)
    evaluations: int
    wall_s: float

    @property
    def found(self) -> bool:
        return self.error == 0.0


def _scale(params: PlanParams, percept: str) -> float:
    return params.scale_angle if percept in ("angle", MISALIGNMENT) else params.scale_distance


def _tightened(terms: Sequence[Term], params: PlanParams) -> list[Term]:
    """Aim the search ``target_inside`` of the way into two-sided intervals (an interval given by
    two terms on one percept), and a little inside one-sided bounds."""
    out = []
    for t in terms:
        if t.kind != "value":
            out.append(t)
            continue
        other = [u for u in terms if u is not t and u.percept == t.percept and u.kind == "value" and u.upper != t.upper]
        if other:
            width = abs(other[0].bound - t.bound)
            d = params.target_inside * width
        else:
            d = params.target_inside * (params.subgoal_margin_angle if t.percept in ("angle", MISALIGNMENT)
                                        else params.subgoal_margin_distance) * 2
            if t.percept in DERIVED:
                d = (1.0 - params.search_aim_dir) * t.bound
        out.append(Term(t.percept, t.kind, t.op, t.bound - d if t.upper else t.bound + d, t.center))
    return out


def search_pose(terms: Sequence[Term], observe: Callable[[Pose], Percepts], start: Pose, *,
                around: Sequence[float] | None = None, collision: Callable[[Pose], float] | None = None,
                params: PlanParams | None = None, rng: np.random.Generator | None = None,
                derive: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> PoseSearchResult:
    """Hill-climb on the length of the violation vector over robot poses (§6.6).

    ``observe(pose)`` simulates the percepts from ``pose`` (the externally provided observation
    function); ``derive`` adds derived percepts (the misalignment); ``collision(pose)`` (m of overlap,
    0 when free) keeps the pose physically possible; ``around`` (x, y) centres the ring of restarts
    (the object). Returns the best pose found; ``found`` when every constraint holds.
    """
    import time

    p = params or PlanParams()
    rng = rng or np.random.default_rng(0)
    t0 = time.perf_counter()
    tight = _tightened(terms, p)
    evals = 0

    def err(pose: Pose) -> tuple[float, dict[str, float]]:
        nonlocal evals
        evals += 1
        z = dict(observe(pose))
        if derive is not None:
            z = derive(z)
        viol = {str(t): t.violation(z) for t in tight}
        v = np.array([min(t.violation(z), 50.0 * _scale(p, t.percept)) / _scale(p, t.percept) for t in tight])
        e = float(np.linalg.norm(v))
        if collision is not None:
            e += 10.0 * collision(pose)
        return e, viol

    def climb(pose: Pose) -> tuple[Pose, float, dict[str, float]]:
        e, viol = err(pose)
        step, astep = p.search_step, math.radians(20.0)
        x = np.array(pose, dtype=np.float64)
        moves = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
                 (1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0)]
        while step >= p.search_min_step and e > 0.0 and evals < p.search_max_evals:
            best = None
            for dx, dy, dth in moves:
                q = x + np.array([dx * step, dy * step, dth * astep])
                q[2] = math.atan2(math.sin(q[2]), math.cos(q[2]))
                eq, vq = err((float(q[0]), float(q[1]), float(q[2])))
                if eq < e - 1e-12 and (best is None or eq < best[0]):
                    best = (eq, q, vq)
            if best is None:
                step *= 0.5
                astep *= 0.5
            else:
                e, x, viol = best
        return (float(x[0]), float(x[1]), float(x[2])), e, viol

    starts = [tuple(map(float, start))]
    if around is not None:
        cx, cy = float(around[0]), float(around[1])
        k = p.search_restarts
        phase = float(rng.uniform(0, 2 * math.pi))
        for j in range(k):
            a = phase + 2 * math.pi * j / max(k, 1)
            px, py = cx + p.search_ring * math.cos(a), cy + p.search_ring * math.sin(a)
            starts.append((px, py, math.atan2(cy - py, cx - px)))
    best: tuple[Pose, float, dict[str, float]] | None = None
    for s in starts:
        r = climb(s)  # type: ignore[arg-type]
        if best is None or r[1] < best[1]:
            best = r
        if best[1] == 0.0 or evals >= p.search_max_evals:
            break
    assert best is not None
    return PoseSearchResult(best[0], best[1], best[2], evals, time.perf_counter() - t0)


def check_actions(actions: Sequence[Action]) -> None:
    if not actions:
        raise InputError("no actions to plan with")
