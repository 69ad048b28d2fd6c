"""Shared by the synergy tests: a TwoArmLift-shaped observation layout and untrained forward models on it, so the
learner side runs without the simulator."""

from __future__ import annotations

from pathlib import Path

import torch

from learner.forward_models import ForwardModel, model_layout, save_estimators

ENV = "robosuite:TwoArmLift"
OBS_DIM, GOAL_DIM, ACT_DIM = 101, 6, 8
ACTION_SLICES = [(0, 4), (4, 8)]


def two_arm_layout() -> list[tuple[str, int, int]]:
    """TwoArmLift's observation layout (docs/robosuite.md): 2 x 40 arm entries, the pot (15), the handles (6)."""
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
    assert start == OBS_DIM
    return out


LAYOUT = two_arm_layout()


def arm_model(arm: int, seed: int = 0) -> ForwardModel:
    """An untrained (random) single-arm model of `arm`."""
    torch.manual_seed(seed)
    return ForwardModel(model_layout(LAYOUT, ACTION_SLICES, (arm,)))


def joint_model(seed: int = 2) -> ForwardModel:
    torch.manual_seed(seed)
    return ForwardModel(model_layout(LAYOUT, ACTION_SLICES, (0, 1)))


def write_estimators(path: Path, env: str = ENV, obs_dim: int = OBS_DIM) -> Path:
    """An estimator file of two random single-arm models (with a non-trivial change scale)."""
    models = {"arm0": arm_model(0, 0), "arm1": arm_model(1, 1)}
    for m in models.values():
        with torch.no_grad():
            m.delta_std.fill_(0.01)
    return save_estimators(path, models, env, obs_dim, ACT_DIM, LAYOUT, ACTION_SLICES, {"note": "test"})
