"""What drawing the normaliser rows costs an insert: `ReplayService.insert` of 2 FetchPush episodes (an actor's
message with the default envs_per_actor) with norm_rows_kept 0 (what a run with the default normaliser resolves to)
against 65,536 (normalizer_source 'episodes'), in alternating rounds in one process; prints the medians and the ratio.

    python -m benchmarks._insert_norm_rows [--messages 2000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks._common import FETCH_PUSH, env_spec_and_reward, median, synthetic_episodes


def per_insert_us(spec, rfn, eps, kept: int, messages: int) -> float:
    from common.config import ReplayConfig
    from replay_server.service import ReplayService

    svc = ReplayService(spec, ReplayConfig(samples_per_insert=0.0, norm_rows_kept=kept), rfn)
    for _ in range(messages):  # touch the ring once, so page faults are in neither measurement
        svc.insert(eps)
    t0 = time.perf_counter()
    for _ in range(messages):
        svc.insert(eps)
    return (time.perf_counter() - t0) / messages * 1e6


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--messages", type=int, default=2000)
    p.add_argument("--rounds", type=int, default=5)
    a = p.parse_args(argv)
    spec, rfn = env_spec_and_reward(FETCH_PUSH)
    eps = synthetic_episodes(spec, 2, np.random.default_rng(0))
    off, on = [], []
    for _ in range(a.rounds):
        off.append(per_insert_us(spec, rfn, eps, 0, a.messages))
        on.append(per_insert_us(spec, rfn, eps, 65536, a.messages))
    print(f"insert of 2 FetchPush episodes: {median(off):.0f} us without normaliser rows, {median(on):.0f} us with; "
          f"ratio {median(on) / median(off):.2f}")


if __name__ == "__main__":
    main()
