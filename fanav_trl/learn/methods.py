"""The training methods as data: what each one's critic and actor train on, and with which loss.

Every method is one :class:`MethodSpec` in :data:`METHODS`; the reference update
(:mod:`fanav_trl.learn.training`), the fused engine (:mod:`fanav_trl.learn.fused`) and the recipes read
the spec and never branch on a method's name. A method is

* a **critic** data source (``critic_data``): ``"exp"`` (D_exp only), ``"mixed"`` (D_exp and D_col at
  the run's ``ratio`` rho, exactly ``floor(rho B) + Bernoulli(frac)`` collision rows a batch),
  ``"union"`` (D_exp + D_col at their natural share), or ``None`` (no critics: behaviour cloning);
* an **actor** data source for Algorithm 1's separate actor batch (``actor_data``): ``"exp"`` or
  ``"union"`` (natural share);
* an **actor mask** (``actor_mask``): ``"exp"`` -- the actor imitates only the ``is_exp`` rows of
  its batch (also when it reuses the critic batch, ``actor_batch="shared"``) -- or ``"all"``;
* the TorchRL **loss class** of the reference update: an :class:`~torchrl.objectives.IQLLoss`
  (sub)class for methods with critics, :class:`~fanav_trl.learn.losses.BCLoss` without. A loss that
  reads an ``actor_mask`` key (:class:`~fanav_trl.learn.losses.FailureAwareIQLLoss`, ``BCLoss``) goes
  with ``actor_mask="exp"``, one that does not (``IQLLoss``) with ``"all"``, so that both engines
  mask the same rows.

Adding a method: one loss class if the existing ones do not cover it, and one entry here (or
``register_method(MethodSpec(...))`` from outside the package). The fused engine implements the
IQL losses (expectile V, TD(0) twin Q, advantage-weighted actor) and BC; a method with another
objective needs its own fused phase or runs with ``fused=False``.

Examples:
    >>> from fanav_trl.learn.methods import METHODS
    >>> METHODS["iql_ca"].critic_ratio(0.015), METHODS["iql_so"].critic_ratio(0.015)
    (0.015, 0.0)
    >>> METHODS["iql_dm"].critic_ratio(0.015), METHODS["iql_dm"].actor_ratio()
    ('natural', 'natural')
    >>> METHODS["bc"].has_critic, METHODS["bc"].display
    (False, 'BC')
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from torchrl.objectives import IQLLoss

from fanav_trl.learn.losses import BCLoss, FailureAwareIQLLoss

__all__ = ["CRITIC_DATA", "ACTOR_DATA", "ACTOR_MASKS", "MethodSpec", "METHODS", "register_method", "method_spec"]

CRITIC_DATA = ("exp", "mixed", "union")
ACTOR_DATA = ("exp", "union")
ACTOR_MASKS = ("exp", "all")


def _masks_rows(loss: type) -> bool:
    """Whether ``loss`` reads an ``actor_mask`` key (imitates only the flagged rows)."""
    keys = getattr(loss, "default_keys", None)
    return keys is not None and "actor_mask" in {f.name for f in dataclasses.fields(keys)}


@dataclass(frozen=True)
class MethodSpec:
    """One training method (see the module doc).

    ``name``: the ``TrainConfig.method`` value (also the run folder name the recipes use);
    ``display``: the name in tables and figures.
    """

    name: str
    display: str
    loss: type
    critic_data: str | None  # "exp" | "mixed" | "union" | None (no critics)
    actor_data: str = "exp"  # "exp" | "union": the rows of the separate actor batch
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
        if self.has_critic and not issubclass(self.loss, IQLLoss):
            bad("loss", "must be an IQLLoss (sub)class for a method with critics")
        if not self.has_critic and not issubclass(self.loss, BCLoss):
            bad("loss", "must be BCLoss (or a subclass) for a method without critics")
        if _masks_rows(self.loss) != (self.actor_mask == "exp"):
            bad("actor_mask", f"disagrees with {self.loss.__name__} (a loss with an actor_mask key goes with 'exp')")

    @property
    def has_critic(self) -> bool:
        return self.critic_data is not None

    def critic_ratio(self, ratio: float | str) -> float | str | None:
        """The critic batch's collision share for a run's ``ratio`` (``"natural"``: the union's own
        share), or None without critics."""
        if self.critic_data is None:
            return None
        return {"exp": 0.0, "mixed": ratio, "union": "natural"}[self.critic_data]

    def actor_ratio(self) -> float | str:
        """The separate actor batch's collision share: 0.0 (D_exp only) or ``"natural"``."""
        return 0.0 if self.actor_data == "exp" else "natural"

    def needs_collisions(self, ratio: float | str) -> bool:
        """Whether a run with this ``ratio`` samples D_col rows at all (D_col must then be non-empty)."""
        return self.actor_data == "union" or self.critic_ratio(ratio) not in (None, 0, 0.0)


METHODS: dict[str, MethodSpec] = {
    "bc": MethodSpec("bc", "BC", BCLoss, critic_data=None, actor_mask="exp"),
    "iql_dm": MethodSpec("iql_dm", "IQL-DM", IQLLoss, critic_data="union", actor_data="union"),
    "iql_so": MethodSpec("iql_so", "IQL-SO", IQLLoss, critic_data="exp"),
    "iql_ca": MethodSpec("iql_ca", "IQL-CA", FailureAwareIQLLoss, critic_data="mixed", actor_mask="exp"),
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
