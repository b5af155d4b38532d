"""Every policy of a comparison and its shielded variants in one table and one SR-against-CR figure, with
paired differences against BC and IQL-CA (issue 16, item 3).

Usage::

    python recipes/tradeoff.py results=results/full \
        shielded="BC + shield=results/shield/bc_full_trials,IQL-CA + shield=results/shield/iql_ca_full_trials" \
        out=results/full/tradeoff

Every setting is a field of :class:`Config` (``key=value``, :func:`fanav_trl.config.parse_config`).

* The methods are those of ``<results>/episodes.json`` (what ``recipes/compare.py`` wrote: every
  published method's per-seed evaluation episodes, the evaluation trials); the shielded rows are the
  per-seed results ``recipes/shield_trials.py`` wrote in each ``shielded`` folder
  (``<method>_seed<s>.json``, the same trials and tasks).  Nothing is evaluated here.
* Rates with 95% bootstrap intervals (seeds, then the tasks of every trial; ``Overall`` the mean over
  rooms) and paired per-task differences of every row against BC and against IQL-CA
  (:func:`fanav_trl.report.paired_rows`; seed i with seed i; ``baselines=`` names others, e.g. a shielded
  label to pair two shields), as the comparison's own tables; the
  shield's intervention rate per room (% of robot-steps whose action it replaced, mean over seeds).

Output in ``out``: ``table_ci.md`` / ``.csv``, ``paired.md`` / ``.csv``, ``tradeoff.png``,
``interventions.md``, ``config.json``.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.evaluate import EvalResult  # noqa: E402
from fanav_trl.learn.methods import METHODS  # noqa: E402
from fanav_trl.report import Label, ci_table, paired_rows, write_ci, write_paired  # noqa: E402


@dataclass
class Config:
    results: str = "results/full"  # a comparison's results folder (its episodes.json)
    shielded: str = ""  # "<label>=<shield_trials out folder>,..." ("" = the methods only)
    out: str = "results/full/tradeoff"
    n_boot: int = 4000
    baselines: str = "bc,iql_ca"  # each row is paired against these: method keys or shielded labels, in order


def load_methods(results: Path) -> dict[str, list[EvalResult]]:
    """method key -> per-seed EvalResults (seed order) from ``<results>/episodes.json``."""
    path = results / "episodes.json"
    if not path.is_file():
        raise SystemExit(f"tradeoff.py: {path} does not exist; run recipes/compare.py for {results} first")
    data = json.loads(path.read_text())
    keys = {spec.display: name for name, spec in METHODS.items()}
    unknown = sorted(set(data) - set(keys))
    if unknown:
        raise SystemExit(f"tradeoff.py: {path} names methods {unknown} that no METHODS entry displays as")
    return {keys[m]: [EvalResult.from_json({"episodes": per[s], "rates": {}}) for s in sorted(per, key=int)]
            for m, per in data.items()}


def load_shielded(spec: str) -> tuple[dict[str, list[EvalResult]], dict[str, dict]]:
    """label -> per-seed EvalResults, and label -> room -> mean intervention rate (%), of each folder."""
    evals, rates = {}, {}
    for item in (x for x in spec.split(",") if x.strip()):
        label, sep, folder = item.partition("=")
        folder = Path(folder.strip())
        files = sorted(folder.glob("*_seed*.json"), key=lambda p: int(p.stem.rsplit("_seed", 1)[1]))
        if not sep or not label.strip() or not files:
            raise SystemExit(f"tradeoff.py: shielded entry {item!r} must be <label>=<a shield_trials folder with "
                             "<method>_seed<s>.json files>")
        runs = [json.loads(f.read_text()) for f in files]
        evals[Label(label.strip())] = [EvalResult.from_json(r["result"]) for r in runs]
        rooms = runs[0]["per_room"]
        rates[label.strip()] = {room: float(np.mean([r["per_room"][room]["rate"] for r in runs])) for room in rooms}
    return evals, rates


def baseline_keys(spec: str, evals: dict) -> list:
    """The ``evals`` keys that ``baselines`` names (a method key such as ``bc``, or a shielded row's label); a
    method that is not published is skipped (as :func:`fanav_trl.report.paired_rows` does), any other name refused."""
    keys = []
    for name in (x.strip() for x in spec.split(",") if x.strip()):
        if name in METHODS:
            keys.append(name)
            continue
        label = next((k for k in evals if isinstance(k, Label) and k == name), None)
        if label is None:
            raise SystemExit(f"tradeoff.py: baselines entry {name!r} is neither a method key ({', '.join(METHODS)}) "
                             f"nor a shielded label ({', '.join(k for k in evals if isinstance(k, Label)) or 'none'})")
        keys.append(label)
    return keys


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_config(Config, sys.argv[1:] if argv is None else argv)
    out = Path(cfg.out)
    evals = load_methods(Path(cfg.results))
    shielded, interventions = load_shielded(cfg.shielded)
    clash = sorted(set(shielded) & ({METHODS[m].display for m in evals} | set(METHODS)))  # "BC" or "dwbc"
    if clash:
        raise SystemExit(f"tradeoff.py: shielded labels {clash} are method names; label them e.g. 'BC + shield'")
    evals.update(shielded)
    rooms = list(next(iter(evals.values()))[0].episodes)
    first = next(iter(evals.values()))
    trials, tasks = first[0].episodes[rooms[0]].shape
    shape = f"{len(first)} seed(s) x {trials} trials x {tasks} tasks per room"
    out.mkdir(parents=True, exist_ok=True)
    ci = ci_table(evals, rooms, cfg.n_boot)
    write_ci(out, ci, f"Every policy with 95% bootstrap intervals (seeds, then the tasks of every trial); {shape}")
    from fanav_trl.plots import save_tradeoff_figure  # matplotlib only where a figure is drawn

    save_tradeoff_figure(out / "tradeoff.png", {m: {f"{r} {mt}": per[r][mt] for r in per for mt in ("SR", "CR")}
                                                for m, per in ci.items()}, [*rooms, "Overall"],
                         title=f"SR against CR, 95% bootstrap; {shape}")
    rows = paired_rows(evals, rooms, cfg.n_boot, baselines=baseline_keys(cfg.baselines, evals))
    write_paired(out, rows, rooms, f"Paired per task, seed i with seed i; rows from {cfg.results}/episodes.json and "
                                   f"the shielded folders; {shape}.")
    lines = ["**The shield's intervention rate (% of robot-steps whose action it replaced, mean over seeds)**", "",
             "| policy | " + " | ".join(rooms) + " |", "|---" * (len(rooms) + 1) + "|"]
    for label, per in interventions.items():
        lines.append(f"| {label} | " + " | ".join(f"{per[r]:.2f}" for r in rooms) + " |")
    (out / "interventions.md").write_text("\n".join(lines) + "\n")
    (out / "config.json").write_text(json.dumps({**asdict(cfg), "rows": list(ci)}, indent=1) + "\n")
    print((out / "table_ci.md").read_text())
    print((out / "paired.md").read_text())
    return {"ci": ci, "paired": rows, "interventions": interventions}


if __name__ == "__main__":
    main()
