r"""Learning actions for objects from a log of motor babbling (thesis chapter 6, §6.3–§6.4, §6.7.2).

The pure core takes a :class:`PerceptSequence` — one row per time step ``t`` of scalar perceptual
filters (``distance`` in m, ``angle`` in the thesis's beam-index degrees with 90 ahead,
``robot_theta``/``object_theta`` in rad, ...), vector filters (``location``, ``robot_location``,
``robot_heading``, ``heading``: shape ``(T, 2)``), the motor command :math:`u_t = (v, \omega)`, a trial
``segment`` id and the object's validity (⊥, "not perceived", is NaN) — and returns :class:`Action`\s
:math:`\alpha = \langle D, C, H\rangle` (eq. 3.5).

The maths, with the thesis's words
----------------------------------
*Change* (eq. 6.2): :math:`\delta_{j,t} = f_{j,t+1} - f_{j,t}`, defined only when both percepts are
defined and ``t``, ``t+1`` lie in the same segment.

*Threshold* (§6.4): "a threshold ε is chosen by running a Parzen window with a Gaussian kernel over the
observations of δ for b = inc (−δ for b = dec). The threshold ε is set to the first local minimum above
zero if it exists, otherwise it is set to a value one standard deviation from the mean." For vector
filters "the threshold for finding ε is set using a Parzen window over ‖δ‖". The kernel width, and what
makes a wiggle of the density count as a minimum, are not given: see :class:`ActionLearningParams`
(``parzen_*``, all ours) and :func:`parzen_threshold`.

*Effects* (eq. 6.4–6.5): :math:`q_{inc} \equiv \delta > \epsilon_{inc}`, :math:`q_{dec} \equiv -\delta >
\epsilon_{dec}`, :math:`q_{mag} \equiv \|\delta\| > \epsilon`, :math:`q_{dir[f_k]} \equiv \|\delta\| >
\epsilon \wedge \cos(\delta_t, f_{k,t}) > 1 - \epsilon'`.

*Rule* (eq. 6.7): :math:`z_t \in C \wedge u_t \in M \Rightarrow q_{j,b}(\delta_{j,t}) \wedge z_{t+1} \in C`,
``C`` and ``M`` conjunctions of ``f ≤ c`` / ``f ≥ c`` on scalar filters and motor components (eq. 6.6).

*Utility* (eq. 6.8), over the examples ``t`` at which δ of the controlled filter is defined:

.. math::
    \mu_0 = \Pr(q \mid z_t\in C \wedge u_t\in M),\quad
    \mu_1 = \Pr(z_t\in C \wedge u_t\in M \mid q),\quad
    \mu_2 = \Pr(z_{t+1}\in C \mid z_t\in C \wedge u_t\in M),\quad
    U = (\mu_0\mu_1\mu_2)^{1/3}.

A constraint on a percept that is ⊥ (NaN) is not satisfied, so ⊥ at ``t+1`` counts against μ2.
The thesis does not say what a step is when the object is perceived at ``t`` but ⊥ at ``t+1`` (it left
the view, or the tracker lost it): with ``lost_as_negative`` (ours, the default) it is an example whose
effect failed (q false: eq. 6.7's consequent :math:`q(\delta_t) \wedge z_{t+1} \in C` cannot hold) and
whose :math:`z_{t+1}` lies in no context, the empty one included (an action on τ needs τ perceived).
Measured on the babbling logs (seeds 1–5): without it the side views that are lost after a forward
drive vanish from the examples, and the distance-dec action (IV) is learned with no context at all;
with it IV gets angle constraints on every seed.
§6.7.2 adds "U w/o repeatability" :math:`(\mu_0\mu_1)^{1/2}`, the F-measure
:math:`2(\mu_0^{-1}+\mu_1^{-1})^{-1}`, accuracy :math:`(TP+TN)/N` and weighted accuracy
:math:`\tfrac12(TP/(TP+FN) + TN/(TN+FP))` (:data:`UTILITIES`).

*Search* (§6.4): "The learning algorithm creates a constraint set that is initially empty, and greedily
adds constraints. At each iteration, the algorithm finds the best new constraint to add for each
variable ... For each variable, the algorithm sorts the observed values of the variable. For each value,
the algorithm tests the utility of adding a constraint at that value ... The process terminates when
adding a constraint provides no significant improvement to utility. The newly generated action is
discarded if the final utility measure is low." Here every threshold of one variable is scored at once
from cumulative counts over its sorted values (:func:`_best_threshold`).

*Direction* (eq. 6.9): after C and M are learned with :math:`q_{mag}`, "the algorithm generates a
potential threshold α for every observed value" of :math:`\cos(\delta_t, f_{k,t})` "and selects the value
of α that maximizes the product of α and the recall. Finally α is used to define the threshold
ε' = 1 − α."

*Control law* (eq. 6.10–6.12): :math:`m = \arg\min_{u_t\in M}\|u_t\|`; the current percept is predicted
to cover the motor latency, and the output is scaled by
:math:`s(g,\tau) = \min(1, \|E[f_{k,t}(\tau)] - g\|/\epsilon)`, :math:`H = s\cdot m` (:class:`ControlLaw`).

Our choices where the thesis is silent
--------------------------------------
Each is a named parameter of :class:`ActionLearningParams` or documented where it is made: the kernel
width (Silverman's rule, floored at the data's quantum); what counts as "the first local minimum" (the
bottom of the first valley that ends in a bump holding ≥ 2 % of the samples); "significant improvement"
(ΔU ≥ 0.01, and the examples the constraint takes out of the classified set satisfy the rule
significantly less often than those it keeps: a one-sided Fisher exact test at ``significance`` 0.05
family-wise over the round's (variable, operator) candidates, so that with V's 12–26 steps in context a
constraint on robot_theta that removes one failed push is not a gain) and "low" utility (U < 0.5); the
recall in α × recall (the fraction of the q_mag-labelled examples still covered with cos > α); the
statistics reported for a dir action (those of the full q_dir description); ties and the zero command in
eq. 6.10; wrapping δ of angle-valued scalars; an optional motor lag; the goal-passed stop of the control
law; a percept lost at ``t+1`` (``lost_as_negative``, above).

References
----------
J. Modayil, *Robot Developmental Learning of an Object Ontology Grounded in Sensorimotor Experience*
(PhD thesis): §6.3 (eq. 6.1–6.6), §6.4 (eq. 6.7–6.12), §6.5, Fig. 6.2, §6.7.2 and Tables 6.3–6.8.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .artifacts import OPAL_VERSION, atomic_path, check_destination, strict_json
from .errors import InputError, ParameterError
from .params import field, to_dict, validate

UTILITIES = ("u", "u_no_repeatability", "f_measure", "accuracy", "weighted_accuracy")
"""Names of the utility functions of §6.7.2 (Table 6.3), in the thesis's order."""

BANDWIDTH_RULES = ("silverman", "scott")
ZERO_COMMAND_CHOICES = ("allow", "exclude_if_ineffective", "exclude")
CONTROL_KINDS = ("any", "turn", "turn_cw", "turn_ccw", "drive", "forward", "backward")
OPS = ("<=", ">=")
MOTOR_UNITS = {"v": "m/s", "omega": "rad/s"}


def _choice(value: str, choices: Sequence[str], what: str) -> str:
    key = value.strip().lower().replace("-", "_").replace(" ", "_")
    if key not in choices:
        raise ParameterError(f"unknown {what} {value!r}; valid: {', '.join(choices)}")
    return key


# --------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ActionLearningParams:
    """How actions are learned from a percept sequence (§6.4, §6.7.2).

    The thesis gives the method but no numbers for any of these; every default is ours and is marked
    so. The Fig. 6.2 actions kept utilities of 61–74 %, which bounds ``min_utility`` from above.
    """

    utility: str = field("u", symbol="U", doc="utility function: u (eq. 6.8), u_no_repeatability, f_measure, "
                         "accuracy, weighted_accuracy (§6.7.2, Table 6.3)")
    parzen_bandwidth_rule: str = field("silverman", doc="Gaussian-kernel width h of the Parzen window over δ "
                                       "that chooses ε (eq. 6.4; over ‖δ‖ for eq. 6.5; the rule is ours): "
                                       "silverman 0.9·min(σ, IQR/1.34)·n^-1/5, "
                                       "or scott 1.06·σ·n^-1/5")
    parzen_bandwidth_scale: float = field(1.0, lo=0.05, hi=20.0,
                                          doc="multiplier on the rule's kernel width (ours)")
    parzen_min_bandwidth_gaps: float = field(1.0, unit="gaps", lo=0.0, hi=100.0,
                                             doc="the kernel width is at least this many median gaps between "
                                                 "distinct δ values, so quantised percepts (1 cm ranges) give no "
                                                 "spurious minima between quanta (ours)")
    parzen_grid_step: float = field(0.125, unit="kernel widths", lo=0.01, hi=1.0,
                                    doc="spacing of the density grid, in kernel widths (ours)")
    parzen_min_mode_mass: float = field(0.02, lo=0.0, hi=0.5,
                                        doc="(shapes the choice of ε, eq. 6.4) a bump of the density after a local "
                                            "minimum ends the valley of "
                                            "no change only if it holds this fraction of the samples; "
                                            "smaller bumps (tail outliers) are part of the valley (ours)")
    parzen_min_depth: float = field(0.3, lo=0.0, hi=1.0,
                                    doc="... and if the valley's floor is at most (1 − this) × the bump's "
                                        "peak (ours)")
    min_gain: float = field(0.01, lo=0.0, hi=1.0, symbol="ΔU",
                            doc="a constraint is added only if it raises the utility by at least this "
                                "('no significant improvement', §6.4; ours)")
    significance: float = field(0.05, lo=0.0, hi=1.0,
                                doc="a constraint is a significant improvement only if the examples it takes "
                                    "out of the classified set satisfy the rule (q(δ_t) ∧ z_{t+1} ∈ C) less often "
                                    "than those it keeps: one-sided Fisher exact test, i.e. the hypergeometric "
                                    "chance that a random subset of that size holds as few of them, at this "
                                    "family-wise level over the round's candidates (Bonferroni: this / (2 × the "
                                    "variables searched) each) ('no significant improvement', §6.4, read "
                                    "statistically; ours; 1 = no test, ΔU ≥ min_gain alone)")
    min_utility: float = field(0.5, lo=0.0, hi=1.0, symbol="U_min",
                               doc="actions whose final utility is below this are discarded "
                                   "('discarded if the final utility measure is low', §6.4; ours)")
    max_constraints: int = field(8, unit="constraints", lo=0, hi=64,
                                 doc="at most this many constraints in C and M together (ours)")
    min_support: int = field(5, unit="steps", lo=1, hi=1_000_000,
                             doc="a candidate context must keep at least this many true positives, and so "
                                 "must the final rule (a vector filter's under its direction labels q_dir, "
                                 "which α makes fewer than the magnitude labels searched with); an action "
                                 "with fewer is not learned (ours)")
    motor_lag: int = field(0, unit="steps", lo=0, hi=1000, symbol="u_{t−lag}",
                           doc="δ_t is paired with the command sent this many steps earlier, for logs whose "
                               "motor latency exceeds a step (§6.7.1 gives 2 s; ours, 0 = eq. 6.7 as written)")
    zero_command: str = field("allow", symbol="m", doc="the zero command in argmin_{u∈M}‖u‖ (eq. 6.10): allow "
                              "(as written; Table 6.7's 'no motion' actions), exclude_if_ineffective (drop it "
                              "when the effect is rarer in C under u = 0 than under another command of M; "
                              "ours), exclude (ours). Equal norms are ranked by that rate (ours)")
    lost_as_negative: bool = field(True, doc="a step at which the object is perceived but is ⊥ at the next "
                                   "step (it left the view, or was lost) is an example whose effect q failed and "
                                   "whose z_{t+1} is in no context (not repeatable); False: only steps with δ "
                                   "defined at both ends are examples (ours: eq. 6.7's consequent "
                                   "q(δ_t) ∧ z_{t+1} ∈ C cannot hold with f_{t+1} = ⊥)")
    direction_min_norm: float = field(1e-9, lo=0.0, hi=1e6, symbol="‖f_k‖",
                                      doc="a reference vector f_k shorter than this has no direction (ours)")

    def __post_init__(self) -> None:
        validate(self)
        object.__setattr__(self, "utility", _choice(self.utility, UTILITIES, "utility function"))
        object.__setattr__(self, "parzen_bandwidth_rule",
                           _choice(self.parzen_bandwidth_rule, BANDWIDTH_RULES, "Parzen bandwidth rule"))
        object.__setattr__(self, "zero_command", _choice(self.zero_command, ZERO_COMMAND_CHOICES,
                                                         "zero-command policy"))


# --------------------------------------------------------------------------------------------------
# The percept sequence
# --------------------------------------------------------------------------------------------------

ROBOT_FILTERS = ("robot_location", "robot_heading", "robot_theta")
"""Filters of the robot itself: defined whether or not the object is perceived (``valid``)."""
CIRCULAR_FILTERS = ("robot_theta", "object_theta")
"""Scalar filters that are angles in rad: their δ is wrapped into [−π, π)."""


@dataclass
class PerceptSequence:
    """Percepts and motor commands, one row per time step (the learner's "log of observations", §6.4).

    ``scalars[name]`` has shape ``(T,)``, ``vectors[name]`` shape ``(T, d)``; NaN is ⊥ (eq. 6.1).
    ``motor`` has shape ``(T, len(motor_names))`` — by default ``(v, ω)`` in m/s and rad/s.
    ``segment`` (``(T,)`` int) numbers the trials: no δ is formed across a change of segment.
    ``valid`` (``(T,)`` bool, optional): the object is perceived; where False every filter not in
    ``robot_filters`` is set to ⊥. Scalar filters named in ``circular`` are angles (rad) whose δ is
    wrapped into [−π, π) (ours: the thesis's distractors robot-theta and object-theta live in [−π, π]).
    Arrays are copied to float64 on construction.
    """

    scalars: dict[str, np.ndarray]
    vectors: dict[str, np.ndarray]
    motor: np.ndarray
    segment: np.ndarray
    motor_names: tuple[str, ...] = ("v", "omega")
    valid: np.ndarray | None = None
    robot_filters: tuple[str, ...] = ROBOT_FILTERS
    circular: tuple[str, ...] = CIRCULAR_FILTERS

    def __post_init__(self) -> None:
        self.segment = np.asarray(self.segment)
        if self.segment.ndim != 1:
            raise InputError(f"percepts: segment must be 1-D, found shape {self.segment.shape}")
        if not np.issubdtype(self.segment.dtype, np.integer):
            raise InputError(f"percepts: segment must be integer ids, found {self.segment.dtype}")
        T = self.segment.shape[0]
        self.motor = np.asarray(self.motor, dtype=np.float64)
        self.motor_names = tuple(self.motor_names)
        if self.motor.ndim == 1:
            self.motor = self.motor[:, None]
        if self.motor.shape != (T, len(self.motor_names)):
            raise InputError(f"percepts: motor must have shape ({T}, {len(self.motor_names)}) for "
                             f"{', '.join(self.motor_names)}; found {self.motor.shape}")
        valid = None if self.valid is None else np.asarray(self.valid, dtype=bool)
        if valid is not None and valid.shape != (T,):
            raise InputError(f"percepts: valid must have shape ({T},), found {valid.shape}")
        self.valid = valid
        scalars: dict[str, np.ndarray] = {}
        for name, a in self.scalars.items():
            arr = np.array(a, dtype=np.float64)
            if arr.shape != (T,):
                raise InputError(f"percepts: scalar filter {name!r} must have shape ({T},), found {arr.shape}")
            if valid is not None and name not in self.robot_filters:
                arr[~valid] = np.nan
            scalars[name] = arr
        vectors: dict[str, np.ndarray] = {}
        for name, a in self.vectors.items():
            arr = np.array(a, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[0] != T:
                raise InputError(f"percepts: vector filter {name!r} must have shape ({T}, d), found {arr.shape}")
            if valid is not None and name not in self.robot_filters:
                arr[~valid] = np.nan
            vectors[name] = arr
        clash = sorted((set(scalars) & set(vectors)) | ((set(scalars) | set(vectors)) & set(self.motor_names)))
        if clash:
            raise InputError(f"percepts: name(s) used twice (filters and motor): {', '.join(clash)}")
        self.scalars, self.vectors = scalars, vectors
        self.circular = tuple(self.circular)

    def delta(self, name: str, t: np.ndarray) -> np.ndarray:
        """δ_t = f_{t+1} − f_t (eq. 6.2) at rows ``t``, wrapped into [−π, π) for circular filters."""
        f = self.values(name)
        d = f[t + 1] - f[t]
        if name in self.circular:
            d = (d + np.pi) % (2 * np.pi) - np.pi
        return d

    def __len__(self) -> int:
        return int(self.segment.shape[0])

    @property
    def filters(self) -> tuple[str, ...]:
        """Every filter's name, scalars first."""
        return tuple(self.scalars) + tuple(self.vectors)

    def values(self, name: str) -> np.ndarray:
        """The values of a filter or a motor component."""
        if name in self.scalars:
            return self.scalars[name]
        if name in self.vectors:
            return self.vectors[name]
        if name in self.motor_names:
            return self.motor[:, self.motor_names.index(name)]
        raise ParameterError(f"unknown filter or motor component {name!r}; valid: "
                             f"{', '.join(self.filters + self.motor_names)}")

    def commands(self) -> np.ndarray:
        """The distinct finite motor commands of the log, shape ``(k, len(motor_names))``."""
        m = self.motor[np.all(np.isfinite(self.motor), axis=1)]
        return np.unique(m, axis=0) if m.size else m.reshape(0, self.motor.shape[1])

    @classmethod
    def from_columns(cls, columns: Mapping[str, Any], *, motor_names: Sequence[str] = ("v", "omega"),
                     robot_filters: Sequence[str] = ROBOT_FILTERS,
                     circular: Sequence[str] = CIRCULAR_FILTERS) -> PerceptSequence:
        """Build from named columns: ``segment``, the motor components, optional ``valid`` and
        ``time_ns`` (ignored), 1-D arrays as scalar filters and ``(T, d)`` arrays as vector filters.

        A pyarrow Table works too: fixed-size-list or list columns become vector filters.
        """
        cols: dict[str, np.ndarray] = {}
        names = list(columns.column_names) if hasattr(columns, "column_names") else list(columns)
        for name in names:
            col = columns[name]
            if hasattr(col, "combine_chunks"):
                col = col.combine_chunks()
            if hasattr(col, "type") and hasattr(col.type, "value_type"):
                flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
                cols[name] = flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 2)
            elif hasattr(col, "to_numpy"):
                cols[name] = np.asarray(col.to_numpy(zero_copy_only=False))
            else:
                cols[name] = np.asarray(col)
        missing = [n for n in ("segment", *motor_names) if n not in cols]
        if missing:
            raise InputError(f"percepts: missing column(s) {', '.join(missing)}; found {', '.join(cols)}")
        skip = {"segment", "valid", "time_ns", *motor_names}
        scalars = {n: a for n, a in cols.items() if n not in skip and a.ndim == 1}
        vectors = {n: a for n, a in cols.items() if n not in skip and a.ndim == 2}
        return cls(scalars=scalars, vectors=vectors,
                   motor=np.column_stack([np.asarray(cols[n], dtype=np.float64) for n in motor_names]),
                   segment=np.asarray(cols["segment"]).astype(np.int64), motor_names=tuple(motor_names),
                   valid=cols.get("valid"), robot_filters=tuple(robot_filters), circular=tuple(circular))


# --------------------------------------------------------------------------------------------------
# Examples: the steps t at which δ of the controlled filter is defined
# --------------------------------------------------------------------------------------------------

@dataclass
class Examples:
    """The examples of one controlled filter: rows ``t`` with δ_t defined and a command u_{t−lag}."""

    t: np.ndarray                      # (n,) row indices
    delta: np.ndarray                  # (n,) or (n, d)
    xt: dict[str, np.ndarray]          # scalar filters at t
    xn: dict[str, np.ndarray]          # scalar filters at t + 1
    u: dict[str, np.ndarray]           # motor components paired with δ_t
    next_defined: np.ndarray | None = None   # (n,) the controlled filter is defined at t + 1 (None: all)

    def next_ok(self) -> np.ndarray:
        """z_{t+1} can be in any context: the object is perceived at t + 1 (lost_as_negative), else all."""
        return np.ones(self.t.size, dtype=bool) if self.next_defined is None else self.next_defined.copy()


def _pairs(seq: PerceptSequence, lag: int) -> np.ndarray:
    """Rows t whose successor t+1, and command row t−lag, lie in t's segment with a finite command."""
    T = len(seq)
    if T < 2:
        return np.zeros(0, dtype=np.int64)
    t = np.arange(T - 1)
    ok = seq.segment[:-1] == seq.segment[1:]
    tm = t - lag
    ok &= tm >= 0
    tm_c = np.clip(tm, 0, T - 1)
    ok &= seq.segment[tm_c] == seq.segment[t]
    ok &= np.all(np.isfinite(seq.motor[tm_c]), axis=1)
    return t[ok]


def examples(seq: PerceptSequence, target: str, lag: int, lost_as_negative: bool = False) -> Examples:
    """The examples of ``target``: rows t with δ_t defined; with ``lost_as_negative`` also the rows
    where f_t is defined but f_{t+1} is ⊥ (δ_t NaN: q is false there, see ActionLearningParams)."""
    t = _pairs(seq, lag)
    d = seq.delta(target, t)
    if lost_as_negative:
        f = seq.values(target)[t]
        fin = np.isfinite(f) if f.ndim == 1 else np.all(np.isfinite(f), axis=1)
    else:
        fin = np.isfinite(d) if d.ndim == 1 else np.all(np.isfinite(d), axis=1)
    t, d = t[fin], d[fin]
    nd = None
    if lost_as_negative:
        nd = np.isfinite(d) if d.ndim == 1 else np.all(np.isfinite(d), axis=1)
    return Examples(t=t, delta=d, next_defined=nd,
                     xt={n: a[t] for n, a in seq.scalars.items()},
                     xn={n: a[t + 1] for n, a in seq.scalars.items()},
                     u={n: seq.motor[t - lag, k] for k, n in enumerate(seq.motor_names)})


def deltas(seq: PerceptSequence, name: str) -> tuple[np.ndarray, np.ndarray]:
    """δ_t = f_{t+1} − f_t (eq. 6.2) of one filter at the rows t where it is defined.

    Returns ``(t, delta)``: row indices ``(n,)`` and changes ``(n,)`` or ``(n, d)``.
    """
    t = _pairs(seq, 0)
    d = seq.delta(name, t)
    fin = np.isfinite(d) if d.ndim == 1 else np.all(np.isfinite(d), axis=1)
    return t[fin], d[fin]


# --------------------------------------------------------------------------------------------------
# The threshold ε from a Parzen window
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ThresholdChoice:
    """ε and how it was found: ``rule`` is ``"minimum"`` (first local minimum above zero of the
    Parzen density) or ``"sigma"`` (one standard deviation above the mean); ``bandwidth`` is the
    kernel width h in the filter's units."""

    epsilon: float
    rule: str
    bandwidth: float


def parzen_bandwidth(x: np.ndarray, params: ActionLearningParams | None = None) -> float:
    """The Gaussian kernel width h for samples ``x`` (the rule is ours; the thesis is silent).

    silverman: :math:`h = 0.9\\,\\min(\\sigma, \\mathrm{IQR}/1.34)\\,n^{-1/5}` (σ if the IQR is 0);
    scott: :math:`h = 1.06\\,\\sigma\\,n^{-1/5}`; times ``parzen_bandwidth_scale``, and at least
    ``parzen_min_bandwidth_gaps`` median gaps between distinct sample values.
    """
    p = params or ActionLearningParams()
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = x.size
    if n < 2:
        return 0.0
    sigma = float(np.std(x, ddof=1))
    if p.parzen_bandwidth_rule == "silverman":
        q75, q25 = np.percentile(x, [75, 25])
        a = min(sigma, (q75 - q25) / 1.34)
        if a <= 0:
            a = sigma
        h = 0.9 * a * n ** -0.2
    else:
        h = 1.06 * sigma * n ** -0.2
    h *= p.parzen_bandwidth_scale
    if p.parzen_min_bandwidth_gaps > 0:
        u = np.unique(np.round(x, 9))
        gaps = np.diff(u)
        if gaps.size:
            h = max(h, p.parzen_min_bandwidth_gaps * float(np.median(gaps)))
    return float(h)


def parzen_density(x: np.ndarray, h: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian Parzen density of ``x`` on a regular grid covering [min(x, 0) − 8h, max(x) + 8h].

    Linear binning onto the grid, then a discrete convolution with the kernel cut at ±8h (so the
    density between far-apart clusters is tiny but not zero, and its lowest point is well defined).
    Returns ``(grid, density)``; the density integrates to 1 (to O(step²)).
    """
    x = np.asarray(x, dtype=np.float64)
    lo = min(float(x.min()), 0.0) - 8 * h
    hi = float(x.max()) + 8 * h
    step = max(step, (hi - lo) / (2 ** 18 - 1))
    G = int(math.ceil((hi - lo) / step)) + 2
    grid = lo + step * np.arange(G)
    pos = (x - lo) / step
    i0 = np.clip(np.floor(pos).astype(np.int64), 0, G - 2)
    w1 = pos - i0
    counts = np.bincount(i0, 1.0 - w1, minlength=G) + np.bincount(i0 + 1, w1, minlength=G)
    K = int(math.ceil(8 * h / step))
    k = np.arange(-K, K + 1) * step
    kern = np.exp(-0.5 * (k / h) ** 2) / (x.size * h * math.sqrt(2 * math.pi))
    dens = np.convolve(counts[:G], kern, mode="full")[K:K + G]
    return grid, dens


def threshold_samples(delta: np.ndarray, behaviour: str) -> np.ndarray:
    """The samples §6.4 chooses ε on, from the changes ``delta`` of one filter: δ for ``inc``, −δ for
    ``dec``, ‖δ‖ for a vector filter's changes (``(n, d)``, any behaviour); undefined changes dropped."""
    d = np.asarray(delta, dtype=np.float64)
    x = np.linalg.norm(d, axis=1) if d.ndim == 2 else (-d if behaviour == "dec" else d)
    return x[np.isfinite(x)]


def parzen_threshold(samples: np.ndarray, params: ActionLearningParams | None = None) -> ThresholdChoice:
    """ε for one filter and behaviour (§6.4): ``samples`` are δ (inc), −δ (dec) or ‖δ‖ (vectors).

    "The threshold ε is set to the first local minimum above zero if it exists, otherwise it is set to
    a value one standard deviation from the mean" — of a Parzen window with a Gaussian kernel.

    A kernel narrow enough to resolve the mode of no change leaves wiggles where samples are sparse,
    so "local minimum" is read as the bottom of the first valley above zero (ours): walking the local
    minima m₁ < m₂ < ... above zero, the bump after mᵢ (up to mᵢ₊₁) ends the valley if it holds at least
    ``parzen_min_mode_mass`` of the samples and its peak is at least 1/(1 − ``parzen_min_depth``) times
    the valley's lowest density; smaller bumps belong to the valley. ε is the lowest point of the
    density on [m₁, mᵢ]; if that floor is flat (as between clusters farther apart than the kernel
    reaches), ε is the middle of the run of grid points above zero around it whose density is within
    10⁻⁹ of the peak's. Without such a bump, ε = mean + σ (not below 0).
    """
    p = params or ActionLearningParams()
    x = np.asarray(samples, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        raise InputError("parzen_threshold: no finite samples")
    mean = float(x.mean())
    sigma = float(x.std(ddof=1)) if x.size > 1 else 0.0
    fallback = max(0.0, mean + sigma)
    h = parzen_bandwidth(x, p)
    if h <= 0 or x.max() <= 0:
        return ThresholdChoice(fallback, "sigma", h)
    grid, d = parzen_density(x, h, p.parzen_grid_step * h)
    interior = np.arange(1, d.size - 1)
    is_min = (d[interior - 1] > d[interior]) & (d[interior] <= d[interior + 1]) & (grid[interior] > 0)
    mins = interior[is_min]
    if mins.size:
        xs = np.sort(x)
        bounds = np.append(mins, d.size - 1)
        # cumulative minimum of the density from m1 on: the valley's floor up to each m_i
        floor = np.minimum.accumulate(d[mins[0]:])
        for a, b in zip(bounds[:-1], bounds[1:]):
            mass = (np.searchsorted(xs, grid[b], "right") - np.searchsorted(xs, grid[a], "right")) / x.size
            peak = float(d[a:b + 1].max())
            valley = float(floor[a - mins[0]])
            if mass >= p.parzen_min_mode_mass and valley <= (1.0 - p.parzen_min_depth) * peak:
                top = a + int(np.argmax(d[a:b + 1]))
                seg = d[mins[0]:top + 1]
                i = int(np.argmin(seg))
                # a floor that is flat (clusters farther apart than the kernel reaches): its middle,
                # the floor being the run around the lowest point within 1e-9 of the peak density
                flat = d <= seg[i] + 1e-9 * float(d.max())
                k = j = mins[0] + i
                while k > 0 and flat[k - 1] and grid[k - 1] > 0:
                    k -= 1
                while j < top and flat[j + 1]:
                    j += 1
                return ThresholdChoice(float(grid[(k + j) // 2]), "minimum", h)
    return ThresholdChoice(fallback, "sigma", h)


# --------------------------------------------------------------------------------------------------
# Effects (eq. 6.4–6.5)
# --------------------------------------------------------------------------------------------------

def q_inc(delta: np.ndarray, epsilon: float) -> np.ndarray:
    """q_inc(δ) ≡ δ > ε_inc (eq. 6.4)."""
    return np.asarray(delta) > epsilon


def q_dec(delta: np.ndarray, epsilon: float) -> np.ndarray:
    """q_dec(δ) ≡ −δ > ε_dec (eq. 6.4)."""
    return -np.asarray(delta) > epsilon


def q_mag(delta: np.ndarray, epsilon: float) -> np.ndarray:
    """q_mag(δ) ≡ ‖δ‖ > ε (the label of the search for vector filters, §6.4); δ has shape (n, d)."""
    return np.linalg.norm(np.asarray(delta), axis=-1) > epsilon


def direction_cosine(delta: np.ndarray, reference: np.ndarray, min_norm: float = 1e-9) -> np.ndarray:
    """cos(δ_t, f_{k,t}) = ⟨δ, f_k⟩ / (‖δ‖‖f_k‖) (eq. 6.5, 6.9); NaN where either is (near) zero."""
    delta = np.asarray(delta, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    nd = np.linalg.norm(delta, axis=-1)
    nr = np.linalg.norm(reference, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sum(delta * reference, axis=-1) / (nd * nr)
    return np.where((nd > min_norm) & (nr > min_norm), c, np.nan)


def q_dir(delta: np.ndarray, reference: np.ndarray, epsilon: float, epsilon_prime: float) -> np.ndarray:
    """q_dir[f_k](δ) ≡ ‖δ‖ > ε ∧ cos(δ, f_k) > 1 − ε' (eq. 6.5)."""
    c = direction_cosine(delta, reference)
    with np.errstate(invalid="ignore"):
        return q_mag(delta, epsilon) & (c > 1.0 - epsilon_prime)


# --------------------------------------------------------------------------------------------------
# Counts and utilities (eq. 6.8, §6.7.2)
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Counts:
    """Support of a rule over the examples (steps with δ defined).

    ``n_examples`` N; ``n_positive`` labelled q(δ_t); ``n_context`` classified, z_t ∈ C ∧ u_t ∈ M;
    ``n_true_positive`` both; ``n_repeat`` classified and z_{t+1} ∈ C.
    """

    n_examples: int
    n_positive: int
    n_context: int
    n_true_positive: int
    n_repeat: int

    @property
    def precision(self) -> float:
        """μ0 = Pr(q | z_t ∈ C ∧ u_t ∈ M) = TP / (TP + FP)."""
        return self.n_true_positive / self.n_context if self.n_context else 0.0

    @property
    def recall(self) -> float:
        """μ1 = Pr(z_t ∈ C ∧ u_t ∈ M | q) = TP / (TP + FN)."""
        return self.n_true_positive / self.n_positive if self.n_positive else 0.0

    @property
    def repeatability(self) -> float:
        """μ2 = Pr(z_{t+1} ∈ C | z_t ∈ C ∧ u_t ∈ M)."""
        return self.n_repeat / self.n_context if self.n_context else 0.0

    def utility(self, name: str = "u") -> float:
        """The named utility (:data:`UTILITIES`) of these counts."""
        return float(utility_values(name, self.n_true_positive, self.n_context - self.n_true_positive,
                                    self.n_positive - self.n_true_positive,
                                    self.n_examples - self.n_context - self.n_positive + self.n_true_positive,
                                    self.n_repeat))


def _ratio(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(b > 0, a / np.where(b > 0, b, 1.0), 0.0)


def utility_values(name: str, tp: Any, fp: Any, fn: Any, tn: Any, rep: Any) -> np.ndarray:
    """Utility of rules from their counts (arrays broadcast): §6.7.2's table.

    ``u``: (precision·recall·repeatability)^(1/3) (eq. 6.8); ``u_no_repeatability``:
    (precision·recall)^(1/2); ``f_measure``: 2(precision⁻¹ + recall⁻¹)⁻¹; ``accuracy``:
    (TP + TN)/N; ``weighted_accuracy``: ½(TP/(TP + FN) + TN/(TN + FP)). ``rep`` is the number of
    classified examples whose next percept is still in C. A ratio with a zero denominator is 0.
    """
    key = _choice(name, UTILITIES, "utility function")
    tp, fp, fn, tn, rep = (np.asarray(a, dtype=np.float64) for a in (tp, fp, fn, tn, rep))
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, tp + fn)
    if key == "u":
        return np.cbrt(precision * recall * _ratio(rep, tp + fp))
    if key == "u_no_repeatability":
        return np.sqrt(precision * recall)
    if key == "f_measure":
        return _ratio(2 * precision * recall, precision + recall)
    if key == "accuracy":
        return _ratio(tp + tn, tp + fp + fn + tn)
    return 0.5 * (recall + _ratio(tn, tn + fp))


# --------------------------------------------------------------------------------------------------
# Constraints
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Constraint:
    """``variable op value`` with op ``"<="`` or ``">="`` (eq. 6.6). ⊥ (NaN) satisfies neither."""

    variable: str
    op: str
    value: float

    def __post_init__(self) -> None:
        if self.op not in OPS:
            raise ParameterError(f"constraint on {self.variable}: unknown operator {self.op!r}; valid: "
                                 f"{', '.join(OPS)}")

    def holds(self, x: np.ndarray) -> np.ndarray:
        """Element-wise truth of the constraint (False where ``x`` is NaN)."""
        x = np.asarray(x, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return x <= self.value if self.op == "<=" else x >= self.value

    def to_list(self) -> list[Any]:
        return [self.variable, self.op, float(self.value)]

    @classmethod
    def from_any(cls, c: Any) -> Constraint:
        if isinstance(c, Constraint):
            return c
        if isinstance(c, Mapping):
            return cls(str(c["variable"]), str(c["op"]), float(c["value"]))
        var, op, value = c
        return cls(str(var), str(op), float(value))

    def __str__(self) -> str:
        return f"{self.variable} {'≤' if self.op == '<=' else '≥'} {self.value:.4g}"


def constraint_mask(constraints: Iterable[Constraint], values: Mapping[str, np.ndarray], n: int) -> np.ndarray:
    """Where every constraint holds (``values``: each variable's ``(n,)`` values); all true for none."""
    m = np.ones(n, dtype=bool)
    for c in constraints:
        if c.variable not in values:
            raise ParameterError(f"constraint on unknown variable {c.variable!r}; valid: {', '.join(values)}")
        m &= c.holds(values[c.variable])
    return m


def _counts(y: np.ndarray, c: np.ndarray, nxt: np.ndarray) -> Counts:
    return Counts(n_examples=int(y.size), n_positive=int(y.sum()), n_context=int(c.sum()),
                  n_true_positive=int((c & y).sum()), n_repeat=int((c & nxt).sum()))


# --------------------------------------------------------------------------------------------------
# The greedy search (§6.4)
# --------------------------------------------------------------------------------------------------

def _count_le(sorted_vals: np.ndarray, thr: np.ndarray) -> np.ndarray:
    return np.searchsorted(sorted_vals, thr, side="right")


def removal_p_value(n_classified: int, n_good: int, n_removed: Any, n_good_removed: Any) -> np.ndarray:
    """One-sided Fisher exact test of a constraint (the ``significance`` of :class:`ActionLearningParams`):
    of ``n_classified`` examples, ``n_good`` satisfy the rule; the constraint removes ``n_removed`` of
    them, ``n_good_removed`` good. The p-value is the chance that a random subset of ``n_removed``
    holds at most ``n_good_removed`` good examples (hypergeometric); 1 where nothing is removed."""
    from scipy.stats import hypergeom

    k = np.asarray(n_removed)
    g = np.asarray(n_good_removed)
    p = hypergeom.cdf(g, n_classified, n_good, k)
    return np.where(k > 0, p, 1.0)


def _best_threshold(a: np.ndarray, r: np.ndarray, y: np.ndarray, c: np.ndarray, nxt: np.ndarray,
                    n_pos: int, n: int, utility: str, min_support: int,
                    significance: float = 1.0, floor: float = -math.inf) -> tuple[float, float] | None:
    """Best ``a ≤ thr`` over every observed value ``thr`` of ``a`` among the classified examples.

    ``a`` are the variable's values at t (negated for ``≥``), ``r`` the values that decide the
    constraint at both t and t+1 (max of the two, NaN if either is ⊥; ``a`` itself for a motor
    component). All thresholds are scored at once from cumulative counts over sorted values.
    With ``significance`` < 1 only thresholds whose removed examples satisfy the rule significantly
    less often than the kept ones compete (:func:`removal_p_value`; good = q(δ_t) ∧ z_{t+1} ∈ C),
    tested only where the utility reaches ``floor`` (the search would not take a lower one anyway).
    Returns ``(thr, utility)``; on ties the loosest threshold wins.
    """
    sel = c & np.isfinite(a)
    if not sel.any():
        return None
    thr = np.unique(a[sel])
    cp = _count_le(np.sort(a[sel]), thr)
    tp = _count_le(np.sort(a[sel & y]), thr)
    rsel = c & nxt & np.isfinite(r)
    rep = _count_le(np.sort(r[rsel]), thr)
    fp = cp - tp
    fn = n_pos - tp
    tn = (n - n_pos) - fp
    u = utility_values(utility, tp, fp, fn, tn, rep)
    u = np.where(tp >= min_support, u, -np.inf)
    u = np.where(u >= floor, u, -np.inf)
    if significance < 1.0:
        test = np.flatnonzero(np.isfinite(u))
        if test.size:
            good = c & y & nxt
            kept_good = _count_le(np.sort(a[sel & good]), thr[test])
            n_c, n_g = int(c.sum()), int(good.sum())
            pv = removal_p_value(n_c, n_g, n_c - cp[test], n_g - kept_good)
            u[test[pv > significance]] = -np.inf
    i = thr.size - 1 - int(np.argmax(u[::-1]))
    if not np.isfinite(u[i]):
        return None
    return float(thr[i]), float(u[i])


@dataclass(frozen=True)
class SearchStep:
    """One round of the greedy search: the constraint added and the utility after it."""

    constraint: Constraint
    utility: float


def _greedy_search(ex: Examples, y: np.ndarray, params: ActionLearningParams,
                   variables: Sequence[str]) -> tuple[list[Constraint], list[Constraint], list[SearchStep], float]:
    """Greedy constraint search (§6.4) for labels ``y`` over examples ``ex``.

    Returns ``(context, motor, trace, utility)``. A new constraint on a (variable, op) already
    constrained replaces the old one (it is tighter, else it would not change the classification).
    The search starts from the empty rule: every example classified, repeatable where the object is
    perceived at t + 1 (``Examples.next_ok``), so the first constraint must beat that utility. Of
    candidates of equal utility in one round the first wins: ``variables`` in their order, ``≤``
    before ``≥`` (ours: the thesis does not say).
    """
    n = y.size
    n_pos = int(y.sum())
    c = np.ones(n, dtype=bool)
    nxt = ex.next_ok()
    constraints: dict[tuple[str, str], Constraint] = {}
    trace: list[SearchStep] = []
    cur = float(utility_values(params.utility, n_pos, n - n_pos, 0, 0, int(nxt.sum())))
    motor = set(ex.u)
    # the search takes the best of 2·len(variables) candidates (a variable and an operator) each round:
    # Bonferroni's share of the family-wise level for each
    level = 1.0 if params.significance >= 1.0 else params.significance / max(1, 2 * len(variables))
    for _ in range(params.max_constraints):
        best: tuple[float, str, str, float] | None = None
        for var in variables:
            is_motor = var in motor
            x_t = ex.u[var] if is_motor else ex.xt[var]
            for sign, op in ((1.0, "<="), (-1.0, ">=")):
                a = sign * x_t
                r = a if is_motor else np.maximum(a, sign * ex.xn[var])
                got = _best_threshold(a, r, y, c, nxt, n_pos, n, params.utility, params.min_support,
                                      level, cur + params.min_gain)
                if got is not None and (best is None or got[1] > best[0]):
                    best = (got[1], var, op, sign * got[0])
        if best is None or best[0] - cur < params.min_gain:
            break
        cur, var, op, value = best
        con = Constraint(var, op, value)
        constraints[(var, op)] = con
        if var in motor:
            c &= con.holds(ex.u[var])
        else:
            c &= con.holds(ex.xt[var])
            nxt &= con.holds(ex.xn[var])
        trace.append(SearchStep(con, cur))
    context = [k for k in constraints.values() if k.variable not in motor]
    motor_c = [k for k in constraints.values() if k.variable in motor]
    return context, motor_c, trace, cur


def choose_alpha(cos_true_positive: np.ndarray, n_positive: int) -> tuple[float, float]:
    """α maximising α × recall (eq. 6.9); returns ``(alpha, recall)`` or ``(nan, 0)``.

    ``cos_true_positive`` are cos(δ_t, f_{k,t}) of the examples classified by C, M with q_mag true;
    every observed value in (0, 1] is a candidate, and recall(α) = #{TP with cos > α} / n_positive,
    the fraction of the q_mag-labelled examples the action with q_dir(α) still covers (our reading of
    "the recall": it makes α trade off against coverage, as precision does).
    """
    cs = np.asarray(cos_true_positive, dtype=np.float64)
    cs = np.sort(cs[np.isfinite(cs)])
    cand = np.unique(cs[cs > 0])
    if cand.size == 0 or n_positive <= 0:
        return float("nan"), 0.0
    recall = (cs.size - np.searchsorted(cs, cand, side="right")) / n_positive
    score = cand * recall
    i = int(np.argmax(score))
    return float(cand[i]), float(recall[i])


# --------------------------------------------------------------------------------------------------
# The control law (eq. 6.10–6.12)
# --------------------------------------------------------------------------------------------------

def control_command(motor_constraints: Sequence[Constraint], commands: np.ndarray,
                    motor_names: Sequence[str] = ("v", "omega"), *, zero_command: str = "allow",
                    effect_rates: np.ndarray | None = None) -> tuple[float, ...]:
    """m = argmin_{u ∈ M} ‖u‖ (eq. 6.10) over the observed ``commands`` (k, m) that satisfy M.

    With the babbling command set {−0.2, 0, 0.2} × {−0.4, 0, 0.4} this is the least-norm command in M.
    ``effect_rates`` (k,), optional: Pr(q | z_t ∈ C, u_t = command) on the log, NaN where unseen.
    Ours, where the thesis is silent: commands of equal norm are ranked by that rate; ``zero_command``
    ``allow`` keeps u = 0 (as written: an action without motor constraints gets the zero command,
    Table 6.7's "no motion"), ``exclude`` drops it whenever M holds another command, and
    ``exclude_if_ineffective`` drops it when its rate is unknown or below that of another command
    in M (the effect requires motion). If no observed command satisfies M, the box's least-norm point
    (each component clipped from 0 into its bounds) is used.
    """
    names = list(motor_names)
    cmds = np.asarray(commands, dtype=np.float64).reshape(-1, len(names))
    rates = np.full(cmds.shape[0], np.nan) if effect_rates is None else np.asarray(effect_rates, dtype=np.float64)
    ok = np.ones(cmds.shape[0], dtype=bool)
    for con in motor_constraints:
        ok &= con.holds(cmds[:, names.index(con.variable)])
    cand, rate = cmds[ok], rates[ok]
    zero = np.all(cand == 0, axis=1)
    if zero.any() and (~zero).any():
        best_other = np.nanmax(rate[~zero]) if np.isfinite(rate[~zero]).any() else np.nan
        zr = rate[zero][0]
        ineffective = not np.isfinite(zr) or (np.isfinite(best_other) and zr < best_other)
        if zero_command == "exclude" or (zero_command == "exclude_if_ineffective" and ineffective):
            cand, rate = cand[~zero], rate[~zero]
    if cand.shape[0] == 0:
        lo = np.full(len(names), -np.inf)
        hi = np.full(len(names), np.inf)
        for con in motor_constraints:
            k = names.index(con.variable)
            if con.op == "<=":
                hi[k] = min(hi[k], con.value)
            else:
                lo[k] = max(lo[k], con.value)
        return tuple(float(v) for v in np.clip(0.0, lo, hi))
    norms = np.round(np.linalg.norm(cand, axis=1), 12)
    order = np.lexsort((-np.nan_to_num(rate, nan=-1.0), norms))   # least norm, then most effective
    return tuple(float(v) for v in cand[order[0]])


def effect_rates(commands: np.ndarray, u: np.ndarray, y: np.ndarray, in_context: np.ndarray) -> np.ndarray:
    """Pr(q | z_t ∈ C, u_t = command) for each row of ``commands`` (k, m); NaN where never seen in C.

    ``u`` (n, m) are the examples' commands, ``y`` their labels, ``in_context`` z_t ∈ C.
    """
    cmds = np.asarray(commands, dtype=np.float64)
    out = np.full(cmds.shape[0], np.nan)
    if cmds.shape[0] == 0 or not np.any(in_context):
        return out
    uc, yc = u[in_context], y[in_context]
    allc = np.vstack([cmds, uc])
    _, inv = np.unique(allc, axis=0, return_inverse=True)
    inv = inv.ravel()
    k_cmd, k_ex = inv[:cmds.shape[0]], inv[cmds.shape[0]:]
    n_groups = int(inv.max()) + 1
    seen = np.bincount(k_ex, minlength=n_groups)
    pos = np.bincount(k_ex, weights=yc.astype(np.float64), minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(seen > 0, pos / np.maximum(seen, 1), np.nan)
    out[:] = rate[k_cmd]
    return out


@dataclass(frozen=True)
class ControlLaw:
    """H(z_t) = s(g, τ)·m (eq. 6.10–6.12): a constant command scaled near the goal.

    ``m`` the command (v, ω); ``filter``/``behaviour`` what it changes; ``epsilon`` the minimum effect
    ε of the description; ``mean_effect`` the mean δ per step over the true positives of the log,
    for predicting the percept over the motor latency.
    """

    m: tuple[float, ...]
    filter: str
    behaviour: str
    epsilon: float
    mean_effect: tuple[float, ...] = ()
    stop_past_goal: bool = True

    def predicted_change(self, steps: float) -> np.ndarray:
        """Expected change of the percept after ``steps`` steps of this action (mean δ × steps)."""
        return np.asarray(self.mean_effect, dtype=np.float64) * steps

    def expected(self, percept_now: Any, latency_prediction: Any = None) -> np.ndarray:
        """E[f_t] = the last percept plus the change predicted over the latency (the thesis:
        "account for perceptual latencies by predicting the current value of the percept")."""
        f = np.asarray(percept_now, dtype=np.float64)
        return f if latency_prediction is None else f + np.asarray(latency_prediction, dtype=np.float64)

    def scale(self, percept_now: Any, goal: Any = None, latency_prediction: Any = None) -> float:
        """s(g, τ) = min(1, ‖E[f] − g‖/ε) (eq. 6.11); 1 without a goal.

        With ``stop_past_goal`` (ours) an inc (dec) action gives 0 once E[f] ≥ g (≤ g): the thesis
        leaves choosing an action that moves towards the goal to the planner.
        """
        if goal is None:
            return 1.0
        e = np.atleast_1d(self.expected(percept_now, latency_prediction))
        g = np.atleast_1d(np.asarray(goal, dtype=np.float64))
        if self.stop_past_goal and e.size == 1 and g.size == 1:
            if (self.behaviour == "inc" and e[0] >= g[0]) or (self.behaviour == "dec" and e[0] <= g[0]):
                return 0.0
        dist = float(np.linalg.norm(e - g))
        return min(1.0, dist / self.epsilon) if self.epsilon > 0 else 1.0

    def command(self, percept_now: Any, goal: Any = None, latency_prediction: Any = None) -> tuple[float, ...]:
        """H(z_t) = s(g, τ)·m (eq. 6.12). ``latency_prediction`` is the change of the percept expected
        before this command takes effect (e.g. ``predicted_change(pending_steps)``)."""
        s = self.scale(percept_now, goal, latency_prediction)
        return tuple(float(s * v) for v in self.m)


# --------------------------------------------------------------------------------------------------
# Actions
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Action:
    """A learned action α = ⟨D, C, H⟩ (eq. 3.5) with its statistics on the training log.

    Description D = ⟨``filter``, ``behaviour``, ε⟩ (and ε' = 1 − α for ``dir[f_k]``); ``context`` C and
    ``motor`` M as constraint lists; ``control`` the command m of eq. 6.10. ``utility`` under
    ``utility_name``; precision, recall, repeatability and ``counts`` of the final rule.
    """

    filter: str
    behaviour: str
    epsilon: float
    context: tuple[Constraint, ...]
    motor: tuple[Constraint, ...]
    control: tuple[float, ...]
    utility: float
    precision: float
    recall: float
    repeatability: float
    counts: Counts
    utility_name: str = "u"
    epsilon_prime: float | None = None
    motor_names: tuple[str, ...] = ("v", "omega")
    mean_effect: tuple[float, ...] = ()
    threshold_rule: str = ""
    bandwidth: float = 0.0
    trace: tuple[SearchStep, ...] = ()

    @property
    def direction(self) -> str | None:
        """f_k of a ``dir[f_k]`` behaviour, else None."""
        if self.behaviour.startswith("dir[") and self.behaviour.endswith("]"):
            return self.behaviour[4:-1]
        return None

    @property
    def alpha(self) -> float | None:
        return None if self.epsilon_prime is None else 1.0 - self.epsilon_prime

    @property
    def control_law(self) -> ControlLaw:
        return ControlLaw(m=tuple(self.control), filter=self.filter, behaviour=self.behaviour,
                          epsilon=self.epsilon, mean_effect=tuple(self.mean_effect))

    def description(self) -> str:
        """⟨filter, behaviour, quantitative effect⟩ as in Fig. 6.2."""
        if self.behaviour == "inc":
            q = f"δ > {self.epsilon:.3g}"
        elif self.behaviour == "dec":
            q = f"-δ > {self.epsilon:.3g}"
        else:
            q = f"‖δ‖ > {self.epsilon:.3g} ∧ ε' = {self.epsilon_prime:.2g}" if self.epsilon_prime is not None \
                else f"‖δ‖ > {self.epsilon:.3g}"
        return f"⟨{self.filter}, {self.behaviour}, {q}⟩"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; :meth:`from_dict` inverts it."""
        return {
            "filter": self.filter, "behaviour": self.behaviour, "epsilon": self.epsilon,
            "epsilon_prime": self.epsilon_prime,
            "context": [c.to_list() for c in self.context], "motor": [c.to_list() for c in self.motor],
            "control": list(self.control), "motor_names": list(self.motor_names),
            "utility_name": self.utility_name, "utility": self.utility, "precision": self.precision,
            "recall": self.recall, "repeatability": self.repeatability,
            "counts": dataclasses.asdict(self.counts), "mean_effect": list(self.mean_effect),
            "threshold_rule": self.threshold_rule,
            "bandwidth": self.bandwidth,
            "trace": [{"constraint": s.constraint.to_list(), "utility": s.utility} for s in self.trace],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Action:
        try:
            return cls(
                filter=str(d["filter"]), behaviour=str(d["behaviour"]), epsilon=float(d["epsilon"]),
                epsilon_prime=None if d.get("epsilon_prime") is None else float(d["epsilon_prime"]),
                context=tuple(Constraint.from_any(c) for c in d.get("context", [])),
                motor=tuple(Constraint.from_any(c) for c in d.get("motor", [])),
                control=tuple(float(v) for v in d["control"]),
                motor_names=tuple(d.get("motor_names", ("v", "omega"))),
                utility_name=str(d.get("utility_name", "u")), utility=float(d["utility"]),
                precision=float(d["precision"]), recall=float(d["recall"]),
                repeatability=float(d["repeatability"]), counts=Counts(**{k: int(v) for k, v in d["counts"].items()}),
                mean_effect=tuple(float(v) for v in d.get("mean_effect", [])),
                threshold_rule=str(d.get("threshold_rule", "")),
                bandwidth=float(d.get("bandwidth") or 0.0),
                trace=tuple(SearchStep(Constraint.from_any(s["constraint"]), float(s["utility"]))
                            for s in d.get("trace", [])))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"not an action: {err!r}") from err

    def __post_init__(self) -> None:
        if len(self.control) != len(self.motor_names):
            raise InputError(f"not an action: control {list(self.control)} has {len(self.control)} components "
                             f"for the motor's {len(self.motor_names)} ({', '.join(self.motor_names)})")


def rule_counts(seq: PerceptSequence, filter: str, behaviour: str, epsilon: float,
                context: Sequence[Any] = (), motor: Sequence[Any] = (), *, epsilon_prime: float | None = None,
                motor_lag: int = 0, lost_as_negative: bool = True) -> Counts:
    """Counts of the rule z_t ∈ C ∧ u_t ∈ M ⇒ q(δ_t) ∧ z_{t+1} ∈ C (eq. 6.7) on ``seq``.

    ``behaviour`` is ``inc``, ``dec``, ``mag`` or ``dir[f_k]`` (which needs ``epsilon_prime``).
    """
    ex = examples(seq, filter, motor_lag, lost_as_negative)
    return context_counts(ex, behaviour_labels(seq, ex, behaviour, epsilon, epsilon_prime), context, motor)


def context_counts(ex: Examples, y: np.ndarray, context: Sequence[Any] = (), motor: Sequence[Any] = ()) -> Counts:
    """:func:`rule_counts` on examples ``ex`` labelled ``y`` already (to score several contexts on one
    set of examples)."""
    ctx = [Constraint.from_any(c) for c in context]
    mot = [Constraint.from_any(c) for c in motor]
    n = ex.t.size
    c = constraint_mask(ctx, ex.xt, n) & constraint_mask(mot, ex.u, n)
    return _counts(y, c, constraint_mask(ctx, ex.xn, n) & ex.next_ok())


def behaviour_labels(seq: PerceptSequence, ex: Examples, behaviour: str, epsilon: float,
                     epsilon_prime: float | None) -> np.ndarray:
    """The labels q(δ_t) of the examples ``ex`` (eq. 6.3–6.5): ``inc``, ``dec``, ``mag`` or ``dir[f_k]``."""
    if behaviour == "inc":
        return q_inc(ex.delta, epsilon)
    if behaviour == "dec":
        return q_dec(ex.delta, epsilon)
    if behaviour == "mag":
        return q_mag(ex.delta, epsilon)
    if behaviour.startswith("dir[") and behaviour.endswith("]"):
        if epsilon_prime is None:
            raise ParameterError(f"behaviour {behaviour} needs epsilon_prime")
        ref = seq.values(behaviour[4:-1])[ex.t]
        return q_dir(ex.delta, ref, epsilon, epsilon_prime)
    raise ParameterError(f"unknown behaviour {behaviour!r}; valid: inc, dec, mag, dir[<vector filter>]")


def _finish(seq: PerceptSequence, ex: Examples, y: np.ndarray, params: ActionLearningParams,
            filter: str, behaviour: str, thr: ThresholdChoice, context: list[Constraint],
            motor: list[Constraint], trace: Sequence[SearchStep], epsilon_prime: float | None) -> Action:
    n = y.size
    ctx_mask = constraint_mask(context, ex.xt, n)
    c = ctx_mask & constraint_mask(motor, ex.u, n)
    counts = _counts(y, c, constraint_mask(context, ex.xn, n) & ex.next_ok())
    cmds = seq.commands()
    u = np.column_stack([ex.u[k] for k in seq.motor_names])
    m = control_command(motor, cmds, seq.motor_names, zero_command=params.zero_command,
                        effect_rates=effect_rates(cmds, u, y, ctx_mask))
    tp = c & y
    mean = ex.delta[tp].mean(axis=0) if tp.any() else np.zeros(ex.delta.shape[1:])
    return Action(filter=filter, behaviour=behaviour, epsilon=thr.epsilon, epsilon_prime=epsilon_prime,
                  context=tuple(context), motor=tuple(motor), control=m, utility=counts.utility(params.utility),
                  precision=counts.precision, recall=counts.recall, repeatability=counts.repeatability,
                  counts=counts, utility_name=params.utility, motor_names=seq.motor_names,
                  mean_effect=tuple(float(v) for v in np.atleast_1d(mean)), threshold_rule=thr.rule,
                  bandwidth=thr.bandwidth, trace=tuple(trace))


def _variables(seq: PerceptSequence, variables: Sequence[str] | None) -> list[str]:
    allowed = list(seq.scalars) + list(seq.motor_names)
    if variables is None:
        return allowed
    bad = [v for v in variables if v not in allowed]
    if bad:
        raise ParameterError(f"unknown search variable(s) {', '.join(bad)}; valid: {', '.join(allowed)}")
    return list(variables)


def learn_action(seq: PerceptSequence, filter: str, behaviour: str,
                 params: ActionLearningParams | None = None, *, variables: Sequence[str] | None = None,
                 directions: Sequence[str] | None = None, epsilon: float | None = None) -> Action | None:
    """Learn one action for ``filter`` and ``behaviour`` (§6.4), kept whatever its utility.

    ``epsilon`` (optional) replaces the Parzen threshold (a diagnosis: what the search does with another
    minimum effect, e.g. the thesis's).

    Scalar filters take ``inc`` or ``dec``; vector filters ``dir`` (the reference f_k among
    ``directions``, default every other vector filter, with the largest α × recall) or ``dir[f_k]``.
    ``variables`` are the scalar filters and motor components searched (default all).
    Returns None when the log has fewer than ``min_support`` labelled positives.
    """
    p = params or ActionLearningParams()
    vars_ = _variables(seq, variables)
    ex = examples(seq, filter, p.motor_lag, p.lost_as_negative)
    fin = np.isfinite(ex.delta) if ex.delta.ndim == 1 else np.all(np.isfinite(ex.delta), axis=1)
    if not fin.any():
        return None
    if filter in seq.scalars:
        if behaviour not in ("inc", "dec"):
            raise ParameterError(f"behaviour {behaviour!r} of scalar filter {filter}; valid: inc, dec")
        thr = parzen_threshold(threshold_samples(ex.delta, behaviour), p) if epsilon is None \
            else ThresholdChoice(float(epsilon), "given", 0.0)
        y = behaviour_labels(seq, ex, behaviour, thr.epsilon, None)
        if y.sum() < p.min_support:
            return None
        ctx, mot, trace, _ = _greedy_search(ex, y, p, vars_)
        return _finish(seq, ex, y, p, filter, behaviour, thr, ctx, mot, trace, None)
    if filter not in seq.vectors:
        raise ParameterError(f"unknown filter {filter!r}; valid: {', '.join(seq.filters)}")
    if behaviour == "dir":
        refs = list(directions) if directions is not None else [k for k in seq.vectors if k != filter]
    elif behaviour.startswith("dir[") and behaviour.endswith("]"):
        refs = [behaviour[4:-1]]
    else:
        raise ParameterError(f"behaviour {behaviour!r} of vector filter {filter}; valid: dir, dir[<vector filter>]")
    bad = [k for k in refs if k not in seq.vectors]
    if bad:
        raise ParameterError(f"unknown direction filter(s) {', '.join(bad)}; valid: {', '.join(seq.vectors)}")
    thr = parzen_threshold(threshold_samples(ex.delta, behaviour), p) if epsilon is None \
        else ThresholdChoice(float(epsilon), "given", 0.0)
    y_mag = q_mag(ex.delta, thr.epsilon)
    if y_mag.sum() < p.min_support:
        return None
    ctx, mot, trace, _ = _greedy_search(ex, y_mag, p, vars_)
    n = y_mag.size
    c = constraint_mask(ctx, ex.xt, n) & constraint_mask(mot, ex.u, n)
    best: tuple[float, str, float] | None = None
    for k in refs:
        cos = direction_cosine(ex.delta, seq.vectors[k][ex.t], p.direction_min_norm)
        alpha, recall = choose_alpha(cos[c & y_mag], int(y_mag.sum()))
        if math.isfinite(alpha) and (best is None or alpha * recall > best[0]):
            best = (alpha * recall, k, alpha)
    if best is None:
        return None
    _, k, alpha = best
    behaviour_k = f"dir[{k}]"
    # The reported statistics are those of the full description q_dir (ours: the thesis does not say).
    y = behaviour_labels(seq, ex, behaviour_k, thr.epsilon, 1.0 - alpha)
    return _finish(seq, ex, y, p, filter, behaviour_k, thr, ctx, mot, trace, 1.0 - alpha)


def kept(action: Action, params: ActionLearningParams | None = None) -> bool:
    """Whether ``action`` is learned rather than discarded (§6.4): its final utility is at least
    ``min_utility`` and its rule keeps at least ``min_support`` true positives."""
    p = params or ActionLearningParams()
    return action.utility >= p.min_utility and action.counts.n_true_positive >= p.min_support


def learn_actions(seq: PerceptSequence, params: ActionLearningParams | None = None, *,
                  targets: Sequence[str] | None = None, variables: Sequence[str] | None = None,
                  directions: Sequence[str] | None = None, keep_discarded: bool = False) -> list[Action]:
    """Learn an action for every target filter and behaviour (§6.4): inc and dec for scalar filters,
    dir for vector filters. Actions that are not :func:`kept` (utility below ``min_utility``, fewer
    than ``min_support`` true positives) are discarded unless ``keep_discarded``.

    ``targets`` default to every filter of ``seq``; ``variables`` (the search space) to every scalar
    filter and motor component; ``directions`` (the f_k of dir) to every other vector filter.
    """
    p = params or ActionLearningParams()
    names = list(targets) if targets is not None else list(seq.filters)
    bad = [t for t in names if t not in seq.scalars and t not in seq.vectors]
    if bad:
        raise ParameterError(f"unknown target filter(s) {', '.join(bad)}; valid: {', '.join(seq.filters)}")
    out: list[Action] = []
    for name in names:
        for b in (("inc", "dec") if name in seq.scalars else ("dir",)):
            a = learn_action(seq, name, b, p, variables=variables, directions=directions)
            if a is not None and (keep_discarded or kept(a, p)):
                out.append(a)
    return out


# --------------------------------------------------------------------------------------------------
# Rendering (Fig. 6.2, Tables 6.4–6.8)
# --------------------------------------------------------------------------------------------------

def _roman(k: int) -> str:
    vals = [(1000, "M"), (900, "CM"), (500, "D"), (400, "CD"), (100, "C"), (90, "XC"), (50, "L"), (40, "XL"),
            (10, "X"), (9, "IX"), (5, "V"), (4, "IV"), (1, "I")]
    out = ""
    for v, s in vals:
        while k >= v:
            out += s
            k -= v
    return out


def format_control(control: Sequence[float], motor_names: Sequence[str] = ("v", "omega")) -> str:
    """``(0.2 m/s, 0.0 rad/s)``."""
    parts = [f"{v:.1f} {MOTOR_UNITS.get(n, '')}".rstrip() for v, n in zip(control, motor_names)]
    return "(" + ", ".join(parts) + ")"


def render_actions(actions: Sequence[Action], *, verdicts: Sequence[Verdict] | None = None,
                   details: bool = False) -> str:
    """A table of actions laid out like Fig. 6.2 (with ``verdicts``, an "Adequate" row as in
    Tables 6.4–6.8; with ``details``, precision, recall, repeatability and support)."""
    lines: list[str] = []
    for k, a in enumerate(actions, 1):
        name = f"Action {_roman(k)}"
        ctx = " ∧ ".join(f"({c})" for c in a.context) or "∅"
        rows = [("Description", a.description()), ("Context", ctx),
                ("Control Law", format_control(a.control, a.motor_names)),
                ("Utility", f"{a.utility * 100:.0f} %" + ("" if a.utility_name == "u" else f" ({a.utility_name})"))]
        if details:
            c = a.counts
            rows.append(("Statistics", f"precision {a.precision:.2f}, recall {a.recall:.2f}, repeatability "
                                       f"{a.repeatability:.2f}; {c.n_true_positive}/{c.n_context} in context, "
                                       f"{c.n_positive} positive of {c.n_examples}"))
            if a.motor:
                rows.append(("Motor", " ∧ ".join(f"({c})" for c in a.motor)))
        if verdicts is not None:
            rows.append(("Adequate", str(verdicts[k - 1])))
        for i, (label, text) in enumerate(rows):
            lines.append(f"{name if i == 0 else '':<12}{label:<13}{text}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


# --------------------------------------------------------------------------------------------------
# Adequacy (§6.7.2)
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Requirement:
    """A constraint an adequate action must have: ``variable op value`` within ``tol``."""

    variable: str
    op: str
    value: float
    tol: float

    def met_by(self, constraints: Iterable[Constraint]) -> bool:
        return any(c.variable == self.variable and c.op == self.op and abs(c.value - self.value) <= self.tol
                   for c in constraints)


@dataclass(frozen=True)
class AdequacySpec:
    """What the experimenter knows about an action (§6.7.2): required constraints, variables that are
    irrelevant, and the kind of control law (``any``, ``turn``: v = 0, ω ≠ 0; ``turn_cw``/``turn_ccw``:
    turn with ω < 0 (clockwise: a fixed object's bearing, and so angle(τ), increases) / ω > 0;
    ``drive``: v ≠ 0, ω = 0; ``forward``/``backward``: drive with v > 0 / v < 0)."""

    required: tuple[Requirement, ...] = ()
    irrelevant: frozenset[str] = frozenset()
    control: str = "any"

    def __post_init__(self) -> None:
        object.__setattr__(self, "control", _choice(self.control, CONTROL_KINDS, "control kind"))
        object.__setattr__(self, "irrelevant", frozenset(self.irrelevant))


@dataclass(frozen=True)
class Verdict:
    adequate: bool
    reasons: tuple[str, ...] = ()

    def __str__(self) -> str:
        return "Yes" if self.adequate else "No: " + "; ".join(self.reasons)


def check_adequacy(action: Action, spec: AdequacySpec, *, tol: float = 1e-9) -> Verdict:
    """Qualitative adequacy of a learned action (§6.7.2, Table 6.3): "the actions include required
    constraints and exclude irrelevant constraints", and (Tables 6.7–6.8) move the robot the right way.
    """
    reasons: list[str] = []
    constraints = list(action.context) + list(action.motor)
    irr = sorted({c.variable for c in constraints if c.variable in spec.irrelevant})
    if irr:
        reasons.append(f"includes constraint on an irrelevant variable ({', '.join(irr)})")
    missing = sorted({r.variable for r in spec.required if not r.met_by(constraints)})
    for var in missing:
        reqs = " ∧ ".join(f"{r.variable} {'≤' if r.op == '<=' else '≥'} {r.value:.4g}"
                          for r in spec.required if r.variable == var)
        have = " ∧ ".join(str(c) for c in constraints if c.variable == var)
        reasons.append(f"constraints on {var} out of tolerance ({have}; required {reqs})" if have
                       else f"missing constraints on {var} ({reqs})")
    ctl = dict(zip(action.motor_names, action.control))
    v, w = ctl.get("v", 0.0), ctl.get("omega", 0.0)
    moving_v, moving_w = abs(v) > tol, abs(w) > tol
    if spec.control != "any" or not (moving_v or moving_w):
        if not (moving_v or moving_w):
            reasons.append("no motion")
        elif spec.control in ("turn", "turn_cw", "turn_ccw") and moving_v:
            reasons.append(f"driving to change {action.filter}")
        elif spec.control in ("turn_cw", "turn_ccw") and not moving_w:
            reasons.append(f"not turning to change {action.filter}")
        elif spec.control == "turn_cw" and w > 0:
            reasons.append(f"turning counter-clockwise (ω > 0) to increase {action.filter}")
        elif spec.control == "turn_ccw" and w < 0:
            reasons.append(f"turning clockwise (ω < 0) to decrease {action.filter}")
        elif spec.control in ("drive", "forward", "backward") and moving_w:
            reasons.append(f"turning to change {action.filter}")
        elif spec.control in ("drive", "forward", "backward") and not moving_v:
            reasons.append(f"not driving to change {action.filter}")
        elif spec.control == "forward" and v < 0:
            reasons.append(f"driving backward to change {action.filter}")
        elif spec.control == "backward" and v > 0:
            reasons.append(f"driving forward to change {action.filter}")
    return Verdict(not reasons, tuple(reasons))


_IRRELEVANT = frozenset({"robot_theta", "object_theta"})
THESIS_ADEQUACY: dict[tuple[str, str], AdequacySpec] = {
    ("angle", "inc"): AdequacySpec(irrelevant=_IRRELEVANT, control="turn_cw"),
    ("angle", "dec"): AdequacySpec(irrelevant=_IRRELEVANT, control="turn_ccw"),
    ("distance", "inc"): AdequacySpec(irrelevant=_IRRELEVANT, control="backward"),
    ("distance", "dec"): AdequacySpec(
        required=(Requirement("distance", ">=", 0.43, 0.25), Requirement("angle", ">=", 68.0, 20.0),
                  Requirement("angle", "<=", 132.0, 20.0)),
        irrelevant=_IRRELEVANT, control="forward"),
    ("location", "dir[robot_heading]"): AdequacySpec(
        required=(Requirement("distance", "<=", 0.22, 0.15), Requirement("angle", ">=", 68.0, 15.0),
                  Requirement("angle", "<=", 103.0, 15.0)),
        irrelevant=_IRRELEVANT, control="forward"),
}
"""The experimenter's knowledge behind Table 6.3 for the five actions of Fig. 6.2, with filter names
as in :class:`PerceptSequence` (robot-theta → ``robot_theta``). The tolerances are ours, wide enough
to accept every constraint the thesis calls adequate in Tables 6.4–6.8 (e.g. angle ≤ 134, ≥ 64). The
control laws' directions are those of Fig. 6.2 (I turns clockwise, II counter-clockwise, III backs
away, IV and V drive forward): with the laser facing forward the object is ahead, so only those
directions can make the effect."""


# --------------------------------------------------------------------------------------------------
# The actions file (thin shell)
# --------------------------------------------------------------------------------------------------

ACTIONS_FORMAT = "opal.actions/1"


def actions_to_json(actions: Sequence[Action], params: ActionLearningParams | None = None,
                    source: Any = None) -> str:
    """The actions document: format tag, opal version, resolved parameters, source, actions."""
    doc = {"format": ACTIONS_FORMAT, "opal_version": OPAL_VERSION,
           "params": to_dict(params or ActionLearningParams()), "source": source or {},
           "actions": [a.to_dict() for a in actions]}
    return json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False)


def actions_from_json(text: str, *, where: str = "actions") -> list[Action]:
    try:
        doc = strict_json(text)
    except ValueError as err:
        raise InputError(f"{where}: not JSON ({err})") from err
    except RecursionError as err:
        raise InputError(f"{where}: JSON nested too deeply to read") from err
    if not isinstance(doc, dict) or doc.get("format") != ACTIONS_FORMAT:
        raise InputError(f"{where}: not an actions file (expected format {ACTIONS_FORMAT!r})")
    if not isinstance(doc.get("actions"), list):
        raise InputError(f"{where}: its \"actions\" must be a list of actions, not "
                         f"{json.dumps(doc.get('actions')) if 'actions' in doc else 'missing'}")
    try:
        return [Action.from_dict(a) for a in doc["actions"]]
    except InputError as err:
        raise InputError(f"{where}: {err}") from err


def write_actions(path: str | Path, actions: Sequence[Action], params: ActionLearningParams | None = None,
                  *, source: Any = None, force: bool = False) -> Path:
    """Write the actions JSON atomically; refuses to overwrite without ``force``."""
    p = check_destination(path, force)
    text = actions_to_json(actions, params, source)
    with atomic_path(p) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return p


def read_actions(path: str | Path) -> list[Action]:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise InputError(f"{p}: no such file") from err
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{p}: cannot read ({err})") from err
    return actions_from_json(text, where=str(p))
