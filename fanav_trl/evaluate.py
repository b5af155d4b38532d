"""Evaluator: fixed task sets, success / collision / timeout rates in the paper's shape.

``Evaluator(scenarios=["SEnv1", "SEnv2", "SEnv3"], trials=3, tasks=50)`` runs a policy (any
TensorDictModule reading ``"observation"`` and writing ``"action"``) with its deterministic action
on every task of every trial of each room, all tasks of a room in one batched
:class:`~fanav_trl.sim.env.NavEnv` rollout.  Episode outcomes are counted at each robot's first
``done``; an episode still running after ``max_steps`` is a timeout.

Rates follow the paper's Table III:

* per trial: SR / CR / TR = 100 * (share of its tasks that succeed / collide / time out);
* per room: mean and *population* std over its trials (94, 92, 96 -> 94.00 +- 1.63);
* ``Overall``: the mean of the rooms' means, with the mean of the rooms' stds as its +-
  (BC SR: (93.33 + 84.67 + 68.67) / 3 = 82.22, +- (1.89 + 3.77 + 6.18) / 3 = 3.95).

Finished robots cost nothing (``skip_finished=True``): after a robot's first ``done`` the policy is
not run on it, it gets the zero command and no LiDAR rays are cast for it (rays are ~85% of a step's
cost); the running robots' episodes are bit-identical either way.

Also here: :func:`find_checkpoints` (an actor ``.pt`` or a run folder's ``actor.pt`` /
``seed_*/actor.pt``), :func:`load_policy`, :func:`evaluate_checkpoints` (optionally in processes),
:func:`evaluate_cached` (the same, each result kept beside its actor file and reused by an identical
later call), and the paper-shaped tables (:func:`write_table`, :func:`read_table`, :func:`format_table`).
The rate arithmetic (:func:`room_rates`, :func:`overall`), bootstrap intervals and paired differences
live in :mod:`fanav_trl.stats`; the comparison's tables are built in :mod:`fanav_trl.report`.

Example::

    >>> from fanav_trl import Evaluator, PlannerExpert
    >>> ev = Evaluator(scenarios=["SEnv1"], trials=1, tasks=5)
    >>> res = ev(PlannerExpert("SEnv1"))  # doctest: +SKIP
    >>> res.rates["SEnv1"]["SR"]          # doctest: +SKIP
    (100.0, 0.0)
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from fanav_trl.files import atomic_write
from fanav_trl.sim.scenario import Scenario, ScenarioError, Task, load_robot, load_scenario
from fanav_trl.stats import METRICS, overall, room_rates

__all__ = [
    "cache_file",
    "Evaluator",
    "EvalResult",
    "room_rates",
    "overall",
    "format_table",
    "read_table",
    "write_table",
    "check_observation_layout",
    "outcome_names",
    "find_checkpoints",
    "load_policy",
    "evaluate_checkpoints",
    "evaluate_cached",
]

@dataclass
class EvalResult:
    """Per-episode outcomes and per-room rates of one policy."""

    episodes: dict[str, TensorDict]  # room -> TensorDict [trials, tasks]
    rates: dict[str, dict[str, tuple[float, float]]]  # room or "Overall" -> metric -> (mean, std)
    trajectories: dict[str, list[np.ndarray]] = field(default_factory=dict)  # room -> [T_i, 3] poses
    tasks: dict[str, list] = field(default_factory=dict)  # room -> Task per episode (trial-major order)
    seconds: dict[str, float] = field(default_factory=dict)  # room -> wall time of its rollout (s)

    def outcomes(self, room: str) -> list[str]:
        """``"success"`` / ``"collision"`` / ``"timeout"`` per episode of ``room`` (trial-major order)."""
        return outcome_names(self.episodes[room])

    def to_json(self, trajectories: bool = False) -> dict:
        """Plain JSON data: rates, every episode's columns, the tasks, the rollout times and, with
        ``trajectories=True``, every path's (x, y) in metres rounded to 0.1 mm.  :meth:`from_json`
        reads it back."""
        per_episode = {
            room: {k: td.get(k).tolist() for k in td.keys()} for room, td in self.episodes.items()
        }
        tasks = {room: [t.as_list() for t in ts] for room, ts in self.tasks.items()}
        out = {"rates": self.rates, "episodes": per_episode, "tasks": tasks, "seconds": self.seconds}
        if trajectories:
            out["trajectories"] = {room: [np.round(t[:, :2], 4).tolist() for t in ts]
                                   for room, ts in self.trajectories.items()}
        return out

    @classmethod
    def from_json(cls, data: dict) -> EvalResult:
        """The result :meth:`to_json` wrote, episode columns bit-identical (bool, int64, float64);
        trajectories, where it holds them, as ``[T, 2]`` x, y."""
        try:
            episodes = {}
            for room, cols in data["episodes"].items():
                tens = {k: torch.as_tensor(np.asarray(v)) for k, v in cols.items()}  # bool, int64, float64
                episodes[room] = TensorDict(tens, batch_size=next(iter(tens.values())).shape[:2])
            rates = {r: {m: tuple(v) for m, v in per.items()} for r, per in data["rates"].items()}
        except (KeyError, AttributeError, TypeError) as e:
            raise ValueError(f"not an EvalResult.to_json() mapping ({e!r}); pass what to_json() wrote") from None
        trajs = {r: [np.asarray(t, dtype=float).reshape(-1, 2) for t in ts]
                 for r, ts in data.get("trajectories", {}).items()}
        tasks = {r: [Task(*t) for t in ts] for r, ts in data.get("tasks", {}).items()}
        return cls(episodes=episodes, rates=rates, trajectories=trajs, tasks=tasks, seconds=data.get("seconds", {}))

    def save(self, folder: str | Path, name: str = "eval") -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{name}.json").write_text(json.dumps(self.to_json(), indent=1))
        with open(folder / f"{name}_rates.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["room", "metric", "mean", "std"])
            for room, r in self.rates.items():
                for m in METRICS:
                    w.writerow([room, m, f"{r[m][0]:.2f}", f"{r[m][1]:.2f}"])


class Evaluator:
    """Evaluate a policy on fixed task sets of one or more rooms.

    Args:
        scenarios: room names, files or :class:`Scenario` objects (procedural rooms); each must hold
            ``trials`` evaluation trials of at least
            ``tasks`` tasks (or a validation set of ``trials * tasks`` tasks when
            ``split="validation"``).
        trials: number of evaluation trials per room (the paper: 3).
        tasks: tasks per trial (the paper: 50).
        robot: robot profile name or file.
        max_steps: episode step limit (default: the robot profile's, 200).
        split: ``"trials"`` (the evaluation trials, run once per final policy) or
            ``"validation"`` (the disjoint validation tasks, for any model selection).
        keep_trajectories: keep every episode's (x, y, theta) poses for plotting.
        seed: env seed (the task sets are fixed; the seed only matters for stochastic parts).
        lidar_bins: LiDAR sectors of the env's ``"observation"`` (``D = lidar_bins + 4``); a policy
            of another size is refused by :func:`check_observation_layout`.
        check_reachable: refuse tasks whose goal the robot's planner grid cannot reach (``False``: run
            them; a larger platform than the one the task sets were drawn for may not fit every passage).
        skip_finished: after a robot's episode ended, do not run the policy on it, give it the zero
            command and cast no LiDAR for it (its later data are never read).  This only saves time:
            the running robots' episodes are bit-identical either way (tested).
    """

    def __init__(
        self,
        scenarios: Iterable[str] = ("SEnv1", "SEnv2", "SEnv3"),
        trials: int = 3,
        tasks: int = 50,
        robot: str = "turtlebot",
        max_steps: int | None = None,
        split: str = "trials",
        keep_trajectories: bool = True,
        seed: int = 0,
        device: str | torch.device = "cpu",
        lidar_bins: int = 36,
        skip_finished: bool = True,
        check_reachable: bool = True,
    ):
        if split not in ("trials", "validation"):
            raise ValueError(f"split must be 'trials' or 'validation', got {split!r}")
        if trials < 1 or tasks < 1:
            raise ValueError(f"trials and tasks must be >= 1, got trials={trials}, tasks={tasks}")
        self.robot = load_robot(robot)
        self.scenarios = [s if isinstance(s, Scenario) else load_scenario(s) for s in scenarios]
        self.trials, self.tasks, self.split = trials, tasks, split
        self.max_steps = int(max_steps or self.robot.max_steps)
        self.keep_trajectories = keep_trajectories
        self.seed, self.device = seed, torch.device(device)
        self.lidar_bins, self.skip_finished = int(lidar_bins), bool(skip_finished)
        self.check_reachable = bool(check_reachable)
        self._task_lists = {sc.name: self._tasks_of(sc) for sc in self.scenarios}

    def _tasks_of(self, sc) -> list:
        if self.split == "validation":
            need = self.trials * self.tasks
            if len(sc.validation) < need:
                raise ScenarioError(
                    f"{sc.path}: validation set has {len(sc.validation)} tasks, the evaluator needs "
                    f"{need} (trials x tasks); lower trials/tasks"
                )
            return list(sc.validation[:need])
        if len(sc.trials) < self.trials or any(len(t) < self.tasks for t in sc.trials[: self.trials]):
            raise ScenarioError(
                f"{sc.path}: has {len(sc.trials)} trials of {[len(t) for t in sc.trials]} tasks, the "
                f"evaluator needs {self.trials} x {self.tasks}; lower trials/tasks"
            )
        return [t for trial in sc.trials[: self.trials] for t in trial[: self.tasks]]

    def make_env(self, scenario):
        from fanav_trl.sim.env import NavEnv

        return NavEnv(
            scenario=scenario,
            robot=self.robot,
            num_envs=len(self._task_lists[scenario.name]),
            tasks=self._task_lists[scenario.name],
            seed=self.seed,
            device=self.device,
            lidar_bins=self.lidar_bins,
            check_reachable=self.check_reachable,
        )

    def tasks_of(self, room: str) -> list:
        """The tasks the evaluator runs in ``room`` (trial-major: trial 0's tasks, then trial 1's...)."""
        if room not in self._task_lists:
            raise KeyError(f"room {room!r} is not one of this evaluator's {list(self._task_lists)}")
        return list(self._task_lists[room])

    @torch.no_grad()
    def run_room(self, policy, scenario, env=None):
        """Roll ``policy`` out on every task of one room in one batch; returns (episodes, trajs)."""
        own_env = env is None
        env = env if env is not None else self.make_env(scenario)
        try:
            return self._rollout(policy, env)
        finally:
            if own_env:
                env.close()

    def _rollout(self, policy, env):
        n = env.batch_size[0]
        check_observation_layout(policy, env)
        active = torch.ones(n, dtype=torch.bool)
        success = torch.zeros(n, dtype=torch.bool)
        collision = torch.zeros(n, dtype=torch.bool)
        steps = torch.zeros(n, dtype=torch.int64)
        path_len = torch.zeros(n, dtype=torch.float64)
        min_clear = torch.full((n,), math.inf, dtype=torch.float64)
        radius = self.robot.radius
        sim = getattr(env, "sim", None)
        masked = _ActiveLidar(sim.lidar, n) if (self.skip_finished and sim is not None) else None
        if masked is not None:
            sim.lidar = masked
        try:
            td = env.reset()
            poses = [td["pose"].double().cpu().numpy()]
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                for _ in range(self.max_steps):
                    if self.skip_finished and not bool(active.all()):
                        idx = active.nonzero().squeeze(-1).to(td.device)
                        sub = policy(td[idx])
                        act = sub["action"]
                        full = torch.zeros((n, *act.shape[1:]), dtype=act.dtype, device=act.device)
                        full[idx] = act
                        td.set("action", full)
                    else:
                        td = policy(td)
                    if masked is not None:
                        masked.active = active.numpy().copy()
                    td = env.step(td)
                    nxt = td["next"]
                    done = nxt["done"].reshape(n).cpu()
                    succ = nxt["success"].reshape(n).cpu()
                    coll = nxt["collision"].reshape(n).cpu()
                    new_pose = nxt["pose"].double().cpu()
                    step_len = (new_pose[:, :2] - torch.as_tensor(poses[-1][:, :2])).norm(dim=-1)
                    path_len += torch.where(active, step_len, 0.0)
                    clear = nxt["scan"].double().cpu().amin(-1) - radius
                    min_clear = torch.where(active, torch.minimum(min_clear, clear), min_clear)
                    steps += active.long()
                    success |= active & succ
                    collision |= active & coll & ~succ
                    poses.append(new_pose.numpy())
                    active &= ~done
                    if not active.any():
                        break
                    td = step_mdp(td)
        finally:
            if masked is not None:
                sim.lidar = masked.lidar
        traj_all = np.stack(poses, 0)  # [T+1, n, 3]
        trajs = [traj_all[: int(steps[i]) + 1, i] for i in range(n)] if self.keep_trajectories else []
        shape = (self.trials, self.tasks)
        episodes = TensorDict(
            {
                "success": success.reshape(shape),
                "collision": collision.reshape(shape),
                "timeout": (~(success | collision)).reshape(shape),
                "steps": steps.reshape(shape),
                "path_length": path_len.reshape(shape),
                "min_clearance": min_clear.reshape(shape),
            },
            batch_size=shape,
        )
        return episodes, trajs

    def __call__(self, policy) -> EvalResult:
        episodes, rates, trajectories, tasks, seconds = {}, {}, {}, {}, {}
        for sc in self.scenarios:
            t0 = time.perf_counter()
            ep, trajs = self.run_room(policy, sc)
            seconds[sc.name] = time.perf_counter() - t0
            episodes[sc.name] = ep
            rates[sc.name] = room_rates(ep["success"].numpy(), ep["collision"].numpy())
            trajectories[sc.name] = trajs
            tasks[sc.name] = self.tasks_of(sc.name)
        rates["Overall"] = overall([rates[sc.name] for sc in self.scenarios])
        return EvalResult(episodes=episodes, rates=rates, trajectories=trajectories, tasks=tasks,
                          seconds=seconds)


class _ActiveLidar:
    """Stand-in for an env's :class:`~fanav_trl.sim.lidar.Lidar` that casts rays only for the robots
    marked ``active`` (bool ``(n,)``) and repeats the last scan of the others.  The evaluator swaps
    it in for one rollout: a finished robot's scan is never read, and rays are the dominant cost
    (1080 per robot and step)."""

    def __init__(self, lidar, n: int):
        self.lidar, self.n = lidar, int(n)
        self.active: np.ndarray | None = None
        self._last: np.ndarray | None = None

    def __getattr__(self, name):  # everything else (beams, angles, ...) is the real LiDAR's
        return getattr(self.lidar, name)

    def cast(self, poses: np.ndarray) -> np.ndarray:
        poses = np.asarray(poses)
        if poses.shape[0] != self.n or self.active is None or self._last is None or self.active.all():
            out = self.lidar.cast(poses)
        else:
            out = self._last.copy()
            idx = np.flatnonzero(self.active)
            if idx.size:
                out[idx] = self.lidar.cast(poses[idx])
        if poses.shape[0] == self.n:
            self._last = out
        return out


def outcome_names(episodes: TensorDict) -> list[str]:
    """Per-episode outcome strings from an evaluator episode TensorDict (flattened, trial-major)."""
    s = episodes["success"].reshape(-1).numpy()
    c = episodes["collision"].reshape(-1).numpy()
    return ["success" if a else "collision" if b else "timeout" for a, b in zip(s, c)]


def check_observation_layout(policy, env) -> None:
    """Refuse a policy whose expected observation size differs from the env's, naming both."""
    expected = getattr(policy, "obs_dim", None)
    if expected is None:
        expected = (getattr(policy, "fanav_config", None) or {}).get("obs_dim")
    if expected is None:
        return
    have = env.observation_spec["observation"].shape[-1]
    if int(expected) != int(have):
        raise ValueError(
            f"policy expects observations of size {expected} but the env gives {have} "
            f"(lidar_bins={getattr(env, 'lidar_bins', '?')} + 4); evaluate with the env layout the "
            f"policy was trained on"
        )


# -- tables ----------------------------------------------------------------------------------
def read_table(path: str | Path) -> dict[str, dict[str, dict[str, tuple[float, float]]]]:
    """Read a table in the paper's CSV shape: method -> room/Overall -> metric -> (mean, std)."""
    out: dict = {}
    with open(path) as f:
        rows = list(csv.DictReader(f))
    if not rows or "method" not in rows[0] or "metric" not in rows[0]:
        raise ValueError(f"{path}: not a table of the paper's shape (columns method, metric, <room>_mean...)")
    rooms = [c[: -len("_mean")] for c in rows[0] if c.endswith("_mean")]
    for r in rows:
        m = out.setdefault(r["method"], {})
        for room in rooms:
            m.setdefault(room, {})[r["metric"]] = (float(r[f"{room}_mean"]), float(r[f"{room}_std"]))
    return out


def write_table(path: str | Path, table: dict[str, dict[str, dict[str, tuple[float, float]]]]) -> None:
    """Write method -> room -> metric -> (mean, std) in the paper's CSV shape."""
    rooms = list(next(iter(table.values())).keys())
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "metric"] + [f"{r}_{s}" for r in rooms for s in ("mean", "std")])
        for method, per_room in table.items():
            for m in METRICS:
                w.writerow([method, m] + [f"{per_room[r][m][i]:.2f}" for r in rooms for i in (0, 1)])


def format_table(table: dict[str, dict[str, dict[str, tuple[float, float]]]], title: str = "") -> str:
    """A Markdown table in the shape of the paper's Table III (rows methods, mean +- std)."""
    rooms = list(next(iter(table.values())).keys())
    head = "| method | " + " | ".join(f"{r} {m}" for r in rooms for m in METRICS) + " |"
    sep = "|---" * (1 + len(rooms) * len(METRICS)) + "|"
    lines = ([f"**{title}**", ""] if title else []) + [head, sep]
    for method, per_room in table.items():
        cells = [f"{per_room[r][m][0]:.2f} ± {per_room[r][m][1]:.2f}" for r in rooms for m in METRICS]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# -- checkpoints -----------------------------------------------------------------------------
def find_checkpoints(path: str | Path) -> list[Path]:
    """Actor files named by ``path``: a ``.pt`` file itself, or a run folder's final actors.

    A run folder holds ``actor.pt`` (one seed) and/or ``seed_*/actor.pt`` (several seeds, sorted by
    seed number).  An empty folder, a missing path or a non-``.pt`` file is refused with a hint.
    """
    path = Path(path)
    if path.is_file():
        if path.suffix != ".pt":
            raise ValueError(f"{path} is not an actor checkpoint (.pt); pass actor.pt or a run folder")
        return [path]
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; pass an actor .pt file or a run folder")
    found = [path / "actor.pt"] if (path / "actor.pt").is_file() else []

    def seed_no(p: Path) -> tuple[int, str]:
        tail = p.parent.name.split("_", 1)[-1]
        return (int(tail), "") if tail.isdigit() else (1 << 30, p.parent.name)

    found += sorted((p for p in path.glob("seed_*/actor.pt") if p.is_file()), key=seed_no)
    if not found:
        raise FileNotFoundError(
            f"run folder {path} holds no actor.pt nor seed_*/actor.pt; train it first (recipes/train.py) "
            f"or pass a checkpoint file"
        )
    return found


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """Load an actor checkpoint (``torch.load(weights_only=True)``) in eval mode; on another ``device``
    than the CPU it is wrapped in :class:`~fanav_trl.learn.device.OnDevice` (observations go to the
    device, actions come back to the env's CPU TensorDicts)."""
    from fanav_trl.learn.device import OnDevice, resolve_device
    from fanav_trl.learn.models import load_actor

    dev = resolve_device(device)
    actor = load_actor(path).eval()
    return actor if dev.type == "cpu" else OnDevice(actor, dev)


def _evaluate_file(path: str, kwargs: dict) -> EvalResult:
    torch.set_num_threads(1)
    return Evaluator(**kwargs)(load_policy(path))


def evaluate_checkpoints(paths: Sequence[str | Path], *, workers: int = 1, **evaluator_kwargs) -> list[EvalResult]:
    """Evaluate several actor files with one :class:`Evaluator` setting each; ``workers > 1`` runs
    them in that many spawned processes (worth it only when that many CPU cores are idle)."""
    paths = [str(p) for p in paths]
    if workers < 1:
        raise ValueError(f"workers={workers} must be >= 1")
    if workers == 1 or len(paths) < 2:
        return [_evaluate_file(p, evaluator_kwargs) for p in paths]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=min(workers, len(paths)), mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(_evaluate_file, paths, [evaluator_kwargs] * len(paths)))


def _cache_key(path: Path, kwargs: dict) -> str:
    content = hashlib.sha1(path.read_bytes()).hexdigest()
    raw = json.dumps({"sha1": content, "kw": kwargs}, sort_keys=True, default=str)
    return hashlib.sha1(raw.encode()).hexdigest()[:16]


def cache_file(path: str | Path, *, cache_dir: str | Path | None = None, content: dict | None = None,
               **evaluator_kwargs) -> Path:
    """Where :func:`evaluate_cached` keeps (or would keep) the result of ``path`` under these settings:
    beside the actor file, or in ``cache_dir``; ``content`` (e.g. the rooms' file contents) joins the key."""
    path = Path(path)
    if content is not None:
        evaluator_kwargs = {**evaluator_kwargs, "content": content}
    name = f"{path.stem}.eval_{_cache_key(path, evaluator_kwargs)}.json"
    return (Path(cache_dir) / name) if cache_dir is not None else path.with_name(name)


def evaluate_cached(paths: Sequence[str | Path], *, workers: int = 1, cache_dir: str | Path | None = None,
                    content: dict | None = None, trajectories: bool = True,
                    **evaluator_kwargs) -> list[EvalResult]:
    """:func:`evaluate_checkpoints` that keeps each result beside its actor file (or in ``cache_dir``).

    The result of ``<dir>/<stem>.pt`` goes to ``<dir>/<stem>.eval_<key>.json``
    (:meth:`EvalResult.to_json`, with trajectories unless ``trajectories=False``, written atomically);
    ``key`` hashes the file's bytes, the evaluator settings and ``content`` (anything else the result
    depends on, such as the rooms' file contents), so an identical later call reads it instead of
    evaluating (in any clone, on any machine: the key holds no path or time), and an actor with other
    weights or another setting evaluates afresh.
    Policies are evaluated ``workers`` at a time (one at a time by default), so a killed run keeps
    every finished evaluation.
    """
    paths = [Path(p) for p in paths]
    out: list[EvalResult | None] = [None] * len(paths)
    todo = []
    for i, p in enumerate(paths):
        cache = cache_file(p, cache_dir=cache_dir, content=content, **evaluator_kwargs)
        if cache.is_file():
            out[i] = EvalResult.from_json(json.loads(cache.read_text()))
        else:
            todo.append((i, p, cache))
    chunk = max(1, int(workers))
    for k in range(0, len(todo), chunk):
        part = todo[k:k + chunk]
        results = evaluate_checkpoints([p for _, p, _ in part], workers=workers, **evaluator_kwargs)
        for (i, _, cache), res in zip(part, results):
            text = json.dumps(res.to_json(trajectories=trajectories))
            cache.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(cache, lambda tmp, text=text: Path(tmp).write_text(text), durable=False)
            out[i] = res
    return out  # type: ignore[return-value]
