"""Actor and critic MLPs (baselines' HER: 3 x 256 ReLU; tanh actor scaled to the action bound)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def mlp(in_dim: int, out_dim: int, hidden: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


class Actor(nn.Module):
    """pi(o_norm, g_norm) = max_action * tanh(MLP([o_norm, g_norm]))."""

    def __init__(self, obs_dim: int, goal_dim: int, act_dim: int, hidden: int = 256, layers: int = 3, max_action: float = 1.0):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim, act_dim, hidden, layers)
        self.max_action = max_action

    def forward(self, obs_goal: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(obs_goal))

    def numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(W [out, in], b [out]) per linear layer, as `common.messages.Weights` carries them."""
        return [
            (m.weight.detach().cpu().numpy().astype(np.float32), m.bias.detach().cpu().numpy().astype(np.float32))
            for m in self.net
            if isinstance(m, nn.Linear)
        ]


class Critic(nn.Module):
    """Q([o_norm, g_norm], a / max_action)."""

    def __init__(self, obs_dim: int, goal_dim: int, act_dim: int, hidden: int = 256, layers: int = 3, max_action: float = 1.0):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim + act_dim, 1, hidden, layers)
        self.max_action = max_action

    def forward(self, obs_goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs_goal, action / self.max_action], dim=-1)).squeeze(-1)
