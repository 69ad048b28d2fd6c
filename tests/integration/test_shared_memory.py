"""Zenoh shared memory between two real processes on one host: on by default (ZenohConfig.shared_memory), off on
request, and the same weights arrive either way."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from actors.actor import WeightsSlot
from common.config import ZenohConfig
from common.messages import Weights, key_weights
from common.transport import free_tcp_port, open_session, zenoh_config
from tests.conftest import wait_until

RUN = "shmtest"


def _weights(version: int) -> Weights:
    rng = np.random.default_rng(0)  # the same layers in every message: the receiver checks them
    dims = [28, 256, 256, 256, 4]  # a 3x256 FetchPush actor: ~0.5 MB, far above Zenoh's 3 KB threshold
    layers = [
        (rng.standard_normal((o, i)).astype(np.float32), np.zeros(o, np.float32))
        for i, o in zip(dims[:-1], dims[1:], strict=True)
    ]
    return Weights(version, layers, np.zeros(25, np.float32), np.ones(25, np.float32), np.zeros(3, np.float32),
                   np.ones(3, np.float32))


def _publisher(endpoint: str, shared_memory: bool, done) -> None:
    """Child process: publish Weights with increasing versions until told to stop."""
    with open_session(ZenohConfig(mode="peer", connect=[endpoint], shared_memory=shared_memory)) as session:
        pub = session.declare_publisher(key_weights(RUN))
        version = 0
        while not done.is_set() and version < 6000:
            version += 1
            pub.put(_weights(version).encode())
            done.wait(0.02)
        pub.undeclare()


def test_config_sets_zenoh_shared_memory():
    assert zenoh_config(ZenohConfig()).get_json("transport/shared_memory/enabled") == "true"
    assert zenoh_config(ZenohConfig(shared_memory=False)).get_json("transport/shared_memory/enabled") == "false"


@pytest.mark.parametrize("shared_memory", [True, False])
def test_weights_cross_processes_in_shared_memory_only_when_enabled(shared_memory):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    ctx = mp.get_context("spawn")
    done = ctx.Event()
    with open_session(ZenohConfig(mode="peer", listen=[endpoint], shared_memory=shared_memory)) as hub:
        slot = WeightsSlot(28, 4)
        via_shm: list[bool] = []  # per message, in arrival order: did it come in shared memory?

        def on_sample(sample) -> None:
            before = slot.via_shm
            slot.on_sample(sample)
            via_shm.append(slot.via_shm > before)

        sub = hub.declare_subscriber(key_weights(RUN), on_sample)
        child = ctx.Process(target=_publisher, args=(endpoint, shared_memory, done), daemon=True)
        child.start()
        try:
            if shared_memory:
                wait_until(lambda: sum(via_shm) >= 10, timeout=90, what="10 weights messages in shared memory")
            else:
                wait_until(lambda: slot.received >= 10, timeout=90, what="10 weights messages from the child process")
        finally:
            done.set()
            child.join(30)
            sub.undeclare()
        assert slot.rejected == 0
        want = _weights(0)
        got = slot.latest
        assert got is not None
        for (w, b), (w0, b0) in zip(got.layers, want.layers, strict=True):
            np.testing.assert_array_equal(w, w0)
            np.testing.assert_array_equal(b, b0)
        if shared_memory:
            # Ten came in shared memory (the wait above). The first message goes over the socket while the segment
            # is set up (lazy mode), and under a loaded suite one more did (9 of 11 in shared memory, CI on
            # 2026-12-24), so the check is that the socket carried the few, not that it carried exactly one.
            assert sum(via_shm) > 2 * via_shm.count(False), via_shm
        else:
            assert slot.via_shm == 0 and not any(via_shm)
