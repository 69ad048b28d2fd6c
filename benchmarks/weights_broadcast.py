"""Time from the learner publishing `Weights` to every one of N subscriber processes having decoded them.

Value: this process publishes default-size FetchPush `Weights` (3 x 256 actor, ~0.5 MB) on the weights key with the
learner's publisher settings; N child processes (N = 1 and 8) connected over loopback decode them with
`actors.actor.WeightsSlot` and then acknowledge with a `Stats` message carrying the version and the time.monotonic()
of their decode (one clock for every process on a Linux machine). Latency = the last subscriber's decode time minus
the moment before encoding began, since the learner encodes on every publish. One broadcast at a time.
Baseline: `Weights.encode()` + `Weights.decode()` in this process.

Each N is measured twice, in turn: with Zenoh shared memory on (`ZenohConfig.shared_memory`, the default: the payload
crosses in a shared-memory pool, only a descriptor over the socket) and off (every byte over loopback TCP); the JSON
line carries both and their ratio, and the share of broadcasts whose every copy did arrive in shared memory.

With `--tls`, each of those is measured again over mutual TLS (the deploy/zenoh setup: a test CA, certificates both
ways), in turn with plain TCP: the JSON line gains tls_* fields and the TLS / TCP ratios.
"""

from __future__ import annotations

import threading
import time

from benchmarks._common import (
    FETCH_PUSH,
    Children,
    bench_run_id,
    env_spec_and_reward,
    link_cfgs,
    load_note,
    median,
    percentile,
    random_weights,
    ratio,
    say,
    wait_for,
)

NAME = "weights_broadcast"
DESCRIPTION = "learner Weights (3x256 actor) to N=1/8 subscriber processes, published to decoded, vs encode+decode"
ACK_ROLE = "bench-weights-ack"


def subscriber_child(zcfg, run_id: str, ident: int, ready, stop) -> None:
    """Child: a WeightsSlot on the weights key; after each decode, a Stats ack with the version and the decode time."""
    from actors.actor import WeightsSlot
    from common.messages import Stats, key_stats, key_weights
    from common.transport import open_session, via_shared_memory

    slot = WeightsSlot()
    closing = threading.Lock()  # the callback thread may still be putting an ack when the child shuts down
    acking = True
    with open_session(zcfg) as session:
        ack = session.declare_publisher(key_stats(run_id, ACK_ROLE, ident))

        def on_weights(sample) -> None:
            slot.on_sample(sample)
            t = time.monotonic()
            w = slot.latest
            if w is not None:
                shm = via_shared_memory(sample.payload)
                with closing:
                    if acking:
                        ack.put(Stats(ACK_ROLE, str(ident), {"version": w.policy_version, "t": t, "shm": shm}).encode())

        sub = session.declare_subscriber(key_weights(run_id), on_weights)
        ready.set()
        stop.wait(600)
        with closing:
            acking = False
        sub.undeclare()
        ack.undeclare()


class Acks:
    """Decode times per policy version, from every subscriber."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.times: dict[int, dict[str, float]] = {}
        self.shm: dict[int, dict[str, bool]] = {}  # whether each copy arrived in shared memory

    def on_sample(self, sample) -> None:
        from common.messages import Stats

        s = Stats.decode(sample.payload.to_bytes())
        with self._cond:
            v = int(s.values["version"])
            self.times.setdefault(v, {})[s.ident] = float(s.values["t"])
            self.shm.setdefault(v, {})[s.ident] = bool(s.values.get("shm"))
            self._cond.notify_all()

    def wait_all(self, version: int, n: int, timeout: float) -> dict[str, float] | None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.times.get(version, {})) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return dict(self.times[version])


def broadcast_latencies(
    n: int, reps: int, weights, shared_memory: bool = True, link: str = "tcp", tls_dir: str | None = None
) -> tuple[list[float], list[float], float]:
    """(publish -> last decode, publish -> last ack received) in seconds, `reps` broadcasts to `n` fresh children over
    `link` (tcp, tls), and the share of the timed broadcasts whose every copy arrived in shared memory."""
    import zenoh

    from common.messages import key_stats, key_weights
    from common.transport import open_session

    run_id = bench_run_id(NAME) + f"-n{n}-{link}-{'shm' if shared_memory else 'socket'}"
    listen, connect = link_cfgs(link, shared_memory, tls_dir)
    acks = Acks()
    lat, rtt, all_shm = [], [], 0
    with open_session(listen) as session, Children() as children:
        pub = session.declare_publisher(key_weights(run_id), congestion_control=zenoh.CongestionControl.BLOCK)
        sub = session.declare_subscriber(key_stats(run_id, ACK_ROLE, "*"), acks.on_sample)
        try:
            readies = [children.event() for _ in range(n)]
            for i, ready in enumerate(readies):
                children.start(
                    subscriber_child, connect, run_id, i, ready, name=f"weights-sub{i}"
                )
            wait_for(lambda: all(r.is_set() for r in readies), 180.0, f"{n} subscriber processes", interval=0.05)
            # Warm-up: broadcast until one version reaches every subscriber (all routes are up), then a few more.
            version, warm = 0, 0
            deadline = time.monotonic() + 60.0
            while warm < 3:
                if time.monotonic() > deadline:
                    children.check_alive()
                    raise TimeoutError(f"weights did not reach all {n} subscribers within 60 s")
                version += 1
                weights.policy_version = version
                pub.put(weights.encode())
                if acks.wait_all(version, n, 0.5) is not None:
                    warm += 1
            for _ in range(reps):
                version += 1
                weights.policy_version = version
                time.sleep(0.05)
                t0 = time.monotonic()
                pub.put(weights.encode())
                got = acks.wait_all(version, n, 10.0)
                t_back = time.monotonic()
                if got is None:
                    raise TimeoutError(f"version {version} reached {len(acks.times.get(version, {}))} of {n}")
                lat.append(max(got.values()) - t0)
                rtt.append(t_back - t0)
                all_shm += all(acks.shm[version].values())
        finally:
            sub.undeclare()
            pub.undeclare()
    return lat, rtt, all_shm / reps


def run(quick: bool = False, tls: bool = False) -> dict:
    import tempfile

    from benchmarks._common import tls_material
    from common.messages import Weights

    say(NAME, load_note())
    reps = 15 if quick else 40
    spec, _ = env_spec_and_reward(FETCH_PUSH)
    weights = random_weights(spec)
    payload = weights.encode()
    say(NAME, f"Weights of a 3x256 FetchPush actor: {len(payload):,} bytes")
    local = []
    for _ in range(reps + 5):
        t0 = time.monotonic()
        Weights.decode(weights.encode())
        local.append(time.monotonic() - t0)
    local = local[5:]
    base = median(local)
    say(NAME, f"in-process encode + decode: median {base * 1e3:.2f} ms, p90 {percentile(local, 90) * 1e3:.2f} ms")
    res: dict[tuple[int, bool], dict] = {}
    tls_res: dict[tuple[int, bool], dict] = {}
    links = ("tcp", "tls") if tls else ("tcp",)
    # Each N twice, Zenoh shared memory on (the default) and off (every byte over the loopback link), alternated;
    # with --tls, each of those over TCP and over mutual TLS in turn.
    with tempfile.TemporaryDirectory(prefix="coop-bench-tls-") as tmp:
        if tls:
            tls_material(tmp)
        for n in (1, 8):
            for shm in (True, False):
                for link in links:
                    lat, rtt, shm_share = broadcast_latencies(n, reps, weights, shm, link, tmp)
                    r = {"median": median(lat), "p90": percentile(lat, 90), "rtt": median(rtt), "shm": shm_share}
                    (res if link == "tcp" else tls_res)[(n, shm)] = r
                    say(
                        NAME,
                        f"N={n}, {link}, shared memory {'on ' if shm else 'off'}: publish -> all decoded: median "
                        f"{r['median'] * 1e3:.2f} ms, p90 {r['p90'] * 1e3:.2f} ms (ack back at {r['rtt'] * 1e3:.2f} ms) "
                        f"over {reps} broadcasts; every copy in shared memory in {100 * shm_share:.0f}% of them",
                    )
    for n in (1, 8):
        say(NAME, f"N={n}: shared memory on / off latency: {ratio(res[(n, True)]['median'], res[(n, False)]['median']):.2f}")
    on1, on8, off1, off8 = res[(1, True)], res[(8, True)], res[(1, False)], res[(8, False)]
    side = {}
    if tls:
        for (n, shm), r in tls_res.items():
            tag = f"n{n}_{'shm' if shm else 'socket'}"
            side[f"tls_{tag}_ms"] = r["median"] * 1e3
            side[f"tls_vs_tcp_{tag}"] = ratio(r["median"], res[(n, shm)]["median"])
            say(NAME, f"N={n}, shared memory {'on ' if shm else 'off'}: TLS / TCP latency {side[f'tls_vs_tcp_{tag}']:.2f}")
    return {
        "value": on1["median"] * 1e3,
        "baseline": base * 1e3,
        "ratio": ratio(on1["median"], base),
        "unit": "ms (N=1, median)",
        "n1_p90_ms": on1["p90"] * 1e3,
        "n8_ms": on8["median"] * 1e3,
        "n8_p90_ms": on8["p90"] * 1e3,
        "n8_ratio": ratio(on8["median"], base),
        "n1_socket_ms": off1["median"] * 1e3,
        "n8_socket_ms": off8["median"] * 1e3,
        "n1_shm_vs_socket": ratio(on1["median"], off1["median"]),
        "n8_shm_vs_socket": ratio(on8["median"], off8["median"]),
        "shm_share": min(on1["shm"], on8["shm"]),
        "payload_bytes": len(payload),
        "broadcasts": reps,
        "load": load_note(),
        **side,
    }
