"""Running mean / std normaliser for observations and goals (OpenAI baselines' HER: eps 0.01, clip 5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Normalizer:
    """Accumulates sum, sum of squares and count; normalises with clip((x - mean) / std, -clip, clip).

    With no data yet, mean is 0 and std is 1. std never falls below `eps`.
    """

    size: int
    eps: float = 0.01
    clip_range: float = 5.0

    def __post_init__(self) -> None:
        self.sum = np.zeros(self.size, np.float64)
        self.sumsq = np.zeros(self.size, np.float64)
        self.count = 0

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, self.size)
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)
        self.count += x.shape[0]

    @property
    def mean(self) -> np.ndarray:
        if self.count == 0:
            return np.zeros(self.size, np.float32)
        return (self.sum / self.count).astype(np.float32)

    @property
    def std(self) -> np.ndarray:
        if self.count == 0:
            return np.ones(self.size, np.float32)
        m = self.sum / self.count
        var = np.maximum(self.eps**2, self.sumsq / self.count - np.square(m))
        return np.sqrt(var).astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return normalize(x, self.mean, self.std, self.clip_range)

    def state_dict(self) -> dict:
        return {"sum": self.sum.copy(), "sumsq": self.sumsq.copy(), "count": self.count}

    def load_state_dict(self, d: dict) -> None:
        self.sum = np.asarray(d["sum"], np.float64).copy()
        self.sumsq = np.asarray(d["sumsq"], np.float64).copy()
        self.count = int(d["count"])


def normalize(x: np.ndarray, mean: np.ndarray, std: np.ndarray, clip_range: float) -> np.ndarray:
    """clip((x - mean) / std, -clip_range, clip_range), in float32."""
    return np.clip((np.asarray(x, np.float32) - mean) / std, -clip_range, clip_range).astype(np.float32, copy=False)
