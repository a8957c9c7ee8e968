import resource
import sys

import pytest
import torch

from facefind_common.ops.allocator import keep_freed_memory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc options")
def test_freed_update_sized_buffers_are_reused_without_page_faults():
    assert keep_freed_memory()
    n = 8 << 20  # 8 MiB: above glibc's initial 128 KiB mmap threshold, like an update's activations
    torch.ones(n, dtype=torch.uint8)  # the first one may fault its pages in
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        torch.ones(n, dtype=torch.uint8)  # allocated, written, freed
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 20 * (n // 4096) // 10, faults  # freshly mapped pages would fault ~2048 times each
