"""make_replay_buffer: storages, prioritized sampling, seeded sampling, errors."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import PrioritizedSampler, RandomSampler

import td3_rl.data.replay as replay
from td3_rl.data.replay import make_replay_buffer
from td3_rl.trainers.config import TD3Config


def _data(n: int = 50) -> TensorDict:
    return TensorDict(
        {"observation": torch.arange(n, dtype=torch.float32).unsqueeze(-1), "next": {"reward": torch.zeros(n, 1)}},
        [n],
    )


def test_defaults_follow_the_config():
    cfg = TD3Config(buffer_size=500, batch_size=7)
    rb = make_replay_buffer(cfg)
    assert isinstance(rb, TensorDictReplayBuffer)
    assert isinstance(rb.storage, LazyTensorStorage) and not isinstance(rb.storage, LazyMemmapStorage)
    assert isinstance(rb.sampler, RandomSampler)
    assert rb.storage.max_size == 500
    rb.extend(_data())
    out = rb.sample()
    assert out.shape == (7,) and "index" in out.keys()


def test_keyword_defaults_need_no_config():
    rb = make_replay_buffer()
    assert isinstance(rb.storage, LazyTensorStorage) and not isinstance(rb.storage, LazyMemmapStorage)
    assert isinstance(rb.sampler, RandomSampler)
    assert rb.storage.max_size == 1_000_000 and rb.batch_size == 100
    rb = make_replay_buffer(capacity=20, batch_size=5)
    rb.extend(_data(30))  # circular: keeps the last 20
    assert len(rb) == 20 and rb.sample().shape == (5,)


def test_defaults_are_the_configs():
    cfg = TD3Config()
    fields = {name: getattr(cfg, field) for name, field in replay._CONFIG_FIELDS.items()}
    assert replay.DEFAULTS == fields


def test_keywords_override_the_config():
    rb = make_replay_buffer(TD3Config(buffer_size=500), capacity=20, batch_size=5)
    assert rb.storage.max_size == 20
    rb.extend(_data(30))  # circular: keeps the last 20
    assert len(rb) == 20 and rb.sample().shape == (5,)


def test_a_config_like_object_is_duck_typed():
    fields = {"buffer_size": 30, "batch_size": 3, "buffer_storage": "memory", "device": "cpu"}
    fields.update(prioritized=False, priority_alpha=0.6, priority_beta=0.4, resolved_run_dir=None)
    rb = make_replay_buffer(SimpleNamespace(**fields))
    assert rb.storage.max_size == 30 and rb.batch_size == 3


def test_the_data_tier_does_not_import_the_trainers():
    code = "import sys, td3_rl.data.replay; print(any(m.startswith('td3_rl.trainers') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_memmap_lives_in_the_run_folder(tmp_path):
    cfg = TD3Config(run_dir=str(tmp_path / "run"), buffer_storage="memmap", buffer_size=100, batch_size=4)
    rb = make_replay_buffer(cfg)
    assert isinstance(rb.storage, LazyMemmapStorage)
    rb.extend(_data())
    files = list((tmp_path / "run" / "replay").rglob("*.memmap"))
    assert files, "memmap files should be written under <run_dir>/replay"
    assert rb.sample().shape == (4,)


def test_memmap_scratch_dir_override(tmp_path):
    rb = make_replay_buffer(capacity=10, batch_size=2, storage="memmap", scratch_dir=tmp_path / "scratch")
    rb.extend(_data(5))
    assert list((tmp_path / "scratch").rglob("*.memmap"))
    cfg = TD3Config(run_dir=str(tmp_path / "run"), buffer_storage="memmap", buffer_size=100, batch_size=4)
    make_replay_buffer(cfg, scratch_dir=tmp_path / "other").extend(_data(5))
    assert list((tmp_path / "other").rglob("*.memmap")) and not (tmp_path / "run").exists()


@pytest.mark.parametrize("prioritized", [False, pytest.param(True, marks=pytest.mark.needs_per)])
def test_sampling_is_reproducible_under_manual_seed(prioritized):
    rb = make_replay_buffer(capacity=100, batch_size=16, prioritized=prioritized)
    rb.extend(_data())
    torch.manual_seed(123)
    first = [rb.sample()["index"] for _ in range(3)]
    torch.manual_seed(123)
    second = [rb.sample()["index"] for _ in range(3)]
    assert all(torch.equal(a, b) for a, b in zip(first, second))
    torch.manual_seed(124)
    assert not all(torch.equal(a, b) for a, b in zip(first, [rb.sample()["index"] for _ in range(3)]))


@pytest.mark.needs_per
def test_prioritized_uses_td_error():
    rb = make_replay_buffer(capacity=100, batch_size=64, prioritized=True, alpha=1.0, beta=0.4)
    assert isinstance(rb.sampler, PrioritizedSampler)
    rb.extend(_data(10))
    sample = rb.sample()
    assert "priority_weight" in sample.keys()
    # Put (almost) all the mass on item 3: samples concentrate there.
    prio = torch.full((10,), 1e-6)
    prio[3] = 1.0
    rb.update_priority(torch.arange(10), prio)
    torch.manual_seed(0)
    assert (rb.sample()["index"] == 3).float().mean() > 0.9
    # The same through the key the hook writes.
    sample = rb.sample()
    sample.set(replay.PRIORITY_KEY, torch.ones(64))
    rb.update_tensordict_priority(sample)


def test_prioritized_unavailable_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(replay, "prioritized_available", lambda: False)
    with pytest.raises(RuntimeError, match="compiled extension"):
        make_replay_buffer(capacity=10, batch_size=2, prioritized=True)
    make_replay_buffer(capacity=10, batch_size=2, prioritized=False)  # uniform still works


@pytest.mark.skipif(
    not torch.__version__.startswith("2.14."), reason="only the pinned torch (Makefile) promises the extension"
)
def test_extension_is_available_with_the_pinned_torch():
    assert replay.prioritized_available()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"capacity": 0}, "capacity"),
        ({"capacity": 10, "batch_size": 11}, "batch_size"),
        ({"capacity": 10, "batch_size": 0}, "batch_size"),
        ({"capacity": 10, "batch_size": 2, "storage": "disk"}, "storage"),
        ({"capacity": 10, "batch_size": 2, "storage": "memmap"}, "scratch_dir"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_replay_buffer(**kwargs)


@pytest.mark.needs_per
@pytest.mark.parametrize("exponent", ["alpha", "beta"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -0.5])
def test_prioritized_exponents_must_be_finite_and_non_negative(exponent, value):
    with pytest.raises(ValueError, match=f"prioritized replay's {exponent} must be a finite number >= 0"):
        make_replay_buffer(capacity=100, batch_size=8, prioritized=True, **{exponent: value})
