"""Deduplication of acknowledged episode messages: per sender, the highest *contiguous* seq received and a window of
what arrived beyond it.

An actor numbers its puts (`Episodes.sender`, `Episodes.seq`: 1, 2, 3, ... per actor process) and resends what the
replay server has not acknowledged (`actors.unacked`), so a message may arrive twice. Per (actor_id, sender) the
table keeps `contiguous` (every seq up to it was received) and which seqs in (contiguous, contiguous + max_ahead]
arrived (a bit mask): a seq at or below `contiguous`, or one in the mask, is a duplicate; one in the window is new; one
beyond it is refused (`AHEAD`): an actor cannot have more than `max_ahead` messages in flight (`max_seq_ahead`), so a
far jump is no actor's, and taking it would make the sender's next real messages look like duplicates.

The replay server asks first (`classify`: nothing changes) and records a message only once it was validated and
stored (`accept`), so an invalid message moves nothing. A gap (a message lost with a dying link, or rejected) keeps
`contiguous` below it, so the ack (`contiguous`, plus the seq it answers) tells the actor what to resend. A seq the
actor gave up (pushed out of its bounded queue: it says so in `Episodes.resend_from`, the oldest seq it may still
resend) is skipped over and counted. Known limit: fields are unauthenticated, so a *valid* message forged with a
victim's id, sender and a seq in its window counts as that seq (one message each), and its `resend_from` may skip up
to `max_ahead` of the victim's seqs.

The table is bounded: the least recently heard senders beyond `max_senders` are forgotten (a forgotten sender's
resent message is inserted again). Not thread-safe: the replay service calls it under its lock.
"""

from __future__ import annotations

from collections import OrderedDict
from enum import Enum

MAX_SENDERS = 10_000
# Beyond an actor's max_held_episodes (each message holds at least one episode): the messages a dying link can
# swallow before liveliness notices (one a round, for a lease of seconds) and an actor keeps nothing of
# (max_held_episodes 0), so that its next seq still falls in the window.
SEQ_SLACK = 1024


def max_seq_ahead(max_held_episodes: int) -> int:
    """How far past a sender's contiguous seq a message may be: what an actor can have in flight. An actor keeps at
    most max_held_episodes episodes unacknowledged (`actors.unacked`), one or more per message, and numbers none it
    holds; `SEQ_SLACK` covers what a dying link loses."""
    return max(0, int(max_held_episodes)) + SEQ_SLACK


class Arrival(Enum):
    NEW = "new"  # seq == contiguous + 1, or the first message heard from this sender
    GAP = "gap"  # in the window past contiguous + 1: some messages before it have not arrived (yet)
    DUPLICATE = "duplicate"  # received before
    AHEAD = "ahead"  # beyond the window: refused


class SenderTable:
    """(actor_id, sender) -> [contiguous seq, mask of seqs received beyond it, restored], least recently heard first.

    Bit i of the mask is seq contiguous + 1 + i (bit 0 is never set at rest: contiguous would have moved).
    `restored`: the entry came from a snapshot; the first message after it may land anywhere past it (the actor went on
    numbering while the server was down), so it is taken like a first message."""

    def __init__(self, max_senders: int = MAX_SENDERS, max_ahead: int = max_seq_ahead(256)) -> None:
        if max_senders < 1:
            raise ValueError(f"max_senders: must be >= 1, got {max_senders}")
        if max_ahead < 1:
            raise ValueError(f"max_ahead: must be >= 1, got {max_ahead}")
        self.max_senders = max_senders
        self.max_ahead = max_ahead
        self._state: OrderedDict[tuple[int, int], list] = OrderedDict()
        self.forgotten = 0  # senders pushed out by the bound

    def __len__(self) -> int:
        return len(self._state)

    def contiguous(self, actor_id: int, sender: int) -> int:
        """Every seq up to this one was received from this sender (0: none, or forgotten)."""
        st = self._state.get((actor_id, sender))
        return st[0] if st is not None else 0

    def classify(self, actor_id: int, sender: int, seq: int) -> Arrival:
        """What message `seq` (>= 1) of this sender would be; changes nothing."""
        if seq < 1:
            raise ValueError(f"seq: must be >= 1, got {seq}")
        st = self._state.get((actor_id, sender))
        if st is None:
            return Arrival.NEW
        c, mask, restored = st
        if seq <= c:
            return Arrival.DUPLICATE
        if seq == c + 1:
            return Arrival.NEW
        if seq > c + self.max_ahead:
            return Arrival.GAP if restored else Arrival.AHEAD
        return Arrival.DUPLICATE if (mask >> (seq - c - 1)) & 1 else Arrival.GAP

    def accept(self, actor_id: int, sender: int, seq: int, resend_from: int = 0) -> int:
        """Record message `seq`, validated and stored (`classify` said NEW or GAP). `resend_from` (0: not said) is the
        oldest seq the sender may still resend: everything below it is given up. Returns the seqs skipped over, never
        received (given up by the actor)."""
        key = (actor_id, sender)
        st = self._state.get(key)
        skipped = 0
        if st is None or (st[2] and seq - st[0] > self.max_ahead):
            # first heard (or far past a restored entry): the window starts at what the actor may still resend
            base = seq - 1 if not resend_from or seq - resend_from >= self.max_ahead else resend_from - 1
            if st is None:
                st = self._state[key] = [base, 0, False]
                self._bound()
            else:
                st[0], st[1] = max(st[0], base), 0
            resend_from = 0
        st[2] = False
        self._state.move_to_end(key)
        c, mask = st[0], st[1]
        if resend_from and resend_from - 1 > c:  # the actor gave these up: skip them
            shift = resend_from - 1 - c
            skipped += shift - bin(mask & ((1 << shift) - 1)).count("1")
            mask >>= shift
            c = resend_from - 1
        if seq > c:
            mask |= 1 << (seq - c - 1)
        while mask & 1:  # contiguous + 1 arrived: move on
            mask >>= 1
            c += 1
        st[0], st[1] = c, mask
        return skipped

    def _bound(self) -> None:
        while len(self._state) > self.max_senders:
            self._state.popitem(last=False)
            self.forgotten += 1

    def to_list(self) -> list[list]:
        """[[actor_id, sender, contiguous, [seqs received beyond it]], ...], least recently heard first (snapshot)."""
        out = []
        for (a, s), (c, mask, _) in self._state.items():
            beyond, i = [], 0
            while mask >> i:
                if (mask >> i) & 1:
                    beyond.append(c + 1 + i)
                i += 1
            out.append([a, s, c, beyond])
        return out

    def load(self, rows: list) -> None:
        """Restore what `to_list` gave (or an older snapshot's [actor_id, sender, highest]); ValueError naming the row
        when it is not that. Restored senders take their next message wherever it lands past them."""
        for i, row in enumerate(rows):
            ok = isinstance(row, list) and len(row) in (3, 4) and all(type(x) is int and x >= 0 for x in row[:3])
            beyond = row[3] if ok and len(row) == 4 else []
            if not ok or not isinstance(beyond, list) or not all(type(x) is int and x > row[2] for x in beyond):
                raise ValueError(f"senders[{i}]: {row!r} is not [actor_id, sender, contiguous, [seqs beyond]]")
            a, s, c = row[:3]
            mask = 0
            for x in beyond:
                if x - c <= self.max_ahead:
                    mask |= 1 << (x - c - 1)
            old = self._state.get((a, s))
            if old is None or old[0] <= c:
                self._state[(a, s)] = [c, mask, True]
            self._state.move_to_end((a, s))
        self._bound()
