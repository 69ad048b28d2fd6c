"""Acknowledged delivery, pure logic: the replay server's per-sender dedup table, the actor's unacknowledged queue,
and the replay service's dedup and acks (no Zenoh)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from actors.unacked import UnackedEpisodes
from common.config import ReplayConfig
from common.messages import Ack
from replay_server.dedup import Arrival, SenderTable
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward


def _arrive(t: SenderTable, actor_id: int, sender: int, seq: int, resend_from: int = 0) -> Arrival:
    """What the replay service does: classify, and record a new one (as if it validated)."""
    arrival = t.classify(actor_id, sender, seq)
    if arrival in (Arrival.NEW, Arrival.GAP):
        t.accept(actor_id, sender, seq, resend_from)
    return arrival


def test_sender_table_keeps_the_contiguous_seq_and_a_window_beyond_it():
    t = SenderTable(max_ahead=10)
    assert _arrive(t, 1, 10, 1) is Arrival.NEW and _arrive(t, 1, 10, 2) is Arrival.NEW
    assert _arrive(t, 1, 10, 2) is Arrival.DUPLICATE and _arrive(t, 1, 10, 1) is Arrival.DUPLICATE
    assert _arrive(t, 1, 10, 5) is Arrival.GAP and t.contiguous(1, 10) == 2  # 3 and 4 missing: not forgotten
    assert _arrive(t, 1, 10, 5) is Arrival.DUPLICATE
    assert _arrive(t, 1, 10, 4) is Arrival.GAP and _arrive(t, 1, 10, 3) is Arrival.NEW  # resent: filled in
    assert t.contiguous(1, 10) == 5
    # a jump past what an actor can have in flight is refused, and classify alone never moves the table
    assert t.classify(1, 10, 16) is Arrival.AHEAD and t.classify(1, 10, 2**62) is Arrival.AHEAD
    assert t.classify(1, 10, 15) is Arrival.GAP and t.contiguous(1, 10) == 5
    # the actor gave 6 and 7 up (resend_from 8): skipped over, counted; 9 arrived before
    assert _arrive(t, 1, 10, 9) is Arrival.GAP
    assert t.accept(1, 10, 10, resend_from=8) == 2 and t.contiguous(1, 10) == 7  # 8 may still come
    assert _arrive(t, 1, 10, 8) is Arrival.NEW and t.contiguous(1, 10) == 10
    # a restarted actor (same id, new nonce) is a new sender; another actor with the same nonce too
    assert _arrive(t, 1, 11, 1) is Arrival.NEW and _arrive(t, 2, 10, 1) is Arrival.NEW
    assert _arrive(t, 3, 12, 7) is Arrival.NEW and t.contiguous(3, 12) == 7  # first heard mid-stream (new server)
    assert t.contiguous(9, 9) == 0
    with pytest.raises(ValueError, match="seq"):
        t.classify(1, 10, 0)


def test_sender_table_is_bounded_least_recently_heard_out_and_round_trips():
    t = SenderTable(max_senders=3)
    for s in (1, 2, 3):
        _arrive(t, 0, s, 1)
    _arrive(t, 0, 1, 1)  # a duplicate still makes sender 1 the most recently heard
    _arrive(t, 0, 1, 3)  # ... and 3 arrived beyond its contiguous 1
    _arrive(t, 0, 4, 1)
    assert len(t) == 3 and t.forgotten == 1 and t.contiguous(0, 2) == 0 and t.contiguous(0, 1) == 1
    assert t.to_list()[-1] == [0, 4, 1, []] and [0, 1, 1, [3]] in t.to_list()
    u = SenderTable(max_senders=3)
    u.load(t.to_list())
    assert u.to_list() == t.to_list()
    assert u.classify(0, 1, 3) is Arrival.DUPLICATE and u.classify(0, 1, 2) is Arrival.NEW
    # restored: the actor numbered on while the server was down; its next message is taken wherever it lands
    assert u.classify(0, 4, 5000) is Arrival.GAP
    u.accept(0, 4, 5000, resend_from=4990)
    assert u.contiguous(0, 4) == 4989
    old = SenderTable()
    old.load([[5, 6, 7]])  # an older snapshot's [actor_id, sender, highest]
    assert old.contiguous(5, 6) == 7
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


def test_replay_service_inserts_each_seq_once_and_acks_the_contiguous_seq(service, tiny_spec):
    svc, acks = service
    for seq in (1, 2, 2, 3, 1, 6, 6, 4):  # resends after cuts; 5 not (yet)
        svc.insert_payload(_numbered(tiny_spec, 77, seq).encode())
    assert svc.buffer.episodes_inserted == 2 * 5  # seqs 1, 2, 3, 6, 4
    assert svc.duplicate_messages == 3 and svc.episodes_duplicate == 6 and svc.episode_gaps == 1
    assert [(a.seq, a.got) for a in acks] == [(1, 1), (2, 2), (2, 2), (3, 3), (3, 1), (3, 6), (3, 6), (4, 4)]
    assert {(a.actor_id, a.sender) for a in acks} == {(1, 77)}
    assert svc.insert_payload(_numbered(tiny_spec, 77, 5).encode()) and acks[-1] == Ack(1, 77, 6, 5)
    values = svc.stats_values()
    assert values["episodes_duplicate"] == 6 and values["episode_gaps"] == 1 and values["senders"] == 1
    assert svc.rejected == 0


def test_an_invalid_message_moves_nothing_and_is_not_acknowledged(service, tiny_spec):
    svc, acks = service
    assert svc.insert_payload(_numbered(tiny_spec, 5, 1).encode())
    bad = _numbered(tiny_spec, 5, 2, obs_dim=tiny_spec.obs_dim + 1)  # another environment's episodes
    assert not svc.insert_payload(bad.encode()) and svc.rejected == 1
    forged = _numbered(tiny_spec, 5, 2**62, obs_dim=tiny_spec.obs_dim + 1)  # the victim's id and sender, far ahead
    assert not svc.insert_payload(forged.encode()) and svc.rejections.counts().get("episodes.seq.ahead") == 1
    near = dataclasses.replace(_numbered(tiny_spec, 5, 3), actions=np.full((2, tiny_spec.horizon, tiny_spec.act_dim), 9.0,
                                                                            np.float32))
    assert not svc.insert_payload(near.encode())  # within the window, but invalid (actions out of range)
    assert acks == [Ack(1, 5, 1, 1)] and svc.senders.contiguous(1, 5) == 1
    assert svc.insert_payload(_numbered(tiny_spec, 5, 2).encode())  # the real seq 2 is new, not a duplicate
    assert svc.insert_payload(_numbered(tiny_spec, 5, 3).encode()) and acks[-1] == Ack(1, 5, 3, 3)
    assert svc.insert_payload(make_episodes(2, tiny_spec.horizon).encode())  # seq 0: inserted, no ack
    assert svc.insert_payload(make_episodes(2, tiny_spec.horizon).encode())  # ... and never deduplicated
    assert len(acks) == 3 and not svc.insert_payload(b"junk") and len(acks) == 3


def test_an_actor_id_speaks_with_one_sender_until_released_or_silent(service, tiny_spec):
    svc, acks = service
    assert svc.insert_payload(_numbered(tiny_spec, 5, 1).encode())
    assert not svc.insert_payload(_numbered(tiny_spec, 6, 1).encode())  # another sender claims actor 1
    assert svc.rejections.counts() == {"episodes.sender.taken": 1} and len(acks) == 1
    assert svc.insert_payload(_numbered(tiny_spec, 5, 2, actor_id=2).encode()) is True  # its own id: fine
    svc.release_actor(1)  # actor 1's liveliness token went away: its successor (a new sender) takes the id
    assert svc.insert_payload(_numbered(tiny_spec, 6, 1).encode())
    assert not svc.insert_payload(_numbered(tiny_spec, 5, 3).encode())  # ... and the old one no longer speaks for it
    svc.owner_idle_s = 0.0  # silent that long: taken over without a liveliness event too
    assert svc.insert_payload(_numbered(tiny_spec, 5, 3).encode())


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


def test_unacked_queue_resends_a_gap_an_ack_shows_once_and_bounds_its_span():
    q = UnackedEpisodes(max_span=4)
    for seq in (1, 2, 3):
        q.add(seq, 1, f"m{seq}".encode(), now=float(seq))
    assert q.ack(0, got=3) == 1  # 3 arrived, 1 and 2 (put before it) did not
    assert [u.seq for u in q.take_gaps(now=5.0)] == [1, 2] and q.take_gaps(now=6.0) == []
    q.add(4, 1, b"m4", now=7.0)
    assert q.ack(0, got=4) == 1 and q.take_gaps(now=8.0) == []  # resent once for a gap; the timeout does the rest
    assert q.resend_from(9) == 1
    assert q.make_room(5) == 1 and q.dropped == 1 and q.resend_from(5) == 2  # 1 would be 4 behind: given up
    assert q.ack(2) == 1 and len(q) == 0 and q.resend_from(6) == 6
