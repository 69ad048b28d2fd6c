"""Env steps/s per process with random actions: raw robosuite vs the coop-rl goal wrapper, Lift and TwoArmLift; and
the wrapper with robosuite's action limits memoised (the default) against recomputed (robosuite as shipped); the
wrapper on robosuite's own step (`robosuite_step="native"`; `python -m benchmarks robosuite_step` times the fast one).

Both sides use the same controller (robosuite 1.5 BASIC composite, OSC_POSITION arms + GRIP grippers), 20 Hz,
hard_reset=False, no renderer, no camera observations; episodes of the wrapper's default horizon, resets included
in the timing. The full run also times robosuite's out-of-the-box settings for TwoArmLift (camera observations and
hard resets on) in a subprocess, since that needs an off-screen GL context. Run: ``python -m benchmarks`` or
``python -c "from benchmarks.env_speed import run; print(run(quick=True))"``.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np

NAME = "env_speed"
DESCRIPTION = "env steps/s per process, random actions: raw robosuite vs the goal-env wrapper (Lift, TwoArmLift)"

TASKS = ("Lift", "TwoArmLift")


def _raw_env(task: str, horizon: int) -> Any:
    from common.envs.quiet import quiet_robosuite_import
    from common.envs.robosuite import DEFAULT_ROBOTS, controller_configs

    quiet_robosuite_import()
    import robosuite as suite

    robots = DEFAULT_ROBOTS[task]
    return suite.make(
        task,
        robots=robots,
        controller_configs=controller_configs("osc_position", robots),
        control_freq=20,
        horizon=horizon,
        ignore_done=True,
        hard_reset=False,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        reward_shaping=False,
        seed=0,
    )


def _time_raw(env: Any, steps: int, horizon: int, rng: np.random.Generator) -> tuple[float, float]:
    """(wall-clock steps/s, process-CPU steps/s)."""
    low, high = env.action_spec
    env.reset()
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, steps + 1):
        env.step(rng.uniform(low, high))
        if i % horizon == 0:
            env.reset()
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)


def _time_wrapped(env: Any, steps: int, rng: np.random.Generator) -> tuple[float, float]:
    """(wall-clock steps/s, process-CPU steps/s)."""
    shape = env.action_space.shape
    env.reset(seed=0)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, size=shape))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)


_DEFAULT_SNIPPET = """
import time, numpy as np, robosuite as suite
env = suite.make("TwoArmLift", robots=["Panda", "Panda"], seed=0)
env.reset(); low, high = env.action_spec; rng = np.random.default_rng(0)
for _ in range(10): env.step(rng.uniform(low, high))
t0 = time.perf_counter()
for _ in range({steps}): env.step(rng.uniform(low, high))
print("STEPS_PER_S", {steps} / (time.perf_counter() - t0))
"""


def _time_robosuite_defaults(steps: int) -> float | None:
    """TwoArmLift with suite.make's defaults (use_camera_obs=True: a 256x256 agentview render every step)."""
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "osmesa")
    env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    try:
        out = subprocess.run(
            [sys.executable, "-c", _DEFAULT_SNIPPET.format(steps=steps)],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    for line in out.stdout.splitlines():
        if line.startswith("STEPS_PER_S"):
            return float(line.split()[1])
    return None


def run(quick: bool = False) -> dict:
    """Measure and print; returns the benchmark record (value = wrapped TwoArmLift steps/s, baseline = raw)."""
    import logging

    from common.envs.robosuite import DEFAULT_HORIZON, make_robosuite_env
    from common.envs.robosuite_setup import memoise_action_limits

    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    warmup, steps, rounds = (20, 60, 3) if quick else (100, 1000, 3)
    details: dict[str, Any] = {"steps_per_round": steps, "rounds": rounds, "warmup_steps": warmup}
    details["load_average_1min"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    for task in TASKS:
        horizon = DEFAULT_HORIZON[task]
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        raw = _raw_env(task, horizon)
        wrapped = make_robosuite_env(task, seed=0, robosuite_step="native")  # the fast step: benchmarks/robosuite_step
        details[f"{task}_make_s"] = round((time.perf_counter() - t0) / 2, 2)
        _time_raw(raw, warmup, horizon, rng)  # warm-up: first steps and numba-compiled helpers
        _time_wrapped(wrapped, warmup, rng)
        raw_rates, wrapped_rates, recomputed_rates = [], [], []
        for k in range(rounds):  # interleaved, order alternating, so load changes hit all sides alike
            if k % 2:
                wrapped_rates.append(_time_wrapped(wrapped, steps, rng))
            memoise_action_limits(False)  # robosuite as shipped: raw, and the wrapper without the memo
            raw_rates.append(_time_raw(raw, steps, horizon, rng))
            recomputed_rates.append(_time_wrapped(wrapped, steps, rng))
            memoise_action_limits(True)
            if not k % 2:
                wrapped_rates.append(_time_wrapped(wrapped, steps, rng))
        raw.close()
        wrapped.close()
        r, w = (statistics.median(x[0] for x in rates) for rates in (raw_rates, wrapped_rates))
        rc, wc = (statistics.median(x[1] for x in rates) for rates in (raw_rates, wrapped_rates))
        details[f"{task}_raw_steps_per_s"] = round(r, 1)
        details[f"{task}_wrapped_steps_per_s"] = round(w, 1)
        details[f"{task}_ratio"] = round(w / r, 3)
        details[f"{task}_raw_cpu_steps_per_s"] = round(rc, 1)
        details[f"{task}_wrapped_cpu_steps_per_s"] = round(wc, 1)
        details[f"{task}_cpu_ratio"] = round(wc / rc, 3)
        m = statistics.median(x[1] for x in recomputed_rates)
        details[f"{task}_wrapped_recomputed_limits_cpu_steps_per_s"] = round(m, 1)
        details[f"{task}_memo_cpu_ratio"] = round(wc / m, 3)
        print(
            f"{task:<11} raw robosuite {r:7.1f} steps/s   wrapped {w:7.1f} steps/s   ratio {w / r:.3f}"
            f"   (per CPU-second: raw {rc:.1f}, wrapped {wc:.1f}, ratio {wc / rc:.3f})"
        )
        print(
            f"{task:<11} wrapped, action limits memoised {wc:7.1f} / recomputed (robosuite's own) {m:7.1f}"
            f" steps per CPU-second   ratio {wc / m:.3f}"
        )
    if not quick:
        default = _time_robosuite_defaults(50)
        details["TwoArmLift_robosuite_defaults_steps_per_s"] = None if default is None else round(default, 1)
        if default is not None:
            print(f"TwoArmLift  suite.make defaults (camera obs, hard reset): {default:.1f} steps/s")
    value, baseline = details["TwoArmLift_wrapped_steps_per_s"], details["TwoArmLift_raw_steps_per_s"]
    return {
        "bench": NAME,
        "value": value,
        "baseline": baseline,
        "ratio": round(value / baseline, 3),
        "unit": "env steps/s",
        "details": details,
    }


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv))
