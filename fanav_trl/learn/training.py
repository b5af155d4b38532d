"""Offline training of IQL-CA (failure-aware IQL) and its baselines IQL-SO, IQL-DM and BC.

One update follows Algorithm 1 of the paper for every IQL method (only the data and the actor
mask differ between them):

1. ``B_mix`` <- the critic batch (IQL-CA: :class:`RatioReplayBuffer` at rho = 0.015; IQL-SO: D_exp
   only; IQL-DM: the union D_exp + D_col at its natural proportion);
2. V step on ``B_mix`` (expectile regression against the target twin Q);
3. Q step on ``B_mix`` (TD(0) target ``r + gamma * V(s')``, V after step 2);
4. soft target update of the twin Q (alpha = 0.005);
5. actor step (advantage-weighted regression, max weight 100) on a separately sampled batch:
   D_exp rows for IQL-CA and IQL-SO, the union at its natural share for IQL-DM.
   ``actor_batch="shared"`` reuses ``B_mix`` instead (for IQL-CA masked to its exp rows).

BC trains the same actor by maximum likelihood on D_exp batches (no critics). Every other method
(FISOR-style ``fisor``, ``dwbc``) runs the phases its spec names (:mod:`fanav_trl.learn.methods`);
each has its own fused phase set too.

Fast path: ``fused=True`` runs the same step through :mod:`fanav_trl.learn.fused` (raw tensors,
batched matmuls, fused Adam, no per-step host syncs, its own index sampler with the same ratio
semantics; optional ``precision="bf16"`` and ``compile=True``), and :func:`train_stack` /
``train_seeds(..., vectorized=True)`` train several runs (seeds, methods) side by side in one
process (a method without a fused phase, ``MethodSpec.fused is None``, runs its reference losses
there, one run after another). Fused checkpoints add the stacked optimizer and sampler state;
``fused`` and ``precision`` are part of the resume fingerprint. Non-finite losses are flagged on the
device and reported at the next log or checkpoint step (naming the first bad step), not after every
update.

A run lives in one folder: ``config.json``; ``checkpoints/ckpt_<step>.pt`` (model, target nets,
optimizers, RNG and sampler state, step; written atomically, read with
``torch.load(weights_only=True)``; the last ``keep_checkpoints`` are kept); ``actors/actor_<step>.pt``
at every checkpoint and ``actor.pt`` at the end (see :func:`fanav_trl.learn.models.load_actor`);
``logs/`` (TorchRL CSV logger, or TensorBoard). Calling :func:`train` again with the same config
resumes from the last checkpoint, and a resumed run reaches the same parameters as an
uninterrupted one (seeded, CPU). A config that differs in anything but the resume-neutral fields
(:data:`RESUME_NEUTRAL`) is refused. A non-finite loss stops the run, naming the step and the last
good checkpoint.

Structure (each concept in its module, each module importing only those above it in this list):

* :mod:`~fanav_trl.learn.trainconfig` -- :class:`TrainConfig`, :data:`RESUME_NEUTRAL`,
  ``STACK_VARYING``, ``config_diff``;
* :mod:`~fanav_trl.learn.probes` -- the probe rows and the value-side :func:`diagnostics`;
* :mod:`~fanav_trl.learn.synthetic` -- :func:`synthetic_rows`, a tiny data set for tests and smoke runs;
* :mod:`~fanav_trl.learn.run` -- :class:`Run` (one run's data, buffers, networks, loss,
  optimizers) and its checkpoint (:data:`CKPT_FORMAT`);
* :mod:`~fanav_trl.learn.engines` -- the **engines** that update a list of runs
  (:class:`ReferenceEngine`: the TorchRL losses and optimizers of each run; :class:`StackedEngine`:
  the fused update of K runs) behind one small interface (:class:`Engine`: ``runs``, ``actors``,
  ``step()``, ``check_finite()``, ``sync()``, ``state_dict()``, ``load_state_dict()``), and
  :class:`NonFiniteLoss`;
* :mod:`~fanav_trl.learn.runfolder` -- the run folder (:func:`open_run`, :class:`OpenedRun`:
  config check, checkpoints, actors, logs);
* :mod:`~fanav_trl.learn.fit` -- :func:`fit`, the one training loop (progress, logging,
  checkpoints, exact resume, the non-finite stop) for either engine, and :class:`TrainResult`;
* this module -- the entry points :func:`train`, :func:`train_seeds`, :func:`train_stack`, which
  validate configs, group the runs of a stack by engine, open their folders and :func:`fit` them.

Every name of ``__all__`` is importable from here (``fanav_trl.learn.training.X``): the three entry
points and :func:`stack_groups` are defined here, the others re-exported from their homes above (``METHODS`` and
``MethodSpec`` from :mod:`fanav_trl.learn.methods`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

import torch

from fanav_trl.learn.engines import Engine, NonFiniteLoss, ReferenceEngine, StackedEngine
from fanav_trl.learn.fit import TrainResult, fit
from fanav_trl.learn.fused import check_precision
from fanav_trl.learn.methods import METHODS, MethodSpec
from fanav_trl.learn.probes import diagnostics
from fanav_trl.learn.run import CKPT_FORMAT, Run
from fanav_trl.learn.runfolder import OpenedRun, open_run
from fanav_trl.learn.synthetic import synthetic_rows
from fanav_trl.learn.trainconfig import RESUME_NEUTRAL, STACK_VARYING, TrainConfig

__all__ = [
    "train",
    "train_seeds",
    "train_stack",
    "stack_groups",
    # re-exported from their homes (see the module doc)
    "CKPT_FORMAT",
    "METHODS",
    "MethodSpec",
    "RESUME_NEUTRAL",
    "Run",
    "TrainConfig",
    "TrainResult",
    "Engine",
    "ReferenceEngine",
    "StackedEngine",
    "NonFiniteLoss",
    "fit",
    "open_run",
    "OpenedRun",
    "diagnostics",
    "synthetic_rows",
]


def _resolve_data(cfg: TrainConfig, data):
    if data is None:
        if cfg.dataset is None:
            raise ValueError("no training data: set TrainConfig.dataset to a dataset folder or pass data=")
        data = cfg.dataset
    if isinstance(data, (str, os.PathLike)):
        from fanav_trl.learn.data import load_dataset

        data = load_dataset(data)
    return data


def _fit_opened(opened: list[OpenedRun], make_engine, callback) -> list[TrainResult]:
    """:func:`fit` the runs that are not finished (they must stand at one step); the finished ones
    only get their ``actor.pt`` (again)."""
    todo = [o for o in opened if o.start < o.run.cfg.steps]
    results = {id(o): None for o in opened}
    if todo:
        starts = sorted({o.start for o in todo})
        if len(starts) > 1:
            raise ValueError(
                f"the runs of a stack stopped at different steps {starts}; resume them one by one "
                "(train_seeds(..., vectorized=False)) or give the stack fresh run_dirs"
            )
        for o, res in zip(todo, fit(make_engine([o.run for o in todo]), todo, callback=callback)):
            results[id(o)] = res
    out = []
    for o in opened:
        if results[id(o)] is None:  # finished earlier: nothing to do
            actor_path = o.save_actor(o.start)
            results[id(o)] = TrainResult(run_dir=o.run_dir, step=o.start, actor_path=actor_path, resumed_from=o.start)
        out.append(results[id(o)])
    return out


# ---------------------------------------------------------------------------------------- entry points


def train(
    cfg: TrainConfig,
    data=None,
    *,
    callback: Callable[[int, dict], None] | None = None,
) -> TrainResult:
    """Train (or resume) one run. ``data``: a dataset folder, a ``Datasets`` from ``load_dataset``, or a
    mapping ``{"exp": TensorDict, "col": TensorDict}`` of rows; ``None`` reads ``cfg.dataset``.

    ``callback(step, losses)`` is called after every update (e.g. to stop a run from a test).
    With ``cfg.fused`` the run goes through :func:`train_stack` (a stack of one).
    """
    cfg.validate()
    if cfg.fused:
        return train_stack([cfg], data, callback=callback)[0]
    data = _resolve_data(cfg, data)
    if cfg.num_threads is not None:
        torch.set_num_threads(int(cfg.num_threads))
    return _fit_opened([open_run(cfg, data)], lambda runs: ReferenceEngine(runs[0]), callback)[0]


def train_seeds(cfg: TrainConfig, seeds, data=None, *, vectorized: bool = False, **kw) -> list[TrainResult]:
    """Train one run per seed, in ``<cfg.run_dir>/seed_<s>``.

    ``vectorized=False``: one after another (each resumes on its own). ``vectorized=True``: all seeds
    side by side in one process through :func:`train_stack` (fused update, stacked parameters; each
    run keeps its own data order, target nets and optimizer state); the configs get ``fused=True``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct ints (got {seeds})")
    if data is None and cfg.dataset is not None:
        data = cfg.dataset
    if isinstance(data, (str, os.PathLike)):
        from fanav_trl.learn.data import load_dataset

        data = load_dataset(data)
    cfgs = [dataclasses.replace(cfg, seed=s, run_dir=str(Path(cfg.run_dir) / f"seed_{s}")) for s in seeds]
    if vectorized:
        return train_stack([dataclasses.replace(c, fused=True) for c in cfgs], data, **kw)
    return [train(c, data, **kw) for c in cfgs]


def stack_groups(cfgs) -> list[list[int]]:
    """The indices of ``cfgs`` (TrainConfigs) that :func:`train_stack` trains as one stack, in its order:
    the IQL-family runs (fused ``"iql"``), then those of every other fused phase set (``"bc"``,
    ``"dwbc"``, ``"fisor"``), then, per method without a fused phase, its runs (stepped by
    :class:`ReferenceEngine`); within a stack, the order of ``cfgs``.

    Examples:
        >>> from fanav_trl.learn.training import TrainConfig, stack_groups
        >>> stack_groups([TrainConfig(method=m) for m in ("dwbc", "bc", "iql_ca", "fisor", "iql_so", "dwbc")])
        [[2, 4], [1], [0, 5], [3]]
    """
    groups: dict[tuple, list[int]] = {}  # (order, stack) -> run indices, in the order of cfgs
    for i, c in enumerate(cfgs):
        spec = METHODS[c.method]
        key = (0, spec.fused) if spec.fused == "iql" else (1, spec.fused) if spec.fused else (2, spec.name)
        groups.setdefault(key, []).append(i)
    return [groups[k] for k in sorted(groups, key=lambda g: (g[0], str(g[1])))]


def _check_stackable(cfgs: list[TrainConfig]) -> None:
    ref = cfgs[0].to_dict()
    for c in cfgs[1:]:
        d = c.to_dict()
        bad = sorted(k for k in ref if k not in STACK_VARYING and ref[k] != d[k])
        if bad:
            k = bad[0]
            raise ValueError(
                f"runs of one stack must agree on {bad} (e.g. {k}: {ref[k]!r} vs {d[k]!r}); only "
                f"{sorted(STACK_VARYING)} may differ -- train the others in another stack"
            )
    dirs = [str(Path(c.run_dir).resolve()) for c in cfgs]
    if len(set(dirs)) != len(dirs):
        raise ValueError("runs of one stack need distinct run_dir folders; give each run its own")
    same = {}
    for c in cfgs:  # equal method, ratio and seed train bit-identical runs: a lost seed, not a replicate
        key = (c.method, c.ratio, c.seed)
        if key in same:
            raise ValueError(f"runs {same[key]} and {c.run_dir} of one stack have the same method, ratio and seed "
                             f"{key}: they would train identically; give each run its own seed")
        same[key] = c.run_dir


def train_stack(
    cfgs,
    data=None,
    *,
    callback: Callable[[int, dict], None] | None = None,
) -> list[TrainResult]:
    """Train (or resume) K runs side by side with the fused update (:mod:`fanav_trl.learn.fused`).

    ``cfgs``: TrainConfigs that may differ only in :data:`STACK_VARYING` (seed, method, ratio,
    run_dir); the runs are stacked by their method's fused phase set (``MethodSpec.fused``): IQL
    methods share one stack, BC, FISOR-style and DWBC runs one stack each, and the runs of each
    method without a fused phase (one registered from outside) one more, stepped by
    :class:`ReferenceEngine` (their reference losses one after another in each step: the numbers of
    ``fused=False``), in that order.
    Each run writes its own run folder exactly as :func:`train` does (config, checkpoints with the
    fused optimizer and sampler state, actors, logs) and resumes from it; the runs of a stack must
    resume from the same step (runs already finished are skipped). ``callback(step, losses)`` gets
    per-run ``[K]`` loss tensors (scalars for a single run). Non-finite losses are detected on the
    device and reported at the next log or checkpoint step, naming the first bad step.
    """
    cfgs = [dataclasses.replace(c, fused=True) for c in cfgs]
    if not cfgs:
        raise ValueError("train_stack needs at least one TrainConfig")
    for c in cfgs:
        c.validate()
    groups = stack_groups(cfgs)
    for idx in groups:
        _check_stackable([cfgs[i] for i in idx])
    data = _resolve_data(cfgs[0], data)
    if any(METHODS[c.method].fused for c in cfgs):
        check_precision(cfgs[0].precision, cfgs[0].device)
    if cfgs[0].num_threads is not None:
        torch.set_num_threads(int(cfgs[0].num_threads))
    results: dict[int, TrainResult] = {}
    for idx in groups:
        opened = [open_run(cfgs[i], data) for i in idx]
        make_engine = StackedEngine if METHODS[cfgs[idx[0]].method].fused else ReferenceEngine
        for i, r in zip(idx, _fit_opened(opened, make_engine, callback)):
            results[i] = r
    return [results[i] for i in range(len(cfgs))]
