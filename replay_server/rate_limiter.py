"""Replay flow control: a minimum size before sampling, and a samples-per-insert ratio with a tolerance.

Modelled on Reverb's SampleToInsertRatio. `samples` counts sampled transitions (batch rows), `inserts` counts inserted
transitions. Once the buffer holds `min_size_to_sample` transitions, the limiter keeps the excess
``samples - samples_per_insert * (inserts - min_size_to_sample)`` within ``+- tolerance * samples_per_insert``:
sampling waits while the learner is at the upper bound, inserting waits while the actors are at the lower bound.
Each check looks at the state before the operation (one batch or one episode may overshoot), so at every state one
of the two is allowed and the pair can never deadlock, even with zero tolerance. Whatever the number of actors,
acting and learning stay in the configured ratio.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RateLimiter:
    min_size_to_sample: int
    samples_per_insert: float = 0.0  # 0: no ratio, only the minimum size
    tolerance: float = 100.0  # in inserted transitions' worth of samples (ReplayConfig's default)

    def __post_init__(self) -> None:
        if self.min_size_to_sample < 1:
            raise ValueError(f"min_size_to_sample: must be >= 1, got {self.min_size_to_sample}")
        if self.samples_per_insert < 0:
            raise ValueError(f"samples_per_insert: must be >= 0, got {self.samples_per_insert}")
        if self.tolerance < 0:
            raise ValueError(f"tolerance: must be >= 0, got {self.tolerance}")

    def _excess(self, inserts: int, samples: int) -> float:
        """Samples taken beyond the target for the transitions inserted so far (negative: learner is behind)."""
        return samples - self.samples_per_insert * max(0, inserts - self.min_size_to_sample)

    def can_sample(self, inserts: int, samples: int) -> bool:
        if inserts < self.min_size_to_sample:
            return False
        if self.samples_per_insert == 0:
            return True
        return self._excess(inserts, samples) < self.tolerance * self.samples_per_insert

    def can_insert(self, inserts: int, samples: int) -> bool:
        if self.samples_per_insert == 0 or inserts < self.min_size_to_sample:
            return True
        return self._excess(inserts, samples) >= -self.tolerance * self.samples_per_insert
