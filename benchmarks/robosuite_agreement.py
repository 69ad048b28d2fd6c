"""Does the fast robosuite step behave like robosuite's own once contacts make trajectories chaotic? TwoArmLift.

Three measurements, each on both paths (`robosuite_step` "fast" and "native") from the same resets and actions:

1. Parting: grasped starts (both hands closed on the handles, the pot in contact everywhere) and random actions; the
   first step at which the fast trajectory is 1 mm (any qpos entry) away from robosuite's, beside the same for
   robosuite against itself (a) with the start's joint positions moved by 1e-12 rad, once, and (b) with every
   actuator command it writes multiplied by 1 + 1e-11 N(0, 1) at every substep, the earliest of 3 noise draws: a
   difference of the size the two control laws' rounding makes (at most 1.7e-11 relative, measured along a parting
   episode), all along the episode. An episode that parts on the fast path parts under that noise too: chaos.
2. Random-policy statistics over `episodes` episodes (resets seed 0, 1, ...; uniform actions from per-episode
   generators, the same on both paths): the pot's highest rise, the handles' mean distance to their targets at the
   end, and how far the handles moved. The difference of the means with its 95% interval (Welch): it should hold 0.
3. With COOP_BENCH_AGREEMENT_CHECKPOINT=PATH (a TwoArmLift checkpoint): the deterministic policy on 100 fresh
   episodes (seeds 1,000,000 on) on each path: success with Wilson intervals and a two-proportion z-test, and the
   statistics of 2. under the policy. COOP_BENCH_AGREEMENT_GRASP_START=P starts the policy's episodes grasped with
   probability P (for a policy that lifts from grasped starts before it has learned to grasp).

Last line: value = fast, baseline = native: the policy's success rate where a checkpoint is given, else the random
policy's mean pot rise (m). `--quick`: 4 parting episodes, 30 random episodes, 20 policy episodes.
COOP_BENCH_AGREEMENT_PARTS=parting,random,policy (the default: all) runs only the parts named.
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
NOISE, DRAWS = 1e-11, 3  # the rounding-sized control: relative noise on robosuite's commands, draws per episode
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


def parting_step(traj: np.ndarray, ref: np.ndarray) -> int:
    """The first step (1-based) at which any qpos entry of `traj` is PART_TOL away from `ref`; len + 1 if none."""
    over = np.nonzero(np.max(np.abs(traj - ref), axis=1) > PART_TOL)[0]
    return int(over[0]) + 1 if len(over) else len(ref) + 1


def _parting(episodes: int) -> dict:
    import mujoco

    from common.envs import make_env
    from common.envs.robosuite_fast import FastStep

    env = make_env("robosuite:TwoArmLift", seed=0, robosuite_step="native", grasp_start_prob=1.0)
    fast = FastStep(env.robosuite_env)
    m, d, rs = env._m, env._d, env.robosuite_env
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    parted: dict[str, list[int]] = {"fast": [], "native_1e-12": [], "native_ctrl_1e-11": []}
    original = rs._pre_action
    noise = np.random.default_rng(2)

    def rounding_noise(action, policy_step=False):  # robosuite's commands, moved by a rounding-sized relative error
        original(action, policy_step)
        d.ctrl[:] *= 1.0 + NOISE * noise.standard_normal(d.ctrl.shape)

    rng = np.random.default_rng(1)
    for ep in range(episodes):
        env.reset(seed=ep)
        start = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, start, spec)
        grips = [robot.gripper[arm].current_action.copy() for robot, arm in env._arms]
        actions = rng.uniform(-1.0, 1.0, (env.horizon, rs.action_dim))
        paths = {}
        for kind in ("native", "fast", "native_1e-12", *(f"native_ctrl_1e-11_{k}" for k in range(DRAWS))):
            mujoco.mj_setState(m, d, start, spec)
            for (robot, arm), g in zip(env._arms, grips, strict=True):
                robot.gripper[arm].current_action = g.copy()
            if kind == "native_1e-12":
                for arm in fast.arms:
                    d.qpos[arm.qpos] += 1e-12
            rs._pre_action = rounding_noise if kind.startswith("native_ctrl") else original
            traj = []
            for a in actions:
                (fast.step if kind == "fast" else rs.step)(a)
                traj.append(d.qpos.copy())
            paths[kind] = np.array(traj)
        rs._pre_action = original
        ref = paths["native"]
        parted["fast"].append(parting_step(paths["fast"], ref))
        parted["native_1e-12"].append(parting_step(paths["native_1e-12"], ref))
        parted["native_ctrl_1e-11"].append(min(parting_step(paths[f"native_ctrl_1e-11_{k}"], ref) for k in range(DRAWS)))
    env.close()
    return parted


def _behaviour(kind: str, episodes: int, checkpoint: str = "", seed0: int = 0, grasp_start: float = 0.0
               ) -> dict[str, list[float]]:
    """Per episode (resets seed0, seed0 + 1, ...) on the `kind` path: success at the last step, the pot's highest
    rise, the handles' mean distance to their targets at the end and how far they moved. Uniform random actions from
    per-episode generators, or the deterministic policy of `checkpoint`."""
    from common.envs import make_env
    from common.policy import NumpyPolicy

    options: dict[str, Any] = {}
    policy = None
    env_id = "robosuite:TwoArmLift"
    if checkpoint:
        from learner.policy_files import weights_from_checkpoint

        weights, state = weights_from_checkpoint(checkpoint)
        env_id, options, policy = state["env"], dict(state.get("env_options") or {}), NumpyPolicy(weights)
    env = make_env(env_id, seed=0, **{**options, "robosuite_step": kind, "grasp_start_prob": grasp_start})
    layout = dict(env.observation_layout())
    stats: dict[str, list[float]] = {"success": [], "pot_rise_max": [], "handle_goal_dist_end": [], "handle_moved": []}
    for ep in range(seed0, seed0 + episodes):
        obs, _ = env.reset(seed=ep)
        rng = np.random.default_rng(10_000 + ep)
        z0 = float(obs["observation"][layout["pot/pos"]][2])
        a0 = obs["achieved_goal"].astype(np.float64)
        rise, info = 0.0, {}
        for _ in range(env.horizon):
            if policy is None:
                action = rng.uniform(-1.0, 1.0, env.action_space.shape)
            else:
                action = policy(obs["observation"], obs["desired_goal"])
            obs, _, _, _, info = env.step(action)
            rise = max(rise, float(obs["observation"][layout["pot/pos"]][2]) - z0)
        ag, g = obs["achieved_goal"].astype(np.float64), obs["desired_goal"].astype(np.float64)
        stats["success"].append(float(info.get("is_success", 0.0)))
        stats["pot_rise_max"].append(rise)
        stats["handle_goal_dist_end"].append(float(np.mean(np.linalg.norm((ag - g).reshape(2, 3), axis=1))))
        stats["handle_moved"].append(float(np.mean(np.linalg.norm((ag - a0).reshape(2, 3), axis=1))))
    env.close()
    return stats


def _compare(stats: dict[str, dict[str, list[float]]], what: str, out: dict) -> bool:
    """Print and record the fast - native difference of each statistic's mean with its 95% interval; True where
    every interval holds 0."""
    agree = True
    for key in stats["native"]:
        f, n = stats["fast"][key], stats["native"][key]
        if statistics.variance(f) + statistics.variance(n) == 0.0:
            diff = lo = hi = statistics.fmean(f) - statistics.fmean(n)
        else:
            diff, lo, hi = welch(f, n)
        agree &= lo <= 0.0 <= hi
        out[f"{what}_{key}_fast"] = round(statistics.fmean(f), 5)
        out[f"{what}_{key}_native"] = round(statistics.fmean(n), 5)
        out[f"{what}_{key}_diff_ci"] = [round(lo, 5), round(hi, 5)]
        print(f"{what}, {len(f)} episodes: {key}: fast {statistics.fmean(f):.4f}, native {statistics.fmean(n):.4f}; "
              f"difference {diff:+.4f} [{lo:+.4f}, {hi:+.4f}]", flush=True)
    out[f"{what}_agree"] = agree
    return agree


def run(quick: bool = False) -> dict:
    import logging

    from common.evaluation import EvalResult

    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    part_eps, random_eps = (4, 30) if quick else (20, 200)
    out: dict[str, Any] = {"parting_episodes": part_eps, "random_episodes": random_eps, "part_tolerance_m": PART_TOL}
    parts = set(os.environ.get("COOP_BENCH_AGREEMENT_PARTS", "parting,random,policy").split(","))

    parted = _parting(part_eps) if "parting" in parts else {}
    for kind, steps in parted.items():
        out[f"parting_step_median_{kind}"] = statistics.median(steps)
        out[f"parted_within_horizon_{kind}"] = sum(s <= 100 for s in steps)
        out[f"parting_steps_{kind}"] = steps
        print(f"parting (> {PART_TOL:g} in qpos), grasped starts: {kind:>17} vs native: parted in "
              f"{sum(s <= 100 for s in steps)}/{part_eps} episodes within 100 steps, median step "
              f"{statistics.median(steps)} (range {min(steps)}-{max(steps)}; 101: not parted)", flush=True)

    if "random" in parts:
        _compare({kind: _behaviour(kind, random_eps) for kind in ("native", "fast")}, "random", out)

    checkpoint = os.environ.get("COOP_BENCH_AGREEMENT_CHECKPOINT", "")
    if checkpoint and "policy" in parts:
        episodes = 20 if quick else 100
        grasp = float(os.environ.get("COOP_BENCH_AGREEMENT_GRASP_START", "0"))
        out["policy_grasp_start_prob"] = grasp
        stats = {kind: _behaviour(kind, episodes, checkpoint, EVAL_SEED, grasp) for kind in ("native", "fast")}
        _compare(stats, "policy", out)
        k = {kind: int(sum(stats[kind]["success"])) for kind in stats}
        for kind in stats:
            lo, hi = EvalResult(episodes, k[kind], 0.0).wilson_interval()
            out[f"policy_success_{kind}_ci"] = [round(lo, 3), round(hi, 3)]
            print(f"policy {checkpoint}: {kind}: {k[kind]}/{episodes} fresh episodes, 95% CI [{lo:.3f}, {hi:.3f}]",
                  flush=True)
        p = two_proportions(k["fast"], episodes, k["native"], episodes)
        out["policy_two_proportion_p"] = round(p, 4)
        out["checkpoint"] = checkpoint
        print(f"policy: two-proportion z-test p = {p:.3f}", flush=True)
        value, baseline, unit = k["fast"] / episodes, k["native"] / episodes, "success rate"
    elif "random_pot_rise_max_fast" in out:
        value, baseline, unit = out["random_pot_rise_max_fast"], out["random_pot_rise_max_native"], "m (pot rise)"
    else:
        value = out.get("parting_step_median_fast", float("nan"))
        baseline = out.get("parting_step_median_native_ctrl_1e-11", float("nan"))
        unit = "steps until the trajectories part (fast vs native; native with rounding-sized noise vs native)"
    return {"value": value, "baseline": baseline, "unit": unit, **out}


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv))
