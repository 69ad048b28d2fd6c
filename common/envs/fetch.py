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
    grasp_given = "grasp_start_prob" in kwargs  # given (even 0): the wrapper is built, so a schedule can raise it
    grasp_start_prob = float(kwargs.pop("grasp_start_prob", 0.0))
    if grasp_start_prob and env_id not in GRASP_START_IDS:
        raise ValueError(f"grasp_start_prob: only {', '.join(GRASP_START_IDS)} start episodes grasped, not {env_id}")
    if not 0.0 <= grasp_start_prob <= 1.0:
        raise ValueError(f"grasp_start_prob: must be in [0, 1], got {grasp_start_prob}")
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise ValueError(f"env: cannot make {env_id!r}: {e}") from None
    if camera:
        set_render_camera(env, camera)
    env = speed_up_fetch(env) if fast_obs else env
    wrap = grasp_start_prob > 0.0 or (grasp_given and env_id in GRASP_START_IDS)
    return FetchGraspStart(env, grasp_start_prob) if wrap else env


GRASP_START_IDS = ("FetchPickAndPlace-v4",)  # Fetch tasks whose object a grasped start can hold


def grasp_action(grip: np.ndarray, target: np.ndarray, gripper: float, gain: float = 10.0) -> np.ndarray:
    """One step of a proportional move of the grip site towards `target` (Fetch actions are 0.05 m per unit),
    with gripper command `gripper` (+1 open, -1 close). float32 [4], each entry in [-1, 1]."""
    move = np.clip(gain * (np.asarray(target, np.float64) - np.asarray(grip, np.float64)), -1.0, 1.0)
    return np.append(move, gripper).astype(np.float32)


class FetchGraspStart:
    """A training-episode start with the object already between the closed fingers, with probability `prob`: after
    the normal reset, a scripted approach (open, above the object, down onto it, close) runs on the unwrapped env, so
    its steps neither count towards the episode's length nor appear in it; the episode starts from where it ended,
    with the reset's goal. The HER paper's trick for pick-and-place (half of the training episodes start grasped);
    evaluation episodes never do (the evaluator builds its env without this option). Seeded by reset(seed=...)."""

    ABOVE = 0.04  # m above the object's centre before going down
    APPROACH_STEPS = 14  # at most, per phase
    CLOSE_STEPS = 4

    def __init__(self, env, prob: float) -> None:
        self.env, self.prob = env, float(prob)
        self._rng = np.random.default_rng()
        self.grasped = False  # whether the last reset started grasped

    def __getattr__(self, name: str):
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng([seed, 0x6A5])
        obs, info = self.env.reset(seed=seed, options=options)
        self.grasped = bool(self._rng.random() < self.prob)
        if self.grasped:
            obs = self._scripted_grasp(obs)
        return obs, info

    def step(self, action):
        return self.env.step(action)

    def _scripted_grasp(self, obs: dict) -> dict:
        u = self.env.unwrapped
        for phase in ("above", "down", "close"):
            steps = self.CLOSE_STEPS if phase == "close" else self.APPROACH_STEPS
            for _ in range(steps):
                grip, obj = obs["observation"][:3], obs["observation"][3:6]
                target = obj + np.array([0.0, 0.0, self.ABOVE if phase == "above" else 0.0])
                obs, *_ = u.step(grasp_action(grip, target, -1.0 if phase == "close" else 1.0))
                if phase != "close" and np.linalg.norm(obs["observation"][:3] - target) < 0.005:
                    break
        return obs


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
