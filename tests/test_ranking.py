"""The candidate-ranking check: branched-rollout ground truth on known geometry, per-state ranking metrics
with hand-counted values, the paired difference's interval, and the recipe with both scorers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from fanav_trl.diagnostics.ranking import (
    branch_crashes,
    paired_ranking_difference,
    pre_crash_rows,
    ranking_metrics,
    state_ranking,
)
from fanav_trl.learn.models import make_actor

LOW, HIGH = [0.0, -math.pi / 2], [0.5, math.pi / 2]


def _states(poses):
    n = len(poses)
    return {"pose": torch.tensor(poses, dtype=torch.float64), "vel": torch.zeros(n, 2, dtype=torch.float64),
            "goal_xy": torch.tensor([[5.5, 5.5]] * n, dtype=torch.float64), "obs": torch.zeros(n, 40)}


def test_branches_collide_where_the_geometry_says(box_room):
    """box_room: wall x = 0, box x in [3.5, 4.5] at y = 3; the robot's disc has radius 0.2 m, one step at
    0.5 m/s travels 0.1 m.  At x = 0.25 heading west the disc's gap to the wall is 0.05 m: driving on
    collides, standing still does not; at x = 3.0 heading east the gap is 0.3 m: nothing collides."""
    torch.manual_seed(0)
    actor = make_actor(40, LOW, HIGH, hidden=(16,))
    st = _states([[0.25, 3.0, math.pi], [3.0, 3.0, 0.0]])
    acts = torch.tensor([[[0.5, 0.0], [0.0, 0.0], [0.4, 0.0]]] * 2, dtype=torch.float32)
    crash = branch_crashes(actor, box_room, st, acts, horizon=0)
    assert crash.tolist() == [[True, False, True], [False, False, False]]
    # the same branches one state per simulator, and driven on by the actor: chunking never changes an outcome
    long = branch_crashes(actor, box_room, st, acts, horizon=4)
    assert branch_crashes(actor, box_room, st, acts, horizon=4, chunk=3).tolist() == long.tolist()
    assert branch_crashes(actor, box_room, st, acts, horizon=4, lidar_threads=2).tolist() == long.tolist()
    assert long[0, 0] and long[0, 2]  # a branch that collided in its first step stays collided
    assert branch_crashes(actor, box_room, {k: v[:0] for k, v in st.items()}, acts[:0]).shape == (0, 3)
    with pytest.raises(ValueError, match="horizon=-1 must be >= 0"):
        branch_crashes(actor, box_room, st, acts, horizon=-1)
    with pytest.raises(ValueError, match=r"actions must be \[states, candidates >= 1, 2\]"):
        branch_crashes(actor, box_room, st, acts[:, 0])
    with pytest.raises(ValueError, match="with 2 rows"):
        branch_crashes(actor, box_room, {**st, "vel": st["vel"][:1]}, acts)


def test_branches_refuse_a_room_with_pedestrians():
    from fanav_trl.sim.scenario import suite_rooms

    actor = make_actor(40, LOW, HIGH, hidden=(16,))
    room = suite_rooms("dynamic")[0]
    with pytest.raises(ValueError, match="has pedestrians; branch_crashes rolls out static rooms only"):
        branch_crashes(actor, room, _states([[1.0, 1.0, 0.0]]), torch.zeros(1, 2, 2))


def test_pre_crash_rows_are_the_steps_before_each_collision_of_a_real_rollout():
    """A policy driving straight at full speed: most validation tasks of SEnv3 end against a wall, and the
    Evaluator stops calling the policy on finished robots.  The rows pre_crash_rows picks are exactly the
    crashed robots' last 3 states, in (step, robot) order: their poses are the trajectories' poses there."""
    from fanav_trl.evaluate import Evaluator
    from fanav_trl.shield import InterventionCounter

    def straight(td):
        td.set("action", torch.tensor([[0.5, 0.0]]).expand(td.batch_size[0], 2).clone())
        return td

    counted = InterventionCounter(straight, keep=True)
    res = Evaluator(scenarios=["SEnv3"], trials=1, tasks=6, split="validation", max_steps=80)(counted)
    ep = res.episodes["SEnv3"]
    steps, coll = ep["steps"].reshape(-1), ep["collision"].reshape(-1)
    sizes = [s["obs"].shape[0] for s in counted.states]
    assert coll.sum() >= 2 and sizes[-1] < sizes[0]  # crashes, and finished robots were skipped
    rows = pre_crash_rows(sizes, steps, coll, window=3)
    assert rows.numel() == int(steps[coll].clamp_max(3).sum())
    trajs = res.trajectories["SEnv3"]
    want = [trajs[i][t] for t in range(len(sizes)) for i in range(len(steps))
            if coll[i] and steps[i] - 3 <= t < steps[i]]  # fmt: skip
    got = torch.cat([s["pose"] for s in counted.states])[rows]
    assert torch.allclose(got, torch.as_tensor(np.stack(want)), atol=1e-9)
    # the documented example, and the refusals
    assert pre_crash_rows([3, 3, 2], torch.tensor([3, 1, 3]), torch.tensor([True, False, False]), 2).tolist() == [3, 6]
    with pytest.raises(ValueError, match="call 1 holds 1 rows but 2 robots were running"):
        pre_crash_rows([3, 1], torch.tensor([3, 1, 3]), torch.tensor([True, False, False]), 2)
    with pytest.raises(ValueError, match="window=0 must be >= 1"):
        pre_crash_rows([3], torch.tensor([1, 1, 1]), torch.tensor([True, False, False]), 0)


def test_state_ranking_counts_pairs_by_hand():
    score = torch.tensor([[0.9, 0.8, 0.1, 0.2], [0.3, 0.3, 0.5, 0.1], [0.1, 0.2, 0.3, 0.4]])
    crash = torch.tensor([[True, True, False, False], [True, False, False, True], [False] * 4])
    per = state_ranking(score, crash)
    # state 0: (0.9, 0.8) crash vs (0.1, 0.2) safe: 4 of 4 pairs right; its best (0.1) is safe
    # state 1: crash {0.3, 0.1}, safe {0.3, 0.5}: (0.3 vs 0.3) tie, (0.3 vs 0.5) wrong, (0.1 vs 0.3) wrong,
    #          (0.1 vs 0.5) wrong -> 0.5 / 4; its best (0.1) crashes.  state 2: no crash, not mixed
    assert per["mixed"].tolist() == [True, True, False]
    assert per["pair_auc"][:2].tolist() == [1.0, 0.125] and per["pair_auc"][2].isnan()
    assert per["top1_safe"][:2].tolist() == [1.0, 0.0] and per["top1_safe"][2].isnan()
    m = ranking_metrics(score, crash)
    assert m == {"states": 3, "mixed_states": 2, "pair_auc": 0.5625, "top1_safe": 0.5, "random_safe": 0.5,
                 "actor_safe": 0.0}
    with pytest.raises(ValueError, match=r"both be \[states, candidates\]"):
        state_ranking(score[:, :2], crash)
    with pytest.raises(ValueError, match="non-finite"):
        state_ranking(torch.tensor([[0.1, float("nan")]]), torch.tensor([[True, False]]))
    # equal lowest scores: the first candidate (the actor's own action) is the pick
    tie = state_ranking(torch.tensor([[0.2, 0.2]]), torch.tensor([[True, False]]))
    assert tie["top1_safe"].tolist() == [0.0] and tie["pair_auc"].tolist() == [0.5]


def test_paired_difference_of_a_constant_gap_is_that_gap_and_drops_undefined_states():
    a = [torch.tensor([0.75, 1.0, float("nan")]), torch.tensor([0.5, 0.25])]
    b = [torch.tensor([0.5, 0.75, 0.2]), torch.tensor([0.25, float("nan")])]
    # defined in both: room 0 states 0, 1 (gap 0.25 each), room 1 state 0 (gap 0.25)
    assert paired_ranking_difference(a, b) == (0.25, 0.25, 0.25, 3)
    mean, lo, hi, n = paired_ranking_difference([torch.tensor([1.0, 0.0, 1.0, 0.0])], [torch.zeros(4)], n_boot=2000)
    assert (mean, n) == (0.5, 4) and 0.0 <= lo < 0.5 < hi <= 1.0
    assert all(np.isnan(x) for x in paired_ranking_difference([torch.tensor([float("nan")])], [torch.zeros(1)])[:3])
    with pytest.raises(ValueError, match="same states"):
        paired_ranking_difference([torch.zeros(2)], [torch.zeros(3)])
    # states are resampled within each group: two constant groups give no spread at all
    # (resampling the ten states together would give a wide interval around 0.5)
    assert paired_ranking_difference([torch.ones(5), torch.zeros(5)], [torch.zeros(5), torch.zeros(5)]) \
        == (0.5, 0.5, 0.5, 10)


def test_shield_validation_compares_the_risk_critic_with_iql(tmp_path):
    from conftest import load_script

    from fanav_trl.learn.models import save_actor
    from fanav_trl.learn.risk import RiskCritic, make_risk_network, save_risk_critic
    from fanav_trl.learn.training import TrainConfig, synthetic_rows, train

    sv = load_script("recipes/shield_validation.py", "shield_validation")
    torch.manual_seed(0)
    save_actor(make_actor(40, LOW, HIGH, hidden=(16,)), tmp_path / "actor.pt")
    save_risk_critic(RiskCritic([make_risk_network(40, 2, (16,))], obs_dim=40), tmp_path / "risk.pt")
    rows = {o: synthetic_rows(n, o, obs_dim=40, seed=i, first_episode=1000 * i) for i, (o, n) in
            enumerate([("exp", 40), ("col", 10)])}
    train(TrainConfig(method="iql_ca", run_dir=str(tmp_path / "ca"), steps=10, ratio=0.2, hidden=(16, 16),
                      batch_size=16, progress=False, steps_per_epoch=10, checkpoint_every=1, log_every=10), rows)
    res = sv.main([f"actor={tmp_path / 'actor.pt'}", f"risk={tmp_path / 'risk.pt'}", f"iql_run={tmp_path / 'ca'}",
                   "rooms=SEnv3", "tasks=2", "max_steps=20", "eps=[]", "iql_eps=[]", "rank_states=6",
                   "rank_horizon=3", "near=1.0", f"out={tmp_path / 'out'}"])
    assert set(res["rates"]) == {"actor"}
    room, pooled = res["ranking"]["SEnv3"], res["ranking"]["Overall"]
    assert set(room) == set(pooled) == {"risk", "iql"}
    for name in ("risk", "iql"):
        assert room[name]["states"] == pooled[name]["states"] == 6  # near=1.0: every state is "near"
        assert pooled[name]["mixed_states"] == room[name]["mixed_states"] <= 6
    # one room: the pooled row is that room's row
    for name in ("risk", "iql"):
        for k, v in room[name].items():
            assert (math.isnan(v) and math.isnan(pooled[name][k])) or pooled[name][k] == pytest.approx(v), k
    diff = res["ranking"]["risk_minus_iql"]
    if diff["pair_auc"]["states"]:
        assert diff["pair_auc"]["mean"] == pytest.approx(room["risk"]["pair_auc"] - room["iql"]["pair_auc"])
    assert set(diff) == {"pair_auc", "top1_safe"} and diff["pair_auc"]["states"] == room["risk"]["mixed_states"]
    assert json.loads((tmp_path / "out" / "ranking.json").read_text())["risk_minus_iql"]["top1_safe"]["states"] \
        == diff["top1_safe"]["states"]
    assert "risk critic - IQL" in (tmp_path / "out" / "ranking.md").read_text()
    # each scorer against chance: pair AUC - 0.5 over the same mixed states
    chance = res["ranking"]["minus_chance"]
    assert set(chance) == {"risk", "iql"} and chance["risk"]["pair_auc"]["states"] == room["risk"]["mixed_states"]
    # (the numbers of minus_chance / paired_with: test_chance_and_pairing_on_constructed_rankings)
    # a second run paired with the first (ranking_states.json): the same scorers differ by exactly 0
    stored = json.loads((tmp_path / "out" / "ranking_states.json").read_text())
    assert len(stored["SEnv3"]["crash"]) == 6 and set(stored["SEnv3"]["scores"]) == {"risk", "iql"}
    again = sv.main([f"actor={tmp_path / 'actor.pt'}", f"risk={tmp_path / 'risk.pt'}", "rooms=SEnv3", "tasks=2",
                     "max_steps=20", "eps=[]", "iql_eps=[]", "rank_states=6", "rank_horizon=3", "near=1.0",
                     f"pair_with={tmp_path / 'out'}", f"out={tmp_path / 'again'}"])  # fmt: skip
    same = again["ranking"]["paired_with"]["risk - out:risk"]["pair_auc"]
    assert same["states"] == room["risk"]["mixed_states"]
    stored["SEnv3"]["crash"][0] = [not c for c in stored["SEnv3"]["crash"][0]]  # other outcomes: refused
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "ranking_states.json").write_text(json.dumps(stored))
    with pytest.raises(SystemExit, match="ranked other states or outcomes in SEnv3"):
        sv.main([f"actor={tmp_path / 'actor.pt'}", f"risk={tmp_path / 'risk.pt'}", "rooms=SEnv3", "tasks=2",
                 "max_steps=20", "eps=[]", "iql_eps=[]", "rank_states=6", "rank_horizon=3", "near=1.0",
                 f"pair_with={tmp_path / 'other'}", f"out={tmp_path / 'bad'}"])  # fmt: skip
    with pytest.raises(SystemExit, match="holds no ranking_states.json"):
        sv.main([f"actor={tmp_path / 'actor.pt'}", f"risk={tmp_path / 'risk.pt'}", f"pair_with={tmp_path}",
                 f"out={tmp_path / 'bad2'}"])  # fmt: skip


def test_shield_validation_ranks_the_states_before_the_actors_collisions(tmp_path):
    """rank_from=pre_crash: an actor that always drives straight at full speed crashes in SEnv3, and the
    ranking check takes its states from the last steps before those crashes (the actor's own action
    there crashes in some of them by construction)."""
    from conftest import load_script

    from fanav_trl.learn.models import save_actor
    from fanav_trl.learn.risk import RiskCritic, make_risk_network, save_risk_critic

    sv = load_script("recipes/shield_validation.py", "shield_validation")
    torch.manual_seed(0)
    actor = make_actor(40, LOW, HIGH, hidden=(16,))
    with torch.no_grad():  # a constant output: v's loc far up the tanh (0.5 m/s), w's loc 0
        last = dict(actor.named_parameters())
        last["module.0.module.0.2.weight"].zero_()
        last["module.0.module.0.2.bias"].copy_(torch.tensor([6.0, 0.0, 0.0, 0.0]))
    save_actor(actor, tmp_path / "actor.pt")
    save_risk_critic(RiskCritic([make_risk_network(40, 2, (16,))], obs_dim=40), tmp_path / "risk.pt")
    argv = [f"actor={tmp_path / 'actor.pt'}", f"risk={tmp_path / 'risk.pt'}", "rooms=SEnv3", "tasks=6",
            "max_steps=80", "eps=[]", "iql_eps=[]", "rank_states=50", "rank_horizon=2", "rank_from=pre_crash",
            "rank_window=2", f"out={tmp_path / 'out'}"]
    res = sv.main(argv)
    r = res["ranking"]["SEnv3"]["risk"]
    assert 2 <= r["states"] <= 12  # 2 states before each of the >= 1 crashes (at most 6 tasks)
    assert r["actor_safe"] < 1.0 or r["mixed_states"] == 0
    assert "before the actor's collisions" in (tmp_path / "out" / "ranking.md").read_text()
    with pytest.raises(SystemExit, match="rank_from=near or rank_from=pre_crash"):
        sv.main([*argv[:-1], "rank_from=crash", f"out={tmp_path / 'bad'}"])


def test_chance_and_pairing_on_constructed_rankings(tmp_path):
    """minus_chance and paired_with on 2 states x 3 candidates with known outcomes and scores."""
    from conftest import load_script

    sv = load_script("recipes/shield_validation.py", "shield_validation")
    crash = torch.tensor([[True, False, False], [True, True, False]])
    right = torch.tensor([[0.9, 0.1, 0.2], [0.8, 0.7, 0.1]])  # every crashing candidate scored riskier
    pooled = {"SEnv1": ({"risk": right}, crash)}
    per_state = {"SEnv1": {"risk": state_ranking(right, crash)}}
    chance = sv.minus_chance(per_state, pooled, seed=0)["risk"]
    assert chance["pair_auc"]["mean"] == pytest.approx(0.5) and chance["pair_auc"]["states"] == 2  # AUC 1 - 0.5
    # top-1 safe 1 in both states against a random pick's 2/3 and 1/3
    assert chance["top1_safe"]["mean"] == pytest.approx(0.5)
    # an earlier run that scored every pair the wrong way round: this run's AUC is higher by exactly 1
    (tmp_path / "earlier").mkdir()
    (tmp_path / "earlier" / "ranking_states.json").write_text(json.dumps(
        {"SEnv1": {"crash": crash.tolist(), "scores": {"risk": (1 - right).tolist()}}}))
    d = sv.paired_with(tmp_path / "earlier", per_state, pooled, seed=0)["risk - earlier:risk"]
    assert (d["pair_auc"]["mean"], d["pair_auc"]["lo"], d["pair_auc"]["hi"]) == (1.0, 1.0, 1.0)
    assert d["top1_safe"]["mean"] == 1.0  # its lowest-score candidate crashed in both states


def test_shield_validation_select_says_why_nothing_was_chosen():
    """The eps rule: the lowest Overall CR among the eps that keep the actor's Overall SR (ties: lower IR);
    with no eps given, or none that keeps SR, nothing is selected and the reason says which."""
    from conftest import load_script

    sv = load_script("recipes/shield_validation.py", "shield_validation_select")
    rows = {"actor": {"Overall": {"SR": 95.0, "CR": 3.3, "IR": 0.0}},
            "risk_eps0.3": {"Overall": {"SR": 96.0, "CR": 1.0, "IR": 3.9}},
            "risk_eps0.4": {"Overall": {"SR": 96.3, "CR": 1.0, "IR": 3.0}},
            "risk_eps0.1": {"Overall": {"SR": 88.0, "CR": 0.3, "IR": 21.6}}}
    assert sv.select(rows, ["risk_eps0.1", "risk_eps0.3", "risk_eps0.4"], "actor")["label"] == "risk_eps0.4"
    assert sv.select(rows, ["risk_eps0.1"], "actor") == {"label": None, "why": "no eps keeps the actor's Overall SR"}
    assert sv.select(rows, [], "actor") == {"label": None, "why": "no eps given (eps=[]): nothing to select"}


def test_shield_validation_eps_grid_from_the_scores_quantiles_on_d_exp(tmp_path):
    """quantiles=: each scorer's eps grid is the quantiles of its scores on D_exp (state, the data's action);
    with a scorer that returns the action's speed, those are the quantiles of D_exp's speeds; the recipe then
    runs one shield per grid value instead of eps=; bad settings are one-line errors."""
    from conftest import load_script, write_micro_dataset

    from fanav_trl.diagnostics import exp_pool
    from fanav_trl.learn.data import load_dataset
    from fanav_trl.learn.models import save_actor
    from fanav_trl.learn.risk import RiskCritic, make_risk_network, save_risk_critic

    sv = load_script("recipes/shield_validation.py", "shield_validation_quantiles")
    ds = write_micro_dataset(tmp_path / "ds")
    speeds = load_dataset(ds).data["exp"].get("action")[:, 0].double()

    class Speed(torch.nn.Module):
        def forward(self, obs, action):
            return action[:, 0]

    obs, act = exp_pool(ds, 10_000)  # pool > 320 rows: every D_exp row, in row order
    assert obs.shape == (320, 40) and torch.equal(act[:, 0].double(), speeds)
    grid = sv.quantile_eps(Speed(), obs, act, [0.5, 0.9])
    want = [float(f"{float(torch.quantile(speeds, q)):.4g}") for q in (0.5, 0.9)]
    assert grid == want and grid[0] < grid[1]
    assert sv.quantile_eps(Speed(), obs, act, [0.5, 0.5, 0.9]) == want  # a repeated value is run once
    small = [exp_pool(ds, 50, seed=s)[1] for s in (0, 0, 1)]  # 50 rows: a seeded sample
    assert small[0].shape == (50, 2) and torch.equal(small[0], small[1]) and not torch.equal(small[0], small[2])

    torch.manual_seed(0)
    save_actor(make_actor(40, LOW, HIGH, hidden=(16,)), tmp_path / "actor.pt")
    save_risk_critic(RiskCritic([make_risk_network(40, 2, (16,))], obs_dim=40), tmp_path / "risk.pt")
    res = sv.main([f"actor={tmp_path / 'actor.pt'}", f"risk={tmp_path / 'risk.pt'}", "rooms=SEnv3", "tasks=2",
                   "max_steps=10", "eps=[0.3]", "rank_states=0", f"dataset={ds}", "quantiles=0.5,0.99",
                   f"out={tmp_path / 'out'}"])
    saved = json.loads((tmp_path / "out" / "eps_grid.json").read_text())
    assert saved["quantiles"] == [0.5, 0.99] and len(saved["eps"]["risk"]) == 2
    assert set(res["rates"]) == {"actor"} | {f"risk_eps{e:g}" for e in saved["eps"]["risk"]}  # not eps=0.3
    for bad in (["quantiles=0.5"], [f"dataset={ds}", "quantiles=1.5"], [f"dataset={ds}", "quantiles=0.5", "pool=0"]):
        with pytest.raises(SystemExit, match=r"^shield_validation.py: quantiles= needs values in \(0, 1\)"):
            sv.parse([f"risk={tmp_path / 'risk.pt'}", *bad])
