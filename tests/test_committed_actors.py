"""The policies a comparison publishes: ``results/<name>/actors/<method>_seed<s>.pt``.

Every such file in the tree, and the ones ``recipes/compare.py budget=demo`` writes on a micro budget
(so something is checked before any comparison is committed), loads with ``torch.load(weights_only=True)``,
is at most 1 MB, and drives one batched NavEnv step of 4 robots within the robot's command bounds; the
README written beside them runs as printed.  The only binaries committed under ``results/`` are
``*.pt`` files of at most 1 MB (actors) and ``*.png`` figures, and ``.gitignore`` lets actors in and
keeps datasets, checkpoints and scratch out.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from conftest import write_micro_dataset
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fanav_trl.learn.models import load_actor
from fanav_trl.learn.risk import RISK_FORMAT, load_risk_critic
from fanav_trl.shield import OffsetCandidates, SafetyShield
from fanav_trl.sim.env import NavEnv
from fanav_trl.sim.scenario import load_robot

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import compare  # noqa: E402

MAX_BYTES = 1 << 20  # 1 MB


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """``compare.py budget=demo`` on a micro budget (as tests/test_compare.py): its results folder."""
    tmp = tmp_path_factory.mktemp("committed")
    ds = tmp / "ds"
    write_micro_dataset(ds)
    argv = ["budget=demo", f"name={tmp / 'res'}", f"dataset={ds}", f"run_root={tmp / 'runs'}", "train.steps=20",
            "train.steps_per_epoch=10", "train.log_every=10", "train.batch_size=32", "train.hidden=32,32",
            "eval.trials=1", "eval.tasks=2", "eval.max_steps=15", "n_boot=200"]
    assert compare.main(argv) == 0
    return tmp / "res"


def check_actor(path: Path) -> None:
    """weights_only load, <= 1 MB, one batched step of 4 robots in SEnv1 within the robot's bounds."""
    assert path.stat().st_size <= MAX_BYTES, f"{path}: {path.stat().st_size} bytes > 1 MB"
    payload = torch.load(path, map_location="cpu", weights_only=True)
    assert set(payload) == {"format", "config", "state_dict"}, path
    config = path.parent.parent / "config.yaml"  # the comparison's settings: its robot
    robot = yaml.safe_load(config.read_text())["robot"] if config.is_file() else "turtlebot"
    rob = load_robot(robot)
    assert payload["config"]["action_low"] == pytest.approx([rob.v_min, -rob.w_max]), path
    assert payload["config"]["action_high"] == pytest.approx([rob.v_max, rob.w_max]), path
    actor = load_actor(path).eval()
    env = NavEnv("SEnv1", robot=robot, num_envs=4, seed=0)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.step(actor(env.reset()))
    a = td["action"]
    assert a.shape == (4, 2) and torch.isfinite(a).all(), path
    assert ((a[:, 0] >= rob.v_min) & (a[:, 0] <= rob.v_max)).all(), (path, a)
    assert (a[:, 1].abs() <= rob.w_max).all(), (path, a)
    assert td["next", "observation"].shape == (4, payload["config"]["obs_dim"]), path


def test_generated_and_committed_actors_load_and_step(generated):
    made = sorted((generated / "actors").glob("*.pt"))
    assert [p.name for p in made] == ["bc_seed0.pt", "iql_ca_seed0.pt", "iql_dm_seed0.pt", "iql_so_seed0.pt"]
    committed = sorted(ROOT.glob("results/**/actors/*.pt"))  # none before the full run's results/full/
    for path in made + committed:
        check_actor(path)


def test_committed_actors_readme_example_runs(monkeypatch, capsys):
    """The loader example of every committed actors/README.md runs as printed, from the repository root."""
    readmes = sorted(p for p in _committed_results() if p.name == "README.md" and p.parent.name == "actors")
    assert ROOT / "results" / "full" / "actors" / "README.md" in readmes
    monkeypatch.chdir(ROOT)
    for readme in readmes:
        (code,) = re.findall(r"```python\n(.*?)```", readme.read_text(), flags=re.S)
        exec(compile(code, str(readme), "exec"), {})
        assert "tensor" in capsys.readouterr().out, readme


def test_committed_risk_critics_shield_a_committed_actor():
    """Each committed risk critic loads (weights only) and shields BC seed 0 for one batched NavEnv step at
    the eps BC's validation chose for the continuation critic: the actions stay within the robot's bounds,
    the risk is a probability."""
    critics = sorted(p for p in _committed_results() if p.name == "risk_critic.pt")
    assert ROOT / "results" / "shield" / "risk_critic_rl_bc_next" / "risk_critic.pt" in critics
    actor = load_actor(ROOT / "results" / "full" / "actors" / "bc_seed0.pt").eval()
    lo, hi = actor.fanav_config["action_low"], actor.fanav_config["action_high"]
    eps = float(json.loads((ROOT / "results" / "shield" / "bc_next_validation" / "selected.json").read_text())
                ["risk"]["label"].removeprefix("risk_eps"))
    assert 0 < eps < 1
    for path in critics:
        assert path.stat().st_size <= MAX_BYTES, path
        critic = load_risk_critic(path)
        assert critic.obs_dim == actor.fanav_config["obs_dim"], path
        shield = SafetyShield(actor, critic, eps, OffsetCandidates(lo, hi))
        env = NavEnv("SEnv1", robot="turtlebot", num_envs=4, seed=0)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()
            risk = critic(td["observation"], actor(td.clone())["action"])
            td = env.step(shield(td))
        assert ((risk >= 0) & (risk <= 1)).all(), path
        a = td["action"]
        assert a.shape == (4, 2) and (a[:, 0] >= lo[0]).all() and (a[:, 0] <= hi[0]).all(), path
        assert (a[:, 1].abs() <= hi[1]).all() and td["shield_intervened"].shape == (4, 1), path


def test_actors_readme_example_runs(generated, capsys):
    text = (generated / "actors" / "README.md").read_text()
    assert "| `iql_ca_seed0.pt` | IQL-CA | 0 | 20 |" in text  # demo: final actors, step 20
    (code,) = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    exec(compile(code, "actors/README.md", "exec"), {})
    assert "tensor" in capsys.readouterr().out


def _committed_results() -> list[Path]:
    """Files under results/ that git tracks (in a tree without git, e.g. an unpacked archive: all there)."""
    if (ROOT / ".git").exists() and shutil.which("git"):
        out = subprocess.run(["git", "ls-files", "-z", "results"], cwd=ROOT, capture_output=True, check=True).stdout
        return [ROOT / p for p in out.decode().split("\0") if p]
    return [p for p in (ROOT / "results").rglob("*") if p.is_file()]


def test_only_small_actors_and_figures_are_committed_binaries():
    binaries = [p for p in _committed_results() if p.is_file() and b"\0" in p.read_bytes()[:8192]]
    other = [str(p.relative_to(ROOT)) for p in binaries if p.suffix not in (".pt", ".png")]
    assert other == [], f"binaries committed under results/ that are neither actors (.pt) nor figures: {other}"
    for p in binaries:
        if p.suffix == ".pt":
            assert p.stat().st_size <= MAX_BYTES, f"{p}: {p.stat().st_size} bytes > 1 MB"
            fmt = torch.load(p, map_location="cpu", weights_only=True)["format"]
            assert fmt.startswith("fanav_trl.actor") or fmt == RISK_FORMAT, p


def test_gitignore_lets_actors_in_and_keeps_data_and_checkpoints_out(tmp_path):
    shutil.copy(ROOT / ".gitignore", tmp_path / ".gitignore")
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    paths = {"results/full/actors/iql_ca_seed0.pt": False, "results/session/actors/bc_seed4.pt": False,
             "results/full/table.csv": False, "results/full/fig5_SEnv3.png": False,
             "results/demo/actors/bc_seed0.pt": True,  # make demo's folder stays out
             "results/full/checkpoints/ckpt_00300000.pt": True, "results/full/actor.pt": True,
             "results/full/scratch/x.json": True, "runs/compare_full_1/bc/seed_0/actor.pt": True,
             "data/SEnv1_200k/exp.memmap": True, "results/full/rows.memmap": True,
             "results/shield/risk_critic_rl_bc_next/risk_critic.pt": False,
             "results/shield/risk_critic_rl_bc_next/checkpoint.pt": True,
             "results/shield/risk_critic_rl_bc_next/risk_critic_10000.pt": True}
    for path, ignored in paths.items():
        rc = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=tmp_path).returncode
        assert rc == (0 if ignored else 1), f"{path}: expected {'ignored' if ignored else 'committable'}"
