"""RatioReplayBuffer: exact per-batch collision counts, source tags, samplers, errors, checkpoints."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, SamplerWithoutReplacement, TensorDictReplayBuffer

from fanav_trl.learn.buffers import RatioReplayBuffer, make_buffer

torch.set_num_threads(1)


def _rows(n, exp, obs=4, start=0):
    """Rows with the dataset keys; ``uid`` is +id for exp rows and -(id+1) for col rows (the source)."""
    ids = torch.arange(start, start + n)
    return TensorDict(
        {
            "observation": torch.randn(n, obs),
            "action": torch.rand(n, 2),
            # deliberately wrong tags in storage: the buffer must overwrite them from the source
            "is_exp": torch.full((n, 1), not exp),
            "uid": ids if exp else -(ids + 1),
            ("next", "observation"): torch.randn(n, obs),
            ("next", "reward"): torch.randn(n, 1),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def _ratio(n_exp=500, n_col=40, **kw):
    return RatioReplayBuffer(make_buffer(_rows(n_exp, True)), make_buffer(_rows(n_col, False)), **kw)


def test_col_count_floor_or_ceil_mean_and_tags_over_10000_samples():
    rb = _ratio(ratio=0.015, batch_size=256, seed=0)
    counts = torch.empty(10_000, dtype=torch.long)
    for i in range(10_000):
        b = rb.sample()
        assert b.batch_size == torch.Size([256])
        is_exp = b["is_exp"].squeeze(-1)
        from_exp = b["uid"] >= 0
        assert torch.equal(is_exp, from_exp)
        counts[i] = int((~is_exp).sum())
    assert set(counts.unique().tolist()) <= {3, 4}
    expected = 0.015 * 256  # 3.84
    assert abs(counts.float().mean().item() - expected) / expected < 0.01


def test_nearest_rounding_is_exact():
    rb = _ratio(ratio=0.015, batch_size=256, rounding="nearest", seed=1)
    for _ in range(50):
        assert int((~rb.sample()["is_exp"]).sum()) == 4
    assert int((~_ratio(ratio=0.0, seed=0).sample(batch_size=64)["is_exp"]).sum()) == 0
    assert int(_ratio(ratio=1.0, seed=0).sample(batch_size=64)["is_exp"].sum()) == 0


def test_natural_share():
    rb = _ratio(n_exp=300, n_col=100, ratio="natural", batch_size=100, seed=2)
    counts = torch.tensor([int((~rb.sample()["is_exp"]).sum()) for _ in range(400)])
    assert set(counts.unique().tolist()) == {25}  # 100 * 100 / 400 exactly


def test_sampler_without_replacement_visits_each_col_row_once_per_epoch():
    exp = make_buffer(_rows(600, True), sampler=SamplerWithoutReplacement())
    col = make_buffer(_rows(30, False), sampler=SamplerWithoutReplacement())
    rb = RatioReplayBuffer(exp, col, ratio=0.05, batch_size=100, rounding="nearest", seed=3)
    col_uids, exp_uids = [], []
    for _ in range(6):  # 6 batches x 5 col rows = one col epoch (30); 6 x 95 = 570 < 600 exp rows
        b = rb.sample()
        col_uids.append(b["uid"][b["uid"] < 0])
        exp_uids.append(b["uid"][b["uid"] >= 0])
    col_uids, exp_uids = torch.cat(col_uids), torch.cat(exp_uids)
    assert col_uids.numel() == 30 and col_uids.unique().numel() == 30
    assert exp_uids.numel() == 570 and exp_uids.unique().numel() == 570


def test_prefetch_and_own_batch_size_buffers():
    exp = make_buffer(_rows(500, True), batch_size=128, prefetch=2)
    col = make_buffer(_rows(40, False), batch_size=8, prefetch=2)
    rb = RatioReplayBuffer(exp, col, ratio=0.1, batch_size=200, seed=4)
    for _ in range(20):
        b = rb.sample()
        k = int((~b["is_exp"]).sum())
        assert b.batch_size == torch.Size([200]) and k == 20
        assert torch.equal(b["is_exp"].squeeze(-1), b["uid"] >= 0)


def test_memmap_storage_and_device_argument(tmp_path):
    bufs = []
    for name, exp, n in (("exp", True, 300), ("col", False, 20)):
        rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=tmp_path / name))
        rb.extend(_rows(n, exp))
        bufs.append(rb)
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")  # a GPU run checks the move
    rb = RatioReplayBuffer(*bufs, ratio=0.015, batch_size=256, seed=5, device=dev)
    b = rb.sample()
    assert b.batch_size == torch.Size([256]) and b["observation"].device.type == dev.type
    assert b["is_exp"].device.type == dev.type and int((~b["is_exp"]).sum()) in (3, 4)


def test_state_dict_roundtrip_reproduces_next_samples(tmp_path):
    def build():
        exp = make_buffer(_rows(400, True), sampler=SamplerWithoutReplacement())
        col = make_buffer(_rows(25, False))
        torch.manual_seed(0)  # identical storage contents in both builds
        return RatioReplayBuffer(exp, col, ratio=0.03, batch_size=64, seed=6)

    torch.manual_seed(0)
    a = build()
    for _ in range(9):
        a.sample()
    path = tmp_path / "rb.pt"
    torch.save(a.state_dict(), path)
    expected = [a.sample()["uid"] for _ in range(12)]

    torch.manual_seed(0)
    b = build()
    b.load_state_dict(torch.load(path, weights_only=True))
    got = [b.sample()["uid"] for _ in range(12)]
    assert all(torch.equal(x, y) for x, y in zip(expected, got))
    # a fresh buffer without the state draws something else
    torch.manual_seed(0)
    c = build()
    assert not all(torch.equal(x, c.sample()["uid"]) for x in expected[:3])


def _one_line(excinfo):
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"ratio": 1.5}, "ratio"),
        ({"ratio": -0.1}, "ratio"),
        ({"ratio": "half"}, "ratio"),
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": 2.5}, "batch_size"),
        ({"rounding": "up"}, "rounding"),
    ],
)
def test_bad_settings_give_one_line_errors(kwargs, needle):
    with pytest.raises(ValueError) as err:
        _ratio(**kwargs)
    assert needle in _one_line(err)


def test_empty_buffers_and_mismatched_keys_errors():
    empty = TensorDictReplayBuffer(storage=LazyMemmapStorage(10))
    with pytest.raises(ValueError) as err:
        RatioReplayBuffer(make_buffer(_rows(10, True)), empty, ratio=0.015)
    assert "col buffer is empty" in _one_line(err)
    with pytest.raises(ValueError) as err:
        RatioReplayBuffer(empty, make_buffer(_rows(10, False)), ratio=0.5)
    assert "exp buffer is empty" in _one_line(err)
    # ratio 0 with no col data and ratio 1 with no exp data are fine
    assert RatioReplayBuffer(make_buffer(_rows(10, True)), None, ratio=0.0).sample(batch_size=4).shape[0] == 4
    RatioReplayBuffer(
        TensorDictReplayBuffer(storage=LazyMemmapStorage(3)), make_buffer(_rows(10, False)), ratio=1.0
    )
    other = _rows(10, False)
    del other["next", "reward"]
    with pytest.raises(ValueError) as err:
        RatioReplayBuffer(make_buffer(_rows(10, True)), make_buffer(other), ratio=0.1)
    msg = _one_line(err)
    assert "different keys" in msg and "reward" in msg
