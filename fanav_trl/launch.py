"""Launchers: a list of independent pieces of work -> their results, here or as Ray tasks.

A *piece* is a plain function of picklable arguments that returns its result (a training stack's
:class:`~fanav_trl.learn.training.TrainResult` list, one policy's evaluation in one room).  The
driver gathers the results in the order of the pieces and writes every output file itself; the
only files a piece writes are a training run's own folder (config, logs, checkpoints, actors), each
checkpoint atomically, exactly as :func:`~fanav_trl.learn.training.train` does in one process.

* :class:`LocalLauncher` (``launcher=local``): the pieces in this process, one after another --
  today's behaviour (training stacks in one process, evaluation in ``workers`` spawned processes).
* :class:`RayLauncher` (``launcher=ray``, the ``distributed`` extra: ``pip install -e '.[distributed]'``):
  one Ray task per piece with ``num_cpus`` CPUs reserved for it.  ``address=""`` starts a local Ray
  (or reuses the one this process already started); ``address="host:6379"`` joins that cluster's head
  (``ray start --head`` there).  A piece whose worker dies (killed, node lost) is run again, up to
  ``max_retries`` times (Ray's ``max_retries``); an exception the piece raises is not retried (it would
  fail again) but re-raised in the driver as the piece raised it.  :meth:`Launcher.map` returns one
  result per piece, so a retried piece's result is counted once.  Workers run in the driver's working
  directory: on a cluster every node mounts the project (``data/``, ``runs/``) at the same path.

What runs as pieces (:func:`train_runs`, :func:`evaluate_all`, ``recipes/collect.py launcher=ray``):

* training: one piece per training stack (the IQL runs side by side, the BC runs, the FISOR-style
  runs, the DWBC runs, each method without a fused phase: the stacks
  :func:`~fanav_trl.learn.training.train_stack` forms, trained independently of each other, so
  splitting them changes no number) or, with ``stack=False``, one piece per run; a piece reserves
  ``num_threads`` CPUs and reads the dataset from its path.  A retried training piece resumes its
  runs from their last checkpoints.
* evaluation: one piece per policy x room (each room is its own batched rollout with the evaluator's
  fixed tasks and seed), merged into one :class:`~fanav_trl.evaluate.EvalResult` per policy with
  :func:`merge_rooms` -- the same numbers as one :class:`~fanav_trl.evaluate.Evaluator` call.
* collection: one piece per segment (:func:`fanav_trl.segments.simulate_segment`, submitted ahead with
  :meth:`Launcher.submit` by :class:`fanav_trl.segments.AheadSegments`), stored in order by the driver.

Example::

    >>> from fanav_trl.launch import LocalLauncher, make_launcher
    >>> LocalLauncher().map(pow, [(2, 3), (3, 2)])
    [8, 9]
    >>> make_launcher("local").name
    'local'
    >>> make_launcher("slurm")
    Traceback (most recent call last):
    ...
    ValueError: launcher='slurm': use local or ray
"""

from __future__ import annotations

import inspect
import os
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from fanav_trl.evaluate import EvalResult, Evaluator, evaluate_cached, evaluate_checkpoints, load_policy
from fanav_trl.learn.training import stack_groups
from fanav_trl.stats import overall

__all__ = [
    "Launcher",
    "LaunchError",
    "RaySettings",
    "LocalLauncher",
    "RayLauncher",
    "make_launcher",
    "check_ray_address",
    "stack_groups",
    "train_runs",
    "train_piece",
    "evaluate_room",
    "merge_rooms",
    "evaluate_all",
]

INSTALL_HINT = "install the distributed extra: pip install -e '.[distributed]'"


class LaunchError(RuntimeError):
    """A piece could not be run (its worker kept dying); the message is one line that names the fix."""


@dataclass
class RaySettings:
    """A recipe's ``ray.*`` settings (``launcher=ray``; :class:`RayLauncher`'s arguments)."""

    address: str = ""  # host:port of a Ray head to join; empty: start a local Ray
    num_cpus: int = 0  # a local Ray's CPUs; 0: all
    max_retries: int = 3  # runs of a piece whose worker died


class Launcher:
    """Maps pieces to results; subclasses say where the pieces run.  Use as a context manager."""

    name = "local"
    in_process = True  # the pieces run in this process (they may take loaded objects, not only paths)

    def map(self, fn: Callable, pieces: Sequence[tuple], *, num_cpus: float = 1,
            names: Sequence[str] | None = None) -> list:
        """``[fn(*args) for args in pieces]``, in the order of ``pieces`` (all submitted first; the rest
        cancelled when one fails)."""
        names = list(names) if names is not None else [f"{getattr(fn, '__name__', 'piece')} {i}"
                                                       for i in range(len(pieces))]
        handles = [self.submit(fn, args, num_cpus=num_cpus, name=n) for n, args in zip(names, pieces)]
        try:
            return [self.result(h) for h in handles]
        except BaseException:
            for h in handles:
                self.cancel(h)
            raise

    def submit(self, fn: Callable, args: tuple, *, num_cpus: float = 1, name: str | None = None):
        """Start ``fn(*args)`` (where the launcher runs pieces); returns a handle for :meth:`result`."""
        raise NotImplementedError

    def result(self, handle):
        """The submitted piece's result (waits for it); its exception if it raised."""
        raise NotImplementedError

    def cancel(self, handle) -> None:
        """Give up a submitted piece whose result is no longer wanted."""
        raise NotImplementedError

    def cpus(self) -> int:
        """CPUs the launcher runs pieces on (1 here: one piece at a time)."""
        return 1

    def largest_node_cpus(self) -> int:
        """The most CPUs one piece can reserve (the largest node's; here any number: pieces run in this process)."""
        return 1 << 30

    def close(self) -> None:
        """Release what the launcher started."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalLauncher(Launcher):
    """Every piece in this process, one after another (a submitted piece runs when its result is asked for)."""

    def submit(self, fn, args, *, num_cpus=1, name=None):
        return (fn, tuple(args))

    def result(self, handle):
        fn, args = handle
        return fn(*args)

    def cancel(self, handle) -> None:
        pass


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Refuse, in one line, a ``host:port`` (or ``ray://host:port``) where no TCP server answers within
    ``timeout`` seconds (``ray.init`` would wait minutes).  ``""`` and ``auto`` pass."""
    if address in ("", "auto", "local"):
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"ray.address={address!r}: expected host:port of a Ray head (e.g. 10.0.0.5:6379), "
                         f"or leave it empty to start a local Ray")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise ValueError(f"ray.address={address}: no Ray head answers there ({e.strerror or e}); start one with "
                         f"`ray start --head --port={port}` on {host}, or leave ray.address empty for a local "
                         f"Ray") from None


def _run_piece(cwd: str, flush_denormal: bool, num_cpus: float, fn, args):
    """A piece inside a Ray worker: the driver's working directory, its float mode and thread count (its
    environment variables come with the task's ``runtime_env``)."""
    if Path(cwd).is_dir():
        os.chdir(cwd)
    torch.set_flush_denormal(bool(flush_denormal))  # both ways: a reused worker may have run another piece
    if flush_denormal:
        from fanav_trl.learn.fused import retain_freed_memory

        retain_freed_memory()
    torch.set_num_threads(max(1, int(num_cpus)))
    return fn(*args)


class RayLauncher(Launcher):
    """Each piece as a Ray task (see the module doc).

    Args:
        address: ``""``: start a local Ray (``num_cpus`` CPUs; all when 0), or use the one this
            process has already initialised; ``host:port``: join that cluster (refused in one line
            when nothing answers there).
        num_cpus: CPUs of a local Ray (ignored when joining a cluster).
        max_retries: how often a piece whose worker died is run again.
        flush_denormal: the workers flush denormal floats to zero, as a driver that called
            ``torch.set_flush_denormal(True)`` does (the same numbers need the same float mode).
        env_vars: environment variables of the workers that run the pieces (Ray's ``runtime_env``), set
            before the worker imports anything: e.g. :data:`fanav_trl.kernels.PIN`, so that a worker
            computes with the driver's numeric kernels.
        init_kwargs: more keyword arguments of ``ray.init`` (e.g. ``log_to_driver=False``).
    """

    name = "ray"
    in_process = False

    def __init__(self, address: str = "", num_cpus: int = 0, max_retries: int = 3, flush_denormal: bool = False,
                 env_vars: dict | None = None, **init_kwargs):
        try:
            import ray
        except ImportError:
            raise ValueError(f"launcher=ray needs Ray: {INSTALL_HINT}") from None
        if max_retries < 0:
            raise ValueError(f"ray.max_retries={max_retries} must be >= 0")
        self.ray, self.max_retries, self.flush_denormal = ray, int(max_retries), bool(flush_denormal)
        self.env_vars = {str(k): str(v) for k, v in (env_vars or {}).items()}
        self.started = False
        check_ray_address(address)
        if ray.is_initialized():
            return
        kwargs = dict(include_dashboard=False, **init_kwargs)
        if not address or address == "local":
            kwargs["num_cpus"] = int(num_cpus) or None
        try:
            ray.init(address=address or None, **kwargs)
        except (ConnectionError, RuntimeError) as e:
            raise ValueError(f"ray.address={address!r}: Ray did not start or connect "
                             f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
        self.started = True

    def submit(self, fn, args, *, num_cpus=1, name=None):
        options = dict(num_cpus=num_cpus, max_retries=self.max_retries, retry_exceptions=False,
                       name=name or getattr(fn, "__name__", "piece"))
        if self.env_vars:
            options["runtime_env"] = {"env_vars": self.env_vars}
        ref = self.ray.remote(_run_piece).options(**options).remote(os.getcwd(), self.flush_denormal, num_cpus, fn,
                                                                    tuple(args))
        return ref, options["name"]

    def result(self, handle):
        ray, (ref, name) = self.ray, handle
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:  # the piece raised: its own exception, one line
            raise e.cause from None
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as e:
            raise LaunchError(f"piece {name!r} lost its Ray worker {self.max_retries + 1} times "
                              f"({type(e).__name__}); raise ray.max_retries or check the nodes' memory") from None

    def cancel(self, handle) -> None:
        self.ray.cancel(handle[0])

    def cpus(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def largest_node_cpus(self) -> int:
        return max([int(n.get("Resources", {}).get("CPU", 0)) for n in self.ray.nodes() if n.get("Alive")] or [0])

    @property
    def address(self) -> str:
        """``host:port`` of the Ray cluster this launcher uses (another process joins it with this address)."""
        return self.ray.get_runtime_context().gcs_address

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()
            self.started = False


def make_launcher(name: str, *, address: str = "", num_cpus: int = 0, max_retries: int = 3,
                  flush_denormal: bool = False, env_vars: dict | None = None, **init_kwargs) -> Launcher:
    """``local`` -> :class:`LocalLauncher`; ``ray`` -> :class:`RayLauncher` with these settings."""
    if name == "local":
        return LocalLauncher()
    if name == "ray":
        return RayLauncher(address, num_cpus, max_retries, flush_denormal, env_vars, **init_kwargs)
    raise ValueError(f"launcher={name!r}: use local or ray")


# ---------------------------------------------------------------------------------------- training
def train_piece(cfgs, data, stack: bool) -> list:
    """One training piece: ``cfgs`` as one :func:`~fanav_trl.learn.training.train_stack` call
    (``stack=True``) or one :func:`~fanav_trl.learn.training.train` after another; ``data`` is a loaded
    dataset or its folder."""
    from fanav_trl.learn.training import train, train_stack

    if isinstance(data, (str, os.PathLike)):
        from fanav_trl.learn.data import load_dataset

        data = load_dataset(data)
    return train_stack(cfgs, data) if stack else [train(c, data) for c in cfgs]


def train_runs(cfgs, data=None, *, stack: bool = True, launcher: Launcher | None = None) -> list:
    """Train (or resume) every config; returns their :class:`~fanav_trl.learn.training.TrainResult` in order.

    In process (no launcher, or :class:`LocalLauncher`): one piece, ``data`` as given (loaded, or the
    configs' dataset folder).  Elsewhere: one piece per stack (:func:`stack_groups`) or, ``stack=False``,
    per run, each reading ``cfgs[i].dataset`` and reserving ``num_threads`` CPUs."""
    launcher = launcher or LocalLauncher()
    cfgs = list(cfgs)
    if launcher.in_process:
        return launcher.map(train_piece, [(cfgs, data if data is not None else cfgs[0].dataset, stack)])[0]
    idx = stack_groups(cfgs) if stack else [[i] for i in range(len(cfgs))]
    pieces = [([cfgs[i] for i in part], str(cfgs[part[0]].dataset), stack) for part in idx]
    names = [f"train {cfgs[part[0]].method}+{len(part) - 1}" for part in idx]
    parts = launcher.map(train_piece, pieces, num_cpus=max(1, int(cfgs[0].num_threads or 1)), names=names)
    out: list = [None] * len(cfgs)
    for part, results in zip(idx, parts):
        for i, r in zip(part, results):
            out[i] = r
    return out


# ---------------------------------------------------------------------------------------- evaluation
def evaluate_room(path: str, room, evaluator_kwargs: dict) -> EvalResult:
    """One evaluation piece: the actor at ``path`` on ``room`` alone (the other settings as given)."""
    torch.set_num_threads(1)
    return Evaluator(**{**evaluator_kwargs, "scenarios": [room]})(load_policy(path))


def merge_rooms(parts: Sequence[EvalResult]) -> EvalResult:
    """One policy's per-room results as one :class:`~fanav_trl.evaluate.EvalResult` (rooms in the order
    of ``parts``; ``Overall`` recomputed from the room rates, as :class:`~fanav_trl.evaluate.Evaluator` does)."""
    episodes, rates, trajectories, tasks, seconds = {}, {}, {}, {}, {}
    for p in parts:
        for room in p.episodes:
            if room in episodes:
                raise ValueError(f"room {room!r} appears in two parts; merge one result per room")
            episodes[room], rates[room] = p.episodes[room], p.rates[room]
            trajectories[room], tasks[room] = p.trajectories.get(room, []), p.tasks.get(room, [])
            seconds[room] = p.seconds.get(room, 0.0)
    rates["Overall"] = overall([rates[r] for r in episodes])
    return EvalResult(episodes=episodes, rates=rates, trajectories=trajectories, tasks=tasks, seconds=seconds)


def evaluate_all(paths, *, launcher: Launcher | None = None, cached: bool = False, workers: int = 1,
                 **evaluator_kwargs) -> list[EvalResult]:
    """Evaluate every actor file; one :class:`~fanav_trl.evaluate.EvalResult` per path, in order.

    In process: :func:`~fanav_trl.evaluate.evaluate_cached` (``cached=True``) or
    :func:`~fanav_trl.evaluate.evaluate_checkpoints`, ``workers`` processes at a time.  Elsewhere: one
    piece per path x room (:func:`evaluate_room`), merged per path (:func:`merge_rooms`); the results are
    not read from nor written to the local cache files."""
    launcher = launcher or LocalLauncher()
    if launcher.in_process:
        fn = evaluate_cached if cached else evaluate_checkpoints
        return fn(paths, workers=workers, **evaluator_kwargs)
    paths = [str(p) for p in paths]
    rooms = list(evaluator_kwargs.get("scenarios", inspect.signature(Evaluator).parameters["scenarios"].default))
    pieces = [(p, room, evaluator_kwargs) for p in paths for room in rooms]
    names = [f"eval {Path(p).parent.name}/{Path(p).name} {Path(str(room)).stem}" for p, room, _ in pieces]
    parts = launcher.map(evaluate_room, pieces, num_cpus=1, names=names)
    return [merge_rooms(parts[k * len(rooms):(k + 1) * len(rooms)]) for k in range(len(paths))]
