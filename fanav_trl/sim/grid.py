"""Occupancy grid, clearance map and cost-to-go field of a room (the planner's map).

The grid covers the room ``[0, W] x [0, H]`` with square cells of ``resolution`` metres; arrays
are indexed ``field[ix, iy]`` (x first) and cell ``(ix, iy)`` has its centre at
``((ix + 0.5) * res, (iy + 0.5) * res)``.  ``sdf`` is the *exact* signed distance (m) from each
cell centre to the nearest obstacle surface (:meth:`Scenario.signed_distance`), not a rasterised
distance transform, so the only approximation left is the bilinear interpolation between cell
centres (at most ``res / sqrt(2) / 2`` m for a 1-Lipschitz field; planners add a margin covering
it).  A cell is *free* when the robot's disc centred there clears every obstacle by ``margin``:
``sdf >= robot_radius + margin``.

:meth:`Grid.cost_to_go` runs Dijkstra from the goal over 8-connected free cells (edge length in
metres, times a soft clearance penalty that makes paths keep away from walls); it is ``inf``
where the goal cannot be reached.  :func:`check_reachable` verifies a scenario's task sets.

Pure numpy/scipy: no PyBullet.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from fanav_trl.sim.scenario import Scenario, ScenarioError

__all__ = ["Grid", "sample", "check_reachable"]

_NEIGHBOURS = ((1, 0), (0, 1), (1, 1), (1, -1))  # half of the 8-neighbourhood; edges are symmetric


def sample(field: np.ndarray, xy: np.ndarray, resolution: float) -> np.ndarray:
    """Bilinear interpolation of a cell-centred ``field[ix, iy]`` at points ``xy[..., 2]`` (m).

    Points outside the grid are clamped to the border cells.  ``inf`` corner values propagate to
    the result only where they carry a non-zero weight.
    """
    xy = np.asarray(xy, dtype=np.float64)
    nx, ny = field.shape
    fx = np.clip(xy[..., 0] / resolution - 0.5, 0.0, nx - 1.0)
    fy = np.clip(xy[..., 1] / resolution - 0.5, 0.0, ny - 1.0)
    x0 = np.minimum(fx.astype(np.int64), nx - 2) if nx > 1 else np.zeros_like(fx, dtype=np.int64)
    y0 = np.minimum(fy.astype(np.int64), ny - 2) if ny > 1 else np.zeros_like(fy, dtype=np.int64)
    x1 = np.minimum(x0 + 1, nx - 1)
    y1 = np.minimum(y0 + 1, ny - 1)
    tx, ty = fx - x0, fy - y0
    corners = (
        (field[x0, y0], (1 - tx) * (1 - ty)),
        (field[x1, y0], tx * (1 - ty)),
        (field[x0, y1], (1 - tx) * ty),
        (field[x1, y1], tx * ty),
    )
    out = np.zeros(fx.shape)
    for v, w in corners:
        out = out + w * np.where(w > 0, v, 0.0)
    return out


class Grid:
    """Planner grid of one room for one robot radius (see the module docstring).

    Build with :meth:`from_scenario`.  Attributes: ``sdf`` (m, exact at cell centres), ``free``
    (bool), ``resolution`` (m), ``radius`` and ``margin`` (m), ``shape`` ``(nx, ny)``.
    """

    def __init__(self, scenario: Scenario, sdf: np.ndarray, robot_radius: float, resolution: float,
                 margin: float, clearance_weight: float, clearance_pref: float):
        self.scenario = scenario
        self.sdf = sdf
        self.radius = float(robot_radius)
        self.resolution = float(resolution)
        self.margin = float(margin)
        self.clearance_weight = float(clearance_weight)
        self.clearance_pref = float(clearance_pref)
        self.free = sdf >= self.radius + self.margin
        self.shape = sdf.shape
        self._labels, self.num_components = ndimage.label(self.free, structure=np.ones((3, 3), bool))
        self._edges = self._build_edges()
        self._cache: dict[tuple[int, int], np.ndarray] = {}
        self.cache_size = 32  # goals whose cost-to-go is kept (0.3 MB each for a 10 x 10 m room)
        self._nearest_free = None

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_scenario(cls, scenario: Scenario, robot_radius: float, resolution: float = 0.05,
                      margin: float = 0.05, clearance_weight: float = 2.0,
                      clearance_pref: float = 0.5) -> Grid:
        """Grid of ``scenario`` for a disc robot of ``robot_radius`` m.

        ``clearance_weight`` and ``clearance_pref`` (m) shape the soft penalty of
        :meth:`cost_to_go`: an edge whose cells have clearance ``c < clearance_pref`` costs
        ``length * (1 + clearance_weight * (clearance_pref - c) / clearance_pref)``.
        """
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ScenarioError(f"grid resolution must be a positive number of metres, got {resolution!r}")
        if not (robot_radius > 0 and margin >= 0):
            raise ScenarioError(
                f"robot_radius must be > 0 m and margin >= 0 m, got {robot_radius!r}, {margin!r}")
        nx = max(1, int(math.ceil(scenario.width / resolution - 1e-9)))
        ny = max(1, int(math.ceil(scenario.height / resolution - 1e-9)))
        cx = (np.arange(nx) + 0.5) * resolution
        cy = (np.arange(ny) + 0.5) * resolution
        pts = np.stack(np.meshgrid(cx, cy, indexing="ij"), axis=-1)
        sdf = scenario.signed_distance(pts)
        return cls(scenario, sdf, robot_radius, resolution, margin, clearance_weight, clearance_pref)

    def _build_edges(self):
        nx, ny = self.shape
        idx = np.arange(nx * ny).reshape(nx, ny)
        clear = self.sdf - self.radius  # clearance of the robot's disc, m
        rows, cols, wts = [], [], []
        for dx, dy in _NEIGHBOURS:
            xa = slice(max(0, -dx), nx - max(0, dx))
            ya = slice(max(0, -dy), ny - max(0, dy))
            xb = slice(xa.start + dx, xa.stop + dx)
            yb = slice(ya.start + dy, ya.stop + dy)
            ok = self.free[xa, ya] & self.free[xb, yb]
            if dx and dy:  # no diagonal corner cutting
                ok &= self.free[xa, yb] & self.free[xb, ya]
            c = np.minimum(clear[xa, ya], clear[xb, yb])[ok]
            length = self.resolution * math.hypot(dx, dy)
            short = np.clip(self.clearance_pref - c, 0.0, None) / self.clearance_pref
            pen = 1.0 + self.clearance_weight * short
            rows.append(idx[xa, ya][ok])
            cols.append(idx[xb, yb][ok])
            wts.append(length * pen)
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)

    # -- queries --------------------------------------------------------------------------
    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(ix, iy)`` of the cells holding points ``xy[..., 2]`` (m), clamped to the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        ix = np.clip(np.floor(xy[..., 0] / self.resolution).astype(np.int64), 0, self.shape[0] - 1)
        iy = np.clip(np.floor(xy[..., 1] / self.resolution).astype(np.int64), 0, self.shape[1] - 1)
        return ix, iy

    def cell_centres(self) -> np.ndarray:
        """``(nx, ny, 2)`` cell centres (m)."""
        cx = (np.arange(self.shape[0]) + 0.5) * self.resolution
        cy = (np.arange(self.shape[1]) + 0.5) * self.resolution
        return np.stack(np.meshgrid(cx, cy, indexing="ij"), axis=-1)

    def free_at(self, xy: np.ndarray) -> np.ndarray:
        """Whether the cells holding points ``xy[..., 2]`` are free (False outside the room)."""
        xy = np.asarray(xy, dtype=np.float64)
        inside = (xy[..., 0] >= 0) & (xy[..., 0] <= self.scenario.width) & (xy[..., 1] >= 0) & (
            xy[..., 1] <= self.scenario.height)
        ix, iy = self.cell_of(xy)
        return inside & self.free[ix, iy]

    def sample(self, field: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Bilinear value of ``field[ix, iy]`` at ``xy[..., 2]`` (m); see :func:`sample`."""
        return sample(field, xy, self.resolution)

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear signed distance (m) from points to the nearest obstacle."""
        return sample(self.sdf, xy, self.resolution)

    def _goal_links(self, goal_xy: np.ndarray):
        """Free cells the goal links to, and the straight distance (m) to each.

        The goal's own cell and its 8 neighbours when free; otherwise (a goal closer to an
        obstacle than ``radius + margin``) the free cells within the goal's exact clearance plus
        one cell, so the robot can still get its centre within the goal radius.
        """
        g = np.asarray(goal_xy, dtype=np.float64).reshape(2)
        gx, gy = self.cell_of(g)
        s = float(self.scenario.signed_distance(g[None])[0])
        reach = 1.5 * self.resolution if self.free[gx, gy] else max(s, 0.0) + self.resolution
        k = int(math.ceil(reach / self.resolution)) + 1
        xs = np.arange(max(0, gx - k), min(self.shape[0], gx + k + 1))
        ys = np.arange(max(0, gy - k), min(self.shape[1], gy + k + 1))
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        cen = np.stack([(X + 0.5) * self.resolution, (Y + 0.5) * self.resolution], -1)
        d = np.hypot(cen[..., 0] - g[0], cen[..., 1] - g[1])
        ok = self.free[X, Y] & (d <= reach)
        return X[ok], Y[ok], d[ok]

    def cost_to_go(self, goal_xy: np.ndarray) -> np.ndarray:
        """Path cost (m, clearance-weighted) from every cell to ``goal_xy``; ``inf`` where unreachable.

        Cached by goal cell; non-free cells are ``inf`` (see :meth:`cost_to_go_filled`).
        """
        g = np.asarray(goal_xy, dtype=np.float64).reshape(2)
        key = tuple(int(v) for v in self.cell_of(g))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        nx, ny = self.shape
        n = nx * ny
        lx, ly, ld = self._goal_links(g)
        r, c, w = self._edges
        rows = np.concatenate([r, np.full(lx.size, n)])
        cols = np.concatenate([c, lx * ny + ly])
        wts = np.concatenate([w, np.maximum(ld, 1e-9)])
        graph = coo_matrix((wts, (rows, cols)), shape=(n + 1, n + 1)).tocsr()
        dist = dijkstra(graph, directed=False, indices=n)[:n].reshape(nx, ny)
        dist[~self.free] = np.inf
        self._cache[key] = dist
        while len(self._cache) > self.cache_size:
            self._cache.pop(next(iter(self._cache)))  # oldest first (dicts keep insertion order)
        return dist

    def cost_to_go_filled(self, goal_xy: np.ndarray, slope: float = 10.0) -> np.ndarray:
        """:meth:`cost_to_go` with blocked cells filled for interpolation and local planning.

        A non-free cell takes the cost of its nearest free cell plus ``slope`` times the distance
        (m) to it, so the field rises steeply into obstacles instead of jumping to ``inf``; cells
        of components the goal cannot be reached from stay ``inf``.
        """
        dist = self.cost_to_go(goal_xy)
        if self._nearest_free is None:
            d, inds = ndimage.distance_transform_edt(~self.free, return_indices=True)
            self._nearest_free = (d * self.resolution, inds[0], inds[1])
        d, ix, iy = self._nearest_free
        return np.where(self.free, dist, dist[ix, iy] + slope * d)

    def component(self, xy: np.ndarray) -> np.ndarray:
        """Label of the free component holding each point (0 = not in free space)."""
        ix, iy = self.cell_of(xy)
        return np.where(self.free_at(xy), self._labels[ix, iy], 0)

    def _goal_component(self, goal_xy: np.ndarray) -> int:
        lx, ly, _ = self._goal_links(goal_xy)
        labs = np.unique(self._labels[lx, ly])
        labs = labs[labs > 0]
        return int(labs[0]) if labs.size == 1 else (-1 if labs.size == 0 else int(labs[0]))

    def reachable(self, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
        """Whether each start (``[..., 2]``, m) lies in the free component the goal links to."""
        s = np.asarray(start_xy, dtype=np.float64)
        g = np.broadcast_to(np.asarray(goal_xy, dtype=np.float64), s.shape)
        cs = self.component(s).reshape(-1)
        flat_g = g.reshape(-1, 2)
        out = np.zeros(cs.shape, bool)
        for i in range(cs.size):
            if cs[i] == 0:
                continue
            lx, ly, _ = self._goal_links(flat_g[i])
            out[i] = bool(np.any(self._labels[lx, ly] == cs[i]))
        return out.reshape(s.shape[:-1])


def check_reachable(scenario: Scenario, robot_radius: float, resolution: float = 0.05,
                    margin: float = 0.05, grid: Grid | None = None) -> Grid:
    """Raise :class:`ScenarioError` naming the first task whose goal the planner cannot reach.

    Returns the grid it built (or was given) so callers can reuse it.
    """
    g = grid if grid is not None else Grid.from_scenario(scenario, robot_radius, resolution, margin)
    groups = [(f"tasks.trials[{j}]", t) for j, t in enumerate(scenario.trials)]
    groups.append(("tasks.validation", scenario.validation))
    for fieldname, tasks in groups:
        if not tasks:
            continue
        arr = np.array([t.as_list() for t in tasks])
        ok = g.reachable(arr[:, :2], arr[:, 3:5])
        bad = np.flatnonzero(~ok)
        if bad.size:
            k = int(bad[0])
            t = tasks[k]
            raise ScenarioError(
                f"{scenario.path or scenario.name}: {fieldname}[{k}] goal ({t.gx:.2f}, {t.gy:.2f}) is not "
                f"reachable from start ({t.sx:.2f}, {t.sy:.2f}) by a {robot_radius} m robot with "
                f"{margin} m margin; move the task or widen the passage "
                f"(or regenerate the tasks with recipes/make_tasks.py)"
            )
    return g
