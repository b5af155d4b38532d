"""The method table: the paper's four methods and the two peers (FISOR-style, DWBC), their data sources,
a toy seventh method and the peers trained by both engines, refusals."""

import pytest
import torch
from torchrl.objectives import IQLLoss

from fanav_trl.learn.dwbc import DWBCLoss
from fanav_trl.learn.feasibility import FeasibilityIQLLoss
from fanav_trl.learn.fused import run_ratios
from fanav_trl.learn.losses import BCLoss, FailureAwareIQLLoss
from fanav_trl.learn.methods import METHODS, MethodSpec, register_method
from fanav_trl.learn.training import TrainConfig, synthetic_rows, train

torch.set_num_threads(1)

TINY = dict(hidden=(32, 32), batch_size=32, progress=False, steps_per_epoch=10, checkpoint_every=2, log_every=10)
# IQL with the critic at rho and the actor on the union at its natural share, every row imitated
TOY = MethodSpec("iql_mix_all", "IQL-MIX-ALL", IQLLoss, critic_data="mixed", actor_data="union")


@pytest.fixture(scope="module")
def data():
    return {
        "exp": synthetic_rows(120, "exp", seed=0),
        "col": synthetic_rows(30, "col", seed=1, first_episode=1000),
    }


def test_the_four_methods_as_the_paper_defines_them_and_the_two_peers():
    assert list(METHODS) == ["bc", "iql_dm", "iql_so", "iql_ca", "fisor", "dwbc"]
    assert [s.display for s in METHODS.values()] == ["BC", "IQL-DM", "IQL-SO", "IQL-CA", "FISOR-style", "DWBC"]
    n_exp, n_col = 960, 240
    natural = n_col / (n_exp + n_col)
    want = {"bc": (None, 0.0), "iql_dm": (natural, natural), "iql_so": (0.0, 0.0), "iql_ca": (0.015, 0.0),
            "fisor": (natural, natural), "dwbc": (0.5, None)}  # fmt: skip
    for m, shares in want.items():
        assert run_ratios(TrainConfig(method=m), n_exp, n_col) == shares, m
    assert run_ratios(TrainConfig(method="iql_ca", actor_batch="shared"), n_exp, n_col) == (0.015, None)
    assert METHODS["iql_ca"].loss is FailureAwareIQLLoss and METHODS["iql_ca"].actor_mask == "exp"
    assert METHODS["bc"].loss is BCLoss and not METHODS["bc"].has_critic
    assert [m for m, s in METHODS.items() if s.needs_collisions(0.015)] == ["iql_dm", "iql_ca", "fisor", "dwbc"]
    assert not METHODS["iql_ca"].needs_collisions(0.0)
    # what the engines read: the phases on the critic batch and the fused phase set (None: generic path)
    assert {m: (s.phases, s.fused) for m, s in METHODS.items()} == {
        "bc": ((), "bc"), "iql_dm": (("value", "qvalue"), "iql"), "iql_so": (("value", "qvalue"), "iql"),
        "iql_ca": (("value", "qvalue"), "iql"),
        "fisor": (("value", "qvalue", "feasibility_value", "feasibility_qvalue"), "fisor"),
        "dwbc": (("discriminator",), "dwbc"),
    }  # fmt: skip
    assert METHODS["fisor"].loss is FeasibilityIQLLoss and METHODS["fisor"].has_critic  # V, twin Q for diagnostics
    assert METHODS["dwbc"].loss is DWBCLoss and not METHODS["dwbc"].has_critic
    assert METHODS["dwbc"].phase_lr == {"discriminator": "dwbc_discriminator_lr", "actor": "dwbc_actor_lr"}
    assert METHODS["dwbc"].phase_every == {"discriminator": "dwbc_discriminator_every"}
    assert METHODS["iql_ca"].phase_every == {"value": None, "qvalue": None}


@pytest.mark.parametrize("fused", [False, True])
def test_a_registered_seventh_method_trains_with_both_engines(tmp_path, data, monkeypatch, fused):
    monkeypatch.setitem(METHODS, TOY.name, TOY)
    assert run_ratios(TrainConfig(method=TOY.name, ratio=0.25), 960, 240) == (0.25, 0.2)
    cfg = TrainConfig(method=TOY.name, ratio=0.25, fused=fused, run_dir=str(tmp_path / "toy"), steps=20, **TINY)
    res = train(cfg, data)
    assert res.step == 20 and len(res.history) == 2
    last = res.history[-1]
    assert {"loss_actor", "loss_qvalue", "loss_value", "v_exp", "v_col"} <= set(last)
    assert last["col_rows"] == 8.0  # exactly rho B = 0.25 * 32 collision rows in every critic batch
    assert all(torch.isfinite(torch.tensor(v)) for v in last.values())
    ckpt = torch.load(tmp_path / "toy" / "checkpoints" / "ckpt_00000020.pt", weights_only=True)
    assert ckpt["method"] == TOY.name and ("fused" in ckpt) == fused
    # it resumes like any method, and a run folder of it refuses another method
    assert train(cfg, data).resumed_from == 20
    with pytest.raises(ValueError, match="method"):
        train(TrainConfig(method="iql_dm", ratio=0.25, fused=fused, run_dir=cfg.run_dir, steps=20, **TINY), data)


def test_spec_refusals():
    with pytest.raises(ValueError, match="already registered"):
        register_method(MethodSpec("iql_ca", "X", IQLLoss, critic_data="exp"))
    # a loss that masks rows goes with actor_mask="exp" (both engines then mask the same rows)
    with pytest.raises(ValueError, match="actor_mask"):
        MethodSpec("x", "X", FailureAwareIQLLoss, critic_data="mixed")
    with pytest.raises(ValueError, match="actor_mask"):
        MethodSpec("x", "X", IQLLoss, critic_data="mixed", actor_mask="exp")
    with pytest.raises(ValueError, match="critic_data"):
        MethodSpec("x", "X", IQLLoss, critic_data="half")
    with pytest.raises(ValueError, match="critic phases"):
        MethodSpec("x", "X", IQLLoss, critic_data=None)
    with pytest.raises(ValueError, match="no critic phases"):
        MethodSpec("x", "X", BCLoss, critic_data="exp", actor_mask="exp")
    with pytest.raises(ValueError, match="update_phases and from_config"):
        MethodSpec("x", "X", torch.nn.Module, critic_data=None)
    with pytest.raises(ValueError, match="reuses the critic batch"):
        MethodSpec("x", "X", BCLoss, critic_data=None, actor_data="critic", actor_mask="exp")
    with pytest.raises(ValueError, match="method"):
        TrainConfig(method="cql").validate()


@pytest.mark.parametrize("method", ["fisor", "dwbc"])
def test_the_peer_methods_train_with_both_engines(tmp_path, data, method):
    """Both engines train the peer methods, log the same loss names and checkpoint the same networks (the
    fused phase sets equal the reference losses on the same batches: tests/test_fused.py)."""
    res = {}
    for fused in (False, True):
        cfg = TrainConfig(method=method, fused=fused, run_dir=str(tmp_path / f"{method}_{fused}"), steps=20, **TINY)
        res[fused] = train(cfg, data)
        last = res[fused].history[-1]
        assert res[fused].step == 20 and all(torch.isfinite(torch.tensor(v)) for v in last.values())
    # phase losses; collision rows per critic batch: fisor the union's natural share, 240 / 1200 of 32 = 6.4
    # (6 or 7 rows a batch), dwbc exactly half
    names, col_rows = {
        "fisor": ({"loss_value", "loss_qvalue", "loss_feasibility_value", "loss_feasibility_qvalue"}, (6.0, 7.0)),
        "dwbc": ({"loss_discriminator"}, (16.0, 16.0)),
    }[method]
    assert names | {"loss_actor", "col_rows"} <= set(res[True].history[-1])
    assert col_rows[0] <= res[True].history[-1]["col_rows"] <= col_rows[1]
    a = torch.load(tmp_path / f"{method}_False" / "checkpoints" / "ckpt_00000020.pt", weights_only=True)
    b = torch.load(tmp_path / f"{method}_True" / "checkpoints" / "ckpt_00000020.pt", weights_only=True)
    assert a["loss"].keys() == b["loss"].keys() and all(a["loss"][k].shape == b["loss"][k].shape for k in a["loss"])
    assert "fused" not in a and set(b["fused"]["optim"]) == {*names_to_phases(names), "actor"}
    # the fused engine's own sampling stream: other batches, so other parameters
    assert not all(torch.equal(a["loss"][k], b["loss"][k]) for k in a["loss"])


def names_to_phases(names: set[str]) -> set[str]:
    return {n.removeprefix("loss_") for n in names}
