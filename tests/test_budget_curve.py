"""recipes/budget_curve.py: a comparison's validation-scored snapshots tabulated against the update budget,
read from the selection's caches (no episode is run), with the paired difference to BC."""

from __future__ import annotations

import csv
import json

import pytest
import torch
import yaml
from conftest import load_script
from tensordict import TensorDict

from fanav_trl.evaluate import EvalResult, cache_file
from fanav_trl.learn.models import make_actor, save_actor
from fanav_trl.protocol import validation_kwargs

budget = load_script("recipes/budget_curve.py", "budget_curve_recipe")
COMP = {"name": "x", "seeds": [0, 1], "select": "validation", "select_rooms": ["SEnv1"], "select_tasks": 4,
        "select_every": 10, "robot": "turtlebot", "eval": {"max_steps": 15}, "dataset": "unused"}
KW = validation_kwargs(COMP, ["SEnv1"], 4)
# successes on the 4 validation tasks per (method, seed, step); every other episode a collision
WINS = {("bc", 0, 10): [1, 1, 0, 0], ("bc", 1, 10): [1, 0, 0, 0], ("bc", 0, 20): [1, 1, 1, 0],
        ("bc", 1, 20): [1, 1, 0, 0], ("iql_ca", 0, 10): [1, 1, 1, 1], ("iql_ca", 1, 10): [1, 1, 0, 0],
        ("iql_ca", 0, 20): [1, 1, 1, 1], ("iql_ca", 1, 20): [1, 1, 1, 1],
        ("iql_ca", 0, 15): [0, 0, 0, 0], ("iql_ca", 1, 15): [0, 0, 0, 0]}  # 15: not a multiple of 10


@pytest.fixture
def comparison(tmp_path):
    """A comparison's results/config.yaml and run folder whose snapshots carry cached validation results."""
    (tmp_path / "res").mkdir()
    (tmp_path / "res" / "config.yaml").write_text(yaml.safe_dump(COMP))
    for k, ((m, s, step), wins) in enumerate(WINS.items()):
        torch.manual_seed(k)
        p = save_actor(make_actor(40, [0.0, -1.5708], [0.5, 1.5708], hidden=(8,)),
                       tmp_path / "runs" / m / f"seed_{s}" / "actors" / f"actor_{step:08d}.pt")
        w = torch.tensor([wins], dtype=torch.bool)
        td = TensorDict({"success": w, "collision": ~w, "timeout": torch.zeros_like(w)}, batch_size=[1, 4])
        cache_file(p, **KW).write_text(json.dumps(EvalResult(episodes={"SEnv1": td}, rates={}).to_json()))
    return tmp_path


def _args(tmp, *extra):
    return [f"results={tmp / 'res'}", f"runs={tmp / 'runs'}", f"out={tmp / 'budget'}", "n_boot=200", *extra]


def test_one_row_per_method_and_step_from_the_cached_validation_results(comparison, monkeypatch):
    import fanav_trl.evaluate as ev

    monkeypatch.setattr(ev, "evaluate_checkpoints", lambda *a, **k: pytest.fail("nothing may be evaluated"))
    rows = budget.main(_args(comparison))
    got = [(r["method"], r["step"], r["seeds"], r["SR"], r["CR"]) for r in rows]
    assert got == [("BC", 10, 2, 37.5, 62.5), ("BC", 20, 2, 62.5, 37.5),  # (2 + 1) / 8, (3 + 2) / 8
                   ("IQL-CA", 10, 2, 75.0, 25.0), ("IQL-CA", 20, 2, 100.0, 0.0)]  # step 15 is not scored
    assert "dSR" not in rows[0] and (rows[2]["dSR"], rows[3]["dSR"], rows[3]["dCR"]) == (37.5, 37.5, -37.5)
    assert rows[3]["SR_lo"] == rows[3]["SR_hi"] == 100.0 and rows[0]["SR_lo"] < 37.5 < rows[0]["SR_hi"]
    table = list(csv.DictReader(open(comparison / "budget" / "budget.csv")))
    assert [(t["method"], t["step"], t["SR"], t["dSR"]) for t in table] == [
        ("BC", "10", "37.50", ""), ("BC", "20", "62.50", ""), ("IQL-CA", "10", "75.00", "37.50"),
        ("IQL-CA", "20", "100.00", "37.50")]
    assert (comparison / "budget" / "budget.png").stat().st_size > 1000
    assert "| IQL-CA | 20 | 2 | 100.0 [100.0, 100.0] | 0.0 [0.0, 0.0] | +37.5 [" in (
        comparison / "budget" / "budget.md").read_text()


def test_steps_missing_for_a_seed_are_left_out(comparison):
    (comparison / "runs" / "iql_ca" / "seed_1" / "actors" / "actor_00000020.pt").unlink()
    rows = budget.main(_args(comparison))
    assert [(r["method"], r["step"]) for r in rows] == [("BC", 10), ("BC", 20), ("IQL-CA", 10)]


def test_select_every_zero_scores_every_snapshot_and_seeds_come_from_the_comparison(comparison):
    (comparison / "res" / "config.yaml").write_text(yaml.safe_dump({**COMP, "select_every": 0, "seeds": [0]}))
    rows = budget.main(_args(comparison))
    assert [(r["method"], r["step"], r["seeds"]) for r in rows] == [
        ("BC", 10, 1), ("BC", 20, 1), ("IQL-CA", 10, 1), ("IQL-CA", 15, 1), ("IQL-CA", 20, 1)]
    assert rows[3]["SR"] == 0.0 and rows[2]["SR"] == 100.0  # seed 0 only: (iql_ca, 0, 15) and (iql_ca, 0, 10)


def test_a_missing_cache_is_refused_unless_evaluation_is_allowed(comparison):
    snap = comparison / "runs" / "bc" / "seed_1" / "actors" / "actor_00000020.pt"
    cache_file(snap, **KW).unlink()
    with pytest.raises(SystemExit, match="1 of 8 snapshots have no cached validation result"):
        budget.main(_args(comparison))
    rows = budget.main(_args(comparison, "cached_only=false"))  # evaluates that snapshot: 4 real episodes
    fresh = EvalResult.from_json(json.loads(cache_file(snap, **KW).read_text()))
    assert fresh.episodes["SEnv1"]["success"].shape == (1, 4)
    wins = 3 + int(fresh.episodes["SEnv1"]["success"].sum())
    assert rows[1]["SR"] == pytest.approx(100 * wins / 8)


def test_bad_input_one_line(comparison, tmp_path_factory):
    with pytest.raises(SystemExit, match="no config.yaml"):
        budget.main([f"results={tmp_path_factory.mktemp('empty')}"])
    with pytest.raises(SystemExit, match="not in"):
        budget.main(_args(comparison, "methods=bc,sac"))
    with pytest.raises(SystemExit, match="against='iql_so' is not among"):
        budget.main(_args(comparison, "methods=bc,iql_ca", "against=iql_so"))
    with pytest.raises(SystemExit, match="no iql_so/seed_<s>/actors snapshot"):
        budget.main(_args(comparison, "methods=bc,iql_so"))
    (comparison / "res" / "config.yaml").write_text(yaml.safe_dump({**COMP, "select": "final"}))
    with pytest.raises(SystemExit, match="only select=validation"):
        budget.main(_args(comparison))
