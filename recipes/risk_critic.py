"""Train a risk critic Q_risk(s, a) = P(collision) on a dataset folder's D_exp + D_col (issue 16).

Usage::

    python recipes/risk_critic.py dataset=data/SEnv1_200k_own out=runs/risk_critic/SEnv1_200k_own
    python recipes/risk_critic.py dataset=data/SEnv1_200k_own steps=300 max_rows=5000 out=/tmp/risk  # smoke
    python recipes/risk_critic.py dataset=data/SEnv1_200k_rl col_share=0.5 conservative_weight=0 \
        next_actor=results/full/actors/bc_seed0.pt out=runs/risk_critic/bc_next   # a' = BC's action at s'

Every setting is a field of :class:`Config` below (``key=value`` on the command line, read by
:func:`fanav_trl.config.parse_config`).
The loss is :class:`fanav_trl.learn.risk.RiskCriticLoss` (Recovery RL's target with the data's next
action, BCE on logits, a conservative BCE-to-1 on uniform actions; see its module doc), trained with
Adam and a soft target update.  ``next_actor=<actor .pt>`` (:func:`fanav_trl.learn.models.load_actor`)
takes ``a'`` from that actor at s' instead of the data's next action (``next_exploration``:
``deterministic``, its deterministic action, as a shield around it continues; or ``random``, a sample).
Batches are drawn uniformly from the union of D_exp and D_col rows
(``col_share=-1``), or with an exact share of D_col rows per batch (``col_share`` in [0, 1]).
``max_rows`` keeps only the first rows of each store (a small slice for smoke runs).

Output in ``out``: ``risk_critic.pt`` (the trained nets; :func:`fanav_trl.learn.risk.load_risk_critic`,
``torch.load(weights_only=True)``), ``risk_critic_<step>.pt`` every ``save_every`` steps,
``config.json``, ``log.csv`` (losses, mean predicted and target risk, and on a fixed held-out sample
of rows: the mean risk on crash rows (cost 1), on the rows just before them, and on D_exp rows), and
``checkpoint.pt`` (every ``save_every`` steps and at the end: the loss with its target nets, Adam, both
random generators).  **Resume**: rerun the same command after a kill, or with more ``steps``; training
continues from ``checkpoint.pt`` and ends bit-identical to an uninterrupted run (the log's rows from the
checkpoint on are rewritten; the checkpoint step's own row, written again, shows 0 updates/s).  Settings
other than ``steps`` and ``out``, and the dataset's rows (:func:`fanav_trl.publish.dataset_fingerprint`),
must match the checkpoint's, else the run is refused in one line and nothing in ``out`` changes.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.files import atomic_write  # noqa: E402
from fanav_trl.keys import (  # noqa: E402
    ACTION,
    EPISODE,
    NEXT_COLLISION,
    NEXT_OBSERVATION,
    NEXT_TERMINATED,
    OBSERVATION,
)
from fanav_trl.learn.data import load_dataset  # noqa: E402
from fanav_trl.learn.models import load_actor  # noqa: E402
from fanav_trl.learn.risk import (  # noqa: E402
    RiskCritic,
    RiskCriticLoss,
    make_risk_network,
    save_risk_critic,
    with_next_action,
)
from fanav_trl.publish import dataset_fingerprint  # noqa: E402


@dataclass
class Config:
    dataset: str = "data/SEnv1_200k_own"
    out: str = "runs/risk_critic/SEnv1_200k_own"
    steps: int = 50_000
    batch_size: int = 256
    lr: float = 3e-4
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    num_risk_nets: int = 2
    gamma_risk: float = 0.85
    conservative_weight: float = 0.1
    num_sampled_actions: int = 1
    next_actor: str = ""  # "": a' is the data's next action; else an actor file whose action at s' is a'
    next_exploration: str = "deterministic"  # with next_actor: deterministic | random
    tau: float = 0.005
    col_share: float = -1.0  # -1: uniform over D_exp + D_col; else the exact D_col share of each batch
    max_rows: int = 0  # 0: all rows of each store; else its first max_rows (smoke runs)
    robot: str = ""  # action bounds of this robot profile; default: the one named in the dataset metadata
    log_every: int = 1000
    save_every: int = 10_000
    holdout: int = 2000  # rows of each store held out for the log's risk checks (not trained on)
    seed: int = 0
    threads: int = 1


def parse(argv: list[str]) -> Config:
    cfg = parse_config(Config, argv)
    if cfg.steps < 1 or cfg.batch_size < 1:
        raise SystemExit(f"risk_critic.py: steps={cfg.steps} and batch_size={cfg.batch_size} must be >= 1")
    if not (cfg.col_share == -1.0 or 0.0 <= cfg.col_share <= 1.0):
        raise SystemExit(f"risk_critic.py: col_share={cfg.col_share} must be -1 (uniform) or in [0, 1]")
    if cfg.next_exploration not in ("deterministic", "random"):
        raise SystemExit(f"risk_critic.py: next_exploration={cfg.next_exploration!r} must be deterministic or random")
    if cfg.next_actor and not Path(cfg.next_actor).is_file():
        raise SystemExit(f"risk_critic.py: next_actor={cfg.next_actor} does not exist; give an actor .pt "
                         "(e.g. results/full/actors/bc_seed0.pt) or next_actor= for the data's next action")
    return cfg


def action_bounds(cfg: Config, metadata: dict) -> tuple[list[float], list[float]]:
    from fanav_trl.sim.scenario import load_robot

    robot = cfg.robot or (metadata.get("config") or {}).get("robot")
    if not robot:
        raise SystemExit(f"risk_critic.py: {cfg.dataset} names no robot in its metadata; pass robot=turtlebot")
    prof = load_robot(robot)
    return [prof.v_min, -prof.w_max], [prof.v_max, prof.w_max]


def rows_of(ds, outcome: str, max_rows: int) -> TensorDict:
    td = ds.data[outcome]
    n = td.shape[0] if not max_rows else min(max_rows, td.shape[0])
    keys = [OBSERVATION, ACTION, NEXT_OBSERVATION, NEXT_COLLISION, NEXT_TERMINATED, EPISODE]
    return with_next_action(td[:n].select(*keys).to_tensordict())


def split_holdout(td: TensorDict, n: int) -> tuple[TensorDict, TensorDict]:
    """Hold out the store's last whole episodes, from the one holding row ``-n`` on (about n rows)."""
    if n <= 0 or td.shape[0] <= n:
        return td, td[:0]
    ep = td.get(EPISODE).reshape(-1)
    cut = int(torch.nonzero(ep == ep[-n]).reshape(-1)[0])
    return td[:cut], td[cut:]


CHECKPOINT = "checkpoint.pt"
CKPT_FORMAT = "fanav_trl.risk_critic_checkpoint/1"
RUNTIME = ("steps", "out")  # may differ on resume (not save_every: a snapshot draws random numbers; not
# threads: a matmul's reduction order may follow the thread count)


def identity(cfg: Config) -> dict:
    """The settings a resumed run must share with its checkpoint (all but :data:`RUNTIME`)."""
    return {k: v for k, v in asdict(cfg).items() if k not in RUNTIME}


def read_checkpoint(out: Path, cfg: Config, rows: str) -> dict | None:
    """``out/checkpoint.pt`` if there is one, checked against ``cfg`` and the dataset's ``rows``
    fingerprint; None for a fresh run."""
    path = out / CHECKPOINT
    if not path.is_file():
        return None
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise SystemExit(f"risk_critic.py: {path} is not a risk-critic checkpoint; move it away or use another out=")
    if ck.get("rows") != rows:
        raise SystemExit(f"risk_critic.py: {out} was trained on other rows than {cfg.dataset} holds now "
                         f"(fingerprint {str(ck.get('rows'))[:12]} there, {rows[:12]} here); give another out=")
    diff = {k: (ck["identity"].get(k), v) for k, v in identity(cfg).items() if ck["identity"].get(k) != v}
    if diff:
        raise SystemExit(f"risk_critic.py: {out} holds a run with other settings "
                         f"({', '.join(f'{k}: {a!r} there, {b!r} here' for k, (a, b) in diff.items())}); "
                         "rerun with its settings or give another out=")
    if ck["step"] > cfg.steps:
        raise SystemExit(f"risk_critic.py: {out} is already at step {ck['step']} > steps={cfg.steps}; "
                         f"give steps>={ck['step']} or another out=")
    return ck


def masked_means(values: torch.Tensor):
    """``mean(mask)``: the mean of ``values`` where ``mask`` holds (NaN for an empty mask)."""
    return lambda m: float(values[m].mean()) if bool(m.any()) else float("nan")


def main(argv: list[str] | None = None) -> dict:
    cfg = parse(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)

    # ---- data
    ds = load_dataset(cfg.dataset)
    low, high = action_bounds(cfg, ds.metadata)
    exp, exp_hold = split_holdout(rows_of(ds, "exp", cfg.max_rows), cfg.holdout)
    col, col_hold = split_holdout(rows_of(ds, "col", cfg.max_rows), cfg.holdout)
    if exp.shape[0] == 0 or col.shape[0] == 0:
        raise SystemExit(f"risk_critic.py: {cfg.dataset} has {exp.shape[0]} D_exp and {col.shape[0]} D_col training "
                         "rows; both are needed (lower holdout or raise max_rows)")
    union = torch.cat([exp, col], 0)
    n_exp, n_col = exp.shape[0], col.shape[0]
    hold = torch.cat([exp_hold, col_hold], 0)
    crash = hold.get(NEXT_COLLISION).reshape(-1)
    before = torch.zeros_like(crash)
    before[:-1] = crash[1:] & (hold.get(EPISODE)[1:] == hold.get(EPISODE)[:-1]).reshape(-1)
    hold_is_exp = torch.arange(hold.shape[0]) < exp_hold.shape[0]
    obs_dim = int(union.get(OBSERVATION).shape[-1])

    # ---- model, loss, optimizer
    next_actor = None
    if cfg.next_actor:
        next_actor = load_actor(cfg.next_actor)
        width = int(next_actor.fanav_config["obs_dim"])  # what make_actor built it for
        if width != obs_dim:
            raise SystemExit(f"risk_critic.py: next_actor={cfg.next_actor} reads {width}-float observations, "
                             f"{cfg.dataset} holds {obs_dim}; give an actor trained on this observation")
        next_actor.requires_grad_(False)
    loss = RiskCriticLoss(make_risk_network(obs_dim, len(low), tuple(cfg.hidden)), action_low=low, action_high=high,
                          num_risk_nets=cfg.num_risk_nets, gamma_risk=cfg.gamma_risk,
                          conservative_weight=cfg.conservative_weight, num_sampled_actions=cfg.num_sampled_actions,
                          actor_network=next_actor, actor_exploration=cfg.next_exploration)
    updater = SoftUpdate(loss, tau=cfg.tau)
    opt = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    meta = {"dataset": cfg.dataset, "config": asdict(cfg)}
    head = ["step", "loss_risk", "loss_conservative", "risk_mean", "risk_target_mean", "hold_crash_risk",
            "hold_before_crash_risk", "hold_exp_risk", "updates_per_s"]
    start, kept = 0, []
    rows = dataset_fingerprint(cfg.dataset)
    ck = read_checkpoint(out, cfg, rows)  # refused before anything in `out` is written
    (out / "config.json").write_text(json.dumps({**asdict(cfg), "action_low": low, "action_high": high,
                                                 "rows": {"exp": n_exp, "col": n_col, "holdout": hold.shape[0]},
                                                 "obs_dim": obs_dim}, indent=1) + "\n")
    if ck is not None:  # resume: every state the next update reads (the step's own `after` is done again)
        loss.load_state_dict(ck["loss"])
        opt.load_state_dict(ck["optimizer"])
        g.set_state(ck["generator"])
        torch.set_rng_state(ck["torch_rng"])
        start = int(ck["step"])
        with open(out / "log.csv", newline="") as f:
            kept = [r for r in list(csv.reader(f))[1:] if int(r[0]) < start]
        print(f"[risk_critic] resuming {out} from step {start}")
    def rows_so_far(tmp):
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows([head, *kept])

    atomic_write(out / "log.csv", rows_so_far)  # a kill now keeps the rows up to the checkpoint
    log_f = open(out / "log.csv", "a", newline="")
    log = csv.writer(log_f)
    n_col_batch = None if cfg.col_share < 0 else int(round(cfg.col_share * cfg.batch_size))

    # ---- the loop: one update, then `after` (the log row, the snapshot, the checkpoint)
    clock = {"t": time.perf_counter(), "step": start}

    def after(step: int, res: dict, rng: tuple) -> None:
        """What follows the update of ``step``.  ``rng``: both generators' states right after the update
        (the log's and the snapshot's network copies draw from the global one), which a checkpoint keeps,
        so that a resumed run does this step's ``after`` again and continues as an uninterrupted one."""
        if step % cfg.log_every == 0 or step == cfg.steps:
            critic = RiskCritic.from_loss(loss)
            r = critic(hold.get(OBSERVATION), hold.get(ACTION)) if hold.shape[0] else torch.zeros(0)
            mean = masked_means(r)
            ups = (step - clock["step"]) / max(time.perf_counter() - clock["t"], 1e-9)
            clock.update(t=time.perf_counter(), step=step)
            row = [step, res["loss_risk"], res["loss_conservative"], res["risk_mean"], res["risk_target_mean"],
                   mean(crash), mean(before), mean(hold_is_exp), round(ups, 1)]
            log.writerow([f"{v:.5g}" if isinstance(v, float) else v for v in row])
            log_f.flush()
            print(f"[risk_critic] step {step}/{cfg.steps} loss_risk {row[1]:.4f} cons {row[2]:.4f} held-out risk: "
                  f"crash {row[5]:.3f} before crash {row[6]:.3f} D_exp {row[7]:.3f} ({ups:.0f} updates/s)")
        if step % cfg.save_every == 0 and step != cfg.steps:
            save_risk_critic(loss, out / f"risk_critic_{step}.pt", metadata={**meta, "step": step})
        if step % cfg.save_every == 0 or step == cfg.steps:
            state = {"format": CKPT_FORMAT, "step": step, "identity": identity(cfg), "rows": rows,
                     "loss": loss.state_dict(),
                     "optimizer": opt.state_dict(), "torch_rng": rng[0], "generator": rng[1], "res": res}
            atomic_write(out / CHECKPOINT, lambda tmp: torch.save(state, tmp))

    if ck is not None:
        after(start, ck["res"], (ck["torch_rng"], ck["generator"]))
    for step in range(start + 1, cfg.steps + 1):
        if n_col_batch is None:
            idx = torch.randint(union.shape[0], (cfg.batch_size,), generator=g)
        else:
            idx = torch.cat([torch.randint(n_exp, (cfg.batch_size - n_col_batch,), generator=g),
                             n_exp + torch.randint(n_col, (n_col_batch,), generator=g)])
        res = loss(union[idx])
        opt.zero_grad(set_to_none=True)
        (res["loss_risk"] + res["loss_conservative"]).backward()
        opt.step()
        updater.step()
        after(step, {k: float(res[k].detach()) for k in ("loss_risk", "loss_conservative", "risk_mean",
                                                         "risk_target_mean")},
              (torch.get_rng_state(), g.get_state()))
    log_f.close()
    path = save_risk_critic(loss, out / "risk_critic.pt", metadata={**meta, "step": cfg.steps})
    print(f"[risk_critic] wrote {path}")
    return {"path": str(path), "rows": {"exp": n_exp, "col": n_col}}


if __name__ == "__main__":
    main()
