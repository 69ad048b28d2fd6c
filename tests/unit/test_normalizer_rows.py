"""Normaliser rows of new episodes (LearnerConfig.normalizer_source 'episodes', the reference's normaliser): drawn by
the replay server at insert, carried by batch replies, folded once by the learner."""

from __future__ import annotations

import numpy as np
import pytest

import replay_server.service as service_mod
from common.config import LearnerConfig, ReplayConfig
from common.messages import Batches, BatchRequest, MessageError, ReplayStatus, pack_array
from common.validation import check_batches
from learner.batch_source import InProcessBatchSource, _split
from replay_server.her import future_p, her_normalizer_rows
from replay_server.service import ReplayService
from tests.conftest import make_episodes, sparse_reward


def test_rows_are_one_per_transition_with_her_goals_of_the_same_episode_later_step(tiny_spec):
    eps = make_episodes(40, tiny_spec.horizon)
    # obs at (e, t) encodes (e, t) too, so each row's obs names the transition it came from
    eps.obs[:, :, 0] = np.arange(40)[:, None]
    eps.obs[:, :, 1] = np.arange(tiny_spec.horizon + 1)[None, :]
    obs, goal = her_normalizer_rows(eps.obs, eps.achieved_goal, eps.desired_goal, 4, np.random.default_rng(0))
    assert obs.shape == (40 * tiny_spec.horizon, 4) and goal.shape == (40 * tiny_spec.horizon, 3)
    ep, t = obs[:, 0].astype(int), obs[:, 1].astype(int)
    assert np.all(t < tiny_spec.horizon)  # obs at t of a transition, never the final observation
    rel = goal[:, 0] != -7.0  # the desired goal of make_episodes is -7 everywhere
    assert abs(rel.mean() - future_p(4)) < 0.05
    assert np.array_equal(goal[rel, 0].astype(int), ep[rel])  # the same episode's achieved goal ...
    assert np.all(goal[rel, 1] > t[rel]) and np.all(goal[rel, 1] <= tiny_spec.horizon)  # ... at a later step


def _svc(spec, **kw) -> ReplayService:
    return ReplayService(spec, ReplayConfig(min_size_to_sample=10, samples_per_insert=0.0, **kw), sparse_reward())


def test_each_insert_s_rows_go_out_once_and_only_when_asked(tiny_spec):
    svc = _svc(tiny_spec)
    svc.insert(make_episodes(2, tiny_spec.horizon))
    assert svc.sample(8, timeout=0.01).norm_obs is None  # not asked: none, and none taken
    first = svc.sample(8, timeout=0.01, norm_rows=1000)
    assert first.norm_obs.shape == (2 * tiny_spec.horizon, 4) and first.norm_goal.shape == (2 * tiny_spec.horizon, 3)
    assert svc.sample(8, timeout=0.01, norm_rows=1000).norm_obs.shape == (0, 4)  # nothing new since
    svc.insert(make_episodes(3, tiny_spec.horizon, seed=1))
    a = svc.sample(8, timeout=0.01, norm_rows=7)  # a limit below one insert's rows: the rest waits for the next reply
    b = svc.sample(8, timeout=0.01, norm_rows=1000)
    assert len(a.norm_obs) == 7 and len(b.norm_obs) == 3 * tiny_spec.horizon - 7
    assert svc.stats_values()["norm_rows_sent"] == 5 * tiny_spec.horizon
    # the rows of the second insert are its own episodes' (seed 1 encodes episode ids 1000..1002 in the goals)
    rel = np.concatenate([a.norm_goal, b.norm_goal])[:, 0]
    assert set(rel[rel != -7.0].astype(int)) <= {1000, 1001, 1002}


def test_rows_nobody_takes_are_bounded_oldest_dropped_and_counted(tiny_spec):
    svc = _svc(tiny_spec, norm_rows_kept=25)
    for seed in range(4):  # 4 inserts of 10 rows: the first and half the second are dropped to keep the newest 25
        svc.insert(make_episodes(1, tiny_spec.horizon, seed=seed))
    got = svc.sample(8, timeout=0.01, norm_rows=1000)
    assert len(got.norm_obs) == 25 and svc.norm_rows_dropped == 15
    assert set(got.norm_goal[got.norm_goal[:, 0] != -7.0, 0].astype(int)) <= {1000, 2000, 3000}
    second = make_episodes(1, tiny_spec.horizon, seed=1).obs[0, :-1]  # five rows of the second insert are left
    assert all((second == row).all(axis=1).any() for row in got.norm_obs[:5])


def test_a_replay_server_whose_learner_does_not_ask_draws_no_rows(tiny_spec, monkeypatch):
    """The default (normaliser from batches) pays nothing at insert: no draw, nothing kept; a request that asks
    anyway gets an empty set, which the learner's warning reports."""
    def no_draw(*a, **k):
        raise AssertionError("drew normaliser rows that nobody asks for")

    monkeypatch.setattr(service_mod, "her_normalizer_rows", no_draw)
    svc = _svc(tiny_spec, norm_rows_kept=0)
    svc.insert(make_episodes(3, tiny_spec.horizon))
    got = svc.sample(8, timeout=0.01, norm_rows=1000)
    assert got.norm_obs.shape == (0, 4) and svc.norm_rows_dropped == 0 and svc.stats_values()["norm_rows_sent"] == 0


def test_the_rows_kept_follow_the_run_s_learner_config():
    from common.config import NORM_ROWS_KEPT, ConfigError, resolve

    def kept(toml, sections=("replay", "learner")):
        return resolve(list(sections), None, toml)["replay"].norm_rows_kept

    assert kept({}) == 0  # the default learner takes its normaliser from batches
    assert kept({"learner": {"normalizer_source": "episodes"}}) == NORM_ROWS_KEPT
    # the replay process alone reads the learner's section of the run's TOML (coop train passes it config.toml)
    assert kept({"learner": {"normalizer_source": "episodes"}}, ("replay",)) == NORM_ROWS_KEPT
    assert kept({"learner": {"normalizer_source": "batches"}}, ("replay",)) == 0
    assert kept({"learner": {"normalizer_source": "episodes"}, "replay": {"norm_rows_kept": 100}}) == 100
    assert ReplayService.__init__ and ReplayConfig().norm_rows_kept == -1  # unresolved: a service built alone keeps
    with pytest.raises(ConfigError, match="norm_rows_kept"):
        kept({"replay": {"norm_rows_kept": -2}})


def test_asking_for_rows_leaves_the_training_batches_as_they_were(tiny_spec):
    plain, asking = _svc(tiny_spec), _svc(tiny_spec)
    for s in (plain, asking):
        s.insert(make_episodes(4, tiny_spec.horizon))
    a, b = plain.sample(64, timeout=0.01), asking.sample(64, timeout=0.01, norm_rows=100)
    assert np.array_equal(a.obs, b.obs) and np.array_equal(a.goal, b.goal) and np.array_equal(a.rewards, b.rewards)


def _batches(rows: int = 5, obs_dim: int = 4, goal_dim: int = 3, **norm) -> Batches:
    b = Batches(*(np.zeros((2, 4, k), np.float32) for k in (obs_dim, goal_dim, 2)), np.zeros((2, 4), np.float32),
                np.zeros((2, 4, obs_dim), np.float32), ReplayStatus(env_steps=5),
                norm_obs=np.ones((rows, obs_dim), np.float32), norm_goal=np.full((rows, goal_dim), 2.0, np.float32))
    for k, v in norm.items():
        setattr(b, k, v)
    return b


def test_rows_round_trip_and_come_with_the_reply_s_first_batch_only():
    d = Batches.decode(_batches().encode())
    assert d.norm_obs.shape == (5, 4) and np.all(d.norm_goal == 2.0)
    parts = _split(d)
    assert "norm_obs" in parts[0][0] and "norm_obs" not in parts[1][0]
    plain = Batches.decode(_batches(norm_obs=None, norm_goal=None).encode())
    assert plain.norm_obs is None and all("norm_obs" not in p[0] for p in _split(plain))
    assert BatchRequest.decode(BatchRequest(256, 2, 4096).encode()) == BatchRequest(256, 2, 4096)
    assert BatchRequest.decode(BatchRequest(256, 2).encode()).norm_rows == 0


def _with(payload: bytes, **changes) -> bytes:
    import msgpack

    o = msgpack.unpackb(payload, raw=False)
    for k, v in changes.items():
        if v is None:
            o.pop(k, None)
        else:
            o[k] = v
    return msgpack.packb(o, use_bin_type=True)


@pytest.mark.parametrize(
    "changes, reason",
    [
        ({"norm_goal": None}, "norm_obs.missing"),  # one without the other
        ({"norm_obs": pack_array(np.ones((5, 6), np.float32))}, "norm_obs.shape"),  # not the batch's obs width
        ({"norm_goal": pack_array(np.ones((4, 3), np.float32))}, "norm_goal.shape"),  # rows do not pair up
        ({"norm_obs": pack_array(np.ones(5, np.float32))}, "norm_obs.shape"),  # not [rows, dim]
        ({"norm_obs": pack_array(np.full((5, 4), np.nan, np.float32))}, "norm_obs.non_finite"),
    ],
)
def test_malformed_rows_are_message_errors_naming_the_field(changes, reason):
    with pytest.raises(MessageError) as e:
        Batches.decode(_with(_batches().encode(), **changes))
    assert e.value.reason == reason


def test_request_for_too_many_rows_is_refused():
    with pytest.raises(MessageError, match="norm_rows"):
        BatchRequest.decode(_with(BatchRequest(8, 1).encode(), norm_rows=10**9))


def test_rows_beyond_the_value_bound_fail_validation(tiny_spec):
    b = _batches()
    b.norm_goal = np.full((5, 3), 1e9, np.float32)
    with pytest.raises(MessageError, match="norm_goal"):
        check_batches(b, tiny_spec, 4, 2, 1e4)
    check_batches(_batches(), tiny_spec, 4, 2, 1e4)  # the same reply with sane rows passes


def test_the_learner_config_asks_for_rows_only_when_its_normaliser_follows_episodes():
    assert LearnerConfig().norm_rows_per_reply() == 0
    assert LearnerConfig(normalizer_source="episodes").norm_rows_per_reply() > 0
    with pytest.raises(Exception, match="normalizer_source"):
        LearnerConfig(normalizer_source="replay").validate()


def test_in_process_source_brings_the_rows(tiny_spec):
    svc = _svc(tiny_spec)
    svc.insert(make_episodes(2, tiny_spec.horizon))
    batch, _ = InProcessBatchSource(svc, 8, norm_rows=100).next_batch(0.1)
    assert batch["norm_obs"].shape == (2 * tiny_spec.horizon, 4)
    batch, _ = InProcessBatchSource(svc, 8).next_batch(0.1)
    assert "norm_obs" not in batch


def test_the_weighting_diagnostic_counts_each_stored_transition_once(tiny_spec):
    from benchmarks._normaliser_weighting import once_statistics

    eps = make_episodes(200, tiny_spec.horizon)
    eps.obs[:100] += 4.0  # an old half and a new half: counted once each, the mean sits between them
    arrays = {"obs": eps.obs, "achieved_goal": eps.achieved_goal, "desired_goal": eps.desired_goal}
    o, g = once_statistics(arrays, replay_k=4, clip_obs=200.0, eps=0.01)
    assert o.count == g.count == 200 * tiny_spec.horizon
    np.testing.assert_allclose(o.mean, eps.obs[:, :-1].reshape(-1, 4).mean(0), atol=0.15)
    assert np.all(np.abs(o.mean - 2.0) < 0.3)
