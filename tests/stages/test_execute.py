"""Closed-loop tests of the executive in the tasks scenario (thesis §6.7)."""

from __future__ import annotations

import pytest

from stages.execute import ExecParams, TaskWorld, run_task, spin_map
from stages.plan import PlanningError, parse_goal


@pytest.fixture(scope="module")
def bmap():
    return spin_map(TaskWorld(seed=7), ExecParams())


def test_face_closed_loop_succeeds(bmap, tmp_path):
    out = tmp_path / "face.mcap"
    r = run_task(parse_goal("abs(angle-90)<10"), seed=3, law="closed", bmap=bmap, mcap=out)
    assert r.success_robot, r.reason
    assert abs(r.final["angle"] - 90) < 10
    assert abs(r.truth["angle"] - 90) < 10           # the truth agrees
    assert r.time_s < 8.0
    assert out.stat().st_size > 1000
    from stages.mcap_io import McapReader
    rd = McapReader(out)
    n_plan = sum(1 for _ in rd.messages({"/plan"}))
    topics = rd.info.topics()
    assert n_plan >= 2
    assert "/plan" in topics and "/scan" in topics


def test_unreachable_goal_stops(bmap):
    r = run_task(parse_goal("norm(location-(8,2))<0.15"), seed=3, law="constant", bmap=bmap)
    assert not r.success_robot and "unreachable" in r.reason
    assert r.time_s < 1.0


def test_goal_on_uncontrolled_percept(bmap):
    with pytest.raises(PlanningError, match="no action controls"):
        run_task(parse_goal("heading<0.5"), seed=3, bmap=bmap)


def test_object_lost_for_good(bmap):
    p = ExecParams(law="constant", lost_timeout=3.0)
    r = run_task(parse_goal("distance<1"), seed=3, law="constant", bmap=bmap, params=p, hide_object_after=1.0)
    assert not r.success_robot and "lost" in r.reason
    assert r.time_s < 8.0


def test_predicted_change_carries_the_object_only_after_contact():
    import numpy as np

    from stages.execute import predicted_change

    z = {"location": np.array([1.0, 0.0]), "distance": 0.30, "angle": 90.0}
    mount = (0.1, 0.0, 0.0)
    # 0.4 m forward with the bumper touching at range 0.14: the gap of 0.16 m closes first
    ch = predicted_change(z, (0.0, 0.0, 0.0), (0.4, 0.0, 0.0), mount, 0.14)
    assert ch["location"][0] == pytest.approx(0.24)
    assert ch["distance"] == pytest.approx(-0.16)
    assert predicted_change(z, (0.0, 0.0, 0.0), (0.4, 0.0, 0.0), mount, None)["location"][0] == 0.0
    # backing off never carries it
    assert predicted_change(z, (0.0, 0.0, 0.0), (-0.2, 0.0, 0.0), mount, 0.14)["location"][0] == 0.0


def test_shape_model_localisation_beats_the_centroid(bmap):
    """The object's location from its ch. 5 shape model (recognize.localise) is nearer the truth,
    in the robot's frame, than the centroid of its readings moved a fixed depth."""
    import math

    import numpy as np

    from stages.execute import ObjectLocaliser, object_model, percepts_from_scan

    p = ExecParams()
    errs_loc, errs_cen = [], []
    for k, (pose, theta) in enumerate([((3.0, -0.45, 1.571), 0.0), ((2.6, -0.6, 0.9), 0.5),
                                       ((3.3, -0.5, 2.0), 0.9), ((2.0, 0.3, -0.2), 0.3)]):
        w = TaskWorld(seed=20 + k, object_theta=theta)
        w.place_object()
        w.sim.phys.set_robot_pose(pose)
        model, ref = object_model(w.obj.model.name, p, w.sc.laser)
        lo = ObjectLocaliser(model, ref, w.angles, p)
        ranges, bel, lp, tb = w.sense()
        z = percepts_from_scan(ranges, w.angles, lp, bel, bmap, None, p)
        cen = np.asarray(z["location"]).copy()
        lo.update(z, ranges, lp)
        ox, oy, _ = w.sim.phys.pose(w.obj.entity_id)
        true_rel = np.array([ox - tb[0], oy - tb[1]])
        errs_cen.append(float(np.linalg.norm((cen - np.array(bel[:2])) - true_rel)))
        errs_loc.append(float(np.linalg.norm((np.asarray(z["location"]) - np.array(bel[:2])) - true_rel)))
        assert lo.fixes == 1 and lo.fresh
        # judging the goal: the same scan localised again on demand is still fresh
        assert lo.update(z, ranges, lp, force=True) and lo.fixes == 2
    assert max(errs_loc) < 0.03, errs_loc
    assert np.mean(errs_loc) < 0.5 * np.mean(errs_cen), (errs_loc, errs_cen)
    assert all(math.isfinite(e) for e in errs_cen)


def test_working_goal_moves_location_terms_inside_by_the_margin():
    """The executive works on a norm goal on the location location_margin inside its radius (the
    believed location carries the pose error), at most half the radius; robot-relative terms and
    a zero margin leave the goal as written."""
    from stages.execute import working_goal

    p = ExecParams()
    g = working_goal(parse_goal("norm(location-(3,2))<0.15 and distance<1"), p)
    t = g.terms[0]
    assert t.bound == pytest.approx(0.15 - p.location_margin) and t.outer == 0.15 and t.center == (3.0, 2.0)
    assert g.terms[1] == parse_goal("distance<1").terms[0]
    assert working_goal(parse_goal("norm(location-(3,2))<0.06"), ExecParams(location_margin=0.05)).terms[0].bound \
        == pytest.approx(0.03)
    assert working_goal(parse_goal("norm(location-(3,2))>0.5"), ExecParams(location_margin=0.05)).terms[0].bound \
        == pytest.approx(0.55)
    same = parse_goal("norm(location-(3,2))<0.15")
    assert working_goal(same, ExecParams(location_margin=0.0)) == same
    assert working_goal(parse_goal("abs(angle-90)<10"), p) == parse_goal("abs(angle-90)<10")


@pytest.mark.parametrize("law", ["closed", "constant"])
def test_move_succeeds_in_closed_loop(bmap, law):
    from stages.evaluate_tasks import TASK_GOALS

    r = run_task(parse_goal(TASK_GOALS["move"]), seed=1000, law=law, bmap=bmap)
    assert r.success_robot, r.reason
    dx, dy = r.truth["x"] - 3.0, r.truth["y"] - 2.0
    assert (dx * dx + dy * dy) ** 0.5 < 0.15            # the truth agrees
    assert r.time_s < 120.0
    assert r.localisations > 10
    # judged on arrival, not on the way to a searched pose (the bin lies still then and each scan
    # is a new look through the drifting pose error)
    marks = [n for _, n in r.log if n.startswith(("pose search", "reached the searched pose", "go-to-pose timed out",
                                                  "goal achieved"))]
    assert marks[-1] == "goal achieved" and (len(marks) == 1 or not marks[-2].startswith("pose search")), marks[-3:]


def _open_room(walls: bool = False):
    import numpy as np

    from stages.execute import BeliefMap

    occ = np.zeros((120, 120), bool)                  # 6 × 6 m at 5 cm, origin (-3, -3)
    if walls:
        occ[:, :4] = True                             # a wall along x = -3 … -2.8
    return BeliefMap(0.05, -3.0, -3.0, occ, ~occ)


def _clearance_along(path, disc, clearance):
    import numpy as np

    x, y, r = disc
    return np.array([np.hypot(px - x, py - y) - r - clearance for px, py in path])


def test_astar_backs_out_of_the_object_it_starts_against():
    """A robot touching the object (inside its inflated disc) gets a path that only leaves it:
    every waypoint farther from the disc than the last until the path is clear."""
    import numpy as np

    from stages.execute import astar

    disc = (0.0, 0.0, 0.16)
    start, goal = (0.0, -0.25), (0.0, 1.0)           # the object beside the robot, 0.25 m centre to centre
    path = astar(_open_room(), start, goal, 0.1, 0.26, [disc])
    assert path is not None and path[-1] == goal
    gap = _clearance_along(path, disc, 0.26)         # path[0] is the start's cell centre
    inside = int(np.argmax(gap > 0))                 # the first waypoint out of the inflation
    assert gap[0] < 0 and inside >= 1 and np.all(np.diff(gap[:inside + 1]) > 0)
    assert np.all(gap[inside:] > 0)                  # and it never goes back in


def test_astar_refuses_a_goal_inside_an_obstacle_and_leaves_a_wall():
    from stages.execute import astar

    room = _open_room(walls=True)
    assert astar(room, (1.0, 0.0), (0.05, 0.0), 0.1, 0.26, [(0.0, 0.0, 0.16)]) is None
    path = astar(room, (-2.65, 0.0), (1.0, 0.0), 0.1, 0.26)   # 0.15 m from the wall
    assert path is not None and path[-1] == (1.0, 0.0)
    xs = [p[0] for p in path]
    assert all(b >= a for a, b in zip(xs[:3], xs[1:4]))          # straight away from the wall first


@pytest.mark.parametrize("open_edge", [True, False])
def test_object_cut_by_the_edge_of_the_view_is_localised_from_the_last_fix(bmap, open_edge):
    """After a fix, the robot turns until the bin runs on past the right edge of its 180° view and
    the bin is shifted 6 cm: with localise_open_edge the cut scan is localised from the last fix
    (within 3 cm of the truth); without it the location stays where the last fix put it."""
    import math

    import numpy as np

    from stages.execute import ObjectLocaliser, object_model, percepts_from_scan

    p = ExecParams(localise_open_edge=open_edge, localise_every=1)
    w = TaskWorld(seed=21)
    w.place_object()
    ox, oy, oth = w.sim.phys.pose(w.obj.entity_id)
    w.sim.phys.set_robot_pose((ox, oy - 0.7, math.pi / 2))
    model, ref = object_model(w.obj.model.name, p, w.sc.laser)
    lo = ObjectLocaliser(model, ref, w.angles, p)

    def look():
        ranges, bel, lp, tb = w.sense()
        z = percepts_from_scan(ranges, w.angles, lp, bel, bmap, prev, p)
        lo.update(z, ranges, lp)
        x, y, _ = w.sim.phys.pose(w.obj.entity_id)
        rel = np.asarray(z["location"]) - np.array(bel[:2]) - np.array([x - tb[0], y - tb[1]])
        return z, float(np.linalg.norm(rel))

    prev = None
    z, err = look()
    assert lo.fresh and not z["cut"] and err < 0.03
    prev = fixed = np.asarray(z["location"]).copy()
    w.sim.phys.set_pose(w.obj.entity_id, (ox + 0.06, oy, oth))
    w.sim.phys.set_robot_pose((ox, oy - 0.7, math.pi / 2 + math.radians(84)))   # the bin at −84° and beyond
    z, err = look()
    assert z["cut"]
    if open_edge:
        assert lo.fresh and err < 0.03, err
    else:
        assert not lo.fresh and np.allclose(z["location"], fixed) and err > 0.05


def test_percepts_of_a_flat_face_ahead():
    """An object face 1 m ahead seen by beams 85..95 (of 181, 1° apart, beam 90 ahead) in an empty
    map: distance = the least range (1 m, beam 90), angle = the mean beam index (90), location =
    the readings' centroid moved object_depth farther from the laser."""
    import numpy as np

    from stages.execute import BeliefMap, percepts_from_scan

    bmap = BeliefMap(0.05, -5.0, -5.0, np.zeros((200, 200), bool), np.ones((200, 200), bool))
    angles = np.radians(np.arange(181) - 90.0)
    ranges = np.full(181, np.inf)
    face = np.arange(85, 96)
    ranges[face] = 1.0 / np.cos(angles[face])
    p = ExecParams()
    z = percepts_from_scan(ranges, angles, (0.0, 0.0, 0.0), (-0.1, 0.0, 0.0), bmap, None, p)
    assert z["distance"] == pytest.approx(1.0) and z["angle"] == pytest.approx(90.0)
    assert z["support"].tolist() == face.tolist()
    # every reading lies on x = 1, symmetric about y = 0: the centroid is (1, 0)
    assert z["location"] == pytest.approx([1.0 + p.object_depth, 0.0], abs=1e-12)


def test_finishing_keeps_turning_until_the_scaled_command_dies_out():
    """Once |angle − 90| < 10 holds at 84°, the face action still turns (eq. 6.11 scales its 0.4 rad/s
    by the 6° left of its 12° effect: −0.2 rad/s) although v = 0; at 90° its command is zero: stop."""
    import numpy as np

    from stages.execute import _finishing
    from stages.plan import PlanStep, thesis_actions

    goal = parse_goal("abs(angle-90)<10")
    face = thesis_actions()[0]
    assert (face.filter, face.behaviour, face.control, face.epsilon) == ("angle", "inc", (0.0, -0.4), 12.0)
    step = PlanStep(face, goal.terms[0], 90.0)
    change = {"angle": 0.0, "distance": 0.0, "location": np.zeros(2)}
    p = ExecParams(law="constant")
    z = {"distance": 1.5, "angle": 84.0, "location": np.array([1.5, 0.0])}
    assert _finishing(step, goal, z, z, change, p, (0.0, 0.0, 0.0)) == pytest.approx((0.0, -0.2))
    z["angle"] = 90.0
    assert _finishing(step, goal, z, z, change, p, (0.0, 0.0, 0.0)) is None
    other = PlanStep(face, parse_goal("abs(angle-90)<10").terms[0], 90.0)    # a term not of this goal
    assert _finishing(other, goal, z, z, change, p, (0.0, 0.0, 0.0)) is None
