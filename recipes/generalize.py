"""Generalization curves: success and collision rate against obstacle density, on rooms no policy saw.

Usage::

    python recipes/generalize.py BC=runs/cmp/bc IQL-CA=runs/cmp/iql_ca          # label=run folder
    python recipes/generalize.py results/demonstrator/demonstrator.pt rooms=3 tasks=10 long_horizon=0
    python recipes/generalize.py "BC=results/full/actors/bc_seed*.pt" out=results/generalize/full   # published actors

Every positional argument is a policy: ``label=path`` or a path (labelled by its file or folder
name); a path is an actor ``.pt``, a run folder (``actor.pt`` and/or ``seed_*/actor.pt``, one
policy per seed, as :func:`fanav_trl.evaluate.find_checkpoints` reads it) or a pattern of actor files
(``results/full/actors/bc_seed*.pt``: one policy per file, digits in numeric order).  Settings (``key=value``):

- ``densities=0.04,0.08,0.12`` obstacle shares of the floor; ``rooms=10`` procedural rooms per
  density; ``tasks=30`` tasks per room; ``gap=0.75`` narrowest gap (m); ``size=10`` room side (m);
  ``suite_seed=0`` (room ``k`` of a density has seed ``suite_seed * 1000 + k``), all built by
  :func:`fanav_trl.sim.procgen.generate_suite`; the same settings give the same rooms on every machine;
- ``long_horizon=1`` also runs the long-horizon suite (``envs/suites/long_horizon``: the former SEnv2
  maze and SEnv3 doorway rooms, 3 x 50 evaluation tasks) and reports it in its own table;
- ``lh_tasks=50`` tasks per trial there; ``max_steps=`` episode limit (default: the robot's 200);
- ``out=results/generalize`` output folder; ``workers=1`` policy files evaluated at once (one process each:
  ``workers=2`` halves the wall time on two cores, the same results).

Outputs: ``curve.csv`` (label, density, SR / CR / TR with 95% bootstrap intervals), ``curve.png``
(SR and CR against density, one line per label), ``long_horizon.md`` / ``.csv``, ``paired.md`` /
``.csv`` (every later policy minus the first one named, per density and long-horizon room, paired
per task: :func:`fanav_trl.stats.paired_difference`, the rooms' tasks pooled; only between policies
with the same number of seeds), ``rooms.json`` (each
room's seed and measured obstacle share), ``config.json`` and ``command.txt``.  An interval
resamples the policy's seeds, then the tasks within each room (rooms are the strata, as trials are
in :func:`fanav_trl.stats.rate_interval`).  These rooms are never used for any choice (no
checkpoint, no setting is selected on them): they are evaluation-only, like the fixed trials.

Each evaluation (one policy file on one density's rooms, or on the long-horizon suite) is kept in
``out/cache/`` under a key of the file's bytes, the evaluator's settings and the rooms' and robot
profile's content (:func:`cache_name`), so rerunning the same command after a kill evaluates only
what is missing, and the tables come out the same.  After a change of the simulator's code, delete
``out/cache``.
"""

from __future__ import annotations

import csv
import glob
import json
import re
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from fanav_trl.config import known_keys, parse_config
from fanav_trl.evaluate import EvalResult, cache_file, evaluate_cached, find_checkpoints
from fanav_trl.sim.envargs import as_robot, as_scenario
from fanav_trl.sim.procgen import RoomSpec, generate_suite
from fanav_trl.sim.roomstats import obstacle_share
from fanav_trl.sim.scenario import suite_rooms
from fanav_trl.stats import paired_difference, rate_interval

METRICS = (("SR", "success"), ("CR", "collision"), ("TR", "timeout"))


@dataclass
class GeneralizeConfig:
    densities: tuple[float, ...] = (0.04, 0.08, 0.12)
    rooms: int = 10
    tasks: int = 30
    gap: float = 0.75
    size: float = 10.0
    suite_seed: int = 0
    long_horizon: bool = True
    lh_tasks: int = 50
    max_steps: int = 0  # 0: the robot profile's
    out: str = "results/generalize"
    workers: int = 1  # policy files evaluated at once (one process each); the results do not depend on it


def parse(argv: list[str]) -> tuple[GeneralizeConfig, dict[str, list[Path]]]:
    """``key=value`` whose key is a :class:`GeneralizeConfig` field is a setting; every other argument a policy."""
    names = set(known_keys(GeneralizeConfig))
    settings = [a for a in argv if a.partition("=")[1] and a.partition("=")[0] in names]
    cfg, policies = parse_config(GeneralizeConfig, settings), {}
    for arg in argv:
        if arg in settings:
            continue
        key, sep, val = arg.partition("=")
        label, path = (key, val) if sep else (Path(arg).stem if arg.endswith(".pt") else Path(arg).name, arg)
        if label in policies:
            raise SystemExit(f"two policies are labelled {label!r}; name them label=path")
        if not Path(path).exists() and any(ch in path for ch in "*?["):
            found = sorted((Path(p) for p in glob.glob(path, recursive=True) if p.endswith(".pt")), key=_natural)
            if not found:
                raise SystemExit(f"{label}: no actor .pt matches {path!r}")
            policies[label] = found
            continue
        try:
            policies[label] = find_checkpoints(path)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(str(e)) from None
    if not policies:
        raise SystemExit("name at least one policy: label=<run folder or actor.pt> (see the docstring)")
    if cfg.rooms < 1 or cfg.tasks < 1 or not cfg.densities or cfg.workers < 1:
        raise SystemExit("rooms, tasks and workers must be >= 1 and densities non-empty, e.g. densities=0.04,0.08,0.12")
    return cfg, policies


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cfg, policies = parse(argv)
    torch.set_num_threads(1)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = RoomSpec(width=cfg.size, height=cfg.size, gap=cfg.gap, n_tasks=cfg.tasks)
    t0 = time.time()
    suite = generate_suite(cfg.densities, cfg.rooms, spec=spec, seed=cfg.suite_seed)
    rooms_info = [{"density": d, "name": sc.name, "obstacle_share": obstacle_share(sc)}
                  for d, scs in suite.items() for sc in scs]
    print(f"built {sum(len(v) for v in suite.values())} procedural rooms in {time.time() - t0:.1f} s", flush=True)
    steps = cfg.max_steps or None
    lh = suite_rooms("long_horizon") if cfg.long_horizon else []
    curve_rows, lh_rows, wall = [], [], {}
    outcomes: dict[str, dict[str, dict[str, np.ndarray]]] = {}  # label -> suite -> metric -> [seeds, tasks]
    for label, paths in policies.items():
        t1 = time.time()
        per_density = {}  # d -> per seed [rooms, tasks] outcome dicts
        for d, scs in suite.items():  # every seed's file at once, `workers` processes
            results = _evaluate(paths, out, cfg.workers, scenarios=scs, trials=1, tasks=cfg.tasks, max_steps=steps,
                                keep_trajectories=False)
            per_density[d] = [{m: np.stack([res.episodes[sc.name][m].numpy()[0] for sc in scs]) for _, m in METRICS}
                              for res in results]
        lh_eps = {r: [] for r in lh}
        if lh:
            results = _evaluate(paths, out, cfg.workers, scenarios=lh, trials=3, tasks=cfg.lh_tasks, max_steps=steps,
                                keep_trajectories=False)
            for res in results:
                for r, sc in zip(lh, res.episodes):
                    lh_eps[r].append({m: res.episodes[sc][m].numpy() for _, m in METRICS})
        outcomes[label] = {f"density {d:g}": {m: np.stack([s[m].reshape(-1) for s in seeds]) for _, m in METRICS}
                           for d, seeds in per_density.items()}
        outcomes[label].update({r.split("/")[-1]: {m: np.stack([s[m].reshape(-1) for s in seeds]) for _, m in METRICS}
                                for r, seeds in lh_eps.items()})
        for d, seeds in per_density.items():
            row = {"label": label, "density": d, "seeds": len(seeds)}
            for short, m in METRICS:
                mean, lo, hi = rate_interval(np.stack([s[m] for s in seeds]))
                row.update({short: mean, f"{short}_lo": lo, f"{short}_hi": hi})
            curve_rows.append(row)
            print(f"{label} density {d:.2f}: SR {row['SR']:.1f} [{row['SR_lo']:.1f}, {row['SR_hi']:.1f}]  "
                  f"CR {row['CR']:.1f} [{row['CR_lo']:.1f}, {row['CR_hi']:.1f}]", flush=True)
        for r, seeds in lh_eps.items():
            row = {"label": label, "room": r.split("/")[-1], "seeds": len(seeds)}
            for short, m in METRICS:
                mean, lo, hi = rate_interval(np.stack([s[m] for s in seeds]))
                row.update({short: mean, f"{short}_lo": lo, f"{short}_hi": hi})
            lh_rows.append(row)
        wall[label] = time.time() - t1
    _write_csv(out / "curve.csv", curve_rows)
    _plot(out / "curve.png", curve_rows, cfg)
    if lh_rows:
        _write_csv(out / "long_horizon.csv", lh_rows)
        lines = ["| policy | room | SR | CR | TR |", "|---|---|---|---|---|"]
        lines += [f"| {r['label']} | {r['room']} | " + " | ".join(
            f"{r[k]:.1f} [{r[k + '_lo']:.1f}, {r[k + '_hi']:.1f}]" for k in ("SR", "CR", "TR")) + " |"
            for r in lh_rows]
        (out / "long_horizon.md").write_text("Long-horizon suite (95% bootstrap intervals over seeds and tasks)\n\n"
                                            + "\n".join(lines) + "\n")
    paired_rows = _paired_rows(outcomes)
    if paired_rows:
        _write_csv(out / "paired.csv", paired_rows)
        lines = [f"Paired per task against {paired_rows[0]['against']} (the first policy named), percentage points, "
                 "95% bootstrap over seeds (seed i with seed i) and tasks (every room's tasks pooled)", "",
                 "| policy | suite | SR | CR |", "|---|---|---|---|"]
        cell = lambda r, k: f"{r[k]:+.1f} [{r[k + '_lo']:+.1f}, {r[k + '_hi']:+.1f}]"  # noqa: E731
        lines += [f"| {r['label']} - {r['against']} | {r['suite']} | {cell(r, 'SR')} | {cell(r, 'CR')} |"
                  for r in paired_rows]
        (out / "paired.md").write_text("\n".join(lines) + "\n")
    (out / "rooms.json").write_text(json.dumps(rooms_info, indent=1))
    (out / "config.json").write_text(json.dumps({**asdict(cfg), "policies": {k: [str(p) for p in v]
                                                                             for k, v in policies.items()},
                                                 "wall_s": wall}, indent=1))
    (out / "command.txt").write_text("python recipes/generalize.py " + " ".join(argv) + "\n")
    return 0


def _natural(p: Path) -> list:
    """Sort key: digit runs as numbers (``bc_seed2`` before ``bc_seed10``)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(p))]


def _content(evaluator_kwargs: dict) -> dict:
    """The rooms' and the robot profile's content, part of every cache key (an edited room file or
    profile evaluates afresh; a change of the simulator's code does not: delete ``out/cache`` then)."""
    return {"rooms": [str(as_scenario(s)) for s in evaluator_kwargs["scenarios"]],
            "robot": str(as_robot(evaluator_kwargs.get("robot", "turtlebot")))}


def cache_name(path: Path, **evaluator_kwargs) -> str:
    """The ``out/cache/`` file of one evaluation: :func:`fanav_trl.evaluate.cache_file`'s key of the actor's
    bytes and the settings, plus the rooms' and the robot profile's content."""
    return cache_file(path, content=_content(evaluator_kwargs), **evaluator_kwargs).name


def _evaluate(paths: list[Path], out: Path, workers: int, **evaluator_kwargs) -> list[EvalResult]:
    """Policy files under one Evaluator setting, ``workers`` at a time, each read from ``out/cache/`` when it
    was evaluated before (and written there when it was not, as soon as its group finishes)."""
    return evaluate_cached(paths, workers=workers, cache_dir=out / "cache", content=_content(evaluator_kwargs),
                           trajectories=False, **evaluator_kwargs)


def _paired_rows(outcomes: dict) -> list[dict]:
    """Every policy after the first minus the first, per suite, on the same tasks (same seed count only)."""
    labels = list(outcomes)
    rows = []
    for label in labels[1:]:
        a, b = outcomes[label], outcomes[labels[0]]
        for suite in a:
            if a[suite]["success"].shape != b[suite]["success"].shape:
                print(f"{label} and {labels[0]} differ in seeds on {suite}: not paired", flush=True)
                continue
            row = {"label": label, "against": labels[0], "suite": suite, "seeds": a[suite]["success"].shape[0]}
            for short, m in METRICS[:2]:
                mean, lo, hi = paired_difference(a[suite][m], b[suite][m])
                row.update({short: mean, f"{short}_lo": lo, f"{short}_hi": hi})
            rows.append(row)
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _plot(path: Path, rows: list[dict], cfg: GeneralizeConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key in zip(axes, ("SR", "CR")):
        for label in dict.fromkeys(r["label"] for r in rows):
            rs = [r for r in rows if r["label"] == label]
            x = np.array([r["density"] for r in rs])
            y = np.array([r[key] for r in rs])
            err = np.array([[r[key] - r[f"{key}_lo"] for r in rs], [r[f"{key}_hi"] - r[key] for r in rs]])
            ax.errorbar(100 * x, y, yerr=err, marker="o", capsize=3, label=label)
        ax.set_xlabel("obstacle share of the floor (%)")
        ax.set_ylabel(f"{key} (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"procedural rooms: {cfg.rooms} per density x {cfg.tasks} tasks, gap {cfg.gap} m (95% intervals)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
