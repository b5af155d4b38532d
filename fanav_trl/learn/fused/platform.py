"""What the fused update needs to know about the machine: CPU flags and native bfloat16
(:func:`bf16_supported`, :func:`check_precision`), glibc's allocator (:func:`retain_freed_memory`) and
Adam moments in float32's denormal range (:func:`flush_denormals`)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch
from torch import Tensor

__all__ = [
    "PRECISIONS",
    "DENORMAL_FLUSH_EVERY",
    "cpu_flags",
    "bf16_supported",
    "check_precision",
    "retain_freed_memory",
    "flush_denormals",
]

PRECISIONS = ("fp32", "bf16")
DENORMAL_FLUSH_EVERY = 100  # steps between zeroing Adam moments that decayed into float32's denormal range


def cpu_flags() -> set[str]:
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
    flags = cpu_flags()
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
    frees, so each step page-faults (and the kernel zeroes) those megabytes again (measured by
    ``bench/train_profile.py retain=0`` vs ``retain=1``; docs/performance.md). Raising both thresholds
    (``mallopt``) keeps the blocks in the heap. A process-wide setting, like ``torch.set_flush_denormal``:
    the recipes call it first thing. Returns False (and changes nothing) where the C library is not glibc.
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


def flush_denormals(tensors: Iterable[Tensor]) -> None:
    """Set the entries of ``tensors`` below float32's smallest normal number to zero, in place."""
    tiny = torch.finfo(torch.float32).tiny
    with torch.no_grad():
        for t in tensors:
            t.masked_fill_(t.abs() < tiny, 0.0)
