"""recipes/factorial.py: its cell table's checks, its resume rule and its summary's numbers."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml
from conftest import load_script

fac = load_script("recipes/factorial.py", "factorial")


def _val(path: Path, n_success: int, n: int = 10, seeds: int = 2) -> None:
    """An evaluate.py-shaped folder: ``n_success`` of ``n`` tasks succeed, the others collide."""
    path.mkdir(parents=True)
    succ = [True] * n_success + [False] * (n - n_success)
    for s in range(seeds):
        ep = {"SEnv1": {"success": [succ], "collision": [[not x for x in succ]]}}
        (path / f"seed_{s}.json").write_text(json.dumps({"episodes": ep}))
    (path / "table.md").write_text("done\n")


def _table(tmp_path: Path, cells: dict) -> Path:
    cfg = {"budget": "demo", "seeds": [0, 1], "rooms": ["SEnv1"], "tasks": 10, "workers": 1,
           "out": str(tmp_path / "fac"), "cells": cells}
    path = tmp_path / "factorial.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_refuses_unknown_cells_train_keys_and_reuse(tmp_path):
    cells = {"a": {"dataset": "d", "methods": ["bc"]}}
    with pytest.raises(SystemExit, match="not in"):
        fac.load([f"config={_table(tmp_path, cells)}", "cells=b"])
    with pytest.raises(SystemExit, match="train keys"):
        fac.load([f"config={_table(tmp_path, {'a': {'dataset': 'd', 'methods': ['bc'], 'train': {'tmp': 1}}})}"])
    bad = {"a": {"dataset": "d", "methods": ["iql_ca"]},
           "b": {"dataset": "d", "methods": ["iql_ca"], "reuse": {"bc": "a"}}}
    with pytest.raises(SystemExit, match="does not train"):
        fac.load([f"config={_table(tmp_path, bad)}"])
    elsewhere = {"a": {"dataset": "d", "methods": ["bc"]},
                 "b": {"dataset": "e", "methods": ["iql_ca"], "reuse": {"bc": "a"}}}
    with pytest.raises(SystemExit, match=r"^factorial.py: cell b: reuse \{'bc': 'a'\} names a cell trained on another "
                                         "dataset; reuse only a cell with dataset: e$"):
        fac.load([f"config={_table(tmp_path, elsewhere)}"])
    with pytest.raises(SystemExit, match="^unknown setting 'cell'; known keys: config, cells, summary_only$"):
        fac.load(["cell=a"])
    with pytest.raises(SystemExit, match="^setting summary_only='maybe': expected true or false$"):
        fac.load(["summary_only=maybe"])
    with pytest.raises(SystemExit, match="does not exist"):
        fac.load([f"config={tmp_path / 'none.yaml'}"])


def test_finished_steps_are_skipped_and_the_summary_has_the_known_differences(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "metadata.json").write_text("{}")
    cells = {"base": {"dataset": str(data), "methods": ["bc", "iql_ca"]},
             "hot": {"dataset": str(data), "methods": ["iql_ca"], "train": {"temperature": 10.0},
                     "reuse": {"bc": "base"}},
             "later": {"dataset": str(tmp_path / "not_collected"), "methods": ["bc"]}}
    cfg, names, only = fac.load([f"config={_table(tmp_path, cells)}"])
    assert names == ["base", "hot", "later"] and not only
    out = Path(cfg["out"])
    for cell, methods in (("base", {"bc": 5, "iql_ca": 8}), ("hot", {"iql_ca": 10})):
        (out / cell / "train").mkdir(parents=True)
        (out / cell / "train" / "train_timing.json").write_text("{}")  # trained
        for m, k in methods.items():
            _val(out / cell / f"val_{m}", k)  # validated
        runs = [{"ess": e, "contrast_median_span": 1.0} for e in (0.5, 0.7)]
        (out / cell / "critic_actor.json").write_text(json.dumps({"critics": {"iql_ca": {"runs": runs}}}))
    assert fac.main([f"config={_table(tmp_path, cells)}"]) == 0  # only the paired step runs; "later" is skipped
    log = (out / "progress.log").read_text()
    assert "train" not in log.replace("base paired", "") and "skip later" in log
    rows = {r["cell"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert set(rows) == {"base", "hot"}
    assert float(rows["base"]["ca_minus_bc_sr_mean"]) == pytest.approx(30.0)  # 80 % - 50 %
    assert float(rows["hot"]["ca_minus_bc_sr_mean"]) == pytest.approx(50.0)  # 100 % - base's BC 50 %
    assert float(rows["hot"]["ca_minus_bc_cr_mean"]) == pytest.approx(-50.0)
    assert float(rows["hot"]["ess_iql_ca"]) == pytest.approx(0.6)
    assert "| hot |" in (out / "summary.md").read_text()
