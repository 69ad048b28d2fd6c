"""How coop-rl sets robosuite tasks up: composite controller configs, the task classes with goal markers, start
poses and the scripted motions used at reset (the Lift start adjustment and grasped starts).

The functions taking a `RobosuiteGoalEnv` drive its arm through the env's own controller; they are used by
`make_robosuite_env` and `RobosuiteGoalEnv.reset` (common/envs/robosuite.py).
"""

from __future__ import annotations

import copy
import logging
from typing import TYPE_CHECKING, Any

import numpy as np

from common.envs.quiet import quiet_robosuite_import

if TYPE_CHECKING:
    from common.envs.robosuite import RobosuiteGoalEnv, TaskConfig

CONTROLLERS = ("osc_position", "osc_pose")
ACTION_FRAMES = ("world", "base")


def controller_configs(controller: str, robots: list[str], action_frame: str = "world") -> list[dict]:
    """robosuite 1.5 composite (BASIC) controller configs, one per robot: the robot's default composite config with
    every arm driven by the `controller` part controller (OSC_POSITION: 3-D delta position, OSC_POSE: 6-D delta pose)
    plus a 1-D GRIP gripper. `action_frame`: "world" (deltas in world axes, like Fetch; default here) or "base"
    (each robot's base frame, robosuite's default)."""
    quiet_robosuite_import()
    from robosuite.controllers import load_part_controller_config
    from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config
    from robosuite.models.robots.robot_model import REGISTERED_ROBOTS

    name = controller.lower()
    if name not in CONTROLLERS:
        raise ValueError(f"controller: unknown {controller!r} (known: {', '.join(CONTROLLERS)})")
    if action_frame not in ACTION_FRAMES:
        raise ValueError(f"action_frame: unknown {action_frame!r} (known: {', '.join(ACTION_FRAMES)})")
    part = load_part_controller_config(default_controller=name.upper())
    part["input_ref_frame"] = action_frame
    configs = []
    logger = logging.getLogger("robosuite_logs")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))  # robosuite logs every config file it loads at INFO
    try:
        for robot in robots:
            if robot not in REGISTERED_ROBOTS:
                raise ValueError(f"robots: unknown robot {robot!r}")
            arms = REGISTERED_ROBOTS[robot].arms
            configs.append(refactor_composite_controller_config(copy.deepcopy(part), robot, arms))
    finally:
        logger.setLevel(level)
    return configs


# The gallery camera (`coop eval --camera tableview`, the default for robosuite frames): in front of the table,
# looking down at its centre, close enough that the object and the goal markers are more than a few pixels, wide
# enough for both arms of TwoArmLift and goals 0.25 m above the table (robosuite's frontview is 1.6 m away;
# agentview crops the second arm's goal).
TABLE_CAMERA = {"name": "tableview", "pos": (0.95, 0.0, 1.30), "target": (0.0, 0.0, 0.93), "fovy": 45.0}


def look_at_xyaxes(pos, target) -> tuple[float, ...]:
    """MuJoCo camera `xyaxes` (its x then y axis in world coordinates) for a camera at `pos` looking at `target`,
    world z up on screen: MuJoCo cameras look along their -z axis."""
    forward = np.asarray(target, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return tuple(float(v) for v in (*x, *y))


def goal_site_class(base: type, n_sites: int) -> type:
    """A subclass of a robosuite task whose model has `n_sites` visual-only goal markers (mocap bodies holding one
    sphere site each: no geoms, no joints, so no effect on the physics) and the `TABLE_CAMERA`."""
    import xml.etree.ElementTree as ET

    from robosuite.utils.mjcf_utils import new_body, new_site

    cam = TABLE_CAMERA
    camera_attrib = {
        "name": cam["name"],
        "mode": "fixed",
        "pos": " ".join(f"{v:g}" for v in cam["pos"]),
        "xyaxes": " ".join(f"{v:.6f}" for v in look_at_xyaxes(cam["pos"], cam["target"])),
        "fovy": f"{cam['fovy']:g}",
    }

    def _load_model(self) -> None:
        base._load_model(self)
        for i in range(n_sites):
            body = new_body(name=f"coop_goal{i}", mocap="true")
            body.append(new_site(name=f"coop_goal{i}_site", rgba=(0.1, 0.9, 0.1, 0.5), size=(0.02,), type="sphere"))
            self.model.worldbody.append(body)
        self.model.worldbody.append(ET.Element("camera", attrib=camera_attrib))

    return type(f"CoopGoal{base.__name__}", (base,), {"_load_model": _load_model})


def adjust_two_arm_start(rs_env: Any, config: TaskConfig) -> None:
    """Apply `TaskConfig.pot_yaw_range` and `wrist_offset` (takes effect from the next reset)."""
    rs_env.placement_initializer.rotation = (np.pi - config.pot_yaw_range, np.pi + config.pot_yaw_range)
    for robot in rs_env.robots:
        qpos = np.array(robot.init_qpos, dtype=np.float64)
        ends = [len(qpos) - 1] if len(robot.arms) == 1 else [robot._joint_split_idx - 1, len(qpos) - 1]
        qpos[ends] += config.wrist_offset
        robot.init_qpos = qpos


def drive_grip_site(env: RobosuiteGoalEnv, target, tol: float, gain: float, max_steps: int) -> tuple[int, bool]:
    """Step arm 0's position controller (gripper open) towards `target()` (re-read every step) until its grip site is
    within `tol`; a step moves by clip((target - site) / gain, -1, 1). Returns (control steps taken, reached)."""
    rs, site, sl = env.robosuite_env, env._arm_refs[0]["site"], env.action_slices[0]
    action = np.zeros(env.action_space.shape[0])
    action[sl.stop - 1] = -1.0  # open
    for steps in range(max_steps):
        err = target() - env._d.site_xpos[site]
        if np.linalg.norm(err) <= tol:
            return steps, True
        action[sl.start : sl.start + 3] = np.clip(err / gain, -1.0, 1.0)
        rs.step(action[env._rs_order])
    return max_steps, False


def adjust_lift_start(env: RobosuiteGoalEnv, height: float, max_steps: int = 80) -> None:
    """Move the arm's start pose (robot.init_qpos) so that the grip site starts `height` above the table centre.

    Drives the hand there once with the env's own position controller (gripper open, no initialisation noise) and keeps
    the joint angles it ends at; every later reset starts from them, with robosuite's usual joint noise. Deterministic.
    """
    rs = env.robosuite_env
    robot, ref = env._arms[0][0], env._arm_refs[0]
    noise = robot.initialization_noise
    robot.initialization_noise = {**noise, "magnitude": 0.0}
    try:
        rs.reset()
        target = np.array(rs.table_offset, dtype=np.float64) + np.array([0.0, 0.0, height])
        drive_grip_site(env, lambda: target, tol=0.002, gain=0.05, max_steps=max_steps)
        robot.init_qpos = np.array(env._d.qpos[ref["qpos"]], dtype=np.float64)
    finally:
        robot.initialization_noise = noise


def scripted_grasp(env: RobosuiteGoalEnv, max_steps: int = 40, close_steps: int = 6) -> bool:
    """Drive arm 0's grip site onto the cube (gripper open), then close the gripper for `close_steps` control steps,
    all within `max_steps`. Returns whether it reached the cube and closed on it in time."""
    approach, reached = drive_grip_site(env, lambda: env._d.xpos[env._body_id], tol=0.008, gain=0.04, max_steps=max_steps)
    left = max_steps - approach
    if reached:
        sl = env.action_slices[0]
        action = np.zeros(env.action_space.shape[0])
        action[sl.stop - 1] = 1.0  # close, arm still
        for _ in range(min(close_steps, left)):
            env.robosuite_env.step(action[env._rs_order])
    env.robosuite_env.sim.forward()
    return reached and left > close_steps


_TASK_CLASSES: dict[str, type] = {}


def task_class(task: str) -> type:
    if task not in _TASK_CLASSES:
        quiet_robosuite_import()
        from robosuite.environments.manipulation.lift import Lift
        from robosuite.environments.manipulation.two_arm_lift import TwoArmLift

        base = {"Lift": Lift, "TwoArmLift": TwoArmLift}[task]
        _TASK_CLASSES[task] = goal_site_class(base, 1 if task == "Lift" else 2)
    return _TASK_CLASSES[task]
