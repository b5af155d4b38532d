"""The safety shield around a comparison's published actors, once on the EVALUATION trials, paired
against the same actors alone (issue 16, item 3: the confirmatory measurement).

Usage::

    python recipes/shield_trials.py results=results/full methods=bc \
        risk=runs/risk_critic/SEnv1_200k_rl_col50/risk_critic.pt \
        selected=results/shield/bc_full_validation/selected.json out=results/shield/bc_full_trials

Every setting is a field of :class:`Config` (``key=value``, :func:`fanav_trl.config.parse_config`).

* The actors are ``<results>/actors/<method>_seed<s>.pt`` of every seed that ``selection.json`` lists
  (:mod:`fanav_trl.publish`), one shielded policy per actor: :class:`fanav_trl.shield.SafetyShield` with
  the risk critic ``risk`` and :class:`~fanav_trl.shield.OffsetCandidates`.
* ``eps`` is *not* a setting here: it is read from ``selected`` (the ``selected.json`` that
  ``recipes/shield_validation.py`` wrote, its ``risk`` entry), so it was chosen on validation tasks and
  the evaluation trials are run once, for that eps.
* The actors alone are evaluated as ``recipes/compare.py`` evaluates them (the same
  :class:`~fanav_trl.evaluate.Evaluator` settings through :func:`fanav_trl.evaluate.evaluate_cached`: a
  comparison's cache beside the actor is read, not recomputed).
* Paired per task (seed i shielded against seed i alone, the same trials and tasks), 95% bootstrap over
  seeds then tasks (:func:`fanav_trl.stats.paired_difference`); and each shielded method against the
  published ``against`` method alone (default BC; its seeds must be the same), so that e.g. IQL-CA +
  shield is compared with BC too.
* The shielded policy runs room by room (:func:`fanav_trl.launch.merge_rooms` joins the rooms, as the
  Ray launcher does), so the shield's intervention rate (% of robot-steps whose action it replaced) is
  counted per room.

Output in ``out``: ``<method>_seed<s>.json`` (the shielded policy's :class:`~fanav_trl.evaluate.EvalResult`
with its interventions; a rerun skips those on disk), ``table.md``, ``rates.json``, ``tradeoff.png`` (SR
against CR per room with intervals, :func:`fanav_trl.plots.save_tradeoff_figure`), ``config.json``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.evaluate import EvalResult, Evaluator, evaluate_cached, load_policy  # noqa: E402
from fanav_trl.files import atomic_write  # noqa: E402
from fanav_trl.launch import merge_rooms  # noqa: E402
from fanav_trl.learn.methods import METHODS  # noqa: E402
from fanav_trl.learn.risk import load_risk_critic  # noqa: E402
from fanav_trl.plots import save_tradeoff_figure  # noqa: E402
from fanav_trl.report import OUTCOME_KEYS, outcome_stack  # noqa: E402
from fanav_trl.shield import InterventionCounter, OffsetCandidates, SafetyShield  # noqa: E402
from fanav_trl.stats import overall_paired_difference, overall_rate_interval, paired_difference, rate_interval  # noqa: E402


@dataclass
class Config:
    results: str = "results/full"  # a comparison's results folder (its actors/ and selection.json)
    methods: list[str] = field(default_factory=lambda: ["bc"])
    risk: str = ""  # a risk critic .pt (recipes/risk_critic.py)
    selected: str = ""  # recipes/shield_validation.py's selected.json: its "risk" entry gives eps
    rooms: list[str] = field(default_factory=lambda: ["SEnv1", "SEnv2", "SEnv3"])
    trials: int = 3
    tasks: int = 50
    max_steps: int = 0  # 0: the robot's
    robot: str = "turtlebot"
    n_boot: int = 4000
    out: str = "results/shield/trials"
    threads: int = 2
    against: str = "bc"  # each shielded method is also paired with this published method alone ("" = none)


def chosen_eps(path: str) -> float:
    """The risk scorer's eps that ``recipes/shield_validation.py`` selected on validation tasks."""
    p = Path(path)
    if not p.is_file():
        raise SystemExit(f"selected={path!r}: no such file; run recipes/shield_validation.py first (it writes "
                         "selected.json), so that eps is chosen on validation tasks")
    entry = json.loads(p.read_text()).get("risk") or {}
    label = entry.get("label")
    if not label:
        raise SystemExit(f"selected={path!r}: no eps of the risk scorer was selected ({entry.get('why', 'no entry')}); "
                         "there is nothing to confirm on the evaluation trials")
    return float(label.removeprefix("risk_eps"))


def actor_files(results: Path, methods: list[str]) -> dict[str, list[tuple[int, Path]]]:
    sel = results / "actors" / "selection.json"
    if not sel.is_file():
        raise SystemExit(f"results={results}: no actors/selection.json; publish actors with recipes/compare.py first")
    entries = json.loads(sel.read_text())
    out = {}
    for m in methods:
        if m not in METHODS:
            raise SystemExit(f"methods={methods}: {m!r} is not one of {list(METHODS)}")
        files = sorted((int(e["seed"]), results / "actors" / name) for name, e in entries.items() if e["method"] == m)
        if not files:
            raise SystemExit(f"results={results}: no published {m} actor in actors/selection.json")
        out[m] = files
    return out


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_config(Config, sys.argv[1:] if argv is None else argv)
    if not cfg.risk:
        raise SystemExit("shield_trials.py: give risk=<risk_critic.pt>")
    eps = chosen_eps(cfg.selected)
    torch.set_num_threads(cfg.threads)
    files = actor_files(Path(cfg.results), cfg.methods)
    base_files = actor_files(Path(cfg.results), [cfg.against])[cfg.against] if cfg.against else None
    if base_files is not None and any([s for s, _ in base_files] != [s for s, _ in per] for per in files.values()):
        raise SystemExit(f"against={cfg.against}: its published seeds {[s for s, _ in base_files]} are not those of "
                         f"{ {m: [s for s, _ in per] for m, per in files.items()} }; pairing needs the same seeds")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({**asdict(cfg), "eps": eps}, indent=1) + "\n")
    kwargs = dict(scenarios=list(cfg.rooms), trials=cfg.trials, tasks=cfg.tasks, split="trials", robot=cfg.robot,
                  max_steps=cfg.max_steps or None)  # as fanav_trl.protocol.eval_kwargs: the comparison's cache hits
    risk = load_risk_critic(cfg.risk)
    base = evaluate_cached([p for _, p in base_files], **kwargs) if base_files is not None else None

    def paired(a_results, b_results) -> dict:
        """``"<room> SR|CR"`` and ``"Overall ..."`` -> paired difference of a - b, seed i with seed i."""
        out = {}
        for metric, key in (("SR", "success"), ("CR", "collision")):
            a = {r: outcome_stack(a_results, r, key).reshape(len(a_results), -1) for r in cfg.rooms}
            b = {r: outcome_stack(b_results, r, key).reshape(len(b_results), -1) for r in cfg.rooms}
            out.update({f"{r} {metric}": paired_difference(a[r], b[r], n_boot=cfg.n_boot) for r in cfg.rooms})
            out[f"Overall {metric}"] = overall_paired_difference(a, b, n_boot=cfg.n_boot)
        return out
    rows, md = {}, []
    for m, per in files.items():
        alone = evaluate_cached([p for _, p in per], **kwargs)
        shielded, rates, room_rates_ = [], [], []
        for s, path in per:
            done = out / f"{m}_seed{s}.json"
            if done.is_file():
                saved = json.loads(done.read_text())
                shielded.append(EvalResult.from_json(saved["result"]))
                rates.append(saved["intervention_rate"])
                room_rates_.append(saved.get("per_room"))  # None: written before rooms were counted apart
                continue
            actor = load_policy(path)
            lo, hi = actor.fanav_config["action_low"], actor.fanav_config["action_high"]
            shield = SafetyShield(actor, risk, eps, OffsetCandidates(lo, hi))
            t0 = time.perf_counter()
            parts, counts = [], {}
            for room in cfg.rooms:  # room by room (the same episodes as all rooms at once), counting each
                counter = InterventionCounter(shield)
                parts.append(Evaluator(**{**kwargs, "scenarios": [room]})(counter))
                counts[room] = {"steps": counter.steps, "interventions": counter.interventions, "rate": counter.rate}
            res = merge_rooms(parts)
            steps = sum(c["steps"] for c in counts.values())
            rate = 100.0 * sum(c["interventions"] for c in counts.values()) / max(steps, 1)
            atomic_write(done, lambda tmp, r=res, c=counts, x=rate: Path(tmp).write_text(json.dumps(
                {"result": r.to_json(), "intervention_rate": x, "per_room": c, "eps": eps})))
            shielded.append(res)
            rates.append(rate)
            room_rates_.append(counts)
            print(f"[shield_trials] {m} seed {s} + shield (eps {eps:g}): {time.perf_counter() - t0:.0f} s, "
                  f"intervened on {rate:.2f} % of robot-steps")
        name = METHODS[m].display
        table = {}
        for label, results in ((name, alone), (f"{name} + shield", shielded)):
            table[label] = {}
            for metric, key in OUTCOME_KEYS.items():
                stacks = {r: outcome_stack(results, r, key) for r in cfg.rooms}
                table[label].update({f"{r} {metric}": rate_interval(stacks[r], n_boot=cfg.n_boot)
                                     for r in cfg.rooms})
                table[label][f"Overall {metric}"] = overall_rate_interval(stacks, n_boot=cfg.n_boot)
        diff = paired(shielded, alone)
        rel = {r: (None if table[name][f"{r} CR"][0] == 0 else
                   100.0 * diff[f"{r} CR"][0] / table[name][f"{r} CR"][0]) for r in [*cfg.rooms, "Overall"]}
        by_room = ({r: float(np.mean([c[r]["rate"] for c in room_rates_])) for r in cfg.rooms}
                   if all(room_rates_) else None)
        vs_base = paired(shielded, base) if base is not None and m != cfg.against else {}  # against BC alone
        rows[m] = {"eps": eps, "seeds": [s for s, _ in per], "rates": table, "paired": diff,
                   "paired_against": {METHODS[cfg.against].display: vs_base} if vs_base else {},
                   "relative_cr_change_pct": rel, "intervention_rate_pct": rates,
                   "intervention_rate_pct_by_room": by_room}
        cols = [f"{r} {mt}" for r in [*cfg.rooms, "Overall"] for mt in ("SR", "CR")]
        md += [f"**{name} and {name} + shield (risk critic, eps {eps:g} chosen on validation tasks), "
               f"{len(per)} seeds x {cfg.trials} trials x {cfg.tasks} evaluation tasks per room; 95% bootstrap**", "",
               "| row | " + " | ".join(cols) + " |", "|---" * (1 + len(cols)) + "|"]
        for label, t in table.items():
            md.append(f"| {label} | " + " | ".join("{:.1f} [{:.1f}, {:.1f}]".format(*t[c]) for c in cols) + " |")
        md.append("| shield - alone (paired, pp) | " + " | ".join("{:+.1f} [{:+.1f}, {:+.1f}]".format(*diff[c])
                                                                   for c in cols) + " |")
        if vs_base:
            md.append(f"| {name} + shield - {METHODS[cfg.against].display} alone (paired, pp) | " + " | ".join(
                "{:+.1f} [{:+.1f}, {:+.1f}]".format(*vs_base[c]) for c in cols) + " |")
        md += ["", "Relative change of CR (shield - alone) / alone: " + ", ".join(
            f"{r} {v:+.0f} %" if v is not None else f"{r} n/a (no collision alone)" for r, v in rel.items()),
            f"Intervention rate per seed (% of robot-steps): {', '.join(f'{x:.2f}' for x in rates)} "
            f"(mean {float(np.mean(rates)):.2f}); by room, mean over seeds: " + (
                ", ".join(f"{r} {v:.2f}" for r, v in by_room.items()) if by_room else "not counted"), ""]
    points = {label: rates for row in rows.values() for label, rates in row["rates"].items()}
    save_tradeoff_figure(out / "tradeoff.png", points, [*cfg.rooms, "Overall"],
                         title=f"SR against CR on the evaluation trials, 95% bootstrap (shield eps {eps:g})")
    (out / "rates.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "table.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return rows


if __name__ == "__main__":
    main()
