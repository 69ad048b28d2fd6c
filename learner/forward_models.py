"""Forward models of the object for the synergy reward: the model, its fitting, its held-out error, its file.

A forward model predicts the object's next state from the current observation and (part of) the action:

    x        = clip(([s[obs_index], a[act_index]] - in_mean) / in_std, -5, 5)
    s'_obj   = s[target_index] + delta_mean + delta_std * MLP(x)          (MLP: 4 hidden layers of 64, ReLU)
    L        = mean((MLP(x) - (s'[target_index] - s[target_index] - delta_mean) / delta_std)^2)

i.e. an L2 loss on the normalised *change* of the object state. Fitted models scale the change by its root mean
square and do not centre it (delta_mean = 0), and their output layer starts at zero: an untrained model is the
no-change predictor, and a zero output always means "the object stays where it is". The normaliser statistics (`in_mean`, `in_std`,
`delta_mean`, `delta_std`) and the index layout (`obs_index`, `act_index`, `target_index`) are buffers of the
module, so they travel with its state dict, its device and its file.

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

    def to_dict(self) -> dict:
        return {
            "obs_index": list(self.obs_index),
            "act_index": list(self.act_index),
            "target_index": list(self.target_index),
            "obs_fields": list(self.obs_fields),
            "target_fields": [[n, s] for n, s in self.target_fields],
        }

    @classmethod
    def from_dict(cls, d: dict) -> ModelLayout:
        return cls(
            tuple(int(i) for i in d["obs_index"]),
            tuple(int(i) for i in d["act_index"]),
            tuple(int(i) for i in d["target_index"]),
            tuple(str(n) for n in d.get("obs_fields", ())),
            tuple((str(n), int(s)) for n, s in d.get("target_fields", ())),
        )


def model_layout(
    layout: Sequence,
    action_slices: Sequence,
    arms: Sequence[int],
    object_fields: Sequence[str] = OBJECT_FIELDS,
    object_context: Sequence[str] = OBJECT_CONTEXT,
    arm_fields: Sequence[str] = ARM_FIELDS,
) -> ModelLayout:
    """The layout of a model of `arms` (one arm: f_A or f_B; all arms: f_joint): the object state, its context, each
    arm's `arm_fields` and each arm's action slice (`action_slices[i]`: a slice or a (start, stop) pair)."""
    obs_fields = [*object_fields, *object_context, *(f"arm{i}/{f}" for i in arms for f in arm_fields)]
    act_index: list[int] = []
    for i in arms:
        if not 0 <= i < len(action_slices):
            raise ValueError(f"arms: arm {i} out of range ({len(action_slices)} action slices)")
        sl = action_slices[i]
        start, stop = (sl.start, sl.stop) if isinstance(sl, slice) else sl
        act_index.extend(range(int(start), int(stop)))
    sizes = {name: stop - start for name, start, stop in layout_entries(layout)}
    return ModelLayout(
        tuple(field_indices(layout, obs_fields)),
        tuple(act_index),
        tuple(field_indices(layout, object_fields)),
        tuple(obs_fields),
        tuple((name, sizes[name]) for name in object_fields),
    )


# ------------------------------------------------------------------------------------------------------ the model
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

    def normalised_output(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """MLP(x): the predicted change of the object state, normalised."""
        x = torch.clamp((self.raw_inputs(obs, actions) - self.in_mean) / self.in_std, -INPUT_CLIP, INPUT_CLIP)
        return self.net(x)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The predicted next object state [..., len(target_index)], in the observation's units."""
        out = self.normalised_output(obs, actions)
        return obs[..., self.target_index] + self.delta_mean + self.delta_std * out

    def loss(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """L2 loss on the normalised change of the object state."""
        target = (self.delta(obs, next_obs) - self.delta_mean) / self.delta_std
        return torch.mean(torch.square(self.normalised_output(obs, actions) - target))

    @torch.no_grad()
    def set_normalizers(self, in_mean, in_std, delta_mean, delta_std) -> None:
        for name, v in (("in_mean", in_mean), ("in_std", in_std), ("delta_mean", delta_mean), ("delta_std", delta_std)):
            buf = getattr(self, name)
            buf.copy_(torch.as_tensor(np.asarray(v), dtype=buf.dtype).reshape(buf.shape))

    @torch.no_grad()
    def fit_normalizers(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Input mean and std, and the changes' root mean square, from a data set (floors IN_EPS and DELTA_EPS).
        Changes are scaled, not centred (delta_mean = 0): a zero output is "no change", the prediction of an object
        at rest (most of the steps of single-arm data), not the data set's average drift."""
        x, d = self.raw_inputs(obs, actions).double(), self.delta(obs, next_obs).double()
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

    def validate(self) -> None:
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"lr: must be > 0, got {self.lr}")
        if self.patience < 0:
            raise ValueError(f"patience: must be >= 0, got {self.patience}")


@dataclass
class FitResult:
    model_error: float  # held-out mean L2 error of the predicted next object state
    baseline_error: float  # the same for the no-change predictor
    epochs: int  # epochs run
    best_epoch: int  # epoch of the lowest held-out loss (the weights kept when early stopping is on)
    train_loss: list[float] = field(default_factory=list)  # per epoch (normalised units)
    val_loss: list[float] = field(default_factory=list)
    by_field: dict = field(default_factory=dict)
    seconds: float = 0.0


@torch.no_grad()
def _mean_loss(model: ForwardModel, data: Transitions, batch: int = 4096) -> float:
    total = 0.0
    for i in range(0, len(data), batch):
        part = data.subset(slice(i, i + batch))
        total += float(model.loss(part.obs, part.actions, part.next_obs)) * len(part)
    return total / max(1, len(data))


def fit_forward_model(
    model: ForwardModel,
    train: Transitions,
    heldout: Transitions,
    cfg: FitConfig | None = None,
    log: Callable[[str], None] | None = None,
) -> FitResult:
    """Fit the normalisers on `train`, zero the output layer (start from the no-change predictor), then Adam on
    shuffled minibatches for `cfg.epochs` epochs; each epoch's
    held-out loss is logged, and with `cfg.patience` > 0 training stops after that many epochs without improvement
    and keeps the best epoch's weights (the held-out split then also chose the epoch). Returns the held-out errors."""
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
    best, best_state, since = math.inf, None, 0
    for epoch in range(1, cfg.epochs + 1):
        perm = torch.randperm(len(train), generator=gen)
        total = 0.0
        for i in range(0, len(train), cfg.batch_size):
            part = train.subset(perm[i : i + cfg.batch_size])
            loss = model.loss(part.obs, part.actions, part.next_obs)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(part)
        result.train_loss.append(total / len(train))
        result.val_loss.append(_mean_loss(model, heldout))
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
    tmp = path.with_name(path.name + ".tmp")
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
