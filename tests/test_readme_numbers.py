"""The README's headline table is what the committed result files say: every cell of its rows equals the
cell of ``results/full/tradeoff/table_ci.md`` (rates) or of ``results/full/paired.md`` /
``results/full/tradeoff/paired.md`` (paired differences) that the row names, to the printed decimal.  A new
result that changes a number fails here until the README says it too."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ("Overall SR", "Overall CR", "SEnv3 SR", "SEnv3 CR")


def md_rows(path: Path) -> list[list[str]]:
    """The cells of every table row of a markdown file (header and separator rows included)."""
    return [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in path.read_text().splitlines() if line.startswith("|")]


def rates(path: Path) -> dict[str, dict[str, str]]:
    """method -> column -> cell of a ``table_ci.md``."""
    rows = md_rows(path)
    header = rows[0]
    return {r[0]: dict(zip(header[1:], r[1:])) for r in rows[2:]}


def paired(path: Path) -> dict[tuple[str, str, str], dict[str, str]]:
    """(method, baseline, SR | CR) -> room -> cell of a ``paired.md``."""
    rows = md_rows(path)
    header = rows[0]
    return {(r[0], r[1], r[2].removeprefix("Δ")): dict(zip(header[3:], r[3:])) for r in rows[2:]}


def readme_headline() -> dict[str, list[str]]:
    """Row label -> its four cells, of the README table whose header starts with ``| policy | Overall SR``."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"^\| policy \| Overall SR \| Overall CR \| SEnv3 SR \| SEnv3 CR \|\n\|[-|]+\|\n((?:\|.*\n)+)",
                      text, re.M)
    assert block, "README.md: no headline table (| policy | Overall SR | Overall CR | SEnv3 SR | SEnv3 CR |)"
    return {r[0]: r[1:] for r in ([c.strip() for c in line.strip().strip("|").split("|")]
                                  for line in block.group(1).splitlines())}


def expected(label: str) -> list[str]:
    """The committed cells a README row label stands for."""
    ci = rates(ROOT / "results" / "full" / "tradeoff" / "table_ci.md")
    pairs = {**paired(ROOT / "results" / "full" / "tradeoff" / "paired.md"),
             **paired(ROOT / "results" / "full" / "paired.md")}
    m = re.fullmatch(r"(.+?) - (.+?) \(paired\)", label)
    if m:
        method, base = m.groups()
        cells = {metric: pairs[(method, base, metric)] for metric in ("SR", "CR")}
        return [cells[col.split()[1]][col.split()[0]] for col in COLUMNS]
    name = re.sub(r" \([^()]*\)$", "", label)  # "BC + shield (first critic, eps 0.6)" -> "BC + shield"
    return [ci[name][col] for col in COLUMNS]


def test_readme_headline_cells_are_the_committed_results():
    rows = readme_headline()
    assert {"BC", "IQL-CA (the paper's method)", "IQL-CA - BC (paired)"} <= set(rows)
    for label, cells in rows.items():
        assert cells == expected(label), f"README.md row {label!r}: {cells} != the results' {expected(label)}"
