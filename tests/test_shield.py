"""SafetyShield: kept actions are bit-identical, risky ones are replaced by the nearest safe candidate,
the fixed candidate set is the documented one, and bad settings get one-line errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fanav_trl.learn.models import make_actor, make_qvalue, make_value
from fanav_trl.learn.risk import RiskCritic, make_risk_network
from fanav_trl.shield import IQLScore, OffsetCandidates, PolicyCandidates, SafetyShield

LOW, HIGH = [0.0, -math.pi / 2], [0.5, math.pi / 2]


class ObsActor(TensorDictModule):
    """An 'actor' whose action is the first two observation entries (v, w): actions known exactly."""

    def __init__(self, obs_dim=4):
        super().__init__(lambda obs: obs[..., :2].clone(), in_keys=["observation"], out_keys=["action"])
        self.fanav_config = {"obs_dim": obs_dim, "action_low": LOW, "action_high": HIGH}


class SpeedRisk(torch.nn.Module):
    """risk = offset + scale * v / 0.5 m/s: the faster, the riskier (a probability for offset + scale < 1)."""

    score_range = (0.0, 1.0)

    def __init__(self, obs_dim=4, offset=0.0, scale=1.0):
        super().__init__()
        self.obs_dim, self.offset, self.scale = obs_dim, offset, scale

    def forward(self, obs, action):
        return self.offset + self.scale * action[:, 0] / 0.5


class StateRisk(torch.nn.Module):
    """A risk that depends on the state and both action dims, in (0, 1)."""

    score_range = (0.0, 1.0)
    obs_dim = 6

    def forward(self, obs, action):
        return torch.sigmoid(3 * obs[:, 2] + 2 * action[:, 1] - 4 * (action[:, 0] - 0.25))


def obs_with(actions):
    a = torch.tensor(actions, dtype=torch.float32)
    return torch.cat([a, torch.zeros(a.shape[0], 2)], 1)


def run(shield, obs):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return shield(TensorDict({"observation": obs}, obs.shape[:-1]))


def test_offset_candidates_are_the_documented_fifteen():
    cands = OffsetCandidates(LOW, HIGH)(None, torch.tensor([[0.4, 0.0]]))[0]
    assert cands.shape == (15, 2)
    want = [(f * 0.4, dw) for f in (1.0, 0.5, 0.0) for dw in (-0.6, -0.3, 0.0, 0.3, 0.6) if (f, dw) != (1.0, 0.0)]
    want.append((0.0, 0.0))
    assert torch.allclose(cands, torch.tensor(want), atol=1e-7)
    # clipped to the bounds: w + 0.6 at w = 1.5 exceeds pi/2
    top = OffsetCandidates(LOW, HIGH)(None, torch.tensor([[0.5, 1.5]]))[0]
    assert float(top[:, 1].max()) == pytest.approx(math.pi / 2) and float(top[:, 0].max()) == 0.5


def test_kept_rows_are_bit_identical_and_risky_rows_get_the_nearest_safe_candidate():
    # v = 0.1, 0.12 (risk 0.2, 0.24 <= 0.3: kept); v = 0.2 (risk 0.4) -> (0.1, w): the halved speed,
    # distance 0.2 of the v range; v = 0.5 (risk 1) -> (0, w): halving (risk 0.5) is not enough
    obs = obs_with([[0.1, 0.3], [0.12, -1.0], [0.2, 0.7], [0.5, -0.2]])
    td = run(SafetyShield(ObsActor(), SpeedRisk(), eps=0.3), obs)
    act, flag = td["action"], td["shield_intervened"].squeeze(-1)
    assert flag.tolist() == [False, False, True, True]
    assert torch.equal(act[:2], obs[:2, :2])  # bit-identical
    assert torch.allclose(act[2:], torch.tensor([[0.1, 0.7], [0.0, -0.2]]), atol=1e-7)
    assert torch.allclose(td["shield_risk"].squeeze(-1), torch.tensor([0.2, 0.24, 0.4, 1.0]), atol=1e-6)


def test_no_safe_candidate_takes_the_lowest_risk_one_nearest_first():
    # risk = 0.5 + 0.4 v / 0.5 >= 0.5 > eps for all: the lowest is v = 0; (0, w) is the nearest of those
    obs = obs_with([[0.3, 0.4], [0.0, 0.9]])
    td = run(SafetyShield(ObsActor(), SpeedRisk(offset=0.5, scale=0.4), eps=0.3), obs)
    assert torch.allclose(td["action"][0], torch.tensor([0.0, 0.4]), atol=1e-7)
    # the actor's action (v = 0) is already among the lowest: it is kept, bit for bit, no intervention
    assert torch.equal(td["action"][1], obs[1, :2])
    assert td["shield_intervened"].squeeze(-1).tolist() == [True, False]


@pytest.mark.parametrize("eps", [0.2, 0.5, 0.8])
def test_shield_rule_on_a_real_actor_over_many_states(eps):
    torch.manual_seed(0)
    actor = make_actor(6, LOW, HIGH, hidden=(16, 16))
    scorer, cands = StateRisk(), OffsetCandidates(LOW, HIGH)
    obs = torch.randn(512, 6) * 2
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        alone = actor(TensorDict({"observation": obs}, [512]))["action"]
    td = run(SafetyShield(actor, scorer, eps=eps, candidates=cands), obs)
    act, flag = td["action"], td["shield_intervened"].squeeze(-1)
    risk0 = scorer(obs, alone)
    cand = cands(None, alone)  # [512, 15, 2]
    cand_risk = scorer(obs.repeat_interleave(15, 0), cand.reshape(-1, 2)).reshape(512, 15)
    low_risk = risk0 <= eps
    some_ok = (cand_risk <= eps).any(1)
    assert low_risk.any() and (~low_risk & some_ok).any()  # both cases occur at every eps here
    # never changes an action whose risk <= eps (bit-identical), always changes one above eps when a
    # candidate is under eps
    assert torch.equal(act[low_risk], alone[low_risk]) and not flag[low_risk].any()
    changed = ~low_risk & some_ok
    assert flag[changed].all() and (act[changed] != alone[changed]).any(-1).all()
    assert (scorer(obs, act)[changed] <= eps).all()
    # ... and no safe candidate is strictly nearer than the one taken
    span = torch.tensor(HIGH) - torch.tensor(LOW)
    d_taken = ((act - alone) / span).norm(dim=-1)
    d_cand = ((cand - alone[:, None]) / span).norm(dim=-1)
    d_safe = torch.where(cand_risk <= eps, d_cand, torch.inf).amin(1)
    assert (d_taken[changed] <= d_safe[changed] + 1e-6).all()


def test_batched_equals_row_by_row_and_any_batch_shape():
    torch.manual_seed(1)
    actor = make_actor(6, LOW, HIGH, hidden=(16, 16))
    sh = SafetyShield(actor, StateRisk(), eps=0.5)
    obs = torch.randn(6, 6) * 2
    full = run(sh, obs)["action"]
    rows = torch.cat([run(sh, obs[i : i + 1])["action"] for i in range(6)], 0)
    assert torch.allclose(full, rows, atol=1e-6)
    grid = run(sh, obs.reshape(2, 3, 6))
    assert grid["action"].shape == (2, 3, 2) and grid["shield_intervened"].shape == (2, 3, 1)
    assert torch.allclose(grid["action"].reshape(6, 2), full, atol=1e-6)


def test_policy_candidates_sample_the_behaviour_policy_reproducibly():
    torch.manual_seed(2)
    actor, behaviour = make_actor(6, LOW, HIGH, hidden=(16, 16)), make_actor(6, LOW, HIGH, hidden=(16, 16))
    obs = torch.randn(5, 6)
    td = TensorDict({"observation": obs}, [5])
    a = torch.zeros(5, 2)
    s1 = PolicyCandidates(behaviour, k=8, seed=3)(td, a)
    state = torch.random.get_rng_state()
    s2 = PolicyCandidates(behaviour, k=8, seed=3)(td, a)
    assert torch.equal(torch.random.get_rng_state(), state)  # the global RNG is untouched
    assert s1.shape == (5, 8, 2) and torch.equal(s1, s2)
    assert (s1[..., 0] >= 0).all() and (s1[..., 0] <= 0.5).all() and (s1[..., 1].abs() <= math.pi / 2).all()
    sh = SafetyShield(actor, StateRisk(), eps=0.5, candidates=PolicyCandidates(behaviour, k=8))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = sh(TensorDict({"observation": obs}, [5]))
        loc = actor(TensorDict({"observation": obs}, [5]))["loc"]
    assert torch.equal(out["loc"], loc)  # the behaviour policy never overwrote the actor's outputs


def test_iql_score_is_v_minus_min_q():
    q1 = TensorDictModule(lambda o, a: a[:, :1] * 2.0, in_keys=["observation", "action"],
                          out_keys=["state_action_value"])
    q2 = TensorDictModule(lambda o, a: a[:, :1] * 3.0 - 1.0, in_keys=["observation", "action"],
                          out_keys=["state_action_value"])
    v = TensorDictModule(lambda o: o[:, :1], in_keys=["observation"], out_keys=["state_value"])
    score = IQLScore([q1, q2], v, obs_dim=4)
    obs = torch.tensor([[1.0, 0, 0, 0], [0.5, 0, 0, 0]])
    act = torch.tensor([[0.5, 0.0], [2.0, 0.0]])
    # row 0: min(1.0, 0.5) = 0.5, V = 1 -> 0.5; row 1: min(4, 5) = 4, V = 0.5 -> -3.5
    assert score(obs, act).tolist() == [0.5, -3.5]
    sh = SafetyShield(ObsActor(), score, eps=-10.0)  # any finite eps: this score has no bounds
    assert sh.eps == -10.0
    real = IQLScore([make_qvalue(4, 2, (8,)), make_qvalue(4, 2, (8,))], make_value(4, (8,)), obs_dim=4)
    assert real(torch.randn(3, 4), torch.rand(3, 2)).shape == (3,)


def test_a_risk_critic_drives_the_shield():
    torch.manual_seed(3)
    critic = RiskCritic([make_risk_network(6, 2, (16,)) for _ in range(2)], obs_dim=6)
    actor = make_actor(6, LOW, HIGH, hidden=(16, 16))
    td = run(SafetyShield(actor, critic, eps=0.5), torch.randn(7, 6))
    r = td["shield_risk"]
    assert r.shape == (7, 1) and bool(((r > 0) & (r < 1)).all())


@pytest.mark.parametrize("eps", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_eps_outside_a_probability_is_refused(eps):
    with pytest.raises(ValueError, match=r"outside the score's range \(0.0, 1.0\)") as err:
        SafetyShield(ObsActor(), SpeedRisk(), eps=eps)
    assert "\n" not in str(err.value)


def test_infinite_eps_is_refused_for_an_unbounded_score():
    score = IQLScore([make_qvalue(4, 2, (8,))], make_value(4, (8,)), obs_dim=4)
    with pytest.raises(ValueError, match="outside the score's range"):
        SafetyShield(ObsActor(), score, eps=math.inf)


def test_k_below_one_is_refused():
    with pytest.raises(ValueError, match="K = 0 < 1"):
        OffsetCandidates(LOW, HIGH, speed_factors=(), stop=False)
    with pytest.raises(ValueError, match="k >= 1"):
        PolicyCandidates(make_actor(4, LOW, HIGH, hidden=(8,)), k=0)

    class Empty:
        k = 0

    with pytest.raises(ValueError, match=r"K >= 1 candidates \(got K = 0\)") as err:
        SafetyShield(ObsActor(), SpeedRisk(), eps=0.3, candidates=Empty())
    assert "\n" not in str(err.value)


def test_critic_of_another_observation_size_is_refused():
    critic = RiskCritic([make_risk_network(44, 2, (8,))], obs_dim=44)
    with pytest.raises(ValueError, match="observations of size 44 but the actor reads 40") as err:
        SafetyShield(make_actor(40, LOW, HIGH, hidden=(8,)), critic, eps=0.1)
    assert "\n" not in str(err.value)


def test_ranking_metrics_on_known_scores():
    from conftest import load_script

    sv = load_script("recipes/shield_validation.py", "shield_validation")
    t, f = True, False
    crash = torch.tensor([[t, f, f, t], [f, t, f, f], [f, f, f, f]])
    score = torch.tensor([[0.9, 0.1, 0.2, 0.5], [0.3, 0.3, 0.5, 0.1], [0.0, 0.0, 0.0, 0.0]])
    m = sv.ranking_metrics(score, crash)
    # state 0: 4 of 4 (crash, safe) pairs right; state 1: one right, one tie, one wrong -> 0.5; state 2: no crash
    assert m == {"states": 3, "mixed_states": 2, "pair_auc": 0.75, "top1_safe": 1.0, "random_safe": 0.625,
                 "actor_safe": 0.5}


def test_shield_validation_recipe_smoke(tmp_path):
    from conftest import load_script

    from fanav_trl.learn.models import save_actor
    from fanav_trl.learn.risk import save_risk_critic

    sv = load_script("recipes/shield_validation.py", "shield_validation")
    torch.manual_seed(0)
    save_actor(make_actor(40, LOW, HIGH, hidden=(16,)), tmp_path / "actor.pt")
    save_risk_critic(RiskCritic([make_risk_network(40, 2, (16,))], obs_dim=40), tmp_path / "risk.pt")
    argv = [f"actor={tmp_path / 'actor.pt'}", f"risk={tmp_path / 'risk.pt'}", "rooms=SEnv3", "tasks=2",
            "max_steps=15", "eps=[0.5,0.9]", "rank_states=3", "rank_horizon=2", f"out={tmp_path / 'out'}"]
    res = sv.main(argv)
    assert set(res["rates"]) == {"actor", "risk_eps0.5", "risk_eps0.9"}
    assert res["rates"]["actor"]["SEnv3"]["IR"] == 0.0  # the actor alone never intervenes
    for lab in res["rates"]:
        r = res["rates"][lab]["SEnv3"]
        assert r["SR"] + r["CR"] + r["TR"] == pytest.approx(100.0) and 0 <= r["IR"] <= 100
    assert res["ranking"]["SEnv3"]["risk"]["states"] <= 3
    assert (tmp_path / "out" / "table.md").is_file() and (tmp_path / "out" / "selected.json").is_file()
    with pytest.raises(ValueError, match="outside the score's range"):
        sv.main([*argv[:-1], "eps=[1.5]", f"out={tmp_path / 'bad'}"])


def _published(tmp_path, methods=("bc",)):
    """A results folder with two published actors per method (as recipes/compare.py leaves it) and a risk critic."""
    from fanav_trl.learn.models import save_actor
    from fanav_trl.learn.risk import save_risk_critic

    actors = tmp_path / "res" / "actors"
    actors.mkdir(parents=True)
    torch.manual_seed(0)
    for m in methods:
        for s in (0, 1):
            save_actor(make_actor(40, LOW, HIGH, hidden=(16,)), actors / f"{m}_seed{s}.pt")
    (actors / "selection.json").write_text(json.dumps({f"{m}_seed{s}.pt": {"method": m, "seed": s}
                                                       for m in methods for s in (0, 1)}))
    save_risk_critic(RiskCritic([make_risk_network(40, 2, (16,))], obs_dim=40), tmp_path / "risk.pt")
    return tmp_path / "res", tmp_path / "risk.pt"


def test_shield_trials_pairs_each_seed_with_its_actor_alone(tmp_path, monkeypatch):
    from conftest import load_script

    st = load_script("recipes/shield_trials.py", "shield_trials")
    res, risk = _published(tmp_path)
    sel = tmp_path / "selected.json"
    argv = [f"results={res}", f"risk={risk}", f"selected={sel}", "rooms=SEnv3", "trials=1", "tasks=3",
            "max_steps=15", "n_boot=50", f"out={tmp_path / 'out'}"]
    with pytest.raises(SystemExit, match="no such file; run recipes/shield_validation.py first"):
        st.main(argv)
    sel.write_text(json.dumps({"risk": {"label": None, "why": "no eps keeps the actor's Overall SR"}}))
    with pytest.raises(SystemExit, match="no eps of the risk scorer was selected"):
        st.main(argv)
    # eps just below 1: a random risk critic (about 0.5 everywhere) never reaches it, so the shield never
    # intervenes and each seed's shielded episodes are its actor's own, task for task: every difference is 0
    sel.write_text(json.dumps({"risk": {"label": "risk_eps0.999999"}}))
    rows = st.main(argv)["bc"]
    assert rows["eps"] == 0.999999 and rows["seeds"] == [0, 1]
    assert rows["intervention_rate_pct"] == [0.0, 0.0] and rows["intervention_rate_pct_by_room"] == {"SEnv3": 0.0}
    assert rows["rates"]["BC"] == rows["rates"]["BC + shield"]
    assert all(v == (0.0, 0.0, 0.0) for v in rows["paired"].values()), rows["paired"]
    assert len(list((res / "actors").glob("bc_seed*.eval_*.json"))) == 2  # the actors alone: the comparison's cache
    assert (tmp_path / "out" / "tradeoff.png").stat().st_size > 1000
    # a rerun reads every evaluation from disk
    monkeypatch.setattr(st.Evaluator, "__call__", lambda *a, **k: pytest.fail("evaluated again"))
    assert st.main(argv)["bc"]["rates"] == rows["rates"]


def test_shield_trials_counts_interventions_room_by_room(tmp_path):
    from conftest import load_script

    st = load_script("recipes/shield_trials.py", "shield_trials")
    res, risk = _published(tmp_path)
    sel = tmp_path / "selected.json"
    # eps far below a random critic's ~0.5: every action of every robot is replaced, in each room
    sel.write_text(json.dumps({"risk": {"label": "risk_eps0.01"}}))
    rows = st.main([f"results={res}", f"risk={risk}", f"selected={sel}", "rooms=SEnv1,SEnv3", "trials=1", "tasks=2",
                    "max_steps=10", "n_boot=50", f"out={tmp_path / 'out'}"])["bc"]
    assert rows["intervention_rate_pct_by_room"] == {"SEnv1": 100.0, "SEnv3": 100.0}
    assert rows["intervention_rate_pct"] == [100.0, 100.0]
    saved = json.loads((tmp_path / "out" / "bc_seed0.json").read_text())
    assert set(saved["per_room"]) == {"SEnv1", "SEnv3"} and saved["per_room"]["SEnv1"]["steps"] > 0


def test_shield_trials_pairs_a_shielded_method_with_bc_alone_too(tmp_path):
    """methods=iql_ca: IQL-CA + shield against IQL-CA alone and against BC alone, seed by seed; with
    against= the second pairing is gone, and a baseline of other seeds is refused."""
    from conftest import load_script

    st = load_script("recipes/shield_trials.py", "shield_trials_against")
    res, risk = _published(tmp_path, ("bc", "iql_ca"))
    sel = tmp_path / "selected.json"
    sel.write_text(json.dumps({"risk": {"label": "risk_eps0.01"}}))  # every action replaced
    argv = [f"results={res}", f"risk={risk}", f"selected={sel}", "rooms=SEnv1", "trials=1", "tasks=4",
            "max_steps=20", "n_boot=50", f"out={tmp_path / 'out'}", "methods=iql_ca"]
    rows = st.main(argv)["iql_ca"]
    vs = rows["paired_against"]["BC"]
    alone = st.main([*argv[:-1], "methods=bc", f"out={tmp_path / 'out_bc'}"])["bc"]
    for metric in ("SR", "CR"):  # the paired mean is the difference of the two rates, room by room
        assert vs[f"SEnv1 {metric}"][0] == pytest.approx(
            rows["rates"]["IQL-CA + shield"][f"SEnv1 {metric}"][0] - alone["rates"]["BC"][f"SEnv1 {metric}"][0])
    assert alone["paired_against"] == {}  # BC is not paired with itself
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| IQL-CA + shield - BC alone (paired, pp) |" in table
    assert st.main([*argv, "against="])["iql_ca"]["paired_against"] == {}
    selection = json.loads((res / "actors" / "selection.json").read_text())
    selection["bc_seed1.pt"]["seed"] = 7
    (res / "actors" / "selection.json").write_text(json.dumps(selection))
    with pytest.raises(SystemExit, match=r"against=bc: its published seeds \[0, 7\] are not those of"):
        st.main(argv)


def test_tradeoff_recipe_pairs_shielded_rows_with_the_methods(tmp_path):
    """recipes/tradeoff.py: a shielded row whose episodes are BC's own pairs with BC to exactly 0 [0, 0],
    the rates are the episodes' means, the intervention rates the mean over seeds; bad labels refused."""
    from conftest import load_script

    tr = load_script("recipes/tradeoff.py", "tradeoff")
    g = np.random.default_rng(0)

    def room_cols():
        succ = g.random((3, 4)) < 0.8
        coll = ~succ & (g.random((3, 4)) < 0.7)
        return {"success": succ.tolist(), "collision": coll.tolist(), "timeout": (~succ & ~coll).tolist(),
                "steps": np.full((3, 4), 10).tolist(), "path_length": np.ones((3, 4)).tolist(),
                "min_clearance": np.ones((3, 4)).tolist()}

    episodes = {m: {str(s): {"SEnv1": room_cols(), "SEnv3": room_cols()} for s in (0, 1)} for m in ("BC", "IQL-CA")}
    (tmp_path / "res").mkdir()
    (tmp_path / "res" / "episodes.json").write_text(json.dumps(episodes))
    shield = tmp_path / "bc_trials"
    shield.mkdir()
    for s, rate in ((0, 1.0), (1, 3.0)):  # BC's own episodes, as if the shield never changed an outcome
        result = {"episodes": episodes["BC"][str(s)], "rates": {}}
        (shield / f"bc_seed{s}.json").write_text(json.dumps({
            "result": result, "eps": 0.5,
            "per_room": {r: {"steps": 100, "interventions": int(rate), "rate": rate} for r in ("SEnv1", "SEnv3")}}))
    out = tmp_path / "out"
    res = tr.main([f"results={tmp_path / 'res'}", f"shielded=BC + shield={shield}", f"out={out}", "n_boot=200"])
    assert list(res["ci"]) == ["BC", "IQL-CA", "BC + shield"]
    sr = np.mean([episodes["BC"][s]["SEnv1"]["success"] for s in ("0", "1")]) * 100
    assert res["ci"]["BC + shield"]["SEnv1"]["SR"][0] == pytest.approx(sr)
    same = [r for r in res["paired"] if r["method"] == "BC + shield" and r["baseline"] == "BC"]
    assert len(same) == 6 and all((r["diff"], r["lo"], r["hi"]) == (0.0, 0.0, 0.0) for r in same)  # 2 metrics x 3
    assert {r["baseline"] for r in res["paired"]} == {"BC", "IQL-CA"}
    assert res["interventions"] == {"BC + shield": {"SEnv1": 2.0, "SEnv3": 2.0}}
    for f in ("table_ci.md", "paired.md", "tradeoff.png", "interventions.md", "config.json"):
        assert (out / f).is_file(), f
    # a shielded row as a baseline: every row minus "BC + shield"; BC's own episodes give exactly 0 against BC
    res = tr.main([f"results={tmp_path / 'res'}", f"shielded=BC + shield={shield}", f"out={out}", "n_boot=200",
                   "baselines=BC + shield"])
    assert {(r["method"], r["baseline"]) for r in res["paired"]} == {("BC", "BC + shield"), ("IQL-CA", "BC + shield")}
    assert all((r["diff"], r["lo"], r["hi"]) == (0.0, 0.0, 0.0) for r in res["paired"] if r["method"] == "BC")
    with pytest.raises(SystemExit, match="baselines entry 'IQL-CA \\+ shield' is neither a method key"):
        tr.main([f"results={tmp_path / 'res'}", f"shielded=BC + shield={shield}", f"out={out}",
                 "baselines=bc,IQL-CA + shield"])
    for name in ("BC", "dwbc"):  # a display name or a method key: either would be confused with the method
        with pytest.raises(SystemExit, match="are method names"):
            tr.main([f"results={tmp_path / 'res'}", f"shielded={name}={shield}", f"out={out}"])
    with pytest.raises(SystemExit, match="must be <label>=<a shield_trials folder"):
        tr.main([f"results={tmp_path / 'res'}", f"shielded=BC + shield={tmp_path / 'nowhere'}", f"out={out}"])
    with pytest.raises(SystemExit, match="does not exist; run recipes/compare.py"):
        tr.main([f"results={tmp_path / 'none'}", f"out={out}"])
