"""Shared by the synergy tests: a TwoArmLift-shaped observation layout and untrained forward models on it, so the
learner side runs without the simulator."""

from __future__ import annotations

from pathlib import Path

import torch

from benchmarks.synergy_update import two_arm_layout
from learner.forward_models import ForwardModel, model_layout, save_estimators

ENV = "robosuite:TwoArmLift"
OBS_DIM, GOAL_DIM, ACT_DIM = 101, 6, 8
ACTION_SLICES = [(0, 4), (4, 8)]


LAYOUT = two_arm_layout()
assert LAYOUT[-1][2] == OBS_DIM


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
