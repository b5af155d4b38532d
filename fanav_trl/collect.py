"""Collection of D_exp / D_col (and timeouts) with TorchRL collectors, resumable after a kill.

:func:`run` collects (or resumes) the dataset a :class:`CollectConfig` describes: a stochastic data
policy (:mod:`fanav_trl.noise_calibration` for its noise) drives ``num_envs`` robots of a batched
``NavEnv`` per worker on random start/goal pairs, through ``torchrl.collectors.Collector``
(``workers=1``) or ``MultiSyncCollector`` (``workers>1``); :class:`fanav_trl.learn.data.EpisodeSplitter`
splits its episodes by outcome (successes to D_exp, collisions to D_col, timeouts kept apart) and
:class:`~fanav_trl.learn.data.DatasetWriter` stores them. With ``calibrate=True`` it searches the
noise level instead (:func:`run_calibration`) and collects nothing. ``recipes/collect.py`` is the
command line; its docstring explains every setting.

metadata.json
-------------
``config`` holds every setting that determines the data (a resumed run must match it).  ``stats``
holds: ``frames`` / ``seconds``; ``by_regime`` and ``rows_by_regime`` (episodes and rows finished
per regime and outcome, dropped ones included); ``stored`` (episodes and rows stored per outcome,
``natural`` = the data policy's own actions, ``injected`` = branches of a bad controller);
``dropped`` (``surplus_exp`` / ``surplus_col``: episodes of a side that was already full,
``injected_success``, ``late``: started after a segment's budget); ``data_policy`` (the policy's own
success / collision / timeout rates and collision row share over all its un-injected (regime 0)
episodes, stored or dropped); ``noise`` (the noise as applied) and ``calibration`` (the file's
content, if ``calibration=`` was given).

Segments, resume and determinism
--------------------------------
Collection runs in *segments* of ``segment`` env frames.  A segment builds fresh collectors whose
envs and policies are seeded from ``(seed, segment index, worker)``; it keeps the episodes that
*started* within its frame budget, steps on until every one of them has finished (episodes started
later are discarded, so no length bias is introduced by cutting), then appends them and commits:
the memmaps are flushed, then ``metadata.json`` is atomically replaced with the new counts, the next
segment index and the adapted ``p_arm``.  A run killed at any moment (``kill -9`` included) leaves
exactly the episodes of the committed segments; rerunning *the same command* reopens the folder
(a different config is refused), skips the committed segments and redoes the interrupted one from
its seeds.  Because a segment's content is a function of its seeds and of the committed state
only, **a resumed run produces the same dataset, row for row, as an uninterrupted run with the same
config** (tested in ``tests/test_collect.py``), with the same library versions and numeric kernels:
``recipes/collect.py`` runs under :data:`fanav_trl.kernels.PIN` (numpy, ATen and MKL at their AVX2
kernels, so that an AVX-512 CPU computes what an AVX2 one does), the kernels in force are recorded in
``metadata.json`` (``stats.kernels``), and resuming under other kernels is refused.  The work lost by
a kill is at most the current segment.

Targets: ``exp_target = round(total * exp_ratio)`` and ``col_target = total - exp_target`` rows;
episodes are stored whole, so each side ends at its target plus less than one episode
(< ``max_steps`` rows).  The final counts are printed and stored in ``metadata.json``.

Example::

    >>> cfg = CollectConfig(out="data/small", total=5000, policy="expert", noise="gaussian")
    >>> check_config(cfg)  # one-line SystemExit on a bad setting; nothing is simulated
    >>> meta = run(cfg)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from fanav_trl import kernels
from fanav_trl.injection import REGIMES
from fanav_trl.launch import RaySettings
from fanav_trl.learn.data import DatasetError, DatasetWriter, check_dataset, library_versions
from fanav_trl.noise_calibration import (
    CALIB_SEED_TAG,
    CALIBRATION_KIND,
    calibrate_noise,
    calibration_seeds,
    load_calibration,
    measure_episodes,
    noise_errors,
    noise_level,
    noise_settings,
    outcome_rates,
    pct,
    policy_digest,
    policy_name,
    with_noise_factor,
)
from fanav_trl.segments import (  # the segment machinery; re-exported (recipes/collect.py, bench/, tests read it here)
    AheadSegments,
    SegmentBatch,
    _zeros,
    adapt_p_arm,
    build_collector,
    open_launcher,
    run_segment,
    segment_batches,
    segment_seeds,
    simulate_segment,
    store_segment,
)

__all__ = ["AheadSegments", "CollectConfig", "SegmentBatch", "adapt_p_arm", "build_collector", "check_config",
           "measure_policy", "open_launcher", "resolve_policy", "run", "run_calibration", "run_segment",
           "segment_batches", "segment_seeds", "simulate_segment", "store_segment"]

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DEMONSTRATOR = "results/demonstrator/demonstrator.pt"  # recipes/demonstrator.py default out


@dataclass
class CollectConfig:
    """Every setting of a collection (``recipes/collect.py``'s keys; its docstring explains each)."""

    out: str = "data/SEnv1_200k"  # dataset folder
    scenario: str = "SEnv1"
    robot: str = "turtlebot"
    policy: str = "auto"  # auto | expert | demonstrator | <actor checkpoint path (save_actor)>
    demonstrator: str = DEFAULT_DEMONSTRATOR  # checkpoint used by policy=auto / policy=demonstrator
    total: int = 200_000  # target transitions in D_exp + D_col
    exp_ratio: float = 0.9  # success share of those rows (9:1)
    seed: int = 0
    workers: int = 1
    num_envs: int = 8  # robots per worker
    frames_per_batch: int = 25  # steps per env per collector batch
    segment: int = 20_000  # env frames per committed segment
    max_steps: int = 200  # episode step limit (the robot profile's 200 at 5 Hz = 40 s)
    timeout_capacity: int = 0  # rows reserved for timeouts; 0 -> 10% of total
    keep_scan: bool = False  # also store the 1080 LiDAR ranges per row
    # behaviour noise of the data policy (fanav_trl.demonstrator.NoiseConfig)
    noise: str = "sample"  # sample | gaussian | correlated | none
    noise_scale: float = 0.424  # sample: multiplier of the actor's own std (calibrated, see the docstring)
    noise_std: tuple[float, ...] = (0.05, 0.3)  # gaussian / correlated: std of (v [m/s], w [rad/s])
    noise_corr: float = 0.8  # correlated: AR(1) coefficient per step, in (0, 1)
    demo_burst_prob: float = 0.0  # random-action bursts (per step), on top of any noise
    # failure injection (off by default: D_col is the policy's own collisions)
    inject: str = "none"  # none | near_miss
    p_arm: float = 0.2  # initial share of armed episodes (adapted per segment; near_miss only)
    near_range: float = 0.45  # m, min LiDAR range (from the centre) that triggers a branch
    min_step: int = 3  # earliest step of a branch
    modes: tuple[str, ...] = ("noise", "goal", "frozen")
    expert_p_random: float = 0.0  # PlannerExpert's own random-action injection (per step)
    expert_burst_prob: float = 0.0
    probe: int = 0  # frames without any collision before giving up; 0 -> max(2 segments, 10% total)
    # calibration of the noise level (calibrate=1: search, write calib_out, collect nothing)
    calibrate: bool = False
    calib_frames: int = 20_000  # env frames per calibration point
    calib_points: int = 5  # most points evaluated
    calib_budget_s: float = 0.0  # start no new point that would end after this wall time (0 = no limit)
    calib_tol: float = 0.1  # stop once a point's row share is within calib_tol * target of the target
    calib_out: str = ""  # default results/datasets/calibration_<policy name>.json
    calibration: str = ""  # a calib_out file: collect with the noise it chose (recorded in metadata)
    # runtime only (not part of the dataset identity)
    progress: bool = True
    durable: bool = True
    max_segments: int = 0  # stop after this many segments in this invocation (0 = no limit; tests)
    launcher: str = "local"  # local | ray: segments simulated ahead as Ray tasks, stored in order (same rows)
    ray: RaySettings = field(default_factory=RaySettings)
    in_flight: int = 0  # launcher=ray: segments simulated at once (0: the Ray cluster's CPUs // workers)

    RUNTIME = ("out", "progress", "durable", "max_segments", "launcher", "ray", "in_flight", "demonstrator",
               "calibrate", "calib_frames",
               "calib_points", "calib_budget_s", "calib_tol", "calib_out", "calibration")

    def identity(self) -> dict:
        """The settings that determine the data (stored in metadata.json, compared on resume)."""
        d = asdict(self)
        for k in self.RUNTIME:
            d.pop(k, None)
        return d


def check_config(cfg: CollectConfig) -> None:
    errs = []
    if cfg.total < 1:
        errs.append(f"total={cfg.total} must be >= 1")
    if not 0.0 <= cfg.exp_ratio <= 1.0:
        errs.append(f"exp_ratio={cfg.exp_ratio} must be in [0, 1] (0.9 for 9:1)")
    if cfg.workers < 1 or cfg.num_envs < 1 or cfg.frames_per_batch < 1:
        errs.append("workers, num_envs and frames_per_batch must be >= 1")
    if cfg.inject not in ("near_miss", "none"):
        errs.append(f"inject={cfg.inject!r}: use none or near_miss")
    if not 0.0 <= cfg.p_arm <= 1.0:
        errs.append(f"p_arm={cfg.p_arm} must be in [0, 1]")
    if cfg.launcher not in ("local", "ray"):
        errs.append(f"launcher={cfg.launcher!r}: use local or ray")
    if cfg.in_flight < 0:
        errs.append(f"in_flight={cfg.in_flight} must be >= 0 (0: as many segments as the Ray cluster has CPUs)")
    if cfg.segment < cfg.workers * cfg.num_envs * cfg.frames_per_batch:
        errs.append(f"segment={cfg.segment} frames is smaller than one collector batch "
                    f"({cfg.workers * cfg.num_envs * cfg.frames_per_batch}); raise segment")
    errs += noise_errors(cfg)
    if cfg.calibrate:
        target = 1.0 - cfg.exp_ratio
        if not 0.0 < target < 1.0:
            errs.append(f"calibrate=1 aims at a collision row share 1 - exp_ratio = {target:g}, which must lie "
                        "in (0, 1); set exp_ratio=0.9 for 9:1")
        if cfg.calib_frames < cfg.workers * cfg.num_envs * cfg.frames_per_batch or cfg.calib_points < 1:
            errs.append(f"calib_frames={cfg.calib_frames} must hold one collector batch "
                        f"({cfg.workers * cfg.num_envs * cfg.frames_per_batch}) and calib_points >= 1")
        if cfg.noise == "none" or noise_level(cfg) <= 0:
            errs.append("calibrate=1 scales the configured noise level: pick noise=sample|gaussian|correlated "
                        "and a starting level > 0 (noise_scale for sample, noise_std for the others)")
    if errs:
        raise SystemExit("bad config: " + "; ".join(errs))


def resolve_policy(cfg: CollectConfig) -> None:
    """``policy`` -> ``"expert"`` or the absolute path of a loadable actor checkpoint (else one-line exit)."""
    if cfg.policy == "auto":
        cfg.policy = cfg.demonstrator if Path(cfg.demonstrator).is_file() else "expert"
        if cfg.policy == "expert":
            print(f"[collect] no demonstrator checkpoint at {cfg.demonstrator}; using the PlannerExpert "
                  "(run recipes/demonstrator.py, or pass policy=<checkpoint>)")
    elif cfg.policy == "demonstrator":
        if not Path(cfg.demonstrator).is_file():
            raise SystemExit(f"policy=demonstrator: no checkpoint at demonstrator={cfg.demonstrator!r}; run "
                             "recipes/demonstrator.py, point demonstrator= at one, or use policy=expert")
        cfg.policy = cfg.demonstrator
    elif cfg.policy != "expert" and not Path(cfg.policy).is_file():
        raise SystemExit(f"policy={cfg.policy!r} is not a data policy: use auto, expert, demonstrator or the path "
                         "of an actor checkpoint (fanav_trl.learn.models.save_actor)")
    if cfg.policy != "expert":
        from fanav_trl.learn.models import load_actor

        try:
            load_actor(cfg.policy)
        except Exception as e:  # not a save_actor file: say so in one line
            raise SystemExit(f"policy={cfg.policy!r} is not a loadable actor checkpoint ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''}); pass a .pt written by save_actor") from None
        cfg.policy = str(Path(cfg.policy).resolve())
    elif cfg.noise == "sample":
        raise SystemExit("noise=sample draws from an actor's action distribution and the PlannerExpert has none: "
                         "use noise=gaussian (noise_std=v,w), noise=correlated or noise=none with policy=expert")


def empty_stats() -> dict:
    return {
        "frames": 0,  # env steps simulated (accepted, dropped and discarded)
        "seconds": 0.0,  # collection wall time over all invocations
        "by_regime": {name: _zeros() for name in REGIMES.values()},  # episodes finished (dropped included)
        "rows_by_regime": {name: _zeros() for name in REGIMES.values()},  # their rows
        "stored": {s: {"episodes": _zeros(), "rows": _zeros()} for s in ("natural", "injected")},
        "dropped": {"surplus": 0, "surplus_exp": 0, "surplus_col": 0, "injected_success": 0, "late": 0},
    }


def summarize(stats: dict, counts: dict, targets: dict, cfg: CollectConfig | None = None,
              calibration: dict | None = None) -> dict:
    clean = stats["by_regime"]["clean"]
    out = dict(stats)
    own = outcome_rates(clean, stats["rows_by_regime"]["clean"])
    out["data_policy"] = own  # the policy's own (un-injected) episodes, stored or dropped
    out["demonstrator_success_rate"] = own["success_rate"]  # read by compare.py and inspect_dataset.py
    out["demonstrator_collision_rate"] = own["collision_rate"]
    out["demonstrator_episodes"] = own["episodes"]
    out["targets"] = targets
    if cfg is not None:
        out["noise"] = noise_settings(cfg)
        out["calibration"] = calibration
        out["kernels"] = kernels.in_force()  # fanav_trl.kernels: the numeric kernels the rows came from
    col, exp = counts["col"], counts["exp"]
    out["exp_col_ratio"] = exp / col if col else None
    return out


def load_stats(saved: dict | None) -> dict:
    """Committed stats (resume) merged into the current layout."""
    stats = empty_stats()
    for k, v in (saved or {}).items():
        if k not in stats:
            continue
        if isinstance(v, dict) and isinstance(stats[k], dict):
            stats[k].update(v)
        else:
            stats[k] = v
    return stats


def run(cfg: CollectConfig) -> dict:
    """Collect (or resume) the dataset described by ``cfg``; return the final metadata.

    With ``cfg.calibrate`` it calibrates the noise level instead and returns that result."""
    check_config(cfg)
    resolve_policy(cfg)
    torch.set_num_threads(1)
    if cfg.calibrate:
        return run_calibration(cfg)
    calibration = load_calibration(cfg)
    exp_target = int(round(cfg.total * cfg.exp_ratio))
    targets = {"exp": exp_target, "col": cfg.total - exp_target}
    cap = {"exp": targets["exp"] + cfg.max_steps if targets["exp"] else 0,
           "col": targets["col"] + cfg.max_steps if targets["col"] else 0,
           "timeout": cfg.timeout_capacity or max(cfg.max_steps, cfg.total // 10)}
    config = {"kind": "recipes/collect.py", **cfg.identity(), "targets": targets}
    try:
        writer = DatasetWriter(cfg.out, config, capacity=cap, durable=cfg.durable)
    except DatasetError as e:
        raise SystemExit(f"[collect] {e}") from None
    with writer:
        if writer.complete:
            print(f"[collect] {cfg.out} is already complete: {writer.counts}")
            return writer.meta
        # disk check and allocation before anything is simulated
        try:
            writer.prepare(example_rows(cfg))
        except DatasetError as e:
            raise SystemExit(f"[collect] {e}") from None
        state = writer.state or {"segment": 0, "p_arm": cfg.p_arm if cfg.inject == "near_miss" else 0.0}
        kernels.check_kernels((writer.stats or {}).get("kernels"), cfg.out)
        stats = load_stats(writer.stats)
        probe = cfg.probe or max(2 * cfg.segment, cfg.total // 10)
        source = bar = None
        segments_run = 0
        try:
            if cfg.launcher != "local":
                launcher = open_launcher(cfg)
                try:
                    source = AheadSegments(cfg, launcher)
                except BaseException:
                    launcher.close()
                    raise
            bar = make_bar(cfg, writer.counts, targets)
            while True:
                counts = writer.counts
                need = {o: targets[o] - counts[o] for o in ("exp", "col")}
                if need["exp"] <= 0 and need["col"] <= 0:
                    break
                if targets["col"] > 0 and counts["col"] == 0 and stats["frames"] >= probe and (
                        cfg.inject == "none" or state["p_arm"] >= 1.0):
                    raise SystemExit(
                        f"[collect] no collision in {stats['frames']} transitions (inject={cfg.inject}, "
                        f"noise={cfg.noise}, p_arm={state['p_arm']:.2f}): the {targets['col']}-row collision "
                        "target cannot be reached; raise the noise (calibrate=1 finds a level), use "
                        "inject=near_miss, raise near_range, or set exp_ratio=1.0")
                if targets["exp"] > 0 and counts["exp"] == 0 and stats["frames"] >= probe:
                    raise SystemExit(
                        f"[collect] no clean success in {stats['frames']} transitions: the policy "
                        f"{cfg.policy!r} does not reach goals; check the checkpoint, lower the noise or use "
                        "policy=expert")
                if cfg.max_segments and segments_run >= cfg.max_segments:
                    break
                if source is None:
                    seg = run_segment(cfg, writer, state, stats, targets, bar)
                else:
                    t0 = time.time()
                    piece = source.take(state["segment"], state["p_arm"])
                    seg = store_segment(cfg, piece["batches"], writer, state, stats, targets, bar)
                    stats["seconds"] += time.time() - t0
                segments_run += 1
                state = {"segment": state["segment"] + 1,
                         "p_arm": adapt_p_arm(state["p_arm"], targets["exp"] - writer.pending["exp"],
                                              targets["col"] - writer.pending["col"], seg["exp"], seg["col"])
                         if cfg.inject == "near_miss" else 0.0}
                done = all(writer.pending[o] >= targets[o] for o in ("exp", "col"))
                writer.commit(state=state, stats=summarize(stats, writer.pending, targets, cfg, calibration),
                              complete=done)
        finally:
            if bar is not None:
                bar.close()
            if source is not None:
                source.close()
        meta = writer.meta
    if meta["complete"]:
        check_dataset(cfg.out)  # every episode whole, outcome and flags right, no duplicates
    print_summary(cfg, meta)
    return meta


def example_rows(cfg: CollectConfig):
    """Row layout for the disk check: a 1-step fake episode with the env's keys."""
    from tensordict import TensorDict

    from fanav_trl.sim.env import obs_dim
    from fanav_trl.sim.scenario import load_robot

    D = obs_dim(36)
    beams = load_robot(cfg.robot).layout.beams  # the policy layout of "scan" (a platform may scan otherwise)
    f = {"observation": torch.zeros(1, D), "action": torch.zeros(1, 2), "pose": torch.zeros(1, 3),
         "goal": torch.zeros(1, 2), "regime": torch.zeros(1, 1, dtype=torch.int64),
         "injected": torch.zeros(1, 1, dtype=torch.bool), "step": torch.zeros(1, 1, dtype=torch.int64),
         "is_exp": torch.zeros(1, 1, dtype=torch.bool)}
    if cfg.keep_scan:
        f["scan"] = torch.zeros(1, beams)
    td = TensorDict(f, [1])
    nxt = {"observation": torch.zeros(1, D), "reward": torch.zeros(1, 1), "pose": torch.zeros(1, 3)}
    for k in ("terminated", "truncated", "done", "success", "collision"):
        nxt[k] = torch.zeros(1, 1, dtype=torch.bool)
    td.set("next", TensorDict(nxt, [1]))
    return td


def measure_policy(cfg: CollectConfig, frames: int, seeds=None) -> dict:
    """Run the data policy of ``cfg`` without injection on random tasks for ``frames`` env frames
    (:func:`fanav_trl.noise_calibration.measure_episodes`; ``seeds``: per worker, default the
    calibration seeds of ``cfg.seed``)."""
    cfg = dataclasses.replace(cfg, inject="none")
    collector = build_collector(cfg, 0, 0.0, seeds=seeds or calibration_seeds(cfg.seed, cfg.workers))
    return measure_episodes(collector, frames, cfg.workers * cfg.num_envs * cfg.frames_per_batch)


def _rel(path: str) -> str:
    """``path`` relative to the repository when inside it (portable files), else as is."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return path


def run_calibration(cfg: CollectConfig) -> dict:
    """``calibrate=1``: search the noise level, print it, write ``calib_out``; collect nothing."""
    target = 1.0 - cfg.exp_ratio
    out = Path(cfg.calib_out or ROOT / "results" / "datasets" / f"calibration_{policy_name(cfg.policy)}.json")
    seeds = calibration_seeds(cfg.seed, cfg.workers)
    print(f"[calibrate] {policy_name(cfg.policy)} with noise={cfg.noise} on random {cfg.scenario} tasks "
          f"(seeds {seeds}), {cfg.calib_frames} frames per point, at most {cfg.calib_points} points, "
          f"target collision row share {target:.3f}")
    t0 = time.time()
    res = calibrate_noise(lambda f: measure_policy(with_noise_factor(cfg, f), cfg.calib_frames, seeds),
                          target, points=cfg.calib_points, budget_s=cfg.calib_budget_s, rel_tol=cfg.calib_tol)
    wall = time.time() - t0
    chosen_cfg = with_noise_factor(cfg, res["factor"])
    for p in res["points"]:
        p.update(noise_settings(with_noise_factor(cfg, p["factor"])))
    m = res["measured"]
    result = {
        "kind": CALIBRATION_KIND, "policy": _rel(cfg.policy), "policy_name": policy_name(cfg.policy),
        "policy_sha256": policy_digest(cfg.policy), "scenario": cfg.scenario, "robot": cfg.robot,
        "max_steps": cfg.max_steps, "noise": cfg.noise, "target_collision_row_share": target,
        "tasks": f"NavEnv random tasks of {cfg.scenario} (tasks=None); no evaluation or validation task",
        "seeds": {"seed": cfg.seed, "entropy": [cfg.seed, *CALIB_SEED_TAG], "env_policy_per_worker": seeds},
        "frames_per_point": cfg.calib_frames, "rel_tol": cfg.calib_tol, "num_envs": cfg.num_envs,
        "workers": cfg.workers,
        "start": noise_settings(cfg), "chosen": noise_settings(chosen_cfg), "factor": res["factor"],
        "measured": m, "points": res["points"], "wall_s": round(wall, 1),
        "command": "python recipes/collect.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        if Path(sys.argv[0]).name == "collect.py" else None,
        "versions": library_versions(),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    arg = (f"noise_scale={chosen_cfg.noise_scale:.4g}" if cfg.noise == "sample"
           else "noise_std=" + ",".join(f"{s:.4g}" for s in chosen_cfg.noise_std))
    print(f"[calibrate] chosen {arg}: SR {pct(m['success_rate'])} CR {pct(m['collision_rate'])} "
          f"TR {pct(m['timeout_rate'])} over {m['episodes']} episodes, collision row share "
          f"{m['collision_row_share']:.4f} (target {target:.3f}); {len(res['points'])} points in {wall:.0f} s "
          f"-> {out}")
    return result


def make_bar(cfg, counts, targets):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    have = min(counts["exp"], targets["exp"]) + min(counts["col"], targets["col"])
    return tqdm(total=targets["exp"] + targets["col"], initial=have, unit="tr", dynamic_ncols=True,
                desc="collect", mininterval=1.0)


def print_summary(cfg, meta) -> None:
    c, st = meta["counts"], meta["stats"]
    t = st.get("targets", {})
    own = st.get("data_policy") or {}
    print(f"[collect] {cfg.out}: D_exp {c['exp']} rows / {meta['episodes']['exp']} episodes "
          f"(target {t.get('exp')}), D_col {c['col']} rows / {meta['episodes']['col']} episodes "
          f"(target {t.get('col')}), timeouts {c['timeout']} rows / {meta['episodes']['timeout']} episodes")
    ratio = st.get("exp_col_ratio")
    print(f"[collect] success:collision rows = {ratio:.2f}:1" if ratio else "[collect] no collision rows",
          f"| data policy's own episodes: SR {pct(own.get('success_rate'))} CR {pct(own.get('collision_rate'))} "
          f"TR {pct(own.get('timeout_rate'))} over {own.get('episodes')}",
          f"| {st.get('frames')} env frames in {st.get('seconds', 0):.0f} s "
          f"({st.get('frames', 0) / max(st.get('seconds', 0), 1e-9):.0f} frames/s)",
          f"| dropped {st.get('dropped')}", f"| complete={meta['complete']}")
