"""recipes/critic_diagnostics.py: reads the logged scalars of a folder of runs, mean ± std over seeds."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

import critic_diagnostics  # noqa: E402


def _run(folder: Path, values: dict[str, list[tuple[int, float]]]) -> None:
    sc = folder / "logs" / "scalars"
    sc.mkdir(parents=True)
    for key, rows in values.items():
        (sc / f"{key}.csv").write_text("".join(f"{s},{v}\n" for s, v in rows))


def test_mean_and_std_over_seeds_at_given_steps(tmp_path, capsys):
    _run(tmp_path / "iql_ca" / "seed_0", {"v_exp": [(1000, 1.0), (2000, 3.0)], "ess_exp": [(2000, 0.9)]})
    _run(tmp_path / "iql_ca" / "seed_1", {"v_exp": [(1000, 2.0), (2000, 5.0)], "ess_exp": [(2000, 0.7)]})
    (tmp_path / "bc" / "seed_0" / "logs" / "scalars").mkdir(parents=True)  # BC logs no critic: skipped
    out = tmp_path / "d.md"
    assert critic_diagnostics.main([str(tmp_path), "steps=1000,2000", f"out={out}"]) == 0
    lines = [ln for ln in out.read_text().splitlines() if ln.startswith("| iql_ca")]
    assert len(lines) == 2
    cells = [c.strip() for c in lines[1].split("|")[1:-1]]
    keys = list(critic_diagnostics.KEYS)
    assert cells[:3] == ["iql_ca", "2", "2000"]
    assert cells[3 + keys.index("v_exp")] == "4.000 ± 1.000"  # mean of 3, 5; population std 1
    assert cells[3 + keys.index("ess_exp")] == "0.800 ± 0.100"
    assert cells[3 + keys.index("q_crash")] == "-"  # not logged
    assert "| bc" not in out.read_text()
    assert "iql_ca" in capsys.readouterr().out


def test_bad_input_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="not a folder"):
        critic_diagnostics.main([str(tmp_path / "missing")])
    with pytest.raises(SystemExit, match="no run folders"):
        critic_diagnostics.main([str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown setting"):
        critic_diagnostics.main([str(tmp_path), "step=3"])
