"""The committed policies on two platforms and among moving pedestrians: the cross-platform table.

Usage::

    python recipes/cross_platform.py                          # both policies, TurtleBot + Go2, static + dynamic
    python recipes/cross_platform.py robots=go2 rooms=SEnv1 dynamic= tasks=10 out=/tmp/xp   # a quick look

Evaluates fixed, committed actors (no training): ``results/demonstrator/demonstrator.pt`` and
``results/rl_policy/rl_policy.pt`` on every robot of ``robots`` (``envs/robots/<name>.yaml``; the Go2
profile converts its 360-degree scan to the policies' layout, ``docs/platforms.md``) in the static
rooms ``rooms`` and the dynamic suite rooms ``dynamic`` (``envs/suites/dynamic/``: the same geometry
and tasks with pedestrians), ``trials`` x ``tasks`` evaluation tasks each (default 3 x 50).  Tasks
are run even where the robot's planner grid finds no collision-free path (``check_reachable=False``:
a larger base may not fit a passage the task sets were drawn for); ``unreachable`` counts them
(grid at the robot's radius, no margin).

Writes ``out`` (default ``results/cross_platform/``): ``table.csv`` / ``table.md`` (per policy, robot
and room: SR / CR / TR in % with their 95% bootstrap intervals from :func:`fanav_trl.stats.rate_interval`,
over the trials x tasks of the one committed policy, so the interval holds the task-sampling
uncertainty only), ``meta.json`` (the command, wall time per evaluation, settings).

A comparison's published actors (``actors=results/full/actors``)
-----------------------------------------------------------------
``actors=<folder>`` (a folder written by ``recipes/compare.py``, with its ``selection.json``) also
evaluates every method x seed published there, each selected actor once on each condition, and
reports one row per method, robot and room: the rate over its seeds x trials x tasks with the
comparison's interval (seeds resampled, then tasks), and the paired difference to ``BC`` on the same
tasks (:func:`fanav_trl.stats.paired_difference`, seed s with seed s; left empty where the seeds
differ).  Actors of one comparison only (one fingerprint in ``selection.json``, or ``fingerprint=``).
The TurtleBot in the static rooms is the comparison's own evaluation (its ``table.md``), so those
conditions are skipped (``own=1`` runs them too).  Each evaluation is cached beside its actor
(:func:`fanav_trl.evaluate.evaluate_cached`), so an interrupted run resumes; ``workers`` evaluate at
once.  ``policies=`` (empty) leaves the fixed policies out.  Extra files: ``methods.csv`` /
``methods.md``.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.evaluate import Evaluator, evaluate_cached, load_policy  # noqa: E402
from fanav_trl.files import atomic_write  # noqa: E402
from fanav_trl.publish import SELECTION, file_sha1  # noqa: E402
from fanav_trl.report import display_name  # noqa: E402
from fanav_trl.sim.grid import Grid  # noqa: E402
from fanav_trl.sim.scenario import load_robot, load_scenario  # noqa: E402
from fanav_trl.stats import METRICS, paired_difference, rate_interval  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
POLICIES = {"demonstrator": "results/demonstrator/demonstrator.pt", "rl_policy": "results/rl_policy/rl_policy.pt"}


@dataclass
class CrossPlatformOptions:
    """Settings (``key=value``)."""

    robots: str = "turtlebot,go2"  # comma-separated robot profiles
    rooms: str = "SEnv1,SEnv2,SEnv3"  # static rooms
    dynamic: str = "dynamic/SEnv1_peds2,dynamic/SEnv3_peds4"  # rooms with pedestrians ('' for none)
    policies: str = "demonstrator,rl_policy"
    trials: int = 3
    tasks: int = 50
    n_boot: int = 4000
    out: str = "results/cross_platform"
    actors: str = ""  # a comparison's published actors folder (with selection.json): every method x seed
    own: bool = False  # actors: also the TurtleBot in the static rooms (the comparison's own evaluation)
    fingerprint: str = ""  # actors: the comparison whose actors to take, when selection.json holds several
    workers: int = 1  # actors: evaluations at once (one process each)


def _names(s: str) -> list[str]:
    return [x for x in (p.strip() for p in s.split(",")) if x]


def unreachable(room: str, robot: str, trials: int, tasks: int) -> int:
    """Evaluation tasks of ``room`` whose goal the ``robot``'s disc cannot reach (planner grid, no margin)."""
    sc, rob = load_scenario(room), load_robot(robot)
    t = np.array([x.as_list() for tr in sc.trials[:trials] for x in tr[:tasks]])
    grid = Grid.from_scenario(sc, rob.radius, resolution=0.05, margin=0.0)
    return int((~grid.reachable(t[:, :2], t[:, 3:5])).sum())


def published(folder: Path, fingerprint: str = "") -> dict[str, list[tuple[int, Path]]]:
    """``{method: [(seed, actor file), ...]}`` of a published actors folder (BC first, seeds in order): the
    entries of ``selection.json`` with ``fingerprint`` (its one fingerprint when empty; several are refused:
    actors of different comparisons are not pooled); a missing or changed file is refused in one line."""
    sel_path = folder / SELECTION
    if not sel_path.is_file():
        raise SystemExit(f"actors={folder}: no {SELECTION} there; point actors= at a folder that "
                         "recipes/compare.py published (e.g. results/full/actors)")
    entries = json.loads(sel_path.read_text())
    tags = sorted({e.get("fingerprint") for e in entries.values()})
    if not fingerprint and len(tags) > 1:
        raise SystemExit(f"actors={folder}: {SELECTION} holds actors of {len(tags)} comparisons (fingerprints "
                         f"{', '.join(map(str, tags))}); pick one with fingerprint=")
    want = fingerprint or tags[0]
    if want not in tags:
        raise SystemExit(f"fingerprint={want}: no actor of {folder} has it (there: {', '.join(map(str, tags))})")
    out: dict[str, list[tuple[int, Path]]] = {}
    for name, e in entries.items():
        if e.get("fingerprint") != want:
            continue
        path = folder / name
        if not path.is_file() or file_sha1(path) != e.get("sha1"):
            raise SystemExit(f"actors={folder}: {name} is missing or differs from the file {SELECTION} records; "
                             "restore it (git checkout) or publish again")
        out.setdefault(e["method"], []).append((int(e["seed"]), path))
    return {m: sorted(out[m]) for m in sorted(out, key=lambda m: (m != "bc", m))}  # BC first: the others pair with it


def interval_cells(row: dict, outcomes: dict, n_boot: int) -> dict:
    """SR / CR / TR with intervals from boolean ``[seeds, trials, tasks]`` outcomes, into ``row``."""
    for m, k in zip(METRICS, ("success", "collision", "timeout")):
        mean, lo, hi = rate_interval(outcomes[k], n_boot=n_boot)
        row[m], row[f"{m}_lo"], row[f"{m}_hi"] = round(mean, 2), round(lo, 2), round(hi, 2)
    return row


def evaluate_published(opts, rooms) -> tuple[list[dict], dict]:
    """Every published method x seed on every condition: one row per method, robot and room."""
    folder = ROOT / opts.actors if not Path(opts.actors).is_absolute() else Path(opts.actors)
    runs = published(folder, opts.fingerprint)
    conditions = [(robot, room, kind) for robot in _names(opts.robots) for room, kind in rooms
                  if opts.own or not (robot == "turtlebot" and kind == "static")]
    if not conditions:
        raise SystemExit("actors=: no condition left to evaluate (the TurtleBot in the static rooms is the "
                         "comparison's own evaluation); add robots=go2 or dynamic rooms, or set own=1")
    rows, seconds, by = [], {}, {}
    for robot, room, kind in conditions:
        kw = dict(scenarios=[room], trials=opts.trials, tasks=opts.tasks, robot=robot, keep_trajectories=False,
                  check_reachable=False)
        for method, seeds in runs.items():
            t0 = time.perf_counter()
            res = evaluate_cached([p for _, p in seeds], workers=opts.workers, **kw)
            seconds[f"{method}/{robot}/{room}"] = round(time.perf_counter() - t0, 1)
            (name,) = list(res[0].episodes)
            outcomes = {k: np.stack([r.episodes[name][k].numpy().reshape(opts.trials, -1) for r in res])
                        for k in ("success", "collision", "timeout")}
            by[(method, robot, name)] = ([sd for sd, _ in seeds], outcomes)
            row = interval_cells({"method": display_name(method), "seeds": len(seeds), "robot": robot,
                                  "room": name, "kind": kind,
                                  "unreachable": unreachable(room, robot, opts.trials, opts.tasks)},
                                 outcomes, opts.n_boot)
            base_seeds, base = by.get(("bc", robot, name), (None, None))
            for m, k in (("SR", "success"), ("CR", "collision")):
                d = (None, None, None)  # paired only seed for seed: BC's seeds must be the same ids
                if base is not None and method != "bc" and base_seeds == [sd for sd, _ in seeds]:
                    d = paired_difference(outcomes[k].reshape(len(seeds), -1), base[k].reshape(len(seeds), -1),
                                          n_boot=opts.n_boot)
                row[f"{m}_vs_BC"], row[f"{m}_vs_BC_lo"], row[f"{m}_vs_BC_hi"] = (
                    tuple(None if x is None else round(x, 2) for x in d))
            rows.append(row)
            print(f"{display_name(method)}/{robot}/{name}: SR {row['SR']:.1f} [{row['SR_lo']:.1f}, "
                  f"{row['SR_hi']:.1f}]  CR {row['CR']:.1f} [{row['CR_lo']:.1f}, {row['CR_hi']:.1f}]  "
                  f"({seconds[f'{method}/{robot}/{room}']} s)", flush=True)
    return rows, seconds


def write_rows(path: Path, rows: list[dict]) -> None:
    """``rows`` as a CSV file (the first row's keys as the header), written atomically."""
    def write_csv(tmp: str) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)

    atomic_write(path, write_csv)


def write_methods(out: Path, rows: list[dict], opts) -> None:
    write_rows(out / "methods.csv", rows)

    def diff(r, m):
        return "" if r[f"{m}_vs_BC"] is None else \
            f"{r[f'{m}_vs_BC']:+.1f} [{r[f'{m}_vs_BC_lo']:+.1f}, {r[f'{m}_vs_BC_hi']:+.1f}]"

    lines = [f"# The comparison's published actors across platforms and among pedestrians ({opts.actors}; "
             f"{opts.trials} x {opts.tasks} tasks per room and seed)", "",
             "Rates in % over seeds x trials x tasks, 95% bootstrap intervals (seeds, then tasks, resampled); "
             "the difference to BC is paired on the same tasks, seed i with seed i.", "",
             "| method | seeds | robot | room | SR % | CR % | TR % | SR - BC | CR - BC | unreachable |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cell = [f"{r[m]:.1f} [{r[m + '_lo']:.1f}, {r[m + '_hi']:.1f}]" for m in METRICS]
        lines.append(f"| {r['method']} | {r['seeds']} | {r['robot']} | {r['room']} | " + " | ".join(cell)
                     + f" | {diff(r, 'SR')} | {diff(r, 'CR')} | {r['unreachable']} |")
    atomic_write(out / "methods.md", lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))
    print("\n".join(lines))


def main(argv: list[str]) -> int:
    opts = parse_config(CrossPlatformOptions, argv)
    torch.set_num_threads(1)
    out = ROOT / opts.out if not Path(opts.out).is_absolute() else Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    rooms = [(r, "static") for r in _names(opts.rooms)] + [(r, "dynamic") for r in _names(opts.dynamic)]
    rows, seconds, t_all = [], {}, time.perf_counter()
    if opts.actors:
        method_rows, method_seconds = evaluate_published(opts, rooms)
        write_methods(out, method_rows, opts)
        seconds.update(method_seconds)
    for pname in _names(opts.policies):
        policy = load_policy(ROOT / POLICIES[pname])
        for robot in _names(opts.robots):
            for room, kind in rooms:
                ev = Evaluator(scenarios=[room], trials=opts.trials, tasks=opts.tasks, robot=robot,
                               keep_trajectories=False, check_reachable=False)
                t0 = time.perf_counter()
                res = ev(policy)
                key = f"{pname}/{robot}/{room}"
                seconds[key] = round(time.perf_counter() - t0, 1)
                (name,) = [n for n in res.episodes]
                ep = res.episodes[name]
                row = {"policy": pname, "robot": robot, "room": name, "kind": kind,
                       "unreachable": unreachable(room, robot, opts.trials, opts.tasks)}
                for m, k in zip(METRICS, ("success", "collision", "timeout")):
                    mean, lo, hi = rate_interval(ep[k].numpy()[None], n_boot=opts.n_boot)
                    row[m], row[f"{m}_lo"], row[f"{m}_hi"] = round(mean, 2), round(lo, 2), round(hi, 2)
                rows.append(row)
                print(f"{key}: SR {row['SR']:.1f} [{row['SR_lo']:.1f}, {row['SR_hi']:.1f}]  CR {row['CR']:.1f}  "
                      f"TR {row['TR']:.1f}  ({seconds[key]} s)", flush=True)
    meta = {"command": "python recipes/cross_platform.py " + " ".join(argv), "options": asdict(opts),
            "wall_seconds": round(time.perf_counter() - t_all, 1), "seconds": seconds,
            "policies": {p: POLICIES[p] for p in _names(opts.policies)}}
    if not rows:  # only the published actors
        atomic_write(out / "meta_methods.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2) + "\n"))
        return 0
    write_rows(out / "table.csv", rows)
    lines = [f"# Committed policies across platforms ({opts.trials} x {opts.tasks} tasks per room; 95% bootstrap "
             f"intervals over tasks)", "",
             "| policy | robot | room | SR % | CR % | TR % | unreachable |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        cell = [f"{r[m]:.1f} [{r[m + '_lo']:.1f}, {r[m + '_hi']:.1f}]" for m in METRICS]
        lines.append(f"| {r['policy']} | {r['robot']} | {r['room']} | " + " | ".join(cell) + f" | {r['unreachable']} |")
    atomic_write(out / "table.md", lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))
    atomic_write(out / "meta.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2) + "\n"))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
