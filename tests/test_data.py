"""fanav_trl.learn.data: outcome split, on-disk stores, crash-safe commits, load_dataset.

No simulator: a toy batched ``EnvBase`` (a 1-D walk with the key contract of fanav_trl.keys)
runs through a real ``torchrl.collectors.Collector``, and hand-built collector-shaped batches
cover the layouts the collectors produce.
"""

from __future__ import annotations

import json
import shutil
from collections import namedtuple

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from fanav_trl.learn import data as D
from fanav_trl.learn.data import (
    DatasetError,
    DatasetWriter,
    EpisodeSplitter,
    check_dataset,
    episode_slices,
    load_dataset,
)

torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------------
# a toy batched env with the fanav key contract: x += a (a in [-1, 1]); success at x >= 2,
# collision at x <= -2, truncation after 8 steps.  observation = (x, t / 8, id) where id is a
# per-episode counter so that rows can be traced back to their episode.
# ------------------------------------------------------------------------------------------------
class WalkEnv(EnvBase):
    def __init__(self, n: int = 3, max_steps: int = 8, seed: int = 0):
        super().__init__(batch_size=torch.Size([n]))
        self.n, self.max_steps = n, max_steps
        b = (n, 1)
        self.observation_spec = Composite(
            observation=Unbounded((n, 3)),
            success=Categorical(2, b, dtype=torch.bool),
            collision=Categorical(2, b, dtype=torch.bool),
            shape=(n,),
        )
        self.action_spec = Bounded(-1.0, 1.0, (n, 1))
        self.reward_spec = Unbounded(b)
        self.done_spec = Composite(
            done=Categorical(2, b, dtype=torch.bool),
            terminated=Categorical(2, b, dtype=torch.bool),
            truncated=Categorical(2, b, dtype=torch.bool),
            shape=(n,),
        )
        self.x = torch.zeros(n)
        self.t = torch.zeros(n)
        self.eid = torch.zeros(n)
        self.counter = 0
        self._set_seed(seed)

    def _obs(self):
        return torch.stack([self.x, self.t / self.max_steps, self.eid], -1)

    def _reset(self, td):
        mask = torch.ones(self.n, dtype=torch.bool) if td is None or "_reset" not in td.keys() \
            else td.get("_reset").reshape(self.n)
        for i in torch.nonzero(mask).flatten().tolist():
            self.x[i] = 0.0
            self.t[i] = 0.0
            self.eid[i] = self.counter
            self.counter += 1
        z = torch.zeros(self.n, 1, dtype=torch.bool)
        return TensorDict({"observation": self._obs(), "success": z.clone(), "collision": z.clone(),
                           "done": z.clone(), "terminated": z.clone(), "truncated": z.clone()},
                          self.batch_size)

    def _step(self, td):
        a = td.get("action").reshape(self.n)
        self.x = self.x + a
        self.t = self.t + 1
        succ = (self.x >= 2).unsqueeze(-1)
        coll = (self.x <= -2).unsqueeze(-1)
        term = succ | coll
        trunc = (self.t >= self.max_steps).unsqueeze(-1) & ~term
        rew = torch.where(succ, 10.0, torch.where(coll, -10.0, 0.0))
        return TensorDict({"observation": self._obs(), "success": succ, "collision": coll,
                           "reward": rew, "done": term | trunc, "terminated": term, "truncated": trunc},
                          self.batch_size)

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def collect_toy(n=3, frames_per_batch=21, batches=12, seed=0):
    env = WalkEnv(n=n, seed=seed)
    col = Collector(env, None, frames_per_batch=frames_per_batch, total_frames=frames_per_batch * batches)
    out = [b.clone() for b in col]
    col.shutdown()
    return out


Truth = namedtuple("Truth", "outcome length")


def truth_from_batches(batches):
    """Independent reference: per episode id (observation[..., 2]) its outcome and length, read
    row by row from the concatenated [N, T_total] stream."""
    full = torch.cat(batches, dim=-1)
    eps = {}
    for i in range(full.shape[0]):
        row = full[i]
        for t in range(row.shape[0]):
            eid = int(row["observation"][t, 2])
            L = eps.get(eid, Truth(None, 0)).length + 1
            outcome = None
            if row["next", "done"][t]:
                outcome = "col" if row["next", "collision"][t] else "exp" if row["next", "success"][t] \
                    else "timeout"
            eps[eid] = Truth(outcome, L)
    return {k: v for k, v in eps.items() if v.outcome is not None}


@pytest.fixture(scope="module")
def toy_batches():
    return collect_toy()


# ------------------------------------------------------------------------------------------------
def _check_episodes(episodes, truth):
    got = {}
    for ep in episodes:
        obs = ep.data["observation"]
        eid = int(obs[0, 2])
        assert (obs[:, 2] == eid).all(), "rows of two episodes mixed"
        assert eid not in got, "episode returned twice"
        got[eid] = ep
        L = len(ep)
        # continuity inside the episode: next observation of t is the observation of t+1
        assert torch.equal(ep.data["next", "observation"][:-1], obs[1:])
        assert torch.equal(ep.data["step"].flatten(), torch.arange(L))
        assert ep.data["next", "done"].flatten().tolist() == [False] * (L - 1) + [True]
        assert ep.data["is_exp"].flatten().tolist() == [ep.outcome == "exp"] * L
    assert {k: (v.outcome, len(v)) for k, v in got.items()} == {k: tuple(v) for k, v in truth.items()}
    return got


def test_splitter_real_collector_nt_batches(toy_batches):
    b0 = toy_batches[0]
    assert b0.batch_size == torch.Size([3, 7]) and b0.names[-1] == "time"
    truth = truth_from_batches(toy_batches)
    sp = EpisodeSplitter()
    episodes = [e for b in toy_batches for e in sp.add(b)]
    got = _check_episodes(episodes, truth)
    # some episodes spanned two (or more) collector batches of 7 steps and came out whole
    assert any(len(e) > 7 for e in got.values()) or any(
        int(e.data["observation"][0, 1] * 8) != 0 for e in got.values())
    spanning = [e for e in got.values() if len(e) >= 2]
    assert len(spanning) > 0
    # every outcome is represented in this seeded run
    assert {e.outcome for e in episodes} == {"exp", "col", "timeout"}
    assert sp.running_episodes <= 3


def test_splitter_spanning_episode_counts(toy_batches):
    """Episodes whose rows sit in several batches are returned once, whole, by the batch they end in."""
    first_batch = {}
    for k, b in enumerate(toy_batches):
        for eid in b["observation"][..., 2].flatten().long().tolist():
            first_batch.setdefault(eid, k)
    sp = EpisodeSplitter()
    crossing = 0
    for k, b in enumerate(toy_batches):
        for e in sp.add(b):
            fb = first_batch[int(e.data["observation"][0, 2])]
            assert e.first_batch == fb
            crossing += fb < k
        assert sp.running_started_before(k + 1) == sp.running_episodes
    assert crossing >= 3
    total = sum(len(e) for e in EpisodeSplitter().add(torch.cat(toy_batches, -1)))
    sp2 = EpisodeSplitter()
    stored = sum(len(e) for b in toy_batches for e in sp2.add(b))
    assert stored == total and stored + sp2.running_rows == 3 * 7 * len(toy_batches)


def test_splitter_flat_and_stream_layouts_agree(toy_batches):
    truth = truth_from_batches(toy_batches)
    flat = EpisodeSplitter()
    eps_flat = [e for b in toy_batches for e in flat.add(b.reshape(-1))]  # [N*T] with traj_ids
    _check_episodes(eps_flat, truth)
    streams = EpisodeSplitter()
    eps_stream = [e for b in toy_batches for e in streams.add(b.exclude("collector"))]  # no ids
    _check_episodes(eps_stream, truth)
    # multi-worker stacked layout [W, N, T]: two copies with offset traj ids behave like 2W envs
    b2 = [torch.stack([b, b.clone()], 0) for b in toy_batches]
    for b in b2:
        b[1]["collector", "traj_ids"] += 10_000
    sp = EpisodeSplitter()
    eps2 = [e for b in b2 for e in sp.add(b)]
    assert len(eps2) == 2 * len(truth)


def test_splitter_skips_preempted_frames(toy_batches):
    b = toy_batches[0].clone()
    b["collector", "traj_ids"][0] = -1  # env 0 was preempted this batch
    sp = EpisodeSplitter()
    eps = sp.add(b)
    assert all(int(e.data["observation"][0, 2]) not in b["observation"][0, :, 2].tolist() for e in eps)


def test_splitter_regime_and_extra_keys(toy_batches):
    sp = EpisodeSplitter(extra_keys=("flag",))
    eps = []
    for b in toy_batches:
        b = b.clone()
        # regime = 3 from step 2 on (a mid-episode switch); the episode keeps its last value
        t = (b["observation"][..., 1] * 8).round().long()
        b.set("regime", (t >= 2).long().unsqueeze(-1) * 3)
        b.set("flag", (t >= 2).unsqueeze(-1))
        eps += sp.add(b)
    for e in eps:
        want = 3 if len(e) >= 3 else 0
        assert e.regime == want and (e.data["regime"] == want).all()
        assert e.data["flag"].flatten().tolist() == [t >= 2 for t in range(len(e))]


# ------------------------------------------------------------------------------------------------
CFG = {"scenario": "toy", "seed": 0, "policy": "random"}
CAP = {"exp": 400, "col": 400, "timeout": 400}


def _write_all(path, episodes, every=5, cfg=CFG, cap=CAP):
    with DatasetWriter(path, cfg, capacity=cap, durable=False) as w:
        for i, e in enumerate(episodes):
            w.add(e)
            if i % every == every - 1:
                w.commit(state={"i": i + 1})
        w.commit(state={"i": len(episodes)}, complete=True)
        return w.counts


def test_writer_load_roundtrip(tmp_path, toy_batches):
    sp = EpisodeSplitter()
    episodes = [e for b in toy_batches for e in sp.add(b)]
    counts = _write_all(tmp_path / "ds", episodes)
    want = {o: sum(len(e) for e in episodes if e.outcome == o) for o in D.OUTCOMES}
    assert counts == want
    ds = load_dataset(tmp_path / "ds")
    assert {o: len(ds[o]) for o in D.OUTCOMES} == want
    summ = check_dataset(ds)
    assert {o: summ[o]["episodes"] for o in D.OUTCOMES} == {
        o: sum(e.outcome == o for e in episodes) for o in D.OUTCOMES}
    # rows identical to what went in, episode ids in add order, unique across stores
    ids = []
    for o in D.OUTCOMES:
        mine = [e for e in episodes if e.outcome == o]
        td = ds.data[o]
        for e, sl in zip(mine, episode_slices(td)):
            assert torch.equal(td[sl]["observation"], e.data["observation"])
            assert torch.equal(td[sl]["action"], e.data["action"])
            assert torch.equal(td[sl]["next", "reward"], e.data["next", "reward"])
            ids.append(int(td[sl]["episode"][0]))
        assert (td["is_exp"] == (o == "exp")).all()
        if o == "exp":
            assert (td["next", "reward"][td["next", "done"]] == 10).all()
        if o == "col":
            assert (td["next", "reward"][td["next", "done"]] == -10).all()
    assert sorted(ids) == list(range(len(episodes)))
    # D_exp episodes end in success, D_col ones in collision, terminal flags right
    last = ds.data["exp"][ds.data["exp"]["next", "done"].flatten()]
    assert last["next", "success"].all() and last["next", "terminated"].all()
    last = ds.data["col"][ds.data["col"]["next", "done"].flatten()]
    assert last["next", "collision"].all() and last["next", "terminated"].all()
    last = ds.data["timeout"][ds.data["timeout"]["next", "done"].flatten()]
    assert last["next", "truncated"].all() and not last["next", "terminated"].any()
    # no transition twice: (episode, step) pairs are unique over the whole dataset
    pairs = torch.cat([torch.cat([ds.data[o]["episode"], ds.data[o]["step"]], -1) for o in D.OUTCOMES])
    assert torch.unique(pairs, dim=0).shape[0] == pairs.shape[0] == sum(want.values())
    # the replay buffers sample rows; in_memory copies give the same rows
    ds.exp._batch_size = None
    s = ds.exp.sample(16)
    assert s.batch_size == torch.Size([16]) and s["is_exp"].all()
    mem = load_dataset(tmp_path / "ds", in_memory=True, batch_size=8)
    assert len(mem.col) == want["col"] and mem.col.sample().batch_size == torch.Size([8])
    assert ds.metadata["complete"] and ds.metadata["versions"]["torchrl"]
    assert set(ds.metadata["versions"]) == {"torch", "torchrl", "tensordict", "numpy", "fanav_trl"}


def test_crash_before_commit_loses_nothing_committed(tmp_path, toy_batches):
    sp = EpisodeSplitter()
    episodes = [e for b in toy_batches for e in sp.add(b)]
    half = len(episodes) // 2
    path = tmp_path / "ds"
    w = DatasetWriter(path, CFG, capacity=CAP, durable=True)
    for e in episodes[:half]:
        w.add(e)
    w.commit(state={"next": half})
    committed = w.counts
    # the "crash": rows of three more episodes are written to the memmaps, counts never committed,
    # and a torn metadata.json.tmp is left behind
    for e in episodes[half:half + 3]:
        w.add(e)
    (path / "metadata.json.tmp").write_text('{"torn": ')
    w._unlock()  # the process dies: its lock goes away
    del w
    ds = load_dataset(path)
    assert ds.counts == committed
    check_dataset(ds)
    # resume: reopen with the same config, continue from the committed state
    w = DatasetWriter(path, CFG, capacity=CAP, durable=True)
    assert w.counts == committed and w.state == {"next": half}
    for e in episodes[w.state["next"]:]:
        w.add(e)
    w.commit(state={"next": len(episodes)})
    w.close()
    ds = load_dataset(path)
    want = {o: sum(len(e) for e in episodes if e.outcome == o) for o in D.OUTCOMES}
    assert ds.counts == want
    summ = check_dataset(ds)  # no duplicate episode ids, steps contiguous, flags right
    assert sum(summ[o]["episodes"] for o in D.OUTCOMES) == len(episodes)
    obs = torch.cat([ds.data[o]["observation"][:, 2] for o in D.OUTCOMES]).long()
    rows_per_id = torch.bincount(obs)
    for e in episodes:  # every episode stored exactly once, with all its rows
        assert rows_per_id[int(e.data["observation"][0, 2])] == len(e)


def test_timeout_store_full_drops_and_counts(tmp_path, toy_batches):
    sp = EpisodeSplitter()
    episodes = [e for b in toy_batches for e in sp.add(b)]
    cap = {"exp": 400, "col": 400, "timeout": 8}
    with DatasetWriter(tmp_path / "ds", CFG, capacity=cap, durable=False) as w:
        kept = [w.add(e) for e in episodes if e.outcome == "timeout"]
        w.commit()
        assert w.counts["timeout"] <= 8 and w.meta["dropped"]["timeout"] == kept.count(False) > 0
    with DatasetWriter(tmp_path / "ds2", CFG, capacity={"exp": 3, "col": 400, "timeout": 0}) as w:
        with pytest.raises(DatasetError, match="exp store .* is full"):
            for e in episodes:
                if e.outcome == "exp":
                    w.add(e)


# ------------------------------------------------------------------------------------------------
def _one_line(excinfo):
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


def test_refuses_other_config(tmp_path, toy_batches):
    eps = EpisodeSplitter().add(toy_batches[0]) + EpisodeSplitter().add(toy_batches[1])
    _write_all(tmp_path / "ds", eps)
    with pytest.raises(DatasetError) as ei:
        DatasetWriter(tmp_path / "ds", {**CFG, "seed": 1}, capacity=CAP)
    assert "seed (0 != 1)" in _one_line(ei) and "new folder" in str(ei.value)
    with pytest.raises(DatasetError, match="capacity"):
        DatasetWriter(tmp_path / "ds", CFG, capacity={**CAP, "col": 1})
    # a second writer while the first holds the folder
    w = DatasetWriter(tmp_path / "ds", CFG, capacity=CAP)
    with pytest.raises(DatasetError, match="another process"):
        DatasetWriter(tmp_path / "ds", CFG, capacity=CAP)
    w.close()


def test_schema_and_folder_errors(tmp_path, toy_batches):
    eps = EpisodeSplitter().add(toy_batches[0])
    _write_all(tmp_path / "ds", eps)
    meta = json.loads((tmp_path / "ds" / "metadata.json").read_text())
    meta["schema_version"] = 99
    (tmp_path / "ds" / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError) as ei:
        load_dataset(tmp_path / "ds")
    assert "schema version 99" in _one_line(ei)
    with pytest.raises(DatasetError, match="schema version 99"):  # the writer refuses it too
        DatasetWriter(tmp_path / "ds", CFG, capacity=CAP)
    meta["schema"] = "something.else"
    (tmp_path / "ds" / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="not a fanav_trl dataset"):
        load_dataset(tmp_path / "ds")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("hi")
    with pytest.raises(DatasetError) as ei:
        load_dataset(tmp_path / "other")
    assert "no metadata.json" in _one_line(ei)
    with pytest.raises(DatasetError, match="not a dataset"):
        DatasetWriter(tmp_path / "other", CFG, capacity=CAP)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "missing")


def test_not_enough_disk(tmp_path, toy_batches, monkeypatch):
    eps = EpisodeSplitter().add(toy_batches[0])
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**6, 10**6 - 1000, 1000))
    w = DatasetWriter(tmp_path / "ds", CFG, capacity=CAP)
    with pytest.raises(DatasetError) as ei:
        w.add(eps[0])
    msg = _one_line(ei)
    row_bytes = D.row_bytes(D.row_layout(w._row_template(eps[0].data)))
    assert f"need {1200 * row_bytes} bytes" in msg and "1000 bytes free" in msg
    assert not (tmp_path / "ds" / "exp").exists()  # nothing allocated
    w.close()


def test_bad_batches(toy_batches):
    sp = EpisodeSplitter()
    with pytest.raises(DatasetError, match=r"lacks keys \['next.success'\]"):
        sp.add(toy_batches[0].exclude(("next", "success")))
    with pytest.raises(DatasetError, match="traj_ids"):
        sp.add(toy_batches[0].exclude("collector").reshape(-1))
    bad = toy_batches[0].clone()
    d = bad["next", "done"] & ~bad["next", "truncated"]
    bad["next", "terminated"][d] = False
    with pytest.raises(DatasetError, match="terminated"):
        EpisodeSplitter().add(bad)
    with pytest.raises(DatasetError, match="keep_scan"):
        EpisodeSplitter(keep_scan=True).add(toy_batches[0])
