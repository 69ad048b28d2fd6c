from __future__ import annotations

import resource
import sys

import numpy as np
import pytest

from common.threads import keep_freed_heap, one_blas_thread


def test_one_blas_thread_keeps_values_already_set():
    env = one_blas_thread({"OMP_NUM_THREADS": "4"})
    assert env == {"OMP_NUM_THREADS": "4", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_keep_freed_heap_stops_page_faults_on_repeated_large_allocations():
    assert keep_freed_heap()
    np.ones(1 << 18, np.float32)  # 1 MiB: the heap grows once
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(200):
        np.ones(1 << 18, np.float32)  # freed at once; with glibc's defaults each is a fresh mmap (256 faults)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 200, f"{faults} page faults for 200 reused 1 MiB blocks"


def test_flush_denormals_zeroes_subnormals_in_the_calling_thread():
    import threading

    import torch

    from learner.learner import flush_denormals

    seen = {}

    def body() -> None:  # the FTZ/DAZ flags are per thread: set them in a thread of our own
        seen["set"] = flush_denormals()
        seen["value"] = float(torch.tensor([1e-39]) * 1.0)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    if not seen["set"]:
        pytest.skip("this CPU has no flush-to-zero mode")
    assert seen["value"] == 0.0
