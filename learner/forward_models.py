"""Forward models of the object for the synergy reward: the model, its fitting, its held-out error, its file.

A forward model predicts the object's next state from the current observation and (part of) the action:

    x        = clip(([s[obs_index], a[act_index]] - in_mean) / in_std, -5, 5)
    prior    = the constant-velocity change over prior_dt (pos += v dt, R += [w]x R dt), or 0 (prior_dt = 0)
    s'_obj   = s[target_index] + prior + delta_mean + delta_std * MLP(x)   (MLP: 4 hidden layers of 64, ReLU)
    y        = (s'[target_index] - s[target_index] - prior - delta_mean) / delta_std
    L        = mean_i ||MLP(x_i) - y_i||  ("l2", default)   or   mean((MLP(x) - y)^2)  ("mse")

i.e. a loss on the normalised *change* of the object state (beyond coasting, with the prior). Fitted models scale
the change by its root mean square and do not centre it (delta_mean = 0), and their output layer starts at zero: an
untrained model is the prior (or the no-change predictor). The "l2" loss is the mean Euclidean distance, the quantity
the held-out error and r_int measure. The normaliser statistics (`in_mean`, `in_std`, `delta_mean`, `delta_std`)
and the index layout (`obs_index`, `act_index`, `target_index`) are buffers of the module, so they travel with its
state dict, its device and its file; the prior's indices and dt are in its `ModelLayout`.

What the models read (`model_layout`; docs/design.md, "Synergy"): the object state ``pot/pos`` and ``pot/rot6``
(predicted and, in a composition, written back), the object's velocities ``pot/linvel``, ``pot/angvel`` (read only),
and per modelled arm ``eef_pos``, ``eef_linvel``, ``gripper_qpos`` (world frame, so nothing a model reads about the
arm depends on the object's pose: after f_A's prediction is written into s, f_B reads a consistent state) plus that
arm's action slice. The estimator file (`save_estimators`) is a `torch.save` of a plain dict of tensors, lists and
numbers: `load_estimators` reads it with ``weights_only=True``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from common.durable import temp_path
from learner.networks import mlp

FILE_FORMAT = 1
HIDDEN, LAYERS = 64, 4
INPUT_CLIP = 5.0
OBJECT_FIELDS = ("pot/pos", "pot/rot6")  # the object state: predicted, and written back in a composition
OBJECT_CONTEXT = ("pot/linvel", "pot/angvel")  # read, never predicted
ARM_FIELDS = ("eef_pos", "eef_linvel", "gripper_qpos")  # per arm, as arm{i}/<field>
IN_EPS, DELTA_EPS = 1e-3, 1e-6  # smallest standard deviations of the normalisers (inputs; object-state changes)

LayoutEntry = tuple[str, int, int]  # (name, start, stop) of the flat observation vector


# ------------------------------------------------------------------------------------------------------ layout
def layout_entries(layout: Sequence) -> list[LayoutEntry]:
    """(name, start, stop) triples from `env.observation_layout()` ((name, slice) pairs) or from such triples."""
    out = []
    for entry in layout:
        if len(entry) == 2:
            name, sl = entry
            out.append((str(name), int(sl.start), int(sl.stop)))
        else:
            name, start, stop = entry
            out.append((str(name), int(start), int(stop)))
    return out


def field_indices(layout: Sequence, names: Sequence[str]) -> list[int]:
    """The observation indices of the named layout fields, in the order given; ValueError names a missing field."""
    table = {name: (start, stop) for name, start, stop in layout_entries(layout)}
    out: list[int] = []
    for name in names:
        if name not in table:
            raise ValueError(f"layout: the observation has no field {name!r} (fields: {', '.join(table)})")
        start, stop = table[name]
        out.extend(range(start, stop))
    return out


@dataclass(frozen=True)
class ModelLayout:
    """Which observation and action entries a forward model reads and which observation entries it predicts."""

    obs_index: tuple[int, ...]
    act_index: tuple[int, ...]
    target_index: tuple[int, ...]
    obs_fields: tuple[str, ...] = ()  # the layout names behind obs_index (documentation, error messages)
    target_fields: tuple[tuple[str, int], ...] = ()  # (name, size) behind target_index
    # The constant-velocity prior (`constant_velocity_change`); prior_dt 0: none. Velocities are observation indices,
    # pos / rot6 slots are positions within the target vector.
    prior_dt: float = 0.0
    linvel_index: tuple[int, ...] = ()
    angvel_index: tuple[int, ...] = ()
    pos_slot: tuple[int, ...] = ()
    rot6_slot: tuple[int, ...] = ()

    def to_dict(self) -> dict:
        return {
            "obs_index": list(self.obs_index),
            "act_index": list(self.act_index),
            "target_index": list(self.target_index),
            "obs_fields": list(self.obs_fields),
            "target_fields": [[n, s] for n, s in self.target_fields],
            "prior_dt": float(self.prior_dt),
            **{k: list(getattr(self, k)) for k in ("linvel_index", "angvel_index", "pos_slot", "rot6_slot")},
        }

    @classmethod
    def from_dict(cls, d: dict) -> ModelLayout:
        ints = lambda k: tuple(int(i) for i in d.get(k, ()))  # noqa: E731
        return cls(
            ints("obs_index"),
            ints("act_index"),
            ints("target_index"),
            tuple(str(n) for n in d.get("obs_fields", ())),
            tuple((str(n), int(s)) for n, s in d.get("target_fields", ())),
            float(d.get("prior_dt", 0.0)),
            ints("linvel_index"),
            ints("angvel_index"),
            ints("pos_slot"),
            ints("rot6_slot"),
        )


def model_layout(
    layout: Sequence,
    action_slices: Sequence,
    arms: Sequence[int],
    object_fields: Sequence[str] = OBJECT_FIELDS,
    object_context: Sequence[str] = OBJECT_CONTEXT,
    arm_fields: Sequence[str] = ARM_FIELDS,
    prior_dt: float = 0.0,
) -> ModelLayout:
    """The layout of a model of `arms` (one arm: f_A or f_B; all arms: f_joint): the object state, its context, each
    arm's `arm_fields` and each arm's action slice (`action_slices[i]`: a slice or a (start, stop) pair). With
    `prior_dt` > 0 (the control period, s) the model adds the constant-velocity change of the object's ``pos`` and
    ``rot6`` fields, read from its ``linvel`` and ``angvel`` fields (which must exist in the observation)."""
    obs_fields = [*object_fields, *object_context, *(f"arm{i}/{f}" for i in arms for f in arm_fields)]
    act_index: list[int] = []
    for i in arms:
        if not 0 <= i < len(action_slices):
            raise ValueError(f"arms: arm {i} out of range ({len(action_slices)} action slices)")
        sl = action_slices[i]
        start, stop = (sl.start, sl.stop) if isinstance(sl, slice) else sl
        act_index.extend(range(int(start), int(stop)))
    sizes = {name: stop - start for name, start, stop in layout_entries(layout)}
    prior: dict = {}
    if prior_dt > 0:
        slots, start = {}, 0
        for name in object_fields:
            slots[name.rsplit("/", 1)[-1]] = tuple(range(start, start + sizes[name]))
            obj = name.rsplit("/", 1)[0]
            start += sizes[name]
        if set(slots) - {"pos", "rot6"} or not slots:
            raise ValueError(f"prior_dt: the constant-velocity prior predicts pos and rot6 fields only, not {list(slots)}")
        prior = {
            "prior_dt": float(prior_dt),
            "linvel_index": tuple(field_indices(layout, [f"{obj}/linvel"])) if "pos" in slots else (),
            "angvel_index": tuple(field_indices(layout, [f"{obj}/angvel"])) if "rot6" in slots else (),
            "pos_slot": slots.get("pos", ()),
            "rot6_slot": slots.get("rot6", ()),
        }
    return ModelLayout(
        tuple(field_indices(layout, obs_fields)),
        tuple(act_index),
        tuple(field_indices(layout, object_fields)),
        tuple(obs_fields),
        tuple((name, sizes[name]) for name in object_fields),
        **prior,
    )


def constant_velocity_change(
    obj: torch.Tensor, linvel: torch.Tensor | None, angvel: torch.Tensor | None, dt: float,
    pos_slot: torch.Tensor | None, rot6_slot: torch.Tensor | None,
) -> torch.Tensor:
    """The change of the object state [..., n] (pos and rot6 at their slots) in `dt` s at constant velocity: pos
    moves by v dt; the rotation matrix R by [w]x R dt (world-frame angular velocity w), applied to the two stored
    columns of rot6 (row-major 3x2: R00, R01, R10, R11, R20, R21)."""
    out = torch.zeros_like(obj)
    if pos_slot is not None and pos_slot.numel():
        out[..., pos_slot] = linvel * dt
    if rot6_slot is not None and rot6_slot.numel():
        r = obj[..., rot6_slot].reshape(*obj.shape[:-1], 3, 2)  # [..., row, column]
        w = angvel.unsqueeze(-1).expand_as(r)
        out[..., rot6_slot] = (torch.linalg.cross(w, r, dim=-2) * dt).reshape(*obj.shape[:-1], 6)
    return out


# ------------------------------------------------------------------------------------------------------ the model
LOSSES = ("l2", "mse")


def prediction_loss(out: torch.Tensor, target: torch.Tensor, kind: str = "l2") -> torch.Tensor:
    """"l2": the mean L2 (Euclidean) distance between predicted and true normalised changes, the quantity the
    held-out error and r_int measure; "mse": their mean squared difference per entry."""
    if kind == "l2":
        return torch.mean(torch.sqrt(torch.sum(torch.square(out - target), dim=-1) + 1e-12))
    if kind == "mse":
        return torch.mean(torch.square(out - target))
    raise ValueError(f"loss: must be one of {', '.join(LOSSES)}, got {kind!r}")


class ForwardModel(nn.Module):
    """s'_obj = f(s, a): the object's next state (see the module docstring)."""

    def __init__(self, layout: ModelLayout, hidden: int = HIDDEN, layers: int = LAYERS) -> None:
        super().__init__()
        self.layout = layout
        self.hidden, self.layers = hidden, layers
        n_in, n_out = len(layout.obs_index) + len(layout.act_index), len(layout.target_index)
        if n_out == 0:
            raise ValueError("layout: a forward model needs a target (object state) to predict")
        self.net = mlp(n_in, n_out, hidden, layers)
        self.register_buffer("obs_index", torch.tensor(layout.obs_index, dtype=torch.long))
        self.register_buffer("act_index", torch.tensor(layout.act_index, dtype=torch.long))
        self.register_buffer("target_index", torch.tensor(layout.target_index, dtype=torch.long))
        self.register_buffer("in_mean", torch.zeros(n_in))
        self.register_buffer("in_std", torch.ones(n_in))
        self.register_buffer("delta_mean", torch.zeros(n_out))
        self.register_buffer("delta_std", torch.ones(n_out))
        for name in ("linvel_index", "angvel_index", "pos_slot", "rot6_slot"):
            self.register_buffer(name, torch.tensor(getattr(layout, name), dtype=torch.long), persistent=False)

    @property
    def in_dim(self) -> int:
        return int(self.in_mean.numel())

    @property
    def out_dim(self) -> int:
        return int(self.delta_mean.numel())

    def raw_inputs(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs[..., self.obs_index], actions[..., self.act_index]], dim=-1)

    def delta(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return next_obs[..., self.target_index] - obs[..., self.target_index]

    def prior_change(self, obs: torch.Tensor) -> torch.Tensor | float:
        """The constant-velocity change of the object state (0 without the prior)."""
        if self.layout.prior_dt <= 0:
            return 0.0
        return constant_velocity_change(
            obs[..., self.target_index], obs[..., self.linvel_index], obs[..., self.angvel_index],
            self.layout.prior_dt, self.pos_slot, self.rot6_slot,
        )

    def residual(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """What the MLP learns (before scaling): the change of the object state beyond the prior's."""
        return self.delta(obs, next_obs) - self.prior_change(obs)

    def normalised_output(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """MLP(x): the predicted change of the object state, normalised."""
        x = torch.clamp((self.raw_inputs(obs, actions) - self.in_mean) / self.in_std, -INPUT_CLIP, INPUT_CLIP)
        return self.net(x)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The predicted next object state [..., len(target_index)], in the observation's units."""
        out = self.normalised_output(obs, actions)
        return obs[..., self.target_index] + self.prior_change(obs) + self.delta_mean + self.delta_std * out

    def loss(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor, kind: str = "l2") -> torch.Tensor:
        """The loss on the normalised change of the object state (`prediction_loss`)."""
        return self.loss_and_prediction(obs, actions, next_obs, kind)[0]

    def loss_and_prediction(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor, kind: str = "l2"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The loss and, from the same forward pass, the predicted next object state (as `forward` gives it)."""
        out = self.normalised_output(obs, actions)
        prior = self.prior_change(obs)
        target = (self.delta(obs, next_obs) - prior - self.delta_mean) / self.delta_std
        pred = obs[..., self.target_index] + prior + self.delta_mean + self.delta_std * out
        return prediction_loss(out, target, kind), pred

    @torch.no_grad()
    def set_normalizers(self, in_mean, in_std, delta_mean, delta_std) -> None:
        for name, v in (("in_mean", in_mean), ("in_std", in_std), ("delta_mean", delta_mean), ("delta_std", delta_std)):
            buf = getattr(self, name)
            v = v if isinstance(v, torch.Tensor) else torch.as_tensor(np.asarray(v))
            buf.copy_(v.reshape(buf.shape))

    @torch.no_grad()
    def fit_normalizers(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Input mean and std, and the changes' root mean square, from a data set (floors IN_EPS and DELTA_EPS).
        Changes are scaled, not centred (delta_mean = 0): a zero output is "no change", the prediction of an object
        at rest (most of the steps of single-arm data), not the data set's average drift."""
        x, d = self.raw_inputs(obs, actions).double(), self.residual(obs, next_obs).double()
        rms = d.square().mean(0).sqrt().clamp_min(DELTA_EPS)
        self.set_normalizers(x.mean(0), x.std(0, unbiased=False).clamp_min(IN_EPS), torch.zeros_like(rms), rms)

    @torch.no_grad()
    def zero_output(self) -> None:
        """Zero the output layer: the model then predicts delta_mean (no change), whatever its input."""
        self.net[-1].weight.zero_()
        self.net[-1].bias.zero_()

    def to_dict(self) -> dict:
        return {
            "layout": self.layout.to_dict(),
            "hidden": self.hidden,
            "layers": self.layers,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> ForwardModel:
        model = cls(ModelLayout.from_dict(d["layout"]), int(d["hidden"]), int(d["layers"]))
        model.load_state_dict(d["state_dict"])
        return model


# ------------------------------------------------------------------------------------------------------ data
@dataclass
class Transitions:
    """Flat (obs, actions, next_obs) transitions, float32 tensors [n, o], [n, a], [n, o]."""

    obs: torch.Tensor
    actions: torch.Tensor
    next_obs: torch.Tensor

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def subset(self, idx: torch.Tensor) -> Transitions:
        return Transitions(self.obs[idx], self.actions[idx], self.next_obs[idx])


def episode_transitions(obs: np.ndarray, actions: np.ndarray) -> Transitions:
    """Episodes `obs` [N, T+1, o], `actions` [N, T, a] as N*T flat transitions (episode-major)."""
    obs, actions = np.asarray(obs, np.float32), np.asarray(actions, np.float32)
    if obs.ndim != 3 or actions.ndim != 3 or obs.shape[:2] != (actions.shape[0], actions.shape[1] + 1):
        raise ValueError(f"obs/actions: expected [N, T+1, o] and [N, T, a], got {obs.shape} and {actions.shape}")
    o = torch.from_numpy(np.ascontiguousarray(obs[:, :-1]).reshape(-1, obs.shape[-1]))
    o2 = torch.from_numpy(np.ascontiguousarray(obs[:, 1:]).reshape(-1, obs.shape[-1]))
    return Transitions(o, torch.from_numpy(np.ascontiguousarray(actions).reshape(-1, actions.shape[-1])), o2)


def transitions_from_episodes(episodes: Sequence[tuple[np.ndarray, np.ndarray]]) -> Transitions:
    """Episodes of any lengths, each (obs [T+1, o], actions [T, a]), as one set of flat transitions."""
    if not episodes:
        raise ValueError("data: no episodes")
    parts = [episode_transitions(np.asarray(o)[None], np.asarray(a)[None]) for o, a in episodes]
    return Transitions(*(torch.cat([getattr(p, k) for p in parts]) for k in ("obs", "actions", "next_obs")))


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) episode indices: a random `val_fraction` of the episodes (at least one when there are two or
    more) is held out, so no held-out transition shares an episode with a training one."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction: must be in (0, 1), got {val_fraction}")
    if n_episodes < 2:
        raise ValueError(f"episodes: a held-out split needs at least 2 episodes, got {n_episodes}")
    perm = np.random.default_rng(seed).permutation(n_episodes)
    n_val = min(n_episodes - 1, max(1, round(val_fraction * n_episodes)))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


# ------------------------------------------------------------------------------------------------------ errors
@torch.no_grad()
def heldout_errors(model: ForwardModel, data: Transitions, batch: int = 4096) -> dict:
    """Mean L2 error of the model's predicted next object state and of the no-change predictor (s'_obj = s_obj),
    over all target entries and per target field (observation units: m for positions)."""
    preds = torch.cat([model(data.obs[i : i + batch], data.actions[i : i + batch]) for i in range(0, len(data), batch)])
    idx = model.target_index.cpu()
    truth, now = data.next_obs[:, idx], data.obs[:, idx]
    out = {
        "model_error": float(torch.linalg.vector_norm(preds - truth, dim=-1).mean()),
        "baseline_error": float(torch.linalg.vector_norm(now - truth, dim=-1).mean()),
        "by_field": {},
    }
    start = 0
    for name, size in model.layout.target_fields:
        sl = slice(start, start + size)
        out["by_field"][name] = {
            "model_error": float(torch.linalg.vector_norm(preds[:, sl] - truth[:, sl], dim=-1).mean()),
            "baseline_error": float(torch.linalg.vector_norm(now[:, sl] - truth[:, sl], dim=-1).mean()),
        }
        start += size
    return out


# ------------------------------------------------------------------------------------------------------ fitting
@dataclass
class FitConfig:
    """How `fit_forward_model` trains."""

    epochs: int = 100
    batch_size: int = 256
    lr: float = 1e-3
    patience: int = 0  # epochs without a better held-out loss before stopping (0: no early stopping)
    seed: int = 0
    loss: str = "l2"  # prediction_loss kind

    def validate(self) -> None:
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"lr: must be > 0, got {self.lr}")
        if self.patience < 0:
            raise ValueError(f"patience: must be >= 0, got {self.patience}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss: must be one of {', '.join(LOSSES)}, got {self.loss!r}")


@dataclass
class FitResult:
    model_error: float  # held-out mean L2 error of the predicted next object state
    baseline_error: float  # the same for the no-change predictor
    epochs: int  # epochs run
    best_epoch: int  # epoch of the lowest held-out loss, 0 = untrained (the weights kept when early stopping is on)
    train_loss: list[float] = field(default_factory=list)  # per epoch (normalised units)
    val_loss: list[float] = field(default_factory=list)
    by_field: dict = field(default_factory=dict)
    seconds: float = 0.0


@torch.no_grad()
def _mean_loss(model: ForwardModel, data: Transitions, kind: str, batch: int = 4096) -> float:
    total = 0.0
    for i in range(0, len(data), batch):
        part = data.subset(slice(i, i + batch))
        total += float(model.loss(part.obs, part.actions, part.next_obs, kind)) * len(part)
    return total / max(1, len(data))


def fit_forward_model(
    model: ForwardModel,
    train: Transitions,
    heldout: Transitions,
    cfg: FitConfig | None = None,
    log: Callable[[str], None] | None = None,
) -> FitResult:
    """Fit the normalisers on `train`, zero the output layer (start from the prior, or the no-change predictor), then
    Adam on shuffled minibatches of `cfg.loss` for `cfg.epochs` epochs; each epoch's held-out loss is logged, and with
    `cfg.patience` > 0 training stops after that many epochs without improvement and keeps the best epoch's weights
    (epoch 0 included; the held-out split then also chose the epoch). Returns the held-out errors."""
    cfg = cfg or FitConfig()
    cfg.validate()
    if len(train) == 0 or len(heldout) == 0:
        raise ValueError("data: empty training or held-out set")
    t0 = time.monotonic()
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    model.fit_normalizers(train.obs, train.actions, train.next_obs)
    model.zero_output()
    opt = torch.optim.Adam(model.net.parameters(), lr=cfg.lr)
    result = FitResult(math.nan, math.nan, 0, 0)
    # Epoch 0, the untrained model (the prior, or no change), is a candidate too: early stopping never keeps a model
    # worse on the held-out split than where it started.
    best, since = _mean_loss(model, heldout, cfg.loss), 0
    best_state = copy.deepcopy(model.state_dict()) if cfg.patience else None
    for epoch in range(1, cfg.epochs + 1):
        perm = torch.randperm(len(train), generator=gen)
        total = 0.0
        for i in range(0, len(train), cfg.batch_size):
            part = train.subset(perm[i : i + cfg.batch_size])
            loss = model.loss(part.obs, part.actions, part.next_obs, cfg.loss)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(part)
        result.train_loss.append(total / len(train))
        result.val_loss.append(_mean_loss(model, heldout, cfg.loss))
        result.epochs = epoch
        if result.val_loss[-1] < best:
            best, result.best_epoch, since = result.val_loss[-1], epoch, 0
            if cfg.patience:
                best_state = copy.deepcopy(model.state_dict())
        else:
            since += 1
        if log is not None and (epoch == 1 or epoch % 10 == 0 or epoch == cfg.epochs):
            log(f"epoch {epoch}/{cfg.epochs}: train loss {result.train_loss[-1]:.4f}, held-out {result.val_loss[-1]:.4f}")
        if cfg.patience and since >= cfg.patience:
            if log is not None:
                log(f"early stop at epoch {epoch}: best held-out loss {best:.4f} at epoch {result.best_epoch}")
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    err = heldout_errors(model, heldout)
    result.model_error, result.baseline_error, result.by_field = err["model_error"], err["baseline_error"], err["by_field"]
    result.seconds = time.monotonic() - t0
    return result


# ------------------------------------------------------------------------------------------------------ the file
@dataclass
class Estimators:
    """What an estimator file holds: one frozen model per arm (`models["arm0"]`, `models["arm1"]`) and what they
    were fitted on."""

    models: dict[str, ForwardModel]
    env: str
    obs_dim: int
    act_dim: int
    layout: list[LayoutEntry]
    action_slices: list[tuple[int, int]]
    metadata: dict


def save_estimators(
    path: str | Path,
    models: dict[str, ForwardModel],
    env: str,
    obs_dim: int,
    act_dim: int,
    layout: Sequence,
    action_slices: Sequence,
    metadata: dict | None = None,
) -> Path:
    """Write the estimator file: a plain dict (tensors, lists, numbers, strings), loadable with weights_only=True."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    slices = [(s.start, s.stop) if isinstance(s, slice) else (int(s[0]), int(s[1])) for s in action_slices]
    state = {
        "format": FILE_FORMAT,
        "kind": "coop-rl synergy estimators",
        "env": env,
        "obs_dim": int(obs_dim),
        "act_dim": int(act_dim),
        "layout": [list(e) for e in layout_entries(layout)],
        "action_slices": [list(s) for s in slices],
        "models": {name: m.to_dict() for name, m in models.items()},
        "metadata": dict(metadata or {}),
    }
    tmp = temp_path(path)  # unique: two writers of one file never share a temporary one
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def load_estimators(path: str | Path, device: torch.device | str = "cpu") -> Estimators:
    """Read an estimator file written by `save_estimators` (weights_only=True); the models are frozen (eval mode,
    no gradients)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"synergy: no estimator file at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same error for the user
        raise ValueError(f"synergy: {path} is not an estimator file ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or state.get("format") != FILE_FORMAT or "models" not in state:
        raise ValueError(f"synergy: {path} is not an estimator file of format {FILE_FORMAT}")
    models = {}
    for name, d in state["models"].items():
        m = ForwardModel.from_dict(d).to(device)
        m.eval()
        m.requires_grad_(False)
        models[name] = m
    return Estimators(
        models,
        str(state["env"]),
        int(state["obs_dim"]),
        int(state["act_dim"]),
        [tuple(e) for e in state["layout"]],
        [tuple(s) for s in state["action_slices"]],
        dict(state.get("metadata", {})),
    )
