"""Acknowledged delivery, pure logic: the replay server's per-sender dedup table, the actor's unacknowledged queue,
and the replay service's dedup and acks (no Zenoh)."""

from __future__ import annotations

import dataclasses

import pytest

from actors.unacked import UnackedEpisodes
from common.config import ReplayConfig
from common.messages import Ack
from replay_server.dedup import Arrival, SenderTable
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward


def test_sender_table_tells_new_gap_and_duplicate_per_sender():
    t = SenderTable()
    assert t.arrive(1, 10, 1) is Arrival.NEW
    assert t.arrive(1, 10, 2) is Arrival.NEW
    assert t.arrive(1, 10, 2) is Arrival.DUPLICATE and t.arrive(1, 10, 1) is Arrival.DUPLICATE
    assert t.arrive(1, 10, 5) is Arrival.GAP and t.highest(1, 10) == 5
    assert t.arrive(1, 10, 4) is Arrival.DUPLICATE and t.highest(1, 10) == 5  # below the highest: had it (limit)
    # a restarted actor (same id, new nonce) is a new sender; another actor with the same nonce too
    assert t.arrive(1, 11, 1) is Arrival.NEW and t.arrive(2, 10, 1) is Arrival.NEW
    assert t.arrive(3, 12, 7) is Arrival.NEW  # first heard mid-stream (a new replay server): no gap counted
    assert t.highest(9, 9) == 0
    with pytest.raises(ValueError, match="seq"):
        t.arrive(1, 10, 0)


def test_sender_table_is_bounded_least_recently_heard_out_and_round_trips():
    t = SenderTable(max_senders=3)
    for s in (1, 2, 3):
        t.arrive(0, s, 1)
    t.arrive(0, 1, 1)  # a duplicate still makes sender 1 the most recently heard
    t.arrive(0, 4, 1)
    assert len(t) == 3 and t.forgotten == 1 and t.highest(0, 2) == 0 and t.highest(0, 1) == 1
    u = SenderTable(max_senders=3)
    u.load(t.to_list())
    assert u.to_list() == t.to_list()
    with pytest.raises(ValueError, match=r"senders\[0\]"):
        u.load([[1, 2]])
    with pytest.raises(ValueError, match="max_senders"):
        SenderTable(0)


def test_unacked_queue_forgets_what_an_ack_covers_and_resends_the_rest_oldest_first():
    q = UnackedEpisodes()
    for seq in (1, 2, 3, 4):
        q.add(seq, 2, f"m{seq}".encode(), now=float(seq))
    assert len(q) == 8
    assert not q.due(now=10.0, timeout_s=15.0) and q.due(now=16.0, timeout_s=15.0)
    assert q.ack(2) == 4 and len(q) == 4 and q.acked_upto == 2
    assert q.ack(1) == 0 and q.acked_upto == 2  # a late, older ack changes nothing
    again = q.for_resend(now=20.0)
    assert [u.seq for u in again] == [3, 4] and [u.payload for u in again] == [b"m3", b"m4"]
    assert not q.due(now=30.0, timeout_s=15.0)  # the resend restarted the clock
    assert q.drop_oldest() == 2 and q.dropped == 2 and len(q) == 2
    q.ack(9)
    assert len(q) == 0 and q.drop_oldest() == 0
    q.add(5, 1, b"x", now=0.0)  # acknowledged already (its ack came first): not kept
    assert len(q) == 0
    with pytest.raises(ValueError, match="seq"):
        q.add(11, 1, b"y", 0.0) or q.add(10, 1, b"z", 0.0)


@pytest.fixture
def service(tiny_spec):
    acks: list[Ack] = []
    svc = ReplayService(tiny_spec, ReplayConfig(capacity=1000, min_size_to_sample=1, samples_per_insert=0.0),
                        sparse_reward(), on_ack=acks.append)
    svc.rejections._log = lambda line: None
    return svc, acks


def _numbered(spec, sender, seq, actor_id=1, **kw):
    e = make_episodes(2, spec.horizon, seed=seq, actor_id=actor_id, **kw)
    return dataclasses.replace(e, sender=sender, seq=seq)


def test_replay_service_inserts_each_seq_once_and_acks_every_one(service, tiny_spec):
    svc, acks = service
    for seq in (1, 2, 2, 3, 1, 6, 6):  # resends after cuts; 4 and 5 never came
        svc.insert_payload(_numbered(tiny_spec, 77, seq).encode())
    assert svc.buffer.episodes_inserted == 2 * 4  # seqs 1, 2, 3, 6
    assert svc.duplicate_messages == 3 and svc.episodes_duplicate == 6 and svc.episode_gaps == 1
    assert [a.seq for a in acks] == [1, 2, 2, 3, 3, 6, 6] and {(a.actor_id, a.sender) for a in acks} == {(1, 77)}
    values = svc.stats_values()
    assert values["episodes_duplicate"] == 6 and values["episode_gaps"] == 1 and values["senders"] == 1
    assert svc.rejected == 0


def test_replay_service_acks_a_rejected_message_and_does_not_ack_unnumbered_ones(service, tiny_spec):
    svc, acks = service
    bad = _numbered(tiny_spec, 5, 1, obs_dim=tiny_spec.obs_dim + 1)  # another environment's episodes
    assert not svc.insert_payload(bad.encode()) and svc.rejected == 1
    assert acks == [Ack(1, 5, 1)]  # not resent forever
    assert not svc.insert_payload(bad.encode()) and svc.rejected == 1 and svc.duplicate_messages == 1
    assert svc.insert_payload(make_episodes(2, tiny_spec.horizon).encode())  # seq 0: inserted, no ack
    assert svc.insert_payload(make_episodes(2, tiny_spec.horizon).encode())  # ... and never deduplicated
    assert len(acks) == 2 and not svc.insert_payload(b"junk") and len(acks) == 2


def test_replay_snapshot_state_keeps_the_dedup_table(service, tiny_spec):
    svc, _ = service
    for seq in (1, 2, 3):
        svc.insert_payload(_numbered(tiny_spec, 9, seq).encode())
    meta, arrays = svc.snapshot_state()
    fresh = ReplayService(tiny_spec, ReplayConfig(capacity=1000, min_size_to_sample=1, samples_per_insert=0.0),
                          sparse_reward())
    fresh.restore_state(meta, arrays)
    assert not fresh.insert_payload(_numbered(tiny_spec, 9, 3).encode()) and fresh.duplicate_messages == 1
    assert fresh.insert_payload(_numbered(tiny_spec, 9, 4).encode())
