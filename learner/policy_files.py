"""Policies on disk: the best periodic evaluation's policy (RUN_DIR/checkpoints/best_policy.pt) and the actor and
normaliser of any checkpoint as broadcast `Weights` (`coop eval --checkpoint`). Both read with weights_only=True."""

from __future__ import annotations

import io
from pathlib import Path

import torch

from common.durable import atomic_write_bytes
from common.evaluation import EvalResult
from common.messages import Weights
from common.normalizer import Normalizer
from learner.checkpoints import CheckpointError, load_plain, to_numpy, to_plain

BEST_POLICY = "best_policy.pt"  # in RUN_DIR/checkpoints: the policy of the run's best periodic evaluation
BEST_POLICY_KIND = "best_policy"


def read_best_success(path: Path) -> float:
    """The evaluation success recorded in a best-policy file; -1 when there is none (or it cannot be read)."""
    try:
        return float(load_plain(path)["eval_success"])
    except (OSError, KeyError, TypeError, ValueError, RuntimeError, EOFError):
        return -1.0


class BestPolicy:
    """Writes the evaluated policy to `path` when its periodic evaluation beat every earlier one of the run (a
    restarted learner reads the file's score back): the policy a curve's peak was measured on, for `coop eval
    --checkpoint` on fresh episodes. The latest checkpoint is often in a dip by then, and the numbered ones are kept
    by time, not by score. `meta`: what the file says of the run (env, env options, spec)."""

    def __init__(self, path: Path, meta: dict) -> None:
        self.path = Path(path)
        self.meta = meta
        self._best: float | None = None  # read from the file lazily

    def offer(self, weights: Weights, env_steps: int, res: EvalResult) -> bool:
        """True when written."""
        if self._best is None:
            self._best = read_best_success(self.path)
        if not res.success_rate > self._best:
            return False
        state = {
            "kind": BEST_POLICY_KIND, "weights": weights.encode(), "policy_version": int(weights.policy_version),
            "env_steps": int(env_steps), "eval_success": float(res.success_rate), "eval_episodes": int(res.episodes),
            **self.meta,
        }
        buf = io.BytesIO()
        torch.save(to_plain(state), buf)  # read back with weights_only=True
        atomic_write_bytes(self.path, buf.getvalue())
        self._best = float(res.success_rate)
        return True


def weights_from_checkpoint(path: str | Path) -> tuple[Weights, dict]:
    """The actor and normaliser of a checkpoint as broadcast `Weights`, plus the checkpoint's metadata. A best-policy
    file (`BestPolicy`) holds the `Weights` as they were evaluated. Read with weights_only=True
    (`learner.checkpoints.load_plain`): CheckpointError naming the file when it holds anything else."""
    state = load_plain(path)
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: holds a {type(state).__name__}, not a checkpoint dict")
    if state.get("kind") == BEST_POLICY_KIND:
        return Weights.decode(state["weights"]), state
    lc = state["learner_cfg"]
    spec = state["spec"]
    from learner.networks import Actor

    actor = Actor(spec["obs_dim"], spec["goal_dim"], spec["act_dim"], lc["hidden"], lc["layers"], spec["max_action"])
    actor.load_state_dict(state["agent"]["actor"])
    on = Normalizer(spec["obs_dim"], lc["norm_eps"], lc["clip_range"])
    gn = Normalizer(spec["goal_dim"], lc["norm_eps"], lc["clip_range"])
    on.load_state_dict(to_numpy(state["o_norm"]))
    gn.load_state_dict(to_numpy(state["g_norm"]))
    w = Weights(state["policy_version"], actor.numpy_layers(), on.mean, on.std, gn.mean, gn.std, spec["max_action"],
                lc["clip_obs"], lc["clip_range"])
    return w, state
