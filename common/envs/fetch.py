"""gymnasium-robotics Fetch tasks (Reach, Push, PickAndPlace, Slide), built through gymnasium with a faster
observation path."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.envs.quiet import quiet_gymnasium_robotics_import


def make_fetch_env(env_id: str, **options: Any):
    """`gym.make(env_id)` for a Fetch id; `horizon` sets `max_episode_steps`, `fast_obs` (default True) installs
    `speed_up_fetch`, `render_camera` names the model camera that `render()` uses (default: gymnasium's free camera),
    other options go to the environment."""
    import gymnasium as gym

    quiet_gymnasium_robotics_import()
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    horizon = options.pop("horizon", None)
    for unsupported in ("robots", "controller", "control_freq", "held_arms"):
        if unsupported in options:
            raise ValueError(f"{unsupported}: not an option of {env_id} (robosuite tasks only)")
    kwargs: dict[str, Any] = dict(options)
    if horizon:
        kwargs["max_episode_steps"] = int(horizon)
    fast_obs = kwargs.pop("fast_obs", True)
    camera = kwargs.pop("render_camera", None)
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise ValueError(f"env: cannot make {env_id!r}: {e}") from None
    if camera:
        set_render_camera(env, camera)
    return speed_up_fetch(env) if fast_obs else env


def set_render_camera(env, name: str) -> None:
    """Render a Fetch env from the model camera `name`; an unknown name is a ValueError listing the cameras."""
    import mujoco

    u = env.unwrapped
    cameras = [mujoco.mj_id2name(u.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(u.model.ncam)]
    if name not in cameras:
        raise ValueError(f"camera: {name!r} is not a camera of {env.spec.id} (cameras: {', '.join(cameras)})")
    u.mujoco_renderer.camera_id = cameras.index(name)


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
