"""RiskCriticLoss: the Recovery-RL target on known rows, the risky action ranked highest after a few hundred
updates, the conservative term on unseen actions, next actions from episodes, save/load, bad input."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from fanav_trl.learn.models import make_actor
from fanav_trl.learn.risk import (
    RiskCritic,
    RiskCriticLoss,
    load_risk_critic,
    make_risk_network,
    save_risk_critic,
    with_next_action,
)

LOW, HIGH = [0.0, -1.5708], [0.5, 1.5708]
# five actions per state (v [m/s], w [rad/s]); the risky one is 0 (hard left) where obs[0] > 0, else 1
ACTIONS = torch.tensor([[0.5, 1.2], [0.5, -1.2], [0.25, 0.0], [0.1, 0.6], [0.1, -0.6]])


def risky_index(obs):
    return torch.where(obs[:, 0] > 0, 0, 1)


def synthetic_batch(n, seed):
    """n states x 5 actions, one-step episodes: the risky action collides (cost 1), the others end safely."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    obs[:, 0] = torch.sign(obs[:, 0]) * (0.3 + obs[:, 0].abs())  # no state within 0.3 of the boundary
    rows_obs = obs.repeat_interleave(5, 0)
    rows_act = ACTIONS.repeat(n, 1)
    cost = (torch.arange(5).repeat(n) == risky_index(obs).repeat_interleave(5)).unsqueeze(-1)
    b = 5 * n
    return TensorDict({
        "observation": rows_obs,
        "action": rows_act,
        ("next", "observation"): torch.randn(b, 4, generator=g),
        ("next", "action"): torch.zeros(b, 2),
        ("next", "collision"): cost,
        ("next", "terminated"): torch.ones(b, 1, dtype=torch.bool),
    }, [b])


def train(loss, data, steps, lr=3e-3):
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    upd = SoftUpdate(loss, tau=0.05)
    for _ in range(steps):
        out = loss(data)
        opt.zero_grad()
        (out["loss_risk"] + out["loss_conservative"]).backward()
        opt.step()
        upd.step()
    return out


def risks_of(critic, obs, actions):
    n, k = obs.shape[0], actions.shape[0]
    return critic(obs.repeat_interleave(k, 0), actions.repeat(n, 1)).reshape(n, k)


def test_risky_action_is_ranked_highest_after_a_few_hundred_updates():
    torch.manual_seed(0)
    loss = RiskCriticLoss(make_risk_network(4, 2, (64, 64)), action_low=LOW, action_high=HIGH)
    train(loss, synthetic_batch(128, seed=1), steps=300)
    critic = RiskCritic.from_loss(loss)
    fresh = synthetic_batch(64, seed=2)["observation"][::5]  # 64 states never trained on
    r = risks_of(critic, fresh, ACTIONS)
    assert torch.equal(r.argmax(1), risky_index(fresh))  # all 64 states
    assert bool(((r > 0) & (r < 1)).all())
    safe = r.clone()
    safe[torch.arange(64), risky_index(fresh)] = float("nan")
    assert float(r.amax(1).min()) > 0.8 and float(safe.nan_to_num(0).amax()) < 0.5


def test_conservative_term_raises_the_risk_of_actions_the_data_never_took():
    unseen = torch.tensor([[0.0, 1.5], [0.0, -1.5]])  # standing and spinning: never in the data
    fresh = synthetic_batch(64, seed=2)["observation"][::5]
    out = {}
    for w in (0.0, 0.5):
        torch.manual_seed(0)
        loss = RiskCriticLoss(make_risk_network(4, 2, (64, 64)), action_low=LOW, action_high=HIGH,
                              conservative_weight=w)
        last = train(loss, synthetic_batch(128, seed=1), steps=300)
        if w == 0.0:
            assert float(last["loss_conservative"]) == 0.0
        out[w] = float(risks_of(RiskCritic.from_loss(loss), fresh, unseen).mean())
    assert out[0.5] > out[0.0] + 0.2, out


def test_target_on_known_rows():
    loss = RiskCriticLoss(make_risk_network(4, 2, (8,)), action_low=LOW, action_high=HIGH, gamma_risk=0.85)
    loss.target_risk_network_params.apply_(lambda p: p.data.zero_())  # target risk 0.5 everywhere
    t, f = True, False
    data = TensorDict({
        "observation": torch.randn(5, 4), "action": torch.rand(5, 2) * 0.5,
        ("next", "observation"): torch.randn(5, 4), ("next", "action"): torch.zeros(5, 2),
        ("next", "collision"): torch.tensor([[t], [f], [f], [f], [t]]),
        ("next", "terminated"): torch.tensor([[t], [t], [f], [f], [f]]),
    }, [5])
    # collision 1, success end 0, two mid-episode rows 0.85 * 0.5, a cost without termination 1
    assert float(loss(data)["risk_target_mean"]) == pytest.approx((1 + 0 + 0.425 + 0.425 + 1) / 5)


def test_next_actions_from_episodes_and_an_actor():
    td = TensorDict({"action": torch.arange(10.0).reshape(5, 2),
                     "episode": torch.tensor([[7], [7], [7], [9], [9]])}, [5])
    nxt = with_next_action(td)[("next", "action")][:, 0]
    assert nxt.tolist() == [2.0, 4.0, 4.0, 8.0, 8.0]  # the last row of an episode keeps its own
    actor = make_actor(4, LOW, HIGH, hidden=(8,))
    loss = RiskCriticLoss(make_risk_network(4, 2, (8,)), action_low=LOW, action_high=HIGH, actor_network=actor)
    data = synthetic_batch(4, seed=0).exclude(("next", "action"))
    assert torch.isfinite(loss(data)["loss_risk"])


def test_a_deterministic_actor_continuation_is_its_deterministic_action():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.manual_seed(0)
    actor = make_actor(4, LOW, HIGH, hidden=(8,))
    net = make_risk_network(4, 2, (8,))
    with_actor = RiskCriticLoss(net, action_low=LOW, action_high=HIGH, actor_network=actor,
                                actor_exploration="deterministic", conservative_weight=0.0)  # fmt: skip
    plain = RiskCriticLoss(net, action_low=LOW, action_high=HIGH, conservative_weight=0.0)
    plain.load_state_dict(with_actor.state_dict())  # the same risk nets and targets
    data = synthetic_batch(4, seed=0)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        data[("next", "action")] = actor(TensorDict({"observation": data[("next", "observation")]},
                                                    data.batch_size))["action"]  # fmt: skip
    # the same target as reading the actor's deterministic next action from the batch, bit for bit
    target = with_actor(data.exclude(("next", "action")))["risk_target_mean"]
    assert torch.equal(target, plain(data)["risk_target_mean"])
    with pytest.raises(ValueError, match="actor_exploration must be 'random' or 'deterministic'"):
        RiskCriticLoss(net, action_low=LOW, action_high=HIGH, actor_network=actor, actor_exploration="mean")


def test_the_conservative_floor_on_d_exp_rows_is_w_over_1_plus_w_minus_gamma():
    # a critic that cannot tell actions apart (here: a single logit for every input) on rows that never crash
    # and bootstrap from themselves settles where BCE(r, gamma r) + w BCE(r, 1) is stationary: r = w / (1 + w - gamma)
    class Constant(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.z = torch.nn.Parameter(torch.zeros(1))

        def forward(self, obs, action):
            return self.z.expand(obs.shape[:-1]).unsqueeze(-1)

    from tensordict.nn import TensorDictModule

    net = TensorDictModule(Constant(), in_keys=["observation", "action"], out_keys=["risk_logit"])
    loss = RiskCriticLoss(net, action_low=LOW, action_high=HIGH, num_risk_nets=1, gamma_risk=0.85,
                          conservative_weight=0.1)  # fmt: skip
    updater = SoftUpdate(loss, tau=1.0)  # the target is the online net after every step
    opt = torch.optim.Adam(loss.parameters(), lr=0.05)
    data = synthetic_batch(16, seed=1)
    data[("next", "collision")] = torch.zeros(*data.batch_size, 1, dtype=torch.bool)
    data[("next", "terminated")] = torch.zeros(*data.batch_size, 1, dtype=torch.bool)
    for _ in range(2000):
        out = loss(data)
        opt.zero_grad()
        (out["loss_risk"] + out["loss_conservative"]).backward()
        opt.step()
        updater.step()
    assert float(out["risk_mean"]) == pytest.approx(0.1 / (1 + 0.1 - 0.85), abs=0.01)  # 0.40


def test_saved_critic_loads_with_weights_only_and_scores_the_same(tmp_path):
    torch.manual_seed(0)
    loss = RiskCriticLoss(make_risk_network(4, 2, (16,)), action_low=LOW, action_high=HIGH, num_risk_nets=3)
    path = save_risk_critic(loss, tmp_path / "risk.pt", metadata={"dataset": "toy"})
    raw = torch.load(path, weights_only=True)
    assert raw["config"]["num_nets"] == 3 and raw["metadata"] == {"dataset": "toy"}
    back = load_risk_critic(path)
    obs, act = torch.randn(6, 4), torch.rand(6, 2)
    assert torch.equal(back(obs, act), RiskCritic.from_loss(loss)(obs, act))
    assert back.metadata == {"dataset": "toy"} and back.obs_dim == 4


def test_bad_input_is_refused():
    net = make_risk_network(4, 2, (8,))
    with pytest.raises(ValueError, match=r"gamma_risk must be in \[0, 1\)"):
        RiskCriticLoss(net, action_low=LOW, action_high=HIGH, gamma_risk=1.0)
    with pytest.raises(ValueError, match="num_risk_nets must be an int >= 1"):
        RiskCriticLoss(net, action_low=LOW, action_high=HIGH, num_risk_nets=0)
    with pytest.raises(ValueError, match="must exceed action_low"):
        RiskCriticLoss(net, action_low=HIGH, action_high=LOW)
    loss = RiskCriticLoss(net, action_low=LOW, action_high=HIGH)
    with pytest.raises(KeyError, match="with_next_action"):
        loss(synthetic_batch(2, seed=0).exclude(("next", "action")))
    bad = synthetic_batch(2, seed=0)
    bad[("next", "collision")] = torch.full((10, 1), 2.0)
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\]"):
        loss(bad)
    with pytest.raises(ValueError, match="observations of size 4"):
        RiskCritic.from_loss(loss)(torch.randn(2, 5), torch.rand(2, 2))
    with pytest.raises(FileNotFoundError, match="recipes/risk_critic.py"):
        load_risk_critic("/nonexistent/risk.pt")


@pytest.fixture(scope="module")
def risk_dataset(tmp_path_factory):
    """A dataset folder of 20 successful and 10 colliding 6-step episodes (random observations)."""
    from fanav_trl.learn.data import DatasetWriter, Episode

    g = torch.Generator().manual_seed(0)

    def episode(outcome, length=6):
        end = torch.arange(length).unsqueeze(-1) == length - 1
        return TensorDict({
            "observation": torch.rand(length, 40, generator=g), "action": torch.rand(length, 2, generator=g) * 0.5,
            ("next", "observation"): torch.rand(length, 40, generator=g),
            ("next", "reward"): torch.zeros(length, 1), ("next", "terminated"): end, ("next", "done"): end,
            ("next", "truncated"): torch.zeros(length, 1, dtype=torch.bool),
            ("next", "success"): end & (outcome == "exp"), ("next", "collision"): end & (outcome == "col"),
            "regime": torch.zeros(length, 1, dtype=torch.int64)}, [length])

    ds = tmp_path_factory.mktemp("risk") / "ds"
    with DatasetWriter(ds, {"robot": "turtlebot"}, capacity={"exp": 120, "col": 60, "timeout": 0}) as w:
        for i in range(20):
            w.add(Episode(outcome="exp", data=episode("exp"), regime=0, source=i))
        for i in range(10):
            w.add(Episode(outcome="col", data=episode("col"), regime=0, source=100 + i))
        w.commit()
    return ds


def test_risk_critic_recipe_trains_on_a_dataset_folder(tmp_path, risk_dataset):
    import json

    from conftest import load_script

    ds = risk_dataset
    recipe = load_script("recipes/risk_critic.py", "risk_critic_recipe")
    out = tmp_path / "risk"
    res = recipe.main([f"dataset={ds}", f"out={out}", "steps=30", "hidden=[16,16]", "batch_size=32",
                       "log_every=10", "save_every=20", "holdout=12"])
    # the last two episodes of each store are held out: 120 - 12 D_exp rows and 60 - 12 D_col rows train
    assert res["rows"] == {"exp": 108, "col": 48}
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["action_high"] == pytest.approx([0.5, 1.5708], abs=1e-4) and cfg["rows"]["holdout"] == 24
    assert len((out / "log.csv").read_text().splitlines()) == 1 + 3  # header + steps 10, 20, 30
    critic = load_risk_critic(out / "risk_critic.pt")
    assert critic.metadata["step"] == 30 and (out / "risk_critic_20.pt").is_file()
    assert torch.load(out / "risk_critic.pt", weights_only=True)["config"]["hidden"] == [16, 16]
    with pytest.raises(SystemExit, match="col_share"):
        recipe.main([f"dataset={ds}", f"out={out}", "col_share=1.5"])


def test_risk_critic_recipe_takes_the_next_action_from_an_actor(tmp_path, risk_dataset):
    import json

    from conftest import load_script

    from fanav_trl.learn.models import save_actor

    recipe = load_script("recipes/risk_critic.py", "risk_critic_recipe_actor")
    actor_file = tmp_path / "bc.pt"
    save_actor(make_actor(40, LOW, HIGH, hidden=(8,)), actor_file)
    out = tmp_path / "risk"
    args = [f"dataset={risk_dataset}", f"out={out}", "steps=10", "hidden=[16,16]", "batch_size=32", "log_every=10",
            "save_every=10", "holdout=12", f"next_actor={actor_file}", "conservative_weight=0"]
    recipe.main(args)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["next_actor"] == str(actor_file) and cfg["next_exploration"] == "deterministic"
    with pytest.raises(SystemExit, match="next_actor=.* does not exist") as err:
        recipe.main([f"dataset={risk_dataset}", f"out={tmp_path / 'x'}", "next_actor=/nonexistent/bc.pt"])
    assert "\n" not in str(err.value)
    with pytest.raises(SystemExit, match="next_exploration"):
        recipe.main([f"dataset={risk_dataset}", f"out={tmp_path / 'x'}", "next_exploration=mean"])
    save_actor(make_actor(12, LOW, HIGH, hidden=(8,)), tmp_path / "small.pt")  # reads 12 floats, the data 40
    with pytest.raises(SystemExit, match="reads 12-float observations"):
        recipe.main([f"dataset={risk_dataset}", f"out={tmp_path / 'y'}", "steps=1",
                     f"next_actor={tmp_path / 'small.pt'}"])  # fmt: skip


def test_risk_critic_recipe_resumes_bit_identically(tmp_path, risk_dataset, monkeypatch):
    """Extended from its end (steps 20 -> 40) or killed mid-run and rerun: the same nets as one
    uninterrupted run, and the same log but for the speed column."""
    from conftest import load_script

    recipe = load_script("recipes/risk_critic.py", "risk_critic_resume")
    base = [f"dataset={risk_dataset}", "hidden=[16,16]", "batch_size=32", "log_every=10", "holdout=12",
            "num_sampled_actions=2"]

    def run(out, *extra):
        return recipe.main([*base, f"out={tmp_path / out}", *extra])

    def nets(out):
        return torch.load(tmp_path / out / "risk_critic.pt", weights_only=True)["state_dict"]

    def log(out):
        return [r.split(",")[:-1] for r in (tmp_path / out / "log.csv").read_text().splitlines()]

    run("straight", "steps=40", "save_every=10")
    run("extended", "steps=20", "save_every=10")
    assert not all(torch.equal(a, b) for a, b in zip(nets("extended").values(), nets("straight").values()))
    run("extended", "steps=40", "save_every=10")
    real = recipe.save_risk_critic

    def killed_at_30(loss, path, metadata=None):
        if metadata and metadata.get("step") == 30:
            raise KeyboardInterrupt  # after the step-20 checkpoint, before the step-30 one
        return real(loss, path, metadata)

    monkeypatch.setattr(recipe, "save_risk_critic", killed_at_30)
    with pytest.raises(KeyboardInterrupt):
        run("killed", "steps=40", "save_every=10")
    assert torch.load(tmp_path / "killed" / "checkpoint.pt", weights_only=True)["step"] == 20
    monkeypatch.undo()
    run("killed", "steps=40", "save_every=10")
    for out in ("extended", "killed"):
        assert nets(out).keys() == nets("straight").keys()
        assert all(torch.equal(nets(out)[k], v) for k, v in nets("straight").items()), out
        assert log(out) == log("straight") and len(log(out)) == 1 + 4, out
    before = {p.name: p.read_bytes() for p in (tmp_path / "extended").iterdir()}
    with pytest.raises(SystemExit, match=r"other settings \(lr: 0.0003 there, 0.001 here\)"):
        run("extended", "steps=60", "save_every=10", "lr=0.001")
    with pytest.raises(SystemExit, match="already at step 40 > steps=30"):
        run("extended", "steps=30", "save_every=10")
    with pytest.raises(SystemExit, match=r"other settings \(threads: 1 there, 2 here\)"):
        run("extended", "steps=60", "save_every=10", "threads=2")
    assert {p.name: p.read_bytes() for p in (tmp_path / "extended").iterdir()} == before  # refused: untouched
