"""DDPG: the losses and the target update as pure functions, and a small stateful agent around them.

The math (baselines' HER defaults):
  y        = clip(r + gamma * Q'(s', pi'(s')), r_min / (1 - gamma), r_max / (1 - gamma))    (no terminals)
             with rewards in [r_min, r_max]: [-1, 0] for the sparse rewards, so [-1 / (1 - gamma), 0]; a synergy
             bonus raises r_max (learner/synergy.py)
  L_critic = mean((Q(s, a) - y)^2)
  L_actor  = -mean(Q(s, pi(s))) + action_l2 * mean((pi(s) / max_action)^2) [- mean(bonus(pi(s)))]
  target   = polyak * target + (1 - polyak) * online
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from common.config import LearnerConfig
from learner.adam import make_adam, set_learning_rate
from learner.networks import Actor, Critic, resolve_precision


def td_target(
    rewards: torch.Tensor, q_next: torch.Tensor, gamma: float, clip_return: float | tuple[float, float] | None
) -> torch.Tensor:
    """r + gamma * Q', clipped to the return range: a (low, high) pair (either may be infinite), or a number c for
    [-c, 0] (the sparse -1 / 0 rewards), or None for no clip."""
    y = rewards + gamma * q_next
    if clip_return is None:
        return y
    lo, hi = (-float(clip_return), 0.0) if not isinstance(clip_return, tuple) else clip_return
    return torch.clamp(y, None if math.isinf(lo) else lo, None if math.isinf(hi) else hi)


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return torch.mean(torch.square(q - target))


def actor_loss(
    q_pi: torch.Tensor, pi: torch.Tensor, action_l2: float, max_action: float, bonus: torch.Tensor | None = None
) -> torch.Tensor:
    """-mean(Q(s, pi)) + action_l2 * mean((pi / max_action)^2), minus mean(bonus) when a differentiable bonus of the
    action (the synergy reward's analytic term, lambda included) is given."""
    loss = -torch.mean(q_pi) + action_l2 * torch.mean(torch.square(pi / max_action))
    return loss if bonus is None else loss - torch.mean(bonus)


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, polyak: float) -> None:
    for tp, p in zip(target.parameters(), online.parameters(), strict=True):
        tp.mul_(polyak).add_(p, alpha=1.0 - polyak)


@dataclass
class UpdateResult:
    critic_loss: float
    actor_loss: float
    q_mean: float


class DDPG:
    """Networks, target networks and optimisers; `update` takes normalised tensors."""

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        act_dim: int,
        max_action: float,
        cfg: LearnerConfig,
        device: torch.device,
        reward_range: tuple[float, float] = (-1.0, 0.0),
    ):
        self.cfg = cfg
        self.device = device
        self.max_action = max_action
        self.actor = Actor(obs_dim, goal_dim, act_dim, cfg.hidden, cfg.layers, max_action).to(device)
        self.critic = Critic(obs_dim, goal_dim, act_dim, cfg.hidden, cfg.layers, max_action).to(device)
        self.compute_dtype = resolve_precision(cfg.precision, device)
        for net in (self.actor, self.critic):
            net.compute_dtype = self.compute_dtype
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        for p in list(self.actor_target.parameters()) + list(self.critic_target.parameters()):
            p.requires_grad_(False)
        # fused Adam: one kernel per step instead of a Python loop over parameters (about 10% of an update on CPU),
        # called without torch.optim, whose first call imports torch._dynamo (1.7 s of start-up): learner/adam.py.
        self.actor_opt = make_adam(self.actor.parameters(), cfg.lr_actor, device)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.lr_critic, device)
        # The TD target's clip follows the reward range: [-1/(1-gamma), 0] for the sparse rewards.
        self.clip_return = (reward_range[0] / (1.0 - cfg.gamma), reward_range[1] / (1.0 - cfg.gamma))

    def update(
        self,
        obs_goal: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_obs_goal: torch.Tensor,
        actor_bonus: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> UpdateResult:
        """One critic and one actor step. `actor_bonus(pi)`, if given, is a per-sample differentiable bonus of the
        actor's action that the actor loss subtracts (its mean)."""
        with torch.no_grad():
            q_next = self.critic_target(next_obs_goal, self.actor_target(next_obs_goal))
            y = td_target(rewards, q_next, self.cfg.gamma, self.clip_return)
        q = self.critic(obs_goal, actions)
        lc = critic_loss(q, y)
        self.critic_opt.zero_grad(set_to_none=True)
        lc.backward()
        self.critic_opt.step()

        pi = self.actor(obs_goal)
        # The actor's gradient flows through the critic's input only: skip the critic's weight gradients.
        self.critic.requires_grad_(False)
        bonus = actor_bonus(pi) if actor_bonus is not None else None
        la = actor_loss(self.critic(obs_goal, pi), pi, self.cfg.action_l2, self.max_action, bonus)
        self.actor_opt.zero_grad(set_to_none=True)
        la.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        return UpdateResult(float(lc.detach()), float(la.detach()), float(q.detach().mean()))

    def update_targets(self) -> None:
        soft_update(self.actor_target, self.actor, self.cfg.polyak)
        soft_update(self.critic_target, self.critic, self.cfg.polyak)

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }

    def load_state_dict(self, d: dict) -> list[str]:
        """Load a checkpoint's networks and optimiser moments. The learning rates stay this config's (a resumed run
        given another --lr-actor / --lr-critic uses it; the checkpoint's would otherwise come back with the optimiser
        state). Returns one line per rate that changed, for the log."""
        for name in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(d[name])
        changed = []
        for opt_name, field in (("actor_opt", "lr_actor"), ("critic_opt", "lr_critic")):
            want = float(getattr(self.cfg, field))
            old = set_learning_rate(getattr(self, opt_name), want)
            if old != want:
                changed.append(f"{field} {old:g} (checkpoint) -> {want:g} (config)")
        return changed

