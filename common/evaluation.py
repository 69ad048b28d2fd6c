"""Deterministic evaluation episodes, shared by the learner's periodic evaluation and `coop eval`."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


OUTCOMES = ("success", "reached_then_lost", "moved_not_reached", "not_moved")


def episode_outcome(step_success: list[bool], first_achieved: np.ndarray, last_achieved: np.ndarray,
                    threshold: float) -> str:
    """Why an episode ended as it did, from its per-step success flags and its achieved goal at the start and end:

    - ``success``: successful at the last step (the evaluation's criterion);
    - ``reached_then_lost``: successful at some step, not at the last (dropped, pushed past, let go);
    - ``moved_not_reached``: never successful, but some 3-D block of the achieved goal (the object, or a handle) ended
      at least `threshold` from where it started;
    - ``not_moved``: never successful and every block within `threshold` of its start (never grasped or pushed).

    Achieved goals are read as 3-D blocks (Fetch's object; TwoArmLift's two handles)."""
    if step_success and step_success[-1]:
        return "success"
    if any(step_success):
        return "reached_then_lost"
    a0 = np.asarray(first_achieved, dtype=np.float64).reshape(-1, 3)
    a1 = np.asarray(last_achieved, dtype=np.float64).reshape(-1, 3)
    moved = np.linalg.norm(a1 - a0, axis=-1) >= threshold
    return "moved_not_reached" if bool(moved.any()) else "not_moved"


@dataclass
class EvalResult:
    episodes: int
    successes: int
    mean_return: float
    frames: list = field(default_factory=list)
    # Episodes whose last-step info had each other boolean flag true (e.g. robosuite's own `robosuite_success`).
    flag_counts: dict = field(default_factory=dict)
    # Episodes per `episode_outcome` category (success, reached_then_lost, moved_not_reached, not_moved).
    outcomes: dict = field(default_factory=dict)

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
    successes, returns, frames, flags, outcomes = 0, [], [], {}, {}
    threshold = float(getattr(getattr(env, "unwrapped", env), "distance_threshold", 0.05))
    for i in range(episodes):
        ob, _ = env.reset(seed=seed + i)
        total, info, done, step_success = 0.0, {}, False, []
        first_achieved = np.array(ob["achieved_goal"], dtype=np.float64)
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
            step_success.append(bool(info.get("is_success", 0.0)))
            if render:
                frames.append(env.render())
        kind = episode_outcome(step_success, first_achieved, ob["achieved_goal"], threshold)
        outcomes[kind] = outcomes.get(kind, 0) + 1
        successes += int(bool(info.get("is_success", 0.0)))
        for key, value in info.items():
            if key != "is_success" and isinstance(value, (bool, np.bool_)):
                flags[key] = flags.get(key, 0) + int(value)
        returns.append(total)
    return EvalResult(episodes, successes, float(np.mean(returns)) if returns else float("nan"), frames, flags, outcomes)
