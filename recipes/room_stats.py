"""What each room tests, from its geometry alone: obstacle share, detours, passages, partitions.

Run: ``.venv/bin/python recipes/room_stats.py [ROOM ...] [--tasks eval|validation] [--out results/rooms]``

Default rooms: SEnv1, SEnv2, SEnv3 and the long-horizon suite (``long_horizon/SEnv2_maze``,
``long_horizon/SEnv3_doors``).  For each room (measures defined in :mod:`fanav_trl.sim.roomstats`,
robot radius from the robot profile, 5 cm grid) it prints and writes ``stats.md`` / ``stats.csv``
(one row a room), ``tasks.csv`` (one row a task), one picture a room (``<room>.png``: the room, its
evaluation tasks' shortest paths, starts and goals) and ``distributions.png`` (geodesic/straight
ratio and narrowest passage per task, every room).  No policy is run: these numbers are what the
rooms were designed against.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import asdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fanav_trl.plots import draw_room  # noqa: E402
from fanav_trl.sim.roomstats import RoomGeometry, room_stats  # noqa: E402
from fanav_trl.sim.scenario import load_robot, load_scenario  # noqa: E402

ROOMS = ["SEnv1", "SEnv2", "SEnv3", "long_horizon/SEnv2_maze", "long_horizon/SEnv3_doors"]
COLUMNS = [  # (field, header, format)
    ("obstacle_share", "obstacle share", "{:.1%}"),
    ("ratio_mean", "ratio mean", "{:.2f}"),
    ("ratio_p90", "ratio p90", "{:.2f}"),
    ("share_ratio_above_1_5", "ratio > 1.5", "{:.0%}"),
    ("narrowest_min", "narrowest min (m)", "{:.2f}"),
    ("narrowest_p10", "narrowest p10 (m)", "{:.2f}"),
    ("narrowest_median", "narrowest median (m)", "{:.2f}"),
    ("clearance_median", "clearance median (m)", "{:.2f}"),
    ("share_crossing_partition", "tasks crossing a partition", "{:.0%}"),
    ("max_partitions", "max partitions", "{}"),
]


def measure(room: str, which: str, radius: float):
    sc = load_scenario(room)
    tasks = [t for trial in sc.trials for t in trial] if which == "eval" else list(sc.validation)
    geo = RoomGeometry(sc, radius)
    summary, per = room_stats(sc, tasks, geometry=geo)
    return sc, geo, tasks, summary, per


def room_picture(path: Path, sc, geo, tasks, summary) -> None:
    fig, ax = plt.subplots(figsize=(6.0, 6.0 * sc.height / sc.width))
    draw_room(ax, sc, title=f"{sc.name}: obstacles {summary.obstacle_share:.0%}, ratio {summary.ratio_mean:.2f}, "
                            f"narrowest {summary.narrowest_min:.2f} m")
    for t in tasks:
        _, pts = geo.shortest_path((t.sx, t.sy), (t.gx, t.gy))
        ax.plot(pts[:, 0], pts[:, 1], color="tab:blue", lw=0.5, alpha=0.35, zorder=3)
    st = np.array([[t.sx, t.sy] for t in tasks])
    gl = np.array([[t.gx, t.gy] for t in tasks])
    ax.plot(st[:, 0], st[:, 1], "o", mfc="none", mec="tab:green", ms=4, ls="none", zorder=4, label="start")
    ax.plot(gl[:, 0], gl[:, 1], "*", color="tab:blue", ms=6, ls="none", zorder=4, label="goal")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def distributions(path: Path, measured) -> None:
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for name, per in measured:
        ratio = np.array([p.ratio for p in per])
        narrow = np.array([p.narrowest for p in per])
        a.hist(ratio, bins=np.linspace(1.0, 3.0, 41), histtype="step", lw=1.4, label=name)
        b.hist(np.minimum(narrow, 3.0), bins=np.linspace(0.4, 3.0, 53), histtype="step", lw=1.4, label=name)
    a.set_xlabel("geodesic / straight distance")
    b.set_xlabel("narrowest passage on the shortest path [m] (clipped at 3)")
    for ax in (a, b):
        ax.set_ylabel("tasks")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(rows) -> str:
    head = "| room | tasks | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for s in rows:
        d = s.as_dict()
        lines.append(f"| {s.name} | {s.n_tasks} | " + " | ".join(f.format(d[k]) for k, _, f in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rooms", nargs="*", default=ROOMS)
    ap.add_argument("--tasks", choices=("eval", "validation"), default="eval")
    ap.add_argument("--robot", default="turtlebot")
    ap.add_argument("--out", default="results/rooms")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    radius = load_robot(args.robot).radius
    summaries, measured, task_rows = [], [], []
    for room in args.rooms:
        sc, geo, tasks, summary, per = measure(room, args.tasks, radius)
        summaries.append(summary)
        measured.append((sc.name, per))
        room_picture(out / f"{sc.name}.png", sc, geo, tasks, summary)
        task_rows += [{"room": sc.name, "task": k, **asdict(p)} for k, p in enumerate(per)]
    table = markdown(summaries)
    print(table)
    (out / "stats.md").write_text(
        f"Room geometry over each room's {'3 x 50 evaluation' if args.tasks == 'eval' else 'validation'} tasks "
        f"(`python recipes/room_stats.py{' --tasks validation' if args.tasks != 'eval' else ''}`, "
        f"robot radius {radius} m, 5 cm 16-connected grid; definitions in `fanav_trl/sim/roomstats.py`).\n\n"
        + table + "\n")
    with open(out / "stats.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(summaries[0].as_dict()))
        w.writeheader()
        w.writerows(s.as_dict() for s in summaries)
    with open(out / "tasks.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(task_rows[0]))
        w.writeheader()
        w.writerows(task_rows)
    (out / "stats.json").write_text(json.dumps([s.as_dict() for s in summaries], indent=2))
    distributions(out / "distributions.png", measured)
    return 0


if __name__ == "__main__":
    sys.exit(main())
