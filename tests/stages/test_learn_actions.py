"""Learning actions (§6.3–§6.4, §6.7.2): the Parzen threshold, the rule's counts by hand, the greedy
search on a planted rule, α for a vector filter, the control law, the utility variants, the JSON
round trip and the adequacy checker."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pytest

from stages.errors import InputError, OutputError, ParameterError
from stages.learn_actions import (THESIS_ADEQUACY, UTILITIES, Action, ActionLearningParams, AdequacySpec,
                                  Constraint, ControlLaw, Counts, PerceptSequence, Requirement, check_adequacy,
                                  choose_alpha, control_command, deltas, direction_cosine, effect_rates, kept,
                                  learn_action, learn_actions, parzen_threshold, read_actions, render_actions,
                                  rule_counts, threshold_samples, utility_values, Verdict, write_actions)

BABBLING = np.array([(v, w) for v in (-0.2, 0.0, 0.2) for w in (-0.4, 0.0, 0.4)])
IRRELEVANT = {"robot_theta", "object_theta"}


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def planted(seed: int, n: int = 600, seg_len: int = 100, p_fail: float = 0.05, p_spurious: float = 0.02,
            p_teleport: float = 0.05) -> PerceptSequence:
    """Babbling-like percepts with the planted rule 68 ≤ angle ≤ 132 ∧ distance ≥ 0.5 ∧ v > 0 ⇒
    distance decreases by 0.2 (Fig. 6.2's Action IV), failing 5 % of the time and happening
    spuriously 2 % of the time elsewhere. angle (beam-index degrees) is a reflected random walk over
    [0, 180]; distance a walk in [0.1, 3] m that jumps anywhere 5 % of the time; robot_theta turns with
    ω (irrelevant); object_theta drifts (irrelevant)."""
    rng = np.random.default_rng(seed)
    v = rng.choice([-0.2, 0.0, 0.2], n)
    w = rng.choice([-0.4, 0.0, 0.4], n)
    angle, dist, rth, oth = (np.empty(n) for _ in range(4))
    for t in range(n):
        if t % seg_len == 0:
            angle[t], dist[t] = rng.uniform(0, 180), rng.uniform(0.1, 3.0)
            rth[t], oth[t] = rng.uniform(-np.pi, np.pi, 2)
        if t + 1 == n or (t + 1) % seg_len == 0:
            continue
        rule = v[t] > 0 and 68 <= angle[t] <= 132 and dist[t] >= 0.5
        effect = -0.2 if (rng.random() > p_fail if rule else rng.random() < p_spurious) else 0.0
        d = dist[t] + effect + rng.normal(0, 0.02)
        if rng.random() < p_teleport:
            d = rng.uniform(0.1, 3.0)
        dist[t + 1] = np.clip(d, 0.1, 3.0)
        a = abs(angle[t] + rng.normal(0, 10))
        angle[t + 1] = 180 - abs(180 - a)
        rth[t + 1] = _wrap(rth[t] + w[t] + rng.normal(0, 0.05))
        oth[t + 1] = _wrap(oth[t] + rng.normal(0, 0.05))
    return PerceptSequence(scalars={"angle": angle, "distance": dist, "robot_theta": rth, "object_theta": oth},
                           vectors={}, motor=np.c_[v, w], segment=np.arange(n) // seg_len)


def pushes(seed: int, n: int = 800, seg_len: int = 100, slip: float = 0.3) -> PerceptSequence:
    """Pushing: when distance ≤ 0.22 ∧ 68 ≤ angle ≤ 103 ∧ v > 0 the object's location moves 0.2 m in
    the robot's heading turned by a slip ~ N(0, slip) rad; otherwise it jitters by 1 cm, and 2 % of
    steps jump 0.2 m in a random direction (tracking glitches)."""
    rng = np.random.default_rng(seed)
    v = rng.choice([-0.2, 0.0, 0.2], n)
    w = rng.choice([-0.4, 0.0, 0.4], n)
    phi = np.empty(n)
    angle, dist, rth = np.empty(n), np.empty(n), np.empty(n)
    loc, rloc, head = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    for t in range(n):
        if t % seg_len == 0:
            phi[t] = rng.uniform(-np.pi, np.pi)
            angle[t], dist[t] = rng.uniform(50, 120), rng.uniform(0.15, 0.35)
            loc[t], rloc[t] = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)
            head[t] = [math.cos(phi[t] + 1.0), math.sin(phi[t] + 1.0)]
        rth[t] = _wrap(phi[t])
        if t + 1 == n or (t + 1) % seg_len == 0:
            continue
        push = dist[t] <= 0.22 and 68 <= angle[t] <= 103 and v[t] > 0
        if push:
            b = phi[t] + rng.normal(0, slip)
            step = 0.2 * np.array([math.cos(b), math.sin(b)])
        elif rng.random() < 0.02:
            b = rng.uniform(-np.pi, np.pi)
            step = 0.2 * np.array([math.cos(b), math.sin(b)])
        else:
            step = rng.normal(0, 0.01, 2)
        loc[t + 1] = loc[t] + step
        rloc[t + 1] = rloc[t] + rng.normal(0, 0.05, 2)
        phi[t + 1] = phi[t] + w[t] + rng.normal(0, 0.02)
        ang = head[t] @ [[0, 1], [-1, 0]] * rng.normal(0, 0.05) + head[t]
        head[t + 1] = ang / np.linalg.norm(ang)
        angle[t + 1] = np.clip(angle[t] + rng.normal(0, 6), 0, 180)
        dist[t + 1] = np.clip(dist[t] + rng.normal(0, 0.03), 0.15, 0.35) if rng.random() > 0.1 \
            else rng.uniform(0.15, 0.35)
    heading_vec = np.c_[np.cos(phi), np.sin(phi)]
    return PerceptSequence(scalars={"angle": angle, "distance": dist, "robot_theta": rth},
                           vectors={"location": loc, "robot_location": rloc, "robot_heading": heading_vec,
                                    "heading": head},
                           motor=np.c_[v, w], segment=np.arange(n) // seg_len)


def _action(filter: str, behaviour: str, context=(), motor=(), control=(0.2, 0.0), epsilon=0.19,
            epsilon_prime=None) -> Action:
    return Action(filter=filter, behaviour=behaviour, epsilon=epsilon, epsilon_prime=epsilon_prime,
                  context=tuple(Constraint.from_any(c) for c in context),
                  motor=tuple(Constraint.from_any(c) for c in motor), control=control, utility=0.6,
                  precision=0.6, recall=0.6, repeatability=0.6, counts=Counts(100, 20, 20, 12, 12))


# ------------------------------------------------------------------------------------ Parzen window

def test_threshold_samples_are_delta_minus_delta_or_the_norm():
    d = np.array([0.5, -2.0, np.nan])
    assert threshold_samples(d, "inc").tolist() == [0.5, -2.0]
    assert threshold_samples(d, "dec").tolist() == [-0.5, 2.0]
    v = np.array([[3.0, 4.0], [np.nan, 1.0], [0.0, -1.0]])
    assert threshold_samples(v, "dir").tolist() == [5.0, 1.0]


def test_parzen_threshold_lies_at_the_density_minimum_of_a_bimodal_sample():
    rng = np.random.default_rng(3)
    x = np.r_[rng.normal(0.0, 0.02, 500), rng.normal(0.2, 0.02, 100)]
    got = parzen_threshold(x)
    # minimum of (5/6) N(0, .02) + (1/6) N(.2, .02): 5 exp(-x²/2s²) = exp(-(x-.2)²/2s²)
    s2 = 0.02 ** 2
    x_star = (0.04 + 2 * s2 * math.log(5)) / 0.4
    assert got.rule == "minimum"
    assert 0.06 < got.epsilon < 0.16
    assert abs(got.epsilon - x_star) < 0.03


def test_parzen_threshold_falls_back_to_one_sigma_on_a_unimodal_sample():
    rng = np.random.default_rng(4)
    x = rng.normal(0.01, 0.05, 600)
    got = parzen_threshold(x)
    assert got.rule == "sigma"
    assert np.isclose(got.epsilon, x.mean() + x.std(ddof=1))


def test_parzen_threshold_ignores_the_quanta_of_a_quantised_percept():
    rng = np.random.default_rng(5)
    x = np.round(np.r_[rng.normal(0, 0.006, 500), rng.normal(0.2, 0.02, 100)], 2)   # 1 cm ranges
    assert 0.03 < parzen_threshold(x).epsilon < 0.17
    no_floor = ActionLearningParams(parzen_min_bandwidth_gaps=0.0)
    assert parzen_threshold(x, no_floor).epsilon < 0.01     # a spurious minimum between quanta


def test_parzen_threshold_as_such_stops_at_a_small_bump_the_valley_test_passes_over():
    """A cluster of 1 % of the samples at 0.1, between no change and the 0.25 effect: the first valley
    (ours) passes over it, §6.4's first local minimum as such (the report's diagnosis) stops before it."""
    from stages.evaluate_actions import LITERAL_MINIMUM

    rng = np.random.default_rng(6)
    x = np.r_[rng.normal(0.0, 0.02, 800), rng.normal(0.1, 0.004, 10), rng.normal(0.25, 0.02, 190)]
    ours, literal = parzen_threshold(x), parzen_threshold(x, ActionLearningParams(**LITERAL_MINIMUM))
    assert ours.rule == literal.rule == "minimum"
    assert 0.06 < literal.epsilon < 0.1 < ours.epsilon < 0.2


def test_parzen_threshold_without_samples_is_an_input_error():
    with pytest.raises(InputError, match="no finite samples"):
        parzen_threshold(np.array([np.nan]))


def test_parzen_bandwidth_rules_by_hand():
    from stages.learn_actions import parzen_bandwidth

    no_floor = ActionLearningParams(parzen_min_bandwidth_gaps=0.0)
    # eight zeros and 1, 2: both quartiles are 0, so Silverman's min(σ, IQR/1.34) falls back to σ
    # (σ² = (8·0.3² + 0.7² + 1.7²)/9 = 4.1/9), not to a zero width
    x = np.array([0.0] * 8 + [1.0, 2.0])
    assert np.isclose(parzen_bandwidth(x, no_floor), 0.9 * math.sqrt(4.1 / 9) * 10 ** -0.2)
    # Scott: 1.06·σ·n^-1/5; 0, 1, 3, 4 have σ² = 10/3
    scott = ActionLearningParams(parzen_bandwidth_rule="scott", parzen_min_bandwidth_gaps=0.0)
    assert np.isclose(parzen_bandwidth(np.array([0.0, 1.0, 3.0, 4.0]), scott), 1.06 * math.sqrt(10 / 3) * 4 ** -0.2)


def test_parzen_density_is_a_normalised_kernel_sum_on_a_grid_from_below_zero():
    from stages.learn_actions import parzen_density

    x = np.array([0.3, 0.537])
    grid, dens = parzen_density(x, 0.1, 0.0125)
    # the grid starts 8h below min(x, 0) = 0, so the density between 0 and the samples is on it
    assert np.isclose(grid[0], -0.8) and grid[-1] >= 0.537 + 0.8
    # a density (the figure plots it): integral 1, and linear binning keeps the first moment, the samples' mean
    assert np.isclose(dens.sum() * 0.0125, 1.0)
    assert np.isclose((grid * dens).sum() / dens.sum(), x.mean(), rtol=0, atol=1e-9)


def test_parzen_threshold_sees_no_minimum_in_the_empty_stretch_below_the_samples():
    # ‖δ‖-like samples all near 1: the density is exactly 0 between 0 and the samples (the kernel is cut
    # at 8h); that flat stretch is no valley, so no minimum above zero and the one-σ fallback
    x = 1.0 + 0.02 * np.linspace(-1.5, 1.5, 500)
    got = parzen_threshold(x)
    assert got.rule == "sigma" and np.isclose(got.epsilon, x.mean() + x.std(ddof=1))


def test_parzen_threshold_valley_floor_is_the_lowest_density_since_the_first_minimum():
    """Clusters of 50, 12 and 16 samples at 0, 0.2 and 0.35 (evenly spread over ±1.5 sd: 0.025, 0.015,
    0.025; h ≈ 0.053). The density has minima m1 ≈ 0.135 (0.89) and m2 ≈ 0.27 (1.06); the bump after m1
    peaks at 1.16 (0.89 > 0.7 × 1.16: too shallow), the one after m2 at 1.40: the valley's floor so far,
    0.89, is below 0.7 × 1.40 = 0.98, though m2 itself (1.06) is not. ε is the floor, at m1."""
    x = np.concatenate([c + s * np.linspace(-1.5, 1.5, k) for c, s, k in ((0.0, 0.025, 50), (0.2, 0.015, 12),
                                                                           (0.35, 0.025, 16))])
    got = parzen_threshold(x)
    assert got.rule == "minimum" and 0.12 < got.epsilon < 0.15


def test_parzen_threshold_one_sigma_fallback_is_not_below_zero():
    # samples of a filter that mostly falls (δ of inc around −1): mean + σ ≈ −0.91, ε is 0
    got = parzen_threshold(-1.0 + 0.1 * np.linspace(-1.5, 1.5, 200))
    assert got.rule == "sigma" and got.epsilon == 0.0


# ------------------------------------------------------------------------------- counts by hand

def _hand_sequence(valid=None) -> PerceptSequence:
    x = [1.0, 0.8, 0.6, 0.6, 0.4, 2.0, 2.0, 1.8]
    a = [5, 5, 1, 5, 5, 5, 1, 9]
    v = [0.2, 0.2, 0.2, 0.0, 0.2, 0.2, 0.2, 0.0]
    return PerceptSequence(scalars={"x": x, "a": a}, vectors={}, motor=np.c_[v, np.zeros(8)],
                           segment=np.array([0, 0, 0, 0, 0, 1, 1, 1]), valid=valid)


def test_deltas_are_never_formed_across_segments():
    t, d = deltas(_hand_sequence(), "x")
    assert t.tolist() == [0, 1, 2, 3, 5, 6]
    assert np.allclose(d, [-0.2, -0.2, 0.0, -0.2, 0.0, -0.2])


def test_precision_recall_repeatability_by_hand():
    # examples t = 0,1,2,3,5,6; dec labels (−δ > 0.1): 1 1 0 1 0 1 (4 positive)
    # C = a ≥ 3 holds at t = 0,1,3,5; M = v ≥ 0.2 at t = 0,1,2,5,6 → classified t = 0,1,5 (TP 0,1)
    # z_{t+1} ∈ C: a1 = 5 yes, a2 = 1 no, a6 = 1 no → 1 of 3
    c = rule_counts(_hand_sequence(), "x", "dec", 0.1, [("a", ">=", 3)], [("v", ">=", 0.2)])
    assert c == Counts(n_examples=6, n_positive=4, n_context=3, n_true_positive=2, n_repeat=1)
    assert np.isclose(c.precision, 2 / 3) and np.isclose(c.recall, 1 / 2) and np.isclose(c.repeatability, 1 / 3)
    assert np.isclose(c.utility("u"), (2 / 3 * 1 / 2 * 1 / 3) ** (1 / 3))
    # the object unseen at row 7: x7 = ⊥ makes t = 6 (outside the context) an example whose effect
    # failed (lost_as_negative, the default) ...
    valid = np.ones(8, dtype=bool)
    valid[7] = False
    c2 = rule_counts(_hand_sequence(valid), "x", "dec", 0.1, [("a", ">=", 3)], [("v", ">=", 0.2)])
    assert c2 == Counts(n_examples=6, n_positive=3, n_context=3, n_true_positive=2, n_repeat=1)
    # ... or, with lost_as_negative False, removes the example
    c2b = rule_counts(_hand_sequence(valid), "x", "dec", 0.1, [("a", ">=", 3)], [("v", ">=", 0.2)],
                      lost_as_negative=False)
    assert c2b == Counts(n_examples=5, n_positive=3, n_context=3, n_true_positive=2, n_repeat=1)
    # an object lost at t + 1 leaves every context, the empty one too: with C = ∅ and M = v ≥ 0.2,
    # t = 6 is classified (v6 = 0.2), a false positive, and not repeatable (TP: t = 0, 1)
    c2c = rule_counts(_hand_sequence(valid), "x", "dec", 0.1, [], [("v", ">=", 0.2)])
    assert c2c == Counts(n_examples=6, n_positive=3, n_context=5, n_true_positive=2, n_repeat=4)
    # one step of motor lag pairs δ_t with u_{t−1}: t = 0 and t = 5 have no earlier command in their
    # segment, so the examples are t = 1, 2, 3, 6 with u0, u1, u2, u5 = 0.2 → all four classified
    c3 = rule_counts(_hand_sequence(), "x", "dec", 0.1, [], [("v", ">=", 0.2)], motor_lag=1)
    assert c3 == Counts(n_examples=4, n_positive=3, n_context=4, n_true_positive=3, n_repeat=4)


def test_a_constraint_on_an_unperceived_percept_is_not_satisfied():
    assert Constraint("a", ">=", 1.0).holds(np.array([2.0, np.nan, 0.0])).tolist() == [True, False, False]
    assert Constraint("a", "<=", 1.0).holds(np.array([2.0, np.nan, 0.0])).tolist() == [False, False, True]
    with pytest.raises(ParameterError, match="unknown operator"):
        Constraint("a", "<", 1.0)


def test_circular_filters_wrap_their_change():
    seq = PerceptSequence(scalars={"robot_theta": [3.1, -3.1, -3.0]}, vectors={}, motor=np.zeros((3, 2)),
                          segment=np.zeros(3, dtype=np.int64))
    assert np.allclose(deltas(seq, "robot_theta")[1], [2 * np.pi - 6.2, 0.1])


def test_effects_are_strict_and_short_references_have_no_direction():
    from stages.learn_actions import q_dec, q_inc

    # eq. 6.4: δ > ε, not ≥ (a change of exactly ε is no effect)
    assert q_inc(np.array([0.1, 0.2]), 0.1).tolist() == [False, True]
    assert q_dec(np.array([-0.1, -0.2]), 0.1).tolist() == [False, True]
    # a reference f_k shorter than min_norm has no direction, as a short δ has none
    c = direction_cosine(np.array([[1.0, 0.0], [1.0, 0.0], [0.1, 0.0]]),
                         np.array([[0.1, 0.0], [1.0, 1.0], [1.0, 0.0]]), 0.5)
    assert np.isnan(c[0]) and np.isclose(c[1], 1 / math.sqrt(2)) and np.isnan(c[2])


# ------------------------------------------------------------------------------ the greedy search

def test_greedy_search_recovers_the_planted_rule_and_ignores_irrelevant_variables():
    a = learn_action(planted(0), "distance", "dec")
    assert a is not None
    cons = {(c.variable, c.op): c.value for c in a.context + a.motor}
    assert set(cons) == {("angle", ">="), ("angle", "<="), ("distance", ">="), ("v", ">=")}
    assert abs(cons[("angle", ">=")] - 68) < 8 and abs(cons[("angle", "<=")] - 132) < 8
    assert abs(cons[("distance", ">=")] - 0.5) < 0.1
    assert cons[("v", ">=")] == 0.2
    assert a.control == (0.2, 0.0)
    assert 0.06 < a.epsilon < 0.19 and a.threshold_rule == "minimum"
    assert a.utility > 0.75 and a.precision > 0.8 and a.repeatability > 0.8
    assert all(s2.utility > s1.utility for s1, s2 in zip(a.trace, a.trace[1:]))
    # the control law's mean effect is the mean δ over the rule's true positives (about the planted −0.2)
    from stages.learn_actions import behaviour_labels, constraint_mask, examples

    ex = examples(planted(0), "distance", 0, True)
    n = ex.t.size
    tp = (constraint_mask(a.context, ex.xt, n) & constraint_mask(a.motor, ex.u, n)
          & behaviour_labels(planted(0), ex, "dec", a.epsilon, None))
    assert a.mean_effect == (pytest.approx(float(ex.delta[tp].mean()), abs=1e-12),)
    assert abs(a.mean_effect[0] + 0.2) < 0.01
    # the search's running utility is that of the rule it returns (its repeatability counted with z_{t+1}
    # in every constraint found so far)
    assert a.trace[-1].utility == pytest.approx(a.utility, abs=1e-12)
    assert check_adequacy(a, THESIS_ADEQUACY[("distance", "dec")]).adequate


def test_greedy_search_is_robust_over_seeds():
    found = irrelevant = 0
    for seed in range(10):
        a = learn_action(planted(seed), "distance", "dec")
        names = {c.variable for c in a.context + a.motor}
        irrelevant += bool(names & (IRRELEVANT | {"omega"}))
        found += {"angle", "distance", "v"} <= names
        assert a.control == (0.2, 0.0)
    assert found == 10 and irrelevant <= 2


def _few_examples(seed: int = 0) -> PerceptSequence:
    """One example per two-step segment: 20 of 100 under v = 0.2, 18 of them closing the distance by
    0.2 m; one of the two failures lies at the extreme of an irrelevant robot_theta."""
    rng = np.random.default_rng(seed)
    n_ex = 100
    v = np.r_[np.full(20, 0.2), rng.choice([-0.2, 0.0], n_ex - 20)]
    w = rng.choice([-0.4, 0.0, 0.4], n_ex)
    eff = np.r_[np.full(18, -0.2), np.zeros(n_ex - 18)] + rng.normal(0, 0.005, n_ex)
    d0 = rng.uniform(0.5, 2.0, n_ex)
    rth = rng.uniform(-3.0, 3.0, n_ex)
    rth[18] = 3.1
    d0[18], d0[19] = 1.25, 1.3
    dist, rt = np.empty(2 * n_ex), np.empty(2 * n_ex)
    dist[0::2], dist[1::2] = d0, d0 + eff
    rt[0::2] = rt[1::2] = rth
    return PerceptSequence(scalars={"distance": dist, "robot_theta": rt}, vectors={},
                           motor=np.repeat(np.c_[v, w], 2, axis=0), segment=np.arange(2 * n_ex) // 2)


def test_a_constraint_that_removes_one_example_is_no_significant_improvement():
    # removing the one failure at robot_theta's extreme raises U by 0.017 (≥ min_gain), but one example
    # out of 20 with 2 failures is what a random removal gives 10 % of the time: not significant
    seq = _few_examples()
    loose = learn_action(seq, "distance", "dec", ActionLearningParams(significance=1.0))
    assert {c.variable for c in loose.context + loose.motor} == {"v", "robot_theta"}
    assert loose.trace[-1].utility - loose.trace[-2].utility >= 0.01
    a = learn_action(seq, "distance", "dec")
    assert [str(c) for c in a.context + a.motor] == ["v ≥ 0.2"]
    from stages.learn_actions import removal_p_value
    assert np.isclose(removal_p_value(20, 18, 1, 0), 2 / 20)
    assert np.isclose(removal_p_value(20, 18, 2, 0), 1 / 190)
    assert removal_p_value(20, 18, 0, 0) == 1.0


def test_the_significance_level_is_shared_among_the_rounds_candidates():
    # Bonferroni: 4 variables (distance, robot_theta, v, omega) × 2 operators share the level 0.2, so
    # each candidate is tested at 0.025; the robot_theta constraint's p = 0.1 passes 0.2 but not 0.025
    seq = _few_examples()
    a = learn_action(seq, "distance", "dec", ActionLearningParams(significance=0.2))
    assert [str(c) for c in a.context + a.motor] == ["v ≥ 0.2"]
    b = learn_action(seq, "distance", "dec", ActionLearningParams(significance=0.8))   # 0.1 per candidate
    assert {c.variable for c in b.context + b.motor} == {"v", "robot_theta"}


def test_on_a_tie_the_loosest_threshold_wins():
    from stages.learn_actions import _best_threshold

    # a ≤ 2 and a ≤ 3 both have accuracy 5/6 (a ≤ 3 adds one positive and one negative): 3 is looser
    a = np.array([1.0, 2.0, 3.0, 3.0, 5.0, 6.0])
    y = np.array([True, True, True, False, False, False])
    ones = np.ones(6, dtype=bool)
    thr, u = _best_threshold(a, a, y, ones, ones, 3, 6, "accuracy", 1)
    assert (thr, u) == (3.0, pytest.approx(5 / 6))


def test_a_threshold_keeping_exactly_min_support_true_positives_competes():
    from stages.learn_actions import _best_threshold

    # a ≤ 2 classifies the two positives and nothing else (accuracy 1): kept with min_support 2, not 3
    a = np.array([1.0, 2.0, 3.0, 4.0])
    y = np.array([True, True, False, False])
    ones = np.ones(4, dtype=bool)
    assert _best_threshold(a, a, y, ones, ones, 2, 4, "accuracy", 2) == (2.0, pytest.approx(1.0))
    assert _best_threshold(a, a, y, ones, ones, 2, 4, "accuracy", 3) is None


def test_a_given_minimum_effect_replaces_the_parzen_threshold():
    seq = planted(0)
    a = learn_action(seq, "distance", "dec", epsilon=0.15)
    assert a.epsilon == 0.15 and a.threshold_rule == "given"
    assert a.counts.n_positive == rule_counts(seq, "distance", "dec", 0.15).n_positive
    assert learn_action(seq, "distance", "dec").threshold_rule == "minimum"


def test_learn_actions_keeps_one_action_per_filter_and_behaviour():
    seq = planted(1)
    kept = learn_actions(seq, targets=["distance", "angle"])
    every = learn_actions(seq, targets=["distance", "angle"], keep_discarded=True)
    assert {(a.filter, a.behaviour) for a in every} <= {("distance", "inc"), ("distance", "dec"),
                                                        ("angle", "inc"), ("angle", "dec")}
    assert ("distance", "dec") in {(a.filter, a.behaviour) for a in kept}
    assert all(a.utility >= 0.5 for a in kept)
    with pytest.raises(ParameterError, match="unknown target filter.*valid: angle, distance"):
        learn_actions(seq, targets=["size"])
    with pytest.raises(ParameterError, match="unknown search variable"):
        learn_actions(seq, variables=["size"])


def test_vectorised_threshold_search_matches_a_loop():
    seq = planted(2)
    a = learn_action(seq, "distance", "dec", ActionLearningParams(max_constraints=1))
    (con,) = a.context + a.motor
    best = -1.0
    for var in ("angle", "distance", "robot_theta", "object_theta", "v", "omega"):
        vals = seq.values(var)
        for op in ("<=", ">="):
            for c in np.unique(vals[np.isfinite(vals)]):
                if var in ("v", "omega"):
                    k = rule_counts(seq, "distance", "dec", a.epsilon, [], [(var, op, c)])
                else:
                    k = rule_counts(seq, "distance", "dec", a.epsilon, [(var, op, c)], [])
                if k.n_true_positive >= 5:
                    best = max(best, k.utility())
    assert np.isclose(a.utility, best)


# --------------------------------------------------------------------------- vector filters, α

def test_alpha_and_epsilon_prime_for_pushes_along_the_robot_heading():
    seq = pushes(7)
    a = learn_action(seq, "location", "dir")
    assert a is not None and a.behaviour == "dir[robot_heading]" and a.direction == "robot_heading"
    assert a.control == (0.2, 0.0)
    names = {(c.variable, c.op) for c in a.context}
    assert ("distance", "<=") in names and "robot_theta" not in {c.variable for c in a.context}
    # α maximises α × recall over the observed cosines of the true positives (brute force)
    t = np.arange(len(seq) - 1)
    t = t[seq.segment[t] == seq.segment[t + 1]]
    delta = seq.vectors["location"][t + 1] - seq.vectors["location"][t]
    mag = np.linalg.norm(delta, axis=1) > a.epsilon
    c = np.ones(t.size, dtype=bool)
    for con in a.context:
        c &= con.holds(seq.scalars[con.variable][t])
    for con in a.motor:
        c &= con.holds(seq.values(con.variable)[t])
    cos = direction_cosine(delta, seq.vectors["robot_heading"][t])[c & mag]
    score = [(al * np.sum(cos > al) / mag.sum(), al) for al in cos if al > 0]
    assert np.isclose(a.alpha, max(score)[1])
    assert np.isclose(a.epsilon_prime, 1 - a.alpha) and 0.0 < a.epsilon_prime < 0.3
    assert 0.1 < a.epsilon < 0.2
    # the reported statistics are those of the full description q_dir
    k = rule_counts(seq, "location", a.behaviour, a.epsilon, a.context, a.motor, epsilon_prime=a.epsilon_prime)
    assert k == a.counts
    assert "ε'" in a.description()


def _few_along_heading(seed: int, n: int = 300) -> PerceptSequence:
    """Ten pushes (‖δ‖ = 0.2 m, distance 0.1 m at the step and the next), only three of them along the
    robot's heading; elsewhere the object jitters by 3 mm and distance lies in [0.3, 1]."""
    rng = np.random.default_rng(seed)
    v, w = rng.choice([-0.2, 0.0, 0.2], n), rng.choice([-0.4, 0.0, 0.4], n)
    phi = np.cumsum(np.r_[0.0, w[:-1]])
    loc, rloc = np.zeros((n, 2)), np.cumsum(rng.normal(0, 0.05, (n, 2)), axis=0)
    dist = rng.uniform(0.3, 1.0, n)
    moves = [t for t in range(1, n - 1) if v[t] > 0][::3][:10]
    turns = [0.0, 0.0, 0.0, math.pi / 2, -math.pi / 2, math.pi, 2.0, -2.0, 2.5, -2.5]
    for t in range(n - 1):
        step = rng.normal(0, 0.003, 2)
        if t in moves:
            b = phi[t] + turns[moves.index(t)]
            step = 0.2 * np.array([math.cos(b), math.sin(b)])
            dist[t] = dist[t + 1] = 0.1
        loc[t + 1] = loc[t] + step
    return PerceptSequence(scalars={"distance": dist},
                           vectors={"location": loc, "robot_location": rloc,
                                    "robot_heading": np.c_[np.cos(phi), np.sin(phi)]},
                           motor=np.c_[v, w], segment=np.zeros(n, dtype=int))


def test_a_direction_rule_with_fewer_true_positives_than_min_support_is_not_learned():
    from stages.filters import explain_unlearned

    p = ActionLearningParams()
    seq = _few_along_heading(2)
    a = learn_action(seq, "location", "dir", p)
    # the magnitude labels (ten pushes) pass min_support, the direction labels α leaves do not, and
    # the utility alone would keep the action
    assert a is not None and a.utility >= p.min_utility
    assert 0 < a.counts.n_true_positive < p.min_support and not kept(a, p)
    assert learn_actions(seq, p, targets=["location"]) == []
    assert [x.filter for x in learn_actions(seq, p, targets=["location"], keep_discarded=True)] == ["location"]
    assert kept(a, ActionLearningParams(min_support=a.counts.n_true_positive))
    why = explain_unlearned(seq, [], p, wanted=[("location", "dir")])
    assert why == [f"location dir: best action keeps {a.counts.n_true_positive} true positives, fewer than 5 "
                   f"({a.description()}; utility {a.utility:.2f})"]


def test_motor_lag_pairs_each_change_with_the_command_sent_before_it():
    """A 2-step motor latency (§6.7.1): the angle rises 23° a step two steps after ω = −0.4 is sent.
    With motor_lag = 2 the learner finds the turning command and a high utility; as eq. 6.7 is written
    (lag 0) the command sent at t says nothing of δ_t and no motor constraint is worth its cost."""
    rng = np.random.default_rng(3)
    n = 900
    w = rng.choice([-0.4, 0.0, 0.4], n)
    v = rng.choice([-0.2, 0.0, 0.2], n)
    angle = np.full(n, 90.0)
    for t in range(2, n - 1):   # δ_t = f_{t+1} − f_t answers u_{t−2}
        angle[t + 1] = angle[t] - 57.3 * w[t - 2] + rng.normal(0, 1.0)
    seq = PerceptSequence(scalars={"angle": angle}, vectors={}, motor=np.c_[v, w], segment=np.zeros(n, int))
    lagged = learn_action(seq, "angle", "inc", ActionLearningParams(motor_lag=2))
    plain = learn_action(seq, "angle", "inc", ActionLearningParams(motor_lag=0))
    assert lagged is not None and lagged.control == (0.0, -0.4) and lagged.utility > 0.95
    assert plain is not None and plain.utility < 0.75 and plain.precision < 0.4


def test_choose_alpha_on_a_small_case():
    # cosines of 4 true positives out of 5 labelled: α = .9 covers 1 (score .18), .8 → 2 (.32), .5 → 3 (.3)
    alpha, recall = choose_alpha(np.array([0.95, 0.9, 0.8, 0.5, -0.2]), 5)
    assert np.isclose(alpha, 0.8) and np.isclose(recall, 0.4)
    assert math.isnan(choose_alpha(np.array([-0.5]), 3)[0])


# ------------------------------------------------------------------------------ the control law

def test_control_law_is_the_least_norm_command_in_M():
    assert control_command([Constraint("v", ">=", 0.2)], BABBLING) == (0.2, 0.0)
    assert control_command([Constraint("omega", "<=", -0.4)], BABBLING) == (0.0, -0.4)
    assert control_command([Constraint("v", "<=", -0.1), Constraint("omega", ">=", 0.1)], BABBLING) == (-0.2, 0.4)
    # no motor constraint: the zero command, as in Table 6.7's "no motion" actions ...
    assert control_command([], BABBLING) == (0.0, 0.0)
    # ... unless the zero command is excluded (ours)
    got = control_command([Constraint("v", ">=", 0.0)], BABBLING, zero_command="exclude")
    assert got in {(0.0, 0.4), (0.0, -0.4), (0.2, 0.0)} and np.isclose(np.hypot(*got), 0.2)
    # equal norms: the command under which the effect was most frequent in the context (ours)
    rates = np.array([0.9 if (v, w) == (0.2, 0.0) else 0.1 for v, w in BABBLING])
    assert control_command([Constraint("v", ">=", 0.0)], BABBLING, zero_command="exclude", effect_rates=rates) \
        == (0.2, 0.0)
    # exclude_if_ineffective keeps u = 0 only when the effect is as frequent under it as under M's others
    zero_ok = np.where(np.all(BABBLING == 0, axis=1), 0.9, 0.1)
    assert control_command([], BABBLING, zero_command="exclude_if_ineffective", effect_rates=zero_ok) == (0, 0)
    assert control_command([], BABBLING, zero_command="exclude_if_ineffective", effect_rates=rates) == (0.2, 0.0)
    # M holding no observed command: the least-norm point of the box
    assert control_command([Constraint("v", ">=", 0.1)], np.zeros((1, 2))) == (0.1, 0.0)
    assert control_command([Constraint("v", "<=", -0.1)], np.zeros((1, 2))) == (-0.1, 0.0)
    assert control_command([Constraint("omega", "<=", 0.3), Constraint("omega", ">=", 0.1)], np.zeros((1, 2))) \
        == (0.0, 0.1)
    # exclude_if_ineffective: u = 0 as effective as the others (a tie) is not below them, so it stays
    assert control_command([], BABBLING, zero_command="exclude_if_ineffective", effect_rates=np.full(9, 0.5)) \
        == (0.0, 0.0)


def test_control_law_prediction_and_scaling():
    law = ControlLaw(m=(0.2, 0.0), filter="distance", behaviour="dec", epsilon=0.19, mean_effect=(-0.2,))
    assert law.command(2.0, goal=1.0) == (0.2, 0.0)                              # far: s = 1
    assert np.allclose(law.command(1.0, goal=0.9), (0.2 * 0.1 / 0.19, 0.0))     # s = ‖E[f] − g‖ / ε
    # latency: two pending steps of −0.2 m predict E[f] = 1.0 − 0.4 < g → already past the goal
    assert law.command(1.0, goal=0.7, latency_prediction=law.predicted_change(2)) == (0.0, 0.0)
    assert np.allclose(law.command(1.0, goal=0.9, latency_prediction=-0.05), (0.2 * 0.05 / 0.19, 0.0))
    assert law.command(1.0) == (0.2, 0.0)
    push = ControlLaw(m=(0.2, 0.0), filter="location", behaviour="dir[robot_heading]", epsilon=0.21)
    assert push.command((3.0, 0.0), goal=(3.0, 2.0)) == (0.2, 0.0)
    assert np.allclose(push.command((3.0, 1.9), goal=(3.0, 2.0)), (0.2 * 0.1 / 0.21, 0.0))


def test_effect_rates_per_command():
    u = np.array([[0.2, 0.0], [0.2, 0.0], [0.0, 0.0], [0.0, 0.4], [0.2, 0.0]])
    y = np.array([True, False, True, True, True])
    inside = np.array([True, True, True, False, True])
    got = effect_rates(np.array([[0.0, 0.0], [0.0, 0.4], [0.2, 0.0]]), u, y, inside)
    assert np.allclose(got[[0, 2]], [1.0, 2 / 3]) and np.isnan(got[1])


def test_zero_command_policy_in_learning():
    seq = planted(3)
    a = learn_action(seq, "distance", "dec", ActionLearningParams(max_constraints=0))
    assert a.control == (0.0, 0.0)                                      # no constraint at all
    b = learn_action(seq, "distance", "dec", ActionLearningParams(max_constraints=0,
                                                                    zero_command="exclude-if-ineffective"))
    assert b.control == (0.2, 0.0)                  # the effect needs motion; forward beats backward


# ------------------------------------------------------------------------------------- utilities

def test_utility_functions_on_hand_counts():
    tp, fp, fn, tn, rep = 8, 2, 2, 88, 5    # precision .8, recall .8, repeatability .5
    want = {"u": (0.8 * 0.8 * 0.5) ** (1 / 3), "u_no_repeatability": 0.8, "f_measure": 0.8,
            "accuracy": 0.96, "weighted_accuracy": 0.5 * (0.8 + 88 / 90)}
    for name in UTILITIES:
        assert np.isclose(utility_values(name, tp, fp, fn, tn, rep), want[name]), name
    assert np.isclose(utility_values("Weighted-Accuracy", tp, fp, fn, tn, rep), want["weighted_accuracy"])
    assert utility_values("u", 0, 0, 5, 95, 0) == 0.0
    with pytest.raises(ParameterError, match="unknown utility function 'gini'; valid: u, u_no_repeatability"):
        utility_values("gini", 1, 1, 1, 1, 1)


def test_accuracies_on_asymmetric_hand_counts():
    # 100 examples, 8 positive, 10 classified, 6 of them positive: TP 6, FP 4, FN 2, TN 100 − 10 − 8 + 6 = 88
    c = Counts(n_examples=100, n_positive=8, n_context=10, n_true_positive=6, n_repeat=3)
    assert np.isclose(c.utility("accuracy"), (6 + 88) / 100)
    # weighted accuracy: ½(TP/(TP + FN) + TN/(TN + FP)) (FP ≠ FN, so the two ratios cannot be swapped)
    assert np.isclose(c.utility("weighted_accuracy"), 0.5 * (6 / 8 + 88 / 92))
    assert np.isclose(utility_values("weighted_accuracy", 6, 4, 2, 88, 3), 0.5 * (6 / 8 + 88 / 92))


def _flicker(seed: int = 0, n: int = 900) -> PerceptSequence:
    """v > 0 causes the effect with probability .95 when r ≥ 0 and .1 when r < 0; r is redrawn every
    step, so a constraint on r raises precision but halves repeatability."""
    rng = np.random.default_rng(seed)
    v = rng.choice([-0.2, 0.0, 0.2], n)
    r = rng.uniform(-1, 1, n)
    p = np.where(v > 0, np.where(r >= 0, 0.95, 0.1), 0.0)
    step = np.where(rng.random(n) < p, -0.2, 0.0) + rng.normal(0, 0.01, n)
    x = 10 + np.r_[0, np.cumsum(step[:-1])]
    return PerceptSequence(scalars={"x": x, "r": r}, vectors={}, motor=np.c_[v, np.zeros(n)],
                           segment=np.zeros(n, dtype=np.int64))


def test_utility_variants_differ_on_a_constructed_case():
    seq = _flicker()
    used = {}
    for name in ("u", "u_no_repeatability", "f_measure"):
        a = learn_action(seq, "x", "dec", ActionLearningParams(utility=name))
        used[name] = {c.variable for c in a.context + a.motor}
        assert a.utility_name == name
    assert used["u"] == {"v"}                       # repeatability keeps the flickering r out
    assert "r" in used["u_no_repeatability"] and "r" in used["f_measure"]


# ---------------------------------------------------------------------------- JSON and rendering

def test_action_json_round_trip(tmp_path):
    a = learn_action(planted(0), "distance", "dec")
    assert Action.from_dict(json.loads(json.dumps(a.to_dict()))) == a
    v = learn_action(pushes(7), "location", "dir")
    path = write_actions(tmp_path / "actions.json", [a, v], ActionLearningParams(), source={"log": "x"})
    assert read_actions(path) == [a, v]
    doc = json.loads(path.read_text())
    assert doc["format"] == "opal.actions/1" and doc["params"]["utility"] == "u"
    with pytest.raises(OutputError, match="already exists"):
        write_actions(path, [a])
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(InputError, match="bad.json: not an actions file"):
        read_actions(tmp_path / "bad.json")
    for body, said in (("", "missing"), (', "actions": null', "null"), (', "actions": {"a": 1}', '{"a": 1}')):
        (tmp_path / "bad.json").write_text('{"format": "opal.actions/1"' + body + "}")
        with pytest.raises(InputError, match=f'bad.json: its "actions" must be a list of actions, not {said}'):
            read_actions(tmp_path / "bad.json")
    with pytest.raises(InputError, match="no such file"):
        read_actions(tmp_path / "missing.json")
    # Python's NaN and Infinity are not JSON (opal writes null): refused, not read into an action's epsilon
    text = path.read_text()
    for bare in ("NaN", "Infinity", "-Infinity"):
        (tmp_path / "bad.json").write_text(text.replace(f'"epsilon": {a.epsilon!r}', f'"epsilon": {bare}', 1))
        assert (tmp_path / "bad.json").read_text() != text
        with pytest.raises(InputError, match=f"bad.json: not JSON \\(a bare {bare}, which JSON does not allow\\)"):
            read_actions(tmp_path / "bad.json")
    # ... and neither is a number that overflows to infinity
    (tmp_path / "bad.json").write_text(text.replace(f'"epsilon": {a.epsilon!r}', '"epsilon": 1e999', 1))
    with pytest.raises(InputError, match="bad.json: not JSON \\(the number 1e999 overflows a double\\)"):
        read_actions(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text('{"format": "opal.actions/1", "actions": ' + "[" * 5000 + "]" * 5000 + "}")
    with pytest.raises(InputError, match="bad.json: JSON nested too deeply to read"):
        read_actions(tmp_path / "bad.json")


def test_render_like_figure_6_2():
    a = _action("distance", "dec", [("distance", ">=", 0.43), ("angle", "<=", 132), ("angle", ">=", 69)],
                [("v", ">=", 0.2)])
    b = _action("angle", "inc", control=(0.0, -0.4), epsilon=12.3)
    text = render_actions([b, a], verdicts=[Verdict(True), Verdict(False, ("no motion",))])
    assert "Action I " in text and "Action II " in text
    assert "⟨angle, inc, δ > 12.3⟩" in text and "⟨distance, dec, -δ > 0.19⟩" in text
    assert "(distance ≥ 0.43) ∧ (angle ≤ 132) ∧ (angle ≥ 69)" in text
    assert "(0.0 m/s, -0.4 rad/s)" in text and "∅" in text and "60 %" in text
    assert "Adequate     Yes" in text and "Adequate     No: no motion" in text


# ------------------------------------------------------------------------------------- adequacy

def test_adequacy_verdicts_of_tables_6_4_to_6_8():
    spec_iv = THESIS_ADEQUACY[("distance", "dec")]
    iv = [("distance", ">=", 0.43), ("angle", "<=", 132), ("angle", ">=", 68)]
    assert check_adequacy(_action("distance", "dec", iv, [("v", ">=", 0.2)]), spec_iv).adequate   # Table 6.4
    bad = check_adequacy(_action("distance", "dec", iv + [("robot_theta", "<=", 2.924)]), spec_iv)  # Table 6.5
    assert not bad.adequate and "irrelevant variable (robot_theta)" in str(bad)
    v = THESIS_ADEQUACY[("location", "dir[robot_heading]")]
    miss = check_adequacy(_action("location", "dir[robot_heading]", [("distance", "<=", 0.23)]), v)  # Table 6.8
    assert str(miss).startswith("No: missing constraints on angle")
    # a bound there but tighter than the tolerance allows is said so, not "missing"
    far = check_adequacy(_action("distance", "dec", [("distance", ">=", 0.9), ("angle", "<=", 132),
                                                     ("angle", ">=", 68)], [("v", ">=", 0.2)]), spec_iv)
    assert str(far) == "No: constraints on distance out of tolerance (distance ≥ 0.9; required distance ≥ 0.43)"
    still = check_adequacy(_action("angle", "dec", [("angle", ">=", 174)], control=(0.0, 0.0)),
                           THESIS_ADEQUACY[("angle", "dec")])                                      # Table 6.7
    assert str(still) == "No: no motion"
    turn = check_adequacy(_action("distance", "inc", control=(0.0, -0.4)), THESIS_ADEQUACY[("distance", "inc")])
    assert str(turn) == "No: turning to change distance"
    drive = check_adequacy(_action("angle", "inc", control=(0.2, 0.0)), THESIS_ADEQUACY[("angle", "inc")])
    assert str(drive) == "No: driving to change angle"
    back = check_adequacy(_action("location", "dir[robot_heading]",
                                  [("distance", "<=", 0.22), ("angle", ">=", 68), ("angle", "<=", 103)],
                                  control=(-0.2, 0.0)), v)
    assert str(back) == "No: driving backward to change location"
    # the direction of each law (Fig. 6.2): I turns clockwise, II counter-clockwise, III backs away,
    # IV drives forward; the opposite sense cannot make the effect with the object ahead
    assert str(check_adequacy(_action("angle", "inc", control=(0.0, 0.4)), THESIS_ADEQUACY[("angle", "inc")])) \
        == "No: turning counter-clockwise (ω > 0) to increase angle"
    assert str(check_adequacy(_action("angle", "dec", control=(0.0, -0.4)), THESIS_ADEQUACY[("angle", "dec")])) \
        == "No: turning clockwise (ω < 0) to decrease angle"
    assert check_adequacy(_action("angle", "inc", control=(0.0, -0.4)), THESIS_ADEQUACY[("angle", "inc")]).adequate
    assert str(check_adequacy(_action("distance", "inc", control=(0.2, 0.0)),
                              THESIS_ADEQUACY[("distance", "inc")])) == "No: driving forward to change distance"
    backs = check_adequacy(_action("distance", "inc", control=(-0.2, 0.0)), THESIS_ADEQUACY[("distance", "inc")])
    assert backs.adequate
    assert str(check_adequacy(_action("distance", "dec", iv, control=(-0.2, 0.0)), spec_iv)) \
        == "No: driving backward to change distance"
    # a requirement far from the learned value is missing; extra relevant constraints are fine
    assert not Requirement("angle", ">=", 68, 10).met_by([Constraint("angle", ">=", 25)])
    extra = check_adequacy(_action("angle", "dec", [("angle", ">=", 25), ("distance", ">=", 0.32)],
                                   control=(0.0, 0.4)), THESIS_ADEQUACY[("angle", "dec")])
    assert str(extra) == "Yes"
    with pytest.raises(ParameterError, match="unknown control kind 'hover'"):
        AdequacySpec(control="hover")


def test_adequacy_operators_motion_and_direction():
    # a requirement is met only by a constraint with its operator
    assert not Requirement("angle", ">=", 68, 10).met_by([Constraint("angle", "<=", 70)])
    # the zero command is no motion even when any control would do
    assert str(check_adequacy(_action("angle", "inc", control=(0.0, 0.0)), AdequacySpec())) == "No: no motion"
    assert str(check_adequacy(_action("angle", "inc", control=(0.0, 0.4)), AdequacySpec())) == "Yes"
    back = AdequacySpec(control="backward")
    assert str(check_adequacy(_action("distance", "inc", control=(0.2, 0.0)), back)) == \
        "No: driving forward to change distance"
    assert str(check_adequacy(_action("distance", "inc", control=(-0.2, 0.0)), back)) == "Yes"


def test_kept_at_exactly_the_minimum_utility():
    a = _action("distance", "dec")      # utility 0.6, 12 true positives
    assert kept(a, ActionLearningParams(min_utility=0.6))
    assert not kept(a, ActionLearningParams(min_utility=0.61))


# --------------------------------------------------------------------------- parameters, inputs

def test_parameters_are_validated():
    with pytest.raises(ParameterError, match="min_gain = -0.1 is below its minimum"):
        ActionLearningParams(min_gain=-0.1)
    with pytest.raises(ParameterError, match="unknown Parzen bandwidth rule 'wide'; valid: silverman, scott"):
        ActionLearningParams(parzen_bandwidth_rule="wide")
    with pytest.raises(ParameterError, match="unknown zero-command policy"):
        ActionLearningParams(zero_command="never")
    assert ActionLearningParams(utility="F-measure").utility == "f_measure"


def test_percept_sequence_checks_and_columns():
    with pytest.raises(InputError, match="scalar filter 'angle' must have shape \\(3,\\)"):
        PerceptSequence(scalars={"angle": [1.0, 2.0]}, vectors={}, motor=np.zeros((3, 2)),
                        segment=np.zeros(3, dtype=np.int64))
    with pytest.raises(InputError, match="motor must have shape"):
        PerceptSequence(scalars={}, vectors={}, motor=np.zeros((3, 3)), segment=np.zeros(3, dtype=np.int64))
    with pytest.raises(InputError, match="name\\(s\\) used twice"):
        PerceptSequence(scalars={"v": [1.0, 2.0, 3.0]}, vectors={}, motor=np.zeros((3, 2)),
                        segment=np.zeros(3, dtype=np.int64))
    table = pa.table({
        "segment": pa.array([0, 0, 1], pa.int64()), "v": [0.2, 0.2, 0.0], "omega": [0.0, 0.4, 0.0],
        "valid": [True, False, True], "angle": [90.0, 80.0, 70.0], "robot_theta": [0.0, 0.4, 0.8],
        "location": pa.array([[1.0, 2.0], [1.1, 2.0], [1.2, 2.0]], pa.list_(pa.float64(), 2)),
    })
    seq = PerceptSequence.from_columns(table)
    assert set(seq.scalars) == {"angle", "robot_theta"} and set(seq.vectors) == {"location"}
    assert np.isnan(seq.scalars["angle"][1]) and seq.scalars["robot_theta"][1] == 0.4   # robot filters stay
    assert np.isnan(seq.vectors["location"][1]).all() and seq.vectors["location"].shape == (3, 2)
    assert seq.commands().tolist() == [[0.0, 0.0], [0.2, 0.0], [0.2, 0.4]]
    with pytest.raises(InputError, match="missing column\\(s\\) segment"):
        PerceptSequence.from_columns({"v": [0.0], "omega": [0.0]})
    with pytest.raises(ParameterError, match="unknown filter or motor component 'size'"):
        seq.values("size")


# --------------------------------------------------------------------- mutation-audit additions (s22)

def test_a_step_without_a_finite_command_is_no_example():
    # u_1 = (⊥, 0): t = 1 is no example (a command with any component ⊥), and (⊥, 0) is no observed command
    base = _hand_sequence()
    motor = base.motor.copy()
    motor[1, 0] = np.nan
    seq = PerceptSequence(scalars=base.scalars, vectors={}, motor=motor, segment=base.segment)
    # examples t = 0, 2, 3, 5, 6 with δ = −0.2, 0, −0.2, 0, −0.2
    assert rule_counts(seq, "x", "dec", 0.1) == Counts(n_examples=5, n_positive=3, n_context=5,
                                                       n_true_positive=3, n_repeat=5)
    assert seq.commands().tolist() == [[0.0, 0.0], [0.2, 0.0]]


def test_robot_vector_filters_stay_defined_when_the_object_is_not_perceived():
    seq = PerceptSequence(scalars={}, vectors={"location": np.ones((3, 2)), "robot_location": np.ones((3, 2))},
                          motor=np.zeros((3, 2)), segment=np.zeros(3, dtype=np.int64),
                          valid=np.array([True, False, True]))
    assert np.isnan(seq.vectors["location"][1]).all()
    assert seq.vectors["robot_location"][1].tolist() == [1.0, 1.0]


def test_parzen_bandwidth_quartiles_scale_and_gap_floor_by_hand():
    from stages.learn_actions import parzen_bandwidth

    # two samples 0, 1: σ = 1/√2, IQR = 0.75 − 0.25 = 0.5 < 1.34 σ, so h = 0.9 · 0.5/1.34 · 2^-1/5
    no_floor = ActionLearningParams(parzen_min_bandwidth_gaps=0.0)
    want = 0.9 * (0.5 / 1.34) * 2 ** -0.2
    assert np.isclose(parzen_bandwidth(np.array([0.0, 1.0]), no_floor), want)
    twice = ActionLearningParams(parzen_min_bandwidth_gaps=0.0, parzen_bandwidth_scale=2.0)
    assert np.isclose(parzen_bandwidth(np.array([0.0, 1.0]), twice), 2 * want)
    # gaps 1, 2, 3 between 0, 1, 3, 6: a narrow rule's width is floored at the median gap (2), not the least (1)
    narrow = ActionLearningParams(parzen_bandwidth_scale=0.05)
    assert parzen_bandwidth(np.array([0.0, 1.0, 3.0, 6.0]), narrow) == 2.0
    assert parzen_bandwidth(np.array([0.0, 1.0, 3.0, 6.0]),
                            ActionLearningParams(parzen_bandwidth_scale=0.05, parzen_min_bandwidth_gaps=1.5)) == 3.0


def test_parzen_threshold_a_far_bump_of_exactly_the_minimum_mass_ends_the_valley():
    """No change (±0.01) and an effect at 1 (±0.01) far beyond the kernel's reach (h ≈ 0.0017): the density
    is exactly 0 between them. 20 of 1000 samples (2 %, parzen_min_mode_mass) make a mode: ε is the middle
    of the flat floor, ≈ 0.5; 19 do not, and ε falls back to one σ."""
    def sample(k):
        return np.r_[0.01 * np.linspace(-1, 1, 1000 - k), 1.0 + 0.01 * np.linspace(-1, 1, k)]

    got = parzen_threshold(sample(20))
    assert got.rule == "minimum" and abs(got.epsilon - 0.5) < 0.01
    few = parzen_threshold(sample(19))
    assert few.rule == "sigma" and np.isclose(few.epsilon, sample(19).mean() + sample(19).std(ddof=1))
    # depth 1: the valley's floor must be at most 0 × the peak, which the exactly-zero floor is
    deep = parzen_threshold(sample(20), ActionLearningParams(parzen_min_depth=1.0))
    assert deep.rule == "minimum" and abs(deep.epsilon - 0.5) < 0.01


def test_parzen_threshold_flat_floor_runs_both_ways_to_where_the_tails_fall_below_1e_9_of_the_peak():
    """90 samples at 0 and 10 at 1, kernel h ≈ 0.049 (1/20.6 of the gap; no gap floor): between the two
    kernels' reach (8 h) the density is exactly 0, and up to it their tails are below 1e-9 of the peak.
    The flat floor is that whole stretch: from where the heavy mode's tail falls below 1e-9 × its peak
    (h·√(2 ln 1e9) above 0) to where the light one's does (h·√(2 ln(1e9 · 10/90)) below 1), and ε is its
    middle, ≈ 0.5085. (Taking only the exact zeros gives 0.5; taking the tails on the right side only,
    0.547.)"""
    x = np.r_[np.zeros(90), np.ones(10)]
    p = ActionLearningParams(parzen_min_bandwidth_gaps=0.0, parzen_bandwidth_scale=0.45, parzen_grid_step=0.01)
    got = parzen_threshold(x, p)
    h = got.bandwidth
    left = h * np.sqrt(2 * np.log(1e9))
    right = 1.0 - h * np.sqrt(2 * np.log(1e9 * 10 / 90))
    assert got.rule == "minimum" and 19 < 1 / h < 22
    assert abs(got.epsilon - 0.5 * (left + right)) < 3 * 0.01 * h


def test_magnitude_effect_is_strict():
    from stages.learn_actions import q_mag

    assert q_mag(np.array([[3.0, 4.0], [6.0, 8.0]]), 5.0).tolist() == [False, True]


def test_ratios_with_a_zero_denominator_are_zero():
    empty = Counts(n_examples=10, n_positive=0, n_context=0, n_true_positive=0, n_repeat=0)
    assert (empty.precision, empty.recall, empty.repeatability) == (0.0, 0.0, 0.0)
    assert utility_values("accuracy", 0, 0, 0, 0, 0) == 0.0
    # no negatives: TN/(TN + FP) is 0, so the weighted accuracy is ½ · recall
    assert utility_values("weighted_accuracy", 2, 0, 2, 0, 0) == 0.25


def test_the_other_utilities_on_asymmetric_hand_counts():
    # TP 6, FP 4, FN 2: precision 0.6, recall 0.75
    assert np.isclose(utility_values("u_no_repeatability", 6, 4, 2, 88, 3), math.sqrt(0.6 * 0.75))
    assert np.isclose(utility_values("f_measure", 6, 4, 2, 88, 3), 2 * 0.6 * 0.75 / (0.6 + 0.75))


def test_constraints_from_a_mapping():
    assert Constraint.from_any({"variable": "a", "op": "<=", "value": 2}) == Constraint("a", "<=", 2.0)


def test_a_threshold_exactly_at_the_floor_competes():
    from stages.learn_actions import _best_threshold

    a = np.array([1.0, 2.0, 3.0, 4.0])
    y = np.array([True, True, False, False])
    ones = np.ones(4, dtype=bool)
    assert _best_threshold(a, a, y, ones, ones, 2, 4, "accuracy", 2, floor=1.0) == (2.0, pytest.approx(1.0))


def _significance_case():
    """24 classified examples, a = 1..24: the 20 with a ≤ 20 are positive, those with 15 ≤ a ≤ 20 are
    not repeatable (z_{t+1} ∉ C), so 14 examples satisfy the rule (good)."""
    a = np.arange(1.0, 25.0)
    y = a <= 20
    nxt = (a <= 14) | (a > 20)
    return a, y, nxt, np.ones(24, dtype=bool)


def test_the_significance_test_counts_the_rule_satisfied_not_the_effect_alone():
    from stages.learn_actions import _best_threshold, removal_p_value

    a, y, nxt, c = _significance_case()
    # a ≤ 20 (accuracy 1) removes the 4 negatives, no good one: p = C(10,4)/C(24,4) ≈ 0.02 > 0.01; a ≤ 19
    # removes 5, none good: p ≈ 0.006. (Counting the effect alone, 20 good, a ≤ 20 would give p ≈ 1e-4.)
    assert np.isclose(removal_p_value(24, 14, 4, 0), 210 / 10626)
    assert _best_threshold(a, a, y, c, nxt, 20, 24, "accuracy", 1, 0.01) == (19.0, pytest.approx(23 / 24))


def test_the_significance_test_counts_examples_removed_for_an_unperceived_value():
    from stages.learn_actions import _best_threshold

    a, y, nxt, c = _significance_case()
    a[20:] = np.nan
    # the 4 negatives have a = ⊥: a ≤ 20 removes them (⊥ satisfies no constraint), p ≈ 0.02 ≤ 0.05
    assert _best_threshold(a, a, y, c, nxt, 20, 24, "accuracy", 1, 0.05) == (20.0, pytest.approx(1.0))


def test_the_bonferroni_share_is_over_both_operators_of_each_variable():
    # significance 0.6 over 4 variables × 2 operators: 0.075 each, below robot_theta's p = 0.1
    a = learn_action(_few_examples(), "distance", "dec", ActionLearningParams(significance=0.6))
    assert [str(c) for c in a.context + a.motor] == ["v ≥ 0.2"]


def test_choose_alpha_ignores_undefined_and_non_positive_cosines():
    # a zero cosine is no candidate α
    assert math.isnan(choose_alpha(np.array([0.0, -0.5]), 3)[0])
    # an undefined cosine (NaN) is no true positive: recall(0.8) = 1 / 2
    alpha, recall = choose_alpha(np.array([0.9, np.nan, 0.8]), 2)
    assert (alpha, recall) == (0.8, 0.5)


def test_a_vector_filter_is_not_its_own_direction():
    """Pushes move the object radially (δ along location itself); robot_heading is 60° off the push."""
    rng = np.random.default_rng(0)
    n = 200
    v = rng.choice([-0.2, 0.0, 0.2], n)
    loc = np.zeros((n, 2))
    loc[0] = [1.0, 0.0]
    for t in range(n - 1):
        loc[t + 1] = loc[t] + (0.2 * loc[t] / np.linalg.norm(loc[t]) if v[t] > 0 else rng.normal(0, 0.003, 2))
    r = loc / np.linalg.norm(loc, axis=1)[:, None]
    c, s = 0.5, math.sqrt(3) / 2
    head = np.c_[c * r[:, 0] - s * r[:, 1], s * r[:, 0] + c * r[:, 1]]
    seq = PerceptSequence(scalars={}, vectors={"location": loc, "robot_heading": head},
                          motor=np.c_[v, np.zeros(n)], segment=np.zeros(n, dtype=np.int64))
    a = learn_action(seq, "location", "dir")
    assert a.behaviour == "dir[robot_heading]" and np.isclose(a.alpha, 0.5)


def test_no_action_with_fewer_labelled_positives_than_min_support():
    # ten pushes: q_mag labels ten examples, fewer than 11
    assert learn_action(_few_along_heading(2), "location", "dir", ActionLearningParams(min_support=11)) is None
    # x dec with ε = 0.1: four positives (t = 0, 1, 3, 6)
    seq = _hand_sequence()
    assert learn_action(seq, "x", "dec", ActionLearningParams(min_support=4), epsilon=0.1) is not None
    assert learn_action(seq, "x", "dec", ActionLearningParams(min_support=5), epsilon=0.1) is None
    # an object never perceived has no examples
    assert learn_action(_hand_sequence(np.zeros(8, dtype=bool)), "x", "dec") is None


def test_a_learned_action_reports_the_counts_and_utility_of_its_rule():
    # x7 = ⊥: t = 6 is an example whose effect failed and whose z_{t+1} is in no context, even the empty one
    valid = np.ones(8, dtype=bool)
    valid[7] = False
    seq = _hand_sequence(valid)
    p = ActionLearningParams(min_support=1, max_constraints=0, utility="accuracy")
    a = learn_action(seq, "x", "dec", p, epsilon=0.1)
    assert a.counts == rule_counts(seq, "x", "dec", 0.1) == Counts(n_examples=6, n_positive=3, n_context=6,
                                                                  n_true_positive=3, n_repeat=5)
    assert a.utility == a.counts.utility("accuracy") == 0.5


def test_learn_actions_discards_by_the_given_minimum_utility():
    seq = planted(1)
    assert learn_actions(seq, targets=["distance"]) != []
    assert learn_actions(seq, ActionLearningParams(min_utility=1.0), targets=["distance"]) == []


def test_exclude_if_ineffective_drops_a_zero_command_never_seen_in_the_context():
    rates = np.array([np.nan if (v, w) == (0.0, 0.0) else 0.5 if (v, w) == (0.2, 0.0) else 0.1 for v, w in BABBLING])
    assert control_command([], BABBLING, zero_command="exclude_if_ineffective", effect_rates=rates) == (0.2, 0.0)


def test_equal_norms_rank_an_unknown_effect_rate_below_a_zero_one():
    # without u = 0, (−0.2, 0) and (0.2, 0) are the least-norm commands; the effect was never seen under the
    # first (NaN) and seen at rate 0 under the second: the seen one is preferred
    rates = np.array([np.nan if (v, w) == (-0.2, 0.0) else 0.0 for v, w in BABBLING])
    assert control_command([], BABBLING, zero_command="exclude", effect_rates=rates) == (0.2, 0.0)


def test_control_law_without_a_minimum_effect_is_not_scaled():
    law = ControlLaw(m=(0.2, 0.0), filter="distance", behaviour="dec", epsilon=0.0)
    assert law.command(1.0, goal=0.5) == (0.2, 0.0)


def test_an_actions_control_law_predicts_with_its_mean_effect():
    import dataclasses

    law = dataclasses.replace(_action("distance", "dec"), mean_effect=(-0.2,)).control_law
    assert law.mean_effect == (-0.2,) and np.allclose(law.predicted_change(2), [-0.4])


def test_action_from_dict_defaults_and_bad_values():
    d = _action("distance", "dec").to_dict()
    del d["utility_name"]
    assert Action.from_dict(d).utility_name == "u"
    with pytest.raises(InputError, match="not an action"):
        Action.from_dict({**_action("distance", "dec").to_dict(), "epsilon": "wide"})


def test_adequacy_sees_irrelevant_motor_constraints():
    got = check_adequacy(_action("distance", "dec", motor=[("omega", "<=", 0.0)]),
                         AdequacySpec(irrelevant=frozenset({"omega"})))
    assert str(got) == "No: includes constraint on an irrelevant variable (omega)"


def test_a_vector_percept_with_any_component_undefined_is_undefined():
    seq = PerceptSequence(scalars={}, vectors={"location": [[0.0, 0.0], [1.0, np.nan], [2.0, 0.0]]},
                          motor=np.zeros((3, 2)), segment=np.zeros(3, dtype=np.int64))
    t, d = deltas(seq, "location")
    assert t.tolist() == [] and d.shape == (0, 2)
    # with lost_as_negative, t = 0 (f_0 defined, f_1 not) is an example, t = 1 (f_1 undefined) is not
    assert rule_counts(seq, "location", "mag", 0.5).n_examples == 1


def test_defaults_are_the_documented_ones():
    p = ActionLearningParams()
    assert (p.utility, p.min_gain, p.significance, p.min_utility, p.min_support) == ("u", 0.01, 0.05, 0.5, 5)
    assert (p.parzen_min_mode_mass, p.parzen_min_depth, p.parzen_grid_step) == (0.02, 0.3, 0.125)
    assert (p.max_constraints, p.motor_lag, p.zero_command, p.lost_as_negative) == (8, 0, "allow", True)


def test_of_two_equally_good_variables_the_search_takes_the_first_given():
    base = planted(0)
    scalars = dict(base.scalars)
    scalars["angle_copy"] = scalars["angle"].copy()
    seq = PerceptSequence(scalars=scalars, vectors={}, motor=base.motor, segment=base.segment)
    first = learn_action(seq, "distance", "dec", variables=("angle", "angle_copy", "distance", "v", "omega"))
    second = learn_action(seq, "distance", "dec", variables=("angle_copy", "angle", "distance", "v", "omega"))
    assert {c.variable for c in first.context} == {"angle", "distance"}
    assert {c.variable for c in second.context} == {"angle_copy", "distance"}
    assert first.utility == second.utility


def test_the_search_starts_from_the_utility_of_the_empty_rule_with_its_lost_examples():
    """The object unseen at every tenth step: the empty rule classifies every example, and its
    repeatability is the share of them whose object is still perceived at t + 1 (not 1)."""
    from stages.learn_actions import _greedy_search, examples

    base = planted(0)
    valid = np.arange(len(base)) % 10 != 9
    seq = PerceptSequence(scalars=base.scalars, vectors={}, motor=base.motor, segment=base.segment, valid=valid)
    ex = examples(seq, "distance", 0, True)
    y = np.zeros(ex.t.size, dtype=bool)
    y[::2] = True
    nxt = ex.next_ok()
    assert 0.8 < nxt.mean() < 0.95
    # U of the empty rule: precision = the share of positives, recall 1, repeatability = nxt's share
    p = ActionLearningParams(significance=1.0, min_gain=0.0, max_constraints=0)
    _, _, trace, u0 = _greedy_search(ex, y, p, ["angle"])
    assert trace == []
    assert u0 == pytest.approx((y.mean() * 1.0 * nxt.mean()) ** (1 / 3), abs=1e-12)


def test_norms_that_differ_only_by_rounding_are_equal_and_ranked_by_effect_rate():
    from stages.learn_actions import control_command

    cmds = np.array([[0.3, 0.0], [0.1 + 0.2, 0.0]])       # 0.3 and 0.30000000000000004
    assert control_command([], cmds, effect_rates=np.array([0.1, 0.9])) == (0.1 + 0.2, 0.0)
