"""Tighter bounds by meaning (issue 29): per-env, per-dimension ranges, a constant desired goal, the achieved goal as
the observation's slice (common/envs/bounds.py, common.validation.check_plausible)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.config import ReplayConfig
from common.envs import EnvSpec
from common.envs.bounds import ENV_BOUNDS, env_bounds, widen
from common.messages import Episodes, MessageError
from common.validation import check_plausible
from replay_server.service import ReplayService
from tests.conftest import sparse_reward

REACH = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, horizon=50, max_action=1.0)


def reach_episodes(n: int = 2, seed: int = 0) -> Episodes:
    """FetchReach-like episodes: the gripper near its start, the achieved goal its position, one goal each."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, 51, 10), np.float32)
    obs[:, :, :3] = np.array([1.34, 0.75, 0.53], np.float32) + rng.uniform(-0.1, 0.1, (n, 51, 3)).astype(np.float32)
    obs[:, :, 3:] = rng.uniform(-0.05, 0.05, (n, 51, 7)).astype(np.float32)
    goal = np.broadcast_to(np.array([1.3, 0.7, 0.6], np.float32), (n, 50, 3)).copy()
    return Episodes(0, 1, obs, obs[:, :, :3].copy(), goal, rng.uniform(-1, 1, (n, 50, 4)).astype(np.float32),
                    np.zeros(n, np.float32), np.full(n, -50.0, np.float32))


def test_the_table_covers_every_fetch_env_with_one_range_per_dimension():
    for env_id, dims in (("FetchReach-v4", 10), ("FetchPush-v4", 25), ("FetchPickAndPlace-v4", 25)):
        b = env_bounds(env_id)
        assert len(b.obs_lo) == len(b.obs_hi) == dims and len(b.goal_lo) == len(b.goal_hi) == 3
        assert all(lo < hi for lo, hi in zip(b.obs_lo + b.goal_lo, b.obs_hi + b.goal_hi, strict=True))
        assert max(map(abs, b.obs_lo + b.obs_hi)) < 20  # far below the old one-for-all 1e4
    assert env_bounds("robosuite:Lift") is None and set(ENV_BOUNDS) == {"FetchReach-v4", "FetchPush-v4",
                                                                         "FetchPickAndPlace-v4"}
    assert widen(np.array([1.0]), np.array([2.0])) == ((-2.0,), (5.0,))  # 3 x the span each side, at least 2


def test_plausible_fetch_reach_episodes_pass():
    check_plausible(reach_episodes(), env_bounds("FetchReach-v4"))


@pytest.mark.parametrize(("change", "reason"), [
    (lambda e: e.obs.__setitem__((0, 5, 4), 9e3), "obs.env_range"),
    (lambda e: e.obs.__setitem__((1, 7, 6), -9e3), "obs.env_range"),
    (lambda e: (e.obs.__setitem__((0, 3, 0), 9e3), e.achieved_goal.__setitem__((0, 3, 0), 9e3)), "obs.env_range"),
    (lambda e: e.desired_goal.__setitem__((0, 0, 2), -9e3), "desired_goal.env_range"),
    (lambda e: e.desired_goal.__setitem__((1, 30, 0), 1.4), "desired_goal.varies"),
    (lambda e: e.achieved_goal.__setitem__((0, 10, 1), 0.9), "achieved_goal.mismatch"),
])
def test_absurd_or_inconsistent_episodes_are_refused_by_reason(change, reason):
    e = reach_episodes()
    change(e)
    with pytest.raises(MessageError) as err:
        check_plausible(e, env_bounds("FetchReach-v4"))
    assert err.value.reason == reason


def test_the_replay_server_refuses_them_before_the_buffer_and_the_normaliser_rows():
    svc = ReplayService(REACH, ReplayConfig(min_size_to_sample=1, samples_per_insert=0.0, norm_rows_kept=1000),
                        sparse_reward(), bounds=env_bounds("FetchReach-v4"))
    assert svc.insert_payload(reach_episodes().encode())
    absurd = reach_episodes(seed=1)
    absurd.obs[:] = 9e3  # within the old +-1e4, consistent with its achieved goal: only the per-env range stops it
    absurd = dataclasses.replace(absurd, achieved_goal=absurd.obs[:, :, :3].copy())
    assert not svc.insert_payload(absurd.encode())
    assert svc.rejections.counts() == {"episodes.obs.env_range": 1} and svc.buffer.episodes_inserted == 2
    obs, goal = svc._take_norm_rows_locked(10_000)
    assert np.abs(obs).max() < 5 and np.abs(goal).max() < 5  # nothing of it reaches the normaliser
