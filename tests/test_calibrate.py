"""Behaviour noise of the data policy (NoiseConfig / NoisyPolicy) and the noise-level calibration of
recipes/collect.py: the search on known curves, a small real calibration that must only ever use
NavEnv's random tasks, and the calibration file's use by a collection."""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from conftest import load_script
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

import fanav_trl.segments as segments_lib
from fanav_trl.demonstrator import NoiseConfig, NoisyPolicy
from fanav_trl.learn.models import make_actor

ROOT = Path(__file__).resolve().parents[1]
collect = load_script("recipes/collect.py", "collect_recipe")

LOW, HIGH = [0.0, -math.pi / 2], [0.5, math.pi / 2]
DEMO = ROOT / "results" / "demonstrator" / "demonstrator.pt"


@pytest.fixture
def tmp_path():
    d = Path(tempfile.mkdtemp(prefix="fanav_calib_"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _td(n, init=False):
    torch.manual_seed(0)
    return TensorDict({"observation": torch.rand(n, 40), "is_init": torch.full((n, 1), init)}, [n])


# ------------------------------------------------------------------------------------------------ noise
def test_noise_kinds_on_a_constant_policy():
    const = TensorDictModule(lambda o: torch.tensor([0.25, 0.0]).expand(o.shape[0], 2).clone(),
                             in_keys=["observation"], out_keys=["action"])
    n, T = 2000, 40
    # white Gaussian: per-step std as set, no correlation between steps
    pol = NoisyPolicy(const, NoiseConfig(kind="gaussian", std=(0.05, 0.2)), seed=1, low=LOW, high=HIGH)
    a = torch.stack([pol(_td(n, t == 0))["action"] for t in range(T)])  # [T, n, 2]
    e = a - torch.tensor([0.25, 0.0])
    assert e[..., 0].std().item() == pytest.approx(0.05, rel=0.03)
    assert e[..., 1].std().item() == pytest.approx(0.2, rel=0.03)
    assert abs(torch.corrcoef(torch.stack([e[:-1, :, 1].flatten(), e[1:, :, 1].flatten()]))[0, 1].item()) < 0.02
    # AR(1): the same stationary std, lag-1 correlation = noise_corr, restarted where is_init is True
    pol = NoisyPolicy(const, NoiseConfig(kind="correlated", std=(0.05, 0.2), corr=0.8), seed=1, low=LOW, high=HIGH)
    a = torch.stack([pol(_td(n, t == 0))["action"] for t in range(T)])
    e = a - torch.tensor([0.25, 0.0])
    assert e[..., 1].std().item() == pytest.approx(0.2, rel=0.05)
    rho = torch.corrcoef(torch.stack([e[:-1, :, 1].flatten(), e[1:, :, 1].flatten()]))[0, 1].item()
    assert rho == pytest.approx(0.8, abs=0.02)
    last = pol._ar.clone()
    pol(_td(n, True))  # a new episode everywhere: a fresh draw, independent of the last noise
    assert abs(torch.corrcoef(torch.stack([last[:, 1], pol._ar[:, 1]]))[0, 1].item()) < 0.1
    # a policy without a distribution cannot be sampled
    with pytest.raises(ValueError, match="kind='sample' needs an actor"):
        NoisyPolicy(const, NoiseConfig(kind="sample"), low=LOW, high=HIGH)
    with pytest.raises(ValueError, match="NoiseConfig.kind='pink'"):
        NoiseConfig(kind="pink")
    with pytest.raises(ValueError, match="scale must be >= 0"):
        NoiseConfig(kind="sample", scale=-1)


def test_sample_kind_draws_from_the_actors_tanh_normal():
    torch.manual_seed(0)
    actor = make_actor(40, LOW, HIGH, (32, 32))
    td = _td(4000)
    mean = NoisyPolicy(actor, NoiseConfig(kind="none"))(td.clone())["action"]
    zero = NoisyPolicy(actor, NoiseConfig(kind="sample", scale=0.0))(td.clone())["action"]
    assert (zero - mean).abs().max().item() < 1e-6  # scale 0: the mean (deterministic) action
    one = NoisyPolicy(actor, NoiseConfig(kind="sample", scale=1.0), seed=3)(td.clone())["action"]
    # scale 1: the actor's own distribution -- compare with TorchRL's sampling of the same TanhNormal
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.manual_seed(3)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        ref = actor(td.clone())["action"]
    for d in range(2):
        q = torch.tensor([0.1, 0.5, 0.9])
        assert torch.allclose(one[:, d].quantile(q), ref[:, d].quantile(q), atol=0.03 * (HIGH[d] - LOW[d]))
    half = NoisyPolicy(actor, NoiseConfig(kind="sample", scale=0.5), seed=3)(td.clone())["action"]
    spread = [(x - mean).abs().mean().item() for x in (half, one)]
    assert 0 < spread[0] < spread[1]
    assert (one >= torch.tensor(LOW)).all() and (one <= torch.tensor(HIGH)).all()


# ------------------------------------------------------------------------------------------------ search
def test_calibrate_noise_search_on_known_curves():
    calls = []

    def linear(f):  # share = 0.05 f: from f=1, doubling reaches 0.1 exactly at f=2
        calls.append(f)
        return {"collision_row_share": 0.05 * f, "episodes": 100}

    res = collect.calibrate_noise(linear, 0.1, start=1.0, points=5, log=lambda *_: None)
    assert calls == [1.0, 2.0] and res["factor"] == 2.0 and len(res["points"]) == 2

    def curve(f):  # share = 1 - exp(-f / 4): 0.1 at f = 4 ln(10/9) = 0.4214
        return {"collision_row_share": 1 - math.exp(-f / 4)}

    res = collect.calibrate_noise(curve, 0.1, start=4.0, points=6, log=lambda *_: None)
    fs = [p["factor"] for p in res["points"]]
    assert fs[:3] == [4.0, 2.0, 1.0] and len(fs) <= 6  # halve until bracketed, then interpolate
    assert abs(curve(res["factor"])["collision_row_share"] - 0.1) <= 0.01
    assert res["factor"] == pytest.approx(4 * math.log(10 / 9), rel=0.12)
    # out of budget: the point measured closest to the target is chosen
    res = collect.calibrate_noise(curve, 0.1, start=40.0, points=2, log=lambda *_: None)
    assert [p["factor"] for p in res["points"]] == [40.0, 20.0] and res["factor"] == 20.0
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=r"must lie in \(0, 1\)"):
            collect.calibrate_noise(curve, bad)


# ------------------------------------------------------------------------------------------------ real run
def test_calibration_uses_random_tasks_only_and_writes_its_result(tmp_path, monkeypatch):
    import fanav_trl.sim.env as env_mod
    from fanav_trl.sim.scenario import Scenario

    def no_fixed_tasks(self, trial):
        raise AssertionError(f"calibration asked for the fixed task set {trial!r}")

    monkeypatch.setattr(Scenario, "tasks", no_fixed_tasks)
    resolved, made = [], []
    real_resolve, real_make = env_mod._resolve_tasks, segments_lib.make_collect_env

    def spy_resolve(scenario, tasks):
        resolved.append(tasks)
        if tasks is not None:
            raise AssertionError(f"calibration built an env on fixed tasks {tasks!r}")
        return real_resolve(scenario, tasks)

    def spy_make(*a, **k):
        env = real_make(*a, **k)
        made.append(env)
        return env

    monkeypatch.setattr(env_mod, "_resolve_tasks", spy_resolve)
    monkeypatch.setattr(segments_lib, "make_collect_env", spy_make)  # what build_collector calls
    out = tmp_path / "calib.json"
    cfg = collect.parse_cli([f"out={tmp_path / 'never'}", "calibrate=1", f"demonstrator={DEMO}", "policy=demonstrator",
                             "num_envs=4", "frames_per_batch=25", "calib_frames=400", "calib_points=2",
                             "noise_scale=0.5", "seed=2", f"calib_out={out}", "progress=false"])
    res = collect.run(cfg)
    assert not (tmp_path / "never").exists()  # calibration collects nothing
    assert len(made) == len(res["points"]) >= 1 and resolved and all(t is None for t in resolved)
    for env in made:  # every env of every point drew random tasks, on its own seeds
        sim = env.base_env.sim
        assert sim.fixed_tasks is None and all(t is not None for t in sim.current_tasks)
    seeds = collect.calibration_seeds(2, 1)
    assert res["seeds"]["env_policy_per_worker"] == seeds
    assert all(s not in collect.segment_seeds(2, k, 1) for k in range(100) for s in seeds)
    saved = json.loads(out.read_text())
    assert saved["kind"] == collect.CALIBRATION_KIND and saved["policy"] == "results/demonstrator/demonstrator.pt"
    assert saved["target_collision_row_share"] == pytest.approx(0.1)
    assert saved["start"]["noise_scale"] == 0.5 and saved["chosen"]["noise_scale"] == 0.5 * saved["factor"]
    m = saved["measured"]
    assert m["episodes"] > 0 and m["success_rate"] + m["collision_rate"] + m["timeout_rate"] == pytest.approx(1)
    sc = m["rows"]["exp"] + m["rows"]["col"]
    assert m["collision_row_share"] == (m["rows"]["col"] / sc if sc else None)
    assert saved["points"][0]["noise_scale"] == 0.5 and saved["wall_s"] > 0


def test_collection_takes_the_noise_a_calibration_chose(tmp_path):
    cal = {"kind": collect.CALIBRATION_KIND, "policy_sha256": collect.policy_digest(str(DEMO)), "scenario": "SEnv1",
           "robot": "turtlebot", "noise": "sample", "max_steps": 200, "chosen": {"noise": "sample", "noise_scale": 0.3},
           "measured": {"collision_row_share": 0.1}}
    f = tmp_path / "cal.json"
    f.write_text(json.dumps(cal))
    cfg = collect.parse_cli([f"calibration={f}", "policy=demonstrator", f"demonstrator={DEMO}"])
    collect.resolve_policy(cfg)
    assert collect.load_calibration(cfg) == cal and cfg.noise_scale == 0.3
    f.write_text(json.dumps({**cal, "scenario": "SEnv2"}))
    with pytest.raises(SystemExit, match=r"was made for other settings \(differs in: scenario"):
        collect.load_calibration(cfg)
    f.write_text("{}")
    with pytest.raises(SystemExit, match="is not a calibrate=1 file"):
        collect.load_calibration(cfg)


def test_committed_calibration_is_the_default():
    cal = json.loads((ROOT / "results" / "datasets" / "calibration_demonstrator.json").read_text())
    c = collect.CollectConfig()
    assert cal["kind"] == collect.CALIBRATION_KIND and cal["noise"] == c.noise == "sample"
    assert cal["policy"] == c.demonstrator and cal["policy_sha256"] == collect.policy_digest(str(ROOT / c.demonstrator))
    assert cal["chosen"]["noise_scale"] == pytest.approx(c.noise_scale, abs=5e-4)  # rounded to 3 digits
    assert cal["target_collision_row_share"] == pytest.approx(1 - c.exp_ratio)
