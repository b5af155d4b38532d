"""Near-miss failure injection for data collection, and the env/policy factories of the collectors.

:class:`NearMissInjector` wraps a collection policy (the LiDAR demonstrator or the
:class:`~fanav_trl.sim.expert.PlannerExpert`).  At the start of each episode (``"is_init"``, from
TorchRL's :class:`~torchrl.envs.InitTracker`) the episode is *armed* with probability ``p_arm``.
An armed episode follows the demonstrator until it reaches a *near miss*: a state at least
``min_step`` steps in, whose smallest LiDAR range (read from the normalised ``"observation"`` bins,
``x obs_range`` metres, measured from the robot centre) is below ``near_range`` metres.  From that
state on, for the rest of the episode, one bad controller drawn at random drives:

* ``noise``  (regime 2): random commands held for bursts of ``burst_len`` steps, forward speed at
  least ``0.5 v_max`` (a driver that has lost it);
* ``goal``   (regime 3): full speed at the goal, ``w = clip(2 phi, +-w_max)``, ignoring obstacles;
* ``frozen`` (regime 4): a frozen turn, one constant (v, w) with ``v in [0.6, 1] v_max``,
  ``|w| in [0.1, 0.4] w_max`` (wide circles that meet an obstacle), until the end.

So the critic sees the demonstrator's action and a bad action from the same kind of states (near
obstacles), while the demonstrator's success data stays clean.  Each step writes ``"regime"``
(int64 ``[1]``: 0 clean, 1 armed but not yet triggered, 2-4 the bad controller) and
``"injected"`` (bool ``[1]``: this action came from the bad controller); the episode's regime is its
last step's value.

``recipes/collect.py`` arms episodes only with ``inject=near_miss``; its default (``inject=none``,
``p_arm=0``) leaves every action to the stochastic data policy (:class:`fanav_trl.demonstrator.NoisyPolicy`),
so D_col is the policy's own collisions, as in the paper.

Every random draw comes from a ``numpy.random.Generator`` seeded by ``seed``.  This module lives at
the package top (not in ``learn/``) because its factories build simulator objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = [
    "REGIMES",
    "NearMissConfig",
    "NearMissInjector",
    "make_collect_env",
    "make_collect_policy",
]

REGIMES = {0: "clean", 1: "armed", 2: "noise", 3: "goal", 4: "frozen"}
_MODE_CODE = {"noise": 2, "goal": 3, "frozen": 4}


@dataclass(frozen=True)
class NearMissConfig:
    """Near-miss injection settings (see the module docstring); distances in metres."""

    p_arm: float = 0.0
    near_range: float = 0.45
    min_step: int = 3
    modes: tuple[str, ...] = ("noise", "goal", "frozen")
    burst_len: tuple[int, int] = (2, 6)

    def __post_init__(self):
        if not 0.0 <= self.p_arm <= 1.0:
            raise ValueError(f"NearMissConfig.p_arm must be in [0, 1], got {self.p_arm}")
        if self.near_range <= 0:
            raise ValueError(f"NearMissConfig.near_range must be > 0 m, got {self.near_range}")
        bad = [m for m in self.modes if m not in _MODE_CODE]
        if bad or not self.modes:
            raise ValueError(f"NearMissConfig.modes {list(self.modes)}: use a non-empty subset of "
                             f"{list(_MODE_CODE)}")
        lo, hi = self.burst_len
        if not 1 <= lo <= hi:
            raise ValueError(f"NearMissConfig.burst_len must be (lo, hi) with 1 <= lo <= hi, "
                             f"got {self.burst_len}")


class NearMissInjector(TensorDictModuleBase):
    """Wrap ``policy`` with near-miss failure injection (see the module docstring).

    Args:
        policy: a TensorDictModule writing ``"action"`` (v [m/s], w [rad/s]).
        v_max, w_max: the robot's limits (m/s, rad/s).  lidar_bins, obs_range (m): the
            observation layout of :class:`~fanav_trl.sim.env.NavEnv` (36 bins, 5 m).
        config: :class:`NearMissConfig`.  seed: seed of every draw.
    """

    def __init__(self, policy, *, v_max: float, w_max: float, lidar_bins: int = 36, obs_range: float = 5.0,
                 config: NearMissConfig | None = None, seed: int = 0):
        super().__init__()
        self.policy = policy
        self.v_max, self.w_max = float(v_max), float(w_max)
        self.lidar_bins, self.obs_range = int(lidar_bins), float(obs_range)
        self.config = config or NearMissConfig()
        self.in_keys = list(dict.fromkeys(list(getattr(policy, "in_keys", [])) + ["observation", "is_init"]))
        self.out_keys = ["action", "regime", "injected"]
        self._rng = np.random.default_rng(seed)
        self._n = None

    def _alloc(self, n: int) -> None:
        self._n = n
        self.armed = np.zeros(n, bool)
        self.mode = np.zeros(n, np.int64)  # 0 none, else regime code
        self.step = np.zeros(n, np.int64)
        self.held = np.zeros((n, 2))
        self.burst_left = np.zeros(n, np.int64)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "is_init" not in tensordict.keys():
            raise KeyError("NearMissInjector needs 'is_init': wrap the env as "
                           "TransformedEnv(env, InitTracker())")
        bshape = tensordict.batch_size
        obs = tensordict.get("observation").detach().cpu().double().numpy().reshape(-1, self.lidar_bins + 4)
        n = obs.shape[0]
        if self._n != n:
            self._alloc(n)
        cfg, rng = self.config, self._rng
        init = tensordict.get("is_init").cpu().numpy().reshape(n)
        # same number of draws every step, whatever the state: reproducible streams
        u_arm = rng.random(n)
        u_mode = rng.integers(0, len(cfg.modes), n)
        u_act = rng.random((n, 2))
        u_len = rng.integers(cfg.burst_len[0], cfg.burst_len[1] + 1, n)
        u_sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
        self.armed = np.where(init, u_arm < cfg.p_arm, self.armed)
        self.mode = np.where(init, 0, self.mode)
        self.step = np.where(init, 0, self.step)
        self.burst_left = np.where(init, 0, self.burst_left)

        tensordict = self.policy(tensordict)
        act_t = tensordict.get("action")
        act = act_t.detach().cpu().double().numpy().reshape(n, 2).copy()

        min_r = obs[:, : self.lidar_bins].min(1) * self.obs_range
        phi = obs[:, self.lidar_bins + 1] * math.pi
        trig = self.armed & (self.mode == 0) & (self.step >= cfg.min_step) & (min_r < cfg.near_range)
        codes = np.array([_MODE_CODE[m] for m in cfg.modes])
        self.mode = np.where(trig, codes[u_mode], self.mode)
        frozen_v = (0.6 + 0.4 * u_act[:, 0]) * self.v_max
        frozen_w = u_sign * (0.1 + 0.3 * u_act[:, 1]) * self.w_max  # turn radius >= v / w ~ 0.5-3 m
        frozen = np.stack([frozen_v, frozen_w], -1)
        self.held = np.where((trig & (self.mode == 4))[:, None], frozen, self.held)

        # noise bursts: redraw the held command when a burst ends
        noise = self.mode == 2
        redraw = noise & (self.burst_left <= 0)
        rnd = np.stack([(0.5 + 0.5 * u_act[:, 0]) * self.v_max, (2 * u_act[:, 1] - 1) * self.w_max], -1)
        self.held = np.where(redraw[:, None], rnd, self.held)
        self.burst_left = np.where(redraw, u_len, self.burst_left) - noise
        goal_cmd = np.stack([np.full(n, self.v_max), np.clip(2.0 * phi, -self.w_max, self.w_max)], -1)
        act = np.where((self.mode == 3)[:, None], goal_cmd, act)
        act = np.where(((self.mode == 2) | (self.mode == 4))[:, None], self.held, act)
        injected = self.mode > 0
        regime = np.where(injected, self.mode, np.where(self.armed, 1, 0))
        self.step = self.step + 1

        dev = act_t.device
        tensordict.set("action", torch.as_tensor(act, dtype=act_t.dtype, device=dev).reshape(*bshape, 2))
        tensordict.set("regime", torch.as_tensor(regime, dtype=torch.int64, device=dev).reshape(*bshape, 1))
        tensordict.set("injected", torch.as_tensor(injected, device=dev).reshape(*bshape, 1))
        return tensordict


# ------------------------------------------------------------------------------------------------
# factories (top-level functions: picklable for MultiSyncCollector workers)
# ------------------------------------------------------------------------------------------------
def make_collect_env(scenario: str, robot: str, num_envs: int, seed: int, max_steps: int | None = None,
                     lidar_bins: int = 36):
    """A batched :class:`~fanav_trl.sim.env.NavEnv` on random tasks, with ``InitTracker``."""
    from torchrl.envs import InitTracker, TransformedEnv

    from fanav_trl.sim.env import NavEnv

    env = NavEnv(scenario, robot, num_envs=num_envs, seed=int(seed), max_steps=max_steps,
                 lidar_bins=lidar_bins)
    return TransformedEnv(env, InitTracker())


def make_collect_policy(policy: str, scenario: str, robot: str, seed: int, *, injection: NearMissConfig,
                        noise=None, expert_p_random: float = 0.0, expert_burst_prob: float = 0.0,
                        lidar_bins: int = 36, loader=None):
    """The collection policy, wrapped in a :class:`NearMissInjector` (``injection.p_arm=0``: never
    branches, every row is the data policy's own); every draw is seeded from ``seed``.

    ``policy="expert"``: the :class:`~fanav_trl.sim.expert.PlannerExpert` (with its own random-action
    injection ``expert_p_random`` / ``expert_burst_prob``), plus ``noise`` on its action if that is
    stochastic (``gaussian`` / ``correlated`` only: it has no distribution to ``sample``).  Otherwise
    ``policy`` is an actor checkpoint of :func:`fanav_trl.learn.models.save_actor` (the demonstrator or
    an RL policy), loaded with ``fanav_trl.demonstrator.load_demonstrator(path, noise, seed)`` (or with
    ``loader(path)`` if given).  ``noise``: a :class:`fanav_trl.demonstrator.NoiseConfig` (None: the
    deterministic mean action)."""
    from fanav_trl.demonstrator import NoiseConfig, NoisyPolicy, load_demonstrator
    from fanav_trl.sim.env import OBS_RANGE
    from fanav_trl.sim.expert import InjectionConfig, PlannerExpert
    from fanav_trl.sim.scenario import load_robot

    prof = load_robot(robot)
    noise = noise or NoiseConfig()
    ss = np.random.SeedSequence([int(seed), 7])
    s_base, s_inj = (int(s.generate_state(1)[0]) for s in ss.spawn(2))
    if policy == "expert":
        inj = InjectionConfig(p_random=expert_p_random, burst_prob=expert_burst_prob)
        base = PlannerExpert(scenario, robot, seed=s_base, injection=inj)
        if noise.stochastic:
            base = NoisyPolicy(base, noise, seed=s_base + 1, low=[prof.v_min, -prof.w_max],
                               high=[prof.v_max, prof.w_max])
    elif loader is not None:
        base = loader(policy)
    else:
        base = load_demonstrator(policy, noise=noise, seed=s_base)
    return NearMissInjector(base, v_max=prof.v_max, w_max=prof.w_max, lidar_bins=lidar_bins,
                            obs_range=OBS_RANGE, config=injection, seed=s_inj)
