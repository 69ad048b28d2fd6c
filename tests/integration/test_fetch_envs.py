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
