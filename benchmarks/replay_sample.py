"""HER-relabelled batches/s served over Zenoh against in-process sampling, at batch 256 and 1024.

Value: `learner.batch_source.ZenohBatchSource` (the learner's defaults: 2 batches per reply, 4 requests in flight)
drained as fast as it delivers, in this process, from a real `ReplayServer` (rate limiter off) in a child process
holding a synthetic FetchPush buffer. Baseline: `InProcessBatchSource` (`ReplayService.sample`, one batch a call) on
a service filled with the same seed, hence the same content. Alternating windows; medians. Over Zenoh twice, from two
replay children with the same content: with Zenoh shared memory on (the default; the value) and off (every byte over
loopback TCP), with the share of replies that arrived in shared memory. In full mode also the in-process cost against
the replay size (10k, 100k, 1M transitions).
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


def sample_rates(service, sessions: dict, run_id: str, batch_size: int, rounds: int, seconds: float, lcfg, rcfg) -> dict:
    """Alternating windows: in-process, then over Zenoh through each session in `sessions` (name -> session)."""
    from learner.batch_source import InProcessBatchSource, ZenohBatchSource

    local: list[float] = []
    remote: dict[str, list[float]] = {name: [] for name in sessions}
    shm: dict[str, list[int]] = {name: [0, 0] for name in sessions}  # replies in shared memory, replies
    warmup = 2 * lcfg.prefetch * rcfg.batches_per_reply
    for r in range(rounds):
        local.append(drain(InProcessBatchSource(service, batch_size), seconds, 2))
        for name, session in sessions.items():
            source = ZenohBatchSource(session, run_id, batch_size, rcfg.batches_per_reply, lcfg.prefetch)
            try:
                remote[name].append(drain(source, seconds, warmup))
            finally:
                source.close()
            shm[name][0] += source.replies_via_shm
            shm[name][1] += source.replies
        say(
            NAME,
            f"batch {batch_size}, round {r + 1}/{rounds}: "
            + ", ".join(f"over Zenoh ({name}) {remote[name][-1]:.0f} batches/s" for name in sessions)
            + f", in-process {local[-1]:.0f} batches/s",
        )
    out = {name: median(v) for name, v in remote.items()}
    out["local"] = median(local)
    out["shm_share"] = {name: (a / b if b else 0.0) for name, (a, b) in shm.items()}
    return out


def run(quick: bool = False) -> dict:
    from benchmarks._common import default_cfgs
    from common.transport import open_session

    say(NAME, load_note())
    rounds, seconds = (2, 2.0) if quick else (3, 4.0)
    cfgs = default_cfgs(FETCH_PUSH)
    lcfg, rcfg = cfgs["learner"], cfgs["replay"]
    endpoint = loopback_endpoint()
    run_id = bench_run_id(NAME)
    socket_endpoint = loopback_endpoint()
    results = {}
    with Children() as children:
        # Two replay children with the same content: Zenoh shared memory on (the default) and off.
        readies = [children.event(), children.event()]
        for (ep, shm), ready in zip(((endpoint, True), (socket_endpoint, False)), readies, strict=True):
            children.start(
                replay_server_child, listen_cfg(ep, shm), run_id, FETCH_PUSH, REPLAY_SIZE, 0, 0.0, ready,
                name="replay-shm" if shm else "replay-socket",
            )
        service = prefilled_service(FETCH_PUSH, REPLAY_SIZE, seed=0)
        say(NAME, f"replay holds {service.buffer.size:,} synthetic FetchPush transitions (every side, same seed)")
        wait_for(lambda: all(r.is_set() for r in readies), 120.0, "the replay children")
        with open_session(connect_cfg(endpoint)) as s_shm, open_session(connect_cfg(socket_endpoint, False)) as s_sock:
            sessions = {"shared memory": s_shm, "socket": s_sock}
            for bs in (256, 1024):
                results[bs] = sample_rates(service, sessions, run_id, bs, rounds, seconds, lcfg, rcfg)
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
    for bs in (256, 1024):
        r = results[bs]
        say(NAME, f"batch {bs}: shared memory / socket {ratio(r['shared memory'], r['socket']):.2f} "
                  f"(replies in shared memory: {r['shm_share']['shared memory']:.0%} / {r['shm_share']['socket']:.0%})")
    r256, r1024 = results[256], results[1024]
    out = {
        "value": r256["shared memory"],
        "baseline": r256["local"],
        "ratio": ratio(r256["shared memory"], r256["local"]),
        "unit": "batches/s (batch 256)",
        "b1024_value": r1024["shared memory"],
        "b1024_baseline": r1024["local"],
        "b1024_ratio": ratio(r1024["shared memory"], r1024["local"]),
        "socket_value": r256["socket"],
        "b1024_socket_value": r1024["socket"],
        "shm_vs_socket": ratio(r256["shared memory"], r256["socket"]),
        "b1024_shm_vs_socket": ratio(r1024["shared memory"], r1024["socket"]),
        "shm_share": min(r256["shm_share"]["shared memory"], r1024["shm_share"]["shared memory"]),
        "replay_size": REPLAY_SIZE,
        "batches_per_reply": rcfg.batches_per_reply,
        "prefetch": lcfg.prefetch,
        "load": load_note(),
    }
    for size, rate in sizes.items():
        out[f"local_b256_size_{size}"] = rate
    return out
