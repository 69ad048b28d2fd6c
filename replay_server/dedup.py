"""Deduplication of acknowledged episode messages: per sender, the highest seq the replay server received.

An actor numbers its puts (`Episodes.sender`, `Episodes.seq`: 1, 2, 3, ... per actor process) and resends what the
replay server has not acknowledged (`actors.unacked`), so a message may arrive twice: once before a cut that lost
its ack, once resent. Zenoh delivers one session's puts in order over one link, so what a cut loses is a suffix of
what was put: the highest seq received per sender tells a duplicate (seq <= highest) from a new message. A gap
(seq > highest + 1: messages the actor dropped from its bounded queue, or a new replay server that never heard the
first ones) is inserted and counted. Known limit: a message resent *after* a later one arrived (a loss that was not a
suffix) is taken for a duplicate.

The table is bounded: the least recently heard senders beyond `max_senders` are forgotten (a forgotten sender's
resent message is inserted again). Not thread-safe: the replay service calls it under its lock.
"""

from __future__ import annotations

from collections import OrderedDict
from enum import Enum

MAX_SENDERS = 10_000


class Arrival(Enum):
    NEW = "new"  # seq == highest + 1, or the first message heard from this sender
    GAP = "gap"  # seq > highest + 1: some messages before it never arrived
    DUPLICATE = "duplicate"  # seq <= highest: received before


class SenderTable:
    """(actor_id, sender) -> highest seq received, least recently heard first."""

    def __init__(self, max_senders: int = MAX_SENDERS) -> None:
        if max_senders < 1:
            raise ValueError(f"max_senders: must be >= 1, got {max_senders}")
        self.max_senders = max_senders
        self._highest: OrderedDict[tuple[int, int], int] = OrderedDict()
        self.forgotten = 0  # senders pushed out by the bound

    def __len__(self) -> int:
        return len(self._highest)

    def highest(self, actor_id: int, sender: int) -> int:
        """The highest seq received from this sender (0: none, or forgotten)."""
        return self._highest.get((actor_id, sender), 0)

    def arrive(self, actor_id: int, sender: int, seq: int) -> Arrival:
        """Record message `seq` of this sender (seq >= 1) and say what it was. A duplicate leaves the table as it was
        (but makes its sender the most recently heard)."""
        if seq < 1:
            raise ValueError(f"seq: must be >= 1, got {seq}")
        key = (actor_id, sender)
        prev = self._highest.get(key)
        if prev is not None:
            self._highest.move_to_end(key)
            if seq <= prev:
                return Arrival.DUPLICATE
        self._highest[key] = seq
        if prev is None:
            while len(self._highest) > self.max_senders:
                self._highest.popitem(last=False)
                self.forgotten += 1
            return Arrival.NEW  # the first heard: a fresh sender starts at 1, a resend to a new server anywhere
        return Arrival.NEW if seq == prev + 1 else Arrival.GAP

    def to_list(self) -> list[list[int]]:
        """[[actor_id, sender, highest], ...], least recently heard first (for a snapshot)."""
        return [[a, s, h] for (a, s), h in self._highest.items()]

    def load(self, rows: list) -> None:
        """Restore what `to_list` gave; ValueError naming the row when one is not three non-negative ints."""
        for i, row in enumerate(rows):
            if (not isinstance(row, list) or len(row) != 3
                    or not all(type(x) is int and x >= 0 for x in row)):
                raise ValueError(f"senders[{i}]: {row!r} is not [actor_id, sender, highest]")
            a, s, h = row
            self._highest[(a, s)] = max(h, self._highest.get((a, s), 0))
            self._highest.move_to_end((a, s))
        while len(self._highest) > self.max_senders:
            self._highest.popitem(last=False)
            self.forgotten += 1
