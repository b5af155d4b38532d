"""Room geometry statistics on rooms of known geometry, and the committed rooms' design criteria."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fanav_trl.sim.roomstats import RoomGeometry, obstacle_share, partitions_crossed, room_stats, task_stats
from fanav_trl.sim.scenario import Box, Cylinder, Scenario, ScenarioError, Task, load_scenario


def _room(w, h, boxes=(), cylinders=(), walls=()):
    return Scenario(name="toy", width=w, height=h, boxes=tuple(boxes), cylinders=tuple(cylinders), walls=tuple(walls))


def test_corridor_of_known_width_gives_that_narrowest_passage():
    # 6 x 3 m room, two blocks against the perimeter leave a 1.0 m corridor between y = 1 and y = 2
    sc = _room(6.0, 3.0, boxes=[Box(3.0, 0.5, 4.0, 1.0), Box(3.0, 2.5, 4.0, 1.0)])
    st = task_stats(RoomGeometry(sc), Task(0.5, 1.5, 0.0, 5.5, 1.5))
    assert st.narrowest == pytest.approx(1.0, abs=0.01)
    assert st.ratio == pytest.approx(1.0, abs=0.005)
    assert st.partitions == 0


def test_doorway_in_a_wall_gives_its_clear_width_and_a_detour():
    # a wall across a 6 x 4 m room at x = 3 with a doorway between y = 1.65 and 2.35 (0.1 m thick walls)
    sc = _room(6.0, 4.0, walls=[(3.0, 0.0, 3.0, 1.6), (3.0, 2.4, 3.0, 4.0)])
    geo = RoomGeometry(sc)
    through = task_stats(geo, Task(1.0, 2.0, 0.0, 5.0, 2.0))
    assert through.narrowest == pytest.approx(0.70, abs=0.01)
    assert through.partitions == 0  # the straight line passes through the doorway
    around = task_stats(geo, Task(1.0, 0.8, 0.0, 5.0, 0.8))
    assert around.partitions == 1
    assert around.narrowest == pytest.approx(0.70, abs=0.01)
    # the detour climbs to the doorway (y >= 1.85 at x = 3 for a 0.2 m robot clearing the jamb) and back
    assert 2 * math.hypot(2.0, 1.05) <= around.geodesic <= 1.03 * (2 * math.hypot(2.0, 1.05) + 0.2)


def test_free_room_has_ratio_one_and_a_long_hall_is_a_passage():
    sc = _room(10.0, 10.0)
    geo = RoomGeometry(sc)
    axis = task_stats(geo, Task(1.0, 5.0, 0.0, 9.0, 5.0))
    diagonal = task_stats(geo, Task(1.0, 1.0, 0.0, 9.0, 9.0))
    oblique = task_stats(geo, Task(1.0, 1.0, 0.0, 9.0, 4.0))
    assert axis.ratio == pytest.approx(1.0, abs=0.005)  # ends at cell corners: <= 2 x 1 cm of 8 m
    assert diagonal.ratio == pytest.approx(1.0, abs=0.005)
    assert 1.0 - 1e-3 <= oblique.ratio <= 1.027  # 16-connectivity's worst case is 2.7% over a straight line
    assert math.isinf(axis.narrowest)  # a square room is no passage: its side walls are as near as the far one
    hall = task_stats(RoomGeometry(_room(10.0, 3.0)), Task(1.0, 1.5, 0.0, 9.0, 1.5))
    assert hall.narrowest == pytest.approx(3.0, abs=0.02)  # a 3 m wide hall, wall to wall
    assert axis.median_clearance == pytest.approx(3.0, abs=0.05)  # min(x, 10 - x) over x in [1, 9]
    assert axis.partitions == 0


def test_obstacle_share_counts_boxes_and_walls_on_the_floor():
    sc = _room(10.0, 10.0, boxes=[Box(3.0, 5.0, 2.0, 5.0)])  # 10 m^2 of 100
    summary, _ = room_stats(sc, [Task(6.0, 1.0, 0.0, 6.0, 9.0)])
    assert summary.obstacle_share == pytest.approx(0.10, abs=1e-9)
    assert obstacle_share(sc) == summary.obstacle_share
    with_cylinder = _room(10.0, 10.0, cylinders=[Cylinder(5.0, 5.0, 1.0)])
    summary, _ = room_stats(with_cylinder, [Task(1.0, 1.0, 0.0, 9.0, 1.0)])
    assert summary.obstacle_share == pytest.approx(math.pi / 100, abs=0.002)


def test_unreachable_goal_has_infinite_geodesic():
    sc = _room(6.0, 4.0, walls=[(3.0, 0.0, 3.0, 4.0)])
    st = task_stats(RoomGeometry(sc), Task(1.0, 2.0, 0.0, 5.0, 2.0))
    assert math.isinf(st.geodesic) and st.partitions == 1


def test_partitions_crossed_counts_walls_on_the_straight_segment():
    sc = _room(8.0, 8.0, walls=[(0.0, 2.7, 6.4, 2.7), (1.6, 5.3, 8.0, 5.3)])
    assert partitions_crossed(sc, Task(3.0, 1.0, 0.0, 3.0, 7.0)) == 2
    assert partitions_crossed(sc, Task(3.0, 1.0, 0.0, 3.0, 4.0)) == 1
    assert partitions_crossed(sc, Task(7.0, 1.0, 0.0, 7.0, 4.0)) == 0  # through the east opening
    assert partitions_crossed(sc, Task(1.0, 2.7, 0.0, 5.0, 2.7)) == 0  # along a wall, not across


def test_narrow_gaps_names_the_pair():
    sc = _room(6.0, 6.0, boxes=[Box(2.0, 3.0, 1.0, 1.0)], cylinders=[Cylinder(3.3, 3.0, 0.2)])
    gaps = RoomGeometry(sc).narrow_gaps(1.0)
    assert gaps[0][:2] == ("boxes[0]", "cylinders[0]")
    assert gaps[0][2] == pytest.approx(0.6, abs=0.03)


def test_bad_radius_is_refused():
    with pytest.raises(ScenarioError, match="robot_radius"):
        RoomGeometry(_room(4.0, 4.0), robot_radius=0.0)


def _all_tasks(sc):
    return [t for trial in sc.trials for t in trial] + list(sc.validation)


def test_committed_rooms_meet_their_design_criteria():
    rooms = {name: load_scenario(name) for name in ("SEnv1", "SEnv2", "SEnv3")}
    geos = {name: RoomGeometry(sc) for name, sc in rooms.items()}
    ev = {name: room_stats(sc, geometry=geos[name])[0] for name, sc in rooms.items()}
    every = {name: room_stats(sc, _all_tasks(sc), geometry=geos[name])[0] for name, sc in rooms.items()}
    s2, s3 = ev["SEnv2"], ev["SEnv3"]
    # SEnv2: detours, no maze
    assert s2.ratio_mean <= 1.3 and s2.share_ratio_above_1_5 <= 0.15
    assert every["SEnv2"].max_partitions <= 1
    assert every["SEnv2"].narrowest_min >= 0.9
    # SEnv3: the densest of the three, no doorway under 0.75 m
    assert s3.obstacle_share > max(ev["SEnv1"].obstacle_share, s2.obstacle_share)
    assert s3.clearance_median < min(ev["SEnv1"].clearance_median, s2.clearance_median)
    assert s3.ratio_mean <= 1.25
    assert every["SEnv3"].narrowest_min >= 0.75
    # every task of every room is reachable
    assert all(np.isfinite(s.ratio_mean) for s in every.values())
