"""The comparison's tables: Table-III rates, bootstrap intervals, paired differences, the rho sweep.

Every builder takes ``evals``: method name (a key of :data:`fanav_trl.learn.methods.METHODS`, e.g.
``"iql_ca"``) -> one :class:`~fanav_trl.evaluate.EvalResult` per training seed (seed order is the
pairing order), and the room names to tabulate.  Rows are keyed by each method's display name
(``METHODS[m].display``, e.g. ``"IQL-CA"``).  Rates are in %, differences in percentage points.

* :func:`rates_table` -- the paper's Table III: per room mean +- *population* std over the seeds x
  trials rates (one seed: exactly the paper's std over its 3 trials), and ``Overall`` as the paper;
  :func:`side_by_side` puts the paper's own rows (``results/paper/table3.csv``) beside ours;
* :func:`per_model_table` / :func:`per_model_note` -- the paper's aggregation: one trained model per
  row, mean +- std over *its* trials only, and how far that one-model number moves between seeds;
* :func:`ci_table` / :func:`write_ci` -- the same rates with 95% bootstrap intervals
  (:func:`fanav_trl.stats.rate_interval`: seeds, then the tasks of every trial, resampled);
* :func:`paired_rows` / :func:`write_paired` -- per-task paired differences of every method against
  each baseline (:func:`fanav_trl.stats.paired_difference`), with :func:`resolution_note`: the
  difference a budget can resolve;
* :func:`write_tables` -- all of the above for one comparison, into one folder;
* :func:`sweep_row` / :func:`write_sweep` -- one policy's validation SR / CR per rho, mean over rooms;
* :func:`bc_check` (is the BC baseline within 10 points of its data policy?), :func:`episodes_json`,
  :func:`rooms_line` (which room files the columns are).

The CSV files are written with :class:`csv.DictWriter` (``\\n`` line ends, 2 decimals); the Markdown
writers return the text they wrote.  Imports no simulator and no learner beyond the method specs.

Example::

    >>> import numpy as np, torch
    >>> from tensordict import TensorDict
    >>> from fanav_trl.evaluate import EvalResult
    >>> def result(n_success):  # 1 trial of 4 tasks in SEnv1, the rest collide
    ...     s = torch.zeros(1, 4, dtype=torch.bool); s[0, :n_success] = True
    ...     td = TensorDict({"success": s, "collision": ~s, "timeout": torch.zeros_like(s)}, batch_size=[1, 4])
    ...     return EvalResult(episodes={"SEnv1": td}, rates={})
    >>> evals = {"bc": [result(2), result(3)], "iql_ca": [result(4), result(4)]}   # 2 seeds each
    >>> t = rates_table(evals, ["SEnv1"])
    >>> t["BC"]["SEnv1"]["SR"], t["IQL-CA"]["Overall"]["CR"]
    ((62.5, 12.5), (0.0, 0.0))
    >>> row = paired_rows(evals, ["SEnv1"], n_boot=200)[0]
    >>> row["method"], row["baseline"], row["room"], row["metric"], row["diff"]
    ('IQL-CA', 'BC', 'SEnv1', 'SR', 37.5)
"""

from __future__ import annotations

import csv
import hashlib
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fanav_trl.evaluate import EvalResult, format_table, read_table, write_table
from fanav_trl.learn.methods import method_spec
from fanav_trl.stats import (
    METRICS,
    overall,
    overall_paired_difference,
    overall_rate_interval,
    paired_difference,
    rate_interval,
    room_rates,
)

__all__ = ["OUTCOME_KEYS", "Label", "display_name", "outcome_stack", "rates_table", "side_by_side", "per_model_table",
           "per_model_note", "ci_table", "write_ci",
           "paired_rows", "resolution_note", "write_paired", "write_tables", "sweep_row", "write_sweep", "bc_check",
           "bc_line", "episodes_json", "rooms_line"]

OUTCOME_KEYS = {"SR": "success", "CR": "collision", "TR": "timeout"}  # metric -> episode column
PAPER_NOTE = "paper: Table III of the paper (results/paper/table3.csv), 1 policy x 3 trials x 50 tasks"

Evals = Mapping[str, Sequence[EvalResult]]  # method -> one result per seed


class Label(str):
    """A row of the tables that is no method (e.g. ``Label("BC + shield")``, ``recipes/tradeoff.py``): an
    ``Evals`` key that :func:`display_name` shows as it is (a plain unknown name is refused)."""


def display_name(method: str) -> str:
    """The name of ``method`` in tables and figures (``"iql_ca"`` -> ``"IQL-CA"``; a :class:`Label` as it is)."""
    return str(method) if isinstance(method, Label) else method_spec(method).display


def outcome_stack(results: Sequence[EvalResult], room: str, key: str) -> np.ndarray:
    """``[seeds, trials, tasks]`` booleans of ``key`` (success / collision / timeout) in ``room``."""
    return np.stack([r.episodes[room][key].numpy().astype(bool) for r in results], 0)


def _write_csv(path: Path, fieldnames: list[str], rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fieldnames, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


# ---------------------------------------------------------------------------------------- Table III
def rates_table(evals: Evals, rooms: Sequence[str]) -> dict:
    """method name -> room / ``Overall`` -> metric -> (mean, std over seeds x trials), in %."""
    table = {}
    for m, results in evals.items():
        per = {}
        for r in rooms:
            s = outcome_stack(results, r, "success")
            c = outcome_stack(results, r, "collision")
            per[r] = room_rates(s.reshape(-1, s.shape[-1]), c.reshape(-1, c.shape[-1]))
        per["Overall"] = overall([per[r] for r in rooms])
        table[display_name(m)] = per
    return table


def side_by_side(ours: dict, paper_path: str | Path) -> tuple[dict, str]:
    """Our rows with the paper's Table III rows interleaved (``<method> (ours)``, ``<method> (paper)``),
    and the note that says where the paper's rows come from."""
    paper_path = Path(paper_path)
    if not paper_path.is_file():
        return ours, "(the paper's table results/paper/table3.csv is missing)"
    paper = read_table(paper_path)
    rooms = list(next(iter(ours.values())).keys())
    both = {}
    for m, per in ours.items():
        both[f"{m} (ours)"] = per
        if m in paper and all(r in paper[m] for r in rooms):
            both[f"{m} (paper)"] = {r: paper[m][r] for r in rooms}
    return both, PAPER_NOTE


def per_model_table(evals: Evals, rooms: Sequence[str], seeds: Sequence[int]) -> dict:
    """The paper's aggregation of Table III (one policy per method, mean +- population std over its
    trials): ``"<method> seed <s>"`` -> room / ``Overall`` -> metric -> (mean, std over that seed's
    trials), one row per trained model (``seeds``: the training seed of each result, in order)."""
    out = {}
    for m, results in evals.items():
        if len(results) != len(seeds):
            raise ValueError(f"{m}: {len(results)} results for {len(seeds)} seeds {list(seeds)}")
        for s, r in zip(seeds, results, strict=True):
            out[f"{display_name(m)} seed {s}"] = rates_table({m: [r]}, rooms)[display_name(m)]
    return out


def per_model_note(per_model: dict, ours: dict) -> str:
    """One line per method: the range over its seeds of the one-model Overall SR / CR (what a table of
    one model per method reports) beside our pooled rate, and the one-model std (trials only)."""
    lines = []
    for m, pooled in ours.items():
        rows = [v["Overall"] for k, v in per_model.items() if k.rsplit(" seed ", 1)[0] == m]
        if not rows:
            continue
        sr = [r["SR"][0] for r in rows]
        cr = [r["CR"][0] for r in rows]
        sd = float(np.mean([r["CR"][1] for r in rows]))
        lines.append(f"- {m}: one model's Overall SR {min(sr):.1f}-{max(sr):.1f}, CR {min(cr):.1f}-{max(cr):.1f} "
                     f"over {len(rows)} seeds (pooled over seeds: SR {pooled['Overall']['SR'][0]:.1f}, CR "
                     f"{pooled['Overall']['CR'][0]:.1f}); a one-model CR std (its trials only) of {sd:.1f} on average, "
                     f"against {pooled['Overall']['CR'][1]:.1f} over seeds x trials")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- intervals
def ci_table(evals: Evals, rooms: Sequence[str], n_boot: int) -> dict:
    """method name -> room / ``Overall`` -> metric -> (mean, lo, hi), 95% bootstrap over seeds then tasks."""
    out = {}
    for m, results in evals.items():
        per = {r: {} for r in [*rooms, "Overall"]}
        for metric, key in OUTCOME_KEYS.items():
            stacks = {r: outcome_stack(results, r, key) for r in rooms}
            for r in rooms:
                per[r][metric] = rate_interval(stacks[r], n_boot=n_boot, seed=0)
            per["Overall"][metric] = overall_rate_interval(stacks, n_boot=n_boot, seed=0)
        out[display_name(m)] = per
    return out


def write_ci(folder: str | Path, ci: dict, title: str) -> str:
    """``table_ci.csv`` (``<room>_mean, _lo, _hi`` per method and metric) and ``table_ci.md``; returns the Markdown."""
    folder = Path(folder)
    rooms = list(next(iter(ci.values())).keys())
    fields = ["method", "metric"] + [f"{r}_{s}" for r in rooms for s in ("mean", "lo", "hi")]
    rows = [{"method": m, "metric": metric,
             **{f"{r}_{s}": f"{v:.2f}" for r in rooms for s, v in zip(("mean", "lo", "hi"), per[r][metric])}}
            for m, per in ci.items() for metric in METRICS]
    _write_csv(folder / "table_ci.csv", fields, rows)
    head = "| method | " + " | ".join(f"{r} {mt}" for r in rooms for mt in METRICS) + " |"
    lines = [f"**{title}**", "", head, "|---" * (1 + len(rooms) * 3) + "|"]
    for m, per in ci.items():
        lines.append(f"| {m} | " + " | ".join("{:.1f} [{:.1f}, {:.1f}]".format(*per[r][mt])
                                              for r in rooms for mt in METRICS) + " |")
    md = "\n".join(lines)
    (folder / "table_ci.md").write_text(md + "\n")
    return md


# ---------------------------------------------------------------------------------------- paired differences
def paired_rows(evals: Evals, rooms: Sequence[str], n_boot: int,
                baselines: Sequence[str] = ("bc", "iql_so", "iql_ca")) -> list[dict]:
    """Paired per-task differences (pp) of each method minus each baseline present, per room and ``Overall``.

    One row per (baseline, method, metric SR / CR, room): ``method``, ``baseline`` (display names),
    ``room``, ``metric``, ``diff``, ``lo``, ``hi``.  Each pair appears once: a method that is an earlier
    baseline is not paired again with a later one (IQL-CA - IQL-SO, never IQL-SO - IQL-CA).  A method
    with another seed count than the baseline has no pairing and no rows.
    """
    rows = []
    done: list[str] = []
    for base in baselines:
        if base not in evals:
            continue
        done.append(base)
        for m in evals:
            if m in done or len(evals[m]) != len(evals[base]):
                continue
            names = {"method": display_name(m), "baseline": display_name(base)}
            for metric in ("SR", "CR"):
                key = OUTCOME_KEYS[metric]
                a = {r: outcome_stack(evals[m], r, key).reshape(len(evals[m]), -1) for r in rooms}
                b = {r: outcome_stack(evals[base], r, key).reshape(len(evals[base]), -1) for r in rooms}
                for r in rooms:
                    d, lo, hi = paired_difference(a[r], b[r], n_boot=n_boot, seed=0)
                    rows.append({**names, "room": r, "metric": metric, "diff": d, "lo": lo, "hi": hi})
                d, lo, hi = overall_paired_difference(a, b, n_boot=n_boot, seed=0)
                rows.append({**names, "room": "Overall", "metric": metric, "diff": d, "lo": lo, "hi": hi})
    return rows


def resolution_note(ours: dict, rooms: Sequence[str], n_per_room: int, shape: str, rows: Sequence[dict]) -> str:
    """What difference this budget can resolve: the 95% half-width of a difference between two policies'
    Overall SR at the observed mean SR, if their episodes were independent (pairing on tasks narrows it
    when the methods fail on the same tasks; seed-to-seed spread widens it)."""
    p = np.mean([[ours[m][r]["SR"][0] / 100 for r in rooms] for m in ours], axis=0)  # per room, over methods
    var = np.mean(2 * p * (1 - p) / n_per_room) / len(rooms)
    hw = 100 * 1.96 * math.sqrt(var)
    widths = [0.5 * (r["hi"] - r["lo"]) for r in rows if r["room"] == "Overall" and r["metric"] == "SR"]
    paired = f"; the paired intervals above were ±{np.median(widths):.1f} points (median) wide" if widths else ""
    return (f"Resolution: with {shape} ({n_per_room} episodes per room and method), two policies' Overall SR "
            f"must differ by about {hw:.1f} points to be told apart at 95% if their episodes were independent "
            f"(binomial, at the observed SR){paired}.  Seed-to-seed spread adds to this; with one seed it "
            f"cannot be estimated.")


def write_paired(folder: str | Path, rows: Sequence[dict], rooms: Sequence[str], note: str) -> str:
    """``paired.csv`` (one line per row of :func:`paired_rows`) and ``paired.md`` (rooms as columns, then
    ``note``); returns the Markdown."""
    folder = Path(folder)
    fields = ["method", "baseline", "room", "metric", "diff_pp", "lo_pp", "hi_pp"]
    _write_csv(folder / "paired.csv", fields,
               [{**{k: r[k] for k in ("method", "baseline", "room", "metric")},
                 **{f"{k}_pp": f"{r[k]:.2f}" for k in ("diff", "lo", "hi")}} for r in rows])
    cols = [*rooms, "Overall"]
    lines = ["**Paired per-task differences, method - baseline, percentage points, 95% bootstrap over seeds "
             "and tasks** (an interval excluding 0 is a resolved difference)", "",
             "| method | baseline | metric | " + " | ".join(cols) + " |", "|---" * (3 + len(cols)) + "|"]
    index = {(r["method"], r["baseline"], r["metric"], r["room"]): r for r in rows}
    for k in dict.fromkeys((r["method"], r["baseline"], r["metric"]) for r in rows):  # first-seen order
        cells = []
        for c in cols:
            x = index.get((*k, c))
            cells.append("" if x is None else f"{x['diff']:+.1f} [{x['lo']:+.1f}, {x['hi']:+.1f}]")
        lines.append(f"| {k[0]} | {k[1]} | Δ{k[2]} | " + " | ".join(cells) + " |")
    md = "\n".join(lines + ["", note])
    (folder / "paired.md").write_text(md + "\n")
    return md


def write_tables(folder: str | Path, evals: Evals, rooms: Sequence[str], *, name: str, shape: str, n_boot: int,
                 paper_path: str | Path, seeds: Sequence[int] | None = None) -> tuple[dict, dict[str, str]]:
    """Every table of one comparison into ``folder``: ``table.csv`` (:func:`rates_table`),
    ``table_with_paper.csv`` (:func:`side_by_side` with ``paper_path``), ``table_per_model.csv``
    (:func:`per_model_table`, the paper's aggregation; ``seeds`` name its rows, default 0, 1, ...),
    ``table_ci.*``, ``tradeoff.png`` (SR against CR per method with those intervals, one panel per room and
    Overall) and, where a baseline is present, ``paired.*`` with the :func:`resolution_note`.  ``name`` and ``shape``
    (e.g. ``"1 seed(s) x 3 trials x 10 tasks per room"``) go into the titles.

    Returns our rates table and the Markdown blocks ``ours``, ``both``, ``paper_note``, ``per_model``,
    ``ci`` and ``paired`` (``""`` without a baseline).
    """
    folder = Path(folder)
    ours = rates_table(evals, rooms)
    write_table(folder / "table.csv", ours)
    seeds = list(range(len(next(iter(evals.values()))))) if seeds is None else list(seeds)
    per_model = per_model_table(evals, rooms, seeds)
    write_table(folder / "table_per_model.csv", per_model)
    both, paper_note = side_by_side(ours, paper_path)
    write_table(folder / "table_with_paper.csv", both)
    md = {"ours": format_table(ours, title=f"Ours ({name}: {shape}; mean ± population std over seeds x trials)"),
          "both": format_table(both, title="Ours beside the paper's Table III"), "paper_note": paper_note,
          "per_model": format_table(per_model, title="The paper's aggregation: one trained model per row, mean ± "
                                                     "population std over its own trials (the paper reports one "
                                                     "such row per method)") + "\n\n" + per_model_note(per_model, ours)}
    ci = ci_table(evals, rooms, n_boot)
    md["ci"] = write_ci(folder, ci, f"Ours with 95% bootstrap intervals (seeds, then the tasks of every trial, "
                                    f"resampled); {shape}")
    from fanav_trl.plots import save_tradeoff_figure  # matplotlib only where a figure is drawn

    save_tradeoff_figure(folder / "tradeoff.png", {m: {f"{r} {mt}": per[r][mt] for r in per for mt in ("SR", "CR")}
                                                   for m, per in ci.items()}, list(next(iter(ci.values()))),
                         title=f"SR against CR per method, 95% bootstrap; {name}: {shape}")
    rows = paired_rows(evals, rooms, n_boot)
    first = next(iter(evals.values()))
    n_per_room = len(first) * first[0].episodes[rooms[0]].numel()  # seeds x trials x tasks
    note = resolution_note(ours, rooms, n_per_room, shape, rows)
    md["paired"] = write_paired(folder, rows, rooms, note) if rows else ""
    return ours, md


# ---------------------------------------------------------------------------------------- rho sweep
def sweep_row(results: Sequence[EvalResult], rho, rho_value: float, n_boot: int) -> dict:
    """One rho of a sweep: ``rho``, ``rho_value`` and SR / CR (mean over the results' rooms) with their
    95% bootstrap intervals as ``SR``, ``SR_lo``, ``SR_hi``, ``CR``, ``CR_lo``, ``CR_hi`` (%)."""
    row = {"rho": rho, "rho_value": rho_value}
    for metric in ("SR", "CR"):
        stacks = {r: outcome_stack(results, r, OUTCOME_KEYS[metric]) for r in results[0].episodes}
        row[metric], row[f"{metric}_lo"], row[f"{metric}_hi"] = overall_rate_interval(stacks, n_boot=n_boot, seed=0)
    return row


def write_sweep(folder: str | Path, rows: Sequence[dict], title: str) -> str:
    """``sweep.csv`` and ``sweep.md`` (one line per :func:`sweep_row`, under the bold ``title``); returns the
    Markdown."""
    folder = Path(folder)
    rates = ("SR", "SR_lo", "SR_hi", "CR", "CR_lo", "CR_hi")
    _write_csv(folder / "sweep.csv", ["rho", "rho_value", *rates],
               [{"rho": str(r["rho"]), "rho_value": f"{r['rho_value']:.4f}", **{k: f"{r[k]:.2f}" for k in rates}}
                for r in rows])
    md = "\n".join([f"**{title}**", "", "| rho | SR | CR |", "|---|---|---|"] +
                   [f"| {r['rho']} ({r['rho_value']:.4f}) | {r['SR']:.1f} [{r['SR_lo']:.1f}, {r['SR_hi']:.1f}] | "
                    f"{r['CR']:.1f} [{r['CR_lo']:.1f}, {r['CR_hi']:.1f}] |" for r in rows])
    (folder / "sweep.md").write_text(md + "\n")
    return md


# ---------------------------------------------------------------------------------------- checks, captions
def bc_check(ours: dict, data_policy_sr: float | None, room: str = "SEnv1", tolerance_pp: float = 10.0
             ) -> dict | None:
    """Is BC credible: its SR in ``room`` within ``tolerance_pp`` points of the data policy's own success
    rate (``data_policy_sr``, a share in [0, 1])?  None without a BC row, that room or the data policy's rate."""
    if "BC" not in ours or data_policy_sr is None or room not in ours["BC"]:
        return None
    bc_sr, demo = ours["BC"][room]["SR"][0], 100 * data_policy_sr
    return {f"bc_{room}_SR": bc_sr, "data_policy_SR": demo, "gap_pp": demo - bc_sr,
            "credible": bool(demo - bc_sr <= tolerance_pp)}


def bc_line(check: dict | None, room: str = "SEnv1", tolerance_pp: float = 10.0) -> str:
    """One sentence on a :func:`bc_check` result ("" for None)."""
    if not check:
        return ""
    ok = check["credible"]
    return (f"BC check: BC SR in {room} {check[f'bc_{room}_SR']:.1f}% vs the data policy's "
            f"{check['data_policy_SR']:.1f}% ({'within' if ok else 'NOT within'} {tolerance_pp:g} points"
            f"{'' if ok else ': the baseline is not credible at this budget'})")


def episodes_json(evals: Evals, seeds: Sequence[int], rooms: Sequence[str]) -> dict:
    """display name -> seed (str) -> room -> episode column -> values (trial-major nested lists)."""
    return {display_name(m): {str(s): {r: {k: res.episodes[r][k].tolist() for k in res.episodes[r].keys()}
                                       for r in rooms} for s, res in zip(seeds, results)}
            for m, results in evals.items()}


def rooms_line(rooms: Sequence[str], root: str | Path) -> str:
    """Which room files the table's columns are (name, file relative to ``root``, sha256 prefix), for a caption.

    A room given by a path whose room has another name is shown by its name alone.
    """
    from fanav_trl.sim.scenario import ScenarioError, load_scenario

    root = Path(root).resolve()
    parts = []
    for room in rooms:
        try:
            path = Path(load_scenario(room, check_tasks=False).path).resolve()
        except ScenarioError:
            parts.append(room)
            continue
        shown = path.relative_to(root) if path.is_relative_to(root) else path
        parts.append(f"{room} = `{shown}` (sha256 {hashlib.sha256(path.read_bytes()).hexdigest()[:12]})")
    return "Rooms: " + ", ".join(parts) + "."
