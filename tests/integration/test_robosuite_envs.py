"""robosuite Lift / TwoArmLift goal environments on the real simulator (a few hundred steps in all)."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from common.envs import env_spec, make_env, reward_fn
from common.envs.robosuite import DEFAULT_HORIZON, DISTANCE_THRESHOLD, LIFT_START_HEIGHT, make_robosuite_env

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def lift():
    env = make_robosuite_env("Lift", seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def two():
    env = make_robosuite_env("TwoArmLift", seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def two_held():
    env = make_robosuite_env("TwoArmLift", seed=0, held_arms=(1,))
    yield env
    env.close()


def _part(env, obs, name):
    return np.asarray(obs["observation"][dict(env.observation_layout())[name]], dtype=np.float64)


class _PickAndPlace:
    """Scripted grasp-and-carry: above the object point, down, close, then carry it to the goal (world-frame OSC)."""

    def __init__(self, env, arms, points):
        self.env, self.arms, self.points = env, arms, points  # points[i]: layout name of arm i's grasp point
        self.phase, self.t = 0, 0

    def __call__(self, obs):
        env, goal = self.env, np.asarray(obs["desired_goal"], dtype=np.float64)
        eef = [_part(env, obs, f"arm{i}/eef_pos") for i in self.arms]
        pts = [_part(env, obs, p) for p in self.points]
        targets = []
        for k, (e, p) in enumerate(zip(eef, pts, strict=True)):
            if self.phase == 0:
                targets.append(p + [0.0, 0.0, 0.05])
            elif self.phase in (1, 2):
                targets.append(p)
            else:
                targets.append(goal[3 * k : 3 * k + 3] + (e - p))
        self.t += 1
        close = [np.linalg.norm(t - e) for t, e in zip(targets, eef, strict=True)]
        if self.phase == 0 and max(close) < 0.015 or self.phase == 1 and (max(close) < 0.01 or self.t > 8):
            self.phase, self.t = self.phase + 1, 0
        elif self.phase == 2 and self.t > 6:
            self.phase, self.t = 3, 0
        action = np.zeros(env.action_space.shape)
        for i, t, e in zip(self.arms, targets, eef, strict=True):
            s = env.action_slices[i]
            action[s.start : s.start + 3] = np.clip(10.0 * (t - e), -1.0, 1.0)
            action[s.stop - 1] = 1.0 if self.phase >= 2 else -1.0
        return action


def _episode(env, seed, policy):
    """Run one full episode; check the reward / success contract at every step; return the transitions."""
    obs, info = env.reset(seed=seed)
    assert info["is_success"] == float(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == 0)
    steps = []
    for t in range(1, env.horizon + 1):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        r = env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        assert reward == r and isinstance(reward, float)
        assert info["is_success"] == float(r == 0)
        assert isinstance(info["robosuite_success"], bool)
        assert terminated is False and truncated is (t == env.horizon)
        steps.append((obs["achieved_goal"], obs["desired_goal"], reward, info))
    ag = np.stack([s[0] for s in steps])
    g = np.stack([s[1] for s in steps])
    rewards = np.array([s[2] for s in steps], dtype=np.float32)
    batched = env.compute_reward(ag, g, [s[3] for s in steps])
    assert batched.shape == (env.horizon,) and np.array_equal(batched, rewards)
    n = env.horizon // 2 * 2
    grid = env.compute_reward(ag[:n].reshape(2, n // 2, -1), g[:n].reshape(2, n // 2, -1), None)
    assert grid.shape == (2, n // 2) and np.array_equal(grid.ravel(), rewards[:n])
    assert np.array_equal(reward_fn(env)(ag, g), rewards)
    return steps


def test_unknown_task_is_rejected():
    with pytest.raises(ValueError, match="Reach"):
        make_robosuite_env("Reach")
    with pytest.raises(ValueError, match="Door"):
        make_env("robosuite:Door")


def test_held_arm_out_of_range_is_rejected():
    with pytest.raises(ValueError, match="held_arms"):
        make_robosuite_env("Lift", held_arms=(1,))


@pytest.mark.parametrize("name", ["lift", "two"])
def test_spaces_layout_and_spec(name, request):
    env = request.getfixturevalue(name)
    arms, goal_dim = (1, 3) if name == "lift" else (2, 6)
    space = env.observation_space
    for key in ("observation", "achieved_goal", "desired_goal"):
        assert space[key].dtype == np.float32
    assert space["achieved_goal"].shape == space["desired_goal"].shape == (goal_dim,)
    assert env.action_space.shape == (4 * arms,)
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    assert env.action_slices == [slice(4 * i, 4 * i + 4) for i in range(arms)]
    layout = env.observation_layout()
    assert layout[0][1].start == 0 and layout[-1][1].stop == space["observation"].shape[0]
    assert all(a[1].stop == b[1].start for a, b in zip(layout[:-1], layout[1:], strict=True))
    names = [n for n, _ in layout]
    assert len(set(names)) == len(names) and f"arm{arms - 1}/eef_pos" in names
    obs, _ = env.reset(seed=0)
    assert obs["observation"].dtype == np.float32 and obs["observation"].shape == space["observation"].shape
    np.testing.assert_allclose(
        _part(env, obs, "arm0/eef_pos") + _part(env, obs, "arm0/eef_to_" + ("cube" if name == "lift" else "handle0")),
        _part(env, obs, "cube/pos" if name == "lift" else "handle0/pos"),
        atol=1e-5,
    )
    task = "Lift" if name == "lift" else "TwoArmLift"
    assert env.horizon == DEFAULT_HORIZON[task] == env.spec.max_episode_steps
    pose_env = make_env(f"robosuite:{task}", horizon=17, controller="osc_pose")
    spec = env_spec(pose_env)
    pose_env.close()
    assert (spec.act_dim, spec.goal_dim, spec.horizon, spec.max_action) == (7 * arms, goal_dim, 17, 1.0)


@pytest.mark.parametrize("name", ["lift", "two"])
def test_compute_reward_threshold_and_batches(name, request):
    env = request.getfixturevalue(name)
    points = 1 if name == "lift" else 2
    rng = np.random.default_rng(0)
    g = rng.uniform(-1, 1, size=(4, 5, 3 * points)).astype(np.float32)
    assert env.compute_reward(g, g, None).shape == (4, 5) and np.all(env.compute_reward(g, g, None) == 0.0)
    near, far = g.copy(), g.copy()
    near[..., -3] += DISTANCE_THRESHOLD - 0.002
    far[..., -3] += DISTANCE_THRESHOLD + 0.002
    assert np.all(env.compute_reward(near, g, None) == 0.0)
    assert np.all(env.compute_reward(far, g, None) == -1.0)
    assert env.compute_reward(far[0, 0], g[0, 0], None) == -1.0
    assert env.compute_reward(g, g[0, 0], None).shape == (4, 5)  # a single goal broadcasts
    if points == 2:  # one handle on target, the other not: still a failure
        one = g.copy()
        one[..., 2] += 0.2
        assert np.all(env.compute_reward(one, g, None) == -1.0)


def test_lift_scripted_pick_reaches_air_goal(lift):
    steps = _episode(lift, 1, _PickAndPlace(lift, [0], ["cube/pos"]))
    goal = steps[0][1]
    assert goal[2] > 0.9  # seed 1's goal is in the air
    rewards = [s[2] for s in steps]
    assert rewards[0] == -1.0 and rewards[-1] == 0.0 and steps[-1][3]["robosuite_success"]


def test_lift_starts_the_hand_over_the_cube(lift):
    """Default start: grip site about 0.08 m above the table centre (robosuite's joint noise moves it a little);
    lift_start_height=None keeps robosuite's start, far above and behind the cube."""
    table = np.asarray(lift.robosuite_env.table_offset, dtype=np.float64)
    for seed in range(3):
        obs, _ = lift.reset(seed=seed)
        eef = _part(lift, obs, "arm0/eef_pos")
        assert np.linalg.norm(eef[:2] - table[:2]) < 0.04
        assert abs(eef[2] - (table[2] + LIFT_START_HEIGHT)) < 0.03
        assert np.linalg.norm(_part(lift, obs, "arm0/eef_to_cube")) < 0.12
    stock = make_robosuite_env("Lift", seed=0, lift_start_height=None)
    try:
        obs, _ = stock.reset(seed=0)
        assert np.linalg.norm(_part(stock, obs, "arm0/eef_to_cube")) > 0.15
    finally:
        stock.close()


def test_lift_grasp_start_holds_the_cube():
    """grasp_start_prob=1: every episode starts with the cube between the closed fingers, so raising the hand raises
    the cube; resets stay reproducible under a seed. Out-of-range use is rejected by name (TwoArmLift's grasped
    starts: tests/integration/test_two_arm.py)."""
    env = make_robosuite_env("Lift", seed=0, grasp_start_prob=1.0)
    try:
        up = np.zeros(env.action_space.shape[0], np.float32)
        up[2], up[-1] = 1.0, 1.0  # +z, keep closing
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            again, _ = env.reset(seed=seed)
            np.testing.assert_array_equal(obs["observation"], again["observation"])
            assert np.linalg.norm(_part(env, obs, "arm0/eef_to_cube")) < 0.02
            z0 = float(obs["achieved_goal"][2])
            for _ in range(10):
                obs, *_ = env.step(up)
            assert float(obs["achieved_goal"][2]) - z0 > 0.05
    finally:
        env.close()
    with pytest.raises(ValueError, match="grasp_start_prob"):
        make_robosuite_env("Lift", grasp_start_prob=1.5)


def test_two_arm_scripted_level_lift_reaches_goal(two):
    steps = _episode(two, 0, _PickAndPlace(two, [0, 1], ["handle0/pos", "handle1/pos"]))
    ag0, g = steps[0][0], steps[0][1]
    rise = g - ag0
    assert np.allclose(rise[[0, 1, 3, 4]], 0.0, atol=0.01) and 0.14 < rise[2] < 0.26 and abs(rise[2] - rise[5]) < 1e-6
    assert steps[-1][2] == 0.0 and steps[-1][3]["robosuite_success"]


def test_one_arm_cannot_reach_two_arm_goal(two_held):
    """A scripted one-arm grasp-and-lift never succeeds (a grasped start lifting one side:
    test_two_arm.py::test_grasped_one_arm_lift_tilts_and_never_succeeds)."""
    env = two_held
    policy = _PickAndPlace(env, [0], ["handle0/pos"])
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(env.horizon):
        action = policy(obs)
        action[env.action_slices[1]] = rng.uniform(-1, 1, 4)  # ignored: arm 1 is held
        obs, reward, _, _, info = env.step(action)
        assert reward == -1.0 and info["is_success"] == 0.0
    assert policy.phase == 3  # arm 0 did grasp and pull (it drags the pot, which may shove the held arm)


def test_action_slices_move_only_their_arm(two):
    for arm, other in ((0, 1), (1, 0)):
        for axis in (0, 2):  # world x, world z: actions are world-frame deltas for both (opposed) arms
            obs, _ = two.reset(seed=2)
            start = [_part(two, obs, f"arm{i}/eef_pos") for i in range(2)]
            action = np.zeros(8)
            action[two.action_slices[arm].start + axis] = 1.0
            for _ in range(10):
                obs, *_ = two.step(action)
            moved = _part(two, obs, f"arm{arm}/eef_pos") - start[arm]
            assert moved[axis] > 0.05 and np.linalg.norm(np.delete(moved, axis)) < 0.03
            assert np.linalg.norm(_part(two, obs, f"arm{other}/eef_pos") - start[other]) < 0.005


def test_held_arm_slice_is_ignored(two_held):
    env = two_held
    actions = np.random.default_rng(3).uniform(-1, 1, size=(25, 8))
    zeroed = actions.copy()
    zeroed[:, env.action_slices[1]] = 0.0
    runs = []
    for seq in (actions, zeroed):
        obs, _ = env.reset(seed=4)
        start = [_part(env, obs, f"arm{i}/eef_pos") for i in range(2)]
        for a in seq:
            obs, *_ = env.step(a)
        runs.append(obs)
        assert np.linalg.norm(_part(env, obs, "arm0/eef_pos") - start[0]) > 0.02
        assert np.linalg.norm(_part(env, obs, "arm1/eef_pos") - start[1]) < 0.01
    for key in runs[0]:
        assert np.array_equal(runs[0][key], runs[1][key])


@pytest.mark.parametrize("name", ["lift", "two"])
def test_seeded_resets_are_reproducible(name, request):
    env = request.getfixturevalue(name)
    first, _ = env.reset(seed=7)
    for _ in range(5):
        env.step(env.action_space.sample())
    again, _ = env.reset(seed=7)
    other, _ = env.reset(seed=8)
    for key in first:
        assert np.array_equal(first[key], again[key])
    assert not np.array_equal(first["desired_goal"], other["desired_goal"])
    assert not np.array_equal(first["achieved_goal"], other["achieved_goal"])  # object placement is seeded too
    if name == "lift":  # a fresh instance built with the same seed agrees
        twin = make_robosuite_env("Lift", seed=0)
        try:
            copy, _ = twin.reset(seed=7)
        finally:
            twin.close()
        for key in first:
            assert np.array_equal(first[key], copy[key])


def test_memoised_action_limits_change_no_step(two):
    """robosuite's action limits kept per controller (robosuite_setup.memoise_action_limits): the same trajectory,
    bit for bit, as with robosuite's own recomputing properties; kept read-only and fresh after each reset."""
    from common.envs.robosuite_setup import memoise_action_limits

    def trajectory():
        rng = np.random.default_rng(3)
        obs, _ = two.reset(seed=11)
        out = [obs["observation"].copy()]
        for _ in range(25):
            obs, *_ = two.step(rng.uniform(-1.0, 1.0, two.action_space.shape).astype(np.float32))
            out.append(obs["observation"].copy())
        return np.stack(out)

    robots = two.robosuite_env.robots
    memoised = trajectory()
    controllers = [r.composite_controller for r in robots]
    low, high = robots[0].action_limits
    assert any(k.startswith("_coop_action_limits") for k in vars(controllers[0]))  # the memo was used
    with pytest.raises(ValueError):
        low[0] = 5.0  # read-only: nobody can change the next step's limits through it
    try:
        memoise_action_limits(False)
        recomputed = trajectory()
        assert not any(k.startswith("_coop_action_limits") for k in vars(robots[0].composite_controller))
        assert robots[0].action_limits[0].flags.writeable  # robosuite's own property again
    finally:
        memoise_action_limits(True)
    assert np.array_equal(memoised, recomputed)
    assert np.array_equal(np.concatenate([r.action_limits[1] for r in robots]), np.ones(two.action_space.shape))
    two.reset(seed=12)
    assert all(r.composite_controller is not c for r, c in zip(robots, controllers, strict=True))  # new per reset


@pytest.mark.parametrize("name", ["lift", "two"])
def test_gymnasium_check_env(name, request):
    from gymnasium.utils.env_checker import check_env

    env = request.getfixturevalue(name)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # unbounded Box, as in Fetch
        check_env(env.unwrapped, skip_render_check=True)


_RENDER = """
from common.envs.robosuite import make_robosuite_env
env = make_robosuite_env("Lift", render_mode="rgb_array", render_width=96, render_height=64)
env.reset(seed=0)
frame = env.render()
assert frame.shape == (64, 96, 3) and frame.dtype.name == "uint8" and frame.std() > 5, (frame.shape, frame.dtype)
print("FRAME_OK")
"""


def test_rgb_array_render_offscreen(offscreen_gl):
    env = dict(os.environ)
    out = subprocess.run(
        [sys.executable, "-c", _RENDER], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert "FRAME_OK" in out.stdout, out.stderr[-2000:]


_IMPORT = """
import logging
from common.envs import make_env
make_env("robosuite:Lift").close()
logging.getLogger("robosuite_logs").warning("a real robosuite warning")
"""


def test_robosuite_import_notices_are_dropped_real_warnings_kept():
    out = subprocess.run([sys.executable, "-c", _IMPORT], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    for notice in ("robosuite_models", "mink-based", "private macro file", "AdroitHand"):
        assert notice not in out.stderr, out.stderr
    assert "a real robosuite warning" in out.stderr
