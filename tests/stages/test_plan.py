"""Tests of the planner: goals, backward chaining, pose search, re-planning (thesis §6.6)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.plan import (MISALIGNMENT, MISS, Planner, PlanningError, Term, parse_goal, search_pose,
                         thesis_actions)


def z_of(distance: float, angle: float, location=(3.0, 0.0), heading=(1.0, 0.0)) -> dict:
    return {"distance": distance, "angle": angle, "location": np.array(location, float),
            "robot_heading": np.array(heading, float), "robot_location": np.zeros(2)}


def test_parse_goal_forms():
    g = parse_goal("abs(angle-90)<10")
    assert g.terms[0] == Term("angle", "abs", "<", 10.0, (90.0,))
    assert parse_goal("distance<1").terms[0] == Term("distance", "value", "<", 1.0)
    t = parse_goal("norm(location-(3,2))<0.15").terms[0]
    assert t.kind == "norm" and t.center == (3.0, 2.0) and t.bound == 0.15
    two = parse_goal("distance<1 and abs(angle - 90) <= 5")
    assert len(two.terms) == 2 and two.terms[1].op == "<="
    assert two.holds(z_of(0.5, 93.0)) and not two.holds(z_of(0.5, 97.0))
    assert math.isinf(parse_goal("distance<1").terms[0].violation(z_of(math.nan, 90)))


def test_parse_goal_rejects_garbage():
    with pytest.raises(PlanningError, match="cannot parse goal term"):
        parse_goal("distance << 1")
    with pytest.raises(PlanningError, match="empty goal"):
        parse_goal("  ")


def test_chain_face_approach_push():
    """A move goal from far away and turned away: push needs distance ≤ 0.22 ∧ 68 ≤ angle ≤ 103;
    with only distance failing the chain is approach, which needs face first."""
    pl = Planner(thesis_actions())
    goal = parse_goal("norm(location-(3,2))<0.15")
    # aligned with the goal direction (heading +y), object ahead but turned away and far
    z = z_of(1.5, 40.0, location=(3.0, 0.0), heading=(0.0, 1.0))
    z["location"] = np.array([3.0, 0.0])
    dec = pl.decide(goal, z)
    # two context constraints fail (distance and angle): pose search for the push
    assert dec.kind == "pose" and dec.steps[0].via_pose
    assert {t.percept for t in dec.steps[0].search_terms} >= {"distance", "angle", MISS}
    # the approach goal: face first (angle ≥ 69 fails), then distance dec
    dec = pl.decide(parse_goal("distance<1"), z_of(1.8, 45.0))
    assert dec.kind == "act"
    assert [(s.action.filter, s.action.behaviour) for s in dec.steps] == [("angle", "inc"), ("distance", "dec")]
    assert str(dec.steps[0].term) == "angle ≥ 69"
    # a goal needing face → approach → push: push's context fails only on distance when aligned
    # and facing; distance dec's context fails only on angle when turned away... chained through a
    # sub-goal on distance ≤ 0.22 whose action (distance dec) needs angle ≥ 69 (face)
    zz = z_of(1.5, 60.0, location=(3.0, 0.0), heading=(0.0, 1.0))
    pl2 = Planner(thesis_actions())
    # with angle in [68, 103] failing only through distance the chain is approach → push
    zz["angle"] = 80.0
    dec = pl2.decide(goal, zz)
    assert [(s.action.filter, s.action.behaviour) for s in dec.steps] == [("distance", "dec"),
                                                                          ("location", "dir[robot_heading]")]
    # an action set where push only needs distance: face → approach → push
    acts = thesis_actions()
    push = acts[4]
    from dataclasses import replace
    from stages.learn_actions import Constraint
    acts[4] = replace(push, context=(Constraint("distance", "<=", 0.22),))
    dec = Planner(acts).decide(goal, z_of(1.5, 40.0, heading=(0.0, 1.0)))
    assert [(s.action.filter, s.action.behaviour) for s in dec.steps] == [
        ("angle", "inc"), ("distance", "dec"), ("location", "dir[robot_heading]")]


def test_done_and_uncontrolled_goal():
    pl = Planner(thesis_actions())
    assert pl.decide(parse_goal("abs(angle-90)<10"), z_of(2.0, 92.0)).kind == "done"
    with pytest.raises(PlanningError, match="no action controls percept 'heading'"):
        pl.check_goal(parse_goal("heading<0.5"))
    dec = pl.decide(parse_goal("heading<0.5"), {**z_of(2.0, 90.0), "heading": 1.0})
    assert dec.kind == "fail" and "no action controls" in dec.reason


def test_pose_search_two_constraints():
    """Find a pose from which distance ≤ 0.22 and 68 ≤ angle ≤ 103 hold (a disc at (3, 0))."""
    from stages.execute import BeliefMap, make_observer

    bmap = BeliefMap(0.05, -5.0, -5.0, np.zeros((200, 200), bool), np.ones((200, 200), bool))
    angles = np.radians(np.arange(181) - 90.0)
    obs = make_observer(bmap, np.array([3.0, 0.0]), 0.16, (0.1, 0.0, 0.0), angles)
    terms = [Term("distance", "value", "<=", 0.22), Term("angle", "value", ">=", 68.0),
             Term("angle", "value", "<=", 103.0)]
    res = search_pose(terms, obs, (0.0, 0.0, 0.785), around=(3.0, 0.0), rng=np.random.default_rng(1))
    assert res.found
    z = obs(res.pose)
    assert z["distance"] <= 0.22 and 68 <= z["angle"] <= 103


def test_replan_after_slip():
    """Pushing runs while the context holds; when the object slides off the bumper (distance
    grows, angle leaves the interval) the plan changes at once to a pose search."""
    pl = Planner(thesis_actions())
    goal = parse_goal("norm(location-(3,2))<0.15")
    z = z_of(0.18, 90.0, location=(3.0, 0.5), heading=(0.0, 1.0))
    dec = pl.decide(goal, z)
    assert dec.kind == "act" and dec.steps[0].action.direction == "robot_heading"
    slipped = z_of(0.45, 130.0, location=(3.2, 0.6), heading=(0.0, 1.0))
    dec = pl.decide(goal, slipped)
    assert dec.kind == "pose"
    # a small slip (only the angle out) turns back under the bumper instead
    dec = pl.decide(goal, z_of(0.18, 110.0, location=(3.0, 0.5), heading=(0.0, 1.0)))
    assert dec.kind == "act" and (dec.steps[0].action.filter, dec.steps[0].action.behaviour) == ("angle", "dec")


def test_subgoal_that_undoes_its_parent_falls_back_to_pose_search():
    """Between distance 0.22 and 0.43 the push needs distance ≤ 0.22, whose action (distance dec)
    needs distance ≥ 0.43: backing off to approach again would undo the constraint, so the planner
    searches a pose for the push instead of chaining distance inc (the old dithering)."""
    pl = Planner(thesis_actions())
    goal = parse_goal("norm(location-(3,2))<0.15")
    z = z_of(0.30, 88.0, location=(3.0, 0.5), heading=(0.0, 1.0))
    dec = pl.decide(goal, z)
    assert dec.kind == "pose"
    assert dec.steps[0].action.direction == "robot_heading"
    assert {str(t) for t in dec.steps[0].search_terms} >= {"distance ≤ 0.22", "angle ≥ 68", "angle ≤ 103"}
    # a goal term itself undone by the sub-goal: the approach to distance < 0.3 from 0.35 needs
    # distance ≥ 0.43 first; the pose search is used, not a failure
    dec = pl.decide(parse_goal("distance<0.3"), z_of(0.35, 90.0))
    assert dec.kind == "pose"


def test_miss_distance_and_misalignment_to_the_goal_disc():
    from stages.plan import miss_distance, misalignment_deg

    z = z_of(0.2, 90.0, location=(3.0, 0.0), heading=(0.0, 1.0))
    assert miss_distance(z, "robot_heading", (3.0, 2.0)) == pytest.approx(0.0)
    assert miss_distance(z, "robot_heading", (3.1, 2.0)) == pytest.approx(0.1)
    assert miss_distance(z, "robot_heading", (3.0, -1.0)) == pytest.approx(1.0)    # behind: its distance
    assert misalignment_deg(z, "robot_heading", (3.1, 1.0)) == pytest.approx(math.degrees(math.atan(0.1)))
    # the disc of radius 0.1 about (3.1, 1) is seen within the heading: no misalignment left
    assert misalignment_deg(z, "robot_heading", (3.1, 1.0), 0.1) == pytest.approx(0.0, abs=0.3)
    assert misalignment_deg(z, "robot_heading", (3.0, 0.05), 0.1) == 0.0              # inside the disc


def test_line_and_cone_requirements():
    """A constant push must start on a line through the goal's inner disc; a steering law only
    needs the goal within its cone."""
    from stages.plan import PlanParams

    goal = parse_goal("norm(location-(3,2))<0.15")
    # heading 10° off the goal direction, 2 m away: the line misses by 0.35 m
    h = (math.sin(math.radians(10)), math.cos(math.radians(10)))
    z = z_of(0.15, 90.0, location=(3.0, 0.0), heading=h)
    line = Planner(thesis_actions(), PlanParams(dir_requirement="line")).decide(goal, z)
    cone = Planner(thesis_actions(), PlanParams(dir_requirement="cone")).decide(goal, z)
    assert line.kind == "pose" and MISS in {t.percept for t in line.steps[0].search_terms}
    assert cone.kind == "act" and cone.steps[0].action.direction == "robot_heading"
    # the cone is capped by the learned spread acos(1 − ε') of action V (ε' = 0.13: 29.6°)
    wide = Planner(thesis_actions(), PlanParams(dir_requirement="cone", dir_tolerance=80.0))
    term = [t for t in wide.context_terms(thesis_actions()[4], goal.terms[0]) if t.percept == MISALIGNMENT][0]
    assert term.bound == pytest.approx(math.degrees(math.acos(0.87)))
    with pytest.raises(PlanningError, match="dir_requirement"):
        PlanParams(dir_requirement="spiral")


def test_alignment_scaled_by_the_written_radius():
    """A term worked on inside its written bound (Term.outer) keeps the push's alignment requirement
    of the written radius: the line β·0.15 and the cone's disc β·0.15, not β·0.10."""
    from stages.plan import PlanParams

    push = thesis_actions()[4]
    written = Term("location", "norm", "<", 0.15, (3.0, 2.0))
    inner = Term("location", "norm", "<", 0.10, (3.0, 2.0), outer=0.15)
    plain = Term("location", "norm", "<", 0.10, (3.0, 2.0))
    line = Planner(thesis_actions(), PlanParams(dir_requirement="line"))
    assert line.alignment_term(push, inner).bound == pytest.approx(0.5 * 0.15)
    assert line.alignment_term(push, inner) == line.alignment_term(push, written)
    assert line.alignment_term(push, plain).bound == pytest.approx(0.5 * 0.10)
    # the cone: the misalignment to the disc of β·0.15 about the goal
    z = z_of(0.15, 90.0, location=(3.0, 0.0), heading=(math.sin(math.radians(3)), math.cos(math.radians(3))))
    cone = Planner(thesis_actions(), PlanParams(dir_requirement="cone"))
    assert cone.evaluate(z, push, inner)[MISALIGNMENT] == pytest.approx(cone.evaluate(z, push, written)[MISALIGNMENT])
    assert cone.evaluate(z, push, plain)[MISALIGNMENT] > cone.evaluate(z, push, inner)[MISALIGNMENT]
    # the tighter bound is the one that must hold
    near = z_of(0.2, 90.0, location=(3.0, 1.88))
    assert not inner.holds(near) and written.holds(near)


def _two_approaches():
    """The thesis actions with a second, slower approach (utility 0.9) listed before the thesis's
    (0.61): both contexts hold at distance 1.8 m, angle 90."""
    from dataclasses import replace

    acts = thesis_actions()
    slow = replace(acts[3], control=(0.1, 0.0), utility=0.9)
    return [slow] + acts


def test_among_actions_whose_context_holds_the_highest_utility_is_chosen():
    from dataclasses import replace

    acts = _two_approaches()
    acts[0] = replace(acts[0], utility=0.5)                            # now below the thesis's 0.61
    dec = Planner(acts).decide(parse_goal("distance<1"), z_of(1.8, 90.0))
    assert dec.kind == "act" and [s.action.control for s in dec.steps] == [(0.2, 0.0)]
    dec = Planner(_two_approaches()).decide(parse_goal("distance<1"), z_of(1.8, 90.0))
    assert [s.action.control for s in dec.steps] == [(0.1, 0.0)]


def test_a_blocked_action_is_ranked_last():
    """An action blocked for making no progress gives way to any other, even one of lower utility."""
    pl = Planner(_two_approaches())
    pl.blocked.add(0)                                                   # the 0.9 approach
    dec = pl.decide(parse_goal("distance<1"), z_of(1.8, 90.0))
    assert dec.kind == "act" and [s.action.control for s in dec.steps] == [(0.2, 0.0)]


def test_strict_bounds_are_violated_at_the_bound_and_written_symbols_parse():
    """``<`` and ``>`` fail at the bound itself, ``<=`` and ``>=`` hold there; ``≤``/``≥`` read as the
    non-strict operators."""
    assert not parse_goal("distance<1").holds({"distance": 1.0})
    assert parse_goal("distance<=1").holds({"distance": 1.0})
    assert not parse_goal("distance>1").holds({"distance": 1.0})
    assert parse_goal("distance>=1").holds({"distance": 1.0})
    assert parse_goal("distance≤1").terms[0].op == "<=" and parse_goal("distance≥1").terms[0].op == ">="


def test_need_of_terms_that_keep_a_percept_away():
    """``|angle − 90| > 10`` at 85 must move further below 90 (dec), at 95 further above (inc);
    ``‖location − c‖ > r`` asks no dir[f_k] action (need None) and the value terms inc/dec."""
    away = Term("angle", "abs", ">", 10.0, (90.0,))
    assert away.need({"angle": 85.0}) == "dec" and away.need({"angle": 95.0}) == "inc"
    assert away.need({"angle": 75.0}) is None
    out = Term("location", "norm", ">", 0.5, (3.0, 2.0))
    assert out.need({"location": np.array([3.0, 2.1])}) is None
    assert Term("distance", "value", ">", 0.43).need({"distance": 0.3}) == "inc"


def test_targets_aim_the_subgoal_margins_inside_the_bounds():
    """The face sub-goal angle ≥ 69 aims subgoal_margin_angle (6°) inside it, at 75; the approach
    to distance < 1 aims subgoal_margin_distance (0.03 m) inside, at 0.97."""
    dec = Planner(thesis_actions()).decide(parse_goal("distance<1"), z_of(1.8, 45.0))
    assert [s.target for s in dec.steps] == [pytest.approx(75.0), pytest.approx(0.97)]
    assert Term("distance", "value", "<", 1.0).target(0.03) == pytest.approx(0.97)
    assert Term("distance", "value", ">=", 0.43).target(0.03) == pytest.approx(0.46)
    assert Term("angle", "abs", "<", 10.0, (90.0,)).target(6.0) == 90.0


def test_a_location_action_without_a_direction_does_not_serve_a_norm_goal():
    """Only a dir[f_k] action moves the location towards a centre: with the push replaced by a
    'location mag' action the move goal has no plan."""
    from dataclasses import replace

    acts = thesis_actions()
    acts[4] = replace(acts[4], behaviour="mag", epsilon_prime=None)
    dec = Planner(acts).decide(parse_goal("norm(location-(3,2))<0.15"), z_of(0.18, 90.0, location=(3.0, 0.5),
                                                                              heading=(0.0, 1.0)))
    assert dec.kind == "fail" and "no action changes location" in dec.reason


def test_an_action_whose_context_holds_beats_one_of_higher_utility_whose_context_fails():
    """Fewer failing context constraints rank before utility: a 0.9 approach needing angle ≥ 100 at
    angle 90 gives way to the thesis's 0.61 approach, whose context holds."""
    from dataclasses import replace

    from stages.learn_actions import Constraint

    acts = _two_approaches()
    acts[0] = replace(acts[0], context=acts[0].context + (Constraint("angle", ">=", 100.0),))
    dec = Planner(acts).decide(parse_goal("distance<1"), z_of(1.8, 90.0))
    assert dec.kind == "act" and [s.action.control for s in dec.steps] == [(0.2, 0.0)]


def test_an_unperceived_goal_percept_fails_at_once():
    dec = Planner(thesis_actions()).decide(parse_goal("distance<1"), z_of(math.nan, 90.0))
    assert dec.kind == "fail" and "not perceived" in dec.reason


def _scalar_action(filter: str, behaviour: str, context):
    from stages.plan import _hand_action

    return _hand_action(filter, behaviour, 0.1, context, (0.1, 0.0), 0.5, (0.01,))


def test_chain_depth_is_bounded_by_max_depth():
    """face → approach → push needs depth 2; with max_depth 1 the approach (at depth 1) searches a
    pose instead of chaining the face."""
    from dataclasses import replace

    from stages.learn_actions import Constraint
    from stages.plan import PlanParams

    acts = thesis_actions()
    acts[4] = replace(acts[4], context=(Constraint("distance", "<=", 0.22),))
    goal = parse_goal("norm(location-(3,2))<0.15")
    z = z_of(1.5, 40.0, heading=(0.0, 1.0))
    assert len(Planner(acts, PlanParams(max_depth=2)).decide(goal, z).steps) == 3
    dec = Planner(acts, PlanParams(max_depth=1)).decide(goal, z)
    assert dec.kind == "pose"
    assert [(s.action.filter, s.via_pose) for s in dec.steps] == [("distance", True), ("location", False)]


def test_a_cycle_of_contexts_ends_in_a_pose_search():
    """A (a inc) needs b ≥ 1, B (b inc) needs a ≥ 1: the chain for a > 2 is A ⇐ B ⇐ A again, where
    the constraint b ≥ 1 is already being sought: that A searches a pose: [pose A, B, A]."""
    acts = [_scalar_action("a", "inc", [("b", ">=", 1.0)]), _scalar_action("b", "inc", [("a", ">=", 1.0)])]
    dec = Planner(acts).decide(parse_goal("a>2"), {"a": 0.0, "b": 0.0})
    assert dec.kind == "pose"
    assert [(s.action.filter, s.via_pose) for s in dec.steps] == [("a", True), ("b", False), ("a", False)]
    assert [str(t) for t in dec.steps[0].search_terms] == ["b ≥ 1"]


def test_a_subgoal_that_undoes_a_grandparent_constraint_hands_the_pose_search_to_its_owner():
    """r > 1 ⇐ A0 (needs p ≤ 0) ⇐ A1 (p dec, needs q ≥ 1) ⇐ A2 (q inc, needs p ≥ 2): A2's context
    undoes p ≤ 0, so A0 — whose context holds p ≤ 0 — searches a pose, not A1."""
    acts = [_scalar_action("r", "inc", [("p", "<=", 0.0)]), _scalar_action("p", "dec", [("q", ">=", 1.0)]),
            _scalar_action("q", "inc", [("p", ">=", 2.0)])]
    dec = Planner(acts).decide(parse_goal("r>1"), {"r": 0.0, "p": 1.0, "q": 0.0})
    assert dec.kind == "pose"
    assert [(s.action.filter, s.via_pose) for s in dec.steps] == [("r", True)]
    assert [str(t) for t in dec.steps[0].search_terms] == ["p ≤ 0"]


def test_a_subgoal_two_levels_down_that_undoes_the_goal_term_searches_a_pose():
    """r ≤ 0 ⇐ A0 (r dec, needs q ≥ 1) ⇐ A1 (q inc, needs r ≥ 2): satisfying A1's context undoes the
    goal term itself; A0 searches a pose (not a failure)."""
    acts = [_scalar_action("r", "dec", [("q", ">=", 1.0)]), _scalar_action("q", "inc", [("r", ">=", 2.0)])]
    dec = Planner(acts).decide(parse_goal("r<=0"), {"r": 1.0, "q": 0.0})
    assert dec.kind == "pose" and [(s.action.filter, s.via_pose) for s in dec.steps] == [("r", True)]


def test_miss_distance_of_a_diagonal_push_and_misalignment_on_the_disc_rim():
    from stages.plan import miss_distance, misalignment_deg

    z = {"location": np.array([0.0, 0.0]), "h": np.array([1.0, 1.0]) / math.sqrt(2.0)}
    # the line y = x passes (1, 2) at |1 − 2|/√2
    assert miss_distance(z, "h", (1.0, 2.0)) == pytest.approx(1.0 / math.sqrt(2.0))
    # a location on the rim of the disc (distance = radius) counts as inside it, whatever f_k
    rim = {"location": np.array([3.0, 0.0]), "h": np.array([0.0, -1.0])}
    assert misalignment_deg(rim, "h", (3.0, 0.1), 0.1) == 0.0


def test_pose_search_error_is_the_scaled_violation_vector_of_the_tightened_terms():
    """From a pose where nothing changes the search stays put (1 + 5 rounds of 10 moves, the step
    halved from 0.2 to 0.0125 m) and reports the length of the violations of the tightened terms,
    each divided by its scale, plus 10 × the collision overlap:

    * distance ≤ 0.22 aims 2·0.25·0.03 inside: ≤ 0.205; at 1.22 it is violated by 1.015 (scale 1 m);
    * 68 ≤ angle ≤ 103 aims 0.25·35 inside each end: [76.75, 94.25]; at 60 violated by 16.75 (30°);
    * misalignment ≤ 25 aims at 0.3·25 = 7.5; at 40 violated by 32.5 (scale 30°, an angle)."""
    terms = [Term("distance", "value", "<=", 0.22), Term("angle", "value", ">=", 68.0),
             Term("angle", "value", "<=", 103.0), Term(MISALIGNMENT, "value", "<=", 25.0)]
    z = {"distance": 1.22, "angle": 60.0, MISALIGNMENT: 40.0}
    res = search_pose(terms, lambda pose: z, (0.5, 0.5, 0.0), collision=lambda pose: 0.05)
    assert res.pose == (0.5, 0.5, 0.0) and res.evaluations == 51 and not res.found
    assert res.error == pytest.approx(math.hypot(1.015, 16.75 / 30.0, 32.5 / 30.0) + 0.5)
    assert res.violations == {"distance ≤ 0.205": pytest.approx(1.015), "angle ≥ 76.75": pytest.approx(16.75),
                              "angle ≤ 94.25": 0.0, "misalignment ≤ 7.5": pytest.approx(32.5)}
    # a violation of a hundredth of a metre is not found
    near = search_pose(terms[:1], lambda pose: {"distance": 0.215}, (0.0, 0.0, 0.0))
    assert near.error == pytest.approx(0.01) and not near.found


def test_pose_search_restarts_on_a_ring_facing_the_object_and_keeps_the_best():
    """With 1 mm steps (one round of 10 moves per start: 11 observations) on a violation flat but
    for a step at x = 3.3, the 12 ring starts lie search_ring from the object, 30° apart, each
    facing it, and the best start wins (the ring poses east of x = 3.3 see the smaller violation)."""
    from stages.plan import PlanParams

    seen = []

    def obs(pose):
        seen.append(pose)
        return {"distance": 1.205 + (0.0 if pose[0] > 3.3 else 1.0)}

    p = PlanParams(search_step=0.001, search_min_step=0.001)
    res = search_pose([Term("distance", "value", "<=", 0.22)], obs, (0.0, 0.0, 0.0), around=(3.0, 0.0), params=p)
    assert res.evaluations == 13 * 11 == len(seen)
    assert res.error == pytest.approx(1.0) and res.pose[0] > 3.3
    ring = np.array(seen[11::11])
    assert np.allclose(np.hypot(ring[:, 0] - 3.0, ring[:, 1]), 0.6)
    bearing = np.arctan2(ring[:, 1], ring[:, 0] - 3.0)
    assert np.allclose(np.diff(np.unwrap(bearing)), 2 * math.pi / 12)
    facing = np.arctan2(-ring[:, 1], 3.0 - ring[:, 0])
    assert np.allclose(np.cos(ring[:, 2] - facing), 1.0)


def test_pose_search_climbs_by_the_steepest_of_its_moves():
    """From (0, 0) towards a disc about (1, 0.3) three of the ten moves improve — +x (0.854), the
    diagonal +x+y (0.806) and +x−y (0.943) — and the climb takes the steepest, to (0.2, 0.2): the
    second round's moves are about that pose. It ends inside the disc."""
    seen = []

    def obs(pose):
        seen.append(pose)
        return {"distance": 0.205 + max(0.0, math.hypot(pose[0] - 1.0, pose[1] - 0.3) - 0.05)}

    res = search_pose([Term("distance", "value", "<=", 0.22)], obs, (0.0, 0.0, 0.0))
    assert seen[11] == pytest.approx((0.2 + 0.2, 0.2, 0.0))          # move (+1, 0, 0) about (0.2, 0.2)
    assert res.found and math.hypot(res.pose[0] - 1.0, res.pose[1] - 0.3) <= 0.05
