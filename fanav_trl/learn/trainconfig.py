"""Every setting of a training run: :class:`TrainConfig`, and which of its fields may differ.

A run's config is plain data: ``to_dict`` / ``from_dict`` round-trip it through ``config.json`` and the
checkpoint; :meth:`TrainConfig.fingerprint` is what a checkpoint must agree on to be resumed (all
fields but :data:`RESUME_NEUTRAL`), :func:`config_diff` names the fields where two fingerprints
disagree, and :data:`STACK_VARYING` lists the fields in which the runs of one stack may differ.

The lowest module of the training code: it reads the method table (:mod:`fanav_trl.learn.methods`),
the fused precisions (:mod:`fanav_trl.learn.fused`) and :func:`~fanav_trl.learn.device.resolve_device`
to check a config, and imports nothing of
:mod:`~fanav_trl.learn.run`, :mod:`~fanav_trl.learn.training` or the modules between them.

Examples:
    >>> from fanav_trl.learn.trainconfig import TrainConfig, config_diff
    >>> cfg = TrainConfig(method="iql_so", steps=1000)
    >>> cfg.validate()
    >>> TrainConfig.from_dict(cfg.to_dict()) == cfg
    True
    >>> config_diff(cfg.fingerprint(), TrainConfig(method="iql_so", steps=5).fingerprint())  # steps: resume-neutral
    []
    >>> config_diff(cfg.fingerprint(), TrainConfig(method="iql_so", device="cuda").fingerprint())  # so is device
    []
    >>> config_diff(cfg.fingerprint(), TrainConfig(method="iql_so", expectile=0.9).fingerprint())
    ['expectile: checkpoint 0.7 vs now 0.9']
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fanav_trl.learn.device import resolve_device
from fanav_trl.learn.fused import PRECISIONS
from fanav_trl.learn.methods import METHODS

__all__ = ["RESUME_NEUTRAL", "STACK_VARYING", "TrainConfig", "config_diff"]

# config fields that may change between a run and its resumption
RESUME_NEUTRAL = frozenset(
    {"steps", "run_dir", "dataset", "progress", "logger", "num_threads", "keep_checkpoints", "compile", "device"}
)  # device: checkpoints hold CPU tensors, so a run trained on a GPU resumes on a CPU and the other way
# fields in which the runs of one vectorised stack may differ (everything else must agree)
STACK_VARYING = frozenset({"seed", "method", "ratio", "run_dir"})


@dataclass
class TrainConfig:
    """Every setting of a training run; the defaults are the paper's (Table II and text).

    Units: ``action_low``/``action_high`` are (v [m/s], w [rad/s]). ``temperature`` is the inverse
    temperature beta of the advantage weights ``exp(beta * A)`` (clamped at 100). The ``feasibility_*``
    fields are FISOR's (method ``fisor``, :mod:`fanav_trl.learn.feasibility`), the ``dwbc_*`` ones
    DWBC's (method ``dwbc``, :mod:`fanav_trl.learn.dwbc`), with those papers' code defaults.
    ``precision`` and ``compile`` apply to fused phases (every built-in method has one); a method
    registered without one trains in float32, eagerly, also with ``fused=True``.
    """

    method: str = "iql_ca"  # a key of fanav_trl.learn.methods.METHODS: iql_ca | iql_so | iql_dm | bc | fisor | dwbc
    dataset: str | None = None  # folder written by fanav_trl.learn.data.DatasetWriter
    run_dir: str = "runs/iql_ca_seed0"
    seed: int = 0
    steps: int = 300_000
    steps_per_epoch: int = 1000
    checkpoint_every: int = 10  # epochs
    keep_checkpoints: int = 2  # full training checkpoints kept (actor snapshots are all kept)
    log_every: int = 1000  # steps between logged metric rows
    batch_size: int = 256
    ratio: float | str = 0.015  # IQL-CA collision share rho (or "natural")
    rounding: str = "stochastic"  # stochastic | nearest
    actor_batch: str = "separate"  # separate (Algorithm 1) | shared (masked B_mix)
    lr: float = 3e-4  # Adam, actor, Q and V alike
    num_qvalue_nets: int = 2
    gamma: float = 0.99
    expectile: float = 0.7
    temperature: float = 1.0
    tau: float = 0.005  # target Q soft update alpha
    loss_function: str = "l2"
    feasibility_expectile: float = 0.9  # reversed expectile tau_h of V_h (FISOR)
    feasibility_temperature: float = 5.0  # beta_h of the infeasible branch exp(beta_h (V_h - Q_h)) (FISOR)
    feasibility_max_weight: float = 150.0  # that branch's clamp [0, max] (FISOR's cost_ub)
    feasibility_cost_scale: float = 25.0  # h of a collision transition (others: -1) (FISOR's cost_scale)
    dwbc_alpha: float = 7.5  # BC weight of the expert rows (DWBC)
    dwbc_eta: float = 0.5  # expert-term weight / PU prior (DWBC)
    dwbc_pu_learning: bool = False  # positive-unlabeled discriminator loss (DWBC: on; off here: D_col has no expert)
    dwbc_actor_lr: float = 1e-4  # Adam of DWBC's policy (DWBC; the other methods' actors use lr)
    dwbc_discriminator_lr: float = 1e-4  # Adam of the discriminator (DWBC)
    dwbc_discriminator_every: int = 100  # the discriminator steps once every N updates (DWBC's d_update_num)
    hidden: tuple[int, ...] = (256, 256)
    reward_scale: float = 1.0  # rewards are multiplied by this before every loss
    crash_oversample: int = 1  # crash transitions (terminal rows of D_col) count this many times in D_col
    action_low: tuple[float, ...] = (0.0, -math.pi / 2)
    action_high: tuple[float, ...] = (0.5, math.pi / 2)
    action_margin: float = 1e-3  # dataset actions are clamped this fraction of the range inside the bounds
    device: str = "cpu"  # cpu | cuda[:N]: networks, optimizers, sampled batches (docs/gpu.md)
    fused: bool = False  # the fused update of fanav_trl.learn.fused (same semantics, own sampling stream)
    precision: str = "fp32"  # fp32 | bf16 (bfloat16 matmuls, float32 weights and losses; fused only)
    compile: bool = False  # torch.compile the fused loss phases (eager fallback); slow to build, long runs only
    num_threads: int | None = None  # torch.set_num_threads; None leaves torch's default
    logger: str = "csv"  # csv | tensorboard | none
    progress: bool = True

    def __post_init__(self):
        self.hidden = tuple(int(h) for h in self.hidden)
        self.action_low = tuple(float(x) for x in self.action_low)
        self.action_high = tuple(float(x) for x in self.action_high)
        if isinstance(self.ratio, str) and self.ratio != "natural":
            try:
                self.ratio = float(self.ratio)
            except ValueError:
                raise ValueError(f"ratio must be a number in [0, 1] or 'natural' (got {self.ratio!r})") from None

    def validate(self) -> None:
        def bad(name, why):
            raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r}: {why}")

        if self.method not in METHODS:
            bad("method", f"choose one of {', '.join(METHODS)}")
        for name in ("steps", "steps_per_epoch", "checkpoint_every", "log_every", "batch_size", "keep_checkpoints"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, "must be an int >= 1")
        if self.num_qvalue_nets < 1:
            bad("num_qvalue_nets", "must be >= 1 (the paper uses 2)")
        if self.actor_batch not in ("separate", "shared"):
            bad("actor_batch", "use 'separate' (Algorithm 1) or 'shared'")
        if self.rounding not in ("stochastic", "nearest"):
            bad("rounding", "use 'stochastic' or 'nearest'")
        if self.ratio != "natural" and not (0.0 <= float(self.ratio) <= 1.0):
            bad("ratio", "must be in [0, 1] or 'natural'")
        for name in (
            "lr", "tau", "reward_scale", "feasibility_temperature", "feasibility_cost_scale", "dwbc_alpha",
            "dwbc_actor_lr", "dwbc_discriminator_lr",
        ):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                bad(name, "must be a positive finite number")
        if not (0 < self.gamma <= 1):
            bad("gamma", "must be in (0, 1]")
        if not (0 < self.expectile < 1):
            bad("expectile", "must be in (0, 1) (the paper uses 0.7)")
        if not (0 < self.feasibility_expectile < 1):
            bad("feasibility_expectile", "must be in (0, 1) (FISOR uses 0.9)")
        if not (self.feasibility_max_weight > 0 and math.isfinite(self.feasibility_max_weight)):
            bad("feasibility_max_weight", "must be a finite number > 0 (FISOR uses 150)")
        if not (self.dwbc_eta >= 0 and math.isfinite(self.dwbc_eta)):
            bad("dwbc_eta", "must be a finite number >= 0 (DWBC uses 0.5)")
        if not (0 <= self.action_margin < 0.5):
            bad("action_margin", "must be in [0, 0.5)")
        every = self.dwbc_discriminator_every
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            bad("dwbc_discriminator_every", "must be an int >= 1 (DWBC uses 100; 1 = every update)")
        if isinstance(self.crash_oversample, bool) or not isinstance(self.crash_oversample, int):
            bad("crash_oversample", "must be an int >= 1")
        if self.crash_oversample < 1:
            bad("crash_oversample", "must be an int >= 1 (1 = no oversampling)")
        for name in ("fused", "compile", "dwbc_pu_learning"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be true or false")
        try:
            resolve_device(self.device)
        except ValueError as err:
            bad("device", str(err).split(": ", 1)[1])
        if self.precision not in PRECISIONS:
            bad("precision", f"use one of {', '.join(PRECISIONS)}")
        if self.precision != "fp32" and not self.fused:
            bad("precision", "bf16 is implemented in the fused update; set fused=True or precision='fp32'")
        if self.compile and not self.fused:
            bad("compile", "torch.compile applies to the fused update; set fused=True or compile=False")
        if self.fused and self.loss_function != "l2":
            bad("loss_function", "the fused update implements 'l2' only; set fused=False for other TD losses")
        if self.logger not in ("csv", "tensorboard", "none"):
            bad("logger", "use 'csv', 'tensorboard' or 'none'")
        if len(self.action_low) != len(self.action_high) or not all(
            h > lo for lo, h in zip(self.action_low, self.action_high)
        ):
            bad("action_high", f"must exceed action_low {self.action_low} in every dimension")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["action_low"] = list(self.action_low)
        d["action_high"] = list(self.action_high)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {unknown}; known fields: {sorted(names)}")
        return cls(**dict(d))

    def fingerprint(self) -> dict[str, Any]:
        """The fields a checkpoint must agree on to be resumed (everything but RESUME_NEUTRAL)."""
        return {k: v for k, v in self.to_dict().items() if k not in RESUME_NEUTRAL}


def config_diff(a: Mapping, b: Mapping) -> list[str]:
    """``"<field>: checkpoint <a> vs now <b>"`` for every field where fingerprints ``a`` and ``b`` differ, sorted."""
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            out.append(f"{k}: checkpoint {a.get(k)!r} vs now {b.get(k)!r}")
    return out
