"""SafetyShield: keep any actor's action unless a critic scores it risky, then take a nearby safe candidate.

Each step, for every robot of the batch at once (no Python loop over robots), the shield

1. runs the wrapped actor (BC, IQL-*, the demonstrator: any module ``"observation" -> "action"``; its
   exploration type is the caller's -- the evaluator runs it deterministically);
2. builds K candidate actions for each robot (:class:`OffsetCandidates`: a fixed set around the actor's
   action; or :class:`PolicyCandidates`: K samples of a behaviour policy's TanhNormal, the IDQL/RISE
   way of keeping candidates where the critics were fitted);
3. scores the actor's action and the K candidates with a scorer ``score(obs [M, D], action [M, A]) -> [M]``
   (higher = riskier): :class:`~fanav_trl.learn.risk.RiskCritic` (P(collision) in (0, 1)) or
   :class:`IQLScore` (``V(s) - min_i Q_i(s, a)`` of a trained IQL run, in (-inf, inf));
4. keeps the actor's action, bit for bit, when its score is ``<= eps``; otherwise takes the candidate
   closest to it (``||(c - a) / (high - low)||_2``, ties: the first in candidate order) among those
   with score ``<= eps``; when none is, the lowest-score action among the actor's and the candidates
   (ties: the actor's own, i.e. no intervention, then the candidate closest to it).

It writes ``"action"`` (the shielded action), ``"shield_intervened"`` (bool ``[..., 1]``: the action was
replaced) and ``"shield_risk"`` (``[..., 1]``: the score of the actor's own action); the actor's other
outputs (``"loc"``, ``"scale"``) stay as the actor wrote them.  Scoring runs without gradients.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
    >>> from fanav_trl.learn.models import make_actor
    >>> from fanav_trl.shield import SafetyShield
    >>> actor = make_actor(6, [0.0, -1.5708], [0.5, 1.5708], hidden=(32, 32))
    >>> class FastIsRisky(torch.nn.Module):           # a toy scorer: risk = v / 0.5 m/s, in (0, 1)
    ...     obs_dim, score_range = 6, (0.0, 1.0)
    ...     def forward(self, obs, action):
    ...         return action[:, 0] / 0.5
    >>> shield = SafetyShield(actor, FastIsRisky(), eps=0.3)  # default candidates: OffsetCandidates
    >>> shield.candidates.k
    15
    >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
    ...     td = shield(TensorDict({"observation": torch.zeros(4, 6)}, [4]))
    >>> bool((td["action"][:, 0] <= 0.5 * 0.3).all())   # the actor's ~0.25 m/s slowed to <= 0.15 m/s
    True
    >>> td["shield_intervened"].shape
    torch.Size([4, 1])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from fanav_trl.keys import ACTION, GOAL, OBSERVATION, POSE, VELOCITY

__all__ = ["SafetyShield", "OffsetCandidates", "PolicyCandidates", "IQLScore", "InterventionCounter", "INTERVENED",
           "SHIELD_RISK"]

INTERVENED = "shield_intervened"
SHIELD_RISK = "shield_risk"


def _bounds(low, high) -> tuple[Tensor, Tensor]:
    low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
    high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
    if low.shape != high.shape or low.numel() == 0 or not bool((high > low).all()):
        raise ValueError(f"action bounds low={low.tolist()} high={high.tolist()} must be equal-length with high > low")
    return low, high


def _obs_dim_of(module) -> int | None:
    d = getattr(module, "obs_dim", None)
    if d is None:
        d = (getattr(module, "fanav_config", None) or {}).get("obs_dim")
    return None if d is None else int(d)


class OffsetCandidates:
    """A fixed, documented candidate set around the actor's action ``a = (v, w)`` (v [m/s], w [rad/s]).

    For every speed factor ``f`` in ``speed_factors`` and turn offset ``dw`` in ``turn_offsets`` (rad/s):
    ``(f * v, w + dw)``, except ``(f, dw) = (1, 0)`` (the action itself); then, if ``stop``, ``(0, 0)``.
    Every candidate is clipped to ``[low, high]``.  Defaults: f in (1, 0.5, 0) (speed kept, halved,
    zero) x dw in (-0.6, -0.3, 0, 0.3, 0.6) plus stop: K = 15 (the 15 candidates of the issue-16 probe).
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], speed_factors: Sequence[float] = (1.0, 0.5, 0.0),
                 turn_offsets: Sequence[float] = (-0.6, -0.3, 0.0, 0.3, 0.6), stop: bool = True):
        self.low, self.high = _bounds(low, high)
        if self.low.numel() != 2:
            raise ValueError(f"OffsetCandidates needs 2-D (v, w) actions, the bounds have {self.low.numel()}; "
                             "use PolicyCandidates for other action spaces")
        pairs = [(float(f), float(dw)) for f in speed_factors for dw in turn_offsets if (f, dw) != (1.0, 0.0)]
        self.factors = torch.tensor([p[0] for p in pairs], dtype=torch.float32)
        self.offsets = torch.tensor([p[1] for p in pairs], dtype=torch.float32)
        self.stop = bool(stop)
        self.k = len(pairs) + int(self.stop)
        if self.k < 1:
            raise ValueError("OffsetCandidates holds no candidate (K = 0 < 1); give speed_factors and turn_offsets "
                             "or stop=True")

    def __call__(self, td: TensorDictBase, action: Tensor) -> Tensor:
        """Candidates ``[M, K, 2]`` for actions ``[M, 2]``."""
        v, w = action[:, :1], action[:, 1:2]
        f, dw = self.factors.to(action), self.offsets.to(action)
        cand = torch.stack([v * f, w + dw], -1)  # [M, K - stop, 2]
        if self.stop:
            cand = torch.cat([cand, action.new_zeros(action.shape[0], 1, 2)], 1)
        return torch.clamp(cand, self.low.to(action), self.high.to(action))


class PolicyCandidates:
    """K samples of a behaviour policy at the robot's observation (e.g. the BC actor's TanhNormal).

    ``policy`` is a TorchRL ``ProbabilisticActor`` (:func:`fanav_trl.learn.models.make_actor`); it is run
    on a copy of its input keys (the wrapped actor's ``"loc"``/``"scale"`` are never overwritten).  The
    draws come from a generator seeded with ``seed`` (the global torch RNG is restored afterwards), so a
    shield's episodes are reproducible.
    """

    def __init__(self, policy, k: int, seed: int = 0):
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ValueError(f"PolicyCandidates needs k >= 1 samples (got {k!r}), e.g. k=16")
        if not hasattr(policy, "get_dist"):
            raise TypeError(f"PolicyCandidates needs a probabilistic actor with get_dist (got {type(policy).__name__})")
        self.policy, self.k = policy, int(k)
        self.obs_dim = _obs_dim_of(policy)
        self._gen = torch.Generator().manual_seed(int(seed))

    @torch.no_grad()
    def __call__(self, td: TensorDictBase, action: Tensor) -> Tensor:
        sub = TensorDict({key: td.get(key).reshape(-1, td.get(key).shape[-1]) for key in self.policy.in_keys},
                         [action.shape[0]])
        seed = int(torch.randint(0, 2**62, (), generator=self._gen))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            dist = self.policy.get_dist(sub)
            samples = dist.sample((self.k,))  # [K, M, A]
        return samples.transpose(0, 1).to(action)


class IQLScore(torch.nn.Module):
    """A risk score from a trained IQL run's critics: ``score(s, a) = V(s) - min_i Q_i(s, a)``.

    The advantage deficit of ``a``: ``score <= eps`` keeps actions whose worst-case Q is at most ``eps``
    below the state's value (in reward units; a crash costs -10).  Range (-inf, inf): any finite eps.
    Within a state it ranks actions by ``-min Q`` (the issue-16 probe's rule).  ``qvalues``: the twin Q
    modules (``"observation", "action" -> "state_action_value"``), ``value``: V (``-> "state_value"``).
    """

    score_range = (-math.inf, math.inf)
    score_name = "V - min Q"

    def __init__(self, qvalues: Sequence[torch.nn.Module], value: torch.nn.Module, obs_dim: int):
        super().__init__()
        if not qvalues:
            raise ValueError("IQLScore needs at least one Q network (a run with critics: IQL-*, not BC)")
        self.qvalues = torch.nn.ModuleList(qvalues)
        self.value = value
        self.obs_dim = int(obs_dim)

    @classmethod
    def from_run(cls, run, *, target: bool = True) -> IQLScore:
        """From :func:`fanav_trl.diagnostics.load_run`'s result: its target twin Q (as the actor's weights
        use) or online Q (``target=False``), and V."""
        if getattr(run, "value", None) is None:
            raise ValueError(f"{getattr(run, 'run_dir', 'this run')} has no critics (a BC run); pass an IQL-* run")
        return cls(run.target_qvalues if target else run.qvalues, run.value, run.obs_dim)

    @torch.no_grad()
    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        td = TensorDict({OBSERVATION: obs, ACTION: action}, obs.shape[:-1])
        q = torch.stack([q(td.clone(False)).get("state_action_value").squeeze(-1) for q in self.qvalues], 0)
        v = self.value(TensorDict({OBSERVATION: obs}, obs.shape[:-1])).get("state_value").squeeze(-1)
        return v - q.amin(0)


class SafetyShield(TensorDictModuleBase):
    """Wrap ``actor`` with a risk check against ``scorer`` at threshold ``eps`` (see the module doc).

    Args:
        actor: any module ``"observation" -> "action"``.
        scorer: ``score(obs [M, D], action [M, A]) -> [M]``, higher = riskier, with ``obs_dim`` and
            ``score_range = (lo, hi)`` (the open interval of its values) attributes.
        eps: the threshold, strictly inside ``score_range`` (for P(collision): in (0, 1)).
        candidates: :class:`OffsetCandidates` (default, on the actor's bounds) or :class:`PolicyCandidates`.
        action_low, action_high: the action bounds for the distance to the actor's action (default: the
            actor's ``fanav_config``, as :func:`~fanav_trl.learn.models.make_actor` records them).
    """

    def __init__(self, actor, scorer, eps: float, candidates=None, *, action_low=None, action_high=None,
                 intervention_key: str = INTERVENED, risk_key: str = SHIELD_RISK):
        super().__init__()
        cfg = getattr(actor, "fanav_config", None) or {}
        if action_low is None or action_high is None:
            if "action_low" not in cfg:
                raise ValueError("SafetyShield needs action_low/action_high for an actor without fanav_config "
                                 "(built by fanav_trl.learn.models.make_actor)")
            action_low, action_high = cfg["action_low"], cfg["action_high"]
        low, high = _bounds(action_low, action_high)
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.actor, self.scorer = actor, scorer
        if candidates is None:
            candidates = OffsetCandidates(low.tolist(), high.tolist())
        k = getattr(candidates, "k", None)
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"the shield needs K >= 1 candidates (got K = {k!r}); use OffsetCandidates or "
                             "PolicyCandidates(policy, k>=1)")
        self.candidates = candidates
        a_dim, s_dim = _obs_dim_of(actor), _obs_dim_of(scorer)
        if s_dim is None:
            raise ValueError(f"the scorer {type(scorer).__name__} has no obs_dim; give it one (its observation size)")
        if a_dim is not None and a_dim != s_dim:
            raise ValueError(f"the critic scores observations of size {s_dim} but the actor reads {a_dim}; use a "
                             "critic trained on the actor's observation layout (same lidar_bins)")
        c_dim = getattr(candidates, "obs_dim", None)
        if c_dim is not None and c_dim != s_dim:
            raise ValueError(f"the candidate policy reads observations of size {c_dim} but the critic scores {s_dim}; "
                             "use a behaviour policy of the same observation layout")
        self.obs_dim = s_dim
        lo, hi = getattr(scorer, "score_range", (-math.inf, math.inf))
        eps = float(eps)
        if not (math.isfinite(eps) and lo < eps < hi):
            raise ValueError(f"eps={eps} is outside the score's range ({lo}, {hi}) of "
                             f"{getattr(scorer, 'score_name', type(scorer).__name__)}; pick eps strictly inside it")
        self.eps = eps
        self.intervention_key, self.risk_key = intervention_key, risk_key
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(dict.fromkeys([*actor.out_keys, ACTION, intervention_key, risk_key]))
        self.fanav_config = dict(cfg)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.actor(tensordict)
        with torch.no_grad():
            a0 = tensordict.get(ACTION)
            obs = tensordict.get(OBSERVATION)
            lead = a0.shape[:-1]
            a_dim, d = a0.shape[-1], obs.shape[-1]
            a_flat, o_flat = a0.reshape(-1, a_dim), obs.reshape(-1, d)
            m = a_flat.shape[0]
            cand = self.candidates(tensordict, a_flat)  # [M, K, A]
            k = cand.shape[1]
            acts = torch.cat([a_flat.unsqueeze(1), cand], 1)  # [M, K + 1, A]
            score = self.scorer(o_flat.unsqueeze(1).expand(m, k + 1, d).reshape(-1, d), acts.reshape(-1, a_dim))
            score = score.reshape(m, k + 1)
            span = (self.action_high - self.action_low).to(a0)
            dist = ((cand - a_flat.unsqueeze(1)) / span).norm(dim=-1)  # [M, K]
            inf = torch.full_like(dist, math.inf)
            ok = score[:, 1:] <= self.eps
            nearest_ok = torch.where(ok, dist, inf).argmin(1) + 1
            lowest = score.amin(1, keepdim=True)
            nearest_lowest = torch.where(score[:, 1:] == lowest, dist, inf).argmin(1) + 1
            choice = torch.where(ok.any(1), nearest_ok, nearest_lowest)  # index into acts
            keep = (score[:, 0] <= self.eps) | (~ok.any(1) & (score[:, 0] == lowest[:, 0]))
            picked = acts.gather(1, choice.view(m, 1, 1).expand(m, 1, a_dim)).squeeze(1)
            out = torch.where(keep.unsqueeze(-1), a_flat, picked)
            tensordict.set(ACTION, out.reshape(*lead, a_dim))
            tensordict.set(self.intervention_key, (~keep).reshape(*lead, 1))
            tensordict.set(self.risk_key, score[:, :1].reshape(*lead, 1))
        return tensordict


class InterventionCounter:
    """A policy for :class:`~fanav_trl.evaluate.Evaluator` that wraps ``policy`` (a :class:`SafetyShield` or
    any actor) and counts the robot-steps it is called on and the shield's interventions (``steps``,
    ``interventions``, ``rate`` in %); with ``keep``, also the states it sees (observation, pose,
    velocity, goal in world xy), for branched rollouts from them."""

    def __init__(self, policy, keep: bool = False):
        self.policy, self.keep = policy, keep
        self.obs_dim = getattr(policy, "obs_dim", None) or (getattr(policy, "fanav_config", None) or {}).get("obs_dim")
        self.steps = self.interventions = 0
        self.states: list[dict[str, torch.Tensor]] = []

    @property
    def rate(self) -> float:
        return 100.0 * self.interventions / max(self.steps, 1)

    def __call__(self, td):
        if self.keep:
            pose, goal = td.get(POSE).double(), td.get(GOAL).double()
            heading = pose[:, 2] + goal[:, 1]
            gxy = torch.stack([pose[:, 0] + goal[:, 0] * heading.cos(), pose[:, 1] + goal[:, 0] * heading.sin()], 1)
            self.states.append({"obs": td.get(OBSERVATION).clone(), "pose": pose, "vel": td.get(VELOCITY).double(),
                                "goal_xy": gxy})
        td = self.policy(td)
        self.steps += int(td.batch_size.numel())
        if INTERVENED in td.keys():
            self.interventions += int(td.get(INTERVENED).sum())
        return td
