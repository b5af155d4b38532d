"""What the critics of a set of runs had learned, and whether it can reach the actor.

Usage::

    python recipes/critic_diagnostics.py runs/compare_session_deab2c4c
    python recipes/critic_diagnostics.py runs/iql_ca steps=10000,20000,30000 out=results/session/critic.md
    python recipes/critic_diagnostics.py runs/compare_session_deab2c4c dataset=data/SEnv1_200k \\
        out=results/session/critic_actor.md

The argument is a folder of runs: ``<method>/seed_<s>/`` (what ``recipes/compare.py`` writes), or
``seed_<s>/`` (``recipes/train.py seeds=...``), or one run folder.

**Logged scalars** (always).  Every run's ``logs/scalars/*.csv`` (written by training at each
``log_every`` step, see :func:`fanav_trl.learn.training.diagnostics`) is read at the requested
``steps`` (default: the last logged step) and printed as mean ± std over seeds:

* ``v_exp`` / ``v_col`` / ``v_precrash``: mean V(s) on fixed D_exp, D_col and last-before-crash states;
* ``q_crash`` against ``r_crash``: min target Q on the crash transitions and their reward (Q should
  converge to r_c there: the episode terminates);
* ``adv_exp_mean`` / ``adv_exp_std`` / ``adv_col_mean``: A = min Q_target - V on D_exp / D_col rows;
* ``ess_exp``: effective sample size of the actor's weights exp(beta A) on D_exp rows, in (0, 1]
  (1 = uniform weights: the actor term is then plain behaviour cloning of D_exp).

**Checkpoint diagnostics** (with ``dataset=``; :mod:`fanav_trl.diagnostics`).  Each run's networks
are rebuilt from its latest training checkpoint (``ckpt=<step>`` for another one) and evaluated on
``pool`` random D_exp rows of the dataset (mean ± std over seeds; BC runs have no critic and enter
the policy distances only):

* ``ESS``: of exp(beta A) (clamped at 100) over the pool; ``A std``: global std of A over the pool;
  ``A std (k nn)``: for ``sample`` rows, the std of A among their ``k`` nearest pool states
  (observation space, the row included), averaged: the part of A that can tell similar states apart;
* action contrast at near-obstacle D_exp states (nearest LiDAR sector < ``near`` x 5 m, at most
  ``sample`` of them): min Q_target on the ``grid`` (default 5 x 7) of offsets up to ``dv`` m/s and
  ``dw`` rad/s around the data action (clipped to the training bounds); median Q span over the grid,
  share of states whose best grid action is not the data action's cell, median Q(best) - Q(data);
* policy distance: mean ||pi(s) - pi_BC(s)|| (deterministic actions, each dimension divided by its
  range) on the ``sample`` D_exp rows and on ``room`` states (``states=rollout``: the states the
  lowest-seed BC actor visits on the room's first ``tasks`` validation tasks; ``states=sampled``:
  ``tasks`` random task states built by the simulator), against the seed-to-seed spread of BC;
* value map (``map=true``, needs ``out``): V(x, y) over ``map_room`` every ``resolution`` m for the
  fixed ``goal`` (default: the room's first validation goal), heading at the goal, v = w = 0, one
  panel per critic method (seed ``map_seed``, or ``map_seed=mean`` over seeds), disc-in-obstacle
  cells blank.

Reads only; writes ``out`` (a ``.md`` file, or a folder that gets ``critic_diagnostics.md``) if given,
with the figure ``<stem>_value_map.png`` and the numbers ``<stem>.json`` beside it.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from fanav_trl.config import parse_config  # noqa: E402

KEYS = ("v_exp", "v_col", "v_precrash", "q_crash", "r_crash", "adv_exp_mean", "adv_exp_std",
        "adv_col_mean", "ess_exp")



@dataclass
class DiagnosticsOptions:
    """The settings after the runs folder (``key=value``, typed and checked by :mod:`fanav_trl.config`)."""

    steps: list[int] = field(default_factory=list)  # logged steps to show; empty: the last logged one
    out: str | None = None  # a .md file, or a folder that gets critic_diagnostics.md
    dataset: str | None = None  # checkpoint diagnostics on this dataset's D_exp rows
    ckpt: int | str = "latest"  # training step of the checkpoint, or latest
    pool: int = 50_000
    sample: int = 1000
    k: int = 10
    near: float = 0.1  # nearest LiDAR sector below near x 5 m
    dv: float = 0.1  # m/s
    dw: float = 0.6  # rad/s
    grid: str = "5x7"  # <odd nv>x<odd nw>
    room: str = "SEnv3"
    states: str = "rollout"  # rollout | sampled
    tasks: int = 100
    max_steps: int | None = None
    map: bool = True
    map_room: str = "SEnv1"
    goal: tuple[float, ...] | None = None  # x,y in metres; none: the room's first validation goal
    resolution: float = 0.1  # m
    map_seed: int | str = 0  # a seed, or mean
    seed: int = 0
    threads: int | None = None


USAGE = ("usage: python recipes/critic_diagnostics.py <runs folder> [steps=a,b,c] [out=file.md|folder] "
         "[dataset=<folder> ckpt= pool= sample= k= near= dv= dw= grid=5x7 room= states=rollout|sampled tasks= "
         "max_steps= map=true|false map_room= goal=x,y resolution= map_seed=<s>|mean seed= threads=]")


def _is_run(p: Path) -> bool:
    return (p / "logs" / "scalars").is_dir() or (p / "checkpoints").is_dir()


def find_runs(root: Path) -> dict[str, list[Path]]:
    """``{method: [run folders]}``; a folder is a run if it holds ``logs/scalars`` or ``checkpoints``."""
    if _is_run(root):
        return {root.name: [root]}
    seeds = sorted(p for p in root.glob("seed_*") if _is_run(p))
    if seeds:
        return {root.name: seeds}
    out = {}
    for m in sorted(p for p in root.iterdir() if p.is_dir()):
        runs = sorted(p for p in m.glob("seed_*") if _is_run(p))
        if runs:
            out[m.name] = runs
    if not out:
        raise SystemExit(f"{root}: no run folders (logs/scalars or checkpoints) under it; pass a folder written by "
                         f"recipes/train.py or recipes/compare.py")
    return out


def read_scalar(run: Path, key: str) -> dict[int, float]:
    path = run / "logs" / "scalars" / f"{key}.csv"
    if not path.is_file():
        return {}
    with open(path) as f:
        return {int(float(r[0])): float(r[1]) for r in csv.reader(f) if len(r) >= 2}


def scalar_table(root: Path, runs: dict[str, list[Path]], steps: list[int]) -> str:
    lines = [f"**Critic diagnostics of {root}** (mean ± std over seeds; at each step)", "",
             "| method | seeds | step | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 3) + "|"]
    for method, folders in runs.items():
        logs = [{k: read_scalar(r, k) for k in KEYS} for r in folders]
        if not any(logs[0][k] for k in KEYS):
            continue  # BC runs log no critic
        last = max(max(v) for v in logs[0].values() if v)
        for step in steps or [last]:
            cells = []
            for k in KEYS:
                vals = [lg[k][step] for lg in logs if step in lg[k]]
                cells.append(f"{np.mean(vals):.3f} ± {np.std(vals):.3f}" if vals else "-")
            lines.append(f"| {method} | {len(folders)} | {step} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- settings


def _at_least(o: dict, key: str, lo) -> None:
    if o[key] is not None and not o[key] >= lo:
        raise SystemExit(f"setting {key}={o[key]!r}: must be >= {lo}")


def parse(argv: list[str]) -> tuple[Path, dict]:
    pos = [a for a in argv if "=" not in a]
    if len(pos) != 1:
        raise SystemExit(USAGE)
    o = asdict(parse_config(DiagnosticsOptions, [a for a in argv if "=" in a]))
    root = Path(pos[0])
    if not root.is_dir():
        raise SystemExit(f"{root} is not a folder; pass a run folder or a folder of runs")
    if o["dataset"] is not None and not Path(o["dataset"]).is_dir():
        raise SystemExit(f"dataset={o['dataset']} is not a folder; pass a dataset written by recipes/collect.py")
    if isinstance(o["ckpt"], str):
        if o["ckpt"] not in ("", "latest"):
            raise SystemExit(f"setting ckpt={o['ckpt']!r}: expected a training step or latest")
        o["ckpt"] = None
    for key, lo in (("ckpt", 1), ("pool", 1), ("sample", 1), ("k", 1), ("tasks", 1), ("seed", 0), ("near", 0.0),
                    ("dv", 0.0), ("dw", 0.0), ("resolution", 0.0), ("max_steps", 1), ("threads", 1)):
        _at_least(o, key, lo)
    if o["resolution"] <= 0:
        raise SystemExit(f"setting resolution={o['resolution']!r}: must be > 0 m")
    try:
        nv, nw = (int(x) for x in o["grid"].lower().split("x"))
        if nv < 1 or nw < 1 or nv % 2 == 0 or nw % 2 == 0:
            raise ValueError
    except ValueError:
        raise SystemExit(f"setting grid={o['grid']!r}: expected <odd nv>x<odd nw>, e.g. grid=5x7") from None
    o["grid"] = (nv, nw)
    if o["states"] not in ("rollout", "sampled"):
        raise SystemExit(f"setting states={o['states']!r}: use rollout or sampled")
    if isinstance(o["map_seed"], str) and o["map_seed"] != "mean":
        raise SystemExit(f"setting map_seed={o['map_seed']!r}: expected a seed or mean")
    if not isinstance(o["map_seed"], str):
        _at_least(o, "map_seed", 0)
    if o["goal"] is not None:
        if len(o["goal"]) != 2 or not all(math.isfinite(x) for x in o["goal"]):
            raise SystemExit(f"setting goal={','.join(map(str, o['goal']))}: expected x,y in metres, e.g. goal=4.6,7.1")
        o["goal"] = tuple(o["goal"])
    return root, o


def _out_paths(out: str | None) -> tuple[Path, Path, Path] | None:
    if out is None:
        return None
    p = Path(out)
    md = p if p.suffix == ".md" else p / "critic_diagnostics.md"
    return md, md.with_name(md.stem + "_value_map.png"), md.with_suffix(".json")


# ---------------------------------------------------------------------------------------- checkpoints


def _ms(vals) -> str:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    return f"{np.mean(vals):.3f} ± {np.std(vals):.3f}" if vals else "-"


def checkpoint_report(runs: dict[str, list[Path]], o: dict, fig_path: Path | None) -> tuple[str, dict]:
    import torch

    from fanav_trl import diagnostics as dg
    from fanav_trl.learn.data import DatasetError, load_dataset
    from fanav_trl.sim.scenario import ScenarioError, load_scenario

    t0 = time.perf_counter()
    try:
        n_exp = int(load_dataset(o["dataset"]).data["exp"].shape[0])
        rng = np.random.default_rng(o["seed"])  # the pool's draw, then the near-obstacle sample's
        obs, act = dg.exp_pool(o["dataset"], o["pool"], rng)
    except (DatasetError, ValueError) as err:
        raise SystemExit(f"dataset={o['dataset']}: {err}") from None

    models: dict[str, list] = {}
    skipped = []
    for label, folders in runs.items():
        for f in folders:
            if not dg.checkpoint_steps(f):
                skipped.append(f"{f} (no checkpoints)")
                continue
            try:
                m = dg.load_run(f, o["ckpt"])
            except FileNotFoundError as err:
                raise SystemExit(str(err)) from None
            if m.obs_dim != obs.shape[1]:
                raise SystemExit(f"{f} was trained on {m.obs_dim}-wide observations, dataset={o['dataset']} has "
                                 f"{obs.shape[1]}; pass the run's dataset")
            models.setdefault(label, []).append(m)
    if not models:
        raise SystemExit("no run under the folder holds a training checkpoint (checkpoints/ckpt_<step>.pt)")

    k = min(o["k"], len(obs))
    nn = dg.nearest_neighbours(obs, k=k, sample=o["sample"], seed=o["seed"])
    sample_rows = nn[0]
    near_rows = np.flatnonzero(dg.near_obstacle(obs, o["near"]).numpy())
    if len(near_rows) > o["sample"]:
        near_rows = np.sort(rng.choice(near_rows, o["sample"], replace=False))
    dv, dw = dg.offsets(o["dv"], o["dw"], *o["grid"])

    result: dict = {"dataset": str(o["dataset"]), "pool": len(obs), "n_exp": n_exp, "k": k,
                    "near_states": len(near_rows), "critics": {}, "policy": {}, "skipped": skipped}
    lines = ["", f"**Can the failure information reach the actor?** (checkpoint networks, `{o['dataset']}`: "
             f"{len(obs)} of {n_exp} D_exp rows; mean ± std over seeds)", "",
             f"| run | method | seeds | step | ESS | A std | A std ({k} nn) | nn / global | near-obstacle states "
             f"| median Q span | share best ≠ data | median Q(best) − Q(data) |",
             "|---" * 12 + "|"]
    for label, ms in models.items():
        crit = [m for m in ms if m.has_critic]
        if not crit:
            continue
        per = []
        for m in crit:
            a = m.advantage(obs, act)
            spread = dg.neighbour_spread(None, a, neighbours=nn)
            lo, hi = m.train_bounds
            ac = dg.action_contrast(m.q, obs[near_rows], act[near_rows], dv, dw, lo, hi).summary()
            per.append({"seed": m.seed, "step": m.step, "ess": dg.ess(dg.actor_weights(a, m.beta)),
                        "adv_std": spread.global_std, "adv_nn_std": spread.spread, "nn_ratio": spread.ratio,
                        "nn_radius": spread.radius, **{f"contrast_{kk}": v for kk, v in ac.items()}})
        result["critics"][label] = {"method": crit[0].method, "runs": per}
        steps = sorted({p["step"] for p in per})
        cells = [_ms([p[c] for p in per]) for c in ("ess", "adv_std", "adv_nn_std", "nn_ratio")]
        cells += [str(len(near_rows)), _ms([p["contrast_median_span"] for p in per]),
                  _ms([p["contrast_share_moved"] for p in per]), _ms([p["contrast_median_gap"] for p in per])]
        lines.append(f"| {label} | {crit[0].method} | {len(crit)} | {','.join(map(str, steps))} | "
                     + " | ".join(cells) + " |")
    lines += ["", f"A = min Q_target − V (actions clamped as in training); ESS of exp(beta A) over the {len(obs)} "
              f"rows; nn: the {k} nearest D_exp states of each of {len(sample_rows)} rows (median radius "
              + _ms([p["nn_radius"] for v in result["critics"].values() for p in v["runs"]]).split(" ±")[0]
              + f" in observation units); Q grid {o['grid'][0]} x {o['grid'][1]} offsets up to ±{o['dv']} m/s, "
              f"±{o['dw']} rad/s at D_exp states with a LiDAR sector below {o['near'] * 5:.2f} m."]

    # policy distance
    from fanav_trl.learn.losses import BCLoss
    from fanav_trl.learn.methods import method_spec

    # the plain behaviour-cloning runs (a BCLoss method: not DWBC or another critic-free method)
    ref = next((lab for lab, ms in models.items() if issubclass(method_spec(ms[0].method).loss, BCLoss)), None)
    if ref is None:
        lines += ["", "No BC runs: policy distances skipped."]
    else:
        bc0 = min(models[ref], key=lambda m: m.seed)
        try:
            sc = load_scenario(o["room"])
        except (ScenarioError, FileNotFoundError) as err:
            raise SystemExit(f"room={o['room']}: {err}") from None
        if o["states"] == "rollout":
            room_obs, rates = dg.rollout_states(bc0.actor, sc, n_tasks=o["tasks"], max_steps=o["max_steps"])
            n_tasks = min(o["tasks"], len(sc.validation))
            what = (f"states the BC seed-{bc0.seed} actor visits on {sc.name}'s first {n_tasks} "
                    f"validation tasks ({len(room_obs)} states; SR {rates['SR']:.1f} %, CR {rates['CR']:.1f} %)")
            result["rollout_rates"] = rates
        else:
            room_obs = dg.sample_states(sc, o["tasks"], seed=o["seed"])
            what = f"{len(room_obs)} random task states of {sc.name}"
        lo, hi = bc0.bounds
        pols = {lab: {m.seed: m.act for m in ms} for lab, ms in models.items()}
        d_exp = dg.policy_distances(pols, obs[sample_rows], lo, hi, reference=ref)
        d_room = dg.policy_distances(pols, room_obs, lo, hi, reference=ref)
        result["policy"] = {"exp": d_exp, sc.name: d_room, "room_states": what}
        lines += ["", f"**Policy distance to BC** (mean ‖π(s) − π_BC(s)‖, deterministic actions, v and w divided "
                  f"by their ranges; same seed = shared initialisation; D_exp: {len(sample_rows)} rows; "
                  f"{sc.name}: {what})", "",
                  f"| run | D_exp, same seed | D_exp, other seeds | {sc.name}, same seed | {sc.name}, other seeds |",
                  "|---|---|---|---|---|",
                  f"| {ref} seed-to-seed ({d_exp[ref]['pairs']} pairs) | {d_exp[ref]['seed_spread']:.4f} | | "
                  f"{d_room[ref]['seed_spread']:.4f} | |"]
        for lab in models:
            if lab == ref:
                continue
            e, r = d_exp[lab], d_room[lab]
            lines.append(f"| {lab} | {e['same_seed']:.4f} | {e['cross_seed']:.4f} | {r['same_seed']:.4f} | "
                         f"{r['cross_seed']:.4f} |")

    # value map
    order = {"iql_so": 0, "iql_ca": 1, "iql_dm": 2}  # the map's panels: success only, failure-aware, union
    crit_labels = sorted((lab for lab, ms in models.items() if any(m.has_critic for m in ms)),
                         key=lambda lab: order.get(models[lab][0].method, 3))
    if o["map"] and crit_labels:
        if fig_path is None:
            lines += ["", "Value map: not drawn (give out= to write it)."]
        else:
            msc = load_scenario(o["map_room"])
            goal = o["goal"] or ((msc.validation[0].gx, msc.validation[0].gy) if msc.validation
                                 else (msc.width / 2, msc.height / 2))
            fns = {}
            for lab in crit_labels:
                crit = [m for m in models[lab] if m.has_critic]
                if o["map_seed"] == "mean":
                    use, tag = crit, f"mean of {len(crit)} seeds"
                else:
                    use = [m for m in crit if m.seed == o["map_seed"]] or crit[:1]
                    tag = f"seed {use[0].seed}"
                fns[f"{lab} ({tag})"] = (lambda u: (lambda x: torch.stack([m.v(x) for m in u]).mean(0)))(use)
            maps = dg.value_map(fns, msc, goal, resolution=o["resolution"])
            title = f"V(x, y) in {msc.name}, goal ({goal[0]:.2f}, {goal[1]:.2f}) m, heading at the goal, v = w = 0"
            dg.save_value_maps(fig_path, msc, maps, title=title)
            result["value_map"] = {"figure": str(fig_path), "room": msc.name, "goal": list(goal),
                                   "resolution": o["resolution"],
                                   "range": {n: [float(np.nanmin(m.values)), float(np.nanmax(m.values))]
                                             for n, m in maps.items()}}
            lines += ["", f"![value map]({fig_path.name})", "",
                      f"V over {msc.name} every {o['resolution']} m, goal ({goal[0]:.2f}, {goal[1]:.2f}) m: "
                      + "; ".join(f"{n}: {a:.2f} … {b:.2f}" for n, (a, b) in result["value_map"]["range"].items())]
    if skipped:
        lines += ["", "Skipped: " + ", ".join(skipped)]
    result["seconds"] = time.perf_counter() - t0
    return "\n".join(lines), result


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    root, o = parse(argv)
    runs = find_runs(root)
    if o["threads"] is not None:
        import torch

        torch.set_num_threads(o["threads"])
    paths = _out_paths(o["out"])
    text = scalar_table(root, runs, o["steps"])
    result = None
    if o["dataset"] is not None:
        more, result = checkpoint_report(runs, o, None if paths is None else paths[1])
        text += "\n" + more
    print(text)
    if paths is not None:
        md, _, js = paths
        md.parent.mkdir(parents=True, exist_ok=True)
        md.write_text(text + "\n")
        print(f"wrote {md}")
        if result is not None:
            js.write_text(json.dumps(result, indent=2, default=float) + "\n")
            print(f"wrote {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
