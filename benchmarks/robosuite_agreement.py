"""Does the fast robosuite step behave like robosuite's own once contacts make trajectories chaotic? TwoArmLift.

Three measurements, each on both paths (`robosuite_step` "fast" and "native") from the same resets and actions:

1. Parting: grasped starts (both hands closed on the handles, the pot in contact everywhere) and random actions; the
   first step at which the fast trajectory is 1 mm (any qpos entry) away from robosuite's, beside the same for
   robosuite against itself with the start's joint positions moved by 1e-12 rad: chaos parts both alike.
2. Random-policy statistics over `episodes` episodes (resets seed 0, 1, ...; uniform actions from per-episode
   generators, the same on both paths): the pot's highest rise, the handles' mean distance to their targets at the
   end, and how far the handles moved. The difference of the means with its 95% interval (Welch): it should hold 0.
3. With COOP_BENCH_AGREEMENT_CHECKPOINT=PATH (a TwoArmLift checkpoint): the deterministic policy on 100 fresh
   episodes (seeds 1,000,000 on) on each path, success with Wilson intervals and a two-proportion z-test.

Last line: value = fast, baseline = native: the policy's success rate where a checkpoint is given, else the random
policy's mean pot rise (m). `--quick`: 4 parting episodes and 30 random episodes.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
from typing import Any

import numpy as np

NAME = "robosuite_agreement"
DESCRIPTION = "TwoArmLift behaviour on the fast step vs robosuite's own: chaos onset, random-policy stats, a policy"

PART_TOL = 1e-3
EVAL_SEED = 1_000_000


def welch(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """mean(a) - mean(b) and its 95% interval (normal approximation of Welch's)."""
    diff = statistics.fmean(a) - statistics.fmean(b)
    se = math.sqrt(statistics.variance(a) / len(a) + statistics.variance(b) / len(b))
    return diff, diff - 1.96 * se, diff + 1.96 * se


def two_proportions(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p-value of the pooled two-proportion z-test."""
    p = (k1 + k2) / (n1 + n2)
    se = math.sqrt(p * (1 - p) * (1 / n1 + 1 / n2))
    if se == 0.0:
        return 1.0
    z = (k1 / n1 - k2 / n2) / se
    return math.erfc(abs(z) / math.sqrt(2))


def _parting(episodes: int) -> dict:
    import mujoco

    from common.envs import make_env
    from common.envs.robosuite_fast import FastStep

    env = make_env("robosuite:TwoArmLift", seed=0, robosuite_step="native", grasp_start_prob=1.0)
    fast = FastStep(env.robosuite_env)
    m, d, rs = env._m, env._d, env.robosuite_env
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    parted: dict[str, list[int]] = {"fast": [], "native_1e-12": []}
    rng = np.random.default_rng(1)
    for ep in range(episodes):
        env.reset(seed=ep)
        start = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, start, spec)
        grips = [robot.gripper[arm].current_action.copy() for robot, arm in env._arms]
        actions = rng.uniform(-1.0, 1.0, (env.horizon, rs.action_dim))
        paths = {}
        for kind in ("native", "fast", "native_1e-12"):
            mujoco.mj_setState(m, d, start, spec)
            for (robot, arm), g in zip(env._arms, grips, strict=True):
                robot.gripper[arm].current_action = g.copy()
            if kind == "native_1e-12":
                for arm in fast.arms:
                    d.qpos[arm.qpos] += 1e-12
            traj = []
            for a in actions:
                (fast.step if kind == "fast" else rs.step)(a)
                traj.append(d.qpos.copy())
            paths[kind] = np.array(traj)
        for kind in parted:
            gap = np.max(np.abs(paths[kind] - paths["native"]), axis=1)
            over = np.nonzero(gap > PART_TOL)[0]
            parted[kind].append(int(over[0]) + 1 if len(over) else env.horizon + 1)
    env.close()
    return parted


def _random_stats(kind: str, episodes: int) -> dict[str, list[float]]:
    from common.envs import make_env

    env = make_env("robosuite:TwoArmLift", seed=0, robosuite_step=kind)
    layout = dict(env.observation_layout())
    stats: dict[str, list[float]] = {"pot_rise_max": [], "handle_goal_dist_end": [], "handle_moved": []}
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        rng = np.random.default_rng(10_000 + ep)
        z0 = float(obs["observation"][layout["pot/pos"]][2])
        a0 = obs["achieved_goal"].astype(np.float64)
        rise = 0.0
        for _ in range(env.horizon):
            obs, *_ = env.step(rng.uniform(-1.0, 1.0, env.action_space.shape))
            rise = max(rise, float(obs["observation"][layout["pot/pos"]][2]) - z0)
        ag, g = obs["achieved_goal"].astype(np.float64), obs["desired_goal"].astype(np.float64)
        stats["pot_rise_max"].append(rise)
        stats["handle_goal_dist_end"].append(float(np.mean(np.linalg.norm((ag - g).reshape(2, 3), axis=1))))
        stats["handle_moved"].append(float(np.mean(np.linalg.norm((ag - a0).reshape(2, 3), axis=1))))
    env.close()
    return stats


def _policy_success(kind: str, checkpoint: str, episodes: int) -> tuple[int, int]:
    from common.envs import make_env
    from common.evaluation import run_episodes
    from common.policy import NumpyPolicy
    from learner.learner import weights_from_checkpoint

    weights, state = weights_from_checkpoint(checkpoint)
    options = dict(state.get("env_options") or {})
    options["robosuite_step"] = kind
    env = make_env(state["env"], **options)
    policy = NumpyPolicy(weights)
    rng = np.random.default_rng(EVAL_SEED)
    successes = 0
    for i in range(episodes):
        successes += run_episodes(env, policy, 1, seed=EVAL_SEED + i, rng=rng).successes
    env.close()
    return successes, episodes


def run(quick: bool = False) -> dict:
    import logging

    from common.evaluation import EvalResult

    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    part_eps, random_eps = (4, 30) if quick else (20, 200)
    out: dict[str, Any] = {"parting_episodes": part_eps, "random_episodes": random_eps, "part_tolerance_m": PART_TOL}

    parted = _parting(part_eps)
    for kind, steps in parted.items():
        out[f"parting_step_median_{kind}"] = statistics.median(steps)
        print(f"parting (> {PART_TOL:g} in qpos), grasped starts: {kind:>13} vs native: median step "
              f"{statistics.median(steps)} (range {min(steps)}-{max(steps)}) of {part_eps} episodes", flush=True)

    stats = {kind: _random_stats(kind, random_eps) for kind in ("native", "fast")}
    agree = True
    for key in stats["native"]:
        f, n = stats["fast"][key], stats["native"][key]
        diff, lo, hi = welch(f, n)
        agree &= lo <= 0.0 <= hi
        out[f"random_{key}_fast"] = round(statistics.fmean(f), 5)
        out[f"random_{key}_native"] = round(statistics.fmean(n), 5)
        out[f"random_{key}_diff_ci"] = [round(lo, 5), round(hi, 5)]
        print(f"random policy, {random_eps} episodes: {key}: fast {statistics.fmean(f):.4f}, native "
              f"{statistics.fmean(n):.4f}; difference {diff:+.4f} [{lo:+.4f}, {hi:+.4f}]", flush=True)
    out["random_stats_agree"] = agree

    checkpoint = os.environ.get("COOP_BENCH_AGREEMENT_CHECKPOINT", "")
    if checkpoint:
        episodes = 20 if quick else 100
        res = {kind: _policy_success(kind, checkpoint, episodes) for kind in ("native", "fast")}
        for kind, (k, n) in res.items():
            lo, hi = EvalResult(n, k, 0.0).wilson_interval()
            out[f"policy_success_{kind}"] = k / n
            out[f"policy_success_{kind}_ci"] = [round(lo, 3), round(hi, 3)]
            print(f"policy {checkpoint}: {kind}: {k}/{n} fresh episodes, 95% CI [{lo:.3f}, {hi:.3f}]", flush=True)
        p = two_proportions(res["fast"][0], res["fast"][1], res["native"][0], res["native"][1])
        out["policy_two_proportion_p"] = round(p, 4)
        out["checkpoint"] = checkpoint
        print(f"policy: two-proportion z-test p = {p:.3f}", flush=True)
        value, baseline, unit = out["policy_success_fast"], out["policy_success_native"], "success rate"
    else:
        value, baseline, unit = out["random_pot_rise_max_fast"], out["random_pot_rise_max_native"], "m (pot rise)"
    return {"value": value, "baseline": baseline, "unit": unit, **out}


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv))
