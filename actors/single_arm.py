"""Single-arm data for the synergy forward models: episodes in which one arm acts and the others hold still.

STAND-IN. The real `collect_single_arm_episodes` is being written on another branch with this exact signature and
return value; this module exists so that `coop pretrain-estimators` and its tests work until that one lands, and it is
to be replaced by it at merge. Its behaviour (a noisy scripted reach / grasp / pull of the arm's own handle, or
uniform random actions) is a guess at useful data, not a specification.

The acting arm's slice of the action is its own; the held arms' slices are zero (`make_env(..., held_arms=...)` also
zeroes them inside the environment), so `actions` are the actions that were executed.
"""

from __future__ import annotations

import numpy as np

from common.envs import make_env

STAND_IN = True  # read by `coop pretrain-estimators`, which records it in the estimator file's metadata
RANDOM_EPISODE_PROB = 0.1  # share of episodes with uniformly random actions for the acting arm (coverage)
GAIN = 10.0  # scripted action = clip(GAIN * (target - eef)): full speed beyond 10 cm
CLOSE_STEPS = 6


def _part(obs: np.ndarray, layout: dict[str, slice], name: str) -> np.ndarray:
    return np.asarray(obs[layout[name]], dtype=np.float64)


def _scripted_action(
    obs: np.ndarray, layout: dict[str, slice], arm: int, state: dict, rng: np.random.Generator
) -> np.ndarray:
    """One step of a reach -> descend -> close -> pull in a random direction script for `arm` (world-frame OSC
    deltas, `[dx, dy, dz, grip]`); `state` holds the phase between steps."""
    eef = _part(obs, layout, f"arm{arm}/eef_pos")
    handle = eef + _part(obs, layout, f"arm{arm}/eef_to_handle{arm}")
    phase = state["phase"]
    state["t"] += 1
    if phase == 0:
        target, grip = handle + [0.0, 0.0, 0.04], -1.0
        if np.linalg.norm(target - eef) < 0.015 or state["t"] > 40:
            state.update(phase=1, t=0)
    elif phase == 1:
        target, grip = handle, -1.0
        if np.linalg.norm(target - eef) < 0.01 or state["t"] > 10:
            state.update(phase=2, t=0)
    elif phase == 2:
        target, grip = eef, 1.0
        if state["t"] >= CLOSE_STEPS:
            state.update(phase=3, t=0, pull=eef + rng.uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]))
    else:
        target, grip = state["pull"], 1.0
        if state["t"] > 15:  # a new pull direction now and then; sometimes let go
            state.update(t=0, pull=eef + rng.uniform([-0.1, -0.1, -0.05], [0.1, 0.1, 0.2]))
            if rng.uniform() < 0.2:
                state.update(phase=0)
    action = np.zeros(4)
    action[:3] = np.clip(GAIN * (target - eef), -1.0, 1.0)
    action[3] = grip
    return action


def collect_single_arm_episodes(
    env_id: str, env_options: dict, acting_arm: int, episodes: int, seed: int, noise: float = 0.2
) -> dict:
    """`episodes` episodes of `env_id` in which only arm `acting_arm` acts (the others are held).

    Returns ``obs`` [N, T+1, o], ``actions`` [N, T, a] (executed: held arms' slices zero), ``achieved_goal``
    [N, T+1, g] (all float32), ``layout`` (list of (name, start, stop) of the observation vector) and
    ``action_slices`` (list of (start, stop) per arm). Episode i is reset with seed ``seed + i``; `noise` is the
    standard deviation of the Gaussian noise on the scripted actions."""
    if episodes < 1:
        raise ValueError(f"episodes: must be >= 1, got {episodes}")
    probe = make_env(env_id, **env_options)
    n_arms = int(getattr(probe, "n_arms", 1))
    probe.close()
    if not 0 <= acting_arm < n_arms:
        raise ValueError(f"acting_arm: {acting_arm} out of range ({env_id} has {n_arms} arm(s))")
    held = tuple(i for i in range(n_arms) if i != acting_arm)
    env = make_env(env_id, **{**env_options, "held_arms": held, "seed": seed})
    try:
        layout = {name: sl for name, sl in env.observation_layout()}
        sl = env.action_slices[acting_arm]
        rng = np.random.default_rng(seed)
        horizon, act_dim = env.horizon, env.action_space.shape[0]
        all_obs, all_act, all_ag = [], [], []
        for i in range(episodes):
            o, _ = env.reset(seed=seed + i)
            obs, ag, acts = [o["observation"]], [o["achieved_goal"]], []
            random_episode = rng.uniform() < RANDOM_EPISODE_PROB
            state = {"phase": 0, "t": 0}
            for _ in range(horizon):
                a = np.zeros(act_dim)
                if random_episode:
                    a[sl] = rng.uniform(-1.0, 1.0, sl.stop - sl.start)
                else:
                    a[sl] = _scripted_action(obs[-1], layout, acting_arm, state, rng)
                    a[sl] += noise * rng.standard_normal(sl.stop - sl.start)
                a = np.clip(a, -1.0, 1.0).astype(np.float32)
                o, *_ = env.step(a)
                obs.append(o["observation"])
                ag.append(o["achieved_goal"])
                acts.append(a)
            all_obs.append(np.stack(obs))
            all_act.append(np.stack(acts))
            all_ag.append(np.stack(ag))
        return {
            "obs": np.stack(all_obs).astype(np.float32),
            "actions": np.stack(all_act).astype(np.float32),
            "achieved_goal": np.stack(all_ag).astype(np.float32),
            "layout": [(name, s.start, s.stop) for name, s in env.observation_layout()],
            "action_slices": [(s.start, s.stop) for s in env.action_slices],
        }
    finally:
        env.close()
