"""The Fetch goal environments through `make_env`, including the cached-joint observation speed-up."""

from __future__ import annotations

import numpy as np
import pytest

from common.envs import env_spec, make_env, reward_fn


@pytest.mark.parametrize("env_id", ["FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4"])
def test_fast_observations_are_bit_identical(env_id):
    fast, stock = make_env(env_id), make_env(env_id, fast_obs=False)
    rng = np.random.default_rng(0)
    try:
        for ep in range(2):
            a, _ = fast.reset(seed=10 + ep)
            b, _ = stock.reset(seed=10 + ep)
            for _ in range(50):
                assert all(np.array_equal(a[k], b[k]) for k in a)
                act = rng.uniform(-1, 1, 4).astype(np.float32)
                a, ra, _, ta, ia = fast.step(act)
                b, rb, _, tb, ib = stock.step(act)
                assert ra == rb and ta == tb and ia["is_success"] == ib["is_success"]
            assert ta  # 50-step episodes
    finally:
        fast.close()
        stock.close()


def test_goal_env_interface():
    env = make_env("FetchReach-v4")
    spec = env_spec(env)
    assert (spec.obs_dim, spec.goal_dim, spec.act_dim, spec.horizon, spec.max_action) == (10, 3, 4, 50, 1.0)
    fn = reward_fn(env)
    ag = np.zeros((7, 3), np.float32)
    g = np.zeros((7, 3), np.float32)
    g[:3, 0] = 1.0
    np.testing.assert_array_equal(fn(ag, g), [-1, -1, -1, 0, 0, 0, 0])
    ob, _ = env.reset(seed=0)
    ob, r, _, _, info = env.step(env.action_space.sample())
    assert r == fn(ob["achieved_goal"][None], ob["desired_goal"][None])[0]
    assert info["is_success"] == float(r == 0.0)
    env.close()


def test_unknown_env_and_bad_options_are_named():
    with pytest.raises(ValueError, match="unknown environment id"):
        make_env("CartPole-v1")
    with pytest.raises(ValueError, match="robots"):
        make_env("FetchReach-v4", robots=["Panda"])
    with pytest.raises(ValueError, match="^held_arms"):
        make_env("FetchReach-v4", held_arms=(0,))


def test_pick_and_place_grasped_start_holds_the_object_and_keeps_the_episode():
    """grasp_start_prob 1: every reset ends with the object between the closed fingers (lifting the hand lifts it),
    the episode still has 50 steps, the reset's goal is kept, and the same seed gives the same start."""
    from common.envs.fetch import grasp_action

    env, plain = make_env("FetchPickAndPlace-v4", grasp_start_prob=1.0), make_env("FetchPickAndPlace-v4")
    try:
        for seed in range(5):
            obs, _ = env.reset(seed=seed)
            ref, _ = plain.reset(seed=seed)
            assert env.grasped and np.array_equal(obs["desired_goal"], ref["desired_goal"])
            again, _ = env.reset(seed=seed)
            assert np.array_equal(again["observation"], obs["observation"])
            grip, obj = obs["observation"][:3], obs["observation"][3:6]
            assert np.linalg.norm(grip - obj) < 0.02  # plain resets start the hand ~0.1 m or more from the object
            z0 = obj[2]
            for t in range(50):
                obs, _, term, trunc, _ = env.step(grasp_action(grip, grip + np.array([0.0, 0.0, 0.1]), -1.0))
                grip = obs["observation"][:3]
                if t == 5:
                    assert obs["observation"][5] - z0 > 0.05  # the object came up with the hand
                assert trunc == (t == 49)
    finally:
        env.close()
        plain.close()


def test_grasped_start_share_and_refusals():
    env = make_env("FetchPickAndPlace-v4", grasp_start_prob=0.5)
    try:
        starts = []
        for seed in range(20):
            env.reset(seed=seed)
            starts.append(env.grasped)
        assert 3 <= sum(starts) <= 17
    finally:
        env.close()
    with pytest.raises(ValueError, match="grasp_start_prob: only FetchPickAndPlace-v4"):
        make_env("FetchPush-v4", grasp_start_prob=0.5)
    with pytest.raises(ValueError, match="grasp_start_prob: must be in"):
        make_env("FetchPickAndPlace-v4", grasp_start_prob=1.5)
