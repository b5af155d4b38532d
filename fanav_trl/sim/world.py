"""One PyBullet world (DIRECT mode) holding a room's static obstacles, and disc-robot collision queries.

Design choices
--------------
* **One client per world**, ``pybullet.connect(pybullet.DIRECT)``; every call passes
  ``physicsClientId`` so several worlds can live in one process.  :meth:`World.close` (also run by
  ``__del__``) disconnects it.
* **All static obstacles are merged into one multibody**: perimeter walls, interior walls and box
  obstacles (``scenario.all_boxes()``) and the cylinders, extruded from z = 0 to
  ``scenario.obstacle_height``.  PyBullet's compound shapes (``createCollisionShapeArray``) hold at
  most 16 children (more are silently dropped), so the obstacles are packed in groups of 16 into
  compound shapes, and every compound becomes one fixed link of a single massless multibody.  A
  collision or clearance query is then one ``getClosestPoints`` call per robot pose.
* **Robots have no bodies.**  A robot is the collision *shape* of its disc (a cylinder of the
  profile's radius) queried at a pose through the shape form of ``getClosestPoints``
  (``collisionShapeB`` + ``collisionShapePositionB``).  Hence the robots of a batch can never see
  or hit each other, and no LiDAR ray can hit its own robot (or another one): the only body in
  the world is the obstacle body.  This replaces collision filter groups and is exact.
* **PyBullet works in centimetres** (``SCALE = 100`` units per metre); the public API is in
  metres.  Bullet's ray test stops its conservative advancement when it is within an absolute
  1 mm of a surface (``btGjkConvexCast``, hard-coded) and PyBullet's shapes carry a 1 mm collision
  margin.  In metre units this made 68 of 64,800 beams of 60 random scans of tests/data/box_room
  err by more than 2 mm (rays grazing a cylinder or a corner were reported as hits up to 4 m too
  short); in centimetre units both tolerances shrink to 0.01 mm and the largest range error on the
  same beams is 0.1 mm.  Ray-casting cost is unchanged.
* **Cylinders are capsules** whose straight part spans z in [0, obstacle_height]: in the LiDAR plane
  and over the robot disc's height they are exactly the cylinder, and Bullet's ray test converges
  on a capsule (a swept segment) far faster than on a cylinder, with the same accuracy (measured:
  docs/performance.md, "Measurements the code's design rests on").
* **Collision** = the disc touches an obstacle: ``getClosestPoints(..., distance=0.0)`` is
  non-empty (``getContactPoints`` reports nothing between static bodies, it only reads the
  contact cache of a simulation step, which a kinematic world never runs).  Measured exactness:
  1 mm either side of a box face, a box corner and a cylinder flips the answer (tests/test_world.py).

All lengths in metres, angles in radians.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from fanav_trl.sim.scenario import RobotProfile, Scenario

__all__ = ["World", "MAX_COMPOUND_CHILDREN", "SCALE", "wrap_angle"]

MAX_COMPOUND_CHILDREN = 16
"""PyBullet's limit on the children of one ``createCollisionShapeArray`` compound."""
SCALE = 100.0
"""PyBullet length units per metre (the world is built in centimetres, see the module docstring)."""


class World:
    """The static obstacles of ``scenario`` in a private PyBullet DIRECT client, plus disc queries.

    Args:
        scenario: the room (:class:`~fanav_trl.sim.scenario.Scenario`).
        robot: the robot profile; its ``radius`` (m) sizes the collision disc.
        num_robots: how many robots share this world (informational; queries take any number of
            poses, robots never interact).

    Attributes:
        client: the PyBullet physics client id.
        obstacle_body: unique id of the single obstacle multibody.
        robot_shape: collision shape id of the robot disc (cylinder, axis z).
        robot_z: z (m) of the disc centre used in queries (half its height).
        scale: PyBullet units per metre (:data:`SCALE`); only :class:`~fanav_trl.sim.lidar.Lidar`
            needs it.
    """

    def __init__(self, scenario: Scenario, robot: RobotProfile, num_robots: int = 1):
        if not isinstance(scenario, Scenario):
            raise TypeError(f"World needs a Scenario, got {type(scenario).__name__}; use load_scenario(...)")
        if not isinstance(robot, RobotProfile):
            raise TypeError(f"World needs a RobotProfile, got {type(robot).__name__}; use load_robot(...)")
        if int(num_robots) < 1:
            raise ValueError(f"num_robots must be >= 1, got {num_robots}")
        self.scenario = scenario
        self.robot = robot
        self.num_robots = int(num_robots)
        self.client = -1
        self.scale = SCALE
        self.client = pb.connect(pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet.connect(DIRECT) failed; too many clients open? close() old worlds")
        self.height = float(scenario.obstacle_height)
        if self.height <= 0:
            raise ValueError(f"{scenario.path}: obstacle_height must be > 0 m, got {self.height}")
        self.obstacle_body = self._build_obstacles()
        # robot disc: a cylinder standing on the floor, lower than the obstacles so only its radius matters
        disc_h = min(0.4, self.height)
        self.robot_z = disc_h / 2
        self.robot_shape = pb.createCollisionShape(
            pb.GEOM_CYLINDER, radius=float(robot.radius) * SCALE, height=disc_h * SCALE,
            physicsClientId=self.client,
        )

    # -- construction ------------------------------------------------------------------------
    def _build_obstacles(self) -> int:
        cid, h, k = self.client, self.height * SCALE, SCALE
        children = []  # (shape type, half extents, radius, length, position, orientation), PyBullet units
        for b in self.scenario.all_boxes():
            quat = pb.getQuaternionFromEuler([0.0, 0.0, b.yaw])
            half = [k * b.sx / 2, k * b.sy / 2, h / 2]
            children.append((pb.GEOM_BOX, half, 0.0, 0.0, [k * b.x, k * b.y, h / 2], quat))
        for c in self.scenario.cylinders:
            pos = [k * c.x, k * c.y, h / 2]  # capsule: straight part z in [0, h], caps beyond it
            children.append((pb.GEOM_CAPSULE, [0.0] * 3, k * c.r, h, pos, [0.0, 0.0, 0.0, 1.0]))
        self.num_obstacle_shapes = len(children)
        links = []
        for i in range(0, len(children), MAX_COMPOUND_CHILDREN):
            grp = children[i:i + MAX_COMPOUND_CHILDREN]
            sid = pb.createCollisionShapeArray(
                shapeTypes=[g[0] for g in grp],
                halfExtents=[g[1] for g in grp],
                radii=[g[2] for g in grp],
                lengths=[g[3] for g in grp],
                collisionFramePositions=[g[4] for g in grp],
                collisionFrameOrientations=[g[5] for g in grp],
                physicsClientId=cid,
            )
            if sid < 0:
                raise RuntimeError(f"{self.scenario.path}: PyBullet refused obstacle group {i // 16}")
            links.append(sid)
        n = len(links)
        body = pb.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=-1,
            linkMasses=[0.0] * n,
            linkCollisionShapeIndices=links,
            linkVisualShapeIndices=[-1] * n,
            linkPositions=[[0.0, 0.0, 0.0]] * n,
            linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n,
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkParentIndices=[0] * n,
            linkJointTypes=[pb.JOINT_FIXED] * n,
            linkJointAxis=[[0.0, 0.0, 1.0]] * n,
            physicsClientId=cid,
        )
        if body < 0:
            raise RuntimeError(f"{self.scenario.path}: PyBullet could not create the obstacle body")
        return body

    # -- queries -----------------------------------------------------------------------------
    def _closest(self, x: float, y: float, max_distance: float):
        """Raw ``getClosestPoints`` of the disc at (x, y) m within ``max_distance`` m (cm inside)."""
        res = pb.getClosestPoints(
            bodyA=self.obstacle_body,
            bodyB=-1,
            distance=max_distance * SCALE,
            collisionShapeB=self.robot_shape,
            collisionShapePositionB=[x * SCALE, y * SCALE, self.robot_z * SCALE],
            physicsClientId=self.client,
        )
        if res is None:
            raise RuntimeError("pybullet.getClosestPoints returned None; is the PyBullet client connected?")
        return res

    def collides(self, poses: np.ndarray) -> np.ndarray:
        """Whether the robot disc at each pose touches an obstacle: ``poses (N, 2|3)`` -> bool ``(N,)``."""
        xy = _as_xy(poses)
        out = np.zeros(len(xy), dtype=bool)
        for i, (x, y) in enumerate(xy.tolist()):
            out[i] = len(self._closest(x, y, 0.0)) > 0
        return out

    def collides_one(self, x: float, y: float) -> bool:
        """Scalar form of :meth:`collides` (no array overhead), for the env's inner loop."""
        return len(self._closest(x, y, 0.0)) > 0

    def clearance_one(self, x: float, y: float, max_distance: float) -> float:
        """Distance (m) from the disc at (x, y) to the nearest obstacle, capped at ``max_distance``.

        Negative (penetration depth) when the disc overlaps an obstacle.
        """
        res = self._closest(x, y, max_distance)
        if not res:
            return float(max_distance)
        return float(min(r[8] for r in res)) / SCALE

    def clearance(self, poses: np.ndarray, max_distance: float = 1.0) -> np.ndarray:
        """Disc-to-obstacle distance (m) at each pose, ``(N,)`` float64, capped at ``max_distance`` m.

        This is the gap between the robot's disc and the nearest obstacle surface (the centre's
        distance minus the radius), negative where the disc overlaps an obstacle.
        """
        xy = _as_xy(poses)
        cap = float(max_distance)
        return np.array([self.clearance_one(x, y, cap) for x, y in xy.tolist()], dtype=np.float64)

    # -- lifetime ----------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self.client >= 0 and pb.isConnected(physicsClientId=self.client)

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if getattr(self, "client", -1) >= 0:
            try:
                if pb.isConnected(physicsClientId=self.client):
                    pb.disconnect(physicsClientId=self.client)
            except Exception:  # interpreter shutdown: pybullet may already be gone
                pass
            self.client = -1

    def __del__(self):
        self.close()

    def __repr__(self) -> str:
        return (f"World({self.scenario.name!r}, robot={self.robot.name!r}, "
                f"obstacles={self.num_obstacle_shapes}, client={self.client})")


def _as_xy(poses) -> np.ndarray:
    a = np.asarray(poses, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise ValueError(f"poses must have shape (N, 2) or (N, 3) (x, y[, theta]) in metres, got {a.shape}")
    if not np.isfinite(a[:, :2]).all():
        raise ValueError("poses contain NaN/inf; pass finite positions in metres")
    return a[:, :2]


def wrap_angle(a):
    """Wrap angles (rad) to (-pi, pi]."""
    return math.pi - np.mod(math.pi - np.asarray(a, dtype=np.float64), 2 * math.pi)
