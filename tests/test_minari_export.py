"""Minari and flat exports of a dataset folder: round trip through TorchRL's MinariExperienceReplay,
metadata, recover_environment, refusals; the flat (DSRL / OSRL) .npz's costs are the collision flags.

The tiny dataset: 6 episodes committed in the order exp(5), col(3), timeout(4), exp(6), col(2), exp(4)
(episode ids 0..5), so D_exp 15 rows, D_col 5, timeouts 4: 24 transitions, 2 collisions, 3 successes.
"""

from __future__ import annotations

import json

import minari
import numpy as np
import pytest
import tensordict
import torch
import torchrl
from tensordict import TensorDict
from torchrl.data.datasets.minari_data import MinariExperienceReplay

from fanav_trl.learn.data import DatasetError, DatasetWriter, Episode, load_dataset
from fanav_trl.minari_export import (
    CODE_PERMALINK,
    ExportError,
    export_flat,
    export_minari,
    minari_replay_buffer,
)

PLAN = (("exp", 5), ("col", 3), ("timeout", 4), ("exp", 6), ("col", 2), ("exp", 4))
ROWS = {"exp": 15, "col": 5, "timeout": 4}
MID = "fanav/tiny-v0"


def _episode(L: int, outcome: str, g: torch.Generator, regime: int) -> Episode:
    """An episode in the row layout whose next observation at t is the observation at t+1 (as the
    collector writes them); observations in [0, 1), actions inside the turtlebot's box."""
    obs = torch.rand(L + 1, 40, generator=g)
    last = torch.zeros(L, 1, dtype=torch.bool)
    last[-1] = True
    no = torch.zeros(L, 1, dtype=torch.bool)
    act = torch.rand(L, 2, generator=g) * torch.tensor([0.5, 3.0]) - torch.tensor([0.0, 1.5])
    td = TensorDict({
        "observation": obs[:-1].clone(),
        "action": act,
        "next": {
            "observation": obs[1:].clone(),
            "reward": torch.randn(L, 1, generator=g),
            "terminated": last.clone() if outcome != "timeout" else no.clone(),
            "truncated": last.clone() if outcome == "timeout" else no.clone(),
            "done": last.clone(),
            "success": last.clone() if outcome == "exp" else no.clone(),
            "collision": last.clone() if outcome == "col" else no.clone(),
        },
        "regime": torch.full((L, 1), regime, dtype=torch.int64),
    }, [L])
    return Episode(outcome=outcome, data=td, regime=regime, source=0)


def _write(path, plan=PLAN, seed=0):
    g = torch.Generator().manual_seed(seed)
    with DatasetWriter(path, {"robot": "turtlebot", "scenario": "SEnv1", "policy": "synthetic"},
                       capacity={"exp": 64, "col": 64, "timeout": 64}) as w:
        for i, (o, L) in enumerate(plan):
            w.add(_episode(L, o, g, regime=i % 3))
        w.commit()
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("data") / "ds")


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    return msg


def _truth(dataset) -> dict[tuple[int, int], dict[str, torch.Tensor]]:
    """(episode id, step) -> the transition as load_dataset gives it."""
    ds = load_dataset(dataset)
    out = {}
    for o in ("exp", "col", "timeout"):
        td = ds.data[o]
        for i in range(td.shape[0]):
            r = td[i]
            out[(int(r["episode"]), int(r["step"]))] = {
                "observation": r["observation"], "action": r["action"],
                "next_observation": r["next", "observation"], "reward": r["next", "reward"],
                "terminated": r["next", "terminated"], "truncated": r["next", "truncated"],
                "done": r["next", "done"], "collision": r["next", "collision"],
                "success": r["next", "success"], "is_exp": r["is_exp"],
            }
    return out


def _rows_of(rb) -> dict[tuple[int, int], dict[str, torch.Tensor]]:
    """(episode id, step) -> the transition as TorchRL's MinariExperienceReplay gives it."""
    td = rb[:]
    out = {}
    for i in range(td.shape[0]):
        r = td[i]
        out[(int(r["info", "episode_id"]), int(r["info", "step"]))] = {
            "observation": r["observation"], "action": r["action"],
            "next_observation": r["next", "observation"], "reward": r["next", "reward"],
            "terminated": r["next", "terminated"], "truncated": r["next", "truncated"],
            "done": r["next", "done"], "collision": r["next", "info", "collision"].reshape(1),
            "success": r["next", "info", "success"].reshape(1), "is_exp": r["info", "is_exp"].reshape(1),
        }
    return out


def test_minari_round_trip_through_torchrl(tmp_path, dataset, minari_root):
    d = export_minari(dataset, MID, root=minari_root, author="tester")
    assert (minari_root / "fanav" / "tiny-v0" / "data" / "main_data.hdf5").is_file()
    assert (d.total_episodes, d.total_steps) == (6, 24)

    # Minari's own reader: one episode per stored episode, T+1 observations, infos per step
    m = minari.load_dataset(MID)
    lengths = [L for _, L in PLAN]
    eps = list(m.iterate_episodes())
    assert [len(e.actions) for e in eps] == lengths
    assert [e.observations.shape for e in eps] == [(L + 1, 40) for L in lengths]
    e2 = eps[2]  # the timeout episode (id 2): truncated at its last step, never terminated
    assert e2.truncations.tolist() == [False, False, False, True] and not e2.terminations.any()
    e1 = eps[1]  # the col(3) episode: collision at the third step's next observation (info index 3)
    assert e1.infos["collision"].tolist() == [False, False, False, True]
    assert e1.infos["step"].tolist() == [0, 1, 2, 3] and e1.infos["episode_id"].tolist() == [1] * 4
    assert e1.infos["is_exp"].tolist() == [False] * 4 and eps[0].infos["is_exp"].all()
    assert sum(int(e.infos["success"].sum()) for e in eps) == 3

    truth = _truth(dataset)
    assert len(truth) == 24
    # first conversion (local Minari folder -> TorchRL memmap cache under tmp_path/trl), then plain TorchRL
    first = minari_replay_buffer(MID, 8, root=tmp_path / "trl", minari_root=minari_root)
    rb = MinariExperienceReplay(MID, batch_size=8, root=tmp_path / "trl", download=False)
    for buf in (first, rb):
        got = _rows_of(buf)
        assert set(got) == set(truth)  # the same 24 (episode, step) pairs
        for k, row in truth.items():
            for name, v in row.items():
                assert torch.equal(got[k][name].to(v.dtype), v), (k, name)
    assert rb.sample().shape == torch.Size([8])
    # TorchRL's own episode counter follows the export order (episode ids 0..5)
    assert torch.equal(rb[:]["episode"], rb[:]["info", "episode_id"])


def test_torchrl_0_15_first_conversion_alone_reads_zeros(tmp_path, dataset, minari_root):
    """Why minari_replay_buffer exists: TorchRL 0.15.0 fills the rows in RAM, then saves them with
    TensorDict.memmap_like (empty memmaps).  If this fails, TorchRL saves the data now: drop the patch."""
    export_minari(dataset, MID, root=minari_root)
    rb = MinariExperienceReplay(MID, batch_size=4, root=tmp_path / "plain", download=False,
                                load_from_local_minari=True)
    td = rb[:]
    assert td.shape == torch.Size([24])
    assert not td["observation"].any() and not td["action"].any() and not td["next", "reward"].any()


def test_minari_metadata_and_recover_environment(dataset, minari_root):
    export_minari(dataset, MID, root=minari_root, author="tester")
    m = minari.load_dataset(MID)
    meta = json.loads((minari_root / "fanav" / "tiny-v0" / "data" / "metadata.json").read_text())
    assert meta["author"] == ["tester"] and meta["code_permalink"] == CODE_PERMALINK
    assert f"torchrl=={torchrl.__version__}" in meta["requirements"]
    assert f"tensordict=={tensordict.__version__}" in meta["requirements"]
    assert "minari==0.5.4" in meta["requirements"] and "pybullet==3.2.7" in meta["requirements"]
    assert "2 D_col" in meta["description"] and "15 / 5 / 4 rows" in meta["description"]
    assert m.spec.env_spec.id == "fanav/SEnv1-v0"
    assert m.spec.env_spec.kwargs == {"scenario": "SEnv1", "robot": "turtlebot"}
    env = m.recover_environment()
    try:
        assert env.observation_space == m.observation_space and env.action_space == m.action_space
        obs, _ = env.reset(seed=0)
        assert obs.shape == (40,) and m.observation_space.contains(obs)
    finally:
        env.close()


def test_existing_id_refused_unless_overwrite(tmp_path, dataset, minari_root):
    export_minari(dataset, MID, root=minari_root)
    with pytest.raises(ExportError, match="exists already") as ei:
        export_minari(dataset, MID, root=minari_root)
    _one_line(ei)
    other = _write(tmp_path / "ds2", plan=(("exp", 3), ("col", 2)), seed=1)
    d = export_minari(other, MID, root=minari_root, overwrite=True)
    assert (d.total_episodes, d.total_steps) == (2, 5)
    assert minari.load_dataset(MID).total_steps == 5
    # a folder at the id's place that is not a Minari dataset is never deleted
    (minari_root / "fanav" / "mine-v0").mkdir(parents=True)
    (minari_root / "fanav" / "mine-v0" / "keep.txt").write_text("x")
    with pytest.raises(ExportError, match="not a Minari dataset") as ei:
        export_minari(dataset, "fanav/mine-v0", root=minari_root, overwrite=True)
    _one_line(ei)
    assert (minari_root / "fanav" / "mine-v0" / "keep.txt").is_file()


def test_bad_inputs_one_line_errors(tmp_path, dataset, minari_root):
    other = tmp_path / "other"
    other.mkdir()
    (other / "metadata.json").write_text(json.dumps({"schema": "d4rl.dataset"}))
    for fn in (lambda p: export_minari(p, MID, root=minari_root), lambda p: export_flat(p, tmp_path / "f.npz")):
        with pytest.raises(DatasetError, match="not a fanav_trl dataset") as ei:
            fn(other)
        _one_line(ei)
        with pytest.raises(DatasetError, match="does not exist") as ei:
            fn(tmp_path / "missing")
        _one_line(ei)
    with pytest.raises(ExportError, match="malformed Minari id") as ei:
        export_minari(dataset, "no version", root=minari_root)
    _one_line(ei)
    assert not (minari_root / MID).exists()
    # next observation != following observation: Minari's single observation sequence cannot hold it
    broken = tmp_path / "broken"
    g = torch.Generator().manual_seed(3)
    ep = _episode(4, "exp", g, 0)
    ep.data["next", "observation"][1] += 1.0
    with DatasetWriter(broken, {"robot": "turtlebot"}, capacity={"exp": 8, "col": 0, "timeout": 0}) as w:
        w.add(ep)
        w.commit()
    with pytest.raises(ExportError, match="step 1 differs from the observation at step 2") as ei:
        export_minari(broken, "fanav/broken-v0", root=minari_root)
    _one_line(ei)
    assert not (minari_root / "fanav" / "broken-v0").exists()


def test_flat_export_costs_are_collisions(tmp_path, dataset):
    out = export_flat(dataset, tmp_path / "flat" / "senv1")
    assert out == tmp_path / "flat" / "senv1.npz"
    z = np.load(out)
    assert sorted(z.files) == sorted(["observations", "next_observations", "actions", "rewards", "costs",
                                      "terminals", "timeouts", "episode_ids", "steps", "is_exp"])
    n = sum(ROWS.values())
    assert n == 24 and all(z[k].shape[0] == n for k in z.files)
    assert z["observations"].shape == (24, 40) and z["actions"].shape == (24, 2)
    # 2 collisions (the col episodes' last steps), 5 terminals (3 exp + 2 col), 1 timeout
    assert z["costs"].sum() == 2 and z["terminals"].sum() == 5 and z["timeouts"].sum() == 1
    assert z["is_exp"].sum() == ROWS["exp"]
    truth = _truth(dataset)
    for i in range(n):
        row = truth[(int(z["episode_ids"][i]), int(z["steps"][i]))]
        assert z["costs"][i] == float(row["collision"].item())
        assert np.array_equal(z["observations"][i], row["observation"].numpy())
        assert np.array_equal(z["next_observations"][i], row["next_observation"].numpy())
        assert np.array_equal(z["actions"][i], row["action"].numpy())
        assert z["rewards"][i] == row["reward"].item()
        assert z["terminals"][i] == bool(row["terminated"].item())
        assert z["timeouts"][i] == bool(row["truncated"].item())
    # rows in episode-id order, steps 0..L-1 inside each
    assert z["episode_ids"].tolist() == sum(([i] * L for i, (_, L) in enumerate(PLAN)), [])
