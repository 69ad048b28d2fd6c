"""Episodes an actor put but the replay server has not acknowledged yet: kept, in put order, to be resent.

A put into a link that is dying (cut, but Zenoh has not noticed: that takes its lease) counts as sent and is lost
with the link, so the actor keeps each numbered message (`Episodes.seq`) until an `Ack` covers it (the replay server
acknowledges, per sender, the highest seq it received: `replay_server.dedup`), and resends what is left, oldest first,
when a replay server is reachable again after a loss, or when the oldest has waited `ack_timeout_s`
(`actors.actor.ActorProcess`). Resending never duplicates an episode in replay: the server drops a seq it has.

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


class UnackedEpisodes:
    """Put messages not yet acknowledged, oldest first."""

    def __init__(self) -> None:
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
            self._queue.append(Unacked(seq, n, payload, now))
            self.episodes += n

    def ack(self, seq: int) -> int:
        """Every message up to `seq` arrived; returns the episodes forgotten."""
        gone = 0
        with self._lock:
            self.acked_upto = max(self.acked_upto, seq)
            while self._queue and self._queue[0].seq <= seq:
                gone += self._queue.popleft().n
            self.episodes -= gone
        return gone

    def due(self, now: float, timeout_s: float) -> bool:
        """Whether the oldest message has waited `timeout_s` since its latest put without an ack."""
        with self._lock:
            return bool(self._queue) and now - self._queue[0].sent_at >= timeout_s

    def for_resend(self, now: float) -> list[Unacked]:
        """Every message still unacknowledged, oldest first, marked as put again at `now`."""
        with self._lock:
            for u in self._queue:
                u.sent_at = now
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
