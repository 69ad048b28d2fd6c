"""DDPG: the losses and the target update as pure functions, and a small stateful agent around them.

The math (baselines' HER defaults):
  y        = clip(r + gamma * Q'(s', pi'(s')), r_min / (1 - gamma), r_max / (1 - gamma))    (no terminals)
             n-step returns: r the discounted sum of n' rewards, s' the state n' steps on, gamma^n' for gamma
             with rewards in [r_min, r_max]: [-1, 0] for the sparse rewards, so [-1 / (1 - gamma), 0]; a synergy
             bonus raises r_max (learner/synergy.py)
  L_critic = mean((Q(s, a) - y)^2)
  twin critics (clipped double Q, TD3): Q' = min(Q'_1, Q'_2) in y, and each critic's L_critic; the actor uses Q_1
  L_actor  = -mean(Q(s, pi(s))) + action_l2 * mean((pi(s) / max_action)^2) [- mean(bonus(pi(s)))]
  target   = polyak * target + (1 - polyak) * online

A smaller actor batch (`actor_batch_size` k): the actor's step uses the batch's first k rows (a random subset), the
critic's all of them. Delayed policy updates (TD3, `policy_delay` d): the critic steps at every update, the actor at
the first and then every d-th only; the target averaging keeps its own schedule.

The order of the two steps: by default the actor's loss uses the critic just updated on the same batch (the critic
step first); with `parallel_update` both losses use the critic as it was before the update (the reference's order:
baselines computes both gradients in one pass), which lets the two be computed at once in two threads.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass

import torch
from torch import nn

from common.config import LearnerConfig
from learner.adam import learning_rate, make_adam, set_learning_rate
from learner.networks import Actor, Critic, resolve_precision


def td_target(
    rewards: torch.Tensor, q_next: torch.Tensor, gamma: float | torch.Tensor,
    clip_return: float | tuple[float, float] | None,
) -> torch.Tensor:
    """r + gamma * Q', clipped to the return range: a (low, high) pair (either may be infinite), or a number c for
    [-c, 0] (the sparse -1 / 0 rewards), or None for no clip. `gamma` may be a tensor of per-row discounts (n-step
    returns: gamma^n'); the return range is the same for any n."""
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


def clipped_double_q(q1: torch.Tensor, q2: torch.Tensor | None) -> torch.Tensor:
    """The smaller of two critics' values, element-wise (TD3's clipped double Q); q1 when there is no second."""
    return q1 if q2 is None else torch.minimum(q1, q2)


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
        # --twin-critics: a second critic of its own initialisation (a copy of the first would learn the same values)
        self.critic2 = self.critic2_target = None
        if cfg.twin_critics:
            self.critic2 = Critic(obs_dim, goal_dim, act_dim, cfg.hidden, cfg.layers, max_action).to(device)
            self.critic2.compute_dtype = self.compute_dtype
            self.critic2_target = copy.deepcopy(self.critic2)
        targets = [self.actor_target, self.critic_target] + ([self.critic2_target] if self.critic2 is not None else [])
        for p in (p for net in targets for p in net.parameters()):
            p.requires_grad_(False)
        # fused Adam: one kernel per step instead of a Python loop over parameters (about 10% of an update on CPU),
        # called without torch.optim, whose first call imports torch._dynamo (1.7 s of start-up): learner/adam.py.
        self.actor_opt = make_adam(self.actor.parameters(), cfg.lr_actor, device)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.lr_critic, device)
        self.critic2_opt = make_adam(self.critic2.parameters(), cfg.lr_critic, device) if self.critic2 is not None else None
        # parallel_update: the actor's step runs in this one worker thread while the calling thread does the critic's
        # (torch runs each thread's ops on that thread with torch_threads = 1, and releases the GIL inside them). The
        # worker flushes subnormals to zero, as the learner's training thread does (learner.flush_denormals).
        self._actor_worker = (
            ThreadPoolExecutor(1, "ddpg-actor-step", initializer=torch.set_flush_denormal, initargs=(True,))
            if cfg.parallel_update else None
        )
        self.updates = 0  # updates done (a checkpoint's count on resume): policy_delay's phase
        self._actor_loss = float("nan")  # the last actor step's loss, reported by updates without one
        # The TD target's clip follows the reward range: [-1/(1-gamma), 0] for the sparse rewards.
        self.clip_return = (reward_range[0] / (1.0 - cfg.gamma), reward_range[1] / (1.0 - cfg.gamma))

    @torch.no_grad()
    def target(
        self, rewards: torch.Tensor, next_obs_goal: torch.Tensor, discounts: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The TD target y of a batch: from the target networks (the smaller target critic with --twin-critics),
        clipped to the return range. `discounts` (n-step returns): each row's discount of Q', else gamma."""
        a_next = self.actor_target(next_obs_goal)
        q_next = self.critic_target(next_obs_goal, a_next)
        if self.critic2_target is not None:
            q_next = clipped_double_q(q_next, self.critic2_target(next_obs_goal, a_next))
        return td_target(rewards, q_next, self.cfg.gamma if discounts is None else discounts, self.clip_return)

    def update(
        self,
        obs_goal: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_obs_goal: torch.Tensor,
        actor_bonus: Callable[[torch.Tensor], torch.Tensor] | None = None,
        discounts: torch.Tensor | None = None,
    ) -> UpdateResult:
        """One critic and one actor step. `actor_bonus(pi)`, if given, is a per-sample differentiable bonus of the
        actor's action that the actor loss subtracts (its mean); `discounts`: n-step returns' (`target`). With
        policy_delay d > 1 only every d-th update (the first, then every d on) steps the actor; the others report
        the last actor step's loss."""
        step_actor = self.updates % self.cfg.policy_delay == 0
        self.updates += 1
        if self._actor_worker is not None:
            if actor_bonus is not None:
                raise ValueError("parallel_update: an actor bonus is not supported (LearnerConfig.validate says so)")
            return self._update_in_parallel(obs_goal, actions, rewards, next_obs_goal, discounts, step_actor)
        y = self.target(rewards, next_obs_goal, discounts)
        q = self.critic(obs_goal, actions)
        lc = critic_loss(q, y)
        self.critic_opt.zero_grad(set_to_none=True)
        lc.backward()
        self.critic_opt.step()
        if self.critic2 is not None:
            lc2 = critic_loss(self.critic2(obs_goal, actions), y)
            self.critic2_opt.zero_grad(set_to_none=True)
            lc2.backward()
            self.critic2_opt.step()
        if not step_actor:
            return UpdateResult(float(lc.detach()), self._actor_loss, float(q.detach().mean()))

        obs_goal = self._actor_rows(obs_goal)
        pi = self.actor(obs_goal)
        # The actor's gradient flows through the critic's input only: skip the critic's weight gradients.
        self.critic.requires_grad_(False)
        bonus = actor_bonus(pi) if actor_bonus is not None else None
        la = actor_loss(self.critic(obs_goal, pi), pi, self.cfg.action_l2, self.max_action, bonus)
        self.actor_opt.zero_grad(set_to_none=True)
        la.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        self._actor_loss = float(la.detach())
        return UpdateResult(float(lc.detach()), self._actor_loss, float(q.detach().mean()))

    def _actor_rows(self, obs_goal: torch.Tensor) -> torch.Tensor:
        """The rows the actor's step uses: the first actor_batch_size (0: all)."""
        k = self.cfg.actor_batch_size
        return obs_goal[:k] if 0 < k < len(obs_goal) else obs_goal

    def _actor_step(self, obs_goal: torch.Tensor) -> torch.Tensor:
        """The actor's step against the critic as it is (run while the critic's gradients are computed elsewhere):
        gradients of the actor's parameters only, so nothing is written to the critic's, and no module flag is
        touched that the other thread reads."""
        obs_goal = self._actor_rows(obs_goal)
        pi = self.actor(obs_goal)
        la = actor_loss(self.critic(obs_goal, pi), pi, self.cfg.action_l2, self.max_action)
        params = list(self.actor.parameters())
        for p, g in zip(params, torch.autograd.grad(la, params), strict=True):
            p.grad = g
        self.actor_opt.step()
        return la.detach()

    def _update_in_parallel(
        self, obs_goal: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor, next_obs_goal: torch.Tensor,
        discounts: torch.Tensor | None = None, step_actor: bool = True,
    ) -> UpdateResult:
        """`update` with both losses from the critic before the update: the actor's step in the worker thread, the
        critic's gradients here at the same time; the critic's weights change only after the actor's backward pass
        has used them (autograd would refuse the backward pass otherwise: the weights it saved were modified).
        `step_actor` False (policy_delay): the critic's step alone, its TD target computed in the worker thread
        while the critic's forward pass runs here (the target networks are read only until the next update)."""
        actor_done = self._actor_worker.submit(self._actor_step, obs_goal) if step_actor else None
        target_done = None if step_actor else self._actor_worker.submit(self.target, rewards, next_obs_goal, discounts)
        try:
            if target_done is None:
                y = self.target(rewards, next_obs_goal, discounts)
                q = self.critic(obs_goal, actions)
            else:
                q = self.critic(obs_goal, actions)
                y = target_done.result()
            lc = critic_loss(q, y)
            self.critic_opt.zero_grad(set_to_none=True)
            lc.backward()
            lc2 = None
            if self.critic2 is not None:
                lc2 = critic_loss(self.critic2(obs_goal, actions), y)
                self.critic2_opt.zero_grad(set_to_none=True)
                lc2.backward()
        finally:
            if target_done is not None:
                wait([target_done])  # done with the target networks before anything else may change them
            if actor_done is not None:
                self._actor_loss = float(actor_done.result())  # also re-raises the actor step's error here
        self.critic_opt.step()
        if lc2 is not None:
            self.critic2_opt.step()
        return UpdateResult(float(lc.detach()), self._actor_loss, float(q.detach().mean()))

    def close(self) -> None:
        """Stop the parallel update's worker thread (a no-op without one)."""
        if self._actor_worker is not None:
            self._actor_worker.shutdown(wait=True)

    def update_targets(self) -> None:
        soft_update(self.actor_target, self.actor, self.cfg.polyak)
        soft_update(self.critic_target, self.critic, self.cfg.polyak)
        if self.critic2 is not None:
            soft_update(self.critic2_target, self.critic2, self.cfg.polyak)

    def critic_opts(self) -> list:
        """The critics' optimisers (one, or two with --twin-critics): what lr_critic sets."""
        return [self.critic_opt] + ([self.critic2_opt] if self.critic2_opt is not None else [])

    def learning_rates(self) -> tuple[float, float]:
        """The (lr_actor, lr_critic) in effect in the optimisers."""
        return learning_rate(self.actor_opt), learning_rate(self.critic_opts()[0])

    def set_learning_rates(self, lr_actor: float, lr_critic: float) -> tuple[float, float]:
        """Set the optimisers' learning rates (Adam moments kept); returns the previous (lr_actor, lr_critic)."""
        old_actor = set_learning_rate(self.actor_opt, lr_actor)
        old_critic = [set_learning_rate(opt, lr_critic) for opt in self.critic_opts()][0]
        return old_actor, old_critic

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
            **(
                {"critic2": self.critic2.state_dict(), "critic2_target": self.critic2_target.state_dict(),
                 "critic2_opt": self.critic2_opt.state_dict()}
                if self.critic2 is not None else {}
            ),
        }

    def load_state_dict(self, d: dict) -> list[str]:
        """Load a checkpoint's networks and optimiser moments. The learning rates stay this config's (a resumed run
        given another --lr-actor / --lr-critic uses it; the checkpoint's would otherwise come back with the optimiser
        state). Returns one line per rate that changed, for the log. ValueError when the checkpoint's critics do not
        match --twin-critics (one critic where two are configured, or the reverse)."""
        twin = self.critic2 is not None
        if twin != ("critic2" in d):
            raise ValueError(
                "twin_critics: the checkpoint has " + ("one critic" if twin else "two critics (--twin-critics)")
                + " and this learner is configured with " + ("two (--twin-critics)" if twin else "one")
                + ": resume with the setting the run was trained with"
            )
        names = ["actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"]
        for name in names + (["critic2", "critic2_target", "critic2_opt"] if twin else []):
            getattr(self, name).load_state_dict(d[name])
        self.updates = int(d.get("updates", 0))  # checkpoints before policy_delay: phase 0
        old = (learning_rate(self.actor_opt), learning_rate(self.critic_opt))
        self.set_learning_rates(self.cfg.lr_actor, self.cfg.lr_critic)
        changed = []
        for field, was in zip(("lr_actor", "lr_critic"), old, strict=True):
            want = float(getattr(self.cfg, field))
            if was != want:
                changed.append(f"{field} {was:g} (checkpoint) -> {want:g} (config)")
        return changed

