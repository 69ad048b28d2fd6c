"""Each actor's share at the replay server (replay_server/actor_share.py): token bucket, the limiter enforced at the
server, at most envs_per_actor episodes per message. Pure: the clock is passed in."""

from __future__ import annotations

import dataclasses

import pytest

from common.config import ReplayConfig, resolve
from replay_server.actor_share import ActorShare, Refused, TokenBucket
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward


def test_token_bucket_refills_at_its_rate_up_to_its_capacity():
    b = TokenBucket(rate=10.0, capacity=30.0)
    assert b.take(30, now=0.0) and not b.take(1, now=0.0)
    assert not b.take(11, now=1.0) and b.take(10, now=1.0)  # 1 s: 10 tokens back
    assert b.can_take(30, now=100.0) and not b.can_take(31, now=100.0)  # never beyond the capacity
    assert not b.take(31, now=200.0) and b.tokens == 30  # a refused take takes nothing
    with pytest.raises(ValueError, match="rate"):
        TokenBucket(rate=-1, capacity=1)


def test_a_flood_is_bounded_by_the_bucket_and_another_actor_is_untouched():
    share = ActorShare(rate=100.0, capacity=500.0, round_episodes=4, fresh_episodes=10)
    admitted = refused = 0
    for i in range(1000):  # actor 9 sends 2 episodes of 50 steps every millisecond for 1 s
        try:
            share.admit(9, 2, 100, limiter_open=True, spell=0, now=i * 0.001)
            admitted += 1
        except Refused as e:
            assert e.reason == "rate.actor"
            refused += 1
    assert admitted * 100 <= 500 + 100 * 1.0 and refused > 900  # at most the bucket's capacity + rate x time
    share.admit(1, 2, 100, limiter_open=True, spell=0, now=1.0)  # the honest actor's own bucket is full
    assert share.admitted(1) == 2 and share.admitted(9) == 2 * admitted


def test_while_the_limiter_is_closed_an_actor_lands_what_it_had_in_flight_and_no_more():
    share = ActorShare(rate=0.0, capacity=0.0, round_episodes=4, fresh_episodes=10)
    share.admit(1, 2, 100, limiter_open=True, spell=0, now=0.0)  # first heard while open: its fresh credit stays
    for _ in range(5):
        share.admit(1, 2, 100, limiter_open=False, spell=1, now=0.0)  # 10 held episodes after a replay restart
    with pytest.raises(Refused) as e:
        share.admit(1, 2, 100, limiter_open=False, spell=1, now=0.0)
    assert e.value.reason == "flow.closed"
    share.admit(1, 4, 200, limiter_open=False, spell=2, now=0.0)  # the next closed spell: one round's credit (4)
    with pytest.raises(Refused):
        share.admit(1, 1, 50, limiter_open=False, spell=2, now=0.0)
    share.admit(1, 2, 100, limiter_open=True, spell=2, now=0.0)  # open: no credit needed
    share.release(1)  # its liveliness token went: when back, it may land its hold
    share.admit(1, 10, 500, limiter_open=False, spell=2, now=0.0)


def _svc(spec, **kw) -> ReplayService:
    cfg = resolve(["actor", "replay"], None, {"actor": {"envs_per_actor": 2, "max_held_episodes": 4},
                                              "replay": {"min_size_to_sample": 1, **kw}})["replay"]
    return ReplayService(spec, cfg, sparse_reward(), max_held_episodes=4)


def _numbered(n: int, horizon: int, actor_id: int, seq: int, seed: int = 0):
    return dataclasses.replace(make_episodes(n, horizon, seed=seed, actor_id=actor_id), sender=77 + actor_id, seq=seq,
                               resend_from=seq)


def test_the_bounds_come_from_the_runs_actors():
    rc = resolve(["actor", "replay"], None, {"actor": {"envs_per_actor": 3, "max_held_episodes": 10}})["replay"]
    assert rc.max_episodes_per_message == 3 and rc.actor_burst_episodes == 10 + 6
    # a standalone replay server: the actor keys of its --config file, else the actors' defaults
    rc = resolve(["replay"], None, {"actor": {"envs_per_actor": 8}})["replay"]
    assert rc.max_episodes_per_message == 8 and rc.actor_burst_episodes == 256 + 16
    assert ReplayConfig().max_episodes_per_message == 0  # unresolved: a service built alone has no per-message bound


def test_more_than_envs_per_actor_episodes_in_one_message_are_rejected(tiny_spec):
    svc = _svc(tiny_spec, samples_per_insert=0.0)
    assert svc.insert_payload(_numbered(2, tiny_spec.horizon, 1, 1).encode())
    assert not svc.insert_payload(_numbered(3, tiny_spec.horizon, 1, 2).encode())
    assert svc.rejections.counts() == {"episodes.n.range": 1} and svc.buffer.episodes_inserted == 2


def test_the_limiter_is_enforced_at_the_server_and_counts_only_admitted_env_steps(tiny_spec):
    """No learner samples: past min_size + tolerance the limiter closes; the flooding actor lands its credit and
    nothing more, and env_steps (the learner's budget count) is only what was admitted."""
    svc = _svc(tiny_spec, samples_per_insert=1.0, samples_per_insert_tolerance=20.0, actor_env_steps_per_s=0.0)
    admitted = sum(svc.insert_payload(_numbered(2, tiny_spec.horizon, 9, seq, seed=seq % 5).encode()) for seq in range(1, 101))
    # open while inserts - 1 <= 20: 2 messages of 20 transitions; then the credit: fresh (4 + 2x2 = 8 episodes) once
    assert admitted == 2 + 4
    assert svc.rejections.counts() == {"episodes.flow.closed": 100 - admitted}
    assert svc.status().env_steps == svc.inserted == admitted * 2 * tiny_spec.horizon
    # the learner samples: the limiter opens, and another actor's episodes are admitted again
    while svc.sample(8, timeout=0.0) is not None:
        pass
    assert svc.insert_allowed()
    assert svc.insert_payload(_numbered(2, tiny_spec.horizon, 1, 1).encode())
    assert svc.insert_payload(_numbered(2, tiny_spec.horizon, 9, 101, seed=1).encode())
