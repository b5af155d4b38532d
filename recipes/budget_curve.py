"""Validation rates against the update budget, read from a comparison's own checkpoint selection.

Usage::

    python recipes/budget_curve.py results=results/full methods=bc,iql_ca

``recipes/compare.py select=validation`` scores each run's snapshots (``actors/actor_<step>.pt`` at
multiples of ``select_every``) on validation tasks and keeps those results beside the snapshots
(:func:`fanav_trl.evaluate.evaluate_cached`).  This recipe reads them back and tabulates every method at
every scored step: what more updates buy, on validation tasks only (no evaluation trial is read).

* The comparison's settings come from ``<results>/config.yaml`` (its selection rooms, tasks and
  ``select_every``, robot, episode limit); its runs from ``runs=`` or the run folder that config names
  (:func:`fanav_trl.protocol.run_root_of`).
* The snapshots are those the selection scores (multiples of ``select_every`` and each run's last; all
  with ``select_every=0``) of the comparison's ``seeds``, at the steps every seed has.
* ``cached_only=true`` (the default) refuses, in one line, when a snapshot has no cached validation
  result (the curve then costs no episode); ``cached_only=false`` evaluates those snapshots, ``workers``
  at a time.  A selection run with ``launcher=ray`` leaves no local caches: evaluate them here then.
* Per method and step: SR and CR over seeds x tasks with 95% bootstrap intervals (seeds, then tasks;
  :func:`fanav_trl.stats.rate_interval`), and each method minus ``against`` paired per task (seed i with
  seed i, :func:`fanav_trl.stats.paired_difference`).  Several selection rooms: their mean (``Overall``).

Output in ``out`` (default ``<results>/budget``): ``budget.csv`` (one row per method and step),
``budget.md``, ``budget.png`` (:func:`fanav_trl.plots.save_budget_figure`).
"""

from __future__ import annotations

import csv
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.evaluate import cache_file, evaluate_cached  # noqa: E402
from fanav_trl.learn.methods import METHODS  # noqa: E402
from fanav_trl.plots import save_budget_figure  # noqa: E402
from fanav_trl.protocol import data_path, run_root_of, validation_kwargs  # noqa: E402
from fanav_trl.report import OUTCOME_KEYS, outcome_stack  # noqa: E402
from fanav_trl.stats import overall_paired_difference, overall_rate_interval  # noqa: E402


@dataclass
class Config:
    results: str = "results/full"  # a comparison's results folder (its config.yaml)
    runs: str = ""  # its run folder (runs/compare_<name>_<hash>); "" = the one config.yaml names
    methods: list[str] = field(default_factory=list)  # [] = every method of the run folder, in METHODS order
    against: str = "bc"  # the paired baseline ("" = none)
    cached_only: bool = True  # refuse a snapshot without a cached validation result (nothing is evaluated)
    n_boot: int = 4000
    out: str = ""  # "" = <results>/budget
    workers: int = 1  # evaluations at a time (cached_only=false)


def snapshots(run_root: Path, methods: list[str], every: int, seeds: list[int]
              ) -> dict[str, dict[int, list[tuple[int, Path]]]]:
    """``{method: {step: [(seed, actor file), ...]}}`` over the comparison's ``seeds``: the snapshots its
    selection scores (``every`` 0: all; else the multiples of ``every`` and each run's last, as
    :func:`fanav_trl.protocol.stage_select`) at the steps every seed has."""
    out = {}
    for m in methods:
        per_seed = {}
        for seed in seeds:
            d = run_root / m / f"seed_{seed}"
            steps = {int(p.stem.split("_")[-1]): p for p in (d / "actors").glob("actor_*.pt")
                     if p.stem.split("_")[-1].isdigit()}
            if steps:
                last = max(steps)
                per_seed[seed] = {s: p for s, p in steps.items() if not every or s % every == 0 or s == last}
        if not per_seed:
            raise SystemExit(f"runs={run_root}: no {m}/seed_<s>/actors snapshot of seeds {seeds}; name the "
                             "comparison's run folder")
        common = sorted(set.intersection(*(set(v) for v in per_seed.values())))
        if not common:
            raise SystemExit(f"runs={run_root}: the {m} seeds share no scored snapshot (select_every={every})")
        out[m] = {st: [(s, per_seed[s][st]) for s in sorted(per_seed)] for st in common}
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    cfg = parse_config(Config, sys.argv[1:] if argv is None else argv)
    results = Path(cfg.results)
    if not (results / "config.yaml").is_file():
        raise SystemExit(f"results={results}: no config.yaml; pass a folder written by recipes/compare.py")
    comp = yaml.safe_load((results / "config.yaml").read_text())
    if comp.get("select") != "validation":
        raise SystemExit(f"results={results}: its comparison used select={comp.get('select')!r}; only "
                         "select=validation scores snapshots on validation tasks")
    run_root = Path(cfg.runs) if cfg.runs else run_root_of(comp, data_path(comp))
    if not run_root.is_dir():
        raise SystemExit(f"runs={run_root}: no such folder; give runs=<the comparison's run folder>")
    bad = [m for m in cfg.methods if m not in METHODS]
    if bad:
        raise SystemExit(f"methods={cfg.methods}: {bad} not in {list(METHODS)}")
    methods = cfg.methods or [m for m in METHODS if (run_root / m).is_dir()]
    if cfg.against and cfg.against not in methods:
        raise SystemExit(f"against={cfg.against!r} is not among the methods {methods}; add it or set against=")
    snaps = snapshots(run_root, methods, int(comp["select_every"]), [int(x) for x in comp["seeds"]])
    kwargs = validation_kwargs(comp, comp["select_rooms"], comp["select_tasks"])
    files = [p for per in snaps.values() for pairs in per.values() for _, p in pairs]
    missing = [p for p in files if not cache_file(p, **kwargs).is_file()]
    if missing and cfg.cached_only:
        raise SystemExit(f"{len(missing)} of {len(files)} snapshots have no cached validation result (e.g. "
                         f"{missing[0]}); rerun the comparison's selection, or set cached_only=false to evaluate them")
    print(f"[budget] {len(files)} snapshots, {len(missing)} to evaluate on {kwargs['tasks']} validation tasks of "
          f"{kwargs['scenarios']}")
    res = dict(zip(files, evaluate_cached(files, workers=cfg.workers, **kwargs), strict=True))
    rooms = list(kwargs["scenarios"])

    def stacks(pairs, metric):
        return {r: outcome_stack([res[p] for _, p in pairs], r, OUTCOME_KEYS[metric]) for r in rooms}

    rows = []
    for m, per in snaps.items():
        for step, pairs in per.items():
            row = {"method": METHODS[m].display, "step": step, "seeds": len(pairs)}
            for metric in ("SR", "CR"):
                row[metric], row[f"{metric}_lo"], row[f"{metric}_hi"] = overall_rate_interval(
                    stacks(pairs, metric), n_boot=cfg.n_boot, seed=0)
                base = snaps.get(cfg.against, {}).get(step)
                if m != cfg.against and base and [s for s, _ in base] == [s for s, _ in pairs]:
                    a = {r: v.reshape(len(pairs), -1) for r, v in stacks(pairs, metric).items()}
                    b = {r: v.reshape(len(base), -1) for r, v in stacks(base, metric).items()}
                    row[f"d{metric}"], row[f"d{metric}_lo"], row[f"d{metric}_hi"] = overall_paired_difference(
                        a, b, n_boot=cfg.n_boot, seed=0)
            rows.append(row)
    out = Path(cfg.out) if cfg.out else results / "budget"
    out.mkdir(parents=True, exist_ok=True)
    fields = ["method", "step", "seeds"] + [f"{p}{m}{s}" for p in ("", "d") for m in ("SR", "CR")
                                            for s in ("", "_lo", "_hi")]
    with open(out / "budget.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        w.writerows({k: (f"{v:.2f}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows)
    base = METHODS[cfg.against].display if cfg.against else ""
    where = f"{kwargs['tasks']} validation tasks of {', '.join(map(str, rooms))}"
    fmt = "{:.1f} [{:.1f}, {:.1f}]".format
    dfmt = "{:+.1f} [{:+.1f}, {:+.1f}]".format
    md = [f"**Validation rates against the update budget** ({where}; each method's seeds at every scored "
          f"snapshot, 95% bootstrap over seeds then tasks" + (f"; paired differences against {base}" if base else "")
          + f"). Run folder `{run_root}`.", "",
          "| method | updates | seeds | SR | CR |" + (f" SR - {base} | CR - {base} |" if base else ""),
          "|---|---|---|---|---|" + ("---|---|" if base else "")]
    for r in rows:
        diff = (" | ".join(dfmt(r[f"d{x}"], r[f"d{x}_lo"], r[f"d{x}_hi"]) if f"d{x}" in r else "" for x in ("SR", "CR"))
                if base else "")
        md.append(f"| {r['method']} | {r['step']} | {r['seeds']} | {fmt(r['SR'], r['SR_lo'], r['SR_hi'])} | "
                  f"{fmt(r['CR'], r['CR_lo'], r['CR_hi'])} |" + (f" {diff} |" if base else ""))
    md += ["", "Command: `python recipes/budget_curve.py " + " ".join(sys.argv[1:] if argv is None else argv) + "`"]
    (out / "budget.md").write_text("\n".join(md) + "\n")
    save_budget_figure(out / "budget.png", rows, title=f"Validation rates against updates ({where})")
    print("\n".join(md))
    return rows


if __name__ == "__main__":
    main()
