"""Evaluator on scripted policies with known outcomes, determinism, task sets, bad input; stats helpers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import yaml
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

import fanav_trl.evaluate as evaluate_module
from fanav_trl.evaluate import (
    EvalResult,
    Evaluator,
    cache_file,
    check_observation_layout,
    evaluate_cached,
    find_checkpoints,
    load_policy,
)
from fanav_trl.learn.models import make_actor, save_actor
from fanav_trl.sim.scenario import ScenarioError, load_scenario
from fanav_trl.stats import (
    overall_paired_difference,
    overall_rate_interval,
    paired_difference,
    rate_interval,
)

V_MAX, W_MAX = 0.5, math.pi / 2
# 4 x 4 m empty room. Every start faces the x = 0 wall (yaw = pi), the goal lies behind the robot.
# Driving straight at 0.5 m/s covers 0.1 m per 0.2 s step; the disc (r = 0.2 m) touches the wall
# when x = 0.2: from x = 1.05 that is 0.85 m -> contact in step 9, from x = 1.55 (1.35 m) in step 14.
TRIAL0 = [[1.05, y, math.pi, 3.5, y] for y in (1.0, 2.0, 3.0)]
TRIAL1 = [[1.55, y, math.pi, 3.5, y] for y in (1.0, 2.0, 3.0)]


@pytest.fixture(scope="module")
def wall_room(tmp_path_factory):
    path = tmp_path_factory.mktemp("rooms") / "wall_room.yaml"
    path.write_text(yaml.safe_dump({
        "name": "WallRoom", "size": [4.0, 4.0], "boxes": [], "cylinders": [],
        "tasks": {"trials": [TRIAL0, TRIAL1], "validation": TRIAL1 + TRIAL0},
    }))
    return str(path)


class Constant(nn.Module):
    """A scripted policy: the same (v [m/s], w [rad/s]) command whatever it sees."""

    def __init__(self, v: float, w: float):
        super().__init__()
        self.register_buffer("cmd", torch.tensor([v, w]))

    def forward(self, obs):
        return self.cmd.expand(obs.shape[0], 2).clone()


def constant_policy(v, w):
    return TensorDictModule(Constant(v, w), in_keys=["observation"], out_keys=["action"])


def test_drive_into_wall_is_100_percent_collision_at_the_predicted_step(wall_room):
    ev = Evaluator(scenarios=[wall_room], trials=2, tasks=3, max_steps=40)
    res = ev(constant_policy(V_MAX, 0.0))
    ep = res.episodes["WallRoom"]
    assert ep.batch_size == torch.Size([2, 3])
    assert ep["collision"].all() and not ep["success"].any() and not ep["timeout"].any()
    assert ep["steps"].tolist() == [[9, 9, 9], [14, 14, 14]]
    # contact pose x = 0.2 m (bisection to ~1.6 mm of travel), so the path is start_x - 0.2 m
    assert ep["path_length"][0].numpy() == pytest.approx([0.85] * 3, abs=4e-3)
    assert ep["path_length"][1].numpy() == pytest.approx([1.35] * 3, abs=4e-3)
    assert res.rates["WallRoom"] == {"SR": (0.0, 0.0), "CR": (100.0, 0.0), "TR": (0.0, 0.0)}
    assert res.rates["Overall"]["CR"] == (100.0, 0.0)
    assert res.outcomes("WallRoom") == ["collision"] * 6
    # trajectories: one pose per step plus the start, ending against the wall
    assert [len(t) for t in res.trajectories["WallRoom"]] == [10, 10, 10, 15, 15, 15]
    assert res.trajectories["WallRoom"][0][-1, 0] == pytest.approx(0.2, abs=4e-3)


def test_standing_still_is_100_percent_timeout(wall_room):
    ev = Evaluator(scenarios=[wall_room], trials=2, tasks=3, max_steps=5)
    res = ev(constant_policy(0.0, 0.0))
    ep = res.episodes["WallRoom"]
    assert ep["timeout"].all() and not ep["collision"].any() and not ep["success"].any()
    assert (ep["steps"] == 5).all()
    assert (ep["path_length"] == 0).all()
    # clearance = nearest wall in the LiDAR's 270 deg view minus the 0.2 m radius: at y = 1 or 3 the
    # side wall 1 m away; at y = 2 the wall ahead, 1.05 m (trial 0) or 1.55 m (trial 1) away
    assert ep["min_clearance"][0].numpy() == pytest.approx([0.8, 0.85, 0.8], abs=1e-3)
    assert ep["min_clearance"][1].numpy() == pytest.approx([0.8, 1.35, 0.8], abs=1e-3)
    assert res.rates["WallRoom"]["TR"] == (100.0, 0.0)


def test_turning_away_from_the_wall_reaches_the_goal(wall_room):
    # turn in place by pi (2 s at pi/2 rad/s = 10 steps), then drive: a mixed-outcome check that SR counts
    class TurnThenGo(nn.Module):
        def forward(self, obs):
            phi = obs[:, -3] * math.pi  # goal angle in the robot frame
            turning = phi.abs() > 0.05
            v = torch.where(turning, torch.zeros_like(phi), torch.full_like(phi, V_MAX))
            w = torch.where(turning, torch.sign(phi) * W_MAX, torch.zeros_like(phi))
            return torch.stack([v, w], -1)

    pol = TensorDictModule(TurnThenGo(), in_keys=["observation"], out_keys=["action"])
    res = Evaluator(scenarios=[wall_room], trials=2, tasks=3, max_steps=60)(pol)
    assert res.rates["WallRoom"]["SR"] == (100.0, 0.0)
    assert res.outcomes("WallRoom") == ["success"] * 6


def _actor(obs_dim=40, seed=0):
    torch.manual_seed(seed)
    return make_actor(obs_dim, [0.0, -W_MAX], [V_MAX, W_MAX], hidden=(32, 32))


def test_deterministic_and_skipping_finished_robots_changes_nothing():
    actor = _actor()
    kw = dict(scenarios=["SEnv1"], trials=1, tasks=4, max_steps=25)
    a = Evaluator(**kw)(actor)
    b = Evaluator(**kw)(actor)
    c = Evaluator(**kw, skip_finished=False)(actor)
    # the same settings twice: bit-identical
    for k in ("success", "collision", "steps", "path_length", "min_clearance"):
        assert torch.equal(a.episodes["SEnv1"][k], b.episodes["SEnv1"][k]), k
    for ta, tb in zip(a.trajectories["SEnv1"], b.trajectories["SEnv1"]):
        np.testing.assert_array_equal(ta, tb)
    # stepping the finished robots too: the same outcomes and step counts exactly; poses, clearances and
    # path lengths within float32 rounding -- the actor's matmul on a batch of another size may round
    # its last bit differently on some CPUs (seen on an AVX2-only one: 1.2e-7 m; bit-identical on AVX-512)
    for k in ("success", "collision", "steps"):
        assert torch.equal(a.episodes["SEnv1"][k], c.episodes["SEnv1"][k]), k
    for k in ("path_length", "min_clearance"):
        torch.testing.assert_close(a.episodes["SEnv1"][k], c.episodes["SEnv1"][k], rtol=0, atol=1e-5)
    for ta, tc in zip(a.trajectories["SEnv1"], c.trajectories["SEnv1"]):
        np.testing.assert_allclose(ta, tc, rtol=0, atol=1e-5)
    assert a.rates == b.rates == c.rates


def test_trials_use_distinct_task_sets_and_validation_is_disjoint():
    for room in ("SEnv1", "SEnv2", "SEnv3"):
        sc = load_scenario(room)
        ev = Evaluator(scenarios=[room], trials=3, tasks=50, keep_trajectories=False)
        tasks = ev.tasks_of(room)
        assert len(tasks) == 150
        assert tasks == [t for j in range(3) for t in sc.trials[j]]  # trial-major order
        trial_sets = [set(t.as_list().__repr__() for t in sc.trials[j]) for j in range(3)]
        for i in range(3):
            assert len(trial_sets[i]) == 50
            for j in range(i + 1, 3):
                assert not trial_sets[i] & trial_sets[j], (room, i, j)
        val = Evaluator(scenarios=[room], trials=2, tasks=50, split="validation").tasks_of(room)
        assert not {repr(t.as_list()) for t in val} & set().union(*trial_sets)


def test_observation_layout_mismatch_names_both_sizes(wall_room):
    with pytest.raises(ValueError, match="policy expects observations of size 44 but the env gives 40"):
        Evaluator(scenarios=[wall_room], trials=1, tasks=1, max_steps=2)(_actor(obs_dim=44))
    # the same check, directly on an env's spec
    from fanav_trl.sim.env import NavEnv

    env = NavEnv(wall_room, num_envs=1, lidar_bins=18)
    try:
        with pytest.raises(ValueError, match="size 40 but the env gives 22"):
            check_observation_layout(_actor(40), env)
    finally:
        env.close()


def test_bad_input_one_line_errors(wall_room, tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario 'SEnv9'"):
        Evaluator(scenarios=["SEnv9"])
    with pytest.raises(ScenarioError, match="lower trials/tasks"):
        Evaluator(scenarios=[wall_room], trials=3, tasks=3)
    with pytest.raises(ScenarioError, match="validation set has 6 tasks"):
        Evaluator(scenarios=[wall_room], trials=2, tasks=4, split="validation")
    with pytest.raises(ValueError, match="split must be"):
        Evaluator(scenarios=[wall_room], split="test")
    with pytest.raises(ValueError, match="trials and tasks must be >= 1"):
        Evaluator(scenarios=[wall_room], trials=0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no actor.pt nor seed_\\*/actor.pt"):
        find_checkpoints(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        find_checkpoints(tmp_path / "nope")


def test_eval_result_json_round_trip(wall_room):
    import json

    res = Evaluator(scenarios=[wall_room], trials=2, tasks=3, max_steps=40)(constant_policy(V_MAX, 0.0))
    data = json.loads(json.dumps(res.to_json(trajectories=True)))
    back = EvalResult.from_json(data)
    for k in res.episodes["WallRoom"].keys():
        assert torch.equal(back.episodes["WallRoom"][k], res.episodes["WallRoom"][k]), k
    assert back.episodes["WallRoom"].batch_size == torch.Size([2, 3])
    assert back.rates == res.rates and back.rates["WallRoom"]["CR"] == (100.0, 0.0)
    assert back.tasks == res.tasks and back.seconds == res.seconds
    assert back.outcomes("WallRoom") == ["collision"] * 6
    # trajectories: (x, y) only, rounded to 0.1 mm; the same 10 / 15 poses ending at the wall
    assert [t.shape for t in back.trajectories["WallRoom"]] == [(10, 2)] * 3 + [(15, 2)] * 3
    np.testing.assert_allclose(back.trajectories["WallRoom"][3], res.trajectories["WallRoom"][3][:, :2], atol=5e-5)
    plain = res.to_json()  # what EvalResult.save writes: no trajectories
    assert "trajectories" not in plain and EvalResult.from_json(plain).trajectories == {}
    with pytest.raises(ValueError, match="not an EvalResult.to_json"):
        EvalResult.from_json({"rates": {}})


def test_evaluate_cached_keeps_each_result_beside_its_actor(tmp_path, wall_room, monkeypatch):
    import os
    import shutil

    actor = save_actor(_actor(seed=3), tmp_path / "run" / "actor.pt")
    kw = dict(scenarios=[wall_room], trials=2, tasks=3, max_steps=6)
    (first,) = evaluate_cached([actor], **kw)
    caches = sorted(actor.parent.glob("actor.eval_*.json"))
    assert len(caches) == 1 and len(caches[0].name) == len("actor.eval_.json") + 16
    # an identical call reads the file and evaluates nothing
    monkeypatch.setattr(evaluate_module, "evaluate_checkpoints", lambda *a, **k: pytest.fail("evaluated again"))
    (again,) = evaluate_cached([actor], **kw)
    for k in first.episodes["WallRoom"].keys():
        assert torch.equal(again.episodes["WallRoom"][k], first.episodes["WallRoom"][k]), k
    assert again.rates == first.rates
    # the key is the file's bytes, not its path or time: a touched file, or the pair copied into another
    # folder (another clone), reads the same result without evaluating
    st = actor.stat()
    os.utime(actor, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    (touched,) = evaluate_cached([actor], **kw)
    elsewhere = tmp_path / "clone" / "actor.pt"
    elsewhere.parent.mkdir()
    shutil.copyfile(actor, elsewhere)
    shutil.copyfile(caches[0], elsewhere.parent / caches[0].name)
    (copied,) = evaluate_cached([elsewhere], **kw)
    assert touched.rates == copied.rates == first.rates
    monkeypatch.undo()
    # another setting, or other weights in the file, is evaluated afresh into its own file
    evaluate_cached([actor], **{**kw, "max_steps": 7})
    save_actor(_actor(seed=4), actor)
    evaluate_cached([actor], **kw)
    assert len(list(actor.parent.glob("actor.eval_*.json"))) == 3


def test_evaluate_cached_into_a_cache_dir_with_content_in_the_key(tmp_path, wall_room, monkeypatch):
    actor = save_actor(_actor(seed=3), tmp_path / "run" / "actor.pt")
    kw = dict(scenarios=[wall_room], trials=1, tasks=2, max_steps=5)
    cache = tmp_path / "out" / "cache"
    (first,) = evaluate_cached([actor], cache_dir=cache, content={"rooms": ["a"]}, trajectories=False, **kw)
    assert list(actor.parent.glob("*.eval_*.json")) == []  # nothing beside the actor
    (written,) = cache.glob("actor.eval_*.json")
    assert written == cache_file(actor, cache_dir=cache, content={"rooms": ["a"]}, **kw)
    assert "trajectories" not in json.loads(written.read_text())
    # the content joins the key: the same call reads the file; other content is another file
    monkeypatch.setattr(evaluate_module, "evaluate_checkpoints", lambda *a, **k: pytest.fail("evaluated again"))
    (again,) = evaluate_cached([actor], cache_dir=cache, content={"rooms": ["a"]}, **kw)
    assert again.rates == first.rates
    assert cache_file(actor, cache_dir=cache, content={"rooms": ["b"]}, **kw) != written
    assert cache_file(actor, **kw).parent == actor.parent and cache_file(actor, **kw).name != written.name


def test_find_checkpoints_orders_seeds_and_loads(tmp_path):
    for s in (10, 2):
        save_actor(_actor(seed=s), tmp_path / "run" / f"seed_{s}" / "actor.pt")
    found = find_checkpoints(tmp_path / "run")
    assert [p.parent.name for p in found] == ["seed_2", "seed_10"]
    assert find_checkpoints(found[0]) == [found[0]]
    pol = load_policy(found[0])
    td = pol(TensorDict({"observation": torch.zeros(2, 40)}, [2]))
    assert td["action"].shape == (2, 2)


def test_recipe_evaluate_run_folder_writes_table(tmp_path, wall_room):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
    import evaluate as recipe

    for s in (0, 1):
        save_actor(_actor(seed=s), tmp_path / "run" / f"seed_{s}" / "actor.pt")
    out = tmp_path / "out"
    res = recipe.evaluate(str(tmp_path / "run"), {**recipe.DEFAULTS, "rooms": wall_room, "trials": 2, "tasks": 3,
                                                  "max_steps": 6, "out": str(out)})
    assert set(res) == {"seed_0", "seed_1"}
    rows = (out / "table.csv").read_text().splitlines()
    assert rows[0] == "method,metric,WallRoom_mean,WallRoom_std,Overall_mean,Overall_std"
    assert len(rows) == 1 + 3 * 3  # seed_0, seed_1, all seeds x SR/CR/TR
    assert (out / "seed_0.json").is_file() and (out / "table.md").read_text().count("| seed_") == 2
    with pytest.raises(SystemExit, match="evaluate.py: run folder .* holds no actor.pt"):
        (tmp_path / "empty").mkdir()
        recipe.evaluate(str(tmp_path / "empty"), dict(recipe.DEFAULTS))
    with pytest.raises(SystemExit, match="evaluate.py: policy expects observations of size 44"):
        save_actor(_actor(obs_dim=44), tmp_path / "bad.pt")
        recipe.evaluate(str(tmp_path / "bad.pt"), {**recipe.DEFAULTS, "rooms": wall_room, "trials": 1,
                                                   "tasks": 1, "out": str(tmp_path / "o2")})
    with pytest.raises(SystemExit, match="unknown scenario 'SEnv9'"):
        recipe.evaluate(str(tmp_path / "run"), {**recipe.DEFAULTS, "rooms": "SEnv9"})


# -- stats ------------------------------------------------------------------------------------
def test_rate_interval_exact_cases_and_coverage():
    assert rate_interval(np.ones((2, 3, 50), bool)) == (100.0, 100.0, 100.0)  # no variation -> zero width
    out = np.zeros((2, 3, 50), bool)
    out[:, :, :45] = True
    m, lo, hi = rate_interval(out)
    assert m == 90.0 and 85.0 < lo < 90.0 < hi < 95.0  # binomial sd of 300 episodes at 90%: 1.7 points
    rng = np.random.default_rng(0)
    hits = 0
    for i in range(200):  # one policy with p = 0.8, 3 trials x 50 tasks: the interval covers 80%
        m, lo, hi = rate_interval(rng.random((1, 3, 50)) < 0.8, n_boot=400, seed=i)
        assert lo <= m <= hi
        hits += lo <= 80.0 <= hi
    assert 0.88 <= hits / 200 <= 0.99, hits
    with pytest.raises(ValueError, match=r"\[seeds, trials, tasks\]"):
        rate_interval(np.zeros((3, 50), bool))


def test_overall_interval_is_mean_of_rooms():
    rng = np.random.default_rng(1)
    rooms = {"a": rng.random((3, 3, 20)) < 0.9, "b": rng.random((3, 3, 20)) < 0.5}
    m, lo, hi = overall_rate_interval(rooms, n_boot=500)
    assert m == pytest.approx(100 * (rooms["a"].mean() + rooms["b"].mean()) / 2)
    assert lo < m < hi
    with pytest.raises(ValueError, match="same number of seeds"):
        overall_rate_interval({"a": rooms["a"], "b": rooms["b"][:2]})


def test_paired_difference_known_values():
    a = np.ones((5, 30), bool)
    b = np.zeros((5, 30), bool)
    assert paired_difference(a, b) == (100.0, 100.0, 100.0)
    assert paired_difference(a, a) == (0.0, 0.0, 0.0)
    rng = np.random.default_rng(2)
    x = rng.random((5, 150)) < 0.8
    y = x.copy()
    y[:, :15] = False  # B loses exactly 10% of the tasks A solves... where A solved them
    d, lo, hi = paired_difference(x, y, n_boot=1000)
    assert d == pytest.approx(100 * (x[:, :15]).mean() * 15 / 150)
    assert lo < d < hi and lo > 0  # a consistent per-task gain is resolved even when small
    # Overall: mean of the rooms' differences
    do, _, _ = overall_paired_difference({"r1": a, "r2": x}, {"r1": b, "r2": y}, n_boot=200)
    assert do == pytest.approx((100.0 + d) / 2)
    with pytest.raises(ValueError, match="same \\[seeds, tasks\\] shape"):
        paired_difference(a, b[:1])


def test_load_policy_on_the_cpu_is_the_actor_and_cuda_without_a_gpu_is_refused(tmp_path, monkeypatch):
    path = save_actor(_actor(seed=5), tmp_path / "actor.pt")
    a, b = evaluate_module.load_policy(path), evaluate_module.load_policy(path, device="cpu")
    assert type(a) is type(b) and not a.training  # the actor itself, no device wrapper, in eval mode
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="use device=cpu") as err:
        evaluate_module.load_policy(path, device="cuda")
    assert "\n" not in str(err.value)
