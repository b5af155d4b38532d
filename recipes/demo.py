"""`make demo` (interim): the PlannerExpert drives 8 tasks of SEnv1's trial 0 in one batched NavEnv.

Prints each episode's outcome and writes ``results/demo/expert_SEnv1.png`` (the room top-down with
the trajectories, start / goal / success / crash / timeout markers as in the paper's Fig. 5).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from fanav_trl.plots import save_room_figure
from fanav_trl.sim.env import NavEnv
from fanav_trl.sim.expert import PlannerExpert, run_episodes
from fanav_trl.sim.scenario import load_scenario


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--room", default="SEnv1")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/demo")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    sc = load_scenario(args.room)
    tasks = list(sc.tasks(0)[: args.episodes])
    env = NavEnv(sc, num_envs=len(tasks), seed=args.seed, tasks=tasks)
    expert = PlannerExpert(sc, env.robot)
    t0 = time.time()
    res = run_episodes(env, expert)
    wall = time.time() - t0
    env.close()
    for k, (t, o, n) in enumerate(zip(tasks, res["outcome"], res["steps"])):
        print(f"task {k}: start ({t.sx:.2f}, {t.sy:.2f}) -> goal ({t.gx:.2f}, {t.gy:.2f}), "
              f"{t.distance:.2f} m apart: {o} after {int(n)} steps ({int(n) * env.robot.dt:.1f} s)")
    oc = np.array(res["outcome"])
    print(f"{args.room}: success {np.mean(oc == 'success') * 100:.0f}%, collision "
          f"{np.mean(oc == 'collision') * 100:.0f}%, timeout {np.mean(oc == 'timeout') * 100:.0f}% "
          f"over {len(tasks)} episodes ({wall:.1f} s wall)")
    path = save_room_figure(Path(args.out) / f"expert_{args.room}.png", sc, res["paths"], res["outcome"],
                            np.array([[t.sx, t.sy] for t in tasks]), np.array([[t.gx, t.gy] for t in tasks]),
                            title=f"PlannerExpert, {args.room}, trial 0 tasks 0-{len(tasks) - 1}",
                            goal_radius=0.2)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
