"""One BLAS / OpenMP thread per process (stdlib only, so it can run before numpy is imported).

coop's parallelism is its processes. A multi-threaded OpenBLAS also spins a second core after every small matmul of
the actor's numpy policy (a 2x256 forward pass: 25 us of CPU with two threads, 16 us with one; actor_overhead
FetchReach 0.83 -> 0.89 per CPU-second). The setting only takes effect if made before numpy loads.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread(env: MutableMapping[str, str] = os.environ) -> MutableMapping[str, str]:
    """Default every BLAS / OpenMP thread-count variable in `env` to 1 (values already set win); returns `env`."""
    for var in THREAD_VARS:
        env.setdefault(var, "1")
    return env


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


def keep_freed_heap(threshold_bytes: int = 32 << 20) -> bool:
    """Have glibc's malloc keep freed memory instead of handing it back to the kernel (and serve blocks below
    `threshold_bytes` from the heap, not from fresh mmaps).

    A DDPG update allocates and frees dozens of 0.1-1 MB activation and gradient tensors; with glibc's defaults many of
    them come from fresh pages: 130-500 page faults per update of batch 512, each a zeroed 4 KiB page. After this call
    there are 0-1 (`python -m benchmarks learner_update` counts them). Returns False (and changes nothing) where the C library is not glibc."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_TRIM_THRESHOLD, threshold_bytes)) and bool(mallopt(M_MMAP_THRESHOLD, threshold_bytes))
