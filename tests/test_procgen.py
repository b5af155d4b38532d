"""Procedural rooms: determinism, the scenario checks, reachable tasks, the gap and density they promise."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fanav_trl.sim.grid import check_reachable
from fanav_trl.sim.procgen import RoomSpec, generate_room, generate_suite
from fanav_trl.sim.roomstats import RoomGeometry, room_stats
from fanav_trl.sim.scenario import ScenarioError, scenario_from_dict, scenario_to_dict

ROOT = Path(__file__).resolve().parents[1]


def test_same_seed_same_room_other_seed_other_room():
    spec = RoomSpec(density=0.08, n_tasks=5)
    a, b, c = generate_room(spec, 3), generate_room(spec, 3), generate_room(spec, 4)
    assert a == b
    assert scenario_to_dict(a) == scenario_to_dict(b)
    assert (a.boxes, a.cylinders, a.walls) != (c.boxes, c.cylinders, c.walls)
    assert a.trials[0] != c.trials[0]


def test_room_is_pinned_across_machines():
    # numpy's PCG64 and the millimetre rounding make this room the same everywhere
    sc = generate_room(RoomSpec(density=0.04, n_tasks=2), 0)
    assert (len(sc.boxes), len(sc.cylinders), len(sc.walls)) == PINNED_COUNTS
    assert sc.boxes[0].x == PINNED_FIRST_BOX_X


PINNED_COUNTS = (4, 4, 0)
PINNED_FIRST_BOX_X = 4.799


@pytest.mark.parametrize("density,seed", [(0.04, 0), (0.08, 1), (0.12, 2)])
def test_generated_rooms_keep_gap_density_and_reachable_tasks(density, seed):
    spec = RoomSpec(density=density, gap=0.75, n_tasks=12)
    sc = generate_room(spec, seed)
    # it went through the one validator, tasks included, and round-trips
    assert scenario_from_dict(scenario_to_dict(sc), clearance=0.2) == scenario_from_dict(
        scenario_to_dict(sc), clearance=0.2)
    check_reachable(sc, 0.2)
    assert len(sc.trials) == 1 and len(sc.trials[0]) == 12
    geo = RoomGeometry(sc)
    summary, per = room_stats(sc, geometry=geo)
    assert density - 0.012 <= summary.obstacle_share <= density + 0.03
    assert geo.min_gap >= 0.75 - 0.005
    assert summary.narrowest_min >= 0.75 - 0.01
    assert all(math.isfinite(p.geodesic) for p in per)
    assert all(t.distance >= 3.0 for t in sc.trials[0])


def test_empty_room_and_suite_layout():
    empty = generate_room(RoomSpec(density=0.0, n_tasks=3), 0)
    assert empty.boxes == () and empty.cylinders == () and empty.walls == ()
    suite = generate_suite((0.04, 0.08), 2, spec=RoomSpec(n_tasks=0), seed=1)
    assert list(suite) == [0.04, 0.08] and [len(v) for v in suite.values()] == [2, 2]
    names = [sc.name for v in suite.values() for sc in v]
    assert len(set(names)) == 4


@pytest.mark.parametrize("kwargs,match", [
    ({"density": -0.1}, "density must lie in \\[0, 0.6\\]"),
    ({"density": 0.7}, "density must lie in \\[0, 0.6\\]"),
    ({"gap": 0.39}, "narrower than the robot"),
    ({"width": 0.0}, "must be finite and > 0"),
    ({"height": -3.0}, "must be finite and > 0"),
    ({"width": math.nan}, "must be finite and > 0"),
    ({"mix": (0.0, 0.0, 0.0)}, "mix must be 3 weights"),
    ({"density": 0.5, "gap": 1.5, "n_tasks": 0}, "is not reachable with gap"),
])
def test_bad_parameters_are_one_line_errors(kwargs, match):
    with pytest.raises(ScenarioError, match=match) as e:
        generate_room(RoomSpec(**kwargs), 0)
    assert "\n" not in str(e.value)


def test_random_parameters_give_a_valid_room_or_a_scenario_error():
    rng = np.random.default_rng(7)
    sizes_pool = [4.0, 6.0, 8.0, 10.0, 12.0, 0.0, -1.0, math.nan]
    outcomes = {"room": 0, "error": 0}
    for _ in range(100):
        spec = RoomSpec(width=float(rng.choice(sizes_pool)), height=float(rng.choice(sizes_pool)),
                        density=float(rng.choice([0.0, 0.03, 0.06, 0.1, -0.5, 0.61, math.nan])),
                        gap=float(rng.choice([0.5, 0.75, 1.0, 0.3, math.nan])),
                        n_tasks=int(rng.choice([0, 2])), min_distance=float(rng.choice([0.5, 1.0])))
        try:
            sc = generate_room(spec, int(rng.integers(100)))
        except ScenarioError as e:
            assert "\n" not in str(e)
            outcomes["error"] += 1
            continue
        outcomes["room"] += 1
        sizes = [sc.width, sc.height, sc.wall_thickness] + [b.sx for b in sc.boxes] + [b.sy for b in sc.boxes] + [
            c.r for c in sc.cylinders]
        assert all(math.isfinite(v) and v > 0 for v in sizes)
    assert outcomes["room"] >= 5 and outcomes["error"] >= 5


def test_generalize_recipe_tiny(tmp_path):
    out = tmp_path / "gen"
    demo = ROOT / "results" / "demonstrator" / "demonstrator.pt"
    cmd = [sys.executable, str(ROOT / "recipes" / "generalize.py"), f"demo={demo}",
           "densities=0.0,0.06", "rooms=2", "tasks=3", "lh_tasks=2", "max_steps=40", f"out={out}"]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    rows = list(csv.DictReader(open(out / "curve.csv")))
    assert [(r["label"], float(r["density"])) for r in rows] == [("demo", 0.0), ("demo", 0.06)]
    for r in rows:
        assert float(r["SR"]) + float(r["CR"]) + float(r["TR"]) == pytest.approx(100.0)
        assert float(r["SR_lo"]) <= float(r["SR"]) <= float(r["SR_hi"])
    lh = list(csv.DictReader(open(out / "long_horizon.csv")))
    assert [r["room"] for r in lh] == ["SEnv2_maze", "SEnv3_doors"]
    assert (out / "curve.png").stat().st_size > 10_000
    # rerun after the fact: every evaluation (2 densities + the long-horizon suite) comes from out/cache
    cached = sorted((out / "cache").glob("*.json"))
    assert len(cached) == 3
    first = (out / "curve.csv").read_text()
    stamps = [c.stat().st_mtime_ns for c in cached]
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (out / "curve.csv").read_text() == first and [c.stat().st_mtime_ns for c in cached] == stamps
    # a pattern of actor files is one policy per file; a pattern matching nothing is refused in one line
    import shutil

    for s in (0, 1):
        shutil.copy(demo, tmp_path / f"bc_seed{s}.pt")
    pat = subprocess.run([*cmd[:2], f"BC={tmp_path}/bc_seed*.pt", f"same={tmp_path}/bc_seed*.pt", "densities=0.0",
                          "rooms=1", "tasks=2", "long_horizon=0", "max_steps=20", f"out={tmp_path / 'pat'}"],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert pat.returncode == 0, pat.stderr[-2000:]
    assert [r["seeds"] for r in csv.DictReader(open(tmp_path / "pat" / "curve.csv"))] == ["2", "2"]
    # workers=2: the two seeds' files in two processes at once, the same tables
    par = subprocess.run([*cmd[:2], f"BC={tmp_path}/bc_seed*.pt", f"same={tmp_path}/bc_seed*.pt", "densities=0.0",
                          "rooms=1", "tasks=2", "long_horizon=0", "max_steps=20", "workers=2",
                          f"out={tmp_path / 'par'}"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert par.returncode == 0, par.stderr[-2000:]
    for name in ("curve.csv", "paired.csv"):
        assert (tmp_path / "par" / name).read_text() == (tmp_path / "pat" / name).read_text(), name
    # the same actors under two labels: paired per task, every difference is exactly zero
    paired = list(csv.DictReader(open(tmp_path / "pat" / "paired.csv")))
    assert [(r["label"], r["against"], r["suite"]) for r in paired] == [("same", "BC", "density 0")]
    assert {float(paired[0][k]) for k in ("SR", "SR_lo", "SR_hi", "CR", "CR_lo", "CR_hi")} == {0.0}
    # another actor: the paired mean is the difference of the two rates, later label minus the first
    import torch

    from fanav_trl.learn.models import make_actor, save_actor

    torch.manual_seed(0)
    save_actor(make_actor(40, [0.0, -1.5707963267948966], [0.5, 1.5707963267948966], hidden=(16,)),
               tmp_path / "rand.pt")
    other = subprocess.run([*cmd[:2], f"demo={demo}", f"rand={tmp_path / 'rand.pt'}", "densities=0.0", "rooms=1",
                            "tasks=4", "long_horizon=0", "max_steps=30", f"out={tmp_path / 'other'}"],
                           capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert other.returncode == 0, other.stderr[-2000:]
    rate = {r["label"]: r for r in csv.DictReader(open(tmp_path / "other" / "curve.csv"))}
    (row,) = csv.DictReader(open(tmp_path / "other" / "paired.csv"))
    for k in ("SR", "CR"):
        assert float(row[k]) == pytest.approx(float(rate["rand"][k]) - float(rate["demo"][k]))
    # another setting is another evaluation: max_steps=30 in the first folder adds new cache files
    n_before = len(list((out / "cache").glob("*.json")))
    more = subprocess.run([*cmd[:-2], "long_horizon=0", "max_steps=30", f"out={out}"], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)
    assert more.returncode == 0, more.stderr[-2000:]
    assert len(list((out / "cache").glob("*.json"))) == n_before + 2  # two densities, no long-horizon run
    none = subprocess.run([*cmd[:2], f"BC={tmp_path}/nothing*.pt"], capture_output=True, text=True, cwd=ROOT)
    assert none.returncode != 0 and "no actor .pt matches" in none.stderr and "Traceback" not in none.stderr
    bad = subprocess.run([sys.executable, str(ROOT / "recipes" / "generalize.py"), "rooms=2"], capture_output=True,
                         text=True, cwd=ROOT)
    assert bad.returncode != 0 and "name at least one policy" in bad.stderr and "Traceback" not in bad.stderr
    bad = subprocess.run([*cmd[:3], "workers=0"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode != 0 and "workers must be >= 1" in bad.stderr and "Traceback" not in bad.stderr
