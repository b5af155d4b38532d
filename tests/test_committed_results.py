"""The committed comparison tables are what their committed episodes give: for each results folder with an
``episodes.json`` (every evaluation episode's outcome, per method, seed and room), rebuilding the tables
with :func:`fanav_trl.report.write_tables` and the folder's own ``n_boot`` reproduces every CSV byte for byte
(rates, std, bootstrap intervals, the paper's per-model aggregation, the paired differences; a
``paired.csv`` written before IQL-CA was a baseline and each pair appeared once lacks the IQL-CA rows and
holds the reversed BC - IQL-SO rows besides; every row it shares with the rebuilt file is equal)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import torch
import yaml
from conftest import load_script
from tensordict import TensorDict

from fanav_trl import report
from fanav_trl.evaluate import EvalResult
from fanav_trl.learn.methods import METHODS

ROOT = Path(__file__).resolve().parents[1]
compare = load_script("recipes/compare.py", "compare_for_committed_results")
FOLDERS = sorted((ROOT / p).parent for p in subprocess.run(  # tracked only: a local, stale results/demo is not
    ["git", "ls-files", "results/*/episodes.json"], cwd=ROOT, capture_output=True, text=True, check=True
).stdout.split())
TABLES = ("table.csv", "table_per_model.csv", "table_ci.csv", "paired.csv", "table_with_paper.csv")


def evals_of(episodes: dict) -> tuple[dict, list[int], list[str]]:
    by_display = {spec.display: m for m, spec in METHODS.items()}
    evals, seeds, rooms = {}, None, None
    for display, per_seed in episodes.items():
        seeds = seeds or [int(s) for s in per_seed]
        rooms = rooms or list(next(iter(per_seed.values())))
        evals[by_display[display]] = [EvalResult(episodes={r: TensorDict(
            {k: torch.tensor(v) for k, v in cols.items()}, batch_size=torch.tensor(cols["success"]).shape)
            for r, cols in per_seed[str(s)].items()}, rates={}) for s in seeds]
    return evals, seeds, rooms


def test_there_are_committed_comparisons():
    assert ROOT / "results" / "full" in FOLDERS


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_committed_tables_are_rebuilt_from_the_committed_episodes(folder, tmp_path):
    cfg = yaml.safe_load((folder / "config.yaml").read_text())
    evals, seeds, rooms = evals_of(json.loads((folder / "episodes.json").read_text()))
    assert set(evals) <= set(cfg["methods"])
    report.write_tables(tmp_path, evals, rooms, name="x", shape="x", n_boot=int(cfg["n_boot"]),
                        paper_path=compare.PAPER_TABLE, seeds=seeds)
    for name in TABLES:
        if not (folder / name).exists():
            continue
        rebuilt, committed = (tmp_path / name).read_text(), (folder / name).read_text()
        if name == "paired.csv" and rebuilt != committed:  # the older pairing (module doc)
            new, old = ({tuple(r.split(",")[:4]): r for r in t.splitlines()[1:]} for t in (rebuilt, committed))
            assert all(new[k] == old[k] for k in new.keys() & old.keys()), f"{folder.name}/{name}"
            assert {k[:2] for k in old.keys() - new.keys()} <= {("BC", "IQL-SO")}  # the reversed pair, dropped
            assert {k[1] for k in new.keys() - old.keys()} <= {"IQL-CA"}  # the baseline added since
        else:
            assert rebuilt == committed, f"{folder.name}/{name}"


def test_committed_tradeoff_tables_are_rebuilt_from_the_committed_episodes(tmp_path, monkeypatch):
    """results/full/tradeoff/ is what its recorded command gives from the committed episodes.json and the
    shield trials' committed per-seed results (nothing is evaluated): every table byte for byte."""
    folder = ROOT / "results" / "full" / "tradeoff"
    cfg = json.loads((folder / "config.json").read_text())
    tradeoff = load_script("recipes/tradeoff.py", "tradeoff_for_committed_results")
    monkeypatch.chdir(ROOT)  # the recorded paths are relative to the repository root
    argv = [f"{k}={cfg[k]}" for k in ("results", "shielded", "n_boot", "baselines") if k in cfg]
    out = tradeoff.main([*argv, f"out={tmp_path}"])
    assert list(out["ci"]) == cfg["rows"]
    for name in ("table_ci.csv", "table_ci.md", "paired.csv", "paired.md", "interventions.md"):
        assert (tmp_path / name).read_text() == (folder / name).read_text(), name
