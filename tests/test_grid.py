"""Planner grid: exact clearance, free cells, Dijkstra cost-to-go, reachability, bilinear sampling."""

import math
import time

import numpy as np
import pytest

from fanav_trl.sim.grid import Grid, check_reachable, sample
from fanav_trl.sim.scenario import Box, Cylinder, Scenario, ScenarioError, Task, load_scenario


def _room(walls=(), boxes=(), cylinders=(), w=6.0, h=4.0, trials=()):
    return Scenario(name="t", width=w, height=h, boxes=tuple(boxes), cylinders=tuple(cylinders), walls=tuple(walls),
                    trials=trials, path="t.yaml")


def test_sdf_is_exact_at_cell_centres_and_free_uses_radius_plus_margin():
    sc = _room(boxes=[Box(3.0, 2.0, 1.0, 0.5, 0.3)], cylinders=[Cylinder(1.0, 1.0, 0.3)])
    g = Grid.from_scenario(sc, 0.2, resolution=0.05, margin=0.05)
    assert g.shape == (120, 80)
    cen = g.cell_centres()
    np.testing.assert_allclose(g.sdf, sc.signed_distance(cen), atol=1e-12)
    # a cell centre 0.5 m right of the cylinder's axis: sdf = 0.5 - 0.3 = 0.2 < 0.25 -> not free
    ix, iy = g.cell_of(np.array([1.525, 1.025]))
    assert g.sdf[ix, iy] == pytest.approx(math.hypot(0.525, 0.025) - 0.3)
    np.testing.assert_array_equal(g.free, g.sdf >= 0.25)
    assert not g.free_at(np.array([[1.5, 1.0]]))[0] and g.free_at(np.array([[1.0, 3.0]]))[0]
    assert not g.free_at(np.array([[-0.1, 1.0]]))[0]  # outside the room


def test_bilinear_sample_is_exact_on_linear_fields():
    g = Grid.from_scenario(_room(), 0.2)
    cen = g.cell_centres()
    field = 2.0 * cen[..., 0] - 3.0 * cen[..., 1] + 1.0
    pts = np.random.default_rng(0).uniform([0.1, 0.1], [5.9, 3.9], size=(200, 2))
    np.testing.assert_allclose(sample(field, pts, 0.05), 2 * pts[:, 0] - 3 * pts[:, 1] + 1, atol=1e-9)
    np.testing.assert_allclose(g.clearance(cen[3, 5]), g.sdf[3, 5])


def test_cost_to_go_matches_straight_distance_in_an_empty_room():
    g = Grid.from_scenario(_room(), 0.2, clearance_weight=0.0)
    goal = np.array([5.0, 2.0])
    ctg = g.cost_to_go(goal)
    assert np.isinf(ctg[~g.free]).all()
    for p in ([1.0, 2.0], [1.0, 1.0], [3.0, 3.5]):
        d = math.dist(p, goal)
        c = float(g.sample(ctg, np.array(p)))
        # 8-connected metric: between the Euclidean distance and 1.0824 x it (+ one cell)
        assert d - 0.05 <= c <= 1.0824 * d + 0.05


def test_wall_blocks_and_a_doorway_gives_a_detour():
    closed = _room(walls=[(3.0, 0.0, 3.0, 4.0)])
    g = Grid.from_scenario(closed, 0.2)
    assert not g.reachable(np.array([[1.0, 2.0]]), np.array([5.0, 2.0]))[0]
    assert np.isinf(g.cost_to_go(np.array([5.0, 2.0]))[g.cell_of(np.array([1.0, 2.0]))])
    # doorway between y = 3.0 and 3.75: clear width 0.75 - 0.1 (wall thickness) = 0.65 m
    door = _room(walls=[(3.0, 0.0, 3.0, 3.0), (3.0, 3.75, 3.0, 4.0)])
    g = Grid.from_scenario(door, 0.2, clearance_weight=0.0)
    assert g.reachable(np.array([[1.0, 2.0]]), np.array([5.0, 2.0]))[0]
    c = float(g.sample(g.cost_to_go(np.array([5.0, 2.0])), np.array([1.0, 2.0])))
    detour = 2 * math.hypot(2.0, 3.375 - 2.0)  # via the doorway's centre
    assert detour - 0.1 <= c <= 1.0824 * detour + 0.1
    # a 0.45 m doorway is narrower than the 0.4 m disc plus 2 x 0.05 m margin: unreachable
    narrow = _room(walls=[(3.0, 0.0, 3.0, 3.0), (3.0, 3.55, 3.0, 4.0)])
    assert not Grid.from_scenario(narrow, 0.2).reachable(np.array([[1.0, 2.0]]), np.array([5.0, 2.0]))[0]


def test_clearance_penalty_keeps_paths_off_walls():
    sc = _room(boxes=[Box(3.0, 2.0, 0.4, 2.4)])
    plain = Grid.from_scenario(sc, 0.2, clearance_weight=0.0)
    soft = Grid.from_scenario(sc, 0.2, clearance_weight=2.0)
    goal, start = np.array([5.5, 2.0]), np.array([0.5, 2.0])
    c0 = float(plain.sample(plain.cost_to_go(goal), start))
    c1 = float(soft.sample(soft.cost_to_go(goal), start))
    assert c1 > c0 > 5.0


def test_cost_to_go_is_fast_and_cached_on_senv1():
    sc = load_scenario("SEnv1")
    g = Grid.from_scenario(sc, 0.2)
    goals = [np.array([t.gx, t.gy]) for t in sc.tasks(0)[:5]]
    t0 = time.perf_counter()
    fields = [g.cost_to_go(q) for q in goals]
    per_goal = (time.perf_counter() - t0) / len(goals)
    assert per_goal < 0.2, f"cost-to-go took {per_goal:.3f} s per goal"
    assert g.cost_to_go(goals[0] + 0.001) is fields[0]  # same goal cell -> cached
    assert np.isfinite(fields[0][g.free]).mean() > 0.99


def test_goal_closer_to_an_obstacle_than_the_margin_still_links_to_free_cells():
    sc = _room(boxes=[Box(3.0, 2.0, 0.4, 0.4)])
    g = Grid.from_scenario(sc, 0.2)
    goal = np.array([3.42, 2.0])  # 0.22 m from the box: inside the radius + margin band
    assert not g.free_at(goal[None])[0]
    assert g.reachable(np.array([[0.5, 0.5]]), goal)[0]
    filled = g.cost_to_go_filled(goal)
    assert np.isfinite(filled).all()


def test_check_reachable_names_the_task():
    sc = _room(walls=[(3.0, 0.0, 3.0, 4.0)], trials=((Task(1.0, 1.0, 0.0, 2.0, 3.0), Task(1.0, 2.0, 0.0, 5.0, 2.0)),))
    with pytest.raises(ScenarioError) as e:
        check_reachable(sc, 0.2)
    msg = str(e.value)
    assert "\n" not in msg and "t.yaml" in msg and "tasks.trials[0][1]" in msg and "not reachable" in msg


def test_bad_grid_arguments():
    with pytest.raises(ScenarioError, match="resolution"):
        Grid.from_scenario(_room(), 0.2, resolution=0.0)
    with pytest.raises(ScenarioError, match="robot_radius"):
        Grid.from_scenario(_room(), -0.2)
