"""PyBullet world: collision fires exactly when the disc touches; clearance equals the exact SDF."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fanav_trl.sim.world import MAX_COMPOUND_CHILDREN, World, wrap_angle

EPS = 1e-3  # m: poses 1 mm either side of contact


@pytest.fixture()
def world(box_room, turtlebot):
    w = World(box_room, turtlebot)
    yield w
    w.close()


def _either_side(world, contact_xy, outward):
    """(collides 1 mm inside, collides 1 mm outside) for a contact centre and outward unit vector."""
    c, o = np.asarray(contact_xy), np.asarray(outward) / np.linalg.norm(outward)
    inside, outside = world.collides(np.stack([c - EPS * o, c + EPS * o]))
    return bool(inside), bool(outside)


def test_box_face(world, turtlebot):
    # west face of the box is x = 3.5 m (y in [2, 4]); disc centre touches at x = 3.3 m
    for y in (2.1, 3.0, 3.9):
        assert _either_side(world, (3.5 - turtlebot.radius, y), (-1, 0)) == (True, False)


def test_box_corner(world, turtlebot):
    # south-west corner (3.5, 2.0): contact along the diagonal at distance r from the corner
    r = turtlebot.radius
    for ang in (-3 * math.pi / 4, -2.5, -2.0):  # directions from the corner into the free quadrant
        d = np.array([math.cos(ang), math.sin(ang)])
        assert _either_side(world, np.array([3.5, 2.0]) + r * d, d) == (True, False), ang


def test_cylinder(world, turtlebot):
    # cylinder (2.0, 4.8) r 0.3: contact at centre distance 0.5 m from any direction
    for ang in (0.0, 1.0, 2.5, -2.0, -0.5):
        d = np.array([math.cos(ang), math.sin(ang)])
        assert _either_side(world, np.array([2.0, 4.8]) + 0.5 * d, d) == (True, False), ang


def test_perimeter_wall_and_yawed_box(world, turtlebot, box_room):
    r = turtlebot.radius
    assert _either_side(world, (3.0, r), (0, 1)) == (True, False)  # south wall y = 0
    assert _either_side(world, (6.0 - r, 1.0), (-1, 0)) == (True, False)  # east wall x = 6
    # yawed box (1.5, 1.2) 0.6 x 0.4 yaw 0.5: its +x face, normal (cos .5, sin .5), centre distance 0.3
    b = box_room.boxes[1]
    n = np.array([math.cos(b.yaw), math.sin(b.yaw)])
    assert _either_side(world, np.array([b.x, b.y]) + (b.sx / 2 + r) * n, n) == (True, False)


def test_more_shapes_than_one_compound(many_room, turtlebot):
    """25 cylinders + 4 walls = 29 shapes > 16: every cylinder is present and exact."""
    w = World(many_room, turtlebot)
    try:
        assert w.num_obstacle_shapes == 29 > MAX_COMPOUND_CHILDREN
        for cy in many_room.cylinders:
            touch = np.array([cy.x + cy.r + turtlebot.radius, cy.y])
            assert _either_side(w, touch, (1, 0)) == (True, False), cy
    finally:
        w.close()


def test_clearance_equals_exact_distance_field(world, box_room, turtlebot):
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.3, 5.7, size=(200, 2))
    exact = box_room.signed_distance(xy) - turtlebot.radius
    got = world.clearance(xy, max_distance=10.0)
    free = exact > 0
    assert free.sum() > 100
    np.testing.assert_allclose(got[free], exact[free], atol=1e-4)
    # capped, and the disc half-way into the box face reads a negative gap
    assert world.clearance(np.array([[1.0, 3.0]]), max_distance=0.5)[0] == 0.5
    assert world.clearance(np.array([[3.4, 3.0]]), max_distance=0.5)[0] == pytest.approx(-0.1, abs=1e-4)


def test_robots_never_interact(world):
    # two robots at the same spot: no bodies, so neither collides with the other
    assert not world.collides(np.array([[1.0, 3.0, 0.0], [1.0, 3.0, 1.0]])).any()


def test_bad_input_and_close(box_room, turtlebot):
    w = World(box_room, turtlebot)
    with pytest.raises(ValueError, match="shape"):
        w.collides(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="NaN"):
        w.collides(np.array([[np.nan, 1.0]]))
    with pytest.raises(TypeError, match="load_scenario"):
        World("box_room", turtlebot)
    w.close()
    w.close()  # idempotent
    assert not w.connected


def test_wrap_angle():
    a = wrap_angle(np.array([math.pi, -math.pi, 3 * math.pi, 0.5, -0.5 - 4 * math.pi]))
    np.testing.assert_allclose(a, [math.pi, math.pi, math.pi, 0.5, -0.5], atol=1e-12)
    assert np.all(a > -math.pi) and np.all(a <= math.pi)
