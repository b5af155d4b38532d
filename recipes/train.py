"""Train IQL-CA (failure-aware IQL) or a baseline (IQL-SO, IQL-DM, BC) on a collected dataset.

Usage::

    python recipes/train.py dataset=data/SEnv1_200k                       # IQL-CA, seed 0, paper settings
    python recipes/train.py dataset=data/SEnv1_200k method=bc run_dir=runs/bc_seed0
    python recipes/train.py dataset=data/SEnv1_200k method=iql_so seeds=0,1,2,3,4 run_dir=runs/iql_so
    python recipes/train.py config=my_settings.yaml steps=20000           # YAML first, then key=value

Every setting is a field of :class:`fanav_trl.learn.training.TrainConfig` (defaults: the paper's
Table II -- Adam 3e-4 for actor, Q and V, batch 256, 300k steps of 1000 per epoch, checkpoint every
10 epochs, 2 critics, max weight 100, gamma 0.99, expectile 0.7, temperature 1.0, l2 TD loss,
soft target update 0.005, collision share rho = 0.015 for IQL-CA). ``seeds=a,b,c`` trains one run
per seed under ``<run_dir>/seed_<s>``, all seeds side by side in one process by default
(``vectorized=true``: the fused update on stacked parameters, each run with its own data order,
target nets and optimizer state; ``vectorized=false`` trains them one after another). The action
bounds default to the dataset's robot profile (``envs/robots/<robot>.yaml``, named in the dataset's
metadata).

Speed: this recipe uses the fused update (:mod:`fanav_trl.learn.fused`) unless ``fused=false`` is
given (the library's ``TrainConfig`` keeps the reference update as its default). ``precision=bf16``
runs the matmuls in bfloat16 with float32 weights, optimizer state and losses (CPUs with
AVX512-BF16/AMX, or a GPU); ``compile=true`` wraps the loss phases in ``torch.compile``: on by default
for runs of >= 20k steps (building the graphs takes 15-30 s on this 2-core machine, repaid after
~10-15k single-run updates or a few thousand stacked ones), off for shorter runs and in the library's
``TrainConfig`` (tests, smoke runs); see ``bench/train_throughput.py``.

Output: ``<run_dir>/config.json``, ``checkpoints/``, ``actors/actor_<step>.pt``, ``actor.pt`` (final
policy; load it with :func:`fanav_trl.learn.models.load_actor`), ``logs/`` (CSV of the losses,
advantage statistics for exp and col rows, V on exp / col / pre-crash states, target Q on crash
transitions against r_c, effective sample size of the actor weights, updates/s).

Resume: rerun the same command after a kill; it continues from the last checkpoint and reaches
the same parameters as an uninterrupted run (seeded, CPU). Other settings in the same run_dir are
refused. A NaN/inf loss stops the run with the step and the last good checkpoint named.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml  # noqa: E402

from fanav_trl.learn.fused import retain_freed_memory  # noqa: E402
from fanav_trl.learn.training import TrainConfig, train, train_seeds  # noqa: E402

# runs at least this long get torch.compile unless compile= is given (building takes 15-30 s on 2 cores)
COMPILE_FROM_STEPS = 20_000


def parse_cli(argv: list[str]) -> tuple[TrainConfig, list[int] | None]:
    """``config=<yaml>`` (optional, applied first), then ``key=value`` overrides, ``seeds=a,b,c``.

    ``vectorized=`` is read by :func:`main` (see :func:`vectorized_flag`), not here."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    values: dict = {}
    seeds = None
    pairs = []
    for arg in argv:
        if "=" not in arg:
            raise SystemExit(f"argument {arg!r} is not key=value; known keys: {sorted(fields)} and seeds, config")
        pairs.append(arg.split("=", 1))
    for k, v in pairs:
        if k == "config":
            loaded = yaml.safe_load(Path(v).read_text()) or {}
            if not isinstance(loaded, dict):
                raise SystemExit(f"{v}: a training config file must be a mapping of TrainConfig fields")
            loaded.pop("vectorized", None)
            for kk in loaded:
                if kk not in fields and kk != "seeds":
                    raise SystemExit(f"{v}: unknown setting {kk!r}; known keys: {sorted(fields)}")
            seeds = loaded.pop("seeds", seeds)
            values.update(loaded)
    default = TrainConfig()
    for k, v in pairs:
        if k in ("config", "vectorized"):
            continue
        if k == "seeds":
            seeds = [x for x in v.split(",") if x]
            continue
        if k not in fields:
            raise SystemExit(
                f"unknown setting {k!r}; known keys: {sorted(fields)} and seeds, vectorized, config"
            )
        cur = getattr(default, k)
        try:
            if isinstance(cur, bool):
                if v.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError(v)
                val = v.lower() in ("1", "true", "yes")
            elif isinstance(cur, int) and k != "num_threads":
                val = int(float(v))
                if val != float(v):
                    raise ValueError(v)
            elif k == "num_threads":
                val = None if v.lower() in ("", "none") else int(v)
            elif isinstance(cur, float):
                val = float(v)
            elif isinstance(cur, tuple):
                val = tuple(float(x) if k.startswith("action") else int(x) for x in v.split(",") if x)
            elif k == "dataset":
                val = None if v.lower() in ("", "none") else v
            else:
                val = v  # str fields; ratio may be a number or "natural" (TrainConfig converts)
        except ValueError:
            raise SystemExit(f"setting {k}={v!r}: expected a {type(cur).__name__}") from None
        values[k] = val
    try:
        cfg = TrainConfig.from_dict(values)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    if seeds is not None:
        try:
            seeds = [int(s) for s in seeds]
        except ValueError:
            raise SystemExit(f"seeds={seeds!r}: expected comma-separated ints, e.g. seeds=0,1,2") from None
    return cfg, seeds


def robot_bounds(dataset: str | None, explicit: set[str]) -> dict:
    """Action bounds from the robot named in the dataset metadata (unless given on the command line)."""
    if dataset is None or {"action_low", "action_high"} & explicit:
        return {}
    meta_path = Path(dataset) / "metadata.json"
    if not meta_path.is_file():
        return {}
    robot = (json.loads(meta_path.read_text()).get("config") or {}).get("robot")
    if not robot:
        return {}
    from fanav_trl.sim.scenario import load_robot

    prof = load_robot(robot)
    return {"action_low": (prof.v_min, -prof.w_max), "action_high": (prof.v_max, prof.w_max)}


def vectorized_flag(argv: list[str]) -> bool:
    """``vectorized=true|false`` from the command line (or the YAML given by ``config=``); default true."""
    value = True
    for arg in argv:
        k, _, v = arg.partition("=")
        if k == "config":
            loaded = yaml.safe_load(Path(v).read_text()) or {}
            if isinstance(loaded, dict) and "vectorized" in loaded:
                value = bool(loaded["vectorized"])
        elif k == "vectorized":
            if v.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise SystemExit(f"setting vectorized={v!r}: expected true or false")
            value = v.lower() in ("1", "true", "yes")
    return value


def main(argv: list[str] | None = None):
    import torch

    # flush-to-zero before any thread starts (threads inherit it): denormal float32 arithmetic is ~100x
    # slower on x86, and long runs grow denormal Adam moments (see StackedIQL.flush_denormal_moments)
    torch.set_flush_denormal(True)
    retain_freed_memory()  # no per-step page faults on the step's MB-sized tensors (glibc)
    argv = sys.argv[1:] if argv is None else argv
    cfg, seeds = parse_cli(argv)
    vectorized = vectorized_flag(argv)
    explicit = {a.split("=", 1)[0] for a in argv}
    for a in argv:  # settings given through config=<yaml> count as explicit too
        if a.startswith("config="):
            loaded = yaml.safe_load(Path(a.split("=", 1)[1]).read_text()) or {}
            explicit |= set(loaded)
    if "fused" not in explicit:  # the recipe trains with the fused update unless told otherwise
        cfg = dataclasses.replace(cfg, fused=True)
    if "compile" not in explicit and cfg.fused and cfg.steps >= COMPILE_FROM_STEPS:
        cfg = dataclasses.replace(cfg, compile=True)  # 15-30 s to build, repaid well within 20k steps
    bounds = robot_bounds(cfg.dataset, explicit)
    if bounds:
        cfg = dataclasses.replace(cfg, **bounds)
    if cfg.run_dir == TrainConfig.run_dir and "run_dir" not in explicit:
        cfg = dataclasses.replace(cfg, run_dir=f"runs/{cfg.method}" + ("" if seeds else f"_seed{cfg.seed}"))
    try:
        results = train_seeds(cfg, seeds, vectorized=vectorized) if seeds else [train(cfg)]
    except (ValueError, FloatingPointError, FileNotFoundError, RuntimeError) as err:
        raise SystemExit(f"train.py: {err}") from None
    for r in results:
        last = r.history[-1] if r.history else {}
        shown = {k: round(v, 4) for k, v in last.items() if k in ("loss_actor", "loss_qvalue", "v_exp", "v_col")}
        print(f"{r.run_dir}: step {r.step} (resumed from {r.resumed_from}), actor {r.actor_path} {shown}")
    return results


if __name__ == "__main__":
    main()
