"""Does a score rank candidate actions by their real collision outcome?  Branched rollouts as ground truth.

At a set of states (a robot's pose, velocity and goal), every candidate action is applied once and the
actor then drives ``horizon`` steps (:func:`branch_crashes`, one batched
:class:`~fanav_trl.sim.env.NavSim`, chunked over states): the candidate's ground truth is whether that
branch collided.  A score (lower = safer: a risk critic's P(collision), IQL's ``V - min Q``) is judged
only where the outcomes differ within a state (a *mixed* state):

* ``pair_auc`` -- the share of (crashing, safe) candidate pairs of the state whose crashing member it
  scores riskier, ties counting half (0.5 = chance, 1 = perfect);
* ``top1_safe`` -- 1 if its lowest-score candidate is safe; among equal lowest scores the first
  candidate counts (column 0, the actor's own action: what a shield keeps when it cannot tell them apart).

:func:`state_ranking` gives both per state (NaN where a state is not mixed), :func:`ranking_metrics` their
means with the reference rates ``random_safe`` (share of safe candidates: a random pick) and
``actor_safe`` (column 0, the actor's own action), and :func:`paired_ranking_difference` a bootstrap
interval of score A minus score B over the same mixed states, resampled within each group (room).

Example (scores of 2 states x 3 candidates; state 1 has no safe candidate, so it is not mixed)::

    >>> import torch
    >>> crash = torch.tensor([[True, False, False], [True, True, True]])
    >>> per = state_ranking(torch.tensor([[0.9, 0.1, 0.2], [0.5, 0.4, 0.3]]), crash)
    >>> per["mixed"].tolist(), per["pair_auc"][0].item(), per["top1_safe"][0].item()
    ([True, False], 1.0, 1.0)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from fanav_trl.diagnostics.checkpoint import deterministic

__all__ = ["branch_crashes", "pre_crash_rows", "state_ranking", "ranking_metrics", "paired_ranking_difference"]


def pre_crash_rows(call_sizes: Sequence[int], steps: torch.Tensor, collision: torch.Tensor,
                   window: int) -> torch.Tensor:
    """Row indices, into the concatenated states a policy saw over an Evaluator rollout, of the last
    ``window`` steps before each collision (the colliding step's own state included).

    ``call_sizes``: the batch size of each policy call, in order (call ``t`` is step ``t``); ``steps`` /
    ``collision``: every robot's episode length and outcome (``[n]``, the rollout's robot order, e.g.
    ``episodes["steps"].reshape(-1)``). A call of all ``n`` robots maps row ``i`` to robot ``i``; a
    smaller one (the Evaluator's ``skip_finished``) holds the robots still running at step ``t`` --
    those with ``steps > t`` -- in robot order. A call size that matches neither is refused.

        >>> pre_crash_rows([3, 3, 2], torch.tensor([3, 1, 3]), torch.tensor([True, False, False]), window=2)
        tensor([3, 6])
    """
    steps, collision = torch.as_tensor(steps).reshape(-1), torch.as_tensor(collision).reshape(-1).bool()
    n = steps.numel()
    if window < 1:
        raise ValueError(f"window={window} must be >= 1 (steps before a collision)")
    if collision.numel() != n:
        raise ValueError(f"steps ({n}) and collision ({collision.numel()}) need one entry per robot")
    rows, offset = [], 0
    for t, m in enumerate(int(m) for m in call_sizes):
        robots = torch.arange(n) if m == n else torch.nonzero(steps > t).reshape(-1)
        if robots.numel() != m:
            raise ValueError(f"call {t} holds {m} rows but {robots.numel()} robots were running at step {t}; "
                             "pass the policy calls of one rollout and its episodes' steps")  # fmt: skip
        keep = collision[robots] & (t >= steps[robots] - window) & (t < steps[robots])
        rows.append(offset + torch.nonzero(keep).reshape(-1))
        offset += m
    return torch.cat(rows) if rows else torch.zeros(0, dtype=torch.long)


@torch.no_grad()
def branch_crashes(actor, scenario, states: Mapping[str, torch.Tensor], actions: torch.Tensor, *,
                   horizon: int = 15, robot="turtlebot", seed: int = 0, chunk: int = 4096,
                   lidar_threads: int = 1) -> torch.Tensor:
    """Bool ``[S, C]``: robot (s, c) starts at state s (``states["pose"]`` ``[S, 3]``, ``"vel"`` ``[S, 2]``,
    ``"goal_xy"`` ``[S, 2]``, ``"obs"`` ``[S, D]``), applies ``actions[s, c]`` once, then ``actor`` drives
    ``horizon`` steps deterministically: did it collide before its episode ended (goal, collision or time)?

    Robots of one chunk (whole states, at most ``max(chunk, C)`` robots) share one NavSim; the outcome
    of a branch does not depend on the chunking (robots do not see each other; static rooms only: a room
    with pedestrians is refused, its crowd would need a state of its own per branch).  Ray casting is nearly all
    of the cost (1080 rays per robot-step); ``lidar_threads`` is PyBullet's ``rayTestBatch`` threads."""
    from fanav_trl.sim.env import NavSim  # the simulator only where branches are rolled out
    from fanav_trl.sim.envargs import as_scenario

    if actions.dim() != 3 or actions.shape[2] != 2 or actions.shape[1] < 1:
        raise ValueError(f"actions must be [states, candidates >= 1, 2] (v, w), got {tuple(actions.shape)}")
    s, c = actions.shape[:2]
    bad = [k for k in ("pose", "vel", "goal_xy", "obs") if k not in states or states[k].shape[0] != s]
    if bad:
        raise ValueError(f"states needs 'pose', 'vel', 'goal_xy', 'obs' with {s} rows (one per state), not {bad}")
    if horizon < 0 or chunk < 1:
        raise ValueError(f"horizon={horizon} must be >= 0 and chunk={chunk} >= 1")
    scenario = as_scenario(scenario)
    if scenario.pedestrians is not None:
        raise ValueError(f"room {scenario.name!r} has pedestrians; branch_crashes rolls out static rooms only")
    if s == 0:
        return torch.zeros(0, c, dtype=torch.bool)
    act = deterministic(actor)
    per = max(1, int(chunk) // c)  # states per chunk
    out_rows = []
    for i in range(0, s, per):
        j = min(s, i + per)
        n = (j - i) * c
        sim = NavSim(scenario, robot, num_envs=n, seed=seed, lidar_bins=int(states["obs"].shape[1]) - 4,
                     lidar_threads=lidar_threads)
        try:
            sim.pose, sim.vel, sim.goal_xy = (np.repeat(states[k][i:j].numpy().astype(np.float64), c, 0)
                                              for k in ("pose", "vel", "goal_xy"))
            sim.steps = np.zeros(n, dtype=np.int64)
            out = sim.step(actions[i:j].reshape(-1, 2).numpy())
            crash, done = out["collision"][:, 0].copy(), out["done"][:, 0].copy()
            for _ in range(int(horizon)):
                if done.all():
                    break
                out = sim.step(act(torch.as_tensor(out["observation"])).numpy())
                crash |= ~done & out["collision"][:, 0]
                done |= out["done"][:, 0]
        finally:
            sim.close()
        out_rows.append(torch.as_tensor(crash).reshape(j - i, c))
    return torch.cat(out_rows, 0)


def state_ranking(score: torch.Tensor, crash: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per state of ``score`` / ``crash`` ``[S, C]``: ``mixed`` (bool), ``pair_auc`` and ``top1_safe``
    (float64, NaN where the state is not mixed).  Lower score = judged safer."""
    score, crash = torch.as_tensor(score, dtype=torch.float64), torch.as_tensor(crash, dtype=torch.bool)
    if score.shape != crash.shape or score.dim() != 2:
        raise ValueError(f"score and crash must both be [states, candidates], got {tuple(score.shape)} and "
                         f"{tuple(crash.shape)}")
    if not torch.isfinite(score).all():
        raise ValueError("score has non-finite values (NaN or inf); a scorer must give every candidate a number")
    mixed = crash.any(1) & (~crash).any(1)
    # all (crashing i, safe j) pairs of a state at once: [S, C, C]
    diff = score[:, :, None] - score[:, None, :]
    pairs = crash[:, :, None] & ~crash[:, None, :]
    right = ((diff > 0).double() + 0.5 * (diff == 0).double()) * pairs
    n_pairs = pairs.sum((1, 2)).double()
    auc = torch.where(mixed, right.sum((1, 2)) / n_pairs.clamp_min(1), torch.nan)
    best = score.argmin(1)
    top1 = torch.where(mixed, (~crash.gather(1, best[:, None]).squeeze(1)).double(), torch.nan)
    return {"mixed": mixed, "pair_auc": auc, "top1_safe": top1}


def ranking_metrics(score: torch.Tensor, crash: torch.Tensor) -> dict:
    """Means over the mixed states of :func:`state_ranking` (column 0 of ``crash``: the actor's own action)."""
    per = state_ranking(score, crash)
    mixed, m = per["mixed"], int(per["mixed"].sum())
    crash = torch.as_tensor(crash, dtype=torch.bool)
    nan = float("nan")
    return {"states": int(crash.shape[0]), "mixed_states": m,
            "pair_auc": float(per["pair_auc"][mixed].mean()) if m else nan,
            "top1_safe": float(per["top1_safe"][mixed].mean()) if m else nan,
            "random_safe": float((~crash[mixed]).double().mean()) if m else nan,
            "actor_safe": float((~crash[mixed, 0]).double().mean()) if m else nan}


def paired_ranking_difference(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor], *, n_boot: int = 4000,
                              ci: float = 0.95, seed: int = 0) -> tuple[float, float, float, int]:
    """(mean, lo, hi, n) of per-state metric A - B over the states where both are defined (not NaN).

    ``a``, ``b``: one tensor per group (e.g. room) of per-state values of the same states (A's and B's
    :func:`state_ranking` entries).  The pooled mean weights every state equally; the percentile
    interval resamples states with replacement within each group (its count kept)."""
    if len(a) != len(b) or not a:
        raise ValueError(f"paired_ranking_difference needs the same non-empty groups, got {len(a)} and {len(b)}")
    if not (0 < ci < 1) or n_boot < 1:
        raise ValueError(f"ci={ci} must be in (0, 1) and n_boot={n_boot} >= 1")
    ds = []
    for x, y in zip(a, b):
        x, y = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)
        if x.shape != y.shape:
            raise ValueError(f"paired values need the same states, got shapes {tuple(x.shape)} and {tuple(y.shape)}")
        ok = ~(x.isnan() | y.isnan())
        ds.append((x[ok] - y[ok]).numpy())
    n = int(sum(d.size for d in ds))
    if n == 0:
        return float("nan"), float("nan"), float("nan"), 0
    rng = np.random.default_rng(seed)
    total = np.zeros(int(n_boot))
    for d in ds:
        if d.size:
            total += d[rng.integers(d.size, size=(int(n_boot), d.size))].sum(1)
    lo, hi = np.quantile(total / n, [(1 - ci) / 2, (1 + ci) / 2])
    return float(np.concatenate(ds).mean()), float(lo), float(hi), n
