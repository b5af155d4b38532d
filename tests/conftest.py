"""Shared fixtures: the small test rooms of tests/data (known geometry, see their comments)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from fanav_trl.sim.scenario import load_robot, load_scenario

torch.set_num_threads(1)

DATA = Path(__file__).resolve().parent / "data"
ROOT = Path(__file__).resolve().parents[1]


def load_script(relpath: str, name: str):
    """Import a recipe or bench script (``"recipes/collect.py"``) as module ``name`` (registered in
    ``sys.modules`` so its dataclasses resolve; its folder on ``sys.path`` for its sibling imports)."""
    path = ROOT / relpath
    sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="session")
def box_room():
    """6 x 6 m room: box centre (4, 3) size 1 x 2 m, yawed box, cylinder (2, 4.8) r 0.3 m."""
    return load_scenario(DATA / "box_room.yaml")


@pytest.fixture(scope="session")
def many_room():
    """5 x 5 m room with 25 cylinders (r 0.1 m) on a lattice: more shapes than one compound holds."""
    return load_scenario(DATA / "many_room.yaml")


@pytest.fixture(scope="session")
def turtlebot():
    return load_robot("turtlebot")
