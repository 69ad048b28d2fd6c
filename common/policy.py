"""The deterministic policy in numpy, from broadcast `Weights`, and exploration noise. No torch here: actors stay light."""

from __future__ import annotations

import numpy as np

from common.messages import Weights
from common.normalizer import normalize


class NumpyPolicy:
    """pi(o, g) = max_action * tanh(MLP(norm(o), norm(g))), matching `learner.networks.Actor`."""

    def __init__(self, weights: Weights) -> None:
        self.version = weights.policy_version
        # Pre-transpose once so the forward pass is x @ W.T without a per-call transpose copy.
        self._layers = [(np.ascontiguousarray(w.T), b) for w, b in weights.layers]
        self._w = weights

    @property
    def weights(self) -> Weights:
        return self._w

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        w = self._w
        o = normalize(np.clip(obs, -w.clip_obs, w.clip_obs), w.obs_mean, w.obs_std, w.clip_range)
        g = normalize(np.clip(goal, -w.clip_obs, w.clip_obs), w.goal_mean, w.goal_std, w.clip_range)
        x = np.concatenate([o, g], axis=-1)
        last = len(self._layers) - 1
        for i, (wt, b) in enumerate(self._layers):
            x = x @ wt + b
            x = np.maximum(x, 0.0) if i < last else np.tanh(x)
        return (w.max_action * x).astype(np.float32)


def explore(
    actions: np.ndarray, rng: np.random.Generator, noise_eps: float, random_eps: float, max_action: float = 1.0
) -> np.ndarray:
    """Baselines' HER exploration: Gaussian noise (noise_eps x max_action), clip, then with probability random_eps a
    uniformly random action instead."""
    u = actions + noise_eps * max_action * rng.standard_normal(actions.shape).astype(np.float32)
    u = np.clip(u, -max_action, max_action)
    random_u = rng.uniform(-max_action, max_action, size=actions.shape).astype(np.float32)
    pick_random = rng.random(actions.shape[0]) < random_eps
    u[pick_random] = random_u[pick_random]
    return u.astype(np.float32)
