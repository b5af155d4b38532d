"""The training methods as data: what each one's critic and actor train on, and with which loss.

Every method is one :class:`MethodSpec` in :data:`METHODS`; the reference update
(:mod:`fanav_trl.learn.training`), the fused engine (:mod:`fanav_trl.learn.fused`) and the recipes read
the spec and never branch on a method's name. A method is

* a **critic** data source (``critic_data``): the batch of the phases before the actor step --
  ``"exp"`` (D_exp only), ``"mixed"`` (D_exp and D_col at the run's ``ratio`` rho, exactly
  ``floor(rho B) + Bernoulli(frac)`` collision rows a batch), ``"union"`` (D_exp + D_col at their
  natural share), ``"balanced"`` (half D_exp, half D_col, whatever the run's ``ratio``), or ``None``
  (no such phases: behaviour cloning);
* an **actor** data source (``actor_data``): ``"exp"`` or ``"union"`` (natural share) for Algorithm
  1's separate actor batch, or ``"critic"``: the actor always reuses the critic batch (DWBC, whose
  weights come from the discriminator on the same rows);
* an **actor mask** (``actor_mask``): ``"exp"`` -- the actor imitates only the ``is_exp`` rows of
  its batch (also when it reuses the critic batch, ``actor_batch="shared"``) -- or ``"all"``;
* the TorchRL **loss class** of the reference update. A loss that reads an ``actor_mask`` key
  (:class:`~fanav_trl.learn.losses.FailureAwareIQLLoss`, ``BCLoss``) goes with ``actor_mask="exp"``,
  one that does not (``IQLLoss``) with ``"all"``, so that both engines mask the same rows.

What an engine needs from the loss class (its **update protocol**; TorchRL's own ``IQLLoss`` gets
the IQL one here, every other loss declares it as class attributes):

* ``update_phases``: the phases run on the critic batch, in order. Phase ``p`` is the loss's
  ``<p>_loss(batch)`` method, stepped by an Adam optimizer (named ``p``) over
  ``loss.<p>_network_params`` at ``TrainConfig.lr`` (or the field ``phase_lr[p]`` names), once every
  update (or once every N, N the field ``phase_every[p]`` names: the loss is still computed and logged
  at every update); its logged loss is ``loss_<p>``. After them every ``target_*_params`` of the loss is soft-updated
  (``tau``), then the actor steps on ``actor_loss``. IQL: ``("value", "qvalue")``; BC: ``()``.
* ``from_config(actor, cfg, obs_dim, act_dim)``: the loss with its networks, built from a
  :class:`~fanav_trl.learn.run.TrainConfig` (the IQL one for ``IQLLoss``: twin Q and V of
  ``cfg.hidden``, ``expectile``, ``temperature``, TD(0) at ``gamma``).
* ``fused_update``: the phase set of :mod:`fanav_trl.learn.fused` that computes this loss by hand
  (``"iql"``: expectile V, TD(0) twin Q, advantage-weighted actor; ``"bc"``; ``"fisor"``: IQL's plus
  the feasibility critics and FISOR's actor weights, :class:`~fanav_trl.learn.fused.StackedFISOR`;
  ``"dwbc"``: discriminator and weighted BC, :class:`~fanav_trl.learn.fused.StackedDWBC`), or
  ``None``: the stacked engine then runs the K runs' reference losses one after another inside one
  step (same batches, same numbers as :func:`~fanav_trl.learn.training.train` with ``fused=False``;
  ``precision`` and ``compile`` apply to fused phases only, so such runs train in float32, eagerly).

``has_critic`` (the method trains IQL's reward critics V and twin Q, which the value diagnostics
read) follows from the phases.

Adding a method: one loss class if the existing ones do not cover it, and one entry here (or
``register_method(MethodSpec(...))`` from outside the package).

Examples:
    >>> from fanav_trl.learn.methods import METHODS
    >>> METHODS["iql_ca"].critic_ratio(0.015), METHODS["iql_so"].critic_ratio(0.015)
    (0.015, 0.0)
    >>> METHODS["iql_dm"].critic_ratio(0.015), METHODS["iql_dm"].actor_ratio()
    ('natural', 'natural')
    >>> METHODS["bc"].has_critic, METHODS["bc"].display
    (False, 'BC')
    >>> METHODS["dwbc"].critic_ratio(0.015), METHODS["dwbc"].phases, METHODS["dwbc"].fused
    (0.5, ('discriminator',), 'dwbc')
    >>> METHODS["fisor"].phases
    ('value', 'qvalue', 'feasibility_value', 'feasibility_qvalue')
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from torchrl.objectives import IQLLoss

from fanav_trl.learn.dwbc import DWBCLoss
from fanav_trl.learn.feasibility import FeasibilityIQLLoss
from fanav_trl.learn.losses import BCLoss, FailureAwareIQLLoss, iql_from_config

__all__ = [
    "CRITIC_DATA",
    "ACTOR_DATA",
    "ACTOR_MASKS",
    "FUSED_UPDATES",
    "COST_PHASE_SETS",
    "MethodSpec",
    "METHODS",
    "register_method",
    "method_spec",
]

CRITIC_DATA = ("exp", "mixed", "union", "balanced")
ACTOR_DATA = ("exp", "union", "critic")
ACTOR_MASKS = ("exp", "all")
FUSED_UPDATES = ("iql", "bc", "fisor", "dwbc")
COST_PHASE_SETS = ("fisor",)  # fused phase sets that read the per-row cost (FusedData(with_cost=True))
IQL_PHASES = ("value", "qvalue")


def _masks_rows(loss: type) -> bool:
    """Whether ``loss`` reads an ``actor_mask`` key (imitates only the flagged rows)."""
    keys = getattr(loss, "default_keys", None)
    return keys is not None and "actor_mask" in {f.name for f in dataclasses.fields(keys)}


def _declared(loss: type, name: str):
    """``loss``'s own update-protocol attribute ``name``, or TorchRL IQLLoss's (``None`` if neither)."""
    if hasattr(loss, name):
        return getattr(loss, name)
    if issubclass(loss, IQLLoss):
        if name == "update_phases":
            return IQL_PHASES
        if name == "from_config":
            return lambda *a: iql_from_config(loss, *a)
        if name == "fused_update":  # TorchRL's IQLLoss itself; a subclass may change the objective
            return "iql" if loss is IQLLoss else None
    return None


@dataclass(frozen=True)
class MethodSpec:
    """One training method (see the module doc).

    ``name``: the ``TrainConfig.method`` value (also the run folder name the recipes use);
    ``display``: the name in tables and figures.
    """

    name: str
    display: str
    loss: type
    critic_data: str | None  # "exp" | "mixed" | "union" | "balanced" | None (no critic-batch phases)
    actor_data: str = "exp"  # "exp" | "union": the rows of the separate actor batch | "critic"
    actor_mask: str = "all"  # "exp": the actor imitates only is_exp rows of its batch | "all"

    def __post_init__(self):
        def bad(field, why):
            raise ValueError(f"MethodSpec {self.name!r}: {field}={getattr(self, field)!r} {why}")

        if self.critic_data is not None and self.critic_data not in CRITIC_DATA:
            bad("critic_data", f"must be one of {CRITIC_DATA} or None")
        if self.actor_data not in ACTOR_DATA:
            bad("actor_data", f"must be one of {ACTOR_DATA}")
        if self.actor_mask not in ACTOR_MASKS:
            bad("actor_mask", f"must be one of {ACTOR_MASKS}")
        if not isinstance(self.loss, type):
            bad("loss", "must be a LossModule class")
        if _declared(self.loss, "update_phases") is None or _declared(self.loss, "from_config") is None:
            bad("loss", "must declare update_phases and from_config (see fanav_trl.learn.methods), or be an IQLLoss")
        if self.phases and self.critic_data is None:
            bad("critic_data", f"is None but {self.loss.__name__} has critic phases {self.phases}; name their data")
        if not self.phases and self.critic_data is not None:
            bad("critic_data", f"names data but {self.loss.__name__} has no critic phases (BCLoss-like); use None")
        if self.actor_data == "critic" and self.critic_data is None:
            bad("actor_data", "'critic' reuses the critic batch, but the method has none")
        if self.fused is not None and self.fused not in FUSED_UPDATES:
            bad("loss", f"declares fused_update={self.fused!r}; use one of {FUSED_UPDATES} or None")
        if _masks_rows(self.loss) != (self.actor_mask == "exp"):
            bad("actor_mask", f"disagrees with {self.loss.__name__} (a loss with an actor_mask key goes with 'exp')")

    @property
    def phases(self) -> tuple[str, ...]:
        """The loss's critic-batch phases, in order (see the module doc)."""
        return tuple(_declared(self.loss, "update_phases"))

    @property
    def build(self) -> Callable:
        """``build(actor, cfg, obs_dim, act_dim)`` -> the method's loss module with its networks."""
        return _declared(self.loss, "from_config")

    @property
    def fused(self) -> str | None:
        """The fused phase set implementing the loss (one of :data:`FUSED_UPDATES`), or None (generic path)."""
        return _declared(self.loss, "fused_update")

    @property
    def phase_lr(self) -> dict[str, str]:
        """Per phase, the TrainConfig field holding its learning rate (default ``"lr"``)."""
        declared = getattr(self.loss, "phase_lr", None) or {}
        return {p: declared.get(p, "lr") for p in (*self.phases, "actor")}

    @property
    def phase_every(self) -> dict[str, str | None]:
        """Per critic-batch phase, the TrainConfig field holding N of "its optimiser steps once every N
        updates", or None (every update)."""
        declared = getattr(self.loss, "phase_every", None) or {}
        return {p: declared.get(p) for p in self.phases}

    def steps_phase(self, phase: str, cfg, step: int) -> bool:
        """Whether ``phase``'s optimiser steps at update ``step`` (counted from 1) of a run with ``cfg``."""
        field = self.phase_every[phase]
        return field is None or step % int(getattr(cfg, field)) == 0

    @property
    def has_critic(self) -> bool:
        """Whether the method trains IQL's reward critics (V and twin Q; the value diagnostics read them)."""
        return set(IQL_PHASES) <= set(self.phases)

    def critic_ratio(self, ratio: float | str) -> float | str | None:
        """The critic batch's collision share for a run's ``ratio`` (``"natural"``: the union's own
        share), or None without a critic batch."""
        if self.critic_data is None:
            return None
        return {"exp": 0.0, "mixed": ratio, "union": "natural", "balanced": 0.5}[self.critic_data]

    def actor_ratio(self) -> float | str | None:
        """The separate actor batch's collision share: 0.0 (D_exp only), ``"natural"``, or None when
        the actor reuses the critic batch (``actor_data="critic"``)."""
        return {"exp": 0.0, "union": "natural", "critic": None}[self.actor_data]

    def needs_collisions(self, ratio: float | str) -> bool:
        """Whether a run with this ``ratio`` samples D_col rows at all (D_col must then be non-empty)."""
        return self.actor_data == "union" or self.critic_ratio(ratio) not in (None, 0, 0.0)


METHODS: dict[str, MethodSpec] = {
    "bc": MethodSpec("bc", "BC", BCLoss, critic_data=None, actor_mask="exp"),
    "iql_dm": MethodSpec("iql_dm", "IQL-DM", IQLLoss, critic_data="union", actor_data="union"),
    "iql_so": MethodSpec("iql_so", "IQL-SO", IQLLoss, critic_data="exp"),
    "iql_ca": MethodSpec("iql_ca", "IQL-CA", FailureAwareIQLLoss, critic_data="mixed", actor_mask="exp"),
    # FISOR-style (Zheng et al. 2024): reward + feasibility critics and the actor on the whole data
    "fisor": MethodSpec("fisor", "FISOR-style", FeasibilityIQLLoss, critic_data="union", actor_data="union"),
    # DWBC (Xu et al. 2022): discriminator D_exp vs D_col on balanced batches, the policy on the same rows
    "dwbc": MethodSpec("dwbc", "DWBC", DWBCLoss, critic_data="balanced", actor_data="critic"),
}


def register_method(spec: MethodSpec) -> MethodSpec:
    """Add ``spec`` to :data:`METHODS` (a name already taken is refused)."""
    if spec.name in METHODS:
        raise ValueError(f"method {spec.name!r} is already registered; choose another name")
    METHODS[spec.name] = spec
    return spec


def method_spec(name: str) -> MethodSpec:
    """The spec of method ``name``, or a one-line error listing the known ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}") from None
