"""Validation by meaning: messages checked against one run's environment and configuration."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ReplayConfig
from common.envs import EnvSpec
from common.messages import (
    MAX_ACTOR_ID,
    Batches,
    Episodes,
    MessageError,
    ReplayStatus,
    Stats,
    key_alive,
    key_episodes,
    new_incarnation,
)
from common.validation import (
    MAX_INCARNATION_LEAD_S,
    MAX_VERSION_JUMP,
    actor_ident,
    check_batches,
    check_episodes,
    check_weights,
    reported_version,
)
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward
from tests.unit.test_messages import _weights

SPEC = EnvSpec(obs_dim=4, goal_dim=3, act_dim=2, horizon=5, max_action=1.0)


def _eps(**changes) -> Episodes:
    e = make_episodes(2, SPEC.horizon)
    for k, v in changes.items():
        setattr(e, k, v)
    return e


def _reason(fn, *args, **kw) -> str:
    with pytest.raises(MessageError) as info:
        fn(*args, **kw)
    return info.value.reason


def test_good_episodes_pass():
    check_episodes(_eps(), SPEC, 1e4, max_episodes=10, max_policy_version=1)


@pytest.mark.parametrize(
    "changes, reason",
    [
        ({"actions": np.full((2, 5, 2), 1e30, np.float32)}, "actions.range"),  # the measured attack: finite, absurd
        ({"actions": np.full((2, 5, 2), 1.001, np.float32)}, "actions.range"),
        ({"actions": np.zeros((2, 5, 3), np.float32)}, "actions.mismatch"),
        ({"obs": np.full((2, 6, 4), 2e4, np.float32)}, "obs.range"),
        ({"achieved_goal": np.full((2, 6, 3), -1e5, np.float32)}, "achieved_goal.range"),
        ({"desired_goal": np.full((2, 5, 3), 1e9, np.float32)}, "desired_goal.range"),
        ({"obs": np.zeros((2, 6, 5), np.float32)}, "obs.mismatch"),
        ({"success": np.array([0.0, 2.0], np.float32)}, "success.range"),
        ({"ep_return": np.array([0.0, -1e9], np.float32)}, "ep_return.range"),
    ],
)
def test_episodes_out_of_the_run_are_rejected_by_reason(changes, reason):
    assert _reason(check_episodes, _eps(**changes), SPEC, 1e4) == reason


def test_wrong_horizon_too_many_episodes_and_versions_from_the_future():
    assert _reason(check_episodes, make_episodes(2, 7), SPEC, 1e4) == "actions.mismatch"
    assert _reason(check_episodes, _eps(), SPEC, 1e4, max_episodes=1) == "actions.range"
    e = _eps(policy_version=50)
    assert _reason(check_episodes, e, SPEC, 1e4, max_policy_version=49) == "policy_version.ahead"
    check_episodes(e, SPEC, 1e4, max_policy_version=50)


def test_actions_at_the_bound_pass():
    check_episodes(_eps(actions=np.full((2, 5, 2), np.float32(1.0) * np.float32(1 + 1e-7))), SPEC, 1e4)


def test_weights_for_this_environment_only():
    w = _weights()
    check_weights(w, SPEC)
    assert _reason(check_weights, w, EnvSpec(5, 3, 2, 5, 1.0)) == "layers.mismatch"
    assert _reason(check_weights, w, EnvSpec(4, 3, 2, 5, 2.0)) == "max_action.mismatch"
    w.policy_version = 20_000
    assert _reason(check_weights, w, SPEC, latest_version=20_000 - MAX_VERSION_JUMP - 1) == "policy_version.ahead"
    check_weights(w, SPEC, latest_version=20_000 - MAX_VERSION_JUMP)


def test_weights_versions_jump_only_within_an_incarnation_and_incarnations_not_from_the_future():
    now = 1.8e9
    w = _weights()
    w.incarnation, w.policy_version = new_incarnation(now_s=now - 60), 20_000
    old = new_incarnation(now_s=now - 3600)
    # the same incarnation: the lead check holds as before
    assert _reason(check_weights, w, SPEC, 5, w.incarnation, now_s=now) == "policy_version.ahead"
    # a newer incarnation (a learner restarted from another checkpoint): its versions count afresh
    check_weights(w, SPEC, 5, old, now_s=now)
    w.policy_version = 1
    check_weights(w, SPEC, 5000, old, now_s=now)  # lower versions too
    # an older incarnation passes the check (the slot does not adopt it: stale)
    check_weights(w, SPEC, 5, new_incarnation(now_s=now), now_s=now)
    # an incarnation that starts far in this clock's future would hide every real learner
    w.incarnation = new_incarnation(now_s=now + MAX_INCARNATION_LEAD_S + 1)
    assert _reason(check_weights, w, SPEC, now_s=now) == "incarnation.ahead"
    assert _reason(check_weights, w, SPEC, 5, old, now_s=now) == "incarnation.ahead"
    w.incarnation = 2**63 - 1
    assert _reason(check_weights, w, SPEC, now_s=now) == "incarnation.ahead"
    w.incarnation = new_incarnation(now_s=now + MAX_INCARNATION_LEAD_S - 1)  # clocks a few minutes apart: believed
    check_weights(w, SPEC, now_s=now)


def _batches(nb=2, b=8, value=0.0):
    z = lambda *s: np.full(s, value, np.float32)  # noqa: E731
    return Batches(z(nb, b, 4), z(nb, b, 3), np.zeros((nb, b, 2), np.float32), z(nb, b), z(nb, b, 4), ReplayStatus())


def test_batches_are_what_the_learner_asked_for():
    check_batches(_batches(), SPEC, 8, 2, 1e4)
    assert _reason(check_batches, _batches(nb=3), SPEC, 8, 2, 1e4) == "obs.mismatch"
    assert _reason(check_batches, _batches(b=9), SPEC, 8, 2, 1e4) == "obs.mismatch"
    assert _reason(check_batches, _batches(value=1e6), SPEC, 8, 2, 1e4) == "obs.range"


def test_reported_version():
    assert reported_version({"policy_version": 7}) == 7
    for bad in (None, "7", 7.0, True, -1, 2**40):
        with pytest.raises(MessageError, match="policy_version"):
            reported_version({"policy_version": bad})


def test_service_bounds_episode_versions_by_the_learners(tiny_spec):
    svc = ReplayService(tiny_spec, ReplayConfig(min_size_to_sample=1, samples_per_insert=0, max_version_lead=10),
                        sparse_reward())
    e = make_episodes(1, tiny_spec.horizon)
    e.policy_version = 1000
    assert svc.insert_payload(e.encode())  # the learner's version unknown yet: any sane version
    svc.note_learner_version(100)
    svc.note_learner_version(90)  # stats arriving late never lower it
    assert not svc.insert_payload(e.encode())
    e.policy_version = 110
    assert svc.insert_payload(e.encode())
    assert svc.rejections.counts() == {"episodes.policy_version.ahead": 1}
    assert svc.stats_values()["rejected.episodes.policy_version.ahead"] == 1


def test_actor_ident_of_alive_and_episodes_keys():
    assert actor_ident(key_alive("r", "actor", 7)) == 7 and actor_ident(key_episodes("r", 12)) == 12
    assert actor_ident(key_episodes("r", MAX_ACTOR_ID)) == MAX_ACTOR_ID
    for bad in ("coop/r/episodes", "coop/r/episodes/-1", "coop/r/episodes/x", "coop/r/episodes/\u0661",
                f"coop/r/episodes/{MAX_ACTOR_ID + 1}"):
        with pytest.raises(MessageError) as e:
            actor_ident(bad)
        assert e.value.reason == "ident.range"


def test_service_rejects_episodes_whose_actor_id_is_not_their_keys(tiny_spec):
    svc = ReplayService(tiny_spec, ReplayConfig(min_size_to_sample=1, samples_per_insert=0), sparse_reward())
    e = make_episodes(1, tiny_spec.horizon, actor_id=3)
    assert not svc.insert_payload(e.encode(), key_actor=4)
    assert svc.insert_payload(e.encode(), key_actor=3) and svc.insert_payload(e.encode())  # None: not checked
    assert svc.rejections.counts() == {"episodes.key.mismatch": 1} and svc.buffer.episodes_inserted == 2


def test_spoofed_insert_allowed_is_rejected_by_the_actor_callback():
    import threading
    from types import SimpleNamespace

    import zenoh

    from actors.delivery import EpisodeDelivery
    from common.rejections import Rejections, guarded

    delivery = EpisodeDelivery.__new__(EpisodeDelivery)  # only the callback and the state it touches
    delivery._flow_open = threading.Event()
    delivery._flow_open.set()
    rejections = Rejections("actor", log=lambda line: None)
    cb = guarded(delivery._on_replay_stats, rejections, "replay_stats")
    for v in ("false", 0, None, [False]):
        cb(SimpleNamespace(payload=zenoh.ZBytes(Stats("replay", "0", {"insert_allowed": v}).encode())))
    assert delivery._flow_open.is_set() and rejections.counts() == {
        "replay_stats.insert_allowed.type": 3, "replay_stats.values.type": 1}
    cb(SimpleNamespace(payload=zenoh.ZBytes(Stats("replay", "0", {"insert_allowed": False}).encode())))
    assert not delivery._flow_open.is_set()
