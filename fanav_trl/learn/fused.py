"""Fast IQL / BC updates: one fused update for K runs stacked side by side (K = 1 is a single run).

The reference update (:class:`fanav_trl.learn.training.ReferenceEngine`) goes through TensorDicts, the
:class:`~fanav_trl.learn.buffers.RatioReplayBuffer` machinery, TorchRL's vmap'd twin Q and three
plain Adam optimizers. This module computes the same Algorithm-1 step on raw tensors:

* every network is a stack of ``G`` MLPs whose layers run as one batched matmul on ``[G, B, in]``
  (``G = K`` for V and the actor, ``G = K * n_q`` for the twin Q), so K runs of any of the IQL
  methods (or K BC runs) cost one set of batched matmuls;
* gradients are written out by hand (:func:`mlp_backward` and the three loss phases), not taken by
  autograd: each phase is one pure function from parameters and batch to losses and gradients, with
  no autograd graph, no saved-tensor bookkeeping and no dtype round trips; the tests check it against
  the TorchRL/autograd reference update on the same batches;
* each network pass happens once per step: target twin Q on the critic batch (V loss), V on the
  critic batch (V loss, with grad), **one** V forward after the V step on ``cat(s', s_actor)``
  (the TD target of the Q loss and the actor's baseline), the online twin Q (Q loss, with grad), the
  actor on its batch, the soft-updated target twin Q on the actor batch (advantage weights);
* the TanhNormal pre-image ``u = atanh((a - mid) / half)`` and the log-det term of each dataset
  action are computed once when the data is loaded (they depend on data only), so the actor's
  log-likelihood is a Normal log-density of ``u``;
* Adam is ``torch.optim.Adam(fused=True)`` (``foreach`` where fused is unavailable) on the stacked
  parameters: Adam is element-wise, so one optimizer over ``[K, ...]`` tensors is exactly K
  independent optimizers (after the first step its fused kernel is called directly on the
  optimizer's own state); target nets are updated with ``torch._foreach_lerp_``;
* no host synchronisation inside a step: the losses stay on the device, non-finite losses set a
  device-side "first bad step" per loss that the caller reads every N steps;
* on glibc, :func:`retain_freed_memory` (the recipes call it) keeps the step's freed MB-sized tensors
  in the heap, so a step does not page-fault them in again;
* batches are drawn by :class:`StackedSampler` straight from one flat row storage with
  ``torch.rand`` on one generator per run (same ratio semantics as ``RatioReplayBuffer``: per batch
  ``floor(rho B) + Bernoulli(frac)`` collision rows, exp rows first, ``is_exp`` from the source).

``precision="bf16"`` runs the matmuls in bfloat16 (inputs and weights cast per pass, float32
accumulation; master weights, biases, optimizer state, losses and targets stay float32), except the
thin first/last layers of small stacks on a CPU (:func:`layer_dtypes`); :func:`check_precision`
refuses it on a CPU without AVX512-BF16 / AMX-BF16.

``compile=True`` wraps the three loss phases in ``torch.compile`` (eager fallback with a warning if
compilation fails): inductor fuses each layer's bias add, ReLU and cast to the next layer's dtype, and
the gradient-side masks, casts and bias sums, into a few C++ loops around the batched matmuls.
Compile is off by default in ``TrainConfig``: building the graphs takes 15-30 s on this 2-core
machine and gives 1.2-1.8x (most for bf16 stacks; see ``bench/train_throughput.py``), so
``recipes/train.py`` turns it on for runs of >= 20k steps and the ``session`` / ``full`` comparison
presets set it.

With ``K`` runs stacked, run ``k``'s slice of every parameter, gradient and Adam moment is exactly what
a separate run would hold (the summed loss has block-diagonal gradients; Adam is element-wise), so
one stacked update equals K separate updates on the same batches to float tolerance (matmul blocking
may differ). Different IQL methods share a stack (their batches' collision shares and actor masks
are per run); BC runs form their own stack (no critics).

Examples:
    >>> import torch
    >>> from fanav_trl.learn.fused import StackedIQL, StackedSampler, FusedData
    >>> from fanav_trl.learn.run import Run, TrainConfig, synthetic_rows
    >>> data = {"exp": synthetic_rows(20, "exp"), "col": synthetic_rows(5, "col", seed=1)}
    >>> small = dict(hidden=(32, 32), batch_size=16, ratio=0.1)
    >>> cfgs = [TrainConfig(method="iql_ca", seed=s, **small) for s in (0, 1)]
    >>> runs = [Run(c, data, torch.device("cpu")) for c in cfgs]
    >>> engine = StackedIQL.from_runs(runs)
    >>> store = FusedData.from_run(runs[0])
    >>> sampler = StackedSampler.from_runs(runs, store)
    >>> mix, act = sampler.sample()
    >>> out = engine.step(mix, act)
    >>> out["loss_qvalue"].shape              # one loss per run
    torch.Size([2])
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from fanav_trl.keys import ACTION, IS_EXP, NEXT_OBSERVATION, NEXT_REWARD, NEXT_TERMINATED, OBSERVATION
from fanav_trl.learn.methods import METHODS

__all__ = [
    "PRECISIONS",
    "bf16_supported",
    "check_precision",
    "Batch",
    "FusedData",
    "StackedSampler",
    "StackedIQL",
    "mlp_flops",
    "retain_freed_memory",
]

PRECISIONS = ("fp32", "bf16")
MAX_WEIGHT = 100.0  # advantage-weight clamp of IQLLoss
DENORMAL_FLUSH_EVERY = 100  # steps between zeroing Adam moments that decayed into float32's denormal range


# ------------------------------------------------------------------------------------------ precision


def _cpu_flags() -> set[str]:
    p = Path("/proc/cpuinfo")
    if not p.is_file():
        return set()
    for line in p.read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def bf16_supported(device: str | torch.device = "cpu") -> tuple[bool, str]:
    """Whether bfloat16 matmuls run natively on ``device``, and what was checked (for messages)."""
    device = torch.device(device)
    if device.type == "cuda":
        ok = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        return ok, f"torch.cuda.is_bf16_supported() is {ok}"
    flags = _cpu_flags()
    if flags:
        found = sorted(flags & {"avx512_bf16", "amx_bf16"})
        return bool(found), f"CPU flags {found or 'without avx512_bf16/amx_bf16'}"
    try:  # no /proc/cpuinfo (not Linux): ask oneDNN
        ok = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        ok = False
    return ok, f"oneDNN bf16 support is {ok}"


def check_precision(precision: str, device: str | torch.device = "cpu") -> torch.dtype | None:
    """The low-precision matmul dtype for ``precision`` ("fp32" -> None, "bf16" -> bfloat16), or a one-line error."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is not supported; use one of {', '.join(PRECISIONS)}")
    if precision == "fp32":
        return None
    ok, why = bf16_supported(device)
    if not ok:
        raise RuntimeError(
            f"precision='bf16' needs native bfloat16 on {torch.device(device)} ({why}); use precision='fp32'"
        )
    return torch.bfloat16


def retain_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Ask glibc's ``malloc`` to keep freed CPU blocks for reuse instead of handing them back to the OS.

    Every fused step allocates and frees the same few-MB activation and gradient tensors. glibc serves
    blocks above its mmap threshold with fresh ``mmap`` pages and trims the heap top after large
    frees, so each step page-faults (and the kernel zeroes) those megabytes again: in the 20-run
    protocol stacks that was ~4k minor faults (16 MB) per step, and keeping the blocks made the step
    ~15% faster (``bench/train_profile.py retain=0`` vs ``retain=1``). Raising both thresholds (``mallopt``) keeps
    the blocks in the heap. A process-wide setting, like ``torch.set_flush_denormal``: the recipes call
    it first thing. Returns False (and changes nothing) where the C library is not glibc.
    """
    import ctypes
    import platform

    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    ok_mmap = libc.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold))
    ok_trim = libc.mallopt(M_TRIM_THRESHOLD, int(trim_threshold))
    return bool(ok_mmap and ok_trim)


# ------------------------------------------------------------------------------------------ networks


THIN = 64  # a layer with fewer inputs or outputs than this is "thin" (see layer_dtypes)
LOWP_MIN_NETS = 8  # on a CPU, thin layers run in bf16 only for stacks of at least this many nets


def layer_dtypes(params: Sequence[Tensor], lowp: torch.dtype | None, device: torch.device) -> list:
    """The matmul dtype of each layer of a stacked MLP (``None`` = float32).

    With ``lowp`` (bf16), every layer runs in it on a GPU. On a CPU a bf16 ``bmm`` costs ~45-55 us per call
    whatever its size (oneDNN), against ~8-26 us for a float32 ``bmm`` of a thin layer (36-42 inputs,
    or 1-4 outputs) of one or two nets, so thin layers of small stacks stay float32 and only the
    hidden x hidden layers (and every layer of a stack of >= 8 nets) run in bf16.
    """
    ws = params[::2]
    if lowp is None:
        return [None] * len(ws)
    G = ws[0].shape[0]
    if device.type != "cpu" or G >= LOWP_MIN_NETS:
        return [lowp] * len(ws)
    return [lowp if min(w.shape[1], w.shape[2]) >= THIN else None for w in ws]


def mlp_forward(params: Sequence[Tensor], dtypes: Sequence, x: Tensor, keep: bool = False):
    """Stacked ReLU MLP ``params = [W0, b0, W1, b1, ...]`` (``W [G, in, out]``, ``b [G, 1, out]``) on ``x [G, R, in]``.

    Layer ``i`` multiplies in ``dtypes[i]`` (``None`` = float32); the output is float32. With ``keep``,
    returns ``(out, saved)`` where ``saved`` holds each layer's (input, weight) in its matmul dtype for
    :func:`mlp_backward`; else ``(out, None)``. Eagerly a layer is one ``baddbmm`` in its dtype (bias
    rounded to it, as autocast does) and an in-place ReLU; under ``torch.compile`` it is ``bmm`` plus a
    float32 bias, which inductor fuses with the ReLU and the cast to the next layer's dtype.
    """
    n = len(params) // 2
    saved = [] if keep else None
    fuse = torch.compiler.is_compiling()
    for i in range(n):
        W, b, dt = params[2 * i], params[2 * i + 1], dtypes[i]
        x, W = x.to(dt or torch.float32), W.to(dt or torch.float32)  # no-ops for float32
        if keep:
            saved.append((x, W))
        if fuse:
            x = torch.bmm(x, W) + b  # a bf16 product plus the float32 bias is float32
        else:
            x = torch.baddbmm(b if dt is None else b.to(dt), x, W)
        if i < n - 1:
            x = torch.relu_(x)
    return x.float(), saved


def mlp_backward(saved, g: Tensor) -> list[Tensor]:
    """Float32 gradients ``[dW0, db0, dW1, db1, ...]`` of ``sum(g * out)`` for a :func:`mlp_forward` pass.

    ``g = dL/d out`` (float32). ReLU's derivative is read off the next layer's saved input (``> 0``, as
    autograd's ``threshold_backward`` does); the first layer's input gradient is not computed.
    """
    n = len(saved)
    grads: list[Tensor] = [None] * (2 * n)  # type: ignore[list-item]
    for i in reversed(range(n)):
        x, W = saved[i]
        gi = g.to(W.dtype)
        grads[2 * i] = torch.bmm(x.transpose(1, 2), gi).float()
        grads[2 * i + 1] = g.sum(1, keepdim=True, dtype=torch.float32)
        if i:
            g = torch.ops.aten.threshold_backward(torch.bmm(gi, W.transpose(1, 2)), x, 0)
    return grads


def mlp_flops(widths: Sequence[int], rows: int, backward: bool = False, input_grad: bool = False) -> int:
    """Matmul FLOPs (2 per multiply-add) of one MLP pass over ``rows`` rows; layer widths incl. in/out.

    ``backward`` adds the weight gradients (same count as the forward) and the input gradients of
    every layer but the first (``input_grad`` adds the first layer's too).
    """
    macs = [widths[i] * widths[i + 1] for i in range(len(widths) - 1)]
    fwd = 2 * rows * sum(macs)
    if not backward:
        return fwd
    bwd_in = 2 * rows * (sum(macs) if input_grad else sum(macs[1:]))
    return 2 * fwd + bwd_in


def _flat(tdp) -> list[Tensor]:
    return list(tdp.flatten_keys().values())


def _stack_linear(per_run: Sequence[Sequence[Tensor]], n_nets: int | None) -> list[Tensor]:
    """Run-wise nn.Linear tensors (W [out, in], b [out], or [n_q, ...] when stacked) -> stacked layout.

    Output ``W [G, in, out]``, ``b [G, 1, out]`` with ``G = K`` (``n_nets`` None) or ``K * n_q``.
    """
    out = []
    for j in range(len(per_run[0])):
        ts = [p[j].detach() for p in per_run]
        t = torch.stack(ts, 0)  # [K, (n_q,) ...]
        if n_nets is not None:
            t = t.reshape(t.shape[0] * n_nets, *t.shape[2:])
        if j % 2 == 0:  # weight [G, out, in] -> [G, in, out]
            t = t.transpose(1, 2)
        else:
            t = t.unsqueeze(1)
        out.append(t.contiguous().clone())
    return out


def _unstack_linear(stacked: Sequence[Tensor], k: int, n_nets: int | None) -> list[Tensor]:
    """Run ``k``'s tensors back in nn.Linear layout (inverse of :func:`_stack_linear`)."""
    out = []
    for j, t in enumerate(stacked):
        if n_nets is not None:
            t = t.reshape(-1, n_nets, *t.shape[1:])[k]  # [n_q, ...]
            t = t.transpose(-1, -2) if j % 2 == 0 else t.squeeze(-2)
        else:
            t = t[k]
            t = t.transpose(0, 1) if j % 2 == 0 else t.squeeze(0)
        out.append(t)
    return out


def _adam(params: list[Tensor], lr: float) -> torch.optim.Optimizer:
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


# ------------------------------------------------------------------------------------------ data


@dataclass
class Batch:
    """One stacked batch, ``[K, B, ...]`` per field (views into one gathered ``[K, B, F]`` tensor)."""

    sa: Tensor  # cat(observation, action) [K, B, D + A]
    obs: Tensor  # [K, B, D]
    u: Tensor  # TanhNormal pre-image of the (clamped) dataset action [K, B, A]
    logdet: Tensor  # sum of log|d a / d u| of that action [K, B]
    next_obs: Tensor  # [K, B, D]
    reward: Tensor  # scaled reward [K, B]
    not_term: Tensor  # 1 - terminated [K, B]
    is_exp: Tensor  # bool [K, B]


class FusedData:
    """All training rows (D_exp first, then D_col) in one float32 ``[N, F]`` tensor on ``device``.

    Row layout: ``observation (D) | action (A) | u (A) | logdet (1) | next observation (D) | reward (1) |
    1 - terminated (1)``. Actions are clamped to ``[a_lo, a_hi]`` (the training margin inside the
    robot's bounds) and rewards multiplied by ``reward_scale`` once here, as the reference update does
    per batch; ``u = atanh((a - mid) / half)`` and ``logdet = sum(2 (log 2 - u - softplus(-2 u)) +
    log half)`` are the TanhNormal quantities of that action for bounds ``[low, high]``.
    """

    def __init__(self, exp, col, *, low, high, a_lo, a_hi, reward_scale: float = 1.0, device="cpu"):
        self.device = torch.device(device)
        parts = [exp] if col is None or col.shape[0] == 0 else [exp, col]
        obs = torch.cat([p.get(OBSERVATION) for p in parts], 0).float()
        act = torch.cat([p.get(ACTION) for p in parts], 0).float()
        nxt = torch.cat([p.get(NEXT_OBSERVATION) for p in parts], 0).float()
        rew = torch.cat([p.get(NEXT_REWARD).reshape(-1, 1) for p in parts], 0).float()
        term = torch.cat([p.get(NEXT_TERMINATED).reshape(-1, 1) for p in parts], 0)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        act = torch.clamp(
            act, torch.as_tensor(a_lo, dtype=torch.float32), torch.as_tensor(a_hi, dtype=torch.float32)
        )
        if reward_scale != 1.0:
            rew = rew * reward_scale
        mid, half = (high + low) / 2, (high - low) / 2
        lim = 1.0 - torch.finfo(torch.float32).resolution
        u = ((act - mid) / half).clamp(-lim, lim).atanh()
        ladj = 2.0 * (math.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u)) + torch.log(half).expand_as(
            u
        )
        self.obs_dim, self.act_dim = obs.shape[-1], act.shape[-1]
        self.n_exp = exp.shape[0]
        self.n_col = obs.shape[0] - self.n_exp
        self.rows = torch.cat([obs, act, u, ladj.sum(-1, keepdim=True), nxt, rew, 1.0 - term.float()], -1)
        self.rows = self.rows.contiguous().to(self.device)

    @classmethod
    def from_run(cls, run) -> FusedData:
        """The storage of a :class:`fanav_trl.learn.run.Run` (its exp rows and training col rows)."""
        cfg = run.cfg
        return cls(
            run.exp_td,
            run.col_td,
            low=cfg.action_low,
            high=cfg.action_high,
            a_lo=run.a_lo.cpu(),
            a_hi=run.a_hi.cpu(),
            reward_scale=cfg.reward_scale,
            device=run.device,
        )

    def batch(self, idx: Tensor, is_exp: Tensor) -> Batch:
        """Gather rows ``idx [K, B]`` (indices into ``rows``) into a :class:`Batch`."""
        K, B = idx.shape
        g = self.rows.index_select(0, idx.reshape(-1)).view(K, B, -1)
        return self._split(g, is_exp)

    def _split(self, g: Tensor, is_exp: Tensor) -> Batch:
        D, A = self.obs_dim, self.act_dim
        o = 0
        sa = g[..., : D + A]
        obs = g[..., :D]
        o = D + A
        u = g[..., o : o + A]
        logdet = g[..., o + A]
        o = o + A + 1
        nxt = g[..., o : o + D]
        return Batch(sa, obs, u, logdet, nxt, g[..., o + D], g[..., o + D + 1], is_exp)

    def from_tensordict(self, td, *, low, high) -> Batch:
        """A :class:`Batch` ``[1, B]`` from an already prepared TensorDict batch (tests, reference checks)."""
        one = FusedData(td, None, low=low, high=high, a_lo=-math.inf, a_hi=math.inf, device=self.device)
        is_exp = td.get(IS_EXP).reshape(1, -1).to(self.device)
        return one._split(one.rows.unsqueeze(0), is_exp)


def stack_batches(batches: Sequence[Batch]) -> Batch:
    """K single-run batches ``[1, B]`` -> one ``[K, B]`` batch (tests, reference checks)."""
    fields = Batch.__dataclass_fields__
    return Batch(**{f: torch.cat([getattr(b, f) for b in batches], 0) for f in fields})


class StackedSampler:
    """Index sampling for K runs from one :class:`FusedData`, one generator per run.

    Per run ``k`` and step, a critic batch (if ``rho_critic[k]`` is not None) and an actor batch (if
    ``rho_actor[k]`` is not None) of ``batch_size`` rows each: ``floor(rho B) + Bernoulli(frac)`` (or
    nearest-rounded) collision rows at the end, the rest D_exp rows, drawn uniformly with replacement.
    ``rho`` is a share in [0, 1] (``"natural"`` is resolved by the caller to ``n_col / (n_exp + n_col)``).
    All draws of run ``k`` come from ``torch.Generator().manual_seed(seeds[k])``.
    """

    def __init__(
        self, store: FusedData, rho_critic, rho_actor, batch_size: int, seeds, rounding="stochastic"
    ):
        self.store, self.B = store, int(batch_size)
        self.K = len(seeds)
        if len(rho_critic) != self.K or len(rho_actor) != self.K:
            raise ValueError("rho_critic, rho_actor and seeds must have one entry per run")
        if rounding not in ("stochastic", "nearest"):
            raise ValueError(f"rounding must be 'stochastic' or 'nearest' (got {rounding!r})")
        for name, rhos in (("critic", rho_critic), ("actor", rho_actor)):
            if len({r is None for r in rhos}) > 1:
                raise ValueError(f"every run of a stack needs a {name} batch, or none does")
            for r in rhos:
                if r is not None and not (0.0 <= r <= 1.0):
                    raise ValueError(f"collision share {r} of a {name} batch is outside [0, 1]")
                if r is not None and r > 0 and store.n_col == 0:
                    raise ValueError(f"a {name} batch wants collision rows (rho={r}) but D_col is empty")
                if r is not None and r < 1 and store.n_exp == 0:
                    raise ValueError(f"a {name} batch wants exp rows (rho={r}) but D_exp is empty")
        dev = store.device
        self.parts = [name for name, r in (("critic", rho_critic), ("actor", rho_actor)) if r[0] is not None]
        self.seeds = [int(s) for s in seeds]
        self.gens = [torch.Generator(device=dev).manual_seed(s) for s in self.seeds]
        self.width = (2 * self.B + 1) * len(self.parts)
        self._u = torch.empty(self.K, self.width, dtype=torch.float64, device=dev)
        B = self.B
        self._pos = torch.arange(B, device=dev)
        self._lo, self._frac = {}, {}
        for name, rhos in (("critic", rho_critic), ("actor", rho_actor)):
            if rhos[0] is None:
                continue
            x = [r * B for r in rhos]
            if rounding == "nearest":
                lo = [math.floor(v + 0.5) for v in x]
                frac = [0.0] * self.K
            else:
                lo = [math.floor(v) for v in x]
                frac = [v - f for v, f in zip(x, lo)]
            self._lo[name] = torch.tensor(lo, dtype=torch.int64, device=dev)
            self._frac[name] = torch.tensor(frac, dtype=torch.float64, device=dev)
        self.last_col_count = torch.zeros(self.K, device=dev)

    @classmethod
    def from_runs(cls, runs, store: FusedData) -> StackedSampler:
        """Ratios and seeds of training ``Run`` objects (see :func:`run_ratios`)."""
        crit, act = zip(*(run_ratios(r.cfg, store.n_exp, store.n_col) for r in runs))
        return cls(
            store,
            list(crit),
            list(act),
            runs[0].cfg.batch_size,
            [r.cfg.seed * 1000 + 21 for r in runs],
            rounding=runs[0].cfg.rounding,
        )

    def _draw(self, name: str, u: Tensor) -> tuple[Tensor, Tensor]:
        B, n_exp, n_col = self.B, self.store.n_exp, max(self.store.n_col, 1)
        k_col = self._lo[name] + (u[:, 2 * B] < self._frac[name]).long()  # [K]
        is_exp = self._pos.unsqueeze(0) < (B - k_col).unsqueeze(1)  # [K, B]
        e = (u[:, :B] * max(n_exp, 1)).long().clamp_max(max(n_exp, 1) - 1)
        c = n_exp + (u[:, B : 2 * B] * n_col).long().clamp_max(n_col - 1)
        if name == "critic":
            self.last_col_count = k_col.float()
        return torch.where(is_exp, e, c), is_exp

    def sample(self) -> tuple[Batch | None, Batch | None]:
        """(critic batch, actor batch) for all K runs; ``None`` for a part the runs do not use."""
        for k, g in enumerate(self.gens):
            torch.rand(self.width, generator=g, dtype=torch.float64, out=self._u[k])
        out = {}
        w = 2 * self.B + 1
        for i, name in enumerate(self.parts):
            idx, is_exp = self._draw(name, self._u[:, i * w : (i + 1) * w])
            out[name] = self.store.batch(idx, is_exp)
        return out.get("critic"), out.get("actor")

    def state_dict(self) -> list[Tensor]:
        return [g.get_state() for g in self.gens]

    def load_state_dict(self, states: Sequence[Tensor]) -> None:
        if len(states) != self.K:
            raise ValueError(f"sampler state holds {len(states)} generators but the stack has {self.K} runs")
        for g, s in zip(self.gens, states):
            g.set_state(s)


def run_ratios(cfg, n_exp: int, n_col: int) -> tuple[float | None, float | None]:
    """(critic-batch, actor-batch) collision shares of a TrainConfig, as the reference ``Run`` samples."""
    natural = n_col / (n_exp + n_col) if n_exp + n_col else 0.0
    spec = METHODS[cfg.method]
    act = spec.actor_ratio()
    act = natural if act == "natural" else float(act)
    if not spec.has_critic:
        return None, act
    crit = spec.critic_ratio(cfg.ratio)
    crit = natural if crit == "natural" else float(crit)
    if cfg.actor_batch == "shared":
        return crit, None
    return crit, act


# ------------------------------------------------------------------------------------------ update


class StackedIQL:
    """K IQL runs (any of iql_ca / iql_so / iql_dm, same shapes) or K BC runs, updated together.

    Holds, per network, stacked float32 master parameters, the twin-Q targets and one fused Adam per
    network (the V, Q and actor optimizers of every run at once). :meth:`step` is Algorithm 1 for all
    runs on given batches (see the module doc); :meth:`write_back` copies run ``k`` into its TorchRL
    loss module, :meth:`state_dict`/:meth:`load_run_state` carry run ``k``'s optimizer state.

    Args:
        actor_params / value_params / q_params / target_q_params: per run, the flat lists of the
            TorchRL modules' nn.Linear tensors (``loss.actor_network_params`` etc., Q stacked ``[n_q, ...]``);
            ``value_params`` etc. are None for BC.
        mask_by_exp: per run, whether the actor imitates only ``is_exp`` rows (IQL-CA) or every row.
        scale_bias, scale_min, scale_lb: the actor's ``scale = max(softplus(x + bias) + min, lb)``.
    """

    def __init__(
        self,
        actor_params,
        value_params=None,
        q_params=None,
        target_q_params=None,
        *,
        mask_by_exp: Sequence[bool],
        scale_bias: float,
        scale_min: float,
        scale_lb: float,
        gamma: float = 0.99,
        expectile: float = 0.7,
        temperature: float = 1.0,
        tau: float = 0.005,
        lr: float = 3e-4,
        loss_function: str = "l2",
        precision: str = "fp32",
        compile: bool = False,
        device: str | torch.device = "cpu",
    ):
        self.device = torch.device(device)
        self.K = len(actor_params)
        self.critic = value_params is not None
        if loss_function != "l2":
            raise ValueError(
                f"the fused update implements loss_function='l2' only (got {loss_function!r}); "
                "use fused=False for other TD losses"
            )
        self.lowp_dtype = check_precision(precision, self.device)
        self.precision = precision
        self.gamma, self.expectile, self.beta = float(gamma), float(expectile), float(temperature)
        self.tau = 1.0 - (1.0 - float(tau))  # the weight SoftUpdate's lerp uses
        self.scale_bias, self.scale_min, self.scale_lb = float(scale_bias), float(scale_min), float(scale_lb)
        self.mask_by_exp = torch.tensor(list(mask_by_exp), dtype=torch.bool, device=self.device).unsqueeze(1)
        self.half_log_2pi = math.log(math.sqrt(2 * math.pi))

        def on_device(ts):  # plain tensors: the gradients are computed by hand (mlp_backward)
            return [t.to(self.device) for t in ts]

        lowp = self.lowp_dtype
        self.actor = on_device(_stack_linear(actor_params, None))
        self.opt = {"actor": _adam(self.actor, lr)}
        self.dtypes = {"actor": layer_dtypes(self.actor, lowp, self.device)}
        if self.critic:
            self.n_q = q_params[0][0].shape[0]
            self.value = on_device(_stack_linear(value_params, None))
            self.q = on_device(_stack_linear(q_params, self.n_q))
            self.q_target = on_device(_stack_linear(target_q_params, self.n_q))
            self.opt["value"] = _adam(self.value, lr)
            self.opt["qvalue"] = _adam(self.q, lr)
            self.dtypes["value"] = layer_dtypes(self.value, lowp, self.device)
            self.dtypes["q"] = layer_dtypes(self.q, lowp, self.device)
        self._fast_adam: dict[str, tuple] = {}
        self.first_bad = {
            n: torch.zeros(self.K, dtype=torch.int64, device=self.device)
            for n in (("loss_value", "loss_qvalue", "loss_actor") if self.critic else ("loss_actor",))
        }
        self.step_count = torch.zeros((), dtype=torch.int64, device=self.device)
        self._phases = self._eager_phases()
        self.compiled = False
        if compile:
            self._compile()

    # ---------------------------------------------------------------- construction from Run objects
    @classmethod
    def from_runs(cls, runs, *, precision: str | None = None, compile: bool | None = None) -> StackedIQL:
        """An engine over the networks of training ``Run`` objects (same sizes and hyperparameters)."""
        cfg = runs[0].cfg
        specs = [METHODS[r.cfg.method] for r in runs]
        crit = [sp.has_critic for sp in specs]
        if len(set(crit)) > 1:
            raise ValueError(
                "BC and IQL runs cannot share a stack (BC has no critics); stack them separately"
            )
        ext = _scale_mapping(runs[0].actor)
        kw = {}
        if crit[0]:
            kw = dict(
                value_params=[_flat(r.loss.value_network_params) for r in runs],
                q_params=[_flat(r.loss.qvalue_network_params) for r in runs],
                target_q_params=[_flat(r.loss.target_qvalue_network_params) for r in runs],
            )
        return cls(
            [_flat(r.loss.actor_network_params) for r in runs],
            **kw,
            mask_by_exp=[sp.actor_mask == "exp" for sp in specs],
            **ext,
            gamma=cfg.gamma,
            expectile=cfg.expectile,
            temperature=cfg.temperature,
            tau=cfg.tau,
            lr=cfg.lr,
            loss_function=cfg.loss_function,
            precision=getattr(cfg, "precision", "fp32") if precision is None else precision,
            compile=getattr(cfg, "compile", False) if compile is None else compile,
            device=runs[0].device,
        )

    def _pairs(self, loss) -> list:
        """(stacked network, the loss module's matching params, twin count) for every network."""
        pairs = [(self.actor, loss.actor_network_params, None)]
        if self.critic:
            pairs += [
                (self.value, loss.value_network_params, None),
                (self.q, loss.qvalue_network_params, self.n_q),
                (self.q_target, loss.target_qvalue_network_params, self.n_q),
            ]
        return pairs

    def write_back(self, k: int, loss) -> None:
        """Copy run ``k``'s parameters (and target Q) into its TorchRL loss module, in place."""
        with torch.no_grad():
            for stacked, tdp, n in self._pairs(loss):
                for dst, src in zip(_flat(tdp), _unstack_linear(stacked, k, n)):
                    dst.data.copy_(src)

    def state_dict(self, k: int) -> dict:
        """Run ``k``'s optimizer state in the fused layout (plain tensors)."""
        out = {}
        for name, opt in self.opt.items():
            params = opt.param_groups[0]["params"]
            st = [opt.state.get(p, {}) for p in params]
            if not st[0]:
                out[name] = None
                continue
            G = params[0].shape[0]
            per = G // self.K
            out[name] = {
                "step": st[0]["step"].detach().cpu().clone(),
                "exp_avg": [s["exp_avg"][k * per : (k + 1) * per].detach().cpu().clone() for s in st],
                "exp_avg_sq": [s["exp_avg_sq"][k * per : (k + 1) * per].detach().cpu().clone() for s in st],
            }
        return out

    def load_run_state(self, k: int, sd: dict) -> None:
        """Restore run ``k``'s optimizer state from :meth:`state_dict` (parameters come via the loss)."""
        for name, opt in self.opt.items():
            src = sd.get(name)
            if src is None:
                continue
            self._fast_adam.pop(name, None)  # rebuilt from the optimizer state at the next step
            params = opt.param_groups[0]["params"]
            per = params[0].shape[0] // self.K
            for p, m, v in zip(params, src["exp_avg"], src["exp_avg_sq"]):
                st = opt.state[p]
                if not st:
                    st["step"] = src["step"].clone().to(device=p.device, dtype=torch.float32)
                    st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                elif not torch.equal(st["step"], src["step"].to(st["step"].dtype)):
                    raise ValueError("runs of one stack must resume from the same step")
                st["exp_avg"][k * per : (k + 1) * per].copy_(m)
                st["exp_avg_sq"][k * per : (k + 1) * per].copy_(v)

    def load_params(self, k: int, loss) -> None:
        """Copy run ``k``'s parameters from its TorchRL loss module into the stack (inverse of write_back)."""
        with torch.no_grad():
            for stacked, tdp, n in self._pairs(loss):
                for dst, src in zip(_unstack_linear(stacked, k, n), _flat(tdp)):
                    dst.copy_(src)

    # ---------------------------------------------------------------- the loss phases (pure functions)
    def _q_in(self, sa: Tensor) -> Tensor:
        K, B, F = sa.shape
        return sa.unsqueeze(1).expand(K, self.n_q, B, F).reshape(K * self.n_q, B, F)

    def _min_q(self, q_params, sa: Tensor) -> Tensor:
        K, B = sa.shape[:2]
        out, _ = mlp_forward(q_params, self.dtypes["q"], self._q_in(sa))
        return out.view(K, self.n_q, B).amin(1)

    def _value_phase(self, value, q_target, sa, obs):
        """Expectile regression of V(s) toward min_j Q_target_j(s, a): (loss [K], V gradients)."""
        K, B = obs.shape[:2]
        tq = self._min_q(q_target, sa)
        v, saved = mlp_forward(value, self.dtypes["value"], obs, keep=True)
        diff = tq - v.view(K, B)
        w = torch.where(diff > 0, self.expectile, 1.0 - self.expectile)
        loss = (w * diff.square()).mean(-1)
        g = (-2.0 / B) * w * diff  # d loss / d v
        return loss, mlp_backward(saved, g.unsqueeze(-1))

    def _qvalue_phase(self, value, q, sa, obs_after_v, reward, not_term):
        """TD(0) to r + gamma (1 - term) V(s') for each Q net, summed over nets: (loss [K], V on the
        actor rows [K, B_actor], Q gradients). ``obs_after_v = cat(s', s_actor)`` goes through V once."""
        K, B = sa.shape[:2]
        v_all, _ = mlp_forward(value, self.dtypes["value"], obs_after_v)
        v_all = v_all.view(K, -1)  # V(s') then V(s_actor)
        qv, saved = mlp_forward(q, self.dtypes["q"], self._q_in(sa), keep=True)
        target = reward + self.gamma * not_term * v_all[:, :B]
        err = qv.view(K, self.n_q, B) - target.unsqueeze(1)
        loss = err.square().mean(-1).sum(1)
        g = (2.0 / B) * err  # d loss / d q_j
        return loss, v_all[:, B:], mlp_backward(saved, g.reshape(K * self.n_q, B, 1))

    def _actor_phase(self, actor, q_target, sa, obs, u, logdet, mask, v_actor):
        """Advantage-weighted (IQL) or plain (BC) negative log-likelihood, masked mean per run:
        (loss [K], mean -log pi over all rows [K], actor gradients)."""
        K, B = obs.shape[:2]
        out, saved = mlp_forward(actor, self.dtypes["actor"], obs, keep=True)
        A = u.shape[-1]
        loc, raw = out[..., :A], out[..., A:]
        pre = raw + self.scale_bias
        s0 = torch.nn.functional.softplus(pre) + self.scale_min
        scale = s0.clamp_min(self.scale_lb)
        z = (u - loc) / scale
        log_prob = (-0.5 * z.square() - scale.log() - self.half_log_2pi).sum(-1) - logdet
        m = mask.to(log_prob.dtype)
        denom = m.sum(-1, keepdim=True).clamp_min(torch.finfo(log_prob.dtype).tiny)
        if v_actor is None:
            wm = m
        else:
            tq = self._min_q(q_target, sa)
            wm = torch.exp((tq - v_actor) * self.beta).clamp_max(MAX_WEIGHT) * m
        loss = -(wm * log_prob).sum(-1) / denom.squeeze(-1)
        # d loss / d log_prob = -wm / denom; then through z = (u - loc) / scale and the scale mapping
        c = (wm / denom).unsqueeze(-1)
        d_loc = -c * z / scale
        d_scale = -c * (z.square() - 1.0) / scale
        d_raw = torch.where(s0 >= self.scale_lb, d_scale * torch.sigmoid(pre), 0.0)
        grads = mlp_backward(saved, torch.cat([d_loc, d_raw], -1))
        return loss, -log_prob.mean(-1), grads

    def _eager_phases(self) -> dict:
        return {"value": self._value_phase, "qvalue": self._qvalue_phase, "actor": self._actor_phase}

    def _compile(self) -> None:
        try:
            self._phases = {k: torch.compile(f, dynamic=False) for k, f in self._phases.items()}
            self.compiled = True
        except Exception as err:  # noqa: BLE001 -- any backend failure falls back to eager
            warnings.warn(f"torch.compile unavailable ({err}); the fused update runs eagerly", stacklevel=2)

    def _run_phase(self, name, *args):
        try:
            return self._phases[name](*args)
        except Exception as err:  # noqa: BLE001
            if not self.compiled:
                raise
            warnings.warn(
                f"torch.compile failed ({type(err).__name__}: {err}); falling back to eager", stacklevel=2
            )
            self._phases = self._eager_phases()
            self.compiled = False
            return self._phases[name](*args)

    def _track(self, name: str, loss: Tensor) -> None:
        fb = self.first_bad[name]
        fb.copy_(torch.where((fb == 0) & ~torch.isfinite(loss), self.step_count, fb))

    def _adam_step(self, name: str, grads: list[Tensor]) -> None:
        """One Adam step of network ``name`` with the given gradients (summed over runs: block-diagonal).

        The first step goes through ``torch.optim.Adam.step`` (it creates the state); later ones call
        the same fused kernel directly on that state, skipping the optimizer's per-call Python work.
        """
        opt = self.opt[name]
        fast = self._fast_adam.get(name)
        if fast is not None:
            params, exp_avg, exp_avg_sq, steps, hp = fast
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(params, grads, exp_avg, exp_avg_sq, [], steps, **hp)
            return
        params = opt.param_groups[0]["params"]
        for p, g in zip(params, grads):
            p.grad = g
        opt.step()
        for p in params:
            p.grad = None
        group = opt.param_groups[0]
        if group.get("fused") and not group["amsgrad"] and not group["weight_decay"] and not group["maximize"]:
            st = [opt.state[p] for p in params]
            hp = dict(
                amsgrad=False,
                lr=group["lr"],
                beta1=group["betas"][0],
                beta2=group["betas"][1],
                weight_decay=0.0,
                eps=group["eps"],
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )
            self._fast_adam[name] = (
                params,
                [s["exp_avg"] for s in st],
                [s["exp_avg_sq"] for s in st],
                [s["step"] for s in st],
                hp,
            )

    # ---------------------------------------------------------------- one Algorithm-1 step
    def step(self, mix: Batch | None, act: Batch | None) -> dict[str, Tensor]:
        """V step, Q step, soft target update, actor step (``act=None``: the actor uses ``mix``).

        Returns per-run losses ``[K]`` (device tensors; nothing is synchronised)."""
        self.step_count += 1
        out: dict[str, Tensor] = {}
        if act is None:
            act = mix
        v_actor = None
        if self.critic:
            lv, gv = self._run_phase("value", self.value, self.q_target, mix.sa, mix.obs)
            self._adam_step("value", gv)
            both = torch.cat([mix.next_obs, act.obs], 1)
            lq, v_actor, gq = self._run_phase(
                "qvalue", self.value, self.q, mix.sa, both, mix.reward, mix.not_term
            )
            self._adam_step("qvalue", gq)
            torch._foreach_lerp_(self.q_target, self.q, self.tau)
            out["loss_value"], out["loss_qvalue"] = lv, lq
            self._track("loss_value", lv)
            self._track("loss_qvalue", lq)
        mask = act.is_exp | ~self.mask_by_exp
        la, ent, ga = self._run_phase(
            "actor",
            self.actor,
            self.q_target if self.critic else None,
            act.sa,
            act.obs,
            act.u,
            act.logdet,
            mask,
            v_actor,
        )
        self._adam_step("actor", ga)
        if self.device.type == "cpu" and int(self.step_count) % DENORMAL_FLUSH_EVERY == 0:
            self.flush_denormal_moments()
        self._track("loss_actor", la)
        out["loss_actor"] = la
        out["entropy"] = ent
        return out

    def flush_denormal_moments(self) -> None:
        """Set Adam moments below float32's smallest normal number to zero (every
        ``DENORMAL_FLUSH_EVERY`` steps on a CPU).

        Parameters whose gradient stays zero (weights behind dead ReLU units) have moments that decay
        by beta1 / beta2 per step into the denormal range, where x86 CPUs compute ~100x slower: a
        20k-step stack of 15 IQL runs held ~3% of its moments there, and with that share one fused
        Adam step takes ~10x as long (``bench/denormal_adam.py``). A moment that small moves its
        parameter by < 1e-30 lr, so zeroing it (what the CPU's flush-to-zero mode does) changes
        nothing else; ``torch.set_flush_denormal(True)`` reaches only threads started after it, which
        is why the recipes call it first thing and this runs as well.
        """
        tiny = torch.finfo(torch.float32).tiny
        with torch.no_grad():
            for opt in self.opt.values():
                for st in opt.state.values():
                    for key in ("exp_avg", "exp_avg_sq"):
                        t = st[key]
                        t.masked_fill_(t.abs() < tiny, 0.0)

    def check_finite(self) -> tuple[str, int, int] | None:
        """(loss name, run index, step) of the earliest non-finite loss so far, or None (one host sync)."""
        found = None
        for name, fb in self.first_bad.items():
            fb = fb.cpu()
            for k in range(self.K):
                s = int(fb[k])
                if s and (found is None or s < found[2]):
                    found = (name, k, s)
        return found

    # ---------------------------------------------------------------- work per step, for benchmarks
    def flops_per_step(self, batch_size: int) -> int:
        """Matmul FLOPs of one :meth:`step` for all K runs (forward, backward weight and input grads)."""
        aw = [self.actor[0].shape[1]] + [w.shape[2] for w in self.actor[::2]]
        f = self.K * mlp_flops(aw, batch_size, backward=True)
        if self.critic:
            vw = [self.value[0].shape[1]] + [w.shape[2] for w in self.value[::2]]
            qw = [self.q[0].shape[1]] + [w.shape[2] for w in self.q[::2]]
            nq = self.K * self.n_q
            f += nq * mlp_flops(qw, batch_size)  # target twin Q on the critic batch
            f += self.K * mlp_flops(vw, batch_size, backward=True)  # V step
            f += self.K * mlp_flops(vw, 2 * batch_size)  # V(s') and V(s_actor)
            f += nq * mlp_flops(qw, batch_size, backward=True)  # Q step
            f += nq * mlp_flops(qw, batch_size)  # target twin Q on the actor batch
        return f


def _scale_mapping(actor) -> dict:
    """The actor's NormalParamExtractor constants: scale = max(softplus(x + bias) + min, lb)."""
    from tensordict.nn.distributions import NormalParamExtractor

    for m in actor.modules():
        if isinstance(m, NormalParamExtractor):
            sm = m.scale_mapping
            bias, lo = getattr(sm, "bias", None), getattr(sm, "min_val", None)
            if bias is None or lo is None:
                break
            return {"scale_bias": float(bias), "scale_min": float(lo), "scale_lb": float(m.scale_lb)}
    raise ValueError(
        "the fused update needs an actor from fanav_trl.learn.models.make_actor (biased_softplus scale)"
    )
