"""Every docstring example in the package runs: each module of ``fanav_trl`` whose source holds a
``>>>`` line is run with :mod:`doctest` (the examples a user copies, e.g. the LossModules'
``FailureAwareIQLLoss`` / ``FeasibilityIQLLoss`` / ``DWBCLoss``, must not rot)."""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "fanav_trl"
MODULES = sorted(".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
                 for p in PACKAGE.rglob("*.py") if ">>> " in p.read_text())


def test_the_examples_a_user_reads_first_are_among_them():
    for name in ("fanav_trl.learn.losses", "fanav_trl.learn.buffers", "fanav_trl.learn.feasibility",
                 "fanav_trl.learn.dwbc", "fanav_trl.learn.risk", "fanav_trl.shield", "fanav_trl.deploy.observation"):
        assert name in MODULES, name
    assert len(MODULES) >= 30


@pytest.mark.parametrize("name", MODULES)
def test_module_examples_run(name):
    res = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert res.attempted > 0 and res.failed == 0, f"{name}: {res.failed} of {res.attempted} examples failed"
