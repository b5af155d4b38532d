"""A LiDAR demonstrator: the privileged planner distilled (DAgger) into a policy of the robot's own
observation, as the paper's expert was a LiDAR policy.

The teacher is :class:`~fanav_trl.sim.expert.PlannerExpert` (it reads ``"pose"`` and the map); the
student is the same network family as the offline actors (:func:`fanav_trl.learn.models.make_actor`,
a TanhNormal MLP) and reads only ``"observation"``.

DAgger (Ross et al., 2011):

* round 0 rolls out the teacher itself (beta = 1);
* round k >= 1 rolls out the beta_k-mixture ``a = teacher(s)`` with probability ``beta_k`` and
  ``a = student(s)`` (deterministic) otherwise, per step and per robot, ``beta_k = beta_decay ** k``;
* every visited state is labelled with the teacher's action (``"expert_action"``) and appended to
  one aggregated :class:`~torchrl.data.TensorDictReplayBuffer`;
* the student is retrained (warm start) on the aggregate.

Rollouts run in a batched :class:`~fanav_trl.sim.env.NavEnv` on random start/goal pairs of the
training room through a :class:`torchrl.collectors.Collector`.  After each round the student is
evaluated (deterministic action) on the room's *validation* task set, never the evaluation trials,
and the round with the best validation success rate is kept.

Student loss: mean squared error of the deterministic action ``tanh``-squashed mean, with each
action dimension divided by its range (v and w weigh the same).  A maximum-likelihood fit of a
unimodal TanhNormal to teacher labels on the action bounds (the planner often commands exactly
``v_max`` or ``+-w_max``) pushes the pre-squash mean to infinity; the regression fits them directly.
The saved actor is still a TanhNormal actor (its scale head untouched), so BC and IQL on data it
collected train the very same family.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from fanav_trl.evaluate import Evaluator
from fanav_trl.learn.models import load_actor, make_actor, save_actor
from fanav_trl.sim.env import NavEnv
from fanav_trl.sim.expert import PlannerExpert

__all__ = [
    "DistillConfig",
    "MixturePolicy",
    "NoisyPolicy",
    "NOISE_KINDS",
    "NoiseConfig",
    "distill_demonstrator",
    "dagger_round",
    "load_demonstrator",
    "student_loss",
]


@dataclass
class DistillConfig:
    """Everything the distillation reads (saved next to its outputs)."""

    scenario: str = "SEnv1"
    robot: str = "turtlebot"
    rounds: int = 6  # DAgger rounds after round 0 (total rounds + 1)
    num_envs: int = 16
    frames_round0: int = 24_000  # teacher transitions in round 0
    frames_per_round: int = 12_000  # mixture transitions per later round
    beta_decay: float = 0.5  # beta_k = beta_decay ** k
    train_steps_round0: int = 4_000
    train_steps_per_round: int = 2_000
    batch_size: int = 256
    lr: float = 1e-3
    hidden: tuple[int, ...] = (256, 256)
    lidar_bins: int = 36
    buffer_size: int = 400_000
    val_tasks: int = 100  # validation tasks of the room used per round
    seed: int = 0
    out: str = "results/demonstrator"


NOISE_KINDS = ("none", "gaussian", "correlated", "sample")


@dataclass
class NoiseConfig:
    """Behaviour noise of a collection policy (what makes it stochastic); actions stay in the robot's bounds.

    ``kind``:

    * ``"none"``: the deterministic (mean) action;
    * ``"gaussian"``: mean action + white Gaussian noise of std ``std`` per action dim (m/s, rad/s),
      clipped to the bounds;
    * ``"correlated"``: mean action + an AR(1) (discrete Ornstein-Uhlenbeck) noise
      ``e_t = corr * e_{t-1} + sqrt(1 - corr**2) * std * eps_t`` (stationary std ``std``, restarted
      from ``e_0 = std * eps_0`` at every episode start), clipped to the bounds;
    * ``"sample"``: a draw from the actor's own TanhNormal with its scale multiplied by ``scale``
      (``scale=1``: the policy's own distribution; ``0``: the mean action).  Needs an actor of
      :func:`fanav_trl.learn.models.make_actor`.

    ``burst_prob``: per-step chance that a burst of ``burst_len`` uniformly random actions starts
    (on top of any kind).  ``NoiseConfig()`` is noise-free; ``NoiseConfig(std=(0.1, 0.5))`` is
    white Gaussian noise (the kind defaults to ``"gaussian"``).
    """

    std: tuple[float, float] = (0.0, 0.0)
    burst_prob: float = 0.0
    burst_len: tuple[int, int] = (3, 8)
    kind: str = "gaussian"
    corr: float = 0.0
    scale: float = 1.0

    def __post_init__(self):
        if self.kind not in NOISE_KINDS:
            raise ValueError(f"NoiseConfig.kind={self.kind!r}: use one of {list(NOISE_KINDS)}")
        if any(s < 0 for s in self.std) or not 0.0 <= self.burst_prob <= 1.0:
            raise ValueError(f"NoiseConfig needs std >= 0 and 0 <= burst_prob <= 1, got {self}")
        if self.scale < 0:
            raise ValueError(f"NoiseConfig.scale must be >= 0 (a multiplier of the policy's std), got {self.scale}")
        if not 0.0 <= self.corr < 1.0:
            raise ValueError(f"NoiseConfig.corr must be in [0, 1) (AR(1) coefficient), got {self.corr}")
        if not 1 <= self.burst_len[0] <= self.burst_len[1]:
            raise ValueError(f"NoiseConfig.burst_len must be (lo, hi), 1 <= lo <= hi; got {self.burst_len}")

    @property
    def stochastic(self) -> bool:
        """Whether the actions differ from the mean action at all."""
        if self.burst_prob > 0:
            return True
        if self.kind == "sample":
            return self.scale > 0
        return self.kind != "none" and any(s > 0 for s in self.std)


def _deterministic(actor, td: TensorDictBase) -> torch.Tensor:
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(td.select("observation").clone(False))["action"]


class MixturePolicy(TensorDictModuleBase):
    """DAgger's beta-mixture: writes ``"action"`` (teacher with prob. beta, else the student's
    deterministic action) and ``"expert_action"`` (the teacher's label, always)."""

    def __init__(self, teacher: PlannerExpert, student, beta: float, seed: int = 0):
        super().__init__()
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1], got {beta}")
        self.teacher, self.student, self.beta = teacher, student, float(beta)
        self.in_keys = ["observation", "pose", "goal"]
        self.out_keys = ["action", "expert_action", "teacher_acted"]
        self._gen = torch.Generator().manual_seed(int(seed))

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        label = self.teacher(td.select("pose", "goal").clone(False))["action"]
        n = label.shape[:-1]
        if self.beta >= 1.0:
            use_teacher = torch.ones(*n, 1, dtype=torch.bool)
            action = label
        else:
            use_teacher = torch.rand(*n, 1, generator=self._gen) < self.beta
            action = torch.where(use_teacher, label, _deterministic(self.student, td).to(label.dtype))
        td.set("expert_action", label)
        td.set("teacher_acted", use_teacher)
        td.set("action", action)
        return td


class NoisyPolicy(TensorDictModuleBase):
    """A collection policy: the mean action of ``actor`` plus the behaviour noise of :class:`NoiseConfig`.

    ``actor``: a :func:`~fanav_trl.learn.models.make_actor` actor (the demonstrator, or any saved
    actor such as an RL policy; its mean is its deterministic action), or any policy module that
    writes ``"action"`` (e.g. the :class:`~fanav_trl.sim.expert.PlannerExpert`; then pass the action
    bounds ``low`` / ``high``, and ``kind="sample"`` is refused).  Writes the executed ``"action"``.
    Every draw comes from one ``torch.Generator`` seeded by ``seed``; each step draws the same
    numbers whatever the state (reproducible streams).  ``noise.kind="correlated"`` restarts its
    noise where ``"is_init"`` (TorchRL's ``InitTracker``) is True.
    """

    def __init__(self, actor, noise: NoiseConfig | None = None, seed: int = 0, *, low=None, high=None):
        super().__init__()
        self.actor = actor
        self.noise = noise or NoiseConfig()
        cfg = getattr(actor, "fanav_config", None)
        self.is_actor = cfg is not None
        if self.is_actor:
            low, high = cfg["action_low"], cfg["action_high"]
        elif low is None or high is None:
            raise ValueError("NoisyPolicy around a policy that is not a fanav_trl actor needs low= and high= "
                             "(the action bounds)")
        if self.noise.kind == "sample" and not self.is_actor:
            raise ValueError("NoiseConfig.kind='sample' needs an actor with an action distribution "
                             "(fanav_trl.learn.models.make_actor); use 'gaussian' or 'correlated' for this policy")
        self.low = torch.as_tensor(low, dtype=torch.float32)
        self.high = torch.as_tensor(high, dtype=torch.float32)
        in_keys = ["observation"] if self.is_actor else list(getattr(actor, "in_keys", ["observation"]))
        if self.noise.kind == "correlated":
            in_keys.append("is_init")
        self.in_keys, self.out_keys = list(dict.fromkeys(in_keys)), ["action"]
        self._gen = torch.Generator().manual_seed(int(seed))
        self._burst: torch.Tensor | None = None
        self._ar: torch.Tensor | None = None

    def set_seed(self, seed: int) -> None:
        self._gen.manual_seed(int(seed))
        self._burst = None
        self._ar = None

    def _eps(self, td: TensorDictBase, shape) -> torch.Tensor:
        """Standard normal draws ``[m, d]``: white, or AR(1) with unit stationary variance (correlated)."""
        eps = torch.randn(shape, generator=self._gen)
        nz = self.noise
        if nz.kind != "correlated":
            return eps
        if self._ar is None or self._ar.shape != shape:  # first step: start every stream afresh
            self._ar = eps
            return self._ar
        init = td.get("is_init", None)
        restart = (torch.zeros(shape[0], dtype=torch.bool) if init is None
                   else init.reshape(-1).to(torch.bool).cpu())
        ar = nz.corr * self._ar + (1.0 - nz.corr**2) ** 0.5 * eps
        self._ar = torch.where(restart[:, None], eps, ar)
        return self._ar

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        nz = self.noise
        if self.is_actor and nz.kind == "sample":
            params = self.actor.module[0](td.select("observation").clone(False))
            loc, scale = params["loc"], params["scale"]
            shape = loc.shape
            eps = self._eps(td, loc.reshape(-1, shape[-1]).shape).reshape(shape).to(loc.dtype)
            u = loc + nz.scale * scale * eps
            # TorchRL's TanhNormal transform (tanh, then the affine map onto [low, high]), same rounding
            a = (self.high + self.low) / 2 + (self.high - self.low) / 2 * torch.tanh(u)
        elif self.is_actor:
            a = _deterministic(self.actor, td)
        else:
            a = self.actor(td)["action"]
        shape = a.shape
        flat = a.reshape(-1, shape[-1]).float()
        m = flat.shape[0]
        if nz.kind in ("gaussian", "correlated"):
            eps = self._eps(td, flat.shape)  # drawn every step, even with std 0: reproducible streams
            flat = flat + eps * torch.tensor(nz.std, dtype=flat.dtype)
        if nz.burst_prob > 0:
            if self._burst is None or self._burst.shape[0] != m:
                self._burst = torch.zeros(m, dtype=torch.long)
            lo, hi = nz.burst_len
            start = (self._burst == 0) & (torch.rand(m, generator=self._gen) < nz.burst_prob)
            lengths = torch.randint(lo, hi + 1, (m,), generator=self._gen)
            self._burst = torch.where(start, lengths, self._burst)
            rnd = self.low + (self.high - self.low) * torch.rand(flat.shape, generator=self._gen)
            flat = torch.where((self._burst > 0)[:, None], rnd, flat)
            self._burst = (self._burst - 1).clamp_min(0)
        td.set("action", torch.maximum(torch.minimum(flat, self.high), self.low).reshape(shape).to(a.dtype))
        return td


def student_loss(student, batch: TensorDictBase) -> torch.Tensor:
    """Range-normalised MSE between the student's deterministic action and the teacher's label."""
    cfg = student.fanav_config
    span = torch.tensor(cfg["action_high"]) - torch.tensor(cfg["action_low"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        pred = student(batch.select("observation").clone(False))["action"]
    return (((pred - batch["expert_action"]) / span) ** 2).mean()


def make_collector(env: NavEnv, policy: MixturePolicy, frames_per_batch: int) -> Collector:
    """An endless collector over ``env``; rounds take as many batches as they need from it."""
    return Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1,
                     reset_at_each_iter=False, exploration_type=ExplorationType.DETERMINISTIC,
                     auto_register_policy_transforms=False)


def dagger_round(collector: Collector, policy: MixturePolicy, buffer: TensorDictReplayBuffer, *,
                 beta: float, frames: int, progress: bool = True) -> dict:
    """Roll out the beta-mixture for >= ``frames`` transitions; append the labelled states to ``buffer``.

    ``policy`` is the collector's :class:`MixturePolicy`; its ``beta`` is set for this round.
    Returns counts of the round (frames added, teacher share, episodes ended by outcome).
    """
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must lie in [0, 1], got {beta}")
    policy.beta = float(beta)
    added = teacher_steps = 0
    outcomes = {"success": 0, "collision": 0, "timeout": 0}
    bar = tqdm(total=frames, desc=f"  rollouts beta={beta:.3f}", leave=False, disable=not progress)
    try:
        for batch in collector:
            flat = batch.reshape(-1)
            rows = flat.select("observation", "expert_action", "pose", "goal")
            buffer.extend(rows)
            added += rows.numel()
            teacher_steps += int(flat["teacher_acted"].sum())
            nxt = flat["next"]
            done = nxt["done"].reshape(-1)
            succ = nxt["success"].reshape(-1) & done
            coll = nxt["collision"].reshape(-1) & done & ~nxt["success"].reshape(-1)
            outcomes["success"] += int(succ.sum())
            outcomes["collision"] += int(coll.sum())
            outcomes["timeout"] += int(done.sum() - succ.sum() - coll.sum())
            bar.update(rows.numel())
            if added >= frames:
                break
    finally:
        bar.close()
    return {"frames": added, "teacher_share": teacher_steps / max(added, 1), "train_episodes": outcomes}


def train_student(student, optimizer, buffer: TensorDictReplayBuffer, steps: int, *, batch_size: int,
                  progress: bool = True, desc: str = "  train") -> float:
    """``steps`` Adam steps of :func:`student_loss` on batches from ``buffer``; returns the last loss."""
    loss_val = float("nan")
    bar = tqdm(range(steps), desc=desc, leave=False, disable=not progress)
    for i in bar:
        batch = buffer.sample(batch_size)
        loss = student_loss(student, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if i % 100 == 0 or i == steps - 1:
            loss_val = float(loss.detach())
            bar.set_postfix(loss=f"{loss_val:.4f}")
    return loss_val


def distill_demonstrator(config: DistillConfig | None = None, *, progress: bool = True, logger=None) -> dict:
    """Run DAgger with the planner as teacher; save the best student to ``config.out``.

    Writes ``<out>/demonstrator.pt`` (+ ``.json``; load with :func:`load_demonstrator`),
    ``<out>/config.json`` and ``<out>/rounds.json`` (per-round validation rates).  Returns the
    summary dict that ``rounds.json`` holds.
    """
    cfg = config or DistillConfig()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    torch.manual_seed(cfg.seed)
    env = NavEnv(cfg.scenario, cfg.robot, num_envs=cfg.num_envs, seed=cfg.seed, lidar_bins=cfg.lidar_bins)
    teacher = PlannerExpert(env.scenario, env.robot)
    low = [env.robot.v_min, -env.robot.w_max]
    high = [env.robot.v_max, env.robot.w_max]
    student = make_actor(cfg.lidar_bins + 4, low, high, cfg.hidden)
    optimizer = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    evaluator = Evaluator(scenarios=[cfg.scenario], trials=1, tasks=cfg.val_tasks, robot=cfg.robot,
                          split="validation", keep_trajectories=False, seed=cfg.seed)
    val_env = evaluator.make_env(evaluator.scenarios[0])
    policy = MixturePolicy(teacher, student, beta=1.0, seed=cfg.seed)
    collector = make_collector(env, policy, frames_per_batch=cfg.num_envs * 50)
    history, best = [], (-1.0, -1)
    t0 = time.time()
    try:
        for k in range(cfg.rounds + 1):
            beta = cfg.beta_decay**k
            frames = cfg.frames_round0 if k == 0 else cfg.frames_per_round
            stats = dagger_round(collector, policy, buffer, beta=beta, frames=frames, progress=progress)
            steps = cfg.train_steps_round0 if k == 0 else cfg.train_steps_per_round
            student.train()
            loss = train_student(student, optimizer, buffer, steps, batch_size=cfg.batch_size,
                                 progress=progress, desc=f"  train round {k}")
            student.eval()
            ep, _ = evaluator.run_room(student, evaluator.scenarios[0], env=val_env)
            rates = {m: 100.0 * float(ep[key].float().mean())
                     for m, key in (("SR", "success"), ("CR", "collision"), ("TR", "timeout"))}
            row = {"round": k, "beta": beta, "buffer": len(buffer), "loss": loss, "val": rates,
                   "wall_s": round(time.time() - t0, 1), **stats}
            history.append(row)
            msg = (f"round {k}: beta={beta:.3f} buffer={len(buffer)} loss={loss:.4f} "
                   f"val SR={rates['SR']:.1f} CR={rates['CR']:.1f} TR={rates['TR']:.1f} ({row['wall_s']} s)")
            if progress:
                tqdm.write(msg)
            if logger is not None:
                for key, val in (("loss", loss), ("val_SR", rates["SR"]), ("val_CR", rates["CR"]),
                                 ("val_TR", rates["TR"]), ("buffer", len(buffer))):
                    logger.log_scalar(key, val, step=k)
            if rates["SR"] > best[0]:
                best = (rates["SR"], k)
                meta = {"kind": "demonstrator", "round": k, "val": rates, "lidar_bins": cfg.lidar_bins,
                        "scenario": cfg.scenario, "robot": cfg.robot}
                save_actor(student, out / "demonstrator.pt", metadata=meta)
            summary = {"config": asdict(cfg), "rounds": history, "best_round": best[1],
                       "best_val_SR": best[0], "wall_s": round(time.time() - t0, 1)}
            (out / "rounds.json").write_text(json.dumps(summary, indent=1))
    finally:
        collector.shutdown()
        val_env.close()
    return summary


def load_demonstrator(path: str | Path, noise: NoiseConfig | None = None, seed: int = 0) -> NoisyPolicy:
    """Load a saved actor (``weights_only=True``) as a collector policy with behaviour noise.

    ``path``: a ``.pt`` written by :func:`fanav_trl.learn.models.save_actor` (the demonstrator, or
    any actor of that family, e.g. an RL policy), or a folder holding ``demonstrator.pt``."""
    path = Path(path)
    if path.is_dir():
        path = path / "demonstrator.pt"
    actor = load_actor(path)
    actor.eval()
    return NoisyPolicy(actor, noise, seed=seed)
