"""recipes/paired_validation.py on evaluate.py-shaped folders with known outcomes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from conftest import load_script

pv = load_script("recipes/paired_validation.py", "paired_validation")


def _folder(path: Path, success_per_seed: list[list[bool]], collision_per_seed: list[list[bool]]) -> Path:
    path.mkdir(parents=True)
    for s, (succ, coll) in enumerate(zip(success_per_seed, collision_per_seed)):
        ep = {room: {"success": [succ], "collision": [coll]} for room in ("SEnv1", "SEnv3")}
        (path / f"seed_{s}.json").write_text(json.dumps({"episodes": ep}))
    return path


def test_rates_and_paired_differences_have_the_known_values(tmp_path):
    n = 10
    a = _folder(tmp_path / "a", [[True] * n] * 2, [[False] * n] * 2)  # 100% success
    b = _folder(tmp_path / "b", [[True] * 5 + [False] * 5] * 2, [[False] * 5 + [True] * 5] * 2)  # 50 / 50
    out = tmp_path / "res" / "paired.md"
    assert pv.main([f"A={a}", f"B={b}", "against=B", f"out={out}"]) == 0
    rows = list(csv.DictReader(open(out.with_suffix(".csv"))))
    get = {(r["kind"], r["policy"], r["room"], r["metric"]): r for r in rows}
    assert float(get[("rate", "A", "SEnv1", "SR")]["mean"]) == 100.0
    assert float(get[("rate", "B", "Overall", "CR")]["mean"]) == 50.0
    d = get[("paired", "A", "Overall", "SR")]
    assert float(d["mean"]) == pytest.approx(50.0)
    assert float(d["lo"]) <= 50.0 <= float(d["hi"])
    assert float(get[("paired", "A", "SEnv3", "CR")]["mean"]) == pytest.approx(-50.0)
    assert "A - B" in out.read_text()


def test_refuses_mismatched_folders_and_unknown_baseline(tmp_path):
    a = _folder(tmp_path / "a", [[True] * 4] * 2, [[False] * 4] * 2)
    b = _folder(tmp_path / "b", [[True] * 4] * 3, [[False] * 4] * 3)  # 3 seeds against 2
    with pytest.raises(SystemExit, match="differ in seeds"):
        pv.main([f"A={a}", f"B={b}", f"out={tmp_path / 'x.md'}"])
    with pytest.raises(SystemExit, match="not one of the labels"):
        pv.main([f"A={a}", f"C={a}", "against=Z", f"out={tmp_path / 'x.md'}"])
    with pytest.raises(SystemExit, match="no seed_"):
        pv.main([f"A={tmp_path}", f"B={a}", f"out={tmp_path / 'x.md'}"])
