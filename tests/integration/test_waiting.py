"""Visible waiting, on real Zenoh sessions around a router: a real actor and a real learner lose their replay server.

The actor holds what it collects (bounded; the oldest dropped), pauses once its hold is full and says so in its
stats; the learner says it waits, in a log line and in its stats. A new replay server comes: the held episodes reach
it first, in order, and the learner trains again.
"""

from __future__ import annotations

import contextlib
import threading

import numpy as np

from actors.actor import ActorProcess
from common.config import ZenohConfig, resolve
from common.messages import Stats, key_stats
from common.transport import free_tcp_port, open_session
from learner.batch_source import ZenohBatchSource
from learner.learner import Learner
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import wait_until

RUN = "wait"
ENV = "FetchReach-v4"


def _cfgs():
    toml = {
        "run": {"total_env_steps": 10**7, "eval_every": 10**7, "log_every_s": 0.5, "start_timeout_s": 120.0},
        "env": {"env": ENV},
        "replay": {"min_size_to_sample": 100, "samples_per_insert": 20.0},
        "learner": {"hidden": 64, "publish_every": 5, "target_update_every": 5, "replay_wait_s": 120.0},
        "actor": {"actor_id": 0, "envs_per_actor": 2, "max_held_episodes": 5, "stats_every_s": 0.2},
    }
    return resolve(["run", "env", "zenoh", "actor", "replay", "learner"], None, toml)


class ReplayOnItsOwnSession:
    """A replay server as its own Zenoh client of the router: closing it is what its process's death looks like."""

    def __init__(self, ep: str, spec, rfn, cfgs) -> None:
        self._stack = contextlib.ExitStack()
        session = self._stack.enter_context(open_session(ZenohConfig(mode="client", connect=[ep])))
        self.svc = ReplayService(spec, cfgs["replay"], rfn)
        self.server = ReplayServer(session, RUN, self.svc, stats_every_s=0.2)
        self._stack.callback(self.server.close)
        self._thread = threading.Thread(target=self.server.run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.server.stop_event.set()
        self._thread.join(timeout=10)
        self._stack.close()


def test_actor_holds_and_learner_waits_while_the_replay_server_is_gone(fetch, tmp_path, capsys):
    spec, rfn = fetch
    cfgs = _cfgs()
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop = threading.Event()
    heard: dict[str, dict] = {}
    with contextlib.ExitStack() as stack:
        router = stack.enter_context(open_session(ZenohConfig(mode="router", listen=[ep])))
        router.declare_subscriber(key_stats(RUN, "**"),
                                  lambda s: heard.__setitem__(str(s.key_expr).split("/")[3],
                                                              Stats.decode(s.payload.to_bytes()).values))
        client = lambda: stack.enter_context(open_session(ZenohConfig(mode="client", connect=[ep])))  # noqa: E731
        actor_session, learner_session = client(), client()
        first = ReplayOnItsOwnSession(ep, spec, rfn, cfgs)
        stack.callback(lambda: first.close())
        actor = ActorProcess(cfgs, actor_session, RUN, stop)
        stack.callback(actor.close)
        source = ZenohBatchSource(learner_session, RUN, cfgs["learner"].batch_size, 2, 2, spec=spec)
        stack.callback(source.close)
        learner = Learner(cfgs, spec, source, learner_session, RUN, tmp_path, stop)
        stack.callback(learner.close)
        threads = [threading.Thread(target=actor.run, daemon=True), threading.Thread(target=learner.run, daemon=True)]
        stack.callback(lambda: [t.join(timeout=60) for t in threads])
        stack.callback(stop.set)
        for t in threads:
            t.start()

        wait_until(lambda: first.svc.buffer.episodes_inserted >= 4 and learner.updates > 0, timeout=120,
                   what="episodes at the first replay server and the learner training")
        first.close()  # the replay server goes away

        # The actor holds its rounds of 2 episodes: 2, 4, then 6 -> the oldest dropped to keep 5; full: it pauses.
        # A round put just before the server went (never acknowledged) counts against the same bound and goes first,
        # a whole message at a time: the hold still reaches 5 with 1 of its own dropped.
        wait_until(lambda: actor.delivery.held.full, timeout=60, what="the actor's hold to fill")
        wait_until(lambda: heard.get("actor", {}).get("episodes_held") == 5, timeout=30, what="the actor's stats")
        assert len(actor.delivery.unacked) == 0 and actor.delivery.held.dropped == 1
        assert heard["actor"]["waiting_for_replay"] is True
        assert heard["actor"]["episodes_dropped"] == 1 + actor.delivery.unacked.dropped
        sent = actor.delivery.episodes
        # The learner says it waits: a line at once, and its stats.
        wait_until(lambda: heard.get("learner", {}).get("waiting_for") == "replay", timeout=30,
                   what="the learner's stats to say it waits for the replay server")
        assert learner.waiting_for()[0] == "replay"
        assert actor.delivery.episodes == sent and len(actor.delivery.held) == 5 and actor.delivery.held.dropped == 1  # paused: nothing more
        held = [e.obs.copy() for e in actor.delivery.held]
        updates = learner.updates

        second = ReplayOnItsOwnSession(ep, spec, rfn, cfgs)
        stack.callback(second.close)
        wait_until(lambda: actor.delivery.held_episodes_sent == 5 and second.svc.buffer.episodes_inserted >= 5, timeout=60,
                   what="the held episodes at the new replay server")
        # ... first, oldest first, exactly the ones held
        assert np.array_equal(second.svc.buffer.obs[:5], np.concatenate(held))
        assert second.svc.rejected == 0 and len(actor.delivery.held) == 0 and actor.delivery.held.dropped == 1
        wait_until(lambda: learner.updates > updates and learner.waiting_for()[0] == "", timeout=120,
                   what="the learner to train from the new replay server")
        wait_until(lambda: heard.get("learner", {}).get("waiting_for") == "" and
                   heard.get("actor", {}).get("waiting_for_replay") is False, timeout=30, what="stats: no more waiting")
        stop.set()
        for t in threads:
            t.join(timeout=60)
            assert not t.is_alive()
    out = capsys.readouterr().out
    assert f"[learner] waiting for a replay server of run {RUN!r}: the replay server is gone" in out
    assert "[learner] a replay server is alive again after" in out
    assert "[actor 0] holding 5 episodes (--max-held-episodes): paused until a replay server is back" in out
    assert "[actor 0] a replay server is alive after" in out and "sending 5 held episodes" in out
