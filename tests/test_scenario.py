"""Room files: the loader's one-line errors and the shipped rooms' task-set constraints."""

import math
from pathlib import Path

import numpy as np
import pytest

from fanav_trl.sim.grid import Grid, check_reachable
from fanav_trl.sim.scenario import ScenarioError, load_robot, load_scenario

ROOMS = ("SEnv1", "SEnv2", "SEnv3")
MIN_DIST = {"SEnv1": 3.0, "SEnv2": 2.5, "SEnv3": 3.0}
SIZES = {"SEnv1": (10.0, 10.0), "SEnv2": (8.0, 8.0), "SEnv3": (10.0, 10.0)}

BASE = """name: tiny
size: [6.0, 4.0]
walls:
  - [3.0, 0.0, 3.0, {wall_top}]
boxes:
  - [{bx}, 1.0, 0.6, 0.6, 0.0]
tasks:
  seed: 0
  trials:
    -
      - [1.0, 3.0, 0.0, 2.0, 1.0]
      - [1.0, 1.0, 0.5, 5.0, 2.0]
"""


def _write(tmp_path: Path, **kw) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(BASE.format(**{"wall_top": 3.0, "bx": 4.5, **kw}))
    return p


def _one_line(e) -> str:
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


def test_valid_tiny_room_loads_and_is_reachable(tmp_path):
    sc = load_scenario(_write(tmp_path))
    assert len(sc.trials) == 1 and len(sc.trials[0]) == 2
    check_reachable(sc, 0.2)


def test_obstacle_over_a_start_is_a_one_line_error_naming_file_and_field(tmp_path):
    path = _write(tmp_path, bx=1.0)  # the box sits on start [1.0, 1.0] of task 1
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    msg = _one_line(e)
    assert str(path) in msg and "tasks.trials[0][1]" in msg and "start" in msg


def test_unreachable_task_is_a_one_line_error(tmp_path):
    sc = load_scenario(_write(tmp_path, wall_top=4.0))  # the wall now closes the room in two halves
    with pytest.raises(ScenarioError) as e:
        check_reachable(sc, 0.2)
    msg = _one_line(e)
    assert str(sc.path) in msg and "tasks.trials[0][1]" in msg and "not reachable" in msg


def test_unknown_names_are_one_line_errors():
    with pytest.raises(ScenarioError) as e:
        load_scenario("SEnv9")
    assert "unknown scenario 'SEnv9'" in _one_line(e) and "SEnv1" in str(e.value)
    with pytest.raises(ScenarioError) as e:
        load_robot("roomba")
    assert "unknown robot 'roomba'" in _one_line(e) and "turtlebot" in str(e.value)
    with pytest.raises(ScenarioError) as e:
        load_scenario("does/not/exist.yaml")
    assert "does not exist" in _one_line(e)


def test_malformed_fields_are_one_line_errors(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: bad\nsize: [6.0]\n")
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert "size" in _one_line(e)
    p.write_text("name: bad\nsize: [6.0, 4.0]\ncylinders:\n  - [1.0, 1.0, -0.2]\n")
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert "cylinders[0]" in _one_line(e)


@pytest.mark.parametrize("room", ROOMS)
def test_shipped_room_task_sets(room):
    rp = load_robot()
    sc = load_scenario(room, clearance=rp.radius + 0.1)  # every start and goal >= 0.3 m from obstacles
    assert (sc.width, sc.height) == SIZES[room]
    assert len(sc.trials) == 3 and all(len(t) == 50 for t in sc.trials) and len(sc.validation) == 100
    assert sc.task_seed is not None
    every = [t for trial in sc.trials for t in trial] + list(sc.validation)
    arr = np.array([t.as_list() for t in every])
    assert (np.hypot(arr[:, 3] - arr[:, 0], arr[:, 4] - arr[:, 1]) >= MIN_DIST[room]).all()
    assert ((arr[:, 2] > -math.pi) & (arr[:, 2] <= math.pi)).all()
    assert np.std(arr[:, 2]) > 1.5  # headings spread over the circle (uniform: std = pi / sqrt 3 = 1.81)
    starts_goals = np.concatenate([arr[:, :2], arr[:, 3:]])
    assert sc.signed_distance(starts_goals).min() >= rp.radius + 0.1
    # validation disjoint from the trials, and no task repeated within the trials
    trial_set = {tuple(t.as_list()) for trial in sc.trials for t in trial}
    assert len(trial_set) == 150
    assert not trial_set & {tuple(t.as_list()) for t in sc.validation}
    # reachable by the planner, and within the step budget (path <= 75% of v_max * 200 steps * dt)
    g = check_reachable(sc, rp.radius)
    assert g.reachable(arr[:, :2], arr[:, 3:]).all()
    plain = Grid.from_scenario(sc, rp.radius, clearance_weight=0.0)
    lengths = [float(plain.sample(plain.cost_to_go(t[3:]), t[:2])) for t in arr[:20]]
    assert max(lengths) <= 0.75 * rp.v_max * rp.max_steps * rp.dt + 1e-9


def test_rooms_match_their_descriptions():
    g1, g2, g3 = (Grid.from_scenario(load_scenario(r), 0.2) for r in ROOMS)
    sc2, sc3 = load_scenario("SEnv2"), load_scenario("SEnv3")
    # SEnv2: few obstacles but long detours: the mean path/straight ratio of its tasks is the largest
    def detour(sc, g):
        ts = sc.trials[0]
        return np.mean([float(g.sample(g.cost_to_go([t.gx, t.gy]), [t.sx, t.sy])) / t.distance for t in ts])
    sc1 = load_scenario("SEnv1")
    assert len(sc2.boxes) + len(sc2.cylinders) < len(sc1.boxes) + len(sc1.cylinders)
    assert detour(sc2, g2) > detour(sc1, g1)
    # SEnv3: the densest (least free space) and it has a passage of ~0.6 m (its 0.65 m doorway,
    # 0.6 m between the west desks and the wall) that the robot can still use
    assert g3.free.mean() < min(g1.free.mean(), g2.free.mean())
    assert sc3.signed_distance(np.array([[0.3, 1.3]]))[0] == pytest.approx(0.3)  # 0.6 m gap, centred
    assert g3.free_at(np.array([[0.3, 1.3], [5.0, 3.375]])).all()


def test_room_figure_with_all_outcome_markers(tmp_path):
    from fanav_trl.plots import save_room_figure

    sc = load_scenario("SEnv2")
    paths = [np.array([[1.0, 1.0], [2.0, 1.5]]), np.array([[5.0, 4.0], [6.0, 4.0]]), np.array([[1.0, 6.5]])]
    out = save_room_figure(tmp_path / "sub" / "room.png", sc, paths, ["success", "crash", "timeout"],
                           goals=np.array([[2.0, 1.5], [7.0, 4.0], [3.0, 6.5]]), goal_radius=0.2)
    assert out.is_file() and out.stat().st_size > 10_000
    with pytest.raises(ValueError, match="unknown outcome"):
        save_room_figure(tmp_path / "x.png", sc, paths[:1], ["exploded"])
    with pytest.raises(ValueError, match="one outcome per path"):
        save_room_figure(tmp_path / "x.png", sc, paths, ["success"])


def test_navenv_refuses_unreachable_fixed_tasks(tmp_path):
    from fanav_trl.sim.env import NavEnv

    sc = load_scenario(_write(tmp_path, wall_top=4.0))  # start and goal of task 1 in separate halves
    with pytest.raises(ScenarioError) as e:
        NavEnv(sc, num_envs=2, tasks="trial:0")
    msg = _one_line(e)
    assert "task 1 goal" in msg and "not reachable" in msg
