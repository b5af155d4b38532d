"""Can the failure information reach the actor?  Diagnostics on trained runs' checkpoints.

IQL-CA puts D_col rows into the critic's batches only; its actor learns from them through the
advantage weights ``exp(beta * A)``, ``A = min Q_target(s, a) - V(s)``, on D_exp rows.  The functions
here measure each link of that chain on a run's saved networks (``recipes/critic_diagnostics.py``
runs them on a folder of runs and writes the report):

* :func:`load_run` -- the actor, twin Q (online and target) and V of a run, rebuilt from a training
  checkpoint (``<run>/checkpoints/ckpt_<step>.pt``, ``torch.load(weights_only=True)``) as modules;
* :func:`actor_weights` / :func:`ess` -- the actor's weights and their effective sample size
  ``(sum w)^2 / (n sum w^2)`` (the definition of :func:`fanav_trl.learn.training.diagnostics`):
  1 = uniform weights, i.e. behaviour cloning of D_exp;
* :func:`nearest_neighbours` / :func:`neighbour_spread` -- the std of A among the k nearest D_exp
  states (observation space, exact brute force) next to its global std: A can only move the
  actor where it differs between similar states;
* :func:`action_contrast` -- min Q over a grid of actions around the data action, at near-obstacle
  states (:func:`near_obstacle`): does the critic prefer another action there, and by how much?
* :func:`policy_distance` / :func:`policy_distances` -- mean normalised distance of deterministic
  actions between two policies, against the seed-to-seed spread of BC;
* :func:`observations_at`, :func:`sample_states`, :func:`rollout_states` -- observations built by the
  simulator's own code (:class:`~fanav_trl.sim.env.NavSim` LiDAR and ``_observe``) at given poses,
  at sampled task states, or along a policy's rollouts on a room's validation tasks;
* :func:`value_map` / :func:`save_value_maps` -- V(x, y) over a room for a fixed goal (heading at the
  goal, v = w = 0), cells where the robot's disc overlaps an obstacle masked, drawn side by side.

Units: actions are (v [m/s], w [rad/s]); observations follow :mod:`fanav_trl.sim.env` (``lidar_bins``
min-pooled sectors / 5 m, goal distance / 10 m, goal angle / pi, v / v_max, w / w_max).
"""

from __future__ import annotations

import itertools
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fanav_trl.keys import ACTION, OBSERVATION
from fanav_trl.learn.methods import METHODS
from fanav_trl.learn.models import make_actor, make_qvalue, make_value
from fanav_trl.learn.training import CKPT_FORMAT, TrainConfig

__all__ = [
    "RunModels",
    "checkpoint_steps",
    "load_run",
    "actor_weights",
    "ess",
    "nearest_neighbours",
    "neighbour_spread",
    "NeighbourSpread",
    "near_obstacle",
    "action_contrast",
    "ActionContrast",
    "offsets",
    "policy_distance",
    "policy_distances",
    "deterministic",
    "make_sim",
    "observations_at",
    "sample_states",
    "rollout_states",
    "value_map",
    "ValueMap",
    "save_value_maps",
]

MAX_WEIGHT = 100.0  # the advantage-weight clamp of torchrl's IQLLoss (and of training.diagnostics)
CHUNK = 65536  # rows per network call

Tensorish = torch.Tensor | np.ndarray


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=torch.float32)


def _chunked(fn, *xs: torch.Tensor, chunk: int = CHUNK) -> torch.Tensor:
    n = xs[0].shape[0]
    if n == 0:
        return fn(*xs)
    return torch.cat([fn(*(x[s : s + chunk] for x in xs)) for s in range(0, n, chunk)], 0)


# ---------------------------------------------------------------------------------------- checkpoints


def deterministic(actor) -> Callable[[torch.Tensor], torch.Tensor]:
    """``obs [N, D] -> action [N, A]``: the actor's deterministic action (``low + (high - low) *
    (tanh(loc) + 1) / 2``), no gradient, in chunks."""

    @torch.no_grad()
    def act(obs: Tensorish) -> torch.Tensor:
        obs = _t(obs)

        def one(o):
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                return actor(TensorDict({OBSERVATION: o}, [o.shape[0]])).get(ACTION)

        return _chunked(one, obs)

    return act


@dataclass
class RunModels:
    """A run's networks at one checkpoint, rebuilt by :func:`load_run` (eval mode, no gradients).

    ``qvalues`` / ``target_qvalues`` hold one Q module per critic net (``num_qvalue_nets``, 2 in the
    paper); ``value`` is V.  All three are ``None`` for BC runs.  ``config`` is the run's
    :class:`TrainConfig` as the checkpoint's fingerprint records it.
    """

    run_dir: Path
    path: Path
    step: int
    method: str
    seed: int
    config: TrainConfig
    obs_dim: int
    actor: torch.nn.Module
    qvalues: list[torch.nn.Module] | None = None
    target_qvalues: list[torch.nn.Module] | None = None
    value: torch.nn.Module | None = None

    @property
    def has_critic(self) -> bool:
        return self.value is not None

    @property
    def beta(self) -> float:
        """Inverse temperature of the actor's weights exp(beta A)."""
        return float(self.config.temperature)

    @property
    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The action bounds (low, high) of the run's robot profile."""
        return torch.tensor(self.config.action_low), torch.tensor(self.config.action_high)

    @property
    def train_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The bounds training clamps dataset actions to (``action_margin`` of the range inside)."""
        lo, hi = self.bounds
        m = self.config.action_margin * (hi - lo)
        return lo + m, hi - m

    def _need_critic(self):
        if not self.has_critic:
            raise ValueError(f"{self.run_dir} is a {self.method} run: it has no critic (Q, V)")

    @torch.no_grad()
    def act(self, obs: Tensorish) -> torch.Tensor:
        """Deterministic actions ``[N, A]`` of the actor."""
        return deterministic(self.actor)(obs)

    @torch.no_grad()
    def v(self, obs: Tensorish) -> torch.Tensor:
        """V(s) ``[N]``."""
        self._need_critic()

        def one(o):
            return self.value(TensorDict({OBSERVATION: o}, [o.shape[0]])).get("state_value").squeeze(-1)

        return _chunked(one, _t(obs))

    @torch.no_grad()
    def q_all(self, obs: Tensorish, action: Tensorish, *, target: bool = True) -> torch.Tensor:
        """Every critic net's Q(s, a), ``[num_qvalue_nets, N]`` (target nets by default)."""
        self._need_critic()
        nets = self.target_qvalues if target else self.qvalues

        def one(o, a):
            td = TensorDict({OBSERVATION: o, ACTION: a}, [o.shape[0]])
            return torch.stack([q(td.clone()).get("state_action_value").squeeze(-1) for q in nets], 0)

        obs, action = _t(obs), _t(action)
        n = obs.shape[0]
        return torch.cat([one(obs[s : s + CHUNK], action[s : s + CHUNK]) for s in range(0, max(n, 1), CHUNK)], 1)

    def q(self, obs: Tensorish, action: Tensorish, *, target: bool = True) -> torch.Tensor:
        """min over the critic nets of Q(s, a), ``[N]`` (target nets by default, as the actor's A)."""
        return self.q_all(obs, action, target=target).min(0).values

    def advantage(self, obs: Tensorish, action: Tensorish, *, clamp: bool = True) -> torch.Tensor:
        """A = min Q_target(s, a) - V(s) ``[N]``, actions first clamped to :attr:`train_bounds` as training
        does (so this is the A of the actor loss and of the logged ``adv_exp_*``)."""
        action = _t(action)
        if clamp:
            lo, hi = self.train_bounds
            action = torch.clamp(action, lo, hi)
        return self.q(obs, action) - self.v(obs)


def checkpoint_steps(run_dir: str | os.PathLike) -> list[int]:
    """Steps of the training checkpoints ``<run_dir>/checkpoints/ckpt_<step>.pt``, ascending."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    steps = [int(m.group(1)) for p in d.iterdir() if (m := re.fullmatch(r"ckpt_(\d+)\.pt", p.name))]
    return sorted(steps)


def _sub(sd: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}


def _frozen(m: torch.nn.Module) -> torch.nn.Module:
    m.eval()
    for p in m.parameters():
        p.requires_grad_(False)
    return m


def load_run(run_dir: str | os.PathLike, step: int | None = None) -> RunModels:
    """Rebuild a run's actor, twin Q (online and target) and V from a training checkpoint.

    ``step=None`` takes the latest ``checkpoints/ckpt_<step>.pt``; otherwise that step's (only the
    last ``keep_checkpoints`` are kept: the error names those on disk).  The file is read with
    ``torch.load(weights_only=True)``; the networks are built with :mod:`fanav_trl.learn.models` from
    the settings in the checkpoint's fingerprint and loaded from the loss' state dict
    (``actor_network_params.*``, ``qvalue_network_params.*`` and ``target_qvalue_network_params.*``
    stacked over the critic nets, ``value_network_params.*``).
    """
    run_dir = Path(run_dir)
    steps = checkpoint_steps(run_dir)
    if not steps:
        raise FileNotFoundError(f"{run_dir} holds no checkpoints/ckpt_<step>.pt; train it first (recipes/train.py)")
    if step is None:
        step = steps[-1]
    if int(step) not in steps:
        raise FileNotFoundError(f"{run_dir} has no checkpoint at step {step}; on disk: {steps}")
    path = run_dir / "checkpoints" / f"ckpt_{int(step):08d}.pt"
    sd = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(sd, dict) or sd.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path} is not a fanav_trl training checkpoint (format {CKPT_FORMAT!r})")
    cfg = TrainConfig.from_dict(sd["fingerprint"])
    obs_dim = int(sd["data"]["obs_dim"])
    loss = sd["loss"]
    actor = make_actor(obs_dim, cfg.action_low, cfg.action_high, cfg.hidden)
    actor.load_state_dict(_sub(loss, "actor_network_params."))
    out = RunModels(run_dir=run_dir, path=path, step=int(sd["step"]), method=str(sd["method"]), seed=int(cfg.seed),
                    config=cfg, obs_dim=obs_dim, actor=_frozen(actor))  # fmt: skip
    if not METHODS[out.method].has_critic:
        return out
    act_dim = len(cfg.action_low)
    value = make_value(obs_dim, cfg.hidden)
    value.load_state_dict(_sub(loss, "value_network_params."))
    out.value = _frozen(value)
    for name, attr in (("qvalue_network_params.", "qvalues"), ("target_qvalue_network_params.", "target_qvalues")):
        stacked = _sub(loss, name)
        nets = []
        for i in range(int(cfg.num_qvalue_nets)):
            q = make_qvalue(obs_dim, act_dim, cfg.hidden)
            q.load_state_dict({k: v[i] for k, v in stacked.items()})
            nets.append(_frozen(q))
        setattr(out, attr, nets)
    return out


# ---------------------------------------------------------------------------------------- weights


def actor_weights(adv: Tensorish, beta: float, max_weight: float = MAX_WEIGHT) -> torch.Tensor:
    """The actor's advantage weights ``min(exp(beta * A), max_weight)``."""
    return torch.exp(float(beta) * _t(adv)).clamp_max(float(max_weight))


def ess(weights: Tensorish) -> float:
    """Effective sample size of weights as a share of their number: ``(sum w)^2 / (n sum w^2)`` in
    (0, 1]; 1 for uniform weights, 1/n for a single non-zero weight."""
    w = torch.as_tensor(np.asarray(weights) if not isinstance(weights, torch.Tensor) else weights).double()
    w = w.reshape(-1)
    if w.numel() == 0 or not bool((w >= 0).all()) or float(w.sum()) <= 0:
        raise ValueError("ess needs a non-empty set of non-negative weights with a positive sum")
    return float(w.sum() ** 2 / (w.numel() * (w**2).sum()))


# ---------------------------------------------------------------------------------------- neighbours


def nearest_neighbours(obs: Tensorish, k: int = 10, sample: int | None = 1000, seed: int = 0):
    """``(rows, idx, dist)``: for ``sample`` random rows of ``obs`` (all rows if ``None`` or more), the
    indices ``idx [S, k]`` and Euclidean distances ``dist [S, k]`` of their k nearest rows of ``obs``
    (the row itself included, at distance 0), by exact brute force (``torch.cdist`` in chunks; not
    scipy's cKDTree, which crashes in processes that flush denormals to zero, as the recipes do)."""
    x = torch.as_tensor(np.asarray(obs.detach().cpu() if isinstance(obs, torch.Tensor) else obs, dtype=np.float64))
    n = x.shape[0]
    if not 1 <= int(k) <= n:
        raise ValueError(f"k={k} must be in 1..{n} (the number of states)")
    rng = np.random.default_rng(seed)
    rows = np.arange(n) if sample is None or int(sample) >= n else np.sort(rng.choice(n, int(sample), replace=False))
    dist, idx = [], []
    for lo in range(0, len(rows), 256):
        q = x[torch.as_tensor(rows[lo:lo + 256])]
        d2 = ((q * q).sum(1, keepdim=True) - 2 * q @ x.T + (x * x).sum(1)[None]).clamp_min(0.0)
        d2[torch.arange(len(q)), torch.as_tensor(rows[lo:lo + 256])] = -1.0  # the row itself comes first
        val, ind = torch.topk(d2, int(k), dim=1, largest=False)
        dist.append(val.clamp_min(0.0).sqrt())
        idx.append(ind)
    return rows, torch.cat(idx).numpy(), torch.cat(dist).numpy()


@dataclass
class NeighbourSpread:
    """``spread``: mean over the sampled rows of the std (ddof 0) of A among each row's k nearest
    states; ``global_std``: std (ddof 0) of A over all rows; ``radius``: median distance to the k-th
    neighbour (observation units); ``per_row``: the sampled rows' stds."""

    spread: float
    global_std: float
    radius: float
    k: int
    per_row: np.ndarray = field(repr=False)

    @property
    def ratio(self) -> float:
        return self.spread / self.global_std if self.global_std > 0 else float("nan")


def neighbour_spread(obs: Tensorish | None, adv: Tensorish, k: int = 10, sample: int | None = 1000, seed: int = 0,
                     neighbours=None) -> NeighbourSpread:  # fmt: skip
    """Spread of A among similar states (see :class:`NeighbourSpread`).  ``neighbours``: the output
    of :func:`nearest_neighbours` on the same rows, to reuse one search for several runs (``obs`` is
    then not read)."""
    a = np.asarray(adv.detach().cpu() if isinstance(adv, torch.Tensor) else adv, dtype=np.float64).reshape(-1)
    if neighbours is None:
        neighbours = nearest_neighbours(obs, k, sample, seed)
    _, idx, dist = neighbours
    per_row = a[idx].std(axis=1)
    radius = float(np.median(dist[:, -1]))
    return NeighbourSpread(spread=float(per_row.mean()), global_std=float(a.std()), radius=radius,
                           k=int(idx.shape[1]), per_row=per_row)  # fmt: skip


# ---------------------------------------------------------------------------------------- action contrast


def near_obstacle(obs: Tensorish, threshold: float = 0.1, lidar_bins: int | None = None) -> torch.Tensor:
    """Bool ``[N]``: rows whose nearest LiDAR sector (``obs[:, :lidar_bins]``, range / 5 m) is below
    ``threshold`` (0.1 = 0.5 m).  ``lidar_bins`` defaults to the observation width minus 4."""
    obs = _t(obs)
    b = obs.shape[-1] - 4 if lidar_bins is None else int(lidar_bins)
    return obs[:, :b].amin(-1) < float(threshold)


def offsets(max_dv: float = 0.1, max_dw: float = 0.6, nv: int = 5, nw: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric offset grids ``linspace(-max, max, n)`` in v [m/s] and w [rad/s] (odd n: 0 included)."""
    if nv % 2 == 0 or nw % 2 == 0:
        raise ValueError(f"nv={nv}, nw={nw} must be odd so that the grid holds the data action (offset 0)")
    return np.linspace(-max_dv, max_dv, nv), np.linspace(-max_dw, max_dw, nw)


@dataclass
class ActionContrast:
    """min Q over a grid of actions around each state's data action.

    ``q [N, nv, nw]``, ``actions [N, nv, nw, 2]`` (clipped to the bounds); ``data_cell``: the grid
    index of offset (0, 0); ``best [N, 2]``: the argmax cell (the data cell when no cell is strictly
    better); ``moved [N]``: the best cell is not the data cell; ``span [N]`` = max - min of Q over the
    grid; ``gap [N]`` = Q(best) - Q(data) >= 0.
    """

    q: torch.Tensor
    actions: torch.Tensor
    data_cell: tuple[int, int]
    best: torch.Tensor
    moved: torch.Tensor
    span: torch.Tensor
    gap: torch.Tensor

    def summary(self) -> dict[str, float]:
        n = int(self.q.shape[0])
        if n == 0:
            return {"n": 0, "median_span": float("nan"), "share_moved": float("nan"), "median_gap": float("nan")}
        return {"n": n, "median_span": float(self.span.median()), "share_moved": float(self.moved.float().mean()),
                "median_gap": float(self.gap.median())}  # fmt: skip


@torch.no_grad()
def action_contrast(q_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], obs: Tensorish, actions: Tensorish,
                    dv: Sequence[float], dw: Sequence[float], low: Sequence[float], high: Sequence[float]
                    ) -> ActionContrast:  # fmt: skip
    """Evaluate ``q_fn(obs, action) -> [M]`` at ``clip(a_data(s) + (dv_i, dw_j), low, high)`` for every
    state and offset pair; ``dv`` and ``dw`` must each contain 0 (the data action's cell)."""
    obs, actions = _t(obs), _t(actions)
    dv_t, dw_t = _t(dv).reshape(-1), _t(dw).reshape(-1)
    zi, zj = torch.nonzero(dv_t == 0).reshape(-1), torch.nonzero(dw_t == 0).reshape(-1)
    if zi.numel() != 1 or zj.numel() != 1:
        raise ValueError("dv and dw must each contain the offset 0 once (the data action's cell); use offsets()")
    n, nv, nw = obs.shape[0], dv_t.numel(), dw_t.numel()
    off = torch.stack(torch.meshgrid(dv_t, dw_t, indexing="ij"), -1)  # [nv, nw, 2]
    grid = torch.clamp(actions[:, None, None, :] + off, _t(low), _t(high))  # [N, nv, nw, 2]
    flat_obs = obs[:, None, :].expand(n, nv * nw, obs.shape[-1]).reshape(-1, obs.shape[-1])
    q = _chunked(lambda o, a: _t(q_fn(o, a)).reshape(-1), flat_obs, grid.reshape(-1, 2)).reshape(n, nv, nw)
    i0, j0 = int(zi), int(zj)
    q_data = q[:, i0, j0]
    q_flat = q.reshape(n, -1)
    q_best, arg = q_flat.max(1)
    moved = q_best > q_data
    cell = torch.stack([arg // nw, arg % nw], -1)
    cell[~moved] = torch.tensor([i0, j0])
    span, gap = q_flat.amax(1) - q_flat.amin(1), torch.where(moved, q_best - q_data, 0.0)
    return ActionContrast(q=q, actions=grid, data_cell=(i0, j0), best=cell, moved=moved, span=span, gap=gap)


# ---------------------------------------------------------------------------------------- policy distance


def policy_distance(pi_a: Callable, pi_b: Callable, obs: Tensorish, low: Sequence[float], high: Sequence[float]
                    ) -> float:  # fmt: skip
    """Mean over states of ``||(pi_a(s) - pi_b(s)) / (high - low)||_2`` (callables ``obs -> action``,
    e.g. :func:`deterministic` of an actor): 0 for identical policies, 1 = one full action range."""
    obs = _t(obs)
    span = _t(high) - _t(low)
    d = (_t(pi_a(obs)) - _t(pi_b(obs))) / span
    return float(d.norm(dim=-1).mean())


def policy_distances(policies: Mapping[str, Mapping[int, Callable]], obs: Tensorish, low, high,
                     reference: str = "bc") -> dict[str, dict[str, float]]:  # fmt: skip
    """Every policy group against ``reference`` on ``obs``: ``{label: {"same_seed", "cross_seed",
    "pairs_same", "pairs_cross"}}`` (mean :func:`policy_distance` over pairs (label seed i,
    reference seed j) with i == j, resp. i != j), and for ``reference`` itself ``{"seed_spread",
    "pairs"}``: the mean over its seed pairs i < j.  Same-seed pairs share the actor's initialisation
    (``torch.manual_seed(seed)`` before it is built)."""
    if reference not in policies:
        raise ValueError(f"no {reference!r} policies to compare with (have {sorted(policies)})")
    obs = _t(obs)
    acts = {lab: {s: _t(pi(obs)) for s, pi in group.items()} for lab, group in policies.items()}
    span = _t(high) - _t(low)

    def dist(a, b):
        return float(((a - b) / span).norm(dim=-1).mean())

    ref = acts[reference]
    out: dict[str, dict[str, float]] = {}
    pairs = [(i, j) for i, j in itertools.combinations(sorted(ref), 2)]
    spread = float(np.mean([dist(ref[i], ref[j]) for i, j in pairs])) if pairs else float("nan")
    out[reference] = {"seed_spread": spread, "pairs": len(pairs)}
    for lab, group in acts.items():
        if lab == reference:
            continue
        same = [dist(a, ref[s]) for s, a in group.items() if s in ref]
        cross = [dist(a, ref[t]) for s, a in group.items() for t in ref if t != s]
        out[lab] = {"same_seed": float(np.mean(same)) if same else float("nan"), "pairs_same": len(same),
                    "cross_seed": float(np.mean(cross)) if cross else float("nan"), "pairs_cross": len(cross)}
    return out


# ---------------------------------------------------------------------------------------- observations


def make_sim(scenario="SEnv1", robot="turtlebot", num_envs: int = 1024, lidar_bins: int = 36, seed: int = 0):
    """A :class:`~fanav_trl.sim.env.NavSim` used only as an observation builder (no episode runs)."""
    from fanav_trl.sim.env import NavSim

    return NavSim(scenario, robot, num_envs=num_envs, seed=seed, lidar_bins=lidar_bins)


def observations_at(sim, poses: np.ndarray, goals: np.ndarray, vel: np.ndarray | None = None) -> np.ndarray:
    """Observations ``[N, D]`` float32 of robots at ``poses (N, 3)`` (x [m], y [m], theta [rad]) with
    goals ``(N, 2)`` m and last commands ``vel (N, 2)`` (v [m/s], w [rad/s]; default 0), built by the
    simulator itself: its LiDAR (``rayTestBatch``, chunked) and :meth:`NavSim._observe`, in batches of
    ``sim.num_envs`` poses.  The sim's own state is restored afterwards."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    n = poses.shape[0]
    goals = np.broadcast_to(np.asarray(goals, dtype=np.float64), (n, 2))
    vel = np.zeros((n, 2)) if vel is None else np.broadcast_to(np.asarray(vel, dtype=np.float64), (n, 2))
    m = sim.num_envs
    out = np.empty((n, sim.obs_dim), dtype=np.float32)
    saved = (sim.pose, sim.goal_xy, sim.vel)
    try:
        for s in range(0, n, m):
            e = min(s + m, n)
            k = e - s
            pose, goal, v = np.repeat(poses[s : s + 1], m, 0), np.repeat(goals[s : s + 1], m, 0), np.zeros((m, 2))
            pose[:k], goal[:k], v[:k] = poses[s:e], goals[s:e], vel[s:e]
            scan = np.full((m, sim.lidar.beams), sim.lidar.max_range, dtype=np.float32)
            scan[:k] = sim.lidar.cast(pose[:k])
            sim.pose, sim.goal_xy, sim.vel = pose, goal, v
            out[s:e] = sim._observe(scan)["observation"][:k]
    finally:
        sim.pose, sim.goal_xy, sim.vel = saved
    return out


def sample_states(scenario="SEnv3", n: int = 1024, seed: int = 0, robot="turtlebot", lidar_bins: int = 36
                  ) -> np.ndarray:  # fmt: skip
    """Observations at ``n`` random task states of a room: start pose and goal of
    :meth:`NavSim.sample_task` (free, reachable, uniform heading), last command uniform over the
    robot's (v, w) range."""
    sim = make_sim(scenario, robot, num_envs=min(int(n), 1024), lidar_bins=lidar_bins, seed=seed)
    try:
        tasks = [sim.sample_task() for _ in range(int(n))]
        poses = np.array([[t.sx, t.sy, t.syaw] for t in tasks])
        goals = np.array([[t.gx, t.gy] for t in tasks])
        rng = np.random.default_rng(seed + 1)
        rob = sim.robot
        vel = np.stack([rng.uniform(rob.v_min, rob.v_max, n), rng.uniform(-rob.w_max, rob.w_max, n)], 1)
        return observations_at(sim, poses, goals, vel)
    finally:
        sim.close()


class _Recorder:
    """Wraps a policy for the Evaluator and keeps the observations it is called on (running robots only)."""

    def __init__(self, policy):
        self.policy = policy
        self.obs_dim = (getattr(policy, "fanav_config", None) or {}).get("obs_dim")
        self.seen: list[torch.Tensor] = []

    def __call__(self, td):
        self.seen.append(td.get(OBSERVATION).detach().cpu().clone())
        return self.policy(td)


def rollout_states(policy, scenario="SEnv3", n_tasks: int | None = None, max_steps: int | None = None,
                   robot="turtlebot", lidar_bins: int = 36) -> tuple[np.ndarray, dict[str, float]]:  # fmt: skip
    """Observations visited by ``policy`` (an actor; deterministic action) on the first ``n_tasks``
    validation tasks of a room (all if ``None``), through :class:`fanav_trl.evaluate.Evaluator` (one
    batched rollout; a robot's states up to its episode's end).  Returns ``(obs [M, D], rates)`` with
    the rollout's SR / CR / TR in %."""
    from fanav_trl.evaluate import Evaluator
    from fanav_trl.sim.scenario import load_scenario

    sc = load_scenario(scenario) if not hasattr(scenario, "validation") else scenario
    n = len(sc.validation) if n_tasks is None else min(int(n_tasks), len(sc.validation))
    ev = Evaluator(scenarios=[sc], trials=1, tasks=n, robot=robot, max_steps=max_steps, split="validation",
                   keep_trajectories=False, lidar_bins=lidar_bins)  # fmt: skip
    rec = _Recorder(policy)
    res = ev(rec)
    rates = {k: v[0] for k, v in res.rates[sc.name].items()}
    return torch.cat(rec.seen, 0).numpy(), rates


# ---------------------------------------------------------------------------------------- value map


@dataclass
class ValueMap:
    """V over a room: ``values [ny, nx]`` at cell centres ``xs [nx]``, ``ys [ny]`` (m), NaN where masked."""

    xs: np.ndarray
    ys: np.ndarray
    values: np.ndarray
    goal: tuple[float, float]
    resolution: float

    @property
    def extent(self) -> tuple[float, float, float, float]:
        h = self.resolution / 2
        return (float(self.xs[0] - h), float(self.xs[-1] + h), float(self.ys[0] - h), float(self.ys[-1] + h))


def value_map(v_fn, scenario="SEnv1", goal: Sequence[float] = (5.0, 5.0), *, resolution: float = 0.1,
              robot="turtlebot", clearance: float | None = None, lidar_bins: int = 36, chunk: int = 1024):  # fmt: skip
    """V(x, y) on a grid of ``resolution`` m over the room for a fixed ``goal`` (m), the robot heading
    at the goal, v = w = 0.  Observations come from the simulator (:func:`observations_at`); cells
    whose centre is closer than ``clearance`` (default: the robot radius, i.e. the robot's disc would
    overlap an obstacle) to an obstacle are NaN and cost no LiDAR rays.

    ``v_fn``: a callable ``obs [M, D] -> V [M]`` (returns one :class:`ValueMap`), or a mapping
    ``name -> callable`` (returns ``{name: ValueMap}``, one observation build for all).
    """
    from fanav_trl.sim.scenario import load_robot, load_scenario

    sc = load_scenario(scenario) if not hasattr(scenario, "signed_distance") else scenario
    rob = load_robot(robot) if not hasattr(robot, "radius") else robot
    res = float(resolution)
    if not res > 0:
        raise ValueError(f"resolution must be > 0 m (got {resolution})")
    nx, ny = int(math.floor(sc.width / res + 1e-9)), int(math.floor(sc.height / res + 1e-9))
    if nx < 1 or ny < 1:
        raise ValueError(f"resolution {res} m is coarser than the {sc.width} x {sc.height} m room")
    xs, ys = (np.arange(nx) + 0.5) * res, (np.arange(ny) + 0.5) * res
    gx, gy = float(goal[0]), float(goal[1])
    X, Y = np.meshgrid(xs, ys)  # [ny, nx]
    xy = np.stack([X.ravel(), Y.ravel()], 1)
    free = sc.signed_distance(xy) >= (rob.radius if clearance is None else float(clearance))
    fns = dict(v_fn) if isinstance(v_fn, Mapping) else {"V": v_fn}
    vals = {k: np.full(nx * ny, np.nan) for k in fns}
    if free.any():
        pts = xy[free]
        poses = np.concatenate([pts, np.arctan2(gy - pts[:, 1], gx - pts[:, 0])[:, None]], 1)
        sim = make_sim(sc, rob, num_envs=min(int(chunk), len(pts)), lidar_bins=lidar_bins)
        try:
            obs = torch.from_numpy(observations_at(sim, poses, np.array([gx, gy])))
        finally:
            sim.close()
        for k, fn in fns.items():
            vals[k][free] = np.asarray(_t(fn(obs)).reshape(-1).detach().cpu(), dtype=np.float64)
    maps = {k: ValueMap(xs=xs, ys=ys, values=v.reshape(ny, nx), goal=(gx, gy), resolution=res) for k, v in vals.items()}
    return maps if isinstance(v_fn, Mapping) else maps["V"]


def save_value_maps(path: str | os.PathLike, scenario, maps: Mapping[str, ValueMap], *, title: str | None = None,
                    panel_size: float = 4.2, dpi: int = 120, shared_scale: bool = True) -> Path:  # fmt: skip
    """Draw value maps side by side over the room (obstacles by :func:`fanav_trl.plots.draw_room`, goal
    star, masked cells blank), one colour scale for all panels unless ``shared_scale=False``."""
    from fanav_trl.plots import draw_room, plt
    from fanav_trl.sim.scenario import load_scenario

    if not maps:
        raise ValueError("save_value_maps needs at least one map")
    sc = load_scenario(scenario) if not hasattr(scenario, "signed_distance") else scenario
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    finite = [m.values[np.isfinite(m.values)] for m in maps.values()]
    allv = np.concatenate([f for f in finite if f.size] or [np.zeros(1)])
    vmin, vmax = float(allv.min()), float(allv.max())
    k = len(maps)
    aspect = sc.height / sc.width
    fig, axes = plt.subplots(1, k, figsize=(panel_size * k + 0.8, panel_size * aspect + 0.5), squeeze=False,
                             layout="constrained")
    im = None
    for ax, (name, m) in zip(axes[0], maps.items()):
        draw_room(ax, sc, title=str(name))
        kw = {"vmin": vmin, "vmax": vmax} if shared_scale else {}
        im = ax.imshow(m.values, origin="lower", extent=m.extent, cmap="viridis", interpolation="nearest", zorder=1,
                       **kw)  # fmt: skip
        ax.plot([m.goal[0]], [m.goal[1]], "*", color="tab:red", ms=12, mec="white", zorder=5)
        if not shared_scale:
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    if shared_scale and im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.9, label="V(s)")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
