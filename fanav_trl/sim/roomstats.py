"""Geometry statistics of a room and its tasks: what a room tests, measured without any policy.

Every number here is a function of the room file alone (and the robot's radius), so rooms can be
designed against geometry criteria and never against a policy's results.

- **Obstacle share**: the share of the floor ``[0, W] x [0, H]`` covered by obstacles and interior
  walls (the perimeter walls lie outside the floor).
- **Geodesic / straight ratio** of a task: the length of the shortest collision-free path of the
  robot's centre (free space: clearance >= robot radius) over the straight start-goal distance.
  Paths are found by Dijkstra on a **16-connected** grid of ``resolution`` metres (moves of
  (1, 0), (1, 1) and (2, 1) cells; a move is allowed when every cell it passes through is free),
  which overestimates a straight line by at most 2.7% (1.3% on average over directions) against
  8-connectivity's 8.2%; start and goal join the grid by straight links to the free cells within
  two cells of them.
- **Passage width** at a point ``p`` of a path: with ``n1`` the nearest obstacle point and ``n2``
  the nearest obstacle point on the other side (``(n2 - p) . (n1 - p) <= 0``), the width is
  ``|p - n1| + |p - n2|`` where ``p`` lies *between* them (the angle ``n1 p n2`` is at least
  120 degrees), so the path passes through the gap ``n1 n2``; elsewhere (an open floor, a room's
  corner the path starts in) ``p`` is in no passage.  In a corridor or a doorway of width ``w`` the
  width is ``w`` at every point between its sides.  The **narrowest passage** of a task is the
  minimum width over its shortest path (``inf`` when it passes through none).  Obstacle surfaces
  are sampled every 2 cm.
- **Gaps between obstacle groups** (a design aid, :meth:`RoomGeometry.narrow_gaps`): obstacles
  closer to each other than the robot's diameter form one group (the robot cannot pass between
  them); the narrowest passable gap between two groups is ``min_gap``.
- **Clearance along the path**: the distance from the path's points to the nearest obstacle
  (median per task); dense clutter keeps it low.
- **Partitions crossed**: the number of interior walls (the room file's ``walls:``) that the
  straight start-goal segment intersects, i.e. the partitions the robot has to get around.

Pure numpy/scipy, no PyBullet.  ``recipes/room_stats.py`` prints the table and draws the rooms.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from fanav_trl.sim.scenario import Scenario, ScenarioError, Task

__all__ = ["RoomGeometry", "TaskStats", "RoomStats", "task_stats", "room_stats", "partitions_crossed",
           "obstacle_share"]

_COS_BETWEEN = math.cos(math.radians(120.0))  # a point is in a passage when its two sides are >= 120 deg apart

# 16-connectivity: half of the moves (the other half are the same edges reversed), each with the
# cells (relative to the move's origin) the straight move passes through besides its two ends.
_MOVES = (
    ((1, 0), ()),
    ((0, 1), ()),
    ((1, 1), ((1, 0), (0, 1))),
    ((1, -1), ((1, 0), (0, -1))),
    ((2, 1), ((1, 0), (1, 1))),
    ((1, 2), ((0, 1), (1, 1))),
    ((2, -1), ((1, 0), (1, -1))),
    ((1, -2), ((0, -1), (1, -1))),
)


@dataclass(frozen=True)
class TaskStats:
    straight: float  # m
    geodesic: float  # m, inf when the goal cannot be reached
    ratio: float  # geodesic / straight
    narrowest: float  # m, narrowest passage on the shortest path (inf: it passes through none)
    median_clearance: float  # m, median distance of the path's points to the nearest obstacle
    partitions: int  # interior walls the straight start-goal segment intersects


@dataclass(frozen=True)
class RoomStats:
    name: str
    obstacle_share: float  # of the floor
    n_tasks: int
    ratio_mean: float
    ratio_p90: float
    share_ratio_above_1_5: float
    narrowest_min: float  # m
    narrowest_p10: float  # m
    narrowest_median: float  # m
    clearance_median: float  # m, median over tasks of the per-task median
    max_partitions: int
    share_crossing_partition: float
    min_gap: float  # m, narrowest passable gap (>= robot diameter) between obstacle groups

    def as_dict(self) -> dict:
        return asdict(self)


class RoomGeometry:
    """A room's grid fields for one robot radius: distances, obstacle groups, passage widths, paths."""

    def __init__(self, scenario: Scenario, robot_radius: float = 0.2, resolution: float = 0.05):
        if not (robot_radius > 0 and math.isfinite(robot_radius)):
            raise ScenarioError(f"robot_radius must be a positive number of metres, got {robot_radius!r}")
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ScenarioError(f"resolution must be a positive number of metres, got {resolution!r}")
        self.scenario, self.radius, self.resolution = scenario, float(robot_radius), float(resolution)
        nx = max(2, int(math.ceil(scenario.width / resolution - 1e-9)))
        ny = max(2, int(math.ceil(scenario.height / resolution - 1e-9)))
        self.shape = (nx, ny)
        cx, cy = (np.arange(nx) + 0.5) * resolution, (np.arange(ny) + 0.5) * resolution
        px, py = np.meshgrid(cx, cy, indexing="ij")
        prims = [shape.distance(px, py) for shape in (*scenario.all_boxes(), *scenario.cylinders)]
        d = np.stack(prims)  # (n_prims, nx, ny) signed distances
        self.sdf = d.min(axis=0)
        self.free = self.sdf >= self.radius
        pos = np.maximum(d, 0.0)
        # groups: primitives closer than the robot's diameter are one obstacle for the robot
        n = len(prims)
        gaps = np.full((n, n), np.inf)
        for i in range(n):
            for j in range(i + 1, n):
                gaps[i, j] = gaps[j, i] = float((pos[i] + pos[j]).min())
        joined = gaps < 2 * self.radius
        self._gaps = gaps
        sc = scenario
        self.primitive_names = ([f"perimeter[{k}]" for k in range(4)] + [f"walls[{k}]" for k in range(len(sc.walls))]
                                + [f"boxes[{k}]" for k in range(len(sc.boxes))]
                                + [f"cylinders[{k}]" for k in range(len(sc.cylinders))])
        n_groups, labels = connected_components(joined, directed=False)
        self.n_groups = int(n_groups)
        self.groups = labels
        between = gaps[labels[:, None] != labels[None, :]]
        self.min_gap = float(between.min()) if between.size else math.inf
        self._edges = self._build_edges()
        self.surface = self._surface_points(0.02)

    def _surface_points(self, spacing: float) -> np.ndarray:
        """Points every ``spacing`` m on the obstacles' outlines that lie on the union's surface."""
        sc = self.scenario
        pts = np.concatenate([shape.outline(spacing) for shape in (*sc.all_boxes(), *sc.cylinders)])
        pts = pts[sc.signed_distance(pts) > -1e-6]  # drop outline points buried inside another obstacle
        inside = (pts[:, 0] > -1e-6) & (pts[:, 0] < sc.width + 1e-6) & (pts[:, 1] > -1e-6) & (
            pts[:, 1] < sc.height + 1e-6)
        return pts[inside]

    def passage_width(self, pts: np.ndarray) -> np.ndarray:
        """Width (m) of the passage each point ``pts[j]`` lies in, ``inf`` where it is in none.

        Brute force over the surface points, 64 query points at a time (no KD-tree: scipy's cKDTree
        crashes in processes that flush denormals to zero, as our training recipes do).
        """
        pts = np.asarray(pts, float).reshape(-1, 2)
        out = np.full(len(pts), np.inf)
        surf = self.surface
        for lo in range(0, len(pts), 64):
            p = pts[lo:lo + 64]
            rows = np.arange(len(p))
            v = surf[None, :, :] - p[:, None, :]  # (k, m, 2)
            d = np.hypot(v[..., 0], v[..., 1])
            i1 = d.argmin(axis=1)
            d1 = d[rows, i1]
            u1 = v[rows, i1] / np.maximum(d1, 1e-12)[:, None]
            dot = np.einsum("kmj,kj->km", v, u1)
            d2 = np.where(dot <= 0.0, d, np.inf)  # the nearest point on the other side of p
            i2 = d2.argmin(axis=1)
            d2 = d2[rows, i2]
            between = np.isfinite(d2) & (dot[rows, i2] / np.maximum(d2, 1e-12) <= _COS_BETWEEN)
            out[lo:lo + 64] = np.where(between, d1 + d2, np.inf)
        return out

    def narrow_gaps(self, below: float) -> list[tuple[str, str, float]]:
        """Passable gaps (>= the robot's diameter) narrower than ``below`` m between obstacle groups,
        as ``(primitive, primitive, gap)`` named after the room file's fields, narrowest first."""
        g, lab = self._gaps, self.groups
        i, j = np.nonzero(np.triu((g < below) & (lab[:, None] != lab[None, :]), 1))
        out = [(self.primitive_names[a], self.primitive_names[b], float(g[a, b])) for a, b in zip(i, j)]
        return sorted(out, key=lambda r: r[2])

    def _build_edges(self):
        nx, ny = self.shape
        idx = np.arange(nx * ny).reshape(nx, ny)
        f = self.free
        rows, cols, wts = [], [], []
        for (dx, dy), via in _MOVES:
            xa = slice(max(0, -dx), nx - max(0, dx))
            ya = slice(max(0, -dy), ny - max(0, dy))
            ok = f[xa, ya] & f[xa.start + dx:xa.stop + dx, ya.start + dy:ya.stop + dy]
            for vx, vy in via:
                ok &= f[xa.start + vx:xa.stop + vx, ya.start + vy:ya.stop + vy]
            rows.append(idx[xa, ya][ok])
            cols.append(idx[xa.start + dx:xa.stop + dx, ya.start + dy:ya.stop + dy][ok])
            wts.append(np.full(int(ok.sum()), self.resolution * math.hypot(dx, dy)))
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)

    def _links(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Free cells within 2 cells of point ``xy`` (m) and the straight distance to each."""
        nx, ny = self.shape
        ix, iy = int(xy[0] / self.resolution), int(xy[1] / self.resolution)
        xs = np.arange(max(0, ix - 2), min(nx, ix + 3))
        ys = np.arange(max(0, iy - 2), min(ny, iy + 3))
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        ok = self.free[X, Y]
        X, Y = X[ok], Y[ok]
        d = np.hypot((X + 0.5) * self.resolution - xy[0], (Y + 0.5) * self.resolution - xy[1])
        return X * ny + Y, np.maximum(d, 1e-9)

    def centre(self, cell: int) -> np.ndarray:
        ny = self.shape[1]
        return (np.array([cell // ny, cell % ny]) + 0.5) * self.resolution

    def shortest_path(self, start_xy, goal_xy) -> tuple[float, np.ndarray]:
        """Length (m; ``inf`` if unreachable) and points ``(k, 2)`` of the shortest path, start to goal."""
        s, g = np.asarray(start_xy, float), np.asarray(goal_xy, float)
        n = self.shape[0] * self.shape[1]
        (sc, sd), (gc, gd) = self._links(s), self._links(g)
        if sc.size == 0 or gc.size == 0:
            return math.inf, np.stack([s, g])
        # the start (node n) and the goal (node n + 1) join the grid by straight links to nearby free cells
        r, c, w = self._edges
        rows = np.concatenate([r, np.full(sc.size, n), gc])
        cols = np.concatenate([c, sc, np.full(gc.size, n + 1)])
        graph = coo_matrix((np.concatenate([w, sd, gd]), (rows, cols)), shape=(n + 2, n + 2)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
        if not np.isfinite(dist[n + 1]):
            return math.inf, np.stack([s, g])
        cells = [int(pred[n + 1])]
        while cells[-1] != n:
            cells.append(int(pred[cells[-1]]))
        pts = np.concatenate([s[None], np.stack([self.centre(c) for c in cells[-2::-1]]), g[None]])
        return float(dist[n + 1]), pts

    def at(self, field: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Values of a grid field at the cells holding ``pts`` (nearest cell)."""
        nx, ny = self.shape
        ix = np.clip((pts[:, 0] / self.resolution).astype(int), 0, nx - 1)
        iy = np.clip((pts[:, 1] / self.resolution).astype(int), 0, ny - 1)
        return field[ix, iy]


def obstacle_share(scenario: Scenario, resolution: float = 0.05) -> float:
    """Share of the floor covered by obstacles: cell centres of a ``resolution`` grid inside one.

    The same number as :func:`room_stats`' ``obstacle_share``, without building paths or passages.
    """
    nx = max(2, int(math.ceil(scenario.width / resolution - 1e-9)))
    ny = max(2, int(math.ceil(scenario.height / resolution - 1e-9)))
    cx, cy = (np.arange(nx) + 0.5) * resolution, (np.arange(ny) + 0.5) * resolution
    return float((scenario.signed_distance(np.stack(np.meshgrid(cx, cy, indexing="ij"), -1)) < 0).mean())


def partitions_crossed(scenario: Scenario, task: Task) -> int:
    """Interior walls that the straight segment from the task's start to its goal intersects."""
    p, r = np.array([task.sx, task.sy]), np.array([task.gx - task.sx, task.gy - task.sy])
    n = 0
    for x0, y0, x1, y1 in scenario.walls:
        q, s = np.array([x0, y0]), np.array([x1 - x0, y1 - y0])
        den = r[0] * s[1] - r[1] * s[0]
        if abs(den) < 1e-12:
            continue  # parallel: a segment running along a wall does not cross it
        qp = q - p
        t = (qp[0] * s[1] - qp[1] * s[0]) / den
        u = (qp[0] * r[1] - qp[1] * r[0]) / den
        n += int(0.0 <= t <= 1.0 and 0.0 <= u <= 1.0)
    return n


def task_stats(geo: RoomGeometry, task: Task) -> TaskStats:
    straight = task.distance
    length, pts = geo.shortest_path((task.sx, task.sy), (task.gx, task.gy))
    if math.isfinite(length):
        inner = pts[1:-1]
        narrowest = float(geo.passage_width(inner).min())
        clearance = float(np.median(geo.at(geo.sdf, inner)))
    else:
        narrowest = clearance = math.nan
    return TaskStats(straight=straight, geodesic=length, ratio=length / straight if straight > 0 else math.nan,
                     narrowest=narrowest, median_clearance=clearance,
                     partitions=partitions_crossed(geo.scenario, task))


def room_stats(scenario: Scenario, tasks=None, robot_radius: float = 0.2, resolution: float = 0.05,
               geometry: RoomGeometry | None = None) -> tuple[RoomStats, list[TaskStats]]:
    """Summary and per-task statistics of ``scenario`` over ``tasks`` (default: its evaluation trials)."""
    geo = geometry or RoomGeometry(scenario, robot_radius, resolution)
    if tasks is None:
        tasks = [t for trial in scenario.trials for t in trial]
    tasks = list(tasks)
    if not tasks:
        raise ScenarioError(f"{scenario.path or scenario.name}: no tasks to measure; generate its task sets first")
    per = [task_stats(geo, t) for t in tasks]
    ratio = np.array([t.ratio for t in per])
    narrow = np.array([t.narrowest for t in per])
    clear = np.array([t.median_clearance for t in per])
    parts = np.array([t.partitions for t in per])
    summary = RoomStats(
        name=scenario.name,
        obstacle_share=float((geo.sdf < 0).mean()),
        n_tasks=len(per),
        ratio_mean=float(np.mean(ratio)),
        ratio_p90=float(np.percentile(ratio, 90)),
        share_ratio_above_1_5=float(np.mean(ratio > 1.5)),
        narrowest_min=float(np.min(narrow)),
        narrowest_p10=float(np.percentile(narrow, 10)),
        narrowest_median=float(np.median(narrow)),
        clearance_median=float(np.median(clear)),
        max_partitions=int(parts.max()),
        share_crossing_partition=float(np.mean(parts > 0)),
        min_gap=geo.min_gap,
    )
    return summary, per
