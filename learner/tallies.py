"""What the learner sums between two metrics.csv rows, and the columns each row gets from it (pure: no torch)."""

from __future__ import annotations

import numpy as np

from common.schedule import settings_at

SYNERGY_COLUMNS = ("synergy_reward_mean", "synergy_reward_std", "synergy_bonus_mean", "synergy_scale", "f_joint_loss",
                   "synergy_weight")
SCHEDULED_ACTOR_KEYS = ("noise_eps", "random_eps", "grasp_start_prob")


def _mean_or_none(x: np.ndarray) -> float | None:
    return float(np.nanmean(x)) if np.isfinite(x).any() else None


class LossTally:
    """Critic loss, actor loss and mean Q of each update since the last row; `recent` is the newest update's pair."""

    def __init__(self) -> None:
        self._rows: list[tuple[float, float, float]] = []
        self.recent = (float("nan"), float("nan"))

    def add(self, critic_loss: float, actor_loss: float, q_mean: float) -> None:
        self._rows.append((critic_loss, actor_loss, q_mean))
        self.recent = (critic_loss, actor_loss)

    def take(self) -> dict:
        """The row's columns (means over the updates; None where no update gave a finite value); starts over."""
        a = np.array(self._rows, dtype=np.float64) if self._rows else np.full((1, 3), np.nan)
        self._rows = []
        return {"critic_loss": _mean_or_none(a[:, 0]), "actor_loss": _mean_or_none(a[:, 1]),
                "q_mean": _mean_or_none(a[:, 2])}


class SynergyTally:
    """Each update's raw r_int (sum, sum of squares, count), the mean bonus added (lambda included) and f_joint's loss."""

    def __init__(self) -> None:
        self._rows: list[tuple[float, float, int, float, float]] = []

    def add(self, r_sum: float, r_sq_sum: float, n: int, bonus_mean: float, joint_loss: float) -> None:
        self._rows.append((r_sum, r_sq_sum, n, bonus_mean, joint_loss))

    @property
    def rows(self) -> list[tuple[float, float, int, float, float]]:
        """The updates' tuples since the last `take` (a copy)."""
        return list(self._rows)

    def take(self, scale: float | None, weight: float | None) -> dict:
        """The row's synergy columns over the updates since the previous row (all None when synergy is off: pass
        scale None); starts over."""
        rows, self._rows = self._rows, []
        out: dict = dict.fromkeys(SYNERGY_COLUMNS)
        if scale is None:
            return out
        out["synergy_scale"], out["synergy_weight"] = scale, weight
        if not rows:
            return out
        a = np.array(rows, dtype=np.float64)
        n = a[:, 2].sum()
        mean = a[:, 0].sum() / n
        out["synergy_reward_mean"] = float(mean)
        out["synergy_reward_std"] = float(np.sqrt(max(0.0, a[:, 1].sum() / n - mean**2)))
        out["synergy_bonus_mean"] = float(a[:, 3].mean())
        out["f_joint_loss"] = _mean_or_none(a[:, 4])
        return out


def schedule_columns(learning_rates: tuple[float, float], phases: tuple, env_steps: int, actor_cfg) -> dict:
    """The settings in effect at a row: the optimisers' learning rates (as they are, a resumed schedule included)
    and the actors' exploration and grasped-start share (their config with the --schedule phase's changes applied,
    as the actors apply them from the env steps the weights carry; None without an actor config)."""
    out = {"lr_actor": learning_rates[0], "lr_critic": learning_rates[1]}
    scheduled = settings_at(phases, env_steps, "actor")
    for key in SCHEDULED_ACTOR_KEYS:
        base = getattr(actor_cfg, key, None) if actor_cfg is not None else None
        out[key] = scheduled.get(key, base)
    return out
