"""The paper's experiment end to end: collect, train BC / IQL-DM / IQL-SO / IQL-CA, select, evaluate, compare.

Usage::

    python recipes/compare.py budget=demo                      # make demo: minutes on 2 cores
    python recipes/compare.py budget=session name=session      # what one sitting allows (see its YAML)
    python recipes/compare.py budget=full dataset=data/SEnv1_200k_rl methods=iql_ca   # one method per sitting
    python recipes/compare.py budget=demo mode=sweep           # IQL-CA over rho on validation tasks
    python recipes/compare.py budget=demo train.steps=800 eval.tasks=5   # any setting, dotted
    python recipes/compare.py budget=full launcher=ray ray.address=HEAD:6379  # on a Ray cluster (docs/distributed.md)

A ``budget`` is a preset file ``recipes/configs/compare_<budget>.yaml``; ``key=value`` /
``section.key=value`` override it.  The stages (:mod:`fanav_trl.protocol`), each resumable (rerun the
same command after a kill): data (``dataset=`` or a collection), training (every method x seed side by
side, into ``runs/compare_<name>_<hash>/<method>/seed_<s>``), checkpoint selection on *validation*
tasks only (``select``, ``select_every``), publication of the selected actors (``results/<name>/actors/``,
:mod:`fanav_trl.publish`: a run published with the same dataset content and settings is not trained
again, in any clone, so a comparison can be built method by method over several sittings), and one
evaluation of each on the evaluation trials.  ``results/<name>/`` gets Table III's shape with the
paper's rows beside ours (``table.*``), one row per trained model as the paper aggregates
(``table_per_model.csv``), bootstrap intervals (``table_ci.*``), SR against CR (``tradeoff.png``), paired
differences (``paired.*``), the Fig.-5 panels, ``episodes.json``, ``summary.json`` (counts, selection, every
sitting's runs and timings), ``config.yaml`` and ``command.txt``.  ``mode=sweep``: IQL-CA over
``sweep.ratios`` on validation tasks (``sweep.*``); ``mode=train``: stages 1-2 timed
(``train_timing.json``).  Every file and rule in detail: docs/results.md.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fanav_trl import protocol, publish, report  # noqa: E402
from fanav_trl.cputime import cpu_times, steal_share  # noqa: E402
from fanav_trl.evaluate import Evaluator  # noqa: E402
from fanav_trl.launch import LaunchError, evaluate_all, make_launcher  # noqa: E402
from fanav_trl.learn.fused import retain_freed_memory  # noqa: E402
from fanav_trl.learn.methods import METHODS  # noqa: E402
from fanav_trl.plots import save_sweep_figure  # noqa: E402
from fanav_trl.protocol import (  # noqa: E402
    compare_jobs,
    data_path,
    eval_kwargs,
    fingerprint,
    own_runs,
    run_root_of,
    save_figure,
    stage_data,
    stage_eval,
    stage_select,
    stage_train,
    train_config,
    validation_kwargs,
)

CONFIGS = Path(__file__).resolve().parent / "configs"  # budget=<name> reads configs/compare_<name>.yaml
PAPER_TABLE = ROOT / "results" / "paper" / "table3.csv"


DEFAULTS: dict = protocol.DEFAULTS  # every setting's default (fanav_trl.protocol.CompareConfig)


def load_config(argv: list[str]) -> dict:
    """Defaults (:class:`fanav_trl.protocol.CompareConfig`) <- ``configs/compare_<budget>.yaml`` <- ``key=value``."""
    return protocol.load_config(argv, CONFIGS)


def published_runs_of(argv: list[str]) -> dict:
    """``{(method, seed): (actor file, step, validation)}``: the runs of ``compare.py <argv>`` already
    published in its results folder with its settings and dataset (:func:`fanav_trl.publish.published_runs`)."""
    cfg = load_config(argv)
    return own_runs(cfg, publish.published_runs(results_folder(cfg), fingerprint(cfg, data_path(cfg))))


# ---------------------------------------------------------------------------------------- runs
def results_folder(cfg: dict) -> Path:
    return ROOT / "results" / cfg["name"] if not Path(cfg["name"]).is_absolute() else Path(cfg["name"])


def _write_settings(folder: Path, cfg: dict, argv: list[str], prefix: str = "") -> None:
    """The resolved settings and the command beside the outputs they produced, written with those outputs
    (a sitting that stops early leaves the last finished sitting's pair in place); ``prefix`` keeps a
    sweep's ``sweep_config.yaml`` / ``sweep_command.txt`` apart from the comparison's files."""
    if cfg.get("dataset"):  # the collect section was not used: the dataset's own metadata says how it was collected
        cfg = {**cfg, "collect": f"not used: dataset={cfg['dataset']} was given (its metadata.json records how it "
                                 "was collected)"}
    (folder / f"{prefix}config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    cmd = "python recipes/compare.py " + " ".join(shlex.quote(a) for a in argv)
    (folder / f"{prefix}command.txt").write_text(cmd.strip() + "\n")


def _timed(timings: dict, key: str, fn, *args, **kw):
    t0 = time.time()
    out = fn(*args, **kw)
    timings[key] = round(time.time() - t0, 1)
    return out


def run_compare(cfg: dict, argv: list[str], launcher=None) -> dict:
    t_start = time.time()
    Evaluator(**eval_kwargs(cfg))  # unknown rooms / too few tasks: refuse before any work
    folder = results_folder(cfg)
    folder.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    dataset, meta = _timed(timings, "data_s", stage_data, cfg, launcher)
    from fanav_trl.learn.data import load_dataset

    fp = fingerprint(cfg, dataset)
    published = own_runs(cfg, publish.published_runs(folder, fp))  # an earlier sitting's selection: not trained again
    jobs = [j for j in compare_jobs(cfg, run_root_of(cfg, dataset)) if j[0] not in published]
    if published:
        print(f"[compare] {len(published)} run(s) published in {folder / 'actors'} with these settings and dataset: "
              f"{', '.join(f'{METHODS[m].display} seed {s}' for m, s in published)} (evaluated, not trained again)")
    data = load_dataset(dataset) if jobs else None
    tr = _timed(timings, "train_s", stage_train, cfg, dataset, jobs, data=data, launcher=launcher)
    timings["train_s_per_method"] = tr["seconds"]
    runs = {m: {s: r.run_dir for (m2, s), r in tr["runs"].items() if m2 == m} for m in cfg["methods"]}
    chosen, select_episodes = _timed(timings, "select_s", stage_select, cfg, runs, launcher=launcher)
    chosen = {m: {s: published.get((m, s)) or chosen[m][s] for s in cfg["seeds"]} for m in cfg["methods"]}
    rule = "final actors" if cfg["select"] == "final" else f"selected on validation tasks of {cfg['select_rooms']}"
    actors = publish.save_actors(folder, chosen, fp, name=Path(cfg["name"]).name, rule=rule, robot=cfg["robot"],
                                 display=lambda m: METHODS[m].display, root=ROOT,
                                 order=list(METHODS))
    # the evaluation runs the published files (their caches sit beside them, wherever they were trained)
    chosen = {m: {s: (folder / "actors" / f"{m}_seed{s}.pt", st, v) for s, (_, st, v) in per.items()}
              for m, per in chosen.items()}
    evals = _timed(timings, "eval_s", stage_eval, cfg, chosen, launcher=launcher)

    rooms = list(next(iter(evals.values()))[0].episodes)  # room names (the config may hold paths)
    e = cfg["eval"]
    shape = f"{len(cfg['seeds'])} seed(s) x {e['trials']} trials x {e['tasks']} tasks per room"
    ours, md = report.write_tables(folder, evals, rooms, name=cfg["name"], shape=shape, n_boot=int(cfg["n_boot"]),
                                   paper_path=PAPER_TABLE, seeds=cfg["seeds"])
    fig = save_figure(folder, cfg, evals)
    # BC must be credible: within ~10 points of the data policy's own success rate in SEnv1
    demo_sr = meta.get("stats", {}).get("demonstrator_success_rate")
    bc_check = report.bc_check(ours, demo_sr) if "bc" in evals else None
    (folder / "episodes.json").write_text(json.dumps(report.episodes_json(evals, cfg["seeds"], rooms)))
    _write_settings(folder, cfg, argv)  # with the tables (actors/ holds per-run records, each its fingerprint)
    timings["total_s"] = round(time.time() - t_start, 1)
    sittings = [x for x in _previous_sittings(folder) if x.get("fingerprint") == publish.digest(fp)] + [{
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "fingerprint": publish.digest(fp),
        "trained": [f"{m} seed {s}" for (m, s), *_ in jobs], "reused": [f"{m} seed {s}" for m, s in published],
        "selection_episodes": select_episodes, "timings": timings}]  # one entry per command that got here
    summary = {
        "name": cfg["name"], "budget": cfg["budget"], "dataset": dataset,
        "dataset_counts": meta.get("counts"), "data_policy": (meta.get("config") or {}).get("policy"),
        "data_policy_success_rate": demo_sr,
        "selection": {METHODS[m].display: {str(s): {"actor": str(p), "step": st, "validation": v}
                                           for s, (p, st, v) in per.items()} for m, per in chosen.items()},
        "select": cfg["select"], "select_every": cfg["select_every"], "selection_episodes": select_episodes,
        "actors": {n: {"method": METHODS[m].display, "seed": s, "step": st} for n, (m, s, st) in actors.items()},
        "bc_check": bc_check, "timings": timings, "sittings": sittings,
        "eval_seconds_per_room": {METHODS[m].display: [r.seconds for r in res] for m, res in evals.items()},
    }
    (folder / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    bc_line = report.bc_line(bc_check)
    sel_line = ("checkpoints: each run's final actor" if cfg["select"] == "final" else
                f"checkpoints: selected on validation tasks of {cfg['select_rooms']} ({cfg['select_tasks']} each, "
                f"{select_episodes} episodes)")
    text = "\n\n".join(x for x in (
        f"# Comparison `{cfg['name']}`", f"Budget `{cfg['budget']}`: dataset {meta.get('counts')} rows "
        f"({dataset}), {cfg['train']['steps']} updates, seeds {cfg['seeds']}, {shape}; {sel_line}. "
        f"Wall time of this sitting {timings['total_s']:.0f} s (data {timings['data_s']:.0f}, train "
        f"{timings['train_s']:.0f}, selection {timings['select_s']:.0f}, evaluation {timings['eval_s']:.0f}); "
        f"of all {len(sittings)} sitting(s) that finished with this dataset, training and selection, whatever "
        f"their methods (`summary.json`, `sittings`): "
        + ", ".join(f"{k} {sum(x['timings'].get(f'{k}_s', 0) for x in sittings):.0f}"
                    for k in ("data", "train", "select", "eval")) + " s.",
        report.rooms_line(rooms, ROOT), md["ours"], md["both"] + "\n\n" + md["paper_note"], md["per_model"], md["ci"],
        md["paired"],
        bc_line,
        "![SR against CR](tradeoff.png)", f"![Fig. 5]({fig.name})" if fig else "",
        f"Command: `{(folder / 'command.txt').read_text().strip()}`")
        if x)
    (folder / "table.md").write_text(text + "\n")
    print("\n\n".join(x for x in (md["ours"], md["both"], md["paired"]) if x))
    if bc_line:
        print(bc_line)
    print(f"[compare] wrote {folder}/ (table.md, table.csv, table_ci.*, paired.*, tradeoff.png, "
          f"{fig.name if fig else ''}, "
          f"actors/, summary.json) in {timings['total_s']:.0f} s")
    return summary


def _previous_sittings(folder: Path) -> list:
    try:
        return list(json.loads((folder / "summary.json").read_text()).get("sittings", []))
    except (OSError, ValueError, AttributeError):
        return []


def run_train(cfg: dict, argv: list[str], launcher=None) -> dict:
    """Stages 1-2 only (data, training), timed: ``train_timing.json`` in ``results/<name>/``."""
    folder = results_folder(cfg)
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    dataset, _meta = stage_data(cfg, launcher)
    data_s = round(time.time() - t0, 1)
    from fanav_trl.learn.data import load_dataset

    data = load_dataset(dataset)
    run_root = run_root_of(cfg, dataset)
    fresh = not any(run_root.glob("*/seed_*/checkpoints/ckpt_*.pt"))  # else the rate would cover only new steps
    t0, cpu0 = time.time(), cpu_times()
    tr = stage_train(cfg, dataset, compare_jobs(cfg, run_root), data=data, launcher=launcher)
    train_s, steal = round(time.time() - t0, 1), steal_share(cpu0, cpu_times())
    n, steps = len(cfg["methods"]) * len(cfg["seeds"]), int(cfg["train"]["steps"])
    tc = train_config(cfg, cfg["methods"][0], dataset, "")
    timing = {
        "runs": n, "steps": steps, "fresh_runs": fresh, "data_s": data_s, "train_s": train_s,
        "train_s_per_part": tr["seconds"], "precision": tc.precision, "compile": tc.compile,
        "num_threads": tc.num_threads, "engine": cfg["train"]["engine"], "cpu_steal_share": steal,
        "updates_per_s": round(n * steps / train_s, 1) if fresh else None,
        "hours_for_300k_steps": round(train_s * 300_000 / steps / 3600, 2) if fresh else None,
    }
    _write_settings(folder, cfg, argv, prefix="train_")
    (folder / "train_timing.json").write_text(json.dumps(timing, indent=1))
    if fresh:
        print(f"[compare] {n} runs x {steps} steps in {train_s:.0f} s = {timing['updates_per_s']:.0f} updates/s "
              f"aggregate; 300k steps at this rate: {timing['hours_for_300k_steps']:.2f} h"
              + (f" (the hypervisor stole {100 * steal:.0f}% of the CPU meanwhile)" if steal else ""))
    else:
        print(f"[compare] {n} runs trained to {steps} steps in {train_s:.0f} s (resumed runs: no rate recorded)")
    return timing


def run_sweep(cfg: dict, argv: list[str], launcher=None) -> dict:
    """IQL-CA over rho on validation tasks; SR/CR against rho (no evaluation trial is touched)."""
    t_start = time.time()
    sw = cfg["sweep"]
    kwargs = validation_kwargs(cfg, sw["rooms"], sw["tasks"])
    Evaluator(**kwargs)  # refuse bad rooms / task counts before any work
    folder = results_folder(cfg)
    folder.mkdir(parents=True, exist_ok=True)
    dataset, meta = stage_data(cfg, launcher)
    from fanav_trl.learn.data import load_dataset

    data = load_dataset(dataset)
    run_root = run_root_of(cfg, dataset)
    seeds = list(sw["seeds"] or cfg["seeds"])
    nat = meta["counts"]["col"] / max(meta["counts"]["col"] + meta["counts"]["exp"], 1)  # D_col's share
    main_rho = lambda rho: rho != "natural" and math.isclose(float(rho), float(cfg["train"]["ratio"]))  # noqa: E731
    roots = {str(rho): run_root / "iql_ca" if main_rho(rho) else run_root / "sweep" / f"rho_{rho}"
             for rho in sw["ratios"]}  # the comparison's own rho reuses its IQL-CA runs
    jobs = [((str(rho), s), "iql_ca", roots[str(rho)] / f"seed_{s}", {"ratio": rho, "seed": s}) for rho in sw["ratios"]
            for s in seeds]  # every rho x seed (side by side with engine=stack)
    trained = stage_train(cfg, dataset, jobs, data=data, launcher=launcher)["runs"]
    evals = evaluate_all([r.actor_path for r in trained.values()], launcher=launcher, cached=True,
                         workers=int(cfg["eval"]["workers"]), **kwargs)
    by_rho = {str(rho): [e for (r, _), e in zip(trained, evals) if r == str(rho)] for rho in sw["ratios"]}
    rows = []
    for rho in sw["ratios"]:
        rows.append(report.sweep_row(by_rho[str(rho)], rho, nat if rho == "natural" else float(rho),
                                     int(cfg["n_boot"])))
        print(f"[sweep] rho={rho} ({rows[-1]['rho_value']:.4f}): validation SR {rows[-1]['SR']:.1f} "
              f"CR {rows[-1]['CR']:.1f}")
    _write_settings(folder, cfg, argv, prefix="sweep_")
    md = report.write_sweep(folder, rows, f"IQL-CA over rho, validation tasks ({sw['rooms']}, {sw['tasks']} each), "
                            f"{len(seeds)} seed(s), {cfg['train']['steps']} updates; mean over rooms, 95% bootstrap")
    save_sweep_figure(folder / "sweep.png", rows)
    print(md)
    print(f"[sweep] wrote {folder}/sweep.md, sweep.csv, sweep.png in {time.time() - t_start:.0f} s")
    return {"rows": rows}


def main(argv=None) -> int:
    import torch

    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = load_config(argv)
    # flush-to-zero before any thread starts (threads inherit it): denormal float32 arithmetic is ~100x
    # slower on x86, and long training runs grow denormal Adam moments (see StackedIQL.flush_denormal_moments)
    torch.set_flush_denormal(True)
    retain_freed_memory()  # no per-step page faults on the step's MB-sized tensors (glibc)
    torch.set_num_threads(max(1, int(cfg["train"]["num_threads"] or 1)))
    try:
        with make_launcher(cfg["launcher"], flush_denormal=True, **cfg["ray"]) as launcher:
            if cfg["mode"] in ("compare", "both"):
                run_compare(cfg, argv, launcher)
            if cfg["mode"] in ("sweep", "both"):
                run_sweep(cfg, argv, launcher)
            if cfg["mode"] == "train":
                run_train(cfg, argv, launcher)
    except (ValueError, FileNotFoundError, FloatingPointError, LaunchError) as e:
        raise SystemExit(f"compare.py: {e}") from None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
