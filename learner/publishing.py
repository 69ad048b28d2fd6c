"""How the learner's weights reach the actors: a broadcast on weights/ (congestion control BLOCK: a slow link holds
the publisher, it does not drop a version) and the newest encoded weights answering queries on weights/latest, for
actors that join between two broadcasts. Versions never go back within a run directory (VersionLease)."""

from __future__ import annotations

import zenoh

from common.messages import Weights, key_weights, key_weights_latest
from common.rejections import Rejections, guarded
from learner.checkpoints import VersionLease


class WeightsPublisher:
    def __init__(self, session: zenoh.Session, run_id: str, lease: VersionLease, rejections: Rejections) -> None:
        self.run_id = run_id
        self.lease = lease
        self._pub = session.declare_publisher(key_weights(run_id), congestion_control=zenoh.CongestionControl.BLOCK)
        self._latest: bytes | None = None
        # Declared before the learner's liveliness token: an actor that sees the learner alive finds it too.
        self._queryable = session.declare_queryable(key_weights_latest(run_id),
                                                    guarded(self._on_query, rejections, "weights_query"))

    def publish(self, weights: Weights) -> None:
        """Broadcast `weights` (its version reserved in the lease first) and keep it for weights/latest."""
        self.lease.reserve(weights.policy_version)
        payload = weights.encode()
        self._latest = payload  # one reference assignment: the queryable's thread reads it
        self._pub.put(payload)

    def _on_query(self, query: zenoh.Query) -> None:
        """Answer a query on weights/latest with the newest weights published (nothing before the first)."""
        payload = self._latest
        if payload is not None:
            query.reply(key_weights_latest(self.run_id), payload)

    def close(self) -> None:
        for e in (self._queryable, self._pub):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 -- closing: the session may be gone already
                pass
