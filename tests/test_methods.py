"""The method table: the four methods' data sources, a toy fifth method trained by both engines, refusals."""

import pytest
import torch
from torchrl.objectives import IQLLoss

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


def test_the_four_methods_as_the_paper_defines_them():
    assert list(METHODS) == ["bc", "iql_dm", "iql_so", "iql_ca"]
    assert [s.display for s in METHODS.values()] == ["BC", "IQL-DM", "IQL-SO", "IQL-CA"]
    n_exp, n_col = 960, 240
    natural = n_col / (n_exp + n_col)
    want = {"bc": (None, 0.0), "iql_dm": (natural, natural), "iql_so": (0.0, 0.0), "iql_ca": (0.015, 0.0)}
    for m, shares in want.items():
        assert run_ratios(TrainConfig(method=m), n_exp, n_col) == shares, m
    assert run_ratios(TrainConfig(method="iql_ca", actor_batch="shared"), n_exp, n_col) == (0.015, None)
    assert METHODS["iql_ca"].loss is FailureAwareIQLLoss and METHODS["iql_ca"].actor_mask == "exp"
    assert METHODS["bc"].loss is BCLoss and not METHODS["bc"].has_critic
    assert [m for m, s in METHODS.items() if s.needs_collisions(0.015)] == ["iql_dm", "iql_ca"]
    assert not METHODS["iql_ca"].needs_collisions(0.0)


@pytest.mark.parametrize("fused", [False, True])
def test_a_registered_fifth_method_trains_with_both_engines(tmp_path, data, monkeypatch, fused):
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
    with pytest.raises(ValueError, match="BCLoss"):
        MethodSpec("x", "X", IQLLoss, critic_data=None)
    with pytest.raises(ValueError, match="method"):
        TrainConfig(method="cql").validate()
