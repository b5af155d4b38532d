"""FeasibilityIQLLoss (FISOR-style): the actor weights switch branch exactly where V_h crosses 0, the HJ
target and the reversed expectile give hand-computable numbers, training separates crash states, and
runs resume bit-identically with both engines."""

import dataclasses
import math

import pytest
import torch
from conftest import kill_and_resume
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator

from fanav_trl.learn.feasibility import FeasibilityIQLLoss, feasibility_weights
from fanav_trl.learn.losses import BCLoss
from fanav_trl.learn.models import make_actor
from fanav_trl.learn.training import Run, TrainConfig, synthetic_rows, train

torch.set_num_threads(1)

TINY = dict(hidden=(32, 32), batch_size=32, progress=False, steps_per_epoch=10, checkpoint_every=2, log_every=10)
N_OBS = 4  # constructed batches: observation = (V_h, Q_h, A, 0) read by linear critics


@pytest.fixture(scope="module")
def data():
    return {
        "exp": synthetic_rows(120, "exp", seed=0),
        "col": synthetic_rows(30, "col", seed=1, first_episode=1000),
    }


def _linear(in_features: int, in_keys, out_key: str) -> ValueOperator:
    return ValueOperator(MLP(in_features=in_features, out_features=1, depth=0), in_keys=in_keys, out_keys=[out_key])


def _set(params, weight: list[float], bias: float = 0.0) -> None:
    """Every (stacked) Linear in ``params`` -> ``weight`` row and ``bias``."""
    with torch.no_grad():
        for key, p in params.flatten_keys().items():
            if key.endswith("weight"):
                p.copy_(torch.tensor([weight]).expand_as(p))
            else:
                p.fill_(bias)


def _constructed_loss(**kw) -> FeasibilityIQLLoss:
    """V_h(s) = s0, Q_h(s, a) = s1 (both twins, online and target), Q_r = s2, V_r = 0: A = s2."""
    obs, sa = ["observation"], ["observation", "action"]
    loss = FeasibilityIQLLoss(
        make_actor(N_OBS, [0.0, -1.5708], [0.5, 1.5708], hidden=(16,)),
        _linear(N_OBS + 2, sa, "state_action_value"),
        _linear(N_OBS, obs, "state_value"),
        _linear(N_OBS + 2, sa, "state_action_value"),
        _linear(N_OBS, obs, "state_value"),
        expectile=0.7, temperature=1.0, loss_function="l2", **kw,
    )  # fmt: skip
    loss.make_value_estimator(gamma=0.99)
    _set(loss.feasibility_value_network_params, [1.0, 0, 0, 0])
    for p in (loss.feasibility_qvalue_network_params, loss.target_feasibility_qvalue_network_params):
        _set(p, [0, 1.0, 0, 0, 0, 0])
    for p in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        _set(p, [0, 0, 1.0, 0, 0, 0])
    _set(loss.value_network_params, [0, 0, 0, 0])
    return loss


def _batch(v_h, q_h, adv, *, next_v_h=None, collision=None, terminated=None) -> TensorDict:
    v_h = torch.as_tensor(v_h, dtype=torch.float32)
    B = v_h.numel()
    full = lambda x: torch.as_tensor(x, dtype=torch.float32).expand(B)  # noqa: E731
    obs = torch.stack([v_h, full(q_h), full(adv), torch.zeros(B)], -1)
    nxt = torch.zeros(B, N_OBS)
    if next_v_h is not None:
        nxt[:, 0] = full(next_v_h)
    flag = lambda x: torch.zeros(B, 1, dtype=torch.bool) if x is None else torch.as_tensor(x).reshape(B, 1)  # noqa: E731
    return TensorDict({
        "observation": obs, "action": torch.tensor([0.25, 0.3]).expand(B, 2).clone(),
        ("next", "observation"): nxt, ("next", "reward"): torch.zeros(B, 1),
        ("next", "collision"): flag(collision), ("next", "terminated"): flag(terminated),
        ("next", "done"): flag(terminated),
    }, [B])  # fmt: skip


def test_actor_weights_switch_branch_exactly_where_v_h_crosses_zero():
    loss = _constructed_loss()
    v = torch.arange(-1000, 1001) / 1000.0  # exact 0 at index 1000
    td = _batch(v, q_h=-1.0, adv=-3.0)
    assert torch.equal(loss.feasibility_value(td), v)  # the constructed V_h is s0 exactly
    w, infeasible = loss.actor_weights(td)
    assert torch.equal(infeasible, v > 0)
    feasible_w = torch.exp(torch.tensor(-3.0))  # exp(beta A) with beta 1, A = -3
    assert torch.equal(w[v <= 0], feasible_w.expand(1001))
    assert bool((w[v > 0] >= 1.0).all()) and bool((w[v > 0] <= 150.0).all())
    # at the smallest positive V_h of float32 the infeasible branch already holds: exp(5 (V_h - Q_h)) = e^5
    tiny = torch.finfo(torch.float32).tiny
    w, infeasible = loss.actor_weights(_batch([-tiny, 0.0, tiny, 1.0], q_h=-1.0, adv=-3.0))
    assert infeasible.tolist() == [False, False, True, True]
    assert w[:2].tolist() == [feasible_w.item()] * 2
    assert w[2].item() == pytest.approx(math.exp(5.0), rel=1e-6) and w[3].item() == 150.0  # e^10 clamped
    # in a feasible state an action with Q_h > 0 gets weight 0; Q_h = 0 is still feasible
    w, _ = loss.actor_weights(_batch([0.0, 0.0, -2.0], q_h=torch.tensor([tiny, 0.0, 0.5]), adv=0.0))
    assert w.tolist() == [0.0, 1.0, 0.0]
    # in an infeasible state an action far less safe than V_h (Q_h - V_h = 19.5) gets next to no weight,
    # exp(-97.5) ~ 4e-43 (FISOR's clamp from 0, not 1), one safer than V_h (Q_h - V_h = -0.1) e^0.5
    w, _ = loss.actor_weights(_batch([0.5, 0.5], q_h=torch.tensor([20.0, 0.4]), adv=5.0))
    assert 0.0 <= w[0].item() < 1e-30
    assert w[1].item() == pytest.approx(math.exp(0.5), rel=1e-6)


def test_feasibility_weights_elementwise():
    w, inf = feasibility_weights(torch.tensor([1.0, -1.0, -1.0]), torch.tensor([0.6, -1.0, 1.0]),
                                 torch.tensor([0.0, 10.0, 0.0]), temperature=1.0, feasibility_temperature=5.0,
                                 feasibility_max_weight=150.0)  # fmt: skip
    assert inf.tolist() == [True, False, False]
    assert w[0].item() == pytest.approx(math.exp(2.0)) and w[1].item() == 100.0 and w[2].item() == 0.0


def test_actor_loss_is_bc_in_infeasible_states_at_unit_weight_and_zero_when_actions_leave_the_feasible_set():
    loss = _constructed_loss()
    td = _batch([0.5] * 8, q_h=0.5, adv=3.0)  # infeasible, V_h = Q_h: weight min(e^0, 150) = 1
    td["action"] = torch.rand(8, 2, generator=torch.Generator().manual_seed(0)) * torch.tensor([0.5, 3.0]) - \
        torch.tensor([0.0, 1.5])  # fmt: skip
    bc = BCLoss(loss.actor_network)
    bc.actor_network_params.update_(loss.actor_network_params)
    td["is_exp"] = torch.ones(8, 1, dtype=torch.bool)
    assert loss.actor_loss(td.clone())[0].item() == pytest.approx(bc(td.clone())["loss_actor"].item(), rel=1e-6)
    td["observation"][:, 0] = -0.5  # now feasible states, and every action has Q_h = 0.5 > 0
    la, meta = loss.actor_loss(td.clone())
    la.backward()
    assert la.item() == 0.0 and meta["infeasible_share"].item() == 0.0
    grads = [p.grad for p in loss.actor_network_params.flatten_keys().values()]
    assert all(g is None or not g.any() for g in grads)


def test_hj_target_on_a_constructed_batch():
    loss = _constructed_loss()
    td = _batch(
        [0.0] * 5, q_h=0.0, adv=0.0,
        next_v_h=torch.tensor([3.0, -5.0, 0.0, 0.0, 0.0]),
        collision=[False, False, True, False, True],
        terminated=[False, False, True, True, False],
    )  # fmt: skip
    want = [
        0.01 * -1 + 0.99 * 3.0,  # safe step, V_h(s') = 3 > h = -1
        0.01 * -1 + 0.99 * -1.0,  # safe step, V_h(s') = -5 < h: max(h, V_h(s')) = -1
        25.0,  # a crash that ends the episode: h = cost_scale
        -1.0,  # a success that ends it: h = -1
        0.01 * 25 + 0.99 * 25,  # a (non-terminal) violation: max(h, V_h(s')) = h
    ]
    assert loss.feasibility_target(td).tolist() == pytest.approx(want, rel=1e-6)
    assert loss.constraint_value(td).tolist() == [-1.0, -1.0, 25.0, -1.0, 25.0]
    assert _constructed_loss(cost_scale=1.0).constraint_value(td).tolist() == [-1.0, -1.0, 1.0, -1.0, 1.0]


@pytest.mark.parametrize(("tau", "want"), [(0.9, -0.8), (0.7, -0.4)])
def test_reversed_expectile_goes_to_the_lower_expectile(tau, want):
    """Targets Q_h = +1 and -1 in equal shares: the reversed tau-expectile is 1 - 2 tau (IQL's would be 2 tau - 1)."""
    loss = _constructed_loss(feasibility_expectile=tau)
    _set(loss.feasibility_value_network_params, [0, 0, 0, 0], bias=0.0)  # V_h = its bias, trained alone
    td = _batch([0.0] * 64, q_h=torch.tensor([1.0, -1.0]).repeat(32), adv=0.0)
    bias = [p for k, p in loss.feasibility_value_network_params.flatten_keys().items() if k.endswith("bias")]
    opt = torch.optim.Adam(bias, lr=2e-2)  # the state shows Q_h (feature 1): V_h must not read it
    for _ in range(400):
        lv, _ = loss.feasibility_value_loss(td)
        opt.zero_grad()
        lv.backward()
        opt.step()
    assert loss.feasibility_value(td)[0].item() == pytest.approx(want, abs=0.01)


def test_short_run_marks_collision_episodes_infeasible(tmp_path, data):
    cfg = TrainConfig(method="fisor", run_dir=str(tmp_path / "f"), steps=300, hidden=(64, 64), batch_size=64,
                      progress=False, steps_per_epoch=100, checkpoint_every=3, log_every=100)  # fmt: skip
    res = train(cfg, data)
    run = Run(cfg, data, torch.device("cpu"))
    run.load_state_dict(torch.load(tmp_path / "f" / "checkpoints" / "ckpt_00000300.pt", weights_only=True), "ckpt")
    probe = {k: run.prep(run.probes[k].clone()) for k in ("exp", "col", "crash")}
    with torch.no_grad():
        target = run.loss.feasibility_target(probe["crash"])
        q_h = {k: run.loss.feasibility_qvalues(td, target=False).amax(0).mean().item() for k, td in probe.items()}
        infeasible = {k: run.loss.actor_weights(td)[1].float().mean().item() for k, td in probe.items()}
    assert target.tolist() == [25.0] * target.numel()  # every crash row is a terminal violation
    assert q_h["crash"] > q_h["exp"] + 2.0  # Q_h on its way to 25 at crashes, near -1 on D_exp
    # (300 updates, target nets at tau = 0.005: the measured values were 4.0 and -0.13)
    assert infeasible["col"] >= 0.9 and infeasible["exp"] <= 0.1  # measured: 1.0 and 0.003
    # the logged rows carry the same probe quantities (FeasibilityIQLLoss.probe_diagnostics)
    last = res.history[-1]
    assert last["infeasible_col"] == infeasible["col"] and last["infeasible_exp"] == infeasible["exp"]
    assert last["qh_crash"] > last["vh_exp"] and 0 < last["ess_w_exp"] <= 1 and "v_col" in last


@pytest.mark.parametrize("fused", [False, True])
def test_kill_and_resume_equals_uninterrupted(tmp_path, data, fused):
    sd_a, sd_b, a, b, cfg_b = kill_and_resume(tmp_path, data, method="fisor", steps=60, seed=3, fused=fused, **TINY)
    assert b.resumed_from == 40 and b.step == 60
    assert any("target_feasibility_qvalue" in k for k in sd_a["loss"])
    assert sd_a["loss"].keys() == sd_b["loss"].keys()
    assert all(torch.equal(sd_a["loss"][k], sd_b["loss"][k]) for k in sd_a["loss"])
    assert sd_a["optim"].keys() == {"value", "qvalue", "feasibility_value", "feasibility_qvalue", "actor"}
    assert [r["loss_feasibility_qvalue"] for r in a.history[4:]] == [r["loss_feasibility_qvalue"] for r in b.history]
    with pytest.raises(ValueError, match="fused"):  # the other engine's setting is refused in this folder
        train(dataclasses.replace(cfg_b, fused=not fused, steps=80), data)


def test_bad_input_one_line_errors(data):
    loss = _constructed_loss()
    with pytest.raises(KeyError) as err:
        loss.feasibility_target(_batch([0.0], q_h=0.0, adv=0.0).exclude(("next", "collision")))
    assert "set_keys(cost=" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="feasibility_expectile"):
        _constructed_loss(feasibility_expectile=1.0)
    with pytest.raises(ValueError, match="feasibility_max_weight"):
        TrainConfig(method="fisor", feasibility_max_weight=0.0).validate()
    with pytest.raises(ValueError, match="feasibility_expectile"):
        TrainConfig(method="fisor", feasibility_expectile=0.0).validate()
    no_cost = {k: v.exclude(("next", "collision")) for k, v in data.items()}
    with pytest.raises(ValueError) as err:
        Run(TrainConfig(method="fisor", **TINY), no_cost, torch.device("cpu"))
    assert "collision" in str(err.value) and "\n" not in str(err.value)
