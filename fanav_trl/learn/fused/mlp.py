"""Stacked MLP kernels: ``G`` ReLU MLPs of one shape as batched matmuls on ``[G, rows, in]``, their
hand-written backward, per-layer matmul dtypes for bf16, the layout conversion from/to TorchRL's
``nn.Linear`` parameters, and the matmul FLOP count (:func:`mlp_flops`, the one FLOP formula the
engine and the benchmarks use)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "THIN",
    "LOWP_MIN_NETS",
    "layer_dtypes",
    "mlp_forward",
    "mlp_backward",
    "mlp_flops",
    "flat_params",
    "stack_linear",
    "unstack_linear",
]


THIN = 64  # a layer with fewer inputs or outputs than this is "thin" (see layer_dtypes)
LOWP_MIN_NETS = 8  # on a CPU, thin layers run in bf16 only for stacks of at least this many nets


def layer_dtypes(params: Sequence[Tensor], lowp: torch.dtype | None, device: torch.device) -> list:
    """The matmul dtype of each layer of a stacked MLP (``None`` = float32).

    With ``lowp`` (bf16), every layer runs in it on a GPU. On a CPU a bf16 ``bmm`` (oneDNN) costs a fixed
    overhead per call whatever its size, several times a float32 ``bmm`` of a thin layer (36-42 inputs,
    or 1-4 outputs) of one or two nets (docs/performance.md), so thin layers of small stacks stay float32 and only the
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


def flat_params(tdp) -> list[Tensor]:
    return list(tdp.flatten_keys().values())


def stack_linear(per_run: Sequence[Sequence[Tensor]], n_nets: int | None) -> list[Tensor]:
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


def unstack_linear(stacked: Sequence[Tensor], k: int, n_nets: int | None) -> list[Tensor]:
    """Run ``k``'s tensors back in nn.Linear layout (inverse of :func:`stack_linear`)."""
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
