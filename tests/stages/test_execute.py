"""Closed-loop tests of the executive in the tasks scenario (thesis §6.7)."""

from __future__ import annotations

import math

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
    assert r.time_s == pytest.approx(1.0 + 3.0, abs=0.2)      # hidden at 1 s, given up lost_timeout later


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


def test_the_angle_percept_is_the_learned_one_for_any_laser():
    """angle(τ) as the percepts the actions were learned from compute it (filters.support_angle): 90
    for an object ahead, 60 for one 30° to the right, whatever the laser's beams. The executive took
    the bare mean beam index: 405 for an object ahead of an 811-beam laser from −135° at 1/3°."""
    import numpy as np

    from stages.execute import BeliefMap, percepts_from_scan
    from stages.filters import support_angle

    bmap = BeliefMap(0.05, -5.0, -5.0, np.zeros((200, 200), bool), np.ones((200, 200), bool))
    for n, amin, inc in ((181, -math.pi / 2, math.radians(1.0)), (811, math.radians(-135.0), math.radians(1 / 3))):
        angles = amin + inc * np.arange(n)
        for bearing, want in ((0.0, 90.0), (-30.0, 60.0)):
            ranges = np.full(n, np.inf)
            face = np.flatnonzero(np.abs(angles - math.radians(bearing)) <= math.radians(4.0) + 1e-9)
            ranges[face] = 1.0
            z = percepts_from_scan(ranges, angles, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bmap, None, ExecParams())
            assert z["angle"] == pytest.approx(want, abs=0.2), (n, bearing)
            assert z["angle"] == pytest.approx(support_angle(face, amin, inc), abs=1e-9)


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


def _empty_map():
    import numpy as np

    from stages.execute import BeliefMap

    return BeliefMap(0.05, -5.0, -5.0, np.zeros((200, 200), bool), np.ones((200, 200), bool))


def _beams():
    import numpy as np

    return np.radians(np.arange(181) - 90.0)


def _face(ranges, beams, x):
    """Readings of a flat face at x (laser frame, laser at the origin facing +x) on ``beams``."""
    import numpy as np

    ranges[beams] = x / np.cos(_beams()[beams])
    return ranges


def test_percepts_pick_the_longest_run_or_the_one_nearest_the_last_location():
    """Two faces, beams 80..89 at x = 1 and 90..93 at x = 2 (a range jump > 0.15 m splits them):
    without a last location the longer run is the object; with one, the run nearest it. A beam
    missing inside a run (an index gap of 2) does not split it; a lone reading is no object."""
    import numpy as np

    from stages.execute import percepts_from_scan

    p, bm, a = ExecParams(), _empty_map(), _beams()
    r = _face(_face(np.full(181, np.inf), np.arange(80, 90), 1.0), np.arange(90, 94), 2.0)
    z = percepts_from_scan(r, a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bm, None, p)
    assert z["support"].tolist() == list(range(80, 90)) and z["distance"] == pytest.approx(1.0 / np.cos(a[89]))
    z = percepts_from_scan(r, a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bm, np.array([2.1, 0.05]), p)
    assert z["support"].tolist() == list(range(90, 94)) and z["distance"] == pytest.approx(2.0)
    gap = _face(np.full(181, np.inf), np.arange(85, 96), 1.0)
    gap[90] = np.inf
    z = percepts_from_scan(gap, a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bm, None, p)
    assert z["support"].tolist() == [85, 86, 87, 88, 89, 91, 92, 93, 94, 95] and z["angle"] == pytest.approx(90.0)
    lone = np.full(181, np.inf)
    lone[90] = 1.0
    assert np.isnan(percepts_from_scan(lone, a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bm, None, p)["distance"])


def test_percepts_ignore_a_run_far_from_the_last_location():
    """A run whose centroid is more than 0.8 m from the last location is not the object: ⊥."""
    import numpy as np

    from stages.execute import percepts_from_scan

    r = _face(np.full(181, np.inf), np.arange(85, 96), 1.0)
    z = percepts_from_scan(r, _beams(), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), _empty_map(), np.array([1.5, 1.0]),
                           ExecParams())
    assert np.isnan(z["distance"]) and np.isnan(z["angle"])


def test_percepts_of_an_object_at_the_edge_of_the_view_keep_the_last_location():
    """A run reaching beam 1 (or 179 of 0..180) is cut by the edge of the view: its location is the
    last one; a run clear of the edges is located from its readings, whatever the last location."""
    import numpy as np

    from stages.execute import percepts_from_scan

    p, bm, a = ExecParams(), _empty_map(), _beams()
    for beams in (np.arange(1, 7), np.arange(174, 180)):
        r = np.full(181, np.inf)
        r[beams] = 1.0
        prev = np.array([np.cos(a[beams]).mean(), np.sin(a[beams]).mean()]) * 1.05
        z = percepts_from_scan(r, a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bm, prev, p)
        assert z["cut"] and np.array_equal(z["location"], prev)
    r = _face(np.full(181, np.inf), np.arange(85, 96), 1.0)
    z = percepts_from_scan(r, a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), bm, np.array([1.2, 0.05]), p)
    assert not z["cut"] and z["location"] == pytest.approx([1.0 + p.object_depth, 0.0], abs=1e-12)


def test_percepts_location_moved_by_a_laser_frame_offset():
    """With ``offset`` (laser frame) the location is the centroid plus the offset rotated by the
    laser's heading: a laser facing +y sees the face at y = 1, and offset (0.1, 0) puts it at y = 1.1."""
    import math

    import numpy as np

    from stages.execute import percepts_from_scan

    r = _face(np.full(181, np.inf), np.arange(85, 96), 1.0)
    z = percepts_from_scan(r, _beams(), (0.0, 0.0, math.pi / 2), (0.0, -0.1, math.pi / 2), _empty_map(), None,
                           ExecParams(), offset=np.array([0.1, 0.0]))
    assert z["location"] == pytest.approx([0.0, 1.1], abs=1e-9)


def test_predicted_change_carries_only_an_object_ahead_by_the_travel_along_the_old_heading():
    import numpy as np

    from stages.execute import predicted_change

    mount = (0.1, 0.0, 0.0)
    # an object 10 cm away, inside the contact range 0.14 already: carried by the whole travel
    z = {"location": np.array([1.0, 0.0]), "distance": 0.10, "angle": 90.0}
    assert predicted_change(z, (0.0, 0.0, 0.0), (0.4, 0.0, 0.0), mount, 0.14)["location"] == \
        pytest.approx([0.4, 0.0])
    # beside the robot (angle 170): never carried
    side = {"location": np.array([0.0, 0.3]), "distance": 0.10, "angle": 170.0}
    assert predicted_change(side, (0.0, 0.0, 0.0), (0.4, 0.0, 0.0), mount, 0.14)["location"] == \
        pytest.approx([0.0, 0.0])
    # a turn during the travel: carried along the heading the robot had, by the travel along it
    z = {"location": np.array([1.0, 0.0]), "distance": 0.30, "angle": 90.0}
    assert predicted_change(z, (0.0, 0.0, 0.0), (0.4, 0.0, 0.5), mount, 0.14)["location"] == \
        pytest.approx([0.24, 0.0])


def _step(index, term, target):
    from stages.plan import PlanStep, thesis_actions

    return PlanStep(thesis_actions()[index], term, target)


def test_closed_law_commands():
    """The closed law of §6.7.1 on hand-built percepts (no latency change unless stated):

    * turning: ω = k_angle·1.5·(predicted angle − target) rad, clipped to 0.4, also past the goal
      (where the constant law's scale is 0) but not within 0.02 rad of it;
    * approaching: the constant speed, ω = k_angle·(angle − 90) rad; nothing once the scale is 0;
    * pushing: v scaled by the distance left along the heading over ε (0.21), ω = k_goal·atan2(lateral,
      max(along, push_lookahead)) plus k_angle·(|angle − 90| − deadband 10°) beyond the deadband."""
    import math

    import numpy as np

    from stages.execute import law_command
    from stages.plan import Term

    p = ExecParams(law="closed")
    none = {"angle": 0.0, "distance": 0.0, "location": np.zeros(2)}
    face = _step(0, Term("angle", "abs", "<", 10.0, (90.0,)), 90.0)
    assert law_command(face, {"angle": 80.0}, none, "closed", p, 0.0) == \
        pytest.approx((0.0, 1.2 * 1.5 * math.radians(-10.0)))
    assert law_command(face, {"angle": 80.0}, {**none, "angle": 4.0}, "closed", p, 0.0) == \
        pytest.approx((0.0, 1.2 * 1.5 * math.radians(-6.0)))
    assert law_command(face, {"angle": 80.0}, none, "constant", p, 0.0) == pytest.approx((0.0, -0.4 * 10 / 12))
    assert law_command(face, {"angle": 95.0}, none, "closed", p, 0.0) == \
        pytest.approx((0.0, 1.2 * 1.5 * math.radians(5.0)))
    assert law_command(face, {"angle": 90.5}, none, "closed", p, 0.0) == (0.0, 0.0)
    assert law_command(face, {"angle": 40.0}, none, "closed", p, 0.0) == pytest.approx((0.0, -0.4))

    approach = _step(3, Term("distance", "value", "<", 1.0), 0.97)
    assert law_command(approach, {"distance": 1.5, "angle": 100.0}, none, "closed", p, 0.0) == \
        pytest.approx((0.2, 1.2 * math.radians(10.0)))
    assert law_command(approach, {"distance": 0.9, "angle": 100.0}, none, "closed", p, 0.0) == (0.0, 0.0)

    term = Term("location", "norm", "<", 0.1, (3.2, 2.0))
    push = _step(4, term, np.array(term.center))
    up = math.pi / 2

    def cmd(loc, angle=90.0, law="closed"):
        return law_command(push, {"location": np.array(loc), "angle": angle, "distance": 0.15}, none, law, p, up)

    assert cmd((3.0, 0.5)) == pytest.approx((0.2, 1.2 * math.atan2(-0.2, 1.5)))        # goal 0.2 m to the right
    assert cmd((3.0, 0.5), law="constant") == pytest.approx((0.2, 0.0))
    assert cmd((3.0, 0.5), 95.0) == pytest.approx((0.2, 1.2 * math.atan2(-0.2, 1.5)))  # within the deadband
    assert cmd((3.0, 0.5), 105.0) == pytest.approx((0.2, 1.2 * math.radians(5.0) + 1.2 * math.atan2(-0.2, 1.5)))
    assert cmd((3.1, 1.8)) == pytest.approx((0.2 * 0.2 / 0.21, 1.2 * math.atan2(-0.1, 0.5)))
    assert cmd((3.2, 1.9)) == pytest.approx((0.2 * 0.1 / 0.21, 0.0), abs=1e-12)


def test_finishing_a_push_stops_near_the_centre_or_past_it():
    """Once the worked-on goal ‖location − (3, 2)‖ < 0.10 (written 0.15) holds, the push heading +y
    runs on while the centre is still ahead and more than finish_fraction (0.2) of the written
    radius (0.03 m) away; within 0.03 m, or past the centre, it stops."""
    import math

    import numpy as np

    from stages.execute import _finishing
    from stages.plan import Goal, Term

    inner = Term("location", "norm", "<", 0.10, (3.0, 2.0), outer=0.15)
    goal = Goal((inner,))
    push = _step(4, inner, np.array(inner.center))
    none = {"angle": 0.0, "distance": 0.0, "location": np.zeros(2)}
    p = ExecParams(law="constant")
    pose = (3.0, 1.5, math.pi / 2)

    def fin(loc):
        z = {"location": np.array(loc), "angle": 90.0, "distance": 0.15}
        return _finishing(push, goal, z, z, none, p, pose)

    assert fin((3.0, 1.9)) == pytest.approx((0.2 * 0.1 / 0.21, 0.0))
    assert fin((3.0, 1.975)) is None                     # 0.025 m from the centre: near enough
    assert fin((3.0, 2.05)) is None                      # past it


def test_simulated_observation_of_the_object_disc():
    """From (0, 0, 0) with the laser 0.1 m ahead, a disc of radius 0.16 at (3, 0) is at distance
    3 − 0.1 − 0.16 and angle 90 (its beams' mean index); a background disc at (1.5, 0), 1.5 m from it,
    hides it."""
    import math

    import numpy as np

    from simulator.geometry import Shapes
    from stages.execute import BeliefMap, make_observer

    angles = _beams()
    obs = make_observer(_empty_map(), np.array([3.0, 0.0]), 0.16, (0.1, 0.0, 0.0), angles)
    z = obs((0.0, 0.0, 0.0))
    assert z["distance"] == pytest.approx(2.74, abs=1e-9) and z["angle"] == pytest.approx(90.0)
    z2 = np.zeros((0, 2))
    wall = Shapes(z2, z2, np.zeros(0, np.int32), np.array([[1.5, 0.0]]), np.array([0.1]), np.zeros(1, np.int32))
    bm = _empty_map()
    hidden = make_observer(BeliefMap(bm.res, bm.ox, bm.oy, bm.occ, bm.free, wall), np.array([3.0, 0.0]), 0.16,
                           (0.1, 0.0, 0.0), angles)((0.0, 0.0, 0.0))
    assert math.isnan(hidden["distance"]) and math.isnan(hidden["angle"])


def test_pursue_turns_drives_and_backs_up():
    """Pure pursuit from (0, 0, 0): a goal 0.2 m to the left is turned to in place (not reversed to:
    it is 90° off, not behind); a goal ahead-left is driven to curving left, ω = 2v·sin α / ld; a
    goal 0.2 m just behind is backed up to."""
    import math

    from stages.execute import pursue

    p = ExecParams()
    assert pursue((0.0, 0.0, 0.0), [(0.0, 0.0), (0.0, 0.2)], None, p) == ((0.0, 0.4), False)
    (v, w), arrived = pursue((0.0, 0.0, 0.0), [(0.0, 0.0), (1.0, 0.2)], None, p)
    ld = math.hypot(1.0, 0.2)
    assert not arrived and (v, w) == pytest.approx((0.2, 2 * 0.2 * math.sin(math.atan2(0.2, 1.0)) / ld))
    (v, w), _ = pursue((0.0, 0.0, 0.0), [(0.0, 0.0), (-0.2, 0.02)], None, p)
    assert (v, w) == pytest.approx((-(0.8 * math.hypot(0.2, 0.02) + 0.02), math.atan2(0.02, 0.2)))


def test_search_and_path_calibrates_avoids_the_object_and_drives_near_poses_directly():
    """The push's pose search on the believed world (a disc at (3, 0)):

    * real distance 5 cm more than simulated at the start: the searched pose's simulated distance
      satisfies the tightened 0.205 with the 5 cm added, and it is near (< near_pose): a direct path;
    * from a pose overlapping the object (centres 0.30 apart, < radius + 0.2) it backs off to
      at least 0.36 m."""
    import math
    from types import SimpleNamespace

    import numpy as np

    from stages.execute import _search_and_path, make_observer
    from stages.plan import Planner, PlanParams, PlanStep, Term, thesis_actions

    p, bm, angles, mount = ExecParams(), _empty_map(), _beams(), (0.1, 0.0, 0.0)
    world = SimpleNamespace(sim=SimpleNamespace(mount=mount), angles=angles, t=0.0)
    planner = Planner(thesis_actions(), PlanParams(dir_requirement="line"))
    push = thesis_actions()[4]
    term = Term("location", "norm", "<", 0.15, (3.0, 2.0))
    step = PlanStep(push, term, np.array(term.center), via_pose=True,
                    search_terms=tuple(planner.context_terms(push, term)))
    sim = make_observer(bm, np.array([3.0, 0.0]), p.object_radius, mount, angles)

    start = (3.0, -0.5, math.pi / 2)
    z = dict(sim(start))
    z["distance"] += 0.05
    res, path = _search_and_path(step, z, start, bm, planner, p, world)
    assert res.found and sim(res.pose)["distance"] + 0.05 <= 0.205 + 1e-9
    assert math.hypot(res.pose[0] - start[0], res.pose[1] - start[1]) <= p.near_pose
    assert path == [(3.0, -0.5), (res.pose[0], res.pose[1])]

    start = (3.0, -0.30, math.pi / 2)
    res, path = _search_and_path(step, dict(sim(start)), start, bm, planner, p, world)
    assert math.hypot(res.pose[0] - 3.0, res.pose[1]) >= p.object_radius + 0.2 - 1e-9


def test_pose_searches_are_counted_against_max_replans(bmap):
    """The move needs one pose search: max_replans = 1 allows it."""
    from stages.evaluate_tasks import TASK_GOALS

    r = run_task(parse_goal(TASK_GOALS["move"]), seed=1000, law="constant", bmap=bmap,
                 params=ExecParams(law="constant", max_replans=1))
    assert r.success_robot, r.reason
    assert r.replans == 1


# ---------------------------------------------------------------------------------------------
# the closed loop's monitoring, judged on short scripted runs (commands recorded as issued)


@pytest.fixture
def commands(monkeypatch):
    """The (t, v, ω) of every command the executive issues (t from the start of the task: the
    runs below reuse a background grid, so the task starts at t = 0)."""
    issued = []
    act = TaskWorld.act

    def recording(self, v, w):
        issued.append((self.t, v, w))
        return act(self, v, w)

    monkeypatch.setattr(TaskWorld, "act", recording)
    return issued


def test_face_is_judged_on_the_percepts_as_sensed_not_only_as_predicted(bmap):
    """Facing the bin from 45° off, the predicted angle reaches the goal after some 1.6 s of turning
    ('done': nothing more to command), but the sensed angle only once the robot has truly turned:
    not before the 2 s latency plus 35° at 0.4 rad/s. "goal achieved" waits for both."""
    import math

    r = run_task(parse_goal("abs(angle-90)<10"), seed=3, law="constant", bmap=bmap)
    assert r.success_robot, r.reason
    notes = [n for _, n in r.log]
    assert notes.index("done") < notes.index("goal achieved")
    t_done = next(t for t, n in r.log if n == "done")
    assert t_done < 2.0
    assert r.time_s >= 2.0 + math.radians(35.0) / 0.4


def test_no_sweep_wait_when_the_object_is_clear_of_the_bumper(bmap, commands):
    """Facing a bin 0.25 m from the laser (beyond the bumper's contact range 0.24 − 0.10 = 0.14 m
    plus contact_slack): "goal achieved" comes as soon as the finishing turn dies out, although
    more than sweep_tolerance of turn is still queued — only an object touching the bumper would
    be swept by it."""
    import math

    p = ExecParams(law="constant")
    r = run_task(parse_goal("abs(angle-90)<10"), seed=3, law="constant", bmap=bmap, params=p,
                 object_pose=(0.55, 0.0))
    assert r.success_robot, r.reason
    contact = 0.24 - 0.10
    assert r.final["distance"] > contact + p.contact_slack + 0.05
    dt = 1.0 / 12.0
    queued = [w for t, _, w in commands if r.time_s - 2.0 - 1e-6 <= t < r.time_s - 1e-6]
    assert len(queued) == 24
    assert abs(sum(queued)) * dt > math.radians(p.sweep_tolerance)


def test_goal_not_judged_on_the_way_to_a_searched_pose(bmap):
    """The bin (3, 0) lies 0.17 m from the goal centre (3, 0.17), inside the worked-on radius 0.20
    but believed just outside it from the start: a pose search, then the drive there. On the way,
    a look through the drifting pose error finds the goal holding (judge_en_route=True stops
    there, ~1 s in); by default the goal is only judged on arrival."""
    goal = parse_goal("norm(location-(3,0.17))<0.25")
    r = run_task(goal, seed=3, law="constant", bmap=bmap, params=ExecParams(law="constant", time_limit=25.0))
    assert r.success_robot, r.reason
    marks = [n for _, n in r.log if n.startswith(("pose search", "reached the searched pose", "go-to-pose timed out",
                                                  "goal achieved"))]
    assert len(marks) == 3 and marks[0].startswith("pose search") and marks[1:] == [
        "reached the searched pose", "goal achieved"], marks
    assert r.time_s > 15.0
    eager = run_task(goal, seed=3, law="constant", bmap=bmap,
                     params=ExecParams(law="constant", time_limit=25.0, judge_en_route=True))
    assert eager.success_robot and eager.time_s < 5.0           # the same run, judged en route


def _dead_face_actions():
    """The thesis's actions with the face action (angle inc) commanding nothing: it never progresses."""
    import dataclasses

    from stages.plan import thesis_actions

    acts = thesis_actions(1.0 / 12.0)
    acts[0] = dataclasses.replace(acts[0], control=(0.0, 0.0))
    return acts


def test_an_action_without_progress_is_blocked_after_the_window_plus_latency(bmap):
    """An action whose term does not improve is blocked progress_window + latency (6 + 2 s) after
    it started (the first scan past 8 s), not before (its effect is 2 s late) and not never."""
    p = ExecParams(law="constant", time_limit=10.0)
    r = run_task(parse_goal("abs(angle-90)<10"), seed=3, law="constant", bmap=bmap, params=p,
                 actions=_dead_face_actions())
    assert not r.success_robot and "time limit" in r.reason
    blocked = [t for t, n in r.log if n.startswith("no progress on angle inc")]
    dt = 1.0 / 12.0
    assert len(blocked) == 1
    assert p.progress_window + 2.0 < blocked[0] <= p.progress_window + 2.0 + dt + 1e-9


def test_an_improving_action_is_never_blocked(bmap):
    """Approaching the bin from 2.7 m takes far longer than the progress window, but every scan
    brings it nearer: the approach is never blocked."""
    r = run_task(parse_goal("distance<0.6"), seed=3, law="constant", bmap=bmap)
    assert r.success_robot, r.reason
    t_app = next(t for t, n in r.log if n.startswith("distance dec"))
    assert r.time_s - t_app > ExecParams().progress_window + 2.0
    assert not [n for _, n in r.log if n.startswith("no progress")]


def test_no_path_gives_up_after_four_searches(bmap):
    """The bin against the bottom wall, to be pushed up to (3, 0): the push's pre-pose lies in the
    wall, so A* has no path; the fourth search in a row without one ends the run (not max_replans)."""
    from stages.plan import PlanParams

    r = run_task(parse_goal("norm(location-(3,0))<0.15"), seed=3, law="constant", bmap=bmap,
                 object_pose=(3.0, -2.6), params=ExecParams(law="constant", time_limit=20.0, max_replans=5),
                 plan_params=PlanParams(dir_requirement="line", search_restarts=1, search_max_evals=200))
    assert not r.success_robot
    assert r.reason.startswith("no reachable pose satisfies the context of")
    assert r.searches == 4 and r.replans == 4
    assert sum(1 for _, n in r.log if n.endswith(": no path")) == 4


def test_lost_object_is_searched_for_by_turning_towards_its_last_location(bmap, commands):
    """The bin (to the robot's right) removed at 1 s: the executive turns right, towards where it
    was last seen, at 0.4 rad/s, until its predicted heading passes it."""
    p = ExecParams(law="constant", lost_timeout=3.0)
    r = run_task(parse_goal("distance<1"), seed=3, law="constant", bmap=bmap, params=p, hide_object_after=1.0)
    assert not r.success_robot and "lost" in r.reason
    lost = [(v, w) for t, v, w in commands if 1.0 - 1e-6 <= t < 1.9]
    assert len(lost) == 11 and all(c == (0.0, -0.4) for c in lost), lost


def test_unverified_location_turns_the_object_into_view(bmap, commands):
    """The bin at the right edge of the view (cut by it, so not localised with localise_open_edge off)
    already in the goal: before judging it the robot turns it into view — right, at 0.4 rad/s (its
    angle is far below 90) — and the goal is achieved once a scan of it is localised."""
    p = ExecParams(law="constant", localise_open_edge=False)
    r = run_task(parse_goal("norm(location-(1.2,-1.2))<0.5"), seed=3, law="constant", bmap=bmap, params=p,
                 object_pose=(1.2, -1.2))
    assert r.success_robot, r.reason
    assert [n for _, n in r.log][-1] == "goal achieved" and len(r.log) == 3     # no plan was needed
    assert commands[0] == (0.0, 0.0, -0.4)
    turn = [w for t, _, w in commands if t < r.time_s - 1e-6]
    assert turn and all(w < 0 for w in turn)
