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
