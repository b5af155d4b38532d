"""DWBCLoss: weights monotone in the discriminator output on D_col rows (exact values on both sets), the
actor loss on a constructed discriminator, the discriminator separating D_exp from D_col, both engines
and bit-identical resume."""

import dataclasses

import pytest
import torch
from conftest import KillAt, kill_and_resume
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator

from fanav_trl.learn.dwbc import LOG_PI, DWBCLoss, dwbc_weights, scaled_log_pi
from fanav_trl.learn.losses import BCLoss
from fanav_trl.learn.models import make_actor
from fanav_trl.learn.training import Run, TrainConfig, synthetic_rows, train, train_seeds

torch.set_num_threads(1)

TINY = dict(hidden=(32, 32), batch_size=32, progress=False, steps_per_epoch=10, checkpoint_every=2, log_every=10)


@pytest.fixture(scope="module")
def data():
    return {
        "exp": synthetic_rows(120, "exp", seed=0),
        "col": synthetic_rows(30, "col", seed=1, first_episode=1000),
    }


def test_weights_are_monotone_in_d_on_the_other_set_and_peak_at_one_half_on_the_expert_set():
    d = torch.arange(100, 901, dtype=torch.float64) / 1000  # 0.100 ... 0.900, the clip range
    other = dwbc_weights(d, torch.zeros_like(d, dtype=torch.bool), alpha=10.0, eta=0.5)
    assert bool((other[1:] >= other[:-1]).all())  # non-decreasing in d
    assert bool((other[d < 0.5] == 0).all()) and other[d == 0.5].item() == 1.0
    assert other[-1].item() == pytest.approx(9.0)  # d / (1 - d) at 0.9
    assert bool((other[d > 0.5][1:] > other[d > 0.5][:-1]).all())  # strictly above the threshold
    expert = dwbc_weights(d, torch.ones_like(d, dtype=torch.bool), alpha=10.0, eta=0.5)
    assert expert[d == 0.5].item() == pytest.approx(7.0)  # alpha - 1 - 4 eta
    assert expert[0].item() == pytest.approx(10 - 1 - 0.5 / 0.09) == expert[-1].item()
    assert torch.allclose(expert, expert.flip(0))  # symmetric about d = 0.5
    assert int(expert.argmax()) == 400


def _constructed_loss() -> DWBCLoss:
    """d = clip(sigmoid(s0), 0.1, 0.9): a linear discriminator reading feature 0 only."""
    disc = ValueOperator(MLP(in_features=6 + 2 + 1, out_features=1, depth=0),
                         in_keys=["observation", "action", LOG_PI], out_keys=["discriminator_logit"])  # fmt: skip
    loss = DWBCLoss(make_actor(6, [0.0, -1.5708], [0.5, 1.5708], hidden=(16,)), disc)
    with torch.no_grad():
        for k, p in loss.discriminator_network_params.flatten_keys().items():
            p.zero_()
            if k.endswith("weight"):
                p[0, 0] = 1.0
    return loss


def _batch(s0_exp: float, s0_col: float, n: int = 8) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(2 * n, 6, generator=g)
    obs[:n, 0], obs[n:, 0] = s0_exp, s0_col
    action = torch.rand(2 * n, 2, generator=g) * torch.tensor([0.5, 3.0]) - torch.tensor([0.0, 1.5])
    is_exp = (torch.arange(2 * n) < n).unsqueeze(-1)
    return TensorDict({"observation": obs, "action": action, "is_exp": is_exp}, [2 * n])


def test_actor_loss_on_a_constructed_discriminator():
    loss = _constructed_loss()
    bc = BCLoss(loss.actor_network)
    bc.actor_network_params.update_(loss.actor_network_params)

    def nll(td, rows):  # -mean log pi over the rows where ``rows`` holds (BCLoss's masked mean)
        td = td.clone()
        td["is_exp"] = rows
        return bc(td)["loss_actor"].item()

    # expert rows at d = 0.5 (weight alpha - 1 - 4 eta = 4.5 at the defaults 7.5, 0.5), D_col rows clipped to
    # d = 0.1 (weight 0): 4.5 x BC on D_exp only
    td = _batch(0.0, -5.0)
    assert loss.discriminator(td).tolist() == pytest.approx([0.5] * 8 + [0.1] * 8)
    la, _ = loss.actor_loss(td.clone())
    assert la.item() == pytest.approx(4.5 * nll(td, td["is_exp"]), rel=1e-5)
    # D_col rows clipped to d = 0.9 (weight 9) join in: 4.5 x BC(D_exp) + 9 x BC(D_col)
    td = _batch(0.0, 5.0)
    la, _ = loss.actor_loss(td.clone())
    assert la.item() == pytest.approx(4.5 * nll(td, td["is_exp"]) + 9.0 * nll(td, ~td["is_exp"]), rel=1e-5)
    # the D_col rows below d = 0.5 get no gradient: the actor loss of a batch without expert rows is 0
    td = _batch(-5.0, -5.0)
    td["is_exp"][:] = False
    la, _ = loss.actor_loss(td)
    la.backward()
    assert la.item() == 0.0
    assert all(g is None or not g.any() for g in (p.grad for p in loss.actor_network_params.flatten_keys().values()))


def test_discriminator_loss_values_at_constructed_outputs():
    loss = _constructed_loss()
    # d = 0.5 everywhere: -log 0.5 - log 0.5 = 2 log 2; at the clip bounds the right way round: -2 log 0.9
    assert loss.discriminator_loss(_batch(0.0, 0.0))[0].item() == pytest.approx(2 * 0.6931472, rel=1e-6)
    assert loss.discriminator_loss(_batch(5.0, -5.0))[0].item() == pytest.approx(2 * 0.1053605, rel=1e-5)
    pu = DWBCLoss(loss.actor_network, loss.discriminator_network, pu_learning=True, eta=0.5)
    pu.discriminator_network_params.update_(loss.discriminator_network_params)
    pu.actor_network_params.update_(loss.actor_network_params)
    # PU: eta (-log d + log(1 - d)) on expert rows = 0 at d = 0.5, so only -log(1 - 0.5) of the others remains
    assert pu.discriminator_loss(_batch(0.0, 0.0))[0].item() == pytest.approx(0.6931472, rel=1e-6)


def test_short_run_separates_exp_from_col_rows(tmp_path, data):
    # the discriminator stepped at every update, both Adams at 3e-4 (DWBC's defaults: every 100, 1e-4)
    cfg = TrainConfig(method="dwbc", run_dir=str(tmp_path / "d"), steps=200, progress=False, steps_per_epoch=100,
                      checkpoint_every=2, log_every=100, hidden=(32, 32), batch_size=64, dwbc_discriminator_every=1,
                      dwbc_discriminator_lr=3e-4, dwbc_actor_lr=3e-4)  # fmt: skip
    res = train(cfg, data)
    run = Run(cfg, data, torch.device("cpu"))
    run.load_state_dict(torch.load(tmp_path / "d" / "checkpoints" / "ckpt_00000200.pt", weights_only=True), "ckpt")
    with torch.no_grad():
        d_exp = run.loss.discriminator(run.prep(run.probes["exp"].clone())).mean().item()
        d_col = run.loss.discriminator(run.prep(run.probes["col"].clone())).mean().item()
    assert d_exp > 0.7 and d_col < 0.3  # clip range [0.1, 0.9]; measured after 200 updates: 0.80 and 0.24
    assert res.history[-1]["loss_discriminator"] < res.history[0]["loss_discriminator"]
    assert res.history[-1]["col_rows"] == 32.0  # exactly half of every batch from D_col
    assert res.history[-1]["d_exp"] == d_exp and res.history[-1]["d_col"] == d_col  # logged probe diagnostics
    assert 0.5 < res.history[-1]["w0_col"] <= 1.0  # most D_col rows are not imitated


@pytest.mark.parametrize("fused", [False, True])
def test_kill_and_resume_equals_uninterrupted(tmp_path, data, fused):
    # the discriminator steps at multiples of 3: the resumed run (from step 40) must count from the checkpoint
    sd_a, sd_b, a, b, cfg_b = kill_and_resume(tmp_path, data, method="dwbc", steps=60, seed=3, fused=fused,
                                              dwbc_discriminator_every=3, **TINY)  # fmt: skip
    assert b.resumed_from == 40 and b.step == 60
    assert sd_a["loss"].keys() == sd_b["loss"].keys()
    assert any(k.startswith("discriminator_network_params") for k in sd_a["loss"])
    assert all(torch.equal(sd_a["loss"][k], sd_b["loss"][k]) for k in sd_a["loss"])
    assert sd_a["optim"].keys() == {"discriminator", "actor"}
    assert [r["loss_actor"] for r in a.history[4:]] == [r["loss_actor"] for r in b.history]
    with pytest.raises(ValueError, match="fused"):
        train(dataclasses.replace(cfg_b, fused=not fused, steps=80), data)


def test_a_stack_of_seeds_resumes_and_matches_single_fused_runs(tmp_path, data):
    """train_seeds(vectorized=True): K DWBC runs in one fused stack (StackedDWBC), killed and resumed."""
    cfg = TrainConfig(method="dwbc", steps=40, run_dir=str(tmp_path / "v"), dwbc_discriminator_every=3, **TINY)
    calls = []

    def kill(step, losses):
        calls.append(losses["loss_actor"].shape)
        if step == 27:
            raise KillAt()

    with pytest.raises(KillAt):
        train_seeds(cfg, [0, 1], data, vectorized=True, callback=kill)
    assert calls[0] == torch.Size([2])
    res = train_seeds(cfg, [0, 1], data, vectorized=True)
    assert [r.resumed_from for r in res] == [20, 20] and [r.step for r in res] == [40, 40]
    for s, r in zip((0, 1), res):  # each seed of the stack reaches what a fused run of it alone reaches
        alone = train(dataclasses.replace(cfg, seed=s, fused=True, run_dir=str(tmp_path / f"s{s}")), data)
        sa = torch.load(r.actor_path, weights_only=True)["state_dict"]
        sb = torch.load(alone.actor_path, weights_only=True)["state_dict"]
        assert max((sa[k] - sb[k]).abs().max().item() for k in sa) < 1e-4


def test_learning_rates_are_dwbcs_own(data):
    run = Run(TrainConfig(method="dwbc", **TINY), data, torch.device("cpu"))  # DWBC's defaults, not lr = 3e-4
    assert run.optim["discriminator"].param_groups[0]["lr"] == 1e-4 and run.optim["actor"].param_groups[0]["lr"] == 1e-4
    run = Run(TrainConfig(method="dwbc", dwbc_discriminator_lr=1e-3, dwbc_actor_lr=2e-4, **TINY), data,
              torch.device("cpu"))  # fmt: skip
    assert run.optim["discriminator"].param_groups[0]["lr"] == 1e-3 and run.optim["actor"].param_groups[0]["lr"] == 2e-4
    assert run.actor_rb is None  # the actor reuses the balanced critic batch


def test_defaults_are_the_released_codes():
    cfg = TrainConfig(method="dwbc")
    loss = DWBCLoss(make_actor(6, [0.0, -1.5708], [0.5, 1.5708]), _constructed_loss().discriminator_network)
    assert (cfg.dwbc_alpha, cfg.dwbc_eta, cfg.dwbc_discriminator_every) == (7.5, 0.5, 100)
    assert (loss.alpha, loss.eta, loss.pu_learning) == (7.5, 0.5, False)
    assert (cfg.dwbc_actor_lr, cfg.dwbc_discriminator_lr, cfg.dwbc_pu_learning) == (1e-4, 1e-4, False)


def test_log_pi_reaches_the_discriminator_clipped_and_scaled():
    # two action dimensions: log pi clipped to [-40, 20], then (log pi + 40) / 60
    x = torch.tensor([-1000.0, -40.0, -10.0, 0.0, 20.0, 50.0])
    assert scaled_log_pi(x, 2).tolist() == pytest.approx([0.0, 0.0, 0.5, 40 / 60, 1.0, 1.0])
    loss = _constructed_loss()
    with torch.no_grad():  # a discriminator reading only its log-pi input: d = clip(sigmoid(scaled log pi))
        for k, p in loss.discriminator_network_params.flatten_keys().items():
            p.zero_()
            if k.endswith("weight"):
                p[0, -1] = 1.0
    td = _batch(0.0, 0.0)
    d = loss.discriminator(td, log_pi=torch.full((16,), -10.0))
    assert d.tolist() == pytest.approx([torch.sigmoid(torch.tensor(0.5)).item()] * 16)
    d = loss.discriminator(td, log_pi=torch.full((16,), 1e6))  # a huge log pi is read as 1, not 1e6
    assert d.tolist() == pytest.approx([torch.sigmoid(torch.tensor(1.0)).item()] * 16)


@pytest.mark.parametrize("fused", [False, True])
def test_the_discriminator_steps_once_every_n_updates_and_the_policy_every_update(tmp_path, data, fused):
    cfg = TrainConfig(method="dwbc", steps=10, run_dir=str(tmp_path / "r"), fused=fused, dwbc_discriminator_every=4,
                      **dict(TINY, checkpoint_every=1))  # fmt: skip
    res = train(cfg, data)
    ckpt = torch.load(res.run_dir / "checkpoints" / "ckpt_00000010.pt", weights_only=True)
    if fused:  # the stacked Adam state: one step counter per optimiser
        disc_steps, actor_steps = ({float(ckpt["fused"]["optim"][n]["step"])} for n in ("discriminator", "actor"))
    else:  # torch.optim.Adam: one counter per parameter
        disc_steps, actor_steps = ({float(s["step"]) for s in ckpt["optim"][n]["state"].values()}
                                   for n in ("discriminator", "actor"))  # fmt: skip
    assert disc_steps == {2.0} and actor_steps == {10.0}  # at updates 4 and 8; the policy at all 10


def test_bad_input_one_line_errors(data):
    loss = _constructed_loss()
    with pytest.raises(KeyError) as err:
        loss.actor_loss(_batch(0.0, 0.0).exclude("is_exp"))
    assert "set_keys(expert=" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="alpha"):
        DWBCLoss(loss.actor_network, loss.discriminator_network, alpha=0.0)
    with pytest.raises(ValueError, match="dwbc_eta"):
        TrainConfig(method="dwbc", dwbc_eta=-1.0).validate()
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="dwbc_discriminator_every") as err:
            TrainConfig(method="dwbc", dwbc_discriminator_every=bad).validate()
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="D_col is empty"):
        Run(TrainConfig(method="dwbc", **TINY), {"exp": data["exp"]}, torch.device("cpu"))
