"""run_episodes' bookkeeping on a scripted fake environment (pure logic; the real envs are tested in e2e)."""

from __future__ import annotations

import numpy as np
import pytest

from common.evaluation import EvalResult, run_episodes


class _ScriptedEnv:
    """Episodes of 3 steps; episode `seed` succeeds when seed is even and reports `flag` when seed % 3 == 0."""

    def __init__(self) -> None:
        self.action_space = type("Box", (), {"low": -np.ones(2), "high": np.ones(2)})()
        self.seed, self.t = 0, 0

    def reset(self, seed=None):
        self.seed, self.t = seed, 0
        return self._ob(), {}

    def _ob(self):
        return {"observation": np.zeros(4, np.float32), "desired_goal": np.zeros(3, np.float32),
                "achieved_goal": np.zeros(3, np.float32)}

    def step(self, action):
        self.t += 1
        done = self.t == 3
        info = {"is_success": float(done and self.seed % 2 == 0), "flag": bool(done and self.seed % 3 == 0), "n": 7}
        return self._ob(), -1.0, False, done, info


def test_successes_returns_and_flags_come_from_the_last_step():
    res = run_episodes(_ScriptedEnv(), lambda o, g: np.zeros((1, 2), np.float32), episodes=6, seed=0)
    assert (res.episodes, res.successes, res.mean_return) == (6, 3, -3.0)  # seeds 0, 2, 4 succeed
    assert res.flag_counts == {"flag": 2}  # seeds 0 and 3; the non-boolean "n" is not a flag
    assert res.flag_rate("flag") == 2 / 6 and res.flag_rate("robosuite_success") is None
    assert res.outcomes == {"success": 3, "not_moved": 3}  # the fake's achieved goal never moves


def test_random_policy_and_wilson_interval():
    res = run_episodes(_ScriptedEnv(), None, episodes=4, seed=1)  # seeds 1..4: 2 and 4 succeed
    assert res.successes == 2 and res.success_rate == 0.5
    lo, hi = res.wilson_interval()
    assert 0.0 < lo < 0.5 < hi < 1.0
    assert EvalResult(10, 10, 0.0).wilson_interval()[1] == pytest.approx(1.0)


def test_episode_outcome_tells_dropped_from_never_moved():
    from common.evaluation import episode_outcome

    start = np.zeros(6)  # two 3-D blocks, like TwoArmLift's handles
    lifted = np.array([0, 0, 0.2, 0, 0, 0.2])
    assert episode_outcome([False, True, True], start, lifted, 0.05) == "success"
    assert episode_outcome([False, True, False], start, start, 0.05) == "reached_then_lost"
    assert episode_outcome([False, False], start, np.array([0, 0, 0.06, 0, 0, 0]), 0.05) == "moved_not_reached"
    assert episode_outcome([False, False], start, np.array([0, 0.04, 0, 0, 0, 0.04]), 0.05) == "not_moved"
    assert episode_outcome([], np.zeros(3), np.zeros(3), 0.05) == "not_moved"

