"""What denormal Adam moments cost on this CPU: one fused Adam step with and without them.

Usage::

    python bench/denormal_adam.py                       # 4.6M parameters (the comparison's 15 IQL runs)
    python bench/denormal_adam.py params=1000000 shares=0,0.01,0.03 threads=2

Parameters behind dead ReLU units get exactly zero gradients, so their Adam moments decay by
beta1 = 0.9 / beta2 = 0.999 per step into float32's denormal range (< 1.18e-38), where x86 computes
~100x slower; a 20k-step stack of 15 IQL runs held ~3% of its moments there. Each row plants that
share of denormal moments (with zero gradients, as dead units have) in a ``torch._fused_adam_`` over
``params`` float32 parameters and times one step, in a fresh subprocess per row so that
flush-to-zero (``torch.set_flush_denormal(True)``, which only threads started after it inherit) is
either on for every thread or off for every thread. ``StackedIQL.flush_denormal_moments`` zeroes such
moments every 100 steps, which is what the "flushed" rows time.

Measured on this machine (2026-12-13, idle, 2 threads, 4.6M parameters), ms per step with flush-to-
zero off / on / the moments flushed: no denormals 1.99 / 2.05 / 2.05; 1% 9.01 / 2.04 / 2.07 (4.4x);
3% 22.30 / 2.10 / 2.31 (9.7x). A stacked IQL step makes three such Adam calls (~38 ms per step for
the 15 IQL runs), which is how 3% denormal moments slowed the 20k-step stack by 1.4-1.8x.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fanav_trl.config import parse_config  # noqa: E402


@dataclass
class Options:
    params: int = 4_600_000  # float32 parameters of the fused Adam step
    shares: list[float] = field(default_factory=lambda: [0.0, 0.01, 0.03])  # denormal share of the moments
    threads: int = 2
    steps: int = 20


def parse(argv):
    return asdict(parse_config(Options, argv))


def one_row(params: int, share: float, threads: int, steps: int, ftz: bool, flushed: bool) -> float:
    """ms per fused Adam step (run inside the child process)."""
    import torch

    if ftz:
        torch.set_flush_denormal(True)  # before any parallel op: every OpenMP thread inherits it
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    p = torch.randn(params, generator=g)
    grad = torch.randn(params, generator=g)
    m = 1e-3 * torch.randn(params, generator=g)
    v = 1e-6 * torch.rand(params, generator=g) + 1e-8
    dead = torch.rand(params, generator=g) < share
    grad[dead] = 0.0  # dead units: zero gradient
    m[dead], v[dead] = 1e-39, 5e-39  # their moments have decayed into the denormal range
    if flushed:
        tiny = torch.finfo(torch.float32).tiny
        for t in (m, v):
            t.masked_fill_(t.abs() < tiny, 0.0)
    step = torch.zeros(())
    kw = dict(amsgrad=False, lr=3e-4, beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8, maximize=False,
              grad_scale=None, found_inf=None)

    def adam():
        step.add_(1)
        torch._fused_adam_([p], [grad], [m], [v], [], [step], **kw)

    for _ in range(3):
        adam()
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(steps):
            adam()
        best = min(best, (time.perf_counter() - t) / steps)
    return 1e3 * best


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--row":
        print(json.dumps(one_row(*json.loads(argv[1]))))
        return
    o = parse(argv)
    shares = [float(x) for x in o["shares"]]
    print(f"fused Adam over {o['params']:,} float32 parameters, {o['threads']} threads, best of 3 x {o['steps']} steps")
    print(f"{'denormal share':>14} {'FTZ off ms':>11} {'FTZ on ms':>10} {'flushed ms':>11} {'off / flushed':>14}")
    rows = {}
    for s in shares:
        ms = []
        for ftz, flushed in ((False, False), (True, False), (False, True)):
            arg = json.dumps([o["params"], s, o["threads"], o["steps"], ftz, flushed])
            out = subprocess.run([sys.executable, __file__, "--row", arg], capture_output=True, text=True, check=True)
            ms.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"{s:>14.3f} {ms[0]:>11.2f} {ms[1]:>10.2f} {ms[2]:>11.2f} {ms[0] / ms[2]:>14.2f}")
        rows[s] = {"ftz_off_ms": ms[0], "ftz_on_ms": ms[1], "flushed_ms": ms[2]}
    return rows


if __name__ == "__main__":
    main()
