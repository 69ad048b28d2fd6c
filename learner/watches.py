"""What the learner watches on the wire besides its batches: the actors' liveliness tokens (how many are alive) and
the replay server's (how long none has been, whether one came back), and what it says while it waits for one."""

from __future__ import annotations

import threading
import time

import zenoh

from common.messages import key_alive, key_alive_all
from common.rejections import Rejections, guarded
from common.validation import actor_ident


class ActorsAlive:
    """Counts actors' liveliness tokens (the callback never raises: a bad sample is counted in `rejections`)."""

    def __init__(self, session: zenoh.Session, run_id: str, rejections: Rejections | None = None) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self.rejections = rejections or Rejections("learner")
        on = guarded(self._on, self.rejections, "liveliness")
        self._sub = session.liveliness().declare_subscriber(key_alive_all(run_id, "actor"), on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            actor_ident(key)  # a token that is no actor's is counted as rejected, not as an actor
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(str(sample.key_expr))

    @property
    def count(self) -> int:
        with self._lock:
            return len(self._alive)

    def close(self) -> None:
        self._sub.undeclare()


class ReplayTimeout(TimeoutError):
    """No replay server alive for LearnerConfig.replay_wait_s."""


class ReplayWatch:
    """Follows the replay server's liveliness token: how long none has been alive, and whether one came back after
    being lost (a restarted replay server counts its env steps from its snapshot, not from where the last one was).
    `check` says so while the learner waits (at once, every 10 s, and when one is back) and raises ReplayTimeout
    after `wait_s` (LearnerConfig.replay_wait_s; 0: wait for ever)."""

    def __init__(self, session: zenoh.Session, run_id: str, wait_s: float = 0.0, say=print) -> None:
        self.run_id, self.wait_s, self._say = run_id, wait_s, say
        self._waiting_since: float | None = None  # when the learner began waiting for a replay server (None: not)
        self._next_notice = 10.0  # seconds without a replay server at which the next waiting line is printed
        self._lock = threading.Lock()
        self.alive = False
        self.lost_since = time.monotonic()  # none seen yet: waiting since start-up
        self.returned = False  # alive again after a loss; the learner clears it when it has seen the new counts
        self._was_lost = False
        self._sub = session.liveliness().declare_subscriber(key_alive(run_id, "replay"), self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive = True
                self.returned = self._was_lost
            else:
                self.alive, self._was_lost, self.lost_since = False, True, time.monotonic()

    def missing_for(self, now: float) -> float:
        """Seconds without a replay server alive (0 while one is)."""
        with self._lock:
            return 0.0 if self.alive else now - self.lost_since

    @property
    def was_lost(self) -> bool:
        """Whether a replay server was alive once and then went away (else none has been seen yet)."""
        with self._lock:
            return self._was_lost

    def close(self) -> None:
        self._sub.undeclare()

    def check(self, now: float) -> None:
        """A visible line when the learner starts waiting for a replay server, every 10 s while it waits and when one
        is back; ReplayTimeout after wait_s without one."""
        missing = self.missing_for(now)
        if missing <= 0:
            if self._waiting_since is not None:
                self._say(f"[learner] a replay server is alive again after {now - self._waiting_since:.1f} s of "
                          "waiting: training goes on")
                self._waiting_since = None
            self._next_notice = 10.0
            return
        limit = f"up to {self.wait_s:g} s" if self.wait_s > 0 else "for ever"
        if self._waiting_since is None:
            self._waiting_since = now - missing
            why = "the replay server is gone" if self.was_lost else "no replay server alive yet"
            self._say(f"[learner] waiting for a replay server of run {self.run_id!r}: {why} (waiting {limit}, "
                      "--replay-wait-s)")
        if self.wait_s > 0 and missing >= self.wait_s:
            raise ReplayTimeout(f"replay_wait_s: no replay server alive for run {self.run_id!r} for {self.wait_s:g} s "
                                "(start `coop replay` with the same --run-id where this learner reaches it, or raise "
                                "--replay-wait-s)")
        if missing >= self._next_notice:
            self._say(f"[learner] waiting for a replay server: none alive for {missing:.0f} s (waiting {limit}, "
                      "--replay-wait-s)")
            self._next_notice += 10.0

    def waiting_for(self, now: float) -> tuple[str, float]:
        """What the learner waits for ('replay', or '' when nothing) and for how many seconds."""
        missing = self.missing_for(now)
        return ("replay", missing) if missing > 0 else ("", 0.0)
