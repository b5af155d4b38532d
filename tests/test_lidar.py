"""LiDAR (rayTestBatch) against an analytic 2-D ray caster of the same room geometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fanav_trl.sim.lidar import MAX_RAYS_PER_CALL, Lidar
from fanav_trl.sim.world import World


def analytic_scan(scenario, pose, lidar):
    """Exact range (m) of every beam and what it hits ('box k' / 'cyl k'), by slab and quadratic tests."""
    x, y, th = pose
    mx, my, _ = lidar.mount
    ox = x + math.cos(th) * mx - math.sin(th) * my
    oy = y + math.sin(th) * mx + math.cos(th) * my
    ang = th + lidar.angles()
    dx, dy = np.cos(ang), np.sin(ang)
    best = np.full(ang.shape, lidar.range)
    what = np.full(ang.shape, "miss", dtype=object)
    for k, b in enumerate(scenario.all_boxes()):
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        lx, ly = c * (ox - b.x) + s * (oy - b.y), -s * (ox - b.x) + c * (oy - b.y)
        ldx, ldy = c * dx + s * dy, -s * dx + c * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            t1x, t2x = (-b.sx / 2 - lx) / ldx, (b.sx / 2 - lx) / ldx
            t1y, t2y = (-b.sy / 2 - ly) / ldy, (b.sy / 2 - ly) / ldy
        tmin = np.maximum(np.minimum(t1x, t2x), np.minimum(t1y, t2y))
        tmax = np.minimum(np.maximum(t1x, t2x), np.maximum(t1y, t2y))
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < best)
        best = np.where(hit, tmin, best)
        what[hit] = f"box {k}"
    for k, cy in enumerate(scenario.cylinders):
        fx, fy = ox - cy.x, oy - cy.y
        bq = fx * dx + fy * dy
        disc = bq * bq - (fx * fx + fy * fy - cy.r ** 2)
        t = -bq - np.sqrt(np.maximum(disc, 0.0))
        hit = (disc >= 0) & (t > 0) & (t < best)
        best = np.where(hit, t, best)
        what[hit] = f"cyl {k}"
    return best, what


@pytest.fixture()
def world(box_room, turtlebot):
    w = World(box_room, turtlebot)
    yield w
    w.close()


POSES = [(2.0, 3.0, 0.0), (2.6, 4.2, 2.0), (1.0, 0.6, 0.3), (4.0, 5.0, -1.5)]


def test_ranges_equal_analytic_box_face_and_cylinder(box_room, turtlebot, world):
    lidar = Lidar(world, turtlebot.lidar)
    scans = lidar.cast(np.array(POSES))
    assert scans.shape == (len(POSES), 1080) and scans.dtype == np.float32
    n_face = n_cyl = 0
    n_boxes = len(box_room.all_boxes())
    for pose, scan in zip(POSES, scans):
        exact, what = analytic_scan(box_room, pose, turtlebot.lidar)
        err = np.abs(scan - exact)
        assert err.max() < 2e-3, (pose, err.max(), int(err.argmax()))
        n_face += int(np.sum(what == "box 4"))  # the 1 x 2 m box (after the 4 perimeter walls)
        n_cyl += int(np.sum(what == "cyl 0"))
    assert n_boxes == 6
    # the comparison covered plenty of beams on the box's faces and on the cylinder
    assert n_face > 100 and n_cyl > 30, (n_face, n_cyl)


def test_box_face_head_on(world, turtlebot):
    """Robot on the box's axis, 1.5 m from the west face x = 3.5 m: beam k hits at 1.5 / cos(angle)."""
    lidar = Lidar(world, turtlebot.lidar)
    scan = lidar.cast(np.array([[2.0, 3.0, 0.0]]))[0]
    ang = turtlebot.lidar.angles()
    front = np.abs(np.tan(ang) * 1.5) < 1.0  # beams meeting the face within y in [2, 4]
    np.testing.assert_allclose(scan[front], 1.5 / np.cos(ang[front]), atol=2e-3)
    # the two central beams (+-0.125 deg) read 1.5 m within 0.1 mm
    assert abs(scan[539] - 1.5) < 1e-4 and abs(scan[540] - 1.5) < 1e-4


def test_own_body_and_neighbours_never_hit(world, turtlebot):
    r = turtlebot.radius
    lidar = Lidar(world, turtlebot.lidar)
    # 1 cm from the box face: the shortest beam is the face at 0.21 m, nothing nearer (no own body)
    scan = lidar.cast(np.array([[3.29, 3.0, 0.0]]))[0]
    assert abs(scan.min() - 0.21) < 1e-3 and scan.min() > r
    # five robots 0.45 m apart on one line (discs 5 cm apart): each scan is the scan cast alone
    poses = np.array([[1.0 + 0.45 * k, 2.0, 0.3 * k] for k in range(5)])
    together = lidar.cast(poses)
    for k in range(5):
        alone = lidar.cast(poses[k:k + 1])[0]
        np.testing.assert_array_equal(together[k], alone)
    assert together.min() > r


def test_mount_offset(box_room, turtlebot, world):
    prof = dataclasses.replace(turtlebot.lidar, mount=(0.1, 0.05, 0.3))
    lidar = Lidar(world, prof)
    for pose in POSES:
        exact, _ = analytic_scan(box_room, pose, prof)
        assert np.abs(lidar.cast(np.array([pose]))[0] - exact).max() < 2e-3


def test_batches_above_16383_rays_are_split(world, turtlebot):
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(0.5, 3.0, 16), rng.uniform(0.5, 4.0, 16), rng.uniform(-3, 3, 16)])
    lidar = Lidar(world, turtlebot.lidar)
    scans = lidar.cast(poses)  # 16 * 1080 = 17280 rays > 16383
    assert lidar.calls_last_cast == 2 == math.ceil(17280 / MAX_RAYS_PER_CALL)
    singles = np.stack([lidar.cast(poses[i:i + 1])[0] for i in range(16)])
    assert lidar.calls_last_cast == 1
    np.testing.assert_array_equal(scans, singles)
    small = Lidar(world, turtlebot.lidar, max_rays_per_call=1000)
    np.testing.assert_array_equal(small.cast(poses), singles)
    assert small.calls_last_cast == 18
    with pytest.raises(ValueError, match="max_rays_per_call"):
        Lidar(world, turtlebot.lidar, max_rays_per_call=16384)


def test_misses_read_max_range(turtlebot):
    """A scanner outside the room, looking away from it: every beam misses and reads 30 m."""
    from fanav_trl.sim.scenario import Scenario

    empty = Scenario(name="tiny", width=1.0, height=1.0, boxes=(), cylinders=())
    w = World(empty, turtlebot)
    try:
        scan = Lidar(w, turtlebot.lidar).cast(np.array([[50.0, 0.5, 0.0]]))[0]
        np.testing.assert_array_equal(scan, np.float32(30.0))
    finally:
        w.close()


def test_closed_world_and_bad_poses_raise(box_room, turtlebot):
    w = World(box_room, turtlebot)
    lidar = Lidar(w, turtlebot.lidar)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        lidar.cast(np.zeros((2, 2)))
    w.close()
    with pytest.raises(RuntimeError, match="closed"):
        lidar.cast(np.array([[1.0, 1.0, 0.0]]))


def test_random_scans_within_half_a_millimetre(box_room, turtlebot, world):
    """20 random collision-free poses (21,600 beams, grazing ones included): all within 0.5 mm."""
    rng = np.random.default_rng(7)
    poses = []
    while len(poses) < 20:
        q = rng.uniform(0.0, 6.0, 2)
        if box_room.signed_distance(q[None])[0] > turtlebot.radius:
            poses.append((q[0], q[1], rng.uniform(-math.pi, math.pi)))
    scans = Lidar(world, turtlebot.lidar).cast(np.array(poses))
    worst = max(np.abs(s - analytic_scan(box_room, p, turtlebot.lidar)[0]).max()
                for p, s in zip(poses, scans))
    assert worst < 5e-4, worst
