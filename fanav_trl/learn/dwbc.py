r"""Discriminator-weighted behaviour cloning (:class:`DWBCLoss`) with D_exp as the expert set and D_col
as the other set.

Taken from DWBC (Xu, Zhan, Yin, Qin, "Discriminator-Weighted Offline Imitation Learning from
Suboptimal Demonstrations", ICML 2022; ``ryanxhr/DWBC`` at a1e9d8a, its released code: ``algos/DWBC.py``
and ``main.py``):

* a discriminator ``d(s, a, log pi(a|s))`` (the policy's log-likelihood of the action, detached and
  clipped to ``[-20, 10]`` per action dimension, then scaled to ``[0, 1]``: :func:`scaled_log_pi`, the
  reference's ``LOG_PI_NORM_MIN / MAX``), squashed by a sigmoid and clipped to ``[0.1, 0.9]``, trained
  by cross-entropy with the
  expert rows as positives and the other rows as negatives:
  ``-mean_exp log d - mean_col log(1 - d)``; with ``pu_learning`` (positive-unlabeled) the expert
  term is ``eta * mean_exp(-log d + log(1 - d))``;
* the policy loss ``mean_exp(w_exp * -log pi) + mean_col(w_col * -log pi)`` with the weights of
  :func:`dwbc_weights`: ``w_exp = alpha - 1 - eta / (d (1 - d))`` (the reference's
  ``alpha * bc - corr_e``) and ``w_col = d / (1 - d)`` where ``d >= 0.5``, else ``0`` (its
  ``1 / (1 - d) - 1`` with ``d < 0.5`` set to 0): a D_col row is imitated only as far as the
  discriminator takes it for expert data;
* the reference's defaults: ``alpha = 7.5``, ``eta = 0.5``, policy and discriminator Adam at 1e-4,
  and the discriminator stepped once every 100 updates (``d_update_num``; the policy every update,
  weighted by the discriminator as it stands); one batch half expert and half other rows (the reference
  samples 256 of each).

What is changed:

* ``pu_learning`` is off by default (the reference's is on): its other set (random or replay data plus
  held-out expert trajectories) is unlabelled and holds expert data, whereas D_col holds only the
  collision episodes, disjoint from D_exp, so the plain cross-entropy fits it (``pu_learning=True`` gives
  the reference's loss, up to the constant factor ``eta``);

* the policy is the TanhNormal actor of :mod:`fanav_trl.learn.models` and ``log pi`` its joint
  log-likelihood (one number per row, its clip range the per-dimension one times the action size;
  the reference feeds the per-dimension log-densities of its tanh-Gaussian, ``[B, A]``, to the
  discriminator);
* the discriminator is one MLP over ``cat(s, a, log pi)`` of the run's ``hidden`` sizes (the
  reference: two 128-unit branches for ``(s, a)`` and ``log pi``, then 256 units), TorchRL's
  default initialisation;
* the policy weights are computed with the discriminator after its step of the same update (the
  reference reuses the outputs from before it; between discriminator steps the two are the same); the
  policy's Adam has no weight decay (the reference: 5e-3), like this package's BC and IQL actors;
* both sets come in one batch of ``B`` rows (``critic_data="balanced"``: ``B / 2`` of each), the
  expert rows marked by ``is_exp``.

:func:`dwbc_weights` is monotone (non-decreasing) in ``d`` on the other set; on the expert set it is
symmetric about ``d = 0.5``, where it peaks at ``alpha - 1 - 4 eta`` (4.5 at the defaults), and reaches
``alpha - 1 - eta / 0.09`` (0.94) at the clip bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import LossModule

from fanav_trl.keys import ACTION, IS_EXP, OBSERVATION
from fanav_trl.learn.losses import masked_mean
from fanav_trl.learn.models import check_hidden

__all__ = ["DWBCLoss", "dwbc_weights", "scaled_log_pi", "make_discriminator", "D_CLIP", "D_THRESHOLD", "LOG_PI",
           "LOG_PI_RANGE"]

D_CLIP = (0.1, 0.9)  # the discriminator's output clip (reference)
D_THRESHOLD = 0.5  # other-set rows with d below it get weight 0 (reference)
LOG_PI = "action_log_prob"  # the discriminator's log pi(a|s) input, written by the loss
LOG_PI_RANGE = (-20.0, 10.0)  # the clip of log pi per action dimension before scaling to [0, 1] (reference)


def scaled_log_pi(log_pi: Tensor, act_dim: int) -> Tensor:
    """The discriminator's input: ``log pi`` clipped to ``act_dim x LOG_PI_RANGE``, scaled to ``[0, 1]``."""
    lo, hi = LOG_PI_RANGE[0] * act_dim, LOG_PI_RANGE[1] * act_dim
    return (log_pi.clamp(lo, hi) - lo) / (hi - lo)


def dwbc_weights(d: Tensor, expert: Tensor, *, alpha: float, eta: float) -> Tensor:
    """DWBC's per-row policy weights for discriminator outputs ``d`` (in ``[0.1, 0.9]``).

    Expert rows (``expert`` true): ``alpha - 1 - eta / (d (1 - d))``; other rows: ``d / (1 - d)``
    where ``d >= 0.5``, else 0.
    """
    expert = expert.reshape(d.shape)
    w_exp = alpha - 1.0 - eta / (d * (1.0 - d))
    w_other = torch.where(d >= D_THRESHOLD, d / (1.0 - d), torch.zeros((), dtype=d.dtype, device=d.device))
    return torch.where(expert, w_exp, w_other)


def make_discriminator(obs_dim: int, act_dim: int, hidden=(256, 256)) -> ValueOperator:
    """``d``'s logit: an MLP over ``cat(observation, action, action_log_prob)`` -> ``"discriminator_logit"``."""
    net = MLP(in_features=obs_dim + act_dim + 1, out_features=1, num_cells=list(check_hidden(hidden)),
              activation_class=torch.nn.ReLU)  # fmt: skip
    return ValueOperator(net, in_keys=[OBSERVATION, ACTION, LOG_PI], out_keys=["discriminator_logit"])


class DWBCLoss(LossModule):
    r"""DWBC: a discriminator between the expert rows and the others, and behaviour cloning weighted by it.

    Args:
        actor_network: the TanhNormal actor (:func:`~fanav_trl.learn.models.make_actor`).
        discriminator_network: reads ``observation``, ``action`` and ``action_log_prob`` ``[B, 1]``
            and writes ``discriminator_logit`` ``[B, 1]`` (:func:`make_discriminator`).
        alpha: the BC weight of the expert rows (reference: 7.5).
        eta: the expert-term weight (reference: 0.5; also the PU class prior).
        pu_learning: positive-unlabeled discriminator loss (the reference's default; here off, module doc).

    Keys (``set_keys``): ``action``, ``expert`` (bool ``[B]`` or ``[B, 1]``, default ``"is_exp"``: rows of
    the expert set; the others form the other set), ``log_prob`` (written: ``log pi(a|s)``, detached).

    Phases: ``discriminator_loss`` then ``actor_loss``; ``forward`` returns ``loss_discriminator``,
    ``loss_actor`` and ``entropy`` (the batch mean of ``-log pi(a|s)``, detached).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from fanav_trl.learn.dwbc import DWBCLoss, make_discriminator
        >>> from fanav_trl.learn.models import make_actor
        >>> _ = torch.manual_seed(0)
        >>> n_obs, B = 6, 8
        >>> loss = DWBCLoss(make_actor(n_obs, [0.0, -1.5708], [0.5, 1.5708], hidden=(32, 32)),
        ...                 make_discriminator(n_obs, 2, (32, 32)))
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, n_obs),
        ...     "action": torch.rand(B, 2) * torch.tensor([0.5, 3.0]) - torch.tensor([0.0, 1.5]),
        ...     "is_exp": torch.arange(B).unsqueeze(-1) < B // 2,     # first half D_exp, second half D_col
        ... }, [B])
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['entropy', 'loss_actor', 'loss_discriminator']
        >>> d = loss.discriminator(data)
        >>> bool(((d >= 0.1) & (d <= 0.9)).all())
        True
        >>> out["loss_actor"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """action: dataset action; expert: rows of the expert set (bool); log_prob: log pi(a|s) output."""

        action: NestedKey = ACTION
        expert: NestedKey = IS_EXP
        log_prob: NestedKey = "_log_prob"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_discriminator", "loss_actor", "entropy"]
    # the engines' update protocol (fanav_trl.learn.methods); fused: fanav_trl.learn.fused.StackedDWBC
    update_phases = ("discriminator",)
    fused_update = "dwbc"
    phase_lr = {"discriminator": "dwbc_discriminator_lr", "actor": "dwbc_actor_lr"}
    phase_every = {"discriminator": "dwbc_discriminator_every"}  # the optimiser steps once every N updates

    actor_network: ProbabilisticTensorDictSequential
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    discriminator_network: TensorDictModule
    discriminator_network_params: TensorDictParams
    target_discriminator_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        discriminator_network: TensorDictModule,
        *,
        alpha: float = 7.5,
        eta: float = 0.5,
        pu_learning: bool = False,
    ):
        if not (alpha > 0 and eta >= 0):
            raise ValueError(f"DWBCLoss needs alpha > 0 and eta >= 0 (got alpha={alpha}, eta={eta}); DWBC: 7.5, 0.5")
        super().__init__()
        self.alpha, self.eta, self.pu_learning = float(alpha), float(eta), bool(pu_learning)
        self.convert_to_functional(actor_network, "actor_network", create_target_params=False)
        self.convert_to_functional(discriminator_network, "discriminator_network", create_target_params=False)
        self._in_keys = None

    @classmethod
    def from_config(cls, actor, cfg, obs_dim: int, act_dim: int) -> DWBCLoss:
        """The loss with a fresh discriminator of ``cfg.hidden`` and the run's DWBC settings."""
        return cls(actor, make_discriminator(obs_dim, act_dim, cfg.hidden), alpha=cfg.dwbc_alpha, eta=cfg.dwbc_eta,
                   pu_learning=cfg.dwbc_pu_learning)  # fmt: skip

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        return [*self.actor_network.in_keys, self.tensor_keys.action, self.tensor_keys.expert]

    def _expert(self, tensordict: TensorDictBase) -> Tensor:
        mask = tensordict.get(self.tensor_keys.expert, default=None)
        if mask is None or mask.dtype != torch.bool:
            raise KeyError(
                f"DWBC needs a bool entry {self.tensor_keys.expert!r} marking the expert rows (got "
                f"{None if mask is None else mask.dtype}); add it or use loss.set_keys(expert=...)"
            )
        return mask.reshape(tensordict.batch_size)

    def log_prob(self, tensordict: TensorDictBase) -> Tensor:
        """``log pi(a|s)`` ``[B]`` of the dataset actions (with gradient)."""
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(tensordict)
        return dist.log_prob(tensordict.get(self.tensor_keys.action))

    def discriminator(self, tensordict: TensorDictBase, log_pi: Tensor | None = None) -> Tensor:
        """``d(s, a, log pi)`` ``[B]`` in ``[0.1, 0.9]`` (``log_pi`` default: the current policy's, detached;
        the network reads it through :func:`scaled_log_pi`)."""
        if log_pi is None:
            with torch.no_grad():
                log_pi = self.log_prob(tensordict)
        net = self.discriminator_network
        td = tensordict.select(*(k for k in net.in_keys if k != LOG_PI), strict=False)
        act_dim = tensordict.get(self.tensor_keys.action).shape[-1]
        td.set(LOG_PI, scaled_log_pi(log_pi.detach(), act_dim).unsqueeze(-1))
        with self.discriminator_network_params.to_module(net, preserve_module_state=False):
            net(td)
        return torch.sigmoid(td.get("discriminator_logit").squeeze(-1)).clamp(*D_CLIP)

    def discriminator_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        expert = self._expert(tensordict)
        d = self.discriminator(tensordict)
        pos = -torch.log(d)
        if self.pu_learning:
            pos = self.eta * (pos + torch.log(1.0 - d))
        neg = -torch.log(1.0 - d)
        return masked_mean(pos, expert) + masked_mean(neg, ~expert), {}

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        expert = self._expert(tensordict)
        log_pi = self.log_prob(tensordict)
        with torch.no_grad():
            w = dwbc_weights(self.discriminator(tensordict, log_pi), expert, alpha=self.alpha, eta=self.eta)
        tensordict.set(self.tensor_keys.log_prob, log_pi.detach())
        per_row = -w * log_pi
        return masked_mean(per_row, expert) + masked_mean(per_row, ~expert), {}

    @torch.no_grad()
    def probe_diagnostics(self, probes: dict) -> dict[str, float]:
        """Logged during training: ``d_{exp,col}`` mean discriminator output on D_exp / D_col states,
        ``w0_col`` the share of D_col rows the policy ignores (d < 0.5: weight 0)."""
        out = {}
        for name in ("exp", "col"):
            td = probes.get(name)
            if td is not None:
                d = self.discriminator(td)
                out[f"d_{name}"] = d.mean().item()
                if name == "col":
                    out["w0_col"] = (d < D_THRESHOLD).float().mean().item()
        return out

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss_d, _ = self.discriminator_loss(tensordict)
        loss_a, _ = self.actor_loss(tensordict)
        entropy = -tensordict.get(self.tensor_keys.log_prob).mean()
        return TensorDict({"loss_discriminator": loss_d, "loss_actor": loss_a, "entropy": entropy})
