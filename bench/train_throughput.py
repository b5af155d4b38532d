"""Training throughput: updates/s of stock TorchRL IQL vs the fused and vectorised updates, in one run.

Usage::

    python bench/train_throughput.py                         # cpu (or cuda if present), 2 threads
    python bench/train_throughput.py device=cpu threads=1 seconds=2 rounds=3 ks=5,20
    python bench/train_throughput.py compile=1               # also time torch.compile (slow to build)
    python bench/train_throughput.py device=cuda ks=5,20     # the GPU rows (refused in one line without one)

On ``device=cuda`` every row runs on the GPU (networks, batches, the fused engine's row tensor and
generators) and each timed round ends in ``torch.cuda.synchronize()``; d3rlpy's row (d) is CPU-only.

All rows use the same data (synthetic navigation-like rows, obs 40, actions 2) and sizes (256x256
ReLU MLPs, batch 256, twin Q), and each includes its own batch sampling:

(a)  stock ``torchrl.objectives.IQLLoss`` updated as TorchRL's ``iql_offline.py`` does it: one
     ``TensorDictReplayBuffer.sample()``, ``loss(td)``, ``(actor + value + q).backward()``, grouped
     Adam step, ``SoftUpdate``; one batch for all three losses (its FLOPs are counted for that);
(a') the reference Algorithm-1 update of :class:`fanav_trl.learn.training.ReferenceEngine` (RatioReplayBuffer
     critic batch at rho = 0.015, separate actor batch);
(b)  the fused single-run update (:mod:`fanav_trl.learn.fused`), float32 and bf16 matmuls;
(c)  K runs stacked (K from ``ks``; aggregate updates/s = K x steps/s), float32 and bf16;
(d)  d3rlpy's IQL (``fit`` on the same rows) if d3rlpy is importable, else the reason it is skipped.
(e)  K IQL-CA runs (the first K of ``ks``) through ``torch.func.stack_module_state`` +
     ``vmap(grad(functional_call))``, with autograd instead of the fused update's hand-written phases.
(f)  with ``peers=1``: K FISOR-style and K DWBC runs (the first K of ``ks``), through their TorchRL
     reference losses one run after another (:class:`ReferenceEngine`, what ``fused=False`` does) and
     through their fused phase sets (:class:`~fanav_trl.learn.fused.StackedFISOR`,
     :class:`~fanav_trl.learn.fused.StackedDWBC`).

Each row is measured in ``rounds`` short rounds of ``seconds`` each, interleaved with the other rows
(so load changes on a shared machine hit all rows alike); the median round is reported, as
updates/s and as a ratio to (a). FLOPs per update are counted from the layer sizes (matmuls only:
forward, weight and input gradients) and turned into achieved GFLOP/s, against a matmul ceiling
measured in the same run (fp32 and bf16; one large ``mm`` and the ``bmm`` shape the updates use).

The ``(c)  protocol`` rows are the comparison's 20 runs as ``recipes/compare.py`` trains them (one
stack of the 15 IQL runs, one of the 5 BC runs); their FLOPs per update are the 20 runs' mean.

Measured on this machine, a CPU (no row of this benchmark has run on a GPU yet; docs/gpu.md) (2026-12-15,
``threads=2 compile=1 ks=5,20``, in a venv with d3rlpy 2.8.1,
no other job, 0.2% CPU steal; two runs, ``results/train_throughput/``): (a) 91.0 / 95.4 updates/s;
(b) fp32 2.02x / 1.97x (compiled 2.57x / 2.29x), bf16 compiled 3.17x / 2.81x; (c) K=20 bf16
compiled 6.89x / 6.97x; protocol 15 IQL + 5 BC bf16 compiled **8.01x / 8.36x** (728.5 / 797.7
updates/s); (d) d3rlpy 1.00x / 0.85x. Ceiling fp32 324-332, bf16 2093-2107 GFLOP/s (mm 2048^3).
Where the protocol step's time goes is ``bench/train_profile.py``'s job: of 23-26 ms per step
(20 updates), the batched matmuls take ~10.4 ms (~1000 GFLOP/s in place: the 256x256 layers at
1290-1440, the thin 40/42-input layers at 390-540, the 4-output actor layers at 30-55), Adam and
the target lerp ~3.4 ms (memory-bound: 140 MB per step at ~40 GB/s, what a plain copy gets),
inductor's fused elementwise loops ~7 ms, sampling ~0.9 ms, and the compiled graphs' Python
wrappers, guards and small ops ~4 ms.
The 10x target needs 1.05-1.10 ms per update (21-22 ms per step), the 1.5 h target 0.90 ms (18 ms per
step): the matmuls as oneDNN runs these shapes plus Adam at the memory bandwidth already take
~14 ms of those 18. A single run (K = 1) is bound by per-call costs: a bf16 oneDNN ``bmm`` of one
256x256x256 product costs ~52 us (two: ~56 us), a float32 one ~123 us, so ~30 matmul calls and
~25 compiled loops take ~3.5 ms per update where 4x needs 2.6-2.75 ms. Run it on an idle machine:
while other jobs hold the cores, OpenMP threads wait for one and every row collapses (``threads=1``
is steadier when shared).
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.cputime import cpu_times, steal_share  # noqa: E402
from fanav_trl.learn import fused as F  # noqa: E402
from fanav_trl.learn.device import resolve_device  # noqa: E402
from fanav_trl.learn.training import ReferenceEngine, Run, TrainConfig, synthetic_rows  # noqa: E402

OBS, HIDDEN, BATCH = 40, (256, 256), 256


@dataclass
class Options:
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    threads: int = 2
    seconds: float = 2.0  # per timed round of a row
    rounds: int = 3
    ks: list[int] = field(default_factory=lambda: [5, 20])  # stacked run counts
    compile: bool = False  # also time the torch.compile variants
    d3rlpy_steps: int = 300
    peers: bool = False  # also time the FISOR-style and DWBC rows (f)


def parse(argv):
    return asdict(parse_config(Options, argv))


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def make_data(seed=0):
    exp = synthetic_rows(2500, "exp", obs_dim=OBS, length=8, seed=seed)  # 20,000 rows
    col = synthetic_rows(280, "col", obs_dim=OBS, length=8, seed=seed + 1, first_episode=10**6)  # 2,240
    return {"exp": exp, "col": col}


# ----------------------------------------------------------------------------------- candidates


def stock_iql(data, device):
    """TorchRL's own IQL update (iql_offline.py), on the union of the rows."""
    from tensordict import TensorDict  # noqa: F401
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.objectives import IQLLoss, SoftUpdate, group_optimizers

    from fanav_trl.learn.models import make_actor, make_qvalue, make_value

    rows = torch.cat([data["exp"], data["col"]], 0).exclude("episode", "step")
    cfg = TrainConfig()
    span = torch.tensor(cfg.action_high) - torch.tensor(cfg.action_low)
    rows["action"] = torch.clamp(
        rows["action"],
        torch.tensor(cfg.action_low) + 1e-3 * span,
        torch.tensor(cfg.action_high) - 1e-3 * span,
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(rows.shape[0]), batch_size=BATCH)
    rb.extend(rows)
    torch.manual_seed(0)
    actor = make_actor(OBS, cfg.action_low, cfg.action_high, HIDDEN)
    loss = IQLLoss(
        actor,
        make_qvalue(OBS, 2, HIDDEN),
        make_value(OBS, HIDDEN),
        num_qvalue_nets=2,
        loss_function="l2",
        temperature=1.0,
        expectile=0.7,
    ).to(device)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    opts = [
        torch.optim.Adam(list(p.flatten_keys().values()), lr=3e-4)
        for p in (loss.actor_network_params, loss.qvalue_network_params, loss.value_network_params)
    ]
    optimizer = group_optimizers(*opts)

    def step():
        td = rb.sample().to(device)
        optimizer.zero_grad(set_to_none=True)
        info = loss(td)
        (info["loss_actor"] + info["loss_value"] + info["loss_qvalue"]).backward()
        optimizer.step()
        updater.step()
        return info.detach()

    # one batch: actor fwd+bwd, target twin Q twice (actor, value loss), V fwd (actor), V fwd+bwd,
    # V(s') fwd, twin Q fwd+bwd
    aw, vw, qw = [OBS, *HIDDEN, 4], [OBS, *HIDDEN, 1], [OBS + 2, *HIDDEN, 1]
    fl = (
        F.mlp_flops(aw, BATCH, True)
        + 2 * 2 * F.mlp_flops(qw, BATCH)
        + F.mlp_flops(vw, BATCH)
        + F.mlp_flops(vw, BATCH, True)
        + F.mlp_flops(vw, BATCH)
        + 2 * F.mlp_flops(qw, BATCH, True)
    )
    return step, 1, fl


def reference_update(data, device):
    cfg = TrainConfig(method="iql_ca", progress=False, device=str(device))
    run = Run(cfg, data, device)
    step = ReferenceEngine(run).step
    eng = F.StackedIQL.from_runs([run])
    return step, 1, eng.flops_per_step(BATCH)


def fused_stack(data, device, k, precision, compile_=False):
    methods = ("iql_ca", "iql_so", "iql_dm")
    cfgs = [
        TrainConfig(method=methods[i % 3] if k > 1 else "iql_ca", seed=i, progress=False, device=str(device))
        for i in range(k)
    ]
    runs = [Run(c, data, device) for c in cfgs]
    eng = F.StackedIQL.from_runs(runs, precision=precision, compile=compile_)
    sampler = F.StackedSampler.from_runs(runs, F.FusedData.from_run(runs[0]))

    def step():
        return eng.step(*sampler.sample())

    return step, k, eng.flops_per_step(BATCH)


def fused_protocol(data, device, precision, compile_=False, seeds=5):
    """The comparison's 20 runs as ``recipes/compare.py`` trains them: one stack of the 15 IQL runs
    (IQL-CA, IQL-SO, IQL-DM x 5 seeds) and one of the 5 BC runs; one step = one update of each run."""
    iql = [
        TrainConfig(method=m, seed=s, progress=False, device=str(device))
        for m in ("iql_ca", "iql_so", "iql_dm")
        for s in range(seeds)
    ]
    bc = [TrainConfig(method="bc", seed=s, progress=False, device=str(device)) for s in range(seeds)]
    parts = []
    for cfgs in (iql, bc):
        runs = [Run(c, data, device) for c in cfgs]
        eng = F.StackedIQL.from_runs(runs, precision=precision, compile=compile_)
        parts.append((eng, F.StackedSampler.from_runs(runs, F.FusedData.from_run(runs[0]))))

    def step():
        out = {}
        for i, (eng, sampler) in enumerate(parts):
            out.update({f"{k}_{i}": v for k, v in eng.step(*sampler.sample()).items()})
        return out

    step.engines = [eng for eng, _ in parts]  # for bench/train_profile.py
    return step, len(iql) + len(bc), sum(eng.flops_per_step(BATCH) for eng, _ in parts)


def peer_stack(data, device, method, k, precision=None, compile_=False):
    """K runs of a peer method: ``precision=None`` through ReferenceEngine, else through its fused phase set."""
    cfgs = [TrainConfig(method=method, seed=i, progress=False, device=str(device)) for i in range(k)]
    runs = [Run(c, data, device) for c in cfgs]
    eng = F.StackedIQL.from_runs(runs, precision=precision or "fp32", compile=compile_)
    if precision is None:
        return ReferenceEngine(runs).step, k, eng.flops_per_step(BATCH)
    sampler = F.StackedSampler.from_runs(runs, F.FusedData.from_run(runs[0]))

    def step():
        return eng.step(*sampler.sample())

    return step, k, eng.flops_per_step(BATCH)


def vmap_stack(data, device, k):
    """K IQL-CA runs through ``torch.func``: ``stack_module_state`` over plain ``nn.Sequential`` MLPs
    of the same sizes, and per loss one ``vmap(grad(...))`` of a ``functional_call`` loss (twin Q as a
    nested vmap), foreach Adam on the stacked parameters, the fused sampler's batches: the same
    Algorithm-1 step as (c), with autograd instead of the hand-written phases (the design
    ``fanav_trl.learn.fused`` does not take; this row shows what it would cost)."""
    import copy

    from torch.func import functional_call, grad, stack_module_state, vmap

    cfgs = [TrainConfig(method="iql_ca", seed=i, progress=False, device=str(device)) for i in range(k)]
    runs = [Run(c, data, device) for c in cfgs]
    sampler = F.StackedSampler.from_runs(runs, F.FusedData.from_run(runs[0]))
    A = runs[0].act_dim

    def mlp(n_in, n_out):
        h = HIDDEN
        return torch.nn.Sequential(
            torch.nn.Linear(n_in, h[0]), torch.nn.ReLU(), torch.nn.Linear(h[0], h[1]), torch.nn.ReLU(),
            torch.nn.Linear(h[1], n_out),
        ).to(device)

    torch.manual_seed(0)
    nets = {"actor": [mlp(OBS, 2 * A) for _ in range(k)], "value": [mlp(OBS, 1) for _ in range(k)],
            "q": [mlp(OBS + A, 1) for _ in range(2 * k)]}  # fmt: skip
    params = {n: {m: t.detach() for m, t in stack_module_state(ms)[0].items()} for n, ms in nets.items()}
    params["q"] = {n: t.reshape(k, 2, *t.shape[1:]).clone() for n, t in params["q"].items()}
    q_target = {n: t.detach().clone() for n, t in params["q"].items()}
    base = {n: copy.deepcopy(ms[0]).to("meta") for n, ms in nets.items()}
    opts = {n: torch.optim.Adam(list(p.values()), lr=3e-4, foreach=True) for n, p in params.items()}

    def call(name, p, x):
        return functional_call(base[name], p, (x,))

    def twin(p, sa):  # [2, B]
        return vmap(lambda pj: call("q", pj, sa).squeeze(-1))(p)

    def value_loss(pv, tq, obs):
        diff = tq - call("value", pv, obs).squeeze(-1)
        w = torch.where(diff > 0, 0.7, 0.3)
        return (w * diff.square()).mean()

    def q_loss(pq, sa, target):
        return (twin(pq, sa) - target).square().mean(-1).sum()

    def actor_loss(pa, obs, u, logdet, adv, mask):
        out = call("actor", pa, obs)
        loc, scale = out[..., :A], torch.nn.functional.softplus(out[..., A:]) + 1e-4
        logp = (-0.5 * ((u - loc) / scale).square() - scale.log() - 0.9189385).sum(-1) - logdet
        wm = torch.exp(adv).clamp_max(100.0) * mask
        return -(wm * logp).sum() / mask.sum().clamp_min(1.0)

    g_value, g_q, g_actor = (vmap(grad(f)) for f in (value_loss, q_loss, actor_loss))

    def apply(name, grads):
        for n, t in params[name].items():
            t.grad = grads[n]
        opts[name].step()

    def step():
        mix, act = sampler.sample()
        with torch.no_grad():
            tq = vmap(twin)(q_target, mix.sa).amin(1)
        apply("value", g_value(params["value"], tq, mix.obs))
        with torch.no_grad():
            v_next = vmap(lambda p, x: call("value", p, x).squeeze(-1))(params["value"], mix.next_obs)
            target = mix.reward + 0.99 * mix.not_term * v_next
        apply("q", g_q(params["q"], mix.sa, target))
        with torch.no_grad():
            torch._foreach_lerp_(list(q_target.values()), list(params["q"].values()), 0.005)
            adv = vmap(twin)(q_target, act.sa).amin(1) - vmap(lambda p, x: call("value", p, x).squeeze(-1))(
                params["value"], act.obs
            )
        apply("actor", g_actor(params["actor"], act.obs, act.u, act.logdet, adv, act.is_exp.float()))
        return {"loss": target}

    eng = F.StackedIQL.from_runs(runs)
    return step, k, eng.flops_per_step(BATCH)


def d3rlpy_iql(data, steps):
    try:
        import d3rlpy
    except ImportError as err:
        return None, f"d3rlpy not importable ({err}); pip install -e .[bench] in an env where it fits"
    import numpy as np
    from d3rlpy.logging import NoopAdapterFactory
    from d3rlpy.models.encoders import VectorEncoderFactory

    rows = torch.cat([data["exp"], data["col"]], 0)
    term = rows["next", "terminated"].reshape(-1).numpy().astype(np.float32)
    ds = d3rlpy.dataset.MDPDataset(
        observations=rows["observation"].numpy(),
        actions=rows["action"].numpy(),
        rewards=rows["next", "reward"].reshape(-1).numpy(),
        terminals=term,
    )
    enc = VectorEncoderFactory(hidden_units=list(HIDDEN))
    algo = d3rlpy.algos.IQLConfig(
        batch_size=BATCH,
        actor_learning_rate=3e-4,
        critic_learning_rate=3e-4,
        expectile=0.7,
        weight_temp=1.0,
        max_weight=100.0,
        n_critics=2,
        tau=0.005,
        gamma=0.99,
        actor_encoder_factory=enc,
        critic_encoder_factory=enc,
        value_encoder_factory=enc,
    ).create(device="cpu:0")
    kw = dict(
        n_steps_per_epoch=steps, show_progress=False, logger_adapter=NoopAdapterFactory(), save_interval=10**9
    )
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))  # d3rlpy's logs
    with contextlib.redirect_stdout(io.StringIO()):
        algo.fit(ds, n_steps=20, **dict(kw, n_steps_per_epoch=20))  # build + warm up
        t = time.perf_counter()
        algo.fit(ds, n_steps=steps, **kw)
        rate = steps / (time.perf_counter() - t)
    return rate, f"d3rlpy {d3rlpy.__version__} fit() on the same rows, its own sampler, {steps} steps"


# ----------------------------------------------------------------------------------- measurement


def matmul_ceiling(device):
    out = {}
    for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        if dt == torch.bfloat16 and not F.bf16_supported(device)[0]:
            continue
        for shape in ("mm2048", "bmm20x256"):
            if shape == "mm2048":
                a, b = (torch.randn(2048, 2048, device=device, dtype=dt) for _ in range(2))
                fn, fl = (lambda a=a, b=b: torch.mm(a, b)), 2 * 2048**3
            else:
                a, b = (torch.randn(20, 256, 256, device=device, dtype=dt) for _ in range(2))
                fn, fl = (lambda a=a, b=b: torch.bmm(a, b)), 20 * 2 * 256**3
            for _ in range(3):
                fn()
            best = 0.0
            for _ in range(5):
                sync(device)
                t, n = time.perf_counter(), 0
                while time.perf_counter() - t < 0.3:
                    fn()
                    n += 1
                sync(device)
                best = max(best, n * fl / (time.perf_counter() - t) / 1e9)
            out[f"{name}_{shape}"] = best
    return out


def timed(step, device, seconds, min_steps=3):
    sync(device)
    t, n = time.perf_counter(), 0
    while n < min_steps or time.perf_counter() - t < seconds:
        out = step()
        n += 1
    if isinstance(out, dict):
        for v in out.values():
            if isinstance(v, torch.Tensor):
                v.sum().item()  # the asynchronous losses are really computed
                break
    sync(device)
    return n / (time.perf_counter() - t)


def main(argv=None):
    o = parse(sys.argv[1:] if argv is None else argv)
    try:
        device = resolve_device(o["device"])
    except ValueError as err:
        raise SystemExit(f"bench/train_throughput.py: {err}") from None
    if device.type == "cpu":
        torch.set_flush_denormal(True)  # as the training recipes do, before any thread starts
        F.retain_freed_memory()  # as the training recipes do (every row gains from it)
        torch.set_num_threads(o["threads"])
    bf16_ok, why = F.bf16_supported(device)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    if device.type == "cpu" and load > os.cpu_count():
        print(
            f"note: load average {load:.1f} on {os.cpu_count()} cores -- other jobs share the CPU; absolute "
            "numbers are low and noisy, compare the ratios (measured interleaved in this run)"
        )
    print(
        f"device {device} ({torch.cuda.get_device_name(device) if device.type == 'cuda' else 'CPU'}), "
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, bf16: {bf16_ok} ({why})"
    )
    print(
        f"sizes: obs {OBS}, MLPs {HIDDEN}, batch {BATCH}, twin Q; "
        f"{o['rounds']} rounds x {o['seconds']} s per row"
    )
    data = make_data()
    rows = {
        "(a)  stock TorchRL IQLLoss": stock_iql(data, device),
        "(a') reference Algorithm-1 update": reference_update(data, device),
        "(b)  fused, fp32": fused_stack(data, device, 1, "fp32"),
    }
    precisions = ["fp32"] + (["bf16"] if bf16_ok else [])
    if bf16_ok:
        rows["(b)  fused, bf16"] = fused_stack(data, device, 1, "bf16")
    else:
        print(f"(b) bf16 skipped: {why}")
    for k in o["ks"]:
        for p in precisions:
            rows[f"(c)  K={k} stacked, {p}"] = fused_stack(data, device, k, p)
    for p in precisions:
        rows[f"(c)  protocol 15 IQL + 5 BC, {p}"] = fused_protocol(data, device, p)
    for k in o["ks"][:1]:
        rows[f"(e)  K={k} torch.func vmap(grad), fp32"] = vmap_stack(data, device, k)
    if o["peers"]:
        for k in o["ks"][:1]:
            for method, label in (("fisor", "FISOR-style"), ("dwbc", "DWBC")):
                rows[f"(f)  K={k} {label}, reference"] = peer_stack(data, device, method, k)
                for p in precisions:
                    rows[f"(f)  K={k} {label}, fused {p}"] = peer_stack(data, device, method, k, p)
    compile_notes = []
    if o["compile"]:  # compiled variants of the single run and of the largest stack
        for k, p in [(1, "fp32")] + [(1, "bf16"), (max(o["ks"], default=1), "bf16"), ("protocol", "bf16")] * bf16_ok:
            t = time.perf_counter()
            if k == "protocol":
                step, kk, fl = fused_protocol(data, device, p, compile_=True)
                name = f"(c)  protocol 15 IQL + 5 BC, {p}, compiled"
            else:
                step, kk, fl = fused_stack(data, device, k, p, compile_=True)
                name = f"(b)  fused, {p}, compiled" if k == 1 else f"(c)  K={k} stacked, {p}, compiled"
            for _ in range(3):
                step()
            sync(device)
            compile_notes.append(f"{name.strip()}: {time.perf_counter() - t:.0f} s")
            rows[name] = (step, kk, fl)
    for step, _, _ in rows.values():  # warm-up (allocator, oneDNN kernels, compiled graphs)
        for _ in range(3):
            step()
    cpu0 = cpu_times()
    ceiling = matmul_ceiling(device)
    rates = {name: [] for name in rows}
    for _ in range(o["rounds"]):
        for name, (step, _, _) in rows.items():
            rates[name].append(timed(step, device, o["seconds"]))
    share = steal_share(cpu0, cpu_times())
    base = None
    print(f"\n{'update':<44} {'updates/s':>10} {'x (a)':>7} {'GFLOP/upd':>10} {'GFLOP/s':>8}")
    for name, (_step, k, fl) in rows.items():
        steps_s = statistics.median(rates[name])
        ups = steps_s * k
        base = ups if base is None else base
        gf = fl * steps_s / 1e9
        print(f"{name:<44} {ups:>10.1f} {ups / base:>7.2f} {fl / k / 1e9:>10.3f} {gf:>8.1f}")
    if device.type == "cpu":
        d_rate, d_note = d3rlpy_iql(data, o["d3rlpy_steps"])
        if d_rate is None:
            print(f"(d)  d3rlpy IQL: skipped -- {d_note}")
        else:
            print(f"{'(d)  d3rlpy IQL':<44} {d_rate:>10.1f} {d_rate / base:>7.2f}   ({d_note})")
    print(
        "\nmatmul ceiling (best of 5 x 0.3 s): "
        + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in ceiling.items())
    )
    if share is not None:
        print(f"CPU time the hypervisor stole while timing: {100 * share:.1f}% (shared host; 0 on a quiet one)")
    if compile_notes:
        print("torch.compile build time (three loss phases + 3 steps): " + "; ".join(compile_notes))
    spread = {n: (min(r), max(r)) for n, r in rates.items()}
    worst = max(spread, key=lambda n: spread[n][1] / max(spread[n][0], 1e-9))
    lo, hi = spread[worst]
    print(
        f"round-to-round spread: worst row {worst.strip()} "
        f"{lo * rows[worst][1]:.1f}..{hi * rows[worst][1]:.1f}"
        " updates/s (machine load)"
    )
    full = 6_000_000
    agg = {n: statistics.median(rates[n]) * rows[n][1] for n in rows if n.startswith("(c)  protocol")}
    if agg:
        name = max(agg, key=agg.get)
        ups = agg[name]
        print(
            f"full-preset extrapolation (4 methods x 5 seeds x 300k = 6M updates) at {name.strip()}: "
            f"{full / ups / 3600:.1f} h"
        )
    floor_analysis(rows, rates, base, ceiling)
    return rates


def floor_analysis(rows, rates, base, ceiling):
    """Print, for every target of the fast-training issue, what it needs against what bounds it.

    For a row with F FLOPs per update and a measured time T per update, F / ceiling is the time the
    matmuls alone would take at the best matmul rate measured in this run; T - F / ceiling is the rest
    (elementwise ops, Adam, sampling, autograd bookkeeping, Python).  A target of X updates/s needs
    X * F FLOP/s: above the ceiling it cannot be met by any schedule of these matmuls.
    """
    def ceil_of(name):
        p = "bf16" if "bf16" in name else "fp32"
        vals = [v for k, v in ceiling.items() if k.startswith(p)]
        return max(vals) if vals else None

    def rate(name):
        return statistics.median(rates[name]) * rows[name][1]

    def best(prefix, prec):
        cands = [n for n in rows if n.startswith(prefix) and prec in n]
        return max(cands, key=rate) if cands else None

    targets = [("(b) fp32 >= 2x (a)", best("(b)", "fp32"), 2.0),
               ("(b) bf16 >= 4x (a)", best("(b)", "bf16"), 4.0),
               ("(c) 20 runs bf16 >= 10x (a)", best("(c)  protocol", "bf16"), 10.0)]
    print("\nfloor analysis (per update: T measured, M = matmul FLOPs / ceiling, T - M = everything else)")
    print(f"{'target':<28} {'row':<42} {'needs upd/s':>11} {'has':>7} {'needs GFLOP/s':>13} "
          f"{'ceiling':>8} {'T ms':>7} {'M ms':>6} {'T-M ms':>7}")
    for label, name, factor in targets:
        if name is None:
            print(f"{label:<28} (row not measured)")
            continue
        _step, k, fl = rows[name]
        f_upd = fl / k
        need = factor * base
        c = ceil_of(name)
        t_ms = 1e3 / rate(name)
        m_ms = 1e3 * f_upd / (c * 1e9) if c else float("nan")
        print(f"{label:<28} {name.strip():<42} {need:>11.1f} {rate(name):>7.1f} {need * f_upd / 1e9:>13.1f} "
              f"{c or float('nan'):>8.0f} {t_ms:>7.2f} {m_ms:>6.2f} {t_ms - m_ms:>7.2f}")
    name = best("(c)  protocol", "bf16") or best("(c)  protocol", "fp32")
    if name is not None:
        f_upd = rows[name][2] / rows[name][1]
        need = 6_000_000 / 5400
        c = ceil_of(name)
        print(f"full preset in 1.5 h: 6M updates need {need:.0f} updates/s = {need * f_upd / 1e9:.0f} GFLOP/s "
              f"({100 * need * f_upd / (c * 1e9):.0f}% of the {c:.0f} GFLOP/s matmul ceiling); "
              f"best measured {name.strip()}: {rate(name):.0f} updates/s = {rate(name) * f_upd / 1e9:.0f} GFLOP/s")


if __name__ == "__main__":
    main()
