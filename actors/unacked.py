"""Episodes an actor put but the replay server has not acknowledged yet: kept, in put order, to be resent.

A put into a link that is dying (cut, but Zenoh has not noticed: that takes its lease) counts as sent and is lost
with the link, so the actor keeps each numbered message (`Episodes.seq`) until an `Ack` covers it (the replay server
acknowledges, per sender, the highest *contiguous* seq it stored and the seq the ack answers: `replay_server.dedup`),
and resends what is left, oldest first, when a replay server is reachable again after a loss, or when the oldest has
waited `ack_timeout_s` (`actors.actor.ActorProcess`). An ack for seq g whose contiguous seq is below g - 1 shows a
gap: the messages before g put before g's latest put never arrived (or were rejected), and are resent at once
(`take_gaps`), once; after that, the timeout resends them. Resending never duplicates an episode in replay: the
server drops a seq it has. The seqs kept span at most `max_span` (the replay server refuses a seq further past its
contiguous one, `replay_server.dedup.max_seq_ahead`): an older one is given up (counted in `dropped`), and each
message says the oldest seq still kept (`resend_from`), so the server stops waiting for the ones given up.

Thread-safe: the loop adds and resends, the ack subscriber's callback acknowledges.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass


@dataclass
class Unacked:
    seq: int
    n: int  # episodes in the message
    payload: bytes  # the encoded message, resent as it was
    sent_at: float  # time.monotonic() of its latest put
    gap: bool = False  # an ack showed it missing: resend at once
    gap_resent: bool = False  # resent for a gap already (later ones wait for the timeout)


class UnackedEpisodes:
    """Put messages not yet acknowledged, oldest first."""

    def __init__(self, max_span: int = 0) -> None:
        """`max_span` > 0: the seqs kept span fewer than that many numbers (`make_room`); 0: no bound."""
        if max_span < 0:
            raise ValueError(f"max_span: must be >= 0, got {max_span}")
        self.max_span = max_span
        self._lock = threading.Lock()
        self._queue: deque[Unacked] = deque()
        self.episodes = 0  # in the queue now
        self.acked_upto = 0  # the highest seq acknowledged so far
        self.dropped = 0  # episodes pushed out unacknowledged (the actor's bound on what it keeps)

    def __len__(self) -> int:
        return self.episodes

    def add(self, seq: int, n: int, payload: bytes, now: float) -> None:
        """Keep message `seq` (call before its put, so that its ack cannot come first). Seqs must increase."""
        with self._lock:
            if self._queue and seq <= self._queue[-1].seq:
                raise ValueError(f"seq: {seq} after {self._queue[-1].seq}; seqs must increase")
            if seq <= self.acked_upto:
                return
            self._make_room_locked(seq)
            self._queue.append(Unacked(seq, n, payload, now))
            self.episodes += n

    def make_room(self, seq: int) -> int:
        """Give up the oldest kept messages that `seq` would put `max_span` or more numbers behind; returns the
        episodes given up. Call before numbering message `seq`'s `resend_from` (`resend_from`)."""
        with self._lock:
            return self._make_room_locked(seq)

    def _make_room_locked(self, seq: int) -> int:
        gone = 0
        while self.max_span and self._queue and seq - self._queue[0].seq >= self.max_span:
            gone += self._queue.popleft().n
        self.episodes -= gone
        self.dropped += gone
        return gone

    def resend_from(self, seq: int) -> int:
        """The oldest seq still kept, or `seq` (the message about to be put) when none is: `Episodes.resend_from`."""
        with self._lock:
            return self._queue[0].seq if self._queue else seq

    def ack(self, seq: int, got: int = 0) -> int:
        """Every message up to `seq` arrived, and message `got` (0: not said); returns the episodes forgotten. With
        `got` past seq + 1, the messages kept before `got` and put before its latest put are marked for resending
        (`take_gaps`)."""
        gone = 0
        with self._lock:
            self.acked_upto = max(self.acked_upto, seq)
            while self._queue and self._queue[0].seq <= seq:
                gone += self._queue.popleft().n
            if got > seq:
                hit = next((u for u in self._queue if u.seq == got), None)
                if hit is not None:
                    self._queue.remove(hit)
                    gone += hit.n
                    for u in self._queue:
                        if u.seq >= got:
                            break
                        if u.sent_at <= hit.sent_at and not u.gap_resent:
                            u.gap = True
            self.episodes -= gone
        return gone

    def take_gaps(self, now: float) -> list[Unacked]:
        """The messages an ack showed missing, oldest first, marked as put again at `now` (each once)."""
        with self._lock:
            out = [u for u in self._queue if u.gap]
            for u in out:
                u.gap, u.gap_resent, u.sent_at = False, True, now
            return out

    def due(self, now: float, timeout_s: float) -> bool:
        """Whether the oldest message has waited `timeout_s` since its latest put without an ack."""
        with self._lock:
            return bool(self._queue) and now - self._queue[0].sent_at >= timeout_s

    def for_resend(self, now: float) -> list[Unacked]:
        """Every message still unacknowledged, oldest first, marked as put again at `now`."""
        with self._lock:
            for u in self._queue:
                u.sent_at, u.gap = now, False
            return list(self._queue)

    def drop_oldest(self) -> int:
        """Forget the oldest message unacknowledged (counted in `dropped`); returns its episodes (0: none)."""
        with self._lock:
            if not self._queue:
                return 0
            n = self._queue.popleft().n
            self.episodes -= n
            self.dropped += n
            return n
