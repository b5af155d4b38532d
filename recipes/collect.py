"""Collect D_exp / D_col (and timeouts) in SEnv1 with TorchRL collectors; resumable after a kill.

Usage::

    python recipes/collect.py                                  # 200k transitions, 9:1, SEnv1
    python recipes/collect.py out=data/small total=5000 policy=expert workers=2
    python recipes/collect.py policy=results/demonstrator/demonstrator.pt

Every setting is a field of :class:`CollectConfig`; override any with ``key=value``.

What it does
------------
The policy (``policy=auto``: the LiDAR demonstrator checkpoint at ``demonstrator`` if it exists,
else the privileged ``PlannerExpert``; or ``expert``; or a checkpoint path) drives ``num_envs``
robots of a batched ``NavEnv`` per worker on random start/goal pairs, through
``torchrl.collectors.Collector`` (``workers=1``) or ``MultiSyncCollector`` (``workers>1``, one
process per worker).  :class:`fanav_trl.learn.data.EpisodeSplitter` turns the batches into whole
episodes: successes go to D_exp, collisions to D_col, timeouts to the timeout store (kept, unused
by default).  Failures are the demonstrator's own collisions plus near-miss branches
(:mod:`fanav_trl.injection`): an *armed* episode (probability ``p_arm``) follows the demonstrator
until it comes within ``near_range`` m of an obstacle, then a bad controller drives until the end.
Armed episodes that still succeed are dropped (their actions are not the demonstrator's), so D_exp
holds only clean demonstrations.  ``p_arm`` adapts after every segment so that the success:
collision *row* ratio approaches ``exp_ratio : 1 - exp_ratio``; a side that reached its target takes
no more episodes.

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
config** (tested in ``tests/test_collect.py``), on the same machine and library versions (floating
point in PyBullet and numpy is not guaranteed identical across platforms).  The work lost by a kill
is at most the current segment.

Targets: ``exp_target = round(total * exp_ratio)`` and ``col_target = total - exp_target`` rows;
episodes are stored whole, so each side ends at its target plus less than one episode
(< ``max_steps`` rows).  The final counts are printed and stored in ``metadata.json``.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fanav_trl.injection import REGIMES, NearMissConfig, make_collect_env, make_collect_policy  # noqa: E402
from fanav_trl.learn.data import (  # noqa: E402
    OUTCOMES,
    DatasetError,
    DatasetWriter,
    EpisodeSplitter,
    check_dataset,
)

DEFAULT_DEMONSTRATOR = "results/demonstrator/demonstrator.pt"  # recipes/demonstrator.py default out


@dataclass
class CollectConfig:
    out: str = "data/SEnv1_200k"  # dataset folder
    scenario: str = "SEnv1"
    robot: str = "turtlebot"
    policy: str = "auto"  # auto | expert | <demonstrator checkpoint path>
    demonstrator: str = DEFAULT_DEMONSTRATOR  # checkpoint used by policy=auto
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
    inject: str = "near_miss"  # near_miss | none
    p_arm: float = 0.2  # initial share of armed episodes (adapted per segment)
    near_range: float = 0.45  # m, min LiDAR range (from the centre) that triggers a branch
    min_step: int = 3  # earliest step of a branch
    modes: tuple[str, ...] = ("noise", "goal", "frozen")
    expert_p_random: float = 0.0  # PlannerExpert's own random-action injection (per step)
    expert_burst_prob: float = 0.0
    demo_std: tuple[float, ...] = (0.0, 0.0)  # demonstrator Gaussian action noise (m/s, rad/s)
    demo_burst_prob: float = 0.0  # demonstrator random-action bursts (per step)
    probe: int = 0  # frames without any collision before giving up; 0 -> max(2 segments, 10% total)
    # runtime only (not part of the dataset identity)
    progress: bool = True
    durable: bool = True
    max_segments: int = 0  # stop after this many segments in this invocation (0 = no limit; tests)

    RUNTIME = ("out", "progress", "durable", "max_segments", "demonstrator")

    def identity(self) -> dict:
        """The settings that determine the data (stored in metadata.json, compared on resume)."""
        d = asdict(self)
        for k in self.RUNTIME:
            d.pop(k, None)
        return d


def parse_cli(argv: list[str], cfg: CollectConfig | None = None) -> CollectConfig:
    cfg = cfg or CollectConfig()
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for arg in argv:
        if "=" not in arg:
            raise SystemExit(f"argument {arg!r} is not key=value; known keys: {sorted(fields)}")
        k, v = arg.split("=", 1)
        if k not in fields:
            raise SystemExit(f"unknown setting {k!r}; known keys: {sorted(fields)}")
        cur = getattr(cfg, k)
        try:
            if isinstance(cur, bool):
                if v.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError(v)
                val = v.lower() in ("1", "true", "yes")
            elif isinstance(cur, int):
                val = int(v) if v.lstrip("-").isdigit() else int(float(v))
                if val != float(v):
                    raise ValueError(v)
            elif isinstance(cur, float):
                val = float(v)
            elif isinstance(cur, tuple):
                val = tuple(x for x in v.split(",") if x)
                if cur and all(isinstance(x, float) for x in cur):
                    val = tuple(float(x) for x in val)
            else:
                val = v
        except ValueError:
            raise SystemExit(f"setting {k}={v!r}: expected a {type(cur).__name__}") from None
        setattr(cfg, k, val)
    return cfg


def check_config(cfg: CollectConfig) -> None:
    errs = []
    if cfg.total < 1:
        errs.append(f"total={cfg.total} must be >= 1")
    if not 0.0 <= cfg.exp_ratio <= 1.0:
        errs.append(f"exp_ratio={cfg.exp_ratio} must be in [0, 1] (0.9 for 9:1)")
    if cfg.workers < 1 or cfg.num_envs < 1 or cfg.frames_per_batch < 1:
        errs.append("workers, num_envs and frames_per_batch must be >= 1")
    if cfg.inject not in ("near_miss", "none"):
        errs.append(f"inject={cfg.inject!r}: use near_miss or none")
    if not 0.0 <= cfg.p_arm <= 1.0:
        errs.append(f"p_arm={cfg.p_arm} must be in [0, 1]")
    if cfg.segment < cfg.workers * cfg.num_envs * cfg.frames_per_batch:
        errs.append(f"segment={cfg.segment} frames is smaller than one collector batch "
                    f"({cfg.workers * cfg.num_envs * cfg.frames_per_batch}); raise segment")
    if errs:
        raise SystemExit("bad config: " + "; ".join(errs))


def resolve_policy(cfg: CollectConfig) -> None:
    if cfg.policy == "auto":
        cfg.policy = cfg.demonstrator if Path(cfg.demonstrator).is_file() else "expert"
        if cfg.policy == "expert":
            print(f"[collect] no demonstrator checkpoint at {cfg.demonstrator}; using the PlannerExpert "
                  "(run recipes/demonstrator.py, or pass policy=<checkpoint>)")
    elif cfg.policy != "expert" and not Path(cfg.policy).is_file():
        raise SystemExit(f"policy={cfg.policy!r} is neither 'expert' nor an existing checkpoint file")
    if cfg.policy != "expert":
        cfg.policy = str(Path(cfg.policy).resolve())


# ------------------------------------------------------------------------------------------------
def segment_seeds(seed: int, segment: int, workers: int) -> list[tuple[int, int]]:
    """(env seed, policy seed) per worker, derived from (seed, segment index)."""
    ss = np.random.SeedSequence([int(seed), int(segment)])
    return [tuple(int(x) for x in s.generate_state(2) % (2**31 - 1)) for s in ss.spawn(workers)]


def build_collector(cfg: CollectConfig, segment: int, p_arm: float):
    from torchrl.collectors import Collector, MultiSyncCollector

    inj = NearMissConfig(p_arm=p_arm if cfg.inject == "near_miss" else 0.0, near_range=cfg.near_range,
                         min_step=cfg.min_step, modes=tuple(cfg.modes))
    seeds = segment_seeds(cfg.seed, segment, cfg.workers)
    envs = [functools.partial(make_collect_env, cfg.scenario, cfg.robot, cfg.num_envs, es, cfg.max_steps)
            for es, _ in seeds]
    pols = [functools.partial(make_collect_policy, cfg.policy, cfg.scenario, cfg.robot, ps, injection=inj,
                              expert_p_random=cfg.expert_p_random, expert_burst_prob=cfg.expert_burst_prob,
                              demo_std=tuple(float(x) for x in cfg.demo_std), demo_burst_prob=cfg.demo_burst_prob)
            for _, ps in seeds]
    fpb = cfg.num_envs * cfg.frames_per_batch
    if cfg.workers == 1:
        return Collector(envs[0](), pols[0](), frames_per_batch=fpb, total_frames=-1)
    return MultiSyncCollector(envs, policy_factory=pols, frames_per_batch=fpb * cfg.workers, total_frames=-1,
                              cat_results="stack")


def adapt_p_arm(p: float, need_exp: int, need_col: int, seg_exp: int, seg_col: int) -> float:
    """Next share of armed episodes from the rows still needed and the rows the last segment gave."""
    if need_col <= 0:
        return 0.0
    if need_exp <= 0:
        return 1.0
    want = need_col / (need_col + need_exp)
    if seg_col == 0:
        return min(1.0, 2 * p + 0.1)
    seen = seg_col / max(seg_col + seg_exp, 1)
    return float(min(1.0, max(0.01, p * min(3.0, max(1 / 3, want / seen)))))


def empty_stats() -> dict:
    return {
        "frames": 0,  # env steps simulated (accepted, dropped and discarded)
        "seconds": 0.0,  # collection wall time over all invocations
        "by_regime": {name: {o: 0 for o in OUTCOMES} for name in REGIMES.values()},
        "dropped": {"surplus": 0, "injected_success": 0, "late": 0},
    }


def summarize(stats: dict, counts: dict, targets: dict) -> dict:
    clean = stats["by_regime"]["clean"]
    n_clean = sum(clean.values())
    out = dict(stats)
    out["demonstrator_success_rate"] = clean["exp"] / n_clean if n_clean else None
    out["demonstrator_collision_rate"] = clean["col"] / n_clean if n_clean else None
    out["demonstrator_episodes"] = n_clean
    out["targets"] = targets
    col, exp = counts["col"], counts["exp"]
    out["exp_col_ratio"] = exp / col if col else None
    return out


def run(cfg: CollectConfig) -> dict:
    """Collect (or resume) the dataset described by ``cfg``; return the final metadata."""
    check_config(cfg)
    resolve_policy(cfg)
    torch.set_num_threads(1)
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
        stats = writer.stats or empty_stats()
        stats = {k: v for k, v in stats.items() if k in empty_stats()}
        probe = cfg.probe or max(2 * cfg.segment, cfg.total // 10)
        bar = make_bar(cfg, writer.counts, targets)
        segments_run = 0
        try:
            while True:
                counts = writer.counts
                need = {o: targets[o] - counts[o] for o in ("exp", "col")}
                if need["exp"] <= 0 and need["col"] <= 0:
                    break
                if targets["col"] > 0 and counts["col"] == 0 and stats["frames"] >= probe and (
                        cfg.inject == "none" or state["p_arm"] >= 1.0):
                    raise SystemExit(
                        f"[collect] no collision in {stats['frames']} transitions (inject={cfg.inject}, "
                        f"p_arm={state['p_arm']:.2f}): the {targets['col']}-row collision target cannot be "
                        "reached; use inject=near_miss, raise near_range, or set exp_ratio=1.0")
                if targets["exp"] > 0 and counts["exp"] == 0 and stats["frames"] >= probe:
                    raise SystemExit(
                        f"[collect] no clean success in {stats['frames']} transitions: the policy "
                        f"{cfg.policy!r} does not reach goals; check the checkpoint or use policy=expert")
                if cfg.max_segments and segments_run >= cfg.max_segments:
                    break
                seg = run_segment(cfg, writer, state, stats, targets, bar)
                segments_run += 1
                state = {"segment": state["segment"] + 1,
                         "p_arm": adapt_p_arm(state["p_arm"], targets["exp"] - writer.pending["exp"],
                                              targets["col"] - writer.pending["col"], seg["exp"], seg["col"])
                         if cfg.inject == "near_miss" else 0.0}
                done = all(writer.pending[o] >= targets[o] for o in ("exp", "col"))
                writer.commit(state=state, stats=summarize(stats, writer.pending, targets), complete=done)
        finally:
            if bar is not None:
                bar.close()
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
    beams = load_robot(cfg.robot).lidar.beams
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


def run_segment(cfg, writer, state, stats, targets, bar) -> dict:
    """Collect one segment and stage its accepted episodes; return the rows it added per outcome."""
    t0 = time.time()
    collector = build_collector(cfg, state["segment"], state["p_arm"])
    splitter = EpisodeSplitter(keep_scan=cfg.keep_scan, extra_keys=("injected",))
    frames_per_batch = cfg.workers * cfg.num_envs * cfg.frames_per_batch
    budget = max(1, cfg.segment // frames_per_batch)  # batches whose new episodes belong here
    added = {o: 0 for o in OUTCOMES}
    try:
        for b, batch in enumerate(collector):
            stats["frames"] += batch.numel()
            for ep in splitter.add(batch):
                regime = REGIMES.get(ep.regime, str(ep.regime))
                if ep.first_batch >= budget:
                    stats["dropped"]["late"] += 1
                    continue
                stats["by_regime"].setdefault(regime, {o: 0 for o in OUTCOMES})[ep.outcome] += 1
                o = ep.outcome
                if o == "exp" and ep.regime >= 2:
                    stats["dropped"]["injected_success"] += 1
                    continue
                if o in ("exp", "col") and writer.pending[o] >= targets[o]:
                    stats["dropped"]["surplus"] += 1
                    continue
                before = writer.pending[o]
                if writer.add(ep):
                    added[o] += len(ep)
                if bar is not None and o != "timeout":
                    bar.update(max(0, min(writer.pending[o], targets[o]) - min(before, targets[o])))
            if bar is not None:
                el = stats["seconds"] + time.time() - t0
                p = writer.pending
                bar.set_postfix_str(f"{stats['frames'] / max(el, 1e-9):.0f} tr/s exp={p['exp']} col={p['col']} "
                                    f"timeout={p['timeout']} p_arm={state['p_arm']:.2f} seg={state['segment']}")
            full = all(writer.pending[o] >= targets[o] for o in ("exp", "col"))
            if b + 1 >= budget and (full or splitter.running_started_before(budget) == 0):
                break
    finally:
        collector.shutdown()
    stats["seconds"] += time.time() - t0
    return added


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
    rate = st.get("demonstrator_success_rate")
    print(f"[collect] {cfg.out}: D_exp {c['exp']} rows / {meta['episodes']['exp']} episodes "
          f"(target {t.get('exp')}), D_col {c['col']} rows / {meta['episodes']['col']} episodes "
          f"(target {t.get('col')}), timeouts {c['timeout']} rows / {meta['episodes']['timeout']} episodes")
    ratio = st.get("exp_col_ratio")
    print(f"[collect] success:collision rows = {ratio:.2f}:1" if ratio else "[collect] no collision rows",
          f"| demonstrator (clean episodes) success rate "
          f"{'n/a' if rate is None else f'{100 * rate:.1f}%'} over {st.get('demonstrator_episodes')} episodes",
          f"| {st.get('frames')} env frames in {st.get('seconds', 0):.0f} s "
          f"({st.get('frames', 0) / max(st.get('seconds', 0), 1e-9):.0f} frames/s)",
          f"| dropped {st.get('dropped')}", f"| complete={meta['complete']}")


def main(argv=None) -> int:
    cfg = parse_cli(sys.argv[1:] if argv is None else argv)
    run(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

