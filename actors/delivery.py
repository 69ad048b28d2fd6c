"""An actor's side of the delivery of episodes (docs/design.md, "Delivery of episodes"): what is held while no
replay server is reachable, what is put and not yet acknowledged, resends, and the replay server's flow control.

    delivery.ready_for_round(on_wait)   # True: a round may be collected now (False: stopped)
    delivery.deliver(episodes)          # put them (after what is held and what must be resent), or hold them
    delivery.stats_values()             # the figures the actor's Stats carry

Callbacks (Zenoh threads) only set flags and counters; every put happens on the actor's own thread.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
import zenoh

from actors.held import HeldEpisodes
from actors.unacked import UnackedEpisodes
from common.messages import (
    Ack,
    Episodes,
    MessageError,
    Stats,
    key_ack,
    key_alive,
    key_episodes,
    key_stats,
    new_sender_nonce,
)
from common.rejections import Rejections, guarded


class EpisodeDelivery:
    def __init__(self, session: zenoh.Session, run_id: str, actor_id: int, max_held_episodes: int,
                 ack_timeout_s: float, start_timeout_s: float, rejections: Rejections, stop: threading.Event,
                 say: Callable[[str], None]) -> None:
        self.run_id, self.actor_id = run_id, actor_id
        self.ack_timeout_s, self.start_timeout_s = ack_timeout_s, start_timeout_s
        self.stop, self._say = stop, say
        self._flow_open = threading.Event()  # cleared while the replay server asks actors to hold back
        self._flow_open.set()
        self._replay_alive = threading.Event()
        # Episodes collected while no replay server is alive wait here (actors/held.py) until one is back.
        self.held = HeldEpisodes(max_held_episodes)
        self.held_episodes_sent = 0  # episodes sent late, after being held
        # Acknowledged delivery: this process's sender nonce and its puts' numbers; what is put stays in `unacked`
        # (bounded with `held` by max_held_episodes) until the replay server's Ack covers it.
        self.sender = new_sender_nonce()
        self.seq = 0
        # seqs kept span fewer than max_held_episodes numbers: the replay server refuses a jump past what an actor
        # can have in flight (replay_server.dedup.max_seq_ahead)
        self.unacked = UnackedEpisodes(max_span=max(1, max_held_episodes))
        self.episodes_resent = 0
        self.messages_resent = 0
        self.acks_other = 0  # acks for another sender (a predecessor with this actor id)
        self._replay_losses = 0  # liveliness deletions of the replay server's token heard (callback thread)
        self._losses_seen = 0
        self._missing_since: float | None = None  # since when no replay server has been reachable (None: one is)
        self._paused_said = False
        self.flow_waits = 0
        self.env_steps = 0  # of the episodes put (held ones count when they are sent)
        self.episodes = 0
        self.success: deque = deque(maxlen=100)  # the last 100 episodes put
        self._pub = session.declare_publisher(
            key_episodes(run_id, actor_id), congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
        )
        rej = rejections
        self._subs = [
            session.declare_subscriber(key_stats(run_id, "replay"), guarded(self._on_replay_stats, rej, "replay_stats")),
            session.declare_subscriber(key_ack(run_id, actor_id), guarded(self._on_ack, rej, "ack")),
            session.liveliness().declare_subscriber(
                key_alive(run_id, "replay"), guarded(self._on_replay_alive, rej, "liveliness"), history=True
            ),
        ]

    # ------------------------------------------------------------------ callbacks
    def _on_replay_stats(self, sample: zenoh.Sample) -> None:
        allowed = Stats.decode(sample.payload.to_bytes()).values.get("insert_allowed", True)
        if type(allowed) is not bool:  # the string "false" is no permission to insert, nor a refusal
            raise MessageError(f"values: insert_allowed {allowed!r} is not a bool", reason="insert_allowed.type")
        if allowed:
            self._flow_open.set()
        else:
            self._flow_open.clear()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = Ack.decode(sample.payload.to_bytes())
        if ack.actor_id != self.actor_id:
            raise MessageError(f"actor_id: {ack.actor_id} on actor {self.actor_id}'s ack key", reason="actor_id.mismatch")
        if ack.sender != self.sender:
            self.acks_other += 1  # for a predecessor with this id: not ours to forget
            return
        self.unacked.ack(ack.seq, ack.got)

    def _on_replay_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._replay_alive.set()
        else:
            self._replay_losses += 1  # what was put before may be lost with the link: resend when one is back
            self._replay_alive.clear()
            self._flow_open.set()  # a gone server's hold-back is void; the next one says its own at once

    # ------------------------------------------------------------------ when a round may start
    def reachable(self) -> bool:
        """A replay server is alive (its liveliness token) and our episodes publisher matches its subscriber: an
        episode put now reaches it."""
        return self._replay_alive.is_set() and self._pub.matching_status.matching

    def ready_for_round(self, on_wait: Callable[[], None]) -> bool:
        """Wait until the next round may start: a replay server reachable (what is held sent first) and its rate
        limiter open, or none but room in the hold. False when stopped; TimeoutError after start_timeout_s
        without a replay server. `on_wait` runs while waiting (the actor's stats when due)."""
        while not self.stop.is_set():
            now = time.monotonic()
            if self.reachable():
                self._replay_back(now)
                if self._flow_open.is_set():
                    return True
                self.flow_waits += 1
                # Flow control: the replay server's stats message that re-opens inserts releases us (or its loss).
                while not self._flow_open.wait(0.1) and not self.stop.is_set() and self.reachable():
                    on_wait()
                continue
            self._replay_missing(now)
            if not self._hold_full():
                return True  # collect, and hold the round
            if not self._paused_said:
                self._paused_said = True
                self._say(f"holding {len(self.held)} episodes (--max-held-episodes): paused until a replay server "
                          "is back")
            on_wait()
            self.stop.wait(0.05)  # not the token's event: set while the publisher does not match yet, it would spin
        return False

    def _replay_missing(self, now: float) -> None:
        timeout = self.start_timeout_s
        if self._missing_since is None:
            self._missing_since = now
            self._say(f"no replay server alive for run {self.run_id!r}: holding what is collected (up to "
                      f"{self.held.capacity} episodes, then pausing; giving up after {timeout:g} s, --start-timeout-s)")
        if now - self._missing_since >= timeout:
            raise TimeoutError(
                f"actor {self.actor_id}: no replay server alive for run {self.run_id!r} for {timeout:g} s "
                f"(start_timeout_s); {len(self.held)} held episodes not sent"
            )

    def _hold_full(self) -> bool:
        """max_held_episodes bounds what is held and what is unacknowledged together."""
        return len(self.held) + len(self.unacked) >= self.held.capacity

    def _trim(self) -> None:
        """Within max_held_episodes: the oldest unacknowledged go first (they are older than anything held)."""
        while len(self.held) + len(self.unacked) > self.held.capacity and self.unacked.drop_oldest():
            pass

    def _replay_back(self, now: float) -> None:
        resend = self._missing_since is not None
        if resend:
            sending = f": sending {len(self.held)} held episodes" if len(self.held) else ""
            unacked = f", resending {len(self.unacked)} unacknowledged" if len(self.unacked) else ""
            self._say(f"a replay server is alive after {now - self._missing_since:.1f} s{sending}{unacked}")
            self._missing_since, self._paused_said = None, False
        self._catch_up(now, resend)

    # ------------------------------------------------------------------ puts
    def deliver(self, eps: Episodes) -> None:
        """Put `eps` (after what must be resent and what is held) when a replay server is reachable, else hold it."""
        if self.reachable():
            self._catch_up(time.monotonic())
            self._send(eps)
        else:
            self.held.add(eps)  # the oldest beyond max_held_episodes are dropped (and counted)
            self._trim()
            self._replay_missing(time.monotonic())  # the wait starts (and is said) with the first round held

    def _catch_up(self, now: float, resend: bool = False) -> None:
        """Before anything new: resend what is unacknowledged (after a loss of the replay server, or when its oldest
        has waited ack_timeout_s), then send what is held, oldest first."""
        losses = self._replay_losses
        if resend or losses != self._losses_seen or self.unacked.due(now, self.ack_timeout_s):
            self._losses_seen = losses
            self._resend_unacked(now)
        else:
            self._resend_unacked(now, gaps_only=True)  # what an ack showed missing (a loss liveliness missed)
        self._send_held()

    def _resend_unacked(self, now: float, gaps_only: bool = False) -> None:
        for u in self.unacked.take_gaps(now) if gaps_only else self.unacked.for_resend(now):
            if not self.reachable() or self.stop.is_set():
                break
            self._pub.put(u.payload)
            self.messages_resent += 1
            self.episodes_resent += u.n

    def _send_held(self) -> None:
        """What is held, oldest first, while the replay server stays reachable."""
        while self.held.oldest() is not None and self.reachable() and not self.stop.is_set():
            eps = self.held.pop_oldest()
            self._send(eps)
            self.held_episodes_sent += eps.n

    def _send(self, eps: Episodes) -> None:
        """Number the message, keep it until acknowledged, put it."""
        self.seq += 1
        keep = self.held.capacity > 0  # max_held_episodes 0: keep nothing, resend nothing
        if keep:
            self.unacked.make_room(self.seq)
        resend_from = self.unacked.resend_from(self.seq) if keep else self.seq  # the older ones are given up
        eps = dataclasses.replace(eps, sender=self.sender, seq=self.seq, resend_from=resend_from)
        payload = eps.encode()
        if keep:
            self.unacked.add(self.seq, eps.n, payload, time.monotonic())  # before the put: its ack cannot come first
            self._trim()
        self._pub.put(payload)
        self.env_steps += eps.n * eps.horizon
        self.episodes += eps.n
        self.success.extend(eps.success.tolist())

    # ------------------------------------------------------------------ figures, end
    def stats_values(self) -> dict:
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "success": float(np.mean(self.success)) if self.success else float("nan"),
            "flow_waits": self.flow_waits,
            "insert_allowed": self._flow_open.is_set(),
            "waiting_for_replay": self._missing_since is not None,
            "episodes_held": len(self.held),
            "episodes_dropped": self.held.dropped + self.unacked.dropped,
            "held_episodes_sent": self.held_episodes_sent,
            "sender": self.sender,
            "last_seq": self.seq,
            "acked_seq": self.unacked.acked_upto,
            "episodes_unacked": len(self.unacked),
            "episodes_resent": self.episodes_resent,
            "messages_resent": self.messages_resent,
            "acks_other": self.acks_other,
        }

    def close(self) -> None:
        for e in [*self._subs, self._pub]:
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 -- closing: the session may be gone already
                pass
