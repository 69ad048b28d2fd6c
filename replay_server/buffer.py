"""Episode storage: a bounded ring of whole fixed-length episodes, with HER sampling.

Known limits: episodes must all have the run's horizon T (Fetch and the robosuite wrappers guarantee it); capacity is
rounded down to whole episodes; the oldest episodes are overwritten first.
"""

from __future__ import annotations

import numpy as np

from common.envs import EnvSpec
from replay_server.her import HerBatch, RewardFn, sample_her_batch

EPISODE_ARRAYS = ("obs", "achieved_goal", "desired_goal", "actions")


class EpisodeBuffer:
    """Not thread-safe: `replay_server.service.ReplayService` serialises access."""

    def __init__(self, spec: EnvSpec, capacity_transitions: int) -> None:
        self.spec = spec
        self.horizon = spec.horizon
        self.max_episodes = capacity_transitions // spec.horizon
        if self.max_episodes < 1:
            raise ValueError(f"capacity: {capacity_transitions} transitions hold no {spec.horizon}-step episode")
        e, t = self.max_episodes, spec.horizon
        self.obs = np.zeros((e, t + 1, spec.obs_dim), np.float32)
        self.achieved_goal = np.zeros((e, t + 1, spec.goal_dim), np.float32)
        self.desired_goal = np.zeros((e, t, spec.goal_dim), np.float32)
        self.actions = np.zeros((e, t, spec.act_dim), np.float32)
        self.n_episodes = 0  # stored now (<= max_episodes)
        self._next = 0  # ring write position
        self.episodes_inserted = 0

    @property
    def size(self) -> int:
        """Stored transitions."""
        return self.n_episodes * self.horizon

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.obs, self.achieved_goal, self.desired_goal, self.actions))

    def check_shapes(self, obs: np.ndarray, ag: np.ndarray, g: np.ndarray, actions: np.ndarray) -> None:
        """Raise ValueError unless the arrays are [n, T(+1), dim] episodes of this buffer's spec."""
        n, t, s = actions.shape[0], self.horizon, self.spec
        want = {
            "obs": ((n, t + 1, s.obs_dim), obs.shape),
            "achieved_goal": ((n, t + 1, s.goal_dim), ag.shape),
            "desired_goal": ((n, t, s.goal_dim), g.shape),
            "actions": ((n, t, s.act_dim), actions.shape),
        }
        for name, (expected, got) in want.items():
            if tuple(got) != expected:
                raise ValueError(f"{name}: shape {tuple(got)} where {expected} was expected")

    def insert(self, obs: np.ndarray, ag: np.ndarray, g: np.ndarray, actions: np.ndarray) -> None:
        """Insert n episodes (validated by `check_shapes` first)."""
        self.check_shapes(obs, ag, g, actions)
        n = actions.shape[0]
        idx = (self._next + np.arange(n)) % self.max_episodes
        self.obs[idx] = obs
        self.achieved_goal[idx] = ag
        self.desired_goal[idx] = g
        self.actions[idx] = actions
        self._next = int((self._next + n) % self.max_episodes)
        self.n_episodes = min(self.max_episodes, self.n_episodes + n)
        self.episodes_inserted += n

    def chronological(self) -> np.ndarray:
        """Ring slots of the stored episodes, oldest first."""
        if self.n_episodes < self.max_episodes:
            return np.arange(self.n_episodes)
        return (self._next + np.arange(self.max_episodes)) % self.max_episodes

    def copy_episodes(self) -> dict[str, np.ndarray]:
        """A copy of the stored episodes, oldest first (what a snapshot writes)."""
        order = self.chronological()
        if self.n_episodes == self.max_episodes and self._next:
            # a wrapped ring: two contiguous slices are cheaper to copy than a gather
            parts = lambda a: np.concatenate([a[self._next :], a[: self._next]])  # noqa: E731
        else:
            parts = lambda a: a[: len(order)].copy()  # noqa: E731
        return {
            "obs": parts(self.obs),
            "achieved_goal": parts(self.achieved_goal),
            "desired_goal": parts(self.desired_goal),
            "actions": parts(self.actions),
        }

    @property
    def first_slot(self) -> int:
        """The ring slot of the oldest stored episode."""
        return self._next if self.n_episodes == self.max_episodes else 0

    def empty_copy(self, n: int) -> dict[str, np.ndarray]:
        """Uninitialised arrays for `n` episodes, shaped like the ring's."""
        return {k: np.empty((n, *getattr(self, k).shape[1:]), np.float32) for k in EPISODE_ARRAYS}

    def copy_range(self, dest: dict[str, np.ndarray], first_slot: int, a: int, b: int) -> None:
        """Copy the episodes at chronological positions [a, b) of a ring whose oldest episode is at `first_slot`
        into dest[...][a:b] (at most two contiguous slices per array)."""
        s0, length = (first_slot + a) % self.max_episodes, b - a
        k = min(length, self.max_episodes - s0)
        for name in EPISODE_ARRAYS:
            src, out = getattr(self, name), dest[name]
            out[a : a + k] = src[s0 : s0 + k]
            if k < length:
                out[a + k : b] = src[: length - k]

    @property
    def next_slot(self) -> int:
        """The ring slot the next episode goes to."""
        return self._next

    def load_episodes(self, arrays: dict[str, np.ndarray], episodes_inserted: int, next_slot: int = 0) -> int:
        """Replace the contents with `arrays` (episodes oldest first, as `copy_episodes` gives them); when there are
        more than fit, the newest are kept. A full ring of the same capacity is laid out as it was (the oldest at
        `next_slot`), so the same sampler draws pick the same episodes. Returns the episodes stored."""
        obs, ag, g, actions = (arrays[k] for k in ("obs", "achieved_goal", "desired_goal", "actions"))
        self.check_shapes(obs, ag, g, actions)
        n = min(actions.shape[0], self.max_episodes)
        first = actions.shape[0] - n
        start = next_slot % self.max_episodes if n == self.max_episodes == actions.shape[0] else 0
        slots = (start + np.arange(n)) % self.max_episodes
        self.obs[slots] = obs[first:]
        self.achieved_goal[slots] = ag[first:]
        self.desired_goal[slots] = g[first:]
        self.actions[slots] = actions[first:]
        self.n_episodes = n
        self._next = int((start + n) % self.max_episodes)
        self.episodes_inserted = int(episodes_inserted)
        return n

    def sample(
        self, batch_size: int, replay_k: int, reward_fn: RewardFn, rng: np.random.Generator, n_step: int = 1,
        gamma: float = 1.0,
    ) -> HerBatch:
        return sample_her_batch(
            self.obs,
            self.achieved_goal,
            self.desired_goal,
            self.actions,
            self.n_episodes,
            batch_size,
            replay_k,
            reward_fn,
            rng,
            n_step=n_step,
            gamma=gamma,
        )
