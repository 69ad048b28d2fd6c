"""robosuite's control step without robosuite's per-substep Python: the same control law, one compiled pass per arm.

A robosuite 1.5 `env.step(action)` at 20 Hz control and a 500 Hz simulation runs 25 substeps; at each one every
robot's composite controller runs its part controllers in Python (reference-frame updates, Jacobians, the mass
matrix, OSC's operational-space matrices), which costs 6-8x the physics itself (docs/performance.md). `FastStep`
replaces that loop: per substep it calls MuJoCo's own C functions (`mj_step1`, `mj_jacSite`, `mj_fullM`,
`mj_step2`) and one numba-compiled pass over every arm, `control_arms`, that computes robosuite's OSC law:

    F   = kp * (goal_pos - p) - kd * v,       T = kp * e(goal_R, R) - kd * w        (e: robosuite's orientation_error)
    Lambda_x = pinv(J_x M^-1 J_x^T) for x in pos, ori, full;   N = I - M^-1 J^T Lambda_full J
    tau = J^T [Lambda_pos F; Lambda_ori T] + qfrc_bias + N^T M (10 (q0 - q) - 2 sqrt(10) dq)

clipped to the actuators' control range. What happens once per control step stays robosuite's own or is read from
its objects: the goal (`osc_goal`: robosuite's delta scaling, `goal_update_mode` "achieved", world or base frame, its
own axis-angle rotation), the gripper's action formatting (`gripper.format_action`, stateful for the Panda gripper)
and every gain, limit and initial joint configuration, read from the robot's current controllers at each step (robosuite
builds new controllers at every reset). Model, reset, placement, reward and success stay robosuite's.

Supported: fixed-base arms with OSC_POSITION / OSC_POSE ("fixed" impedance, no interpolator, no position or
orientation limits, lite physics) and robosuite's simple grip controller; anything else raises `ValueError` at
construction, so `--robosuite-step native` is the way for other set-ups.

Agreement with robosuite's step (tests/integration/test_robosuite_fast.py): the actuator commands equal robosuite's
within a relative 1e-9 from the same MjData state (measured worst 7e-12: sums in another order, and Cholesky inverses
where robosuite takes LU and SVD ones, which agree to about the condition number times 1e-16); trajectories without
contact agree to 1.2e-7 or better over 100 steps; with contact, MuJoCo's solver amplifies those last bits until
trajectories part, as rounding-sized noise parts robosuite from itself (chaos, not a different law).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from numba import njit  # installed with robosuite (its own controllers use it)

from common.envs.quiet import quiet_robosuite_import

NULLSPACE_KP = 10.0  # robosuite's nullspace_torques default gain (joint_kp)
ARM_CONTROLLERS = ("OSC_POSITION", "OSC_POSE")
GRIPPER_CONTROLLERS = ("JOINT_VELOCITY",)  # SimpleGripController.name (robosuite type "GRIP")

# Columns of the per-arm float parameter rows `control_arms` takes (one row per arm, n = the arm's joint count).
P_GOAL_POS, P_GOAL_ORI, P_KP, P_KD, P_UNCOUPLE, P_JOINTS = 0, 3, 12, 18, 24, 25  # then q0, ctrl_low, ctrl_high (n each)
# Columns of the per-arm int rows: the arm's dofs (n), qpos addresses (n), actuators (n), then its site id.
# Above this condition estimate of an operational-space matrix, its inverse is taken as robosuite takes it (SVD
# pseudo-inverse) instead of through its Cholesky factor: the two agree to about cond * 1e-16 relative.
CHOLESKY_MAX_COND = 1e6


@njit(cache=True)
def matmul(a: np.ndarray, b: np.ndarray, transpose_a: bool = False) -> np.ndarray:
    """a @ b (or a.T @ b) for the small matrices of the control law, as plain loops (BLAS calls cost more than the
    arithmetic at these sizes). `b` may be a vector."""
    rows = a.shape[1] if transpose_a else a.shape[0]
    inner = a.shape[0] if transpose_a else a.shape[1]
    if b.ndim == 1:
        out = np.zeros(rows)
        for i in range(rows):
            acc = 0.0
            for k in range(inner):
                acc += (a[k, i] if transpose_a else a[i, k]) * b[k]
            out[i] = acc
        return out.reshape(rows, 1)
    cols = b.shape[1]
    out = np.zeros((rows, cols))
    for i in range(rows):
        for k in range(inner):
            aik = a[k, i] if transpose_a else a[i, k]
            for j in range(cols):
                out[i, j] += aik * b[k, j]
    return out


@njit(cache=True)
def spd_inverse(a: np.ndarray) -> tuple[np.ndarray, float]:
    """The inverse of a symmetric positive definite matrix through its Cholesky factor L, and a condition estimate
    (max L_ii / min L_ii)^2 (a lower bound of the 2-norm condition); (NaNs, inf) if `a` is not positive definite."""
    n = a.shape[0]
    low = np.zeros((n, n))
    for j in range(n):
        acc = a[j, j]
        for k in range(j):
            acc -= low[j, k] * low[j, k]
        if not acc > 0.0:
            return np.full((n, n), np.nan), np.inf
        low[j, j] = np.sqrt(acc)
        for i in range(j + 1, n):
            acc = a[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            low[i, j] = acc / low[j, j]
    inv_low = np.zeros((n, n))  # L^-1 (lower triangular), by forward substitution
    for j in range(n):
        inv_low[j, j] = 1.0 / low[j, j]
        for i in range(j + 1, n):
            acc = 0.0
            for k in range(j, i):
                acc -= low[i, k] * inv_low[k, j]
            inv_low[i, j] = acc / low[i, i]
    out = np.zeros((n, n))  # A^-1 = L^-T L^-1
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for k in range(i, n):
                acc += inv_low[k, i] * inv_low[k, j]
            out[i, j] = acc
            out[j, i] = acc
    dmin, dmax = low[0, 0], low[0, 0]
    for j in range(1, n):
        dmin = min(dmin, low[j, j])
        dmax = max(dmax, low[j, j])
    return out, (dmax / dmin) ** 2


@njit(cache=True)
def opspace_inverse(a: np.ndarray) -> np.ndarray:
    """robosuite's pinv of an operational-space matrix inverse (J M^-1 J^T, symmetric positive semi-definite): its
    Cholesky inverse where well conditioned (`CHOLESKY_MAX_COND`), else the SVD pseudo-inverse robosuite uses."""
    inv, cond = spd_inverse(a)
    if cond > CHOLESKY_MAX_COND:
        return np.linalg.pinv(a)
    return inv


@njit(cache=True)
def control_arms(
    mass_full: np.ndarray,
    jac: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    qfrc_bias: np.ndarray,
    site_xpos: np.ndarray,
    site_xmat: np.ndarray,
    params: np.ndarray,
    index: np.ndarray,
    ctrl: np.ndarray,
) -> None:
    """robosuite 1.5's OperationalSpaceController.run_controller (fixed impedance, fixed base, no interpolator) for
    every arm, then the robot's clip to the actuators' control range, written into `ctrl`. A pure function of MjData
    arrays: `mass_full` mj_fullM of qM (nv x nv), `jac` each arm's mj_jacSite of its reference site (arms x 6 x nv:
    position rows, then rotation rows), qpos, qvel, qfrc_bias, site_xpos, site_xmat; `params` (arms x 25 + 3n floats:
    goal position, goal rotation (row-major), kp (6), kd (6), uncouple flag, initial joints q0, control low, control
    high) and `index` (arms x 3n + 1 ints: dofs, qpos addresses, actuators, site), per arm.

    With F = kp_p (goal_pos - p) - kd_p v and T = kp_o e(goal_R, R) - kd_o w (e = robosuite's orientation_error; the
    base of a fixed-base arm does not move, so robosuite's base velocities are exactly zero), M the arm's block of the
    mass matrix, J = [J_p; J_o] at the arm's dofs, Lambda_x = (J_x M^-1 J_x^T)^-1 and N = I - M^-1 J^T Lambda J:
    tau = J^T [Lambda_p F; Lambda_o T] + qfrc_bias + N^T M (10 (q0 - q) - 2 sqrt(10) dq), clipped."""
    n_arms = params.shape[0]
    nv = qvel.shape[0]
    n = (index.shape[1] - 1) // 3
    for arm in range(n_arms):
        p = params[arm]
        dofs = index[arm, 0:n]
        qadr = index[arm, n : 2 * n]
        act = index[arm, 2 * n : 3 * n]
        site = index[arm, 3 * n]
        mass = np.empty((n, n))
        j_full = np.empty((6, n))
        dq = np.empty(n)
        for a in range(n):
            dq[a] = qvel[dofs[a]]
            for b in range(n):
                mass[a, b] = mass_full[dofs[a], dofs[b]]
            for r in range(6):
                j_full[r, a] = jac[arm, r, dofs[a]]
        # the reference site's velocity (robosuite: the full Jacobian times qvel) and the desired wrench
        force = np.empty(6)
        for r in range(6):
            vel = 0.0
            for c in range(nv):
                vel += jac[arm, r, c] * qvel[c]
            force[r] = -vel * p[P_KD + r]
        for r in range(3):
            force[r] += (p[P_GOAL_POS + r] - site_xpos[site, r]) * p[P_KP + r]
        # orientation_error(desired, current) = 0.5 * sum_i cross(current[:, i], desired[:, i])
        for r in range(3):
            r1, r2 = (r + 1) % 3, (r + 2) % 3
            err = 0.0
            for i in range(3):
                err += site_xmat[site, 3 * r1 + i] * p[P_GOAL_ORI + 3 * r2 + i]
                err -= site_xmat[site, 3 * r2 + i] * p[P_GOAL_ORI + 3 * r1 + i]
            force[3 + r] += 0.5 * err * p[P_KP + 3 + r]
        # operational-space matrices (robosuite's opspace_matrices)
        mass_inv, _ = spd_inverse(mass)
        jm = matmul(j_full, mass_inv)  # J M^-1, 6 x n
        lambda_full_inv = matmul(jm, j_full.T.copy())
        wrench = np.empty(6)
        if p[P_UNCOUPLE] != 0.0:
            lambda_pos = opspace_inverse(np.ascontiguousarray(lambda_full_inv[0:3, 0:3]))
            lambda_ori = opspace_inverse(np.ascontiguousarray(lambda_full_inv[3:6, 3:6]))
            wrench[0:3] = matmul(lambda_pos, force[0:3].copy())[:, 0]
            wrench[3:6] = matmul(lambda_ori, force[3:6].copy())[:, 0]
        lambda_full = opspace_inverse(lambda_full_inv)
        if p[P_UNCOUPLE] == 0.0:
            wrench[:] = matmul(lambda_full, force)[:, 0]
        # nullspace torques (robosuite's nullspace_torques, joint_kp 10, critically damped)
        kv = np.sqrt(NULLSPACE_KP) * 2.0
        pose = np.empty(n)
        for a in range(n):
            pose[a] = NULLSPACE_KP * (p[P_JOINTS + a] - qpos[qadr[a]]) - kv * dq[a]
        pose_torques = matmul(mass, pose)[:, 0]
        jbar = matmul(jm, lambda_full, True)  # M^-1 J^T Lambda (M^-1 symmetric), n x 6
        nullspace = np.eye(n) - matmul(jbar, j_full)
        torques = matmul(j_full, wrench, True)[:, 0] + matmul(nullspace, pose_torques, True)[:, 0]
        for a in range(n):
            t = torques[a] + qfrc_bias[dofs[a]]
            ctrl[act[a]] = min(max(t, p[P_JOINTS + n + a]), p[P_JOINTS + 2 * n + a])


def osc_goal(
    controller: Any, ref_pos: np.ndarray, ref_ori: np.ndarray, scaled_delta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The world-frame goal (position, 3x3 rotation) robosuite's OSC sets at a policy step from `scaled_delta` (the
    scaled action), in goal_update_mode "achieved": the current pose moved by the delta, in the controller's input
    frame ("world", or "base": the arm base's frame, `controller.origin_pos` / `origin_ori`)."""
    from robosuite.utils import transform_utils as T

    world = controller.input_ref_frame == "world"
    if not controller.use_ori and world:  # robosuite's rotation of a zero delta is the identity, exactly
        return ref_pos + scaled_delta[0:3], ref_ori
    rotation = T.quat2mat(T.axisangle2quat(scaled_delta[3:6] if controller.use_ori else np.zeros(3)))
    if world:
        return ref_pos + scaled_delta[0:3], np.dot(rotation, ref_ori)
    # "base": robosuite's world_to_origin_frame / goal_origin_to_eef_pose, then back to the world at run time
    origin = T.make_pose(controller.origin_pos, controller.origin_ori)
    origin_inv = T.pose_inv(origin)
    point = np.eye(4)
    point[:3, 3] = ref_pos
    goal_in_base = T.pose_in_A_to_pose_in_B(point, origin_inv)[:3, 3] + scaled_delta[0:3]
    ori_in_base = T.pose_in_A_to_pose_in_B(T.make_pose(ref_pos, ref_ori), origin_inv)[:3, :3]
    goal_pos = controller.origin_pos + np.dot(controller.origin_ori, goal_in_base)
    return goal_pos, np.dot(controller.origin_ori, np.dot(rotation, ori_in_base))


def scale_action(action: np.ndarray, in_min, in_max, out_min, out_max) -> np.ndarray:
    """robosuite's Controller.scale_action: clip to [in_min, in_max], then map affinely onto [out_min, out_max]."""
    scale = abs(out_max - out_min) / abs(in_max - in_min)
    out_mid = (out_max + out_min) / 2.0
    in_mid = (in_max + in_min) / 2.0
    return (np.minimum(np.maximum(action, in_min), in_max) - in_mid) * scale + out_mid  # np.clip, cheaper


def grip_command(formatted: np.ndarray, controller: Any, ctrl_low: np.ndarray, ctrl_high: np.ndarray) -> np.ndarray:
    """robosuite's SimpleGripController (no interpolator) for one policy step: the formatted gripper action scaled
    into the actuators' range (bias + weight * action), then the robot's clip to the control range. Constant over the
    step's substeps."""
    goal = formatted
    if controller.use_action_scaling:
        goal = scale_action(formatted, controller.input_min, controller.input_max, controller.output_min,
                            controller.output_max)
    vels = np.array(goal, dtype=np.float64)
    if controller.use_action_scaling:
        low, high = np.asarray(controller.actuator_min), np.asarray(controller.actuator_max)
        vels = 0.5 * (high + low) + 0.5 * (high - low) * goal
    return np.clip(vels, ctrl_low, ctrl_high)


@dataclass
class _Arm:
    """One arm's fixed references (indices into the model); its gains come from its live controller."""

    robot: Any
    arm: str
    dofs: np.ndarray
    qpos: np.ndarray
    site: int
    actuators: np.ndarray
    ctrl_low: np.ndarray
    ctrl_high: np.ndarray
    gripper_part: str | None
    gripper_actuators: np.ndarray
    gripper_low: np.ndarray
    gripper_high: np.ndarray
    action: slice  # this arm's part of the robot's own action vector
    gripper_action: slice


class FastStep:
    """`step(rs_action)` does what robosuite's `env.step(rs_action)` does to the simulator (robosuite's action
    order), without its per-substep Python and without building robosuite's observations or reward (the goal env
    reads its observations from the simulator). Keeps robosuite's step counter and clock, and the gripper's action
    state, so robosuite's own step may be used in between (the scripted grasped starts do)."""

    def __init__(self, rs_env: Any) -> None:
        quiet_robosuite_import()
        self.env = rs_env
        self.m = rs_env.sim.model._model
        self.d = rs_env.sim.data._data
        if not getattr(rs_env, "lite_physics", False):
            raise ValueError("robosuite_step: 'fast' needs robosuite's lite_physics (its default); use 'native'")
        self.substeps = int(round(rs_env.control_timestep / rs_env.model_timestep))
        if abs(self.substeps * rs_env.model_timestep - rs_env.control_timestep) > 1e-12:
            raise ValueError("robosuite_step: 'fast' needs the control period to be a whole number of substeps")
        self.arms: list[_Arm] = []
        offset = 0  # where each robot's part of robosuite's action vector starts
        for robot in rs_env.robots:
            self._check_robot(robot)
            split = robot.composite_controller._action_split_indexes
            for arm in robot.arms:
                self.arms.append(self._arm(robot, arm, split, offset))
            offset += robot.action_dim
        joints = {len(arm.dofs) for arm in self.arms}
        if len(joints) != 1:
            raise ValueError(f"robosuite_step: 'fast' needs arms of one joint count, got {sorted(joints)}")
        n = self._n = joints.pop()
        nv = self.m.nv
        self._mass = np.zeros((nv, nv))
        self._jac = np.zeros((len(self.arms), 6, nv))
        self._jac_rows = [(self._jac[k, 0:3], self._jac[k, 3:6]) for k in range(len(self.arms))]
        self._params = np.zeros((len(self.arms), P_JOINTS + 3 * n))
        self._index = np.zeros((len(self.arms), 3 * n + 1), dtype=np.int64)
        for k, arm in enumerate(self.arms):
            self._params[k, P_JOINTS + n : P_JOINTS + 2 * n] = arm.ctrl_low
            self._params[k, P_JOINTS + 2 * n : P_JOINTS + 3 * n] = arm.ctrl_high
            self._index[k] = np.concatenate([arm.dofs, arm.qpos, arm.actuators, [arm.site]])

    # ------------------------------------------------------------------------------------------------------ set-up
    def _check_robot(self, robot: Any) -> None:
        cc = robot.composite_controller
        if type(cc).__name__ != "CompositeController":
            raise ValueError(f"robosuite_step: 'fast' supports robosuite's BASIC composite controller, not {cc.name}")
        for part, controller in cc.part_controllers.items():
            name = controller.name
            lo, hi = cc._action_split_indexes[part]
            if part in robot.arms:
                if name not in ARM_CONTROLLERS:
                    raise ValueError(f"robosuite_step: 'fast' supports {', '.join(ARM_CONTROLLERS)} arms, not {name}")
                if (
                    controller.impedance_mode != "fixed"
                    or controller.input_type != "delta"
                    or controller.interpolator_pos is not None
                    or controller.interpolator_ori is not None
                    or controller.position_limits is not None
                    or np.array(controller.orientation_limits).any()
                ):
                    raise ValueError(
                        "robosuite_step: 'fast' supports OSC with fixed impedance, delta input, no interpolator and no "
                        "position or orientation limits; use 'native'"
                    )
            elif part.endswith("_gripper") and part[: -len("_gripper")] in robot.arms:
                if name not in GRIPPER_CONTROLLERS or controller.interpolator is not None:
                    raise ValueError(f"robosuite_step: 'fast' supports the GRIP gripper controller, not {name}")
            elif hi > lo:
                raise ValueError(f"robosuite_step: 'fast' supports fixed-base arms only ({robot.name} has {part!r})")

    def _arm(self, robot: Any, arm: str, split: dict, offset: int) -> _Arm:
        m = self.m
        controller = robot.part_controllers[arm]
        centre = m.site(f"{controller.naming_prefix}{controller.part_name}_center")
        if m.body_weldid[centre.bodyid[0]] != 0:
            raise ValueError("robosuite_step: 'fast' supports fixed-base arms only (the arm's base moves)")
        actuators = np.asarray(robot._ref_actuators_indexes_dict[arm], dtype=np.int64)
        gripper_part = robot.get_gripper_name(arm) if robot.has_gripper[arm] else None
        g_act = np.asarray(robot._ref_actuators_indexes_dict.get(gripper_part, []), dtype=np.int64)
        lo, hi = split[arm]
        glo, ghi = split.get(gripper_part, (hi, hi))
        return _Arm(
            robot=robot,
            arm=arm,
            dofs=np.asarray(controller.qvel_index, dtype=np.int64),
            qpos=np.asarray(controller.qpos_index, dtype=np.int64),
            site=int(m.site(controller.ref_name).id),
            actuators=actuators,
            ctrl_low=m.actuator_ctrlrange[actuators, 0].copy(),
            ctrl_high=m.actuator_ctrlrange[actuators, 1].copy(),
            gripper_part=gripper_part,
            gripper_actuators=g_act,
            gripper_low=m.actuator_ctrlrange[g_act, 0].copy(),
            gripper_high=m.actuator_ctrlrange[g_act, 1].copy(),
            action=slice(offset + lo, offset + hi),
            gripper_action=slice(offset + glo, offset + ghi),
        )

    # -------------------------------------------------------------------------------------------------------- step
    def set_goals(self, action: np.ndarray) -> None:
        """What robosuite's set_goal fixes for a control step, from the current MjData (robosuite reads it after the
        first substep's mj_step1): each arm's goal pose and its live controller's gains and initial joints, into the
        parameter rows `control_arms` reads; the grippers' commands (constant over the step) into MjData's ctrl."""
        d = self.d
        n = self._n
        for k, arm in enumerate(self.arms):
            robot = arm.robot
            controller = robot.part_controllers[arm.arm]
            if controller.input_ref_frame == "base":
                robot.composite_controller.update_state()  # origin_pos / origin_ori, as robosuite's control() sets
            delta = scale_action(
                action[arm.action], controller.input_min, controller.input_max, controller.output_min,
                controller.output_max,
            )
            goal_pos, goal_ori = osc_goal(controller, d.site_xpos[arm.site].copy(),
                                          d.site_xmat[arm.site].reshape(3, 3).copy(), delta)
            row = self._params[k]
            row[P_GOAL_POS : P_GOAL_POS + 3] = goal_pos
            row[P_GOAL_ORI : P_GOAL_ORI + 9] = np.asarray(goal_ori).ravel()
            row[P_KP : P_KP + 6] = controller.kp
            row[P_KD : P_KD + 6] = controller.kd
            row[P_UNCOUPLE] = 1.0 if controller.uncoupling else 0.0
            row[P_JOINTS : P_JOINTS + n] = controller.initial_joint
            if arm.gripper_part is not None:
                formatted = robot.gripper[arm.arm].format_action(action[arm.gripper_action])
                d.ctrl[arm.gripper_actuators] = grip_command(
                    formatted, robot.part_controllers[arm.gripper_part], arm.gripper_low, arm.gripper_high
                )

    def control(self) -> None:
        """Every arm's actuator commands from the current MjData (after mj_step1 or mj_forward) for the goals set
        last, written into MjData's ctrl."""
        m, d = self.m, self.d
        mujoco.mj_fullM(m, self._mass, d.qM)
        for k, arm in enumerate(self.arms):
            mujoco.mj_jacSite(m, d, self._jac_rows[k][0], self._jac_rows[k][1], arm.site)
        control_arms(self._mass, self._jac, d.qpos, d.qvel, d.qfrc_bias, d.site_xpos, d.site_xmat, self._params,
                     self._index, d.ctrl)

    def step(self, rs_action: np.ndarray) -> None:
        """One control step (robosuite's action order and dimension)."""
        env, m, d = self.env, self.m, self.d
        action = np.asarray(rs_action, dtype=np.float64)
        if action.shape != (env.action_dim,):
            raise ValueError(f"action: expected {env.action_dim} numbers, got shape {action.shape}")
        env.timestep += 1
        mujoco.mj_step1(m, d)
        self.set_goals(action)
        for substep in range(self.substeps):
            if substep:
                mujoco.mj_step1(m, d)
            self.control()
            mujoco.mj_step2(m, d)
        env.cur_time += env.control_timestep

    def refresh(self) -> None:
        """Positions, orientations and velocities of every body and site for the state the step left (lite physics
        leaves them one substep stale): MuJoCo's kinematics, com positions and com velocities, what the goal env's
        observations, success checks and scripted motions read. mj_forward would also run collisions and the
        constraint solver, which change no state the next step reads (the same trajectory, bit for bit)."""
        m, d = self.m, self.d
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
