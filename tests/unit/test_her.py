from __future__ import annotations

import numpy as np

from replay_server.buffer import EpisodeBuffer
from replay_server.her import future_p, sample_her_batch
from tests.conftest import make_episodes, sparse_reward


def _filled(tiny_spec, n=20, seed=0):
    buf = EpisodeBuffer(tiny_spec, capacity_transitions=1000)
    e = make_episodes(n, tiny_spec.horizon, seed=seed)
    buf.insert(e.obs, e.achieved_goal, e.desired_goal, e.actions)
    return buf, e


def test_future_p_matches_replay_k():
    assert future_p(4) == 0.8
    assert future_p(0) == 0.0


def test_relabelled_goals_come_from_same_episode_later_step(tiny_spec):
    buf, e = _filled(tiny_spec)
    rng = np.random.default_rng(1)
    b = buf.sample(4096, replay_k=4, reward_fn=sparse_reward(), rng=rng)
    rel = b.relabelled
    # achieved goal encodes (episode, step): a relabelled goal names its source episode and step exactly
    src_ep = b.goal[rel, 0].astype(int)
    src_t = b.goal[rel, 1].astype(int)
    assert np.array_equal(src_ep, b.episode_idx[rel])
    assert np.all(src_t > b.t[rel]) and np.all(src_t <= tiny_spec.horizon)
    assert np.array_equal(src_t, b.future_t[rel])
    # the others keep the episode's desired goal
    assert np.all(b.goal[~rel] == -7.0)


def test_share_of_relabelled_goals_matches_replay_k(tiny_spec):
    buf, _ = _filled(tiny_spec)
    b = buf.sample(20000, replay_k=4, reward_fn=sparse_reward(), rng=np.random.default_rng(2))
    share = b.relabelled.mean()
    # binomial std at n=20000, p=0.8 is 0.0028: 0.015 is over 5 sigma
    assert abs(share - 0.8) < 0.015
    b0 = buf.sample(2000, replay_k=0, reward_fn=sparse_reward(), rng=np.random.default_rng(3))
    assert not b0.relabelled.any()


def test_future_steps_are_uniform_over_remaining_steps(tiny_spec):
    buf, _ = _filled(tiny_spec)
    b = buf.sample(50000, replay_k=1_000_000, reward_fn=sparse_reward(), rng=np.random.default_rng(4))
    t0 = b.t == 0
    counts = np.bincount(b.future_t[t0], minlength=tiny_spec.horizon + 1)[1:]
    # from t = 0 every step 1..T is equally likely
    assert counts.min() > 0.7 * counts.mean()


def test_rewards_equal_compute_reward_on_next_achieved_goal(tiny_spec):
    buf, e = _filled(tiny_spec)
    fn = sparse_reward(threshold=0.5)
    b = buf.sample(5000, replay_k=4, reward_fn=fn, rng=np.random.default_rng(5))
    next_ag = e.achieved_goal[b.episode_idx, b.t + 1]
    assert np.array_equal(b.rewards, fn(next_ag, b.goal))
    # relabelling with the very next step's achieved goal is a success, so both rewards occur
    assert set(np.unique(b.rewards)) == {-1.0, 0.0}


def test_batch_fields_match_storage(tiny_spec):
    buf, e = _filled(tiny_spec)
    b = buf.sample(256, replay_k=4, reward_fn=sparse_reward(), rng=np.random.default_rng(6))
    assert np.array_equal(b.obs, e.obs[b.episode_idx, b.t])
    assert np.array_equal(b.next_obs, e.obs[b.episode_idx, b.t + 1])
    assert np.array_equal(b.actions, e.actions[b.episode_idx, b.t])


def test_pure_function_samples_only_stored_episodes(tiny_spec):
    _, e = _filled(tiny_spec)
    b = sample_her_batch(e.obs, e.achieved_goal, e.desired_goal, e.actions, 3, 1000, 4, sparse_reward(), np.random.default_rng(7))
    assert b.episode_idx.max() < 3


def test_ring_buffer_overwrites_oldest(tiny_spec):
    buf = EpisodeBuffer(tiny_spec, capacity_transitions=5 * tiny_spec.horizon + 3)
    assert buf.max_episodes == 5
    for seed in range(3):  # 3 x 4 episodes into 5 slots
        e = make_episodes(4, tiny_spec.horizon, seed=seed)
        buf.insert(e.obs, e.achieved_goal, e.desired_goal, e.actions)
    assert buf.n_episodes == 5 and buf.size == 50 and buf.episodes_inserted == 12
    ids = sorted(buf.achieved_goal[:, 0, 0].astype(int).tolist())
    # the newest five: seed 2's four episodes (2000..2003) and seed 1's last (1003)
    assert ids == [1003, 2000, 2001, 2002, 2003]
