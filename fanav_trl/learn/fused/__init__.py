"""Fast IQL / BC updates: one fused update for K runs stacked side by side (K = 1 is a single run).

The reference update (:class:`fanav_trl.learn.training.ReferenceEngine`) goes through TensorDicts, the
:class:`~fanav_trl.learn.buffers.RatioReplayBuffer` machinery, TorchRL's vmap'd twin Q and three
plain Adam optimizers. This package computes the same Algorithm-1 step on raw tensors:

* :mod:`.platform` -- CPU flags and native bf16 (:func:`check_precision`), glibc's allocator
  (:func:`retain_freed_memory`), denormal Adam moments;
* :mod:`.mlp` -- the stacked-MLP kernels (forward, hand-written backward, per-layer dtypes), the
  layout conversion from/to TorchRL's ``nn.Linear`` parameters, and :func:`mlp_flops`, the one FLOP
  formula that :meth:`StackedIQL.flops_per_step` and ``bench/train_throughput.py`` use;
* :mod:`.sampler` -- the flat row storage (:class:`FusedData`) and the K-run index sampler
  (:class:`StackedSampler`);
* :mod:`.engine` -- the update itself (:class:`StackedIQL`; :class:`StackedFISOR`, :class:`StackedDWBC`).

How it works:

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

Why not ``torch.func.stack_module_state`` + ``vmap(grad(functional_call))``: that stacks the
parameters the same way, but each step still runs autograd (saved tensors, one ``grad`` transform
per loss, a nested vmap for the twin Q) around ``functional_call`` of ``nn.Module`` s, and it would
have to rebuild what the hand-written phases carry: per-layer matmul dtypes (bf16 hidden layers with
float32 master weights and thin float32 layers), a V forward shared by the TD target and the
actor's baseline, and plain tensor functions that ``torch.compile`` fuses around the batched matmuls.
``bench/train_throughput.py`` times that design on the same batches (row ``(e)``, float32, eager)
next to the fused stacks (rows ``(c)``); compare them in one run of it.

``precision="bf16"`` runs the matmuls in bfloat16 (inputs and weights cast per pass, float32
accumulation; master weights, biases, optimizer state, losses and targets stay float32), except the
thin first/last layers of small stacks on a CPU (:func:`layer_dtypes`); :func:`check_precision`
refuses it on a CPU without AVX512-BF16 / AMX-BF16.

``compile=True`` wraps the loss phases (IQL: three) in ``torch.compile`` (eager fallback with a warning if
compilation fails): inductor fuses each layer's bias add, ReLU and cast to the next layer's dtype, and
the gradient-side masks, casts and bias sums, into a few C++ loops around the batched matmuls.
Compile is off by default in ``TrainConfig``: building the graphs takes tens of seconds and pays
only over long runs (most for bf16 stacks; ``bench/train_throughput.py``, docs/performance.md), so
``recipes/train.py`` turns it on for runs of >= 20k steps and the ``session`` / ``full`` comparison
presets set it.

With ``K`` runs stacked, run ``k``'s slice of every parameter, gradient and Adam moment is exactly what
a separate run would hold (the summed loss has block-diagonal gradients; Adam is element-wise), so
one stacked update equals K separate updates on the same batches to float tolerance (matmul blocking
may differ). Different IQL methods share a stack (their batches' collision shares and actor masks
are per run); BC runs form their own stack (no critics), and so do FISOR-style runs
(:class:`StackedFISOR`: IQL's phases plus the feasibility critics ``V_h`` / twin ``Q_h`` and FISOR's
piecewise actor weights) and DWBC runs (:class:`StackedDWBC`: the discriminator and the weighted
BC actor); :meth:`StackedIQL.from_runs` builds the one the runs' ``MethodSpec.fused`` names. A
method whose loss has no phase set here (``MethodSpec.fused is None``, e.g. one registered from
outside) is refused by it; :func:`~fanav_trl.learn.training.train_stack` steps such runs with the
reference engine instead.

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


from fanav_trl.learn.fused import platform
from fanav_trl.learn.fused.engine import MAX_WEIGHT, StackedDWBC, StackedFISOR, StackedIQL
from fanav_trl.learn.fused.mlp import layer_dtypes, mlp_backward, mlp_flops, mlp_forward
from fanav_trl.learn.fused.platform import (
    DENORMAL_FLUSH_EVERY,
    PRECISIONS,
    bf16_supported,
    check_precision,
    cpu_flags,
    retain_freed_memory,
)
from fanav_trl.learn.fused.sampler import Batch, FusedData, StackedSampler, run_ratios, stack_batches

__all__ = [
    "PRECISIONS",
    "DENORMAL_FLUSH_EVERY",
    "MAX_WEIGHT",
    "platform",
    "cpu_flags",
    "bf16_supported",
    "check_precision",
    "retain_freed_memory",
    "Batch",
    "FusedData",
    "stack_batches",
    "StackedSampler",
    "run_ratios",
    "StackedIQL",
    "StackedFISOR",
    "StackedDWBC",
    "layer_dtypes",
    "mlp_forward",
    "mlp_backward",
    "mlp_flops",
]
