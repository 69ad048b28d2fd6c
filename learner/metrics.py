"""metrics.csv (the run-directory contract) and TensorBoard events, written side by side."""

from __future__ import annotations

import csv
import math
from pathlib import Path

METRICS_COLUMNS = [
    "wall_time_s",
    "env_steps",
    "episodes",
    "updates",
    "policy_version",
    "eval_success",
    "train_success",
    "critic_loss",
    "actor_loss",
    "replay_size",
    "env_steps_per_s",
    "updates_per_s",
    "actors_alive",
    # extensions
    "eval_return",
    "eval_episodes",
    "q_mean",
    "replay_rejected",
    "final",
    "eval_robosuite_success",  # robosuite tasks: share of evaluation episodes passing robosuite's own success check
    # synergy runs (empty otherwise): the raw r_int over the row's updates' transitions, the mean bonus added to the
    # rewards (lambda included), the running scale r_int is divided by, f_joint's mean training loss
    "synergy_reward_mean",
    "synergy_reward_std",
    "synergy_bonus_mean",
    "synergy_scale",
    "f_joint_loss",
    "restarts",  # component restarts by `coop train` so far (RUN_DIR/supervisor.json)
    # learner version at insert minus the episode's version, over the episodes the replay server reported in the
    # row's interval (common/policy_lag.py); empty when none was
    "policy_lag_min",
    "policy_lag_mean",
    "policy_lag_max",
    "synergy_weight",  # synergy runs: the lambda in effect (--synergy-anneal-start/-steps), empty otherwise
    # the settings in effect at the row (the --schedule visible in the data): the optimisers' learning rates, the
    # actors' exploration noise, random-action share and share of grasped starts
    "lr_actor",
    "lr_critic",
    "noise_eps",
    "random_eps",
    "grasp_start_prob",
]

# metrics.csv column -> namespaced TensorBoard tag
TB_TAGS = {
    "eval_success": "eval/success",
    "eval_return": "eval/return",
    "eval_robosuite_success": "eval/robosuite_success",
    "train_success": "charts/train_success",
    "critic_loss": "losses/critic",
    "actor_loss": "losses/actor",
    "q_mean": "losses/q_mean",
    "replay_size": "replay/size",
    "replay_rejected": "replay/rejected",
    "env_steps_per_s": "perf/env_steps_per_s",
    "updates_per_s": "perf/updates_per_s",
    "actors_alive": "actors/alive",
    "policy_version": "charts/policy_version",
    "updates": "charts/updates",
    "synergy_reward_mean": "synergy/reward_mean",
    "synergy_reward_std": "synergy/reward_std",
    "synergy_bonus_mean": "synergy/bonus_mean",
    "synergy_scale": "synergy/scale",
    "f_joint_loss": "losses/f_joint",
    "restarts": "charts/restarts",
    "policy_lag_min": "replay/policy_lag_min",
    "policy_lag_mean": "replay/policy_lag_mean",
    "policy_lag_max": "replay/policy_lag_max",
    "lr_actor": "schedule/lr_actor",
    "lr_critic": "schedule/lr_critic",
    "noise_eps": "schedule/noise_eps",
    "random_eps": "schedule/random_eps",
    "grasp_start_prob": "schedule/grasp_start_prob",
}


class MetricsWriter:
    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.path = Path(run_dir) / "metrics.csv"
        new = not self.path.exists() or self.path.stat().st_size == 0
        columns = METRICS_COLUMNS
        if not new:  # appending (a resumed run): keep the file's own header, whatever version wrote it
            with open(self.path, newline="") as fh:
                columns = next(csv.reader(fh), None) or METRICS_COLUMNS
        self._fh = open(self.path, "a", newline="")
        self._csv = csv.DictWriter(self._fh, fieldnames=columns, extrasaction="ignore")
        if new:
            self._csv.writeheader()
            self._fh.flush()
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(log_dir=str(Path(run_dir) / "tb"))

    def write(self, row: dict) -> None:
        clean = {k: ("" if v is None or (isinstance(v, float) and math.isnan(v)) else v) for k, v in row.items()}
        self._csv.writerow(clean)
        self._fh.flush()
        if self._tb is not None:
            step = int(row.get("env_steps", 0))
            for col, tag in TB_TAGS.items():
                v = clean.get(col, "")
                if v != "":
                    self._tb.add_scalar(tag, float(v), step)
            self._tb.flush()

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(path: str | Path) -> list[dict]:
    """Rows of a metrics.csv, numbers as floats, empty cells as None."""
    out = []
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            out.append({k: (float(v) if v not in ("", None) else None) for k, v in row.items()})
    return out
