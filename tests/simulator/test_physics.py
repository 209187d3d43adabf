import math

import numpy as np

import pytest

from simulator.geometry import Part, transform_points
from simulator.physics import PhysicsWorld
from simulator.robot import RobotParams

BOX = 0.4  # m: side of the test box
GAP = 0.1  # m: initial gap between bumper and object


def box_parts(side=BOX):
    h = side / 2
    return [Part.poly([[-h, -h], [h, -h], [h, h], [-h, h]])]


def steps(seconds, dt=1 / 60):
    return int(round(seconds / dt))


def drive_until_contact(w, limit_s=5.0):
    for _ in range(steps(limit_s)):
        if w.bumper_pressed():
            return
        w.step()
    raise AssertionError("the robot never touched the object")


def pushing(*static) -> PhysicsWorld:
    """The robot at the origin driving 0.2 m/s at a 5 kg box GAP ahead (and ``static`` parts), stepped
    until the bumper touches it."""
    w = PhysicsWorld()
    rp = RobotParams()
    w.add_robot(rp, (0.0, 0.0, 0.0))
    if static:
        w.add_static(list(static))
    w.add_object(1, box_parts(), 5.0, 0.5, (rp.bumper_front + GAP + BOX / 2, 0.0, 0.0))
    w.set_robot_velocity(0.2, 0.0)
    drive_until_contact(w)
    return w


def test_drive_straight_one_metre():
    w = PhysicsWorld()
    w.add_robot(RobotParams(), (0.0, 0.0, 0.0))
    w.set_robot_velocity(0.2, 0.0)
    w.step(steps(5.0))
    x, y, th = w.robot_pose()
    assert x == pytest.approx(1.0, abs=0.03)
    assert abs(y) < 1e-6 and abs(th) < 1e-6


def test_turn_half_circle():
    w = PhysicsWorld()
    w.add_robot(RobotParams(), (0.0, 0.0, 0.0))
    w.set_robot_velocity(0.0, 0.4)
    w.step(steps(math.pi / 0.4))
    x, y, th = w.robot_pose()
    assert abs(th) == pytest.approx(math.pi, abs=0.03)
    assert math.hypot(x, y) < 1e-6


def test_velocity_command_is_clipped():
    w = PhysicsWorld()
    w.add_robot(RobotParams(), (0.0, 0.0, 0.0))
    w.set_robot_velocity(5.0, 0.0)
    w.step(steps(1.0))
    assert w.robot_velocity()[0] == pytest.approx(0.2, abs=1e-6)


def test_centred_push_carries_the_box():
    w = pushing()
    x0, y0, _ = w.pose(1)
    n, pressed = steps(10.0), 0
    for _ in range(n):
        w.step()
        pressed += w.bumper_pressed()
    x1, y1, th1 = w.pose(1)
    assert x1 - x0 >= 1.0
    assert abs(y1 - y0) < 0.05
    assert abs(th1) < 0.05
    assert pressed / n > 0.9
    assert w.bumper_pressed() and w.bumper_contacts() == [1]


def _off_centre_push(parts, mass, start):
    w = PhysicsWorld()
    rp = RobotParams()
    w.add_robot(rp, (0.0, 0.0, 0.0))
    w.add_object(1, parts, mass, 0.5, start)
    w.set_robot_velocity(0.2, 0.0)
    drive_until_contact(w)
    rx0 = w.robot_pose()[0]
    w.step(steps(10.0))
    return w, w.robot_pose()[0] - rx0, w.pose(1)


@pytest.mark.parametrize("offset", [0.18, -0.18])
def test_off_centre_box_slides_off_the_bumper(offset):
    rp = RobotParams()
    start = (rp.bumper_front + GAP + BOX / 2, offset, 0.0)
    w, robot_dx, (x, y, th) = _off_centre_push(box_parts(), 5.0, start)
    assert robot_dx == pytest.approx(2.0, abs=0.03)  # the robot was never held back for long
    assert not w.bumper_pressed()
    assert x - start[0] < 0.5 * robot_dx  # much less forward progress than the robot
    assert abs(y) > rp.radius and math.copysign(1.0, y) == math.copysign(1.0, offset)  # beside the path
    assert w.robot_pose()[0] > x  # the robot has passed it
    assert math.copysign(1.0, th) == math.copysign(1.0, offset)  # turned away from the robot


def test_off_centre_round_bin_slides_off_the_bumper():
    rp = RobotParams()
    r = 0.15
    start = (rp.bumper_front + GAP + r, 0.2, 0.0)
    w, robot_dx, (x, y, _) = _off_centre_push([Part.circle([0.0, 0.0], r)], 3.0, start)
    assert not w.bumper_pressed()
    assert x - start[0] < 0.25 * robot_dx
    assert y - r > rp.radius - 0.01  # pushed aside to the edge of the robot's swept corridor
    assert w.robot_pose()[0] > x


def test_box_pushed_into_wall_never_crosses_it_and_robot_stalls():
    wall_x = 1.2
    w, rp = pushing(Part.segment([wall_x, -3.0], [wall_x, 3.0])), RobotParams()
    for _ in range(steps(10.0)):
        w.step()
        x, _, th = w.pose(1)
        # The box's farthest point along x must stay on the near side of the wall line.
        reach = (BOX / 2) * (abs(math.cos(th)) + abs(math.sin(th)))
        assert x + reach < wall_x
        assert w.robot_pose()[0] + rp.bumper_front < wall_x
    rx = w.robot_pose()[0]
    w.step(steps(1.0))
    assert abs(w.robot_pose()[0] - rx) < 1e-3  # stalled
    assert abs(w.robot_velocity()[0]) < 1e-3
    assert w.bumper_pressed()


def test_slanted_push_into_a_wall_corner_never_tunnels():
    # The robot drives at 30° into a corner, turning, with a box ahead of it: check every step
    # that no box corner crosses either thin wall.
    w = PhysicsWorld()
    rp = RobotParams()
    w.add_robot(rp, (0.0, 0.0, math.radians(30)))
    w.add_static([Part.segment([1.5, -3.0], [1.5, 1.0]), Part.segment([-3.0, 1.0], [1.5, 1.0])])
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    d = rp.bumper_front + 0.05 + BOX / 2
    w.add_object(1, box_parts(), 5.0, 0.5, (d * c, d * s, 0.2))
    corners = box_parts()[0].verts
    for k in range(steps(15.0)):
        w.set_robot_velocity(0.2, 0.3 * math.sin(k / 40))
        w.step()
        pts = transform_points(corners, w.pose(1))
        assert pts[:, 0].max() < 1.5 and pts[:, 1].max() < 1.0
        rx, ry, _ = w.robot_pose()
        assert rx + rp.radius < 1.5 + 1e-3 and ry + rp.radius < 1.0 + 1e-3


def test_robot_stalls_against_a_bare_wall():
    w = PhysicsWorld()
    rp = RobotParams()
    w.add_robot(rp, (0.0, 0.0, 0.0))
    w.add_static([Part.segment([0.5, -3.0], [0.5, 3.0])])
    w.set_robot_velocity(0.2, 0.0)
    for _ in range(steps(5.0)):
        w.step()
        assert w.robot_pose()[0] + rp.bumper_front < 0.5
    assert w.bumper_contacts() == [0]


def test_object_at_rest_stays_put():
    w = PhysicsWorld()
    w.add_robot(RobotParams(), (0.0, 0.0, 0.0))
    w.add_object(1, box_parts(), 5.0, 0.5, (2.0, 1.0, 0.3))
    w.add_object(2, [Part.circle([0.0, 0.0], 0.15)], 3.0, 0.5, (-2.0, 0.0, 0.0))
    w.set_robot_velocity(0.1, 0.2)  # robot moving about, but never touching them
    w.step(steps(5.0))
    x, y, th = w.pose(1)
    assert math.hypot(x - 2.0, y - 1.0) < 1e-3 and abs(th - 0.3) < 1e-3
    x, y, _ = w.pose(2)
    assert math.hypot(x + 2.0, y) < 1e-3


def test_pushed_box_stops_when_the_robot_backs_off():
    w = pushing()
    w.step(steps(2.0))
    w.set_robot_velocity(-0.2, 0.0)
    w.step(steps(1.0))
    assert not w.bumper_pressed()
    rest = w.pose(1)
    w.set_robot_velocity(0.0, 0.0)
    w.step(steps(5.0))
    x, y, th = w.pose(1)
    assert math.hypot(x - rest[0], y - rest[1]) < 1e-3 and abs(th - rest[2]) < 1e-3


def test_set_pose_and_remove_object():
    w = PhysicsWorld()
    w.add_object(3, box_parts(), 5.0, 0.5, (0.0, 0.0, 0.0))
    w.add_object(4, box_parts(0.2), 1.0, 0.5, (1.0, 0.0, 0.0))
    assert w.object_ids == [3, 4]
    w.set_pose(3, (10.0, -5.0, 1.0))
    w.step(10)
    assert w.pose(3) == pytest.approx((10.0, -5.0, 1.0), abs=1e-9)
    w.remove_object(3)
    assert w.object_ids == [4]
    with pytest.raises(ValueError, match="entity id 4 is taken"):
        w.add_object(4, box_parts(), 5.0, 0.5, (0.0, 0.0, 0.0))


def test_object_with_parts_off_its_frame_origin_rests():
    # An L of two boxes, frame origin at one corner (centre of mass elsewhere): friction holds it.
    parts = [Part.poly([[0, 0], [0.4, 0], [0.4, 0.2], [0, 0.2]]),
             Part.poly([[0, 0.2], [0.2, 0.2], [0.2, 0.4], [0, 0.4]])]
    w = PhysicsWorld()
    w.add_object(1, parts, 4.0, 0.5, (1.0, 1.0, 0.0))
    w.step(60)
    assert w.pose(1) == pytest.approx((1.0, 1.0, 0.0), abs=1e-9)


def _scenario():
    w = PhysicsWorld()
    rp = RobotParams()
    w.add_robot(rp, (0.0, 0.0, 0.0))
    w.add_static([Part.segment([2.0, -2.0], [2.0, 2.0])])
    w.add_object(1, box_parts(), 5.0, 0.5, (0.6, 0.12, 0.1))
    w.add_object(2, [Part.circle([0.0, 0.0], 0.15)], 3.0, 0.4, (1.2, -0.3, 0.0))
    out = []
    for k in range(steps(12.0)):
        w.set_robot_velocity(0.2, 0.15 * math.sin(k / 90))
        w.step()
        if k % 30 == 0:
            out.append((w.robot_pose(), w.pose(1), w.pose(2), w.bumper_pressed()))
    return out


def test_determinism():
    assert _scenario() == _scenario()


def test_object_pose_is_the_pose_asked_for_even_with_offset_centre_of_mass():
    """Chipmunk rotates about the centre of gravity: an object whose mass centre is off its
    origin must still report (and be drawn at) exactly the pose it was placed or teleported at."""
    from simulator.catalogue import load_catalogue
    from simulator.physics import PhysicsWorld

    wheelchair = load_catalogue()["wheelchair"]
    w = PhysicsWorld()
    w.add_object(1, list(wheelchair.parts), wheelchair.mass, wheelchair.friction, (4.0, 4.0, 0.5))
    assert np.allclose(w.pose(1), (4.0, 4.0, 0.5), atol=1e-12)
    w.step(30)
    assert np.allclose(w.pose(1), (4.0, 4.0, 0.5), atol=1e-9)
    w.set_pose(1, (2.0, 1.0, -2.0))
    assert np.allclose(w.pose(1), (2.0, 1.0, -2.0), atol=1e-12)


@pytest.mark.parametrize("v, w_cmd", [(0.2, 0.4), (0.2, -0.4), (0.1, 0.3)])
def test_steady_arc_follows_the_unicycle(v, w_cmd):
    """Once the drive is up to speed, the robot follows unicycle_step's arc. Aiming each step's
    velocity at its own mid-heading left the robot w·dt behind: 5.6 mm off after 5 s at (0.2, 0.4)."""
    from simulator.robot import unicycle_step

    w = PhysicsWorld()
    w.add_robot(RobotParams(), (0.0, 0.0, 0.0))
    w.set_robot_velocity(v, w_cmd)
    w.step(steps(1.0))
    start = w.robot_pose()
    w.step(steps(5.0))
    x, y, th = w.robot_pose()
    ux, uy, uth = unicycle_step(start, v, w_cmd, 5.0)
    assert math.hypot(x - ux, y - uy) < 1e-4
    assert abs(math.remainder(th - uth, 2 * math.pi)) < 1e-9


def test_sliding_spinning_box_decays_on_the_limit_surface():
    """A box sliding and spinning at once: on the ellipsoidal limit surface with τ_max = f_max k and
    I = m k², both v and ω decelerate at the same rate f_max² / (m s), so v/ω keeps its initial
    ratio and they stop together. The pymunk body is kicked directly (nothing public sets a velocity)."""
    w = PhysicsWorld()
    w.add_object(1, box_parts(), 5.0, 0.5, (0.0, 0.0, 0.0))
    body = w._objects[1].body
    body.velocity, body.angular_velocity = (0.5, 0.0), 2.0
    w.step(3)
    vx, vy, om = w.velocity(1)
    assert 0.1 < vx < 0.45 and vy == pytest.approx(0.0, abs=1e-12)
    assert vx / om == pytest.approx(0.25, rel=1e-9)
    w.step(10)
    assert w.velocity(1) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_spinning_object_turns_about_its_area_weighted_centre_of_mass():
    """Two boxes of areas 0.16 and 0.01 m²: the centre of mass is the area-weighted mean of their
    centroids, x = (0.16·0.2 + 0.01·0.45) / 0.17, not the plain mean 0.325. A pure spin leaves it put."""
    parts = [Part.poly([[0, 0], [0.4, 0], [0.4, 0.4], [0, 0.4]]),
             Part.poly([[0.4, 0], [0.5, 0], [0.5, 0.1], [0.4, 0.1]])]
    cog = np.array([[(0.16 * 0.2 + 0.01 * 0.45) / 0.17, (0.16 * 0.2 + 0.01 * 0.05) / 0.17]])
    w = PhysicsWorld()
    w.add_object(1, parts, 2.0, 0.5, (1.0, 1.0, 0.0))
    w._objects[1].body.angular_velocity = 3.0
    before = transform_points(cog, w.pose(1))
    w.step(30)
    assert w.velocity(1) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert abs(w.pose(1)[2]) > 0.1  # it did turn
    assert np.allclose(transform_points(cog, w.pose(1)), before, atol=1e-9)


def test_non_convex_polygon_is_refused():
    # Chipmunk's Poly takes the convex hull silently: an L-shaped part must be split by the caller.
    ell = Part.poly([[0, 0], [0.4, 0], [0.4, 0.2], [0.2, 0.2], [0.2, 0.4], [0, 0.4]])
    with pytest.raises(ValueError, match="object 7: physics needs convex polygons"):
        PhysicsWorld().add_object(7, [ell], 1.0, 0.5, (0.0, 0.0, 0.0))


def test_robot_velocity_is_signed_along_the_heading():
    # Reversing at 0.1 m/s reports -0.1, not the speed 0.1 (heading π/2, so the motion is along -y).
    w = PhysicsWorld()
    w.add_robot(RobotParams(), (0.0, 0.0, math.pi / 2))
    w.set_robot_velocity(-0.1, 0.0)
    w.step(steps(1.0))
    assert w.robot_velocity() == pytest.approx((-0.1, 0.0), abs=1e-9)
    assert w.robot_pose()[1] < -0.05


def test_contacts_are_dropped_when_the_robot_is_teleported_away():
    # The body keeps the last step's arbiters until the next step; their contacts are now ~3 m
    # apart, beyond the tolerance, so no contact is reported.
    w = pushing()
    w.step(steps(0.5))
    assert w.bumper_contacts() == [1]
    w.set_robot_pose((-3.0, 0.0, 0.0))
    assert w.bumper_contacts() == []


def test_overlaps_measures_how_deep_bodies_interpenetrate():
    from simulator.geometry import STATIC_ID
    from simulator.physics import ROBOT_ID

    w = PhysicsWorld()
    w.add_robot(RobotParams(), (0.0, 0.0, 0.0))
    w.add_static([Part.segment([3.0, -3.0], [3.0, 3.0])])            # 1 cm thick: its face at x = 2.99
    w.add_object(1, box_parts(), 5.0, 0.5, (2.9, 0.0, 0.0))          # reaches 3.1: 11 cm into the wall
    w.add_object(2, [Part.circle([0.0, 0.0], 0.25)], 5.0, 0.5, (-0.35, 0.0, 0.0))   # 10 cm into the disc
    w.add_object(3, box_parts(), 5.0, 0.5, (1.0, 2.79 - BOX / 2, 0.0))
    w.add_static([Part.segment([-3.0, 2.8], [3.0, 2.8])])           # box 3 rests against its face
    assert w.overlaps(1, 0.005) == {STATIC_ID: pytest.approx(0.11)}       # a polygon in a segment
    assert w.overlaps(2, 0.005) == {ROBOT_ID: pytest.approx(0.10)}        # a circle in the disc
    assert w.overlaps(ROBOT_ID, 0.005) == {2: pytest.approx(0.10)}
    assert w.overlaps(3, 0.005) == {}                                     # touching is not overlapping
    w.step(steps(2.0))
    assert w.overlaps(1, 0.005) == {} and w.overlaps(2, 0.005) == {}      # the solver pushed them apart


def test_the_robot_velocity_is_clipped_both_ways_in_v_and_in_omega():
    """set_robot_velocity is called directly (stages.evaluate_actions), not only behind the command
    queue's own clip: a reverse speed and both turn rates are held at the robot's limits."""
    w = PhysicsWorld()
    rp = RobotParams()
    w.add_robot(rp, (0.0, 0.0, 0.0))
    for cmd, k, want in (((-5.0, 0.0), 0, -rp.v_max), ((0.0, -5.0), 1, -rp.w_max), ((0.0, 5.0), 1, rp.w_max)):
        w.set_robot_velocity(*cmd)
        w.step(60)
        assert w.robot_velocity()[k] == pytest.approx(want, abs=1e-6)
