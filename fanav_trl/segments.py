"""A collection's segments: build one, simulate it (here or as a launcher piece), store what it gave.

A *segment* is ``cfg.segment`` env frames of fresh collectors seeded from ``(cfg.seed, segment index)``
(:func:`segment_seeds`): its episodes that started within the frame budget, run to their end
(:func:`segment_batches`).  :func:`store_segment` stages the accepted ones into the dataset writer and
counts every episode in the collection's statistics; it reads batches from :func:`segment_batches`
(here, stopping as soon as both sides are full) or from :func:`simulate_segment` (a whole segment,
computed elsewhere: a Ray task of ``launcher=ray``) and stores the same rows from both.  ``cfg`` is
always a :class:`fanav_trl.collect.CollectConfig` (not imported here: that module imports this one).
:class:`AheadSegments` keeps segments simulating ahead on a launcher and hands them out in order.
:mod:`fanav_trl.collect` runs the loop over segments, commits after each and explains resume.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from fanav_trl import kernels
from fanav_trl.injection import REGIMES, NearMissConfig, make_collect_env, make_collect_policy
from fanav_trl.launch import Launcher, make_launcher
from fanav_trl.learn.data import OUTCOMES, EpisodeSplitter, library_versions
from fanav_trl.noise_calibration import noise_config, policy_digest

__all__ = ["AheadSegments", "NATURAL_REGIMES", "SegmentBatch", "adapt_p_arm", "build_collector", "denormals_flushed",
           "open_launcher", "run_segment", "segment_batches", "segment_budget", "segment_environment", "segment_seeds",
           "simulate_segment", "store_segment"]

NATURAL_REGIMES = (0, 1)  # clean, armed but never triggered: the data policy's own actions


def _zeros():
    return {o: 0 for o in OUTCOMES}


def segment_seeds(seed: int, segment: int, workers: int) -> list[tuple[int, int]]:
    """(env seed, policy seed) per worker, derived from (seed, segment index)."""
    ss = np.random.SeedSequence([int(seed), int(segment)])
    return [tuple(int(x) for x in s.generate_state(2) % (2**31 - 1)) for s in ss.spawn(workers)]


def build_collector(cfg, segment: int, p_arm: float, *, seeds=None):
    """The segment's collector (``seeds``: (env, policy) seed per worker; default the segment's)."""
    from torchrl.collectors import Collector, MultiSyncCollector

    inj = NearMissConfig(p_arm=p_arm if cfg.inject == "near_miss" else 0.0, near_range=cfg.near_range,
                         min_step=cfg.min_step, modes=tuple(cfg.modes))
    seeds = seeds or segment_seeds(cfg.seed, segment, cfg.workers)
    envs = [functools.partial(make_collect_env, cfg.scenario, cfg.robot, cfg.num_envs, es, cfg.max_steps)
            for es, _ in seeds]
    pols = [functools.partial(make_collect_policy, cfg.policy, cfg.scenario, cfg.robot, ps, injection=inj,
                              noise=noise_config(cfg), expert_p_random=cfg.expert_p_random,
                              expert_burst_prob=cfg.expert_burst_prob)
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


@dataclass
class SegmentBatch:
    """What one collector batch of a segment gives: its env frames, the episodes that finished in it (in
    :class:`~fanav_trl.learn.data.EpisodeSplitter`'s order) and how many episodes that started within the
    segment's budget are still running after it."""

    frames: int
    episodes: list
    running: int


def segment_budget(cfg) -> int:
    """Collector batches of a segment whose new episodes belong to it."""
    return max(1, cfg.segment // (cfg.workers * cfg.num_envs * cfg.frames_per_batch))


def segment_batches(cfg, segment: int, p_arm: float):
    """The batches of segment ``segment`` (a generator), up to the one after which every episode that
    started within the budget has finished.  A function of ``(cfg, segment, p_arm)`` only: the seeds
    come from ``(cfg.seed, segment)``.  Close the generator to stop early (the collector shuts down)."""
    collector = build_collector(cfg, segment, p_arm)
    splitter = EpisodeSplitter(keep_scan=cfg.keep_scan, extra_keys=("injected",))
    budget = segment_budget(cfg)
    try:
        for b, batch in enumerate(collector):
            episodes = splitter.add(batch)
            running = splitter.running_started_before(budget)
            yield SegmentBatch(int(batch.numel()), episodes, running)
            if b + 1 >= budget and running == 0:
                return
    finally:
        collector.shutdown()


def denormals_flushed() -> bool:
    """Whether this thread's float32 arithmetic flushes denormals to zero (``torch.set_flush_denormal``)."""
    return float((torch.tensor([1e-39], dtype=torch.float32) * 1.0).item()) == 0.0


def segment_environment(cfg) -> dict:
    """What a segment's rows depend on besides ``(cfg, segment, p_arm)``: the numeric kernels, the float
    mode, the library versions and the data policy's file."""
    return {"kernels": kernels.in_force(), "flush_denormal": denormals_flushed(), "versions": library_versions(),
            "policy_sha256": policy_digest(cfg.policy)}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def simulate_segment(cfg, segment: int, p_arm: float) -> dict:
    """One segment simulated to its end, as a launcher piece (a Ray task of ``launcher=ray``): its batches
    (episodes started after the budget keep only their ``first_batch``), the :func:`segment_environment` it
    ran in and its wall time.  :func:`store_segment` stores from it exactly what it stores from
    :func:`segment_batches`."""
    torch.set_num_threads(1)
    t0 = time.time()
    budget = segment_budget(cfg)
    batches = []
    for rec in segment_batches(cfg, segment, p_arm):
        for ep in rec.episodes:
            if ep.first_batch >= budget:  # discarded by the segment rule: only its start is read
                ep.data = ep.data[:0]
        batches.append(rec)
    return {"batches": batches, "environment": segment_environment(cfg), "seconds": time.time() - t0}


def store_segment(cfg, batches, writer, state, stats, targets, bar) -> dict:
    """Stage the accepted episodes of one segment's batches (from :func:`segment_batches` or
    :func:`simulate_segment`) and return the rows it added per outcome.  It stops reading at the batch
    where the sequential collection stops, so both give the same rows and the same stats."""
    budget = segment_budget(cfg)
    added = {o: 0 for o in OUTCOMES}
    t0 = time.time()
    for b, rec in enumerate(batches):
        stats["frames"] += rec.frames
        for ep in rec.episodes:
            regime = REGIMES.get(ep.regime, str(ep.regime))
            if ep.first_batch >= budget:
                stats["dropped"]["late"] += 1
                continue
            o = ep.outcome
            stats["by_regime"].setdefault(regime, _zeros())[o] += 1
            stats["rows_by_regime"].setdefault(regime, _zeros())[o] += len(ep)
            if o == "exp" and ep.regime not in NATURAL_REGIMES:
                stats["dropped"]["injected_success"] += 1
                continue
            if o in ("exp", "col") and writer.pending[o] >= targets[o]:
                stats["dropped"]["surplus"] += 1
                stats["dropped"][f"surplus_{o}"] += 1
                continue
            before = writer.pending[o]
            if writer.add(ep):
                added[o] += len(ep)
                kind = stats["stored"]["natural" if ep.regime in NATURAL_REGIMES else "injected"]
                kind["episodes"][o] += 1
                kind["rows"][o] += len(ep)
            if bar is not None and o != "timeout":
                bar.update(max(0, min(writer.pending[o], targets[o]) - min(before, targets[o])))
        if bar is not None:
            el = stats["seconds"] + time.time() - t0
            p = writer.pending
            bar.set_postfix_str(f"{stats['frames'] / max(el, 1e-9):.0f} tr/s exp={p['exp']} col={p['col']} "
                                f"timeout={p['timeout']} p_arm={state['p_arm']:.2f} seg={state['segment']}")
        full = all(writer.pending[o] >= targets[o] for o in ("exp", "col"))
        if b + 1 >= budget and (full or rec.running == 0):
            break
    return added


def open_launcher(cfg) -> Launcher:
    """``cfg.launcher``'s launcher; a Ray worker gets this process's kernel pin (:data:`fanav_trl.kernels.PIN`)
    and float mode (denormals flushed or not)."""
    env = {k: os.environ[k] for k in (*kernels.PIN, kernels.SWITCH) if k in os.environ}
    try:
        return make_launcher(cfg.launcher, **asdict(cfg.ray), env_vars=env, flush_denormal=denormals_flushed())
    except ValueError as e:
        raise SystemExit(f"[collect] {e}") from None


class AheadSegments:
    """Segments simulated ahead as launcher pieces (:func:`simulate_segment`), handed out in order.

    With ``inject=none`` a segment's content depends on ``(cfg, segment)`` only, so up to ``in_flight``
    segments run at once and those past the end are cancelled.  With ``inject=near_miss`` the next
    segment's ``p_arm`` is adapted from the last one, so one segment runs at a time (no speed-up, the same
    rows).  A piece simulated in another :func:`segment_environment` than this process's (other kernels,
    float mode, library versions or policy file) is refused in one line, and so is a segment (``workers``
    CPUs on one node) that no node can hold."""

    def __init__(self, cfg, launcher: Launcher):
        self.cfg, self.launcher = cfg, launcher
        largest = launcher.largest_node_cpus()
        if cfg.workers > largest:
            raise SystemExit(f"[collect] workers={cfg.workers}: a segment is one task of {cfg.workers} CPUs on one "
                             f"node, and the largest Ray node has {largest}; lower workers (more segments run "
                             "at once instead: in_flight)")
        self.window = 1 if cfg.inject == "near_miss" else (cfg.in_flight or max(1, launcher.cpus() // cfg.workers))
        self.flight: dict[int, tuple[float, object]] = {}
        self.environment = segment_environment(cfg)

    def _submit(self, segment: int, p_arm: float) -> None:
        handle = self.launcher.submit(simulate_segment, (self.cfg, segment, p_arm), num_cpus=self.cfg.workers,
                                      name=f"collect segment {segment}")
        self.flight[segment] = (p_arm, handle)

    def take(self, segment: int, p_arm: float) -> dict:
        for k in [k for k in self.flight if k < segment or self.flight[k][0] != p_arm]:
            self.launcher.cancel(self.flight.pop(k)[1])
        for k in range(segment, segment + self.window):
            if k not in self.flight:
                self._submit(k, p_arm)
        piece = self.launcher.result(self.flight[segment][1])  # still in flight (cancelled on close) until here
        del self.flight[segment]
        if piece["environment"] != self.environment:
            diff = kernels.differences(_flat(piece["environment"]), _flat(self.environment))
            raise SystemExit(f"[collect] segment {segment} was simulated in another environment than this "
                             f"process's (differs in: {diff}); give the Ray nodes this machine's libraries and "
                             "policy file, or collect with launcher=local")
        return piece

    def close(self) -> None:
        for _, handle in self.flight.values():
            self.launcher.cancel(handle)
        self.flight.clear()
        self.launcher.close()


def run_segment(cfg, writer, state, stats, targets, bar) -> dict:
    """Collect one segment here and stage its accepted episodes; return the rows it added per outcome."""
    t0 = time.time()
    gen = segment_batches(cfg, state["segment"], state["p_arm"])
    try:
        return store_segment(cfg, gen, writer, state, stats, targets, bar)
    finally:
        gen.close()
        stats["seconds"] += time.time() - t0
