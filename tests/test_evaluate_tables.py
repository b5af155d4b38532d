"""The evaluator's arithmetic against the paper's own Table III (no simulator needed)."""

from pathlib import Path

import numpy as np
import pytest

from fanav_trl.evaluate import format_table, overall, read_table, room_rates, write_table

PAPER = Path(__file__).resolve().parents[1] / "results" / "paper" / "table3.csv"


def test_overall_reproduces_paper_overall_column():
    table = read_table(PAPER)
    assert set(table) == {"BC", "IQL-DM", "IQL-SO", "IQL-CA"}
    for method, per_room in table.items():
        ours = overall([per_room[r] for r in ("SEnv1", "SEnv2", "SEnv3")])
        for m in ("SR", "CR", "TR"):
            mean, std = ours[m]
            # the paper rounds to 2 decimals, so agreement is to rounding of 3 rounded numbers
            assert abs(mean - per_room["Overall"][m][0]) <= 0.011, (method, m, mean)
            assert abs(std - per_room["Overall"][m][1]) <= 0.011, (method, m, std)
    # the worked example of the docstring: BC SR 82.22 +- 3.95
    bc = overall([table["BC"][r] for r in ("SEnv1", "SEnv2", "SEnv3")])["SR"]
    assert round(bc[0], 2) == 82.22 and round(bc[1], 2) == 3.95


def test_room_rates_population_std_over_trials():
    # three trials of 50 tasks with 47, 46, 48 successes -> 94, 92, 96 % -> 94.00 +- 1.63
    success = np.zeros((3, 50), bool)
    collision = np.zeros((3, 50), bool)
    for j, k in enumerate((47, 46, 48)):
        success[j, :k] = True
        collision[j, k:k + 2] = True  # 2 collisions per trial, the rest time out
    r = room_rates(success, collision)
    assert r["SR"][0] == pytest.approx(94.0)
    assert r["SR"][1] == pytest.approx(1.63299, abs=1e-4)
    assert r["CR"] == (pytest.approx(4.0), pytest.approx(0.0))
    assert r["TR"][0] == pytest.approx(2.0)
    assert sum(r[m][0] for m in ("SR", "CR", "TR")) == pytest.approx(100.0)


def test_room_rates_rejects_inconsistent_outcomes():
    s = np.ones((1, 2), bool)
    with pytest.raises(ValueError, match="both succeed and collide"):
        room_rates(s, s)


def test_table_write_read_round_trip_and_markdown(tmp_path):
    table = read_table(PAPER)
    write_table(tmp_path / "t.csv", table)
    again = read_table(tmp_path / "t.csv")
    assert again == table
    md = format_table(table)
    assert "| IQL-CA | 94.00 ± 1.63 |" in md
