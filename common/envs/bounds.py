"""Plausible values per environment: each observation and goal dimension's range, and what the env defines about its
goals (issue 29: "tighter bounds by meaning").

`ENV_BOUNDS` holds, per env id, a range per dimension of the observation and of the goals (achieved and desired
alike), measured from real episodes of random actions and widened by a margin (each side: max(2, 3 x the measured
span); Euler angles at least +-3.25) so that what a trained policy reaches -- an object pushed across the table, faster motions -- stays inside,
while what no env produces (an observation of +-9e3) is refused. Fetch: the desired goal is constant within an
episode and the achieved goal *is* a slice of the observation (the gripper's position for Reach, the object's for
Push and PickAndPlace; gymnasium-robotics `fetch_env._get_obs`). An env id not in the table (robosuite's) is checked
only against `--max-abs-value`. The replay server checks episodes against it (`common.validation.check_plausible`).

Regenerate the table (prints the Python literal to paste below):

    python -m common.envs.bounds --episodes 20 FetchReach-v4 FetchPush-v4 FetchPickAndPlace-v4
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EnvBounds:
    """`obs_lo`/`obs_hi`: per observation dimension; `goal_lo`/`goal_hi`: per goal dimension (achieved and desired);
    `goal_constant`: the desired goal does not change within an episode; `achieved_in_obs`: (start, stop) of the
    observation slice the achieved goal equals, or None."""

    obs_lo: tuple[float, ...]
    obs_hi: tuple[float, ...]
    goal_lo: tuple[float, ...]
    goal_hi: tuple[float, ...]
    goal_constant: bool = True
    achieved_in_obs: tuple[int, int] | None = None


def widen(lo: np.ndarray, hi: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The measured [lo, hi] widened on each side by max(2, 3 x its span), rounded outwards to 2 decimals."""
    margin = np.maximum(2.0, 3.0 * (hi - lo))
    return (tuple(float(x) for x in np.floor((lo - margin) * 100) / 100),
            tuple(float(x) for x in np.ceil((hi + margin) * 100) / 100))


FETCH_MAX_ANGLE = 3.25  # the object's Euler angles (obs 11:14 of Push, PickAndPlace) reach +-pi

# python -m common.envs.bounds --episodes 20 FetchReach-v4 FetchPush-v4 FetchPickAndPlace-v4
ENV_BOUNDS: dict[str, EnvBounds] = {
    'FetchReach-v4': EnvBounds(
        obs_lo=(-0.95, -1.55, -1.59, -2.0, -2.0, -2.04, -2.03, -2.03, -2.01, -2.01),
        obs_hi=(3.57, 3.01, 2.86, 2.01, 2.01, 2.03, 2.03, 2.03, 2.03, 2.03),
        goal_lo=(-0.95, -1.55, -1.61),
        goal_hi=(3.57, 3.01, 2.86),
        goal_constant=True, achieved_in_obs=(0, 3),
    ),
    'FetchPush-v4': EnvBounds(
        obs_lo=(-0.94, -1.54, -1.59, -0.82, -1.4, -1.58, -2.21, -2.32, -2.35, -2.01, -2.0, -3.25, -3.25, -5.19, -2.03, -2.04, -2.03, -2.16, -2.24, -2.71, -2.03, -2.03, -2.03, -2.01, -2.01),
        obs_hi=(3.57, 3.0, 2.77, 3.5, 2.94, 2.44, 2.42, 2.28, 2.02, 2.0, 2.01, 3.25, 3.25, 5.05, 2.04, 2.03, 2.03, 2.12, 2.17, 2.81, 2.03, 2.03, 2.03, 2.03, 2.03),
        goal_lo=(-0.82, -1.4, -1.58),
        goal_hi=(3.5, 2.94, 2.44),
        goal_constant=True, achieved_in_obs=(3, 6),
    ),
    'FetchPickAndPlace-v4': EnvBounds(
        obs_lo=(-0.94, -1.55, -1.59, -0.84, -1.4, -2.0, -2.23, -2.31, -2.65, -2.01, -2.01, -6.39, -4.34, -5.47, -2.06, -2.03, -2.11, -2.09, -2.07, -2.33, -2.04, -2.03, -2.03, -2.03, -2.03),
        obs_hi=(3.57, 3.01, 2.85, 3.72, 2.9, 2.44, 2.42, 2.28, 2.02, 2.06, 2.06, 4.86, 5.76, 6.86, 2.05, 2.04, 2.03, 2.05, 2.33, 2.17, 2.03, 2.03, 2.03, 2.08, 2.08),
        goal_lo=(-0.84, -1.4, -2.37),
        goal_hi=(3.72, 2.9, 3.17),
        goal_constant=True, achieved_in_obs=(3, 6),
    ),
}


def env_bounds(env_id: str) -> EnvBounds | None:
    """The plausible values of `env_id`'s episodes, or None where the table has none."""
    return ENV_BOUNDS.get(env_id)


def measure(env_id: str, episodes: int, seed: int = 0) -> EnvBounds:
    """Roll `episodes` episodes of uniformly random actions and return the widened per-dimension ranges."""
    from common.envs import make_env

    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    obs, goals = [], []
    try:
        for i in range(episodes):
            o, _ = env.reset(seed=seed + i)
            done = False
            while not done:
                obs.append(o["observation"])
                goals += [o["achieved_goal"], o["desired_goal"]]
                o, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
                done = term or trunc
            obs.append(o["observation"])
            goals.append(o["achieved_goal"])
    finally:
        env.close()
    o, g = np.asarray(obs), np.asarray(goals)
    obs_lo, obs_hi = widen(o.min(0), o.max(0))
    if env_id.startswith("Fetch") and o.shape[1] == 25:  # the object's Euler angles: any, once it tumbles
        angles = slice(11, 14)
        obs_lo = obs_lo[:11] + tuple(min(x, -FETCH_MAX_ANGLE) for x in obs_lo[angles]) + obs_lo[14:]
        obs_hi = obs_hi[:11] + tuple(max(x, FETCH_MAX_ANGLE) for x in obs_hi[angles]) + obs_hi[14:]
    goal_lo, goal_hi = widen(g.min(0), g.max(0))
    achieved = (0, 3) if env_id.startswith("FetchReach") else (3, 6) if env_id.startswith("Fetch") else None
    return EnvBounds(obs_lo, obs_hi, goal_lo, goal_hi, env_id.startswith("Fetch"), achieved)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Measure each env's plausible observation and goal ranges.")
    p.add_argument("env_ids", nargs="+")
    p.add_argument("--episodes", type=int, default=20)
    args = p.parse_args(argv)
    print("ENV_BOUNDS: dict[str, EnvBounds] = {")
    for env_id in args.env_ids:
        b = measure(env_id, args.episodes)
        print(f"    {env_id!r}: EnvBounds(\n        obs_lo={b.obs_lo},\n        obs_hi={b.obs_hi},\n"
              f"        goal_lo={b.goal_lo},\n        goal_hi={b.goal_hi},\n"
              f"        goal_constant={b.goal_constant}, achieved_in_obs={b.achieved_in_obs},\n    ),")
    print("}")


if __name__ == "__main__":
    main()
