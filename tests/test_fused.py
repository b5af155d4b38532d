"""Fused and vectorised updates: equal to the reference update on the same batches, K stacked runs equal
K separate runs, sampler ratio semantics, bf16 tracking float32, fused training runs (resume, NaN)."""

import dataclasses
import math
import warnings

import pytest
import torch

from fanav_trl.learn import fused
from fanav_trl.learn.fused import FusedData, StackedIQL, StackedSampler, check_precision, stack_batches
from fanav_trl.learn.methods import METHODS
from fanav_trl.learn.training import Run, TrainConfig, synthetic_rows, train, train_seeds, train_stack

torch.set_num_threads(1)

# DWBC's discriminator steps at every update here (default: every 100); fused-vs-reference: every 2
SMALL = dict(hidden=(32, 32), batch_size=32, ratio=0.1, progress=False, dwbc_discriminator_every=1)
TINY = dict(SMALL, steps_per_epoch=10, checkpoint_every=2, log_every=10)


@pytest.fixture(scope="module")
def data():
    return {
        "exp": synthetic_rows(120, "exp", seed=0),
        "col": synthetic_rows(30, "col", seed=1, first_episode=1000),
    }


def _params(run) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in run.loss.state_dict().items()}


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max((a[k] - b[k]).abs().max().item() for k in a)


def _reference_step(run, mix, act, step: int = 1):
    """The reference Algorithm-1 step of training.ReferenceEngine on given (prepared) batches; a phase
    with ``phase_every`` N steps its optimiser only when ``step`` is a multiple of N."""
    loss, opt = run.loss, run.optim
    out = {}
    if mix is not None:
        for name in run.spec.phases:
            lo, _ = getattr(loss, f"{name}_loss")(mix)
            if run.spec.steps_phase(name, run.cfg, step):
                opt[name].zero_grad(set_to_none=True)
                lo.backward()
                opt[name].step()
            out[f"loss_{name}"] = lo.item()
        if run.updater is not None:
            run.updater.step()
    la, _ = loss.actor_loss(act if act is not None else mix)
    opt["actor"].zero_grad(set_to_none=True)
    la.backward()
    opt["actor"].step()
    out["loss_actor"] = la.item()
    return out


@pytest.mark.parametrize(
    ("method", "actor_batch"),
    [
        ("iql_ca", "separate"), ("iql_ca", "shared"), ("iql_dm", "separate"), ("bc", "separate"),
        ("fisor", "separate"), ("fisor", "shared"), ("dwbc", "separate"),
    ],
)  # fmt: skip
def test_fused_equals_reference_update_on_the_same_batches(data, method, actor_batch):
    small = dict(SMALL, dwbc_discriminator_every=2)  # DWBC's discriminator steps at steps 2 and 4 only
    cfg = TrainConfig(method=method, actor_batch=actor_batch, reward_scale=0.5, **small)
    ref = Run(cfg, data, torch.device("cpu"))
    eng = StackedIQL.from_runs([ref])  # same initial parameters as the reference run
    store = FusedData.from_run(ref)
    fused_run = Run(cfg, data, torch.device("cpu"))  # holds the fused parameters after write_back
    lo, hi = cfg.action_low, cfg.action_high
    for step in range(1, 5):
        mix = ref.prep(ref.critic_rb.sample()) if ref.critic_rb is not None else None
        act = ref.prep(ref.actor_rb.sample()) if ref.actor_rb is not None else None
        if mix is not None and actor_batch == "shared":
            assert (~mix["is_exp"]).sum() > 0  # the masked mixed batch really holds col rows
        want = _reference_step(ref, mix, act, step)
        got = eng.step(
            None if mix is None else store.from_tensordict(mix, low=lo, high=hi),
            None if act is None else store.from_tensordict(act, low=lo, high=hi),
        )
        for k, v in want.items():
            assert float(got[k][0]) == pytest.approx(v, rel=1e-5, abs=1e-6), (step, k)
        eng.write_back(0, fused_run.loss)
        if step in (1, 4):  # the same parameters (online, target Q) after one and after a few steps
            assert _max_diff(_params(ref), _params(fused_run)) < 2e-6
    if METHODS[method].has_critic:
        assert any("target_qvalue" in k for k in _params(fused_run))
    if method == "fisor":  # the target Q_h is compared too
        assert any("target_feasibility_qvalue" in k for k in _params(fused_run))
    # the TorchRL actor of the run reads the written-back parameters
    sd = fused_run.actor.state_dict()
    assert any(torch.equal(v, fused_run.loss.actor_network_params.flatten_keys()[k]) for k, v in sd.items())


def test_log_prob_is_torchrl_tanh_normal(data):
    cfg = TrainConfig(method="bc", **SMALL)
    run = Run(cfg, data, torch.device("cpu"))
    batch = run.prep(run.actor_rb.sample())
    store = FusedData.from_run(run)
    b = store.from_tensordict(batch, low=cfg.action_low, high=cfg.action_high)
    eng = StackedIQL.from_runs([run])
    _, neg_logp_mean, _ = eng._actor_phase(eng.actor, None, b.sa, b.obs, b.u, b.logdet, b.is_exp, None)
    with torch.no_grad():
        dist = run.actor.get_dist(batch.select("observation"))
        want = -dist.log_prob(batch["action"]).mean()
    assert neg_logp_mean.item() == pytest.approx(want.item(), rel=1e-6)


def test_vectorised_stack_equals_separate_runs(data):
    """One update of 3 stacked runs (3 methods, 3 seeds) == 3 single-run updates on the same batches."""
    cfgs = [
        TrainConfig(method="iql_ca", seed=0, **SMALL),
        TrainConfig(method="iql_so", seed=1, **SMALL),
        TrainConfig(method="iql_dm", seed=2, **SMALL),
    ]
    runs = [Run(c, data, torch.device("cpu")) for c in cfgs]
    stack = StackedIQL.from_runs(runs)
    singles = [StackedIQL.from_runs([r]) for r in runs]
    store = FusedData.from_run(runs[0])
    sampler = StackedSampler.from_runs(runs, store)
    for _ in range(3):
        mix, act = sampler.sample()
        out = stack.step(mix, act)
        for k, eng in enumerate(singles):
            one = eng.step(stack_batches([_slice(mix, k)]), stack_batches([_slice(act, k)]))
            for name in ("loss_value", "loss_qvalue", "loss_actor"):
                assert one[name][0].item() == pytest.approx(out[name][k].item(), rel=1e-5, abs=1e-6)
    for k, eng in enumerate(singles):
        a, b = Run(cfgs[k], data, torch.device("cpu")), Run(cfgs[k], data, torch.device("cpu"))
        stack.write_back(k, a.loss)
        eng.write_back(0, b.loss)
        assert _max_diff(_params(a), _params(b)) < 1e-6
        # per-run optimizer state is the slice of the stacked one
        sa, sb = stack.state_dict(k), eng.state_dict(0)
        assert all(
            torch.allclose(x, y, atol=1e-9) for x, y in zip(sa["qvalue"]["exp_avg"], sb["qvalue"]["exp_avg"])
        )
    # the three runs saw different data and drifted apart
    assert not torch.equal(stack.actor[0][0], stack.actor[0][1])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_compiled_step_equals_eager_step(data, precision, monkeypatch):
    """torch.compile of the hand-written phases (bias add fused with ReLU) == the eager phases."""
    if precision == "bf16" and not fused.bf16_supported("cpu")[0]:
        # training refuses bf16 without native support (tested below); torch still computes it, more
        # slowly, with the same roundings, so the compiled-vs-eager check runs on every CPU
        monkeypatch.setattr("fanav_trl.learn.fused.engine.check_precision",
                            lambda p, d: torch.bfloat16 if p == "bf16" else None)
    small = dict(SMALL, hidden=(64, 64))  # 64-wide hidden layers run in bf16 (layer_dtypes)
    cfgs = [TrainConfig(method=m, seed=s, **small) for s, m in enumerate(("iql_ca", "iql_dm"))]
    eager, compiled = (
        StackedIQL.from_runs([Run(c, data, torch.device("cpu")) for c in cfgs], precision=precision, compile=c)
        for c in (False, True)
    )
    runs = [Run(c, data, torch.device("cpu")) for c in cfgs]
    sampler = StackedSampler.from_runs(runs, FusedData.from_run(runs[0]))
    # fp32: same math up to operation order; bf16: the compiled bias add is float32, the eager one bf16
    tol = dict(rel=1e-5, abs=1e-6) if precision == "fp32" else dict(rel=2e-2, abs=2e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a compile failure (eager fallback) would fail the test
        for _ in range(4):
            mix, act = sampler.sample()
            a, b = eager.step(mix, act), compiled.step(mix, act)
            for name in ("loss_value", "loss_qvalue", "loss_actor"):
                assert b[name].tolist() == pytest.approx(a[name].tolist(), **tol), name
    assert compiled.compiled
    if precision == "fp32":
        worst = max((x - y).abs().max().item() for x, y in zip(eager.q + eager.actor, compiled.q + compiled.actor))
        assert worst < 1e-6, worst
    # the gradients themselves, on the same parameters and batch (Adam's first steps are ~lr * sign(g),
    # so bf16 parameters can differ by a few lr where a gradient is near zero; the gradients cannot):
    # fp32 compiled == eager; bf16 compiled is as close to the fp32 gradient as bf16 eager is
    # (measured: 0.1-6.7% from fp32 for both, on these tiny freshly initialised nets)
    f32 = eager if precision == "fp32" else StackedIQL.from_runs(runs, precision="fp32")
    mix, act = sampler.sample()
    both = torch.cat([mix.next_obs, act.obs], 1)
    mask = act.is_exp | ~f32.mask_by_exp
    v_act = f32._qvalue_phase(f32.value, f32.q, mix.sa, both, mix.reward, mix.not_term)[1]
    args = {
        "value": (f32.value, f32.q_target, mix.sa, mix.obs),
        "qvalue": (f32.value, f32.q, mix.sa, both, mix.reward, mix.not_term),
        "actor": (f32.actor, f32.q_target, act.sa, act.obs, act.u, act.logdet, mask, v_act),
    }
    for name, a in args.items():
        g32, ge, gc = (e._phases[name](*a)[-1] for e in (f32, eager, compiled))
        for x, y, z in zip(g32, ge, gc):
            err_e, err_c = ((x - y).norm() / x.norm()).item(), ((x - z).norm() / x.norm()).item()
            if precision == "fp32":
                assert err_c < 1e-5, (name, x.shape, err_c)
            else:
                assert err_c < 1.5 * err_e + 2e-3, (name, x.shape, err_c, err_e)


@pytest.mark.parametrize("method", ["fisor", "dwbc"])
def test_vectorised_peer_stack_equals_separate_runs(data, method):
    """Two stacked FISOR-style / DWBC runs == the two single-run updates on the same batches."""
    cfgs = [TrainConfig(method=method, seed=s, **SMALL) for s in (0, 1)]
    runs = [Run(c, data, torch.device("cpu")) for c in cfgs]
    stack = StackedIQL.from_runs(runs)
    singles = [StackedIQL.from_runs([r]) for r in runs]
    sampler = StackedSampler.from_runs(runs, FusedData.from_run(runs[0]))
    for _ in range(3):
        mix, act = sampler.sample()
        out = stack.step(mix, act)
        for k, eng in enumerate(singles):
            one = eng.step(stack_batches([_slice(mix, k)]), None if act is None else stack_batches([_slice(act, k)]))
            for name in one:
                assert one[name][0].item() == pytest.approx(out[name][k].item(), rel=1e-5, abs=1e-6), name
    for k, eng in enumerate(singles):
        a, b = Run(cfgs[k], data, torch.device("cpu")), Run(cfgs[k], data, torch.device("cpu"))
        stack.write_back(k, a.loss)
        eng.write_back(0, b.loss)
        assert _max_diff(_params(a), _params(b)) < 1e-6
        for name in set(stack.opt) - {"actor"}:  # the method's own optimizers: run k's slice of the stacked state
            sa, sb = stack.state_dict(k)[name], eng.state_dict(0)[name]
            assert all(torch.allclose(x, y, atol=1e-9) for x, y in zip(sa["exp_avg_sq"], sb["exp_avg_sq"])), name


def test_dwbc_clip_and_pu_learning_equal_the_reference():
    """DWBC with the positive-unlabeled loss and a discriminator pushed to its clip bound on some rows:
    the fused gradients (zero where the clip holds) == autograd through DWBCLoss."""
    data = {"exp": synthetic_rows(120, "exp", seed=0), "col": synthetic_rows(30, "col", seed=1, first_episode=1000)}
    cfg = TrainConfig(method="dwbc", dwbc_pu_learning=True, **SMALL)
    ref = Run(cfg, data, torch.device("cpu"))
    with torch.no_grad():  # the logit's bias near the upper clip: sigmoid(2.2) = 0.900, the rows spread around it
        ref.loss.discriminator_network_params.flatten_keys()["module.4.bias"].fill_(2.2)
    eng = StackedIQL.from_runs([ref])
    store = FusedData.from_run(ref)
    fused_run = Run(cfg, data, torch.device("cpu"))
    lo, hi = cfg.action_low, cfg.action_high
    clipped = []
    for step in range(1, 5):
        mix = ref.prep(ref.critic_rb.sample())
        b = store.from_tensordict(mix, low=lo, high=hi)
        with torch.no_grad():
            sig, _, _ = eng._discriminate(eng.disc, b.sa, eng._log_prob(eng.actor, b.obs, b.u, b.logdet, keep=False)[0])
        clipped.append(float((sig > 0.9).float().mean()))
        want = _reference_step(ref, mix, None, step)
        got = eng.step(b, None)
        for k, v in want.items():
            assert float(got[k][0]) == pytest.approx(v, rel=1e-5, abs=1e-6), k
    eng.write_back(0, fused_run.loss)
    assert _max_diff(_params(ref), _params(fused_run)) < 2e-6
    assert min(clipped) > 0.0 and min(clipped) < 1.0, clipped  # rows on both sides of the clip, in later steps


@pytest.mark.parametrize("method", ["fisor", "dwbc"])
def test_compiled_peer_phase_sets_equal_eager(data, method):
    """torch.compile of the FISOR-style and DWBC phases == their eager phases (fp32; the full preset compiles)."""
    # DWBC's discriminator steps at updates 2 and 4: both its phase pairs run compiled
    small = dict(SMALL, hidden=(64, 64), dwbc_discriminator_every=2)
    cfgs = [TrainConfig(method=method, seed=s, **small) for s in (0, 1)]
    eager, compiled = (
        StackedIQL.from_runs([Run(c, data, torch.device("cpu")) for c in cfgs], compile=c) for c in (False, True)
    )
    assert type(eager).__name__ == {"fisor": "StackedFISOR", "dwbc": "StackedDWBC"}[method]
    runs = [Run(c, data, torch.device("cpu")) for c in cfgs]
    sampler = StackedSampler.from_runs(runs, FusedData.from_run(runs[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a compile failure (eager fallback) would fail the test
        for _ in range(4):
            mix, act = sampler.sample()
            a, b = eager.step(mix, act), compiled.step(mix, act)
            assert set(a) == set(b)
            for name in a:
                assert b[name].tolist() == pytest.approx(a[name].tolist(), rel=1e-5, abs=1e-6), name
    assert compiled.compiled
    worst = max((x - y).abs().max().item() for x, y in zip(eager.actor, compiled.actor))
    assert worst < 1e-6, worst


def test_fisor_update_needs_the_cost_column(data):
    cfg = TrainConfig(method="fisor", **SMALL)
    run = Run(cfg, data, torch.device("cpu"))
    eng = StackedIQL.from_runs([run])
    no_cost = {"exp": data["exp"].exclude(("next", "collision")), "col": data["col"].exclude(("next", "collision"))}
    with pytest.raises(ValueError, match="collision"):  # a run refuses such rows up front
        Run(cfg, no_cost, torch.device("cpu"))
    store = FusedData(no_cost["exp"], no_cost["col"], low=cfg.action_low, high=cfg.action_high, a_lo=run.a_lo,
                      a_hi=run.a_hi)  # fmt: skip
    assert not store.has_cost and FusedData.from_run(run).has_cost
    with pytest.raises(ValueError, match="collision") as err:
        FusedData(no_cost["exp"], no_cost["col"], low=cfg.action_low, high=cfg.action_high, a_lo=run.a_lo,
                  a_hi=run.a_hi, with_cost=True)  # fmt: skip
    assert "\n" not in str(err.value)
    # the other phase sets keep their row layout: obs | action | u | logdet | next obs | reward | 1 - terminated
    iql = Run(TrainConfig(method="iql_ca", **SMALL), data, torch.device("cpu"))
    assert FusedData.from_run(iql).rows.shape[1] == 2 * iql.obs_dim + 2 * 2 + 3
    assert FusedData.from_run(run).rows.shape[1] == 2 * iql.obs_dim + 2 * 2 + 4
    mix, act = StackedSampler.from_runs([run], store).sample()
    with pytest.raises(ValueError, match="cost column") as err:
        eng.step(mix, act)
    assert "\n" not in str(err.value)


def _slice(b, k):
    return fused.Batch(
        **{f: None if getattr(b, f) is None else getattr(b, f)[k : k + 1] for f in fused.Batch.__dataclass_fields__}
    )


def test_sampler_ratio_semantics():
    """10,000 batches: col count floor/ceil(rho B) with mean rho B within 1%; is_exp matches the source."""
    n_exp, n_col = 900, 100
    exp, col = (
        synthetic_rows(n_exp // 10, "exp", obs_dim=3, length=10),
        synthetic_rows(10, "col", obs_dim=3, length=10),
    )
    store = FusedData(
        exp, col, low=(0.0, -math.pi / 2), high=(0.5, math.pi / 2), a_lo=(0, -1.5), a_hi=(0.5, 1.5)
    )
    natural = n_col / (n_exp + n_col)
    sampler = StackedSampler(store, [0.015, natural, 0.0], [0.0, natural, 0.0], 256, seeds=[1, 2, 3])
    counts = []
    for _ in range(10_000):
        mix, act = sampler.sample()
        counts.append(sampler.last_col_count.clone())
    counts = torch.stack(counts)
    c0 = counts[:, 0]
    assert set(c0.unique().tolist()) == {3.0, 4.0} and c0.mean().item() == pytest.approx(3.84, rel=0.01)
    assert set(counts[:, 1].unique().tolist()) == {25.0, 26.0}
    assert counts[:, 1].mean().item() == pytest.approx(25.6, rel=0.01)
    assert counts[:, 2].max().item() == 0.0
    # rows of the last batch: is_exp true exactly for rows from D_exp (its first n_exp storage rows)
    from_exp = mix.obs[..., 1] > 0  # synthetic cluster tag: +1 exp, -1 col
    assert torch.equal(from_exp, mix.is_exp)
    assert bool(act.is_exp[0].all()) and not bool(act.is_exp[1].all())
    # nearest rounding gives exactly round(rho B)
    near = StackedSampler(store, [0.015], [0.0], 256, seeds=[5], rounding="nearest")
    near.sample()
    assert near.last_col_count.tolist() == [4.0]


def _short_run(data, precision, steps=300):
    cfg = TrainConfig(method="iql_ca", hidden=(64, 64), batch_size=64, ratio=0.1, seed=4, progress=False)
    run = Run(cfg, data, torch.device("cpu"))
    eng = StackedIQL.from_runs([run], precision=precision)
    sampler = StackedSampler.from_runs([run], FusedData.from_run(run))
    hist = []
    for _ in range(steps):
        hist.append({k: v[0].item() for k, v in eng.step(*sampler.sample()).items()})
    eng.write_back(0, run.loss)
    from fanav_trl.learn.training import diagnostics

    return hist, diagnostics(run)


def test_bf16_tracks_fp32_or_refuses_clearly(data, monkeypatch):
    ok, _ = fused.bf16_supported("cpu")
    if ok:
        h32, d32 = _short_run(data, "fp32")
        h16, d16 = _short_run(data, "bf16")
        for name in ("loss_value", "loss_qvalue", "loss_actor"):
            m32 = sum(r[name] for r in h32[-50:]) / 50
            m16 = sum(r[name] for r in h16[-50:]) / 50
            # last-50-step mean losses within 3% (measured: 0.01-0.7%; bf16 keeps ~3 significant digits)
            assert m16 == pytest.approx(m32, rel=0.03, abs=1e-4), name
        # final V (exp, col, pre-crash states) and target Q on crashes within 0.05 (measured < 0.002)
        for name in ("v_exp", "v_col", "v_precrash", "q_crash"):
            assert abs(d16[name] - d32[name]) < 0.05, (name, d16[name], d32[name])
        # both learn: V ranks collision states below success states
        assert d32["v_col"] < d32["v_exp"] - 0.5 and d16["v_col"] < d16["v_exp"] - 0.5
    else:
        with pytest.raises(RuntimeError, match="precision='fp32'"):
            check_precision("bf16", "cpu")
    # a CPU without bf16 gets a one-line error naming the fix
    monkeypatch.setattr(fused.platform, "cpu_flags", lambda: {"avx2"})
    with pytest.raises(RuntimeError) as err:
        check_precision("bf16", "cpu")
    assert "fp32" in str(err.value) and "avx512_bf16" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="precision"):
        check_precision("fp16", "cpu")


def test_denormal_adam_moments_are_zeroed_every_100_steps(data):
    """Moments below float32's smallest normal (x86 computes them ~100x slower) become 0, every 100 steps."""
    run = Run(TrainConfig(method="iql_ca", **SMALL), data, torch.device("cpu"))
    eng = StackedIQL.from_runs([run])
    sampler = StackedSampler.from_runs([run], FusedData.from_run(run))
    eng.step(*sampler.sample())  # creates the Adam state
    tiny = torch.finfo(torch.float32).tiny
    st = eng.opt["qvalue"].state[eng.q[2]]
    m, v = st["exp_avg"].view(-1), st["exp_avg_sq"].view(-1)
    m[:4] = torch.tensor([1e-40, -3e-39, 2 * tiny, -0.5])
    v[0] = 1e-42
    before = m[4:].clone()
    eng.flush_denormal_moments()
    assert m[:4].tolist() == [0.0, 0.0, pytest.approx(2 * tiny), -0.5] and v[0] == 0
    assert torch.equal(m[4:], before)  # everything else untouched
    calls = []
    eng.flush_denormal_moments = lambda: calls.append(int(eng.step_count))
    eng.step_count.fill_(98)
    for _ in range(4):  # steps 99..102
        eng.step(*sampler.sample())
    assert calls == [100] == [fused.DENORMAL_FLUSH_EVERY]


class _Kill(Exception):
    pass


_FAULTS = """
import resource, sys, torch
from fanav_trl.learn.fused import retain_freed_memory
if sys.argv[1] == "1":
    assert retain_freed_memory()
def once():  # what a step does: allocate, fill and free a few MB-sized tensors
    ts = [torch.ones(2**21) for _ in range(4)]  # 4 x 8 MiB
    del ts
once()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    once()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


@pytest.mark.skipif(__import__("platform").libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_retained_memory_stops_per_step_page_faults():
    """20 rounds of 4 x 8 MiB tensors (8192 pages of 4 KiB per round): after retain_freed_memory()
    the rounds reuse the freed blocks, so all 20 together fault in fewer pages than one round needs.
    (With glibc's defaults the count varies from run to run with where the blocks land: 10k-163k
    here, the upper figure being every page of every round; so only the retained side is asserted.)"""
    import subprocess
    import sys

    def faults(flag):  # "0" leaves glibc's defaults (kept for running by hand)
        out = subprocess.run([sys.executable, "-c", _FAULTS, flag], capture_output=True, text=True, check=True)
        return int(out.stdout.split()[-1])

    pages_per_round = 4 * (8 << 20) // 4096
    assert faults("1") < pages_per_round


def test_fused_run_kill_and_resume_equals_uninterrupted(tmp_path, data):
    base = dict(method="iql_ca", steps=60, seed=3, fused=True, **TINY)
    a = train(TrainConfig(run_dir=str(tmp_path / "a"), **base), data)
    cfg_b = TrainConfig(run_dir=str(tmp_path / "b"), **base)

    def kill(step, _):
        if step == 47:
            raise _Kill()

    with pytest.raises(_Kill):
        train(cfg_b, data, callback=kill)
    b = train(cfg_b, data)
    assert b.resumed_from == 40 and b.step == 60
    sd_a = torch.load(tmp_path / "a" / "checkpoints" / "ckpt_00000060.pt", weights_only=True)
    sd_b = torch.load(tmp_path / "b" / "checkpoints" / "ckpt_00000060.pt", weights_only=True)
    assert all(torch.equal(sd_a["loss"][k], sd_b["loss"][k]) for k in sd_a["loss"])
    assert [r["step"] for r in a.history] == [10.0, 20.0, 30.0, 40.0, 50.0, 60.0]
    # the unfused path refuses this run folder (another sampling stream)
    with pytest.raises(ValueError, match="fused"):
        train(dataclasses.replace(cfg_b, fused=False, steps=80), data)


def test_vectorised_seeds_resume_and_match_single_fused_runs(tmp_path, data):
    cfg = TrainConfig(method="iql_ca", steps=40, run_dir=str(tmp_path / "v"), **TINY)
    calls = []

    def kill(step, losses):
        calls.append(losses["loss_actor"].shape)
        if step == 27:
            raise _Kill()

    with pytest.raises(_Kill):
        train_seeds(cfg, [0, 1, 2], data, vectorized=True, callback=kill)
    assert calls[0] == torch.Size([3])
    res = train_seeds(cfg, [0, 1, 2], data, vectorized=True)
    assert [r.resumed_from for r in res] == [20, 20, 20] and [r.step for r in res] == [40, 40, 40]
    # seed 1 of the stack reaches (to float tolerance) what a fused single run of seed 1 reaches
    single = train(dataclasses.replace(cfg, seed=1, run_dir=str(tmp_path / "s1"), fused=True), data)
    sa = torch.load(res[1].actor_path, weights_only=True)["state_dict"]
    sb = torch.load(single.actor_path, weights_only=True)["state_dict"]
    assert max((sa[k] - sb[k]).abs().max().item() for k in sa) < 1e-4
    s0 = torch.load(res[0].actor_path, weights_only=True)["state_dict"]
    assert not all(torch.equal(s0[k], sa[k]) for k in sa)


def test_stack_of_all_methods_and_refusals(tmp_path, data):
    methods = ("iql_ca", "iql_so", "iql_dm", "fisor", "dwbc", "bc")
    cfgs = [
        TrainConfig(method=m, seed=s, steps=20, run_dir=str(tmp_path / f"{m}_{s}"), **TINY)
        for m in methods
        for s in (0, 1)
    ]
    res = train_stack(cfgs, data)
    assert [r.step for r in res] == [20] * 12
    assert "loss_qvalue" not in res[-1].history[-1] and res[0].history[-1]["stack_size"] == 6.0
    assert res[2].history[-1]["col_rows"] == 0.0  # iql_so: D_exp only
    assert "loss_feasibility_value" in res[6].history[-1] and "loss_discriminator" in res[8].history[-1]
    # fisor and dwbc form stacks of their own (2 runs each); each member reaches what it reaches alone
    assert res[6].history[-1]["stack_size"] == res[8].history[-1]["stack_size"] == 2.0
    for i in (7, 9):
        alone = train(dataclasses.replace(cfgs[i], run_dir=str(tmp_path / f"alone_{i}"), fused=True), data)
        sa = torch.load(res[i].actor_path, weights_only=True)["state_dict"]
        sb = torch.load(alone.actor_path, weights_only=True)["state_dict"]
        assert max((sa[k] - sb[k]).abs().max().item() for k in sa) < 1e-4, cfgs[i].method
    runs = [Run(c, data, torch.device("cpu")) for c in cfgs[6:10]]
    with pytest.raises(ValueError, match="cannot share a stack") as err:  # fisor and dwbc runs in one stack
        StackedIQL.from_runs(runs)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="cannot build"):
        fused.StackedDWBC.from_runs(runs[:2])  # fisor runs through the DWBC engine
    with pytest.raises(ValueError) as err:
        train_stack([cfgs[0], dataclasses.replace(cfgs[1], lr=1e-3, run_dir=str(tmp_path / "x"))], data)
    assert "lr" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="same method, ratio and seed") as err:  # a lost seed: identical runs
        train_stack([cfgs[0], dataclasses.replace(cfgs[0], run_dir=str(tmp_path / "twin"))], data)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="bf16"):
        TrainConfig(precision="bf16", fused=False).validate()


def test_fused_non_finite_loss_names_the_first_bad_step(tmp_path, data):
    col = data["col"].clone()
    col["next", "reward"] = torch.full_like(col["next", "reward"], float("nan"))
    cfg = TrainConfig(method="iql_ca", run_dir=str(tmp_path / "n"), steps=30, fused=True, **TINY)
    with pytest.raises(FloatingPointError) as err:
        train(cfg, {"exp": data["exp"], "col": col})
    msg = str(err.value)
    assert "loss_qvalue" in msg and "step 1 " in msg and "none (no checkpoint" in msg and "\n" not in msg
