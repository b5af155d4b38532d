"""Room and robot files -> checked dataclasses.

A *scenario* (``envs/<name>.yaml``) describes one room: its size, interior walls, static
obstacles (boxes with yaw, cylinders) and its fixed task sets (3 evaluation trials of 50
start/goal pairs and a disjoint validation set).  A *robot profile* (``envs/robots/<name>.yaml``)
describes the robot body, its velocity limits, control rate and LiDAR.

Everything is in metres, radians and seconds.  The room spans ``[0, W] x [0, H]``; its
perimeter walls are implicit (``wall_thickness`` thick, lying outside the room's area).

This module is pure Python/numpy (no PyBullet) so that the geometry can be reasoned about, and
tested, without a physics client: :meth:`Scenario.signed_distance` is the exact signed distance
from points to the nearest obstacle surface, used for the planner's clearance map and for task
checks.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

__all__ = [
    "Box",
    "Cylinder",
    "Task",
    "Scenario",
    "LidarProfile",
    "RobotProfile",
    "ScenarioError",
    "envs_dir",
    "load_scenario",
    "load_robot",
    "resolve_file",
]


class ScenarioError(ValueError):
    """A scenario or robot file is malformed; the message names the file, the field and the fix."""


def envs_dir() -> Path:
    """Folder holding the room and robot files (``$FANAV_ENVS`` or the repository's ``envs/``)."""
    env = os.environ.get("FANAV_ENVS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "envs"


def resolve_file(name_or_path: str | os.PathLike, kind: str) -> Path:
    """Map ``"SEnv1"`` / ``"turtlebot"`` or a path to a file; ``kind`` is ``"scenario"`` or ``"robot"``."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml", ".json"):
        if not p.is_file():
            raise ScenarioError(f"{kind} file {p} does not exist; pass an existing .yaml path or a name")
        return p
    folder = envs_dir() if kind == "scenario" else envs_dir() / "robots"
    cand = folder / f"{p.name}.yaml"
    if not cand.is_file():
        known = sorted(q.stem for q in folder.glob("*.yaml"))
        raise ScenarioError(f"unknown {kind} {str(name_or_path)!r}; known: {known} (or pass a path to a .yaml file)")
    return cand


@dataclass(frozen=True)
class Box:
    """Axis-aligned in its own frame: centre (x, y), full sizes (sx, sy), yaw (rad)."""

    x: float
    y: float
    sx: float
    sy: float
    yaw: float = 0.0


@dataclass(frozen=True)
class Cylinder:
    x: float
    y: float
    r: float


@dataclass(frozen=True)
class Task:
    """Start pose (x, y, yaw) and goal position (x, y)."""

    sx: float
    sy: float
    syaw: float
    gx: float
    gy: float

    @property
    def distance(self) -> float:
        return math.hypot(self.gx - self.sx, self.gy - self.sy)

    def as_list(self) -> list[float]:
        return [self.sx, self.sy, self.syaw, self.gx, self.gy]


@dataclass(frozen=True)
class Scenario:
    name: str
    width: float
    height: float
    boxes: tuple[Box, ...]
    cylinders: tuple[Cylinder, ...]
    walls: tuple[tuple[float, float, float, float], ...] = ()
    wall_thickness: float = 0.1
    obstacle_height: float = 1.0
    trials: tuple[tuple[Task, ...], ...] = ()
    validation: tuple[Task, ...] = ()
    description: str = ""
    path: str = ""
    task_seed: int | None = None

    # -- geometry -------------------------------------------------------------------------
    def all_boxes(self) -> tuple[Box, ...]:
        """Perimeter walls, interior walls (as boxes) and box obstacles."""
        t, w, h = self.wall_thickness, self.width, self.height
        out = [
            Box(w / 2, -t / 2, w + 2 * t, t),
            Box(w / 2, h + t / 2, w + 2 * t, t),
            Box(-t / 2, h / 2, t, h),
            Box(w + t / 2, h / 2, t, h),
        ]
        for x0, y0, x1, y1 in self.walls:
            length = math.hypot(x1 - x0, y1 - y0)
            out.append(Box((x0 + x1) / 2, (y0 + y1) / 2, length + t, t, math.atan2(y1 - y0, x1 - x0)))
        out.extend(self.boxes)
        return tuple(out)

    def signed_distance(self, xy: np.ndarray) -> np.ndarray:
        """Exact signed distance (m) from points ``xy[..., 2]`` to the nearest obstacle surface.

        Negative inside an obstacle.  Walls and boxes are extruded rectangles, cylinders discs,
        so in the plane this is the exact 2-D distance field of the room.
        """
        xy = np.asarray(xy, dtype=np.float64)
        px, py = xy[..., 0], xy[..., 1]
        best = np.full(px.shape, np.inf)
        for b in self.all_boxes():
            c, s = math.cos(b.yaw), math.sin(b.yaw)
            dx, dy = px - b.x, py - b.y
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            qx, qy = np.abs(lx) - b.sx / 2, np.abs(ly) - b.sy / 2
            outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
            inside = np.minimum(np.maximum(qx, qy), 0.0)
            best = np.minimum(best, outside + inside)
        for cy in self.cylinders:
            best = np.minimum(best, np.hypot(px - cy.x, py - cy.y) - cy.r)
        return best

    def tasks(self, trial: int | str) -> tuple[Task, ...]:
        """Task list of evaluation trial ``j`` (0-based) or ``"validation"``."""
        if trial == "validation":
            return self.validation
        if not isinstance(trial, int) or not 0 <= trial < len(self.trials):
            raise ScenarioError(
                f"{self.name}: no trial {trial!r}; use 0..{len(self.trials) - 1} or 'validation'"
            )
        return self.trials[trial]


@dataclass(frozen=True)
class LidarProfile:
    fov: float = math.radians(270.0)  # rad
    beams: int = 1080
    range: float = 30.0  # m
    mount: tuple[float, float, float] = (0.0, 0.0, 0.2)  # x, y, z in the robot frame, m

    def angles(self) -> np.ndarray:
        """Beam angles in the robot frame (rad), centred bins spanning the field of view."""
        res = self.fov / self.beams
        return -self.fov / 2 + (np.arange(self.beams) + 0.5) * res


@dataclass(frozen=True)
class RobotProfile:
    name: str = "turtlebot"
    radius: float = 0.2  # m
    v_min: float = 0.0  # m/s
    v_max: float = 0.5  # m/s
    w_max: float = math.pi / 2  # rad/s
    control_hz: float = 5.0
    max_steps: int = 200
    lidar: LidarProfile = field(default_factory=LidarProfile)
    path: str = ""

    @property
    def dt(self) -> float:
        return 1.0 / self.control_hz


# ---------------------------------------------------------------------------------------------
def _read(path: Path) -> dict:
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise ScenarioError(f"{path}: not valid YAML/JSON ({e.__class__.__name__}); fix the syntax") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: top level must be a mapping of fields")
    return data


def _nums(path, fieldname, value, n):
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ScenarioError(f"{path}: field {fieldname} must be a list of {n} numbers, got {value!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ScenarioError(f"{path}: field {fieldname} must be a list of {n} finite numbers, got {value!r}")
    return vals


def _task(path, fieldname, value) -> Task:
    return Task(*_nums(path, fieldname, value, 5))


def load_scenario(name_or_path: str | os.PathLike = "SEnv1", *, check_tasks: bool = True,
                  clearance: float = 0.2) -> Scenario:
    """Load and check a room file.

    ``check_tasks`` verifies every start lies in free space with at least ``clearance`` metres
    (the robot radius) to any obstacle and every goal lies inside the room away from obstacles.
    Reachability is checked by :func:`fanav_trl.sim.grid.check_reachable` where the planner's
    grid is built.
    """
    path = resolve_file(name_or_path, "scenario")
    d = _read(path)
    for key in ("name", "size"):
        if key not in d:
            raise ScenarioError(f"{path}: missing field {key!r}; see envs/SEnv1.yaml for the format")
    w, h = _nums(path, "size", d["size"], 2)
    if w <= 0 or h <= 0:
        raise ScenarioError(f"{path}: field size must be positive metres, got {d['size']!r}")
    boxes = tuple(Box(*_nums(path, f"boxes[{i}]", b, 5)) for i, b in enumerate(d.get("boxes") or []))
    for i, b in enumerate(boxes):
        if b.sx <= 0 or b.sy <= 0:
            raise ScenarioError(f"{path}: boxes[{i}] has a non-positive size; sizes are full widths in metres")
    cyls = tuple(Cylinder(*_nums(path, f"cylinders[{i}]", c, 3)) for i, c in enumerate(d.get("cylinders") or []))
    for i, c in enumerate(cyls):
        if c.r <= 0:
            raise ScenarioError(f"{path}: cylinders[{i}] has a non-positive radius")
    walls = tuple(tuple(_nums(path, f"walls[{i}]", s, 4)) for i, s in enumerate(d.get("walls") or []))
    tasks = d.get("tasks") or {}
    trials = tuple(
        tuple(_task(path, f"tasks.trials[{j}][{k}]", t) for k, t in enumerate(trial))
        for j, trial in enumerate(tasks.get("trials") or [])
    )
    validation = tuple(_task(path, f"tasks.validation[{k}]", t) for k, t in enumerate(tasks.get("validation") or []))
    sc = Scenario(
        name=str(d["name"]),
        width=w,
        height=h,
        boxes=boxes,
        cylinders=cyls,
        walls=walls,
        wall_thickness=float(d.get("wall_thickness", 0.1)),
        obstacle_height=float(d.get("obstacle_height", 1.0)),
        trials=trials,
        validation=validation,
        description=str(d.get("description", "")),
        path=str(path),
        task_seed=tasks.get("seed"),
    )
    if check_tasks:
        _check_tasks(sc, clearance)
    return sc


def _check_tasks(sc: Scenario, clearance: float) -> None:
    groups = [(f"tasks.trials[{j}]", t) for j, t in enumerate(sc.trials)] + [("tasks.validation", sc.validation)]
    for fieldname, tasks in groups:
        if not tasks:
            continue
        arr = np.array([t.as_list() for t in tasks])
        for what, cols in (("start", (0, 1)), ("goal", (3, 4))):
            pts = arr[:, list(cols)]
            inside = (pts[:, 0] > 0) & (pts[:, 0] < sc.width) & (pts[:, 1] > 0) & (pts[:, 1] < sc.height)
            sd = sc.signed_distance(pts)
            bad = np.flatnonzero(~inside | (sd < clearance))
            if bad.size:
                k = int(bad[0])
                raise ScenarioError(
                    f"{sc.path}: {fieldname}[{k}] {what} ({pts[k, 0]:.2f}, {pts[k, 1]:.2f}) is "
                    f"{'outside the room' if not inside[k] else f'{sd[k]:.3f} m from an obstacle'} "
                    f"(needs >= {clearance} m clearance); move the {what} or the obstacle"
                )


def load_robot(name_or_path: str | os.PathLike = "turtlebot") -> RobotProfile:
    """Load and check a robot profile file."""
    path = resolve_file(name_or_path, "robot")
    d = _read(path)
    lid = d.get("lidar") or {}
    try:
        lidar = LidarProfile(
            fov=math.radians(float(lid.get("fov_deg", 270.0))),
            beams=int(lid.get("beams", 1080)),
            range=float(lid.get("range", 30.0)),
            mount=tuple(_nums(path, "lidar.mount", lid.get("mount", [0.0, 0.0, 0.2]), 3)),
        )
        rp = RobotProfile(
            name=str(d.get("name", path.stem)),
            radius=float(d["radius"]),
            v_min=float(d.get("v_min", 0.0)),
            v_max=float(d["v_max"]),
            w_max=float(d["w_max"]),
            control_hz=float(d.get("control_hz", 5.0)),
            max_steps=int(d.get("max_steps", 200)),
            lidar=lidar,
            path=str(path),
        )
    except KeyError as e:
        raise ScenarioError(f"{path}: missing field {e.args[0]!r}; see envs/robots/turtlebot.yaml") from None
    except (TypeError, ValueError) as e:
        raise ScenarioError(f"{path}: bad value ({e}); see envs/robots/turtlebot.yaml") from None
    checks = [
        (rp.radius > 0, "radius must be > 0 m"),
        (rp.v_max > rp.v_min, "v_max must exceed v_min"),
        (rp.w_max > 0, "w_max must be > 0 rad/s"),
        (rp.control_hz > 0, "control_hz must be > 0"),
        (rp.max_steps > 0, "max_steps must be > 0"),
        (0 < lidar.beams <= 16383, "lidar.beams must be in 1..16383"),
        (0 < lidar.fov <= 2 * math.pi, "lidar.fov_deg must be in (0, 360]"),
        (lidar.range > 0, "lidar.range must be > 0 m"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ScenarioError(f"{path}: {msg}")
    return rp
