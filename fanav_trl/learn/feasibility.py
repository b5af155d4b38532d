r"""FISOR-style feasibility-guided IQL (:class:`FeasibilityIQLLoss`): an IQL reward critic, a
Hamilton-Jacobi feasibility critic on the collision cost, and an actor whose advantage weights switch
branch on the feasibility of the state.

Taken from FISOR (Zheng et al., "Safe Offline Reinforcement Learning with Feasibility-Guided
Diffusion Model", ICLR 2024; ``ZhengYinan-AIR/FISOR``, ``jaxrl5/agents/fisor/fisor.py``,
``jaxrl5/data/dsrl_datasets.py``, ``configs/train_config.py``):

* the constraint value of a transition, ``h = cost_scale`` if it violates the constraint, ``-1``
  otherwise (FISOR's ``critic_type="hj"`` data transform: ``where(cost > 0, 1 * cost_scale, -1)``,
  ``cost_scale=25``); ``h > 0`` is unsafe, and a state is *feasible* where ``V_h(s) <= 0``;
* a twin feasibility Q, ``Q_h(s, a)``, read through the **max** of its target nets (the
  conservative one, FISOR's ``compute_safe_q``), trained by least squares to the discounted HJ
  target ``(1 - gamma) h + gamma max(h, V_h(s'))``, and to ``h`` where the episode terminates;
* a feasibility value ``V_h(s)`` fitted to ``max_j Q_h_target_j(s, a)`` with the **reversed**
  expectile (weight ``tau_h`` where ``Q_h - V_h < 0``, else ``1 - tau_h``; ``tau_h = 0.9``), so
  ``V_h`` approaches the lowest -- the most feasible -- Q_h of the data's actions;
* the actor weights (FISOR's ``actor_objective="feasibility"``): in infeasible states
  (``V_h > 0``) ``clamp(exp(beta_h (V_h - Q_h)), 0, 150)`` (``beta_h = 5``, ``cost_ub = 150``: the
  actions safer than ``V_h`` count most, the unsafe ones next to nothing; FISOR's code since 6164990, its
  first commit clamped at 1 from below); in feasible states ``clamp(exp(beta (Q_r - V_r)), max=100)``
  for actions with ``Q_h <= 0`` and ``0`` for actions that leave the feasible set.

What is changed, and why:

* the actor is the Gaussian / TanhNormal AWR actor of :mod:`fanav_trl.learn.models` (weighted
  negative log-likelihood, as IQL's), not FISOR's diffusion model with a weighted denoising loss;
* the cost is the collision indicator ``("next", "collision")`` of the dataset rows (the disc
  touched an obstacle at t+1; only the last row of a D_col episode has it), read by the ``cost`` key;
* the HJ target uses ``("next", "terminated")``, not FISOR's ``done`` (terminal or timeout): a
  truncated episode bootstraps like any other step;
* the reward critic is this package's IQL (``expectile``, ``temperature`` of the run: 0.7 and 1.0 in
  the IQL-CA paper, where FISOR uses 0.9 and 3.0), so a comparison with IQL-CA differs in the
  feasibility part only;
* one update per step on one batch, critics first and then the actor (Algorithm 1's order; FISOR
  updates the actor first, twice per step on two half batches of 1024, then the critics on 256 rows);
* the twin ``Q_h`` losses are summed over the twins, as TorchRL's IQL Q loss is (FISOR averages them).

Defaults: ``feasibility_expectile=0.9``, ``feasibility_temperature=5.0``,
``feasibility_max_weight=150.0``, ``cost_scale=25.0`` (FISOR's ``configs/train_config.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import IQLLoss
from torchrl.objectives.utils import distance_loss

from fanav_trl.keys import NEXT, NEXT_COLLISION, STATE_ACTION_VALUE, STATE_VALUE
from fanav_trl.learn.models import make_qvalue, make_value

__all__ = ["FeasibilityIQLLoss", "feasibility_weights", "MAX_REWARD_WEIGHT"]

MAX_REWARD_WEIGHT = 100.0  # IQL's advantage-weight clamp (the feasible branch)


def feasibility_weights(
    v_h: Tensor,
    q_h: Tensor,
    advantage: Tensor,
    *,
    temperature: float,
    feasibility_temperature: float,
    feasibility_max_weight: float,
) -> tuple[Tensor, Tensor]:
    """FISOR's piecewise actor weights and the infeasible-state flag, elementwise.

    ``infeasible = v_h > 0``; there ``min(exp(feasibility_temperature * (v_h - q_h)),
    feasibility_max_weight)``; elsewhere ``min(exp(temperature * advantage), 100)`` where ``q_h <= 0``
    and ``0`` where ``q_h > 0`` (an action that leaves the feasible set).
    """
    infeasible = v_h > 0
    w_h = torch.exp((v_h - q_h) * feasibility_temperature).clamp_max(feasibility_max_weight)
    w_r = torch.exp(advantage * temperature).clamp_max(MAX_REWARD_WEIGHT)
    w_feasible = torch.where(q_h <= 0, w_r, torch.zeros((), dtype=w_r.dtype, device=w_r.device))
    return torch.where(infeasible, w_h, w_feasible), infeasible


class FeasibilityIQLLoss(IQLLoss):
    r"""IQL plus a Hamilton-Jacobi feasibility critic, with FISOR's piecewise actor weights (module doc).

    Args:
        actor_network, qvalue_network, value_network: as :class:`torchrl.objectives.IQLLoss` (the
            reward critic; ``value_loss`` and ``qvalue_loss`` are IQL's, unchanged).
        feasibility_qvalue_network: ``Q_h(observation, action)``, copied ``num_qvalue_nets`` times
            (its targets are soft-updated with the reward twin's by
            :class:`~torchrl.objectives.SoftUpdate`).
        feasibility_value_network: ``V_h(observation)``.
        feasibility_expectile: ``tau_h`` of the reversed expectile, in (0, 1).
        feasibility_temperature: ``beta_h`` of the infeasible branch, > 0.
        feasibility_max_weight: the infeasible branch's upper clamp, >= 1.
        cost_scale: ``h`` of a violating transition (> 0; safe transitions have ``h = -1``).
        Other keyword arguments go to IQLLoss (``num_qvalue_nets``, ``expectile``, ``temperature``,
        ``loss_function``...). Call ``make_value_estimator(gamma=...)``: its gamma discounts both critics.

    Keys (``set_keys``): IQLLoss's, plus ``cost`` (default ``("next", "collision")``: bool or float
    ``[B, 1]``, > 0 on a violating transition) and the feasibility networks' outputs
    ``feasibility_value`` / ``feasibility_state_action_value`` (``"state_value"`` /
    ``"state_action_value"`` as :func:`~fanav_trl.learn.models.make_value` / ``make_qvalue`` write them).

    Phases: ``value_loss``, ``qvalue_loss``, ``feasibility_value_loss``, ``feasibility_qvalue_loss``,
    ``actor_loss`` (``-mean(w * log pi(a|s))`` with :meth:`actor_weights`); ``forward`` returns all
    five and ``entropy``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from fanav_trl.learn.feasibility import FeasibilityIQLLoss
        >>> from fanav_trl.learn.models import make_actor, make_qvalue, make_value
        >>> _ = torch.manual_seed(0)
        >>> n_obs, B = 6, 8
        >>> actor = make_actor(n_obs, [0.0, -1.5708], [0.5, 1.5708], hidden=(32, 32))
        >>> loss = FeasibilityIQLLoss(actor, make_qvalue(n_obs, 2, (32, 32)), make_value(n_obs, (32, 32)),
        ...                           make_qvalue(n_obs, 2, (32, 32)), make_value(n_obs, (32, 32)),
        ...                           expectile=0.7, temperature=1.0, loss_function="l2")
        >>> loss.make_value_estimator(gamma=0.99)
        >>> crash = torch.arange(B).unsqueeze(-1) == B - 1                  # the last row hits an obstacle
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, n_obs),
        ...     "action": torch.rand(B, 2) * torch.tensor([0.5, 3.0]) - torch.tensor([0.0, 1.5]),
        ...     ("next", "observation"): torch.randn(B, n_obs),
        ...     ("next", "reward"): torch.where(crash, -10.0, 0.1),
        ...     ("next", "collision"): crash,
        ...     ("next", "done"): crash.clone(),
        ...     ("next", "terminated"): crash.clone(),
        ... }, [B])
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['entropy', 'loss_actor', 'loss_feasibility_qvalue', 'loss_feasibility_value', 'loss_qvalue', 'loss_value']
        >>> loss.feasibility_target(data)[-1].item()      # a terminal violation: h = cost_scale
        25.0
        >>> out["loss_actor"].backward()
    """

    @dataclass
    class _AcceptedKeys(IQLLoss._AcceptedKeys):
        """IQLLoss keys plus ``cost`` (the constraint-violation indicator) and the feasibility outputs."""

        cost: NestedKey = NEXT_COLLISION
        feasibility_value: NestedKey = STATE_VALUE
        feasibility_state_action_value: NestedKey = STATE_ACTION_VALUE

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    # the engines' update protocol (fanav_trl.learn.methods); fused: fanav_trl.learn.fused.StackedFISOR
    update_phases = ("value", "qvalue", "feasibility_value", "feasibility_qvalue")
    fused_update = "fisor"

    feasibility_value_network: TensorDictModule
    feasibility_value_network_params: TensorDictParams
    target_feasibility_value_network_params: TensorDictParams
    feasibility_qvalue_network: TensorDictModule
    feasibility_qvalue_network_params: TensorDictParams
    target_feasibility_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network,
        qvalue_network,
        value_network,
        feasibility_qvalue_network: TensorDictModule,
        feasibility_value_network: TensorDictModule,
        *,
        feasibility_expectile: float = 0.9,
        feasibility_temperature: float = 5.0,
        feasibility_max_weight: float = 150.0,
        cost_scale: float = 25.0,
        **kwargs,
    ):
        for name, v, ok, why in (
            ("feasibility_expectile", feasibility_expectile, 0 < feasibility_expectile < 1, "in (0, 1) (FISOR: 0.9)"),
            ("feasibility_temperature", feasibility_temperature, feasibility_temperature > 0, "> 0 (FISOR: 5)"),
            ("feasibility_max_weight", feasibility_max_weight, feasibility_max_weight > 0, "> 0 (FISOR: 150)"),
            ("cost_scale", cost_scale, cost_scale > 0, "> 0 (FISOR: 25)"),
        ):
            if not ok:
                raise ValueError(f"FeasibilityIQLLoss {name}={v!r} must be {why}")
        super().__init__(actor_network, qvalue_network, value_network, **kwargs)
        self.feasibility_expectile = float(feasibility_expectile)
        self.feasibility_temperature = float(feasibility_temperature)
        self.feasibility_max_weight = float(feasibility_max_weight)
        self.cost_scale = float(cost_scale)
        self.convert_to_functional(feasibility_value_network, "feasibility_value_network", create_target_params=False)
        n = self.num_qvalue_nets
        self.convert_to_functional(
            feasibility_qvalue_network, "feasibility_qvalue_network", None if n == 1 else n, create_target_params=True
        )

    @classmethod
    def from_config(cls, actor, cfg, obs_dim: int, act_dim: int) -> FeasibilityIQLLoss:
        """The loss with fresh reward and feasibility critics of ``cfg.hidden`` and the run's settings."""
        loss = cls(
            actor,
            make_qvalue(obs_dim, act_dim, cfg.hidden),
            make_value(obs_dim, cfg.hidden),
            make_qvalue(obs_dim, act_dim, cfg.hidden),
            make_value(obs_dim, cfg.hidden),
            num_qvalue_nets=cfg.num_qvalue_nets,
            loss_function=cfg.loss_function,
            temperature=cfg.temperature,
            expectile=cfg.expectile,
            feasibility_expectile=cfg.feasibility_expectile,
            feasibility_temperature=cfg.feasibility_temperature,
            feasibility_max_weight=cfg.feasibility_max_weight,
            cost_scale=cfg.feasibility_cost_scale,
        )
        loss.make_value_estimator(gamma=cfg.gamma)
        return loss

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        for k in ("cost", "feasibility_value", "feasibility_state_action_value"):
            kwargs.pop(k, None)
        super()._forward_value_estimator_keys(**kwargs)

    def _set_in_keys(self):
        super()._set_in_keys()
        extra = {self.tensor_keys.cost, *self.feasibility_qvalue_network.in_keys}
        extra |= set(self.feasibility_value_network.in_keys)
        self._in_keys = list(set(self._in_keys) | extra)

    # ------------------------------------------------------------------ the feasibility critics
    def _gamma(self) -> float:
        est = getattr(self, "_value_estimator", None)
        if est is None:
            raise RuntimeError("FeasibilityIQLLoss needs its discount: call loss.make_value_estimator(gamma=...)")
        return float(est.gamma)

    def feasibility_value(self, tensordict: TensorDictBase) -> Tensor:
        """``V_h(s)`` ``[B]`` of the rows' ``observation`` (with gradient)."""
        net = self.feasibility_value_network
        td = tensordict.select(*net.in_keys, strict=False)
        with self.feasibility_value_network_params.to_module(net, preserve_module_state=False):
            net(td)
        return td.get(self.tensor_keys.feasibility_value).squeeze(-1)

    def feasibility_qvalues(self, tensordict: TensorDictBase, *, target: bool = True) -> Tensor:
        """Every twin's ``Q_h(s, a)`` ``[num_qvalue_nets, B]`` (target nets by default)."""
        net = self.feasibility_qvalue_network
        params = self.target_feasibility_qvalue_network_params if target else self.feasibility_qvalue_network_params
        nets = [params] if params.ndim == 0 else [params[i] for i in range(params.shape[0])]
        out = []
        for p in nets:
            td = tensordict.select(*net.in_keys, strict=False)
            with p.to_module(net, preserve_module_state=False):
                net(td)
            out.append(td.get(self.tensor_keys.feasibility_state_action_value).squeeze(-1))
        return torch.stack(out, 0)

    def constraint_value(self, tensordict: TensorDictBase) -> Tensor:
        """``h`` ``[B]``: ``cost_scale`` on a violating transition (``cost > 0``), ``-1`` otherwise."""
        cost = tensordict.get(self.tensor_keys.cost, default=None)
        if cost is None:
            raise KeyError(
                f"the batch has no cost entry {self.tensor_keys.cost!r}; add the collision indicator "
                "(fanav_trl.keys.NEXT_COLLISION) or point the loss at another key with loss.set_keys(cost=...)"
            )
        cost = cost.reshape(tensordict.batch_size).float()
        return torch.where(cost > 0, self.cost_scale, -1.0)

    @torch.no_grad()
    def feasibility_target(self, tensordict: TensorDictBase) -> Tensor:
        """The HJ target of ``Q_h`` ``[B]``: ``h`` where terminated, else ``(1 - gamma) h + gamma max(h, V_h(s'))``."""
        h = self.constraint_value(tensordict)
        v_next = self.feasibility_value(tensordict.get(NEXT))
        term = tensordict.get((NEXT, self.tensor_keys.terminated)).reshape(h.shape)
        g = self._gamma()
        return torch.where(term, h, (1.0 - g) * h + g * torch.maximum(h, v_next))

    def feasibility_value_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """Reversed expectile regression of ``V_h(s)`` toward ``max_j Q_h_target_j(s, a)``."""
        with torch.no_grad():
            q_h = self.feasibility_qvalues(tensordict).amax(0)
        diff = q_h - self.feasibility_value(tensordict)
        tau = self.feasibility_expectile
        loss = torch.where(diff < 0, tau, 1.0 - tau) * diff.square()
        return self._reduce_loss(loss, tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict)), {}

    def feasibility_qvalue_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """Each twin ``Q_h`` toward the HJ target (``loss_function``), summed over the twins."""
        target = self.feasibility_target(tensordict)
        pred = self.feasibility_qvalues(tensordict, target=False)
        loss = distance_loss(pred, target.expand_as(pred), loss_function=self.loss_function).sum(0)
        return self._reduce_loss(loss, tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict)), {}

    # ------------------------------------------------------------------ the actor
    @torch.no_grad()
    def actor_weights(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """(weights ``[B]``, infeasible ``[B]`` bool) of :func:`feasibility_weights` on the rows: ``V_h``
        online, ``Q_h`` the max of the target twins, ``A = min_j Q_target_j - V`` of the reward critic."""
        td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        td_q = self._vmap_qvalue_networkN0(td_q, self.target_qvalue_network_params)
        min_q = td_q.get(self.tensor_keys.state_action_value).min(0)[0].squeeze(-1)
        td_v = tensordict.select(*self.value_network.in_keys, strict=False)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            self.value_network(td_v)
        value = td_v.get(self.tensor_keys.value).squeeze(-1)
        return feasibility_weights(
            self.feasibility_value(tensordict),
            self.feasibility_qvalues(tensordict).amax(0),
            min_q - value,
            temperature=self.temperature,
            feasibility_temperature=self.feasibility_temperature,
            feasibility_max_weight=self.feasibility_max_weight,
        )

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(tensordict)
        log_prob = dist.log_prob(tensordict.get(self.tensor_keys.action))
        weights, infeasible = self.actor_weights(tensordict)
        tensordict.set(self.tensor_keys.log_prob, log_prob.detach())
        loss = self._reduce_loss(
            -(weights * log_prob), tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict)
        )
        return loss, {"infeasible_share": infeasible.float().mean()}

    @torch.no_grad()
    def probe_diagnostics(self, probes: dict) -> dict[str, float]:
        """Logged beside the value diagnostics: ``vh_{exp,col}`` mean V_h, ``infeasible_{exp,col}``
        share of states with V_h > 0, ``qh_crash`` mean max target Q_h on crash transitions (-> the
        cost scale), ``ess_w_{exp,col}`` effective sample size of the piecewise actor weights."""
        out = {}
        for name in ("exp", "col"):
            td = probes.get(name)
            if td is None:
                continue
            w, infeasible = self.actor_weights(td)
            out[f"vh_{name}"] = self.feasibility_value(td).mean().item()
            out[f"infeasible_{name}"] = infeasible.float().mean().item()
            out[f"ess_w_{name}"] = (w.sum() ** 2 / (w.numel() * (w**2).sum()).clamp_min(1e-30)).item()
        if probes.get("crash") is not None:
            out["qh_crash"] = self.feasibility_qvalues(probes["crash"]).amax(0).mean().item()
        return out

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = {}
        for name in ("actor", *self.update_phases):
            out[f"loss_{name}"], _ = getattr(self, f"{name}_loss")(tensordict)
        out["entropy"] = -tensordict.get(self.tensor_keys.log_prob).mean()
        return TensorDict(out)
