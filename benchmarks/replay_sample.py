"""HER-relabelled batches/s served over Zenoh against in-process sampling, at batch 256 and 1024.

Value: `learner.batch_source.ZenohBatchSource` (the learner's defaults: 2 batches per reply, 4 requests in flight)
drained as fast as it delivers, in this process, from a real `ReplayServer` (rate limiter off) in a child process
holding a synthetic FetchPush buffer. Baseline: `InProcessBatchSource` (`ReplayService.sample`, one batch a call) on
a service filled with the same seed, hence the same content. Alternating windows; medians. In full mode also the
in-process cost against the replay size (10k, 100k, 1M transitions).
"""

from __future__ import annotations

import time

from benchmarks._common import (
    FETCH_PUSH,
    Children,
    bench_run_id,
    connect_cfg,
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

NAME = "replay_sample"
DESCRIPTION = (
    "HER batches/s (256, 1024) over Zenoh (ZenohBatchSource + ReplayServer) vs in-process ReplayService.sample"
)
REPLAY_SIZE = 200_000


def drain(source, seconds: float, warmup: int) -> float:
    """Batches/s `source.next_batch` delivers, after `warmup` batches, over at least `seconds`."""
    for _ in range(warmup):
        if source.next_batch(timeout=30.0) is None:
            raise TimeoutError("no batch within 30 s")
    n = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if source.next_batch(timeout=30.0) is None:
            raise TimeoutError("no batch within 30 s")
        n += 1
    return n / (time.monotonic() - t0)


def sample_rates(service, session, run_id: str, batch_size: int, rounds: int, seconds: float, lcfg, rcfg) -> dict:
    from learner.batch_source import InProcessBatchSource, ZenohBatchSource

    local, remote = [], []
    warmup = 2 * lcfg.prefetch * rcfg.batches_per_reply
    for r in range(rounds):
        local.append(drain(InProcessBatchSource(service, batch_size), seconds, 2))
        source = ZenohBatchSource(session, run_id, batch_size, rcfg.batches_per_reply, lcfg.prefetch)
        try:
            remote.append(drain(source, seconds, warmup))
        finally:
            source.close()
        say(
            NAME,
            f"batch {batch_size}, round {r + 1}/{rounds}: over Zenoh {remote[-1]:.0f} batches/s, "
            f"in-process {local[-1]:.0f} batches/s",
        )
    return {"zenoh": median(remote), "local": median(local)}


def run(quick: bool = False) -> dict:
    from benchmarks._common import default_cfgs
    from common.transport import open_session

    say(NAME, load_note())
    rounds, seconds = (2, 2.0) if quick else (3, 4.0)
    cfgs = default_cfgs(FETCH_PUSH)
    lcfg, rcfg = cfgs["learner"], cfgs["replay"]
    endpoint = loopback_endpoint()
    run_id = bench_run_id(NAME)
    results = {}
    with Children() as children:
        ready = children.event()
        children.start(
            replay_server_child, listen_cfg(endpoint), run_id, FETCH_PUSH, REPLAY_SIZE, 0, 0.0, ready, name="replay"
        )
        service = prefilled_service(FETCH_PUSH, REPLAY_SIZE, seed=0)
        say(NAME, f"replay holds {service.buffer.size:,} synthetic FetchPush transitions (both sides, same seed)")
        wait_for(ready.is_set, 120.0, "the replay child")
        with open_session(connect_cfg(endpoint)) as session:
            for bs in (256, 1024):
                results[bs] = sample_rates(service, session, run_id, bs, rounds, seconds, lcfg, rcfg)
        service.close()
    sizes = {}
    if not quick:
        from learner.batch_source import InProcessBatchSource

        for size in (10_000, 100_000, 1_000_000):
            svc = prefilled_service(FETCH_PUSH, size, seed=0)
            sizes[size] = drain(InProcessBatchSource(svc, 256), seconds, 2)
            say(
                NAME,
                f"in-process, batch 256, replay size {size:,}: {sizes[size]:.0f} batches/s "
                f"({1e3 / sizes[size]:.2f} ms a batch)",
            )
            svc.close()
            del svc
    out = {
        "value": results[256]["zenoh"],
        "baseline": results[256]["local"],
        "ratio": ratio(results[256]["zenoh"], results[256]["local"]),
        "unit": "batches/s (batch 256)",
        "b1024_value": results[1024]["zenoh"],
        "b1024_baseline": results[1024]["local"],
        "b1024_ratio": ratio(results[1024]["zenoh"], results[1024]["local"]),
        "replay_size": REPLAY_SIZE,
        "batches_per_reply": rcfg.batches_per_reply,
        "prefetch": lcfg.prefetch,
        "load": load_note(),
    }
    for size, rate in sizes.items():
        out[f"local_b256_size_{size}"] = rate
    return out
