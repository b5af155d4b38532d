"""FailureAwareIQLLoss / BCLoss: masking is exact, everything else is the parent IQLLoss."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import IQLLoss, SoftUpdate

from fanav_trl.learn.losses import BCLoss, FailureAwareIQLLoss, masked_mean
from fanav_trl.learn.models import load_actor, make_actor, make_qvalue, make_value, save_actor

torch.set_num_threads(1)

OBS, B, N_COL = 10, 32, 5
LOW, HIGH = [0.0, -math.pi / 2], [0.5, math.pi / 2]
PAPER = dict(expectile=0.7, temperature=1.0, loss_function="l2", num_qvalue_nets=2)


def _batch(seed=0, n_col=N_COL):
    g = torch.Generator().manual_seed(seed)
    is_exp = torch.ones(B, 1, dtype=torch.bool)
    is_exp[B - n_col :] = False
    act = torch.rand(B, 2, generator=g) * torch.tensor([0.45, 2.8]) + torch.tensor([0.02, -1.4])
    return TensorDict(
        {
            "observation": torch.randn(B, OBS, generator=g),
            "action": act,
            "is_exp": is_exp,
            ("next", "observation"): torch.randn(B, OBS, generator=g),
            ("next", "reward"): torch.randn(B, 1, generator=g),
            ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool),
        },
        [B],
    )


def _losses(seed=0):
    torch.manual_seed(seed)
    actor = make_actor(OBS, LOW, HIGH, hidden=(32, 32))
    q, v = make_qvalue(OBS, 2, (32, 32)), make_value(OBS, (32, 32))
    fa = FailureAwareIQLLoss(actor, q, v, **PAPER)
    fa.make_value_estimator(gamma=0.99)
    torch.manual_seed(seed + 100)
    parent = IQLLoss(
        make_actor(OBS, LOW, HIGH, hidden=(32, 32)),
        make_qvalue(OBS, 2, (32, 32)),
        make_value(OBS, (32, 32)),
        **PAPER,
    )
    parent.make_value_estimator(gamma=0.99)
    parent.load_state_dict(fa.state_dict())
    # make the target Q differ from the online Q, as after training, so the test sees which one is read
    with torch.no_grad():
        for p in fa.target_qvalue_network_params.values(True, True):
            p.add_(0.05 * torch.randn_like(p))
    parent.load_state_dict(fa.state_dict())
    return fa, parent


def _actor_grads(loss, td):
    loss.zero_grad()
    out, _ = loss.actor_loss(td.clone())
    out.backward()
    grads = [p.grad.clone() for p in loss.actor_network_params.values(True, True)]
    return out.detach(), grads


def test_col_rows_contribute_exactly_zero_actor_gradient():
    fa, _ = _losses()
    td = _batch()
    loss0, g0 = _actor_grads(fa, td)
    pert = td.clone()
    col = ~pert["is_exp"].squeeze(-1)
    g = torch.Generator().manual_seed(7)
    pert["observation"][col] = 50 * torch.randn(int(col.sum()), OBS, generator=g)
    pert["action"][col] = torch.tensor([0.49, -1.5])
    pert["next", "reward"][col] = -1000.0
    pert["next", "observation"][col] = torch.randn(int(col.sum()), OBS, generator=g)
    loss1, g1 = _actor_grads(fa, pert)
    assert torch.equal(loss0, loss1)
    assert all(torch.equal(a, b) for a, b in zip(g0, g1))
    assert any(a.abs().sum() > 0 for a in g0)
    # and the critic losses do see the col rows
    assert not torch.equal(fa.qvalue_loss(td.clone())[0], fa.qvalue_loss(pert.clone())[0])
    assert not torch.equal(fa.value_loss(td.clone())[0], fa.value_loss(pert.clone())[0])


def test_actor_loss_is_masked_mean_of_parent_terms():
    fa, parent = _losses()
    td = _batch()
    parent.reduction = "none"
    per_row, _ = parent.actor_loss(td.clone())
    mask = td["is_exp"].squeeze(-1)
    expected = per_row[mask].mean()
    got, _ = fa.actor_loss(td.clone())
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-6)


def test_all_exp_equals_parent_and_critic_losses_equal_parent():
    fa, parent = _losses()
    td = _batch(n_col=0)
    out_fa, out_p = fa(td.clone()), parent(td.clone())
    for k in ("loss_actor", "loss_qvalue", "loss_value", "entropy"):
        torch.testing.assert_close(out_fa[k], out_p[k], rtol=1e-6, atol=1e-6)
    mixed = _batch(n_col=N_COL)
    out_fa, out_p = fa(mixed.clone()), parent(mixed.clone())
    for k in ("loss_qvalue", "loss_value"):
        torch.testing.assert_close(out_fa[k], out_p[k], rtol=1e-6, atol=1e-6)
    assert not torch.allclose(out_fa["loss_actor"], out_p["loss_actor"])


def test_set_keys_and_missing_mask_error():
    fa, _ = _losses()
    td = _batch()
    td["ok"] = td["is_exp"].clone()
    ref, _ = fa.actor_loss(td.clone())
    fa.set_keys(actor_mask="ok")
    assert fa.tensor_keys.actor_mask == "ok"
    torch.testing.assert_close(fa.actor_loss(td.clone())[0], ref)
    del td["is_exp"]
    fa(td.clone())  # the default key is no longer needed
    fa.set_keys(actor_mask="missing")
    with pytest.raises(KeyError) as err:
        fa.actor_loss(td.clone())
    assert "set_keys(actor_mask" in str(err.value) and "\n" not in str(err.value)
    fa.set_keys(actor_mask=None)
    assert fa.tensor_keys.actor_mask == "is_exp"


def test_target_q_lags_and_is_what_value_and_actor_read():
    fa, _ = _losses()
    upd = SoftUpdate(fa, tau=0.005)
    opt = torch.optim.Adam(list(fa.qvalue_network_params.values(True, True)), lr=1e-2)
    td = _batch()
    online0 = [p.detach().clone() for p in fa.qvalue_network_params.values(True, True)]
    target0 = [p.detach().clone() for p in fa.target_qvalue_network_params.values(True, True)]
    opt.zero_grad()
    fa.qvalue_loss(td.clone())[0].backward()
    opt.step()
    upd.step()
    online1 = [p.detach().clone() for p in fa.qvalue_network_params.values(True, True)]
    target1 = [p.detach().clone() for p in fa.target_qvalue_network_params.values(True, True)]
    for o1, t0, t1 in zip(online1, target0, target1):
        torch.testing.assert_close(t1, 0.995 * t0 + 0.005 * o1, rtol=1e-6, atol=1e-7)
    assert sum((o1 - o0).abs().sum() for o0, o1 in zip(online0, online1)) > 0
    assert sum((t1 - t0).abs().sum() for t0, t1 in zip(target0, target1)) > 0
    assert all(not torch.equal(t, o) for t, o in zip(target1, online1))
    # V and actor losses read the target copy: changing the online Q leaves them unchanged
    v0, a0 = fa.value_loss(td.clone())[0], fa.actor_loss(td.clone())[0]
    with torch.no_grad():
        for p in fa.qvalue_network_params.values(True, True):
            p.mul_(3.0)
    torch.testing.assert_close(fa.value_loss(td.clone())[0], v0, rtol=0, atol=0)
    torch.testing.assert_close(fa.actor_loss(td.clone())[0], a0, rtol=0, atol=0)


def test_masked_mean():
    v = torch.tensor([1.0, 2.0, float("nan"), 4.0])
    m = torch.tensor([True, True, False, True])
    assert masked_mean(v, m).item() == pytest.approx(7 / 3)
    assert masked_mean(v, m, reduction="sum").item() == pytest.approx(7.0)
    assert masked_mean(v, torch.zeros(4, dtype=torch.bool)).item() == 0.0
    w = torch.tensor([1.0, 3.0, 1.0, 1.0])
    assert masked_mean(v * w, m, w).item() == pytest.approx((1 + 6 + 4) / 5)


def test_bc_loss_is_masked_nll_and_ignores_col_rows():
    torch.manual_seed(3)
    actor = make_actor(OBS, LOW, HIGH, hidden=(32, 32))
    bc = BCLoss(actor)
    td = _batch()
    out = bc(td.clone())
    dist = actor.get_dist(td.clone())
    lp = dist.log_prob(td["action"])
    mask = td["is_exp"].squeeze(-1)
    torch.testing.assert_close(out["loss_actor"], -lp[mask].mean(), rtol=1e-6, atol=1e-6)
    out["loss_actor"].backward()
    g0 = [p.grad.clone() for p in actor.parameters()]
    actor.zero_grad()
    pert = td.clone()
    pert["observation"][~mask] = 99.0
    bc(pert)["loss_actor"].backward()
    assert all(torch.equal(a, p.grad) for a, p in zip(g0, actor.parameters()))


def test_actor_save_load_roundtrip(tmp_path):
    torch.manual_seed(5)
    actor = make_actor(OBS, LOW, HIGH, hidden=(16, 16))
    path = save_actor(actor, tmp_path / "actor.pt", metadata={"method": "iql_ca", "lidar_bins": 6})
    raw = torch.load(path, weights_only=True)
    assert raw["config"]["obs_dim"] == OBS and raw["config"]["metadata"]["method"] == "iql_ca"
    assert (tmp_path / "actor.json").is_file()
    back = load_actor(path)
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = TensorDict({"observation": torch.randn(7, OBS)}, [7])
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a1, a2 = actor(td.clone())["action"], back(td.clone())["action"]
    assert torch.equal(a1, a2)
    assert bool((a1[:, 0] >= 0).all() and (a1[:, 0] <= 0.5).all() and (a1[:, 1].abs() <= math.pi / 2).all())
    with pytest.raises(ValueError, match="action_high"):
        make_actor(OBS, [0.0, 1.0], [0.5, 1.0])
