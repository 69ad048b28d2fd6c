"""Episodes an actor holds while no replay server is alive: a bounded queue, oldest first, dropping the oldest.

An episode put while no replay server subscribes is lost without a trace, so the actor keeps what it collects then
and sends it, oldest first, when a replay server is back (`actors.actor.ActorProcess.run`). The queue is bounded in
episodes (`ActorConfig.max_held_episodes`); an `Episodes` message that does not fit pushes out the oldest episodes
(sliced off the oldest message when only part of it has to go), and `dropped` counts them.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Iterator

from common.messages import Episodes


def _tail(eps: Episodes, keep: int) -> Episodes:
    """The last `keep` episodes of `eps` (all of its fields sliced alike)."""
    return dataclasses.replace(
        eps,
        obs=eps.obs[-keep:],
        achieved_goal=eps.achieved_goal[-keep:],
        desired_goal=eps.desired_goal[-keep:],
        actions=eps.actions[-keep:],
        success=eps.success[-keep:],
        ep_return=eps.ep_return[-keep:],
    )


class HeldEpisodes:
    """At most `capacity` episodes, in the order they were collected. Not thread-safe: the actor's loop alone uses it."""

    def __init__(self, capacity: int) -> None:
        if capacity < 0:
            raise ValueError(f"max_held_episodes: must be >= 0, got {capacity}")
        self.capacity = capacity
        self._queue: deque[Episodes] = deque()
        self.episodes = 0  # held now
        self.dropped = 0  # pushed out (or never taken in) because the queue was full

    def __len__(self) -> int:
        return self.episodes

    @property
    def full(self) -> bool:
        return self.episodes >= self.capacity

    def add(self, eps: Episodes) -> int:
        """Hold `eps`, dropping the oldest episodes beyond the capacity; returns how many were dropped."""
        self._queue.append(eps)
        self.episodes += eps.n
        over = self.episodes - self.capacity
        dropped = 0
        while over > 0:
            oldest = self._queue[0]
            if oldest.n <= over:
                self._queue.popleft()
                gone = oldest.n
            else:
                self._queue[0] = _tail(oldest, oldest.n - over)
                gone = over
            over -= gone
            dropped += gone
        self.episodes -= dropped
        self.dropped += dropped
        return dropped

    def __iter__(self) -> Iterator[Episodes]:
        """The held messages, oldest first (left in place)."""
        return iter(list(self._queue))

    def oldest(self) -> Episodes | None:
        return self._queue[0] if self._queue else None

    def pop_oldest(self) -> Episodes:
        eps = self._queue.popleft()
        self.episodes -= eps.n
        return eps
