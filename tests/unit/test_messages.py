from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common.messages import (
    SCHEMA_VERSION,
    Batches,
    BatchRequest,
    Control,
    Episodes,
    MessageError,
    ReplayStatus,
    Stats,
    Weights,
    key_alive,
    key_episodes,
    key_weights,
    pack_array,
)
from tests.conftest import make_episodes


def _weights(obs_dim=4, goal_dim=3, act_dim=2, hidden=8):
    rng = np.random.default_rng(0)
    dims = [obs_dim + goal_dim, hidden, hidden, act_dim]
    layers = [(rng.standard_normal((o, i)).astype(np.float32), rng.standard_normal(o).astype(np.float32)) for i, o in zip(dims[:-1], dims[1:], strict=False)]
    return Weights(7, layers, np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32), np.zeros(goal_dim, np.float32), np.ones(goal_dim, np.float32))


def test_episodes_round_trip():
    e = make_episodes(3, 5)
    d = Episodes.decode(e.encode())
    assert d.actor_id == e.actor_id and d.policy_version == 1 and d.n == 3 and d.horizon == 5
    for k in ("obs", "achieved_goal", "desired_goal", "actions", "success", "ep_return"):
        assert np.array_equal(getattr(d, k), getattr(e, k))


def test_decode_is_zero_copy():
    payload = make_episodes(2, 5).encode()
    d = Episodes.decode(payload)
    assert not d.obs.flags.owndata  # a view on the payload, not a copy


def test_weights_batches_stats_control_round_trip():
    w = _weights()
    d = Weights.decode(w.encode())
    assert d.policy_version == 7 and len(d.layers) == 3
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(d.layers, w.layers, strict=False))
    b = Batches(*(np.zeros((2, 4, k), np.float32) for k in (4, 3, 2)), np.zeros((2, 4), np.float32), np.zeros((2, 4, 4), np.float32), ReplayStatus(env_steps=5))
    db = Batches.decode(b.encode())
    assert db.rewards.shape == (2, 4) and db.status.env_steps == 5
    assert BatchRequest.decode(BatchRequest(256, 2).encode()) == BatchRequest(256, 2)
    assert Stats.decode(Stats("actor", "1", {"x": 1.5}).encode()).values == {"x": 1.5}
    assert Control.decode(Control("stop", "done").encode()).command == "stop"


def _tamper(payload: bytes, **changes) -> bytes:
    obj = msgpack.unpackb(payload, raw=False)
    for k, v in changes.items():
        if v is None:
            obj.pop(k)
        else:
            obj[k] = v
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda p: b"\xc1garbage", "not msgpack"),
        (lambda p: msgpack.packb([1, 2]), "not a map"),
        (lambda p: _tamper(p, v=SCHEMA_VERSION + 1), "schema version"),
        (lambda p: _tamper(p, type="weights"), "message type"),
        (lambda p: _tamper(p, actor_id="x"), "actor_id"),
        (lambda p: _tamper(p, obs=None), "obs"),
        (lambda p: _tamper(p, obs=pack_array(np.zeros((2, 5, 4), np.float32))), "obs: shape"),
        (lambda p: _tamper(p, actions=pack_array(np.zeros((2, 5, 2), np.float64))), "dtype"),
        (lambda p: _tamper(p, obs={"dtype": "<f4", "shape": [2, 6, 4], "data": b"\0" * 7}), "bytes for shape"),
        (lambda p: _tamper(p, obs={"dtype": "O", "shape": [1], "data": b"\0" * 8}), "not allowed"),
        (lambda p: _tamper(p, obs=pack_array(np.full((2, 6, 4), np.nan, np.float32))), "non-finite"),
        (lambda p: _tamper(p, desired_goal=pack_array(np.zeros((2, 5, 9), np.float32))), "goal dims"),
    ],
)
def test_malformed_episodes_rejected_with_reason(mutate, reason):
    payload = make_episodes(2, 5).encode()
    with pytest.raises(MessageError, match=reason):
        Episodes.decode(mutate(payload))


def test_size_limit():
    payload = make_episodes(2, 5).encode()
    with pytest.raises(MessageError, match="exceeds the limit"):
        Episodes.decode(payload, max_bytes=100)


def test_weights_validation():
    w = _weights()
    p = w.encode()
    bad = _tamper(p, layers=[])
    with pytest.raises(MessageError, match="layers: empty"):
        Weights.decode(bad)
    obj = msgpack.unpackb(p, raw=False)
    obj["layers"][1][0] = pack_array(np.zeros((8, 5), np.float32))
    with pytest.raises(MessageError, match="do not chain"):
        Weights.decode(msgpack.packb(obj, use_bin_type=True))
    with pytest.raises(MessageError, match="input size"):
        Weights.decode(_tamper(p, obs_mean=pack_array(np.zeros(9, np.float32)), obs_std=pack_array(np.ones(9, np.float32))))


def test_request_and_control_validation():
    with pytest.raises(MessageError, match="batch_size"):
        BatchRequest.decode(BatchRequest(0, 1).encode())
    with pytest.raises(MessageError, match="command"):
        Control.decode(Control("explode").encode())


def test_keys_are_namespaced_by_run_id():
    assert key_episodes("r1") == "coop/r1/episodes"
    assert key_weights("r2") == "coop/r2/weights"
    assert key_alive("r1", "actor", 3) == "coop/r1/alive/actor/3"
    for bad in ("", "a/b", "x*"):
        with pytest.raises(ValueError, match="run_id"):
            key_episodes(bad)
