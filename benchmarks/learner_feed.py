"""Learner DDPG updates/s fed over Zenoh against fed in-process, from the same pre-filled buffer.

A real `learner.learner.Learner` (default 3x256 networks, batch 256, one torch thread, weight broadcasts every 20
updates) is driven the way `Learner.run` drives it: ``batch = source.next_batch(); learner.train_step(batch)``.
Value: the batches come from `ZenohBatchSource` (learner defaults: 2 batches per reply, 4 requests in flight) and a
real `ReplayServer` (rate limiter off) in a child process. Baseline: `InProcessBatchSource` on a `ReplayService` filled
with the same seed (the same content), sampled in the learner's own thread as `coop train --two-process` does.
Alternating 1.5 s windows (8 pairs quick, 20 full); medians, and the median of the per-pair ratios. Updates per CPU-second of this process are reported beside the wall-clock rates.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

from benchmarks._common import (
    FETCH_PUSH,
    Children,
    bench_run_id,
    connect_cfg,
    default_cfgs,
    listen_cfg,
    load_note,
    loopback_endpoint,
    median,
    prefilled_service,
    ratio,
    replay_server_child,
    say,
    wait_for,
)
from benchmarks.replay_sample import REPLAY_SIZE

NAME = "learner_feed"
DESCRIPTION = "learner DDPG updates/s fed by ZenohBatchSource vs InProcessBatchSource from the same pre-filled buffer"
TARGET_RATIO = 0.95


def updates_per_s(learner, source, seconds: float, warmup: int) -> tuple[float, float]:
    """(updates per wall second, per CPU-second of this process) of next_batch + train_step, after `warmup` updates."""

    def step() -> None:
        got = source.next_batch(timeout=30.0)
        if got is None:
            raise TimeoutError("no batch within 30 s")
        learner.train_step(got[0])

    for _ in range(warmup):
        step()
    n = 0
    t0, c0 = time.monotonic(), time.process_time()
    while time.monotonic() - t0 < seconds:
        step()
        n += 1
    return n / (time.monotonic() - t0), n / (time.process_time() - c0)


def run(quick: bool = False) -> dict:
    from common.transport import open_session
    from learner.batch_source import InProcessBatchSource, ZenohBatchSource
    from learner.learner import Learner

    say(NAME, load_note())
    # Many short alternating windows: this VM's speed drifts by +-10% within a minute, and drift must hit both sides.
    rounds, seconds = (8, 1.5) if quick else (20, 1.5)
    cfgs = default_cfgs(FETCH_PUSH)
    lcfg, rcfg = cfgs["learner"], cfgs["replay"]
    endpoint = loopback_endpoint()
    run_id = bench_run_id(NAME)
    wall_z, wall_l, cpu_z, cpu_l = [], [], [], []
    with Children() as children, tempfile.TemporaryDirectory(prefix="coop-learner-feed-") as tmp:
        ready = children.event()
        children.start(
            replay_server_child, listen_cfg(endpoint), run_id, FETCH_PUSH, REPLAY_SIZE, 0, 0.0, ready, name="replay"
        )
        service = prefilled_service(FETCH_PUSH, REPLAY_SIZE, seed=0)
        wait_for(ready.is_set, 120.0, "the replay child")
        with open_session(connect_cfg(endpoint)) as session:
            local = InProcessBatchSource(service, lcfg.batch_size)
            learner = Learner(cfgs, service.spec, local, session, run_id, Path(tmp), threading.Event())
            try:
                say(
                    NAME,
                    f"learner on {learner.device}, torch threads {lcfg.torch_threads}, batch {lcfg.batch_size}, "
                    f"replay {service.buffer.size:,} transitions",
                )
                updates_per_s(learner, local, 0.0, 20)  # warm-up: allocator, first Adam steps
                # One Zenoh source for the whole run, as a learner keeps one; between its windows its prefetch
                # threads only top up the bounded queue and then block.
                remote = ZenohBatchSource(session, run_id, lcfg.batch_size, rcfg.batches_per_reply, lcfg.prefetch)
                try:
                    updates_per_s(learner, remote, 0.0, 2 * lcfg.prefetch * rcfg.batches_per_reply)
                    remote.empty_waits = 0
                    for r in range(rounds):
                        wl, cl = updates_per_s(learner, local, seconds, 2)
                        wz, cz = updates_per_s(learner, remote, seconds, 2)
                        wall_l.append(wl)
                        cpu_l.append(cl)
                        wall_z.append(wz)
                        cpu_z.append(cz)
                        say(
                            NAME,
                            f"round {r + 1}/{rounds}: Zenoh-fed {wz:.1f} updates/s ({cz:.1f} per CPU-second), "
                            f"in-process {wl:.1f} updates/s ({cl:.1f} per CPU-second), ratio {wz / wl:.3f}",
                        )
                    waits = remote.empty_waits
                finally:
                    remote.close()
            finally:
                learner.close()
        service.close()
    out = {
        "value": median(wall_z),
        "baseline": median(wall_l),
        "ratio": ratio(median(wall_z), median(wall_l)),
        "unit": "updates/s",
        "target_ratio": TARGET_RATIO,
        "per_cpu_s_value": median(cpu_z),
        "per_cpu_s_baseline": median(cpu_l),
        "per_cpu_s_ratio": ratio(median(cpu_z), median(cpu_l)),
        "batch_size": lcfg.batch_size,
        "replay_size": REPLAY_SIZE,
        "learner_waits": waits,
        "pair_ratio_median": median([z / local for z, local in zip(wall_z, wall_l, strict=True)]),
        "rounds": rounds,
        "load": load_note(),
    }
    say(
        NAME,
        f"Zenoh-fed {out['value']:.1f} vs in-process {out['baseline']:.1f} updates/s -> ratio {out['ratio']:.3f} "
        f"(target >= {TARGET_RATIO}); median of the {rounds} paired ratios {out['pair_ratio_median']:.3f}; per CPU-second "
        f"ratio {out['per_cpu_s_ratio']:.3f}; the learner found no batch "
        f"ready {waits} times",
    )
    return out
