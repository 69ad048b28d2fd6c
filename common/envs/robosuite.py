"""robosuite Lift and TwoArmLift as goal-conditioned gymnasium environments (Fetch-style, for HER).

`make_robosuite_env("Lift" | "TwoArmLift", ...)` returns a `RobosuiteGoalEnv`: dict observations (``observation``,
``achieved_goal``, ``desired_goal``, all float32), a Box action in [-1, 1], sparse -1/0 rewards from the vectorised
`compute_reward`, fixed-length episodes (``truncated`` at `horizon`, never ``terminated``).

Goals (distance threshold 0.05 m, success = strictly closer than the threshold):

* Lift: ``achieved_goal`` = cube centre (3-D). ``desired_goal`` = a target for the cube, x, y uniform in the table
  centre +- 0.15 m; with probability 0.5 on the table (cube resting height), else 0 to 0.20 m above it (like Fetch
  PickAndPlace). Goals closer than the threshold to the initial cube are resampled.
* TwoArmLift: ``achieved_goal`` = both pot handles' positions (6-D, handle0 then handle1; handle ``i`` is arm ``i``'s).
  ``desired_goal`` = the handles' positions at reset, both raised by the same height drawn from U(0.15, 0.25) m.
  Success needs *each* handle within the threshold of its target and the handles' height difference within
  `level_tolerance` (0.03 m) of the goal's, i.e. a level lift, so a one-armed (tilting) lift never reaches it;
  success implies the pot was lifted by about 0.10 m or more (which is also robosuite's own success test).

robosuite's `_check_success()` is reported as ``info["robosuite_success"]``. See docs/robosuite.md.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec as GymEnvSpec

from common.envs.quiet import quiet_robosuite_import
from common.envs.robosuite_fast import FastStep
from common.envs.robosuite_setup import (
    adjust_handle_start,
    adjust_lift_start,
    adjust_two_arm_start,
    controller_configs,
    memoise_action_limits,
    scripted_grasp,
    task_class,
)

TASKS = ("Lift", "TwoArmLift")
ROBOSUITE_STEPS = ("fast", "native")  # `robosuite_step`: FastStep (common/envs/robosuite_fast.py) or robosuite's own
DEFAULT_HORIZON = {"Lift": 100, "TwoArmLift": 100}
DEFAULT_ROBOTS = {"Lift": ["Panda"], "TwoArmLift": ["Panda", "Panda"]}
DISTANCE_THRESHOLD = 0.05
LIFT_GOAL_XY_RANGE = 0.15
LIFT_GOAL_Z_MAX = 0.20
LIFT_GOAL_AIR_PROB = 0.5
TWOARM_LIFT_HEIGHT = (0.15, 0.25)
TWOARM_POT_YAW_RANGE = np.pi / 6
TWOARM_WRIST_OFFSET = np.pi / 2
LIFT_START_HEIGHT = 0.08
HANDLE_START_HEIGHT = 0.04
TWOARM_LEVEL_TOLERANCE = 0.03
# `scripted_grasp` keywords for grasped starts (docs/robosuite.md). TwoArmLift: both hands to 3 cm above their grasp
# points (within 4 mm), down onto them (stopping where a fingertip comes to rest on the bar within 2.5 cm), close for
# 8 control steps; 50 control steps at most (20 on average).
GRASP_START = {
    "Lift": {},
    "TwoArmLift": {"max_steps": 50, "close_steps": 8, "hover": 0.03, "hover_tol": 0.004, "close_within": 0.025},
}
RENDER_DEFAULTS = {"render_camera": "tableview", "render_width": 256, "render_height": 256}


@dataclass(frozen=True)
class TaskConfig:
    """Goal sampling, success and initial-state parameters (keyword options of `make_robosuite_env`)."""

    distance_threshold: float = DISTANCE_THRESHOLD
    goal_xy_range: float = LIFT_GOAL_XY_RANGE  # Lift: half-width of the x, y target square around the table centre
    goal_z_max: float = LIFT_GOAL_Z_MAX  # Lift: highest in-air target above the cube's resting height
    goal_air_prob: float = LIFT_GOAL_AIR_PROB  # Lift: probability that the target is in the air
    lift_height: tuple[float, float] = TWOARM_LIFT_HEIGHT  # TwoArmLift: range of the handles' target rise
    # TwoArmLift: the pot's yaw is drawn from pi +- pot_yaw_range (robosuite: pi/3), and each arm's last joint starts
    # wrist_offset rad further (robosuite: 0) so the default fingers close across the handle bars: with the
    # position-only controller the gripper cannot turn, and robosuite's own start only grasps near the range's ends.
    pot_yaw_range: float = TWOARM_POT_YAW_RANGE
    wrist_offset: float = TWOARM_WRIST_OFFSET
    # Lift: the hand starts over the table centre (where the cube is placed, +-3 cm), its grip site this high above
    # the table top (the cube's top is 0.04 m up), like Fetch's start pose over its object. None keeps robosuite's
    # start (0.18 m above and 0.11 m behind the cube), from which exploration noise never touches the cube.
    lift_start_height: float | None = LIFT_START_HEIGHT
    # TwoArmLift: each hand starts with its grip site this high above its handle's nominal position (pot at the
    # centre of its placement range, yaw pi), like lift_start_height. None keeps robosuite's start (grip sites about
    # 0.08 m above and 0.05 m inside the handles' nominal positions).
    handle_start_height: float | None = HANDLE_START_HEIGHT
    # TwoArmLift: success also needs the handles' height difference within this of the goal's (the task's goals are
    # level, so: a level lift). Part of compute_reward, a function of the 6-D (achieved, desired) goal pair.
    level_tolerance: float = TWOARM_LEVEL_TOLERANCE
    # Probability that a reset ends grasped (a scripted approach-and-close run before the episode's first step):
    # Lift: the cube between the closed fingers (about 17 control steps); TwoArmLift: both grippers closed on their
    # handles, the arms moving together (arms in held_arms are not driven). The HER paper's "start half of the
    # training episodes with the box already grasped" for pick-and-place. For training envs only; evaluation keeps 0.
    grasp_start_prob: float = 0.0


def goal_reward(
    achieved_goal: Any, desired_goal: Any, distance_threshold: float, level_tolerance: float | None = None
) -> np.ndarray:
    """The sparse goal reward, vectorised over leading dims (the goals broadcast): 0.0 where every 3-D block of the
    achieved goal is strictly within `distance_threshold` of the desired goal's and, with `level_tolerance`, the first
    two blocks' height difference (z0 - z1) is strictly within `level_tolerance` of the desired goal's; else -1.0.
    Measuring the tilt against the goal's own keeps "achieved goal == desired goal" a success for every relabelled
    goal, tilted or not; the task's own goals are level, so for them it is a level test. Returns float32."""
    ag = np.asarray(achieved_goal, dtype=np.float64)
    g = np.asarray(desired_goal, dtype=np.float64)
    diff = (ag - g).reshape(*np.broadcast_shapes(ag.shape, g.shape)[:-1], -1, 3)
    success = np.all(np.linalg.norm(diff, axis=-1) < distance_threshold, axis=-1)
    if level_tolerance is not None:
        tilt = diff[..., 0, 2] - diff[..., 1, 2]  # (ag_z0 - ag_z1) - (g_z0 - g_z1)
        success &= np.abs(tilt) < level_tolerance
    return success.astype(np.float32) - np.float32(1.0)


class RobosuiteGoalEnv(gym.Env):
    """A robosuite Lift / TwoArmLift task as a goal environment. Build it with `make_robosuite_env`.

    Attributes: `task`, `horizon` (episode length in steps), `distance_threshold`, `action_slices` (one `slice` of the
    action vector per arm, arm order), `held_arms`, `n_arms`, `robosuite_env` (the underlying robosuite env),
    `robosuite_step` ("fast": `FastStep`, robosuite's control law without its per-substep Python; "native":
    robosuite's own `env.step`) and `observation_layout()` (the (name, slice) list of the flat observation vector).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str,
        rs_env: Any,
        *,
        horizon: int,
        held_arms: tuple[int, ...] = (),
        config: TaskConfig | None = None,
        render_mode: str | None = None,
        render_camera: str = RENDER_DEFAULTS["render_camera"],
        render_width: int = 256,
        render_height: int = 256,
        seed: int | None = None,
        robosuite_step: str = "fast",
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: unsupported {render_mode!r} (only 'rgb_array')")
        self.task = task
        self.robosuite_env = rs_env
        self.horizon = int(horizon)
        self.config = config or TaskConfig()
        self.distance_threshold = float(self.config.distance_threshold)
        self.render_mode = render_mode
        self._render_args = (render_camera, int(render_width), int(render_height))
        if render_mode is not None:
            model = rs_env.sim.model
            cameras = [model.camera_id2name(i) for i in range(model.ncam)]
            if render_camera not in cameras:
                raise ValueError(f"camera: {render_camera!r} is not a camera of {task} (cameras: {', '.join(cameras)})")
        self.metadata = {**self.metadata, "render_fps": int(rs_env.control_freq)}
        self._m = rs_env.sim.model._model
        self._d = rs_env.sim.data._data

        # robosuite's observables are not used (observations are read from the sim after each step): disable them.
        for name in list(rs_env._observables):
            rs_env.modify_observable(name, "enabled", False)

        self._arms = [(robot, arm) for robot in rs_env.robots for arm in robot.arms]
        self.n_arms = len(self._arms)
        self._setup_actions()
        bad = [i for i in held_arms if not 0 <= int(i) < self.n_arms]
        if bad:
            raise ValueError(f"held_arms: {bad} out of range (this task has {self.n_arms} arms)")
        self.held_arms = tuple(sorted({int(i) for i in held_arms}))
        self._held_mask = np.zeros(self.action_space.shape[0], dtype=bool)
        for i in self.held_arms:
            self._held_mask[self.action_slices[i]] = True

        self._setup_references()
        if robosuite_step not in ROBOSUITE_STEPS:
            raise ValueError(f"robosuite_step: unknown {robosuite_step!r} (known: {', '.join(ROBOSUITE_STEPS)})")
        self.robosuite_step = robosuite_step
        self._fast = FastStep(rs_env) if robosuite_step == "fast" else None
        self._goal = np.zeros(self._goal_dim, dtype=np.float32)
        self._t = 0
        self._needs_reset = True
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        obs = self._observation_vector()
        self._layout = self._build_layout()
        assert sum(s.stop - s.start for _, s in self._layout) == obs.shape[0]
        box = spaces.Box(-np.inf, np.inf, shape=obs.shape, dtype=np.float32)
        goal_box = spaces.Box(-np.inf, np.inf, shape=(self._goal_dim,), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {"observation": box, "achieved_goal": goal_box, "desired_goal": copy.deepcopy(goal_box)}
        )

    # ----------------------------------------------------------------------------------------------------- setup
    def _setup_actions(self) -> None:
        """Our action = per arm [arm controller dims, gripper dims], arms in order; `_rs_index` maps it to
        robosuite's action vector (robots in order, each in its composite controller's part order)."""
        rs_index: list[int] = []
        self.action_slices: list[slice] = []
        self.arm_names: list[str] = []
        offset = 0
        for robot_index, robot in enumerate(self.robosuite_env.robots):
            split = robot.composite_controller._action_split_indexes
            parts = {robot_arm: [] for robot_arm in robot.arms}
            for part, (lo, hi) in split.items():
                owner = part[: -len("_gripper")] if part.endswith("_gripper") else part
                if owner not in parts:
                    if hi > lo:
                        raise ValueError(f"robots: {robot.name} has a controlled part {part!r}; only fixed-base arms")
                    continue
                parts[owner].extend(range(offset + lo, offset + hi))
            for robot_arm in robot.arms:
                start = len(rs_index)
                rs_index.extend(parts[robot_arm])
                self.action_slices.append(slice(start, len(rs_index)))
                self.arm_names.append(f"robot{robot_index}_{robot_arm}")
            offset += robot.action_dim
        assert sorted(rs_index) == list(range(self.robosuite_env.action_dim))
        self._rs_index = np.asarray(rs_index)
        self._rs_order = np.argsort(self._rs_index)  # our vector -> robosuite vector: ours[_rs_order]
        n = len(rs_index)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)

    def _setup_references(self) -> None:
        env, m = self.robosuite_env, self._m
        self._arm_refs = []
        for robot, arm in self._arms:
            joints = robot._ref_joints_indexes_dict[arm]
            gripper = robot._ref_joints_indexes_dict.get(robot.get_gripper_name(arm), [])
            self._arm_refs.append(
                {
                    "qpos": np.array([m.jnt_qposadr[j] for j in joints]),
                    "qvel": np.array([m.jnt_dofadr[j] for j in joints]),
                    "gqpos": np.array([m.jnt_qposadr[j] for j in gripper], dtype=int),
                    "gqvel": np.array([m.jnt_dofadr[j] for j in gripper], dtype=int),
                    "site": int(robot.eef_site_id[arm]),
                }
            )
        if self.task == "Lift":
            self._body_id = int(env.cube_body_id)
            self._point_sites: list[int] = []
            self._goal_dim = 3
        else:
            self._body_id = int(env.pot_body_id)
            self._point_sites = [int(env.handle0_site_id), int(env.handle1_site_id)]
            self._goal_dim = 6
        n_goal_sites = self._goal_dim // 3
        bodies = [env.sim.model.body_name2id(f"coop_goal{i}") for i in range(n_goal_sites)]
        self._goal_mocap_ids = [int(self._m.body_mocapid[b]) for b in bodies]
        self._vel = np.zeros(6)

    def _build_layout(self) -> list[tuple[str, slice]]:
        sizes: list[tuple[str, int]] = []
        for i, ref in enumerate(self._arm_refs):
            nj, ng = len(ref["qpos"]), len(ref["gqpos"])
            target = "cube" if self.task == "Lift" else f"handle{i}"
            for name, size in (
                ("joint_pos_sin", nj),
                ("joint_pos_cos", nj),
                ("joint_vel", nj),
                ("eef_pos", 3),
                ("eef_rot6", 6),
                ("eef_linvel", 3),
                ("gripper_qpos", ng),
                ("gripper_qvel", ng),
                (f"eef_to_{target}", 3),
            ):
                sizes.append((f"arm{i}/{name}", size))
        obj = "cube" if self.task == "Lift" else "pot"
        for name, size in (("pos", 3), ("rot6", 6), ("linvel", 3), ("angvel", 3)):
            sizes.append((f"{obj}/{name}", size))
        for i in range(len(self._point_sites)):
            sizes.append((f"handle{i}/pos", 3))
        layout, start = [], 0
        for name, size in sizes:
            layout.append((name, slice(start, start + size)))
            start += size
        return layout

    def observation_layout(self) -> list[tuple[str, slice]]:
        """The flat ``observation`` vector as (name, slice) pairs in order. Per arm ``arm{i}/``: joint_pos_sin,
        joint_pos_cos, joint_vel (rad/s), eef_pos (world, m), eef_rot6 (first two columns of the eef rotation
        matrix), eef_linvel (m/s), gripper_qpos, gripper_qvel, eef_to_<target> (target minus eef position; target =
        the cube for Lift, the arm's own handle for TwoArmLift). Then the object (``cube/`` or ``pot/``): pos, rot6,
        linvel, angvel (world frame), and for TwoArmLift ``handle0/pos``, ``handle1/pos``."""
        return list(self._layout)

    # ----------------------------------------------------------------------------------------------------- state
    def _achieved_goal(self) -> np.ndarray:
        d = self._d
        if self.task == "Lift":
            return d.xpos[self._body_id].astype(np.float32)
        return np.concatenate([d.site_xpos[s] for s in self._point_sites]).astype(np.float32)

    def _observation_vector(self) -> np.ndarray:
        m, d, vel = self._m, self._d, self._vel
        parts: list[np.ndarray] = []
        obj_pos = d.xpos[self._body_id]
        for i, ref in enumerate(self._arm_refs):
            q = d.qpos[ref["qpos"]]
            eef = d.site_xpos[ref["site"]]
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, ref["site"], vel, 0)
            target = obj_pos if self.task == "Lift" else d.site_xpos[self._point_sites[i]]
            parts += [
                np.sin(q),
                np.cos(q),
                d.qvel[ref["qvel"]],
                eef,
                d.site_xmat[ref["site"]].reshape(3, 3)[:, :2].ravel(),
                vel[3:].copy(),
                d.qpos[ref["gqpos"]],
                d.qvel[ref["gqvel"]],
                target - eef,
            ]
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, self._body_id, vel, 0)
        parts += [obj_pos, d.xmat[self._body_id].reshape(3, 3)[:, :2].ravel(), vel[3:].copy(), vel[:3].copy()]
        parts += [d.site_xpos[s] for s in self._point_sites]
        return np.concatenate(parts).astype(np.float32)

    def _get_obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self._observation_vector(),
            "achieved_goal": self._achieved_goal(),
            "desired_goal": self._goal.copy(),
        }

    def _sample_goal(self, achieved: np.ndarray) -> np.ndarray:
        rng, cfg, env = self.np_random, self.config, self.robosuite_env
        if self.task == "TwoArmLift":
            rise = rng.uniform(*cfg.lift_height)
            return (achieved.astype(np.float64) + np.tile([0.0, 0.0, rise], 2)).astype(np.float32)
        table = np.asarray(env.model.mujoco_arena.table_offset, dtype=np.float64)
        rest_z = table[2] + float(env.cube.size[2])
        for _ in range(100):
            goal = np.empty(3)
            goal[:2] = table[:2] + rng.uniform(-cfg.goal_xy_range, cfg.goal_xy_range, size=2)
            goal[2] = rest_z + (rng.uniform(0.0, cfg.goal_z_max) if rng.uniform() < cfg.goal_air_prob else 0.0)
            if np.linalg.norm(goal - achieved) >= self.distance_threshold:
                break
        return goal.astype(np.float32)

    # ------------------------------------------------------------------------------------------------ gym API
    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any = None) -> np.ndarray:
        """Sparse reward, vectorised over leading dims: 0.0 where every goal point (3-D block) is strictly within
        `distance_threshold` of its target and, for TwoArmLift, the two handles' height difference is strictly within
        `level_tolerance` of the goal's; else -1.0. Returns float32 of the batch shape (0-d for one goal)."""
        level = self.config.level_tolerance if self.task == "TwoArmLift" else None
        return goal_reward(achieved_goal, desired_goal, self.distance_threshold, level)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        env = self.robosuite_env
        if seed is not None:  # reseed robosuite's generator in place (its samplers and robots hold references)
            env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        env.reset()
        p = self.config.grasp_start_prob
        if p > 0.0 and self.np_random.uniform() < p:
            scripted_grasp(self, **GRASP_START[self.task])
        self._t = 0
        self._needs_reset = False
        self._goal = self._sample_goal(self._achieved_goal())
        for i, mocap in enumerate(self._goal_mocap_ids):
            self._d.mocap_pos[mocap] = self._goal[3 * i : 3 * i + 3]
        env.sim.forward()
        obs = self._get_obs()
        return obs, self._info(obs)

    def executed_action(self, action: Any) -> np.ndarray:
        """The action `step(action)` executes: clipped to [-1, 1], the slices of `held_arms` zeroed (a new float64
        array of the action space's shape; `action` is not modified). What an actor should store as the action."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.action_space.shape), -1.0, 1.0)
        a[self._held_mask] = 0.0
        return a

    def step(self, action: Any):
        if self._needs_reset:
            raise RuntimeError("step() called before reset()")
        a = self.executed_action(action)
        self.step_robosuite(a[self._rs_order])
        self._t += 1
        obs = self._get_obs()
        info = self._info(obs)
        reward = info["is_success"] - 1.0  # compute_reward's sparse -1 / 0, computed once in _info
        return obs, reward, False, self._t >= self.horizon, info

    def step_robosuite(self, rs_action: np.ndarray) -> None:
        """One control step of the simulator with a robosuite-ordered action, on this env's `robosuite_step` path,
        then the kinematics refreshed (lite physics leaves them one substep stale; native: mj_forward, fast: the
        kinematic part of it, `FastStep.refresh`). The episode's step count is not advanced (the scripted start
        motions use this too)."""
        if self._fast is not None:
            self._fast.step(rs_action)
            self._fast.refresh()
        else:
            self.robosuite_env.step(rs_action)
            self.robosuite_env.sim.forward()

    def _info(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        r = self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None)
        return {"is_success": float(r == 0), "robosuite_success": bool(self.robosuite_env._check_success())}

    # ------------------------------------------------------------------------------------- recorded demonstrations
    def robosuite_action(self, action: Any) -> np.ndarray:
        """Our action vector(s) [..., a] in robosuite's own order (what `robosuite_env.step` and demonstration files
        take)."""
        return np.asarray(action)[..., self._rs_order]

    def action_from_robosuite(self, rs_action: Any) -> np.ndarray:
        """The inverse of `robosuite_action`: robosuite-ordered action(s) [..., a] in our per-arm order."""
        return np.asarray(rs_action)[..., self._rs_index]

    def observation_from_state(self, flat_state: Any) -> np.ndarray:
        """The observation vector of a flattened MuJoCo state (robosuite's ``sim.get_state().flatten()``, as its
        demonstration files store them): the state is set into this env's simulator, followed by an mj_forward."""
        sim = self.robosuite_env.sim
        flat_state = np.asarray(flat_state, dtype=np.float64)
        size = sim.get_state().flatten().shape[0]
        if flat_state.shape != (size,):
            raise ValueError(f"state: this env's flattened MuJoCo state has {size} numbers, got shape {flat_state.shape}")
        sim.set_state_from_flattened(flat_state)
        sim.forward()
        return self._observation_vector()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        camera, width, height = self._render_args
        frame = self.robosuite_env.sim.render(camera_name=camera, width=width, height=height)
        return np.ascontiguousarray(frame[::-1], dtype=np.uint8)

    def close(self) -> None:
        self.robosuite_env.close()


def arm_count(task: str, robots: list[str] | None = None) -> int:
    """How many arms `make_robosuite_env(task, robots=robots)` has (without building it): 1 for Lift, 2 for
    TwoArmLift with the default robots."""
    if task not in TASKS:
        raise ValueError(f"robosuite: unknown task {task!r} (known: {', '.join(TASKS)})")
    quiet_robosuite_import()
    from robosuite.models.robots.robot_model import REGISTERED_ROBOTS

    names = list(robots) if robots else list(DEFAULT_ROBOTS[task])
    unknown = [r for r in names if r not in REGISTERED_ROBOTS]
    if unknown:
        raise ValueError(f"robots: unknown robot {unknown[0]!r}")
    return sum(len(REGISTERED_ROBOTS[r].arms) for r in names)


def make_robosuite_env(
    task: str,
    *,
    robots: list[str] | None = None,
    controller: str = "osc_position",
    control_freq: int = 20,
    horizon: int | None = None,
    held_arms: tuple[int, ...] = (),
    seed: int | None = None,
    render_mode: str | None = None,
    robosuite_step: str = "fast",
    **extra: Any,
) -> RobosuiteGoalEnv:
    """Build robosuite `task` ("Lift" or "TwoArmLift") as a goal environment (see the module docstring).

    `robots`: robosuite robot names (default one Panda for Lift, two Pandas "opposed" for TwoArmLift). `controller`:
    "osc_position" (per arm dx, dy, dz, grip: 4-D, like Fetch) or "osc_pose" (dx, dy, dz, dax, day, daz, grip: 7-D).
    `horizon`: episode length in steps (default 100 for both: 5 s at 20 Hz; a scripted grasp-and-carry needs 40 to
    50 steps, as the OSC-driven hand moves at most ~1.2 cm per step). `held_arms`: arm indices whose action slice is
    forced to zero (the arm holds still; single-arm mode). `seed`: seeds robosuite's generator and the goal sampler
    (`reset(seed=k)` reseeds both). `render_mode="rgb_array"`: `render()` returns an HxWx3 uint8 frame (keywords
    render_camera, render_width, render_height; needs an off-screen GL, e.g. MUJOCO_GL=osmesa). `action_frame`:
    "world" (default) or "base" (see `controller_configs`). `robosuite_step`: "fast" (default: robosuite's control law
    computed by `FastStep` without robosuite's per-substep Python, the same dynamics) or "native" (robosuite's own
    `env.step`); start poses and grasped starts use the same path. Keywords of `TaskConfig` set goals and start states; any
    other keyword goes to the robosuite task constructor (as `robosuite.make` would).
    """
    if task not in TASKS:
        raise ValueError(f"robosuite: unknown task {task!r} (known: {', '.join(TASKS)})")
    quiet_robosuite_import()
    import robosuite  # noqa: F401  (import here: robosuite logs notices and picks a GL backend at import)

    memoise_action_limits()  # the same limits, computed once per controller (robosuite_setup.py)

    robots = list(robots) if robots else list(DEFAULT_ROBOTS[task])
    horizon = int(horizon) if horizon else DEFAULT_HORIZON[task]
    if horizon <= 0:
        raise ValueError(f"horizon: must be positive, got {horizon}")
    spec_kwargs = dict(task=task, robots=robots, controller=controller, control_freq=control_freq, horizon=horizon)
    spec_kwargs.update(held_arms=tuple(held_arms), robosuite_step=robosuite_step, **extra)
    config_keys = set(TaskConfig.__dataclass_fields__)
    config = TaskConfig(**{k: extra.pop(k) for k in list(extra) if k in config_keys})
    render = {k: extra.pop(k, v) for k, v in RENDER_DEFAULTS.items()}
    action_frame = extra.pop("action_frame", "world")
    configs = controller_configs(controller, robots, action_frame)  # validates robots and controller
    n_arms = arm_count(task, robots)
    bad = [i for i in held_arms if not 0 <= int(i) < n_arms]
    if bad:
        raise ValueError(f"held_arms: {bad} out of range ({task} with {robots} has {n_arms} arms)")
    kwargs: dict[str, Any] = dict(
        robots=robots,
        controller_configs=configs,
        control_freq=control_freq,
        horizon=horizon,
        ignore_done=True,
        hard_reset=False,
        has_renderer=False,
        has_offscreen_renderer=render_mode == "rgb_array",
        use_camera_obs=False,
        use_object_obs=True,
        reward_shaping=False,
        seed=seed,
    )
    kwargs.update(extra)
    rs_env = task_class(task)(**kwargs)
    if not 0.0 <= config.grasp_start_prob <= 1.0:
        raise ValueError(f"grasp_start_prob: must be in [0, 1], got {config.grasp_start_prob}")
    if config.level_tolerance <= 0.0:
        raise ValueError(f"level_tolerance: must be > 0, got {config.level_tolerance}")
    if task == "TwoArmLift":
        adjust_two_arm_start(rs_env, config)
    env = RobosuiteGoalEnv(
        task,
        rs_env,
        horizon=horizon,
        held_arms=tuple(held_arms),
        config=config,
        render_mode=render_mode,
        seed=seed,
        robosuite_step=robosuite_step,
        **render,
    )
    if task == "Lift" and config.lift_start_height is not None:
        adjust_lift_start(env, float(config.lift_start_height))
    if task == "TwoArmLift" and config.handle_start_height is not None:
        adjust_handle_start(env, float(config.handle_start_height))
    env.spec = GymEnvSpec(
        id=f"robosuite:{task}",
        entry_point="common.envs.robosuite:make_robosuite_env",
        max_episode_steps=horizon,
        kwargs=spec_kwargs,
    )
    return env
