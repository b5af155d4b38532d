"""A risk critic Q_risk(s, a) = P(collision) and its TorchRL loss (Recovery RL's safety critic, offline).

:class:`RiskCriticLoss` trains an ensemble of ``num_risk_nets`` critics (2, as Recovery RL's ``qrisk``)
that output a logit ``z(s, a)``; the risk is ``sigmoid(z)``, in (0, 1) by construction.  The cost of a
transition is the collision indicator ``c = ("next", "collision")`` (True only on the last row of a
D_col episode, see :mod:`fanav_trl.keys`), and the target is Recovery RL's

    y = c + (1 - c) * (1 - terminated) * gamma_risk * max_i sigmoid(z_target_i(s', a'))

(the max of the target critics: the pessimistic one), i.e. the ``gamma_risk``-discounted probability
of a collision from (s, a) on.  ``a'`` is the data's next action (``("next", "action")``, see
:func:`with_next_action`: the risk of acting like the data from s' on), or, when an ``actor_network``
is given, that actor's action at s': sampled (``actor_exploration="random"``, Recovery RL's choice) or its
deterministic action (``"deterministic"``: the risk of (s, a) and then acting as a deterministic actor
does, the question a shield around that actor asks).

**Loss (the choice of range).**  Binary cross-entropy on logits against the soft target y (``y`` in
[0, 1]): the output is a probability by construction, the loss is proper for probabilities, and its
gradient does not vanish where the sigmoid saturates (the regression of a sigmoid on y, Recovery RL's
MSE, stalls there).

**Actions the data never took.** A critic fitted only on the data's actions extrapolates elsewhere, and
a shield that picks the lowest-risk candidate would pick exactly the actions whose risk was
underestimated there. So every update also draws ``num_sampled_actions`` actions per state uniformly in
the action box (default 1: an unbiased sample of the penalty) and adds ``conservative_weight`` x the
mean BCE of their logits against 1 (``loss_conservative``). Its fixed point is a pseudo-count prior:
with data density p(a|s) and the uniform density u(a), the fitted risk is
``(p * y + w * u * 1) / (p + w * u)`` (w the weight) for a critic that could tell every action apart.
A network barely tells the actions of one state apart, though, and then each state's minimiser of
``BCE(r, y) + w BCE(r, 1)`` is ``(y + w) / (1 + w)``: on D_exp rows, whose target bootstraps as
``y = gamma_risk r``, that is a floor ``r = w / (1 + w - gamma_risk)`` (0.40 at the defaults w = 0.1,
gamma_risk = 0.85: exactly the held-out D_exp risk of ``results/shield/risk_critic_rl_col50/log.csv``).
It is a CQL-like penalty that only raises risk (bounded: a BCE, not an unbounded logit gap), so an
action the data never took is never *preferred* for lack of evidence, at the price of that floor (a
shield's eps must lie above it). ``conservative_weight=0`` turns it off.

:class:`RiskCritic` holds the trained nets for inference (``risk(obs, action) -> [M]``, max over the
nets as in the target); :func:`save_risk_critic` / :func:`load_risk_critic` write and read it as plain
tensors (``torch.load(weights_only=True)``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.objectives import SoftUpdate
    >>> from fanav_trl.learn.risk import RiskCritic, RiskCriticLoss, make_risk_network
    >>> _ = torch.manual_seed(0)
    >>> n_obs, B = 6, 8
    >>> loss = RiskCriticLoss(make_risk_network(n_obs, 2, (32, 32)), action_low=[0.0, -1.5708],
    ...                       action_high=[0.5, 1.5708], gamma_risk=0.85)
    >>> updater = SoftUpdate(loss, tau=0.005)                               # the target critics
    >>> collided = torch.arange(B).unsqueeze(-1) == B - 1                  # the last row hits a wall
    >>> data = TensorDict({
    ...     "observation": torch.randn(B, n_obs),
    ...     "action": torch.rand(B, 2) * torch.tensor([0.5, 3.0]) - torch.tensor([0.0, 1.5]),
    ...     ("next", "observation"): torch.randn(B, n_obs),
    ...     ("next", "action"): torch.zeros(B, 2),
    ...     ("next", "collision"): collided,
    ...     ("next", "terminated"): collided,
    ... }, [B])
    >>> out = loss(data)
    >>> sorted(out.keys())
    ['loss_conservative', 'loss_risk', 'risk_mean', 'risk_target_mean']
    >>> (out["loss_risk"] + out["loss_conservative"]).backward()
    >>> updater.step()
    >>> critic = RiskCritic.from_loss(loss)
    >>> p = critic(data["observation"], data["action"])
    >>> p.shape, bool(((p > 0) & (p < 1)).all())
    (torch.Size([8]), True)
    >>> loss.set_keys(cost=("next", "unsafe"))  # read the cost from another entry
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torch.nn import functional as F
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP
from torchrl.objectives import LossModule

from fanav_trl.files import atomic_write
from fanav_trl.keys import ACTION, EPISODE, NEXT, NEXT_COLLISION, NEXT_OBSERVATION, NEXT_TERMINATED, OBSERVATION

__all__ = [
    "RISK_FORMAT",
    "RISK_LOGIT",
    "RiskCritic",
    "RiskCriticLoss",
    "load_risk_critic",
    "make_risk_network",
    "save_risk_critic",
    "with_next_action",
]

RISK_FORMAT = "fanav_trl.risk_critic/1"
RISK_LOGIT = "risk_logit"
NEXT_ACTION = (NEXT, ACTION)
LOGIT_CLAMP = 15.0  # |z| cap at inference: float32 sigmoid(15) = 1 - 3.1e-7, so a risk is never exactly 0 or 1


def make_risk_network(obs_dim: int, act_dim: int = 2, hidden: Sequence[int] = (256, 256)) -> TensorDictModule:
    """z(s, a): ReLU MLP over ``cat(observation, action)`` -> ``"risk_logit"`` [1] (risk = sigmoid(z))."""
    for name, v in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive int (got {v!r}), e.g. obs_dim=40, act_dim=2")
    hidden = tuple(hidden)
    if not hidden or any(not isinstance(h, int) or h < 1 for h in hidden):
        raise ValueError(f"hidden must be a non-empty sequence of positive ints (got {hidden!r}), e.g. (256, 256)")

    class _Cat(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.mlp = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(hidden),
                           activation_class=torch.nn.ReLU)

        def forward(self, obs: Tensor, action: Tensor) -> Tensor:
            return self.mlp(torch.cat([obs, action], -1))

    net = TensorDictModule(_Cat(), in_keys=[OBSERVATION, ACTION], out_keys=[RISK_LOGIT])
    net.fanav_config = {"obs_dim": obs_dim, "act_dim": act_dim, "hidden": list(hidden)}
    return net


def with_next_action(td: TensorDictBase) -> TensorDictBase:
    """Add ``("next", "action")``: the action of the next row of the same episode (rows of an episode are
    contiguous in a dataset store, ``"episode"`` ids them).  The last row of an episode has no next
    action; it gets its own (every D_exp / D_col episode ends terminated, where the target ignores it).
    Returns ``td`` (modified in place)."""
    if EPISODE not in td.keys():
        raise KeyError("with_next_action needs the 'episode' key (a dataset store's rows); load them with "
                       "fanav_trl.learn.data.load_dataset")
    act = td.get(ACTION)
    ep = td.get(EPISODE).reshape(-1)
    nxt = act.clone()
    if act.shape[0] > 1:
        same = (ep[1:] == ep[:-1]).unsqueeze(-1)
        nxt[:-1] = torch.where(same, act[1:], act[:-1])
    td.set(NEXT_ACTION, nxt)
    return td


class RiskCriticLoss(LossModule):
    r"""Trains Q_risk(s, a) = P(collision) on D_exp + D_col with the collision indicator as cost (module doc).

    Args:
        risk_network: a module ``(observation, action) -> "risk_logit"`` (:func:`make_risk_network`);
            ``num_risk_nets`` copies with their own initialisation are trained (parameters stacked as
            TorchRL's twin Q), each with target parameters for :class:`~torchrl.objectives.SoftUpdate`.
        action_low, action_high: the action box of the conservative samples (v [m/s], w [rad/s]).
        num_risk_nets: ensemble size (Recovery RL: 2).
        gamma_risk: discount of the risk (Recovery RL uses 0.5-0.85); effective horizon
            ``1 / (1 - gamma_risk)`` steps.
        conservative_weight: weight of the BCE-to-1 of sampled actions (0 turns it off).
        num_sampled_actions: uniform actions per state for that term.
        actor_network: if given, ``a'`` is this actor's action at s' instead of ``("next", "action")``
            (the actor is only read: its parameters are not the loss').
        actor_exploration: ``"random"`` (a sample of the actor's distribution) or ``"deterministic"``
            (its deterministic action), with ``actor_network``.
        reduction: ``"mean"`` or ``"sum"`` over rows.

    Output: ``loss_risk`` (BCE of every net on the target, summed over nets), ``loss_conservative``,
    and the detached diagnostics ``risk_mean`` (mean predicted risk on the data's actions) and
    ``risk_target_mean``.  Train on ``loss_risk + loss_conservative``.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read from the batch; change them with :meth:`set_keys`.

        Attributes:
            action: the data's action. Defaults to ``"action"``.
            next_action: the data's next action (unused with an ``actor_network``).
                Defaults to ``("next", "action")``.
            next_observation: Defaults to ``("next", "observation")``.
            cost: bool or float in [0, 1], 1 = unsafe transition. Defaults to ``("next", "collision")``.
            terminated: the episode ended at s' (no bootstrap). Defaults to ``("next", "terminated")``.
            risk_logit: where the risk network writes its logit. Defaults to ``"risk_logit"``.
        """

        action: NestedKey = ACTION
        next_action: NestedKey = NEXT_ACTION
        next_observation: NestedKey = NEXT_OBSERVATION
        cost: NestedKey = NEXT_COLLISION
        terminated: NestedKey = NEXT_TERMINATED
        risk_logit: NestedKey = RISK_LOGIT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_risk", "loss_conservative", "risk_mean", "risk_target_mean"]

    risk_network: TensorDictModule
    risk_network_params: TensorDictParams
    target_risk_network_params: TensorDictParams

    def __init__(self, risk_network: TensorDictModule, *, action_low: Sequence[float], action_high: Sequence[float],
                 num_risk_nets: int = 2, gamma_risk: float = 0.85, conservative_weight: float = 0.1,
                 num_sampled_actions: int = 1, actor_network=None, actor_exploration: str = "random",
                 reduction: str | None = None):
        super().__init__()
        if actor_exploration not in ("random", "deterministic"):
            raise ValueError(f"actor_exploration must be 'random' or 'deterministic' (got {actor_exploration!r})")
        if not isinstance(num_risk_nets, int) or num_risk_nets < 1:
            raise ValueError(f"num_risk_nets must be an int >= 1 (got {num_risk_nets!r}); Recovery RL uses 2")
        if not 0.0 <= float(gamma_risk) < 1.0:
            raise ValueError(f"gamma_risk must be in [0, 1) (got {gamma_risk!r}); Recovery RL uses 0.5-0.85")
        if not float(conservative_weight) >= 0.0:
            raise ValueError(f"conservative_weight must be >= 0 (got {conservative_weight!r}); 0 turns it off")
        if not isinstance(num_sampled_actions, int) or num_sampled_actions < 1:
            raise ValueError(f"num_sampled_actions must be an int >= 1 (got {num_sampled_actions!r})")
        self.reduction = "mean" if reduction is None else reduction
        if self.reduction not in ("mean", "sum"):
            raise ValueError(f"RiskCriticLoss reduction must be 'mean' or 'sum' (got {self.reduction!r})")
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or not bool((high > low).all()):
            raise ValueError(f"action_high {high.tolist()} must exceed action_low {low.tolist()} in every dimension")
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.num_risk_nets = int(num_risk_nets)
        self.gamma_risk = float(gamma_risk)
        self.conservative_weight = float(conservative_weight)
        self.num_sampled_actions = int(num_sampled_actions)
        self.convert_to_functional(risk_network, "risk_network", self.num_risk_nets, create_target_params=True)
        self.__dict__["actor_network"] = actor_network  # read-only here: not trained, not in the loss' parameters
        self.actor_exploration = actor_exploration
        self.fanav_config = dict(getattr(risk_network, "fanav_config", {}) or {})
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = [*self.risk_network.in_keys, self.tensor_keys.action, self.tensor_keys.next_observation,
                self.tensor_keys.cost, self.tensor_keys.terminated]
        if self.actor_network is None:
            keys.append(self.tensor_keys.next_action)
        return keys

    def _logits(self, params: TensorDictParams, obs: Tensor, action: Tensor) -> Tensor:
        """Logits of every net, ``[n_nets, *obs.shape[:-1]]`` (a loop over the few nets)."""
        out = []
        for i in range(params.shape[0]):
            td = TensorDict({OBSERVATION: obs, ACTION: action}, obs.shape[:-1])
            with params[i].to_module(self.risk_network):
                out.append(self.risk_network(td).get(self.tensor_keys.risk_logit).squeeze(-1))
        return torch.stack(out, 0)

    def _next_action(self, tensordict: TensorDictBase) -> Tensor:
        if self.actor_network is None:
            a = tensordict.get(self.tensor_keys.next_action, default=None)
            if a is None:
                raise KeyError(f"the batch has no next action {self.tensor_keys.next_action!r}; add it with "
                               "fanav_trl.learn.risk.with_next_action(rows) or pass actor_network=")
            return a
        obs_key = self.actor_network.in_keys[0]
        td = TensorDict({obs_key: tensordict.get(self.tensor_keys.next_observation)}, tensordict.batch_size)
        kind = ExplorationType.RANDOM if self.actor_exploration == "random" else ExplorationType.DETERMINISTIC
        with set_exploration_type(kind):
            return self.actor_network(td).get(ACTION)

    def _reduce(self, x: Tensor) -> Tensor:
        return x.mean() if self.reduction == "mean" else x.sum()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(OBSERVATION)
        action = tensordict.get(self.tensor_keys.action)
        cost = tensordict.get(self.tensor_keys.cost).to(obs.dtype).reshape(tensordict.batch_size)
        if bool(((cost < 0) | (cost > 1)).any()):
            raise ValueError(f"cost {self.tensor_keys.cost!r} must lie in [0, 1] (a collision indicator)")
        term = tensordict.get(self.tensor_keys.terminated).to(obs.dtype).reshape(tensordict.batch_size)
        with torch.no_grad():
            nxt_obs = tensordict.get(self.tensor_keys.next_observation)
            nxt_risk = torch.sigmoid(self._logits(self.target_risk_network_params, nxt_obs,
                                                  self._next_action(tensordict))).amax(0)
            target = cost + (1 - cost) * (1 - term) * self.gamma_risk * nxt_risk
        logits = self._logits(self.risk_network_params, obs, action)
        bce = F.binary_cross_entropy_with_logits(logits, target.expand_as(logits), reduction="none").sum(0)
        loss_risk = self._reduce(bce)
        if self.conservative_weight > 0:
            m = self.num_sampled_actions
            u = torch.rand((m, *action.shape), dtype=action.dtype, device=action.device)
            sampled = self.action_low + (self.action_high - self.action_low) * u
            z = self._logits(self.risk_network_params, obs.unsqueeze(0).expand(m, *obs.shape), sampled)
            cons = F.binary_cross_entropy_with_logits(z, torch.ones_like(z), reduction="none")  # [n, m, B]
            loss_cons = self.conservative_weight * self._reduce(cons.sum(0).mean(0))
        else:
            loss_cons = torch.zeros((), dtype=obs.dtype, device=obs.device)
        return TensorDict({
            "loss_risk": loss_risk,
            "loss_conservative": loss_cons,
            "risk_mean": torch.sigmoid(logits.detach()).amax(0).mean(),
            "risk_target_mean": target.mean(),
        })


class RiskCritic(torch.nn.Module):
    """Trained risk nets for inference: ``risk(obs [M, D], action [M, A]) -> [M]`` in (0, 1), the max over
    the nets of ``sigmoid(z_i)`` (the pessimistic net, as in the training target), logits clamped to +-15
    so that the float32 risk stays strictly inside (0, 1).  ``score_range`` is the
    open interval its values lie in, used by :class:`fanav_trl.shield.SafetyShield` to check its eps."""

    score_range = (0.0, 1.0)
    score_name = "P(collision)"

    def __init__(self, nets: Sequence[TensorDictModule], obs_dim: int, act_dim: int = 2):
        super().__init__()
        if not nets:
            raise ValueError("RiskCritic needs at least one risk network")
        self.nets = torch.nn.ModuleList(nets)
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)

    @classmethod
    def from_loss(cls, loss: RiskCriticLoss, *, target: bool = False) -> RiskCritic:
        """Copies of the loss' online nets (``target=True``: its target nets), frozen, eval mode."""
        cfg = loss.fanav_config
        if not cfg:
            raise ValueError("RiskCritic.from_loss needs a loss built on fanav_trl.learn.risk.make_risk_network")
        params = loss.target_risk_network_params if target else loss.risk_network_params
        nets = []
        for i in range(params.shape[0]):
            net = make_risk_network(cfg["obs_dim"], cfg["act_dim"], tuple(cfg["hidden"]))
            net.load_state_dict({k: v.detach().clone() for k, v in params[i].flatten_keys(".").items()})
            nets.append(net)
        return _freeze(cls(nets, cfg["obs_dim"], cfg["act_dim"]))

    @torch.no_grad()
    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        if obs.shape[-1] != self.obs_dim or action.shape[-1] != self.act_dim:
            raise ValueError(f"RiskCritic expects observations of size {self.obs_dim} and actions of size "
                             f"{self.act_dim} (got {obs.shape[-1]} and {action.shape[-1]})")
        td = TensorDict({OBSERVATION: obs, ACTION: action}, obs.shape[:-1])
        z = torch.stack([net(td.clone(False)).get(RISK_LOGIT).squeeze(-1) for net in self.nets], 0)
        return torch.sigmoid(z.clamp(-LOGIT_CLAMP, LOGIT_CLAMP)).amax(0)


def _freeze(m: torch.nn.Module) -> torch.nn.Module:
    m.eval()
    for p in m.parameters():
        p.requires_grad_(False)
    return m


def save_risk_critic(critic: RiskCritic | RiskCriticLoss, path: str | os.PathLike, metadata: dict | None = None
                     ) -> Path:  # fmt: skip
    """Write a risk critic (or a loss' online nets) to ``path``: tensors and plain data only, so
    ``torch.load(path, weights_only=True)`` reads it and :func:`load_risk_critic` rebuilds it."""
    if isinstance(critic, RiskCriticLoss):
        critic = RiskCritic.from_loss(critic)
    cfg = dict(critic.nets[0].fanav_config)
    cfg["num_nets"] = len(critic.nets)
    payload = {"format": RISK_FORMAT, "config": cfg, "metadata": dict(metadata or {}),
               "state_dict": {k: v.detach().cpu().clone() for k, v in critic.state_dict().items()}}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: torch.save(payload, tmp))
    return path


def load_risk_critic(path: str | os.PathLike) -> RiskCritic:
    """Rebuild a :class:`RiskCritic` written by :func:`save_risk_critic` (``weights_only=True``); the file's
    metadata lands in ``critic.metadata``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"risk critic file {path} does not exist; train one with recipes/risk_critic.py")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != RISK_FORMAT:
        raise ValueError(f"{path} is not a fanav_trl risk critic (format {RISK_FORMAT!r}); use save_risk_critic")
    cfg = payload["config"]
    nets = [make_risk_network(int(cfg["obs_dim"]), int(cfg["act_dim"]), tuple(cfg["hidden"]))
            for _ in range(int(cfg["num_nets"]))]
    critic = RiskCritic(nets, int(cfg["obs_dim"]), int(cfg["act_dim"]))
    critic.load_state_dict(payload["state_dict"])
    critic.metadata = dict(payload.get("metadata", {}))
    return _freeze(critic)
