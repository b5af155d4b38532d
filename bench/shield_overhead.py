"""The safety shield's extra cost per batched control step: actor alone vs actor + shield, in one run.

Usage::

    python bench/shield_overhead.py                                 # demonstrator, batch 150, 200 steps
    python bench/shield_overhead.py batch=1 iters=500 risk=runs/risk_critic/x/risk_critic.pt

One step = one call on a batch of ``batch`` robots (150: a room's 3 x 50 evaluation tasks in one
rollout) under ``ExplorationType.DETERMINISTIC`` and ``torch.no_grad``, for three policies taking turns
step by step (so a burst of load on a shared machine hits all of them):

* ``actor``: the actor alone (``policy``, default the committed demonstrator);
* ``shield risk``: :class:`fanav_trl.shield.SafetyShield` with a :class:`~fanav_trl.learn.risk.RiskCritic`
  (``risk``; default two freshly initialised ``hidden`` x ``hidden`` nets: the cost does not depend on the
  weights) and the K = 15 :class:`~fanav_trl.shield.OffsetCandidates`, i.e. 16 x ``batch`` critic rows;
* ``shield iql``: the same with :class:`~fanav_trl.shield.IQLScore` (twin Q and V, fresh nets).

Inputs cycle through 16 random observation batches.  Printed: median and p90 ms per step of each, and
each shield's median / the actor's median (the ratio is the number to read; absolute times depend on
the machine and its load).
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.evaluate import load_policy  # noqa: E402
from fanav_trl.learn.models import make_qvalue, make_value  # noqa: E402
from fanav_trl.learn.risk import RiskCritic, load_risk_critic, make_risk_network  # noqa: E402
from fanav_trl.shield import IQLScore, SafetyShield  # noqa: E402


@dataclass
class Options:
    policy: str = str(ROOT / "results" / "demonstrator" / "demonstrator.pt")
    risk: str = ""  # a risk critic checkpoint; empty: two fresh hidden x hidden networks
    batch: int = 150
    iters: int = 200
    warmup: int = 20
    hidden: int = 256
    eps: float = 0.1
    threads: int = 1
    seed: int = 0


def parse(argv):
    opts = asdict(parse_config(Options, argv))
    if opts["batch"] < 1 or opts["iters"] < 1:
        raise SystemExit("batch and iters must be >= 1")
    return opts


def main(argv=None) -> dict:
    o = parse(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(o["threads"])
    torch.manual_seed(o["seed"])
    actor = load_policy(o["policy"])
    d = int(actor.fanav_config["obs_dim"])
    h = (o["hidden"], o["hidden"])
    risk = load_risk_critic(o["risk"]) if o["risk"] else RiskCritic([make_risk_network(d, 2, h) for _ in range(2)], d)
    risk_size = "x".join(str(h) for h in risk.nets[0].fanav_config["hidden"])
    iql = IQLScore([make_qvalue(d, 2, h), make_qvalue(d, 2, h)], make_value(d, h), d).eval()
    policies = {"actor": actor, "shield risk": SafetyShield(actor, risk, o["eps"]),
                "shield iql": SafetyShield(actor, iql, 0.0)}
    inputs = [TensorDict({"observation": torch.rand(o["batch"], d)}, [o["batch"]]) for _ in range(16)]
    times = {name: [] for name in policies}
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for i in range(o["warmup"] + o["iters"]):
            for name, pol in policies.items():
                td = inputs[i % 16].clone()
                t0 = time.perf_counter_ns()
                pol(td)
                dt = time.perf_counter_ns() - t0
                if i >= o["warmup"]:
                    times[name].append(dt / 1e6)
    med = {name: float(np.median(t)) for name, t in times.items()}
    print(f"shield overhead: batch {o['batch']}, {o['iters']} steps, {o['threads']} thread(s), K = 15 offsets, "
          f"risk critic {risk_size}, IQL critics {o['hidden']}x{o['hidden']}, obs {d}")
    for name, t in times.items():
        ratio = "" if name == "actor" else f"  x{med[name] / med['actor']:.2f} the actor"
        print(f"{name:12s} median {med[name]:8.3f} ms  p90 {float(np.percentile(t, 90)):8.3f} ms{ratio}")
    return {"median_ms": med, "ratio": {n: med[n] / med["actor"] for n in med if n != "actor"}}


if __name__ == "__main__":
    main()
