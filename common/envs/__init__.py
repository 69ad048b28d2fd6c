"""The goal-environment factory: one entry point for every environment id coop-rl knows.

The tasks live beside it: `common.envs.fetch` (gymnasium-robotics Fetch), `common.envs.robosuite` (robosuite Lift and
TwoArmLift as goal environments) and `common.envs.robosuite_setup` (controllers, start poses, scripted motions).

`make_env(env_id, **options)` returns a gymnasium goal environment: dict observations with ``observation``,
``achieved_goal`` and ``desired_goal``; ``info["is_success"]``; and ``env.unwrapped.compute_reward(achieved_goal,
desired_goal, info)`` vectorised over leading batch dimensions. Episodes have a fixed length (`EnvSpec.horizon`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

FETCH_IDS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4")
ROBOSUITE_PREFIX = "robosuite:"


def make_env(env_id: str, **options: Any):
    """Build a goal environment. Fetch ids take `horizon` and `render_mode`; robosuite ids take the options of
    `common.envs.robosuite.make_robosuite_env`."""
    if env_id.startswith(ROBOSUITE_PREFIX):
        from common.extras import require

        require("robosuite")  # an extra: the plain install runs Fetch only
        from common.envs.robosuite import make_robosuite_env

        return make_robosuite_env(env_id[len(ROBOSUITE_PREFIX) :], **options)
    if env_id.startswith("Fetch"):
        from common.envs.fetch import make_fetch_env

        return make_fetch_env(env_id, **options)
    raise ValueError(f"env: unknown environment id {env_id!r} (known: {', '.join(FETCH_IDS)}, robosuite:Lift, robosuite:TwoArmLift)")


def set_grasp_start_prob(env, prob: float) -> None:
    """Change the share of grasped starts of an env built with `grasp_start_prob` (a schedule's phase): from the
    next reset on. ValueError for an env that cannot start grasped."""
    if not 0.0 <= prob <= 1.0:
        raise ValueError(f"grasp_start_prob: must be in [0, 1], got {prob}")
    from common.envs.fetch import FetchGraspStart

    if isinstance(env, FetchGraspStart):
        env.prob = float(prob)
        return
    if type(env).__name__ == "RobosuiteGoalEnv":
        from common.envs.robosuite import RobosuiteGoalEnv

        if isinstance(env, RobosuiteGoalEnv):
            env.config = dataclasses.replace(env.config, grasp_start_prob=float(prob))
            return
    raise ValueError(f"grasp_start_prob: {type(env).__name__} was not built to start grasped")


@dataclass(frozen=True)
class EnvSpec:
    """What the learner and replay server need to know about an environment without stepping it."""

    obs_dim: int
    goal_dim: int
    act_dim: int
    horizon: int
    max_action: float


def env_spec(env) -> EnvSpec:
    space = env.observation_space
    act = env.action_space
    horizon = getattr(env, "horizon", None) or (env.spec.max_episode_steps if env.spec else None)
    if not horizon:
        raise ValueError("env: has no fixed episode length (horizon / max_episode_steps)")
    return EnvSpec(
        obs_dim=int(space["observation"].shape[0]),
        goal_dim=int(space["desired_goal"].shape[0]),
        act_dim=int(act.shape[0]),
        horizon=int(horizon),
        max_action=float(np.max(act.high)),
    )


def reward_fn(env) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The environment's vectorised reward as a function of (achieved_goal, desired_goal), float32."""
    compute = env.unwrapped.compute_reward

    def fn(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return np.asarray(compute(achieved_goal, desired_goal, None), dtype=np.float32)

    return fn
