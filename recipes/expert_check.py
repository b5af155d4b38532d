"""Clean PlannerExpert on every room's evaluation trials (3 x 50 tasks) in a batched NavEnv.

Run: ``.venv/bin/python recipes/expert_check.py [--rooms SEnv1 SEnv2 SEnv3] [--trials 0 1 2]
[--tasks 50] [--validation] [--out results/expert_check]``

Prints success / collision / timeout rates (%) per trial and per room (mean +- population std
over trials, as the paper's Table III), writes ``rates.json`` and one trajectory figure per room.
``--validation`` also runs each room's validation set (reported apart, not in the trial mean).
Rooms may be suite rooms (``long_horizon/SEnv2_maze``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from fanav_trl.plots import save_room_figure
from fanav_trl.sim.env import NavEnv
from fanav_trl.sim.expert import PlannerExpert, run_episodes


def run_tasks(room: str, j, n: int | None, seed: int = 0):
    """The clean expert on trial ``j`` (or ``"validation"``) of ``room``: rates (%), paths, outcomes, tasks."""
    ts = _tasks(room, j, n)
    full = len(ts) == len(_tasks(room, j, None))
    spec = (f"trial:{j}" if j != "validation" else "validation") if full else list(ts)
    env = NavEnv(room, num_envs=len(ts), tasks=spec, seed=seed)
    try:
        expert = PlannerExpert(env.scenario, env.robot)
        t0 = time.time()
        res = run_episodes(env, expert)
        wall = time.time() - t0
    finally:
        env.close()
    oc = np.array(res["outcome"])
    r = {k: 100.0 * float((oc == k).mean()) for k in ("success", "collision", "timeout")}
    print(f"{room} {'trial ' + str(j) if j != 'validation' else 'validation'}: success {r['success']:.1f}%  "
          f"collision {r['collision']:.1f}%  timeout {r['timeout']:.1f}%  ({len(ts)} tasks, {wall:.1f} s)", flush=True)
    return r, res["paths"], list(oc), ts


def check_room(room: str, trials=(0, 1, 2), tasks: int = 50, seed: int = 0):
    rates, paths, outcomes, starts, goals = [], [], [], [], []
    for j in trials:
        r, p, oc, ts = run_tasks(room, j, tasks, seed)
        rates.append(r)
        paths += p
        outcomes += oc
        starts += [[t.sx, t.sy] for t in ts]
        goals += [[t.gx, t.gy] for t in ts]
    summary = {k: (float(np.mean([r[k] for r in rates])), float(np.std([r[k] for r in rates])))
               for k in ("success", "collision", "timeout")}
    return summary, rates, (paths, outcomes, np.array(starts), np.array(goals))


def _tasks(room, j, n):
    from fanav_trl.sim.scenario import load_scenario

    return load_scenario(room).tasks(j)[:n]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", nargs="+", default=["SEnv1", "SEnv2", "SEnv3"])
    ap.add_argument("--trials", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--tasks", type=int, default=50)
    ap.add_argument("--validation", action="store_true", help="also run each room's validation tasks")
    ap.add_argument("--out", default="results/expert_check")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = {}
    for room in args.rooms:
        summary, per_trial, (paths, outcomes, starts, goals) = check_room(room, args.trials, args.tasks)
        table[room] = {"mean_std": summary, "trials": per_trial}
        if args.validation:
            table[room]["validation"] = run_tasks(room, "validation", None)[0]
        from fanav_trl.sim.scenario import load_scenario

        sc = load_scenario(room)
        save_room_figure(out / f"expert_{sc.name}.png", sc, paths, outcomes, starts, goals,
                         title=f"PlannerExpert in {sc.name}: SR {summary['success'][0]:.1f}%")
    print("\nroom    SR (%)         CR (%)        TR (%)")
    for room, v in table.items():
        s = v["mean_std"]
        print(f"{room:6s}  " + "  ".join(f"{s[k][0]:6.2f} +- {s[k][1]:4.2f}" for k in ("success", "collision",
                                                                                       "timeout")))
    (out / "rates.json").write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
