"""Distil the privileged planner into a LiDAR demonstrator with DAgger (issue: LiDAR demonstrator).

    python recipes/demonstrator.py                      # the default config below
    python recipes/demonstrator.py rounds=8 out=runs/demo_dagger num_envs=16

Config lives in one place (``fanav_trl.demonstrator.DistillConfig``); ``key=value`` arguments
override its fields.  Writes ``<out>/demonstrator.pt`` (the best round on SEnv1's *validation*
tasks), ``<out>/rounds.json`` (per-round rates), ``<out>/log/`` (CSV logger), and, with
``eval_trials=1``, the demonstrator's rates on SEnv1-3's evaluation trials (``<out>/eval_*``).
"""

import dataclasses
import json
import sys
import time

import torch
from torchrl.record.loggers import CSVLogger

from fanav_trl.demonstrator import DistillConfig, distill_demonstrator, load_demonstrator
from fanav_trl.evaluate import Evaluator, format_table


def parse_overrides(cfg, argv):
    """``key=value`` CLI overrides of a dataclass config (values parsed as JSON when possible)."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    extra = {}
    for arg in argv:
        if "=" not in arg:
            raise SystemExit(f"bad argument {arg!r}: use key=value, keys: {sorted(fields)}")
        key, raw = arg.split("=", 1)
        try:
            val = json.loads(raw)
        except json.JSONDecodeError:
            val = raw
        if key in fields:
            if isinstance(getattr(cfg, key), tuple):
                val = tuple(val)
            setattr(cfg, key, val)
        else:
            extra[key] = val
    return cfg, extra


def main(argv=None):
    torch.set_num_threads(1)
    cfg, extra = parse_overrides(DistillConfig(), sys.argv[1:] if argv is None else argv)
    unknown = set(extra) - {"eval_trials"}
    if unknown:
        raise SystemExit(f"unknown config keys {sorted(unknown)}; known: {[f.name for f in dataclasses.fields(cfg)]}")
    t0 = time.time()
    logger = CSVLogger(exp_name="dagger", log_dir=f"{cfg.out}/log")
    summary = distill_demonstrator(cfg, logger=logger)
    print(f"distillation: best round {summary['best_round']} with validation SR {summary['best_val_SR']:.1f}% "
          f"({time.time() - t0:.0f} s)")
    if int(extra.get("eval_trials", 1)):
        policy = load_demonstrator(cfg.out)
        ev = Evaluator(scenarios=["SEnv1", "SEnv2", "SEnv3"], robot=cfg.robot, keep_trajectories=False)
        res = ev(policy)
        res.save(cfg.out, name="eval_trials")
        print(format_table({"demonstrator": res.rates}, title="LiDAR demonstrator, evaluation trials (3 x 50)"))
    return summary


if __name__ == "__main__":
    main()
