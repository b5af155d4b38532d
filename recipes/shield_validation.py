"""An actor with and without the safety shield on VALIDATION tasks, over eps values; and the candidate-ranking
check of issue 16: does the risk critic rank candidate actions better than IQL's Q?

Usage::

    python recipes/shield_validation.py actor=results/demonstrator/demonstrator.pt \
        risk=runs/risk_critic/SEnv1_200k_own/risk_critic.pt iql_run=runs/<cell>/iql_ca/seed_0 \
        out=results/shield/demonstrator
    python recipes/shield_validation.py actor=runs/x/actor.pt risk=/tmp/risk/risk_critic.pt rooms=SEnv3 \
        tasks=5 eps=[0.3] iql_eps=[] rank_states=8 rank_horizon=5 out=/tmp/shield_smoke    # smoke

Every setting is a field of :class:`Config` (``key=value``, read by :func:`fanav_trl.config.parse_config`;
lists as ``eps=0.1,0.3``).  Only the rooms' *validation* task sets are used
(:class:`fanav_trl.evaluate.Evaluator`, ``split="validation"``), so eps can be chosen here and the
evaluation trials stay untouched.

1. **Rates.**  The actor alone, then :class:`fanav_trl.shield.SafetyShield` around it with the risk critic
   (``risk``, P(collision), one run per ``eps``) and with IQL's critics (``iql_run``, score
   ``V - min Q``, one run per ``iql_eps``); per room SR / CR / TR (%) and the intervention rate (% of
   robot-steps whose action the shield replaced).  ``selected.json``: per scorer, the eps of lowest
   Overall CR among those whose Overall SR is not below the actor's (none if no eps keeps it).
2. **Ranking.**  From the actor's own validation rollouts, up to ``rank_states`` states per room with an
   obstacle within ``near`` x 5 m (:func:`fanav_trl.diagnostics.near_obstacle`; ``rank_from=near``) or
   from the last ``rank_window`` steps before each of its collisions (``rank_from=pre_crash``,
   :func:`fanav_trl.diagnostics.pre_crash_rows`: where its own action did lead to a crash, so most
   such states are informative); at each, the actor's
   action and the shield's K candidates are each applied once and the actor then drives for
   ``rank_horizon`` steps (:func:`fanav_trl.diagnostics.ranking.branch_crashes`: batched
   :class:`~fanav_trl.sim.env.NavSim` s, robot (s, c) starts at state s's pose, velocity and goal): ground
   truth = it collided.  Per scorer and room, and over every room's states pooled (``Overall``):
   ``pair_auc`` (within a state whose candidates' outcomes differ, the share of (crashing, safe) pairs
   it scores the crashing one riskier, ties half; mean over such states), ``top1_safe`` (the share of those
   states where its lowest-score candidate is safe) next to ``random_safe`` (the mean share of safe
   candidates: a random pick) and ``actor_safe`` (the actor's own action).  With both scorers,
   ``risk_minus_iql``: the paired difference of both metrics over the same mixed states with a 95%
   bootstrap interval (states resampled within each room).  Only mixed states inform the check, a few
   percent of near-obstacle states for a good actor: ``rank_states`` of 1000+ per room gives dozens.

Output in ``out``: ``<label>.json`` / ``<label>_rates.csv`` per evaluation (the evaluator's per-episode
outcomes, for paired differences), ``<label>_shield.json`` (intervention counts), ``rates.json``,
``table.md``, ``ranking.json``, ``ranking.md``, ``ranking_states.json`` (per room the branch outcomes
``crash`` [states x candidates] and every scorer's scores: what a later run pairs against),
``selected.json``, ``config.json``.  Each scorer's row also gets its paired difference to chance (pair AUC
- 0.5; top-1 safe - the state's share of safe candidates).  ``pair_with=<an earlier out folder>`` pairs
this run's scorers with that run's (``ranking_states.json``) over the same states: their branch outcomes
must be equal (the same actor, states, candidates and horizon), else the run is refused in one line.
``quantiles=0.9,0.95,...`` with ``dataset=`` replaces ``eps`` / ``iql_eps`` by each scorer's own grid: the
quantiles of its scores on ``pool`` random D_exp rows (the state and the data's action;
:func:`~fanav_trl.diagnostics.exp_pool`, :func:`quantile_eps`; ``eps_grid.json``), a rule fixed before
any policy result that means the same for a probability and for IQL's unbounded ``V - min Q``.
Rerunning the same command skips the evaluations already on disk (kill-safe for background runs).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.diagnostics import exp_pool, load_run, near_obstacle, pre_crash_rows  # noqa: E402
from fanav_trl.diagnostics.ranking import (  # noqa: E402
    branch_crashes,
    paired_ranking_difference,
    ranking_metrics,
    state_ranking,
)
from fanav_trl.evaluate import Evaluator, load_policy  # noqa: E402
from fanav_trl.files import atomic_write  # noqa: E402
from fanav_trl.keys import ACTION, OBSERVATION  # noqa: E402
from fanav_trl.learn.data import DatasetError  # noqa: E402
from fanav_trl.learn.risk import load_risk_critic  # noqa: E402
from fanav_trl.shield import (  # noqa: E402
    InterventionCounter,
    IQLScore,
    OffsetCandidates,
    PolicyCandidates,
    SafetyShield,
)


@dataclass
class Config:
    actor: str = "results/demonstrator/demonstrator.pt"  # any actor .pt (BC, IQL-*, the demonstrator)
    risk: str = ""  # a risk critic .pt (recipes/risk_critic.py); "" = none
    iql_run: str = ""  # an IQL run folder with checkpoints (its twin Q and V score V - min Q); "" = none
    eps: list[float] = field(default_factory=lambda: [0.02, 0.05, 0.1, 0.2, 0.3, 0.5])
    iql_eps: list[float] = field(default_factory=lambda: [0.0, 0.5, 1.0, 2.0])
    candidates: str = "offsets"  # "offsets" (OffsetCandidates' 15) or "policy" (k samples of `behaviour`)
    behaviour: str = ""  # actor .pt whose TanhNormal gives the candidates (candidates=policy)
    k: int = 16
    rooms: str = "SEnv1,SEnv2,SEnv3"
    tasks: int = 100  # validation tasks per room (one trial)
    max_steps: int = 0  # 0: the robot's
    robot: str = "turtlebot"
    rank_states: int = 128  # states per room for the ranking check (0: skip it)
    rank_horizon: int = 15  # steps the actor drives after the candidate
    near: float = 0.1  # an obstacle within near x 5 m: the states the ranking check uses (rank_from=near)
    rank_from: str = "near"  # "near" (near-obstacle states) | "pre_crash" (the steps before the actor's collisions)
    rank_window: int = 10  # rank_from=pre_crash: that many steps before each collision, its own included
    pair_with: str = ""  # an earlier out folder (ranking_states.json): its scorers paired with this run's
    quantiles: list[float] = field(default_factory=list)  # each scorer's eps grid from its D_exp levels (not eps=)
    dataset: str = ""  # quantiles: the dataset whose D_exp rows (s, the data's action) set the grid
    pool: int = 20_000  # quantiles: random D_exp rows scored
    out: str = "results/shield/run"
    seed: int = 0
    threads: int = 1  # torch threads, and the ranking check's ray-casting threads


def interval(a, b, seed: int) -> dict:
    """``{mean, lo, hi, states}`` of per-state A - B (:func:`paired_ranking_difference`, rooms as groups)."""
    return dict(zip(("mean", "lo", "hi", "states"), paired_ranking_difference(a, b, seed=seed)))


def minus_chance(per_state: dict, pooled: dict, seed: int) -> dict:
    """Per scorer: pair AUC - 0.5 and top-1 safe - the state's share of safe candidates (a random pick),
    paired per mixed state, 95% bootstrap within rooms."""
    rooms = list(per_state)
    rand = {r: torch.where(per_state[r][next(iter(per_state[r]))]["mixed"], (~pooled[r][1]).double().mean(1),
                           torch.nan) for r in rooms}  # fmt: skip
    out = {}
    for name in per_state[rooms[0]]:
        auc = [per_state[r][name]["pair_auc"] for r in rooms]
        top = [per_state[r][name]["top1_safe"] for r in rooms]
        out[name] = {"pair_auc": interval(auc, [torch.full_like(a, 0.5) for a in auc], seed),
                     "top1_safe": interval(top, [rand[r] for r in rooms], seed)}
    return out


def paired_with(folder: Path, per_state: dict, pooled: dict, seed: int) -> dict:
    """This run's scorers minus those of an earlier ranking check (``folder/ranking_states.json``) over the
    same states: ``"<this> - <earlier>"`` -> pair AUC and top-1 safe, 95% bootstrap within rooms."""
    other = json.loads((folder / "ranking_states.json").read_text())
    rooms = [r for r in pooled if r in other]
    for r in rooms:
        if other[r]["crash"] != pooled[r][1].tolist():
            raise SystemExit(f"shield_validation.py: {folder} ranked other states or outcomes in {r} (its branch "
                             "outcomes differ); pair only runs of the same actor, states, candidates and horizon")
    if not rooms:
        raise SystemExit(f"shield_validation.py: {folder} shares no room with this run; pair runs of the same rooms")
    theirs = {r: {n: state_ranking(torch.tensor(v), pooled[r][1]) for n, v in other[r]["scores"].items()}
              for r in rooms}  # fmt: skip
    out = {}
    for mine in per_state[rooms[0]]:
        for name in theirs[rooms[0]]:
            out[f"{mine} - {folder.name}:{name}"] = {
                m: interval([per_state[r][mine][m] for r in rooms], [theirs[r][name][m] for r in rooms], seed)
                for m in ("pair_auc", "top1_safe")}
    return out


def parse(argv: list[str]) -> Config:
    cfg = parse_config(Config, argv)
    if not cfg.risk and not cfg.iql_run:
        raise SystemExit("shield_validation.py: give risk=<risk_critic.pt> and/or iql_run=<IQL run folder>")
    if cfg.pair_with and not (Path(cfg.pair_with) / "ranking_states.json").is_file():
        raise SystemExit(f"shield_validation.py: pair_with={cfg.pair_with} holds no ranking_states.json; give the "
                         "out folder of an earlier ranking check")
    if cfg.rank_from not in ("near", "pre_crash") or cfg.rank_window < 1:
        raise SystemExit(f"shield_validation.py: rank_from=near or rank_from=pre_crash with rank_window >= 1 "
                         f"(got rank_from={cfg.rank_from!r}, rank_window={cfg.rank_window})")
    if cfg.quantiles and (not cfg.dataset or cfg.pool < 1 or not all(0 < q < 1 for q in cfg.quantiles)):
        raise SystemExit(f"shield_validation.py: quantiles= needs values in (0, 1), dataset=<the training dataset> and "
                         f"pool >= 1 (got quantiles={list(cfg.quantiles)}, dataset={cfg.dataset!r}, pool={cfg.pool})")
    if cfg.candidates not in ("offsets", "policy") or (cfg.candidates == "policy" and not cfg.behaviour):
        raise SystemExit("shield_validation.py: candidates=offsets, or candidates=policy with behaviour=<actor.pt>")
    return cfg


def evaluate(policy, cfg: Config, room: str, keep: bool = False):
    ev = Evaluator(scenarios=[room], trials=1, tasks=cfg.tasks, split="validation", robot=cfg.robot,
                   max_steps=cfg.max_steps or None, keep_trajectories=False, seed=cfg.seed)
    counted = InterventionCounter(policy, keep)
    return ev(counted), counted


def rates_row(res, counted, room):
    r = res.rates[room]
    return {"SR": r["SR"][0], "CR": r["CR"][0], "TR": r["TR"][0], "steps": counted.steps,
            "interventions": counted.interventions,
            "IR": 100.0 * counted.interventions / max(counted.steps, 1)}


@torch.no_grad()
def deterministic(actor, obs: torch.Tensor) -> torch.Tensor:
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(TensorDict({OBSERVATION: obs}, [obs.shape[0]])).get(ACTION)


@torch.no_grad()
def quantile_eps(scorer, obs: torch.Tensor, act: torch.Tensor, quantiles) -> list[float]:
    """The eps grid of ``scorer`` fixed from the data before any policy result: its scores' ``quantiles``
    over D_exp rows ``(obs, act)`` (the state and the demonstration's own action,
    :func:`fanav_trl.diagnostics.exp_pool`), each to 4 significant digits, repeats dropped.  At quantile q
    the shield would veto about 1 - q of those successful actions: a grid that means the same for a
    probability and for an unbounded score such as IQL's ``V - min Q``."""
    scores = scorer(obs, act).double()
    grid = [float(f"{float(torch.quantile(scores, float(q))):.4g}") for q in quantiles]
    return list(dict.fromkeys(grid))  # a coarse score may give one value at two quantiles: run it once


def select(rows: dict, labels: list[str], base: str) -> dict:
    if not labels:
        return {"label": None, "why": "no eps given (eps=[]): nothing to select"}
    ok = [lab for lab in labels if rows[lab]["Overall"]["SR"] >= rows[base]["Overall"]["SR"]]
    if not ok:
        return {"label": None, "why": "no eps keeps the actor's Overall SR"}
    best = min(ok, key=lambda lab: (rows[lab]["Overall"]["CR"], rows[lab]["Overall"]["IR"]))
    return {"label": best, **rows[best]["Overall"]}


def main(argv: list[str] | None = None) -> dict:
    cfg = parse(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1) + "\n")
    rooms = [r for r in cfg.rooms.split(",") if r]

    actor = load_policy(cfg.actor)
    low, high = actor.fanav_config["action_low"], actor.fanav_config["action_high"]
    if cfg.candidates == "policy":
        cands = PolicyCandidates(load_policy(cfg.behaviour), k=cfg.k, seed=cfg.seed)
    else:
        cands = OffsetCandidates(low, high)
    scorers = {}
    if cfg.risk:
        scorers["risk"] = (load_risk_critic(cfg.risk), list(cfg.eps))
    if cfg.iql_run:
        scorers["iql"] = (IQLScore.from_run(load_run(cfg.iql_run)), list(cfg.iql_eps))
    if cfg.quantiles:  # every scorer's grid from its own levels on D_exp (eps= / iql_eps= are not used)
        try:
            obs, act = exp_pool(cfg.dataset, cfg.pool, cfg.seed)  # one pool for every scorer
        except (DatasetError, ValueError) as err:
            raise SystemExit(f"shield_validation.py: dataset={cfg.dataset}: {err}") from None
        grids = {name: quantile_eps(sc, obs, act, cfg.quantiles) for name, (sc, _) in scorers.items()}
        scorers = {name: (sc, grids[name]) for name, (sc, _) in scorers.items()}
        atomic_write(out / "eps_grid.json", lambda tmp: Path(tmp).write_text(json.dumps(
            {"quantiles": list(cfg.quantiles), "dataset": cfg.dataset, "pool": cfg.pool, "eps": grids}, indent=1)))
        print(f"[shield_validation] eps from the quantiles {list(cfg.quantiles)} of each score on D_exp: {grids}")
    runs = [("actor", None, None)] + [(f"{name}_eps{e:g}", name, e) for name, (_, es) in scorers.items() for e in es]
    # build every shield first: a bad eps or a mismatched critic fails before any rollout
    policies = {lab: actor if name is None else SafetyShield(actor, scorers[name][0], e, cands)
                for lab, name, e in runs}

    # ---- 1. rates on validation tasks
    rows: dict[str, dict] = {}
    states: dict[str, dict] = {}
    pre_crash: dict[str, torch.Tensor] = {}  # room -> row indices into states[room] (rank_from=pre_crash)
    for lab, _, _ in runs:
        done_file = out / f"{lab}_shield.json"
        need_states = lab == "actor" and cfg.rank_states > 0
        if done_file.is_file() and not need_states:
            rows[lab] = json.loads(done_file.read_text())
            continue
        t0, per_room = time.perf_counter(), {}
        results = {}
        for room in rooms:
            res, counted = evaluate(policies[lab], cfg, room, keep=need_states)
            per_room[room] = rates_row(res, counted, room)
            results[room] = res
            if need_states:
                states[room] = {k: torch.cat([s[k] for s in counted.states], 0) for k in counted.states[0]}
                if cfg.rank_from == "pre_crash":
                    ep = res.episodes[room]
                    pre_crash[room] = pre_crash_rows([s["obs"].shape[0] for s in counted.states],
                                                     ep["steps"].reshape(-1), ep["collision"].reshape(-1),
                                                     cfg.rank_window)  # fmt: skip
        per_room["Overall"] = {m: float(np.mean([per_room[r][m] for r in rooms])) for m in ("SR", "CR", "TR", "IR")}
        rows[lab] = per_room
        merged = {"rates": {r: results[r].rates[r] for r in rooms},
                  "episodes": {r: {k: v.tolist() for k, v in results[r].episodes[r].items()} for r in rooms}}
        atomic_write(out / f"{lab}.json", lambda tmp, m=merged: Path(tmp).write_text(json.dumps(m, indent=1)))
        atomic_write(done_file, lambda tmp, p=per_room: Path(tmp).write_text(json.dumps(p, indent=1)))
        ov = per_room["Overall"]
        print(f"[shield_validation] {lab}: SR {ov['SR']:.1f} CR {ov['CR']:.1f} IR {ov['IR']:.1f} % "
              f"({time.perf_counter() - t0:.0f} s)")

    head = "| run | " + " | ".join(f"{r} {m}" for r in [*rooms, "Overall"] for m in ("SR", "CR", "IR")) + " |"
    lines = [f"**{cfg.actor}: validation tasks, {cfg.tasks} per room; IR = % of robot-steps the shield changed**",
             "", head, "|---" * (1 + 3 * (len(rooms) + 1)) + "|"]
    for lab, _, _ in runs:
        cells = [f"{rows[lab][r][m]:.1f}" for r in [*rooms, "Overall"] for m in ("SR", "CR", "IR")]
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    (out / "rates.json").write_text(json.dumps(rows, indent=1) + "\n")
    selected = {name: select(rows, [lab for lab, n, _ in runs if n == name], "actor") for name in scorers}
    (out / "selected.json").write_text(json.dumps(selected, indent=1) + "\n")
    print("\n".join(lines))

    # ---- 2. the candidate-ranking check
    ranking: dict[str, dict] = {}
    per_state: dict[str, dict[str, dict]] = {}  # room -> scorer -> state_ranking()
    pooled: dict[str, tuple] = {}  # room -> (scorer -> score [S, C], crash [S, C])
    g = torch.Generator().manual_seed(cfg.seed)
    for room in rooms if cfg.rank_states > 0 else []:
        st = states[room]
        if cfg.rank_from == "pre_crash":
            pool = pre_crash[room]
        else:
            pool = torch.nonzero(near_obstacle(st["obs"], cfg.near)).reshape(-1)
        pick = pool[torch.randperm(pool.numel(), generator=g)[: cfg.rank_states]]
        if pick.numel() == 0:
            ranking[room] = {"states": 0}
            continue
        st = {k: v[pick] for k, v in st.items()}
        a0 = deterministic(actor, st["obs"])
        acts = torch.cat([a0.unsqueeze(1), cands(TensorDict({OBSERVATION: st["obs"]}, [a0.shape[0]]), a0)], 1)
        crash = branch_crashes(actor, room, st, acts, horizon=cfg.rank_horizon, robot=cfg.robot, seed=cfg.seed,
                               lidar_threads=cfg.threads)
        s, c = acts.shape[:2]
        flat_obs = st["obs"].unsqueeze(1).expand(s, c, st["obs"].shape[1]).reshape(s * c, -1)
        scores = {name: sc(flat_obs, acts.reshape(-1, 2)).reshape(s, c) for name, (sc, _) in scorers.items()}
        ranking[room] = {name: ranking_metrics(v, crash) for name, v in scores.items()}
        per_state[room] = {name: state_ranking(v, crash) for name, v in scores.items()}
        pooled[room] = (scores, crash)
    if per_state:  # every room's states pooled, each state counted once (same candidates in every room)
        ranking["Overall"] = {name: ranking_metrics(torch.cat([pooled[r][0][name] for r in pooled]),
                                                    torch.cat([pooled[r][1] for r in pooled])) for name in scorers}
        if {"risk", "iql"} <= set(scorers):  # the question: does the risk critic rank better than IQL's Q?
            ranking["risk_minus_iql"] = {
                m: interval([per_state[r]["risk"][m] for r in per_state], [per_state[r]["iql"][m] for r in per_state],
                            cfg.seed) for m in ("pair_auc", "top1_safe")}
        ranking["minus_chance"] = minus_chance(per_state, pooled, cfg.seed)
        if cfg.pair_with:
            ranking["paired_with"] = paired_with(Path(cfg.pair_with), per_state, pooled, cfg.seed)
        states_out = {r: {"crash": c.tolist(), "scores": {n: v.tolist() for n, v in sc.items()}}
                      for r, (sc, c) in pooled.items()}  # fmt: skip
        (out / "ranking_states.json").write_text(json.dumps(states_out) + "\n")
    if ranking:
        (out / "ranking.json").write_text(json.dumps(ranking, indent=1) + "\n")
        where = ("near obstacles" if cfg.rank_from == "near"
                 else f"in the last {cfg.rank_window} steps before the actor's collisions")  # fmt: skip
        md = [f"**candidate ranking on validation states {where} (ground truth: branched rollouts, "
              f"{cfg.rank_horizon} steps)**", "", "| room | scorer | states | mixed | pair_auc | top1_safe | "
              "random_safe | actor_safe |", "|---|---|---|---|---|---|---|---|"]
        for room, per in ranking.items():
            if room in ("risk_minus_iql", "minus_chance", "paired_with"):
                continue
            for name, m in per.items():
                if isinstance(m, dict):
                    md.append(f"| {room} | {name} | {m['states']} | {m['mixed_states']} | {m['pair_auc']:.3f} | "
                              f"{m['top1_safe']:.3f} | {m['random_safe']:.3f} | {m['actor_safe']:.3f} |")
        if "risk_minus_iql" in ranking:
            md += ["", "risk critic - IQL (paired over the same mixed states of every room, 95% bootstrap over "
                   "states within each room):", ""]
            for m, d in ranking["risk_minus_iql"].items():
                md.append(f"* {m}: {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] ({d['states']} states)")
        for key, title in (("minus_chance", "each scorer - chance (pair AUC - 0.5; top-1 safe - the state's share "
                                            "of safe candidates), paired per state, 95% bootstrap within rooms:"),
                           ("paired_with", f"this run's scorers - {cfg.pair_with}'s, paired over the same states, "
                                           "95% bootstrap within rooms:")):  # fmt: skip
            if key in ranking:
                md += ["", title, ""]
                for name, per in ranking[key].items():
                    for m, d in per.items():
                        md.append(f"* {name} {m}: {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] ({d['states']} "
                                  "states)")
        (out / "ranking.md").write_text("\n".join(md) + "\n")
        print("\n".join(md))
    return {"rates": rows, "ranking": ranking, "selected": selected}


if __name__ == "__main__":
    main()
