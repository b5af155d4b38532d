"""recipes/collect.py end to end: a small real collection (PlannerExpert, NavEnv, torchrl Collector),
its integrity, a SIGKILL mid-run + resume that yields the same dataset row for row, and bad input."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import namedtuple
from pathlib import Path

import pytest
import torch

from fanav_trl.learn.data import OUTCOMES, check_dataset, episode_slices, load_dataset

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("collect_recipe", ROOT / "recipes" / "collect.py")
collect = importlib.util.module_from_spec(_spec)
sys.modules["collect_recipe"] = collect
_spec.loader.exec_module(collect)

# small: batches of 4 envs x 25 steps, segments of 300 frames, 800 target rows (720 : 80)
SMALL = ["policy=expert", "total=800", "num_envs=4", "frames_per_batch=25", "segment=300", "seed=3",
         "progress=false"]


def _cfg(out, *extra):
    return collect.parse_cli([f"out={out}", *SMALL, *extra])


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "ds"
    t = time.time()
    meta = collect.run(_cfg(out))
    return out, meta, time.time() - t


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
    cfg = meta["config"]
    assert cfg["scenario"] == "SEnv1" and cfg["robot"] == "turtlebot" and cfg["policy"] == "expert"
    assert cfg["seed"] == 3 and cfg["inject"] == "near_miss"
    print(f"small collection: {meta['counts']} in {seconds:.1f} s")


def _meta(out):
    try:
        return json.loads((out / "metadata.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def test_kill_and_resume_gives_the_same_dataset(small_run, tmp_path):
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
    assert killed is not None and not killed["complete"]
    assert killed["counts"]["exp"] < ref_meta["counts"]["exp"] or killed["counts"]["col"] < ref_meta["counts"]["col"]
    # the killed folder holds whole committed episodes only
    check_dataset(out)
    # resume with the same command: continues, completes, equals the uninterrupted run row for row
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-2000:]
    meta = _meta(out)
    assert meta["complete"] and meta["counts"] == ref_meta["counts"]
    assert meta["episodes"] == ref_meta["episodes"]
    a, b = load_dataset(out), load_dataset(ref_out)
    check_dataset(a)
    for o in OUTCOMES:
        ta, tb = a.data[o], b.data[o]
        assert ta.shape == tb.shape
        for k in tb.keys(include_nested=True, leaves_only=True):
            assert torch.equal(ta[k], tb[k]), f"{o}/{k} differs after resume"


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
    with pytest.raises(SystemExit, match="expected a int"):
        collect.parse_cli(["total=lots"])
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
