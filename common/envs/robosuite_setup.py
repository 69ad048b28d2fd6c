"""How coop-rl sets robosuite tasks up: composite controller configs, the task classes with goal markers, start
poses and the scripted motions used at reset (the Lift and TwoArmLift start adjustments and grasped starts, one or
several arms driven together).

The functions taking a `RobosuiteGoalEnv` drive its arm through the env's own controller; they are used by
`make_robosuite_env` and `RobosuiteGoalEnv.reset` (common/envs/robosuite.py). That module imports this one, so this
one names what it uses of the env and of its `TaskConfig` by protocol (`ScriptedEnv`, `TwoArmStart`), not by import.
"""

from __future__ import annotations

import contextlib
import copy
import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

import numpy as np

from common.envs.quiet import quiet_robosuite_import


class ScriptedEnv(Protocol):
    """What the start adjustments and scripted motions here use of a `common.envs.robosuite.RobosuiteGoalEnv`."""

    robosuite_env: Any
    task: str
    n_arms: int
    held_arms: tuple[int, ...]
    action_space: Any
    action_slices: Any
    _arms: list
    _arm_refs: list
    _body_id: int
    _d: Any
    _point_sites: list[int]
    _rs_order: np.ndarray

    def step_robosuite(self, rs_action: np.ndarray) -> None: ...


class TwoArmStart(Protocol):
    """The TwoArmLift start of a `common.envs.robosuite.TaskConfig`, as `adjust_two_arm_start` applies it."""

    @property
    def pot_yaw_range(self) -> float: ...

    @property
    def wrist_offset(self) -> float: ...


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
TABLE_CAMERA = {"name": "tableview", "pos": (1.1, 0.0, 1.3), "target": (0.0, 0.0, 1.0), "fovy": 45.0}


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


def adjust_two_arm_start(rs_env: Any, config: TwoArmStart) -> None:
    """Apply `TaskConfig.pot_yaw_range` and `wrist_offset` (takes effect from the next reset)."""
    rs_env.placement_initializer.rotation = (np.pi - config.pot_yaw_range, np.pi + config.pot_yaw_range)
    for robot in rs_env.robots:
        qpos = np.array(robot.init_qpos, dtype=np.float64)
        ends = [len(qpos) - 1] if len(robot.arms) == 1 else [robot._joint_split_idx - 1, len(qpos) - 1]
        qpos[ends] += config.wrist_offset
        robot.init_qpos = qpos


def drive_grip_sites(
    env: ScriptedEnv,
    arms: Sequence[int],
    targets: Callable[[], np.ndarray],
    tol: float,
    gain: float,
    max_steps: int,
    stall: float = 0.0,
    grip: float = -1.0,
) -> tuple[int, bool]:
    """Step the position controllers of `arms` together (their grip actions `grip`: -1 opens, 0 keeps the fingers
    where they are; every other arm's action zero)
    towards `targets()` (one row of 3 per arm, re-read every step) until every one of their grip sites is within
    `tol` of its target; a step moves arm k by clip((target_k - site_k) / gain, -1, 1). With `stall` > 0 it also
    stops once every site that is not yet within `tol` moved less than `stall` in the last step (blocked: a finger on
    a handle bar). Returns (control steps taken, reached within `tol`)."""
    sites = [env._arm_refs[i]["site"] for i in arms]
    slices = [env.action_slices[i] for i in arms]
    action = np.zeros(env.action_space.shape[0])
    for sl in slices:
        action[sl.stop - 1] = grip
    last = None
    for steps in range(max_steps):
        now = env._d.site_xpos[sites]
        far = np.linalg.norm(np.reshape(targets(), (len(sites), 3)) - now, axis=-1) > tol
        if not far.any():
            return steps, True
        if stall > 0.0 and last is not None and np.all(np.linalg.norm(now - last, axis=-1)[far] < stall):
            return steps, False
        last = now.copy()
        err = np.reshape(targets(), (len(sites), 3)) - now
        for sl, e in zip(slices, err, strict=True):
            action[sl.start : sl.start + 3] = np.clip(e / gain, -1.0, 1.0)
        env.step_robosuite(action[env._rs_order])
    return max_steps, False


@contextlib.contextmanager
def _without_start_noise(env: ScriptedEnv) -> Iterator[None]:
    """Every robot's joint initialisation noise off inside the block (restored on exit)."""
    robots = list(env.robosuite_env.robots)
    noises = [robot.initialization_noise for robot in robots]
    for robot, noise in zip(robots, noises, strict=True):
        robot.initialization_noise = {**noise, "magnitude": 0.0}
    try:
        yield
    finally:
        for robot, noise in zip(robots, noises, strict=True):
            robot.initialization_noise = noise


def _keep_start_joints(env: ScriptedEnv) -> None:
    """Every arm's current joint angles become its robot's `init_qpos` (a two-arm robot keeps both arms' parts)."""
    for robot in {id(r): r for r, _ in env._arms}.values():
        qpos = np.array(robot.init_qpos, dtype=np.float64)
        for (owner, arm), ref in zip(env._arms, env._arm_refs, strict=True):
            if owner is robot:
                part = robot._ref_joints_indexes_dict[arm]
                index = [robot._ref_joint_indexes.index(j) for j in part]
                qpos[index] = env._d.qpos[ref["qpos"]]
        robot.init_qpos = qpos


def adjust_lift_start(env: ScriptedEnv, height: float, max_steps: int = 80) -> None:
    """Move the arm's start pose (robot.init_qpos) so that the grip site starts `height` above the table centre.

    Drives the hand there once with the env's own position controller (gripper open, no initialisation noise) and keeps
    the joint angles it ends at; every later reset starts from them, with robosuite's usual joint noise. Deterministic.
    """
    rs = env.robosuite_env
    with _without_start_noise(env):
        rs.reset()
        target = np.array(rs.table_offset, dtype=np.float64) + np.array([0.0, 0.0, height])
        drive_grip_sites(env, (0,), lambda: target, tol=0.002, gain=0.05, max_steps=max_steps)
        _keep_start_joints(env)


def nominal_handle_positions(env: ScriptedEnv) -> np.ndarray:
    """TwoArmLift: the handle sites' positions ([2, 3], handle0 then handle1) with the pot at the centre of its
    placement range at its nominal yaw (pi), read from the simulator after a reset that places it there. Leaves the
    pot there (the next reset places it as usual)."""
    sampler = env.robosuite_env.placement_initializer
    saved = sampler.x_range, sampler.y_range, sampler.rotation
    sampler.x_range = [float(np.mean(saved[0]))] * 2
    sampler.y_range = [float(np.mean(saved[1]))] * 2
    sampler.rotation = float(np.mean(saved[2]))
    try:
        env.robosuite_env.reset()
    finally:
        sampler.x_range, sampler.y_range, sampler.rotation = saved
    env.robosuite_env.sim.forward()
    return np.array([env._d.site_xpos[s] for s in env._point_sites], dtype=np.float64)


def adjust_handle_start(env: ScriptedEnv, height: float, max_steps: int = 80) -> np.ndarray:
    """TwoArmLift: move both arms' start poses (init_qpos) so that each grip site starts `height` above its own
    handle's nominal position (`nominal_handle_positions`), like `adjust_lift_start`: the hands are driven there
    together once (position controllers, grippers open, no initialisation noise) and the joint angles they end at are
    kept; every later reset starts there with robosuite's joint noise. Deterministic. Returns the targets ([2, 3])."""
    with _without_start_noise(env):
        targets = nominal_handle_positions(env) + np.array([0.0, 0.0, height])
        arms = tuple(range(env.n_arms))
        drive_grip_sites(env, arms, lambda: targets, tol=0.002, gain=0.05, max_steps=max_steps)
        _keep_start_joints(env)
    return targets


FINGER_REACH = 0.03  # Panda, fingers open: each finger's collision box centre is about this far from the grip site


def handle_grasp_point(handle, pot_centre, bar_axis, finger_axis, reach: float = FINGER_REACH) -> np.ndarray:
    """Where to put the grip site to grasp a pot handle: the handle's site moved along its bar (`bar_axis`) so that
    the inner finger (the one `reach` along +-`finger_axis` towards `pot_centre`) comes down midway between the
    handle's two side bars. The fingers close along a fixed axis; with the pot turned by an angle a, the inner finger
    sits reach * sin(a) off the handle's centre line (1.5 cm at 30 deg) and lands on a side bar. Pure; world frame."""
    handle = np.asarray(handle, dtype=np.float64)
    bar = np.asarray(bar_axis, dtype=np.float64)
    bar = bar / np.linalg.norm(bar)
    finger = np.asarray(finger_axis, dtype=np.float64)
    inward = np.asarray(pot_centre, dtype=np.float64) - handle
    inner = finger if float(finger @ inward) >= 0.0 else -finger  # from the grip site to the inner finger
    return handle - reach * float(inner @ bar) * bar


def grasp_points(env: ScriptedEnv) -> list[tuple[int, Callable[[], np.ndarray]]]:
    """(arm, point) pairs that a grasped start closes on: Lift's arm on the cube's centre; TwoArmLift's arm i on
    handle i (`handle_grasp_point`). Arms in `env.held_arms` are left out (they are not driven)."""
    d = env._d
    if env.task == "Lift":
        pairs = [(0, lambda: d.xpos[env._body_id])]
    else:

        def handle_point(arm: int, site: int) -> np.ndarray:
            pot = env._body_id  # the pot's x axis runs along its handles' bars
            finger = d.site_xmat[env._arm_refs[arm]["site"]].reshape(3, 3)[:, 0]  # Panda: the fingers' closing axis
            return handle_grasp_point(d.site_xpos[site], d.xpos[pot], d.xmat[pot].reshape(3, 3)[:, 0], finger)

        pairs = [(i, lambda i=i, s=site: handle_point(i, s)) for i, site in enumerate(env._point_sites)]
    return [(arm, point) for arm, point in pairs if arm not in env.held_arms]


def scripted_grasp(
    env: ScriptedEnv,
    max_steps: int = 40,
    close_steps: int = 6,
    hover: float = 0.0,
    close_within: float = 0.0,
    grip: float = -1.0,
    hover_tol: float = 0.01,
) -> bool:
    """Drive the grip sites of the driven arms (`grasp_points`) together onto their points (grip action `grip`
    meanwhile: -1 opens the fingers, 0 keeps the reset's opening), first
    to `hover` above them when `hover` > 0 (so the fingers come down onto a handle instead of sweeping into it), then
    close the grippers for `close_steps` control steps, all within `max_steps`. With `close_within` > 0 the descent
    stops when the hands stop moving (a fingertip resting on a handle bar: pressing on would tip the pot) and the
    grippers close if every site is within `close_within` of its point. Returns whether every driven arm got there
    and closed in time (False when no arm is driven)."""
    pairs = grasp_points(env)
    if not pairs:
        return False
    arms = [arm for arm, _ in pairs]

    def points() -> np.ndarray:
        return np.array([point() for _, point in pairs], dtype=np.float64)

    used, reached = 0, True
    if hover > 0.0:
        lift = np.array([0.0, 0.0, hover])
        used, reached = drive_grip_sites(env, arms, lambda: points() + lift, hover_tol, 0.04, max_steps, grip=grip)
    if reached:
        stall = 0.001 if close_within > 0.0 else 0.0
        steps, reached = drive_grip_sites(env, arms, points, 0.008, 0.04, max_steps - used, stall=stall, grip=grip)
        used += steps
        if not reached and close_within > 0.0:
            sites = [env._arm_refs[i]["site"] for i in arms]
            reached = bool(np.all(np.linalg.norm(points() - env._d.site_xpos[sites], axis=-1) < close_within))
    left = max_steps - used
    if reached:
        action = np.zeros(env.action_space.shape[0])
        for arm in arms:
            action[env.action_slices[arm].stop - 1] = 1.0  # close, arm still
        for _ in range(min(close_steps, left)):
            env.step_robosuite(action[env._rs_order])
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


# robosuite recomputes a composite controller's action limits (concatenating every part controller's input range)
# each time a robot's `action_dim` or `action_limits` is read: three times per robot per simulation substep, 25
# substeps per control step at 20 Hz, about 9% of a TwoArmLift step (docs/performance.md, finding 14). The limits
# come from the controllers' configured input ranges, and robosuite builds a new composite controller at every robot
# reset, so keeping them on the controller instance returns the same values. Returned read-only, so a caller that
# wrote into them would fail loudly instead of changing the next step's limits.
_MEMO_ATTR = "_coop_action_limits"
_ORIGINAL_LIMITS: dict[type, property] = {}


def _memoised(fget: Callable[[Any], tuple[np.ndarray, np.ndarray]], key: str) -> property:
    def action_limits(self: Any) -> tuple[np.ndarray, np.ndarray]:
        limits = self.__dict__.get(key)
        if limits is None:
            low, high = (np.array(x, dtype=np.float64) for x in fget(self))
            low.setflags(write=False)
            high.setflags(write=False)
            limits = self.__dict__[key] = (low, high)
        return limits

    return property(action_limits, doc="Action limits, computed once per controller instance (coop-rl).")


def _subclasses(cls: type) -> list[type]:
    out, todo = [], [cls]
    while todo:
        c = todo.pop()
        out.append(c)
        todo.extend(c.__subclasses__())
    return out


def memoise_action_limits(enable: bool = True) -> None:
    """Keep each robosuite composite controller's action limits once computed (`enable=False` restores robosuite's
    own properties; used by the benchmark's baseline and the tests). Applies to every composite controller class
    loaded so far, each under its own key (a subclass's limits extend its base's through `super()`)."""
    quiet_robosuite_import()
    from robosuite.controllers.composite.composite_controller import CompositeController

    for cls in _subclasses(CompositeController):
        if enable and cls not in _ORIGINAL_LIMITS and isinstance(cls.__dict__.get("action_limits"), property):
            _ORIGINAL_LIMITS[cls] = cls.__dict__["action_limits"]
            cls.action_limits = _memoised(_ORIGINAL_LIMITS[cls].fget, f"{_MEMO_ATTR}_{cls.__qualname__}")
        elif not enable and cls in _ORIGINAL_LIMITS:
            cls.action_limits = _ORIGINAL_LIMITS.pop(cls)
