"""NavEnv throughput versus the bare ``rayTestBatch`` cost of the same rays.

For N = 1, 8, 15 robots (random actions, random tasks with auto-reset, SEnv1 unless ``--room``):

* ``env``: seconds per ``env.step_and_maybe_reset`` (TorchRL step, kinematics, collision checks,
  LiDAR, observation, reward, TensorDict building, ``step_mdp`` and any resets);
* ``sim``: seconds per ``NavSim.step`` alone (the numpy core, no TorchRL), same actions;
* ``rays``: seconds of the bare ``pybullet.rayTestBatch`` calls alone for exactly the rays the
  env cast at those steps (ray arrays prepared beforehand, results not read);
* ratio ``env / rays`` (goal: <= 1.25 at N = 8) and env steps/s (robot-steps/s = N x that).

Each timing is the best of ``--repeats`` runs of ``--steps`` steps, the three kinds interleaved
so that a shared machine's load shifts them alike.
Run: ``.venv/bin/python bench/env_throughput.py`` (a few minutes on a loaded 2-core box).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import pybullet as pb
import torch

from fanav_trl.sim.env import NavEnv, NavSim
from fanav_trl.sim.lidar import MAX_RAYS_PER_CALL
from fanav_trl.sim.scenario import envs_dir


def _env_run(env, acts_t):
    td = env.reset()
    poses = []
    t0 = time.perf_counter()
    for a in acts_t:
        td["action"] = a
        _, td = env.step_and_maybe_reset(td)
        poses.append(env.sim.pose.copy())
    return (time.perf_counter() - t0) / len(acts_t), poses


def _sim_run(sim, acts):
    sim.reset()
    t0 = time.perf_counter()
    for a in acts:
        out = sim.step(a)
        done = out["done"][:, 0]
        if done.any():
            sim.reset(done)
    return (time.perf_counter() - t0) / len(acts)


def _ray_run(lidar, poses, threads):
    """Bare rayTestBatch calls on the rays of ``poses`` (prepared first, results not read)."""
    m = len(poses[0]) * lidar.beams
    rays = []
    for p in poses:
        f, t = lidar.rays(p)
        rays.append([(f[s:s + MAX_RAYS_PER_CALL].copy(), t[s:s + MAX_RAYS_PER_CALL].copy())
                     for s in range(0, m, MAX_RAYS_PER_CALL)])
    cid = lidar.client
    t0 = time.perf_counter()
    for chunks in rays:
        for f, t in chunks:
            pb.rayTestBatch(rayFromPositions=f, rayToPositions=t, numThreads=threads, physicsClientId=cid)
    return (time.perf_counter() - t0) / len(poses), len(rays[0])


def bench(room: str, n: int, steps: int, repeats: int, threads: int, seed: int = 0) -> dict:
    """Best-of-``repeats`` seconds per step of env, sim and bare rays; the three are interleaved."""
    env = NavEnv(room, num_envs=n, seed=seed, lidar_threads=threads)
    sim = NavSim(env.scenario, env.robot, num_envs=n, seed=seed, lidar_threads=threads)
    rob = env.robot
    rng = np.random.default_rng(seed)
    acts = rng.uniform([rob.v_min, -rob.w_max], [rob.v_max, rob.w_max], size=(steps, n, 2))
    acts_t = torch.as_tensor(acts, dtype=torch.float32)
    t_env, t_sim, t_ray = [], [], []
    for _ in range(repeats):
        te, poses = _env_run(env, acts_t)
        t_env.append(te)
        t_sim.append(_sim_run(sim, acts))
        tr, calls = _ray_run(env.lidar, poses, threads)
        t_ray.append(tr)
    sim.close()
    env.close()
    e, s, r = min(t_env), min(t_sim), min(t_ray)
    return {"n": n, "env": e, "sim": s, "rays": r, "ratio": e / r, "calls": calls}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--room", default=None, help="scenario name or path (default SEnv1, else tests/data/box_room)")
    ap.add_argument("--sizes", default="1,8,15", help="comma-separated batch sizes N")
    ap.add_argument("--steps", type=int, default=40, help="steps per timed run")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (best is kept)")
    ap.add_argument("--threads", type=int, default=1, help="rayTestBatch numThreads (1 = single-threaded)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    room = args.room
    if room is None:
        room = "SEnv1" if (envs_dir() / "SEnv1.yaml").is_file() else str(
            __import__("pathlib").Path(__file__).resolve().parents[1] / "tests" / "data" / "box_room.yaml")
    print(f"room={room} steps={args.steps} repeats={args.repeats} rayTestBatch numThreads={args.threads} "
          f"python={platform.python_version()} torch={torch.__version__} cpu={platform.processor() or '?'}")
    print(f"{'N':>3} {'env ms/step':>12} {'sim ms/step':>12} {'rays ms/step':>13} {'env/rays':>9} "
          f"{'env steps/s':>12} {'robot-steps/s':>14} {'ray calls':>10}")
    for n in [int(x) for x in args.sizes.split(",")]:
        r = bench(room, n, args.steps, args.repeats, args.threads)
        print(f"{n:>3} {r['env'] * 1e3:>12.2f} {r['sim'] * 1e3:>12.2f} {r['rays'] * 1e3:>13.2f} {r['ratio']:>9.3f} "
              f"{1 / r['env']:>12.1f} {n / r['env']:>14.1f} {r['calls']:>10}")


if __name__ == "__main__":
    main()
