"""The data-protocol factorial: train, validate and diagnose each cell of ``recipes/configs/factorial.yaml``.

Usage::

    python recipes/factorial.py                              # every cell, in the file's order
    python recipes/factorial.py cells=rl_natural,demo_noise_natural_t10
    python recipes/factorial.py summary_only=true            # only rebuild <out>/summary.md
    python recipes/factorial.py config=my_factorial.yaml     # another cell table

Per cell ``<out>/<cell>/`` (each step is skipped when its output exists, so a killed run resumes
where it stopped; the training itself resumes from its checkpoints):

1. ``train/``: ``recipes/compare.py budget=<budget> mode=train dataset=... methods=... seeds=...`` with
   the cell's ``train`` overrides, runs under ``run_root`` (default ``runs/factorial/<cell>``);
2. ``val_<method>/``: ``recipes/evaluate.py`` on the *validation* tasks of ``rooms`` (``tasks`` per
   room, one trial, every seed's final actor);
3. ``critic_actor.md`` / ``.json`` / ``_value_map.png``: ``recipes/critic_diagnostics.py`` (ESS,
   action contrast, policy distances);
4. ``validation.md`` / ``.csv``: ``recipes/paired_validation.py`` (rates and paired differences
   against BC and IQL-SO; a method in ``reuse`` takes another cell's ``val_<method>``).

Then ``<out>/summary.md`` / ``summary.csv``: one row per cell (Overall SR / CR per method, IQL-CA's
paired differences against BC and IQL-SO with 95% intervals, ESS and action contrast), and
``<out>/progress.log`` records every step with its wall time.  Evaluation trials are never run.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fanav_trl.config import parse_config  # noqa: E402

PY = sys.executable
LABELS = {"bc": "BC", "iql_so": "IQL-SO", "iql_ca": "IQL-CA", "iql_dm": "IQL-DM"}
TRAIN_KEYS = {"temperature", "reward_scale", "steps", "ratio", "expectile", "batch_size", "precision", "compile"}


@dataclass
class FactorialOptions:
    """The command line (``key=value``, typed and checked by :mod:`fanav_trl.config`)."""

    config: str = "recipes/configs/factorial.yaml"  # the cell table (relative to the repository, or a path)
    cells: list[str] = field(default_factory=list)  # run these cells only, in this order; empty: every cell
    summary_only: bool = False  # only rebuild <out>/summary.md / .csv from what is there


def load(argv: list[str]) -> tuple[dict, list[str], bool]:
    opts = parse_config(FactorialOptions, argv)
    path = Path(opts.config) if Path(opts.config).is_absolute() or Path(opts.config).is_file() else ROOT / opts.config
    if not path.is_file():
        raise SystemExit(f"factorial.py: config={path} does not exist; pass a cell table like "
                         "recipes/configs/factorial.yaml")
    cfg = yaml.safe_load(path.read_text())
    names = list(opts.cells) or list(cfg["cells"])
    unknown = [c for c in names if c not in cfg["cells"]]
    if unknown:
        raise SystemExit(f"factorial.py: cells {unknown} are not in {path}; its cells: {list(cfg['cells'])}")
    for name, cell in cfg["cells"].items():
        extra = set(cell.get("train", {})) - TRAIN_KEYS
        if extra:
            raise SystemExit(f"factorial.py: cell {name}: train keys {sorted(extra)} unknown; use {sorted(TRAIN_KEYS)}")
        reuse = cell.get("reuse", {})
        missing = [m for m in reuse if m not in cfg["cells"].get(reuse[m], {}).get("methods", [])]
        if missing:
            raise SystemExit(f"factorial.py: cell {name}: reuse {missing} names a cell that does not train that method")
        other = {m: c for m, c in reuse.items() if cfg["cells"][c]["dataset"] != cell["dataset"]}
        if other:
            raise SystemExit(f"factorial.py: cell {name}: reuse {other} names a cell trained on another dataset; "
                             f"reuse only a cell with dataset: {cell['dataset']}")
    return cfg, names, opts.summary_only


def log(out: Path, msg: str) -> None:
    line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
    print(line, flush=True)
    with open(out / "progress.log", "a") as f:
        f.write(line + "\n")


def step(out: Path, what: str, cmd: list[str]) -> None:
    """Run one recipe as a child process (its own memory, its own threads); stop the driver if it fails."""
    shown = " ".join(["python", *cmd[1:]])
    log(out, f"start {what}: {shown}")
    t0 = time.time()
    rc = subprocess.call(cmd, cwd=ROOT)
    if rc != 0:
        log(out, f"FAILED {what} (exit {rc}); fix it and rerun: finished steps are kept")
        raise SystemExit(rc)
    log(out, f"done {what} in {time.time() - t0:.0f} s")


def _results_name(folder: Path) -> str:
    """compare.py's ``name``: a folder under ``results/`` is named relative to it, any other one absolutely."""
    return str(folder.relative_to("results")) if folder.parts[0] == "results" else str(folder.resolve())


def run_cell(cfg: dict, name: str, out: Path) -> None:
    cell = cfg["cells"][name]
    folder, dataset = out / name, cell["dataset"]
    if not (Path(dataset) / "metadata.json").is_file():
        log(out, f"skip {name}: dataset {dataset} is not collected yet (see recipes/collect.py)")
        return
    folder.mkdir(parents=True, exist_ok=True)
    run_root = cell.get("run_root", f"runs/factorial/{name}")
    seeds = ",".join(str(s) for s in cfg["seeds"])
    if not (folder / "train" / "train_timing.json").is_file():
        overrides = [f"train.{k}={v}" for k, v in cell.get("train", {}).items()]
        step(out, f"{name} train", [PY, "recipes/compare.py", f"budget={cfg['budget']}", "mode=train",
                                    f"dataset={dataset}", f"methods={','.join(cell['methods'])}", f"seeds={seeds}",
                                    f"name={_results_name(folder / 'train')}",
                                    f"run_root={run_root}", *overrides])
    for m in cell["methods"]:
        if not (folder / f"val_{m}" / "table.md").is_file():
            step(out, f"{name} validate {m}", [PY, "recipes/evaluate.py", f"{run_root}/{m}", "split=validation",
                                               f"rooms={','.join(cfg['rooms'])}", "trials=1", f"tasks={cfg['tasks']}",
                                               f"out={folder}/val_{m}", f"workers={cfg['workers']}"])
    if not (folder / "critic_actor.json").is_file():
        step(out, f"{name} diagnostics", [PY, "recipes/critic_diagnostics.py", run_root, f"dataset={dataset}",
                                          f"out={folder}/critic_actor.md"])
    folders = {m: out / cell.get("reuse", {}).get(m, name) / f"val_{m}" for m in
               list(cell.get("reuse", {})) + list(cell["methods"])}
    order = [m for m in LABELS if m in folders]
    against = ",".join(LABELS[m] for m in ("bc", "iql_so") if m in folders)
    step(out, f"{name} paired", [PY, "recipes/paired_validation.py",
                                 *[f"{LABELS[m]}={folders[m]}" for m in order], f"against={against}",
                                 f"out={folder}/validation.md"])


def _ci(row: dict | None) -> str:
    return "—" if row is None else f"{row['mean']:+.1f} [{row['lo']:+.1f}, {row['hi']:+.1f}]"


def summary(cfg: dict, out: Path) -> None:
    """One row per finished cell: what separates IQL-CA from BC and IQL-SO, and what reached the actor."""
    rows, lines = [], []
    head = ("| cell | data | train | BC SR / CR | IQL-SO SR / CR | IQL-CA SR / CR | IQL-CA − BC SR | IQL-CA − BC CR "
            "| IQL-CA − IQL-SO CR | ESS (IQL-CA) | Q span near obstacles |")
    lines += [f"Factorial summary: Overall over {', '.join(cfg['rooms'])} validation tasks ({cfg['tasks']} per room, "
              f"seeds {cfg['seeds']}, budget `{cfg['budget']}`); rates and paired differences in percentage points "
              "with 95% bootstrap intervals (seeds, then tasks).", "", head, "|---" * 11 + "|"]
    for name, cell in cfg["cells"].items():
        csv_path = out / name / "validation.csv"
        if not csv_path.is_file():
            continue
        with open(csv_path) as f:
            recs = [dict(r, mean=float(r["mean"]), lo=float(r["lo"]), hi=float(r["hi"])) for r in csv.DictReader(f)]
        get = {(r["kind"], r["policy"], r["baseline"], r["room"], r["metric"]): r for r in recs}

        def rate(label, get=get):
            sr, cr = get.get(("rate", label, "", "Overall", "SR")), get.get(("rate", label, "", "Overall", "CR"))
            return "—" if sr is None else f"{sr['mean']:.1f} / {cr['mean']:.1f}"

        diag_path = out / name / "critic_actor.json"
        diag = json.loads(diag_path.read_text()) if diag_path.is_file() else {}
        ca = diag.get("critics", {}).get("iql_ca", {}).get("runs", [])
        ess = sum(r["ess"] for r in ca) / len(ca) if ca else float("nan")
        span = sum(r["contrast_median_span"] for r in ca) / len(ca) if ca else float("nan")
        d_bc_sr = get.get(("paired", "IQL-CA", "BC", "Overall", "SR"))
        d_bc_cr = get.get(("paired", "IQL-CA", "BC", "Overall", "CR"))
        d_so_cr = get.get(("paired", "IQL-CA", "IQL-SO", "Overall", "CR"))
        train = ", ".join(f"{k}={v}" for k, v in cell.get("train", {}).items()) or "paper (T=1, r×1)"
        lines.append(f"| {name} | {cell['dataset']} | {train} | {rate('BC')} | {rate('IQL-SO')} | {rate('IQL-CA')} "
                     f"| {_ci(d_bc_sr)} | {_ci(d_bc_cr)} | {_ci(d_so_cr)} | {ess:.3f} | {span:.2f} |")
        row = {"cell": name, "dataset": cell["dataset"], "train": train, "ess_iql_ca": ess, "q_span_iql_ca": span}
        for key, d in (("ca_minus_bc_sr", d_bc_sr), ("ca_minus_bc_cr", d_bc_cr), ("ca_minus_so_cr", d_so_cr)):
            row.update({f"{key}_{s}": (None if d is None else d[s]) for s in ("mean", "lo", "hi")})
        rows.append(row)
    lines += ["", "Per cell: `<cell>/validation.md` (every room), `<cell>/critic_actor.md` (diagnostics), "
              "`<cell>/train/` (training command, config, wall time); the cell table is "
              "`recipes/configs/factorial.yaml`, the driver `python recipes/factorial.py`."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    if rows:
        with open(out / "summary.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)


def main(argv=None) -> int:
    cfg, names, summary_only = load(sys.argv[1:] if argv is None else list(argv))
    os.chdir(ROOT)  # every path of the cell table (and of the child recipes' commands) is relative to the repo
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    if not summary_only:
        for name in names:
            run_cell(cfg, name, out)
            summary(cfg, out)
    summary(cfg, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
