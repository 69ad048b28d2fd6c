"""Policy lag: the per-episode lag, its aggregation, the window a batch reply carries once, and the weights header."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from common.config import ReplayConfig
from common.messages import Batches, MessageError, ReplayStatus, Weights
from common.policy_lag import LagSummary, episode_lag
from learner.batch_source import _split
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward
from tests.unit.test_messages import _weights


def test_episode_lag_is_learner_minus_episode_version_and_none_without_one():
    assert episode_lag(10, 7) == 3
    assert episode_lag(10, 10) == 0
    assert episode_lag(10, 12) == 0  # weights reached the actor before the replay server heard of them
    assert episode_lag(10, 0) is None  # random actions: no policy
    assert episode_lag(None, 5) is None  # no learner version heard yet


def test_summary_min_mean_max_merge_and_take():
    a = LagSummary()
    assert a.columns() == {"policy_lag_min": None, "policy_lag_mean": None, "policy_lag_max": None}
    a.add(3, n=2)
    a.add(0)
    a.add(9, n=0)  # nothing
    assert (a.count, a.total, a.min, a.max) == (3, 6, 0, 3)
    b = LagSummary()
    b.add(7)
    a.merge(b)
    a.merge(LagSummary())
    assert a.columns() == {"policy_lag_min": 0, "policy_lag_mean": 3.25, "policy_lag_max": 7}
    window = a.take()
    assert (window.count, window.total, window.min, window.max) == (4, 13, 0, 7)
    assert a.count == 0 and a.min is None and a.mean is None


def test_status_carries_a_lag_window_and_refuses_an_inconsistent_one():
    w = LagSummary()
    w.add(2, n=3)
    w.add(5)
    status = ReplayStatus(env_steps=4).with_lag(w)
    back = ReplayStatus.from_dict(status.to_dict())
    assert back == status and back.lag() == w
    assert ReplayStatus().lag().count == 0
    assert ReplayStatus.from_dict({"env_steps": 1}).lag().count == 0  # an older sender: no window
    for bad in ({"lag_count": 2, "lag_sum": 11, "lag_min": 1, "lag_max": 5},  # sum above count x max
                {"lag_count": 2, "lag_sum": 1, "lag_min": 1, "lag_max": 5},  # below count x min
                {"lag_count": 1, "lag_sum": 3, "lag_min": 4, "lag_max": 2}):
        with pytest.raises(MessageError) as e:
            ReplayStatus.from_dict({**ReplayStatus().to_dict(), **bad})
        assert e.value.reason == "status.range" and "lag_sum" in str(e.value)
    with pytest.raises(MessageError, match="lag_max"):
        ReplayStatus.from_dict({**ReplayStatus().to_dict(), "lag_max": -1})


def test_a_replys_window_goes_with_its_first_batch_only():
    w = LagSummary()
    w.add(4, n=2)
    status = ReplayStatus(env_steps=9).with_lag(w)
    b = Batches(*(np.zeros((3, 4, k), np.float32) for k in (4, 3, 2)), np.zeros((3, 4), np.float32),
                np.zeros((3, 4, 4), np.float32), status)
    parts = _split(b)
    folded = LagSummary()
    for _, st in parts:
        folded.merge(st.lag())
        assert st.env_steps == 9
    assert folded == w


def _service(spec) -> ReplayService:
    cfg = ReplayConfig(min_size_to_sample=1, samples_per_insert=0.0, max_abs_value=1e6)
    return ReplayService(spec, cfg, sparse_reward())


def _eps(n, horizon, version, seed=0):
    return dataclasses.replace(make_episodes(n, horizon, seed=seed), policy_version=version)


def test_service_measures_lag_at_insert_and_hands_each_window_out_once(tiny_spec):
    svc = _service(tiny_spec)
    svc.insert(_eps(2, tiny_spec.horizon, 3))  # no learner version heard yet: no lag
    svc.note_learner_version(10)
    svc.insert(_eps(2, tiny_spec.horizon, 7, seed=1))  # lag 3, two episodes
    svc.insert(_eps(1, tiny_spec.horizon, 0, seed=2))  # random policy: no lag
    svc.note_learner_version(12)
    svc.insert(_eps(1, tiny_spec.horizon, 12, seed=3))  # lag 0
    assert svc.status().lag().count == 0  # stats and status() never take the window
    first = svc.sample(4, 1).status.lag()
    assert (first.count, first.total, first.min, first.max) == (3, 6, 0, 3)
    assert svc.sample(4, 1).status.lag().count == 0  # handed out once
    svc.insert(_eps(1, tiny_spec.horizon, 2, seed=4))  # lag 10
    assert svc.sample(4, 1).status.lag() == LagSummary(1, 10, 10, 10)
    values = svc.stats_values()
    assert values["policy_lag_max"] == 10 and values["policy_lag_min"] == 0 and values["policy_lag_mean"] == 4.0
    assert values["episodes_without_lag"] == 3
    assert not any(k.startswith("lag_") for k in values)


def test_weights_version_is_read_from_the_header_alone():
    w = _weights()
    w.policy_version = 1234
    payload = w.encode()
    assert Weights.peek_version(payload) == 1234
    # keys in another order still work (the layers are skipped, not decoded)
    obj = msgpack.unpackb(payload, raw=False)
    reordered = {"layers": obj["layers"], **{k: v for k, v in obj.items() if k != "layers"}}
    assert Weights.peek_version(msgpack.packb(reordered, use_bin_type=True)) == 1234
    cases = {
        "policy_version.range": {**obj, "policy_version": 0},
        "policy_version.missing": {k: v for k, v in obj.items() if k != "policy_version"},
        "policy_version.type": {**obj, "policy_version": "5"},
        "message_type": {**obj, "type": "stats"},
        "schema_version": {**obj, "v": 99},
    }
    for reason, bad in cases.items():
        with pytest.raises(MessageError) as e:
            Weights.peek_version(msgpack.packb(bad, use_bin_type=True))
        assert e.value.reason == reason
    for junk in (b"", b"\x00garbage", payload[:7], msgpack.packb([1, 2])):
        with pytest.raises(MessageError):
            Weights.peek_version(junk)
    with pytest.raises(MessageError) as e:
        Weights.peek_version(payload, max_bytes=100)
    assert e.value.reason == "too_large"


def test_a_restarted_learner_restarts_the_lag_reference_but_not_the_bound(tiny_spec):
    """A learner restarted without resume (a newer incarnation) counts versions afresh: lag is measured against its
    versions, not the old learner's highest, and episodes still in flight from the old learner are not refused."""
    svc = _service(tiny_spec)
    assert svc.note_learner_incarnation(5) is False  # the first learner heard: nothing to restart
    svc.note_learner_version(500)
    assert svc.note_learner_incarnation(5) is False and svc.note_learner_incarnation(4) is False  # old or same
    assert svc.note_learner_incarnation(9) is True  # restarted
    svc.note_learner_version(3)
    assert svc.learner_version == 3
    assert svc.insert_payload(_eps(1, tiny_spec.horizon, 1).encode())  # lag 2 against the new learner, not 499
    assert svc.insert_payload(_eps(1, tiny_spec.horizon, 480, seed=1).encode())  # the old learner's, in flight: kept
    lag = svc.sample(4, 1).status.lag()
    assert (lag.count, lag.min, lag.max) == (2, 0, 2)


def test_weights_order_is_read_from_the_header():
    w = _weights()
    w.policy_version, w.incarnation = 77, 123456789
    assert Weights.peek_order(w.encode()) == (123456789, 77)
