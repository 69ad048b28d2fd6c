from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import zenoh

from actors.actor import WeightsSlot
from common.messages import Weights


def _sample(w: Weights | bytes):
    payload = w if isinstance(w, bytes) else w.encode()
    return SimpleNamespace(payload=zenoh.ZBytes(payload))  # a real payload, not in shared memory


def _weights(version: int, in_dim: int = 5, out_dim: int = 2) -> Weights:
    layers = [(np.zeros((4, in_dim), np.float32), np.zeros(4, np.float32)), (np.zeros((out_dim, 4), np.float32), np.zeros(out_dim, np.float32))]
    return Weights(version, layers, np.zeros(3, np.float32), np.ones(3, np.float32), np.zeros(in_dim - 3, np.float32), np.ones(in_dim - 3, np.float32))


def test_keeps_the_newest_and_rejects_bad_or_foreign_weights():
    slot = WeightsSlot(in_dim=5, out_dim=2)
    slot.on_sample(_sample(_weights(3)))
    slot.on_sample(_sample(_weights(2)))  # older, arrives late: ignored
    assert slot.latest.policy_version == 3
    slot.on_sample(_sample(b"garbage"))
    slot.on_sample(_sample(_weights(9, in_dim=6)))  # another env's policy
    slot.on_sample(_sample(_weights(9, out_dim=3)))
    assert slot.latest.policy_version == 3 and slot.rejected == 3
    slot.on_sample(_sample(_weights(4)))
    assert slot.latest.policy_version == 4
