"""UniformBatchReader: the same batches as ``buffer.sample()``, and a fallback everywhere else."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ListStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs.transforms import RenameTransform

from td3_rl._fast.replay_reader import UniformBatchReader
from td3_rl.data.replay import make_replay_buffer


def _transitions(n: int, start: int = 0) -> TensorDict:
    """HalfCheetah-shaped transitions with float, bool and int64 leaves, values tied to their row."""
    rows = torch.arange(start, start + n, dtype=torch.float32).unsqueeze(-1)
    return TensorDict(
        {
            "observation": rows.expand(n, 26).clone(),
            "action": (rows / 7).expand(n, 6).clone(),
            "next": {
                "observation": (rows + 0.5).expand(n, 26).clone(),
                "reward": -rows,
                "terminated": (rows % 5 == 0),
                "truncated": (rows % 7 == 0),
                "done": (rows % 5 == 0) | (rows % 7 == 0),
                "step_count": rows.long(),
            },
        },
        [n],
    )


def _assert_same(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    assert a.batch_size == b.batch_size and a.device == b.device
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert torch.equal(x, y), key


def _draw_both(rb, read, seed: int, draws: int = 5):
    torch.manual_seed(seed)
    fast = [read() for _ in range(draws)]
    after_fast = torch.rand(3)
    torch.manual_seed(seed)
    stock = [rb.sample() for _ in range(draws)]
    after_stock = torch.rand(3)
    return fast, stock, after_fast, after_stock


@pytest.mark.parametrize("filled", [40, 100, 250])  # partly filled, exactly full, wrapped around
def test_same_batches_and_rng_stream_as_sample(filled):
    rb = make_replay_buffer(capacity=100, batch_size=32)
    rb.extend(_transitions(filled))
    read = UniformBatchReader(rb)
    assert read.is_direct()
    fast, stock, after_fast, after_stock = _draw_both(rb, read, seed=3)
    for a, b in zip(fast, stock):
        _assert_same(a, b)
        assert int(a["index"].max()) < min(filled, 100)
    # The reader consumed exactly the random numbers sample() consumes.
    assert torch.equal(after_fast, after_stock)


def test_batch_size_override_and_a_plain_replay_buffer():
    rb = ReplayBuffer(storage=LazyTensorStorage(50))  # no batch size of its own
    rb.extend(_transitions(30))
    read = UniformBatchReader(rb, batch_size=5)
    assert read.is_direct()
    torch.manual_seed(0)
    fast = read()
    torch.manual_seed(0)
    assert fast.shape == (5,)
    _assert_same(fast, rb.sample(5))


def test_reads_what_load_state_dict_put_in():
    rb = make_replay_buffer(capacity=64, batch_size=16)
    rb.extend(_transitions(64))
    read = UniformBatchReader(rb)
    read()  # touch the storage once before it is replaced
    other = make_replay_buffer(capacity=64, batch_size=16)
    other.extend(_transitions(64, start=1000))
    rb.load_state_dict(other.state_dict())
    batch = read()
    assert bool((batch["observation"] >= 1000).all())
    torch.manual_seed(1)
    fast = read()
    torch.manual_seed(1)
    _assert_same(fast, rb.sample())


def test_empty_buffer_gives_the_buffers_own_error():
    rb = make_replay_buffer(capacity=10, batch_size=2)
    read = UniformBatchReader(rb)
    with pytest.raises(Exception) as stock_error:
        rb.sample()
    with pytest.raises(type(stock_error.value)):
        read()


def _memmap(tmp_path):
    return make_replay_buffer(capacity=50, batch_size=8, storage="memmap", scratch_dir=tmp_path)


def _transformed(_):
    rb = make_replay_buffer(capacity=50, batch_size=8)
    rb.append_transform(RenameTransform(["observation"], ["obs"]))
    return rb


def _list_storage(_):
    return TensorDictReplayBuffer(storage=ListStorage(50), batch_size=8)


@pytest.mark.parametrize("make", [_memmap, _transformed, _list_storage], ids=["memmap", "transform", "list-storage"])
def test_other_buffers_fall_back_to_sample(make, tmp_path):
    rb = make(tmp_path)
    rb.extend(_transitions(30))
    read = UniformBatchReader(rb)
    assert not read.is_direct()
    torch.manual_seed(2)
    fast = read()
    torch.manual_seed(2)
    _assert_same(fast, rb.sample())


@pytest.mark.needs_per
def test_prioritized_buffer_falls_back_with_its_weights():
    rb = make_replay_buffer(capacity=50, batch_size=8, prioritized=True)
    rb.extend(_transitions(30))
    read = UniformBatchReader(rb)
    assert not read.is_direct()
    assert "priority_weight" in read().keys()


def test_a_non_tensor_leaf_falls_back_to_sample():
    rb = make_replay_buffer(capacity=20, batch_size=4)
    data = _transitions(10)
    data.set_non_tensor("label", "x")
    rb.extend(data)
    read = UniformBatchReader(rb)
    torch.manual_seed(0)
    fast = read()
    torch.manual_seed(0)
    stock = rb.sample()
    assert torch.equal(fast["index"], stock["index"])
    assert set(fast.keys(True, True)) == set(stock.keys(True, True))
