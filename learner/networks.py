"""Actor and critic MLPs (baselines' HER: 3 x 256 ReLU; tanh actor scaled to the action bound)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from common.config import PRECISIONS


def mlp(in_dim: int, out_dim: int, hidden: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


def cpu_has_fast_bf16() -> bool:
    """True where oneDNN runs bfloat16 matmuls on AMX tiles (Intel Sapphire Rapids and later)."""
    try:
        return bool(torch.cpu._is_amx_tile_supported())
    except AttributeError:  # an older torch
        return False


def resolve_precision(name: str, device: torch.device, fast_bf16: bool | None = None) -> torch.dtype | None:
    """The hidden layers' compute dtype for `LearnerConfig.precision` (None = float32). "auto" picks bfloat16 only on
    a CPU with AMX, where it makes an update ~1.7x faster; elsewhere (CPUs without it, where bfloat16 is emulated and
    slower, and GPUs, where these small MLPs are bound by kernel launches, not by matmuls) float32."""
    if name not in PRECISIONS:
        raise ValueError(f"precision: must be one of {', '.join(PRECISIONS)}, got {name!r}")
    if name == "fp32":
        return None
    if name == "bf16":
        return torch.bfloat16
    if device.type != "cpu":
        return None
    return torch.bfloat16 if (cpu_has_fast_bf16() if fast_bf16 is None else fast_bf16) else None


def run_mlp(net: nn.Sequential, x: torch.Tensor, compute_dtype: torch.dtype | None = None) -> torch.Tensor:
    """`net(x)`, optionally with the hidden layers under autocast to `compute_dtype` (bfloat16: AMX tiles on recent
    Xeons run its matmuls ~6x faster than float32). The output layer always runs in float32, so Q-values and actions
    keep full precision (a bfloat16 Q of -30 would be rounded to a multiple of 0.125, the size of the TD errors)."""
    if compute_dtype is None:
        return net(x)
    *hidden, out = net
    with torch.autocast(x.device.type, dtype=compute_dtype):
        for m in hidden:
            x = m(x)
    return out(x.float())


class Actor(nn.Module):
    """pi(o_norm, g_norm) = max_action * tanh(MLP([o_norm, g_norm]))."""

    def __init__(self, obs_dim: int, goal_dim: int, act_dim: int, hidden: int = 256, layers: int = 3, max_action: float = 1.0):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim, act_dim, hidden, layers)
        self.max_action = max_action
        self.compute_dtype: torch.dtype | None = None  # set by DDPG from LearnerConfig.precision

    def forward(self, obs_goal: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(run_mlp(self.net, obs_goal, self.compute_dtype))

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
        self.compute_dtype: torch.dtype | None = None  # set by DDPG from LearnerConfig.precision

    def forward(self, obs_goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs_goal, action / self.max_action], dim=-1)
        return run_mlp(self.net, x, self.compute_dtype).squeeze(-1)
