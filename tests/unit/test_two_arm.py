"""Pure parts of the two-arm task: the level-lift reward, the handle grasp point, the single-arm explorer on a
synthetic observation, and the actor's executed-action fallback (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from actors.actor import executed_action_fn
from actors.single_arm import SingleArmExplorer
from common.envs.robosuite import goal_reward
from common.envs.robosuite_setup import handle_grasp_point


def _two_handles(z0, z1, x=0.0):
    return np.array([x, -0.15, z0, x, 0.15, z1], dtype=np.float32)


def test_level_tolerance_fails_tilted_lifts_and_keeps_relabelled_goals_achievable():
    goal = _two_handles(1.13, 1.13)  # the task's goals are level
    level = _two_handles(1.10, 1.11)
    tilted = _two_handles(1.09, 1.17)  # each handle within 0.05 m of its target, but 8 cm out of level
    assert np.linalg.norm((tilted - goal)[:3]) < 0.05 and np.linalg.norm((tilted - goal)[3:]) < 0.05
    assert goal_reward(level, goal, 0.05, 0.03) == 0.0
    assert goal_reward(tilted, goal, 0.05, None) == 0.0  # without the level test this tilted lift would pass
    assert goal_reward(tilted, goal, 0.05, 0.03) == -1.0
    # a relabelled (HER) goal that is itself tilted: reaching it exactly is a success; the tilt is goal-relative
    assert goal_reward(tilted, tilted, 0.05, 0.03) == 0.0
    # vectorised over leading dims, goals broadcast
    batch = np.stack([level, tilted, goal])[None].repeat(2, axis=0)
    assert goal_reward(batch, goal, 0.05, 0.03).tolist() == [[0.0, -1.0, 0.0]] * 2
    assert goal_reward(batch, goal, 0.05, 0.03).dtype == np.float32


def test_one_handed_lift_never_succeeds_on_task_goals():
    """Any achieved goal with one handle on the table (z 0.93) fails every task goal (both raised 0.15-0.25 m)."""
    rng = np.random.default_rng(0)
    rise = rng.uniform(0.15, 0.25, 200)
    goals = np.stack([_two_handles(0.93 + r, 0.93 + r) for r in rise])
    lifted = np.stack([_two_handles(0.93 + r, 0.93) for r in rng.uniform(0.0, 0.4, 200)])
    assert np.all(goal_reward(lifted, goals, 0.05, 0.03) == -1.0)


def test_handle_grasp_point_centres_the_inner_finger():
    handle, centre, bar = np.array([0.0, -0.155, 0.93]), np.zeros(3), np.array([1.0, 0.0, 0.0])
    # the fingers close across the bar (along y): no shift
    np.testing.assert_allclose(handle_grasp_point(handle, centre, bar, [0.0, 1.0, 0.0]), handle)
    np.testing.assert_allclose(handle_grasp_point(handle, centre, bar, [0.0, -1.0, 0.0]), handle)
    # pot turned by 30 deg: the inner finger (0.03 m towards the pot) ends on the handle's centre line
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    turned_handle, turned_bar = rot @ handle, rot @ bar
    finger = np.array([0.0, 1.0, 0.0])
    point = handle_grasp_point(turned_handle, centre, turned_bar, finger)
    inner = (point + 0.03 * finger)[:2]  # finger +y points towards the pot from handle 0's side
    radial = turned_handle[:2] / np.linalg.norm(turned_handle[:2])
    assert abs(float(inner @ turned_bar[:2])) < 1e-9  # no offset along the bar from the handle's centre line
    assert 0.0 < float(inner @ radial) < np.linalg.norm(turned_handle[:2])  # between the pot and the bar
    assert abs(np.linalg.norm(point - turned_handle) - 0.03 * np.sin(a)) < 1e-9  # 1.5 cm along the bar


def _fake_two_arm():
    names = [("arm0/eef_pos", 3), ("arm0/eef_rot6", 6), ("arm0/eef_to_handle0", 3),
             ("arm1/eef_pos", 3), ("arm1/eef_rot6", 6), ("arm1/eef_to_handle1", 3), ("pot/pos", 3), ("pot/rot6", 6)]
    layout, start = [], 0
    for name, size in names:
        layout.append((name, slice(start, start + size)))
        start += size
    obs = np.zeros(start, np.float32)
    parts = dict(layout)
    rot6 = np.eye(3)[:, :2].ravel()  # x axis, y axis
    finger = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]]).ravel()  # finger axis = world y
    for i, y in ((0, -0.155), (1, 0.155)):
        obs[parts[f"arm{i}/eef_pos"]] = [0.0, y, 0.97]
        obs[parts[f"arm{i}/eef_rot6"]] = finger
        obs[parts[f"arm{i}/eef_to_handle{i}"]] = [0.0, 0.0, -0.04]
    obs[parts["pot/pos"]] = [0.0, 0.0, 0.87]
    obs[parts["pot/rot6"]] = rot6
    return layout, [slice(0, 4), slice(4, 8)], obs


@pytest.mark.parametrize("arm", [0, 1])
def test_explorer_acts_only_with_its_arm_and_goes_through_its_phases(arm):
    layout, slices, obs = _fake_two_arm()
    parts = dict(layout)
    explorer = SingleArmExplorer(layout, slices, arm, np.random.default_rng(arm), noise=0.2)
    seen_modes, grasp_phases = set(), set()
    for _ in range(30):
        explorer.reset(obs)
        seen_modes.add(explorer.mode)
        for _ in range(100):
            a = explorer(obs)
            assert a.dtype == np.float32 and a.shape == (8,) and np.all(np.abs(a) <= 1.0)
            assert np.all(a[slices[1 - arm]] == 0.0)
            if explorer.mode == "grasp":
                grasp_phases.add(explorer.phase)
                if explorer.phase == "close":
                    assert a[slices[arm].stop - 1] > 0.0  # closing
    assert seen_modes == {"grasp", "push", "free"}
    assert {"reach", "close", "move"} <= grasp_phases
    # the grasp point comes from the observation: eef + eef_to_handle (no shift when the fingers close across)
    np.testing.assert_allclose(
        explorer.grasp_point(obs), obs[parts[f"arm{arm}/eef_pos"]] + obs[parts[f"arm{arm}/eef_to_handle{arm}"]], atol=1e-6
    )


def test_explorer_rejects_bad_arguments():
    layout, slices, _ = _fake_two_arm()
    with pytest.raises(ValueError, match="^acting_arm"):
        SingleArmExplorer(layout, slices, 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="^noise"):
        SingleArmExplorer(layout, slices, 0, np.random.default_rng(0), noise=-1.0)
    with pytest.raises(ValueError, match="^layout"):
        SingleArmExplorer(layout[3:], slices, 0, np.random.default_rng(0))


class _NoExecutedAction:
    def __init__(self):
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.unwrapped = self


def test_executed_action_fallback_clips_to_the_action_space():
    fn = executed_action_fn(_NoExecutedAction())
    np.testing.assert_array_equal(fn(np.array([2.0, -3.0, 0.5], np.float32)), [1.0, -1.0, 0.5])
