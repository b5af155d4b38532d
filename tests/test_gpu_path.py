"""The GPU path, checked without a GPU: CPU numbers unchanged, the one-line refusal of a missing GPU,
every tensor of the fused engine on its device (the meta device), checkpoints that GPU and CPU runs
read alike, the fused sampler's resume on another device type, and policies run on a device."""

import hashlib
import warnings

import pytest
import torch
from tensordict import TensorDict

from fanav_trl.learn.device import OnDevice, load_checkpoint, resolve_device
from fanav_trl.learn.fused import FusedData, StackedIQL, StackedSampler
from fanav_trl.learn.models import load_actor, make_actor, save_actor
from fanav_trl.learn.training import Run, TrainConfig, synthetic_rows, train, train_stack

torch.set_num_threads(1)

TINY = dict(
    hidden=(32, 32), batch_size=32, progress=False, steps_per_epoch=10, checkpoint_every=2, log_every=10,
    logger="none", ratio=0.1,
)  # fmt: skip


@pytest.fixture(scope="module")
def data():
    return {"exp": synthetic_rows(120, "exp", seed=0), "col": synthetic_rows(30, "col", seed=1, first_episode=1000)}


def _digest(obj, h=None):
    """sha256 over the dtypes and bytes of every tensor (and the repr of everything else) of ``obj``."""
    h = hashlib.sha256() if h is None else h
    if isinstance(obj, torch.Tensor):
        h.update(str(obj.dtype).encode())
        if obj.numel():
            h.update(obj.detach().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        for k in sorted(obj, key=str):
            h.update(str(k).encode())
            _digest(obj[k], h)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _digest(v, h)
    else:
        h.update(repr(obj).encode())
    return h.hexdigest()


def _tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _tensors(v)


def _no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


# ---------------------------------------------------------------------------- CPU numbers unchanged


def test_an_explicit_cpu_device_changes_no_number_and_checkpoints_hold_cpu_state(tmp_path, data):
    # portable: the default and an explicit device="cpu" write checkpoints of identical values
    # (reference engine and a fused stack), and a CPU run stores no GPU RNG state
    runs = {}
    for tag, extra in (("default", {}), ("cpu", {"device": "cpu"})):
        ref = train(TrainConfig(method="iql_ca", run_dir=str(tmp_path / tag / "ref"), steps=30, **TINY, **extra), data)
        cfgs = [TrainConfig(method=m, seed=s, run_dir=str(tmp_path / tag / f"{m}{s}"), steps=30, **TINY, **extra)
                for m, s in (("iql_ca", 0), ("iql_so", 1))]
        train_stack(cfgs, data)
        runs[tag] = (torch.load(ref.run_dir / "checkpoints" / "ckpt_00000030.pt", weights_only=True),
                     torch.load(tmp_path / tag / "iql_so1" / "checkpoints" / "ckpt_00000030.pt", weights_only=True))
    for (a, b), part in zip(zip(runs["default"], runs["cpu"]), (("loss", "optim"), ("loss", "fused"))):
        for key in part:
            assert _digest(a[key]) == _digest(b[key]), key
        assert sorted(a["rng"]) == ["torch"]  # no GPU RNG state in a CPU run's checkpoint
        assert all(t.device.type == "cpu" for t in _tensors(a["loss"]))


# ---------------------------------------------------------------------------- refusals


def test_cuda_without_a_gpu_is_a_one_line_refusal_naming_device_cpu(tmp_path, data, monkeypatch):
    _no_cuda(monkeypatch)
    for dev in ("cuda", "cuda:1"):
        with pytest.raises(ValueError) as e:
            TrainConfig(device=dev).validate()
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"TrainConfig.device={dev!r}: ") and msg.endswith("use device=cpu")
    with pytest.raises(ValueError, match="use device=cpu$"):
        train(TrainConfig(method="bc", run_dir=str(tmp_path / "r"), steps=10, device="cuda", **TINY), data)
    with pytest.raises(ValueError, match="use device=cpu$"):
        Run(TrainConfig(method="bc", **TINY), data, "cuda")
    from bench.train_throughput import main

    with pytest.raises(SystemExit) as e:
        main(["device=cuda"])
    assert str(e.value).startswith("bench/train_throughput.py: device='cuda': ") and "\n" not in str(e.value)


def test_other_devices_are_refused_and_gpu_indices_checked(monkeypatch):
    with pytest.raises(ValueError, match=r"^device='meta': training runs on cpu or cuda\[:N\]; use device=cpu$"):
        resolve_device("meta")
    with pytest.raises(ValueError, match="^device='gpu0': not a torch device; use device=cpu or device=cuda$"):
        resolve_device("gpu0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device("cuda") == torch.device("cuda")
    with pytest.raises(ValueError, match=r"^device='cuda:2': only 2 GPU\(s\) are visible; use device=cuda:0"):
        resolve_device("cuda:2")
    assert TrainConfig(device="cuda:1").validate() is None


# ---------------------------------------------------------------------------- placement


def test_every_tensor_of_the_fused_engine_and_its_rows_follows_the_device(data):
    # the meta device: any tensor the engine made on the CPU instead would sit beside meta tensors in a
    # step and fail it (torch refuses to mix them); on the CPU the same engine is the training one
    cfgs = [TrainConfig(method=m, seed=s, **TINY) for m, s in (("iql_ca", 0), ("iql_so", 1))]
    runs = [Run(c, data, "cpu") for c in cfgs]
    eng = StackedIQL.from_runs(runs, device="meta")
    store = FusedData(
        runs[0].exp_td, runs[0].col_td, low=cfgs[0].action_low, high=cfgs[0].action_high,
        a_lo=runs[0].a_lo, a_hi=runs[0].a_hi, device="meta",
    )  # fmt: skip
    r = runs[0]  # rows: observation | action | u | logdet | next observation | reward | 1 - terminated
    assert store.rows.device.type == "meta" and store.rows.shape == (r.n_exp + r.n_col, 2 * r.obs_dim + 2 * 2 + 3)
    idx = torch.zeros(2, 32, dtype=torch.long, device="meta")
    batch = store.batch(idx, torch.ones(2, 32, dtype=torch.bool, device="meta"))
    for _ in range(2):  # the second step takes the direct Adam path where there is one
        out = eng.step(batch, batch)
    assert sorted(out) == ["entropy", "loss_actor", "loss_qvalue", "loss_value"]
    held = [eng.actor, eng.value, eng.q, eng.q_target, eng.mask_by_exp, eng.step_count, eng.first_bad, out]
    # Adam moments; not its step count, which foreach Adam (the meta device has no fused kernel) keeps
    # on the CPU by torch's design, while fused Adam (CPU, CUDA) keeps it beside the parameters
    held += [{k: v for k, v in st.items() if k != "step"} for opt in eng.opt.values() for st in opt.state.values()]
    devices = {t.device.type for t in _tensors(held)}
    n_state = sum(len(opt.state) for opt in eng.opt.values())
    assert devices == {"meta"} and n_state == 3 * 6  # actor, V, twin Q (one stack): W and b of 3 layers
    cpu = StackedIQL.from_runs(runs)
    sampler = StackedSampler.from_runs(runs, FusedData.from_run(runs[0]))
    assert {t.device.type for t in _tensors([cpu.actor, cpu.q, cpu.first_bad, sampler.store.rows])} == {"cpu"}
    assert {g.device.type for g in sampler.gens} == {"cpu"}


def test_a_run_and_its_checkpoint_hold_tensors_where_they_belong(tmp_path, data):
    res = train(TrainConfig(method="iql_ca", run_dir=str(tmp_path / "r"), steps=20, **TINY), data)
    ck = load_checkpoint(res.run_dir / "checkpoints" / "ckpt_00000020.pt")
    n = sum(1 for _ in _tensors(ck))
    assert n > 30 and {t.device.type for t in _tensors(ck)} == {"cpu"}
    run = Run(TrainConfig(method="iql_ca", **TINY), data, torch.device("cpu"))
    assert run.device == torch.device("cpu")
    on_run = [run.loss.state_dict(), run.a_lo, run.a_hi, run.probes]
    assert {t.device.type for t in _tensors(on_run)} == {"cpu"}


# ---------------------------------------------------------------------------- portable checkpoints


def _as_if_written_by_a_gpu_run(run_dir, step, monkeypatch):
    """Make run ``run_dir``'s checkpoint at ``step`` look as a ``device=cuda:0`` run writes it: its
    config.json says cuda:0, the checkpoint carries a CUDA RNG state, a fused sampler's generator
    states are CUDA ones (16-byte Philox seed and offset) and every storage is tagged ``cuda:0``."""
    cfg_path = run_dir / "config.json"
    cfg_path.write_text(cfg_path.read_text().replace('"device": "cpu"', '"device": "cuda:0"'))
    path = run_dir / "checkpoints" / f"ckpt_{step:08d}.pt"
    sd = torch.load(path, weights_only=True)
    sd["rng"]["cuda"] = torch.zeros(16, dtype=torch.uint8)
    if "fused" in sd:
        sd["fused"]["sampler"] = torch.tensor([7, 0, 0, 0, 0, 0, 0, 0, 9, 0, 0, 0, 0, 0, 0, 0], dtype=torch.uint8)
    with monkeypatch.context() as m:
        m.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        torch.save(sd, path)
    return path


def test_a_reference_run_written_on_a_gpu_resumes_on_a_cpu_bit_for_bit(tmp_path, data, monkeypatch):
    # the reference engine's replay buffers sample on the CPU on every device, so only the kernels
    # differ between devices; here both halves run on the CPU and must meet an uninterrupted run
    _no_cuda(monkeypatch)
    kw = dict(method="iql_ca", **TINY)
    whole = train(TrainConfig(run_dir=str(tmp_path / "whole"), steps=30, **kw), data)
    train(TrainConfig(run_dir=str(tmp_path / "part"), steps=20, **kw), data)
    ckpt = _as_if_written_by_a_gpu_run(tmp_path / "part", 20, monkeypatch)
    with pytest.raises(RuntimeError, match="CUDA"):  # the file names a GPU: a plain load fails here
        torch.load(ckpt, weights_only=True)
    assert {t.device.type for t in _tensors(load_checkpoint(ckpt))} == {"cpu"}  # the storages mapped
    resumed = train(TrainConfig(run_dir=str(tmp_path / "part"), steps=30, **kw), data)
    assert resumed.resumed_from == 20 and resumed.step == 30
    a = load_checkpoint(whole.run_dir / "checkpoints" / "ckpt_00000030.pt")
    b = load_checkpoint(resumed.run_dir / "checkpoints" / "ckpt_00000030.pt")
    assert sorted(b["rng"]) == ["torch"] and len(a["loss"]) == len(b["loss"]) > 10
    for k, v in a["loss"].items():
        assert torch.equal(v, b["loss"][k]), k


def test_a_fused_run_written_on_a_gpu_resumes_on_a_cpu_with_a_fresh_sampler_seed(tmp_path, data, monkeypatch):
    _no_cuda(monkeypatch)
    kw = dict(method="iql_ca", fused=True, **TINY)
    whole = train(TrainConfig(run_dir=str(tmp_path / "whole"), steps=30, **kw), data)
    train(TrainConfig(run_dir=str(tmp_path / "part"), steps=20, **kw), data)
    ckpt = _as_if_written_by_a_gpu_run(tmp_path / "part", 20, monkeypatch)
    at20 = load_checkpoint(ckpt)
    with pytest.warns(UserWarning, match=r"run\(s\) \[0\] was written on another device type than cpu"):
        resumed = train(TrainConfig(run_dir=str(tmp_path / "part"), steps=30, **kw), data)
    assert resumed.resumed_from == 20 and resumed.step == 30
    a = load_checkpoint(whole.run_dir / "checkpoints" / "ckpt_00000030.pt")
    b = load_checkpoint(resumed.run_dir / "checkpoints" / "ckpt_00000030.pt")
    # the fused optimizer state went on from step 20 (10 more Adam steps); the rows sampled after the
    # resume came from another stream, so the parameters moved elsewhere than in the uninterrupted run
    assert int(b["fused"]["optim"]["actor"]["step"]) == int(a["fused"]["optim"]["actor"]["step"]) == 30
    assert int(at20["fused"]["optim"]["actor"]["step"]) == 20
    moved = [k for k, v in a["loss"].items() if not torch.equal(v, b["loss"][k])]
    assert moved and all(bool(torch.isfinite(v).all()) for v in b["loss"].values())


def test_the_fused_sampler_reseeds_a_state_from_another_device_type(data):
    cfgs = [TrainConfig(method=m, seed=s, **TINY) for m, s in (("iql_ca", 0), ("iql_so", 1))]
    runs = [Run(c, data, "cpu") for c in cfgs]
    store = FusedData.from_run(runs[0])
    a, b = StackedSampler.from_runs(runs, store), StackedSampler.from_runs(runs, store)
    for _ in range(3):
        a.sample()
    same_kind = a.state_dict()
    b.load_state_dict(same_kind, step=3)  # same device type: the stream continues exactly
    assert torch.equal(a.sample()[0].sa, b.sample()[0].sa)
    # a CUDA generator's state is 16 bytes (Philox seed and offset), a CPU one's 5056
    philox = [torch.zeros(16, dtype=torch.uint8), same_kind[1]]
    with pytest.warns(UserWarning, match=r"run\(s\) \[0\] was written on another device type"):
        b.load_state_dict(philox, step=40)
    assert b.resume_seed(0, 40) == (0 * 1000 + 21) * 2**32 + 40
    assert b.gens[0].initial_seed() == b.resume_seed(0, 40)
    assert torch.equal(b.gens[1].get_state(), same_kind[1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b.load_state_dict(same_kind, step=3)


# ---------------------------------------------------------------------------- policies on a device


def test_load_actor_places_the_actor_on_map_location(tmp_path):
    actor = make_actor(6, (0.0, -1.0), (0.5, 1.0), (8, 8))
    path = save_actor(actor, tmp_path / "actor.pt")
    on_meta = load_actor(path, map_location="meta")
    assert {p.device.type for p in on_meta.parameters()} == {"meta"}
    on_cpu = load_actor(path)
    for p, q in zip(actor.parameters(), on_cpu.parameters()):
        assert q.device.type == "cpu" and torch.equal(p, q)


def test_on_device_runs_the_policy_and_writes_its_outputs_into_the_input():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    actor = make_actor(6, (0.0, -1.0), (0.5, 1.0), (8, 8))
    wrapped = OnDevice(actor, "cpu")
    assert wrapped.in_keys == ["observation"] and "action" in wrapped.out_keys
    assert wrapped.fanav_config == actor.fanav_config
    obs = torch.linspace(-1, 1, 30).reshape(5, 6)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = TensorDict({"observation": obs, "pose": torch.zeros(5, 3)}, [5])
        out = wrapped(td)
        ref = actor(TensorDict({"observation": obs}, [5]))
    assert out is td and torch.equal(td["action"], ref["action"]) and torch.equal(td["pose"], torch.zeros(5, 3))
    with pytest.raises(ValueError, match="^OnDevice of a plain nn.Module needs in_keys and out_keys; pass both$"):
        OnDevice(torch.nn.Linear(3, 2), "cpu")
