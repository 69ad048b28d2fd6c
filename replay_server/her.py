"""Hindsight Experience Replay, 'future' strategy, as a pure vectorised function.

For a sampled transition at step t of an episode of length T, with probability future_p = 1 - 1 / (1 + replay_k) the
desired goal is replaced by the achieved goal at a uniformly chosen step in (t, T] of the same episode, and the reward
is recomputed with the environment's reward on (achieved_goal[t + 1], goal).

n-step returns (`n_step` > 1, asked by the learner with its gamma): the reward of each of the n steps after t is
recomputed with the (relabelled) goal, r = sum_{i < n'} gamma^i r(achieved_goal[t + i + 1], goal), next_obs is the
observation at t + n', and the reply carries discount = gamma^n' for the TD target, where n' = min(n, T - t) (an
episode's last steps have fewer left; the episodes have no terminal states, so the tail is bootstrapped from the
observation at T). No off-policy correction: the actions at t+1 .. t+n'-1 are the behaviour policy's (the bias of
plain n-step returns, which grows with n and with how old the data is).

`her_normalizer_rows` draws the same way from newly inserted episodes only, for the learner's normaliser when it
follows the reference (baselines' `_update_normalizer`: T x episodes relabelled transitions of each new batch of
episodes, so each transition counts about once), instead of every training batch (which counts old data ~ln(N/n)
times more than new).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def future_p(replay_k: int) -> float:
    """Share of relabelled goals for a given replay_k (k = 4 gives 0.8)."""
    return 1.0 - 1.0 / (1.0 + replay_k)


@dataclass
class HerBatch:
    obs: np.ndarray
    goal: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    # Which rows were relabelled and with which step's achieved goal: kept for tests and diagnostics.
    relabelled: np.ndarray
    episode_idx: np.ndarray
    t: np.ndarray
    future_t: np.ndarray
    # n-step returns: gamma^n' of each row (the TD target's discount of Q(next_obs)); None for 1-step batches.
    discounts: np.ndarray | None = None


def n_step_returns(
    achieved_goal: np.ndarray, ep: np.ndarray, t: np.ndarray, goal: np.ndarray, n_step: int, gamma: float,
    reward_fn: RewardFn,
) -> tuple[np.ndarray, np.ndarray]:
    """(discounted rewards [B], steps n' [B]) of the n-step returns from step t of episodes ep with `goal`:
    sum_{i < n'} gamma^i reward_fn(achieved_goal[ep, t + i + 1], goal), n' = min(n_step, T - t)."""
    horizon = achieved_goal.shape[1] - 1
    steps = np.minimum(n_step, horizon - t)
    total = np.zeros(len(t), np.float64)
    for i in range(n_step):
        live = i < steps
        if not live.any():
            break
        r = reward_fn(achieved_goal[ep[live], t[live] + i + 1], goal[live])
        total[live] += gamma**i * np.asarray(r, np.float64)
    return total.astype(np.float32), steps


def sample_her_batch(
    obs: np.ndarray,
    achieved_goal: np.ndarray,
    desired_goal: np.ndarray,
    actions: np.ndarray,
    n_episodes: int,
    batch_size: int,
    replay_k: int,
    reward_fn: RewardFn,
    rng: np.random.Generator,
    n_step: int = 1,
    gamma: float = 1.0,
) -> HerBatch:
    """Sample `batch_size` transitions uniformly from the first `n_episodes` episodes of the storage arrays
    (obs [E, T+1, o], achieved_goal [E, T+1, g], desired_goal [E, T, g], actions [E, T, a]) with HER relabelling;
    `n_step` > 1: n-step returns discounted by `gamma` (module docstring), with `discounts`."""
    ep, t, relabel, future_t = _her_indices(n_episodes, actions.shape[1], batch_size, replay_k, rng)
    goal = _her_goals(achieved_goal, desired_goal, ep, t, relabel, future_t)
    discounts = None
    if n_step > 1:
        rewards, steps = n_step_returns(achieved_goal, ep, t, goal, n_step, gamma, reward_fn)
        discounts = np.power(gamma, steps).astype(np.float32)
    else:
        rewards, steps = reward_fn(achieved_goal[ep, t + 1], goal).astype(np.float32), 1
    return HerBatch(
        obs=obs[ep, t],
        goal=goal,
        actions=actions[ep, t],
        rewards=rewards,
        next_obs=obs[ep, t + steps],
        relabelled=relabel,
        episode_idx=ep,
        t=t,
        future_t=np.where(relabel, future_t, -1),
        discounts=discounts,
    )


def _her_indices(
    n_episodes: int, horizon: int, n: int, replay_k: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(episode, t, relabelled?, future t) of `n` uniform draws: future_t uniform in {t+1, ..., T}."""
    if n_episodes < 1:
        raise ValueError("n_episodes: nothing to sample from")
    ep = rng.integers(0, n_episodes, size=n)
    t = rng.integers(0, horizon, size=n)
    relabel = rng.random(n) < future_p(replay_k)
    # floor(u * (T - t)) is uniform in {0, ..., T - t - 1}.
    future_t = t + 1 + (rng.random(n) * (horizon - t)).astype(np.int64)
    return ep, t, relabel, future_t


def _her_goals(achieved_goal, desired_goal, ep, t, relabel, future_t) -> np.ndarray:
    goal = desired_goal[ep, t].copy()
    goal[relabel] = achieved_goal[ep[relabel], future_t[relabel]]
    return goal


def her_normalizer_rows(
    obs: np.ndarray, achieved_goal: np.ndarray, desired_goal: np.ndarray, replay_k: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(obs [n, o], goal [n, g]) of n = E x T transitions drawn from these E episodes (obs [E, T+1, o], achieved_goal
    [E, T+1, g], desired_goal [E, T, g]) with HER's relabelling: what the reference feeds its normaliser per new
    batch of episodes (the obs at t, the goal after relabelling)."""
    n_episodes, horizon = desired_goal.shape[0], desired_goal.shape[1]
    ep, t, relabel, future_t = _her_indices(n_episodes, horizon, n_episodes * horizon, replay_k, rng)
    return obs[ep, t], _her_goals(achieved_goal, desired_goal, ep, t, relabel, future_t)
