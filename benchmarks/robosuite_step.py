"""Env steps per CPU-second of the fast robosuite step (common/envs/robosuite_fast.py) against robosuite's own step,
for Lift and TwoArmLift, and beside them the physics-only limit.

Each side is the goal env `coop train` builds (`make_env("robosuite:TASK", robosuite_step=...)`: the default
controller, OSC_POSITION arms and the Panda gripper at 20 Hz, 25 substeps of 2 ms) stepped with uniform random actions
in episodes of the task's horizon; only `env.step` is timed (resets are outside the clock), in process CPU time.
The physics-only limit replays the fast side's own states: from each state it recorded (positions, velocities,
warm start, the step's first commands) the same number of `mj_step` calls as an env step has substeps, with those
commands held and no controller, no observation; what no control law can beat on this model. Rounds interleave the
three (order alternating), the figures are medians over rounds. Last line: value = fast TwoArmLift, baseline = native
TwoArmLift, ratio; extra keys `Lift_ratio`, `TwoArmLift_physics_limit` (steps per CPU-second) and its ratio to native.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from typing import Any

import numpy as np

NAME = "robosuite_step"
DESCRIPTION = "env steps per CPU-second: the fast robosuite step vs robosuite's own, Lift and TwoArmLift, + physics"

TASKS = ("Lift", "TwoArmLift")


def _time_env(env: Any, steps: int, rng: np.random.Generator, record: list | None = None) -> float:
    """Env steps per CPU-second of `env.step` over `steps` random-action steps (resets untimed). With `record`,
    appends the MjData state and the first commands of every step (for the physics-only replay)."""
    import mujoco

    shape = env.action_space.shape
    m, d = env.robosuite_env.sim.model._model, env.robosuite_env.sim.data._data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    size = mujoco.mj_stateSize(m, spec)
    cpu = 0.0
    for _ in range(steps):
        action = rng.uniform(-1.0, 1.0, size=shape)
        if record is not None:
            state = np.empty(size)
            mujoco.mj_getState(m, d, state, spec)
        c0 = time.process_time()
        _, _, terminated, truncated, _ = env.step(action)
        cpu += time.process_time() - c0
        if record is not None:
            record.append((state, d.ctrl.copy()))
        if terminated or truncated:
            env.reset()
    return steps / cpu


def _time_physics(env: Any, record: list, substeps: int) -> float:
    """Steps per CPU-second of `substeps` mj_step calls from each recorded state, its commands held (the states are
    set outside the clock)."""
    import mujoco

    m, d = env.robosuite_env.sim.model._model, env.robosuite_env.sim.data._data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    cpu = 0.0
    for state, ctrl in record:
        mujoco.mj_setState(m, d, state, spec)
        d.ctrl[:] = ctrl
        c0 = time.process_time()
        for _ in range(substeps):
            mujoco.mj_step(m, d)
        cpu += time.process_time() - c0
    return len(record) / cpu


def run(quick: bool = False) -> dict:
    """Measure and print; returns the benchmark record."""
    import logging

    from common.envs import make_env

    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    warmup, steps, rounds = (20, 100, 3) if quick else (50, 500, 5)
    details: dict[str, Any] = {"steps_per_round": steps, "rounds": rounds, "warmup_steps": warmup}
    details["load_average_1min"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    for task in TASKS:
        envs = {kind: make_env(f"robosuite:{task}", robosuite_step=kind, seed=0) for kind in ("native", "fast")}
        substeps = envs["fast"]._fast.substeps
        rng = np.random.default_rng(0)
        for env in envs.values():
            env.reset(seed=0)
            _time_env(env, warmup, rng)  # first steps: numba's compiled code loaded, caches warm
        rates: dict[str, list[float]] = {"native": [], "fast": [], "physics": []}
        for k in range(rounds):
            order = ("native", "fast") if k % 2 == 0 else ("fast", "native")
            record: list = []
            for kind in order:
                rates[kind].append(_time_env(envs[kind], steps, rng, record if kind == "fast" else None))
            rates["physics"].append(_time_physics(envs["fast"], record, substeps))
            print(
                f"{task:<11} round {k + 1}/{rounds}: native {rates['native'][-1]:7.1f}  fast {rates['fast'][-1]:7.1f}"
                f"  physics only {rates['physics'][-1]:7.1f} env steps per CPU-second",
                flush=True,
            )
        for env in envs.values():
            env.close()
        native, fast, physics = (statistics.median(rates[kind]) for kind in ("native", "fast", "physics"))
        details[f"{task}_native"] = round(native, 1)
        details[f"{task}_fast"] = round(fast, 1)
        details[f"{task}_physics_limit"] = round(physics, 1)
        details[f"{task}_ratio"] = round(fast / native, 3)
        details[f"{task}_physics_limit_ratio"] = round(physics / native, 3)
        details[f"{task}_fast_of_limit"] = round(fast / physics, 3)
        print(
            f"{task:<11} median: fast {fast:.1f} / native {native:.1f} = {fast / native:.2f}x; physics-only limit "
            f"{physics:.1f} ({physics / native:.2f}x native; fast reaches {fast / physics:.0%} of it)",
            flush=True,
        )
    value, baseline = details["TwoArmLift_fast"], details["TwoArmLift_native"]
    return {
        "value": value,
        "baseline": baseline,
        "ratio": round(value / baseline, 3),
        "unit": "env steps per CPU-second",
        "Lift_ratio": details["Lift_ratio"],
        "TwoArmLift_physics_limit": details["TwoArmLift_physics_limit"],
        "TwoArmLift_physics_limit_ratio": details["TwoArmLift_physics_limit_ratio"],
        "details": details,
    }


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv))
