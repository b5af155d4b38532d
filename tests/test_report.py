"""fanav_trl.report: the comparison's tables from known outcomes (no simulator, no training)."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from fanav_trl import report
from fanav_trl.evaluate import EvalResult, read_table

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "results" / "paper" / "table3.csv"
TASKS = 5


def result(**rooms) -> EvalResult:
    """One seed's result: ``room=[(successes, collisions) per trial]`` over 5 tasks a trial, in that
    order (tasks 0.. succeed, the next ones collide, the rest time out)."""
    episodes = {}
    for room, trials in rooms.items():
        s = torch.zeros(len(trials), TASKS, dtype=torch.bool)
        c = torch.zeros_like(s)
        for j, (n_s, n_c) in enumerate(trials):
            s[j, :n_s] = True
            c[j, n_s:n_s + n_c] = True
        episodes[room] = TensorDict({"success": s, "collision": c, "timeout": ~(s | c),
                                     "steps": torch.full(s.shape, 7)}, batch_size=s.shape)
    return EvalResult(episodes=episodes, rates={})


# two rooms, 2 seeds x 2 trials x 5 tasks each
EVALS = {
    "bc": [result(SEnv1=[(5, 0), (4, 1)], SEnv2=[(0, 5), (0, 5)]),
           result(SEnv1=[(3, 2), (4, 0)], SEnv2=[(0, 5), (0, 5)])],
    "iql_ca": [result(SEnv1=[(5, 0), (5, 0)], SEnv2=[(5, 0), (5, 0)]),
               result(SEnv1=[(5, 0), (5, 0)], SEnv2=[(4, 0), (4, 0)])],
}
ROOMS = ["SEnv1", "SEnv2"]


def test_rates_table_pools_seeds_and_trials_with_population_std():
    t = report.rates_table(EVALS, ROOMS)
    assert list(t) == ["BC", "IQL-CA"]  # display names of fanav_trl.learn.methods.METHODS
    assert list(t["BC"]) == ["SEnv1", "SEnv2", "Overall"]
    # BC SEnv1: the 4 (seed, trial) rates 100, 80, 60, 80 -> 80 +- sqrt((400 + 0 + 400 + 0) / 4)
    assert t["BC"]["SEnv1"]["SR"] == pytest.approx((80.0, 200 ** 0.5))
    # collisions 0, 1, 2, 0 of 5 -> 0, 20, 40, 0 % -> 15 +- sqrt((225 + 25 + 625 + 225) / 4)
    assert t["BC"]["SEnv1"]["CR"] == pytest.approx((15.0, 275 ** 0.5))
    assert t["BC"]["SEnv1"]["TR"] == pytest.approx((5.0, 75 ** 0.5))  # 0, 0, 0, 1 timeouts
    assert t["BC"]["SEnv2"] == {"SR": (0.0, 0.0), "CR": (100.0, 0.0), "TR": (0.0, 0.0)}  # every task collides
    # Overall: the mean of the rooms' means, +- the mean of their stds (the paper's Overall)
    assert t["BC"]["Overall"]["SR"] == pytest.approx((40.0, 200 ** 0.5 / 2))
    assert t["IQL-CA"]["SEnv2"]["SR"] == pytest.approx((90.0, 10.0))  # 100, 100, 80, 80
    assert t["IQL-CA"]["Overall"]["SR"] == pytest.approx((95.0, 5.0))


def test_unknown_method_is_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="unknown method 'ppo'; choose one of bc, iql_dm, iql_so, iql_ca"):
        report.rates_table({"ppo": EVALS["bc"]}, ROOMS)


def test_ci_table_and_its_files(tmp_path):
    ci = report.ci_table(EVALS, ROOMS, n_boot=300)
    # an all-success room has no uncertainty; the means equal the pooled rates
    assert ci["IQL-CA"]["SEnv1"]["SR"] == (100.0, 100.0, 100.0)
    assert ci["IQL-CA"]["SEnv1"]["CR"] == (0.0, 0.0, 0.0)
    m, lo, hi = ci["BC"]["SEnv1"]["SR"]
    assert m == pytest.approx(80.0) and 0.0 <= lo < 80.0 < hi <= 100.0
    assert ci["BC"]["SEnv2"]["CR"] == (100.0, 100.0, 100.0)
    assert ci["BC"]["Overall"]["SR"][0] == pytest.approx(40.0)
    assert ci == report.ci_table(EVALS, ROOMS, n_boot=300)  # seeded: the same intervals again
    md = report.write_ci(tmp_path, ci, "Intervals")
    text = (tmp_path / "table_ci.csv").read_text()
    lines = text.split("\n")
    assert lines[0] == ("method,metric,SEnv1_mean,SEnv1_lo,SEnv1_hi,SEnv2_mean,SEnv2_lo,SEnv2_hi,"
                        "Overall_mean,Overall_lo,Overall_hi")
    assert "\r" not in text and lines[-1] == "" and len(lines) == 1 + 2 * 3 + 1
    assert lines[4] == "IQL-CA,SR,100.00,100.00,100.00," + ",".join(f"{x:.2f}" for x in ci["IQL-CA"]["SEnv2"]["SR"]) \
        + "," + ",".join(f"{x:.2f}" for x in ci["IQL-CA"]["Overall"]["SR"])
    assert md.split("\n")[:2] == ["**Intervals**", ""]
    assert "| IQL-CA | 100.0 [100.0, 100.0] | 0.0 [0.0, 0.0] | 0.0 [0.0, 0.0] |" in md
    assert (tmp_path / "table_ci.md").read_text() == md + "\n"


def test_paired_rows_known_differences(tmp_path):
    rows = report.paired_rows(EVALS, ROOMS, n_boot=300)
    # IQL-SO is absent: only the BC baseline; 1 method x (SR, CR) x (2 rooms + Overall)
    assert [(r["method"], r["baseline"], r["metric"], r["room"]) for r in rows] == [
        ("IQL-CA", "BC", m, room) for m in ("SR", "CR") for room in ("SEnv1", "SEnv2", "Overall")]
    by = {(r["metric"], r["room"]): r for r in rows}
    # SEnv1 SR: IQL-CA succeeds on all 20 episodes, BC on 16 -> +20 pp
    assert by["SR", "SEnv1"]["diff"] == pytest.approx(20.0)
    # SEnv2 SR: 18 vs 0 of 20 -> +90 pp; CR: 0 vs 20 of 20 -> -100 pp on every task, so on every resample
    assert by["SR", "SEnv2"]["diff"] == pytest.approx(90.0)
    assert (by["CR", "SEnv2"]["diff"], by["CR", "SEnv2"]["lo"], by["CR", "SEnv2"]["hi"]) == (-100.0, -100.0, -100.0)
    assert by["SR", "Overall"]["diff"] == pytest.approx(55.0)  # (20 + 90) / 2
    # each pair once: with BC, IQL-SO, IQL-CA and FISOR, every method against each earlier baseline
    four = {"bc": EVALS["bc"], "iql_so": EVALS["bc"], "iql_ca": EVALS["iql_ca"], "fisor": EVALS["iql_ca"]}
    pairs = list(dict.fromkeys((r["method"], r["baseline"]) for r in report.paired_rows(four, ROOMS, n_boot=50)))
    assert pairs == [("IQL-SO", "BC"), ("IQL-CA", "BC"), ("FISOR-style", "BC"), ("IQL-CA", "IQL-SO"),
                     ("FISOR-style", "IQL-SO"), ("FISOR-style", "IQL-CA")]
    # a method with another seed count has no pairing
    assert report.paired_rows({"bc": EVALS["bc"], "iql_ca": EVALS["iql_ca"][:1]}, ROOMS, n_boot=50) == []
    md = report.write_paired(tmp_path, rows, ROOMS, "the note")
    lines = (tmp_path / "paired.csv").read_text().split("\n")
    assert lines[0] == "method,baseline,room,metric,diff_pp,lo_pp,hi_pp"
    assert lines[5] == "IQL-CA,BC,SEnv2,CR,-100.00,-100.00,-100.00" and len(lines) == 1 + 6 + 1
    assert "| method | baseline | metric | SEnv1 | SEnv2 | Overall |" in md
    row_cr = next(x for x in md.split("\n") if "ΔCR" in x)
    assert row_cr.startswith("| IQL-CA | BC | ΔCR | ") and "| -100.0 [-100.0, -100.0] |" in row_cr
    assert md.endswith("\n\nthe note") and (tmp_path / "paired.md").read_text() == md + "\n"


def test_resolution_note_binomial_half_width():
    # one room at SR 50% for both methods, 100 episodes each: 1.96 * sqrt(2 * 0.25 / 100) = 13.86 points
    ours = {"BC": {"SEnv1": {"SR": (50.0, 0.0)}}, "IQL-CA": {"SEnv1": {"SR": (50.0, 0.0)}}}
    rows = [{"room": "Overall", "metric": "SR", "lo": -3.0, "hi": 5.0}, {"room": "Overall", "metric": "SR",
                                                                         "lo": -6.0, "hi": 6.0}]
    note = report.resolution_note(ours, ["SEnv1"], 100, "1 seed(s)", rows)
    assert "must differ by about 13.9 points" in note
    assert "the paired intervals above were ±5.0 points (median) wide" in note  # median of 4 and 6
    assert "paired intervals" not in report.resolution_note(ours, ["SEnv1"], 100, "x", [])


def test_side_by_side_interleaves_the_papers_rows(tmp_path):
    ours = report.rates_table(EVALS, ["SEnv1", "SEnv2"])
    both, note = report.side_by_side(ours, PAPER)
    assert list(both) == ["BC (ours)", "BC (paper)", "IQL-CA (ours)", "IQL-CA (paper)"]
    assert both["BC (paper)"]["SEnv1"] == read_table(PAPER)["BC"]["SEnv1"]
    assert list(both["BC (paper)"]) == ["SEnv1", "SEnv2", "Overall"]
    assert note.startswith("paper: Table III")
    same, missing = report.side_by_side(ours, tmp_path / "none.csv")
    assert same is ours and "missing" in missing


def test_sweep_rows_and_files(tmp_path):
    rows = [report.sweep_row(EVALS["iql_ca"], 0.0, 0.0, n_boot=200),
            report.sweep_row(EVALS["bc"], "natural", 0.2, n_boot=200)]
    assert (rows[0]["SR"], rows[0]["CR"], rows[0]["CR_lo"], rows[0]["CR_hi"]) == (pytest.approx(95.0), 0.0, 0.0, 0.0)
    assert rows[1]["SR"] == pytest.approx(40.0) and rows[1]["CR"] == pytest.approx(57.5)  # (15 + 100) / 2
    md = report.write_sweep(tmp_path, rows, "Sweep")
    lines = (tmp_path / "sweep.csv").read_text().split("\n")
    assert lines[0] == "rho,rho_value,SR,SR_lo,SR_hi,CR,CR_lo,CR_hi"
    assert lines[1].startswith("0.0,0.0000,95.00,") and lines[1].endswith(",0.00,0.00,0.00")
    assert lines[2].startswith("natural,0.2000,40.00,")
    assert md.split("\n")[:4] == ["**Sweep**", "", "| rho | SR | CR |", "|---|---|---|"]
    assert md.split("\n")[5].startswith("| natural (0.2000) | 40.0 [")


def test_bc_check_episodes_and_rooms_line():
    ours = report.rates_table(EVALS, ROOMS)  # BC SR in SEnv1: 80 %
    check = report.bc_check(ours, 0.95)
    assert check == {"bc_SEnv1_SR": 80.0, "data_policy_SR": 95.0, "gap_pp": 15.0, "credible": False}
    assert report.bc_line(check) == ("BC check: BC SR in SEnv1 80.0% vs the data policy's 95.0% (NOT within "
                                     "10 points: the baseline is not credible at this budget)")
    assert report.bc_check(ours, 0.85)["credible"] and report.bc_check(ours, None) is None
    assert report.bc_line(None) == ""
    eps = report.episodes_json(EVALS, [0, 1], ROOMS)
    assert list(eps) == ["BC", "IQL-CA"] and list(eps["BC"]) == ["0", "1"]
    assert eps["BC"]["1"]["SEnv1"]["success"] == [[True] * 3 + [False] * 2, [True] * 4 + [False]]
    assert eps["BC"]["0"]["SEnv2"]["steps"] == [[7] * 5] * 2
    digest = hashlib.sha256((ROOT / "envs" / "SEnv1.yaml").read_bytes()).hexdigest()[:12]
    assert report.rooms_line(["SEnv1"], ROOT) == f"Rooms: SEnv1 = `envs/SEnv1.yaml` (sha256 {digest})."


def test_tables_read_back_as_csv(tmp_path):
    """The CSV writers' files are plain csv: DictReader gives the rows back."""
    report.write_paired(tmp_path, report.paired_rows(EVALS, ROOMS, n_boot=50), ROOMS, "")
    rows = list(csv.DictReader(open(tmp_path / "paired.csv")))
    assert {r["room"] for r in rows} == {"SEnv1", "SEnv2", "Overall"} and float(rows[0]["diff_pp"]) == 20.0


def test_write_tables_writes_every_table_of_a_comparison(tmp_path):
    shape = "2 seed(s) x 2 trials x 5 tasks per room"
    ours, md = report.write_tables(tmp_path, EVALS, ROOMS, name="t", shape=shape, n_boot=100, paper_path=PAPER)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["paired.csv", "paired.md", "table.csv", "table_ci.csv",
                                                           "table_ci.md", "table_per_model.csv",
                                                           "table_with_paper.csv", "tradeoff.png"]
    assert list(read_table(tmp_path / "table_per_model.csv")) == ["BC seed 0", "BC seed 1", "IQL-CA seed 0",
                                                                  "IQL-CA seed 1"]
    assert "| BC seed 1 |" in md["per_model"] and "- IQL-CA: one model's" in md["per_model"]
    assert read_table(tmp_path / "table.csv")["BC"]["SEnv1"]["CR"] == (15.0, round(275 ** 0.5, 2))
    assert ours == report.rates_table(EVALS, ROOMS)
    assert md["ours"].startswith(f"**Ours (t: {shape}; mean ± population std over seeds x trials)**")
    assert "(20 episodes per room and method)" in md["paired"]  # 2 seeds x 2 trials x 5 tasks
    assert md["paper_note"].startswith("paper: Table III") and "| BC (paper) |" in md["both"]
    # without a baseline (BC / IQL-SO) there are no paired files
    (tmp_path / "x").mkdir()
    _, md2 = report.write_tables(tmp_path / "x", {"iql_ca": EVALS["iql_ca"]}, ROOMS, name="t", shape=shape,
                                 n_boot=50, paper_path=PAPER)
    assert md2["paired"] == "" and not (tmp_path / "x" / "paired.csv").exists()


def test_per_model_table_is_the_papers_aggregation_one_model_per_row():
    t = report.per_model_table(EVALS, ROOMS, seeds=[3, 7])
    assert list(t) == ["BC seed 3", "BC seed 7", "IQL-CA seed 3", "IQL-CA seed 7"]
    # BC seed 3, SEnv1: its 2 trials succeed 5 and 4 of 5 -> 100, 80 % -> 90 +- 10 (std over its trials only)
    assert t["BC seed 3"]["SEnv1"]["SR"] == pytest.approx((90.0, 10.0))
    assert t["BC seed 3"]["SEnv1"]["CR"] == pytest.approx((10.0, 10.0))  # 0 and 1 collisions
    assert t["BC seed 7"]["SEnv1"]["SR"] == pytest.approx((70.0, 10.0))  # 3 and 4
    assert t["BC seed 7"]["SEnv1"]["CR"] == pytest.approx((20.0, 20.0))  # 2 and 0
    assert t["BC seed 3"]["Overall"]["SR"] == pytest.approx((45.0, 5.0))  # SEnv2 always collides: (90 + 0) / 2
    note = report.per_model_note(t, report.rates_table(EVALS, ROOMS))
    # one model's Overall: SR 45 (seed 3) / 35 (seed 7), CR 55 / 60; pooled SR 40, CR (15 + 100) / 2 = 57.5;
    # one-model CR stds (10 + 0) / 2 = 5 and (20 + 0) / 2 = 10 -> 7.5; pooled (sqrt(275) + 0) / 2 = 8.3
    assert note.splitlines()[0] == ("- BC: one model's Overall SR 35.0-45.0, CR 55.0-60.0 over 2 seeds (pooled over "
                                    "seeds: SR 40.0, CR 57.5); a one-model CR std (its trials only) of 7.5 on "
                                    "average, against 8.3 over seeds x trials")
    with pytest.raises(ValueError, match=r"bc: 2 results for 3 seeds \[0, 1, 2\]"):
        report.per_model_table(EVALS, ROOMS, seeds=[0, 1, 2])
