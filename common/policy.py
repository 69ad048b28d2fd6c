"""The deterministic policy in numpy, from broadcast `Weights`, and exploration noise. No torch here: actors stay light."""

from __future__ import annotations

import numpy as np

from common.messages import Weights

try:  # the clip ufunc itself, without np.clip's Python-level dispatch
    from numpy._core.umath import clip as _clip  # numpy >= 2
except ImportError:
    from numpy.core.umath import clip as _clip


class NumpyPolicy:
    """pi(o, g) = max_action * tanh(MLP(norm(o), norm(g))), matching `learner.networks.Actor`."""

    def __init__(self, weights: Weights) -> None:
        self.version = weights.policy_version
        # Pre-transpose once so the forward pass is x @ W.T without a per-call transpose copy.
        *self._hidden, self._out = [(np.ascontiguousarray(w.T), b) for w, b in weights.layers]
        self._w = weights
        # Normalisation of the concatenated (obs, goal) input in one pass. clip(norm(clip(x, +-clip_obs)), +-clip_range)
        # equals clip(norm(x), lo, hi) with the raw bounds carried through the (increasing) affine map per feature, so
        # one clip does both; norm(x) = x * (1 / std) - mean / std.
        mean = np.concatenate([weights.obs_mean, weights.goal_mean]).astype(np.float64)
        std = np.concatenate([weights.obs_std, weights.goal_std]).astype(np.float64)
        c, r = float(weights.clip_obs), float(weights.clip_range)
        self._scale = (1.0 / std).astype(np.float32)
        self._shift = (-mean / std).astype(np.float32)
        self._lo = np.maximum((-c - mean) / std, -r).astype(np.float32)
        self._hi = np.minimum((c - mean) / std, r).astype(np.float32)
        self._max_action = np.float32(weights.max_action)

    @property
    def weights(self) -> Weights:
        return self._w

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        # In-place ufuncs on fresh arrays: this runs once per lockstep in every actor, where the per-call overhead of
        # np.clip's Python wrapper and of temporaries is a measurable share of an env step (docs/performance.md).
        x = np.concatenate([obs, goal], axis=-1, dtype=np.float32)
        np.multiply(x, self._scale, out=x)
        x += self._shift
        _clip(x, self._lo, self._hi, out=x)
        for wt, b in self._hidden:
            x = x @ wt
            x += b
            np.maximum(x, 0.0, out=x)
        w_out, b_out = self._out
        x = x @ w_out
        x += b_out
        np.tanh(x, out=x)
        x *= self._max_action
        return x


class EpisodeNoise:
    """Baselines' HER exploration noise for a whole episode of `n` lockstepped environments, drawn in three vectorised
    calls at its start (per-step draws were a third of the per-step cost of exploring, docs/performance.md).

    Row (t, i): Gaussian noise of noise_eps x max_action, and with probability random_eps a uniformly random action
    that replaces the noisy one."""

    def __init__(
        self, rng: np.random.Generator, horizon: int, n: int, act_dim: int, noise_eps: float, random_eps: float,
        max_action: float = 1.0,
    ) -> None:
        self.max_action = np.float32(max_action)
        self.gauss = rng.standard_normal((horizon, n, act_dim), dtype=np.float32)
        self.gauss *= np.float32(noise_eps * max_action)
        self.pick = rng.random((horizon, n, 1)) < random_eps
        self.uniform = rng.uniform(-max_action, max_action, size=(horizon, n, act_dim)).astype(np.float32)
        self.all_random = self.pick.all(axis=(1, 2)).tolist()  # steps where no row keeps the policy's action

    def apply(self, actions: np.ndarray, t: int) -> np.ndarray:
        """explore(actions) for step t: a new float32 array, within the action bounds."""
        u = actions + self.gauss[t]
        _clip(u, -self.max_action, self.max_action, out=u)
        np.copyto(u, self.uniform[t], where=self.pick[t])
        return u


def explore(
    actions: np.ndarray, rng: np.random.Generator, noise_eps: float, random_eps: float, max_action: float = 1.0
) -> np.ndarray:
    """Baselines' HER exploration for one step of `actions` [n, d]: Gaussian noise (noise_eps x max_action), clip, then
    with probability random_eps a uniformly random action instead (per row). Returns a new float32 array."""
    n, d = actions.shape
    return EpisodeNoise(rng, 1, n, d, noise_eps, random_eps, max_action).apply(actions.astype(np.float32), 0)
