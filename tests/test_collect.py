"""recipes/collect.py end to end: a small real collection (PlannerExpert, NavEnv, torchrl Collector),
its integrity, a SIGKILL mid-run + resume that yields the same dataset row for row, and bad input."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import namedtuple
from pathlib import Path

import pytest
import torch
from conftest import load_script

from fanav_trl.kernels import PIN
from fanav_trl.learn.data import OUTCOMES, check_dataset, episode_slices, load_dataset

ROOT = Path(__file__).resolve().parents[1]
collect = load_script("recipes/collect.py", "collect_recipe")

# small: batches of 4 envs x 25 steps, segments of 300 frames, 800 target rows (720 : 80); the clean
# PlannerExpert with near-miss injection (the collection before issue 12, now explicit settings)
SMALL = ["policy=expert", "inject=near_miss", "noise=none", "total=800", "num_envs=4", "frames_per_batch=25",
         "segment=300", "seed=3", "progress=false"]


def _cfg(out, *extra):
    return collect.parse_cli([f"out={out}", *SMALL, *extra])


def _private_dir():
    # not pytest's tmp_path: concurrent pytest sessions of the same user prune each other's
    # numbered base folders, which can remove a folder while a long test still uses it
    return Path(tempfile.mkdtemp(prefix="fanav_collect_"))


@pytest.fixture
def tmp_path():
    d = _private_dir()
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def small_run():
    base = _private_dir()
    yield from _small_run(base)
    shutil.rmtree(base, ignore_errors=True)


def _small_run(base):
    # through the recipe, as a user runs it: under fanav_trl.kernels.PIN, like the killed and resumed run below
    out = base / "ds"
    t = time.time()
    res = subprocess.run([sys.executable, str(ROOT / "recipes" / "collect.py"), f"out={out}", *SMALL], cwd=ROOT,
                         capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-2000:]
    yield out, _meta(out), time.time() - t


def test_small_collection_integrity(small_run):
    out, meta, seconds = small_run
    ds = load_dataset(out)
    summ = check_dataset(ds)  # raises on any violation; re-checked by hand below
    t = meta["stats"]["targets"]
    assert t == {"exp": 720, "col": 80}
    for o in ("exp", "col"):  # each side reached its target, overshoot below one episode
        assert t[o] <= ds.counts[o] < t[o] + 200
        assert len(ds[o]) == ds.counts[o] == summ[o]["rows"]
    assert meta["complete"]
    exp, col = ds.data["exp"], ds.data["col"]
    for td, o in ((exp, "exp"), (col, "col")):
        for sl in episode_slices(td):
            e = td[sl]
            L = e.shape[0]
            assert e["step"].flatten().tolist() == list(range(L))
            assert e["next", "done"].flatten().tolist() == [False] * (L - 1) + [True]
            assert e["next", "terminated"].flatten().tolist() == [False] * (L - 1) + [True]
            assert not e["next", "truncated"].any()
            # next observation of step t is the observation of step t+1 (one trajectory, in order)
            assert torch.equal(e["next", "observation"][:-1], e["observation"][1:])
            assert (e["is_exp"] == (o == "exp")).all()
            assert (e["regime"] == e["regime"][0]).all()
        last = td[td["next", "done"].flatten()]
        if o == "exp":
            assert last["next", "success"].all() and not last["next", "collision"].any()
            assert (last["next", "reward"] == 10).all()
            # D_exp holds only clean demonstrations: regime 0 (clean) or 1 (armed, never triggered)
            assert set(td["regime"].flatten().tolist()) <= {0, 1} and not td["injected"].any()
        else:
            assert last["next", "collision"].all() and (last["next", "reward"] == -10).all()
    # no transition twice: (episode, step) unique over all stores, and no identical (obs, action) rows
    pairs = torch.cat([torch.cat([ds.data[o]["episode"], ds.data[o]["step"]], -1) for o in OUTCOMES])
    assert torch.unique(pairs, dim=0).shape[0] == pairs.shape[0]
    rows = torch.cat([torch.cat([ds.data[o]["observation"], ds.data[o]["action"]], -1) for o in OUTCOMES])
    assert torch.unique(rows, dim=0).shape[0] == rows.shape[0]
    # collisions come from near-miss branches and/or the expert's own crashes; regimes recorded
    st = meta["stats"]
    assert sum(st["by_regime"][r]["col"] for r in ("noise", "goal", "frozen", "clean", "armed")) >= \
        meta["episodes"]["col"]
    assert 0.0 <= st["demonstrator_success_rate"] <= 1.0
    assert set(meta["versions"]) == {"torch", "torchrl", "tensordict", "numpy", "fanav_trl"}
    # the recipe re-executed itself under the pinned kernels: no AVX-512 kernel, MKL's AVX2 branch
    k = st["kernels"]
    assert k["aten"] in ("AVX2", "DEFAULT") and k["numpy_avx512"] == [] and k["mkl_cbwr"] == "AVX2", k
    cfg = meta["config"]
    assert cfg["scenario"] == "SEnv1" and cfg["robot"] == "turtlebot" and cfg["policy"] == "expert"
    assert cfg["seed"] == 3 and cfg["inject"] == "near_miss"
    print(f"small collection: {meta['counts']} in {seconds:.1f} s")


def _meta(out):
    try:
        return json.loads((out / "metadata.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def test_kill_and_resume_gives_the_same_dataset(small_run, tmp_path, monkeypatch):
    ref_out, ref_meta, _ = small_run
    out = tmp_path / "ds"
    cmd = [sys.executable, str(ROOT / "recipes" / "collect.py"), f"out={out}", *SMALL]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:  # wait for the first committed segment, then a bit more
            m = _meta(out)
            if m and m["commits"] >= 1:
                break
            if proc.poll() is not None:
                pytest.fail("collection finished before it could be killed")
            time.sleep(0.2)
        else:
            pytest.fail("no segment committed within 240 s")
        time.sleep(1.5)  # now in the middle of the next segment
        assert proc.poll() is None, "collection finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed = _meta(out)
    assert killed is not None and not killed["complete"], f"killed too late: {killed and killed['counts']}"
    assert killed["counts"] != ref_meta["counts"], (killed["counts"], ref_meta["counts"])
    # the killed folder holds whole committed episodes only
    check_dataset(out)
    # resuming it in this (unpinned) process would join rows of other kernels: refused, nothing written
    for k in PIN:
        monkeypatch.delenv(k, raising=False)
    with pytest.raises(SystemExit, match="was begun under other numeric kernels"):
        collect.run(_cfg(out))
    assert _meta(out) == killed
    # resume with the same command: continues, completes, equals the uninterrupted run row for row
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-2000:]
    meta = _meta(out)
    info = (killed["counts"], killed["state"], meta["counts"], ref_meta["counts"])
    assert meta["complete"] and meta["counts"] == ref_meta["counts"], info
    assert meta["episodes"] == ref_meta["episodes"], info
    a, b = load_dataset(out), load_dataset(ref_out)
    check_dataset(a)
    for o in OUTCOMES:
        ta, tb = a.data[o], b.data[o]
        assert ta.shape == tb.shape
        for k in tb.keys(include_nested=True, leaves_only=True):
            assert torch.equal(ta[k], tb[k]), f"{o}/{k} differs after resume {info}"


def test_refuses_other_config_and_completed_is_noop(small_run, capsys):
    out, meta, _ = small_run
    with pytest.raises(SystemExit, match=r"another config \(differs in: seed \(3 != 4\)\)"):
        collect.run(_cfg(out, "seed=4"))
    again = collect.run(_cfg(out))
    assert again["counts"] == meta["counts"] and "already complete" in capsys.readouterr().out


def test_not_enough_disk_fails_before_collecting(tmp_path, monkeypatch):
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9 - 5000, 5000))
    with pytest.raises(SystemExit) as ei:
        collect.run(_cfg(tmp_path / "ds"))
    msg = str(ei.value)
    assert "not enough disk space" in msg and "5000 bytes free" in msg and "\n" not in msg
    assert not (tmp_path / "ds" / "exp").exists()


def test_no_collision_ever_stops_with_hint(tmp_path):
    # the clean expert on its own (no injection) does not crash in the first 2 segments of this seed
    with pytest.raises(SystemExit) as ei:
        collect.run(_cfg(tmp_path / "ds", "inject=none", "probe=200", "exp_ratio=0.5"))
    msg = str(ei.value)
    assert "no collision in" in msg and "inject=near_miss" in msg and "exp_ratio=1.0" in msg


def test_bad_cli():
    with pytest.raises(SystemExit, match="unknown setting 'nope'"):
        collect.parse_cli(["nope=1"])
    with pytest.raises(SystemExit, match="^setting total='lots': expected an int$"):
        collect.parse_cli(["total=lots"])
    with pytest.raises(SystemExit, match="^setting noise_std='0.1,x': expected comma-separated values, each a number"):
        collect.parse_cli(["noise_std=0.1,x"])
    assert collect.parse_cli(["noise_std=0.1,0.2", "modes=noise,goal"]).noise_std == (0.1, 0.2)
    assert collect.parse_cli(["modes=noise,goal"]).modes == ("noise", "goal")
    with pytest.raises(SystemExit, match="exp_ratio=1.5 must be in"):
        collect.check_config(collect.parse_cli(["exp_ratio=1.5"]))
    assert collect.parse_cli(["total=2e5"]).total == 200_000


def test_adapt_p_arm():
    assert collect.adapt_p_arm(0.2, 100, 0, 50, 5) == 0.0  # collision side full: stop arming
    assert collect.adapt_p_arm(0.2, 0, 100, 50, 5) == 1.0  # success side full: arm everything
    assert collect.adapt_p_arm(0.2, 900, 100, 90, 0) == pytest.approx(0.5)  # no collision yet
    # too few collision rows (5% seen, 10% wanted) -> arm more; too many -> arm less
    assert collect.adapt_p_arm(0.2, 900, 100, 95, 5) == pytest.approx(0.2 * 0.1 / 0.05)
    assert collect.adapt_p_arm(0.2, 900, 100, 70, 30) == pytest.approx(0.2 * 0.1 / 0.3)


# ------------------------------------------------------------------------------------------------
# the near-miss injector on hand-made observations (no simulator)
# ------------------------------------------------------------------------------------------------
from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402

from fanav_trl.injection import NearMissConfig, NearMissInjector  # noqa: E402

V_MAX, W_MAX = 0.5, math.pi / 2


def _obs_td(min_bins, phi_over_pi=0.25, init=False):
    n = len(min_bins)
    obs = torch.ones(n, 40)
    obs[:, 0] = torch.tensor(min_bins)  # one bin holds the closest range / 5 m
    obs[:, 37] = phi_over_pi
    return TensorDict({"observation": obs, "is_init": torch.full((n, 1), init)}, [n])


def _base():
    return TensorDictModule(lambda o: torch.tensor([0.1, 0.0]).expand(o.shape[0], 2).clone(),
                            in_keys=["observation"], out_keys=["action"])


def test_injector_branches_only_at_near_miss():
    cfg = NearMissConfig(p_arm=1.0, near_range=0.45, min_step=2, modes=("goal",))
    inj = NearMissInjector(_base(), v_max=V_MAX, w_max=W_MAX, config=cfg, seed=0)
    near = [1.0, 0.05, 0.08]  # env 0 is 5 m from anything, envs 1-2 at 0.25 m / 0.40 m
    regimes, actions = [], []
    for t in range(4):
        td = inj(_obs_td(near, init=(t == 0)))
        regimes.append(td["regime"].flatten().tolist())
        actions.append(td["action"])
    # armed (1) until step 2, then envs 1 and 2 branch to drive-at-goal (3); env 0 never does
    assert regimes == [[1, 1, 1], [1, 1, 1], [1, 3, 3], [1, 3, 3]]
    assert torch.allclose(actions[0], torch.tensor([0.1, 0.0]).expand(3, 2))
    goal_w = min(2 * 0.25 * math.pi, W_MAX)
    assert torch.allclose(actions[3][1:], torch.tensor([V_MAX, goal_w]).expand(2, 2))
    assert torch.allclose(actions[3][0], torch.tensor([0.1, 0.0]))
    # a new episode (is_init) clears the branch
    td = inj(_obs_td(near, init=True))
    assert td["regime"].flatten().tolist() == [1, 1, 1] and not td["injected"].any()


def test_injector_off_frozen_and_deterministic():
    off = NearMissInjector(_base(), v_max=V_MAX, w_max=W_MAX, config=NearMissConfig(p_arm=0.0, min_step=0))
    for t in range(3):
        td = off(_obs_td([0.01, 0.01], init=t == 0))
        assert td["regime"].flatten().tolist() == [0, 0]
        assert torch.allclose(td["action"], torch.tensor([0.1, 0.0]).expand(2, 2))

    def run(seed):
        cfg = NearMissConfig(p_arm=1.0, min_step=0, modes=("frozen",))
        inj = NearMissInjector(_base(), v_max=V_MAX, w_max=W_MAX, config=cfg, seed=seed)
        return torch.stack([inj(_obs_td([0.01] * 4, init=t == 0))["action"] for t in range(5)])

    a = run(1)
    assert torch.equal(a, run(1))  # same seed, same draws
    assert (a == a[0]).all()  # a frozen turn holds one command
    assert (a[0, :, 0] >= 0.6 * V_MAX - 1e-6).all() and (a[0, :, 1].abs() >= 0.1 * W_MAX - 1e-6).all()
    with pytest.raises(KeyError, match="InitTracker"):
        off(TensorDict({"observation": torch.ones(1, 40)}, [1]))


# ------------------------------------------------------------------------------------------------
# the paper's way (issue 12): a stochastic data policy, its own episodes split by outcome, no injection
# ------------------------------------------------------------------------------------------------
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from fanav_trl.learn.models import load_actor  # noqa: E402

DEMO = ROOT / "results" / "demonstrator" / "demonstrator.pt"
# the committed demonstrator, sampled at the default (calibrated) noise level, no injection: 1500 rows
NATURAL = ["policy=demonstrator", f"demonstrator={DEMO}", "total=1500", "num_envs=4", "frames_per_batch=25",
           "segment=600", "seed=5", "progress=false"]


def _mean_action(obs, chunk=4):
    """The demonstrator's deterministic action, in batches of the collection's 4 envs (a matmul's
    rounding depends on the batch size: one batch of all rows differs by up to ~1e-6)."""
    actor = load_actor(DEMO)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return torch.cat([actor(TensorDict({"observation": o}, [o.shape[0]]))["action"] for o in obs.split(chunk)])


@pytest.fixture(scope="module")
def natural_run():
    base = _private_dir()
    out = base / "ds"
    cfg = collect.parse_cli([f"out={out}", *NATURAL])
    assert (cfg.inject, cfg.noise, cfg.noise_scale) == ("none", "sample", collect.CollectConfig().noise_scale)
    meta = collect.run(cfg)
    yield out, meta
    shutil.rmtree(base, ignore_errors=True)


def test_natural_collection_stores_the_sampled_actions_and_own_collisions(natural_run):
    out, meta = natural_run
    ds = load_dataset(out)
    check_dataset(ds)
    assert meta["complete"] and meta["config"]["inject"] == "none" and meta["config"]["noise"] == "sample"
    t = meta["stats"]["targets"]
    assert t == {"exp": 1350, "col": 150}
    for o in ("exp", "col"):
        assert t[o] <= ds.counts[o] < t[o] + 200
    # no injection anywhere: every row is the data policy's own, regime 0 (clean)
    for o in OUTCOMES:
        td = ds.data[o]
        assert not td["injected"].any() and (td["regime"] == 0).all()
    # every D_col episode ends in the policy's own collision
    col = ds.data["col"]
    for sl in episode_slices(col):
        e = col[sl]
        assert e["next", "collision"][-1].item() and not e["next", "collision"][:-1].any()
        assert e["next", "terminated"][-1].item() and not e["injected"].any()
    # the stored action is the executed one: the next observation carries the applied (v, w) command
    # (obs[38] = v / v_max, obs[39] = w / w_max; zeroed after a collision)
    for o in ("exp", "col"):
        td = ds.data[o]
        ok = ~td["next", "collision"].reshape(-1)
        applied = td["next", "observation"][ok][:, 38:40] * torch.tensor([V_MAX, W_MAX])
        assert (applied - td["action"][ok]).abs().max().item() < 1e-5
    # ... and it is a sample, not the mean action: recompute the demonstrator's mean on the stored states
    exp = ds.data["exp"]
    diff = (exp["action"] - _mean_action(exp["observation"])).abs().amax(-1)
    frac = (diff > 1e-4).float().mean().item()
    print(f"D_exp: {exp.shape[0]} rows, |action - mean| > 1e-4 on {100 * frac:.1f}%, median "
          f"{diff.median().item():.4f}, mean {diff.mean().item():.4f}")
    assert frac > 0.8 and diff.median().item() > 1e-3
    # metadata: stored counts all natural, own rates over every episode run (dropped ones included)
    st = meta["stats"]
    nat, inj = st["stored"]["natural"], st["stored"]["injected"]
    assert nat["rows"] == meta["counts"] and nat["episodes"] == meta["episodes"]
    assert sum(inj["rows"].values()) == 0 and sum(inj["episodes"].values()) == 0
    own = st["data_policy"]
    clean = st["by_regime"]["clean"]
    assert own["episodes"] == sum(clean.values()) == sum(meta["episodes"].values()) + st["dropped"]["surplus"] + \
        meta["dropped"]["timeout"]
    assert st["dropped"]["surplus"] == st["dropped"]["surplus_exp"] + st["dropped"]["surplus_col"]
    assert own["success_rate"] + own["collision_rate"] + own["timeout_rate"] == pytest.approx(1.0)
    assert own["collision_rate"] == clean["col"] / own["episodes"]
    rows = st["rows_by_regime"]["clean"]
    assert own["collision_row_share"] == pytest.approx(rows["col"] / (rows["col"] + rows["exp"]))
    assert sum(st["by_regime"][r][o] for r in ("armed", "noise", "goal", "frozen") for o in OUTCOMES) == 0
    assert st["noise"] == {"noise": "sample", "noise_scale": collect.CollectConfig().noise_scale,
                           "demo_burst_prob": 0.0}
    assert st["calibration"] is None and st["demonstrator_success_rate"] == own["success_rate"]


def test_zero_noise_stores_the_mean_action(tmp_path):
    # noise_scale=0: the TanhNormal "sample" is its mean; exp_ratio=1.0 needs no collision
    meta = collect.run(collect.parse_cli([f"out={tmp_path / 'ds'}", *NATURAL, "total=300", "exp_ratio=1.0",
                                          "noise_scale=0"]))
    exp = load_dataset(tmp_path / "ds").data["exp"]
    assert exp.shape[0] >= 300 and meta["stats"]["noise"]["noise_scale"] == 0.0
    assert (exp["action"] - _mean_action(exp["observation"])).abs().max().item() < 1e-6
    # a collision side with a target of 0 is full from the start: its episodes are dropped and counted
    st = meta["stats"]
    assert st["dropped"]["surplus_col"] == st["by_regime"]["clean"]["col"] and meta["counts"]["col"] == 0


def test_compare_defaults_match_the_recipe():
    sys.path.insert(0, str(ROOT / "recipes"))
    import compare

    d, c = compare.DEFAULTS["collect"], collect.CollectConfig()
    assert (d["inject"], d["noise"], d["noise_scale"], tuple(d["noise_std"]), d["noise_corr"]) == \
        (c.inject, c.noise, c.noise_scale, c.noise_std, c.noise_corr)
    demo = compare.load_config(["budget=demo"])["collect"]
    assert (demo["policy"], demo["inject"], demo["noise"]) == ("expert", "near_miss", "none")


def test_bad_noise_and_policy_settings():
    def refuse(args, match):
        with pytest.raises(SystemExit, match=match) as ei:
            cfg = collect.parse_cli(args)
            collect.check_config(cfg)
            collect.resolve_policy(cfg)
        assert "\n" not in str(ei.value)

    refuse(["noise=pink"], r"noise='pink' is not a noise kind: use one of none\|gaussian\|correlated\|sample")
    refuse(["noise_scale=-0.1"], r"noise_scale=-0.1 must be >= 0")
    refuse(["noise=gaussian", "noise_std=-0.1,0.2"], r"noise_std=-0.1,0.2 must be >= 0")
    refuse(["noise=gaussian", "noise_std=0.1"], r"give two stds")
    refuse(["noise=correlated", "noise_corr=1.5"], r"noise=correlated needs an AR\(1\) coefficient in \(0, 1\)")
    refuse(["policy=nope.pt"], r"policy='nope.pt' is not a data policy: use auto, expert, demonstrator")
    refuse(["policy=demonstrator", "demonstrator=missing.pt"], r"policy=demonstrator: no checkpoint")
    refuse([f"policy={ROOT / 'README.md'}"], r"is not a loadable actor checkpoint")
    refuse(["policy=expert", "noise=sample"], r"noise=sample draws from an actor's action distribution")
    refuse(["calibrate=1", "exp_ratio=1.0"], r"collision row share 1 - exp_ratio = 0, which must lie in \(0, 1\)")
    refuse(["calibrate=1", "noise=none"], r"calibrate=1 scales the configured noise level")
    refuse(["calibrate=1", "noise_scale=0"], r"calibrate=1 scales the configured noise level")


def test_cli_errors_are_one_line_without_traceback(tmp_path):
    for args in (["calibrate=1", "exp_ratio=1"], ["noise_scale=-1"], ["policy=bogus"], ["noise=brown"]):
        res = subprocess.run([sys.executable, str(ROOT / "recipes" / "collect.py"), f"out={tmp_path / 'x'}", *args],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        err = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("pybullet build time")]
        assert res.returncode != 0 and len(err) == 1 and "Traceback" not in res.stderr, (args, res.stderr)
    assert not (tmp_path / "x").exists()
