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
