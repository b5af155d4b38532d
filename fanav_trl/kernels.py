"""The numeric kernels a process runs with, and the pin that makes a collection the same on any x86-64 CPU.

numpy, ATen (torch's element-wise kernels) and MKL (torch's float32 matmul) pick their kernels by the
CPU at run time.  On a CPU with AVX-512 some results round differently from a CPU with AVX2 only
(measured on an AMD EPYC with AVX-512: ATen's AVX-512 ``biased_softplus`` of the actor's scale, and
numpy 2.4's float64 ``exp``, ``log1p`` and ``arctan`` between its ``X86_V4`` and ``X86_V3`` kernels;
MKL gave the same GEMMs there, and is pinned in case another CPU makes it choose its AVX-512
branch).  A collection feeds each
step into the next, so one differing bit changes a trajectory from that step on and the dataset
with it: the same command, seeds and library versions gave 180,016 / 20,070 rows on an AVX-512 machine
and 180,019 / 20,009 on an AVX2 machine (``results/datasets/SEnv1_200k_rl/README.md``).

:data:`PIN` holds every library at its AVX2 level, which every x86-64 CPU of the last decade has:
numpy's ``X86_V3`` kernels, ATen's ``avx2`` kernels, MKL's AVX2 conditional-numerical-reproducibility
branch and AVX2 instructions, oneDNN at AVX2.  The variables are read when the libraries load, so a
process cannot pin itself after importing numpy or torch: :func:`reexec_pinned` re-executes the
running script with them set (``recipes/collect.py`` does, first thing), :func:`call_pinned` runs one
function in a fresh process under them (``recipes/compare.py``'s collection stage), and :func:`in_force` reports
what the loaded libraries actually use, which the collection records in its metadata and compares on
resume.  Set ``FANAV_PIN_KERNELS=0`` to collect with the CPU's own kernels.
"""

from __future__ import annotations

import os
import sys

__all__ = ["PIN", "call_pinned", "check_kernels", "differences", "in_force", "pinned", "reexec_pinned"]

#: environment that holds numpy, ATen, MKL and oneDNN at their AVX2 kernels (X86_V4 is numpy >= 2.3's
#: name for the AVX-512 group; the older names are listed too, and numpy ignores names it does not dispatch)
PIN = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR",
    "ATEN_CPU_CAPABILITY": "avx2",
    "MKL_CBWR": "AVX2",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
}
SWITCH = "FANAV_PIN_KERNELS"  # "0": do not pin


def pinned(environ=None) -> bool:
    """Whether ``environ`` (default ``os.environ``) holds every variable of :data:`PIN`."""
    env = os.environ if environ is None else environ
    return all(env.get(k) == v for k, v in PIN.items())


def reexec_pinned() -> None:
    """Re-execute this process's command line under :data:`PIN` unless it already runs under it (or
    ``FANAV_PIN_KERNELS=0``).  Call it before any work: nothing of the current process survives."""
    if os.environ.get(SWITCH, "1") == "0" or pinned():
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), {**os.environ, **PIN})


def call_pinned(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` in a fresh (spawned) process under :data:`PIN`, which imports numpy and torch
    anew; returns its value or raises its exception (``SystemExit`` included).  Runs ``fn`` here when this
    process is already pinned or ``FANAV_PIN_KERNELS=0``.  ``fn`` and its arguments must be picklable."""
    if os.environ.get(SWITCH, "1") == "0" or pinned():
        return fn(*args, **kwargs)
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    saved = {k: os.environ.get(k) for k in PIN}
    os.environ.update(PIN)  # the child's environment at spawn; this process's loaded libraries keep theirs
    try:
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            return pool.submit(fn, *args, **kwargs).result()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def in_force() -> dict:
    """The kernels the loaded numpy and torch use, as they report them (plus MKL's pin variables)."""
    import numpy as np
    import torch

    try:
        from numpy._core._multiarray_umath import __cpu_features__ as npf
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__ as npf
    avx512 = sorted(k for k in ("X86_V4", "AVX512_SKX", "AVX512_ICL", "AVX512_SPR") if npf.get(k))
    return {"numpy": np.__version__, "numpy_avx512": avx512,
            "aten": torch.backends.cpu.get_cpu_capability(),
            "mkl_cbwr": os.environ.get("MKL_CBWR", ""),
            "mkl_instructions": os.environ.get("MKL_ENABLE_INSTRUCTIONS", "")}


def differences(a: dict, b: dict) -> str:
    """The entries where two :func:`in_force` reports differ, as ``key (a != b)``, comma-separated."""
    return ", ".join(f"{k} ({a.get(k)!r} != {b.get(k)!r})" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k))


def check_kernels(saved: dict | None, out: str) -> None:
    """Refuse to resume the collection at ``out`` if its committed rows came from other kernels than
    :func:`in_force` (``saved``: what its metadata recorded; None: nothing recorded, nothing compared):
    the new rows would continue other trajectories than the committed ones."""
    now = in_force()
    if saved is not None and saved != now:
        diff = differences(saved, now)
        raise SystemExit(f"[collect] {out} was begun under other numeric kernels (differs in: {diff}); resume it "
                         "with recipes/collect.py, which pins them (or in the same environment as it began)")
