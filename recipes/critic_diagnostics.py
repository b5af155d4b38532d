"""What the critics of a set of runs had learned: the logged value diagnostics, per method, over seeds.

Usage::

    python recipes/critic_diagnostics.py runs/compare_session_deab2c4c
    python recipes/critic_diagnostics.py runs/iql_ca steps=10000,20000,30000 out=results/session/critic.md

The argument is a folder of runs: ``<method>/seed_<s>/`` (what ``recipes/compare.py`` writes), or
``seed_<s>/`` (``recipes/train.py seeds=...``), or one run folder.  Every run's ``logs/scalars/*.csv``
(written by training at each ``log_every`` step, see :func:`fanav_trl.learn.training.diagnostics`) is
read at the requested ``steps`` (default: the last logged step) and printed as mean ± std over seeds:

* ``v_exp`` / ``v_col`` / ``v_precrash``: mean V(s) on fixed D_exp, D_col and last-before-crash states;
* ``q_crash`` against ``r_crash``: min target Q on the crash transitions and their reward (Q should
  converge to r_c there: the episode terminates);
* ``adv_exp_mean`` / ``adv_exp_std`` / ``adv_col_mean``: A = min Q_target - V on D_exp / D_col rows;
* ``ess_exp``: effective sample size of the actor's weights exp(beta A) on D_exp rows, in (0, 1]
  (1 = uniform weights: the actor term is then plain behaviour cloning of D_exp).

Reads only; writes ``out`` (markdown) if given.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

KEYS = ("v_exp", "v_col", "v_precrash", "q_crash", "r_crash", "adv_exp_mean", "adv_exp_std",
        "adv_col_mean", "ess_exp")


def find_runs(root: Path) -> dict[str, list[Path]]:
    """``{method: [run folders]}``; a folder is a run if it holds ``logs/scalars``."""
    if (root / "logs" / "scalars").is_dir():
        return {root.name: [root]}
    seeds = sorted(p for p in root.glob("seed_*") if (p / "logs" / "scalars").is_dir())
    if seeds:
        return {root.name: seeds}
    out = {}
    for m in sorted(p for p in root.iterdir() if p.is_dir()):
        runs = sorted(p for p in m.glob("seed_*") if (p / "logs" / "scalars").is_dir())
        if runs:
            out[m.name] = runs
    if not out:
        raise SystemExit(f"{root}: no run folders (logs/scalars) under it; pass a folder written by "
                         f"recipes/train.py or recipes/compare.py")
    return out


def read_scalar(run: Path, key: str) -> dict[int, float]:
    path = run / "logs" / "scalars" / f"{key}.csv"
    if not path.is_file():
        return {}
    with open(path) as f:
        return {int(float(r[0])): float(r[1]) for r in csv.reader(f) if len(r) >= 2}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    pos = [a for a in argv if "=" not in a]
    opts = dict(a.split("=", 1) for a in argv if "=" in a)
    unknown = set(opts) - {"steps", "out"}
    if len(pos) != 1 or unknown:
        raise SystemExit("usage: python recipes/critic_diagnostics.py <runs folder> [steps=a,b,c] [out=file.md]"
                         + (f"; unknown setting(s) {sorted(unknown)}" if unknown else ""))
    root = Path(pos[0])
    if not root.is_dir():
        raise SystemExit(f"{root} is not a folder; pass a run folder or a folder of runs")
    runs = find_runs(root)
    steps = [int(float(s)) for s in opts.get("steps", "").split(",") if s]
    lines = [f"**Critic diagnostics of {root}** (mean ± std over seeds; at each step)", "",
             "| method | seeds | step | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 3) + "|"]
    for method, folders in runs.items():
        logs = [{k: read_scalar(r, k) for k in KEYS} for r in folders]
        if not any(logs[0][k] for k in KEYS):
            continue  # BC runs log no critic
        last = max(max(v) for v in logs[0].values() if v)
        for step in steps or [last]:
            cells = []
            for k in KEYS:
                vals = [lg[k][step] for lg in logs if step in lg[k]]
                cells.append(f"{np.mean(vals):.3f} ± {np.std(vals):.3f}" if vals else "-")
            lines.append(f"| {method} | {len(folders)} | {step} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(text)
    if "out" in opts:
        Path(opts["out"]).write_text(text + "\n")
        print(f"wrote {opts['out']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
