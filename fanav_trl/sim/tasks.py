"""Start/goal task sampling for a room, the one rule every task set is drawn by.

A task (start x, y [m], start heading [rad], goal x, y [m]) is accepted when

- start and goal lie in free space with clearance >= robot radius + ``extra_clearance`` (0.1 m),
- the goal is reachable from the start over the planner's grid (same free component),
- the straight start-goal distance is >= ``min_distance`` m,
- the planner's shortest path (pure length, no clearance penalty) is at most ``max_path_fraction``
  (0.75) of the distance the robot can drive in its step limit (v_max * max_steps * dt), so every
  task can be solved in time;

headings are uniform in (-pi, pi]; coordinates are rounded to millimetres.  Tasks are *not*
filtered by whether any policy solves them (that would bias an evaluation).  Used by
``recipes/make_tasks.py`` for the fixed rooms and by :mod:`fanav_trl.sim.procgen`.
"""

from __future__ import annotations

import math

import numpy as np

from fanav_trl.sim.grid import Grid
from fanav_trl.sim.scenario import RobotProfile, Scenario, ScenarioError, Task

__all__ = ["sample_tasks", "EXTRA_CLEARANCE", "MAX_PATH_FRACTION"]

EXTRA_CLEARANCE = 0.1  # m over the robot radius, for starts and goals
MAX_PATH_FRACTION = 0.75


def sample_tasks(sc: Scenario, robot: RobotProfile, seed: int, n: int, *, min_distance: float = 3.0,
                 extra_clearance: float = EXTRA_CLEARANCE, max_path_fraction: float = MAX_PATH_FRACTION,
                 max_draws_per_task: int = 2000) -> list[Task]:
    """``n`` distinct tasks of room ``sc`` drawn with ``numpy.random.default_rng(seed)`` (see module doc)."""
    rng = np.random.default_rng(seed)
    grid = Grid.from_scenario(sc, robot.radius, clearance_weight=0.0)  # pure path lengths (m)
    min_clear = robot.radius + extra_clearance + 0.002  # a little over, so 3-decimal rounding keeps it
    max_path = max_path_fraction * robot.v_max * robot.max_steps * robot.dt
    tasks: list[Task] = []
    seen: set[tuple[float, ...]] = set()
    tries = 0
    while len(tasks) < n:
        tries += 1
        if tries > max_draws_per_task * n:
            raise ScenarioError(f"{sc.path or sc.name}: could not place {n} tasks in {tries - 1} draws; the room is "
                                f"too full or too small for tasks >= {min_distance} m apart; free some floor")
        s = rng.uniform([0.0, 0.0], [sc.width, sc.height])
        g = rng.uniform([0.0, 0.0], [sc.width, sc.height])
        yaw = math.pi - rng.uniform(0.0, 2 * math.pi)  # in (-pi, pi]
        if np.hypot(*(g - s)) < min_distance + 0.002:
            continue
        if sc.signed_distance(np.stack([s, g])).min() < min_clear:
            continue
        if not grid.reachable(s[None], g)[0]:
            continue
        path_len = float(grid.sample(grid.cost_to_go(g), s))
        if not path_len <= max_path:
            continue
        t = Task(*[round(float(v), 3) for v in (s[0], s[1], yaw, g[0], g[1])])
        if tuple(t.as_list()) in seen:
            continue
        seen.add(tuple(t.as_list()))
        tasks.append(t)
    return tasks
