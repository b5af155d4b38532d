"""Rates and paired per-task differences of several evaluated run folders (e.g. on validation tasks).

Usage::

    python recipes/paired_validation.py BC=results/x/val_bc IQL-SO=results/x/val_iql_so \
        IQL-CA=results/x/val_iql_ca against=BC,IQL-SO out=results/x/validation.md

Each ``label=folder`` is an output folder of ``recipes/evaluate.py`` (its ``seed_<s>.json`` files:
every episode's outcome per room); all folders must hold the same seeds, rooms and tasks.  Writes
``out`` (markdown) and a CSV beside it: SR / CR per room and Overall with 95% bootstrap intervals
(:func:`fanav_trl.stats.rate_interval`: seeds, then tasks, resampled), and every label's paired
difference against each ``against`` label (:func:`fanav_trl.stats.paired_difference`: seed ``i`` with
seed ``i``, the same tasks).  Reads only evaluation outputs; runs nothing.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

from fanav_trl.stats import overall_paired_difference, overall_rate_interval, paired_difference, rate_interval

METRICS = (("SR", "success"), ("CR", "collision"))


def read_folder(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    """``{room: {outcome: [seeds, trials, tasks] bool}}`` from an evaluate.py folder's seed files."""
    files = sorted(folder.glob("seed_*.json"), key=lambda p: int(p.stem.split("_")[1]))
    if not files:
        raise SystemExit(f"{folder}: no seed_<s>.json files; pass a folder written by recipes/evaluate.py")
    runs = [json.loads(f.read_text())["episodes"] for f in files]
    return {room: {m: np.array([r[room][m] for r in runs], bool) for _, m in METRICS} for room in runs[0]}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    opts = dict(a.split("=", 1) for a in argv)
    out = Path(opts.pop("out", "paired_validation.md"))
    against = [x for x in opts.pop("against", "").split(",") if x]
    if len(opts) < 2:
        raise SystemExit("name at least two label=<evaluate.py folder> pairs, e.g. BC=results/x/val_bc IQL-CA=...")
    data = {label: read_folder(Path(folder)) for label, folder in opts.items()}
    bad = [a for a in against if a not in data]
    if bad:
        raise SystemExit(f"against={','.join(bad)} is not one of the labels {list(data)}")
    rooms = list(next(iter(data.values())))
    shapes = {label: {r: d[r]["success"].shape for r in rooms} for label, d in data.items()}
    if len({json.dumps(s) for s in shapes.values()}) != 1:
        raise SystemExit(f"the folders differ in seeds / rooms / tasks: {shapes}; evaluate them alike")
    rows, lines = [], []
    head = "| policy | " + " | ".join(f"{r} {k}" for r in rooms + ["Overall"] for k, _ in METRICS) + " |"
    lines += ["Rates (%) with 95% bootstrap intervals (seeds, then tasks)", "", head,
              "|---" * (1 + 2 * (len(rooms) + 1)) + "|"]
    for label, d in data.items():
        for k, m in METRICS:
            for r in rooms:
                mean, lo, hi = rate_interval(d[r][m])
                rows.append({"kind": "rate", "policy": label, "baseline": "", "room": r, "metric": k,
                             "mean": mean, "lo": lo, "hi": hi})
            mean, lo, hi = overall_rate_interval({r: d[r][m] for r in rooms})
            rows.append({"kind": "rate", "policy": label, "baseline": "", "room": "Overall", "metric": k,
                         "mean": mean, "lo": lo, "hi": hi})
        by = {(x["room"], x["metric"]): x for x in rows if x["policy"] == label and x["kind"] == "rate"}
        cells = [f"{by[(r, k)]['mean']:.1f} [{by[(r, k)]['lo']:.1f}, {by[(r, k)]['hi']:.1f}]"
                 for r in rooms + ["Overall"] for k, _ in METRICS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for base in against:
        lines += ["", f"Paired differences against {base} (percentage points, 95% intervals)", "", head,
                  "|---" * (1 + 2 * (len(rooms) + 1)) + "|"]
        for label, d in data.items():
            if label == base:
                continue
            b = data[base]
            flat = {r: {m: (d[r][m].reshape(len(d[r][m]), -1), b[r][m].reshape(len(b[r][m]), -1))
                        for _, m in METRICS} for r in rooms}
            cells = []
            for r in rooms + ["Overall"]:
                for k, m in METRICS:
                    if r == "Overall":
                        mean, lo, hi = overall_paired_difference({q: flat[q][m][0] for q in rooms},
                                                                 {q: flat[q][m][1] for q in rooms})
                    else:
                        mean, lo, hi = paired_difference(*flat[r][m])
                    rows.append({"kind": "paired", "policy": label, "baseline": base, "room": r, "metric": k,
                                 "mean": mean, "lo": lo, "hi": hi})
                    cells.append(f"{mean:+.1f} [{lo:+.1f}, {hi:+.1f}]")
            lines.append(f"| {label} - {base} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"Command: `python recipes/paired_validation.py {' '.join(argv)}`\n\n" + text)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
