"""Offline training of IQL-CA (failure-aware IQL) and its baselines IQL-SO, IQL-DM and BC.

One update follows Algorithm 1 of the paper for every IQL method (only the data and the actor
mask differ between them):

1. ``B_mix`` <- the critic batch (IQL-CA: :class:`RatioReplayBuffer` at rho = 0.015; IQL-SO: D_exp
   only; IQL-DM: the union D_exp + D_col at its natural proportion);
2. V step on ``B_mix`` (expectile regression against the target twin Q);
3. Q step on ``B_mix`` (TD(0) target ``r + gamma * V(s')``, V after step 2);
4. soft target update of the twin Q (alpha = 0.005);
5. actor step (advantage-weighted regression, max weight 100) on a separately sampled batch:
   D_exp rows for IQL-CA and IQL-SO, the union at its natural share for IQL-DM.
   ``actor_batch="shared"`` reuses ``B_mix`` instead (for IQL-CA masked to its exp rows).

BC trains the same actor by maximum likelihood on D_exp batches (no critics).

Fast path: ``fused=True`` runs the same step through :mod:`fanav_trl.learn.fused` (raw tensors,
batched matmuls, fused Adam, no per-step host syncs, its own index sampler with the same ratio
semantics; optional ``precision="bf16"`` and ``compile=True``), and :func:`train_stack` /
``train_seeds(..., vectorized=True)`` train several runs (seeds, methods) side by side in one
process. Fused checkpoints add the stacked optimizer and sampler state; ``fused`` and ``precision``
are part of the resume fingerprint. Non-finite losses are flagged on the device and reported at the
next log or checkpoint step (naming the first bad step), not after every update.

A run lives in one folder: ``config.json``; ``checkpoints/ckpt_<step>.pt`` (model, target nets,
optimizers, RNG and sampler state, step; written atomically, read with
``torch.load(weights_only=True)``; the last ``keep_checkpoints`` are kept); ``actors/actor_<step>.pt``
at every checkpoint and ``actor.pt`` at the end (see :func:`fanav_trl.learn.models.load_actor`);
``logs/`` (TorchRL CSV logger, or TensorBoard). Calling :func:`train` again with the same config
resumes from the last checkpoint, and a resumed run reaches the same parameters as an
uninterrupted one (seeded, CPU). A config that differs in anything but the resume-neutral fields
(:data:`RESUME_NEUTRAL`) is refused. A non-finite loss stops the run, naming the step and the last
good checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.objectives import SoftUpdate

from fanav_trl.keys import ACTION, EPISODE, IS_EXP, OBSERVATION, STEP
from fanav_trl.learn.buffers import RatioReplayBuffer
from fanav_trl.learn.fused import PRECISIONS, FusedData, StackedIQL, StackedSampler, check_precision
from fanav_trl.learn.methods import METHODS, MethodSpec
from fanav_trl.learn.models import _atomic_write, make_actor, make_qvalue, make_value, save_actor

__all__ = [
    "METHODS", "MethodSpec", "TrainConfig", "TrainResult", "train", "train_seeds", "train_stack", "RESUME_NEUTRAL"
]

CKPT_FORMAT = "fanav_trl.train_checkpoint/1"
# config fields that may change between a run and its resumption
RESUME_NEUTRAL = frozenset(
    {"steps", "run_dir", "dataset", "progress", "logger", "num_threads", "keep_checkpoints", "compile"}
)
# fields in which the runs of one vectorised stack may differ (everything else must agree)
STACK_VARYING = frozenset({"seed", "method", "ratio", "run_dir"})
TRAIN_KEYS = (
    OBSERVATION,
    ACTION,
    IS_EXP,
    ("next", OBSERVATION),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "done"),
)
PRECRASH_STEPS = 5  # "last steps before a crash": the 5 transitions preceding the crash transition
PROBE_ROWS = 1024


@dataclass
class TrainConfig:
    """Every setting of a training run; the defaults are the paper's (Table II and text).

    Units: ``action_low``/``action_high`` are (v [m/s], w [rad/s]). ``temperature`` is the inverse
    temperature beta of the advantage weights ``exp(beta * A)`` (clamped at 100).
    """

    method: str = "iql_ca"  # a key of fanav_trl.learn.methods.METHODS: iql_ca | iql_so | iql_dm | bc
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
    hidden: tuple[int, ...] = (256, 256)
    reward_scale: float = 1.0  # rewards are multiplied by this before every loss
    crash_oversample: int = 1  # crash transitions (terminal rows of D_col) count this many times in D_col
    action_low: tuple[float, ...] = (0.0, -math.pi / 2)
    action_high: tuple[float, ...] = (0.5, math.pi / 2)
    action_margin: float = 1e-3  # dataset actions are clamped this fraction of the range inside the bounds
    device: str = "cpu"
    fused: bool = False  # the fused update of fanav_trl.learn.fused (same semantics, own sampling stream)
    precision: str = "fp32"  # fp32 | bf16 (bfloat16 matmuls, float32 weights and losses; fused only)
    compile: bool = False  # torch.compile the fused loss phases (eager fallback); 15-30 s to build, long runs only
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
        for name in ("lr", "tau", "reward_scale"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                bad(name, "must be a positive finite number")
        if not (0 < self.gamma <= 1):
            bad("gamma", "must be in (0, 1]")
        if not (0 < self.expectile < 1):
            bad("expectile", "must be in (0, 1) (the paper uses 0.7)")
        if not (0 <= self.action_margin < 0.5):
            bad("action_margin", "must be in [0, 0.5)")
        if isinstance(self.crash_oversample, bool) or not isinstance(self.crash_oversample, int):
            bad("crash_oversample", "must be an int >= 1")
        if self.crash_oversample < 1:
            bad("crash_oversample", "must be an int >= 1 (1 = no oversampling)")
        for name in ("fused", "compile"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be true or false")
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


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    actor_path: Path
    history: list[dict[str, float]] = field(default_factory=list)  # logged rows of this call
    resumed_from: int = 0


# ---------------------------------------------------------------------------------------- data


def _as_tds(data) -> tuple[TensorDictBase, TensorDictBase, dict]:
    """(exp rows, col rows, metadata) from a Datasets, a mapping {"exp", "col"} or a folder path."""
    meta: dict = {}
    if isinstance(data, (str, os.PathLike)):
        from fanav_trl.learn.data import load_dataset

        data = load_dataset(data)
    if hasattr(data, "data") and hasattr(data, "metadata"):
        meta = dict(data.metadata)
        exp, col = data.data["exp"], data.data["col"]
    elif isinstance(data, Mapping):
        if "exp" not in data:
            raise ValueError("training data mapping needs an 'exp' TensorDict (and 'col' for IQL-CA/IQL-DM)")
        exp, col = data["exp"], data.get("col")
    else:
        raise TypeError(
            f"training data must be a dataset folder, a Datasets or a mapping of TensorDicts (got {type(data)})"
        )
    return exp, col, meta


def _select_rows(td: TensorDictBase | None, name: str, keep_ids: bool) -> TensorDictBase | None:
    if td is None or td.shape[0] == 0:
        return None
    missing = [k for k in TRAIN_KEYS if k not in td.keys(True, True) and k != IS_EXP]
    if missing:
        raise ValueError(f"D_{name} rows lack {missing}; the dataset does not follow fanav_trl.keys")
    keys = [k for k in TRAIN_KEYS if k in td.keys(True, True)]
    if keep_ids:
        keys += [k for k in (EPISODE, STEP) if k in td.keys()]
    out = td.select(*keys).to_tensordict()
    out.set(IS_EXP, torch.full((out.shape[0], 1), name == "exp", dtype=torch.bool))
    for k in ((("next", "terminated")), ("next", "done")):
        v = out.get(k)
        if v.ndim == 1:
            out.set(k, v.unsqueeze(-1))
    if out.get(("next", "reward")).ndim == 1:
        out.set(("next", "reward"), out.get(("next", "reward")).unsqueeze(-1))
    return out


def _steps_to_end(td: TensorDictBase) -> torch.Tensor | None:
    """Per row, how many transitions follow it in its episode (0 at the last one), from episode/step."""
    if EPISODE not in td.keys() or STEP not in td.keys():
        return None
    ep = td.get(EPISODE).reshape(-1)
    st = td.get(STEP).reshape(-1)
    _, inv = torch.unique(ep, return_inverse=True)
    last = torch.full((int(inv.max()) + 1,), -1, dtype=st.dtype).scatter_reduce(0, inv, st, reduce="amax")
    return last[inv] - st


def _buffer(td: TensorDictBase) -> TensorDictReplayBuffer:
    """A replay buffer over ``td`` without copying it (TensorStorage)."""
    return TensorDictReplayBuffer(storage=TensorStorage(td))


# ---------------------------------------------------------------------------------------- run state


class _Run:
    """Everything one run holds: data, buffers, networks, loss, optimizers."""

    def __init__(self, cfg: TrainConfig, data, device: torch.device):
        self.cfg = cfg
        self.device = device
        exp_raw, col_raw, self.meta = _as_tds(data)
        exp = _select_rows(exp_raw, "exp", keep_ids=False)
        col = _select_rows(col_raw, "col", keep_ids=True)
        if exp is None:
            raise ValueError("D_exp is empty; every method needs successful demonstrations")
        self.spec: MethodSpec = METHODS[cfg.method]
        if col is None and self.spec.needs_collisions(cfg.ratio):
            raise ValueError(f"method {cfg.method} needs collision episodes but D_col is empty; use method=iql_so")
        obs_dim = exp.get(OBSERVATION).shape[-1]
        act_dim = exp.get(ACTION).shape[-1]
        if act_dim != len(cfg.action_low):
            raise ValueError(
                f"dataset actions have {act_dim} dims but action_low has {len(cfg.action_low)}; "
                "set action_low/action_high to the robot profile"
            )
        self._check_actions(exp, "exp")
        steps_to_end = None
        if col is not None:
            self._check_actions(col, "col")
            if col.get(OBSERVATION).shape[-1] != obs_dim:
                raise ValueError("D_exp and D_col observations differ in width; collect both with one env")
            steps_to_end = _steps_to_end(col)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.n_exp, self.n_col = exp.shape[0], 0 if col is None else col.shape[0]
        self._make_probes(exp, col, steps_to_end)

        col_train = None
        if col is not None:
            col_train = col.exclude(EPISODE, STEP)
            if cfg.crash_oversample > 1:
                crash = col_train.get(("next", "terminated")).reshape(-1)
                extra = col_train[crash].expand(cfg.crash_oversample - 1, int(crash.sum())).reshape(-1)
                col_train = torch.cat([col_train, extra.clone()], 0)
        self.exp_td, self.col_td = exp, col_train

        g = cfg.seed * 1000
        spec = self.spec
        B = cfg.batch_size
        if not spec.has_critic:
            self.critic_rb = None
        else:
            ratio = spec.critic_ratio(cfg.ratio)
            col_buf = _buffer(col_train) if (col_train is not None and ratio != 0) else None
            self.critic_rb = RatioReplayBuffer(
                _buffer(exp), col_buf, ratio=ratio, batch_size=B, rounding=cfg.rounding, seed=g + 1, device=device
            )
        if not spec.has_critic or cfg.actor_batch == "separate":
            if spec.actor_ratio() == "natural":
                self.actor_rb = RatioReplayBuffer(
                    _buffer(exp), _buffer(col_train), ratio="natural", batch_size=B, seed=g + 11, device=device
                )
            else:
                self.actor_rb = RatioReplayBuffer(
                    _buffer(exp), None, ratio=0.0, batch_size=B, seed=g + 11, device=device
                )
        else:
            self.actor_rb = None

        torch.manual_seed(cfg.seed)
        self.actor = make_actor(obs_dim, cfg.action_low, cfg.action_high, cfg.hidden).to(device)
        self.optim: dict[str, torch.optim.Optimizer] = {}
        if not spec.has_critic:
            self.loss = spec.loss(self.actor).to(device)
            self.updater = None
        else:
            self.loss = spec.loss(
                self.actor,
                make_qvalue(obs_dim, act_dim, cfg.hidden),
                make_value(obs_dim, cfg.hidden),
                num_qvalue_nets=cfg.num_qvalue_nets,
                loss_function=cfg.loss_function,
                temperature=cfg.temperature,
                expectile=cfg.expectile,
            ).to(device)
            self.loss.make_value_estimator(gamma=cfg.gamma)
            self.updater = SoftUpdate(self.loss, tau=cfg.tau)
            # the parent re-initialises stacked Q params: build optimizers from the loss's parameters
            self.optim["value"] = torch.optim.Adam(_params(self.loss.value_network_params), lr=cfg.lr)
            self.optim["qvalue"] = torch.optim.Adam(_params(self.loss.qvalue_network_params), lr=cfg.lr)
        self.optim["actor"] = torch.optim.Adam(_params(self.loss.actor_network_params), lr=cfg.lr)
        span = torch.tensor(cfg.action_high) - torch.tensor(cfg.action_low)
        self.a_lo = (torch.tensor(cfg.action_low) + cfg.action_margin * span).to(device)
        self.a_hi = (torch.tensor(cfg.action_high) - cfg.action_margin * span).to(device)

    def _check_actions(self, td, name):
        a = td.get(ACTION)
        lo, hi = torch.tensor(self.cfg.action_low), torch.tensor(self.cfg.action_high)
        tol = 1e-4 * (hi - lo)
        if not bool(((a >= lo - tol) & (a <= hi + tol)).all()):
            raise ValueError(
                f"D_{name} actions leave [{self.cfg.action_low}, {self.cfg.action_high}] "
                f"(min {a.amin(0).tolist()}, max {a.amax(0).tolist()}); set action_low/action_high to the robot"
            )

    def _make_probes(self, exp, col, steps_to_end):
        g = torch.Generator().manual_seed(self.cfg.seed * 1000 + 99)

        def pick(td, mask=None):
            idx = torch.arange(td.shape[0]) if mask is None else torch.nonzero(mask).reshape(-1)
            if idx.numel() == 0:
                return None
            if idx.numel() > PROBE_ROWS:
                idx = idx[torch.randperm(idx.numel(), generator=g)[:PROBE_ROWS]]
            return td[idx].exclude(EPISODE, STEP).to(self.device)

        self.probes: dict[str, TensorDictBase | None] = {"exp": pick(exp), "col": None, "crash": None, "precrash": None}
        if col is not None:
            self.probes["col"] = pick(col)
            term = col.get(("next", "terminated")).reshape(-1)
            self.probes["crash"] = pick(col, term)
            if steps_to_end is not None:
                self.probes["precrash"] = pick(col, (steps_to_end >= 1) & (steps_to_end <= PRECRASH_STEPS))

    def prep(self, td: TensorDictBase) -> TensorDictBase:
        if self.cfg.reward_scale != 1.0:
            td.set(("next", "reward"), td.get(("next", "reward")) * self.cfg.reward_scale)
        td.set(ACTION, torch.clamp(td.get(ACTION), self.a_lo, self.a_hi))
        return td

    # ------------------------------------------------------------------ state
    def state_dict(self, step: int) -> dict:
        return {
            "format": CKPT_FORMAT,
            "method": self.cfg.method,
            "fingerprint": self.cfg.fingerprint(),
            "data": {"n_exp": self.n_exp, "n_col": self.n_col, "obs_dim": self.obs_dim},
            "step": int(step),
            "loss": {k: v.detach().cpu().clone() for k, v in self.loss.state_dict().items()},
            "optim": {k: o.state_dict() for k, o in self.optim.items()},
            "rng": {"torch": torch.get_rng_state()},
            "critic_rb": None if self.critic_rb is None else self.critic_rb.state_dict(),
            "actor_rb": None if self.actor_rb is None else self.actor_rb.state_dict(),
        }

    def load_state_dict(self, sd: dict, path: Path) -> int:
        if sd.get("format") != CKPT_FORMAT:
            raise ValueError(f"{path} is not a fanav_trl training checkpoint; point run_dir at a fresh folder")
        if sd["method"] != self.cfg.method:
            raise ValueError(f"{path} is a {sd['method']} checkpoint but method={self.cfg.method}; use another run_dir")
        diff = _diff(sd["fingerprint"], self.cfg.fingerprint())
        if diff:
            raise ValueError(f"{path} was written with other settings ({'; '.join(diff)}); use another run_dir")
        here = {"n_exp": self.n_exp, "n_col": self.n_col, "obs_dim": self.obs_dim}
        if sd["data"] != here:
            raise ValueError(f"{path} was trained on other data ({sd['data']} vs {here}); use another run_dir")
        self.loss.load_state_dict(sd["loss"])
        for k, o in self.optim.items():
            o.load_state_dict(sd["optim"][k])
        torch.set_rng_state(sd["rng"]["torch"])
        if self.critic_rb is not None:
            self.critic_rb.load_state_dict(sd["critic_rb"])
        if self.actor_rb is not None:
            self.actor_rb.load_state_dict(sd["actor_rb"])
        return int(sd["step"])


def _params(tdp) -> list[torch.Tensor]:
    return list(tdp.flatten_keys().values())


def _diff(a: Mapping, b: Mapping) -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            out.append(f"{k}: checkpoint {a.get(k)!r} vs now {b.get(k)!r}")
    return out


# ---------------------------------------------------------------------------------------- update


class _NonFinite(Exception):
    pass


def _finite(name: str, value: torch.Tensor, step: int) -> None:
    if not bool(torch.isfinite(value)):
        raise _NonFinite(f"{name} is {value.item()} at step {step}")


def _update(run: _Run, step: int) -> dict[str, torch.Tensor]:
    """One training step in the order of Algorithm 1; returns detached losses."""
    loss, opt = run.loss, run.optim
    out: dict[str, torch.Tensor] = {}
    mix = None
    if run.critic_rb is not None:
        mix = run.prep(run.critic_rb.sample())
        out["col_rows"] = torch.tensor(float(run.critic_rb.last_col_count))
        lv, _ = loss.value_loss(mix)
        _finite("loss_value", lv, step)
        opt["value"].zero_grad(set_to_none=True)
        lv.backward()
        opt["value"].step()
        lq, _ = loss.qvalue_loss(mix)
        _finite("loss_qvalue", lq, step)
        opt["qvalue"].zero_grad(set_to_none=True)
        lq.backward()
        opt["qvalue"].step()
        run.updater.step()
        out["loss_value"], out["loss_qvalue"] = lv.detach(), lq.detach()
    if run.actor_rb is not None:
        batch = run.prep(run.actor_rb.sample())
    else:
        batch = mix
    la, _ = loss.actor_loss(batch)
    _finite("loss_actor", la, step)
    opt["actor"].zero_grad(set_to_none=True)
    la.backward()
    opt["actor"].step()
    out["loss_actor"] = la.detach()
    return out


@torch.no_grad()
def diagnostics(run: _Run) -> dict[str, float]:
    """Value-side quantities on fixed probe rows (drawn once per run from its seed).

    ``v_exp``/``v_col``: mean V(s) on D_exp / D_col states; ``v_precrash``: on the last
    ``PRECRASH_STEPS`` states before a crash; ``q_crash``: mean min target Q(s, a) on the crash
    transitions themselves, against ``r_crash`` (their mean scaled reward; Q should converge to it
    since the episode terminates there); ``adv_{exp,col}_{mean,std}``: A = min Q_target - V;
    ``ess_exp``: effective sample size (sum w)^2 / (n sum w^2) of the actor weights
    w = min(exp(beta A), 100) on D_exp probe rows (1.0 = uniform weights, i.e. IQL behaves like BC);
    ``w_clamped_exp``: share of those weights at the clamp.
    """
    if not run.spec.has_critic:
        return {}
    loss = run.loss
    out: dict[str, float] = {}

    def v_of(td):
        td = td.select(OBSERVATION).clone()
        with loss.value_network_params.to_module(loss.value_network):
            loss.value_network(td)
        return td.get("state_value").squeeze(-1)

    def q_of(td):
        td = run.prep(td.clone())
        sel = td.select(*loss.qvalue_network.in_keys)
        q = loss._vmap_qvalue_networkN0(sel, loss.target_qvalue_network_params)
        return q.get("state_action_value").min(0)[0].squeeze(-1), td

    beta = run.cfg.temperature
    for name in ("exp", "col"):
        td = run.probes[name]
        if td is None:
            continue
        v = v_of(td)
        q, _ = q_of(td)
        a = q - v
        out[f"v_{name}"] = v.mean().item()
        out[f"adv_{name}_mean"] = a.mean().item()
        out[f"adv_{name}_std"] = a.std().item() if a.numel() > 1 else 0.0
        if name == "exp":
            w = torch.exp(a * beta).clamp_max(100.0)
            out["ess_exp"] = (w.sum() ** 2 / (w.numel() * (w**2).sum())).item()
            out["w_clamped_exp"] = (w >= 100.0).float().mean().item()
    if run.probes["precrash"] is not None:
        out["v_precrash"] = v_of(run.probes["precrash"]).mean().item()
    if run.probes["crash"] is not None:
        q, td = q_of(run.probes["crash"])
        out["q_crash"] = q.mean().item()
        out["r_crash"] = td.get(("next", "reward")).mean().item()
        out["v_crash_state"] = v_of(run.probes["crash"]).mean().item()
    return out


# ---------------------------------------------------------------------------------------- run folder


def _ckpt_dir(run_dir: Path) -> Path:
    return run_dir / "checkpoints"


def _checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    d = _ckpt_dir(run_dir)
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = re.fullmatch(r"ckpt_(\d+)\.pt", p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def _make_logger(cfg: TrainConfig, run_dir: Path):
    if cfg.logger == "none":
        return None
    if cfg.logger == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ValueError(
                "logger='tensorboard' needs the tensorboard package; pip install tensorboard or use logger=csv"
            ) from None
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name="logs", log_dir=str(run_dir))
    from torchrl.record.loggers.csv import CSVLogger

    return CSVLogger(exp_name="logs", log_dir=str(run_dir))


def _truncate_csv_logs(run_dir: Path, step: int) -> None:
    """Drop logged rows written after the checkpoint being resumed (they will be logged again)."""
    d = run_dir / "logs" / "scalars"
    if not d.is_dir():
        return
    for p in d.glob("*.csv"):
        lines = p.read_text().splitlines()
        keep = [ln for ln in lines if ln and int(float(ln.split(",")[0])) <= step]
        if len(keep) != len(lines):
            p.write_text("".join(ln + "\n" for ln in keep))


def _save_checkpoint(run: _Run, run_dir: Path, step: int, extra: dict | None = None) -> Path:
    path = _ckpt_dir(run_dir) / f"ckpt_{step:08d}.pt"
    sd = run.state_dict(step)
    if extra:
        sd.update(extra)
    _atomic_write(path, lambda tmp: torch.save(sd, tmp))
    save_actor(run.actor, run_dir / "actors" / f"actor_{step:08d}.pt", metadata=_actor_meta(run, step))
    for _, old in _checkpoints(run_dir)[: -run.cfg.keep_checkpoints]:
        old.unlink(missing_ok=True)
    return path


def _actor_meta(run: _Run, step: int) -> dict:
    meta = {"method": run.cfg.method, "seed": run.cfg.seed, "step": int(step)}
    ds_cfg = run.meta.get("config") if isinstance(run.meta, dict) else None
    if isinstance(ds_cfg, dict):
        try:
            json.dumps(ds_cfg)
            meta["dataset_config"] = ds_cfg
        except TypeError:
            pass
    return meta


# ---------------------------------------------------------------------------------------- entry points


@dataclass
class _Opened:
    run: _Run
    run_dir: Path
    start: int
    last_good: Path | None
    ckpt: dict | None  # the loaded checkpoint (None for a fresh run)


def _open(cfg: TrainConfig, data) -> _Opened:
    """Check ``run_dir`` against ``cfg``, build the run, write config.json and load the last checkpoint."""
    device = torch.device(cfg.device)
    run_dir = Path(cfg.run_dir)
    cfg_path = run_dir / "config.json"
    if cfg_path.is_file():
        old = TrainConfig.from_dict(json.loads(cfg_path.read_text()))
        diff = _diff(old.fingerprint(), cfg.fingerprint())
        if diff:
            raise ValueError(f"{run_dir} holds a run with other settings ({'; '.join(diff)}); use another run_dir")
    run = _Run(cfg, data, device)
    run_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(cfg_path, lambda tmp: Path(tmp).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n"))
    start, last_good, sd = 0, None, None
    ckpts = _checkpoints(run_dir)
    if ckpts:
        last_good = ckpts[-1][1]
        sd = torch.load(last_good, map_location="cpu", weights_only=True)
        start = run.load_state_dict(sd, last_good)
    _truncate_csv_logs(run_dir, start)  # rows logged after the resumed step (or by a run killed before any)
    return _Opened(run, run_dir, start, last_good, sd)


def _resolve_data(cfg: TrainConfig, data):
    if data is None:
        if cfg.dataset is None:
            raise ValueError("no training data: set TrainConfig.dataset to a dataset folder or pass data=")
        data = cfg.dataset
    if isinstance(data, (str, os.PathLike)):
        from fanav_trl.learn.data import load_dataset

        data = load_dataset(data)
    return data


def train(
    cfg: TrainConfig,
    data=None,
    *,
    callback: Callable[[int, dict], None] | None = None,
) -> TrainResult:
    """Train (or resume) one run. ``data``: a dataset folder, a ``Datasets`` from ``load_dataset``, or a
    mapping ``{"exp": TensorDict, "col": TensorDict}`` of rows; ``None`` reads ``cfg.dataset``.

    ``callback(step, losses)`` is called after every update (e.g. to stop a run from a test).
    With ``cfg.fused`` the run goes through :func:`train_stack` (a stack of one).
    """
    cfg.validate()
    if cfg.fused:
        return train_stack([cfg], data, callback=callback)[0]
    data = _resolve_data(cfg, data)
    if cfg.num_threads is not None:
        torch.set_num_threads(int(cfg.num_threads))
    opened = _open(cfg, data)
    run, run_dir, start, last_good = opened.run, opened.run_dir, opened.start, opened.last_good
    logger = _make_logger(cfg, run_dir)
    ckpt_every = cfg.checkpoint_every * cfg.steps_per_epoch
    history: list[dict[str, float]] = []
    sums: dict[str, torch.Tensor] = {}
    n_in_window, t_window = 0, time.perf_counter()

    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, desc=f"{cfg.method} seed {cfg.seed}")
    step = start
    try:
        while step < cfg.steps:
            try:
                losses = _update(run, step + 1)
            except _NonFinite as err:
                where = str(last_good) if last_good is not None else "none (no checkpoint written yet)"
                raise FloatingPointError(f"{err}: training stopped; last good checkpoint: {where}") from None
            step += 1
            bar.update(1)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + v
            n_in_window += 1
            if callback is not None:
                callback(step, losses)
            if step % cfg.log_every == 0 or step == cfg.steps:
                dt = time.perf_counter() - t_window
                row = {k: float(v) / n_in_window for k, v in sums.items()}
                row.update(diagnostics(run))
                row["updates_per_s"] = n_in_window / max(dt, 1e-9)
                row["step"] = float(step)
                history.append(row)
                if logger is not None:
                    for k, v in row.items():
                        if k != "step":
                            logger.log_scalar(k, v, step=step)
                bar.set_postfix({k: f"{row[k]:.3g}" for k in ("loss_actor", "loss_qvalue", "v_col") if k in row})
                sums, n_in_window, t_window = {}, 0, time.perf_counter()
            if step % ckpt_every == 0 or step == cfg.steps:
                last_good = _save_checkpoint(run, run_dir, step)
    finally:
        bar.close()
    actor_path = save_actor(run.actor, run_dir / "actor.pt", metadata=_actor_meta(run, step))
    return TrainResult(run_dir=run_dir, step=step, actor_path=actor_path, history=history, resumed_from=start)


def train_seeds(cfg: TrainConfig, seeds, data=None, *, vectorized: bool = False, **kw) -> list[TrainResult]:
    """Train one run per seed, in ``<cfg.run_dir>/seed_<s>``.

    ``vectorized=False``: one after another (each resumes on its own). ``vectorized=True``: all seeds
    side by side in one process through :func:`train_stack` (fused update, stacked parameters; each
    run keeps its own data order, target nets and optimizer state); the configs get ``fused=True``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct ints (got {seeds})")
    if data is None and cfg.dataset is not None:
        data = cfg.dataset
    if isinstance(data, (str, os.PathLike)):
        from fanav_trl.learn.data import load_dataset

        data = load_dataset(data)
    cfgs = [dataclasses.replace(cfg, seed=s, run_dir=str(Path(cfg.run_dir) / f"seed_{s}")) for s in seeds]
    if vectorized:
        return train_stack([dataclasses.replace(c, fused=True) for c in cfgs], data, **kw)
    return [train(c, data, **kw) for c in cfgs]


def _check_stackable(cfgs: list[TrainConfig]) -> None:
    ref = cfgs[0].to_dict()
    for c in cfgs[1:]:
        d = c.to_dict()
        bad = sorted(k for k in ref if k not in STACK_VARYING and ref[k] != d[k])
        if bad:
            k = bad[0]
            raise ValueError(
                f"runs of one stack must agree on {bad} (e.g. {k}: {ref[k]!r} vs {d[k]!r}); only "
                f"{sorted(STACK_VARYING)} may differ -- train the others in another stack"
            )
    dirs = [str(Path(c.run_dir).resolve()) for c in cfgs]
    if len(set(dirs)) != len(dirs):
        raise ValueError("runs of one stack need distinct run_dir folders; give each run its own")


def train_stack(
    cfgs,
    data=None,
    *,
    callback: Callable[[int, dict], None] | None = None,
) -> list[TrainResult]:
    """Train (or resume) K runs side by side with the fused update (:mod:`fanav_trl.learn.fused`).

    ``cfgs``: TrainConfigs that may differ only in :data:`STACK_VARYING` (seed, method, ratio,
    run_dir); IQL methods share one stack, BC runs (no critics) form a second one, trained after the
    first. Each run writes its own run folder exactly as :func:`train` does (config, checkpoints with
    the fused optimizer and sampler state, actors, logs) and resumes from it; the runs of a stack must
    resume from the same step (runs already finished are skipped). ``callback(step, losses)`` gets
    per-run ``[K]`` loss tensors (scalars for a single run). Non-finite losses are detected on the
    device and reported at the next log or checkpoint step, naming the first bad step.
    """
    cfgs = [dataclasses.replace(c, fused=True) for c in cfgs]
    if not cfgs:
        raise ValueError("train_stack needs at least one TrainConfig")
    for c in cfgs:
        c.validate()
    critic = [METHODS[c.method].has_critic for c in cfgs]
    _check_stackable([c for c, q in zip(cfgs, critic) if q] or cfgs)
    _check_stackable([c for c, q in zip(cfgs, critic) if not q] or cfgs)
    data = _resolve_data(cfgs[0], data)
    check_precision(cfgs[0].precision, cfgs[0].device)
    if cfgs[0].num_threads is not None:
        torch.set_num_threads(int(cfgs[0].num_threads))
    results: dict[int, TrainResult] = {}
    groups = [[i for i, q in enumerate(critic) if q], [i for i, q in enumerate(critic) if not q]]
    for idx in groups:
        if idx:
            for i, r in zip(idx, _train_group([cfgs[i] for i in idx], data, callback)):
                results[i] = r
    return [results[i] for i in range(len(cfgs))]


def _train_group(cfgs: list[TrainConfig], data, callback) -> list[TrainResult]:
    opened = [_open(c, data) for c in cfgs]
    todo = [o for o in opened if o.start < o.run.cfg.steps]
    results = {id(o): None for o in opened}
    if todo:
        starts = sorted({o.start for o in todo})
        if len(starts) > 1:
            raise ValueError(
                f"the runs of a stack stopped at different steps {starts}; resume them one by one "
                "(train_seeds(..., vectorized=False)) or give the stack fresh run_dirs"
            )
        for o, res in zip(todo, _train_stacked(todo, callback)):
            results[id(o)] = res
    out = []
    for o in opened:
        if results[id(o)] is None:  # finished earlier: nothing to do
            run = o.run
            actor_path = save_actor(run.actor, o.run_dir / "actor.pt", metadata=_actor_meta(run, o.start))
            results[id(o)] = TrainResult(run_dir=o.run_dir, step=o.start, actor_path=actor_path, resumed_from=o.start)
        out.append(results[id(o)])
    return out


def _train_stacked(opened: list[_Opened], callback) -> list[TrainResult]:
    runs = [o.run for o in opened]
    cfg = runs[0].cfg
    K = len(runs)
    start = opened[0].start
    engine = StackedIQL.from_runs(runs)
    store = FusedData.from_run(runs[0])
    sampler = StackedSampler.from_runs(runs, store)
    if start:
        states = []
        for k, o in enumerate(opened):
            fz = o.ckpt.get("fused")
            if fz is None:
                raise ValueError(f"{o.last_good} holds no fused state (written with fused=False); use another run_dir")
            engine.load_params(k, o.run.loss)
            engine.load_run_state(k, fz["optim"])
            states.append(fz["sampler"])
        sampler.load_state_dict(states)
        engine.step_count.fill_(start)
    loggers = [_make_logger(o.run.cfg, o.run_dir) for o in opened]
    last_good = [o.last_good for o in opened]
    ckpt_every = cfg.checkpoint_every * cfg.steps_per_epoch
    histories: list[list[dict[str, float]]] = [[] for _ in runs]
    sums: dict[str, torch.Tensor] = {}
    n_in_window, t_window = 0, time.perf_counter()

    def check():
        bad = engine.check_finite()
        if bad is not None:
            name, k, s = bad
            where = str(last_good[k]) if last_good[k] is not None else "none (no checkpoint written yet)"
            raise FloatingPointError(
                f"{name} is not finite at step {s} in {opened[k].run_dir}: training stopped; "
                f"last good checkpoint: {where}"
            )

    def sync():
        for k, run in enumerate(runs):
            engine.write_back(k, run.loss)

    from tqdm.auto import tqdm

    names = ", ".join(f"{r.cfg.method}/{r.cfg.seed}" for r in runs)
    bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, desc=f"stack of {K} [{names}]"[:80])
    step = start
    try:
        while step < cfg.steps:
            mix, act = sampler.sample()
            losses = engine.step(mix, act)
            if mix is not None:
                losses["col_rows"] = sampler.last_col_count
            losses.pop("entropy", None)
            step += 1
            bar.update(1)
            for k, v in losses.items():
                sums[k] = sums[k] + v if k in sums else v.clone()
            n_in_window += 1
            if callback is not None:
                callback(step, {k: v[0] for k, v in losses.items()} if K == 1 else losses)
            log_now = step % cfg.log_every == 0 or step == cfg.steps
            ckpt_now = step % ckpt_every == 0 or step == cfg.steps
            if log_now or ckpt_now:
                check()
                sync()
            if log_now:
                dt = time.perf_counter() - t_window
                means = {k: (v / n_in_window).tolist() for k, v in sums.items()}
                for k, run in enumerate(runs):
                    row = {name: float(vals[k]) for name, vals in means.items()}
                    row.update(diagnostics(run))
                    row["updates_per_s"] = n_in_window / max(dt, 1e-9)  # steps/s of each run of the stack
                    row["stack_size"] = float(K)
                    row["step"] = float(step)
                    histories[k].append(row)
                    if loggers[k] is not None:
                        for name, v in row.items():
                            if name != "step":
                                loggers[k].log_scalar(name, v, step=step)
                r0 = histories[0][-1]
                bar.set_postfix({k: f"{r0[k]:.3g}" for k in ("loss_actor", "loss_qvalue", "v_col") if k in r0})
                sums, n_in_window, t_window = {}, 0, time.perf_counter()
            if ckpt_now:
                for k, o in enumerate(opened):
                    extra = {"fused": {"optim": engine.state_dict(k), "sampler": sampler.state_dict()[k]}}
                    last_good[k] = _save_checkpoint(o.run, o.run_dir, step, extra)
    finally:
        bar.close()
    out = []
    for k, o in enumerate(opened):
        actor_path = save_actor(o.run.actor, o.run_dir / "actor.pt", metadata=_actor_meta(o.run, step))
        out.append(
            TrainResult(run_dir=o.run_dir, step=step, actor_path=actor_path, history=histories[k], resumed_from=start)
        )
    return out


def synthetic_rows(
    n_episodes: int, outcome: str, *, obs_dim: int = 8, length: int = 8, seed: int = 0, first_episode: int = 0
) -> TensorDict:
    """A tiny navigation-like data set for tests and smoke runs (no simulator).

    Episodes of ``length`` steps; feature 0 is the progress ``t / length``, feature 1 a cluster tag
    (+1 for ``"exp"`` episodes, -1 for ``"col"``) plus noise, the rest noise. Rewards: 0.1 per step,
    +10 at the last step of exp episodes (success), -10 at the last step of col episodes (crash).
    Actions: exp drives fast and straight (v ~ 0.4 m/s), col turns hard (w ~ +-1.2 rad/s).
    """
    if outcome not in ("exp", "col"):
        raise ValueError(f"outcome must be 'exp' or 'col' (got {outcome!r})")
    g = torch.Generator().manual_seed(seed)
    n = n_episodes * length
    t = torch.arange(length).repeat(n_episodes)
    sign = 1.0 if outcome == "exp" else -1.0
    frames = 0.3 * torch.randn(n_episodes, length + 1, obs_dim, generator=g)
    frames[..., 0] = torch.arange(length + 1).float() / length
    frames[..., 1] = sign + 0.2 * torch.randn(n_episodes, length + 1, generator=g)
    obs_t = frames[:, :-1].reshape(n, obs_dim)
    obs_next = frames[:, 1:].reshape(n, obs_dim)
    last = t == length - 1
    reward = torch.full((n, 1), 0.1)
    reward[last] = 10.0 * sign
    if outcome == "exp":
        v = 0.4 + 0.05 * torch.randn(n, generator=g)
        w = 0.2 * torch.randn(n, generator=g)
    else:
        v = 0.25 + 0.05 * torch.randn(n, generator=g)
        w = 1.2 * torch.sign(torch.randn(n, generator=g)) + 0.1 * torch.randn(n, generator=g)
    action = torch.stack([v.clamp(0, 0.5), w.clamp(-math.pi / 2, math.pi / 2)], -1)
    term = last.unsqueeze(-1)
    return TensorDict(
        {
            OBSERVATION: obs_t,
            ACTION: action,
            IS_EXP: torch.full((n, 1), outcome == "exp"),
            EPISODE: torch.arange(first_episode, first_episode + n_episodes).repeat_interleave(length)[:, None],
            STEP: t[:, None],
            ("next", OBSERVATION): obs_next,
            ("next", "reward"): reward,
            ("next", "terminated"): term,
            ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "done"): term.clone(),
            ("next", "success"): term & (outcome == "exp"),
            ("next", "collision"): term & (outcome == "col"),
        },
        [n],
    )
