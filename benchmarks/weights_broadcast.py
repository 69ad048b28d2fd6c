"""Time from the learner publishing `Weights` to every one of N subscriber processes having decoded them.

Value: this process publishes default-size FetchPush `Weights` (3 x 256 actor, ~0.5 MB) on the weights key with the
learner's publisher settings; N child processes (N = 1 and 8) connected over loopback decode them with
`actors.actor.WeightsSlot` and then acknowledge with a `Stats` message carrying the version and the time.monotonic()
of their decode (one clock for every process on a Linux machine). Latency = the last subscriber's decode time minus
the moment before encoding began, since the learner encodes on every publish. One broadcast at a time.
Baseline: `Weights.encode()` + `Weights.decode()` in this process.
"""

from __future__ import annotations

import threading
import time

from benchmarks._common import (
    FETCH_PUSH,
    Children,
    bench_run_id,
    connect_cfg,
    env_spec_and_reward,
    listen_cfg,
    load_note,
    loopback_endpoint,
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
    from common.transport import open_session

    slot = WeightsSlot()
    with open_session(zcfg) as session:
        ack = session.declare_publisher(key_stats(run_id, ACK_ROLE, ident))

        def on_weights(sample) -> None:
            slot.on_sample(sample)
            t = time.monotonic()
            w = slot.latest
            if w is not None:
                ack.put(Stats(ACK_ROLE, str(ident), {"version": w.policy_version, "t": t}).encode())

        sub = session.declare_subscriber(key_weights(run_id), on_weights)
        ready.set()
        stop.wait(600)
        sub.undeclare()
        ack.undeclare()


class Acks:
    """Decode times per policy version, from every subscriber."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.times: dict[int, dict[str, float]] = {}

    def on_sample(self, sample) -> None:
        from common.messages import Stats

        s = Stats.decode(sample.payload.to_bytes())
        with self._cond:
            self.times.setdefault(int(s.values["version"]), {})[s.ident] = float(s.values["t"])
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


def broadcast_latencies(n: int, reps: int, weights) -> tuple[list[float], list[float]]:
    """(publish -> last decode, publish -> last ack received) in seconds, `reps` broadcasts to `n` fresh children."""
    import zenoh

    from common.messages import key_stats, key_weights
    from common.transport import open_session

    run_id = bench_run_id(NAME) + f"-n{n}"
    endpoint = loopback_endpoint()
    acks = Acks()
    lat, rtt = [], []
    with open_session(listen_cfg(endpoint)) as session, Children() as children:
        pub = session.declare_publisher(key_weights(run_id), congestion_control=zenoh.CongestionControl.BLOCK)
        sub = session.declare_subscriber(key_stats(run_id, ACK_ROLE, "*"), acks.on_sample)
        try:
            readies = [children.event() for _ in range(n)]
            for i, ready in enumerate(readies):
                children.start(subscriber_child, connect_cfg(endpoint), run_id, i, ready, name=f"weights-sub{i}")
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
        finally:
            sub.undeclare()
            pub.undeclare()
    return lat, rtt


def run(quick: bool = False) -> dict:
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
    res = {}
    for n in (1, 8):
        lat, rtt = broadcast_latencies(n, reps, weights)
        res[n] = {"median": median(lat), "p90": percentile(lat, 90), "rtt": median(rtt)}
        say(
            NAME,
            f"N={n}: publish -> all decoded: median {res[n]['median'] * 1e3:.2f} ms, p90 {res[n]['p90'] * 1e3:.2f} "
            f"ms (ack back at {res[n]['rtt'] * 1e3:.2f} ms) over {reps} broadcasts",
        )
    return {
        "value": res[1]["median"] * 1e3,
        "baseline": base * 1e3,
        "ratio": ratio(res[1]["median"], base),
        "unit": "ms (N=1, median)",
        "n1_p90_ms": res[1]["p90"] * 1e3,
        "n8_ms": res[8]["median"] * 1e3,
        "n8_p90_ms": res[8]["p90"] * 1e3,
        "n8_ratio": ratio(res[8]["median"], base),
        "payload_bytes": len(payload),
        "broadcasts": reps,
        "load": load_note(),
    }
