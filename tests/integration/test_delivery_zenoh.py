"""Acknowledged delivery on real Zenoh sessions around a router: a real actor, a replay server whose acks are lost
(the test's fault) and whose front end then goes away and comes back on the same service. Every message the actor
put reaches replay exactly once: resends are deduplicated by (sender, seq)."""

from __future__ import annotations

import contextlib
import hashlib
import threading

from actors.actor import ActorProcess
from common.config import ZenohConfig, resolve
from common.messages import Episodes, key_episodes
from common.transport import free_tcp_port, open_session
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import wait_until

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

        sub = router.declare_subscriber(key_episodes(RUN), heard)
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
        wait_until(lambda: actor.unacked.acked_upto >= 2, timeout=120, what="the first acks")

        on_ack = svc.on_ack
        svc.on_ack = lambda ack: None  # the acks are lost (a dying link): the actor resends after ack_timeout_s
        wait_until(lambda: actor.messages_resent >= 2 and svc.duplicate_messages >= 2, timeout=120,
                   what="resends after the ack timeout, deduplicated")
        svc.on_ack = on_ack
        front.close()  # the front end goes away with some messages unacknowledged
        wait_until(lambda: len(actor.held) >= 2, timeout=120, what="the actor holding while no replay server")
        resent = actor.messages_resent
        front = FrontEnd(ep, svc)  # ... and comes back on the same service (its dedup table)
        wait_until(lambda: actor.messages_resent > resent and len(actor.held) == 0, timeout=120,
                   what="the unacknowledged resent and the held sent")
        wait_until(lambda: actor.seq >= actor.unacked.acked_upto > 0 and len(actor.unacked) == 0 and
                   svc.buffer.episodes_inserted == 2 * actor.unacked.acked_upto, timeout=120,
                   what="every message acknowledged")
        stop.set()
        thread.join(timeout=60)
        assert not thread.is_alive()
        last = actor.unacked.acked_upto
        wait_until(lambda: len({s for s, _ in put if s <= last}) == last, timeout=30, what="the router's copy")
        first_copy = {}
        for seq, digests in put:
            first_copy.setdefault(seq, digests)
        expected = sorted(d for seq, ds in first_copy.items() if seq <= last for d in ds)
        stored = sorted(_digest(svc.buffer.obs[i]) for i in range(svc.buffer.n_episodes))
        assert stored == expected  # each seq's episodes once, none twice, none missing
        assert sorted(first_copy) == list(range(1, max(first_copy) + 1))  # seqs 1, 2, 3, ... with no hole
        assert svc.episode_gaps == 0 and svc.rejected == 0 and actor.unacked.dropped == 0 and actor.held.dropped == 0
        dup = sum(1 for s, _ in put if s <= last) - last
        assert svc.duplicate_messages == dup >= 2  # every resend that arrived was recognised
