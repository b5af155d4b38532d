"""recipes/cross_platform.py actors=...: a comparison's published actors on other platforms and among
pedestrians, one row per method with the comparison's interval and the paired difference to BC."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_script

from fanav_trl.evaluate import evaluate_checkpoints
from fanav_trl.learn.models import make_actor, save_actor
from fanav_trl.publish import save_actors
from fanav_trl.sim.scenario import load_robot

xp = load_script("recipes/cross_platform.py", "cross_platform_recipe")
ROB = load_robot("turtlebot")
ARGS = ["policies=", "robots=go2,turtlebot", "rooms=SEnv1", "dynamic=dynamic/SEnv1_peds2", "trials=1", "tasks=3",
        "n_boot=200"]


@pytest.fixture(scope="module")
def actors(tmp_path_factory):
    """BC and IQL-CA x seeds 0, 1 (untrained actors of different initial weights), published as compare.py does."""
    root = tmp_path_factory.mktemp("cmp")
    chosen = {}
    for k, method in enumerate(("iql_ca", "bc")):  # BC second: the recipe still pairs every method with it
        for seed in (0, 1):
            torch.manual_seed(10 * k + seed)
            actor = make_actor(40, [0.0, -ROB.w_max], [ROB.v_max, ROB.w_max], hidden=(32, 32))
            chosen.setdefault(method, {})[seed] = (save_actor(actor, root / "runs" / method / f"s{seed}.pt"), 0, None)
    save_actors(root, chosen, {"dataset": "micro"}, name="micro", rule="final", robot="turtlebot")
    return root / "actors"


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_published_actors_get_one_row_per_method_robot_and_room_paired_with_bc(actors, tmp_path):
    assert xp.main([f"actors={actors}", f"out={tmp_path / 'out'}", *ARGS]) == 0
    rows = _rows(tmp_path / "out" / "methods.csv")
    # the TurtleBot in the static rooms is the comparison's own evaluation: skipped
    assert [(r["method"], r["robot"], r["room"]) for r in rows] == [
        ("BC", "go2", "SEnv1"), ("IQL-CA", "go2", "SEnv1"), ("BC", "go2", "SEnv1_peds2"),
        ("IQL-CA", "go2", "SEnv1_peds2"), ("BC", "turtlebot", "SEnv1_peds2"), ("IQL-CA", "turtlebot", "SEnv1_peds2")]
    assert all(r["seeds"] == "2" for r in rows)
    # the rates are those of the two actors evaluated directly, over both seeds' 3 tasks
    ref = evaluate_checkpoints([actors / "bc_seed0.pt", actors / "bc_seed1.pt"], scenarios=["SEnv1"], trials=1, tasks=3,
                               robot="go2", keep_trajectories=False, check_reachable=False)
    for m, k in (("SR", "success"), ("CR", "collision"), ("TR", "timeout")):
        want = 100 * np.mean([r.episodes["SEnv1"][k].float().mean().item() for r in ref])
        assert float(rows[0][m]) == pytest.approx(want, abs=0.01)
        assert float(rows[0][f"{m}_lo"]) <= float(rows[0][m]) <= float(rows[0][f"{m}_hi"])
    # BC has no difference to itself; IQL-CA's paired difference has the difference of the two rates as its mean
    for bc, ca in zip(rows[0::2], rows[1::2]):
        assert bc["SR_vs_BC"] == bc["CR_vs_BC"] == ""
        for m in ("SR", "CR"):
            assert float(ca[f"{m}_vs_BC"]) == pytest.approx(float(ca[m]) - float(bc[m]), abs=0.02)
            assert float(ca[f"{m}_vs_BC_lo"]) <= float(ca[f"{m}_vs_BC"]) <= float(ca[f"{m}_vs_BC_hi"])
    md = (tmp_path / "out" / "methods.md").read_text()
    assert md.count("\n| IQL-CA | 2 | ") == 3 and "SR - BC" in md
    meta = json.loads((tmp_path / "out" / "meta_methods.json").read_text())
    assert len(meta["seconds"]) == 6
    # every evaluation is cached beside its actor: a second run evaluates nothing and writes the same table
    caches = sorted(p.name for p in actors.glob("*.eval_*.json"))
    assert len(caches) == 12  # 4 actors x 3 conditions
    assert xp.main([f"actors={actors}", f"out={tmp_path / 'again'}", *ARGS]) == 0
    assert sorted(p.name for p in actors.glob("*.eval_*.json")) == caches
    assert (tmp_path / "again" / "methods.csv").read_bytes() == (tmp_path / "out" / "methods.csv").read_bytes()


def test_a_folder_without_selection_or_with_a_changed_actor_is_refused_in_one_line(actors, tmp_path):
    with pytest.raises(SystemExit, match=r"^actors=.*: no selection.json there; point actors= at a folder") as e:
        xp.main([f"actors={tmp_path}", f"out={tmp_path / 'out'}", *ARGS])
    assert "\n" not in str(e.value)
    changed = tmp_path / "changed"
    changed.mkdir()
    for p in actors.glob("*"):
        (changed / p.name).write_bytes(p.read_bytes())
    (changed / "bc_seed1.pt").write_bytes((actors / "bc_seed0.pt").read_bytes())
    with pytest.raises(SystemExit, match=r"bc_seed1.pt is missing or differs from the file selection.json records"):
        xp.main([f"actors={changed}", f"out={tmp_path / 'out'}", *ARGS])


def test_seeds_pair_by_id_and_actors_of_two_comparisons_are_not_pooled(tmp_path):
    from fanav_trl.publish import digest

    root, chosen = tmp_path / "cmp", {}
    for method, seeds in (("bc", (0, 1)), ("iql_ca", (0, 2))):  # IQL-CA's seed 2 has no BC partner
        for seed in seeds:
            torch.manual_seed(seed)
            actor = make_actor(40, [0.0, -ROB.w_max], [ROB.v_max, ROB.w_max], hidden=(32, 32))
            chosen.setdefault(method, {})[seed] = (save_actor(actor, root / "runs" / method / f"s{seed}.pt"), 0, None)
    save_actors(root, chosen, {"dataset": "micro"}, name="micro", rule="final", robot="turtlebot")
    args = [f"actors={root / 'actors'}", "policies=", "robots=go2", "rooms=SEnv1", "dynamic=", "trials=1", "tasks=2",
            "n_boot=100"]
    assert xp.main([*args, f"out={tmp_path / 'out'}"]) == 0
    bc, ca = _rows(tmp_path / "out" / "methods.csv")
    assert (bc["method"], ca["method"]) == ("BC", "IQL-CA")
    assert ca["SR_vs_BC"] == ca["CR_vs_BC"] == ""  # seeds {0, 2} are not BC's {0, 1}: nothing is paired
    # a later comparison publishes into the same folder: its actors are not pooled with these
    other = save_actor(make_actor(40, [0.0, -ROB.w_max], [ROB.v_max, ROB.w_max], hidden=(32, 32)), root / "o.pt")
    save_actors(root, {"iql_so": {0: (other, 0, None)}}, {"dataset": "other"}, name="other", rule="final",
                robot="turtlebot")
    with pytest.raises(SystemExit, match=r"holds actors of 2 comparisons \(fingerprints .*\); pick one with "
                                         r"fingerprint=") as e:
        xp.main([*args, f"out={tmp_path / 'two'}"])
    assert "\n" not in str(e.value)
    assert xp.main([*args, f"out={tmp_path / 'one'}", f"fingerprint={digest({'dataset': 'micro'})}"]) == 0
    assert [r["method"] for r in _rows(tmp_path / "one" / "methods.csv")] == ["BC", "IQL-CA"]
    with pytest.raises(SystemExit, match=r"^actors=: no condition left to evaluate"):
        xp.main([*args, "robots=turtlebot", f"out={tmp_path / 'none'}", f"fingerprint={digest({'dataset': 'micro'})}"])
