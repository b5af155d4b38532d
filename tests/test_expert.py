"""PlannerExpert: controller unit checks, failure injection, TorchRL use, success in the rooms."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from fanav_trl.sim.expert import InjectionConfig, PlannerExpert, rollout_kinematic, unicycle_arcs
from fanav_trl.sim.scenario import Box, Scenario, Task, load_robot, load_scenario

ROBOT = load_robot()


def _corridor(width=0.6, length=8.0):
    """A straight corridor of clear ``width`` m along x, inside a 1.6 x ``length`` m room."""
    h = 1.6
    half = (h - width) / 2
    boxes = (Box(length / 2, half / 2, length, half), Box(length / 2, h - half / 2, length, half))
    return Scenario(name="corridor", width=length, height=h, boxes=boxes, cylinders=())


def _td(pose, goal_xy):
    pose = torch.as_tensor(np.atleast_2d(pose), dtype=torch.float32)
    g = torch.as_tensor(np.atleast_2d(goal_xy), dtype=torch.float32)
    d = (g - pose[:, :2]).norm(dim=-1)
    phi = torch.atan2(g[:, 1] - pose[:, 1], g[:, 0] - pose[:, 0]) - pose[:, 2]
    phi = torch.atan2(torch.sin(phi), torch.cos(phi))
    return TensorDict(pose=pose, goal=torch.stack([d, phi], -1), batch_size=[pose.shape[0]])


def test_unicycle_arcs_are_exact():
    px, py, pth = unicycle_arcs(1.0, 2.0, 0.3, 0.5, 0.0, np.array([2.0]))
    assert (px[0], py[0]) == pytest.approx((1.0 + math.cos(0.3), 2.0 + math.sin(0.3)))
    # a full circle at w = pi/2 for 4 s returns to the start; radius v/w
    px, py, pth = unicycle_arcs(0.0, 0.0, 0.0, 0.5, math.pi / 2, np.array([2.0, 4.0]))
    assert (px[0], py[0]) == pytest.approx((0.0, 2 * 0.5 / (math.pi / 2)), abs=1e-12)
    assert (px[1], py[1]) == pytest.approx((0.0, 0.0), abs=1e-12)


def test_clear_straight_path_drives_straight_at_v_max():
    sc = Scenario(name="open", width=10.0, height=4.0, boxes=(), cylinders=())
    ex = PlannerExpert(sc, ROBOT)
    out = ex(_td([1.0, 2.0, 0.0], [8.0, 2.0]))
    assert out["action"].shape == (1, 2)
    assert out["action"][0].tolist() == pytest.approx([ROBOT.v_max, 0.0])


def test_goal_behind_turns_towards_it():
    sc = Scenario(name="open", width=10.0, height=4.0, boxes=(), cylinders=())
    ex = PlannerExpert(sc, ROBOT)
    a = ex(_td([[5.0, 2.0, 0.0], [5.0, 2.0, 0.0]], [[2.0, 2.5], [2.0, 1.5]]))["action"]
    assert a[0, 1] > 1.0 and a[1, 1] < -1.0  # turning left for a goal behind-left, right for behind-right
    assert (a[:, 0] <= 0.25 * ROBOT.v_max + 1e-6).all()  # mostly turning, little forward speed


def test_corridor_commands_never_collide_within_the_first_period_and_the_expert_drives_through():
    sc = _corridor(0.6)
    ex = PlannerExpert(sc, ROBOT)
    rng = np.random.default_rng(0)
    n = 200
    pose = np.stack([rng.uniform(1.0, 7.0, n), 0.8 + rng.uniform(-0.07, 0.07, n), rng.uniform(-np.pi, np.pi, n)], -1)
    act = ex.plan(pose, np.tile([7.5, 0.8], (n, 1)))
    ts = ROBOT.dt * np.arange(1, 41) / 40
    px, py, _ = unicycle_arcs(pose[:, :1], pose[:, 1:2], pose[:, 2:], act[:, :1], act[:, 1:], ts)
    clear = sc.signed_distance(np.stack([px, py], -1)) - ROBOT.radius  # exact disc clearance, m
    assert clear.min() > 0.0
    # and an episode along the corridor succeeds without touching the walls
    res = rollout_kinematic(ex, [Task(0.5, 0.8, 0.0, 7.5, 0.8), Task(7.5, 0.82, 3.0, 0.5, 0.8)])
    assert res["outcome"] == ["success", "success"]
    assert res["min_clearance"].min() > 0.0


def test_fallback_turns_in_place_when_boxed_in():
    # robot facing a wall at 0.21 m centre distance (1 cm of clearance): every forward command hits it
    sc = Scenario(name="box", width=4.0, height=4.0, boxes=(Box(2.31, 2.0, 0.2, 3.0),), cylinders=())
    ex = PlannerExpert(sc, ROBOT)
    a = ex.plan(np.array([[2.0, 2.0, 0.0]]), np.array([[3.8, 2.0]]))
    assert a[0, 0] == pytest.approx(ROBOT.v_min) and abs(a[0, 1]) > 0


def test_starts_a_centimetre_from_obstacles_escape_and_reach_the_goal():
    # poses closer than radius + safety (as after injected actions or a student's mistakes): the expert
    # must back away, not freeze turning in place
    sc = load_scenario("SEnv1")
    tasks = [Task(1.8, 2.5 + 0.4 + 0.21, -1.6, 5.0, 5.5),  # 1 cm above the desk pair, facing it
             Task(0.21, 8.0, math.pi, 4.0, 8.0),  # 1 cm from the west wall, facing it
             Task(5.0, 4.7 + 0.25 + 0.215, -1.5, 8.0, 8.5)]  # 1.5 cm from the pillar, facing it
    res = rollout_kinematic(PlannerExpert(sc, ROBOT), tasks)
    assert res["outcome"] == ["success"] * 3
    assert res["min_clearance"].min() > 0.0


def test_injection_replaces_actions_reproducibly_and_within_limits():
    sc = load_scenario("SEnv1")
    pose = np.tile([[2.0, 7.0, 0.0]], (64, 1))
    goal = np.tile([[4.5, 7.0]], (64, 1))
    clean = PlannerExpert(sc, ROBOT)
    base = clean.plan(pose, goal)
    none = clean(_td(pose, goal))["action"].numpy()
    np.testing.assert_allclose(none, base, atol=1e-6)
    mk = lambda seed: PlannerExpert(sc, ROBOT, injection=InjectionConfig(p_random=1.0), seed=seed,  # noqa: E731
                                    injected_key="injected")
    a1 = mk(3)(_td(pose, goal))
    a2 = mk(3)(_td(pose, goal))
    assert a1["injected"].all()
    np.testing.assert_array_equal(a1["action"].numpy(), a2["action"].numpy())
    act = a1["action"].numpy()
    assert (act[:, 0] >= ROBOT.v_min).all() and (act[:, 0] <= ROBOT.v_max).all()
    assert (np.abs(act[:, 1]) <= ROBOT.w_max + 1e-6).all() and np.std(act[:, 1]) > 0.5
    # bursts: burst_prob=1 with length exactly 3 -> every step injected; p=0.5 -> about half the robots
    ex = PlannerExpert(sc, ROBOT, injection=InjectionConfig(burst_prob=0.5, burst_len=(3, 3)), seed=1,
                       injected_key="injected")
    flags = np.stack([ex(_td(pose, goal))["injected"].numpy()[:, 0] for _ in range(3)])
    assert 0.25 < flags[0].mean() < 0.75
    assert (flags[1] >= flags[0]).all() and (flags[2] >= flags[0]).all()  # a started burst lasts 3 steps
    # hold=True: one random command per burst, held for the burst's 4 steps
    ex = PlannerExpert(sc, ROBOT, injection=InjectionConfig(burst_prob=1.0, burst_len=(4, 4), hold=True), seed=2)
    held = np.stack([ex(_td(pose, goal))["action"].numpy() for _ in range(4)])
    np.testing.assert_array_equal(held[1:], np.broadcast_to(held[0], held[1:].shape))
    assert np.std(held[0, :, 1]) > 0.5
    with pytest.raises(ValueError, match="p_random"):
        InjectionConfig(p_random=1.5)
    with pytest.raises(ValueError, match="burst_len"):
        InjectionConfig(burst_len=(5, 2))


@pytest.mark.parametrize("room,n", [("SEnv1", 50), ("SEnv2", 20), ("SEnv3", 20)])
def test_clean_expert_solves_trial_0_in_the_kinematic_model(room, n):
    sc = load_scenario(room)
    res = rollout_kinematic(PlannerExpert(sc, ROBOT), sc.tasks(0)[:n], record=False)
    oc = np.array(res["outcome"])
    print(f"{room} trial 0 tasks 0-{n - 1} (kinematic): success {100 * (oc == 'success').mean():.0f}%")
    assert (oc == "success").mean() >= 0.95
    assert (oc == "collision").sum() == 0


def test_expert_in_navenv_and_as_a_collector_policy():
    from torchrl.collectors import Collector

    from fanav_trl.sim.env import NavEnv
    from fanav_trl.sim.expert import run_episodes

    sc = load_scenario("SEnv1")
    tasks = list(sc.tasks(0)[:8])
    env = NavEnv(sc, num_envs=len(tasks), tasks=tasks, seed=0)
    try:
        ex = PlannerExpert(env.scenario, env.robot)
        res = run_episodes(env, ex)
    finally:
        env.close()
    oc = np.array(res["outcome"])
    print(f"SEnv1 trial 0 tasks 0-7 (NavEnv): {list(oc)}")
    assert (oc == "success").mean() >= 0.95 - 1e-9  # 8/8 (>= 95% rounds up to all of 8)
    # TorchRL collector with a batched env
    env = NavEnv(sc, num_envs=2, seed=1)
    try:
        col = Collector(env, PlannerExpert(env.scenario, env.robot), frames_per_batch=20, total_frames=20,
                        auto_register_policy_transforms=False)
        batch = next(iter(col))
        col.shutdown()
    finally:
        env.close()
    assert batch["action"].shape[-1] == 2 and batch.numel() == 20
    assert (batch["action"][..., 0] >= 0).all()
