"""Policy lag over real Zenoh: a replay server follows a (fake) learner's weights broadcasts, measures each inserted
episode's lag, and the learner's batch source receives every window exactly once."""

from __future__ import annotations

import dataclasses

import zenoh

from common.config import ReplayConfig
from common.messages import Stats, key_episodes, key_stats, key_weights
from common.policy_lag import LagSummary
from learner.batch_source import ZenohBatchSource
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward, wait_until
from tests.unit.test_messages import _weights

RUN = "lagtest"


def test_lag_is_the_learners_broadcast_version_minus_the_episodes(zenoh_pair, tiny_spec):
    hub, other, _ = zenoh_pair
    cfg = ReplayConfig(min_size_to_sample=1, samples_per_insert=0.0, max_abs_value=1e6)
    svc = ReplayService(tiny_spec, cfg, sparse_reward())
    server = ReplayServer(hub, RUN, svc, stats_every_s=0.2)
    learner_weights = other.declare_publisher(key_weights(RUN))  # the fake learner: weights only, no stats
    episodes = other.declare_publisher(key_episodes(RUN, 0), congestion_control=zenoh.CongestionControl.BLOCK)
    source = None
    try:
        wait_until(lambda: learner_weights.matching_status.matching and episodes.matching_status.matching,
                   what="the replay server's subscribers")

        def broadcast(version: int) -> None:
            w = _weights(obs_dim=tiny_spec.obs_dim, goal_dim=tiny_spec.goal_dim, act_dim=tiny_spec.act_dim)
            w.policy_version = version
            learner_weights.put(w.encode())
            wait_until(lambda: svc.learner_version == version, what=f"the replay server to hear version {version}")

        def put(n: int, version: int, seed: int) -> None:
            before = svc.buffer.episodes_inserted
            episodes.put(dataclasses.replace(make_episodes(n, tiny_spec.horizon, seed=seed), policy_version=version).encode())
            wait_until(lambda: svc.buffer.episodes_inserted == before + n, what="the episodes inserted")

        put(1, 3, seed=1)  # before any broadcast: no lag
        broadcast(10)
        put(2, 10, seed=2)  # lag 0 (x2)
        put(1, 7, seed=3)  # lag 3
        put(3, 0, seed=4)  # random actions: no lag
        broadcast(15)
        put(2, 11, seed=5)  # lag 4 (x2)
        assert svc.rejected == 0

        source = ZenohBatchSource(other, RUN, batch_size=4, batches_per_reply=2, prefetch=2)
        folded = LagSummary()
        for _ in range(12):  # the learner's fold: every status it trains on
            got = source.next_batch(timeout=10.0)
            assert got is not None
            folded.merge(got[1].lag())
        assert (folded.count, folded.total, folded.min, folded.max) == (5, 11, 0, 4)
        assert folded.columns() == {"policy_lag_min": 0, "policy_lag_mean": 2.2, "policy_lag_max": 4}

        # the learner's stats move the reference too (a learner whose weights the replay server does not hear)
        other.put(key_stats(RUN, "learner"), Stats("learner", "0", {"policy_version": 20}).encode())
        wait_until(lambda: svc.learner_version == 20, what="the learner's stats")
        put(1, 18, seed=6)
        later = LagSummary()

        def fold_next() -> bool:
            got = source.next_batch(timeout=0.5)
            if got is not None:
                later.merge(got[1].lag())
            return later.count > 0

        wait_until(fold_next, timeout=20, what="the next window")
        assert later == LagSummary(1, 2, 2, 2)
        values = svc.stats_values()
        assert values["policy_lag_max"] == 4 and values["episodes_without_lag"] == 4
    finally:
        if source is not None:
            source.close()
        server.close()

