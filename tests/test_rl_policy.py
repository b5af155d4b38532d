"""recipes/rl_policy.py: the SAC data policy's loop on a tiny budget, its outputs, resume and bad input.

Budget of the tiny runs: 2 envs x 25 steps = 50 frames per collector batch, updates start at
``warmup_frames=100``, ``utd=0.5`` -> 25 updates per batch from then on, the first ``critic_warmup=20``
of them Q-only; 4 validation tasks and 4 random tasks per eval.  So a 400-frame run makes exactly
7 batches x 25 = 175 updates, 155 of them actor updates, and evaluates at 0, 200 and 400 frames.
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from conftest import load_script
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fanav_trl.demonstrator import load_demonstrator
from fanav_trl.evaluate import Evaluator
from fanav_trl.learn.models import load_actor

ROOT = Path(__file__).resolve().parents[1]
rl = load_script("recipes/rl_policy.py", "rl_policy_recipe")

DEMO = ROOT / "results" / "demonstrator" / "demonstrator.pt"
TINY = ["num_envs=2", "steps_per_batch=25", "warmup_frames=100", "critic_warmup=20", "utd=0.5", "batch_size=32",
        "eval_every=200", "val_tasks=4", "stoch_episodes=4", "critic_hidden=32,32", f"demonstrator={DEMO}"]


def tiny(tmp: Path, *extra: str) -> list[str]:
    return [f"out={tmp / 'out'}", f"results={tmp / 'res'}", *TINY, *extra]


def read_curve(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rl")
    summary = rl.main(tiny(tmp, "frames=400"))
    return tmp, summary


def test_tiny_run_writes_outputs_and_counts(tiny_run):
    tmp, summary = tiny_run
    out, res = tmp / "out", tmp / "res"
    for p in ("config.yaml", "log.txt", "curve.csv", "checkpoint.pt", "best_actor.pt"):
        assert (out / p).is_file(), p
    for p in ("rl_policy.pt", "rl_policy.json", "curve.csv", "curve.png", "summary.json", "config.yaml"):
        assert (res / p).is_file(), p
    assert (res / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for p in ("rl_policy.pt", "rl_policy.json", "summary.json", "curve.csv"):
        assert (res / p).stat().st_mode & 0o777 == 0o644, p  # readable by others, not mkstemp's 0600
    assert summary["frames"] == 400 and summary["updates"] == 175 and summary["actor_updates"] == 155
    assert summary["finished"] is True and summary["evals"] == 3 and summary["wall_s"] > 0
    lines = (out / "log.txt").read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("eval   0 frames        0") and "(warm start)" in lines[0]
    rows = read_curve(out / "curve.csv")
    assert [int(r["frames"]) for r in rows] == [0, 200, 400]
    assert [int(r["updates"]) for r in rows] == [0, 75, 175]  # batches ending at 100, 150, 200 frames, then 4 more
    assert [int(r["actor_updates"]) for r in rows] == [0, 55, 155]
    assert read_curve(res / "curve.csv") == rows
    assert rows[0]["bc"] == "nan" and 0.0 <= float(rows[2]["bc"]) < 0.05  # the BC anchor's term, actor updates only
    for r in rows:
        for k in ("val_SR", "val_CR", "val_TR", "stoch_SR", "stoch_CR", "stoch_TR"):
            assert float(r[k]) in (0.0, 25.0, 50.0, 75.0, 100.0)  # 4 episodes each
        assert math.isclose(float(r["val_SR"]) + float(r["val_CR"]) + float(r["val_TR"]), 100.0)
    assert yaml.safe_load((out / "config.yaml").read_text()) == rl.config_dict(rl.parse_cli(tiny(tmp, "frames=400")))
    best = summary["best"]
    assert best["eval"] in (1, 2)  # the frame-0 warm start is never the kept policy
    assert summary["goal"]["val_SR>=90"] == (best["val"]["SR"] >= 90.0)
    assert summary["target_entropy"] < -2.0  # the warm policy is far below TorchRL's "auto" target


def test_warm_start_is_the_demonstrators_mean_action(tiny_run):
    tmp, _ = tiny_run
    rows = read_curve(tmp / "out" / "curve.csv")
    ev = Evaluator(scenarios=["SEnv1"], trials=1, tasks=4, split="validation", keep_trajectories=False)
    rates = ev(load_actor(DEMO)).rates["SEnv1"]
    assert float(rows[0]["val_SR"]) == rates["SR"][0] and float(rows[0]["val_CR"]) == rates["CR"][0]

    cfg = rl.RLConfig(demonstrator=str(DEMO))
    actor = rl.build_actor(cfg, 40, [0.0, -math.pi / 2], [0.5, math.pi / 2])
    demo = load_actor(DEMO)
    obs = TensorDict({"observation": torch.rand(64, 40)}, [64])
    with torch.no_grad():
        a, d = actor.module[0](obs.clone()), demo.module[0](obs.clone())
    assert torch.equal(a["loc"], d["loc"])  # mean action bit-identical
    assert torch.allclose(a["scale"], torch.full((64, 2), 0.3), atol=1e-6)  # scale head reset to init_scale
    assert float(d["scale"].min()) > 0.5  # the demonstrator's untrained head (~1.0)
    fresh = rl.build_actor(rl.RLConfig(demonstrator="none", hidden=(16, 16)), 40, [0.0, -1.0], [0.5, 1.0])
    assert fresh.fanav_config["hidden"] == [16, 16]


def test_saved_policy_loads_weights_only_and_acts_in_bounds(tiny_run):
    tmp, summary = tiny_run
    path = tmp / "res" / "rl_policy.pt"
    assert path.stat().st_size < 1_000_000
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == "fanav_trl.actor/1" and payload["config"]["hidden"] == [256, 256]
    meta = payload["config"]["metadata"]
    assert meta["kind"] == "rl_policy" and meta["val"] == summary["best"]["val"]
    actor = load_actor(path)
    low, high = torch.tensor([0.0, -math.pi / 2]), torch.tensor([0.5, math.pi / 2])
    obs = TensorDict({"observation": torch.rand(500, 40) * 2 - 0.5}, [500])
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        with set_exploration_type(kind), torch.no_grad():
            act = actor(obs.clone())["action"]
        assert act.shape == (500, 2) and bool((act >= low).all()) and bool((act <= high).all())
    policy = load_demonstrator(path)  # usable wherever a demonstrator checkpoint is
    act = policy(obs.clone())["action"]
    assert bool((act >= low).all()) and bool((act <= high).all())
    ckpt = torch.load(tmp / "out" / "checkpoint.pt", weights_only=True)
    assert ckpt["counters"]["frames"] == 400 and ckpt["counters"]["updates"] == 175
    assert ckpt["best"]["eval"] == summary["best"]["eval"]


def test_resume_continues_counters(tmp_path):
    first = rl.main(tiny(tmp_path, "frames=200"))
    assert (first["frames"], first["updates"], first["evals"]) == (200, 75, 2)
    wall1 = first["wall_s"]
    second = rl.main(tiny(tmp_path, "frames=400"))  # larger budget, same folder: resumes
    # refill: no updates until 200 + warmup_frames = 300 frames, then 3 batches x 25 updates
    assert (second["frames"], second["updates"], second["actor_updates"], second["evals"]) == (400, 150, 130, 3)
    assert second["wall_s"] > wall1
    rows = read_curve(tmp_path / "out" / "curve.csv")
    assert [(int(r["eval"]), int(r["frames"]), int(r["updates"])) for r in rows] == [(0, 0, 0), (1, 200, 75),
                                                                                        (2, 400, 150)]
    log = (tmp_path / "out" / "log.txt").read_text().splitlines()
    assert len(log) == 4 and log[2] == "# resumed from {}: frames 200, updates 75, evals 2".format(
        tmp_path / "out" / "checkpoint.pt")
    third = rl.main(tiny(tmp_path, "frames=400"))  # finished: nothing more to do
    assert (third["frames"], third["updates"], third["evals"]) == (400, 150, 3)
    with pytest.raises(SystemExit) as err:
        rl.main(tiny(tmp_path, "frames=400", "batch_size=64"))
    msg = str(err.value)
    assert "\n" not in msg and "other settings" in msg and "batch_size: 32 -> 64" in msg


@pytest.mark.parametrize("arg, words", [
    ("frames=0", ["frames=0", "frames=400000"]),
    ("frames=-5", ["frames=-5", ">= 1"]),
    ("actor_lr=-1e-4", ["actor_lr=-0.0001", "positive"]),
    ("gamma=1.5", ["gamma=1.5", "<= 1"]),
    ("init_scale=0.05", ["init_scale=0.05", "0.1"]),
    ("bogus=1", ["unknown setting 'bogus'"]),
    ("demonstrator=nowhere.pt", ["nowhere.pt", "demonstrator=none"]),
])
def test_bad_input_one_line(tmp_path, arg, words):
    with pytest.raises(SystemExit) as err:
        rl.main([f"out={tmp_path / 'o'}", f"results={tmp_path / 'r'}", arg])
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("rl_policy.py: ")
    for w in words:
        assert w in msg
    assert not (tmp_path / "o").exists()  # nothing written


def test_frames_zero_from_the_command_line(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "rl_policy.py"), "frames=0",
                           f"out={tmp_path / 'o'}"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not ln.startswith("pybullet build time")]
    assert lines == ["rl_policy.py: frames=0: must be an integer >= 1; give the RL budget in env frames, "
                     "e.g. frames=400000"]
