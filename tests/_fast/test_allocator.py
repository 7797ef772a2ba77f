"""td3_rl.tune_malloc: glibc keeps freed memory, so repeated allocations stop faulting."""

from __future__ import annotations

import resource
import sys

import pytest
import torch

from td3_rl import tune_malloc

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")


@linux_only
def test_freed_update_sized_memory_is_reused_without_page_faults():
    assert tune_malloc() is True
    # Roughly one update's activations: 12 tensors of 400-800 KB, all freed each round.
    shapes = [(256, 400), (256, 800), (2, 256, 300), (2, 256, 400)] * 3

    def one_round() -> None:
        kept = [torch.ones(s) for s in shapes]  # ones: touches every page
        del kept

    for _ in range(5):  # the heap grows to its working size
        one_round()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(50):
        one_round()
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    # Returning the memory each round would cost ≈ 1300 faults per round (5.3 MB / 4 KiB).
    assert faults < 50, f"{faults} page faults over 50 rounds"


@pytest.mark.parametrize(
    "kw",
    [{"trim_threshold_mib": 0}, {"trim_threshold_mib": 4096}, {"mmap_threshold_mib": 0}, {"mmap_threshold_mib": 33}],
)
def test_out_of_range_thresholds_are_refused(kw):
    with pytest.raises(ValueError, match="threshold_mib"):
        tune_malloc(**kw)
