"""TwoArmLift on the real simulator: the start pose near the handles, grasped starts, the level-lift success test,
the actor's executed actions with a held arm, and single-arm exploration data (each test well under 30 s)."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import threading

import numpy as np
import pytest

from actors.actor import ActorProcess
from actors.single_arm import collect_single_arm_episodes
from common.config import resolve
from common.envs.robosuite import HANDLE_START_HEIGHT, TWOARM_LEVEL_TOLERANCE, make_robosuite_env
from common.envs.robosuite_setup import nominal_handle_positions

RUN = "twoarm"


def _part(env, obs, name):
    return np.asarray(obs["observation"][dict(env.observation_layout())[name]], dtype=np.float64)


def _up(env, arms, grip=1.0):
    """Both (or the given) hands straight up at full speed, grippers closing."""
    action = np.zeros(env.action_space.shape[0], np.float32)
    for i in arms:
        s = env.action_slices[i]
        action[s.start + 2], action[s.stop - 1] = 1.0, grip
    return action


@pytest.fixture(scope="module")
def grasped():
    env = make_robosuite_env("TwoArmLift", seed=0, grasp_start_prob=1.0)
    yield env
    env.close()


def test_hands_start_above_their_handles():
    """Default start: each grip site HANDLE_START_HEIGHT above its handle's nominal position (pot centred, yaw pi);
    over 5 seeded resets about 7 cm from its handle (the pot's +-30 deg yaw and +-3 cm placement move the handles by
    up to ~8 cm), nearer than robosuite's start (about 11 cm)."""
    env = make_robosuite_env("TwoArmLift", seed=0)
    stock = make_robosuite_env("TwoArmLift", seed=0, handle_start_height=None)
    try:
        nominal = nominal_handle_positions(env)
        np.testing.assert_allclose(nominal[:, 2], nominal[0, 2])  # the handles sit level
        ours, theirs = [], []
        for seed in range(5):
            obs, _ = env.reset(seed=seed)
            stock_obs, _ = stock.reset(seed=seed)
            for i in range(2):
                eef = _part(env, obs, f"arm{i}/eef_pos")
                assert np.linalg.norm(eef[:2] - nominal[i, :2]) < 0.03  # robosuite's joint noise moves it a little
                assert abs(eef[2] - nominal[i, 2] - HANDLE_START_HEIGHT) < 0.03
                ours.append(np.linalg.norm(_part(env, obs, f"arm{i}/eef_to_handle{i}")))
                theirs.append(np.linalg.norm(_part(stock, stock_obs, f"arm{i}/eef_to_handle{i}")))
        assert max(ours) < 0.14 and np.mean(ours) < np.mean(theirs) - 0.02
    finally:
        env.close()
        stock.close()


def test_grasped_start_holds_both_handles(grasped):
    """grasp_start_prob=1: every reset ends with both grippers closed on their handles, so raising both hands lifts
    the pot level (both handles > 5 cm up, within the level tolerance); seeded resets stay reproducible."""
    env = grasped
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        again, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs["observation"], again["observation"])
        ag0 = obs["achieved_goal"].astype(np.float64)
        for _ in range(10):
            obs, *_ = env.step(_up(env, (0, 1)))
        rise = obs["achieved_goal"].astype(np.float64) - ag0
        assert rise[2] > 0.05 and rise[5] > 0.05, rise
        assert abs(rise[2] - rise[5]) < TWOARM_LEVEL_TOLERANCE


def test_grasped_one_arm_lift_tilts_and_never_succeeds():
    """Arm 1 held: a grasped start closes only arm 0 on its handle; lifting it raises handle 0 alone while handle 1
    sinks (the pot swings about its far edge; after ~15 steps it slips out of the fingers), the tilt passes the level
    tolerance, and no step succeeds (each handle must be near its raised target, level)."""
    env = make_robosuite_env("TwoArmLift", seed=0, grasp_start_prob=1.0, held_arms=(1,))
    try:
        obs, _ = env.reset(seed=1)
        grip = [_part(env, obs, f"arm{i}/gripper_qpos")[0] for i in range(2)]
        assert grip[0] < 0.02 < grip[1]  # arm 0 closed on its handle; arm 1 untouched, half open as reset leaves it
        ag0 = obs["achieved_goal"].astype(np.float64)
        rises = []
        for _ in range(25):
            obs, reward, _, _, info = env.step(_up(env, (0, 1)))  # arm 1's part is ignored
            assert reward == -1.0 and info["is_success"] == 0.0
            rises.append(obs["achieved_goal"].astype(np.float64) - ag0)
        rise = np.array(rises)
        assert rise[:, 2].max() > 0.05 and rise[:, 5].max() < 0.02
        assert (rise[:, 2] - rise[:, 5]).max() > TWOARM_LEVEL_TOLERANCE
    finally:
        env.close()


def test_grasp_start_prob_validates():
    with pytest.raises(ValueError, match="^grasp_start_prob"):
        make_robosuite_env("TwoArmLift", grasp_start_prob=1.5)
    with pytest.raises(ValueError, match="^level_tolerance"):
        make_robosuite_env("TwoArmLift", level_tolerance=0.0)


def test_actor_stores_executed_actions_with_a_held_arm(zenoh_pair):
    """The actor stores what the env executed: with arm 1 held, arm 1's slice is exactly zero in every step of
    every episode (the uniform random actions before the first weights fill it otherwise), the rest within bounds."""
    hub, _, _ = zenoh_pair
    toml = {
        "env": {"env": "robosuite:TwoArmLift", "held_arms": "1", "horizon": 15},
        "actor": {"envs_per_actor": 2},
    }
    cfgs = resolve(["run", "env", "zenoh", "actor", "replay", "learner"], None, toml)
    actor = ActorProcess(cfgs, hub, RUN, threading.Event())
    try:
        eps = actor.collect(seed=0)
    finally:
        actor.close()
    held = actor.envs[0].action_slices[1]
    assert eps.actions.shape == (2, 15, 8)
    assert np.all(eps.actions[:, :, held] == 0.0)
    assert np.all(np.abs(eps.actions) <= 1.0)
    assert np.count_nonzero(eps.actions[:, :, :4]) > 0.9 * eps.actions[:, :, :4].size


def test_single_arm_episodes_in_a_worker_process():
    """collect_single_arm_episodes runs in a spawned worker (plain arguments, a module-level function) and returns
    the documented arrays: arm 1 held (its action slice exactly zero), arm 0 moving its hand."""
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx) as pool:
        data = pool.submit(collect_single_arm_episodes, "robosuite:TwoArmLift", {"horizon": 30}, 0, 2, 5).result(120)
    obs, actions, ag = data["obs"], data["actions"], data["achieved_goal"]
    assert obs.dtype == actions.dtype == ag.dtype == np.float32
    assert obs.shape[:2] == (2, 31) and actions.shape == (2, 30, 8) and ag.shape == (2, 31, 6)
    layout = {name: slice(a, b) for name, a, b in data["layout"]}
    assert data["layout"][-1][2] == obs.shape[2] and data["action_slices"] == [(0, 4), (4, 8)]
    assert np.all(actions[:, :, 4:8] == 0.0) and np.count_nonzero(actions[:, :, :4]) > 0
    eef = obs[:, :, layout["arm0/eef_pos"]]
    assert np.linalg.norm(eef[:, -1] - eef[:, 0], axis=-1).max() > 0.02
    held_eef = obs[:, :, layout["arm1/eef_pos"]]
    assert np.linalg.norm(held_eef[:, -1] - held_eef[:, 0], axis=-1).max() < 0.02  # held (the pot may nudge it)
    np.testing.assert_allclose(ag[:, :, :3], obs[:, :, layout["handle0/pos"]])


def test_single_arm_episodes_reject_bad_arguments():
    with pytest.raises(ValueError, match="^acting_arm"):
        collect_single_arm_episodes("robosuite:TwoArmLift", {}, 2, 1, 0)
    with pytest.raises(ValueError, match="^env_id"):
        collect_single_arm_episodes("FetchPush-v4", {}, 0, 1, 0)
    with pytest.raises(ValueError, match="^episodes"):
        collect_single_arm_episodes("robosuite:TwoArmLift", {}, 0, 0, 0)
