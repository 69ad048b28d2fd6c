"""The fast robosuite step (common/envs/robosuite_fast.py) against robosuite's own controllers, on the real simulator.

Per substep: from the same MjData state the fast path's actuator commands (arms and grippers) equal those robosuite's
`robot.control` writes, within a relative 1e-9, for OSC_POSITION and OSC_POSE, world and base frames, Lift and
TwoArmLift, in random joint states with and without the hands in contact. Per episode: the same reset and actions give
the same trajectory within 1e-6 (positions, velocities) for 100 steps without contact.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.envs import make_env
from common.envs.robosuite_fast import FastStep, matmul, opspace_inverse, spd_inverse

STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class Snapshot:
    """An env's complete simulator state plus the robosuite state a step reads (the Panda grippers' action state)."""

    def __init__(self, env) -> None:
        self.env = env
        m, d = env._m, env._d
        self.state = np.empty(mujoco.mj_stateSize(m, STATE))
        mujoco.mj_getState(m, d, self.state, STATE)
        self.grips = [robot.gripper[arm].current_action.copy() for robot, arm in env._arms]

    def restore(self) -> None:
        mujoco.mj_setState(self.env._m, self.env._d, self.state, STATE)
        for (robot, arm), grip in zip(self.env._arms, self.grips, strict=True):
            robot.gripper[arm].current_action = grip.copy()


def native_commands(env, rs_action: np.ndarray, policy_step: bool) -> np.ndarray:
    """What robosuite's `_pre_action` writes into ctrl at a substep (after mj_step1), as in a running episode (the
    controllers read the state afresh)."""
    rs = env.robosuite_env
    cut = 0
    for robot in rs.robots:
        for controller in robot.part_controllers.values():
            controller.new_update = True
        robot.control(rs_action[cut : cut + robot.action_dim], policy_step=policy_step)
        cut += robot.action_dim
    return env._d.ctrl.copy()


def robot_contacts(env, fast: FastStep) -> int:
    """Contacts that touch an arm or its gripper."""
    m, d = env._m, env._d
    roots = {int(m.body_rootid[m.site_bodyid[arm.site]]) for arm in fast.arms}
    return sum(
        int(m.body_rootid[m.geom_bodyid[c.geom1]]) in roots or int(m.body_rootid[m.geom_bodyid[c.geom2]]) in roots
        for c in d.contact[: d.ncon]
    )


CASES = [
    ("TwoArmLift", "osc_position", "world"),
    ("TwoArmLift", "osc_pose", "world"),
    ("TwoArmLift", "osc_position", "base"),
    ("Lift", "osc_position", "world"),
    ("Lift", "osc_pose", "base"),
]


# With contact: grasped starts (the scripted grasp drives in world axes, so world-frame cases only).
SUBSTEP_CASES = [(*c, False) for c in CASES] + [(*c, True) for c in CASES if c[2] == "world"]


@pytest.mark.parametrize(
    "task,controller,frame,contact", SUBSTEP_CASES,
    ids=["-".join(c[:3]) + ("-contact" if c[3] else "-free") for c in SUBSTEP_CASES],
)
def test_substep_commands_equal_robosuites(task, controller, frame, contact):
    """Two substeps (the policy step's, then one with the goal held) from 12 random states each: every actuator
    command within a relative 1e-9 of robosuite's (absolute 1e-9 N m near zero). With `contact`, episodes start
    grasped and the states are checked to have the hands touching something."""
    env = make_env(f"robosuite:{task}", controller=controller, action_frame=frame, seed=0, robosuite_step="native",
                   grasp_start_prob=1.0 if contact else 0.0)
    fast = FastStep(env.robosuite_env)
    m, d = env._m, env._d
    rng = np.random.default_rng(7)
    touching, worst = 0, 0.0
    try:
        for trial in range(12):
            env.reset(seed=trial)
            for _ in range(int(rng.integers(0, 4))):
                env.step(rng.uniform(-1.0, 1.0, env.action_space.shape))
            for arm in fast.arms:  # a random joint state around the episode's (small where the hands must stay on)
                d.qpos[arm.qpos] += rng.normal(0.0, 0.01 if contact else 0.2, len(arm.qpos))
                d.qvel[arm.dofs] += rng.normal(0.0, 0.05 if contact else 0.5, len(arm.dofs))
            mujoco.mj_forward(m, d)
            touching += robot_contacts(env, fast) > 0
            action = rng.uniform(-1.0, 1.0, env.robosuite_env.action_dim)
            start = Snapshot(env)

            mujoco.mj_step1(m, d)
            native = [native_commands(env, action, policy_step=True)]
            mujoco.mj_step2(m, d)
            mujoco.mj_step1(m, d)
            native.append(native_commands(env, action, policy_step=False))

            start.restore()
            mujoco.mj_step1(m, d)
            fast.set_goals(action)
            fast.control()
            ours = [d.ctrl.copy()]
            mujoco.mj_step2(m, d)
            mujoco.mj_step1(m, d)
            fast.control()
            ours.append(d.ctrl.copy())

            for theirs, mine in zip(native, ours, strict=True):
                np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-9)
                worst = max(worst, float(np.max(np.abs(mine - theirs) / np.maximum(np.abs(theirs), 1e-9))))
    finally:
        env.close()
    if contact:
        assert touching >= 10, f"only {touching} of 12 states had the hands in contact"
    else:
        assert touching <= 6, f"{touching} of 12 'free' states had the hands in contact"
    assert worst < 1e-9
    print(f"{task} {controller} {frame} {'contact' if contact else 'free'}: worst relative difference {worst:.2g}, "
          f"{touching}/12 states touching")


def test_a_whole_fast_step_is_robosuites_step_without_contact():
    """One env, the same reset and 100 actions that lift the hands away (no contact): the fast path's positions and
    velocities stay within 1e-6 of robosuite's own step at every step, and its step counter and clock advance alike.
    Observations are float32; the state is compared in float64."""
    for task in ("TwoArmLift", "Lift"):
        env = make_env(f"robosuite:{task}", seed=3, robosuite_step="native", lift_start_height=0.15)
        fast = FastStep(env.robosuite_env)
        rs, m, d = env.robosuite_env, env._m, env._d
        env.reset(seed=11)
        rng = np.random.default_rng(11)
        actions = rng.uniform(-1.0, 1.0, (100, rs.action_dim))
        for arm in fast.arms:
            actions[:, arm.action.start + 2] = np.abs(actions[:, arm.action.start + 2])  # dz >= 0: up, away
        start = Snapshot(env)
        t0, time0 = rs.timestep, rs.cur_time
        paths = {}
        for kind in ("native", "fast"):
            start.restore()
            rs.timestep, rs.cur_time = t0, time0
            states = []
            for a in actions:
                if kind == "native":
                    rs.step(a)
                else:
                    fast.step(a)
                mujoco.mj_forward(m, d)
                assert robot_contacts(env, fast) == 0, f"{task}: a hand touched something; the test needs free motion"
                states.append(np.concatenate([d.qpos, d.qvel]))
            paths[kind] = (np.array(states), rs.timestep, rs.cur_time)
        env.close()
        (native, n_steps, n_time), (ours, f_steps, f_time) = paths["native"], paths["fast"]
        assert (f_steps, f_time) == (n_steps, n_time)
        moved = np.max(np.abs(native[-1] - native[0]))
        assert moved > 0.1, f"{task}: the arms hardly moved ({moved})"
        np.testing.assert_allclose(ours, native, rtol=0, atol=1e-6)
        print(f"{task}: 100 steps without contact, largest state difference {np.max(np.abs(ours - native)):.2g} "
              f"(the arms moved up to {moved:.2f})")


def test_the_env_runs_both_paths_and_names_them():
    """`make_env(..., robosuite_step=...)`: "fast" is the default, "native" uses robosuite's own step, anything
    else is refused naming the field; the spec records the choice (so `make_env(**spec.kwargs)` rebuilds it)."""
    env = make_env("robosuite:Lift", seed=0)
    assert env.robosuite_step == "fast" and env._fast is not None
    assert env.spec.kwargs["robosuite_step"] == "fast"
    env.close()
    env = make_env("robosuite:Lift", seed=0, robosuite_step="native")
    assert env._fast is None and env.spec.kwargs["robosuite_step"] == "native"
    env.close()
    with pytest.raises(ValueError, match="robosuite_step"):
        make_env("robosuite:Lift", seed=0, robosuite_step="quick")


def test_the_linear_algebra_matches_numpys():
    """The compiled kernel's helpers: matmul is a @ b (and a.T @ b), spd_inverse the inverse of a positive definite
    matrix with its Cholesky condition estimate, opspace_inverse numpy's pinv also where the matrix is singular."""
    rng = np.random.default_rng(0)
    a, b, v = rng.normal(size=(6, 7)), rng.normal(size=(7, 5)), rng.normal(size=7)
    np.testing.assert_allclose(matmul(a, b), a @ b, rtol=1e-13)
    c = rng.normal(size=(6, 3))
    np.testing.assert_allclose(matmul(a, c, True), a.T @ c, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(matmul(a, v)[:, 0], a @ v, rtol=1e-13)
    spd = a @ a.T + 0.1 * np.eye(6)
    inv, cond = spd_inverse(spd)
    np.testing.assert_allclose(inv, np.linalg.inv(spd), rtol=1e-10)
    assert 1.0 <= cond <= np.linalg.cond(spd) * (1 + 1e-9)
    _, cond = spd_inverse(-spd)
    assert cond == np.inf
    singular = np.outer(v[:3], v[:3])  # rank 1: the Cholesky factor fails, the SVD pseudo-inverse is used
    np.testing.assert_allclose(opspace_inverse(singular), np.linalg.pinv(singular), rtol=1e-10, atol=1e-12)


def test_the_kinematic_refresh_leaves_the_same_trajectory_as_mj_forward():
    """After a fast step the env refreshes kinematics only (`FastStep.refresh`); mj_forward's collisions and solver
    change no state the next step reads, so both give the same trajectory bit for bit (grasped start: contacts)."""
    env = make_env("robosuite:TwoArmLift", seed=0, grasp_start_prob=1.0)
    fast, m, d = env._fast, env._m, env._d
    env.reset(seed=4)
    start = Snapshot(env)
    actions = np.random.default_rng(4).uniform(-1.0, 1.0, (30, env.robosuite_env.action_dim))
    paths = {}
    for mode in ("forward", "refresh"):
        start.restore()
        states = []
        for a in actions:
            fast.step(a)
            mujoco.mj_forward(m, d) if mode == "forward" else fast.refresh()
            states.append(np.concatenate([d.qpos, d.qvel, d.site_xpos.ravel()]))
        paths[mode] = np.array(states)
    touching = robot_contacts(env, fast)
    env.close()
    assert touching > 0, "the grasped start should leave the hands on the handles"
    np.testing.assert_array_equal(paths["refresh"], paths["forward"])
