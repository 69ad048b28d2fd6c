"""The replay server's Zenoh front end: episodes in (subscriber), batches out (queryable), flow and stats out.

Call loop: each actor puts `Episodes` on its own `key_episodes` (the server hears them all, `key_episodes_all`, and
rejects a message whose actor id is not its key's, ``episodes.key.mismatch``; each numbered one stored is
acknowledged with an `Ack` on `key_ack(run, actor_id)`, docs/design.md "Delivery of episodes"); the learner sends
`BatchRequest` queries to `key_sample` and gets `Batches` replies (or a 'wait' error when the rate limiter holds
sampling back); every `stats_every_s`, and at once whenever insert permission flips, the server puts its `Stats`
(with `insert_allowed`) on `key_stats(run, 'replay')`.
It follows the learner's policy version (the header of each `Weights` broadcast, and the learner's stats): the
reference of each episode's policy lag (`common.policy_lag`) and the bound on the versions episodes may claim.
"""

from __future__ import annotations

import queue
import threading
import time

import zenoh

from common.messages import (
    Ack,
    BatchRequest,
    Control,
    MessageError,
    Stats,
    Weights,
    key_ack,
    key_alive,
    key_alive_all,
    key_control,
    key_episodes_all,
    key_sample,
    key_stats,
    key_weights,
)
from common.rejections import guarded
from common.transport import via_shared_memory
from common.validation import actor_ident, check_incarnation, reported_version
from replay_server.service import ReplayService

SAMPLE_WAIT_S = 0.5  # longest a query waits for the rate limiter before a 'wait' reply; learner get timeouts exceed it


class ReplayServer:
    def __init__(self, session: zenoh.Session, run_id: str, service: ReplayService, stats_every_s: float = 1.0) -> None:
        self.session = session
        self.run_id = run_id
        self.service = service
        self.stats_every_s = stats_every_s
        self.stop_event = threading.Event()
        self.rejections = service.rejections
        self.episode_messages = 0  # heard (on arrival, before the insert); stats carry the service's, counted with it
        self.episodes_via_shm = 0  # of those, how many arrived in Zenoh shared memory
        cfg = service.cfg
        # Bounded work per request: the run's learner asks for at most this; bigger requests are refused unserved.
        self.max_batch = cfg.max_batch_size or 65536
        self.max_batches = cfg.max_batches_per_request or cfg.batches_per_reply
        self._queries: queue.Queue = queue.Queue(maxsize=cfg.max_pending_requests or 16)
        self._stats_pub = session.declare_publisher(key_stats(run_id, "replay"), congestion_control=zenoh.CongestionControl.BLOCK)
        service._on_flow_change = lambda allowed: self.publish_stats()
        self.acks_sent = 0
        service.on_ack = self._put_ack
        # Every callback is guarded: a message that breaks one is counted, never raised into Zenoh's thread.
        self._sub = session.declare_subscriber(key_episodes_all(run_id), guarded(self._on_episodes, self.rejections, "episodes"))
        self._queryable = session.declare_queryable(key_sample(run_id), guarded(self._on_query, self.rejections, "batch_request"))
        self._control = session.declare_subscriber(key_control(run_id), guarded(self._on_control, self.rejections, "control"))
        # The learner's stats tell its newest policy version, the bound on the versions episodes may claim.
        self._learner = session.declare_subscriber(
            key_stats(run_id, "learner"), guarded(self._on_learner_stats, self.rejections, "learner_stats")
        )
        # ... and each weights broadcast tells it at once (only the header is read: the layers are the actors').
        self._weights = session.declare_subscriber(key_weights(run_id), guarded(self._on_weights, self.rejections, "weights"))
        # An actor's token gone (it exited or its link died): its id may speak with a new sender (its successor).
        self._actors = session.liveliness().declare_subscriber(
            key_alive_all(run_id, "actor"), guarded(self._on_actor_alive, self.rejections, "liveliness")
        )
        self._token = session.liveliness().declare_token(key_alive(run_id, "replay"))
        self._worker = threading.Thread(target=self._serve_queries, name="replay-sample", daemon=True)
        self._worker.start()

    def _on_episodes(self, sample: zenoh.Sample) -> None:
        self.episode_messages += 1
        if via_shared_memory(sample.payload):
            self.episodes_via_shm += 1
        # The key's id first: a key that is no actor's is rejected before the payload is decoded (``episodes.ident.range``).
        key_actor = actor_ident(str(sample.key_expr))
        self.service.insert_payload(sample.payload.to_bytes(), key_actor=key_actor)

    def _on_actor_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            actor_ident(key)  # a token that is no actor's is counted as rejected when it comes (as the learner does)
        else:
            try:
                ident = actor_ident(key)
            except MessageError:
                return  # no actor's id, counted when it came: it releases nothing
            self.service.release_actor(ident)

    def _put_ack(self, ack: Ack) -> None:
        """One ack per numbered message received, from the subscriber's thread: an actor puts one message per round
        (a few a second at most), so acks are not coalesced."""
        self.session.put(key_ack(self.run_id, ack.actor_id), ack.encode())
        self.acks_sent += 1

    @property
    def bad_requests(self) -> int:
        return self.rejections.count("batch_request.")

    def _on_control(self, sample: zenoh.Sample) -> None:
        if Control.decode(sample.payload.to_bytes()).command == "stop":
            self.stop_event.set()

    def _on_learner_stats(self, sample: zenoh.Sample) -> None:
        values = Stats.decode(sample.payload.to_bytes()).values
        self.service.note_learner_version(reported_version(values, self.service.learner_version))

    def _on_weights(self, sample: zenoh.Sample) -> None:
        incarnation, version = Weights.peek_order(sample.payload.to_bytes())
        check_incarnation(incarnation)  # a far-future incarnation would take over the lag reference for good
        if self.service.note_learner_incarnation(incarnation):
            self.service.note_learner_version(version)  # a new learner (restarted): its versions count afresh
        else:
            self.service.note_learner_version(reported_version({"policy_version": version}, self.service.learner_version))

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._queries.put_nowait(query)
        except queue.Full:  # more requests in flight than the learner ever keeps: refuse, unserved
            try:
                self.rejections.reject("batch_request", "busy", f"more than {self._queries.maxsize} requests pending")
                query.reply_err("busy")
            finally:
                query.drop()

    def _serve_queries(self) -> None:
        answer = guarded(self._answer, self.rejections, "batch_request")
        drop = guarded(lambda q: q.drop(), self.rejections, "batch_request")
        while not self.stop_event.is_set():
            try:
                query = self._queries.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                answer(query)
            finally:
                drop(query)

    def _answer(self, query: zenoh.Query) -> None:
        try:
            req = BatchRequest.decode(
                query.payload.to_bytes() if query.payload is not None else b"", self.max_batch, self.max_batches
            )
        except MessageError as e:
            self.rejections.error("batch_request", e)
            query.reply_err(f"bad request: {e}")
            return
        batches = self.service.sample(req.batch_size, req.n_batches, timeout=SAMPLE_WAIT_S, norm_rows=req.norm_rows,
                                      n_step=req.n_step, gamma=req.gamma)
        if batches is None:
            query.reply_err("wait")
        else:
            query.reply(query.key_expr, batches.encode())

    def publish_stats(self) -> None:
        values = self.service.stats_values()
        values["bad_requests"] = self.bad_requests
        values["episodes_via_shm"] = self.episodes_via_shm
        values["acks_sent"] = self.acks_sent
        self._stats_pub.put(Stats("replay", "0", values).encode())

    def run(self, external_stop: threading.Event | None = None) -> None:
        """Publish stats until stopped (by a Control 'stop', `external_stop`, or `close`)."""
        next_stats = 0.0
        while not self.stop_event.is_set() and not (external_stop is not None and external_stop.is_set()):
            now = time.monotonic()
            if now >= next_stats:
                self.publish_stats()
                next_stats = now + self.stats_every_s
            self.stop_event.wait(0.1)

    def close(self) -> None:
        self.stop_event.set()
        self.service.on_ack = None
        self.service.close()
        self._worker.join(timeout=2.0)
        for entity in (self._sub, self._queryable, self._control, self._learner, self._weights, self._actors,
                       self._token, self._stats_pub):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - already gone when the session closed first
                pass
