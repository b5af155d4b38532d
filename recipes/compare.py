"""The paper's experiment end to end: collect, train BC / IQL-DM / IQL-SO / IQL-CA, evaluate, compare.

Usage::

    python recipes/compare.py budget=demo                      # make demo: minutes on 2 cores
    python recipes/compare.py budget=session name=session      # what one sitting allows (see its YAML)
    python recipes/compare.py budget=full dataset=data/SEnv1_200k seeds=0,1,2,3,4
    python recipes/compare.py budget=demo mode=sweep           # IQL-CA over rho on validation tasks
    python recipes/compare.py budget=demo train.steps=800 eval.tasks=5   # any setting, dotted

A ``budget`` is a preset file ``recipes/configs/compare_<budget>.yaml`` (plain data: dataset size,
update steps, seeds, tasks per trial, ...); ``key=value`` / ``section.key=value`` override it.

Pipeline (every stage resumes: rerun the same command after a kill):

1. **Data**: ``dataset=<folder>`` reuses a dataset; otherwise ``recipes/collect.py``'s ``run`` collects
   ``collect.total`` transitions in SEnv1 (success:collision 9:1) into ``data/compare_<name>_<hash of
   the collect settings>`` (so a changed preset never meets an old folder).
   ``collect.policy=auto`` uses the LiDAR demonstrator checkpoint (the first existing path of
   ``demonstrator``) and falls back to the privileged ``PlannerExpert``.
2. **Training**: ``fanav_trl.learn.training.train_seeds`` for each method and seed, the paper's
   hyper-parameters, ``train.steps`` updates, into ``runs/compare_<name>_<hash>/<method>/seed_<s>``
   (the hash covers the dataset and every training setting but ``steps``: raising ``train.steps``
   continues the same runs).
3. **Selection** (``select``): ``final`` takes each run's last actor; ``validation`` evaluates every
   saved actor snapshot on the *validation* tasks of ``select_rooms`` (``select_tasks`` each) and keeps
   the one with the highest SR (ties: lower CR, then the later step).  The evaluation trials never
   take part in any selection.
4. **Evaluation**: each selected policy once on ``eval.trials`` x ``eval.tasks`` evaluation tasks of
   every room (deterministic action, all tasks of a room in one batched ``NavEnv``).
5. **Outputs** in ``results/<name>/``:

   * ``table.csv`` / ``table.md`` -- the paper's Table III shape (rows methods; SR / CR / TR per room
     and Overall; mean +- std; the std is the population std over the seeds x trials rates, which
     for one seed is exactly the paper's std over its 3 trials), with the paper's rows beside ours;
   * ``table_ci.csv`` / ``table_ci.md`` -- the same rates with 95% bootstrap intervals (seeds, then
     trials within seeds, resampled);
   * ``paired.csv`` / ``paired.md`` -- per-task paired differences of each method against BC and
     against IQL-SO (SR and CR, percentage points) with 95% bootstrap intervals over seeds and tasks;
   * ``fig5_<room>.png`` -- the Fig.-5-style figure: one panel per method (its first seed) in SEnv3,
     every task's trajectory with start, goal, success, crash and timeout markers;
   * ``episodes.json`` (every episode's outcome, steps, path length, clearance per method and seed),
     ``summary.json`` (dataset counts, selection, timings, BC-vs-demonstrator check),
     ``config.yaml`` (the resolved settings) and ``command.txt`` (the exact command).

``mode=sweep`` trains IQL-CA for every ``sweep.ratios`` value (``natural`` = D_col's share of the
data) and evaluates the final actors on *validation* tasks only, writing ``sweep.csv``, ``sweep.md``
and ``sweep.png`` (SR and CR against rho, 95% intervals) to ``results/<name>/``, with its settings and
command in ``sweep_config.yaml`` / ``sweep_command.txt`` (the comparison's files stay).  ``mode=both``
runs the comparison, then the sweep (the comparison's IQL-CA runs are reused for rho = 0.015).
``mode=train`` runs stages 1-2 only and writes ``train_timing.json`` (wall time, aggregate updates/s
and the hours a 300k-update run of the same 20 runs would take at that rate) beside
``train_config.yaml`` / ``train_command.txt``: the measured basis of the README's full-preset figure.

``train.precision=auto`` (the ``full`` preset) trains in bf16 where the CPU (or GPU) runs it natively
and in float32 elsewhere; ``fp32`` / ``bf16`` force one (bf16 on a CPU without it is refused).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.util
import json
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fanav_trl.evaluate import (  # noqa: E402
    EvalResult,
    Evaluator,
    evaluate_checkpoints,
    format_table,
    overall,
    read_table,
    room_rates,
    write_table,
)
from fanav_trl.files import atomic_write  # noqa: E402
from fanav_trl.learn.fused import retain_freed_memory  # noqa: E402
from fanav_trl.learn.methods import METHODS  # noqa: E402
from fanav_trl.stats import (  # noqa: E402
    overall_paired_difference,
    overall_rate_interval,
    paired_difference,
    rate_interval,
)

CONFIGS = Path(__file__).resolve().parent / "configs"
PAPER_TABLE = ROOT / "results" / "paper" / "table3.csv"
METHOD_NAMES = {m: spec.display for m, spec in METHODS.items()}  # the names in tables and figures
METRICS = ("SR", "CR", "TR")

# Every setting and its default; a preset file overrides some, the command line any.
DEFAULTS: dict = {
    "name": "",  # results/<name>; default: the budget name
    "budget": "demo",
    "mode": "compare",  # compare | sweep | both
    "description": "",
    "dataset": "",  # reuse this dataset folder instead of collecting
    "data_dir": "",  # where to collect; default data/compare_<name>
    "run_root": "",  # default runs/compare_<name>
    "demonstrator": ["results/demonstrator/demonstrator.pt", "runs/demonstrator/demonstrator.pt"],
    "methods": ["bc", "iql_dm", "iql_so", "iql_ca"],
    "seeds": [0],
    "robot": "turtlebot",
    # inject / noise*: as recipes/collect.py's defaults (the data policy's own episodes, sampled at the
    # calibrated noise level); the demo preset sets inject: near_miss, noise: none (the clean expert)
    "collect": {"scenario": "SEnv1", "total": 4000, "exp_ratio": 0.9, "policy": "auto", "seed": 0,
                "workers": 1, "num_envs": 8, "frames_per_batch": 25, "segment": 2000, "p_arm": 0.2,
                "inject": "none", "noise": "sample", "noise_scale": 0.424, "noise_std": [0.05, 0.3],
                "noise_corr": 0.8, "progress": True},
    "train": {"steps": 300, "steps_per_epoch": 100, "checkpoint_every": 1, "log_every": 100,
              "batch_size": 256, "ratio": 0.015, "temperature": 1.0, "reward_scale": 1.0,
              "crash_oversample": 1, "hidden": [256, 256], "num_threads": 1,
              "engine": "stack", "precision": "fp32",  # fp32 | bf16 | auto (bf16 where it is native)
              "compile": False, "progress": False, "logger": "csv"},
    "select": "final",  # final | validation
    "select_rooms": ["SEnv1"],
    "select_tasks": 20,
    "eval": {"rooms": ["SEnv1", "SEnv2", "SEnv3"], "trials": 3, "tasks": 10, "max_steps": 0, "workers": 1},
    "figure_room": "SEnv3",
    "n_boot": 4000,
    "sweep": {"ratios": [0.0, 0.005, 0.015, 0.05, "natural"], "rooms": ["SEnv1", "SEnv2", "SEnv3"],
              "tasks": 20, "seeds": []},
}


# ---------------------------------------------------------------------------------------- config
def _coerce(key: str, value: str, current):
    if isinstance(current, bool):
        if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
            raise SystemExit(f"setting {key}={value!r}: expected true/false")
        return value.lower() in ("1", "true", "yes")
    if isinstance(current, int):
        try:
            f = float(value)
        except ValueError:
            raise SystemExit(f"setting {key}={value!r}: expected an integer") from None
        if f != int(f):
            raise SystemExit(f"setting {key}={value!r}: expected an integer")
        return int(f)
    if isinstance(current, float) or key.endswith("ratio"):
        if value == "natural":
            return value
        try:
            return float(value)
        except ValueError:
            raise SystemExit(f"setting {key}={value!r}: expected a number") from None
    if isinstance(current, list):
        items = [x for x in value.split(",") if x]
        if key.endswith("seeds") or key.endswith("hidden"):
            try:
                return [int(x) for x in items]
            except ValueError:
                raise SystemExit(f"setting {key}={value!r}: expected comma-separated ints") from None
        if key.endswith("ratios"):
            return [x if x == "natural" else float(x) for x in items]
        return items
    return value


def _merge(base: dict, new: dict, where: str) -> None:
    for k, v in new.items():
        if k not in base:
            raise SystemExit(f"{where}: unknown setting {k!r}; known: {sorted(base)}")
        if isinstance(base[k], dict):
            if not isinstance(v, dict):
                raise SystemExit(f"{where}: {k} must be a mapping of {sorted(base[k])}")
            _merge(base[k], v, f"{where}: {k}")
        else:
            base[k] = v


def load_config(argv: list[str]) -> dict:
    """Defaults <- ``recipes/configs/compare_<budget>.yaml`` <- ``key=value`` / ``section.key=value``."""
    pairs = []
    for arg in argv:
        if "=" not in arg:
            raise SystemExit(f"argument {arg!r} is not key=value (e.g. budget=demo, train.steps=500)")
        pairs.append(arg.split("=", 1))
    budget = dict(pairs).get("budget", DEFAULTS["budget"])
    preset = Path(budget) if budget.endswith((".yaml", ".yml")) else CONFIGS / f"compare_{budget}.yaml"
    if not preset.is_file():
        known = sorted(p.stem.removeprefix("compare_") for p in CONFIGS.glob("compare_*.yaml"))
        raise SystemExit(f"unknown budget {budget!r}: no {preset}; known budgets: {known} (or a .yaml path)")
    cfg = copy.deepcopy(DEFAULTS)
    loaded = yaml.safe_load(preset.read_text()) or {}
    if not isinstance(loaded, dict):
        raise SystemExit(f"{preset}: a budget file must be a mapping of settings")
    _merge(cfg, loaded, str(preset))
    cfg["budget"] = budget
    for k, v in pairs:
        if k == "budget":
            continue
        parts = k.split(".")
        node = cfg
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                sections = [s for s, x in DEFAULTS.items() if isinstance(x, dict)]
                raise SystemExit(f"unknown setting {k!r}; sections: {sections}")
            node = node[p]
        if parts[-1] not in node or isinstance(node[parts[-1]], dict):
            raise SystemExit(f"unknown setting {k!r}; known: {sorted(node)}")
        node[parts[-1]] = _coerce(k, v, node[parts[-1]])
    check_config(cfg)
    cfg["name"] = cfg["name"] or Path(budget).stem.removeprefix("compare_")
    return cfg


def check_config(cfg: dict) -> None:
    bad = [m for m in cfg["methods"] if m not in METHOD_NAMES]
    if bad or not cfg["methods"]:
        raise SystemExit(f"methods={cfg['methods']}: choose from {list(METHOD_NAMES)}")
    if not cfg["seeds"] or len(set(cfg["seeds"])) != len(cfg["seeds"]):
        raise SystemExit(f"seeds={cfg['seeds']}: need a non-empty list of distinct ints")
    if cfg["train"]["engine"] not in ("stack", "fused", "reference"):
        raise SystemExit(f"train.engine={cfg['train']['engine']!r}: use stack, fused or reference")
    if cfg["select"] not in ("final", "validation"):
        raise SystemExit(f"select={cfg['select']!r}: use final or validation")
    if cfg["mode"] not in ("compare", "sweep", "both", "train"):
        raise SystemExit(f"mode={cfg['mode']!r}: use compare, sweep, both or train")
    for k in ("trials", "tasks"):
        if int(cfg["eval"][k]) < 1:
            raise SystemExit(f"eval.{k}={cfg['eval'][k]} must be >= 1")
    if cfg["dataset"] and not Path(cfg["dataset"]).is_dir():
        raise SystemExit(f"dataset={cfg['dataset']!r} is not a folder; collect one (recipes/collect.py) or drop it")


# ---------------------------------------------------------------------------------------- stages
def _load_recipe(name: str):
    """Import ``recipes/<name>.py`` (compare calls the other recipes' entry functions only)."""
    mod_name = f"fanav_recipes_{name}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, Path(__file__).resolve().parent / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = mod
    spec.loader.exec_module(mod)
    return mod


def _tag(*parts) -> str:
    """Short hash of settings: folders of different settings never mix (collect and train refuse that)."""
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:8]


def run_root_of(cfg: dict, dataset: str) -> Path:
    """``runs/compare_<name>_<hash of dataset and training settings except steps>`` (more steps resume)."""
    if cfg["run_root"]:
        return Path(cfg["run_root"])
    train = {k: v for k, v in cfg["train"].items() if k not in ("steps", "progress", "num_threads", "log_every")}
    return Path(f"runs/compare_{Path(cfg['name']).name}_{_tag(str(Path(dataset).resolve()), train, cfg['robot'])}")


def stage_data(cfg: dict) -> tuple[str, dict]:
    """The dataset folder (reused or collected) and its metadata."""
    if cfg["dataset"]:
        path = cfg["dataset"]
    else:
        collect = _load_recipe("collect")
        c = cfg["collect"]
        policy = c["policy"]
        demonstrator = next((p for p in cfg["demonstrator"] if Path(p).is_file()), cfg["demonstrator"][0])
        path = cfg["data_dir"] or f"data/compare_{Path(cfg['name']).name}_{_tag(c, cfg['robot'])}"
        ccfg = collect.CollectConfig(out=path, scenario=c["scenario"], robot=cfg["robot"], policy=policy,
                                     demonstrator=demonstrator, total=int(c["total"]),
                                     exp_ratio=float(c["exp_ratio"]), seed=int(c["seed"]),
                                     workers=int(c["workers"]), num_envs=int(c["num_envs"]),
                                     frames_per_batch=int(c["frames_per_batch"]), segment=int(c["segment"]),
                                     p_arm=float(c["p_arm"]), inject=str(c["inject"]), noise=str(c["noise"]),
                                     noise_scale=float(c["noise_scale"]),
                                     noise_std=tuple(float(x) for x in c["noise_std"]),
                                     noise_corr=float(c["noise_corr"]), progress=bool(c["progress"]))
        collect.run(ccfg)
    if not (Path(path) / "metadata.json").is_file():
        raise SystemExit(f"dataset={path}: no metadata.json there, so not a dataset folder of recipes/collect.py; "
                         f"collect one or point dataset= at one")
    meta = json.loads((Path(path) / "metadata.json").read_text())
    return path, meta


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """``auto`` -> ``bf16`` where ``device`` runs bfloat16 natively, else ``fp32``; other values unchanged."""
    if precision != "auto":
        return precision
    from fanav_trl.learn.fused import bf16_supported

    return "bf16" if bf16_supported(device)[0] else "fp32"


def train_config(cfg: dict, method: str, dataset: str, run_dir: str, **over):
    from fanav_trl.learn.training import TrainConfig
    from fanav_trl.sim.scenario import load_robot

    t = dict(cfg["train"])
    t.update(over)
    t["precision"] = resolve_precision(str(t["precision"]))
    rob = load_robot(cfg["robot"])
    return TrainConfig(method=method, dataset=dataset, run_dir=run_dir, steps=int(t["steps"]),
                       steps_per_epoch=int(t["steps_per_epoch"]), checkpoint_every=int(t["checkpoint_every"]),
                       log_every=int(t["log_every"]), batch_size=int(t["batch_size"]), ratio=t["ratio"],
                       temperature=float(t["temperature"]), reward_scale=float(t["reward_scale"]),
                       crash_oversample=int(t["crash_oversample"]), num_threads=t["num_threads"],
                       hidden=tuple(int(h) for h in t["hidden"]), fused=t["engine"] in ("stack", "fused"),
                       precision=str(t["precision"]), compile=bool(t["compile"]),
                       progress=bool(t["progress"]), logger=str(t["logger"]),
                       action_low=(rob.v_min, -rob.w_max), action_high=(rob.v_max, rob.w_max))


def stage_train(cfg: dict, dataset: str, methods, seeds, run_root: Path, data=None, **over) -> dict:
    """Train every (method, seed); returns ``{method: {seed: run folder}}`` and the wall time per method.

    ``train.engine``: ``stack`` (default) trains all IQL runs side by side in one process and the BC
    runs in a second stack (:func:`fanav_trl.learn.training.train_stack`, fused update, each run with
    its own data order, targets and optimizer); ``fused`` / ``reference`` train the runs one after
    another with the fused or the reference (stock ``IQLLoss``) update."""
    from fanav_trl.learn.training import train_seeds, train_stack

    engine = cfg["train"]["engine"]
    if engine == "stack":
        t0 = time.time()
        keys = [(m, s) for m in methods for s in seeds]
        cfgs = [dataclasses.replace(train_config(cfg, m, dataset, "", **over),
                                    seed=s, run_dir=str(run_root / m / f"seed_{s}")) for m, s in keys]
        res = train_stack(cfgs, data)
        out: dict = {m: {} for m in methods}
        for (m, s), r in zip(keys, res):
            out[m][s] = r.run_dir
        wall = round(time.time() - t0, 1)
        print(f"[compare] trained {len(keys)} runs ({', '.join(METHOD_NAMES.get(m, m) for m in methods)} x "
              f"{len(seeds)} seed(s)) x {cfgs[0].steps} steps side by side in {wall} s")
        return {"runs": out, "seconds": {"stack": wall}}
    out, secs = {}, {}
    for m in methods:
        t0 = time.time()
        tc = train_config(cfg, m, dataset, str(run_root / m), **over)
        res = train_seeds(tc, seeds, data=data)
        out[m] = {s: r.run_dir for s, r in zip(seeds, res)}
        secs[m] = round(time.time() - t0, 1)
        print(f"[compare] trained {METHOD_NAMES.get(m, m)}: {len(seeds)} seed(s) x {tc.steps} steps in {secs[m]} s")
    return {"runs": out, "seconds": secs}


def _cache_key(path: Path, kwargs: dict) -> str:
    st = path.stat()
    raw = json.dumps({"p": str(path.resolve()), "size": st.st_size, "mtime": st.st_mtime_ns, "kw": kwargs},
                     sort_keys=True, default=str)
    return hashlib.sha1(raw.encode()).hexdigest()[:16]


def _result_to_json(res: EvalResult) -> dict:
    d = res.to_json()
    d["trajectories"] = {r: [np.round(t[:, :2], 4).tolist() for t in ts] for r, ts in res.trajectories.items()}
    return d


def _result_from_json(d: dict) -> EvalResult:
    import torch
    from tensordict import TensorDict

    from fanav_trl.sim.scenario import Task

    episodes = {}
    for room, cols in d["episodes"].items():
        tens = {k: torch.tensor(v) for k, v in cols.items()}
        episodes[room] = TensorDict(tens, batch_size=next(iter(tens.values())).shape[:2])
    rates = {r: {m: tuple(v) for m, v in per.items()} for r, per in d["rates"].items()}
    trajs = {r: [np.asarray(t, dtype=float).reshape(-1, 2) for t in ts] for r, ts in d["trajectories"].items()}
    tasks = {r: [Task(*t) for t in ts] for r, ts in d.get("tasks", {}).items()}
    return EvalResult(episodes=episodes, rates=rates, trajectories=trajs, tasks=tasks, seconds=d.get("seconds", {}))


def evaluate_cached(paths: list[Path], kwargs: dict, workers: int = 1) -> list[EvalResult]:
    """Evaluate actor files, reusing ``<file>.eval_<key>.json`` written by an earlier identical call."""
    out: list[EvalResult | None] = [None] * len(paths)
    todo = []
    for i, p in enumerate(paths):
        cache = p.with_name(f"{p.stem}.eval_{_cache_key(p, kwargs)}.json")
        if cache.is_file():
            out[i] = _result_from_json(json.loads(cache.read_text()))
        else:
            todo.append((i, p, cache))
    # one policy at a time unless workers > 1, so that a killed run keeps every finished evaluation
    chunk = max(1, int(workers))
    for k in range(0, len(todo), chunk):
        part = todo[k:k + chunk]
        results = evaluate_checkpoints([p for _, p, _ in part], workers=workers, **kwargs)
        for (i, _, cache), res in zip(part, results):
            text = json.dumps(_result_to_json(res))
            atomic_write(cache, lambda tmp, text=text: Path(tmp).write_text(text), durable=False)
            out[i] = res
    return out  # type: ignore[return-value]


def _snapshots(run_dir: Path) -> list[tuple[int, Path]]:
    snaps = []
    for p in sorted((run_dir / "actors").glob("actor_*.pt")):
        tail = p.stem.split("_")[-1]
        if tail.isdigit():
            snaps.append((int(tail), p))
    return snaps


def stage_select(cfg: dict, runs: dict) -> dict:
    """``{method: {seed: (actor file, step, validation rates or None)}}``."""
    chosen: dict = {}
    if cfg["select"] == "final":
        for m, per_seed in runs.items():
            chosen[m] = {s: (Path(d) / "actor.pt", None, None) for s, d in per_seed.items()}
        return chosen
    kwargs = dict(scenarios=list(cfg["select_rooms"]), trials=1, tasks=int(cfg["select_tasks"]), split="validation",
                  robot=cfg["robot"], max_steps=int(cfg["eval"]["max_steps"]) or None, keep_trajectories=False)
    for m, per_seed in runs.items():
        chosen[m] = {}
        for s, d in per_seed.items():
            snaps = _snapshots(Path(d))
            if not snaps:
                snaps = [(-1, Path(d) / "actor.pt")]
            results = evaluate_cached([p for _, p in snaps], kwargs, workers=int(cfg["eval"]["workers"]))
            scored = []
            for (step, p), res in zip(snaps, results):
                o = res.rates["Overall"]
                scored.append((o["SR"][0], -o["CR"][0], step, p, res.rates))
            best = max(scored, key=lambda x: (x[0], x[1], x[2]))
            chosen[m][s] = (best[3], best[2], best[4])
            print(f"[compare] {METHOD_NAMES[m]} seed {s}: selected step {best[2]} on validation "
                  f"(SR {best[0]:.1f}, CR {-best[1]:.1f}; {len(snaps)} snapshots)")
    return chosen


def stage_eval(cfg: dict, chosen: dict) -> dict:
    """``{method: [EvalResult per seed]}`` on the evaluation trials (each policy once)."""
    kwargs = _eval_kwargs(cfg)
    e = cfg["eval"]
    flat = [(m, s, p) for m, per in chosen.items() for s, (p, _, _) in per.items()]
    results = evaluate_cached([p for _, _, p in flat], kwargs, workers=int(e["workers"]))
    out: dict = {m: [] for m in chosen}
    for (m, _, _), r in zip(flat, results):
        out[m].append(r)
    return out


# ---------------------------------------------------------------------------------------- tables
def outcome_stack(results: list[EvalResult], room: str, key: str) -> np.ndarray:
    """``[seeds, trials, tasks]`` booleans of ``key`` (success / collision / timeout)."""
    return np.stack([r.episodes[room][key].numpy().astype(bool) for r in results], 0)


def rates_table(evals: dict, rooms: list[str]) -> dict:
    """method -> room/Overall -> metric -> (mean, std over seeds x trials)."""
    table = {}
    for m, results in evals.items():
        per = {}
        for r in rooms:
            s = outcome_stack(results, r, "success")
            c = outcome_stack(results, r, "collision")
            per[r] = room_rates(s.reshape(-1, s.shape[-1]), c.reshape(-1, c.shape[-1]))
        per["Overall"] = overall([per[r] for r in rooms])
        table[METHOD_NAMES[m]] = per
    return table


def ci_table(evals: dict, rooms: list[str], n_boot: int) -> dict:
    """method -> room/Overall -> metric -> (mean, lo, hi), 95% bootstrap over seeds then trials."""
    keys = {"SR": "success", "CR": "collision", "TR": "timeout"}
    out = {}
    for m, results in evals.items():
        per = {r: {} for r in rooms + ["Overall"]}
        for metric, key in keys.items():
            stacks = {r: outcome_stack(results, r, key) for r in rooms}
            for r in rooms:
                per[r][metric] = rate_interval(stacks[r], n_boot=n_boot, seed=0)
            per["Overall"][metric] = overall_rate_interval(stacks, n_boot=n_boot, seed=0)
        out[METHOD_NAMES[m]] = per
    return out


def write_ci(folder: Path, ci: dict, title: str) -> str:
    rooms = list(next(iter(ci.values())).keys())
    with open(folder / "table_ci.csv", "w") as f:
        f.write("method,metric," + ",".join(f"{r}_mean,{r}_lo,{r}_hi" for r in rooms) + "\n")
        for m, per in ci.items():
            for metric in METRICS:
                f.write(f"{m},{metric}," + ",".join("{:.2f},{:.2f},{:.2f}".format(*per[r][metric]) for r in rooms)
                        + "\n")
    head = "| method | " + " | ".join(f"{r} {mt}" for r in rooms for mt in METRICS) + " |"
    lines = [f"**{title}**", "", head, "|---" * (1 + len(rooms) * 3) + "|"]
    for m, per in ci.items():
        lines.append(f"| {m} | " + " | ".join("{:.1f} [{:.1f}, {:.1f}]".format(*per[r][mt])
                                              for r in rooms for mt in METRICS) + " |")
    md = "\n".join(lines)
    (folder / "table_ci.md").write_text(md + "\n")
    return md


def paired_rows(evals: dict, rooms: list[str], n_boot: int) -> list[dict]:
    """Paired per-task differences (pp) of each method vs BC and vs IQL-SO, per room and Overall."""
    rows = []
    for base in ("bc", "iql_so"):
        if base not in evals:
            continue
        for m in evals:
            if m == base:
                continue
            if len(evals[m]) != len(evals[base]):
                continue
            for metric, key in (("SR", "success"), ("CR", "collision")):
                a = {r: outcome_stack(evals[m], r, key).reshape(len(evals[m]), -1) for r in rooms}
                b = {r: outcome_stack(evals[base], r, key).reshape(len(evals[base]), -1) for r in rooms}
                for r in rooms:
                    d, lo, hi = paired_difference(a[r], b[r], n_boot=n_boot, seed=0)
                    rows.append({"method": METHOD_NAMES[m], "baseline": METHOD_NAMES[base], "room": r,
                                 "metric": metric, "diff": d, "lo": lo, "hi": hi})
                d, lo, hi = overall_paired_difference(a, b, n_boot=n_boot, seed=0)
                rows.append({"method": METHOD_NAMES[m], "baseline": METHOD_NAMES[base], "room": "Overall",
                             "metric": metric, "diff": d, "lo": lo, "hi": hi})
    return rows


def resolution_note(ours: dict, rooms: list[str], n_per_room: int, shape: str, rows: list[dict]) -> str:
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


def write_paired(folder: Path, rows: list[dict], rooms: list[str], note: str) -> str:
    with open(folder / "paired.csv", "w") as f:
        f.write("method,baseline,room,metric,diff_pp,lo_pp,hi_pp\n")
        for r in rows:
            f.write(f"{r['method']},{r['baseline']},{r['room']},{r['metric']},{r['diff']:.2f},{r['lo']:.2f},"
                    f"{r['hi']:.2f}\n")
    cols = rooms + ["Overall"]
    lines = ["**Paired per-task differences, method - baseline, percentage points, 95% bootstrap over seeds "
             "and tasks** (an interval excluding 0 is a resolved difference)", "",
             "| method | baseline | metric | " + " | ".join(cols) + " |", "|---" * (3 + len(cols)) + "|"]
    index = {(r["method"], r["baseline"], r["metric"], r["room"]): r for r in rows}
    seen = []
    for r in rows:
        k = (r["method"], r["baseline"], r["metric"])
        if k in seen:
            continue
        seen.append(k)
        cells = []
        for c in cols:
            x = index.get((*k, c))
            cells.append("" if x is None else f"{x['diff']:+.1f} [{x['lo']:+.1f}, {x['hi']:+.1f}]")
        lines.append(f"| {k[0]} | {k[1]} | Δ{k[2]} | " + " | ".join(cells) + " |")
    md = "\n".join(lines + ["", note])
    (folder / "paired.md").write_text(md + "\n")
    return md


def rooms_line(evals) -> str:
    """Which room files the table's columns are (name, file, sha256 prefix), for its caption."""
    from fanav_trl.sim.scenario import ScenarioError, load_scenario

    parts = []
    for room in next(iter(evals.values()))[0].episodes:
        try:
            path = Path(load_scenario(room, check_tasks=False).path).resolve()
        except ScenarioError:  # given by a path whose room has another name
            parts.append(room)
            continue
        shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        parts.append(f"{room} = `{shown}` (sha256 {hashlib.sha256(path.read_bytes()).hexdigest()[:12]})")
    return "Rooms: " + ", ".join(parts) + "."


def side_by_side(ours: dict, paper_path: Path) -> tuple[dict, str]:
    """Our rows with the paper's Table III rows interleaved (``<method> (paper)``)."""
    if not paper_path.is_file():
        return ours, "(the paper's table results/paper/table3.csv is missing)"
    paper = read_table(paper_path)
    rooms = list(next(iter(ours.values())).keys())
    both = {}
    for m, per in ours.items():
        both[f"{m} (ours)"] = per
        if m in paper and all(r in paper[m] for r in rooms):
            both[f"{m} (paper)"] = {r: paper[m][r] for r in rooms}
    return both, "paper: Table III of the paper (results/paper/table3.csv), 1 policy x 3 trials x 50 tasks"


# ---------------------------------------------------------------------------------------- figure
def save_figure(folder: Path, cfg: dict, evals: dict) -> Path | None:
    from fanav_trl.plots import save_method_panels
    from fanav_trl.sim.scenario import load_scenario

    rooms = list(next(iter(evals.values()))[0].episodes)
    room = cfg["figure_room"] if cfg["figure_room"] in rooms else rooms[-1]
    room_file = dict(zip(rooms, cfg["eval"]["rooms"]))[room]
    panels = {}
    for m, results in evals.items():
        r = results[0]
        tasks = r.tasks[room]
        rr = room_rates(r.episodes[room]["success"].numpy(), r.episodes[room]["collision"].numpy())
        panels[METHOD_NAMES[m]] = {
            "trajectories": r.trajectories[room],
            "outcomes": r.outcomes(room),
            "starts": np.array([[t.sx, t.sy] for t in tasks]),
            "goals": np.array([[t.gx, t.gy] for t in tasks]),
            "subtitle": f"SR {rr['SR'][0]:.0f}%  CR {rr['CR'][0]:.0f}%  TR {rr['TR'][0]:.0f}%",
        }
    n_tasks = len(next(iter(evals.values()))[0].tasks[room])
    return save_method_panels(folder / f"fig5_{room}.png", load_scenario(room_file), panels,
                              title=f"{room}: all {n_tasks} evaluation tasks, seed {cfg['seeds'][0]} of each method")


# ---------------------------------------------------------------------------------------- runs
def _prepare(cfg: dict, argv: list[str], prefix: str = "") -> Path:
    """``results/<name>/`` with the resolved settings and the command; ``prefix`` keeps a sweep's
    ``sweep_config.yaml`` / ``sweep_command.txt`` apart from the comparison's files in the same folder."""
    folder = ROOT / "results" / cfg["name"] if not Path(cfg["name"]).is_absolute() else Path(cfg["name"])
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{prefix}config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    cmd = "python recipes/compare.py " + " ".join(shlex.quote(a) for a in argv)
    (folder / f"{prefix}command.txt").write_text(cmd.strip() + "\n")
    return folder


def _eval_kwargs(cfg: dict) -> dict:
    e = cfg["eval"]
    return dict(scenarios=list(e["rooms"]), trials=int(e["trials"]), tasks=int(e["tasks"]), split="trials",
                robot=cfg["robot"], max_steps=int(e["max_steps"]) or None)


def run_compare(cfg: dict, argv: list[str]) -> dict:
    t_start = time.time()
    Evaluator(**_eval_kwargs(cfg))  # unknown rooms / too few tasks: refuse before any work
    folder = _prepare(cfg, argv)
    timings = {}
    t0 = time.time()
    dataset, meta = stage_data(cfg)
    timings["data_s"] = round(time.time() - t0, 1)
    run_root = run_root_of(cfg, dataset)
    from fanav_trl.learn.data import load_dataset

    data = load_dataset(dataset)
    t0 = time.time()
    tr = stage_train(cfg, dataset, cfg["methods"], cfg["seeds"], run_root, data=data)
    timings["train_s"] = round(time.time() - t0, 1)
    timings["train_s_per_method"] = tr["seconds"]
    t0 = time.time()
    chosen = stage_select(cfg, tr["runs"])
    timings["select_s"] = round(time.time() - t0, 1)
    t0 = time.time()
    evals = stage_eval(cfg, chosen)
    timings["eval_s"] = round(time.time() - t0, 1)

    rooms = list(next(iter(evals.values()))[0].episodes)  # room names (the config may hold paths)
    e = cfg["eval"]
    k = len(cfg["seeds"])
    shape = f"{k} seed(s) x {e['trials']} trials x {e['tasks']} tasks per room"
    ours = rates_table(evals, rooms)
    write_table(folder / "table.csv", ours)
    both, paper_note = side_by_side(ours, PAPER_TABLE)
    write_table(folder / "table_with_paper.csv", both)
    md_ours = format_table(ours, title=f"Ours ({cfg['name']}: {shape}; mean ± population std over seeds x trials)")
    md_both = format_table(both, title="Ours beside the paper's Table III")
    ci = ci_table(evals, rooms, int(cfg["n_boot"]))
    md_ci = write_ci(folder, ci, f"Ours with 95% bootstrap intervals (seeds, then the tasks of every trial, "
                                 f"resampled); {shape}")
    prow = paired_rows(evals, rooms, int(cfg["n_boot"]))
    note = resolution_note(ours, rooms, k * int(e["trials"]) * int(e["tasks"]), shape, prow)
    md_paired = write_paired(folder, prow, rooms, note) if prow else ""
    fig = save_figure(folder, cfg, evals)

    # BC must be credible: within ~10 points of the data policy's own success rate in SEnv1
    stats = meta.get("stats", {})
    demo_sr = stats.get("demonstrator_success_rate")
    bc_check = None
    if "bc" in evals and demo_sr is not None and "SEnv1" in rooms:
        bc_sr = ours["BC"]["SEnv1"]["SR"][0]
        bc_check = {"bc_SEnv1_SR": bc_sr, "data_policy_SR": 100 * demo_sr, "gap_pp": 100 * demo_sr - bc_sr,
                    "credible": bool(100 * demo_sr - bc_sr <= 10.0)}
    episodes = {METHOD_NAMES[m]: {str(s): {r: {kk: res.episodes[r][kk].tolist() for kk in res.episodes[r].keys()}
                                           for r in rooms} for s, res in zip(cfg["seeds"], results)}
                for m, results in evals.items()}
    (folder / "episodes.json").write_text(json.dumps(episodes))
    timings["total_s"] = round(time.time() - t_start, 1)
    summary = {
        "name": cfg["name"], "budget": cfg["budget"], "dataset": dataset,
        "dataset_counts": meta.get("counts"), "data_policy": (meta.get("config") or {}).get("policy"),
        "data_policy_success_rate": demo_sr,
        "selection": {METHOD_NAMES[m]: {str(s): {"actor": str(p), "step": st, "validation": v}
                                        for s, (p, st, v) in per.items()} for m, per in chosen.items()},
        "select": cfg["select"], "bc_check": bc_check, "timings": timings,
        "eval_seconds_per_room": {METHOD_NAMES[m]: [r.seconds for r in res] for m, res in evals.items()},
    }
    (folder / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    bc_line = ""
    if bc_check:
        bc_line = (f"BC check: BC SR in SEnv1 {bc_check['bc_SEnv1_SR']:.1f}% vs the data policy's "
                   f"{bc_check['data_policy_SR']:.1f}% ({'within' if bc_check['credible'] else 'NOT within'} "
                   f"10 points{'' if bc_check['credible'] else ': the baseline is not credible at this budget'})")
    sel_line = ("checkpoints: each run's final actor" if cfg["select"] == "final" else
                f"checkpoints: selected on validation tasks of {cfg['select_rooms']} ({cfg['select_tasks']} each)")
    text = "\n\n".join(x for x in (
        f"# Comparison `{cfg['name']}`", f"Budget `{cfg['budget']}`: dataset {meta.get('counts')} rows "
        f"({dataset}), {cfg['train']['steps']} updates, seeds {cfg['seeds']}, {shape}; {sel_line}. "
        f"Wall time {timings['total_s']:.0f} s (data {timings['data_s']:.0f}, train {timings['train_s']:.0f}, "
        f"selection {timings['select_s']:.0f}, evaluation {timings['eval_s']:.0f}).",
        rooms_line(evals), md_ours, md_both + "\n\n" + paper_note, md_ci, md_paired, bc_line,
        f"![Fig. 5]({fig.name})" if fig else "", f"Command: `{(folder / 'command.txt').read_text().strip()}`")
        if x)
    (folder / "table.md").write_text(text + "\n")
    print(md_ours)
    print()
    print(md_both)
    if md_paired:
        print()
        print(md_paired)
    if bc_line:
        print(bc_line)
    print(f"[compare] wrote {folder}/ (table.md, table.csv, table_ci.*, paired.*, {fig.name if fig else ''}, "
          f"summary.json) in {timings['total_s']:.0f} s")
    return summary


def cpu_times() -> dict | None:
    """Cumulative busy / idle / steal jiffies of all CPUs from ``/proc/stat`` (None where there is none).

    ``steal`` is time the hypervisor gave this VM's virtual CPUs to someone else: on a shared host it
    slows a timed run without any process here using the CPU."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (f + [0] * 8)[:8]
    return {"busy": user + nice + system + irq + softirq, "idle": idle + iowait, "steal": steal}


def steal_share(before: dict | None, after: dict | None) -> float | None:
    """Share of the CPU time between two :func:`cpu_times` readings that the hypervisor stole."""
    if not before or not after:
        return None
    d = {k: after[k] - before[k] for k in before}
    total = sum(d.values())
    return round(d["steal"] / total, 3) if total > 0 else None


def run_train(cfg: dict, argv: list[str]) -> dict:
    """Stages 1-2 only (data, training), timed: ``train_timing.json`` in ``results/<name>/``."""
    folder = _prepare(cfg, argv, prefix="train_")
    t0 = time.time()
    dataset, _meta = stage_data(cfg)
    data_s = round(time.time() - t0, 1)
    from fanav_trl.learn.data import load_dataset

    data = load_dataset(dataset)
    run_root = run_root_of(cfg, dataset)
    fresh = not any(run_root.glob("*/seed_*/checkpoints/ckpt_*.pt"))  # else the rate would cover only new steps
    t0, cpu0 = time.time(), cpu_times()
    tr = stage_train(cfg, dataset, cfg["methods"], cfg["seeds"], run_root, data=data)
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
    (folder / "train_timing.json").write_text(json.dumps(timing, indent=1))
    if fresh:
        print(f"[compare] {n} runs x {steps} steps in {train_s:.0f} s = {timing['updates_per_s']:.0f} updates/s "
              f"aggregate; 300k steps at this rate: {timing['hours_for_300k_steps']:.2f} h"
              + (f" (the hypervisor stole {100 * steal:.0f}% of the CPU meanwhile)" if steal else ""))
    else:
        print(f"[compare] {n} runs trained to {steps} steps in {train_s:.0f} s (resumed runs: no rate recorded)")
    return timing


def natural_share(meta: dict) -> float:
    c = meta["counts"]
    return c["col"] / max(c["col"] + c["exp"], 1)


def run_sweep(cfg: dict, argv: list[str]) -> dict:
    """IQL-CA over rho on validation tasks; SR/CR against rho (no evaluation trial is touched)."""
    t_start = time.time()
    sw = cfg["sweep"]
    kwargs = dict(scenarios=list(sw["rooms"]), trials=1, tasks=int(sw["tasks"]), split="validation",
                  robot=cfg["robot"], max_steps=int(cfg["eval"]["max_steps"]) or None, keep_trajectories=False)
    Evaluator(**kwargs)  # refuse bad rooms / task counts before any work
    folder = _prepare(cfg, argv, prefix="sweep_")
    dataset, meta = stage_data(cfg)
    from fanav_trl.learn.data import load_dataset

    data = load_dataset(dataset)
    run_root = run_root_of(cfg, dataset)
    seeds = list(sw["seeds"] or cfg["seeds"])
    nat = natural_share(meta)
    from fanav_trl.learn.training import train_seeds, train_stack

    roots = {}
    for rho in sw["ratios"]:
        same_as_main = rho != "natural" and math.isclose(float(rho), float(cfg["train"]["ratio"]))
        roots[str(rho)] = run_root / "iql_ca" if same_as_main else run_root / "sweep" / f"rho_{rho}"
    actors: dict = {}
    if cfg["train"]["engine"] == "stack":  # every rho x seed side by side
        keys = [(rho, s) for rho in sw["ratios"] for s in seeds]
        cfgs = [dataclasses.replace(train_config(cfg, "iql_ca", dataset, "", ratio=rho), seed=s,
                                    run_dir=str(roots[str(rho)] / f"seed_{s}")) for rho, s in keys]
        for (rho, _), r in zip(keys, train_stack(cfgs, data)):
            actors.setdefault(str(rho), []).append(r.actor_path)
    else:
        for rho in sw["ratios"]:
            tc = train_config(cfg, "iql_ca", dataset, str(roots[str(rho)]), ratio=rho)
            actors[str(rho)] = [r.actor_path for r in train_seeds(tc, seeds, data=data)]
    rows = []
    for rho in sw["ratios"]:
        evals = evaluate_cached(actors[str(rho)], kwargs, workers=int(cfg["eval"]["workers"]))
        x = nat if rho == "natural" else float(rho)
        row = {"rho": rho, "rho_value": x}
        for metric, key in (("SR", "success"), ("CR", "collision")):
            stacks = {r: outcome_stack(evals, r, key) for r in evals[0].episodes}
            row[metric], row[f"{metric}_lo"], row[f"{metric}_hi"] = overall_rate_interval(
                stacks, n_boot=int(cfg["n_boot"]), seed=0)
        rows.append(row)
        print(f"[sweep] rho={rho} ({x:.4f}): validation SR {row['SR']:.1f} CR {row['CR']:.1f}")
    with open(folder / "sweep.csv", "w") as f:
        f.write("rho,rho_value,SR,SR_lo,SR_hi,CR,CR_lo,CR_hi\n")
        for r in rows:
            f.write(f"{r['rho']},{r['rho_value']:.4f}," + ",".join(f"{r[k]:.2f}" for k in
                                                                   ("SR", "SR_lo", "SR_hi", "CR", "CR_lo", "CR_hi"))
                    + "\n")
    md = "\n".join([f"**IQL-CA over rho, validation tasks ({sw['rooms']}, {sw['tasks']} each), {len(seeds)} seed(s), "
                    f"{cfg['train']['steps']} updates; mean over rooms, 95% bootstrap**", "",
                    "| rho | SR | CR |", "|---|---|---|"] +
                   [f"| {r['rho']} ({r['rho_value']:.4f}) | {r['SR']:.1f} [{r['SR_lo']:.1f}, {r['SR_hi']:.1f}] | "
                    f"{r['CR']:.1f} [{r['CR_lo']:.1f}, {r['CR_hi']:.1f}] |" for r in rows])
    (folder / "sweep.md").write_text(md + "\n")
    _plot_sweep(folder / "sweep.png", rows)
    print(md)
    print(f"[sweep] wrote {folder}/sweep.md, sweep.csv, sweep.png in {time.time() - t_start:.0f} s")
    return {"rows": rows}


def _plot_sweep(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rows, key=lambda r: r["rho_value"])
    x = np.array([r["rho_value"] for r in rows])
    xp = np.maximum(x, 1e-3)  # rho = 0 drawn at 0.001 on the log axis
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for metric, col in (("SR", "tab:green"), ("CR", "tab:red")):
        y = np.array([r[metric] for r in rows])
        lo = np.array([r[f"{metric}_lo"] for r in rows])
        hi = np.array([r[f"{metric}_hi"] for r in rows])
        ax.errorbar(xp, y, yerr=[y - lo, hi - y], color=col, marker="o", capsize=3, label=metric)
    ax.set_xscale("log")
    ax.set_xticks(xp)
    ax.set_xticklabels([("natural\n" if r["rho"] == "natural" else "") + f"{r['rho_value']:.3g}" for r in rows],
                       fontsize=8)
    ax.set_xlabel("collision share rho of the critic batch (0 drawn at 0.001)")
    ax.set_ylabel("validation rate [%]")
    ax.set_ylim(-2, 102)
    ax.legend()
    ax.set_title("IQL-CA over rho (validation tasks)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
        if cfg["mode"] in ("compare", "both"):
            run_compare(cfg, argv)
        if cfg["mode"] in ("sweep", "both"):
            run_sweep(cfg, argv)
        if cfg["mode"] == "train":
            run_train(cfg, argv)
    except (ValueError, FileNotFoundError, FloatingPointError) as e:
        raise SystemExit(f"compare.py: {e}") from None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

