"""ThreadGovernor: keeps the faster thread count, probes the other, never changes results."""

from __future__ import annotations

import pytest
import torch

from td3_rl._fast import threads as threads_mod
from td3_rl._fast.threads import ThreadGovernor, available_cores, kernels_thread_invariant


@pytest.fixture(autouse=True)
def _restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


class FakeClock:
    """perf_counter whose batches take ``cost[threads]`` seconds."""

    def __init__(self, cost: dict[int, float]) -> None:
        self.cost, self.now = cost, 0.0

    def __call__(self) -> float:
        return self.now

    def run_batch(self, gov: ThreadGovernor) -> int:
        gov.start()
        used = torch.get_num_threads()
        self.now += self.cost[used]
        gov.stop()
        return used


def test_keeps_the_faster_count_and_probes_the_other(monkeypatch):
    clock = FakeClock({2: 0.010, 1: 0.030})
    monkeypatch.setattr(threads_mod.time, "perf_counter", clock)
    gov = ThreadGovernor((2, 1), probe_every=10)
    used = [clock.run_batch(gov) for _ in range(100)]
    assert gov.current == 2
    # Probes at batches 2 and 12, then, each losing by 3x, after 20 and 40 more batches.
    assert [i + 1 for i, n in enumerate(used) if n == 1] == [2, 12, 32, 72]


def test_a_close_race_is_probed_every_probe_every_batches(monkeypatch):
    clock = FakeClock({2: 0.010, 1: 0.0109})
    monkeypatch.setattr(threads_mod.time, "perf_counter", clock)
    gov = ThreadGovernor((2, 1), probe_every=10)
    used = [clock.run_batch(gov) for _ in range(100)]
    assert gov.current == 2 and used.count(1) == 10


def test_switches_when_a_core_gets_busy_and_back_when_it_frees(monkeypatch):
    clock = FakeClock({2: 0.010, 1: 0.015})
    monkeypatch.setattr(threads_mod.time, "perf_counter", clock)
    gov = ThreadGovernor((2, 1), probe_every=10)
    for _ in range(30):
        clock.run_batch(gov)
    assert gov.current == 2
    clock.cost = {2: 0.060, 1: 0.020}  # another process takes a core: two threads collapse
    for _ in range(25):
        clock.run_batch(gov)
    assert gov.current == 1
    clock.cost = {2: 0.010, 1: 0.015}  # the core is free again
    for _ in range(45):
        clock.run_batch(gov)
    assert gov.current == 2


def test_batches_without_updates_are_not_measured(monkeypatch):
    gov = ThreadGovernor((2, 1))
    gov.stop()  # the random warm-up: post_steps without pre_optim_steps
    assert gov.seconds == {} and gov.batches == 0


def test_bad_choices_are_refused():
    with pytest.raises(ValueError, match="thread counts"):
        ThreadGovernor((0, 1))


def test_kernels_are_thread_invariant_where_the_governor_runs():
    # The governor only ever runs where this holds; on a one-core machine there is no choice.
    if available_cores() < 2:
        assert ThreadGovernor.for_machine() is None
        return
    invariant = kernels_thread_invariant((available_cores(), 1))
    assert (ThreadGovernor.for_machine() is not None) == invariant


@pytest.mark.slow
def test_a_run_with_chosen_threads_computes_what_a_one_thread_run_does(tmp_path):
    """threads=0 lets the governor switch counts mid-run; the parameters stay bit-identical."""
    if ThreadGovernor.for_machine() is None:
        pytest.skip("no thread choice on this machine (one core, or kernels not thread-invariant)")
    from tiny_runs import config_factory, tiny_pendulum

    from td3_rl.trainers.training import build_trainer

    cfg = config_factory(tiny_pendulum(total_steps=1500, hidden_sizes=(64, 64), eval_every=0, checkpoint_every=0))
    params = {}
    for threads in (0, 1):
        trainer = build_trainer(cfg(tmp_path / f"t{threads}", threads=threads))
        gov = trainer.td3.thread_governor
        if threads == 0:
            assert gov is not None
            gov.probe_every = 2  # switch as often as possible
        trainer.train()
        trainer.td3.close()
        if threads == 0:
            assert len(gov.seconds) == 2  # both counts ran updates
        params[threads] = trainer.td3.loss.state_dict()
    assert params[0].keys() == params[1].keys()
    assert all(torch.equal(params[0][k], params[1][k]) for k in params[0])
