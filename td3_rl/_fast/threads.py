"""Torch's thread count chosen while training, from the measured time of the updates.

Splitting TD3's small GEMMs over every core pays only while every core is free, so
the faster count depends on what else the machine runs. :class:`ThreadGovernor` times
each batch's updates, probes the other count now and then, and keeps the faster one.
It only chooses when :func:`kernels_thread_invariant` holds, so the choice changes
how fast a run is, never what it computes.

Example:
    >>> import torch
    >>> gov = ThreadGovernor(choices=(2, 1), probe_every=4)
    >>> before = torch.get_num_threads()
    >>> for _ in range(8):
    ...     gov.start()
    ...     gov.stop()
    >>> sorted(gov.seconds) == [1, 2] and gov.current in (1, 2)
    True
    >>> torch.set_num_threads(before)
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import torch

__all__ = ["ThreadGovernor", "available_cores", "kernels_thread_invariant"]


def available_cores() -> int:
    """CPUs this process may run on (its affinity mask; ``os.cpu_count()`` where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def kernels_thread_invariant(choices: Sequence[int], batch: int = 256, width: int = 400) -> bool:
    """Whether an update's kinds of kernel (addmm, mm, bmm, column sums) give identical bits at every
    thread count in ``choices``."""
    g = torch.Generator().manual_seed(0)
    x, w = torch.randn(batch, width, generator=g), torch.randn(width, width - 100, generator=g)
    b = torch.randn(width - 100, generator=g)
    xs, ws = torch.randn(2, batch, width, generator=g), torch.randn(2, width, width - 100, generator=g)

    def kernels() -> list[torch.Tensor]:
        return [torch.addmm(b, x, w), x.t() @ (x @ w), torch.bmm(xs, ws), torch.bmm(xs.transpose(1, 2), xs), x.sum(0)]

    before = torch.get_num_threads()
    try:
        results = []
        for n in choices:
            torch.set_num_threads(n)
            results.append(kernels())
    finally:
        torch.set_num_threads(before)
    return all(torch.equal(a, r) for other in results[1:] for a, r in zip(results[0], other))


class ThreadGovernor:
    """Keeps torch at the faster of a few thread counts, measured batch by batch.

    Args:
        choices: candidate thread counts; the first is the starting one.
        probe_every: batches between probes (doubling, up to 8x, while probes lose by 20%).
        margin: how much faster a candidate must be to replace the current count.
        skip: first batches not measured (the first updates allocate their workspaces).
    """

    def __init__(self, choices: Sequence[int], *, probe_every: int = 50, margin: float = 0.05, skip: int = 1) -> None:
        if not choices or any(int(n) < 1 for n in choices):
            raise ValueError(f"choices must be thread counts >= 1, got {list(choices)}")
        self.choices = tuple(dict.fromkeys(int(n) for n in choices))
        self.probe_every, self.margin, self.skip = max(2, probe_every), margin, skip
        self.current = self.choices[0]
        self.seconds: dict[int, float] = {}  # recent seconds per batch of updates, per thread count
        self.batches = 0
        self._probes = 0
        self._probe_at = skip + 1  # the first measured batch tries the other count
        self._interval = self.probe_every  # batches to the next probe
        self._running: int | None = None
        self._t0 = 0.0
        torch.set_num_threads(self.current)

    @classmethod
    def for_machine(cls, max_threads: int | None = None) -> ThreadGovernor | None:
        """All free cores vs one; ``None`` when there is nothing to choose or results would differ."""
        top = min(available_cores(), max_threads or available_cores())
        choices = (top, 1)
        if top == 1 or not kernels_thread_invariant(choices):
            return None
        return cls(choices)

    def register(self, trainer) -> None:  # a torchrl.trainers.Trainer
        """Time every batch's updates of ``trainer``."""
        trainer.register_op("pre_optim_steps", self.start)
        trainer.register_op("post_steps", self.stop)

    def start(self) -> None:
        """Before a batch's updates: pick the count to run them at."""
        self.batches += 1
        n = self.current
        if len(self.choices) > 1 and self.batches >= self._probe_at:
            others = [c for c in self.choices if c != self.current]
            n = others[self._probes % len(others)]
            self._probes += 1
            self._probe_at = self.batches + self._interval
        if n != torch.get_num_threads():
            torch.set_num_threads(n)
        self._running, self._t0 = n, time.perf_counter()

    def stop(self) -> None:
        """After a batch's updates: record their time and keep the faster count."""
        if self._running is None:  # a batch without updates (the random warm-up)
            return
        dt, n, self._running = time.perf_counter() - self._t0, self._running, None
        if self.batches <= self.skip:
            return
        old = self.seconds.get(n)
        if n == self.current:
            if old is not None and dt > 1.5 * old:  # the machine got busier: try the other count next
                self._probe_at, self._interval = self.batches + 1, self.probe_every
            self.seconds[n] = dt if old is None else 0.8 * old + 0.2 * dt
        else:  # a probe: the fresh figure replaces one from long ago
            self.seconds[n] = dt
            mine = self.seconds.get(self.current)
            # A probe that lost by far makes the next one wait longer (up to 8x): probes cost.
            far = mine is not None and dt > 1.2 * mine
            self._interval = min(2 * self._interval, 8 * self.probe_every) if far else self.probe_every
            self._probe_at = self.batches + self._interval
        best = min(self.seconds, key=self.seconds.__getitem__)
        if best != self.current and self.seconds[best] < (1 - self.margin) * self.seconds.get(self.current, 0.0):
            self.current = best
            self._probe_at = self.batches + 3  # confirm the switch against the count just left
        if torch.get_num_threads() != self.current:
            torch.set_num_threads(self.current)
