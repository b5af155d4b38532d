"""Evaluation throughput: all 3 x 50 tasks of a room in one batched rollout, in episodes/s.

Usage::

    python bench/eval_throughput.py                                   # committed demonstrator, SEnv1-3
    python bench/eval_throughput.py policy=runs/x/actor.pt rooms=SEnv3 trials=1 tasks=50

For every room, :class:`fanav_trl.Evaluator` runs the policy (deterministic action) on all
``trials x tasks`` evaluation tasks of the room in one batched ``NavEnv`` (finished robots are
skipped: no policy call, no rays).  Printed per room: wall seconds, episodes/s, robot-steps/s, and
the floor set by the LiDAR alone: the bare ``pybullet.rayTestBatch`` time for the rays of every
pose the rollout visited (1080 beams per pose, cast in the env's batches of <= 16383 rays, results
not read), with the ratio rollout / rays.  A ratio near 1 means the evaluator costs what its rays
cost; the rest is policy calls, kinematics, collision checks and TensorDict building.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pybullet as pb
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.evaluate import Evaluator, load_policy  # noqa: E402
from fanav_trl.sim.env import NavEnv  # noqa: E402
from fanav_trl.sim.lidar import MAX_RAYS_PER_CALL  # noqa: E402


@dataclass
class Options:
    policy: str = str(ROOT / "results" / "demonstrator" / "demonstrator.pt")
    rooms: list[str] = field(default_factory=lambda: ["SEnv1", "SEnv2", "SEnv3"])
    trials: int = 3
    tasks: int = 50
    threads: int = 1


def parse(argv):
    return asdict(parse_config(Options, argv))


def rays_only(room: str, trajectories: list[np.ndarray]) -> float:
    """Seconds of bare rayTestBatch calls for the rays of every visited pose."""
    env = NavEnv(room, num_envs=1, seed=0)
    lidar = env.lidar
    poses = np.concatenate([np.asarray(t, dtype=np.float64) for t in trajectories], 0)
    per_call = max(1, MAX_RAYS_PER_CALL // lidar.beams)
    chunks = []
    for s in range(0, len(poses), per_call):
        f, t = lidar.rays(poses[s:s + per_call])
        chunks.append((f.copy(), t.copy()))
    cid = lidar.client
    t0 = time.perf_counter()
    for f, t in chunks:
        pb.rayTestBatch(rayFromPositions=f, rayToPositions=t, numThreads=1, physicsClientId=cid)
    sec = time.perf_counter() - t0
    env.close()
    return sec


def main(argv=None):
    o = parse(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(o["threads"])
    policy = load_policy(o["policy"])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    print(f"policy {o['policy']}, {o['trials']} x {o['tasks']} tasks per room, torch threads {o['threads']}, "
          f"load average {load:.1f} on {os.cpu_count()} cores")
    print(f"{'room':<8} {'episodes':>8} {'wall s':>7} {'episodes/s':>10} {'robot-steps':>11} {'robot-steps/s':>13} "
          f"{'rays-only s':>11} {'wall/rays':>9}")
    rows = {}
    for room in o["rooms"]:
        ev = Evaluator(scenarios=[room], trials=o["trials"], tasks=o["tasks"], keep_trajectories=True)
        t0 = time.perf_counter()
        res = ev(policy)
        wall = time.perf_counter() - t0
        n_ep = int(res.episodes[room]["success"].numel())
        steps = int(res.episodes[room]["steps"].sum())
        ray_s = rays_only(room, res.trajectories[room])
        print(f"{room:<8} {n_ep:>8} {wall:>7.1f} {n_ep / wall:>10.2f} {steps:>11} {steps / wall:>13.0f} "
              f"{ray_s:>11.1f} {wall / ray_s:>9.2f}")
        rows[room] = {"episodes": n_ep, "robot_steps": steps, "wall_s": wall, "rays_s": ray_s}
    return rows


if __name__ == "__main__":
    main()
