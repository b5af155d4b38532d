"""The comparison's stages (:mod:`recipes/compare.py <compare>` orchestrates them): data, training,
checkpoint selection on validation tasks, publication and evaluation, over the comparison's resolved
settings (``cfg``: the dict of :class:`CompareConfig`, from :func:`load_config`).

* :func:`stage_data` -- reuse ``dataset=`` or collect (:func:`fanav_trl.collect.run`);
* :func:`stage_train` -- every ``(key, method, run folder, overrides)`` job, side by side per stack
  (:func:`fanav_trl.launch.train_runs`); :func:`run_root_of` names the run folders after the dataset
  and every training setting but ``steps`` (more steps continue the same runs);
* :func:`stage_select` -- each run's final actor, or its best snapshot on validation tasks;
* :func:`fingerprint` -- what a published actor must come from to be reused (:mod:`fanav_trl.publish`);
* :func:`stage_eval` -- each selected policy once on the evaluation trials; :func:`save_figure` draws
  the Fig.-5 panels.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from fanav_trl import publish
from fanav_trl.config import merge_config
from fanav_trl.launch import RaySettings, evaluate_all, train_runs
from fanav_trl.learn.methods import METHODS
from fanav_trl.plots import result_panels, save_method_panels

__all__ = ["check_config", "compare_jobs", "CompareConfig", "data_path", "DEFAULTS", "eval_kwargs", "fingerprint",
           "load_config", "own_runs", "resolve_precision", "run_root_of", "run_settings", "save_figure",
           "settings_tag", "stage_data", "stage_eval", "stage_select", "stage_train", "train_config",
           "validation_kwargs"]

# ---------------------------------------------------------------------------------------- settings
# Every setting of recipes/compare.py and its default; a preset file overrides some, the command line any.
@dataclass
class CollectSection:  # recipes/collect.py's settings; inject / noise*: its defaults (the data policy's own
    scenario: str = "SEnv1"  # episodes at the calibrated noise); the demo preset: near_miss, noise none
    total: int = 4000
    exp_ratio: float = 0.9
    policy: str = "auto"
    seed: int = 0
    workers: int = 1
    num_envs: int = 8
    frames_per_batch: int = 25
    segment: int = 2000
    p_arm: float = 0.2
    inject: str = "none"
    noise: str = "sample"
    noise_scale: float = 0.424
    noise_std: list[float] = field(default_factory=lambda: [0.05, 0.3])
    noise_corr: float = 0.8
    calibration: str = ""  # a calibrate=1 file of recipes/collect.py: collect with the noise it chose
    progress: bool = True


@dataclass
class TrainSection:
    steps: int = 300
    steps_per_epoch: int = 100
    checkpoint_every: int = 1
    log_every: int = 100
    batch_size: int = 256
    ratio: float | str = 0.015  # a share, or natural
    temperature: float = 1.0
    reward_scale: float = 1.0
    crash_oversample: int = 1
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    num_threads: int = 1
    engine: str = "stack"  # stack | fused | reference
    precision: str = "fp32"  # fp32 | bf16 | auto (bf16 where it is native)
    compile: bool = False
    progress: bool = False
    logger: str = "csv"
    device: str = "cpu"  # cpu | cuda[:N] (docs/gpu.md); not part of the run folder's hash (runs resume across devices)


@dataclass
class EvalSection:
    rooms: list[str] = field(default_factory=lambda: ["SEnv1", "SEnv2", "SEnv3"])
    trials: int = 3
    tasks: int = 10
    max_steps: int = 0  # 0: the robot profile's
    workers: int = 1


@dataclass
class SweepSection:
    ratios: list[float | str] = field(default_factory=lambda: [0.0, 0.005, 0.015, 0.05, "natural"])
    rooms: list[str] = field(default_factory=lambda: ["SEnv1", "SEnv2", "SEnv3"])
    tasks: int = 20
    seeds: list[int] = field(default_factory=list)  # empty: the comparison's seeds


@dataclass
class CompareConfig:
    name: str = ""  # results/<name>; default: the budget name
    budget: str = "demo"
    mode: str = "compare"  # compare | sweep | both | train
    description: str = ""
    dataset: str = ""  # reuse this dataset folder instead of collecting
    data_dir: str = ""  # where to collect; default data/compare_<name>_<hash>
    run_root: str = ""  # default runs/compare_<name>_<hash>
    demonstrator: list[str] = field(default_factory=lambda: ["results/demonstrator/demonstrator.pt",
                                                             "runs/demonstrator/demonstrator.pt"])
    methods: list[str] = field(default_factory=lambda: ["bc", "iql_dm", "iql_so", "iql_ca"])
    seeds: list[int] = field(default_factory=lambda: [0])
    robot: str = "turtlebot"
    collect: CollectSection = field(default_factory=CollectSection)
    train: TrainSection = field(default_factory=TrainSection)
    select: str = "final"  # final | validation
    select_rooms: list[str] = field(default_factory=lambda: ["SEnv1"])
    select_tasks: int = 20
    select_every: int = 0  # validation candidates: snapshots at multiples of this many updates + the final one (0: all)
    eval: EvalSection = field(default_factory=EvalSection)
    figure_room: str = "SEnv3"
    n_boot: int = 4000
    sweep: SweepSection = field(default_factory=SweepSection)
    launcher: str = "local"  # local | ray: training stacks and policy x room evaluations as Ray tasks
    ray: RaySettings = field(default_factory=RaySettings)


DEFAULTS: dict = dataclasses.asdict(CompareConfig())


def load_config(argv: list[str], presets_dir: Path) -> dict:
    """Defaults <- ``<presets_dir>/compare_<budget>.yaml`` <- ``key=value`` / ``section.key=value``
    (``recipes/compare.py``'s settings, resolved and checked, as a plain dict)."""
    cfg = OmegaConf.to_container(merge_config(CompareConfig, argv, preset_key="budget", presets_dir=presets_dir,
                                              preset_pattern="compare_{}.yaml", default_preset="demo"))
    check_config(cfg)
    cfg["name"] = cfg["name"] or Path(cfg["budget"]).stem.removeprefix("compare_")
    return cfg


def check_config(cfg: dict) -> None:
    bad = [m for m in cfg["methods"] if m not in METHODS]
    if bad or not cfg["methods"]:
        raise SystemExit(f"methods={cfg['methods']}: choose from {list(METHODS)}")
    if not cfg["seeds"] or len(set(cfg["seeds"])) != len(cfg["seeds"]):
        raise SystemExit(f"seeds={cfg['seeds']}: need a non-empty list of distinct ints")
    for key, rho in [("train.ratio", cfg["train"]["ratio"])] + [("sweep.ratios", r) for r in cfg["sweep"]["ratios"]]:
        if isinstance(rho, str) and rho != "natural":
            raise SystemExit(f"setting {key}={rho!r}: expected a number or natural")
    if cfg["train"]["engine"] not in ("stack", "fused", "reference"):
        raise SystemExit(f"train.engine={cfg['train']['engine']!r}: use stack, fused or reference")
    if cfg["select"] not in ("final", "validation"):
        raise SystemExit(f"select={cfg['select']!r}: use final or validation")
    every, t = int(cfg["select_every"]), cfg["train"]
    if every < 0 or every % (int(t["checkpoint_every"]) * int(t["steps_per_epoch"])):
        raise SystemExit(f"select_every={every}: use 0 (every snapshot) or a multiple of the snapshot interval, "
                         f"train.checkpoint_every x steps_per_epoch = {t['checkpoint_every'] * t['steps_per_epoch']}")
    if cfg["launcher"] not in ("local", "ray"):
        raise SystemExit(f"launcher={cfg['launcher']!r}: use local or ray")
    if cfg["mode"] not in ("compare", "sweep", "both", "train"):
        raise SystemExit(f"mode={cfg['mode']!r}: use compare, sweep, both or train")
    for k in ("trials", "tasks"):
        if int(cfg["eval"][k]) < 1:
            raise SystemExit(f"eval.{k}={cfg['eval'][k]} must be >= 1")
    if cfg["dataset"] and not Path(cfg["dataset"]).is_dir():
        raise SystemExit(f"dataset={cfg['dataset']!r} is not a folder; collect one (recipes/collect.py) or drop it")


# ---------------------------------------------------------------------------------------- stages
def settings_tag(*parts) -> str:
    """Short hash of settings: folders of different settings never mix (collect and train refuse that)."""
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:8]


def run_settings(cfg: dict) -> dict:
    """The ``train`` settings that change what a run computes (not progress, threads, logging or device),
    ``precision`` resolved to what the runs train in."""
    skip = ("progress", "num_threads", "log_every", "device")
    train = {k: v for k, v in cfg["train"].items() if k not in skip}
    train["precision"] = resolve_precision(train["precision"], cfg["train"]["device"])
    return train


def run_root_of(cfg: dict, dataset: str) -> Path:
    """``runs/compare_<name>_<hash of dataset and training settings except steps>`` (more steps resume)."""
    if cfg["run_root"]:
        return Path(cfg["run_root"])
    train = {k: v for k, v in run_settings(cfg).items() if k != "steps"}  # more steps continue the same runs
    tag = settings_tag(str(Path(dataset).resolve()), train, cfg["robot"])
    return Path(f"runs/compare_{Path(cfg['name']).name}_{tag}")


def fingerprint(cfg: dict, dataset: str) -> dict:
    """What a published actor must have been produced by to be reused (:mod:`fanav_trl.publish`): the
    dataset's content, the training settings of the run folder's hash plus ``steps``, the robot and the
    selection rule."""
    return {"dataset": publish.dataset_fingerprint(dataset), "train": run_settings(cfg), "robot": cfg["robot"],
            "select": {k: cfg[k] for k in ("select", "select_rooms", "select_tasks", "select_every")}}


def data_path(cfg: dict) -> str:
    """``dataset``, or the folder a collection with the ``collect`` settings goes to."""
    if cfg["dataset"]:  # the collect section is not read (a written config.yaml holds a note there)
        return cfg["dataset"]
    collect = {k: v for k, v in cfg["collect"].items() if k != "calibration" or v}  # unset: the older folder names
    tag = settings_tag(collect, cfg["robot"])
    return cfg["data_dir"] or f"data/compare_{Path(cfg['name']).name}_{tag}"


def stage_data(cfg: dict, launcher=None) -> tuple[str, dict]:
    """The dataset folder (reused or collected) and its metadata.  With a Ray ``launcher`` the collection's
    segments run as tasks on its cluster (:class:`fanav_trl.segments.AheadSegments`)."""
    path = data_path(cfg)
    if not cfg["dataset"]:
        from fanav_trl.collect import CollectConfig, run
        from fanav_trl.kernels import call_pinned
        from fanav_trl.launch import RaySettings

        c = cfg["collect"]
        demonstrator = next((p for p in cfg["demonstrator"] if Path(p).is_file()), cfg["demonstrator"][0])
        on_ray = {} if launcher is None or launcher.name != "ray" else {
            "launcher": "ray", "ray": RaySettings(address=launcher.address, max_retries=launcher.max_retries)}
        # in a process under the AVX2 kernel pin, as recipes/collect.py: the same rows on any x86-64 CPU
        call_pinned(run, CollectConfig(out=path, robot=cfg["robot"], demonstrator=demonstrator, **on_ray,
                                       **{**c, "noise_std": tuple(c["noise_std"])}))  # the section: its fields
    if not (Path(path) / "metadata.json").is_file():
        raise SystemExit(f"dataset={path}: no metadata.json there, so not a dataset folder of recipes/collect.py; "
                         f"collect one or point dataset= at one")
    return path, json.loads((Path(path) / "metadata.json").read_text())


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """``auto`` -> ``bf16`` where ``device`` runs bfloat16 natively, else ``fp32``; other values unchanged."""
    if precision != "auto":
        return precision
    from fanav_trl.learn.fused import bf16_supported

    return "bf16" if bf16_supported(device)[0] else "fp32"


def train_config(cfg: dict, method: str, dataset: str, run_dir: str, **over):
    """The :class:`~fanav_trl.learn.training.TrainConfig` of one run: the ``train`` section (``over`` on top),
    ``engine`` as ``fused``, ``precision`` resolved, the robot's action bounds."""
    from fanav_trl.learn.training import TrainConfig
    from fanav_trl.sim.scenario import load_robot

    t = {**cfg["train"], **over}
    rob = load_robot(cfg["robot"])
    return TrainConfig(method=method, dataset=dataset, run_dir=run_dir, fused=t.pop("engine") in ("stack", "fused"),
                       **{**t, "hidden": tuple(t["hidden"]),
                          "precision": resolve_precision(t["precision"], t["device"])},
                       action_low=(rob.v_min, -rob.w_max), action_high=(rob.v_max, rob.w_max))


def stage_train(cfg: dict, dataset: str, jobs, data=None, launcher=None) -> dict:
    """Train every job ``(key, method, run folder, train overrides)`` (the overrides name the run's ``seed``: a job
    without one is refused, so no two seeds of a method can silently train alike); returns ``{key:
    TrainResult}`` and the wall time. ``train.engine``: ``stack`` (default) trains the IQL runs side by side
    and the BC runs in a second stack (:func:`fanav_trl.learn.training.train_stack`, fused update, each run
    with its own data order, targets and optimizer); ``fused`` / ``reference`` train the runs one after
    another with the fused or the reference (stock ``IQLLoss``) update. ``launcher=ray``: each stack (or
    run) is a Ray task (:func:`fanav_trl.launch.train_runs`)."""
    if not jobs:
        return {"runs": {}, "seconds": {}}
    if any("seed" not in over for *_, over in jobs):
        raise ValueError("stage_train: every job's overrides must name its seed, e.g. {'seed': 0}")
    t0 = time.time()
    cfgs = [dataclasses.replace(train_config(cfg, m, dataset, "", **over), run_dir=str(d)) for _, m, d, over in jobs]
    stack = cfg["train"]["engine"] == "stack"
    results = train_runs(cfgs, data, stack=stack, launcher=launcher)
    wall = round(time.time() - t0, 1)
    methods = ", ".join(dict.fromkeys(METHODS[m].display for _, m, _, _ in jobs))
    print(f"[compare] trained {len(jobs)} runs ({methods}) x {cfgs[0].steps} steps "
          f"{'side by side' if stack else 'one after another'} ({cfg['launcher']}) in {wall} s")
    return {"runs": {k: r for (k, *_), r in zip(jobs, results)}, "seconds": {"stack" if stack else "runs": wall}}


def compare_jobs(cfg: dict, run_root: Path) -> list:
    """The comparison's training jobs: ``((method, seed), method, run_root/method/seed_<s>, {"seed": s})``."""
    return [((m, s), m, run_root / m / f"seed_{s}", {"seed": s}) for m in cfg["methods"] for s in cfg["seeds"]]


def validation_kwargs(cfg: dict, rooms, tasks) -> dict:
    return dict(scenarios=list(rooms), trials=1, tasks=int(tasks), split="validation", robot=cfg["robot"],
                max_steps=int(cfg["eval"]["max_steps"]) or None, keep_trajectories=False)


def stage_select(cfg: dict, runs: dict, launcher=None) -> tuple[dict, int]:
    """``{method: {seed: (actor file, step, validation rates or None)}}`` and the number of validation
    episodes spent: each run's final actor (0 episodes), or (``select=validation``) its candidate snapshot
    (all, or those at multiples of ``select_every`` plus the last) with the highest validation SR (ties:
    lower CR, later step)."""
    if cfg["select"] == "final":
        return {m: {s: (Path(d) / "actor.pt", None, None) for s, d in per.items()} for m, per in runs.items()}, 0
    every = int(cfg["select_every"])
    snaps = {(m, s): sorted((int(p.stem.split("_")[-1]), p) for p in (Path(d) / "actors").glob("actor_*.pt")
                            if p.stem.split("_")[-1].isdigit()) or [(-1, Path(d) / "actor.pt")]
             for m, per in runs.items() for s, d in per.items()}
    snaps = {k: [(st, p) for st, p in v if not every or st % every == 0 or st == v[-1][0]] for k, v in snaps.items()}
    flat = [(key, step, p) for key, per in snaps.items() for step, p in per]
    episodes = len(flat) * len(cfg["select_rooms"]) * int(cfg["select_tasks"])
    print(f"[compare] selection: {len(flat)} snapshots x {len(cfg['select_rooms'])} room(s) x {cfg['select_tasks']} "
          f"validation tasks = {episodes} episodes")
    results = evaluate_all([p for _, _, p in flat], launcher=launcher, cached=True,
                           workers=int(cfg["eval"]["workers"]), **validation_kwargs(cfg, cfg["select_rooms"],
                                                                                    cfg["select_tasks"]))
    chosen: dict = {m: {} for m in runs}
    for (m, s) in snaps:
        scored = [(res.rates["Overall"]["SR"][0], -res.rates["Overall"]["CR"][0], step, p, res.rates)
                  for (key, step, p), res in zip(flat, results) if key == (m, s)]
        best = max(scored, key=lambda x: (x[0], x[1], x[2]))
        chosen[m][s] = (best[3], best[2], best[4])
        print(f"[compare] {METHODS[m].display} seed {s}: selected step {best[2]} on validation "
              f"(SR {best[0]:.1f}, CR {-best[1]:.1f}; {len(scored)} snapshots)")
    return chosen, episodes


def stage_eval(cfg: dict, chosen: dict, launcher=None) -> dict:
    """``{method: [EvalResult per seed]}`` on the evaluation trials (each policy once)."""
    flat = [(m, p) for m, per in chosen.items() for (p, _, _) in per.values()]
    results = evaluate_all([p for _, p in flat], launcher=launcher, cached=True, workers=int(cfg["eval"]["workers"]),
                           **eval_kwargs(cfg))
    out: dict = {m: [] for m in chosen}
    for (m, _), r in zip(flat, results):
        out[m].append(r)
    return out


def save_figure(folder: Path, cfg: dict, evals: dict) -> Path | None:
    """``fig5_<room>.png``: each method's first seed on every evaluation task of ``figure_room``."""
    from fanav_trl.sim.scenario import load_scenario

    rooms = list(next(iter(evals.values()))[0].episodes)
    room = cfg["figure_room"] if cfg["figure_room"] in rooms else rooms[-1]
    panels = result_panels({METHODS[m].display: results[0] for m, results in evals.items()}, room)
    n_tasks = len(next(iter(evals.values()))[0].tasks[room])
    scenario = load_scenario(dict(zip(rooms, cfg["eval"]["rooms"]))[room])
    return save_method_panels(folder / f"fig5_{room}.png", scenario, panels,
                              title=f"{room}: all {n_tasks} evaluation tasks, seed {cfg['seeds'][0]} of each method")


def eval_kwargs(cfg: dict) -> dict:
    e = cfg["eval"]
    return dict(scenarios=list(e["rooms"]), trials=int(e["trials"]), tasks=int(e["tasks"]), split="trials",
                robot=cfg["robot"], max_steps=int(e["max_steps"]) or None)


def own_runs(cfg: dict, runs: dict) -> dict:
    """The entries of ``runs`` (keyed ``(method, seed)``) among the configuration's methods and seeds."""
    return {(m, s): v for (m, s), v in runs.items() if m in cfg["methods"] and s in cfg["seeds"]}
