"""Property-based fuzzing (hypothesis) of every decoder and of the replay server's ingest.

Thousands of generated messages: raw bytes, valid messages with one field replaced by anything msgpack can carry
(wrong types, absurd numbers, array records numpy cannot build), and well-formed messages whose arrays hold any
float32 at all (NaN, inf, 1e30, subnormals). Properties: a decoder returns or raises MessageError, nothing else; the
replay service never raises, counts every rejection (by reason, the reasons summing to the total), leaves its buffer
untouched by a rejected message and only ever stores episodes within the run's bounds; the actor's weights slot and
the learner's batch check never raise anything but MessageError either.

Run with ``-s`` to see the per-class tallies (messages tried / accepted / rejected). COOP_FUZZ_EXAMPLES sets the
examples per property (default 500: ~5,000 messages in all, ~20 CPU-seconds, sized for the default suite; ask for
more).
"""

from __future__ import annotations

import os
from collections import Counter

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from actors.actor import WeightsSlot
from common.config import ReplayConfig
from common.envs import EnvSpec
from common.messages import (
    Ack,
    Batches,
    BatchRequest,
    Control,
    Episodes,
    MessageError,
    ReplayStatus,
    Stats,
    Weights,
    pack_array,
)
from common.validation import ACTION_TOLERANCE, check_batches
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward
from tests.unit.test_messages import _weights

SPEC = EnvSpec(obs_dim=4, goal_dim=3, act_dim=2, horizon=5, max_action=1.0)
EXAMPLES = int(os.environ.get("COOP_FUZZ_EXAMPLES", "500"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.binary(max_size=48),
)
anything = st.recursive(
    scalars, lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=10,
)
array_records = st.fixed_dictionaries(
    {
        "dtype": st.one_of(st.sampled_from(["<f4", "<f8", "<i4", "|u1", "|b1", "O", "<f2", ">f4", "<U4"]), anything),
        "shape": st.one_of(st.lists(st.integers(-3, 2**62), max_size=6), st.lists(st.integers(0, 8), max_size=40), anything),
        "data": st.one_of(st.binary(max_size=200), anything),
    }
)


def _valid_payloads() -> dict[str, bytes]:
    b = Batches(*(np.zeros((2, 8, k), np.float32) for k in (4, 3, 2)), np.zeros((2, 8), np.float32),
                np.zeros((2, 8, 4), np.float32), ReplayStatus(env_steps=5))
    return {
        "episodes": make_episodes(2, SPEC.horizon).encode(),
        "batches": b.encode(),
        "batch_request": BatchRequest(8, 2).encode(),
        "weights": _weights().encode(),
        "weights_version": _weights().encode(),
        "stats": Stats("replay", "0", {"insert_allowed": True, "size": 3}).encode(),
        "control": Control("stop", "done").encode(),
        "ack": Ack(3, 2**40 + 1, 17).encode(),
    }


VALID = _valid_payloads()
DECODERS = {
    "episodes": Episodes.decode,
    "batches": Batches.decode,
    "batch_request": BatchRequest.decode,
    "weights": Weights.decode,
    "weights_version": Weights.peek_version,  # the replay server reads only the header
    "stats": Stats.decode,
    "control": Control.decode,
    "ack": Ack.decode,
}


@st.composite
def mutated(draw, kind: str) -> bytes:
    """A valid `kind` message with one to three fields replaced (or dropped, or nested values tampered with)."""
    obj = msgpack.unpackb(VALID[kind], raw=False)
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(obj) + ["extra"]))
        how = draw(st.sampled_from(["anything", "array", "drop", "nested"]))
        if how == "drop":
            obj.pop(key, None)
        elif how == "array":
            obj[key] = draw(array_records)
        elif how == "nested" and isinstance(obj.get(key), dict):
            sub = dict(obj[key])
            sub[draw(st.sampled_from(sorted(sub) + ["x"]))] = draw(anything)
            obj[key] = sub
        elif how == "nested" and isinstance(obj.get(key), list) and obj[key]:
            obj[key] = [draw(anything)] + obj[key][1:]
        else:
            obj[key] = draw(anything)
    return msgpack.packb(obj, use_bin_type=True)


def payloads(kind: str):
    """Raw bytes, msgpack of anything, or a mutated valid message of `kind`."""
    return st.one_of(
        st.binary(max_size=300),
        anything.map(lambda o: msgpack.packb(o, use_bin_type=True)),
        mutated(kind),
        mutated(kind),
    )


def _decode_counting(kind: str, payload: bytes, tally: Counter) -> None:
    tally["tried"] += 1
    try:
        DECODERS[kind](payload)
        tally["accepted"] += 1
    except MessageError:
        tally["rejected"] += 1
    # any other exception fails the test: that is the property


def _run_decoder(kind: str) -> Counter:
    tally: Counter = Counter()

    @FUZZ
    @given(payloads(kind))
    def fuzz(payload: bytes) -> None:
        _decode_counting(kind, payload, tally)

    fuzz()
    print(f"\n{kind}: {dict(tally)}")
    assert tally["tried"] >= EXAMPLES * 0.9 and tally["rejected"] > 0
    return tally


def test_fuzz_episodes_decoder():
    _run_decoder("episodes")


def test_fuzz_batches_decoder():
    _run_decoder("batches")


def test_fuzz_batch_request_decoder():
    _run_decoder("batch_request")


def test_fuzz_weights_decoder():
    _run_decoder("weights")


def test_fuzz_weights_version_peek():
    _run_decoder("weights_version")


def test_fuzz_stats_decoder():
    _run_decoder("stats")


def test_fuzz_control_decoder():
    _run_decoder("control")


def test_fuzz_ack_decoder():
    _run_decoder("ack")


def test_fuzz_replay_status_from_dict():
    tally: Counter = Counter()
    good = ReplayStatus().to_dict()

    @FUZZ
    @given(st.one_of(anything, st.dictionaries(st.sampled_from(sorted(good)), anything, max_size=7)))
    def fuzz(d) -> None:
        tally["tried"] += 1
        try:
            s = ReplayStatus.from_dict(d)
            assert type(s.insert_allowed) is bool and all(type(getattr(s, k)) is int and getattr(s, k) >= 0
                                                          for k in ("env_steps", "episodes", "size", "samples", "rejected",
                                                                    "lag_count", "lag_sum", "lag_min", "lag_max"))
            lag = s.lag()
            assert lag.count == 0 or lag.min * lag.count <= lag.total <= lag.max * lag.count
            tally["accepted"] += 1
        except MessageError:
            tally["rejected"] += 1

    fuzz()
    print(f"\nreplay_status: {dict(tally)}")


f32 = st.floats(width=32, allow_nan=True, allow_infinity=True, allow_subnormal=True)


@st.composite
def wild_episodes(draw) -> bytes:
    """Well-formed Episodes messages (any n, horizon, dims near the run's) whose arrays hold any float32."""
    n = draw(st.integers(1, 3))
    t = draw(st.sampled_from([SPEC.horizon, SPEC.horizon, SPEC.horizon - 1, SPEC.horizon + 1]))
    o = draw(st.sampled_from([SPEC.obs_dim, SPEC.obs_dim, SPEC.obs_dim + 1]))
    g, a = SPEC.goal_dim, SPEC.act_dim
    wild = draw(st.booleans())

    def arr(*shape):
        if wild:
            return draw(hnp.arrays(np.float32, shape, elements=f32))
        return draw(hnp.arrays(np.float32, shape, elements=st.floats(-1, 1, width=32)))

    e = Episodes(
        actor_id=draw(st.integers(0, 2**16)),
        policy_version=draw(st.integers(0, 2**31)),
        obs=arr(n, t + 1, o),
        achieved_goal=arr(n, t + 1, g),
        desired_goal=arr(n, t, g),
        actions=arr(n, t, a),
        success=draw(hnp.arrays(np.float32, (n,), elements=st.sampled_from([0.0, 1.0, 2.0, -1.0]))),
        ep_return=arr(n),
        # numbered from two senders (duplicates and gaps among them), or not numbered
        sender=draw(st.sampled_from([1, 2])),
        seq=draw(st.integers(0, 6)),
    )
    return e.encode()


def test_fuzz_replay_ingest_counts_every_rejection_and_keeps_its_buffer():
    svc = ReplayService(SPEC, ReplayConfig(capacity=50, min_size_to_sample=1, samples_per_insert=0.0,
                                           max_abs_value=1e4, max_version_lead=10), sparse_reward())
    svc.rejections._log = lambda line: None  # thousands of first-of-a-reason lines are noise here
    tally: Counter = Counter()
    learner_version = {"v": None}

    @settings(max_examples=2 * EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.one_of(wild_episodes(), wild_episodes(), payloads("episodes")), st.integers(0, 2**31 - 1) | st.none())
    def fuzz(payload: bytes, version) -> None:
        if version is not None and learner_version["v"] is None:
            svc.note_learner_version(version)
            learner_version["v"] = version
        b = svc.buffer
        before = [a.copy() for a in (b.obs, b.achieved_goal, b.desired_goal, b.actions)]
        inserted, rejected, duplicates = svc.inserted, svc.rejected, svc.duplicate_messages
        tally["tried"] += 1
        ok = svc.insert_payload(payload)  # must never raise
        if ok:
            tally["accepted"] += 1
            assert svc.rejected == rejected and svc.inserted > inserted
        elif svc.duplicate_messages > duplicates:  # a numbered message heard before: not inserted, not a rejection
            tally["duplicate"] += 1
            assert svc.duplicate_messages == duplicates + 1 and svc.rejected == rejected and svc.inserted == inserted
        else:
            tally["rejected"] += 1
            assert svc.rejected == rejected + 1 and svc.inserted == inserted
            for a, old in zip((b.obs, b.achieved_goal, b.desired_goal, b.actions), before, strict=True):
                np.testing.assert_array_equal(a, old)
        counts = svc.rejections.counts()
        assert sum(counts.values()) == svc.rejected == tally["rejected"]
        stored = slice(0, b.n_episodes)
        assert np.abs(b.actions[stored]).max(initial=0) <= SPEC.max_action * (1 + ACTION_TOLERANCE)
        for arr in (b.obs, b.achieved_goal, b.desired_goal):
            assert np.isfinite(arr[stored]).all() and np.abs(arr[stored]).max(initial=0) <= 1e4

    fuzz()
    reasons = Counter(k.split(".", 1)[1] for k in svc.rejections.counts() for _ in range(svc.rejections.counts()[k]))
    print(f"\nreplay ingest: {dict(tally)}; reasons: {dict(reasons.most_common())}")
    assert tally["accepted"] > 0 and tally["rejected"] > 0


def test_fuzz_weights_slot_and_batch_check_raise_nothing_else():
    slot = WeightsSlot(spec=SPEC)
    slot.rejections._log = lambda line: None
    tally: Counter = Counter()

    @FUZZ
    @given(st.one_of(payloads("weights"), payloads("batches")))
    def fuzz(payload: bytes) -> None:
        from types import SimpleNamespace

        import zenoh

        tally["tried"] += 1
        slot.on_sample(SimpleNamespace(payload=zenoh.ZBytes(payload)))  # guarded: never raises
        try:
            check_batches(Batches.decode(payload), SPEC, 8, 2, 1e4)
            tally["batches accepted"] += 1
        except MessageError:
            tally["batches rejected"] += 1

    fuzz()
    w = slot.latest
    assert w is None or (w.layers[0][0].shape[1] == SPEC.obs_dim + SPEC.goal_dim and w.max_action == SPEC.max_action)
    print(f"\nweights slot + batch check: {dict(tally)}; slot rejected {slot.rejected}, received {slot.received}")


def test_absurd_arrays_are_counted_too():
    """Spot checks the generators rarely hit exactly: the measured attacks."""
    svc = ReplayService(SPEC, ReplayConfig(min_size_to_sample=1, samples_per_insert=0.0), sparse_reward())
    e = make_episodes(2, SPEC.horizon)
    e.actions = np.full_like(e.actions, 1e30)
    payload = e.encode()
    assert not any(svc.insert_payload(payload) for _ in range(20))
    obj = msgpack.unpackb(make_episodes(2, SPEC.horizon).encode(), raw=False)
    obj["obs"] = {"dtype": ["<f4"], "shape": [2, 6, 4], "data": b""}
    assert not svc.insert_payload(msgpack.packb(obj, use_bin_type=True))
    obj["obs"] = pack_array(np.zeros((2, 6, 4), np.float32)) | {"shape": [0, 2**62, 2**62]}
    assert not svc.insert_payload(msgpack.packb(obj, use_bin_type=True))
    assert svc.rejections.counts() == {"episodes.actions.range": 20, "episodes.obs.dtype": 1, "episodes.obs.shape": 1}
    assert svc.buffer.episodes_inserted == 0


def test_fuzz_weights_slot_follows_the_newest_incarnation_then_the_highest_version():
    """Any interleaving of broadcasts from several learner incarnations (late, repeated, out of order): the slot
    holds exactly what the rule says -- the greatest (incarnation, version) among the weights it accepted, a weights
    message being refused only for a version jump of more than MAX_VERSION_JUMP within the incarnation it holds --
    and never goes back to one it left behind."""
    from types import SimpleNamespace

    import zenoh

    from common.messages import new_incarnation
    from common.validation import MAX_VERSION_JUMP

    now = 1.8e9
    incarnations = [new_incarnation(now_s=now - 100 * k) for k in range(4)]
    base = _weights()

    @FUZZ
    @given(st.lists(st.tuples(st.sampled_from(incarnations), st.integers(1, 3 * MAX_VERSION_JUMP)), min_size=1,
                    max_size=30))
    def fuzz(messages) -> None:
        slot = WeightsSlot(spec=SPEC, clock=lambda: now)
        slot.rejections._log = lambda line: None
        model, refused, held = None, 0, []
        for inc, version in messages:
            base.incarnation, base.policy_version = inc, version
            slot.on_sample(SimpleNamespace(payload=zenoh.ZBytes(base.encode())))
            if model is not None and inc == model[0] and version > model[1] + MAX_VERSION_JUMP:
                refused += 1
            elif model is None or (inc, version) > model:
                model = (inc, version)
            held.append(slot.latest.order)
        assert slot.latest.order == model and slot.rejected == refused
        assert held == sorted(held)  # never back to an older incarnation or version
        assert slot.received + slot.rejected == len(messages)

    fuzz()
