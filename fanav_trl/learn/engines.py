"""The update engines: what advances K runs by one training step each, behind one small interface.

* :class:`ReferenceEngine` -- each run through its own TorchRL loss, replay buffers and optimizers,
  one after another (the reference semantics; methods without a fused phase also stack this way);
* :class:`StackedEngine` -- K runs through the fused update of :mod:`fanav_trl.learn.fused` (stacked
  parameters, one index sampler, fused Adam, non-finite losses flagged on the device).

:class:`Engine` is the interface :func:`fanav_trl.learn.fit.fit` drives; :class:`NonFiniteLoss` is
what an engine raises for a loss that is not finite (``fit`` turns it into the run's stop message).
Engines hold :class:`~fanav_trl.learn.run.Run` objects and know nothing of run folders, logging or
checkpoint files.

Examples:
    >>> import torch
    >>> from fanav_trl.learn.engines import ReferenceEngine
    >>> from fanav_trl.learn.run import Run
    >>> from fanav_trl.learn.synthetic import synthetic_rows
    >>> from fanav_trl.learn.trainconfig import TrainConfig
    >>> data = {"exp": synthetic_rows(20, "exp"), "col": synthetic_rows(5, "col", seed=1)}
    >>> cfgs = [TrainConfig(method="iql_ca", seed=s, hidden=(16, 16), batch_size=16, ratio=0.25) for s in (0, 1)]
    >>> engine = ReferenceEngine([Run(c, data, torch.device("cpu")) for c in cfgs])
    >>> losses = engine.step()
    >>> sorted(losses), losses["loss_actor"].shape, losses["col_rows"].tolist()  # 25% of 16 rows
    (['col_rows', 'loss_actor', 'loss_qvalue', 'loss_value'], torch.Size([2]), [4.0, 4.0])
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch

from fanav_trl.learn.fused import FusedData, StackedIQL, StackedSampler
from fanav_trl.learn.run import Run

__all__ = ["Engine", "NonFiniteLoss", "ReferenceEngine", "StackedEngine"]


class NonFiniteLoss(Exception):
    """A loss of run ``run`` (index in the engine's runs) was not finite at ``step`` (``value`` if known)."""

    def __init__(self, name: str, run: int, step: int, value: float | None = None):
        super().__init__(f"{name} is {'not finite' if value is None else value} at step {step}")
        self.name, self.run, self.step, self.value = name, run, step, value


class Engine(Protocol):
    """What :func:`fit` drives: one update of K runs at a time.

    ``step()`` returns per-run losses ``[K]`` (tensors; ``col_rows`` is the critic batch's collision
    count) and may raise :class:`NonFiniteLoss`; ``check_finite()`` raises it for a non-finite loss
    an engine flags on the device; ``sync()`` makes every run's TorchRL modules hold the current
    parameters (before diagnostics and checkpoints); ``state_dict()`` is, per run, the engine's part
    of its checkpoint beside :meth:`Run.state_dict`, which ``load_state_dict(ckpts, step)`` restores.
    ``mean_dtype``: the dtype the logged window means of the losses are divided in.
    """

    runs: list[Run]
    mean_dtype: torch.dtype

    @property
    def actors(self) -> list: ...

    def step(self) -> dict[str, torch.Tensor]: ...

    def check_finite(self) -> None: ...

    def sync(self) -> None: ...

    def state_dict(self) -> list[dict]: ...

    def load_state_dict(self, ckpts: Sequence[dict], step: int) -> None: ...

    def log_extra(self) -> dict[str, float]: ...


class ReferenceEngine:
    """Runs updated one after another through their TorchRL losses, replay buffers and optimizers.

    A step of run ``k`` follows its method's spec (:mod:`fanav_trl.learn.methods`): on the critic
    batch each phase ``p`` of ``spec.phases`` (``loss.<p>_loss``, optimizer ``p``; IQL: V then Q),
    the soft update of the loss's target nets, then the actor on its batch (Algorithm 1 for the IQL
    methods). The runs share nothing (each samples from its own buffers; no step draws from torch's
    global generator), so K runs stepped here equal K separate runs bit for bit: this is the stacked
    path of methods without a fused phase. Everything it holds lives in the runs (their checkpoints
    cover it), so its own state is empty; a non-finite loss stops the step before that loss's
    optimizer step. The runs of one engine log the same losses, i.e. share their method's phases
    (:func:`~fanav_trl.learn.training.train_stack` gives each such method an engine of its own).
    """

    mean_dtype = torch.float64  # window means as Python floats (the float32 sums divided in double)

    def __init__(self, runs: Run | Sequence[Run]):
        self.runs = [runs] if isinstance(runs, Run) else list(runs)
        self.run = self.runs[0]
        self.step_count = 0

    @property
    def actors(self) -> list:
        return [r.actor for r in self.runs]

    def step(self) -> dict[str, torch.Tensor]:
        """One training step of every run; returns detached losses ``[K]``."""
        self.step_count += 1
        per_run = [self._step_one(k, run) for k, run in enumerate(self.runs)]
        return {name: torch.stack([o[name] for o in per_run]) for name in per_run[0]}

    def _step_one(self, k: int, run: Run) -> dict[str, torch.Tensor]:
        step, loss, opt = self.step_count, run.loss, run.optim
        out: dict[str, torch.Tensor] = {}

        def descend(name: str, value: torch.Tensor, optim: torch.optim.Optimizer, steps: bool = True) -> None:
            if not bool(torch.isfinite(value)):
                raise NonFiniteLoss(name, k, step, value.item())
            if steps:
                optim.zero_grad(set_to_none=True)
                value.backward()
                optim.step()
            out[name] = value.detach()

        mix = None
        if run.critic_rb is not None:
            mix = run.prep(run.critic_rb.sample())
            out["col_rows"] = torch.tensor(float(run.critic_rb.last_col_count))
            for phase in run.spec.phases:
                descend(f"loss_{phase}", getattr(loss, f"{phase}_loss")(mix)[0], opt[phase],
                        run.spec.steps_phase(phase, run.cfg, step))  # fmt: skip
            if run.updater is not None:
                run.updater.step()
        batch = run.prep(run.actor_rb.sample()) if run.actor_rb is not None else mix
        descend("loss_actor", loss.actor_loss(batch)[0], opt["actor"])
        return out

    def check_finite(self) -> None:
        pass  # checked in every step

    def sync(self) -> None:
        pass  # the run's modules are the trained ones

    def state_dict(self) -> list[dict]:
        return [{} for _ in self.runs]

    def load_state_dict(self, ckpts: Sequence[dict], step: int) -> None:
        self.step_count = int(step)  # the run itself was restored from its checkpoint

    def log_extra(self) -> dict[str, float]:
        return {}


class StackedEngine:
    """K runs updated together by the fused update (:class:`~fanav_trl.learn.fused.StackedIQL` or the
    subclass of the runs' phase set, on batches from one :class:`~fanav_trl.learn.fused.StackedSampler`);
    its checkpoint part per run is ``{"fused": {"optim": ..., "sampler": ...}}``."""

    mean_dtype = torch.float32  # window means divided on the device, in the losses' dtype

    def __init__(self, runs: Sequence[Run]):
        self.runs = list(runs)
        self.K = len(self.runs)
        self.engine = StackedIQL.from_runs(self.runs)
        self.sampler = StackedSampler.from_runs(self.runs, FusedData.from_run(self.runs[0]))

    @property
    def actors(self) -> list:
        return [r.actor for r in self.runs]

    def step(self) -> dict[str, torch.Tensor]:
        mix, act = self.sampler.sample()
        losses = self.engine.step(mix, act)
        if mix is not None:
            losses["col_rows"] = self.sampler.last_col_count
        for name in ("entropy", "infeasible_share"):  # the losses only, as ReferenceEngine returns
            losses.pop(name, None)
        return losses

    def check_finite(self) -> None:
        bad = self.engine.check_finite()
        if bad is not None:
            name, k, s = bad
            raise NonFiniteLoss(name, k, s)

    def sync(self) -> None:
        for k, run in enumerate(self.runs):
            self.engine.write_back(k, run.loss)

    def state_dict(self) -> list[dict]:
        samplers = self.sampler.state_dict()
        return [{"fused": {"optim": self.engine.state_dict(k), "sampler": samplers[k]}} for k in range(self.K)]

    def load_state_dict(self, ckpts: Sequence[dict], step: int) -> None:
        states = []
        for k, (run, sd) in enumerate(zip(self.runs, ckpts)):
            fz = sd.get("fused")
            if fz is None:
                raise ValueError(
                    f"the checkpoint of run {k} ({run.cfg.run_dir}) holds no fused state (written with "
                    "fused=False, or before its method had a fused phase set); use another run_dir"
                )
            self.engine.load_params(k, run.loss)
            self.engine.load_run_state(k, fz["optim"])
            states.append(fz["sampler"])
        self.sampler.load_state_dict(states, step=int(step))
        self.engine.step_count.fill_(int(step))

    def log_extra(self) -> dict[str, float]:
        return {"stack_size": float(self.K)}  # updates_per_s is then the steps/s of each run of the stack

