"""Transitions/s a replay server accepts over Zenoh from K publisher processes, against in-process inserts.

Value: a real `ReplayServer` + `ReplayService` (rate limiter off, default 1M-transition capacity) in this process,
listening on loopback; K child processes each put the same pre-built `Episodes` message (2 FetchPush episodes, as an
actor with the default envs_per_actor sends) M times, as fast as the reliable, blocking publisher lets them -- the
actor's publisher settings. The clock runs from the 'go' to the moment `service.inserted` counts every transition
(exact count, bounded polling); rejected messages fail the run.
Baseline: `ReplayService.insert` of the same decoded episodes, as many times, in this process (and, beside it,
`insert_payload`: decode + validate + insert, which is what the server does per message).
Both buffers are touched once beforehand, so page faults of a fresh buffer are in neither.

With `--tls` the head configuration (K=2, 2 episodes a message) is also measured over mutual TLS (the deploy/zenoh
setup: a test CA, certificates both ways), and both links with Zenoh shared memory off (every byte through the
link, as between hosts), each beside its own in-process baseline: the JSON line gains tls_* fields and the
TLS / TCP ratios.
"""

from __future__ import annotations

import time

from benchmarks._common import (
    FETCH_PUSH,
    Children,
    bench_run_id,
    env_spec_and_reward,
    link_cfgs,
    load_note,
    median,
    ratio,
    say,
    synthetic_episodes,
    wait_for,
)

NAME = "replay_ingest"
DESCRIPTION = "transitions/s a replay server accepts over Zenoh from K publisher processes vs in-process inserts"
TARGET = 500_000


def publisher_child(zcfg, run_id: str, spec, n_episodes: int, seed: int, commands, done, ready, stop) -> None:
    """Child: one reliable, blocking Episodes publisher (the actor's settings). Each command M puts the pre-built
    message M times and reports (start, end); None ends it."""
    import numpy as np
    import zenoh

    from common.messages import key_episodes
    from common.transport import open_session

    payload = synthetic_episodes(spec, n_episodes, np.random.default_rng(seed), actor_id=seed).encode()
    with open_session(zcfg) as session:
        pub = session.declare_publisher(
            key_episodes(run_id, seed),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        try:
            wait_for(lambda: pub.matching_status.matching, 60.0, "the replay server's subscriber")
            ready.set()
            while not stop.is_set():
                cmd = commands.get()
                if cmd is None:
                    break
                t0 = time.monotonic()
                for _ in range(cmd):
                    pub.put(payload)
                done.put((seed, t0, time.monotonic()))
        finally:
            pub.undeclare()


def touch(service) -> None:
    """Fault in every page of the buffer, so a first pass does not pay for it."""
    b = service.buffer
    for a in (b.obs, b.achieved_goal, b.desired_goal, b.actions):
        a.fill(0.0)


def _unbounded_config():
    """The server under test with no flow control and no per-actor bucket (ReplayConfig.actor_env_steps_per_s 0): its
    producers send one actor id's messages flat out on purpose; the benchmark measures the server's ingest."""
    from common.config import ReplayConfig

    return ReplayConfig(samples_per_insert=0.0, actor_env_steps_per_s=0.0)


def in_process(spec, rfn, eps, payload, messages: int) -> tuple[float, float]:
    """(insert transitions/s, insert_payload transitions/s) for `messages` messages into a fresh, touched service."""
    from replay_server.service import ReplayService

    per = eps.n * eps.horizon
    svc = ReplayService(spec, _unbounded_config(), rfn)
    touch(svc)
    t0 = time.monotonic()
    for _ in range(messages):
        svc.insert(eps)
    insert_rate = messages * per / (time.monotonic() - t0)
    t0 = time.monotonic()
    for _ in range(messages):
        svc.insert_payload(payload)
    payload_rate = messages * per / (time.monotonic() - t0)
    if svc.rejected:
        raise RuntimeError(f"in-process insert_payload rejected {svc.rejected}: {svc.last_reject_reason}")
    return insert_rate, payload_rate


def over_zenoh(
    k: int, n_episodes: int, transitions: int, rounds: int, spec, rfn, eps, payload, link: str = "tcp",
    shared_memory: bool = True, tls_dir: str | None = None,
) -> dict:
    """Alternating rounds: in-process baseline, then K publishers into a live server over `link` (tcp, tls).
    Medians over the rounds."""
    from common.transport import open_session
    from replay_server.server import ReplayServer
    from replay_server.service import ReplayService

    per_msg = n_episodes * spec.horizon
    per_pub = max(1, transitions // (k * per_msg))
    expected = per_pub * k * per_msg
    run_id = bench_run_id(NAME) + f"-{link}-{'shm' if shared_memory else 'socket'}"
    listen, connect = link_cfgs(link, shared_memory, tls_dir)
    zen, zen_cpu, base, base_payload = [], [], [], []
    service = ReplayService(spec, _unbounded_config(), rfn)
    touch(service)
    with open_session(listen) as session, Children() as children:
        server = ReplayServer(session, run_id, service, stats_every_s=1.0)
        try:
            done = children.queue()
            commands, readies = [], []
            for i in range(k):
                cq, ready = children.queue(), children.event()
                children.start(
                    publisher_child,
                    connect,
                    run_id,
                    spec,
                    n_episodes,
                    i,
                    cq,
                    done,
                    ready,
                    name=f"publisher{i}",
                )
                commands.append(cq)
                readies.append(ready)
            wait_for(
                lambda: all(r.is_set() for r in readies), 120.0, f"{k} publisher(s) to match the server", interval=0.05
            )
            for r in range(rounds):
                b, bp = in_process(spec, rfn, eps, payload, expected // per_msg)
                base.append(b)
                base_payload.append(bp)
                start = service.inserted
                c0 = time.process_time()
                t0 = time.monotonic()
                for cq in commands:
                    cq.put(per_pub)
                try:
                    t1 = wait_for(
                        lambda s=start: service.inserted - s >= expected,
                        120.0,
                        f"{expected} transitions (got {service.inserted - start})",
                        interval=0.001,
                    )
                except TimeoutError:
                    children.check_alive()
                    raise
                cpu = time.process_time() - c0
                for _ in range(k):
                    done.get(timeout=30.0)
                time.sleep(0.05)
                got = service.inserted - start
                if got != expected or service.rejected:
                    raise RuntimeError(
                        f"counted {got} transitions where {expected} were sent; "
                        f"rejected {service.rejected} ({service.last_reject_reason})"
                    )
                zen.append(expected / (t1 - t0))
                zen_cpu.append(expected / cpu)
                say(
                    NAME,
                    f"K={k} x {n_episodes} episodes/message, {link}, shared memory {'on' if shared_memory else 'off'}, "
                    f"round {r + 1}/{rounds}: over Zenoh "
                    f"{zen[-1]:,.0f} transitions/s ({zen_cpu[-1]:,.0f} per server CPU-second, {expected:,} "
                    f"counted exactly); in-process insert {b:,.0f}, decode+insert {bp:,.0f}",
                )
            for cq in commands:
                cq.put(None)
        finally:
            server.close()
    return {
        "zenoh": median(zen),
        "zenoh_per_server_cpu_s": median(zen_cpu),
        "insert": median(base),
        "insert_payload": median(base_payload),
        "messages_per_s": median(zen) / per_msg,
        "transitions_per_round": expected,
    }


def run(quick: bool = False, tls: bool = False) -> dict:
    say(NAME, load_note())
    spec, rfn = env_spec_and_reward(FETCH_PUSH)
    import numpy as np

    configs = [(2, 2)] if quick else [(2, 2), (1, 2), (4, 2), (2, 16)]
    transitions, rounds = (400_000, 2) if quick else (1_000_000, 3)
    results = {}
    for k, n_eps in configs:
        eps = synthetic_episodes(spec, n_eps, np.random.default_rng(0))
        payload = eps.encode()
        say(
            NAME,
            f"K={k} publishers, {n_eps} episodes ({n_eps * spec.horizon} transitions, {len(payload):,} bytes) "
            f"per message",
        )
        results[(k, n_eps)] = over_zenoh(k, n_eps, transitions, rounds, spec, rfn, eps, payload)
    head = results[(2, 2)]
    side = _tls_side_by_side(spec, rfn, transitions, rounds, head) if tls else {}
    out = {
        "value": head["zenoh"],
        "baseline": head["insert"],
        "ratio": ratio(head["zenoh"], head["insert"]),
        "unit": "transitions/s",
        "publishers": 2,
        "episodes_per_message": 2,
        "env": FETCH_PUSH,
        "target": TARGET,
        "meets_target": bool(head["zenoh"] >= TARGET),
        "per_server_cpu_s": head["zenoh_per_server_cpu_s"],
        "baseline_decode_insert": head["insert_payload"],
        "load": load_note(),
        **side,
    }
    for (k, n_eps), r in results.items():
        if (k, n_eps) != (2, 2):
            out[f"k{k}_n{n_eps}"] = round(r["zenoh"])
            out[f"k{k}_n{n_eps}_baseline"] = round(r["insert"])
    return out


def _tls_side_by_side(spec, rfn, transitions: int, rounds: int, tcp_shm: dict) -> dict:
    """The head configuration over mutual TLS, and both links with shared memory off, beside plain TCP."""
    import tempfile

    import numpy as np

    from benchmarks._common import tls_material

    eps = synthetic_episodes(spec, 2, np.random.default_rng(0))
    payload = eps.encode()
    with tempfile.TemporaryDirectory(prefix="coop-bench-tls-") as tmp:
        tls_material(tmp)
        got = {("tcp", True): tcp_shm}
        for link, shm in (("tls", True), ("tcp", False), ("tls", False)):
            got[(link, shm)] = over_zenoh(2, 2, transitions, rounds, spec, rfn, eps, payload, link, shm, tmp)
    for shm in (True, False):
        tcp, tls = got[("tcp", shm)]["zenoh"], got[("tls", shm)]["zenoh"]
        say(NAME, f"shared memory {'on ' if shm else 'off'}: TLS {tls:,.0f} vs TCP {tcp:,.0f} transitions/s "
                  f"(TLS / TCP {ratio(tls, tcp):.3f})")
    return {
        "tls_value": got[("tls", True)]["zenoh"],
        "tls_vs_tcp": ratio(got[("tls", True)]["zenoh"], got[("tcp", True)]["zenoh"]),
        "tls_per_server_cpu_s": got[("tls", True)]["zenoh_per_server_cpu_s"],
        "tcp_socket_value": got[("tcp", False)]["zenoh"],
        "tls_socket_value": got[("tls", False)]["zenoh"],
        "tls_vs_tcp_socket": ratio(got[("tls", False)]["zenoh"], got[("tcp", False)]["zenoh"]),
        "tcp_socket_per_server_cpu_s": got[("tcp", False)]["zenoh_per_server_cpu_s"],
        "tls_socket_per_server_cpu_s": got[("tls", False)]["zenoh_per_server_cpu_s"],
    }
