"""Policy lag: how many policy versions the learner was ahead of the policy that collected an episode.

The replay server measures it per inserted episode: the newest learner version it has heard of at insert (the
learner's weights broadcasts, and its stats) minus the episode's `policy_version`. An episode's version is the
version of the weights its actor held when the episode began (`Episodes.policy_version`, taken at reset): the M
episodes of one message share it, and the actor may switch to newer weights between steps, so the lag is that of the
oldest weights that acted in the episode (an upper bound on the staleness of any of its actions). Episodes of version
0 (no weights yet: random actions) and episodes inserted before the replay server has heard of any learner version
have no lag and are not counted. A lag below 0 (the episode's weights reached the actor before the replay server
heard of them) counts as 0.

`LagSummary` is the count / sum / min / max of a set of lags, pure and mergeable: the replay server keeps one window
of them and hands it out with each batch reply (`ReplayStatus`), the learner folds the windows it receives into one
summary per metrics row (`policy_lag_min`, `policy_lag_mean`, `policy_lag_max`; empty when no episode was reported
in the row's interval).
"""

from __future__ import annotations

from dataclasses import dataclass


def episode_lag(learner_version: int | None, episode_version: int) -> int | None:
    """The lag of an episode of `episode_version` inserted while the learner's newest known version is
    `learner_version`; None when it has none (random-policy episodes, or no learner version heard yet)."""
    if learner_version is None or episode_version <= 0:
        return None
    return max(0, learner_version - episode_version)


@dataclass
class LagSummary:
    """Count, sum, min and max of policy lags (min / max are None while empty)."""

    count: int = 0
    total: int = 0
    min: int | None = None
    max: int | None = None

    def add(self, lag: int, n: int = 1) -> None:
        """`n` episodes of lag `lag`."""
        if n <= 0:
            return
        self.count += n
        self.total += lag * n
        self.min = lag if self.min is None else min(self.min, lag)
        self.max = lag if self.max is None else max(self.max, lag)

    def merge(self, other: LagSummary) -> None:
        if other.count <= 0:
            return
        self.count += other.count
        self.total += other.total
        self.min = other.min if self.min is None else min(self.min, other.min)  # type: ignore[type-var]
        self.max = other.max if self.max is None else max(self.max, other.max)  # type: ignore[type-var]

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def columns(self, prefix: str = "policy_lag_") -> dict[str, float | int | None]:
        """{policy_lag_min, policy_lag_mean, policy_lag_max}: the metrics.csv columns (None when empty)."""
        mean = self.mean
        return {
            f"{prefix}min": self.min,
            f"{prefix}mean": None if mean is None else round(mean, 3),
            f"{prefix}max": self.max,
        }

    def take(self) -> LagSummary:
        """This summary's contents, leaving it empty (a window handed out)."""
        out = LagSummary(self.count, self.total, self.min, self.max)
        self.count, self.total, self.min, self.max = 0, 0, None, None
        return out
