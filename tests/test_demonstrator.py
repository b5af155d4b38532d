"""DAgger: a round adds exactly the rolled-out states with the teacher's labels; save/load is exact."""

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from fanav_trl.demonstrator import (
    MixturePolicy,
    NoiseConfig,
    NoisyPolicy,
    dagger_round,
    load_demonstrator,
    make_collector,
    student_loss,
)
from fanav_trl.learn.models import make_actor, save_actor
from fanav_trl.sim.env import NavEnv
from fanav_trl.sim.expert import PlannerExpert


def _setup(num_envs=4, seed=3):
    env = NavEnv("SEnv1", num_envs=num_envs, seed=seed)
    teacher = PlannerExpert(env.scenario, env.robot)
    torch.manual_seed(0)
    student = make_actor(40, [0.0, -torch.pi / 2], [0.5, torch.pi / 2], hidden=(32, 32))
    return env, teacher, student


def test_dagger_round_aggregates_visited_states_with_teacher_labels():
    env, teacher, student = _setup()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=16)
    policy = MixturePolicy(teacher, student, beta=1.0, seed=0)
    collector = make_collector(env, policy, frames_per_batch=4 * 10)
    try:
        s0 = dagger_round(collector, policy, buffer, beta=1.0, frames=80, progress=False)
        assert s0["frames"] == 80 and len(buffer) == 80 and s0["teacher_share"] == 1.0
        s1 = dagger_round(collector, policy, buffer, beta=0.5, frames=80, progress=False)
        assert s1["frames"] == 80 and len(buffer) == 160
        assert 0.2 < s1["teacher_share"] < 0.8  # 80 Bernoulli(0.5) draws
    finally:
        collector.shutdown()
    rows = buffer[:]
    # every stored label equals the planner's action on that very state (the teacher is deterministic)
    relabel = PlannerExpert(env.scenario, env.robot)(rows.select("pose", "goal").clone())["action"]
    torch.testing.assert_close(rows["expert_action"], relabel, rtol=0, atol=1e-6)
    # the stored observations are the env's observation of those states: 36 bins + 4, normalised
    assert rows["observation"].shape == (160, 40)
    assert float(rows["observation"].min()) >= -1.0 and float(rows["observation"].max()) <= 1.0


def test_student_learns_labels_and_reloads_identically(tmp_path):
    env, teacher, student = _setup()
    env.close()
    torch.manual_seed(1)
    obs = torch.rand(64, 40)
    from tensordict import TensorDict

    batch = TensorDict({"observation": obs, "expert_action": torch.rand(64, 2) * torch.tensor([0.5, 1.0])}, [64])
    opt = torch.optim.Adam(student.parameters(), lr=3e-3)
    first = student_loss(student, batch).item()
    for _ in range(200):
        loss = student_loss(student, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert student_loss(student, batch).item() < 0.5 * first
    save_actor(student, tmp_path / "demonstrator.pt", metadata={"kind": "demonstrator"})
    loaded = load_demonstrator(tmp_path)
    td = TensorDict({"observation": obs}, [64])
    a0 = NoisyPolicy(student)(td.clone())["action"]
    a1 = loaded(td.clone())["action"]
    assert torch.equal(a0, a1)
    # collection noise: seeded, clipped to the robot's bounds
    noisy = load_demonstrator(tmp_path, noise=NoiseConfig(std=(0.1, 0.5), burst_prob=0.2), seed=5)
    n1 = noisy(td.clone())["action"]
    noisy.set_seed(5)
    assert torch.equal(n1, noisy(td.clone())["action"])
    assert not torch.equal(n1, a1)
    assert float(n1[:, 0].min()) >= 0.0 and float(n1[:, 0].max()) <= 0.5
    assert float(n1[:, 1].abs().max()) <= torch.pi / 2 + 1e-6
