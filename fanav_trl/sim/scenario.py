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
import numbers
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
    "scenario_from_dict",
    "scenario_to_dict",
    "suite_rooms",
]


class ScenarioError(ValueError):
    """A scenario or robot file is malformed; the message names the file, the field and the fix."""


def envs_dir() -> Path:
    """Folder holding the room and robot files (``$FANAV_ENVS`` or the repository's ``envs/``)."""
    env = os.environ.get("FANAV_ENVS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "envs"


def _suites_dir() -> Path:
    return envs_dir() / "suites"


def _suite_names() -> list[str]:
    d = _suites_dir()
    return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []


def suite_rooms(suite: str) -> list[str]:
    """Sorted ``"<suite>/<name>"`` names of the rooms in ``envs/suites/<suite>/*.yaml``.

    Each name can be passed to :func:`load_scenario`.  An unknown suite is a
    :class:`ScenarioError` listing the known ones.
    """
    known = _suite_names()
    if suite not in known:
        raise ScenarioError(f"unknown suite {suite!r}; known suites: {known} (folders under {_suites_dir()})")
    return sorted(f"{suite}/{p.stem}" for p in (_suites_dir() / suite).glob("*.yaml"))


def _all_suite_rooms() -> list[str]:
    return [room for suite in _suite_names() for room in suite_rooms(suite)]


def resolve_file(name_or_path: str | os.PathLike, kind: str) -> Path:
    """Map ``"SEnv1"`` / ``"turtlebot"`` or a path to a file; ``kind`` is ``"scenario"`` or ``"robot"``.

    A scenario name is looked up as ``envs/<name>.yaml``, then in the suites:
    ``"<suite>/<name>"`` is ``envs/suites/<suite>/<name>.yaml``, and a bare ``"<name>"`` not in
    ``envs/`` itself is the suite room of that name when exactly one suite holds it (two or more
    is an error listing them).  A room directly in ``envs/`` wins over suite rooms of its name.
    """
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml", ".json"):
        if not p.is_file():
            raise ScenarioError(f"{kind} file {p} does not exist; pass an existing .yaml path or a name")
        return p
    if kind == "scenario":
        return _resolve_scenario(str(name_or_path))
    folder = envs_dir() / "robots"
    cand = folder / f"{p.name}.yaml"
    if not cand.is_file():
        known = sorted(q.stem for q in folder.glob("*.yaml"))
        raise ScenarioError(f"unknown {kind} {str(name_or_path)!r}; known: {known} (or pass a path to a .yaml file)")
    return cand


def _resolve_scenario(name: str) -> Path:
    folder = envs_dir()
    suite, sep, stem = name.partition("/")
    if sep:  # "<suite>/<name>"
        cand = _suites_dir() / suite / f"{stem}.yaml"
        if suite in _suite_names() and stem and "/" not in stem and cand.is_file():
            return cand
    else:
        cand = folder / f"{name}.yaml"
        if name and cand.is_file():
            return cand
        hits = [room for room in _all_suite_rooms() if room.partition("/")[2] == name]
        if len(hits) == 1:
            return _suites_dir() / f"{hits[0]}.yaml"
        if len(hits) > 1:
            raise ScenarioError(f"scenario {name!r} is ambiguous: suites hold {hits}; pass one of these names")
    known = sorted(q.stem for q in folder.glob("*.yaml")) + _all_suite_rooms()
    raise ScenarioError(f"unknown scenario {name!r}; known: {known} (or pass a path to a .yaml file)")


@dataclass(frozen=True)
class Box:
    """Axis-aligned in its own frame: centre (x, y), full sizes (sx, sy), yaw (rad)."""

    x: float
    y: float
    sx: float
    sy: float
    yaw: float = 0.0

    def distance(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Exact signed distance (m) from points ``(px, py)`` to the box (negative inside)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = px - self.x, py - self.y
        qx, qy = np.abs(c * dx + s * dy) - self.sx / 2, np.abs(-s * dx + c * dy) - self.sy / 2
        return np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0)

    def corners(self) -> np.ndarray:
        """``(4, 2)`` corners (m), counter-clockwise."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        loc = np.array([[-self.sx, -self.sy], [self.sx, -self.sy], [self.sx, self.sy], [-self.sx, self.sy]]) / 2
        return loc @ np.array([[c, s], [-s, c]]) + np.array([self.x, self.y])

    def outline(self, spacing: float = 0.02) -> np.ndarray:
        """Points at most ``spacing`` m apart along the box's outline, corners included."""
        k = self.corners()
        return np.concatenate([a + np.linspace(0.0, 1.0, max(2, math.ceil(np.hypot(*(b - a)) / spacing) + 1))[:, None]
                               * (b - a) for a, b in zip(k, np.roll(k, -1, axis=0))])


@dataclass(frozen=True)
class Cylinder:
    x: float
    y: float
    r: float

    def distance(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Exact signed distance (m) from points ``(px, py)`` to the disc (negative inside)."""
        return np.hypot(px - self.x, py - self.y) - self.r

    def outline(self, spacing: float = 0.02) -> np.ndarray:
        """Points at most ``spacing`` m apart on the circle."""
        t = np.linspace(0.0, 2 * math.pi, max(12, math.ceil(2 * math.pi * self.r / spacing)), endpoint=False)
        return np.stack([self.x + self.r * np.cos(t), self.y + self.r * np.sin(t)], axis=1)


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
        for shape in (*self.all_boxes(), *self.cylinders):
            best = np.minimum(best, shape.distance(px, py))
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


#: Top-level fields of a room file, in the order :func:`scenario_to_dict` writes them.
_FIELDS = ("name", "description", "size", "wall_thickness", "obstacle_height", "walls", "boxes", "cylinders", "tasks")
_TASK_FIELDS = ("seed", "trials", "validation")
_FORMAT = "see envs/SEnv1.yaml for the format"


def _short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _num(v) -> float | None:
    """``v`` as a float; ``None`` when it is not a real number (bools and strings are not numbers)."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return None
    try:
        return float(v)
    except (OverflowError, ValueError, TypeError):  # an integer too large for a float
        return math.inf


def _nums(path, fieldname, value, n, layout: str = ""):
    """``value`` as a list of ``n`` finite floats, else a one-line :class:`ScenarioError`."""
    layout = f" {layout}" if layout else ""
    vals = [_num(v) for v in value] if isinstance(value, list | tuple) else None
    if vals is None or len(vals) != n or any(v is None for v in vals):
        raise ScenarioError(f"{path}: field {fieldname} must be a list of {n} numbers{layout}, got {_short(value)}")
    if not all(math.isfinite(v) for v in vals):
        raise ScenarioError(
            f"{path}: field {fieldname} must be a list of {n} finite numbers{layout}, got {_short(value)}"
        )
    return vals


def _items(path, fieldname, value, item: str, fix: str = "") -> list:
    """An optional list field (absent or null: empty), else a one-line :class:`ScenarioError`."""
    if value is None:
        return []
    if not isinstance(value, list | tuple):
        fix = fix or f"write one '- {item}' line per item under {fieldname}: (or omit the field)"
        raise ScenarioError(f"{path}: field {fieldname} must be a list of {item} items, got {_short(value)}; {fix}")
    return list(value)


def _positive(path, fieldname, data, default: float) -> float:
    value = data.get(fieldname, default)
    v = _num(value)
    if v is None or not math.isfinite(v) or v <= 0:
        raise ScenarioError(
            f"{path}: field {fieldname} must be a finite number > 0 (metres), got {_short(value)}; "
            f"write e.g. {fieldname}: {default} (or omit the field for {default})"
        )
    return v


def _task(path, fieldname, value) -> Task:
    return Task(*_nums(path, fieldname, value, 5, "[start x, start y, start yaw, goal x, goal y]"))


def _unknown(path, data: dict, known: tuple[str, ...], prefix: str = "") -> None:
    for key in data:
        if key not in known:
            raise ScenarioError(
                f"{path}: unknown field {prefix + str(key)!r}; known fields: {list(known)}; remove or rename it"
            )


def scenario_from_dict(data: dict, source: str = "<dict>", *, check_tasks: bool = True,
                       clearance: float = 0.2) -> Scenario:
    """Check a room's fields (a room file's parsed mapping) and build its :class:`Scenario`.

    The one place where room files are validated: :func:`load_scenario` reads a file and calls
    this with ``source`` = the file's path; procedurally generated rooms call it directly (see
    :func:`scenario_to_dict` for the inverse).  Every malformed field is a one-line
    :class:`ScenarioError` "``<source>: field X must be ..., got ...; <fix>``"; sizes are finite
    and > 0 (room size, wall thickness, obstacle height, box sizes, cylinder radii), interior
    walls have non-zero length, every number is finite.  ``source`` becomes ``Scenario.path``.

    ``check_tasks`` verifies every start lies in free space with at least ``clearance`` metres
    (the robot radius) to any obstacle and every goal lies inside the room away from obstacles.
    Reachability is checked by :func:`fanav_trl.sim.grid.check_reachable` where the planner's
    grid is built.
    """
    path = source
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: top level must be a mapping of fields, got {_short(data)}; {_FORMAT}")
    _unknown(path, data, _FIELDS)
    for key in ("name", "size"):
        if key not in data:
            raise ScenarioError(f"{path}: missing field {key!r}; {_FORMAT}")
    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(
            f"{path}: field name must be a non-empty string, got {_short(name)}; write e.g. name: SEnv1"
        )
    description = data.get("description")
    if description is None:
        description = ""
    if not isinstance(description, str):
        raise ScenarioError(f"{path}: field description must be a string, got {_short(description)}; quote it")
    w, h = _nums(path, "size", data["size"], 2, "[W, H]")
    if w <= 0 or h <= 0:
        raise ScenarioError(f"{path}: field size must be positive metres [W, H], got {_short(data['size'])}")
    wall_thickness = _positive(path, "wall_thickness", data, 0.1)
    obstacle_height = _positive(path, "obstacle_height", data, 1.0)

    walls = []
    for i, s in enumerate(_items(path, "walls", data.get("walls"), "[x0, y0, x1, y1]")):
        x0, y0, x1, y1 = _nums(path, f"walls[{i}]", s, 4, "[x0, y0, x1, y1]")
        length = math.hypot(x1 - x0, y1 - y0)
        if not 0 < length < math.inf:
            raise ScenarioError(
                f"{path}: field walls[{i}] must have a non-zero finite length, got {_short(s)}; "
                f"give two distinct end points or delete the wall"
            )
        walls.append((x0, y0, x1, y1))
    boxes = []
    for i, b in enumerate(_items(path, "boxes", data.get("boxes"), "[x, y, sx, sy, yaw]")):
        box = Box(*_nums(path, f"boxes[{i}]", b, 5, "[x, y, sx, sy, yaw]"))
        if box.sx <= 0 or box.sy <= 0:
            raise ScenarioError(
                f"{path}: field boxes[{i}] must have sizes sx, sy > 0, got {_short(b)}; "
                f"sizes are full widths in metres"
            )
        boxes.append(box)
    cyls = []
    for i, c in enumerate(_items(path, "cylinders", data.get("cylinders"), "[x, y, r]")):
        cyl = Cylinder(*_nums(path, f"cylinders[{i}]", c, 3, "[x, y, r]"))
        if cyl.r <= 0:
            raise ScenarioError(f"{path}: field cylinders[{i}] must have a radius r > 0 (metres), got {_short(c)}")
        cyls.append(cyl)

    tasks = data.get("tasks")
    if tasks is None:
        tasks = {}
    if not isinstance(tasks, dict):
        raise ScenarioError(
            f"{path}: field tasks must be a mapping with seed, trials and validation, got {_short(tasks)}; "
            f"regenerate it with recipes/make_tasks.py or omit it"
        )
    _unknown(path, tasks, _TASK_FIELDS, "tasks.")
    seed = tasks.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral)):
        raise ScenarioError(
            f"{path}: field tasks.seed must be an integer or null, got {_short(seed)}; "
            f"it is the seed recipes/make_tasks.py drew the tasks with"
        )
    regen = "regenerate the tasks with recipes/make_tasks.py"
    task_layout = "[start x, start y, start yaw, goal x, goal y]"
    trials = []
    raw_trials = _items(path, "tasks.trials", tasks.get("trials"), "trial",
                        f"each trial is a list of {task_layout} tasks; {regen}")
    for j, trial in enumerate(raw_trials):
        if not isinstance(trial, list | tuple):
            raise ScenarioError(
                f"{path}: field tasks.trials[{j}] must be a list of tasks {task_layout}, got {_short(trial)}; {regen}"
            )
        trials.append(tuple(_task(path, f"tasks.trials[{j}][{k}]", t) for k, t in enumerate(trial)))
    raw_validation = _items(path, "tasks.validation", tasks.get("validation"), "task",
                            f"each task is {task_layout}; {regen}")
    validation = tuple(_task(path, f"tasks.validation[{k}]", t) for k, t in enumerate(raw_validation))
    sc = Scenario(
        name=name,
        width=w,
        height=h,
        boxes=tuple(boxes),
        cylinders=tuple(cyls),
        walls=tuple(walls),
        wall_thickness=wall_thickness,
        obstacle_height=obstacle_height,
        trials=tuple(trials),
        validation=validation,
        description=description,
        path=str(path),
        task_seed=None if seed is None else int(seed),
    )
    if check_tasks:
        _check_tasks(sc, clearance)
    return sc


def scenario_to_dict(sc: Scenario) -> dict:
    """The room file mapping of ``sc`` (plain lists, floats and strings: ``yaml.safe_dump`` writes it).

    Inverse of :func:`scenario_from_dict`: ``scenario_from_dict(scenario_to_dict(sc))`` equals
    ``sc`` field for field except ``path`` (which is the ``source`` passed there).
    """
    def floats(values) -> list[float]:
        return [float(v) for v in values]

    return {
        "name": sc.name,
        "description": sc.description,
        "size": floats((sc.width, sc.height)),
        "wall_thickness": float(sc.wall_thickness),
        "obstacle_height": float(sc.obstacle_height),
        "walls": [floats(wall) for wall in sc.walls],
        "boxes": [floats((b.x, b.y, b.sx, b.sy, b.yaw)) for b in sc.boxes],
        "cylinders": [floats((c.x, c.y, c.r)) for c in sc.cylinders],
        "tasks": {
            "seed": None if sc.task_seed is None else int(sc.task_seed),
            "trials": [[floats(t.as_list()) for t in trial] for trial in sc.trials],
            "validation": [floats(t.as_list()) for t in sc.validation],
        },
    }


def load_scenario(name_or_path: str | os.PathLike = "SEnv1", *, check_tasks: bool = True,
                  clearance: float = 0.2) -> Scenario:
    """Load and check a room file (a name as in :func:`resolve_file`, or a path).

    The fields are checked by :func:`scenario_from_dict` (``check_tasks`` and ``clearance`` are
    passed on); errors name the file.
    """
    path = resolve_file(name_or_path, "scenario")
    return scenario_from_dict(_read(path), str(path), check_tasks=check_tasks, clearance=clearance)


def _check_tasks(sc: Scenario, clearance: float) -> None:
    groups = [(f"tasks.trials[{j}]", t) for j, t in enumerate(sc.trials)] + [("tasks.validation", sc.validation)]
    for fieldname, tasks in groups:
        if not tasks:
            continue
        arr = np.array([t.as_list() for t in tasks])
        for what, cols in (("start", (0, 1)), ("goal", (3, 4))):
            pts = arr[:, list(cols)]
            inside = (pts[:, 0] > 0) & (pts[:, 0] < sc.width) & (pts[:, 1] > 0) & (pts[:, 1] < sc.height)
            with np.errstate(over="ignore", invalid="ignore"):  # absurd but finite coordinates
                sd = sc.signed_distance(pts)
            bad = np.flatnonzero(~inside | ~(sd >= clearance))  # NaN distance: not clear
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
