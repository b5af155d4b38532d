"""Seeded procedural rooms: office clutter of a chosen density, narrowest gap and mix of shapes.

``generate_room(RoomSpec(density=0.15), seed=3)`` builds a :class:`~fanav_trl.sim.scenario.Scenario`
(through :func:`~fanav_trl.sim.scenario.scenario_from_dict`, the one validator of room files) and
its tasks (through :func:`~fanav_trl.sim.tasks.sample_tasks`, the rule of the fixed rooms).  The
same ``(spec, seed)`` gives the same room on every machine: everything is drawn from
``numpy.random.default_rng`` (PCG64, platform-independent) and coordinates are rounded to
millimetres before any test on them.

Obstacles are placed by random sequential addition until their area reaches ``density`` of the
floor: a candidate (a box of random size and yaw, a cylinder, or a partition wall growing from a
perimeter wall) is kept when it stays at least ``gap`` metres from every other obstacle and, on
each side, either touches a wall or keeps ``gap`` from it (an axis-aligned box or a cylinder that
lands closer to a wall than ``gap`` is first pushed against it, as furniture stands in offices;
partitions keep ``gap`` from every other obstacle and the other walls).  Every gap is then at
least ``gap`` wide, so free space is one connected region for any robot narrower than ``gap``, and
the narrowest passage of the room is ``gap`` or more.  A density the room cannot hold at that gap
is refused with the density it reached.

``density`` is the share of the floor covered by obstacles, as ``recipes/room_stats.py`` measures
it (SEnv1 11.8%, SEnv2 13.4%, SEnv3 18.9%).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from fanav_trl.sim.scenario import (
    Box,
    Cylinder,
    RobotProfile,
    Scenario,
    ScenarioError,
    load_robot,
    scenario_from_dict,
)
from fanav_trl.sim.tasks import sample_tasks

__all__ = ["RoomSpec", "generate_room", "generate_suite"]

_BOX_SIDES = ((0.5, 2.0), (0.4, 1.2))  # m, full sizes: long side, short side
_CYL_RADIUS = (0.15, 0.35)  # m
_PARTITION_FRACTION = (0.25, 0.5)  # of the room side it grows across
_MAX_DRAWS = 30_000
_TOL = 0.01  # the density reached may fall short of the target by this much


@dataclass(frozen=True)
class RoomSpec:
    """What a procedural room is made of.  Sizes in metres; ``mix`` weights boxes, cylinders, partitions."""

    width: float = 10.0
    height: float = 10.0
    density: float = 0.15  # obstacle share of the floor, in [0, 0.6]
    gap: float = 0.8  # m, narrowest gap between obstacles (and to the walls); > the robot's diameter
    mix: tuple[float, float, float] = (0.6, 0.3, 0.1)
    n_tasks: int = 30
    min_distance: float = 3.0  # m, start-goal straight distance
    wall_thickness: float = 0.1

    def check(self, robot: RobotProfile) -> None:
        sizes = (self.width, self.height, self.wall_thickness)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in sizes):
            raise ScenarioError(f"room size and wall thickness must be finite and > 0 m, got "
                                f"{self.width!r} x {self.height!r}, {self.wall_thickness!r}")
        if not (isinstance(self.density, (int, float)) and 0.0 <= self.density <= 0.6):
            raise ScenarioError(f"density must lie in [0, 0.6] (obstacle share of the floor), got {self.density!r}")
        if not (isinstance(self.gap, (int, float)) and math.isfinite(self.gap) and self.gap > 2 * robot.radius):
            raise ScenarioError(f"gap {self.gap!r} m is narrower than the robot ({2 * robot.radius} m across); "
                                f"pass a gap > {2 * robot.radius} m")
        if len(self.mix) != 3 or any(not (math.isfinite(w) and w >= 0) for w in self.mix) or sum(self.mix) <= 0:
            raise ScenarioError(f"mix must be 3 weights >= 0 (boxes, cylinders, partitions) with a positive sum, "
                                f"got {self.mix!r}")
        if not (isinstance(self.n_tasks, int) and self.n_tasks >= 0):
            raise ScenarioError(f"n_tasks must be an int >= 0, got {self.n_tasks!r}")
        if not (math.isfinite(self.min_distance) and self.min_distance >= 0):
            raise ScenarioError(f"min_distance must be >= 0 m, got {self.min_distance!r}")


def _area(kind: str, shape, length: float, spec: RoomSpec) -> float:
    if kind == "cylinder":
        return math.pi * shape.r ** 2
    if kind == "partition":  # only the part on the floor
        return length * spec.wall_thickness
    return shape.sx * shape.sy


def _propose(rng: np.random.Generator, kind: str, spec: RoomSpec):
    """A random candidate ``(kind, file params, shape as a Box or Cylinder, partition length)``."""
    w, h, t = spec.width, spec.height, spec.wall_thickness
    if kind == "box":
        long_, short = rng.uniform(*_BOX_SIDES[0]), rng.uniform(*_BOX_SIDES[1])
        yaw = 0.0 if rng.random() < 0.5 else rng.uniform(-math.pi / 2, math.pi / 2)
        sx, sy = (long_, short) if rng.random() < 0.5 else (short, long_)
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        if yaw == 0.0:  # furniture closer to a wall than the gap is pushed against it (it joins the wall)
            x = sx / 2 if x - sx / 2 < spec.gap else (w - sx / 2 if w - x - sx / 2 < spec.gap else x)
            y = sy / 2 if y - sy / 2 < spec.gap else (h - sy / 2 if h - y - sy / 2 < spec.gap else y)
        p = tuple(round(float(v), 3) for v in (x, y, sx, sy, yaw))
        return "box", p, Box(*p), 0.0
    if kind == "cylinder":
        x, y, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(*_CYL_RADIUS)
        x = r if x - r < spec.gap else (w - r if w - x - r < spec.gap else x)
        y = r if y - r < spec.gap else (h - r if h - y - r < spec.gap else y)
        p = tuple(round(float(v), 3) for v in (x, y, r))
        return "cylinder", p, Cylinder(*p), 0.0
    side = int(rng.integers(4))  # 0 south, 1 north, 2 west, 3 east: the wall it grows from
    span = h if side < 2 else w  # the distance it grows across
    along = w if side < 2 else h
    length = round(float(rng.uniform(*_PARTITION_FRACTION) * span), 3)
    pos = round(float(rng.uniform(spec.gap + t, along - spec.gap - t)), 3) if along > 2 * (spec.gap + t) else None
    if pos is None:
        return None
    if side == 0:
        seg = (pos, 0.0, pos, length)
    elif side == 1:
        seg = (pos, h, pos, h - length)
    elif side == 2:
        seg = (0.0, pos, length, pos)
    else:
        seg = (w, pos, w - length, pos)
    x0, y0, x1, y1 = seg
    box = Box((x0 + x1) / 2, (y0 + y1) / 2, (length + t) if side >= 2 else t, t if side >= 2 else (length + t))
    return "partition", seg, box, length


def generate_room(spec: RoomSpec | None = None, seed: int = 0, *, robot: str | RobotProfile = "turtlebot",
                  name: str | None = None) -> Scenario:
    """A seeded procedural room with ``spec.n_tasks`` tasks in its one evaluation trial (see the module doc)."""
    spec = spec or RoomSpec()
    rp = robot if isinstance(robot, RobotProfile) else load_robot(robot)
    spec.check(rp)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ScenarioError(f"seed must be an int >= 0, got {seed!r}")
    rng = np.random.default_rng([int(seed), 0x70726F63])  # "proc": a stream apart from task seeds
    w, h, t, gap = spec.width, spec.height, spec.wall_thickness, spec.gap
    floor = w * h
    kinds = np.array(["box", "cylinder", "partition"])
    weights = np.asarray(spec.mix, float) / sum(spec.mix)
    placed: list[tuple[str, tuple, Box | Cylinder]] = []  # (kind, file params, shape)
    outline = np.zeros((0, 2))
    # distance from 5 cm cell centres to the placed obstacles: a quick test before the exact one
    res = 0.05
    nx, ny = max(1, int(math.ceil(w / res))), max(1, int(math.ceil(h / res)))
    cells = np.stack(np.meshgrid((np.arange(nx) + 0.5) * res, (np.arange(ny) + 0.5) * res, indexing="ij"), -1)
    cells = cells.reshape(-1, 2)
    clear = np.full(nx * ny, np.inf)
    covered = 0.0
    draws = 0
    while covered < spec.density - 1e-12 and draws < _MAX_DRAWS:
        draws += 1
        cand = _propose(rng, str(rng.choice(kinds, p=weights)), spec)
        if cand is None:
            continue
        kind, params, shape, length = cand
        pts = shape.outline()
        if kind == "partition":
            # its root lies in the wall; its tip keeps `gap` from the other walls
            check_pts = pts[(pts[:, 0] > 1e-6) & (pts[:, 0] < w - 1e-6) & (pts[:, 1] > 1e-6) & (pts[:, 1] < h - 1e-6)]
            x1, y1 = params[2], params[3]
            if min(x1, w - x1, y1, h - y1) < gap:
                continue
        else:
            # every side either touches a wall (within 1 mm) or keeps the gap to it
            sides = np.array([pts[:, 0].min(), w - pts[:, 0].max(), pts[:, 1].min(), h - pts[:, 1].max()])
            if np.any(sides < -1e-3) or np.any((sides > 1e-3) & (sides < gap)):
                continue
            check_pts = pts
        if placed:
            ix = np.clip((check_pts[:, 0] / res).astype(int), 0, nx - 1)
            iy = np.clip((check_pts[:, 1] / res).astype(int), 0, ny - 1)
            if clear[ix * ny + iy].min() < gap - res:  # a cell centre is <= 3.6 cm from any point in it
                continue
            near_new = min(float(np.min(other.distance(check_pts[:, 0], check_pts[:, 1]))) for _, _, other in placed)
            near_old = float(np.min(shape.distance(outline[:, 0], outline[:, 1])))
            if min(near_new, near_old) < gap:
                continue
        placed.append((kind, params, shape))
        outline = np.concatenate([outline, pts])
        clear = np.minimum(clear, shape.distance(cells[:, 0], cells[:, 1]))
        covered += _area(kind, shape, length, spec) / floor
    if covered < spec.density - _TOL:
        raise ScenarioError(f"density {spec.density} is not reachable with gap {gap} m in a {w} x {h} m room "
                            f"(reached {covered:.3f} in {draws} draws); lower the density or the gap")
    data = {
        "name": name or f"proc_d{spec.density:g}_g{gap:g}_s{int(seed)}",
        "description": f"procedural room (fanav_trl.sim.procgen), seed {int(seed)}, spec {asdict(spec)}, "
                       f"obstacle share {covered:.4f}",
        "size": [w, h],
        "wall_thickness": t,
        "obstacle_height": 1.0,
        "walls": [list(p) for k, p, _ in placed if k == "partition"],
        "boxes": [list(p) for k, p, _ in placed if k == "box"],
        "cylinders": [list(p) for k, p, _ in placed if k == "cylinder"],
    }
    sc = scenario_from_dict(data, source=f"<procgen seed {int(seed)}>", check_tasks=False)
    if spec.n_tasks:
        tasks = sample_tasks(sc, rp, seed=int(seed), n=spec.n_tasks, min_distance=spec.min_distance)
        data["tasks"] = {"seed": int(seed), "trials": [[x.as_list() for x in tasks]], "validation": []}
        sc = scenario_from_dict(data, source=f"<procgen seed {int(seed)}>", clearance=rp.radius)
    return sc


def generate_suite(densities=(0.05, 0.12, 0.2), rooms_per_density: int = 10, *, spec: RoomSpec | None = None,
                   seed: int = 0, robot: str | RobotProfile = "turtlebot") -> dict[float, list[Scenario]]:
    """``rooms_per_density`` rooms at each density (seeds ``seed * 1000 + k``), keyed by the target density."""
    base = spec or RoomSpec()
    out = {}
    for d in densities:
        s = RoomSpec(**{**asdict(base), "density": float(d)})
        out[float(d)] = [generate_room(s, seed * 1000 + k, robot=robot) for k in range(rooms_per_density)]
    return out
