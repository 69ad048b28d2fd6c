from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common.messages import (
    MAX_SENDER,
    SCHEMA_VERSION,
    Ack,
    Batches,
    BatchRequest,
    Control,
    Episodes,
    MessageError,
    ReplayStatus,
    Stats,
    Weights,
    incarnation_started_s,
    key_ack,
    key_alive,
    key_episodes,
    key_episodes_all,
    key_weights,
    key_weights_latest,
    new_incarnation,
    new_sender_nonce,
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
    assert key_episodes("r1", 3) == "coop/r1/episodes/3"
    assert key_episodes_all("r1") == "coop/r1/episodes/*"
    assert key_weights("r2") == "coop/r2/weights"
    assert key_alive("r1", "actor", 3) == "coop/r1/alive/actor/3"
    assert key_ack("r1", 3) == "coop/r1/ack/3"
    for bad in ("", "a/b", "x*"):
        with pytest.raises(ValueError, match="run_id"):
            key_episodes(bad, 0)


# ------------------------------------------------------------------------------- nothing but MessageError escapes
@pytest.mark.parametrize(
    "array, reason",
    [
        ({"dtype": ["<f4"], "shape": [2, 6, 4], "data": b""}, "obs.dtype"),  # a list as dtype (was a TypeError)
        ({"dtype": "<f4", "shape": [0, 2**62, 2**62], "data": b""}, "obs.shape"),  # numpy cannot build it
        ({"dtype": "<f4", "shape": [1] * 40, "data": b"\0" * 4}, "obs.shape"),  # more dims than numpy allows
        ({"dtype": "<f4", "shape": [True, 6, 4], "data": b"\0" * 96}, "obs.shape"),  # a bool is no dimension
        ({"dtype": "<f4", "shape": "2x6x4", "data": b""}, "obs.shape"),
        ({"dtype": "<f4", "shape": [2, 6, 4], "data": "text"}, "obs.malformed"),
        ([1, 2, 3], "obs.malformed"),
    ],
)
def test_arrays_numpy_cannot_build_are_message_errors(array, reason):
    payload = _tamper(make_episodes(2, 5).encode(), obs=array)
    with pytest.raises(MessageError) as info:
        Episodes.decode(payload)
    assert info.value.reason == reason


def test_decoders_wrap_unexpected_errors():
    for decode in (Episodes.decode, Weights.decode, Batches.decode, BatchRequest.decode, Stats.decode, Control.decode,
                   Ack.decode):
        for payload in (None, 12, b"", b"\x93\x01\x02", msgpack.packb({"v": 1.0, "type": "x"})):
            with pytest.raises(MessageError):
                decode(payload)


def test_sane_ids_and_versions():
    p = make_episodes(1, 3).encode()
    for field, value in (("actor_id", -1), ("actor_id", 2**20), ("policy_version", -5), ("policy_version", 2**62)):
        with pytest.raises(MessageError, match=field) as info:
            Episodes.decode(_tamper(p, **{field: value}))
        assert info.value.reason == f"{field}.range"
    with pytest.raises(MessageError, match="policy_version"):
        Weights.decode(_tamper(_weights().encode(), policy_version=2**62))


@pytest.mark.parametrize(
    "changes, reason",
    [
        ({"obs_std": pack_array(np.zeros(4, np.float32))}, "obs_std.range"),
        ({"goal_std": pack_array(-np.ones(3, np.float32))}, "goal_std.range"),
        ({"clip_obs": float("inf")}, "clip_obs.range"),
        ({"clip_range": 0.0}, "clip_range.range"),
        ({"max_action": -1.0}, "max_action.range"),
        ({"max_action": True}, "max_action.type"),
    ],
)
def test_weights_normaliser_and_clips_must_be_positive_and_finite(changes, reason):
    with pytest.raises(MessageError) as info:
        Weights.decode(_tamper(_weights().encode(), **changes))
    assert info.value.reason == reason


def test_weights_values_are_bounded():
    w = _weights()
    w.layers[1] = (np.full_like(w.layers[1][0], 1e30), w.layers[1][1])
    with pytest.raises(MessageError, match=r"layers\[1\]: values beyond"):
        Weights.decode(w.encode())


def test_replay_status_is_type_checked():
    good = ReplayStatus(env_steps=3, insert_allowed=False).to_dict()
    assert ReplayStatus.from_dict(good) == ReplayStatus(env_steps=3, insert_allowed=False)
    for key, bad in (("insert_allowed", "false"), ("insert_allowed", 0), ("env_steps", 1.5), ("size", -1),
                     ("rejected", True), ("train_success", "0.5"), ("samples", None)):
        with pytest.raises(MessageError, match=key):
            ReplayStatus.from_dict({**good, key: bad})


def test_stats_values_are_flat_scalars():
    ok = Stats("replay", "0", {"insert_allowed": False, "x": 1, "y": 2.5, "s": "text", "n": None})
    assert Stats.decode(ok.encode()).values == ok.values
    for values in ({"x": [1, 2]}, {"x": {"a": 1}}, {"x": b"bytes"}, {"x": "a" * 5000}, {f"k{i}": i for i in range(300)}):
        with pytest.raises(MessageError, match="values"):
            Stats.decode(Stats("replay", "0", values).encode())
    with pytest.raises(MessageError, match="role"):
        Stats.decode(_tamper(ok.encode(), role=7))


def test_control_reason_is_a_short_string():
    assert Control.decode(Control("stop", "budget reached").encode()).reason == "budget reached"
    assert Control.decode(Control("stop").encode()).reason == ""  # no reason: an empty one, on the wire too
    for reason in (7, ["x"], "r" * 2000, None):  # None: absent, which schema version 1 never sends
        with pytest.raises(MessageError, match="reason"):
            Control.decode(_tamper(Control("stop").encode(), reason=reason))


# ------------------------------------------------------------------------------------------- learner incarnations
def test_weights_carry_the_learners_incarnation_and_order_by_it_first():
    from common.messages import MAX_INCARNATION

    w = _weights()
    w.incarnation = new_incarnation(now_s=1.8e9, rand=5)
    d = Weights.decode(w.encode())
    assert d.incarnation == w.incarnation and d.order == (w.incarnation, 7)
    assert Weights.decode(_tamper(w.encode(), incarnation=MAX_INCARNATION)).incarnation == MAX_INCARNATION
    for bad, reason in ((None, "incarnation.missing"), ("1", "incarnation.type"), (True, "incarnation.type"),
                        (1.5, "incarnation.type"), (-1, "incarnation.range"), (2**63, "incarnation.range")):
        with pytest.raises(MessageError, match="incarnation") as info:
            Weights.decode(_tamper(w.encode(), incarnation=bad))  # None: the field dropped
        assert info.value.reason == reason
    old, new = _weights(), _weights()
    old.incarnation, old.policy_version = 100, 5000
    new.incarnation, new.policy_version = 101, 1  # a restarted learner: newer, with a lower version
    assert new.order > old.order


def test_weights_carry_the_runs_env_steps_for_the_schedule():
    from common.messages import MAX_ENV_STEPS

    w = _weights()
    w.env_steps = 326_000
    assert Weights.decode(w.encode()).env_steps == 326_000
    with pytest.raises(MessageError, match="env_steps"):  # schema version 1 always carries it
        Weights.decode(_tamper(w.encode(), env_steps=None))
    assert Weights.decode(_tamper(w.encode(), env_steps=MAX_ENV_STEPS)).env_steps == MAX_ENV_STEPS
    for bad, reason in (("1", "env_steps.type"), (True, "env_steps.type"), (1.5, "env_steps.type"),
                        (-1, "env_steps.range"), (MAX_ENV_STEPS + 1, "env_steps.range")):
        with pytest.raises(MessageError, match="env_steps") as info:
            Weights.decode(_tamper(w.encode(), env_steps=bad))
        assert info.value.reason == reason


def test_new_incarnations_order_by_start_time_and_never_go_back():
    a = new_incarnation(now_s=1.8e9, rand=(1 << 21) - 1)
    b = new_incarnation(now_s=1.8e9 + 0.001, rand=0)  # one millisecond later, whatever the random bits
    assert b > a and incarnation_started_s(a) == pytest.approx(1.8e9) and incarnation_started_s(b) > incarnation_started_s(a)
    assert new_incarnation(now_s=1.8e9, rand=1) != new_incarnation(now_s=1.8e9, rand=2)  # same millisecond: distinct
    # resumed from a checkpoint whose incarnation is newer than this clock says (the clock stepped back): still newer
    assert new_incarnation(previous=b, now_s=1.7e9) == b + 1
    assert 0 < new_incarnation() < 2**63 and key_weights_latest("r1") == "coop/r1/weights/latest"


def test_episodes_carry_their_sender_and_seq_and_seq_0_is_unnumbered():
    e = make_episodes(2, 5)
    e.sender, e.seq = MAX_SENDER, 41
    d = Episodes.decode(e.encode())
    assert (d.sender, d.seq) == (MAX_SENDER, 41)
    unnumbered = make_episodes(2, 5)  # sender 0, seq 0: not acknowledged, never deduplicated
    assert (Episodes.decode(unnumbered.encode()).sender, Episodes.decode(unnumbered.encode()).seq) == (0, 0)
    for field in ("sender", "seq"):  # schema version 1 always carries both: a message without one is malformed
        with pytest.raises(MessageError, match=field) as info:
            Episodes.decode(_tamper(e.encode(), **{field: None}))
        assert info.value.reason == f"{field}.missing"
    for field, value, reason in (("seq", -1, "seq.range"), ("seq", 2**63, "seq.range"), ("sender", 2**63, "sender.range"),
                                 ("sender", -3, "sender.range"), ("seq", True, "seq.type"), ("sender", 1.5, "sender.type"),
                                 ("sender", 0, "sender.range")):  # a numbered message needs its sender
        with pytest.raises(MessageError, match=field) as info:
            Episodes.decode(_tamper(e.encode(), **{field: value}))
        assert info.value.reason == reason, (field, value)
    nonces = {new_sender_nonce() for _ in range(100)}
    assert len(nonces) == 100 and all(1 <= x <= MAX_SENDER for x in nonces)  # 63 random bits: a restart is a new sender


def test_ack_round_trip_and_validation():
    a = Ack(actor_id=3, sender=2**62 + 5, seq=9)
    assert Ack.decode(a.encode()) == a
    gap = Ack(actor_id=3, sender=7, seq=0, got=2)  # contiguous 0: seq 1 missing, 2 arrived
    assert Ack.decode(gap.encode()) == gap
    p = a.encode()
    for field, value, reason in (("actor_id", 2**20, "actor_id.range"), ("sender", 0, "sender.range"),
                                 ("seq", -1, "seq.range"), ("seq", "9", "seq.type"), ("sender", None, "sender.missing"),
                                 ("got", -2, "got.range")):
        with pytest.raises(MessageError, match=field) as info:
            Ack.decode(_tamper(p, **{field: value}))  # None: the field dropped
        assert info.value.reason == reason
    with pytest.raises(MessageError, match="message type"):
        Ack.decode(make_episodes(1, 3).encode())
