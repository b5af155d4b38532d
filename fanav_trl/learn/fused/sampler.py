"""Training rows as one flat ``[N, F]`` tensor (:class:`FusedData`), stacked batches (:class:`Batch`)
and the K-run index sampler with the ratio semantics of ``RatioReplayBuffer`` (:class:`StackedSampler`,
collision shares from each run's :class:`~fanav_trl.learn.methods.MethodSpec`, :func:`run_ratios`)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from fanav_trl.keys import (
    ACTION,
    IS_EXP,
    NEXT_COLLISION,
    NEXT_OBSERVATION,
    NEXT_REWARD,
    NEXT_TERMINATED,
    OBSERVATION,
)
from fanav_trl.learn.methods import COST_PHASE_SETS, METHODS

__all__ = ["Batch", "FusedData", "stack_batches", "StackedSampler", "run_ratios"]


@dataclass
class Batch:
    """One stacked batch, ``[K, B, ...]`` per field (views into one gathered ``[K, B, F]`` tensor)."""

    sa: Tensor  # cat(observation, action) [K, B, D + A]
    obs: Tensor  # [K, B, D]
    u: Tensor  # TanhNormal pre-image of the (clamped) dataset action [K, B, A]
    logdet: Tensor  # sum of log|d a / d u| of that action [K, B]
    next_obs: Tensor  # [K, B, D]
    reward: Tensor  # scaled reward [K, B]
    not_term: Tensor  # 1 - terminated [K, B]
    is_exp: Tensor  # bool [K, B]
    cost: Tensor | None = None  # 1.0 where the transition collides (("next", "collision")), else 0.0 [K, B]


class FusedData:
    """All training rows (D_exp first, then D_col) in one float32 ``[N, F]`` tensor on ``device``.

    Row layout: ``observation (D) | action (A) | u (A) | logdet (1) | next observation (D) | reward (1) |
    1 - terminated (1) [| cost (1)]``; the cost column (1.0 on a colliding transition, from
    ``("next", "collision")``) only with ``with_cost=True`` (the phase sets of
    :data:`~fanav_trl.learn.methods.COST_PHASE_SETS` read it), so the other stacks keep their layout.
    Actions are clamped to ``[a_lo, a_hi]`` (the training margin inside the robot's bounds) and rewards
    multiplied by ``reward_scale`` once here, as the reference update does per batch;
    ``u = atanh((a - mid) / half)`` and ``logdet = sum(2 (log 2 - u - softplus(-2 u)) + log half)`` are
    the TanhNormal quantities of that action for bounds ``[low, high]``.
    """

    def __init__(self, exp, col, *, low, high, a_lo, a_hi, reward_scale: float = 1.0, device="cpu",
                 with_cost: bool = False):  # fmt: skip
        self.device = torch.device(device)
        parts = [exp] if col is None or col.shape[0] == 0 else [exp, col]
        obs = torch.cat([p.get(OBSERVATION) for p in parts], 0).float()
        here = obs.device  # the rows are built where the TensorDicts are, then moved to ``device``
        act = torch.cat([p.get(ACTION) for p in parts], 0).float()
        nxt = torch.cat([p.get(NEXT_OBSERVATION) for p in parts], 0).float()
        rew = torch.cat([p.get(NEXT_REWARD).reshape(-1, 1) for p in parts], 0).float()
        term = torch.cat([p.get(NEXT_TERMINATED).reshape(-1, 1) for p in parts], 0)
        self.has_cost = bool(with_cost)
        if self.has_cost and not all(NEXT_COLLISION in p.keys(True, True) for p in parts):
            raise ValueError(f"with_cost=True needs {NEXT_COLLISION} in every row set; add the collision indicator")
        cost = [(p.get(NEXT_COLLISION).reshape(-1, 1).float() > 0).float() for p in parts] if self.has_cost else []
        low, high = (torch.as_tensor(x, dtype=torch.float32).to(here) for x in (low, high))
        a_lo, a_hi = (torch.as_tensor(x, dtype=torch.float32).to(here) for x in (a_lo, a_hi))
        act = torch.clamp(act, a_lo, a_hi)
        if reward_scale != 1.0:
            rew = rew * reward_scale
        mid, half = (high + low) / 2, (high - low) / 2
        lim = 1.0 - torch.finfo(torch.float32).resolution
        u = ((act - mid) / half).clamp(-lim, lim).atanh()
        ladj = 2.0 * (math.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u)) + torch.log(half).expand_as(u)
        self.obs_dim, self.act_dim = obs.shape[-1], act.shape[-1]
        self.n_exp = exp.shape[0]
        self.n_col = obs.shape[0] - self.n_exp
        cols = [obs, act, u, ladj.sum(-1, keepdim=True), nxt, rew, 1.0 - term.to(here).float()]
        if self.has_cost:
            cols.append(torch.cat(cost, 0).to(here))
        self.rows = torch.cat(cols, -1)
        self.rows = self.rows.contiguous().to(self.device)

    @classmethod
    def from_run(cls, run, with_cost: bool | None = None) -> FusedData:
        """The storage of a :class:`fanav_trl.learn.run.Run` (its exp rows and training col rows);
        ``with_cost=None``: the cost column iff the run's phase set reads it (``COST_PHASE_SETS``)."""
        cfg = run.cfg
        if with_cost is None:
            with_cost = METHODS[cfg.method].fused in COST_PHASE_SETS
        return cls(
            run.exp_td,
            run.col_td,
            low=cfg.action_low,
            high=cfg.action_high,
            a_lo=run.a_lo.cpu(),
            a_hi=run.a_hi.cpu(),
            reward_scale=cfg.reward_scale,
            device=run.device,
            with_cost=with_cost,
        )

    def batch(self, idx: Tensor, is_exp: Tensor) -> Batch:
        """Gather rows ``idx [K, B]`` (indices into ``rows``) into a :class:`Batch`."""
        K, B = idx.shape
        g = self.rows.index_select(0, idx.reshape(-1)).view(K, B, -1)
        return self._split(g, is_exp)

    def _split(self, g: Tensor, is_exp: Tensor) -> Batch:
        D, A = self.obs_dim, self.act_dim
        o = 0
        sa = g[..., : D + A]
        obs = g[..., :D]
        o = D + A
        u = g[..., o : o + A]
        logdet = g[..., o + A]
        o = o + A + 1
        nxt = g[..., o : o + D]
        cost = g[..., o + D + 2] if self.has_cost else None
        return Batch(sa, obs, u, logdet, nxt, g[..., o + D], g[..., o + D + 1], is_exp, cost)

    def from_tensordict(self, td, *, low, high) -> Batch:
        """A :class:`Batch` ``[1, B]`` from an already prepared TensorDict batch (tests, reference checks)."""
        one = FusedData(td, None, low=low, high=high, a_lo=-math.inf, a_hi=math.inf, device=self.device,
                        with_cost=self.has_cost)  # fmt: skip
        is_exp = td.get(IS_EXP).reshape(1, -1).to(self.device)
        return one._split(one.rows.unsqueeze(0), is_exp)


def stack_batches(batches: Sequence[Batch]) -> Batch:
    """K single-run batches ``[1, B]`` -> one ``[K, B]`` batch (tests, reference checks)."""
    def cat(f):
        parts = [getattr(b, f) for b in batches]
        return None if any(p is None for p in parts) else torch.cat(parts, 0)

    return Batch(**{f: cat(f) for f in Batch.__dataclass_fields__})


class StackedSampler:
    """Index sampling for K runs from one :class:`FusedData`, one generator per run.

    Per run ``k`` and step, a critic batch (if ``rho_critic[k]`` is not None) and an actor batch (if
    ``rho_actor[k]`` is not None) of ``batch_size`` rows each: ``floor(rho B) + Bernoulli(frac)`` (or
    nearest-rounded) collision rows at the end, the rest D_exp rows, drawn uniformly with replacement.
    ``rho`` is a share in [0, 1] (``"natural"`` is resolved by the caller to ``n_col / (n_exp + n_col)``).
    All draws of run ``k`` come from ``torch.Generator(device=store.device).manual_seed(seeds[k])``
    (on a GPU a CUDA generator: other draws than a CPU run of the same seed).
    """

    def __init__(self, store: FusedData, rho_critic, rho_actor, batch_size: int, seeds, rounding="stochastic"):
        self.store, self.B = store, int(batch_size)
        self.K = len(seeds)
        if len(rho_critic) != self.K or len(rho_actor) != self.K:
            raise ValueError("rho_critic, rho_actor and seeds must have one entry per run")
        if rounding not in ("stochastic", "nearest"):
            raise ValueError(f"rounding must be 'stochastic' or 'nearest' (got {rounding!r})")
        for name, rhos in (("critic", rho_critic), ("actor", rho_actor)):
            if len({r is None for r in rhos}) > 1:
                raise ValueError(f"every run of a stack needs a {name} batch, or none does")
            for r in rhos:
                if r is not None and not (0.0 <= r <= 1.0):
                    raise ValueError(f"collision share {r} of a {name} batch is outside [0, 1]")
                if r is not None and r > 0 and store.n_col == 0:
                    raise ValueError(f"a {name} batch wants collision rows (rho={r}) but D_col is empty")
                if r is not None and r < 1 and store.n_exp == 0:
                    raise ValueError(f"a {name} batch wants exp rows (rho={r}) but D_exp is empty")
        dev = store.device
        self.parts = [name for name, r in (("critic", rho_critic), ("actor", rho_actor)) if r[0] is not None]
        self.seeds = [int(s) for s in seeds]
        self.gens = [torch.Generator(device=dev).manual_seed(s) for s in self.seeds]
        self.width = (2 * self.B + 1) * len(self.parts)
        self._u = torch.empty(self.K, self.width, dtype=torch.float64, device=dev)
        B = self.B
        self._pos = torch.arange(B, device=dev)
        self._lo, self._frac = {}, {}
        for name, rhos in (("critic", rho_critic), ("actor", rho_actor)):
            if rhos[0] is None:
                continue
            x = [r * B for r in rhos]
            if rounding == "nearest":
                lo = [math.floor(v + 0.5) for v in x]
                frac = [0.0] * self.K
            else:
                lo = [math.floor(v) for v in x]
                frac = [v - f for v, f in zip(x, lo)]
            self._lo[name] = torch.tensor(lo, dtype=torch.int64, device=dev)
            self._frac[name] = torch.tensor(frac, dtype=torch.float64, device=dev)
        self.last_col_count = torch.zeros(self.K, device=dev)

    @classmethod
    def from_runs(cls, runs, store: FusedData) -> StackedSampler:
        """Ratios and seeds of training ``Run`` objects (see :func:`run_ratios`)."""
        crit, act = zip(*(run_ratios(r.cfg, store.n_exp, store.n_col) for r in runs))
        return cls(
            store,
            list(crit),
            list(act),
            runs[0].cfg.batch_size,
            [r.cfg.seed * 1000 + 21 for r in runs],
            rounding=runs[0].cfg.rounding,
        )

    def _draw(self, name: str, u: Tensor) -> tuple[Tensor, Tensor]:
        B, n_exp, n_col = self.B, self.store.n_exp, max(self.store.n_col, 1)
        k_col = self._lo[name] + (u[:, 2 * B] < self._frac[name]).long()  # [K]
        is_exp = self._pos.unsqueeze(0) < (B - k_col).unsqueeze(1)  # [K, B]
        e = (u[:, :B] * max(n_exp, 1)).long().clamp_max(max(n_exp, 1) - 1)
        c = n_exp + (u[:, B : 2 * B] * n_col).long().clamp_max(n_col - 1)
        if name == "critic":
            self.last_col_count = k_col.float()
        return torch.where(is_exp, e, c), is_exp

    def sample(self) -> tuple[Batch | None, Batch | None]:
        """(critic batch, actor batch) for all K runs; ``None`` for a part the runs do not use."""
        for k, g in enumerate(self.gens):
            torch.rand(self.width, generator=g, dtype=torch.float64, out=self._u[k])
        out = {}
        w = 2 * self.B + 1
        for i, name in enumerate(self.parts):
            idx, is_exp = self._draw(name, self._u[:, i * w : (i + 1) * w])
            out[name] = self.store.batch(idx, is_exp)
        return out.get("critic"), out.get("actor")

    def state_dict(self) -> list[Tensor]:
        return [g.get_state() for g in self.gens]

    def load_state_dict(self, states: Sequence[Tensor], step: int = 0) -> None:
        """Restore the generators of :meth:`state_dict`. A state written by a generator of another
        device type (CPU and CUDA generators keep different states: a Mersenne Twister vs a Philox
        seed and offset) cannot continue that stream here: run ``k`` then re-seeds its generator with
        :meth:`resume_seed` ``(k, step)`` and a warning says so (the resumed run is a valid continuation,
        not bit-identical to an uninterrupted one; across devices it could not be)."""
        if len(states) != self.K:
            raise ValueError(f"sampler state holds {len(states)} generators but the stack has {self.K} runs")
        reseeded = []
        for k, (g, s) in enumerate(zip(self.gens, states)):
            s = s.cpu()
            if s.numel() == g.get_state().numel():
                g.set_state(s)
            else:
                g.manual_seed(self.resume_seed(k, step))
                reseeded.append(k)
        if reseeded:
            warnings.warn(
                f"sampler state of run(s) {reseeded} was written on another device type than {self.store.device}; "
                f"their index streams continue from a fresh seed (resume_seed(k, {int(step)}))",
                stacklevel=2,
            )

    def resume_seed(self, k: int, step: int) -> int:
        """The seed run ``k``'s generator restarts from at ``step`` after a resume on another device type."""
        return (self.seeds[k] * 2**32 + int(step)) % 2**63


def run_ratios(cfg, n_exp: int, n_col: int) -> tuple[float | None, float | None]:
    """(critic-batch, actor-batch) collision shares of a TrainConfig, as the reference ``Run`` samples."""
    natural = n_col / (n_exp + n_col) if n_exp + n_col else 0.0
    spec = METHODS[cfg.method]
    act = spec.actor_ratio()
    act = None if act is None else natural if act == "natural" else float(act)
    if spec.critic_data is None:
        return None, act
    crit = spec.critic_ratio(cfg.ratio)
    crit = natural if crit == "natural" else float(crit)
    if cfg.actor_batch == "shared" or act is None:
        return crit, None
    return crit, act
