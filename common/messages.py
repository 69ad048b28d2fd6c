"""Every message that crosses the wire, and the Zenoh key expressions they travel on.

Messages are msgpack maps with a schema version ``v`` and a ``type``. Numpy arrays travel as raw bytes with dtype and
shape and are decoded without a copy (``np.frombuffer``). Decoding validates everything a receiver relies on (types,
dtypes, shapes that agree with each other, finite values, size limits) and raises `MessageError` with the reason, so a
server can reject and count a bad message instead of crashing or corrupting its state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
_ALLOWED_DTYPES = {"<f4", "<f8", "<i4", "<i8", "|u1", "|b1"}


class MessageError(ValueError):
    """A message failed to decode or validate."""


# ---------------------------------------------------------------------------------------------------------- keys
def _key(run_id: str, *parts: str) -> str:
    if not run_id or any(c in run_id for c in "/*$?#"):
        raise ValueError(f"run_id: {run_id!r} must be non-empty and free of / * $ ? #")
    return "/".join(("coop", run_id) + parts)


def key_episodes(run_id: str) -> str:
    """Actors put `Episodes` here; the replay server subscribes."""
    return _key(run_id, "episodes")


def key_sample(run_id: str) -> str:
    """The replay server's queryable: a `BatchRequest` gets a `Batches` reply."""
    return _key(run_id, "sample")


def key_weights(run_id: str) -> str:
    """The learner puts `Weights` here; actors subscribe."""
    return _key(run_id, "weights")


def key_stats(run_id: str, role: str, ident: str | int = "0") -> str:
    """Each component's periodic `Stats`."""
    return _key(run_id, "stats", role, str(ident))


def key_stats_all(run_id: str) -> str:
    return _key(run_id, "stats", "**")


def key_alive(run_id: str, role: str, ident: str | int = "0") -> str:
    """Liveliness token of one component."""
    return _key(run_id, "alive", role, str(ident))


def key_alive_all(run_id: str, role: str = "*") -> str:
    return _key(run_id, "alive", role, "*")


def key_control(run_id: str) -> str:
    """`Control` messages (stop) from the learner or the launcher to everyone."""
    return _key(run_id, "control")


# -------------------------------------------------------------------------------------------------------- arrays
def pack_array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(
    obj: Any, name: str, *, dtype: str | None = None, ndim: int | None = None, finite: bool = True
) -> np.ndarray:
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise MessageError(f"{name}: not an array record")
    dt, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if dt not in _ALLOWED_DTYPES:
        raise MessageError(f"{name}: dtype {dt!r} not allowed")
    if dtype is not None and dt != dtype:
        raise MessageError(f"{name}: dtype {dt} where {dtype} was expected")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise MessageError(f"{name}: bad shape {shape!r}")
    if ndim is not None and len(shape) != ndim:
        raise MessageError(f"{name}: {len(shape)} dims where {ndim} were expected")
    if not isinstance(data, bytes):
        raise MessageError(f"{name}: data is not bytes")
    expected = math.prod(shape) * np.dtype(dt).itemsize
    if expected != len(data):
        raise MessageError(f"{name}: {len(data)} bytes for shape {shape} of {dt} ({expected} expected)")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise MessageError(f"{name}: non-finite values")
    return arr


def _encode(type_: str, body: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "type": type_, **body}, use_bin_type=True)


def _decode(payload: bytes | bytearray | memoryview, type_: str, max_bytes: int) -> dict[str, Any]:
    if len(payload) > max_bytes:
        raise MessageError(f"message of {len(payload)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise MessageError(f"not msgpack: {type(e).__name__}: {e}") from None
    if not isinstance(obj, dict):
        raise MessageError("message is not a map")
    if obj.get("v") != SCHEMA_VERSION:
        raise MessageError(f"schema version {obj.get('v')!r}, this build speaks {SCHEMA_VERSION}")
    if obj.get("type") != type_:
        raise MessageError(f"message type {obj.get('type')!r} where {type_!r} was expected")
    return obj


def _req(obj: dict, name: str, kind: type | tuple[type, ...]) -> Any:
    if name not in obj:
        raise MessageError(f"{name}: missing")
    v = obj[name]
    if not isinstance(v, kind) or (isinstance(v, bool) and kind in (int, float, (int, float))):
        raise MessageError(f"{name}: expected {kind}, got {type(v).__name__}")
    return v


# ------------------------------------------------------------------------------------------------------ episodes
@dataclass
class Episodes:
    """A batch of `n` complete episodes of length `T` from one actor.

    obs [n, T+1, obs_dim], achieved_goal [n, T+1, goal_dim], desired_goal [n, T, goal_dim], actions [n, T, act_dim],
    success [n] (``info["is_success"]`` at the last step), ep_return [n] (sum of extrinsic rewards).
    """

    actor_id: int
    policy_version: int
    obs: np.ndarray
    achieved_goal: np.ndarray
    desired_goal: np.ndarray
    actions: np.ndarray
    success: np.ndarray
    ep_return: np.ndarray

    @property
    def n(self) -> int:
        return int(self.actions.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[1])

    def encode(self) -> bytes:
        return _encode(
            "episodes",
            {
                "actor_id": int(self.actor_id),
                "policy_version": int(self.policy_version),
                **{
                    k: pack_array(np.asarray(getattr(self, k), dtype=np.float32))
                    for k in ("obs", "achieved_goal", "desired_goal", "actions", "success", "ep_return")
                },
            },
        )

    @classmethod
    def decode(cls, payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Episodes:
        o = _decode(payload, "episodes", max_bytes)
        actor_id = _req(o, "actor_id", int)
        version = _req(o, "policy_version", int)
        arr = {
            k: unpack_array(o.get(k), k, dtype="<f4", ndim=nd)
            for k, nd in (
                ("obs", 3),
                ("achieved_goal", 3),
                ("desired_goal", 3),
                ("actions", 3),
                ("success", 1),
                ("ep_return", 1),
            )
        }
        n, t = arr["actions"].shape[:2]
        if n < 1 or t < 1:
            raise MessageError(f"actions: empty episodes (shape {arr['actions'].shape})")
        expect = {
            "obs": (n, t + 1),
            "achieved_goal": (n, t + 1),
            "desired_goal": (n, t),
            "success": (n,),
            "ep_return": (n,),
        }
        for k, lead in expect.items():
            if arr[k].shape[: len(lead)] != lead:
                raise MessageError(f"{k}: shape {arr[k].shape} does not match {n} episodes of {t} steps")
        if arr["achieved_goal"].shape[2] != arr["desired_goal"].shape[2]:
            raise MessageError("achieved_goal and desired_goal: goal dims differ")
        return cls(actor_id=actor_id, policy_version=version, **arr)


# -------------------------------------------------------------------------------------------------------- batches
@dataclass
class BatchRequest:
    batch_size: int
    n_batches: int

    def encode(self) -> bytes:
        return _encode("batch_request", {"batch_size": self.batch_size, "n_batches": self.n_batches})

    @classmethod
    def decode(cls, payload: bytes, max_batch: int = 65536, max_batches: int = 64) -> BatchRequest:
        o = _decode(payload, "batch_request", 4096)
        bs, nb = _req(o, "batch_size", int), _req(o, "n_batches", int)
        if not 1 <= bs <= max_batch:
            raise MessageError(f"batch_size: {bs} not in [1, {max_batch}]")
        if not 1 <= nb <= max_batches:
            raise MessageError(f"n_batches: {nb} not in [1, {max_batches}]")
        return cls(bs, nb)


BATCH_FIELDS = ("obs", "goal", "actions", "rewards", "next_obs")


@dataclass
class ReplayStatus:
    """The replay server's counters, sent with every batch and in its stats."""

    env_steps: int = 0
    episodes: int = 0
    size: int = 0
    samples: int = 0
    train_success: float = float("nan")
    rejected: int = 0
    insert_allowed: bool = True

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: Any) -> ReplayStatus:
        if not isinstance(d, dict):
            raise MessageError("status: not a map")
        try:
            return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})
        except TypeError as e:
            raise MessageError(f"status: {e}") from None


@dataclass
class Batches:
    """`n_batches` HER-relabelled batches stacked on a leading axis: obs [nb, B, obs_dim], rewards [nb, B], ..."""

    obs: np.ndarray
    goal: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    status: ReplayStatus = field(default_factory=ReplayStatus)

    def encode(self) -> bytes:
        body = {k: pack_array(np.asarray(getattr(self, k), dtype=np.float32)) for k in BATCH_FIELDS}
        return _encode("batches", {**body, "status": self.status.to_dict()})

    @classmethod
    def decode(cls, payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Batches:
        o = _decode(payload, "batches", max_bytes)
        arr = {k: unpack_array(o.get(k), k, dtype="<f4") for k in BATCH_FIELDS}
        lead = arr["rewards"].shape
        if len(lead) != 2:
            raise MessageError(f"rewards: shape {lead}, expected [n_batches, batch]")
        for k in BATCH_FIELDS:
            if arr[k].shape[:2] != lead or (k != "rewards" and arr[k].ndim != 3):
                raise MessageError(f"{k}: shape {arr[k].shape} does not match rewards {lead}")
        return cls(**arr, status=ReplayStatus.from_dict(o.get("status")))


# -------------------------------------------------------------------------------------------------------- weights
@dataclass
class Weights:
    """The actor network and normaliser statistics, enough to act without torch.

    layers: [(W [out, in], b [out]), ...] of the MLP (ReLU between, tanh at the end, scaled by max_action).
    """

    policy_version: int
    layers: list[tuple[np.ndarray, np.ndarray]]
    obs_mean: np.ndarray
    obs_std: np.ndarray
    goal_mean: np.ndarray
    goal_std: np.ndarray
    max_action: float = 1.0
    clip_obs: float = 200.0
    clip_range: float = 5.0

    def encode(self) -> bytes:
        return _encode(
            "weights",
            {
                "policy_version": int(self.policy_version),
                "layers": [[pack_array(np.asarray(w, np.float32)), pack_array(np.asarray(b, np.float32))] for w, b in self.layers],
                **{
                    k: pack_array(np.asarray(getattr(self, k), np.float32))
                    for k in ("obs_mean", "obs_std", "goal_mean", "goal_std")
                },
                "max_action": float(self.max_action),
                "clip_obs": float(self.clip_obs),
                "clip_range": float(self.clip_range),
            },
        )

    @classmethod
    def decode(cls, payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Weights:
        o = _decode(payload, "weights", max_bytes)
        raw_layers = _req(o, "layers", list)
        if not raw_layers:
            raise MessageError("layers: empty")
        layers = []
        prev_out = None
        for i, pair in enumerate(raw_layers):
            if not isinstance(pair, list) or len(pair) != 2:
                raise MessageError(f"layers[{i}]: expected [W, b]")
            w = unpack_array(pair[0], f"layers[{i}].W", dtype="<f4", ndim=2)
            b = unpack_array(pair[1], f"layers[{i}].b", dtype="<f4", ndim=1)
            if b.shape[0] != w.shape[0] or (prev_out is not None and w.shape[1] != prev_out):
                raise MessageError(f"layers[{i}]: shapes {w.shape}, {b.shape} do not chain")
            prev_out = w.shape[0]
            layers.append((w, b))
        stats = {k: unpack_array(o.get(k), k, dtype="<f4", ndim=1) for k in ("obs_mean", "obs_std", "goal_mean", "goal_std")}
        if stats["obs_mean"].shape != stats["obs_std"].shape or stats["goal_mean"].shape != stats["goal_std"].shape:
            raise MessageError("normaliser: mean and std shapes differ")
        if layers[0][0].shape[1] != stats["obs_mean"].shape[0] + stats["goal_mean"].shape[0]:
            raise MessageError("layers[0]: input size does not match obs_dim + goal_dim")
        return cls(
            policy_version=_req(o, "policy_version", int),
            layers=layers,
            **stats,
            max_action=float(_req(o, "max_action", (int, float))),
            clip_obs=float(_req(o, "clip_obs", (int, float))),
            clip_range=float(_req(o, "clip_range", (int, float))),
        )


# ---------------------------------------------------------------------------------------------------- stats, control
@dataclass
class Stats:
    """Periodic numbers from one component (role 'actor' | 'replay' | 'learner'), for status views and metrics."""

    role: str
    ident: str
    values: dict[str, float | int | str | bool | None]

    def encode(self) -> bytes:
        return _encode("stats", {"role": self.role, "ident": self.ident, "values": self.values})

    @classmethod
    def decode(cls, payload: bytes) -> Stats:
        o = _decode(payload, "stats", 1 << 20)
        values = _req(o, "values", dict)
        if not all(isinstance(k, str) for k in values):
            raise MessageError("values: keys must be strings")
        return cls(role=_req(o, "role", str), ident=_req(o, "ident", str), values=values)


@dataclass
class Control:
    """'stop': every component finishes what it is doing and exits."""

    command: str
    reason: str = ""

    def encode(self) -> bytes:
        return _encode("control", {"command": self.command, "reason": self.reason})

    @classmethod
    def decode(cls, payload: bytes) -> Control:
        o = _decode(payload, "control", 4096)
        cmd = _req(o, "command", str)
        if cmd not in ("stop",):
            raise MessageError(f"command: unknown {cmd!r}")
        return cls(cmd, str(o.get("reason", "")))
