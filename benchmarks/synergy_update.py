"""Learner updates per CPU-second with the synergy reward (f_A, f_B frozen, f_joint trained on every batch) against
the same learner without it, TwoArmLift sizes (obs 101, goal 6, action 8), 3x256 actor and critic, batch 256, one
torch thread.

Each side is a real `Learner` (its `train_step`: normaliser update, [synergy: r_int from f_joint and f_composed,
f_joint's Adam step, reward mixing], the DDPG update, target averaging and weight broadcasts on a local Zenoh
session) fed the same fixed synthetic batches; the estimators are untrained models of the real architecture (4 x 64),
which cost what trained ones cost. The sides take turns in timed windows, so a shared machine's drift hits them
alike; medians of the windows. Extra sides: the joint reward with its analytic actor gradient (`--synergy-gradient`)
and the true-next reward (no f_joint); and the clipped double Q (`--twin-critics`) without and with the joint reward.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks._common import bench_run_id, load_note, median, ratio, say

NAME = "synergy_update"
DESCRIPTION = "learner updates per CPU-second with the synergy reward (f_joint trained online) vs without, TwoArmLift sizes"

ENV = "robosuite:TwoArmLift"
OBS_DIM, GOAL_DIM, ACT_DIM, HORIZON = 101, 6, 8, 100
BATCH = 256
SIDES = {  # name: LearnerConfig overrides
    "without synergy": {},
    "synergy joint": {"synergy_reward": "joint"},
    "synergy joint + gradient": {"synergy_reward": "joint", "synergy_gradient": True},
    "synergy true-next": {"synergy_reward": "true-next"},
    "twin critics": {"twin_critics": True},  # no synergy: what --twin-critics costs the plain update
    "synergy joint + twin critics": {"synergy_reward": "joint", "twin_critics": True},
}


def two_arm_layout() -> list[tuple[str, int, int]]:
    """TwoArmLift's observation layout (docs/robosuite.md) without building the simulator: 2 x 40 arm entries, the
    pot (15), the handles (6); tests/synergy_fixtures.py uses it too."""
    sizes = []
    for i in range(2):
        for name, size in (("joint_pos_sin", 7), ("joint_pos_cos", 7), ("joint_vel", 7), ("eef_pos", 3),
                           ("eef_rot6", 6), ("eef_linvel", 3), ("gripper_qpos", 2), ("gripper_qvel", 2),
                           (f"eef_to_handle{i}", 3)):
            sizes.append((f"arm{i}/{name}", size))
    sizes += [("pot/pos", 3), ("pot/rot6", 6), ("pot/linvel", 3), ("pot/angvel", 3), ("handle0/pos", 3), ("handle1/pos", 3)]
    out, start = [], 0
    for name, size in sizes:
        out.append((name, start, start + size))
        start += size
    return out


def _estimators(path: Path) -> Path:
    import torch

    from learner.forward_models import ForwardModel, model_layout, save_estimators

    layout, slices = two_arm_layout(), [(0, 4), (4, 8)]
    torch.manual_seed(0)
    models = {f"arm{i}": ForwardModel(model_layout(layout, slices, (i,))) for i in range(2)}
    return save_estimators(path, models, ENV, OBS_DIM, ACT_DIM, layout, slices)


def _batches(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs = rng.normal(size=(BATCH, OBS_DIM)).astype(np.float32)
        out.append({
            "obs": obs,
            "goal": rng.normal(size=(BATCH, GOAL_DIM)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(BATCH, ACT_DIM)).astype(np.float32),
            "rewards": -(rng.random(BATCH) < 0.9).astype(np.float32),
            "next_obs": (obs + 0.01 * rng.normal(size=obs.shape)).astype(np.float32),
        })
    return out


def _window(learner, batches: list[dict], seconds: float) -> tuple[float, float]:
    n = 0
    t0, c0 = time.monotonic(), time.process_time()
    while time.monotonic() - t0 < seconds:
        learner.train_step(batches[n % len(batches)])
        n += 1
    return n / max(1e-9, time.process_time() - c0), n / (time.monotonic() - t0)


def run(quick: bool = False) -> dict:
    import torch

    from common.config import ZenohConfig, resolve
    from common.envs import EnvSpec
    from common.transport import open_session
    from learner.batch_source import InProcessBatchSource
    from learner.learner import Learner

    say(NAME, load_note())
    rounds, seconds = (2, 2.0) if quick else (4, 5.0)
    spec = EnvSpec(OBS_DIM, GOAL_DIM, ACT_DIM, HORIZON, 1.0)
    batches = _batches(8)
    threads_before = torch.get_num_threads()
    learners = {}
    cpu: dict[str, list[float]] = {n: [] for n in SIDES}
    wall: dict[str, list[float]] = {n: [] for n in SIDES}
    with tempfile.TemporaryDirectory(prefix="coop-synergy-bench-") as tmp, open_session(ZenohConfig()) as session:
        est = str(_estimators(Path(tmp) / "est.pt"))
        try:
            for i, (name, over) in enumerate(SIDES.items()):
                toml = {"env": {"env": ENV}, "learner": {"synergy": est if "synergy_reward" in over else "", **over}}
                cfgs = resolve(["run", "env", "zenoh", "replay", "learner"], None, toml)
                # batches are handed to train_step directly: the source is only the learner's interface's holder
                idle = InProcessBatchSource(None, cfgs["learner"].batch_size)
                learners[name] = Learner(cfgs, spec, idle, session, bench_run_id(NAME) + f"-{i}", Path(tmp) / f"run{i}",
                                         threading.Event())
            torch.set_num_threads(1)
            for learner in learners.values():  # warm-up: first-call costs (imports, allocator) out of the windows
                _window(learner, batches, 0.5)
            for r in range(rounds):
                order = list(SIDES) if r % 2 == 0 else list(reversed(SIDES))
                for name in order:
                    c, w = _window(learners[name], batches, seconds)
                    cpu[name].append(c)
                    wall[name].append(w)
                say(NAME, f"round {r + 1}/{rounds}: updates per CPU-second " + ", ".join(f"{n} {cpu[n][-1]:.1f}" for n in SIDES))
        finally:
            for learner in learners.values():
                learner.close()
            torch.set_num_threads(threads_before)
    res = {n: median(cpu[n]) for n in SIDES}
    base, value = res["without synergy"], res["synergy joint"]
    say(NAME, f"synergy joint {value:.1f} vs without {base:.1f} updates per CPU-second -> ratio {ratio(value, base):.3f} "
        f"(+ gradient {res['synergy joint + gradient']:.1f}, true-next {res['synergy true-next']:.1f}); twin critics "
        f"{res['twin critics']:.1f} -> ratio {ratio(res['twin critics'], base):.3f}, with synergy joint "
        f"{res['synergy joint + twin critics']:.1f} -> {ratio(res['synergy joint + twin critics'], value):.3f} of joint alone")
    return {
        "value": value,
        "baseline": base,
        "unit": "learner updates of batch 256 per CPU-second (TwoArmLift sizes, 3x256, one torch thread)",
        "joint_gradient": res["synergy joint + gradient"],
        "joint_gradient_ratio": ratio(res["synergy joint + gradient"], base),
        "true_next": res["synergy true-next"],
        "true_next_ratio": ratio(res["synergy true-next"], base),
        "twin_critics": res["twin critics"],
        "twin_critics_ratio": ratio(res["twin critics"], base),
        "joint_twin_critics": res["synergy joint + twin critics"],
        "joint_twin_critics_ratio_to_joint": ratio(res["synergy joint + twin critics"], value),
        "wall": {n: median(wall[n]) for n in SIDES},
        "load": load_note(),
    }
