"""Deterministic evaluation episodes, shared by the learner's periodic evaluation and `coop eval`."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class EvalResult:
    episodes: int
    successes: int
    mean_return: float
    frames: list = field(default_factory=list)
    # Episodes whose last-step info had each other boolean flag true (e.g. robosuite's own `robosuite_success`).
    flag_counts: dict = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")

    def flag_rate(self, key: str) -> float | None:
        """Share of episodes whose last-step info had boolean `key` true; None if no episode reported it."""
        return self.flag_counts[key] / self.episodes if self.episodes and key in self.flag_counts else None

    def wilson_interval(self, z: float = 1.96) -> tuple[float, float]:
        """95% Wilson score interval of the success rate."""
        n = self.episodes
        if n == 0:
            return (float("nan"), float("nan"))
        p = self.successes / n
        denom = 1 + z * z / n
        centre = (p + z * z / (2 * n)) / denom
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
        return (max(0.0, centre - half), min(1.0, centre + half))


def run_episodes(
    env, policy: PolicyFn | None, episodes: int, seed: int, render: bool = False, rng: np.random.Generator | None = None
) -> EvalResult:
    """Run `episodes` episodes; `policy=None` acts uniformly at random. Success is ``info["is_success"]`` at the
    episode's last step."""
    rng = rng or np.random.default_rng(seed)
    successes, returns, frames, flags = 0, [], [], {}
    for i in range(episodes):
        ob, _ = env.reset(seed=seed + i)
        total, info, done = 0.0, {}, False
        if render:
            frames.append(env.render())
        while not done:
            if policy is None:
                a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            else:
                a = policy(ob["observation"][None], ob["desired_goal"][None])[0]
            ob, r, terminated, truncated, info = env.step(a)
            total += float(r)
            done = terminated or truncated
            if render:
                frames.append(env.render())
        successes += int(bool(info.get("is_success", 0.0)))
        for key, value in info.items():
            if key != "is_success" and isinstance(value, (bool, np.bool_)):
                flags[key] = flags.get(key, 0) + int(value)
        returns.append(total)
    return EvalResult(episodes, successes, float(np.mean(returns)) if returns else float("nan"), frames, flags)
