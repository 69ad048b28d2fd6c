"""N simulated actors into one replay server: ingest accepted against offered, the learner's sample latency with N
producers against with none, and the server's memory, for N up to the hundreds.

The server: a real `ReplayServer` + `ReplayService` (rate limiter off, default 1 M-transition capacity, every page of
the buffer faulted in, as in a long run; prefilled with synthetic episodes) in a child process whose Zenoh session is
the run's hub (router mode on loopback, as `coop train` runs it), so its RSS and CPU time are its own (read from /proc).

The actors: N independent Zenoh *client sessions* (each its own TCP link to the hub and its own reliable, blocking
`Episodes` publisher -- an actor's settings), spread round-robin over a few producer processes (4; 2 in --quick):
hundreds of OS processes do not fit on 2 cores, hundreds of sessions do. No simulator is stepped: each actor puts a
pre-built `Episodes` message of real size (`envs_per_actor` episodes of the env's horizon and dimensions, from
`common.envs.env_spec`) with its own actor id. Two modes, each N in turn:
- paced: every actor puts at a real actor's pace (FetchPush ~1,400 env steps/s, TwoArmLift ~70/s, one actor process
  on one core), with a random phase; a producer that falls behind its schedule catches up, and stops at the window's
  end, so `sent < offered` means the producers (or the server's backpressure) could not keep the pace. Value:
  transitions accepted per second (counted at the server; rejections fail the run) against those offered.
- unpaced: every actor puts as fast as its publisher lets it: the server's ceiling (and transitions per server
  CPU-second, the figure that carries over to an idle machine).

Counting: after each window the benchmark waits (bounded, 60 s) until the server has finished inserting as many
messages as the producers put, then reads its counts. It waits on a count taken after each insert returns, not on the
server's `episode_messages`, which moves when a message arrives, before its insert ends (read then, the insert count
misses the message still being inserted). Each row reports, per mode, the messages put (`sent`), those the server
inserted (`counted`) and the difference (`dropped`): a figure, not a failure. The publishers are reliable and
blocking, so on loopback none is expected to go missing; but the producers do not resend (real actors do:
`actors/unacked.py`), so a message Zenoh does lose (a link that fails under pressure) stays lost and shows as dropped.

Shared memory is off on every session: a Zenoh session with shared memory keeps a pool of its own (16 MiB, faulted in
on first use, and the server maps every pool it reads from), so 256 sessions would hold gigabytes; and hundreds of
actors live on other hosts, where every byte crosses the link anyway. The learner's side is the same: one client
session in this process asks for `BatchRequest(batch_size, batches_per_reply)` one at a time, at the learner's pace
(FetchPush 100 updates/s of 256, TwoArmLift 45 of 512: a request every batches_per_reply / U seconds), and times each
request to a decoded, validated reply. Baseline of the latency: the same requests with the actors idle (sessions
open, nothing put), measured right before each N's windows.

The JSON line's value / baseline: FetchPush, the largest N, paced: accepted / offered transitions per second; each
environment's rows are under `scale` and a summary of how many actors one server ingests and one learner consumes at
samples_per_insert 100 under `summary` (docs/performance.md turns it into a table).
"""

from __future__ import annotations

import heapq
import math
import os
import queue
import time
from dataclasses import dataclass
from pathlib import Path

from benchmarks._common import (
    FETCH_PUSH,
    Children,
    bench_run_id,
    load_note,
    loopback_endpoint,
    median,
    percentile,
    ratio,
    say,
    synthetic_episodes,
    wait_for,
)

NAME = "replay_scale"
DESCRIPTION = (
    "N simulated actors (Zenoh sessions at a real actor's pace, and unpaced) into one replay server: ingest accepted "
    "vs offered, learner sample latency vs with no actors, server RSS"
)
TWO_ARM_LIFT = "robosuite:TwoArmLift"
SAMPLES_PER_INSERT = 100.0  # the recipes' (ReplayConfig's default)
KEEPS_UP = 0.95  # accepted / offered at or above this: the server keeps up with N actors


@dataclass(frozen=True)
class Scenario:
    """One environment's actor and learner, as the recipes run them."""

    env_id: str
    short: str
    env_steps_per_s: float  # one actor process on one core (docs/performance.md: actor_overhead, env_speed)
    envs_per_actor: int  # episodes per message
    batch_size: int  # the learner's
    updates_per_s: float  # the learner's, on one thread, 3x256 networks, at that batch size

    @property
    def consumed_per_s(self) -> float:
        """Transitions/s a learner at `updates_per_s` consumes at samples_per_insert: U * B / spi."""
        return self.updates_per_s * self.batch_size / SAMPLES_PER_INSERT


SCENARIOS = (
    # FetchPush: the default actor (4 envs) and learner (batch 256, ~100 updates/s on one thread).
    Scenario(FETCH_PUSH, "fetch_push", 1400.0, 4, 256, 100.0),
    # TwoArmLift: deploy/robosuite_two_arm_lift.toml (2 envs per actor, batch 512, ~40-50 updates/s).
    Scenario(TWO_ARM_LIFT, "two_arm_lift", 70.0, 2, 512, 45.0),
)


@dataclass(frozen=True)
class Plan:
    actors: tuple[int, ...]
    producers: int
    prefill: int
    baseline_s: float
    paced_s: float
    unpaced_s: float


FULL = Plan(actors=(1, 4, 16, 64, 256), producers=4, prefill=200_000, baseline_s=3.0, paced_s=8.0, unpaced_s=4.0)
QUICK = Plan(actors=(1, 4), producers=2, prefill=20_000, baseline_s=1.5, paced_s=2.5, unpaced_s=1.5)


# ------------------------------------------------------------------------------------------------------ /proc
def proc_memory_kib(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a process, KiB."""
    got = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            got[key] = int(rest.split()[0])
    return got.get("VmRSS", 0), got.get("VmHWM", 0)


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ------------------------------------------------------------------------------------------------------ children
def scale_server_child(zcfg, run_id: str, env_id: str, prefill: int, max_batch_size: int, replies, commands, stop):
    """Child: the replay server (its session the hub), prefilled, every buffer page faulted in. Puts ('ready', spec,
    buffer bytes, its RSS in KiB before the buffer existed) once serving; answers each 'counts' command with its counters and the time of the last insert."""
    from benchmarks._common import env_spec_and_reward, prefilled_service
    from common.transport import open_session
    from replay_server.server import ReplayServer

    # The environment stays alive for its reward function (HER relabelling), as in `coop replay`.
    spec_and_reward = env_spec_and_reward(env_id)
    rss_env = proc_memory_kib(os.getpid())[0]
    # No per-actor bucket (ReplayConfig.actor_env_steps_per_s 0): the benchmark asks what the server itself can take,
    # and its unpaced producers send far beyond one honest actor's share on purpose.
    service = prefilled_service(env_id, prefill, 0, 0.0, None, max_batch_size, spec_and_reward, actor_env_steps_per_s=0.0)
    b = service.buffer
    for a in (b.obs, b.achieved_goal, b.desired_goal, b.actions):
        a[b.n_episodes :] = 0.0  # fault in the slots the prefill left untouched, as a long run's full buffer
    last_insert = [0.0]
    finished = [0]  # messages whose insert returned (ReplayServer.episode_messages counts them on arrival, before it)
    insert_payload = service.insert_payload

    def timed_insert(payload: bytes, key_actor: int | None = None) -> bool:
        ok = insert_payload(payload, key_actor=key_actor)
        last_insert[0] = time.monotonic()
        finished[0] += 1
        return ok

    service.insert_payload = timed_insert
    with open_session(zcfg) as session:
        server = ReplayServer(session, run_id, service, stats_every_s=1.0)
        try:
            replies.put(("ready", service.spec, b.nbytes, rss_env))
            next_stats = 0.0
            while not stop.is_set():
                if time.monotonic() >= next_stats:  # as a real server does, once a second
                    server.publish_stats()
                    next_stats = time.monotonic() + 1.0
                try:
                    cmd = commands.get(timeout=0.05)
                except queue.Empty:
                    continue
                if cmd is None:
                    break
                replies.put(
                    {
                        "inserted": service.inserted,
                        "messages": server.episode_messages,
                        "finished": finished[0],
                        "rejected": service.rejected,
                        "reason": service.last_reject_reason,
                        "last_insert": last_insert[0],
                    }
                )
        finally:
            server.close()


def producer_child(index: int, n_producers: int, zcfg, run_id: str, spec, envs_per_actor: int, commands, replies, stop):
    """Child: the actors i with i % n_producers == index, one Zenoh client session and publisher each.

    Commands: ('open', n) opens the sessions of its actors below n and answers ('ready', index, sessions, rss KiB) once
    every publisher matches the server's subscriber; ('run', n, mode, rate, t_go, t_end, seed) puts from its actors
    below n from t_go to t_end (mode 'paced': each at `rate` messages/s; 'unpaced': round-robin, as fast as they go) and
    answers ('done', index, offered, sent, cpu_s); None ends it."""
    import contextlib

    import numpy as np
    import zenoh

    from common.messages import key_episodes
    from common.transport import open_session

    actors: dict[int, tuple] = {}  # actor id -> (publisher, payload)
    with contextlib.ExitStack() as stack:
        while not stop.is_set():
            try:
                cmd = commands.get(timeout=0.2)
            except queue.Empty:
                continue
            if cmd is None:
                break
            if cmd[0] == "open":
                for i in range(index, cmd[1], n_producers):
                    if i in actors:
                        continue
                    session = stack.enter_context(open_session(zcfg))
                    pub = session.declare_publisher(
                        key_episodes(run_id, i),
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
                    stack.callback(pub.undeclare)
                    rng = np.random.default_rng(i)
                    actors[i] = (pub, synthetic_episodes(spec, envs_per_actor, rng, actor_id=i).encode())
                wait_for(
                    lambda: all(p.matching_status.matching for p, _ in actors.values()),
                    120.0,
                    f"producer {index}: {len(actors)} publishers to match the replay server",
                    interval=0.02,
                )
                replies.put(("ready", index, len(actors), proc_memory_kib(os.getpid())[0]))
            elif cmd[0] == "run":
                _, n, mode, rate, t_go, t_end, seed = cmd
                mine = sorted(i for i in actors if i < n)
                c0 = time.process_time()
                if mode == "paced":
                    offered, sent = _paced(mine, actors, rate, t_go, t_end, np.random.default_rng(seed * 1009 + index))
                else:
                    offered, sent = 0, _unpaced(mine, actors, t_go, t_end)
                replies.put(("done", index, offered, sent, time.process_time() - c0))


def _paced(mine: list[int], actors: dict, rate: float, t_go: float, t_end: float, rng) -> tuple[int, int]:
    """Each actor puts at `rate` messages/s from a random phase; behind schedule it catches up; nothing after t_end.
    (offered: the puts scheduled before t_end; sent: those made)."""
    period = 1.0 / rate
    due = [(t_go + float(rng.uniform(0.0, period)), i) for i in mine]
    offered = sum(max(0, math.ceil((t_end - t) / period)) for t, _ in due)
    heapq.heapify(due)
    sent = 0
    while due:
        t, i = due[0]
        if t >= t_end:
            break
        now = time.monotonic()
        if now >= t_end:
            break
        if t > now:
            time.sleep(min(t, t_end) - now)
            continue
        heapq.heapreplace(due, (t + period, i))
        actors[i][0].put(actors[i][1])
        sent += 1
    return offered, sent


def _unpaced(mine: list[int], actors: dict, t_go: float, t_end: float) -> int:
    now = time.monotonic()
    if t_go > now:
        time.sleep(t_go - now)
    sent = 0
    while mine and time.monotonic() < t_end:
        for i in mine:
            actors[i][0].put(actors[i][1])
            sent += 1
    return sent


# ------------------------------------------------------------------------------------------------------ the learner
class LatencyProbe:
    """The learner's side: one `BatchRequest(batch_size, batches_per_reply)` at a time, at the learner's pace, each
    timed from the query to a decoded, validated reply."""

    def __init__(self, session, run_id: str, spec, batch_size: int, batches_per_reply: int, updates_per_s: float):
        from common.messages import BatchRequest, key_sample

        self.session, self.spec = session, spec
        self.key = key_sample(run_id)
        self.batch_size, self.batches_per_reply = batch_size, batches_per_reply
        self.request = BatchRequest(batch_size, batches_per_reply).encode()
        self.interval = batches_per_reply / updates_per_s
        self.failures = 0

    def once(self) -> float | None:
        """Seconds for one request, or None when no batch came back."""
        from common.messages import Batches
        from common.validation import check_batches

        t0 = time.monotonic()
        got = None
        for reply in self.session.get(self.key, payload=self.request, timeout=5.0):
            if reply.ok is not None:
                b = Batches.decode(reply.ok.payload.to_bytes())
                check_batches(b, self.spec, self.batch_size, self.batches_per_reply, 1e4)
                got = time.monotonic() - t0
        if got is None:
            self.failures += 1
        return got

    def run(self, t_start: float, t_end: float) -> list[float]:
        """Latencies of the requests started in [t_start, t_end), one every `interval` (never a burst to catch up)."""
        out: list[float] = []
        now = time.monotonic()
        if t_start > now:
            time.sleep(t_start - now)
        nxt = time.monotonic()
        while nxt < t_end:
            lat = self.once()
            if lat is not None:
                out.append(lat)
            nxt = max(nxt + self.interval, time.monotonic())
            if nxt < t_end:
                time.sleep(max(0.0, nxt - time.monotonic()))
        return out


# ------------------------------------------------------------------------------------------------------ one env
class Rig:
    """The server child, the producer children and the probe of one scenario."""

    def __init__(self, children: Children, sc: Scenario, plan: Plan) -> None:
        from common.config import ZenohConfig

        self.sc, self.plan, self.children = sc, plan, children
        endpoint = loopback_endpoint()
        self.run_id = bench_run_id(NAME) + "-" + sc.short
        hub = ZenohConfig(mode="router", listen=[endpoint], shared_memory=False)
        self.client = ZenohConfig(mode="client", connect=[endpoint], shared_memory=False)
        self.srv_cmd, self.srv_rep = children.queue(), children.queue()
        self.server = children.start(
            scale_server_child,
            hub,
            self.run_id,
            sc.env_id,
            plan.prefill,
            sc.batch_size,
            self.srv_rep,
            self.srv_cmd,
            name=f"replay-{sc.short}",
        )
        try:
            _, self.spec, self.buffer_bytes, self.rss_before_buffer = self.srv_rep.get(timeout=300.0)
        except queue.Empty:
            children.check_alive()
            raise TimeoutError(f"{sc.env_id}: the replay server child was not ready in 300 s") from None
        self.per_msg = sc.envs_per_actor * self.spec.horizon
        self.rate = sc.env_steps_per_s / self.per_msg  # messages/s of one paced actor
        self.prod_rep = children.queue()
        self.prod_cmd = []
        self.producers = []
        for p in range(plan.producers):
            q = children.queue()
            self.prod_cmd.append(q)
            self.producers.append(
                children.start(
                    producer_child,
                    p,
                    plan.producers,
                    self.client,
                    self.run_id,
                    self.spec,
                    sc.envs_per_actor,
                    q,
                    self.prod_rep,
                    name=f"producers-{sc.short}-{p}",
                )
            )

    def counts(self) -> dict:
        self.srv_cmd.put("counts")
        try:
            return self.srv_rep.get(timeout=30.0)
        except queue.Empty:
            self.children.check_alive()
            raise TimeoutError(f"{self.sc.env_id}: the replay server child did not answer in 30 s") from None

    def gather(self, what: str, timeout: float) -> list[tuple]:
        out = []
        deadline = time.monotonic() + timeout
        while len(out) < len(self.producers):
            try:
                out.append(self.prod_rep.get(timeout=max(0.1, min(1.0, deadline - time.monotonic()))))
            except queue.Empty:
                self.children.check_alive()
                if time.monotonic() >= deadline:
                    raise TimeoutError(
                        f"{self.sc.env_id}: {len(out)} of {len(self.producers)} producers {what}"
                    ) from None
        return out

    def open(self, n: int) -> int:
        """Sessions open for actors 0..n-1; returns the producers' RSS, KiB."""
        for q in self.prod_cmd:
            q.put(("open", n))
        return sum(r[3] for r in self.gather(f"opened their sessions for N={n}", 300.0))

    def window(self, probe: LatencyProbe, n: int, mode: str, seconds: float, seed: int) -> dict:
        """One timed window: N actors in `mode` ('idle': none put) while the probe samples."""
        c0 = self.counts()
        cpu0, t0 = proc_cpu_s(self.server.pid), time.monotonic()
        t_go = time.monotonic() + 0.2
        t_end = t_go + seconds
        if mode != "idle":
            for q in self.prod_cmd:
                q.put(("run", n, mode, self.rate, t_go, t_end, seed))
        lat = probe.run(t_go, t_end)
        offered = sent = 0
        prod_cpu = 0.0
        if mode != "idle":
            for _, _, o, s, c in self.gather(f"finished the {mode} window", seconds + 120.0):
                offered, sent, prod_cpu = offered + o, sent + s, prod_cpu + c
        # Every message sent is on a reliable link: wait (bounded) until the server has inserted all of them (the
        # insert count, not the arrival count, which moves before the insert ends: see the module docstring).
        c1 = self.counts()
        deadline = time.monotonic() + 60.0
        while c1["finished"] - c0["finished"] < sent and time.monotonic() < deadline:
            time.sleep(0.02)
            c1 = self.counts()
        cpu = proc_cpu_s(self.server.pid) - cpu0
        wall = time.monotonic() - t0
        rss, hwm = proc_memory_kib(self.server.pid)
        if c1["rejected"] != c0["rejected"]:
            raise RuntimeError(f"{self.sc.env_id}: the server rejected messages: {c1['reason']}")
        accepted = c1["inserted"] - c0["inserted"]
        counted = c1["finished"] - c0["finished"]  # messages inserted (none rejected: checked above)
        if accepted != counted * self.per_msg:  # a bug of the benchmark's own, not a figure
            raise RuntimeError(f"{self.sc.env_id} N={n} {mode}: {accepted} transitions in {counted} messages of "
                               f"{self.per_msg}")
        span = max(t_end, c1["last_insert"]) - t_go if accepted else seconds
        return {
            "sent": sent,
            "counted": counted,
            "dropped": sent - counted,
            "offered_tps": offered * self.per_msg / seconds,
            "sent_tps": sent * self.per_msg / seconds,
            "accepted_tps": accepted / span,
            "accepted_eps": accepted / self.spec.horizon / span,
            "server_cpu_share": cpu / wall,
            "producer_cpu_share": prod_cpu / seconds,
            "p50_ms": 1e3 * percentile(lat, 50),
            "p95_ms": 1e3 * percentile(lat, 95),
            "requests": len(lat),
            "rss_mib": rss / 1024,
            "hwm_mib": hwm / 1024,
            "load1": os.getloadavg()[0],
        }

    def close(self) -> None:
        for q in self.prod_cmd:
            q.put(None)
        self.srv_cmd.put(None)
        deadline = time.monotonic() + 30.0
        for p in (*self.producers, self.server):
            p.join(max(0.1, deadline - time.monotonic()))


def measure(sc: Scenario, plan: Plan) -> dict:
    """Every N of `plan` for one scenario: idle (the latency baseline), paced, unpaced."""
    from common.config import ReplayConfig
    from common.transport import open_session

    bpr = ReplayConfig().batches_per_reply
    with Children() as children:
        rig = Rig(children, sc, plan)
        try:
            say(
                NAME,
                f"{sc.env_id}: obs {rig.spec.obs_dim}, goal {rig.spec.goal_dim}, action {rig.spec.act_dim}, horizon "
                f"{rig.spec.horizon}; an actor puts {sc.envs_per_actor} episodes ({rig.per_msg} transitions) "
                f"{rig.rate:.2f} times a second ({sc.env_steps_per_s:g} env steps/s); learner batch {sc.batch_size} at "
                f"{sc.updates_per_s:g} updates/s; buffer {rig.buffer_bytes / 2**20:.0f} MiB, {plan.prefill:,} "
                f"transitions prefilled",
            )
            rows = []
            with open_session(rig.client) as session:
                probe = LatencyProbe(session, rig.run_id, rig.spec, sc.batch_size, bpr, sc.updates_per_s)
                wait_for(lambda: probe.once() is not None, 120.0, "a first batch from the replay server", 0.1)
                probe.failures = 0
                # Paced first, N growing (sessions stay open); then the unpaced ceiling for each N, so the bursts of
                # the unpaced windows do not sit in the RSS read after each N's sessions opened.
                for k, n in enumerate(plan.actors):
                    t_open = time.monotonic()
                    prod_rss = rig.open(n)
                    t_open = time.monotonic() - t_open
                    rss_open = proc_memory_kib(rig.server.pid)[0] / 1024
                    idle = rig.window(probe, n, "idle", plan.baseline_s, k)
                    paced = rig.window(probe, n, "paced", plan.paced_s, k)
                    rows.append(
                        {
                            "actors": n,
                            "offered_tps": paced["offered_tps"],
                            "sent_tps": paced["sent_tps"],
                            "accepted_tps": paced["accepted_tps"],
                            "accepted_eps": paced["accepted_eps"],
                            "accepted_vs_offered": ratio(paced["accepted_tps"], paced["offered_tps"]),
                            "sample_p50_ms": paced["p50_ms"],
                            "sample_p95_ms": paced["p95_ms"],
                            "sample_p50_idle_ms": idle["p50_ms"],
                            "sample_p95_idle_ms": idle["p95_ms"],
                            "sample_p95_vs_idle": ratio(paced["p95_ms"], idle["p95_ms"]),
                            "sample_requests": paced["requests"],
                            "server_cpu_share": paced["server_cpu_share"],
                            "server_cpu_share_idle": idle["server_cpu_share"],
                            "producer_cpu_share": paced["producer_cpu_share"],
                            "server_rss_open_mib": rss_open,
                            "server_rss_mib": paced["rss_mib"],
                            "producer_rss_mib": prod_rss / 1024,
                            "open_s": t_open,
                            "load1": paced["load1"],
                            "sent_msgs": paced["sent"],
                            "counted_msgs": paced["counted"],
                            "dropped_msgs": paced["dropped"],
                        }
                    )
                    r = rows[-1]
                    say(
                        NAME,
                        f"{sc.short} N={n:>3} paced: offered {r['offered_tps']:>9,.0f} sent {r['sent_tps']:>9,.0f} "
                        f"accepted {r['accepted_tps']:>9,.0f} transitions/s ({r['accepted_eps']:,.1f} episodes/s; "
                        f"accepted / offered {r['accepted_vs_offered']:.3f}); sample p50/p95 "
                        f"{r['sample_p50_ms']:.1f}/{r['sample_p95_ms']:.1f} ms vs idle "
                        f"{r['sample_p50_idle_ms']:.1f}/{r['sample_p95_idle_ms']:.1f} ms; server CPU "
                        f"{r['server_cpu_share']:.2f} core (idle {r['server_cpu_share_idle']:.2f}); producers CPU "
                        f"{r['producer_cpu_share']:.2f} core; server RSS {r['server_rss_mib']:.0f} MiB; producers RSS "
                        f"{r['producer_rss_mib']:.0f} MiB; load {r['load1']:.2f}; messages sent {r['sent_msgs']:,} "
                        f"counted {r['counted_msgs']:,} dropped {r['dropped_msgs']:,}",
                    )
                for k, (n, r) in enumerate(zip(plan.actors, rows, strict=True)):
                    unpaced = rig.window(probe, n, "unpaced", plan.unpaced_s, 100 + k)
                    r.update(
                        {
                            "unpaced_accepted_tps": unpaced["accepted_tps"],
                            "unpaced_accepted_eps": unpaced["accepted_eps"],
                            "unpaced_server_cpu_share": unpaced["server_cpu_share"],
                            # Ingest per server CPU-second: the CPU of the probe's sampling (idle window) taken off.
                            "unpaced_tps_per_ingest_cpu_s": ratio(
                                unpaced["accepted_tps"], unpaced["server_cpu_share"] - r["server_cpu_share_idle"]
                            ),
                            "unpaced_sample_p50_ms": unpaced["p50_ms"],
                            "unpaced_sample_p95_ms": unpaced["p95_ms"],
                            "unpaced_producer_cpu_share": unpaced["producer_cpu_share"],
                            "server_hwm_mib": unpaced["hwm_mib"],
                            "unpaced_load1": unpaced["load1"],
                            "unpaced_sent_msgs": unpaced["sent"],
                            "unpaced_counted_msgs": unpaced["counted"],
                            "unpaced_dropped_msgs": unpaced["dropped"],
                        }
                    )
                    say(
                        NAME,
                        f"{sc.short} N={n:>3} unpaced: accepted {r['unpaced_accepted_tps']:>10,.0f} transitions/s "
                        f"({r['unpaced_accepted_eps']:,.0f} episodes/s; server {r['unpaced_server_cpu_share']:.2f} core, "
                        f"{r['unpaced_tps_per_ingest_cpu_s']:,.0f} per ingest CPU-second; producers "
                        f"{r['unpaced_producer_cpu_share']:.2f} core); sample p50/p95 {r['unpaced_sample_p50_ms']:.1f}/"
                        f"{r['unpaced_sample_p95_ms']:.1f} ms; load {r['unpaced_load1']:.2f}; messages sent "
                        f"{r['unpaced_sent_msgs']:,} counted {r['unpaced_counted_msgs']:,} dropped "
                        f"{r['unpaced_dropped_msgs']:,}",
                    )
                failures = probe.failures
        finally:
            rig.close()
    return {
        "rows": rows,
        "buffer_mib": rig.buffer_bytes / 2**20,
        "server_rss_before_buffer_mib": rig.rss_before_buffer / 1024,
        "sample_failures": failures,
        **summarise(sc, rows),
    }


def summarise(sc: Scenario, rows: list[dict]) -> dict:
    """How many actors this server ingested (paced, measured), its ceiling in actors, and a learner's consumption."""
    kept = [r["actors"] for r in rows if r["accepted_vs_offered"] >= KEEPS_UP]
    ceiling = max((r["unpaced_accepted_tps"] for r in rows), default=float("nan"))
    per_cpu = median([r["unpaced_tps_per_ingest_cpu_s"] for r in rows])
    # One learner's requests at its pace, with no actors putting: an upper bound of the server CPU a learner costs
    # (the server's own stats and idle loop are in it).
    learner_share = median([r["server_cpu_share_idle"] for r in rows])
    first, last = rows[0], rows[-1]
    return {
        "actor_tps": sc.env_steps_per_s,
        "actors_kept_up": max(kept, default=0),
        "ceiling_tps": ceiling,
        "ceiling_actors": ceiling / sc.env_steps_per_s,
        "ingest_tps_per_server_cpu_s": per_cpu,
        "ingest_actors_per_server_core": per_cpu / sc.env_steps_per_s,
        "learner_batch": sc.batch_size,
        "learner_updates_per_s": sc.updates_per_s,
        "learner_consumes_tps": sc.consumed_per_s,
        "actors_per_learner": sc.consumed_per_s / sc.env_steps_per_s,
        "learners_fed_at_ceiling": ceiling / sc.consumed_per_s,
        "server_core_share_per_learner": learner_share,
        "learners_per_server_core": 1.0 / learner_share if learner_share > 0 else float("nan"),
        "dropped_msgs": sum(r.get("dropped_msgs", 0) + r.get("unpaced_dropped_msgs", 0) for r in rows),
        "server_rss_kib_per_actor": (
            1024 * (last["server_rss_open_mib"] - first["server_rss_open_mib"]) / (last["actors"] - first["actors"])
            if last["actors"] > first["actors"]
            else float("nan")
        ),
    }


def run(quick: bool = False) -> dict:
    plan = QUICK if quick else FULL
    load_start = load_note()
    say(
        NAME,
        f"{load_start}; N = {', '.join(map(str, plan.actors))} actor sessions over {plan.producers} producer "
        f"processes; windows: idle {plan.baseline_s:g} s, paced {plan.paced_s:g} s, unpaced {plan.unpaced_s:g} s",
    )
    t0 = time.monotonic()
    results = {sc.env_id: measure(sc, plan) for sc in SCENARIOS}
    for sc in SCENARIOS:
        s = results[sc.env_id]
        say(
            NAME,
            f"{sc.env_id}: kept up with {s['actors_kept_up']} paced actors (largest N tried {plan.actors[-1]}); "
            f"ceiling {s['ceiling_tps']:,.0f} transitions/s = {s['ceiling_actors']:,.0f} actors "
            f"({s['ingest_tps_per_server_cpu_s']:,.0f} per server CPU-second = "
            f"{s['ingest_actors_per_server_core']:,.0f} actors per server core); a learner at "
            f"{sc.updates_per_s:g} updates/s of {sc.batch_size} consumes {sc.consumed_per_s:,.0f} transitions/s at "
            f"samples_per_insert {SAMPLES_PER_INSERT:g} = {s['actors_per_learner']:.2f} actors, and costs the server "
            f"{s['server_core_share_per_learner']:.3f} core ({s['learners_per_server_core']:.0f} learners per server "
            f"core); server RSS {s['server_rss_before_buffer_mib']:.0f} MiB before its {s['buffer_mib']:.0f} MiB "
            f"buffer, {s['server_rss_kib_per_actor']:.0f} KiB more per actor session; {s['dropped_msgs']} messages "
            "dropped (sent, never inserted)",
        )
    head = results[FETCH_PUSH]["rows"][-1]
    load_end = load_note()
    say(NAME, f"{load_end}; {time.monotonic() - t0:.0f} s")
    return {
        "value": head["accepted_tps"],
        "baseline": head["offered_tps"],
        "ratio": ratio(head["accepted_tps"], head["offered_tps"]),
        "unit": f"transitions/s accepted vs offered (FetchPush-v4, {head['actors']} paced actors)",
        "actors": head["actors"],
        "sample_p95_ms": head["sample_p95_ms"],
        "sample_p95_idle_ms": head["sample_p95_idle_ms"],
        "sample_p95_vs_idle": head["sample_p95_vs_idle"],
        "server_rss_mib": head["server_rss_mib"],
        "quick": quick,
        "samples_per_insert": SAMPLES_PER_INSERT,
        "shared_memory": False,
        "producers": plan.producers,
        "summary": {env: {k: v for k, v in r.items() if k != "rows"} for env, r in results.items()},
        "scale": {env: r["rows"] for env, r in results.items()},
        "load_start": load_start,
        "load": load_end,
    }
