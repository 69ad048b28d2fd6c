from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Callable

import numpy as np
import pytest


def wait_until(cond: Callable[[], bool], timeout: float = 10.0, interval: float = 0.02, what: str = "condition") -> None:
    """Poll `cond` until true or fail after `timeout` seconds (never a bare sleep)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def holds_for(cond: Callable[[], bool], duration: float = 1.0, interval: float = 0.02, what: str = "condition") -> None:
    """Poll `cond` for `duration` seconds and fail the moment it is false: that something does NOT happen (a refused
    message never arrives) is shown over a window in which it would have happened, not by one look."""
    deadline = time.monotonic() + duration
    while True:
        if not cond():
            raise AssertionError(f"{what} stopped holding")
        if time.monotonic() >= deadline:
            return
        time.sleep(interval)


def sparse_reward(threshold: float = 0.05):
    """Fetch's reward: -1 unless the goals are within `threshold` (vectorised)."""

    def fn(ag: np.ndarray, g: np.ndarray) -> np.ndarray:
        return -(np.linalg.norm(ag - g, axis=-1) > threshold).astype(np.float32)

    return fn


def make_episodes(n: int, horizon: int, obs_dim: int = 4, goal_dim: int = 3, act_dim: int = 2, seed: int = 0, actor_id: int = 0):
    """Synthetic episodes whose achieved goal at step t encodes (episode id, t) so relabelling can be traced."""
    from common.messages import Episodes

    rng = np.random.default_rng(seed)
    ag = np.zeros((n, horizon + 1, goal_dim), np.float32)
    ag[:, :, 0] = (seed * 1000 + np.arange(n))[:, None]
    ag[:, :, 1] = np.arange(horizon + 1)[None, :]
    return Episodes(
        actor_id=actor_id,
        policy_version=1,
        obs=rng.standard_normal((n, horizon + 1, obs_dim)).astype(np.float32),
        achieved_goal=ag,
        desired_goal=np.full((n, horizon, goal_dim), -7.0, np.float32),
        actions=rng.uniform(-1, 1, (n, horizon, act_dim)).astype(np.float32),
        success=np.zeros(n, np.float32),
        ep_return=np.full(n, -float(horizon), np.float32),
    )


@pytest.fixture
def tiny_spec():
    from common.envs import EnvSpec

    return EnvSpec(obs_dim=4, goal_dim=3, act_dim=2, horizon=10, max_action=1.0)


@pytest.fixture(scope="session")
def offscreen_gl() -> None:
    """For tests that render off-screen: skip, with the reason and the package to install, where MuJoCo cannot make
    a GL context; with COOP_REQUIRE_GL=1 (set by .ci/run) fail instead, so CI always renders."""
    from common.envs.rendering import offscreen_gl_problem, rendering_env

    os.environ.update(rendering_env())
    problem = offscreen_gl_problem()
    if problem is None:
        return
    if os.environ.get("COOP_REQUIRE_GL") == "1":
        pytest.fail(f"COOP_REQUIRE_GL=1 but {problem}")
    pytest.skip(problem)


def require_tool(tool: str, switch: str, why: str) -> str:
    """The path of the command-line `tool` a test needs. Where it is missing the test is skipped with `why`, or, with
    the environment variable `switch` set to 1 (.ci/run sets it for each tool it installs), fails, so CI never hides a
    skipped test: COOP_REQUIRE_OPENSSL, COOP_REQUIRE_SYSTEMD_ANALYZE, COOP_REQUIRE_KUBECTL, COOP_REQUIRE_SLURM, like
    COOP_REQUIRE_GL."""
    path = shutil.which(tool)
    if path is not None:
        return path
    problem = f"{tool} is not installed ({why})"
    if os.environ.get(switch) == "1":
        pytest.fail(f"{switch}=1 but {problem}")
    pytest.skip(problem)


@pytest.fixture(autouse=True)
def _no_flush_to_zero_leak():
    """The learner turns on flush-to-zero in the thread that trains (`learner.learner.flush_denormals`); a test that
    builds a Learner does so in pytest's own thread, where it would change float arithmetic for every later test
    (hypothesis refuses to generate floats with subnormals flushed). Turn it off again after each test."""
    yield
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_flush_denormal(False)
