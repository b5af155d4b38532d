"""The privileged planner expert: cost-to-go field + sampled-command local controller.

:class:`PlannerExpert` reads ``"pose"`` (x, y, theta) and ``"goal"`` (d, phi in the robot
frame) and writes ``"action"`` (v, w).  It knows the room map (the learned policies never do):

1. **Global field.**  A :class:`~fanav_trl.sim.grid.Grid` of the room holds the exact clearance
   ``sdf`` (m) at cell centres and, per goal, the Dijkstra cost-to-go over 8-connected free cells
   (cached by goal cell, recomputed for a new goal; soft clearance penalty keeps paths off walls).
2. **Local controller.**  A lattice of constant commands (``n_v`` x ``n_w``, default 7 x 15 within
   the profile's limits) is rolled out over ``horizon`` seconds with the exact unicycle model,
   vectorised over robots x commands x time points.  A command is *rejected* if any point of its
   first control period (held for ``dt``, checked at ``substeps`` points) has bilinear clearance
   below ``radius + safety``; ``safety`` (m, default 0.04) covers the bilinear interpolation error of
   the grid (<= res / (2 sqrt 2) = 0.018 m at 0.05 m) and the gaps between check points; a robot
   already closer than that (after injected actions, or a student being labelled) may lose at most
   3 mm of clearance per period and never go below ``radius + 2 mm``, so it backs away.  Past the
   first period an arc is *truncated* where its clearance first drops below that bound (the robot
   can always stop and turn in place later, so this is a soft cost, not a rejection).  Each command
   is scored by the best (cost-to-go + time penalty) over its safe points, a heading term (angle
   between the final heading and the field's descent direction there), a clearance penalty and a
   small penalty for truncation.  If every command is rejected the robot turns in place (a disc
   turning in place cannot collide).
3. **Failure injection** (:class:`InjectionConfig`): with ``p_random`` an action is replaced by a
   uniformly random one; with ``burst_prob`` a burst of ``burst_len`` random actions starts (fresh
   each step, or one held command with ``hold=True``).  All
   draws come from a ``numpy.random.Generator`` seeded by ``seed``.

:func:`rollout_kinematic` runs the expert in a pure-numpy copy of the env's kinematics (exact
unicycle integration, disc collision from the exact signed distance checked at sub-steps) for
fast task checks without PyBullet; :class:`~fanav_trl.sim.env.NavEnv` is the real environment.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from fanav_trl.sim.grid import Grid
from fanav_trl.sim.scenario import RobotProfile, Scenario, ScenarioError, Task, load_robot, load_scenario

__all__ = ["InjectionConfig", "PlannerExpert", "unicycle_arcs", "rollout_kinematic", "run_episodes",
           "wrap_angle"]


def wrap_angle(a):
    """Wrap angles (rad) to (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    out = np.mod(a + np.pi, 2 * np.pi) - np.pi
    return np.where(out == -np.pi, np.pi, out)


def unicycle_arcs(x, y, th, v, w, t):
    """Exact unicycle positions for constant commands.

    ``x, y, th`` (m, m, rad) and ``v, w`` (m/s, rad/s) broadcast against each other and against
    ``t`` (s, the time points on the last axis).  Returns ``(px, py, pth)`` with the broadcast shape.
    """
    wt = w * t
    small = np.abs(w) < 1e-6
    w_safe = np.where(small, 1.0, w)
    sx = np.where(small, v * t * np.cos(th + wt / 2), v / w_safe * (np.sin(th + wt) - np.sin(th)))
    sy = np.where(small, v * t * np.sin(th + wt / 2), -v / w_safe * (np.cos(th + wt) - np.cos(th)))
    return x + sx, y + sy, th + wt


def _bilinear_channels(fields: tuple[np.ndarray, ...], shape: tuple[int, int], xy: np.ndarray,
                       res: float) -> list[np.ndarray]:
    """Bilinear values of finite cell-centred fields (flattened ``[ix * ny + iy]``) at ``xy[..., 2]`` (m).

    The corner indices and weights are computed once for all fields; points are clamped to the grid.
    """
    nx, ny = shape
    fx = np.clip(xy[..., 0] / res - 0.5, 0.0, nx - 1.0)
    fy = np.clip(xy[..., 1] / res - 0.5, 0.0, ny - 1.0)
    x0 = np.minimum(fx.astype(np.int64), nx - 2)
    y0 = np.minimum(fy.astype(np.int64), ny - 2)
    tx, ty = fx - x0, fy - y0
    i00 = x0 * ny + y0
    w00, w10, w01, w11 = (1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty
    return [f.take(i00) * w00 + f.take(i00 + ny) * w10 + f.take(i00 + 1) * w01 + f.take(i00 + ny + 1) * w11
            for f in fields]


@dataclass(frozen=True)
class InjectionConfig:
    """Failure injection: ``p_random`` (per step) replaces the expert's action by a uniform random
    one; ``burst_prob`` (per step) starts a burst of ``burst_len = (lo, hi)`` steps (inclusive) of
    random actions: a fresh one every step, or with ``hold=True`` one random command drawn at the
    burst's start and held to its end (a sustained wrong arc, which ends in a crash far more often).
    """

    p_random: float = 0.0
    burst_prob: float = 0.0
    burst_len: tuple[int, int] = (3, 10)
    hold: bool = False

    def __post_init__(self):
        for name in ("p_random", "burst_prob"):
            p = getattr(self, name)
            if not (0.0 <= p <= 1.0):
                raise ValueError(f"InjectionConfig.{name} must be a probability in [0, 1], got {p!r}")
        lo, hi = self.burst_len
        if not (1 <= int(lo) <= int(hi)):
            raise ValueError(f"InjectionConfig.burst_len must be (lo, hi) with 1 <= lo <= hi steps, got "
                             f"{self.burst_len!r}")

    @property
    def active(self) -> bool:
        return self.p_random > 0 or self.burst_prob > 0


class PlannerExpert(TensorDictModuleBase):
    """Privileged planner policy for a (batched) :class:`NavEnv`; see the module docstring.

    Args:
        scenario: room name, path or :class:`Scenario`.
        robot: robot profile name, path or :class:`RobotProfile`.
        resolution: grid cell size (m).  margin: extra clearance (m) for a cell to count as free.
        horizon: rollout length (s).  n_v, n_w: command lattice size.  substeps: check points per
            control period.  safety: hard clearance margin (m) over the radius for the first period.
        injection: :class:`InjectionConfig` (default: none).  seed: seed of the injection draws.
        injected_key: if set, also write a bool ``(…, 1)`` entry telling which actions were injected.

    Example:
        >>> from tensordict import TensorDict
        >>> import torch
        >>> expert = PlannerExpert("SEnv1")
        >>> td = TensorDict(pose=torch.tensor([[1.0, 1.0, 0.0]]), goal=torch.tensor([[2.0, 0.0]]),
        ...                 batch_size=[1])
        >>> expert(td)["action"].shape
        torch.Size([1, 2])
    """

    def __init__(self, scenario: str | Scenario = "SEnv1", robot: str | RobotProfile = "turtlebot", *,
                 resolution: float = 0.05, margin: float = 0.05, horizon: float = 1.2, n_v: int = 7,
                 n_w: int = 15, substeps: int = 4, safety: float = 0.04, time_step: float = 0.1,
                 heading_weight: float = 0.35, clearance_weight: float = 0.6, clearance_pref: float = 0.45,
                 time_weight: float = 0.05, truncation_penalty: float = 0.15, goal_radius: float = 0.2,
                 injection: InjectionConfig | None = None, seed: int = 0, injected_key: str | None = None,
                 grid: Grid | None = None):
        super().__init__()
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario, check_tasks=False)
        self.scenario = scenario
        self.robot = robot if isinstance(robot, RobotProfile) else load_robot(robot)
        if n_v < 1 or n_w < 2 or substeps < 1 or horizon <= 0:
            raise ValueError(f"PlannerExpert needs n_v >= 1, n_w >= 2, substeps >= 1 and horizon > 0 s; got "
                             f"n_v={n_v}, n_w={n_w}, substeps={substeps}, horizon={horizon}")
        self.grid = grid if grid is not None else Grid.from_scenario(
            self.scenario, self.robot.radius, resolution=resolution, margin=margin)
        self._sdf_flat = np.ascontiguousarray(self.grid.sdf).ravel()
        self.safety = float(safety)
        self.heading_weight = float(heading_weight)
        self.clearance_weight = float(clearance_weight)
        self.clearance_pref = float(clearance_pref)
        self.time_weight = float(time_weight)
        self.truncation_penalty = float(truncation_penalty)
        self.goal_radius = float(goal_radius)
        self.injection = injection or InjectionConfig()
        self.injected_key = injected_key
        self.in_keys = ["pose", "goal"]
        self.out_keys = ["action"] + ([injected_key] if injected_key else [])
        r = self.robot
        vs = np.linspace(r.v_min, r.v_max, n_v) if n_v > 1 else np.array([r.v_max])
        ws = np.linspace(-r.w_max, r.w_max, n_w)
        V, W = np.meshgrid(vs, ws, indexing="ij")
        self.commands = np.stack([V.ravel(), W.ravel()], -1)  # (C, 2)
        dt = r.dt
        t_first = dt * np.arange(1, substeps + 1) / substeps
        n_rest = max(0, int(round((horizon - dt) / time_step)))
        t_rest = dt + time_step * np.arange(1, n_rest + 1)
        self.times = np.concatenate([t_first, t_rest])  # (K,) seconds
        self.n_first = substeps
        self._fields: OrderedDict[tuple[int, int], tuple[np.ndarray, ...]] = OrderedDict()
        self._rng = np.random.default_rng(seed)
        self._burst_left: np.ndarray | None = None

    # -- fields ---------------------------------------------------------------------------
    def _field(self, goal_xy: np.ndarray, capacity: int = 64):
        """(cost-to-go, descent x, descent y) of a goal, flattened float32; LRU cache by goal cell."""
        key = tuple(int(v) for v in self.grid.cell_of(goal_xy))
        f = self._fields.get(key)
        if f is not None:
            self._fields.move_to_end(key)
            return f
        ctg = self.grid.cost_to_go_filled(goal_xy)
        finite = np.isfinite(ctg)
        fin = np.where(finite, ctg, (ctg[finite].max() if finite.any() else 0.0) + 10.0)
        gx, gy = np.gradient(fin, self.grid.resolution)
        f = tuple(np.ascontiguousarray(a, dtype=np.float32).ravel() for a in (fin, -gx, -gy))
        self._fields[key] = f
        while len(self._fields) > capacity:
            self._fields.popitem(last=False)
        return f

    def set_seed(self, seed: int) -> None:
        """Re-seed the injection draws and forget running bursts."""
        self._rng = np.random.default_rng(seed)
        self._burst_left = None

    # -- control --------------------------------------------------------------------------
    def plan(self, pose: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
        """Clean actions ``(N, 2)`` (m/s, rad/s) for poses ``(N, 3)`` and world-frame goals ``(N, 2)`` (m)."""
        pose = np.asarray(pose, dtype=np.float64).reshape(-1, 3)
        goal_xy = np.asarray(goal_xy, dtype=np.float64).reshape(-1, 2)
        n = pose.shape[0]
        cmd = self.commands
        C, K = cmd.shape[0], self.times.size
        x = pose[:, 0, None, None]
        y = pose[:, 1, None, None]
        th = pose[:, 2, None, None]
        v = cmd[None, :, 0, None]
        w = cmd[None, :, 1, None]
        px, py, pth = unicycle_arcs(x, y, th, v, w, self.times[None, None, :])  # (N, C, K)
        pts = np.stack([px, py], -1)
        clear = _bilinear_channels((self._sdf_flat,), self.grid.shape, pts, self.grid.resolution)[0]  # m
        # hard clearance bound (m): radius + safety; a robot already closer than that (pushed there by
        # injected actions or a student policy) may not lose more than 3 mm of it in one period, so
        # it can back away from the wall instead of freezing, and never below radius + 2 mm
        now = _bilinear_channels((self._sdf_flat,), self.grid.shape, pose[:, :2], self.grid.resolution)[0]
        bound = np.clip(now - 0.003, self.robot.radius + 0.002, self.robot.radius + self.safety)
        unsafe = clear < bound[:, None, None]
        first_bad = unsafe[..., : self.n_first].any(-1)  # (N, C)
        # index of the first unsafe point (K if none) -> points before it are usable
        k_stop = np.where(unsafe.any(-1), unsafe.argmax(-1), K)
        usable = np.arange(K)[None, None, :] < k_stop[..., None]
        truncated = k_stop < K
        ctg, hx, hy = np.empty((n, C, K)), np.empty((n, C, K)), np.empty((n, C, K))
        cap = max(64, 2 * n)  # every robot's goal field stays cached
        for i in range(n):
            ctg[i], hx[i], hy[i] = _bilinear_channels(self._field(goal_xy[i], cap), self.grid.shape, pts[i],
                                                      self.grid.resolution)
        # near the goal, aim straight at it (the field's cells are coarser than the goal radius)
        dgx = goal_xy[:, 0, None, None] - px
        dgy = goal_xy[:, 1, None, None] - py
        dgoal = np.hypot(dgx, dgy)
        near = dgoal < 2 * self.grid.resolution + self.goal_radius
        ctg = np.where(near, np.minimum(ctg, dgoal), ctg)
        reached = dgoal < 0.5 * self.goal_radius
        score_t = ctg + self.time_weight * self.times[None, None, :]
        score_t = np.where(reached, self.time_weight * self.times[None, None, :] - 1.0, score_t)
        score_t = np.where(usable, score_t, np.inf)
        # the current pose is always "usable" (stopping is allowed): k = -1 baseline
        best_k = np.argmin(score_t, -1)  # (N, C)
        best = np.take_along_axis(score_t, best_k[..., None], -1)[..., 0]
        all_unusable = ~usable[..., 0]
        idx = best_k[..., None]
        bhx = np.take_along_axis(hx, idx, -1)[..., 0]
        bhy = np.take_along_axis(hy, idx, -1)[..., 0]
        bth = np.take_along_axis(pth, idx, -1)[..., 0]
        bdx = np.take_along_axis(dgx, idx, -1)[..., 0]
        bdy = np.take_along_axis(dgy, idx, -1)[..., 0]
        bnear = np.take_along_axis(near, idx, -1)[..., 0]
        desired = np.where(bnear, np.arctan2(bdy, bdx), np.arctan2(bhy, bhx))
        head = 1.0 - np.cos(wrap_angle(bth - desired))
        minclear = np.where(usable, clear, np.inf).min(-1)
        short = np.clip(self.clearance_pref - (minclear - self.robot.radius), 0.0, None)
        clear_pen = short / self.clearance_pref
        score = (best + self.heading_weight * head + self.clearance_weight * clear_pen ** 2
                 + self.truncation_penalty * truncated)
        score = np.where(first_bad | all_unusable, np.inf, score)
        choice = np.argmin(score, -1)
        act = cmd[choice].copy()
        # fallback: turn in place towards the field's descent direction
        stuck = ~np.isfinite(score[np.arange(n), choice])
        if stuck.any():
            for i in np.flatnonzero(stuck):
                _, fx, fy = _bilinear_channels(self._field(goal_xy[i]), self.grid.shape, pose[i, :2],
                                               self.grid.resolution)
                d = math.atan2(float(fy), float(fx))
                err = float(wrap_angle(d - pose[i, 2]))
                act[i] = (self.robot.v_min, math.copysign(self.robot.w_max, err if err != 0 else 1.0))
        return act

    def _inject(self, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = act.shape[0]
        inj = np.zeros(n, bool)
        cfg = self.injection
        if not cfg.active:
            return act, inj
        if self._burst_left is None or self._burst_left.shape[0] != n:
            self._burst_left = np.zeros(n, np.int64)
            self._burst_action = np.zeros((n, 2))
        lo, hi = int(cfg.burst_len[0]), int(cfg.burst_len[1])
        u_burst = self._rng.random(n)
        u_rand = self._rng.random(n)
        lengths = self._rng.integers(lo, hi + 1, size=n)
        rnd = np.stack([self._rng.uniform(self.robot.v_min, self.robot.v_max, n),
                        self._rng.uniform(-self.robot.w_max, self.robot.w_max, n)], -1)
        start = (self._burst_left == 0) & (u_burst < cfg.burst_prob)
        self._burst_left = np.where(start, lengths, self._burst_left)
        self._burst_action = np.where(start[:, None], rnd, self._burst_action)
        in_burst = self._burst_left > 0
        inj = in_burst | (u_rand < cfg.p_random)
        self._burst_left = np.maximum(self._burst_left - in_burst, 0)
        burst_act = self._burst_action if cfg.hold else rnd
        act = np.where(in_burst[:, None], burst_act, np.where(inj[:, None], rnd, act))
        return act, inj

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pose_t = tensordict.get("pose")
        goal_t = tensordict.get("goal")
        bshape = pose_t.shape[:-1]
        pose = pose_t.detach().cpu().double().numpy().reshape(-1, 3)
        goal = goal_t.detach().cpu().double().numpy().reshape(-1, 2)
        ang = pose[:, 2] + goal[:, 1]
        goal_xy = pose[:, :2] + goal[:, :1] * np.stack([np.cos(ang), np.sin(ang)], -1)
        act = self.plan(pose, goal_xy)
        is_init = tensordict.get("is_init", None)  # InitTracker: a new episode forgets running bursts
        if is_init is not None and self._burst_left is not None and self._burst_left.shape[0] == act.shape[0]:
            self._burst_left[is_init.reshape(-1).cpu().numpy()] = 0
        act, inj = self._inject(act)
        dtype = pose_t.dtype if pose_t.dtype.is_floating_point else torch.float32
        tensordict.set("action", torch.as_tensor(act, dtype=dtype, device=pose_t.device).reshape(*bshape, 2))
        if self.injected_key:
            tensordict.set(self.injected_key,
                           torch.as_tensor(inj, device=pose_t.device).reshape(*bshape, 1))
        return tensordict


def rollout_kinematic(expert: PlannerExpert, tasks: list[Task] | tuple[Task, ...], *,
                      max_steps: int | None = None, goal_radius: float = 0.2, substeps: int = 8,
                      record: bool = True) -> dict:
    """Run ``expert`` on ``tasks`` in a pure-numpy copy of the env kinematics (no PyBullet).

    Exact unicycle integration over each control period ``dt``; the disc collides when the exact
    signed distance at any of ``substeps`` points of the period is below the radius; success when
    the centre is within ``goal_radius`` m of the goal at the end of a step.  Returns a dict with
    ``outcome`` (list of "success" / "collision" / "timeout"), ``steps`` (int array), ``min_clearance``
    (m, array) and, with ``record``, ``paths`` (list of ``(T+1, 3)`` pose arrays).
    """
    sc, rp = expert.scenario, expert.robot
    if not tasks:
        raise ScenarioError("rollout_kinematic needs at least one task")
    arr = np.array([t.as_list() for t in tasks], dtype=np.float64)
    n = arr.shape[0]
    max_steps = rp.max_steps if max_steps is None else max_steps
    pose = arr[:, :3].copy()
    goal = arr[:, 3:5]
    done = np.zeros(n, bool)
    outcome = np.array(["timeout"] * n, dtype=object)
    steps = np.full(n, max_steps)
    minclear = sc.signed_distance(pose[:, :2]) - rp.radius
    paths = [[pose[i].copy()] for i in range(n)] if record else None
    ts = rp.dt * np.arange(1, substeps + 1) / substeps
    for step in range(max_steps):
        live = np.flatnonzero(~done)
        if live.size == 0:
            break
        act = expert.plan(pose[live], goal[live])
        act, _ = expert._inject(act) if expert.injection.active else (act, None)
        v = np.clip(act[:, 0], rp.v_min, rp.v_max)[:, None]
        w = np.clip(act[:, 1], -rp.w_max, rp.w_max)[:, None]
        px, py, pth = unicycle_arcs(pose[live, 0, None], pose[live, 1, None], pose[live, 2, None], v, w, ts)
        sd = sc.signed_distance(np.stack([px, py], -1)) - rp.radius  # (L, S)
        minclear[live] = np.minimum(minclear[live], sd.min(-1))
        hit = (sd < 0).any(-1)
        pose[live, 0], pose[live, 1], pose[live, 2] = px[:, -1], py[:, -1], wrap_angle(pth[:, -1])
        if record:
            for i in live:
                paths[i].append(pose[i].copy())
        succ = ~hit & (np.hypot(pose[live, 0] - goal[live, 0], pose[live, 1] - goal[live, 1]) < goal_radius)
        for j, i in enumerate(live):
            if hit[j] or succ[j]:
                done[i] = True
                outcome[i] = "collision" if hit[j] else "success"
                steps[i] = step + 1
    out = {"outcome": list(outcome), "steps": steps, "min_clearance": minclear}
    if record:
        out["paths"] = [np.array(p) for p in paths]
    return out


@torch.no_grad()
def run_episodes(env, policy, max_steps: int | None = None) -> dict:
    """Run one episode per env of a batched TorchRL env (e.g. ``NavEnv(tasks="trial:0")``).

    Every env starts from ``env.reset()``; an env's episode ends at its first ``done``; finished
    envs get a zero action until all are done (a zero command moves nothing).  Returns a dict with
    ``outcome`` (list of "success" / "collision" / "timeout"), ``steps`` (int array) and ``paths``
    (list of ``(T+1, 3)`` pose arrays, x [m], y [m], theta [rad]).
    """
    n = int(env.batch_size[0]) if len(env.batch_size) else 1
    max_steps = int(max_steps if max_steps is not None else getattr(env, "max_steps", 200))
    td = env.reset()
    poses = [td.get("pose").reshape(n, 3).double().cpu().numpy()]
    active = np.ones(n, bool)
    outcome = np.array(["timeout"] * n, dtype=object)
    steps = np.full(n, max_steps)
    for t in range(max_steps):
        td = policy(td)
        act = td.get("action")
        td.set("action", torch.where(torch.as_tensor(active, device=act.device).reshape(*act.shape[:-1], 1),
                                     act, torch.zeros_like(act)))
        td = env.step(td)
        nxt = td.get("next")
        done = nxt.get("done").reshape(n).cpu().numpy()
        succ = nxt.get("success").reshape(n).cpu().numpy()
        coll = nxt.get("collision").reshape(n).cpu().numpy()
        poses.append(nxt.get("pose").reshape(n, 3).double().cpu().numpy())
        ended = active & done
        outcome[ended & coll] = "collision"
        outcome[ended & succ & ~coll] = "success"
        steps[ended] = t + 1
        active &= ~done
        if not active.any():
            break
        td = step_mdp(td)
    allp = np.stack(poses, 0)
    return {"outcome": list(outcome), "steps": steps,
            "paths": [allp[: int(steps[i]) + 1, i] for i in range(n)]}
