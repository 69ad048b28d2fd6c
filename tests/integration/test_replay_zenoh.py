"""Replay server and actor-like publishers over real Zenoh on loopback: exact counts in and out."""

from __future__ import annotations

import zenoh

from common.config import ReplayConfig, ZenohConfig
from common.messages import Stats, key_episodes, key_stats
from common.transport import open_session
from learner.batch_source import ZenohBatchSource
from replay_server.server import ReplayServer
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward, wait_until

RUN = "itest"


def _server(session, spec, **cfg):
    # make_episodes encodes (episode, step) in goals of up to ~1e5: a wider magnitude bound than the default
    cfg = {"min_size_to_sample": 1, "samples_per_insert": 0.0, "max_abs_value": 1e6, **cfg}
    svc = ReplayService(spec, ReplayConfig(**cfg), sparse_reward())
    return ReplayServer(session, RUN, svc, stats_every_s=0.2), svc


def _wait_matched(pub, timeout=10.0):
    wait_until(lambda: pub.matching_status.matching, timeout, what="a subscriber matching the publisher")


def test_exact_counts_in_and_bad_messages_rejected(zenoh_pair, tiny_spec):
    hub, other, _ = zenoh_pair
    server, svc = _server(hub, tiny_spec)
    try:
        pub = other.declare_publisher(key_episodes(RUN, 0), congestion_control=zenoh.CongestionControl.BLOCK)
        _wait_matched(pub)
        n_msgs, per_msg = 40, 3
        for i in range(n_msgs):
            pub.put(make_episodes(per_msg, tiny_spec.horizon, seed=i).encode())
            if i % 10 == 0:
                pub.put(b"\x00not-a-message")
                pub.put(make_episodes(1, tiny_spec.horizon + 2).encode())  # wrong horizon
        expected = n_msgs * per_msg * tiny_spec.horizon
        wait_until(lambda: svc.inserted >= expected and svc.rejected >= 8, what="all episodes inserted")
        assert svc.inserted == expected
        assert svc.buffer.episodes_inserted == n_msgs * per_msg
        assert svc.rejected == 8
    finally:
        server.close()


def test_several_publisher_sessions(zenoh_pair, tiny_spec):
    hub, _, ep = zenoh_pair
    server, svc = _server(hub, tiny_spec)
    try:
        with open_session(ZenohConfig(connect=[ep])) as a, open_session(ZenohConfig(connect=[ep])) as b:
            pubs = [s.declare_publisher(key_episodes(RUN, j), congestion_control=zenoh.CongestionControl.BLOCK)
                    for j, s in enumerate((a, b))]
            for p in pubs:
                _wait_matched(p)
            for i in range(25):
                for j, p in enumerate(pubs):
                    p.put(make_episodes(2, tiny_spec.horizon, seed=100 * j + i, actor_id=j).encode())
            expected = 25 * 2 * 2 * tiny_spec.horizon
            wait_until(lambda: svc.inserted >= expected, what="episodes from both publishers")
            assert svc.inserted == expected and svc.rejected == 0
    finally:
        server.close()


def test_batches_served_over_zenoh_with_status(zenoh_pair, tiny_spec):
    hub, other, _ = zenoh_pair
    server, svc = _server(hub, tiny_spec)
    svc.insert(make_episodes(5, tiny_spec.horizon))
    source = ZenohBatchSource(other, RUN, batch_size=32, batches_per_reply=2, prefetch=2)
    try:
        got = [source.next_batch(timeout=10.0) for _ in range(10)]
        assert all(g is not None for g in got)
        batch, status = got[-1]
        assert batch["obs"].shape == (32, tiny_spec.obs_dim) and batch["goal"].shape == (32, tiny_spec.goal_dim)
        assert batch["rewards"].shape == (32,) and set(batch["rewards"].tolist()) <= {-1.0, 0.0}
        assert status.env_steps == 5 * tiny_spec.horizon
        assert svc.samples >= 10 * 32
    finally:
        source.close()
        server.close()


def test_rate_limiter_holds_learner_and_signals_actors(zenoh_pair, tiny_spec):
    hub, other, _ = zenoh_pair
    server, svc = _server(hub, tiny_spec, min_size_to_sample=10, samples_per_insert=2.0, samples_per_insert_tolerance=0.0)
    flow = []
    sub = other.declare_subscriber(key_stats(RUN, "replay"), lambda s: flow.append(Stats.decode(s.payload.to_bytes()).values["insert_allowed"]))
    svc.insert(make_episodes(3, tiny_spec.horizon))  # 30 transitions, 20 beyond the minimum: 40 samples allowed
    source = ZenohBatchSource(other, RUN, batch_size=8, batches_per_reply=1, prefetch=1)
    try:
        got = 0
        while source.next_batch(timeout=2.0) is not None:  # drain: exactly 5 batches of 8 are allowed
            got += 1
        assert got == 5 and svc.samples == 40
        # the learner is now held at the ratio: no more samples however long it asks
        wait_until(lambda: source.waits >= 1, what="a 'wait' reply")
        assert svc.samples == 40 and source.next_batch(timeout=0.5) is None
        # more data releases it
        svc.insert(make_episodes(1, tiny_spec.horizon, seed=1))
        assert source.next_batch(timeout=5.0) is not None
        wait_until(lambda: svc.samples >= 40 + 8, what="sampling to resume")
        wait_until(lambda: len(flow) > 0, what="flow/stats messages")
    finally:
        sub.undeclare()
        source.close()
        server.close()


def test_prefetch_threads_survive_bad_replies(zenoh_pair, tiny_spec):
    """A queryable that answers garbage, a dtype numpy cannot read and a refusal before good batches: the learner's
    prefetch thread counts each by reason and goes on to deliver the good ones."""
    import itertools

    import msgpack
    import numpy as np

    from common.messages import Batches, ReplayStatus, key_sample

    hub, other, _ = zenoh_pair
    good = Batches(*(np.zeros((1, 8, k), np.float32) for k in (4, 3, 2)), np.zeros((1, 8), np.float32),
                   np.zeros((1, 8, 4), np.float32), ReplayStatus(env_steps=5)).encode()
    bad_dtype = msgpack.unpackb(good, raw=False)
    bad_dtype["obs"]["dtype"] = ["<f4"]
    answers = itertools.cycle([b"\xc1junk", msgpack.packb(bad_dtype, use_bin_type=True), "refuse", good])

    def on_query(query):
        a = next(answers)
        if a == "refuse":
            query.reply_err("bad request: batch_size: 65536 not in [1, 256]")
        else:
            query.reply(query.key_expr, a)

    qable = hub.declare_queryable(key_sample(RUN), on_query)
    source = ZenohBatchSource(other, RUN, batch_size=8, batches_per_reply=1, prefetch=1)
    try:
        got = [source.next_batch(timeout=10.0) for _ in range(3)]
        assert all(g is not None for g in got)
        counts = source.rejections.counts()
        assert counts["batches.msgpack"] >= 3 and counts["batches.obs.dtype"] >= 3
        assert counts["batch_request.refused"] >= 3 and source.refusals >= 3
        assert all(t.is_alive() for t in source._threads)
    finally:
        source.close()
        qable.undeclare()


def test_replay_server_survives_every_kind_of_junk(zenoh_pair, tiny_spec):
    hub, other, _ = zenoh_pair
    server, svc = _server(hub, tiny_spec)
    try:
        from common.messages import key_control, key_sample

        pub = other.declare_publisher(key_episodes(RUN, 0), congestion_control=zenoh.CongestionControl.BLOCK)
        _wait_matched(pub)
        for junk in (b"", b"\xc1", b"\x93\x01\x02", b"\x81\xa1v\x01"):
            pub.put(junk)
            other.put(key_control(RUN), junk)
            list(other.get(key_sample(RUN), payload=junk, timeout=2.0))
        wait_until(lambda: svc.rejected >= 12, what="every junk message counted")
        assert svc.buffer.episodes_inserted == 0 and not server.stop_event.is_set()
        assert server._worker.is_alive()
        svc.insert(make_episodes(2, tiny_spec.horizon))
        source = ZenohBatchSource(other, RUN, batch_size=4, batches_per_reply=1, prefetch=1)
        try:
            assert source.next_batch(timeout=10.0) is not None  # still serving
        finally:
            source.close()
    finally:
        server.close()


def test_requests_beyond_the_runs_limits_are_refused_unserved_and_uncounted(zenoh_pair, tiny_spec):
    from common.messages import BatchRequest, key_sample

    hub, other, _ = zenoh_pair
    server, svc = _server(hub, tiny_spec, max_batch_size=32, max_batches_per_request=2)
    svc.insert(make_episodes(5, tiny_spec.horizon))
    try:
        for req in (BatchRequest(65536, 64), BatchRequest(33, 1), BatchRequest(32, 3)):
            replies = list(other.get(key_sample(RUN), payload=req.encode(), timeout=5.0))
            assert len(replies) == 1 and replies[0].ok is None
            assert replies[0].err.payload.to_string().startswith("bad request")
        assert svc.samples == 0  # the rate limiter never saw them
        assert svc.rejections.counts() == {"batch_request.batch_size.range": 2, "batch_request.n_batches.range": 1}
        replies = list(other.get(key_sample(RUN), payload=BatchRequest(32, 2).encode(), timeout=5.0))
        assert replies[0].ok is not None and svc.samples == 64
    finally:
        server.close()
