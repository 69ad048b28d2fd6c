"""Weights that survive machines coming and going, and actor identity, on real Zenoh sessions over loopback.

A real learner (`learner.learner.Learner`: its publisher and its weights/latest queryable) and real actors
(`actors.actor.ActorProcess`, real FetchReach environments) on two peers: an actor that joins after the learner's
last broadcast acts with current weights from its first episode; a learner restarted without resume (a newer
incarnation, lower versions) is followed, and a late message of the old incarnation is not; actors started without
an id take distinct ids and seeds.
"""

from __future__ import annotations

import threading
import time

from actors.actor import ActorProcess
from actors.identity import AUTO_ACTOR_ID_MIN
from common.config import resolve
from common.messages import Episodes, key_alive, key_alive_all, key_episodes_all, key_weights
from learner.batch_source import InProcessBatchSource
from learner.learner import Learner
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import wait_until

RUN = "wtest"
ENV = "FetchReach-v4"


def _cfgs(**actor):
    toml = {
        # no evaluation child and no rate limiter: these learners only publish weights, they never sample, and the
        # actor must keep starting episodes (to pick up new weights) however long a learner takes to come back
        "run": {"total_env_steps": 10_000, "eval_process": False},
        "env": {"env": ENV},
        "replay": {"min_size_to_sample": 100, "samples_per_insert": 0.0},
        "learner": {"hidden": 32},
        "actor": {"envs_per_actor": 1, **actor},
    }
    return resolve(["run", "env", "zenoh", "actor", "replay", "learner"], None, toml)


class EpisodesSeen:
    """(actor_id, policy_version) of every Episodes message on the run's key, in arrival order."""

    def __init__(self, session) -> None:
        self.seen: list[tuple[int, int]] = []
        self._sub = session.declare_subscriber(key_episodes_all(RUN), self._on)

    def _on(self, sample) -> None:
        e = Episodes.decode(sample.payload.to_bytes())
        self.seen.append((e.actor_id, e.policy_version))

    def close(self) -> None:
        self._sub.undeclare()


def _learner(cfgs, spec, svc, session, run_dir) -> Learner:
    return Learner(cfgs, spec, InProcessBatchSource(svc, 8), session, RUN, run_dir, threading.Event())


def test_a_late_actor_acts_with_current_weights_from_its_first_episode(zenoh_pair, fetch, tmp_path):
    hub, other, _ = zenoh_pair
    spec, rfn = fetch
    cfgs = _cfgs()
    svc = ReplayService(spec, cfgs["replay"], rfn)
    server = ReplayServer(hub, RUN, svc, stats_every_s=0.2)
    learner = _learner(cfgs, spec, svc, hub, tmp_path / "run")
    episodes = EpisodesSeen(hub)
    stop = threading.Event()
    actor = thread = None
    try:
        for _ in range(3):
            last = learner.publish_weights()  # broadcasts nobody hears: no actor yet
        assert last.policy_version == 3
        actor = ActorProcess(cfgs, other, RUN, stop)  # on the other peer: the query crosses the network
        thread = threading.Thread(target=actor.run, daemon=True)
        thread.start()
        wait_until(lambda: episodes.seen, timeout=60, what="the late actor's first episode")
        assert episodes.seen[0] == (actor.actor_id, 3)  # its first episode used the learner's current weights
        assert actor.weights.latest.order == (learner.incarnation, 3)
        waited = actor.weights.held_at - actor._t_start
        print(f"late actor: holding weights {waited:.3f} s after its start (environments built, session open)")
        assert waited < cfgs["actor"].weights_wait_s
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=30)
        if actor is not None:
            actor.close()
        episodes.close()
        learner.close()
        server.close()


def test_without_a_learner_the_actor_goes_on_at_once_and_says_so(zenoh_pair, capsys):
    _, other, _ = zenoh_pair
    actor = ActorProcess(_cfgs(), other, RUN, threading.Event())
    try:
        t0 = time.monotonic()
        assert actor.fetch_weights() is False
        assert time.monotonic() - t0 < actor.cfg.weights_wait_s  # no learner alive: not the whole wait
        out = capsys.readouterr().out
        assert out.count("no learner alive: acting at random until its first broadcast") == 1
    finally:
        actor.close()


def test_a_restarted_learner_is_followed_and_a_late_message_of_the_old_one_is_not(zenoh_pair, fetch, tmp_path):
    hub, other, _ = zenoh_pair
    spec, rfn = fetch
    cfgs = _cfgs()
    svc = ReplayService(spec, cfgs["replay"], rfn)
    server = ReplayServer(hub, RUN, svc, stats_every_s=0.2)
    stop = threading.Event()
    actor = ActorProcess(cfgs, other, RUN, stop)
    thread = threading.Thread(target=actor.run, daemon=True)
    old = _learner(cfgs, spec, svc, hub, tmp_path / "a")
    new = None
    try:
        thread.start()
        old.policy_version = 499

        def old_weights_arrive() -> bool:
            old.publish_weights()  # until the actor's subscriber is matched
            return actor.weights.latest is not None and actor.weights.latest.policy_version >= 500

        wait_until(old_weights_arrive, timeout=30, interval=0.1, what="the first learner's weights at the actor")
        stale = old.current_weights()
        stale.policy_version = old.policy_version + 1  # the old learner's last broadcast, still in flight
        old_order = actor.weights.latest.order
        assert old_order[0] == old.incarnation and old_order[1] >= 500
        old.close()  # the learner's machine goes away
        # Restarted elsewhere, without resume: a fresh run directory, so versions start at 1 again.
        new = _learner(cfgs, spec, svc, hub, tmp_path / "b")
        assert new.incarnation > old.incarnation
        w = new.publish_weights()
        assert w.policy_version == 1
        wait_until(lambda: actor.weights.latest.order == (new.incarnation, 1), timeout=30,
                   what="the actor to follow the restarted learner")
        wait_until(lambda: actor._policy_weights is not None and actor._policy_weights.incarnation == new.incarnation,
                   timeout=60, what="the actor to act with the new learner's policy")
        stale_before = actor.weights.stale
        hub.put(key_weights(RUN), stale.encode())  # arrives late: a higher version, but of the old incarnation
        wait_until(lambda: actor.weights.stale > stale_before, timeout=30, what="the late message at the actor")
        assert actor.weights.latest.order == (new.incarnation, 1) and actor.weights.rejected == 0
        new.publish_weights()
        wait_until(lambda: actor.weights.latest.order == (new.incarnation, 2), timeout=30, what="version 2")
    finally:
        stop.set()
        thread.join(timeout=30)
        actor.close()
        if new is not None:
            new.close()
        server.close()


def test_actors_started_without_an_id_take_distinct_ids_and_seeds(zenoh_pair):
    hub, other, _ = zenoh_pair
    stop = threading.Event()
    actors = []
    try:
        actors.append(ActorProcess(_cfgs(), hub, RUN, stop))
        actors.append(ActorProcess(_cfgs(), other, RUN, stop))
        ids = [a.actor_id for a in actors]
        assert ids[0] != ids[1] and all(AUTO_ACTOR_ID_MIN <= i < 2**16 for i in ids)
        assert actors[0]._first_seed != actors[1]._first_seed
        assert actors[0].rng.bit_generator.state != actors[1].rng.bit_generator.state
        # a third on the same session (the same Zenoh id, so the same first candidate): the live token is skipped
        wait_until(lambda: len(list(hub.liveliness().get(key_alive_all(RUN, "actor"), timeout=1.0))) == 2,
                   what="both actors' tokens")
        actors.append(ActorProcess(_cfgs(), hub, RUN, stop))
        assert actors[2].actor_id not in ids
        # --actor-id still wins, with the seeds it always had
        actors.append(ActorProcess(_cfgs(actor_id=7), other, RUN, stop))
        assert actors[3].actor_id == 7 and actors[3]._first_seed == 7 * 1000
        def alive() -> set[str]:
            return {str(r.ok.key_expr) for r in hub.liveliness().get(key_alive_all(RUN, "actor"), timeout=1.0)}

        wait_until(lambda: len(alive()) == 4, what="four distinct actor tokens")
        assert alive() == {key_alive(RUN, "actor", a.actor_id) for a in actors}
    finally:
        for a in actors:
            a.close()
