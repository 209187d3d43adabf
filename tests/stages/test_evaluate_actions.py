"""The actions section's adequacy specs (stages/evaluate_actions.py)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from stages.evaluate_actions import (SIM_PUSH_HALF_ANGLE, approach_half_angle, approach_probe, push_half_angle,
                                     simulator_adequacy)
from stages.errors import InputError

PROBE = ((0, 0.19, 0.99), (5, 0.19, 0.99), (10, 0.18, 0.97), (15, 0.15, 0.90), (20, 0.12, 0.80), (25, 0.05, 0.5))


def test_push_half_angle_is_the_last_bearing_of_the_contiguous_effect():
    assert push_half_angle(0.11, 0.13, PROBE) == 15.0      # 20°: cos 0.80 < 0.87
    assert push_half_angle(0.11, 0.25, PROBE) == 20.0
    assert push_half_angle(0.185, 0.13, PROBE) == 5.0
    assert push_half_angle(0.2, 0.13, PROBE) == 0.0       # not even straight ahead


def test_approach_probe_follows_the_geometry_of_one_step():
    probe = approach_probe()
    d = dict(probe)
    # straight ahead one step closes the distance by the robot's travel (0.2 m/s for 1 s, minus the
    # acceleration); off-axis by less, roughly travel·cos(bearing) and less for near objects
    assert 0.18 < d[0] <= 0.2
    assert all(a >= b - 0.005 for (_, a), (_, b) in zip(probe[:-1], probe[1:]))
    assert d[60] < 0.2 * math.cos(math.radians(60)) and d[80] < 0.02
    assert approach_half_angle(0.1, probe) < math.degrees(math.acos(0.1 / 0.2))


def test_approach_half_angle_is_the_last_bearing_of_the_contiguous_effect():
    probe = ((0, 0.19), (5, 0.18), (10, 0.12), (15, 0.2))
    assert approach_half_angle(0.15, probe) == 5.0
    assert approach_half_angle(0.195, probe) == 0.0
    assert approach_half_angle(0.18, probe) == 0.0      # 5°: −δ of exactly ε is no effect (−δ > ε)


def test_simulator_adequacy_derives_the_required_constraints():
    spec = simulator_adequacy(0.1)
    iv = spec[("distance", "dec")]
    half = approach_half_angle(0.1, approach_probe())
    req = {(r.variable, r.op): r.value for r in iv.required}
    assert req[("angle", ">=")] == 90.0 - half and req[("angle", "<=")] == 90.0 + half
    assert req[("distance", ">=")] == 0.14 + 0.1
    v = spec[("location", "dir[robot_heading]")]
    assert {(r.variable, r.op): r.value for r in v.required}[("angle", "<=")] == 90.0 + SIM_PUSH_HALF_ANGLE
    assert v.control == "forward" and "robot_theta" in v.irrelevant


def test_simulator_adequacy_sets_v_s_window_from_its_epsilon_and_epsilon_prime():
    from stages.evaluate_actions import push_probe

    # without a learned V: the bumper's ±27° on both sides
    v = simulator_adequacy(0.1)[("location", "dir[robot_heading]")]
    req = {(r.variable, r.op): r.value for r in v.required}
    assert req[("angle", ">=")] == 90.0 - SIM_PUSH_HALF_ANGLE and req[("distance", "<=")] == 0.25
    # with V's (ε, ε') = (0.05, 0.3): the probed bearings pushed by > 0.05 m within cos > 0.7 (ε, ε' in
    # that order: (0.3, 0.05) asks for pushes of 0.3 m, which no bearing gives)
    half = push_half_angle(0.05, 0.3, push_probe())
    assert half > 0.0 and push_half_angle(0.3, 0.05, push_probe()) == 0.0
    v = simulator_adequacy(0.1, push=(0.05, 0.3))[("location", "dir[robot_heading]")]
    req = {(r.variable, r.op): r.value for r in v.required}
    assert (req[("angle", ">=")], req[("angle", "<=")]) == (90.0 - half, 90.0 + half)


def test_window_gains_count_seeds_by_strict_improvement():
    from stages.evaluate_actions import window_gains

    u = {1: {"learned": 0.5, "no_angle": 0.5, "lower": 0.55, "upper": 0.4, "window": 0.6},
         2: {"learned": 0.6, "no_angle": 0.6, "lower": 0.5, "upper": 0.5, "window": 0.6}}
    # the window beats the learned context on seed 1 only (a tie on 2 is no gain); one bound alone
    # (the better of the two: lower on seed 1) raises U over no angle constraint on seed 1 only
    assert window_gains(u) == (1, 1)


def test_judged_actions_set_iv_s_requirements_from_the_learned_iv():
    from stages.evaluate_actions import judged_actions
    from tests.stages.test_learn_actions import planted

    acts, verdicts, e_d, push = judged_actions(planted(0), "u", targets=("angle", "distance"))
    iv = next(a for a in acts if (a.filter, a.behaviour) == ("distance", "dec"))
    assert e_d == iv.epsilon and e_d != 0.19 and push is None
    assert verdicts["IV"][0] is iv
    # IV is judged against the requirements its own ε implies: distance ≥ bumper + ε
    spec = simulator_adequacy(e_d)[("distance", "dec")]
    assert {(r.variable, r.op): r.value for r in spec.required}[("distance", ">=")] == 0.14 + iv.epsilon
    from stages.learn_actions import check_adequacy
    assert verdicts["IV"][1] == check_adequacy(iv, spec)


def push_cases(cases):
    """A percept sequence of one two-step trial per case ``(angle, distance, v, location at t, location at
    t+1)``, the robot heading +x; the command at a trial's second step is 0 (it makes no example: δ needs
    a next step)."""
    import numpy as np

    from stages.learn_actions import PerceptSequence

    rows = [(seg, a, d, v if k == 0 else 0.0, loc) for seg, (a, d, v, l0, l1) in enumerate(cases)
            for k, loc in enumerate((l0, l1))]
    return PerceptSequence(
        scalars={"angle": [r[1] for r in rows], "distance": [r[2] for r in rows]},
        vectors={"location": [r[4] for r in rows], "robot_heading": [(1.0, 0.0)] * len(rows)},
        motor=np.array([(r[3], 0.0) for r in rows]), segment=np.array([r[0] for r in rows]))


def push_action(angle_lo):
    """A learned V (ε 0.1, ε' 0.15; distance ≤ 0.22 ∧ angle ≥ ``angle_lo``; v ≥ 0.2) and a spec requiring
    distance ≤ 0.25 and 50 ≤ angle ≤ 130."""
    from types import SimpleNamespace

    from stages.learn_actions import AdequacySpec, Constraint, Requirement

    action = SimpleNamespace(filter="location", behaviour="dir[robot_heading]", epsilon=0.1, epsilon_prime=0.15,
                             context=(Constraint("distance", "<=", 0.22), Constraint("angle", ">=", angle_lo)),
                             motor=(Constraint("v", ">=", 0.2),))
    spec = AdequacySpec(required=(Requirement("distance", "<=", 0.25, 0.1), Requirement("angle", ">=", 50.0, 20.0),
                                  Requirement("angle", "<=", 130.0, 20.0)))
    return action, spec


def test_window_counts_score_approach_bounds_with_the_scalar_labels():

    import numpy as np

    from stages.evaluate_actions import window_counts
    from stages.learn_actions import AdequacySpec, Constraint, PerceptSequence, Requirement

    # one trial of two steps per case: (angle at t, distance at t, v, angle at t+1, distance at t+1)
    cases = [(90, 1.0, 0.2, 90, 0.8),        # in the window: closes 0.2 m (positive)
             (100, 1.0, 0.2, 100, 0.98),     # in the window: hardly closes
             (140, 1.0, 0.2, 145, 0.85),     # above the window: closes 0.15 m (positive)
             (40, 1.0, 0.2, 45, 0.85),       # below it and below the learned angle ≥ 60 (positive)
             (90, 1.0, 0.0, 90, 1.0),        # not in the motor set
             (90, 0.25, 0.2, 90, 0.1),       # closer than the distance bound: positive, out of the context
             (90, 1.0, 0.2, 90, 1.15)]       # in the window, the distance grew: no approach (q_dec, not ‖δ‖)
    rows = [(seg, a, d, v if k == 0 else 0.0) for seg, (a0, d0, v, a1, d1) in enumerate(cases)
            for k, (a, d) in enumerate(((a0, d0), (a1, d1)))]
    seq = PerceptSequence(scalars={"angle": [r[1] for r in rows], "distance": [r[2] for r in rows]},
                          vectors={}, motor=np.array([(r[3], 0.0) for r in rows]),
                          segment=np.array([r[0] for r in rows]))
    action = SimpleNamespace(filter="distance", behaviour="dec", epsilon=0.1, epsilon_prime=None,
                             context=(Constraint("distance", ">=", 0.3), Constraint("angle", ">=", 60.0)),
                             motor=(Constraint("v", ">=", 0.2),))
    spec = AdequacySpec(required=(Requirement("distance", ">=", 0.3, 0.15), Requirement("angle", ">=", 50.0, 20.0),
                                  Requirement("angle", "<=", 130.0, 20.0)))
    c = window_counts(seq, action, spec)
    got = {k: (x.n_context, x.n_true_positive, x.n_positive, x.n_repeat) for k, x in c.items()}
    assert got == {"learned": (4, 2, 4, 4),      # cases 1-3, 7; 3's next bearing 145 is still ≥ 60
                   "no_angle": (5, 3, 4, 5),     # cases 1-4, 7
                   "lower": (4, 2, 4, 4),        # angle ≥ 50 keeps 1-3, 7
                   "upper": (4, 2, 4, 4),        # angle ≤ 130 keeps 1, 2, 4, 7
                   "window": (3, 1, 4, 3)}       # cases 1, 2, 7


def test_push_window_evidence_counts_examples_and_failures_by_side_of_the_window():


    from stages.evaluate_actions import push_window_evidence

    nan = math.nan
    # one trial of two steps per case: (angle, distance, v, location at t, location at t+1)
    cases = [(90, 0.15, 0.2, (0, 0), (0.15, 0)),         # inside: pushed along the heading
             (100, 0.15, 0.2, (0, 0), (0.02, 0)),        # inside: hardly moved (fails both)
             (30, 0.15, 0.2, (0, 0), (0.075, 0.13)),     # outside: 0.15 m but 60° off (fails dir only)
             (150, 0.15, 0.2, (0, 0), (nan, nan)),       # outside: lost at t+1 (fails both)
             (20, 0.15, 0.2, (nan, nan), (nan, nan)),    # outside, not localised: a step, no example
             (90, 0.15, 0.0, (0, 0), (0.0, 0)),          # not in the motor set
             (30, 0.5, 0.2, (0, 0), (0.15, 0))]          # beyond the bumper: neither
    seq = push_cases(cases)
    action, spec = push_action(60.0)
    ev = push_window_evidence(seq, action, spec)
    assert ev == {"inside": 2, "inside_failing_mag": 1, "inside_failing_dir": 1,
                  "outside": 2, "outside_failing_mag": 1, "outside_failing_dir": 2,
                  "outside_steps": 3, "outside_steps_unlocalised": 1}


def test_positive_rates_are_the_share_of_examples_past_the_minimum_effect():
    import numpy as np

    from stages.evaluate_actions import positive_rates
    from stages.learn_actions import PerceptSequence

    # one trial: the angle steps by 20, 0, 20, 5, 20 degrees (4 of 5 steps are examples of δ; one ⊥)
    angle = [10.0, 30.0, 30.0, 50.0, 55.0, math.nan]
    loc = [(0.0, 0.0), (0.0, 0.0), (0.3, 0.0), (0.3, 0.0), (0.35, 0.0), (0.35, 0.0)]
    seq = PerceptSequence(scalars={"angle": angle}, vectors={"location": loc}, motor=np.zeros((6, 2)),
                          segment=np.zeros(6, dtype=int))
    r = positive_rates(seq, {("angle", "inc"): 12.0, ("angle", "dec"): 12.0, ("location", "dir"): 0.21})
    assert r["I"] == 2 / 5          # 20, 20 of the five steps from a defined angle (the last next is ⊥)
    assert r["II"] == 0.0
    assert r["V"] == 1 / 5          # ‖δ‖ 0.3 once of the five location steps


def test_window_utilities_score_the_angle_bounds_as_the_search_does():

    import pytest

    from stages.evaluate_actions import window_utilities

    nan = math.nan
    # one trial of two steps per case: (angle, distance, v, location at t, location at t+1)
    cases = [(90, 0.15, 0.2, (0, 0), (0.15, 0)),         # in the window: moved 0.15 m (positive)
             (100, 0.15, 0.2, (0, 0), (0.02, 0)),        # in the window: hardly moved
             (140, 0.15, 0.2, (0, 0), (0.075, 0.13)),    # above the window: moved 0.15 m (positive)
             (150, 0.15, 0.2, (0, 0), (nan, nan)),       # above the window: lost at t+1 (negative, leaves C)
             (90, 0.15, 0.0, (0, 0), (0.0, 0)),          # not in the motor set
             (30, 0.5, 0.2, (0, 0), (0.15, 0))]          # beyond the bumper: positive, out of the context
    seq = push_cases(cases)
    action, spec = push_action(95.0)
    u = window_utilities(seq, action, spec)
    # three positives among six examples; U = (precision · recall · repeatability)^(1/3)
    assert u["learned"] == pytest.approx((1 / 3 * 1 / 3 * 2 / 3) ** (1 / 3))       # cases 2, 3, 4: tp 1
    assert u["no_angle"] == pytest.approx((2 / 4 * 2 / 3 * 3 / 4) ** (1 / 3))      # cases 1-4: tp 2
    assert u["lower"] == pytest.approx(u["no_angle"])                               # angle ≥ 50 keeps 1-4
    assert u["upper"] == pytest.approx((1 / 2 * 1 / 3 * 2 / 2) ** (1 / 3))         # cases 1, 2
    assert u["window"] == pytest.approx(u["upper"])


def test_family_optimum_is_the_best_rule_of_the_grid_by_brute_force():
    import itertools

    import numpy as np
    import pytest

    from stages.evaluate_actions import family_optimum
    from stages.learn_actions import AdequacySpec, Constraint, PerceptSequence, Requirement, context_counts
    from stages.learn_actions import behaviour_labels, examples

    rng = np.random.default_rng(3)
    T = 3000
    angle = rng.uniform(0, 180, T).round(1)
    dist = rng.uniform(0.1, 1.5, T).round(3)
    motor = np.column_stack([rng.choice([-0.2, 0.0, 0.2], T), rng.choice([-0.4, 0.0, 0.4], T)])
    # distance falls by 0.2 on straight forward drives inside 60-120° beyond 0.4 m, by 0.05 otherwise
    drop = np.where((motor[:, 0] > 0) & (motor[:, 1] == 0) & (angle >= 60) & (angle <= 120) & (dist >= 0.4), 0.2, 0.05)
    seg = np.repeat(np.arange(T // 2), 2)
    dist[1::2] = dist[0::2] - drop[0::2]
    angle[1::2] = np.clip(angle[0::2] + rng.normal(0, 5, T // 2), 0, 180)
    seq = PerceptSequence(scalars={"angle": angle, "distance": dist}, vectors={}, motor=motor, segment=seg)
    action = SimpleNamespace(filter="distance", behaviour="dec", epsilon=0.1, epsilon_prime=None, context=(),
                             motor=(Constraint("v", ">=", 0.2),))
    spec = AdequacySpec(required=(Requirement("distance", ">=", 0.4, 0.15), Requirement("angle", ">=", 60.0, 15.0),
                                  Requirement("angle", "<=", 120.0, 15.0)))
    f = family_optimum(seq, action, spec, angle_step=15.0, distance_step=0.1)
    ex = examples(seq, "distance", 0, True)
    y = behaviour_labels(seq, ex, "dec", 0.1, None)
    fin = ex.xt["distance"][np.isfinite(ex.xt["distance"])]
    d_grid = np.round(np.arange(np.floor(fin.min() / 0.1) * 0.1, fin.max() + 0.05, 0.1), 6)
    best = -1.0
    for omega, d, lo, hi in itertools.product(
            ([], [("omega", "<=", 0.0)], [("omega", ">=", 0.0)], [("omega", "<=", 0.0), ("omega", ">=", 0.0)]),
            [None, *d_grid], [None, *np.arange(0, 90, 15.0)], [None, *np.arange(105, 181, 15.0)]):
        ctx = [c for c in (None if d is None else ("distance", ">=", float(d)),
                           None if lo is None else ("angle", ">=", float(lo)),
                           None if hi is None else ("angle", "<=", float(hi))) if c is not None]
        c = context_counts(ex, y, ctx, [("v", ">=", 0.2), *omega])
        if c.n_true_positive >= 5:
            best = max(best, c.utility("u"))
    assert f["optimum"][0] == pytest.approx(best)
    # the planted rule is the optimum (on the grid): straight forward drives at 60-120°; the distance bound
    # trades the 0.3-0.4 m examples' precision against repeatability (a 0.2 m step leaves d ≥ 0.4)
    _, ctx, mot, counts = f["optimum"]
    bounds = {(c.variable, c.op): round(c.value, 6) for c in ctx}
    assert bounds[("angle", ">=")] == 60.0 and bounds[("angle", "<=")] == 120.0
    assert 0.2 <= bounds[("distance", ">=")] <= 0.4
    assert {(c.variable, c.op) for c in mot} == {("v", ">="), ("omega", "<="), ("omega", ">=")}
    assert f["best_adequate"][0] == f["optimum"][0] and counts.precision > 0.8
    assert f["learned"] == pytest.approx(context_counts(ex, y, (), action.motor).utility("u"))
    # a bound at or below every observed distance excludes nothing, so it meets no requirement: with
    # one only such a bound could meet (0.05 ± 0.1, the distances from 0.1 up), no rule is adequate
    loose = AdequacySpec(required=(Requirement("distance", ">=", 0.05, 0.1),))
    assert 0.1 <= fin.min() < 0.15
    assert family_optimum(seq, action, loose, angle_step=15.0, distance_step=0.1)["best_adequate"] is None


def _heading_action(context, control, epsilon=0.134, epsilon_prime=0.34, behaviour="dir[robot_heading]"):
    from stages.learn_actions import Action, Constraint, Counts
    return Action(filter="heading", behaviour=behaviour, epsilon=epsilon,
                  context=tuple(Constraint(*c) for c in context), motor=(), control=control, utility=0.5,
                  precision=0.25, recall=0.5, repeatability=0.9, epsilon_prime=epsilon_prime,
                  counts=Counts(n_examples=100, n_positive=10, n_context=20, n_true_positive=5, n_repeat=18))


def test_heading_trial_pushes_turn_the_bin_but_standing_still_does_not():
    from stages.evaluate_actions import TRIAL_BEARINGS_DEG, TRIAL_GAPS, heading_trial
    n = len(TRIAL_BEARINGS_DEG) * len(TRIAL_GAPS) * 8
    still = heading_trial(_heading_action([("distance", "<=", 0.32)], (0.0, 0.0)))
    assert still["placements"] == n and 0 < still["in_context"] < n      # the farthest gaps are out of it
    assert still["succeeded"] == 0 and still["turned"] == 0 and still["median_turn_deg"] == 0.0
    push = heading_trial(_heading_action([("distance", "<=", 0.32)], (0.2, 0.0)))
    assert push["in_context"] == still["in_context"]
    # pushes off-centre turn the bin, some by more than ε's 7.7°, but not most: the thesis's "slides off"
    assert 0 < push["succeeded"] <= push["turned"] < push["in_context"] / 2
    assert push["rate"] == pytest.approx(push["succeeded"] / push["in_context"])
    # any turn at all counts when ε is 0 and ε' lets every direction through (cos > −1): more successes
    loose = heading_trial(_heading_action([("distance", "<=", 0.32)], (0.2, 0.0), epsilon=0.0, epsilon_prime=2.0))
    assert loose["succeeded"] > push["succeeded"]


def test_heading_trial_context_and_refusals():
    from stages.evaluate_actions import heading_trial
    none = heading_trial(_heading_action([("distance", ">=", 5.0)], (0.2, 0.0)))
    assert none["in_context"] == 0 and none["rate"] is None and none["median_turn_deg"] is None
    narrow = heading_trial(_heading_action([("distance", "<=", 0.32), ("angle", ">=", 80), ("angle", "<=", 100),
                                            ("robot_theta", "<=", 1.0)], (0.2, 0.0)))
    wide = heading_trial(_heading_action([("distance", "<=", 0.32)], (0.2, 0.0)))
    assert 0 < narrow["in_context"] < wide["in_context"] and narrow["unchecked"] == ["robot_theta"]
    with pytest.raises(InputError, match="not a heading action in the robot's heading"):
        heading_trial(_heading_action([], (0.2, 0.0), behaviour="dir[location]"))


def test_trial_verdict_reads_the_rates():
    from stages.evaluate_actions import _trial_verdict
    assert _trial_verdict({"heading_actions_seed1": 0}) == ""
    low = _trial_verdict({"heading_trial_rate_seed1": 0.12, "heading_trial_rate_seed4": 0.08, "x": 1})
    assert "from 8–12 % of them" in low and "none is reliable" in low
    assert "works from most" in _trial_verdict({"heading_trial_rate_seed2": 0.7})
