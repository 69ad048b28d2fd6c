"""Acknowledged delivery on real Zenoh sessions around a router: a real actor, a replay server whose acks are lost
(the test's fault) and whose front end then goes away and comes back on the same service. Every message the actor
put reaches replay exactly once: resends are deduplicated by (sender, seq)."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import threading

from actors.actor import ActorProcess
from common.config import ZenohConfig, resolve
from common.messages import Episodes, key_episodes, key_episodes_all
from common.transport import free_tcp_port, open_session
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import make_episodes, wait_until

RUN = "ack"
ENV = "FetchReach-v4"


class FrontEnd:
    """A replay server's Zenoh front end on its own client session, over a service that outlives it."""

    def __init__(self, ep: str, svc: ReplayService) -> None:
        self._stack = contextlib.ExitStack()
        session = self._stack.enter_context(open_session(ZenohConfig(mode="client", connect=[ep])))
        self.server = ReplayServer(session, RUN, svc, stats_every_s=0.2)
        self._stack.callback(self.server.close)
        self._thread = threading.Thread(target=self.server.run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.server.stop_event.set()
        self._thread.join(timeout=10)
        self._stack.close()


def _digest(eps_obs) -> bytes:
    return hashlib.blake2b(eps_obs.tobytes(), digest_size=16).digest()


def test_every_seq_is_inserted_exactly_once_across_lost_acks_and_a_replay_restart(fetch):
    spec, rfn = fetch
    cfgs = resolve(["run", "env", "zenoh", "actor", "replay"], None, {
        "run": {"start_timeout_s": 120.0},
        "env": {"env": ENV},
        "replay": {"min_size_to_sample": 10**9, "samples_per_insert": 0.0},
        "actor": {"actor_id": 0, "envs_per_actor": 2, "max_held_episodes": 200, "stats_every_s": 0.2, "ack_timeout_s": 1.0},
    })
    svc = ReplayService(spec, cfgs["replay"], rfn)
    put: list[tuple[int, list[bytes]]] = []  # (seq, episode digests) of every message put, resends included
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        router = stack.enter_context(open_session(ZenohConfig(mode="router", listen=[ep])))

        def heard(sample) -> None:
            e = Episodes.decode(sample.payload.to_bytes())
            put.append((e.seq, [_digest(o) for o in e.obs]))

        sub = router.declare_subscriber(key_episodes_all(RUN), heard)
        stack.callback(sub.undeclare)
        front = FrontEnd(ep, svc)
        stack.callback(lambda: front.close())
        actor = ActorProcess(cfgs, stack.enter_context(open_session(ZenohConfig(mode="client", connect=[ep]))),
                             RUN, stop)
        stack.callback(actor.close)
        thread = threading.Thread(target=actor.run, daemon=True)
        stack.callback(lambda: thread.join(timeout=60))
        stack.callback(stop.set)
        thread.start()
        wait_until(lambda: actor.delivery.unacked.acked_upto >= 2, timeout=120, what="the first acks")

        on_ack = svc.on_ack
        svc.on_ack = lambda ack: None  # the acks are lost (a dying link): the actor resends after ack_timeout_s
        wait_until(lambda: actor.delivery.messages_resent >= 2 and svc.duplicate_messages >= 2, timeout=120,
                   what="resends after the ack timeout, deduplicated")
        svc.on_ack = on_ack
        front.close()  # the front end goes away with some messages unacknowledged
        wait_until(lambda: len(actor.delivery.held) >= 2, timeout=120, what="the actor holding while no replay server")
        resent = actor.delivery.messages_resent
        front = FrontEnd(ep, svc)  # ... and comes back on the same service (its dedup table)
        wait_until(lambda: actor.delivery.messages_resent > resent and len(actor.delivery.held) == 0, timeout=120,
                   what="the unacknowledged resent and the held sent")
        wait_until(lambda: actor.delivery.seq >= actor.delivery.unacked.acked_upto > 0 and len(actor.delivery.unacked) == 0 and
                   svc.buffer.episodes_inserted == 2 * actor.delivery.unacked.acked_upto, timeout=120,
                   what="every message acknowledged")
        stop.set()
        thread.join(timeout=60)
        assert not thread.is_alive()
        # The actor may put one more message between the last wait and `stop` (its ack then never reaches it): the
        # messages to check are every seq it put, 1..delivery.seq (a seq is numbered and put in one call), acked or not.
        sent = actor.delivery.seq
        assert sent >= actor.delivery.unacked.acked_upto
        wait_until(lambda: len({s for s, _ in put if s <= sent}) == sent, timeout=30, what="the router's copy")
        wait_until(lambda: svc.buffer.episodes_inserted >= 2 * sent, timeout=30, what="every message put inserted")
        first_copy = {}
        for seq, digests in put:
            first_copy.setdefault(seq, digests)
        expected = sorted(d for seq, ds in first_copy.items() if seq <= sent for d in ds)
        stored = sorted(_digest(svc.buffer.obs[i]) for i in range(svc.buffer.n_episodes))
        assert stored == expected  # each seq's episodes once, none twice, none missing
        assert sorted(first_copy) == list(range(1, max(first_copy) + 1))  # seqs 1, 2, 3, ... with no hole
        assert svc.episode_gaps == 0 and svc.rejected == 0 and actor.delivery.unacked.dropped == 0 and actor.delivery.held.dropped == 0
        dup = sum(1 for s, _ in put if s <= sent) - sent
        assert svc.duplicate_messages == dup >= 2  # every resend that arrived was recognised


def _cfgs(ack_timeout_s: float):
    return resolve(["run", "env", "zenoh", "actor", "replay"], None, {
        "run": {"start_timeout_s": 120.0},
        "env": {"env": ENV},
        "replay": {"min_size_to_sample": 10**9, "samples_per_insert": 0.0},
        "actor": {"actor_id": 0, "envs_per_actor": 2, "max_held_episodes": 200, "stats_every_s": 0.2,
                  "ack_timeout_s": ack_timeout_s},
    })


@contextlib.contextmanager
def _run_actor(cfgs, svc: ReplayService):
    """A router, a replay front end over `svc` and a real actor, each on its own session; yields (actor, router)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        router = stack.enter_context(open_session(ZenohConfig(mode="router", listen=[ep])))
        front = FrontEnd(ep, svc)
        stack.callback(front.close)
        actor = ActorProcess(cfgs, stack.enter_context(open_session(ZenohConfig(mode="client", connect=[ep]))),
                             RUN, stop)
        stack.callback(actor.close)
        thread = threading.Thread(target=actor.run, daemon=True)
        stack.callback(lambda: thread.join(timeout=60))
        stack.callback(stop.set)
        thread.start()
        yield actor, router, ep


def test_a_forged_message_with_a_victims_id_and_sender_does_not_silence_it(fetch):
    """An insider (another session on the run) puts tiny invalid messages with the victim's actor id, sender and
    seq 2^62 (and the victim's next seq), and a message with the victim's id from another sender: each is rejected
    and counted, nothing is acknowledged for them, and the victim's next episodes are all stored."""
    spec, rfn = fetch
    svc = ReplayService(spec, _cfgs(60.0)["replay"], rfn)
    svc.rejections._log = lambda line: None
    with _run_actor(_cfgs(60.0), svc) as (victim, _, ep), \
            open_session(ZenohConfig(mode="client", connect=[ep])) as attacker:
        wait_until(lambda: victim.delivery.unacked.acked_upto >= 2, timeout=120, what="the victim's first acks")
        c = svc.senders.contiguous(0, victim.delivery.sender)
        tiny = make_episodes(1, 2, actor_id=0)  # another env's shape: fails validation
        pub = attacker.declare_publisher(key_episodes(RUN, 0))
        for seq in (2**62, c + 1, c + 2):
            pub.put(dataclasses.replace(tiny, sender=victim.delivery.sender, seq=seq).encode())
        wrong = Episodes.decode(dataclasses.replace(tiny, sender=victim.delivery.sender + 1, seq=1).encode())
        pub.put(wrong.encode())
        wait_until(lambda: svc.rejected >= 4, timeout=30, what="the forged messages rejected")
        counts = svc.rejections.counts()
        assert counts["episodes.seq.ahead"] == 1 and svc.duplicate_messages == 0
        assert sum(n for k, n in counts.items() if k.startswith("episodes.")) == 4
        seq_then, stored_then = victim.delivery.seq, svc.buffer.episodes_inserted
        wait_until(lambda: victim.delivery.unacked.acked_upto >= seq_then + 5, timeout=120,
                   what="the victim's later messages acknowledged")
        assert svc.buffer.episodes_inserted >= stored_then + 2 * 5  # stored, not dropped as duplicates
        assert svc.duplicate_messages == 0 and victim.delivery.unacked.dropped == 0 and victim.delivery.messages_resent == 0
        pub.undeclare()


def test_a_message_lost_in_the_middle_is_resent_at_once_not_forgotten(fetch):
    """One put lost on the way (a link that dropped it) while later ones arrive: the acks keep the contiguous seq
    below it, the actor sees the gap and resends it long before its ack timeout, and every seq is stored once."""
    spec, rfn = fetch
    cfgs = _cfgs(600.0)  # a resend can only come from the gap the acks show
    svc = ReplayService(spec, cfgs["replay"], rfn)
    lost: list[int] = []
    insert = svc.insert_payload

    def lossy(payload: bytes, key_actor: int | None = None) -> bool:
        e = Episodes.decode(payload)
        if e.seq == 3 and not lost:
            lost.append(e.seq)  # this one never reaches the replay server
            return False
        return insert(payload, key_actor=key_actor)

    svc.insert_payload = lossy
    with _run_actor(cfgs, svc) as (actor, _, _):
        wait_until(lambda: svc.senders.contiguous(0, actor.delivery.sender) >= 6, timeout=120,
                   what="the lost seq resent and the contiguous seq past it")
        assert lost == [3] and actor.delivery.messages_resent >= 1
        wait_until(lambda: svc.buffer.episodes_inserted == 2 * svc.senders.contiguous(0, actor.delivery.sender), timeout=60,
                   what="each seq stored once")
        assert svc.rejected == 0 and actor.delivery.unacked.dropped == 0
