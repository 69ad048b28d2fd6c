"""The goal-environment factory: one entry point for every environment id coop-rl knows.

`make_env(env_id, **options)` returns a gymnasium goal environment: dict observations with ``observation``,
``achieved_goal`` and ``desired_goal``; ``info["is_success"]``; and ``env.unwrapped.compute_reward(achieved_goal,
desired_goal, info)`` vectorised over leading batch dimensions. Episodes have a fixed length (`EnvSpec.horizon`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

FETCH_IDS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4")
ROBOSUITE_PREFIX = "robosuite:"


def make_env(env_id: str, **options: Any):
    """Build a goal environment. Fetch ids take `horizon` and `render_mode`; robosuite ids take the options of
    `common.robosuite_envs.make_robosuite_env`."""
    if env_id.startswith(ROBOSUITE_PREFIX):
        from common.robosuite_envs import make_robosuite_env

        return make_robosuite_env(env_id[len(ROBOSUITE_PREFIX) :], **options)
    if env_id.startswith("Fetch"):
        import gymnasium as gym

        _quiet_gymnasium_robotics_import()
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        horizon = options.pop("horizon", None)
        for unsupported in ("robots", "controller", "control_freq"):
            if unsupported in options:
                raise ValueError(f"{unsupported}: not an option of {env_id} (robosuite tasks only)")
        kwargs: dict[str, Any] = dict(options)
        if horizon:
            kwargs["max_episode_steps"] = int(horizon)
        fast_obs = kwargs.pop("fast_obs", True)
        try:
            env = gym.make(env_id, **kwargs)
        except gym.error.Error as e:
            raise ValueError(f"env: cannot make {env_id!r}: {e}") from None
        return speed_up_fetch(env) if fast_obs else env
    raise ValueError(f"env: unknown environment id {env_id!r} (known: {', '.join(FETCH_IDS)}, robosuite:Lift, robosuite:TwoArmLift)")


def _quiet_gymnasium_robotics_import() -> None:
    """gymnasium-robotics prints a notice about Adroit reward versions to stderr on import, in every process; it does
    not concern the Fetch tasks, so drop it before the first import."""
    try:
        import farama_notifications

        farama_notifications.notifications.pop("gymnasium_robotics", None)
    except ImportError:
        pass


class _CachedJointUtils:
    """gymnasium-robotics' `mujoco_utils` with `robot_get_obs` served from joint addresses looked up once.

    The stock version looks every robot joint up by name on every step (about 40% of a Fetch step); this returns the
    same arrays (bit-identical, tested) by fancy-indexing qpos / qvel. Every other function is the original's.
    """

    def __init__(self, base, model, joint_names) -> None:
        import mujoco

        self._base = base
        qpos: list[int] = []
        qvel: list[int] = []
        widths = {mujoco.mjtJoint.mjJNT_FREE: (7, 6), mujoco.mjtJoint.mjJNT_BALL: (4, 3)}
        for name in joint_names:
            if not name.startswith("robot"):
                continue
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            nq, nv = widths.get(model.jnt_type[jid], (1, 1))
            qpos += range(model.jnt_qposadr[jid], model.jnt_qposadr[jid] + nq)
            qvel += range(model.jnt_dofadr[jid], model.jnt_dofadr[jid] + nv)
        self._qpos, self._qvel = np.array(qpos, np.int64), np.array(qvel, np.int64)

    def robot_get_obs(self, model, data, joint_names):
        return data.qpos[self._qpos], data.qvel[self._qvel]

    def __getattr__(self, name: str):
        return getattr(self._base, name)


def speed_up_fetch(env):
    """Install `_CachedJointUtils` on a gymnasium-robotics Fetch env (a no-op on anything else)."""
    u = env.unwrapped
    if hasattr(u, "_utils") and hasattr(u, "_model_names") and not isinstance(u._utils, _CachedJointUtils):
        u._utils = _CachedJointUtils(u._utils, u.model, u._model_names.joint_names)
    return env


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
