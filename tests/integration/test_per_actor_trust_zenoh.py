"""Per-actor credentials (`coop credentials --actors N`) on real Zenoh sessions over loopback: the generated router
file as the hub, the replay server as its client, actor-0 and actor-1 with their own files. Actor-0 works end to end
as id 0 (episodes stored, acks heard, its liveliness token seen), and the router's access control denies it what is
actor 1's: putting on episodes/1, hearing ack/1, declaring alive/actor/1 (each shown by nothing reaching the receiver
over a window in which actor 1's own traffic does). What actor-0 may put, under its own key, but says another id in,
the replay server rejects (``episodes.key.mismatch``).
"""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

import pytest
import zenoh

from common.config import ReplayConfig, ZenohConfig
from common.messages import Ack, key_ack, key_alive, key_alive_all, key_episodes
from common.transport import free_tcp_port, open_session
from coop.cli import main
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import holds_for, make_episodes, require_tool, sparse_reward, wait_until

RUN = "peractor"


@pytest.mark.parametrize("tls", [False, True], ids=["passwords", "tls"])
def test_actor_credentials_act_for_their_own_id_only(tmp_path: Path, tiny_spec, tls: bool) -> None:
    if tls:
        require_tool("openssl", "COOP_REQUIRE_OPENSSL", "coop credentials --tls makes the CA with it")
    proto, host = ("tls", "localhost") if tls else ("tcp", "127.0.0.1")
    port = free_tcp_port()
    creds = tmp_path / "creds"
    assert main(["credentials", "--run-id", RUN, "--out", str(creds), "--actors", "2", "--listen",
                 f"{proto}/127.0.0.1:{port}", "--connect", f"{proto}/{host}:{port}", *(["--tls"] if tls else [])]) == 0
    assert {p.name for p in creds.iterdir()} >= {"actor", "actor-0", "actor-1"}

    def session(user: str, mode: str = "client") -> zenoh.Session:
        cfg = ZenohConfig(zenoh_config=str(creds / user / f"{user}.json5"), mode=mode)
        return stack.enter_context(open_session(cfg, client_connect_timeout_s=10.0))

    with contextlib.ExitStack() as stack:
        session("router", mode="router")
        svc = ReplayService(tiny_spec, ReplayConfig(min_size_to_sample=1, samples_per_insert=0.0), sparse_reward())
        svc.rejections._log = lambda line: None
        replay = session("replay")
        server = ReplayServer(replay, RUN, svc, stats_every_s=0.2)
        stack.callback(server.close)
        a0, a1 = session("actor-0"), session("actor-1")
        on_key1: list[bytes] = []  # whatever reaches the replay server's session on actor 1's episodes key
        replay.declare_subscriber(key_episodes(RUN, 1), lambda s: on_key1.append(s.payload.to_bytes()))
        alive: set[str] = set()
        replay.liveliness().declare_subscriber(key_alive_all(RUN, "actor"),
                                               lambda s: alive.add(str(s.key_expr).rsplit("/", 1)[-1]), history=True)
        acks: dict[str, list[Ack]] = {"0": [], "1": [], "0 on ack/1": []}
        a0.declare_subscriber(key_ack(RUN, 0), lambda s: acks["0"].append(Ack.decode(s.payload.to_bytes())))
        a1.declare_subscriber(key_ack(RUN, 1), lambda s: acks["1"].append(Ack.decode(s.payload.to_bytes())))
        # denied: actor-0 hearing actor 1's acks (its subscription is dropped at the router)
        a0.declare_subscriber(key_ack(RUN, 1), lambda s: acks["0 on ack/1"].append(Ack.decode(s.payload.to_bytes())))
        pubs = {k: s.declare_publisher(key_episodes(RUN, k), congestion_control=zenoh.CongestionControl.BLOCK)
                for k, s in ((0, a0), (1, a1))}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()),
                   what="both actors' publishers to hear of the replay server's subscription")

        def numbered(actor_id: int, seq: int, seed: int = 0):
            return dataclasses.replace(make_episodes(1, tiny_spec.horizon, seed=seed, actor_id=actor_id),
                                       sender=100 + actor_id, seq=seq)

        def delivered(actor_id: int, seq: int) -> bool:  # resent until acked, as an actor does
            pubs[actor_id].put(numbered(actor_id, seq).encode())
            return any(a.seq == seq for a in acks[str(actor_id)])

        # actor-0 as id 0, end to end: its episodes stored and acked, its liveliness token seen
        wait_until(lambda: delivered(0, 1), interval=0.2, what="actor 0's episodes acknowledged")
        token0 = a0.liveliness().declare_token(key_alive(RUN, "actor", 0))
        wait_until(lambda: "0" in alive, what="actor 0's liveliness token at the replay server")
        inserted = svc.buffer.episodes_inserted

        # denied: actor-0 putting under actor 1's key (a well-formed message of id 1) and declaring actor 1's token
        a0.put(key_episodes(RUN, 1), numbered(1, 1).encode())
        token_forged = a0.liveliness().declare_token(key_alive(RUN, "actor", 1))
        holds_for(lambda: not on_key1 and svc.buffer.episodes_inserted == inserted and "1" not in alive, duration=2.0,
                  what="nothing of actor-0's under actor 1's keys reaching the replay server")
        # ... while actor-1's own traffic does (the network is alive): its episode, its ack, its token
        wait_until(lambda: delivered(1, 1), interval=0.2, what="actor 1's episodes acknowledged")
        assert acks["1"][0] == Ack(1, 101, 1, 1) and svc.buffer.episodes_inserted == inserted + 1 and on_key1
        token1 = a1.liveliness().declare_token(key_alive(RUN, "actor", 1))
        wait_until(lambda: "1" in alive, what="actor 1's liveliness token at the replay server")
        assert acks["0 on ack/1"] == []  # every ack of actor 1's passed the router; none reached actor-0
        assert svc.rejections.counts() == {}

        # actor-0 under its own key, another id in the message: the replay server checks the key's id
        pubs[0].put(numbered(1, 2).encode())
        wait_until(lambda: svc.rejections.count("episodes.key.mismatch") == 1, what="the key/id mismatch counted")
        assert svc.rejections.counts() == {"episodes.key.mismatch": 1}
        assert svc.senders.contiguous(1, 101) == 1  # actor 1's numbering untouched
        for t in (token0, token_forged, token1):
            t.undeclare()
