"""Each actor's share of the replay server: a token bucket per actor id, and what it may still land while the
samples-per-insert limiter is closed.

Actors are asked to hold back (`insert_allowed` false in the replay server's stats) when they run ahead of the
learner, but that is a request: a holder of an actor's credentials may send flat out. So the replay server decides
for itself (`ActorShare.admit`, called after a message was validated and before it is stored):

- **Token bucket** (per actor id, in env steps): `rate` env steps a second, up to `capacity` saved up. Generous for an
  honest actor at full speed (the default is several times what one actor process steps) and for what it sends at
  once after a replay server came back (its held episodes); a flood beyond it is refused (``rate.actor``).
- **The limiter at the server**: while the limiter says no more inserts, an actor may still land what it had in
  flight when the limiter closed -- up to `round_episodes` (two rounds) per closed spell, and once, when first heard
  (or heard again after its liveliness token went away), up to `fresh_episodes` (what it held while no replay server
  was reachable). More is refused (``flow.closed``) and, being unacknowledged, resent by an honest actor once the
  limiter opens. So inserts follow the learner's samples, and fake episodes cannot spend the run's env-step budget
  (the learner counts the replay server's inserted transitions) faster than the learner trains.

A refused message changes nothing here (no tokens, no credit taken). Actor ids are unauthenticated: a flood that
rotates ids gets a bucket per id (bounded by `max_actors`, least recently heard forgotten); the limiter still ties
the total to the learner's pace. Not thread-safe: the replay service calls it under its insert lock. Pure apart from
the clock, which is passed in.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

MAX_ACTORS = 10_000  # actor ids tracked at most (as the dedup table's senders)


@dataclass
class TokenBucket:
    """`rate` tokens a second, at most `capacity` kept; starts full."""

    rate: float
    capacity: float
    tokens: float = -1.0
    stamp: float | None = None

    def __post_init__(self) -> None:
        if self.rate < 0 or self.capacity < 0:
            raise ValueError(f"TokenBucket: rate and capacity must be >= 0, got {self.rate}, {self.capacity}")
        if self.tokens < 0:
            self.tokens = self.capacity

    def _refill(self, now: float) -> None:
        if self.stamp is not None and now > self.stamp:
            self.tokens = min(self.capacity, self.tokens + (now - self.stamp) * self.rate)
        self.stamp = now if self.stamp is None else max(self.stamp, now)

    def can_take(self, n: float, now: float) -> bool:
        self._refill(now)
        return n <= self.tokens

    def take(self, n: float, now: float) -> bool:
        """Take `n` tokens if there are that many; False (nothing taken) if not."""
        if not self.can_take(n, now):
            return False
        self.tokens -= n
        return True


class Refused(Exception):
    """`ActorShare.admit` said no: `reason` (``rate.actor`` or ``flow.closed``) and a text naming the bound."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason


@dataclass
class _Actor:
    bucket: TokenBucket | None
    spell: int = -1  # the closed spell its credit was last topped up in
    credit: int = 0  # episodes it may still land while the limiter is closed
    admitted: int = 0  # episodes admitted (stats, tests)
    refused: int = 0  # messages refused


class ActorShare:
    """Per actor id: a token bucket of `rate` env steps/s and `capacity` env steps (rate 0: none), and the episodes
    it may land while the limiter is closed (`round_episodes` per closed spell, `fresh_episodes` once)."""

    def __init__(
        self,
        rate: float,
        capacity: float,
        round_episodes: int,
        fresh_episodes: int,
        max_actors: int = MAX_ACTORS,
    ) -> None:
        if round_episodes < 1 or fresh_episodes < 0 or max_actors < 1:
            raise ValueError(
                f"ActorShare: round_episodes >= 1, fresh_episodes >= 0, max_actors >= 1; got {round_episodes}, "
                f"{fresh_episodes}, {max_actors}"
            )
        self.rate, self.capacity = float(rate), float(capacity)
        self.round_episodes, self.fresh_episodes = int(round_episodes), int(fresh_episodes)
        self.max_actors = max_actors
        self._actors: OrderedDict[int, _Actor] = OrderedDict()

    def _actor(self, actor_id: int) -> _Actor:
        a = self._actors.get(actor_id)
        if a is None:
            bucket = TokenBucket(self.rate, self.capacity) if self.rate > 0 else None
            a = _Actor(bucket, credit=self.fresh_episodes)
            self._actors[actor_id] = a
            while len(self._actors) > self.max_actors:
                self._actors.popitem(last=False)
        else:
            self._actors.move_to_end(actor_id)
        return a

    def admit(self, actor_id: int, episodes: int, env_steps: int, limiter_open: bool, spell: int, now: float) -> None:
        """Take `episodes` (`env_steps` transitions) of actor `actor_id` into its share, or raise `Refused` (nothing
        taken). `limiter_open`: the samples-per-insert limiter allows inserts now; `spell`: a number that changes
        each time it closes."""
        a = self._actor(actor_id)
        credit = a.credit
        if not limiter_open:
            if a.spell != spell:
                credit = max(credit, self.round_episodes)
            if episodes > credit:
                a.refused += 1
                raise Refused(
                    "flow.closed",
                    f"actor {actor_id}: {episodes} episodes while the samples-per-insert limiter is closed, beyond the "
                    f"{credit} it may still land (what it had in flight when the limiter closed); resend once it opens",
                )
        if a.bucket is not None and not a.bucket.can_take(env_steps, now):
            a.refused += 1
            raise Refused(
                "rate.actor",
                f"actor {actor_id}: {env_steps} env steps beyond its share ({self.rate:g} env steps/s, "
                f"{self.capacity:g} at once; {a.bucket.tokens:.0f} left)",
            )
        if a.bucket is not None:
            a.bucket.take(env_steps, now)
        if not limiter_open:
            a.spell, a.credit = spell, credit - episodes
        a.admitted += episodes

    def release(self, actor_id: int) -> None:
        """Actor `actor_id`'s liveliness token went away: when it is back, it may land what it held meanwhile (its
        bucket stays: toggling a token refills nothing)."""
        a = self._actors.get(actor_id)
        if a is not None:
            a.credit = max(a.credit, self.fresh_episodes)

    def admitted(self, actor_id: int) -> int:
        a = self._actors.get(actor_id)
        return 0 if a is None else a.admitted

    def refused(self, actor_id: int) -> int:
        a = self._actors.get(actor_id)
        return 0 if a is None else a.refused

    def __len__(self) -> int:
        return len(self._actors)
