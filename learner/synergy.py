"""The synergy reward (Chitnis et al. 2020): a bonus for joint actions whose effect on the object the two single-arm
models, chained, do not predict.

    s_A         = s with object <- f_A(s, a_A)                             (f_A, f_B frozen, fitted beforehand)
    f_composed(s, a) = f_A(s, a_A) + f_B(s_A, a_B) - f_B(s_A, 0)            (B's effect on the state A leaves)
    joint:      r_int = || f_joint(s, a) - f_composed(s, a) ||             (f_joint trained online by the learner)
    true-next:  r_int = || f_composed(s, a) - s'_object ||
    controls (no compositional information; f_joint trained as in joint):
    constant:   every transition's bonus = the batch mean of the joint bonus (same size, no information)
    shuffled:   the joint bonus of another transition of the same batch (a random permutation)
    surprise:   r_int = || f_joint(s, a) - s'_object ||                    (f_joint's own error: plain curiosity)
    bonus       = clip(r_int / scale, 0, clip)       scale = running mean of r_int (normalise on), else 1
    r           = r_ext + lambda * bonus
    returns lie in [r_min / (1 - gamma), r_max / (1 - gamma)] with r in [-1, lambda * clip]: the TD clip range

The norms are over the object state (``pot/pos``, ``pot/rot6``) in observation units. The joint form is
differentiable in the action: the analytic actor term is -lambda * mean(r_int(s, pi(s)) / scale) (unclipped).

Why the composition subtracts f_B(s_A, 0): each single-arm model predicts one whole control step, the object's own
drift included (the constant-velocity prior adds v * dt). Chaining two of them, f_B(s_A, a_B), applies the step's
drift twice, whatever velocities s_A carries (A's predicted velocity of a drifting pot is its velocity), so r_int
would pay about ||v dt|| whenever the pot moves. B's contribution is instead its action's effect on s_A: f_B(s_A, a_B)
minus f_B(s_A, 0) (B holding still, as the held arm of its training data did); with actions that touch nothing the
composition predicts one step of drift (tests/unit/test_synergy.py).
The math is in the functions below; `SynergyReward` holds the models, f_joint's optimiser and the running scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from common.config import SYNERGY_REWARDS, ConfigError
from learner.adam import make_adam
from learner.forward_models import DELTA_EPS, IN_EPS, ForwardModel, load_estimators, model_layout

REWARDS = SYNERGY_REWARDS  # "joint", "true-next", and the controls "constant", "shuffled", "surprise"
F_JOINT_REWARDS = ("joint", "constant", "shuffled", "surprise")  # the modes that train f_joint online
SCALE_DECAY = 0.999  # running mean of r_int: an exponential average over about 1000 updates, bias-corrected
SCALE_FLOOR = 1e-8
JOINT_LR = 1e-3


# ------------------------------------------------------------------------------------------------------ pure math
def write_object_state(obs: torch.Tensor, index: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """A copy of `obs` with the entries `index` replaced by `values` (differentiable in both)."""
    return obs.index_copy(-1, index, values.to(obs.dtype))


def compose(f_a: ForwardModel, f_b: ForwardModel, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """f_A(s, a_A) + f_B(s_A, a_B) - f_B(s_A, 0) with s_A = s with A's predicted object state written in: A's step
    (drift included), then the change B's action makes to the state A leaves (without a second step of drift; see
    the module docstring). Each model reads only its own action slice (its `act_index`)."""
    pred_a = f_a(obs, actions)
    mid = write_object_state(obs, f_a.target_index, pred_a)
    idle = actions.index_fill(-1, f_b.act_index, 0.0)  # B's slice zeroed: B holds still
    return pred_a + f_b(mid, actions) - f_b(mid, idle)


def r_int_joint(pred_joint: torch.Tensor, pred_composed: torch.Tensor) -> torch.Tensor:
    """|| f_joint(s, a) - f_composed(s, a) || per transition."""
    return torch.linalg.vector_norm(pred_joint - pred_composed, dim=-1)


def r_int_true_next(pred_composed: torch.Tensor, next_object: torch.Tensor) -> torch.Tensor:
    """|| f_composed(s, a) - s'_object || per transition (also the surprise control's || f_joint - s'_object ||)."""
    return torch.linalg.vector_norm(pred_composed - next_object, dim=-1)


def constant_bonus(bonus: torch.Tensor) -> torch.Tensor:
    """The control that keeps the bonus's size and drops its information: every entry the batch mean."""
    return torch.full_like(bonus, float(bonus.mean())) if bonus.numel() else bonus


def shuffled_bonus(bonus: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """The control that keeps the bonus's distribution and drops its pairing with the transition: a permutation."""
    return bonus[torch.randperm(bonus.numel(), generator=generator, device="cpu").to(bonus.device)]


def ema_update(avg: float, weight: float, value: float, decay: float = SCALE_DECAY) -> tuple[float, float]:
    """One step of a bias-corrected exponential average: the estimate is avg / weight (weight -> 1)."""
    return decay * avg + (1.0 - decay) * value, decay * weight + (1.0 - decay)


def scale_bonus(r_int: torch.Tensor, scale: float, clip: float) -> torch.Tensor:
    """r_int / scale, clipped to [0, clip] (clip 0: no upper clip)."""
    b = r_int / max(scale, SCALE_FLOOR)
    return torch.clamp(b, 0.0, clip) if clip > 0 else torch.clamp(b, min=0.0)


def mix_rewards(r_ext: torch.Tensor, bonus: torch.Tensor, weight: float) -> torch.Tensor:
    """r = r_ext + lambda * bonus."""
    return r_ext + weight * bonus


def annealed_weight(weight: float, env_steps: int, start: int = 0, steps: int = 0) -> float:
    """lambda in effect at `env_steps`: `weight` up to `start` env steps, then linearly down to 0 over `steps` more
    (steps 0: `weight` throughout). The bonus is for exploration: once the task's own reward is being collected, a
    bonus that its running normalisation keeps at ~lambda per step is a moving target for the critic."""
    if steps <= 0 or env_steps <= start:
        return float(weight)
    return float(weight) * max(0.0, 1.0 - (env_steps - start) / steps)


def reward_range(weight: float = 0.0, clip: float = 0.0, extrinsic: tuple[float, float] = (-1.0, 0.0)) -> tuple[float, float]:
    """The range of r = r_ext + lambda * bonus with r_ext in `extrinsic` and bonus in [0, clip] (clip 0 with a
    positive weight: unbounded above). weight 0 (synergy off) gives `extrinsic` itself."""
    lo, hi = extrinsic
    if weight == 0.0:
        return lo, hi
    return lo, hi + weight * clip if clip > 0 else math.inf


def return_bounds(r_min: float, r_max: float, gamma: float) -> tuple[float, float]:
    """Discounted returns of rewards in [r_min, r_max] (no terminal states) lie in [r_min, r_max] / (1 - gamma)."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma: must be in (0, 1), got {gamma}")
    return r_min / (1.0 - gamma), r_max / (1.0 - gamma)


# ------------------------------------------------------------------------------------------------------ the class
class RunningMoments:
    """Sum, sum of squares and count (float64) of vectors: mean, std and root mean square for f_joint's normalisers."""

    def __init__(self, size: int, device: torch.device) -> None:
        self.sum = torch.zeros(size, dtype=torch.float64, device=device)
        self.sumsq = torch.zeros(size, dtype=torch.float64, device=device)
        self.count = 0

    def update(self, x: torch.Tensor) -> None:
        x = x.detach().double().reshape(-1, self.sum.numel())
        self.sum += x.sum(0)
        self.sumsq += x.square().sum(0)
        self.count += x.shape[0]

    def mean_std(self, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
        n = max(1, self.count)
        mean = self.sum / n
        return mean.float(), (self.sumsq / n - mean.square()).clamp_min(eps**2).sqrt().float()

    def rms(self, eps: float) -> torch.Tensor:
        """Root mean square (uncentred), floored at eps."""
        return (self.sumsq / max(1, self.count)).sqrt().clamp_min(eps).float()

    def state_dict(self) -> dict:
        return {"sum": self.sum.cpu().clone(), "sumsq": self.sumsq.cpu().clone(), "count": self.count}

    def load_state_dict(self, d: dict) -> None:
        self.sum = d["sum"].to(self.sum.device, torch.float64).clone()
        self.sumsq = d["sumsq"].to(self.sum.device, torch.float64).clone()
        self.count = int(d["count"])


@dataclass
class SynergyStep:
    """One batch's synergy numbers: the raw r_int, the bonus clip(r_int / scale, 0, clip) (the rewards gain lambda
    times it: `mix_rewards`) and f_joint's loss (nan in true-next mode)."""

    r_int: torch.Tensor
    bonus: torch.Tensor
    joint_loss: float


class SynergyReward:
    """Frozen f_A, f_B; the online f_joint with its Adam optimiser and running normalisers; the running scale of r_int.

    Per learner update: ``step = synergy.update(obs, actions, next_obs)`` trains f_joint one Adam step on the batch,
    taking r_int from the forward pass of that step (f_joint as it was before the batch), then scales the bonus; the learner's rewards become
    ``mix_rewards(r_ext, step.bonus, synergy.weight)``. With the analytic gradient the actor loss gains ``-weight * mean(synergy.actor_term(obs, pi))``.
    """

    def __init__(
        self,
        f_a: ForwardModel,
        f_b: ForwardModel,
        f_joint: ForwardModel | None,
        reward: str = "joint",
        weight: float = 0.1,
        normalize: bool = True,
        clip: float = 5.0,
        lr: float = JOINT_LR,
        device: torch.device | str = "cpu",
        source: str = "",
        loss: str = "l2",
        seed: int = 0,
    ) -> None:
        if reward not in REWARDS:
            raise ValueError(f"synergy_reward: must be one of {', '.join(REWARDS)}, got {reward!r}")
        if reward in F_JOINT_REWARDS and f_joint is None:
            raise ValueError(f"synergy_reward: {reward!r} needs an f_joint model")
        if not torch.equal(f_a.target_index.cpu(), f_b.target_index.cpu()):
            raise ValueError("synergy: f_A and f_B predict different object-state entries")
        self.device = torch.device(device)
        self.source = source  # the estimator file, for the checkpoint's record
        self.loss = loss  # f_joint's training loss: the one f_A and f_B were fitted with (forward_models.prediction_loss)
        self.reward, self.weight, self.normalize, self.clip = reward, float(weight), bool(normalize), float(clip)
        self.f_a, self.f_b = f_a.to(self.device), f_b.to(self.device)
        for m in (self.f_a, self.f_b):  # frozen during RL
            m.eval()
            m.requires_grad_(False)
        self.f_joint = f_joint.to(self.device) if (f_joint is not None and reward in F_JOINT_REWARDS) else None
        self.shuffle_rng = torch.Generator().manual_seed(int(seed))  # the shuffled control's permutations
        self.opt = None
        if self.f_joint is not None:
            if not torch.equal(self.f_joint.target_index.cpu(), f_a.target_index.cpu()):
                raise ValueError("synergy: f_joint must predict the same object-state entries as f_A and f_B")
            # fused Adam, as the DDPG optimisers: one kernel per step (on CPU too), without torch.optim's import
            self.opt = make_adam(self.f_joint.net.parameters(), lr, self.device)
            self.in_moments = RunningMoments(self.f_joint.in_dim, self.device)
            self.delta_moments = RunningMoments(self.f_joint.out_dim, self.device)
        self.scale_avg, self.scale_weight = 0.0, 0.0

    # ---------------------------------------------------------------------------------------------- construction
    @classmethod
    def from_file(
        cls,
        path: str | Path,
        env_id: str,
        obs_dim: int,
        act_dim: int,
        reward: str = "joint",
        weight: float = 0.1,
        normalize: bool = True,
        clip: float = 5.0,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> SynergyReward:
        """Load f_A (``arm0``) and f_B (``arm1``) from an estimator file of `coop pretrain-estimators` and build a
        fresh f_joint of the same architecture over both arms. A file fitted on another environment or observation /
        action size is refused with a ConfigError naming ``synergy``."""
        try:
            est = load_estimators(path, device)
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError(str(e) if str(e).startswith("synergy") else f"synergy: {e}") from None
        if est.env != env_id:
            raise ConfigError(f"synergy: {path} was fitted on {est.env}, but this run's env is {env_id}")
        if (est.obs_dim, est.act_dim) != (obs_dim, act_dim):
            raise ConfigError(
                f"synergy: {path} has observation/action sizes {est.obs_dim}/{est.act_dim}, but this run's {env_id} "
                f"has {obs_dim}/{act_dim} (other robots or controller?)"
            )
        missing = [k for k in ("arm0", "arm1") if k not in est.models]
        if missing:
            raise ConfigError(f"synergy: {path} has no model for {', '.join(missing)} (models: {', '.join(est.models)})")
        f_a, f_b = est.models["arm0"], est.models["arm1"]
        f_joint = None
        if reward in F_JOINT_REWARDS:
            fields = est.metadata.get("fields", {})
            kw = {k: fields[k] for k in ("object_fields", "object_context", "arm_fields", "prior_dt") if k in fields}
            with torch.random.fork_rng(devices=[]):  # a seeded f_joint without moving the caller's generator
                torch.manual_seed(seed)
                f_joint = ForwardModel(model_layout(est.layout, est.action_slices, (0, 1), **kw), f_a.hidden, f_a.layers)
            f_joint.zero_output()  # f_joint starts as the no-change predictor, not as noise
        loss = str(est.metadata.get("fit", {}).get("loss", "l2"))
        return cls(f_a, f_b, f_joint, reward, weight, normalize, clip, device=device, source=str(path), loss=loss,
                   seed=seed)

    # ---------------------------------------------------------------------------------------------- the reward
    def composed(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return compose(self.f_a, self.f_b, obs, actions)

    @torch.no_grad()
    def bonus(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """The raw r_int [B] of each transition (no scaling, no clip, no gradient; the constant and shuffled
        controls' r_int is joint's, their bonus is made from it)."""
        if self.reward == "surprise":
            return r_int_true_next(self.f_joint(obs, actions), next_obs[..., self.f_a.target_index])
        pred = self.composed(obs, actions)
        if self.f_joint is not None:
            return r_int_joint(self.f_joint(obs, actions), pred)
        return r_int_true_next(pred, next_obs[..., self.f_a.target_index])

    def train_joint(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> float:
        """One Adam step of f_joint on the batch (its running normalisers first take in the batch); returns the loss
        (normalised units); nan in true-next mode, where there is no f_joint."""
        return self._train_joint(obs, actions, next_obs)[0]

    def _train_joint(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> tuple[float, torch.Tensor | None]:
        """`train_joint`, also returning f_joint's prediction from the pass it trained on (before its step)."""
        if self.f_joint is None:
            return math.nan, None
        fj = self.f_joint
        with torch.no_grad():
            self.in_moments.update(fj.raw_inputs(obs, actions))
            self.delta_moments.update(fj.residual(obs, next_obs))
            rms = self.delta_moments.rms(DELTA_EPS)  # changes scaled, not centred, as in the fitted models
            fj.set_normalizers(*self.in_moments.mean_std(IN_EPS), torch.zeros_like(rms), rms)
        loss, pred = fj.loss_and_prediction(obs, actions, next_obs, self.loss)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach()), pred.detach()

    @property
    def scale(self) -> float:
        """The divisor of r_int: its running mean when normalising (1 before any data), else 1."""
        if not self.normalize or self.scale_weight == 0.0:
            return 1.0
        return max(self.scale_avg / self.scale_weight, SCALE_FLOOR)

    def scaled(self, r_int: torch.Tensor) -> torch.Tensor:
        """Take the batch into the running scale, then clip(r_int / scale, 0, clip)."""
        if self.normalize:
            self.scale_avg, self.scale_weight = ema_update(self.scale_avg, self.scale_weight, float(r_int.mean()))
        return scale_bonus(r_int, self.scale, self.clip)

    def update(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> SynergyStep:
        """f_joint's step on the batch, with r_int taken from the forward pass it trains on (f_joint's weights as they
        were before this batch; its normalisers already include it), then the bonus. Same r_int as `bonus` called
        just before `train_joint`, one f_joint forward pass cheaper."""
        if self.f_joint is None:
            r_int = self.bonus(obs, actions, next_obs)
            return SynergyStep(r_int, self.scaled(r_int), math.nan)
        loss, pred_joint = self._train_joint(obs, actions, next_obs)
        with torch.no_grad():
            if self.reward == "surprise":
                r_int = r_int_true_next(pred_joint, next_obs[..., self.f_a.target_index])
            else:
                r_int = r_int_joint(pred_joint, self.composed(obs, actions))
        bonus = self.scaled(r_int)
        if self.reward == "constant":
            bonus = constant_bonus(bonus)
        elif self.reward == "shuffled":
            bonus = shuffled_bonus(bonus, self.shuffle_rng)
        return SynergyStep(r_int, bonus, loss)

    def actor_term(self, obs: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
        """r_int(s, pi(s)) / scale per transition, differentiable in `pi` only (every model's weights are held:
        f_joint learns from its own loss alone). Joint mode only."""
        if self.reward != "joint":
            raise ValueError("synergy_gradient: the analytic gradient needs synergy_reward 'joint'")
        self.f_joint.requires_grad_(False)
        try:
            r = r_int_joint(self.f_joint(obs, pi), self.composed(obs, pi))
        finally:
            self.f_joint.requires_grad_(True)
        return r / self.scale

    def return_range(self, gamma: float, weight: float | None = None) -> tuple[float, float]:
        """The TD target's clip range for this bonus at `weight` (default: the full lambda; docs/design.md, "Synergy")."""
        return return_bounds(*reward_range(self.weight if weight is None else weight, self.clip), gamma)

    # ---------------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        d = {"reward": self.reward, "scale_avg": self.scale_avg, "scale_weight": self.scale_weight,
             "source": self.source, "shuffle_rng": self.shuffle_rng.get_state()}
        if self.f_joint is not None:
            d.update(
                f_joint=self.f_joint.state_dict(),
                opt=self.opt.state_dict(),
                in_moments=self.in_moments.state_dict(),
                delta_moments=self.delta_moments.state_dict(),
            )
        return d

    def load_state_dict(self, d: dict) -> None:
        if d.get("reward") != self.reward:
            raise ConfigError(f"synergy_reward: the checkpoint's synergy state is {d.get('reward')!r}, not {self.reward!r}")
        self.scale_avg, self.scale_weight = float(d["scale_avg"]), float(d["scale_weight"])
        if "shuffle_rng" in d:
            self.shuffle_rng.set_state(d["shuffle_rng"])
        if self.f_joint is not None:
            self.f_joint.load_state_dict(d["f_joint"])
            self.opt.load_state_dict(d["opt"])
            self.in_moments.load_state_dict(d["in_moments"])
            self.delta_moments.load_state_dict(d["delta_moments"])
