"""fanav_trl.diagnostics and the checkpoint part of recipes/critic_diagnostics.py: numbers a reader can check."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fanav_trl import diagnostics as dg
from fanav_trl.learn.data import DatasetWriter, Episode
from fanav_trl.learn.models import load_actor, make_actor
from fanav_trl.learn.training import Run, TrainConfig, diagnostics, synthetic_rows, train
from fanav_trl.sim.env import NavSim
from fanav_trl.sim.scenario import Task

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

import critic_diagnostics  # noqa: E402

torch.set_num_threads(1)

LOW, HIGH = (0.0, -math.pi / 2), (0.5, math.pi / 2)
TINY = dict(hidden=(32, 32), batch_size=32, progress=False, steps_per_epoch=10, checkpoint_every=1, log_every=10)


# ---------------------------------------------------------------------------------------- action contrast


def test_action_contrast_finds_the_known_optimum_cell():
    g = torch.Generator().manual_seed(0)
    n = 60
    obs = torch.randn(n, 3, generator=g)
    a_star = torch.stack([0.25 + 0.1 * torch.tanh(obs[:, 0]), 0.8 * torch.sin(obs[:, 1])], -1)  # known optimum
    dv, dw = dg.offsets(0.1, 0.6, 5, 7)  # dv = -0.1, -0.05, 0, 0.05, 0.1; dw = -0.6 ... 0.6 in steps of 0.2
    iv = torch.randint(0, 5, (n,), generator=g)
    iw = torch.randint(0, 7, (n,), generator=g)
    iv[:10], iw[:10] = 2, 3  # ten states whose data action is already optimal
    off = torch.stack([torch.tensor(dv, dtype=torch.float32)[iv], torch.tensor(dw, dtype=torch.float32)[iw]], -1)
    a_data = a_star - off  # so a* = a_data + (dv[iv], dw[iw]) lies on the grid

    def q_fn(o, a):  # Q(s, a) = -||a - a*(s)||^2
        target = torch.stack([0.25 + 0.1 * torch.tanh(o[:, 0]), 0.8 * torch.sin(o[:, 1])], -1)
        return -((a - target) ** 2).sum(-1)

    res = dg.action_contrast(q_fn, obs, a_data, dv, dw, LOW, HIGH)
    assert res.q.shape == (n, 5, 7) and res.actions.shape == (n, 5, 7, 2) and res.data_cell == (2, 3)
    assert torch.equal(res.best, torch.stack([iv, iw], -1))  # exactly the optimum's cell, every state
    assert torch.equal(res.moved, (iv != 2) | (iw != 3))
    torch.testing.assert_close(res.gap, (off**2).sum(-1), atol=1e-6, rtol=0)  # Q(best) = 0, Q(data) = -|off|^2
    assert res.summary()["share_moved"] == pytest.approx(float(((iv != 2) | (iw != 3)).float().mean()))
    assert res.summary()["n"] == n
    with pytest.raises(ValueError, match="offset 0"):
        dg.action_contrast(q_fn, obs, a_data, [0.1, 0.2], dw, LOW, HIGH)


def test_near_obstacle_reads_the_lidar_sectors():
    obs = torch.ones(3, 40)
    obs[0, 5] = 0.05  # 0.25 m
    obs[1, 36] = 0.01  # goal distance, not a sector
    assert dg.near_obstacle(obs, 0.1).tolist() == [True, False, False]


# ---------------------------------------------------------------------------------------- weights, neighbours


def test_ess_of_uniform_one_hot_and_known_weights():
    assert dg.ess(torch.ones(50)) == pytest.approx(1.0)
    one_hot = torch.zeros(50)
    one_hot[7] = 3.0
    assert dg.ess(one_hot) == pytest.approx(1 / 50)
    assert dg.ess([1.0, 3.0]) == pytest.approx(16 / (2 * 10))  # (1 + 3)^2 / (2 (1 + 9)) = 0.8
    w = dg.actor_weights(torch.tensor([0.0, math.log(2.0), 10.0]), beta=1.0)
    torch.testing.assert_close(w, torch.tensor([1.0, 2.0, 100.0]))  # exp(A), clamped at 100


def _clusters(n_clusters, per, dim=5, seed=0):
    rng = np.random.default_rng(seed)
    centres = 100.0 * rng.standard_normal((n_clusters, dim))
    obs = np.repeat(centres, per, 0) + 1e-3 * rng.standard_normal((n_clusters * per, dim))
    return obs, np.repeat(np.arange(n_clusters), per)


def test_neighbour_spread_zero_when_neighbours_share_the_feature_and_known_value():
    obs, cid = _clusters(20, 5)
    adv = 0.5 * cid  # A depends only on the cluster, which a state's 5 nearest neighbours share
    res = dg.neighbour_spread(obs, adv, k=5, sample=None)
    assert res.spread == pytest.approx(0.0, abs=1e-12) and res.global_std == pytest.approx(np.std(adv))
    # clusters of 4 with A = 10 c + (0, 0, 2, 2): every neighbourhood's std is 1, the global std ~ 57.7
    obs, cid = _clusters(30, 4, seed=1)
    adv = 10.0 * cid + np.tile([0.0, 0.0, 2.0, 2.0], 30)
    res = dg.neighbour_spread(obs, adv, k=4, sample=None)
    assert res.spread == pytest.approx(1.0) and res.global_std == pytest.approx(np.std(adv))
    assert res.k == 4 and res.ratio == pytest.approx(1.0 / np.std(adv)) and res.radius < 0.01
    rows, idx, dist = dg.nearest_neighbours(obs, k=4, sample=10, seed=3)
    assert len(rows) == 10 and (idx[:, 0] == rows).all() and (dist[:, 0] == 0).all()  # the row itself first


# ---------------------------------------------------------------------------------------- policy distance


def test_policy_distance_zero_to_itself_and_the_normalised_shift():
    torch.manual_seed(0)
    pi = dg.deterministic(make_actor(40, LOW, HIGH, (16, 16)))
    obs = torch.rand(100, 40)
    shift = torch.tensor([0.05, 0.3])

    def shifted(o):
        return pi(o) + shift

    expected = math.hypot(0.05 / 0.5, 0.3 / math.pi)
    assert dg.policy_distance(pi, pi, obs, LOW, HIGH) == 0.0
    assert dg.policy_distance(pi, shifted, obs, LOW, HIGH) == pytest.approx(expected, rel=1e-5)
    table = dg.policy_distances({"bc": {0: pi, 1: shifted}, "iql_ca": {0: pi}}, obs, LOW, HIGH)
    assert table["bc"]["seed_spread"] == pytest.approx(expected, rel=1e-5) and table["bc"]["pairs"] == 1
    assert table["iql_ca"]["same_seed"] == 0.0
    assert table["iql_ca"]["cross_seed"] == pytest.approx(expected, rel=1e-5)


# ---------------------------------------------------------------------------------------- observations, value map


def test_observations_at_equal_the_envs_own_and_value_map_masks_obstacles(box_room, tmp_path):
    task = Task(1.0, 1.0, 0.3, 5.0, 5.0)
    env = NavSim(box_room, tasks=[task], check_reachable=False)
    want = env.reset()["observation"][0]
    env.close()
    sim = dg.make_sim(box_room, num_envs=3)
    got = dg.observations_at(sim, np.array([[1.0, 1.0, 0.3]] * 5), np.array([5.0, 5.0]))  # 2 batches, padded
    sim.close()
    np.testing.assert_array_equal(got, np.repeat(want[None], 5, 0))

    def v_fn(o):  # = goal distance / 10 m when heading at the goal with v = w = 0
        return o[:, 36] + o[:, 37].abs() + o[:, 38].abs() + o[:, 39].abs()

    goal = (1.0, 5.0)
    m = dg.value_map(v_fn, box_room, goal, resolution=0.5)
    assert m.values.shape == (12, 12) and m.xs[0] == 0.25 and m.ys[-1] == 5.75 and m.extent == (0, 6, 0, 6)
    X, Y = np.meshgrid(m.xs, m.ys)
    blocked = box_room.signed_distance(np.stack([X, Y], -1)) < 0.2  # the robot disc would overlap
    assert np.isnan(m.values[blocked]).all() and np.isfinite(m.values[~blocked]).all()
    assert np.isnan(m.values[6, 8])  # cell centre (4.25, 3.25): inside the box at (4, 3), 1 x 2 m
    d = np.hypot(X - goal[0], Y - goal[1]) / 10.0
    np.testing.assert_allclose(m.values[~blocked], d[~blocked], atol=1e-6)
    two = dg.value_map({"a": v_fn, "b": lambda o: 2 * v_fn(o)}, box_room, goal, resolution=0.5)
    np.testing.assert_allclose(two["b"].values, 2 * two["a"].values, atol=1e-6)
    png = dg.save_value_maps(tmp_path / "vm.png", box_room, two)
    assert png.stat().st_size > 1000
    states = dg.sample_states(box_room, 6, seed=1)
    assert states.shape == (6, 40) and (states[:, :36] <= 1).all() and (np.abs(states[:, 37:]) <= 1).all()


# ---------------------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def data():
    def rows(n, outcome, seed, first=0):
        r = synthetic_rows(n, outcome, obs_dim=40, seed=seed, first_episode=first)
        r["observation"].clamp_(0, 1)
        r["next", "observation"].clamp_(0, 1)
        return r

    return {"exp": rows(40, "exp", 0), "col": rows(10, "col", 1, 1000)}


def test_checkpoint_loader_round_trips_a_real_run(tmp_path, data):
    cfg = TrainConfig(method="iql_ca", run_dir=str(tmp_path / "ca"), steps=20, ratio=0.2, temperature=3.0, **TINY)
    train(cfg, data)
    m = dg.load_run(tmp_path / "ca")
    assert (m.method, m.seed, m.step, m.obs_dim, m.beta) == ("iql_ca", 0, 20, 40, 3.0)
    assert dg.checkpoint_steps(tmp_path / "ca") == [10, 20] and dg.load_run(tmp_path / "ca", 10).step == 10
    with pytest.raises(FileNotFoundError, match=r"step 15; on disk: \[10, 20\]"):
        dg.load_run(tmp_path / "ca", 15)
    # the loss module of that checkpoint, as training holds it
    run = Run(cfg, data, torch.device("cpu"))
    path = tmp_path / "ca" / "checkpoints" / "ckpt_00000020.pt"
    run.load_state_dict(torch.load(path, weights_only=True), path)
    loss, probe = run.loss, run.probes["exp"]
    with torch.no_grad():
        td = probe.select("observation").clone()
        with loss.value_network_params.to_module(loss.value_network):
            v_loss = loss.value_network(td)["state_value"].squeeze(-1)
        sel = run.prep(probe.clone()).select(*loss.qvalue_network.in_keys)
        q_tgt = loss._vmap_qvalue_networkN0(sel, loss.target_qvalue_network_params)["state_action_value"].squeeze(-1)
        q_on = loss._vmap_qvalue_networkN0(sel.clone(), loss.qvalue_network_params)["state_action_value"].squeeze(-1)
    obs, act = probe["observation"], probe["action"]
    torch.testing.assert_close(m.v(obs), v_loss, atol=1e-6, rtol=0)
    torch.testing.assert_close(m.q_all(obs, sel["action"]), q_tgt, atol=1e-6, rtol=0)
    torch.testing.assert_close(m.q_all(obs, sel["action"], target=False), q_on, atol=1e-6, rtol=0)
    assert not torch.allclose(q_tgt, q_on)  # the target nets lag behind: they really are two sets
    logged = diagnostics(run)
    a = m.advantage(obs, act)
    assert dg.ess(dg.actor_weights(a, m.beta)) == pytest.approx(logged["ess_exp"], abs=1e-6)
    assert float(a.std()) == pytest.approx(logged["adv_exp_std"], abs=1e-6)
    assert float(m.v(obs).mean()) == pytest.approx(logged["v_exp"], abs=1e-6)
    saved = load_actor(tmp_path / "ca" / "actors" / "actor_00000020.pt")
    torch.testing.assert_close(m.act(obs), dg.deterministic(saved)(obs), atol=0, rtol=0)
    train(TrainConfig(method="bc", run_dir=str(tmp_path / "bc"), steps=10, **TINY), data)
    bc = dg.load_run(tmp_path / "bc")
    assert bc.method == "bc" and not bc.has_critic and bc.act(obs).shape == (obs.shape[0], 2)
    with pytest.raises(ValueError, match="no critic"):
        bc.v(obs)
    # the shield's IQL score from this run: V - min over the twin (target, or online) Q
    from fanav_trl.shield import IQLScore

    score = IQLScore.from_run(m)
    assert score.obs_dim == 40
    torch.testing.assert_close(score(obs, sel["action"]), v_loss - q_tgt.amin(0), atol=1e-6, rtol=0)
    torch.testing.assert_close(IQLScore.from_run(m, target=False)(obs, sel["action"]), v_loss - q_on.amin(0),
                               atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="has no critics"):
        IQLScore.from_run(bc)


# ---------------------------------------------------------------------------------------- recipe


def _dataset(path: Path, data) -> Path:
    with DatasetWriter(path, {"robot": "turtlebot", "policy": "synthetic"},
                       capacity={"exp": 320, "col": 80, "timeout": 0}, durable=False) as w:  # fmt: skip
        for outcome in ("exp", "col"):
            rows = data[outcome]
            for e in range(rows.shape[0] // 8):
                ep = rows[e * 8 : (e + 1) * 8].exclude("episode", "is_exp")
                ep.set("regime", torch.zeros(8, 1, dtype=torch.int64))
                w.add(Episode(outcome=outcome, data=ep, regime=0, source=e))
        w.commit()
    return path


def test_recipe_writes_report_figure_and_numbers_on_a_compare_folder(tmp_path, data):
    ds = _dataset(tmp_path / "ds", data)
    root = tmp_path / "runs"
    for method in ("bc", "iql_ca", "iql_so"):
        for seed in (0, 1):
            train(TrainConfig(method=method, seed=seed, run_dir=str(root / method / f"seed_{seed}"), steps=10,
                              ratio=0.2, dataset=str(ds), **TINY))  # fmt: skip
    out = tmp_path / "res" / "critic.md"
    argv = [str(root), f"dataset={ds}", f"out={out}", "pool=200", "sample=50", "k=4", "tasks=3", "max_steps=8",
            "resolution=1.0", "near=0.5"]  # fmt: skip
    assert critic_diagnostics.main(argv) == 0
    text = out.read_text()
    assert "**Critic diagnostics of" in text and "**Can the failure information reach the actor?**" in text
    assert "**Policy distance to BC**" in text and "![value map](critic_value_map.png)" in text
    assert (tmp_path / "res" / "critic_value_map.png").stat().st_size > 1000
    res = json.loads((tmp_path / "res" / "critic.json").read_text())
    assert set(res["critics"]) == {"iql_ca", "iql_so"} and res["pool"] == 200 and res["k"] == 4
    for runs in res["critics"].values():
        assert [r["seed"] for r in runs["runs"]] == [0, 1]
        for r in runs["runs"]:
            assert 0 < r["ess"] <= 1 and r["adv_nn_std"] <= r["adv_std"] * 2 and 0 <= r["contrast_share_moved"] <= 1
    assert res["near_states"] > 0
    pol = res["policy"]
    assert pol["exp"]["bc"]["pairs"] == 1 and pol["exp"]["bc"]["seed_spread"] > 0
    assert pol["exp"]["iql_ca"]["pairs_same"] == 2 and pol["exp"]["iql_ca"]["pairs_cross"] == 2
    assert "SEnv3" in pol and res["value_map"]["room"] == "SEnv1"
    # the checkpoint numbers are those of load_run on the same rows
    m = dg.load_run(root / "iql_so" / "seed_1")
    assert res["critics"]["iql_so"]["runs"][1]["step"] == m.step == 10


def test_recipe_refuses_bad_input_with_one_line(tmp_path, data):
    (tmp_path / "runs" / "iql_ca" / "seed_0" / "checkpoints").mkdir(parents=True)
    root = str(tmp_path / "runs")
    cases = [
        ([str(tmp_path / "missing")], "not a folder"),
        ([root, "temperature=3"], "unknown setting"),
        ([root, f"dataset={tmp_path / 'nodata'}"], "is not a folder"),
        ([root, "k=ten"], "k='ten': expected an int"),
        ([root, "grid=4x7"], "grid='4x7'"),
        ([root, "states=random"], "states='random'"),
        ([root, "goal=1"], "goal=1.0: expected x,y in metres"),
        ([str(tmp_path)], "no run folders"),
    ]
    for argv, msg in cases:
        with pytest.raises(SystemExit) as err:
            critic_diagnostics.main(argv)
        assert msg in str(err.value) and "\n" not in str(err.value), (argv, str(err.value))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as err:  # a dataset folder that is not a dataset
        critic_diagnostics.main([root, f"dataset={tmp_path / 'empty'}"])
    assert "dataset=" in str(err.value) and "\n" not in str(err.value)
