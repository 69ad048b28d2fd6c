"""Every message that crosses the wire, and the Zenoh key expressions they travel on.

Messages are msgpack maps with a schema version ``v`` and a ``type``. Numpy arrays travel as raw bytes with dtype and
shape and are decoded without a copy (``np.frombuffer``). Decoding validates everything a receiver relies on (types,
dtypes, shapes that agree with each other, finite values, size limits) and raises `MessageError` with the reason, so a
server can reject and count a bad message instead of crashing or corrupting its state. Decoders raise nothing but
`MessageError`: whatever numpy, msgpack or Python raise on input the checks did not foresee is wrapped into one (reason
``unexpected``), so a receiver needs one ``except`` clause. Each error carries a short stable `reason` code
(``actions.range``, ``obs.shape``, ``msgpack``, ...) by which receivers count rejections.

Checks here are the ones that hold for every run (structure, types, finiteness, sizes, sane counters); checks against
one run's environment and configuration (dimensions, horizon, action bounds, magnitudes) live in `common.validation`.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import msgpack
import numpy as np

from common.policy_lag import LagSummary

SCHEMA_VERSION = 1
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
_ALLOWED_DTYPES = {"<f4", "<f8", "<i4", "<i8", "|u1", "|b1"}
MAX_NDIM = 4  # our arrays have at most 3 dims
MAX_ELEMENTS = 1 << 40  # product of an array's non-zero dims: numpy cannot build much bigger shapes even when empty
MAX_POLICY_VERSION = 2**31 - 1  # 20 broadcasts a second for 3 years; anything above is no learner's counter
MAX_ACTOR_ID = 2**16 - 1
MAX_SENDER = 2**63 - 1  # an actor process's sender nonce (`new_sender_nonce`): 63 random bits, fresh at each start
MAX_SEQ = 2**63 - 1
MAX_ENV_STEPS = 2**53  # a run's env steps (the schedule's phases follow them): far above any run, exact in a float
MAX_INCARNATION = 2**63 - 1  # a learner incarnation id (`new_incarnation`): 42 bits of milliseconds, 21 random bits
INCARNATION_RANDOM_BITS = 21
MAX_ABS_WEIGHT = 1e4  # a trained actor's weights are O(1); 1e4 keeps a 3-layer forward pass far from float32 overflow
MAX_STATS_VALUES = 256
MAX_TEXT = 1024  # longest string in stats values, names and control reasons


class MessageError(ValueError):
    """A message failed to decode or validate. `reason` is a short stable code (``obs.shape``, ``actions.range``,
    ``msgpack``, ...) for counting rejections by reason; the text says what was wrong, naming the field."""

    def __init__(self, message: str, reason: str = "malformed") -> None:
        super().__init__(message)
        self.reason = reason


def _fail(name: str, kind: str, text: str) -> MessageError:
    """A MessageError for field `name` (its reason: the top-level field name and the kind of failure)."""
    top = name.split("[", 1)[0].split(".", 1)[0]
    return MessageError(f"{name}: {text}", reason=f"{top}.{kind}")


_F = TypeVar("_F", bound=Callable[..., Any])


def _only_message_errors(type_: str) -> Callable[[_F], _F]:
    """Decorate a decoder so that nothing but MessageError leaves it."""

    def wrap(fn: _F) -> _F:
        @functools.wraps(fn)
        def inner(*args: Any, **kwargs: Any) -> Any:
            try:
                return fn(*args, **kwargs)
            except MessageError:
                raise
            except Exception as e:  # noqa: BLE001 - numpy / msgpack / Python on input no check foresaw
                raise MessageError(f"{type_}: {type(e).__name__}: {e}", reason="unexpected") from None

        return inner  # type: ignore[return-value]

    return wrap


# ---------------------------------------------------------------------------------------------------------- keys
def _key(run_id: str, *parts: str) -> str:
    if not run_id or any(c in run_id for c in "/*$?#"):
        raise ValueError(f"run_id: {run_id!r} must be non-empty and free of / * $ ? #")
    return "/".join(("coop", run_id) + parts)


def key_episodes(run_id: str, actor_id: int | str) -> str:
    """Actor `actor_id` puts its `Episodes` here (a key of its own, which the hub's access control can bind to that
    actor's credentials: `common.trust`); the replay server subscribes to `key_episodes_all`."""
    return _key(run_id, "episodes", str(actor_id))


def key_episodes_all(run_id: str) -> str:
    """Every actor's episodes key; the replay server checks that each message's actor id is its key's
    (`common.validation.actor_ident`)."""
    return _key(run_id, "episodes", "*")


def key_sample(run_id: str) -> str:
    """The replay server's queryable: a `BatchRequest` gets a `Batches` reply."""
    return _key(run_id, "sample")


def key_weights(run_id: str) -> str:
    """The learner puts `Weights` here; actors subscribe."""
    return _key(run_id, "weights")


def key_weights_latest(run_id: str) -> str:
    """The learner's queryable: a query (no payload) gets the newest `Weights` the learner published, so an actor that
    joins between two broadcasts acts with current weights at once."""
    return _key(run_id, "weights", "latest")


def key_ack(run_id: str, actor_id: int | str) -> str:
    """The replay server puts `Ack` here for the episodes of actor `actor_id`; that actor subscribes."""
    return _key(run_id, "ack", str(actor_id))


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


def key_claim(run_id: str, actor_id: int, claimant: str) -> str:
    """Liveliness token of one claim on a derived actor id (`actors.identity.claim_actor_id`): the id and who claims
    it, so every claimant of an id sees the others."""
    return _key(run_id, "claim", "actor", str(actor_id), claimant)


def key_claims(run_id: str, actor_id: int) -> str:
    """Every claim on actor id `actor_id`."""
    return _key(run_id, "claim", "actor", str(actor_id), "*")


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
        raise _fail(name, "malformed", "not an array record")
    dt, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dt, str) or dt not in _ALLOWED_DTYPES:
        raise _fail(name, "dtype", f"dtype {dt!r} not allowed")
    if dtype is not None and dt != dtype:
        raise _fail(name, "dtype", f"dtype {dt} where {dtype} was expected")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise _fail(name, "shape", f"bad shape {shape!r}")
    if len(shape) > MAX_NDIM or math.prod(max(1, s) for s in shape) > MAX_ELEMENTS:
        raise _fail(name, "shape", f"shape {shape} too large")
    if ndim is not None and len(shape) != ndim:
        raise _fail(name, "shape", f"{len(shape)} dims where {ndim} were expected")
    if not isinstance(data, bytes):
        raise _fail(name, "malformed", "data is not bytes")
    expected = math.prod(shape) * np.dtype(dt).itemsize
    if expected != len(data):
        raise _fail(name, "shape", f"{len(data)} bytes for shape {shape} of {dt} ({expected} expected)")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise _fail(name, "non_finite", "non-finite values")
    return arr


def _encode(type_: str, body: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "type": type_, **body}, use_bin_type=True)


def _decode(payload: bytes | bytearray | memoryview, type_: str, max_bytes: int) -> dict[str, Any]:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload of type {type(payload).__name__}, not bytes", reason="malformed")
    if len(payload) > max_bytes:
        raise MessageError(f"message of {len(payload)} bytes exceeds the limit of {max_bytes}", reason="too_large")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # noqa: BLE001 - msgpack raises several unrelated types on garbage
        raise MessageError(f"not msgpack: {type(e).__name__}: {e}", reason="msgpack") from None
    if not isinstance(obj, dict):
        raise MessageError("message is not a map", reason="malformed")
    v = obj.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:
        raise MessageError(f"schema version {v!r}, this build speaks {SCHEMA_VERSION}", reason="schema_version")
    if obj.get("type") != type_:
        raise MessageError(f"message type {obj.get('type')!r} where {type_!r} was expected", reason="message_type")
    return obj


def _req(obj: dict, name: str, kind: type | tuple[type, ...]) -> Any:
    """obj[name], which must be of `kind` (bools are not numbers here)."""
    if name not in obj:
        raise _fail(name, "missing", "missing")
    v = obj[name]
    numeric = kind in (int, float, (int, float))
    if not isinstance(v, kind) or (isinstance(v, bool) and numeric):
        raise _fail(name, "type", f"expected {kind}, got {type(v).__name__}")
    return v


def _int_in(obj: dict, name: str, lo: int, hi: int) -> int:
    v = _req(obj, name, int)
    if not lo <= v <= hi:
        raise _fail(name, "range", f"{v} not in [{lo}, {hi}]")
    return v


def _positive_finite(obj: dict, name: str) -> float:
    v = float(_req(obj, name, (int, float)))
    if not (math.isfinite(v) and v > 0):
        raise _fail(name, "range", f"{v} must be finite and > 0")
    return v


def _text(obj: dict, name: str, limit: int = MAX_TEXT) -> str:
    v = _req(obj, name, str)
    if len(v) > limit:
        raise _fail(name, "range", f"{len(v)} characters (at most {limit})")
    return v


# ------------------------------------------------------------------------------------------------------ episodes
def new_sender_nonce() -> int:
    """An actor process's sender nonce: 63 random bits, drawn at each start, so a restarted actor with the same id is
    a new sender to the replay server's deduplication (never 0: 0 means "no sender")."""
    return secrets.randbits(63) or 1


@dataclass
class Episodes:
    """A batch of `n` complete episodes of length `T` from one actor.

    obs [n, T+1, obs_dim], achieved_goal [n, T+1, goal_dim], desired_goal [n, T, goal_dim], actions [n, T, act_dim],
    success [n] (``info["is_success"]`` at the last step), ep_return [n] (sum of extrinsic rewards).

    sender, seq: acknowledged delivery (docs/design.md, "Delivery of episodes"): the actor process's nonce
    (`new_sender_nonce`) and the message's number among that sender's puts (1, 2, 3, ...). seq 0 (sender 0) is "not
    acknowledged": inserted as it comes, never deduplicated.
    resend_from: the oldest seq the sender may still resend (its oldest unacknowledged message, or this one): the
    seqs below it that never arrived were given up, and the replay server stops waiting for them (0: not said).
    """

    actor_id: int
    policy_version: int
    obs: np.ndarray
    achieved_goal: np.ndarray
    desired_goal: np.ndarray
    actions: np.ndarray
    success: np.ndarray
    ep_return: np.ndarray
    sender: int = 0
    seq: int = 0
    resend_from: int = 0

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
                "sender": int(self.sender),
                "seq": int(self.seq),
                **({"resend_from": int(self.resend_from)} if self.resend_from else {}),
                **{
                    k: pack_array(np.asarray(getattr(self, k), dtype=np.float32))
                    for k in ("obs", "achieved_goal", "desired_goal", "actions", "success", "ep_return")
                },
            },
        )

    @classmethod
    @_only_message_errors("episodes")
    def decode(cls, payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Episodes:
        o = _decode(payload, "episodes", max_bytes)
        actor_id = _int_in(o, "actor_id", 0, MAX_ACTOR_ID)
        version = _int_in(o, "policy_version", 0, MAX_POLICY_VERSION)
        sender = _int_in(o, "sender", 0, MAX_SENDER)
        seq = _int_in(o, "seq", 0, MAX_SEQ)
        if seq and not sender:
            raise _fail("sender", "range", f"0 with seq {seq}: a numbered message needs its sender's nonce")
        resend_from = _int_in(o, "resend_from", 0, MAX_SEQ) if "resend_from" in o else 0
        if resend_from > seq:
            raise _fail("resend_from", "range", f"{resend_from} past the message's own seq {seq}")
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
            raise _fail("actions", "shape", f"empty episodes (shape {arr['actions'].shape})")
        expect = {
            "obs": (n, t + 1),
            "achieved_goal": (n, t + 1),
            "desired_goal": (n, t),
            "success": (n,),
            "ep_return": (n,),
        }
        for k, lead in expect.items():
            if arr[k].shape[: len(lead)] != lead:
                raise _fail(k, "shape", f"shape {arr[k].shape} does not match {n} episodes of {t} steps")
        if arr["achieved_goal"].shape[2] != arr["desired_goal"].shape[2]:
            raise _fail("desired_goal", "shape", "achieved_goal and desired_goal: goal dims differ")
        return cls(actor_id=actor_id, policy_version=version, **arr, sender=sender, seq=seq, resend_from=resend_from)


@dataclass
class Ack:
    """The replay server's acknowledgement to actor `actor_id`: of sender `sender`'s messages, every one numbered up
    to `seq` (the highest *contiguous* seq it stored or found a duplicate; 0: not even the first) has been received,
    and so has message `got` (the one this ack answers; 0: not said); the actor forgets them. A `got` past seq + 1
    says the ones between are missing: the actor resends them. A rejected message is not acknowledged."""

    actor_id: int
    sender: int
    seq: int
    got: int = 0

    def encode(self) -> bytes:
        body = {"actor_id": int(self.actor_id), "sender": int(self.sender), "seq": int(self.seq)}
        if self.got:
            body["got"] = int(self.got)
        return _encode("ack", body)

    @classmethod
    @_only_message_errors("ack")
    def decode(cls, payload: bytes) -> Ack:
        o = _decode(payload, "ack", 4096)
        got = _int_in(o, "got", 0, MAX_SEQ) if "got" in o else 0
        return cls(_int_in(o, "actor_id", 0, MAX_ACTOR_ID), _int_in(o, "sender", 1, MAX_SENDER),
                   _int_in(o, "seq", 0, MAX_SEQ), got)


# -------------------------------------------------------------------------------------------------------- batches
MAX_NORM_ROWS = 65536  # normaliser rows one reply may carry (a request asking more is refused)
MAX_N_STEP = 16  # the longest n-step return a request may ask for


@dataclass
class BatchRequest:
    batch_size: int
    n_batches: int
    # Up to this many of the normaliser rows of newly inserted episodes (`Batches.norm_obs`) with the reply; 0 (the
    # default, and absent on the wire): none. Asked by a learner whose normaliser follows new episodes.
    norm_rows: int = 0
    # n-step returns (`replay_server.her`): n_step > 1 asks for rewards summed over up to n_step steps, discounted by
    # gamma, and their `Batches.discounts`; 1 (the default, and absent on the wire): one-step transitions.
    n_step: int = 1
    gamma: float = 0.0

    def encode(self) -> bytes:
        body: dict[str, Any] = {"batch_size": self.batch_size, "n_batches": self.n_batches}
        if self.norm_rows:
            body["norm_rows"] = self.norm_rows
        if self.n_step > 1:
            body["n_step"], body["gamma"] = self.n_step, float(self.gamma)
        return _encode("batch_request", body)

    @classmethod
    @_only_message_errors("batch_request")
    def decode(cls, payload: bytes, max_batch: int = 65536, max_batches: int = 64) -> BatchRequest:
        """`max_batch` and `max_batches` are the run's limits (the replay server passes its config's)."""
        o = _decode(payload, "batch_request", 4096)
        norm_rows = _int_in(o, "norm_rows", 0, MAX_NORM_ROWS) if "norm_rows" in o else 0
        n_step, gamma = (_int_in(o, "n_step", 1, MAX_N_STEP), 0.0) if "n_step" in o else (1, 0.0)
        if n_step > 1:
            gamma = float(_req(o, "gamma", (int, float)))
            if not 0.0 < gamma < 1.0:
                raise _fail("gamma", "range", f"{gamma} not in (0, 1)")
        return cls(_int_in(o, "batch_size", 1, max_batch), _int_in(o, "n_batches", 1, max_batches), norm_rows,
                   n_step, gamma)


BATCH_FIELDS = ("obs", "goal", "actions", "rewards", "next_obs")
NORM_FIELDS = ("norm_obs", "norm_goal")  # Batches' optional normaliser rows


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
    # The policy lags of the episodes inserted since the previous batch reply (`common.policy_lag`): a window that
    # each reply carries once (a reply's batches share it; the learner folds it once); all 0 outside replies.
    lag_count: int = 0
    lag_sum: int = 0
    lag_min: int = 0
    lag_max: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def lag(self) -> LagSummary:
        """The reply's policy-lag window."""
        if self.lag_count <= 0:
            return LagSummary()
        return LagSummary(self.lag_count, self.lag_sum, self.lag_min, self.lag_max)

    def with_lag(self, window: LagSummary) -> ReplayStatus:
        """A copy carrying `window` (empty: all lag fields 0)."""
        return dataclasses.replace(
            self, lag_count=window.count, lag_sum=window.total, lag_min=window.min or 0, lag_max=window.max or 0
        )

    @classmethod
    def from_dict(cls, d: Any) -> ReplayStatus:
        """Fields present are type-checked (counters: ints >= 0; train_success: a number; insert_allowed: a real bool;
        a lag window's sum within count x [min, max]); fields absent keep their defaults; unknown keys are ignored
        (newer senders may add some)."""
        if not isinstance(d, dict):
            raise MessageError("status: not a map", reason="status.malformed")
        out: dict[str, Any] = {}
        for k in cls.__dataclass_fields__:
            if k not in d:
                continue
            v = d[k]
            if k == "insert_allowed":
                if type(v) is not bool:
                    raise MessageError(f"status.{k}: {v!r} is not a bool", reason="status.type")
            elif k == "train_success":
                if type(v) not in (int, float):
                    raise MessageError(f"status.{k}: {v!r} is not a number", reason="status.type")
                v = float(v)
            elif type(v) is not int or v < 0:
                raise MessageError(f"status.{k}: {v!r} is not a count", reason="status.type")
            out[k] = v
        status = cls(**out)
        n, lo, hi = status.lag_count, status.lag_min, status.lag_max
        if n and not (lo <= hi and lo * n <= status.lag_sum <= hi * n):
            raise MessageError(
                f"status.lag_sum: {status.lag_sum} over {n} episodes does not fit min {lo} / max {hi}", reason="status.range"
            )
        return status


@dataclass
class Batches:
    """`n_batches` HER-relabelled batches stacked on a leading axis: obs [nb, B, obs_dim], rewards [nb, B], ..."""

    obs: np.ndarray
    goal: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    status: ReplayStatus = field(default_factory=ReplayStatus)
    # Normaliser rows (asked with BatchRequest.norm_rows): obs [n, obs_dim] and HER-relabelled goal [n, goal_dim] of
    # transitions drawn from the episodes inserted since the previous reply that carried some; None: not asked.
    norm_obs: np.ndarray | None = None
    norm_goal: np.ndarray | None = None
    # n-step returns (asked with BatchRequest.n_step > 1): the discount of each row's Q(next_obs), gamma^n' with n' the
    # steps its reward sums (fewer near an episode's end); [nb, B] like rewards. None: one-step (discount gamma).
    discounts: np.ndarray | None = None

    def encode(self) -> bytes:
        body = {k: pack_array(np.asarray(getattr(self, k), dtype=np.float32)) for k in BATCH_FIELDS}
        if self.norm_obs is not None:
            for k in NORM_FIELDS:
                body[k] = pack_array(np.asarray(getattr(self, k), dtype=np.float32))
        if self.discounts is not None:
            body["discounts"] = pack_array(np.asarray(self.discounts, dtype=np.float32))
        return _encode("batches", {**body, "status": self.status.to_dict()})

    @classmethod
    @_only_message_errors("batches")
    def decode(cls, payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Batches:
        o = _decode(payload, "batches", max_bytes)
        arr = {k: unpack_array(o.get(k), k, dtype="<f4") for k in BATCH_FIELDS}
        lead = arr["rewards"].shape
        if len(lead) != 2:
            raise _fail("rewards", "shape", f"shape {lead}, expected [n_batches, batch]")
        for k in BATCH_FIELDS:
            if arr[k].shape[:2] != lead or (k != "rewards" and arr[k].ndim != 3):
                raise _fail(k, "shape", f"shape {arr[k].shape} does not match rewards {lead}")
        if arr["obs"].shape[2] != arr["next_obs"].shape[2]:
            raise _fail("next_obs", "shape", f"shape {arr['next_obs'].shape} does not match obs {arr['obs'].shape}")
        if ("norm_obs" in o) != ("norm_goal" in o):
            raise _fail("norm_obs", "missing", "norm_obs and norm_goal come together")
        if "norm_obs" in o:
            for k, like in zip(NORM_FIELDS, ("obs", "goal"), strict=True):
                arr[k] = unpack_array(o.get(k), k, dtype="<f4")
                if arr[k].ndim != 2 or arr[k].shape[1] != arr[like].shape[2]:
                    raise _fail(k, "shape", f"shape {arr[k].shape}, expected [rows, {arr[like].shape[2]}]")
            if arr["norm_obs"].shape[0] != arr["norm_goal"].shape[0]:
                raise _fail("norm_goal", "shape", f"{arr['norm_goal'].shape[0]} rows, norm_obs has {arr['norm_obs'].shape[0]}")
        if "discounts" in o:
            arr["discounts"] = unpack_array(o.get("discounts"), "discounts", dtype="<f4")
            if arr["discounts"].shape != lead:
                raise _fail("discounts", "shape", f"shape {arr['discounts'].shape} does not match rewards {lead}")
        return cls(**arr, status=ReplayStatus.from_dict(o.get("status")))


# -------------------------------------------------------------------------------------------------------- weights
def new_incarnation(previous: int = 0, now_s: float | None = None, rand: int | None = None) -> int:
    """A learner incarnation id, made at each start (or resume) of a learner: the start time in Unix milliseconds in
    the high bits, `INCARNATION_RANDOM_BITS` random bits below (two learners started in the same millisecond still
    differ), and above `previous` (the incarnation of the checkpoint resumed from, so a clock that stepped back does
    not make a resumed learner older than its predecessor). Ids order by start time: actors follow the newest."""
    now_s = time.time() if now_s is None else now_s
    rand = secrets.randbits(INCARNATION_RANDOM_BITS) if rand is None else rand
    stamped = (max(0, int(now_s * 1000)) << INCARNATION_RANDOM_BITS) | (rand & ((1 << INCARNATION_RANDOM_BITS) - 1))
    return min(MAX_INCARNATION, max(stamped, previous + 1))


def incarnation_started_s(incarnation: int) -> float:
    """The Unix time (seconds) an incarnation id of `new_incarnation` says its learner started."""
    return (incarnation >> INCARNATION_RANDOM_BITS) / 1000.0


@dataclass
class Weights:
    """The actor network and normaliser statistics, enough to act without torch.

    layers: [(W [out, in], b [out]), ...] of the MLP (ReLU between, tanh at the end, scaled by max_action).
    incarnation: the publishing learner's incarnation id (`new_incarnation`; 0: none, e.g. weights read from a
    checkpoint); policy_version counts within it. Receivers order weights by `order`: (incarnation, policy_version).
    env_steps: the run's env steps when the weights were published (what actors follow a `--schedule` by; 0 in
    weights read from a checkpoint and in those of senders that do not set it).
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
    incarnation: int = 0
    env_steps: int = 0

    @property
    def order(self) -> tuple[int, int]:
        """What receivers follow: the newest incarnation and, within it, the highest version."""
        return (self.incarnation, self.policy_version)

    def encode(self) -> bytes:
        return _encode(
            "weights",
            {
                "incarnation": int(self.incarnation),
                "policy_version": int(self.policy_version),
                "layers": [[pack_array(np.asarray(w, np.float32)), pack_array(np.asarray(b, np.float32))] for w, b in self.layers],
                **{
                    k: pack_array(np.asarray(getattr(self, k), np.float32))
                    for k in ("obs_mean", "obs_std", "goal_mean", "goal_std")
                },
                "max_action": float(self.max_action),
                "clip_obs": float(self.clip_obs),
                "clip_range": float(self.clip_range),
                "env_steps": int(self.env_steps),
            },
        )

    @staticmethod
    @_only_message_errors("weights")
    def peek_version(payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> int:
        """The policy_version of a weights message, read from its header without decoding the layers (what a
        receiver that only follows the learner's version needs: the replay server). Checks the size limit, the
        schema version, the type and the version's range, as `decode` does; the layers are neither read nor
        checked."""
        return Weights.peek_order(payload, max_bytes)[1]

    @staticmethod
    @_only_message_errors("weights")
    def peek_order(payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[int, int]:
        """(incarnation, policy_version) of a weights message, read from its header as `peek_version` does (a
        message without an incarnation field has incarnation 0)."""
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise MessageError(f"payload of type {type(payload).__name__}, not bytes", reason="malformed")
        if len(payload) > max_bytes:
            raise MessageError(f"message of {len(payload)} bytes exceeds the limit of {max_bytes}", reason="too_large")
        try:
            unpacker = msgpack.Unpacker(io.BytesIO(payload), raw=False, strict_map_key=True, read_size=256)
            entries = unpacker.read_map_header()
            head: dict[str, Any] = {}
            for _ in range(min(entries, 64)):  # encode() puts v, type, incarnation and policy_version first
                key = unpacker.unpack()
                if key in ("v", "type", "incarnation", "policy_version"):
                    head[key] = unpacker.unpack()
                    if len(head) == 4:
                        break
                else:
                    unpacker.skip()
        except Exception as e:  # noqa: BLE001 - msgpack raises several unrelated types on garbage
            raise MessageError(f"not msgpack: {type(e).__name__}: {e}", reason="msgpack") from None
        v = head.get("v")
        if type(v) is not int or v != SCHEMA_VERSION:
            raise MessageError(f"schema version {v!r}, this build speaks {SCHEMA_VERSION}", reason="schema_version")
        if head.get("type") != "weights":
            raise MessageError(f"message type {head.get('type')!r} where 'weights' was expected", reason="message_type")
        incarnation = _int_in(head, "incarnation", 0, MAX_INCARNATION) if "incarnation" in head else 0
        return incarnation, _int_in(head, "policy_version", 1, MAX_POLICY_VERSION)

    @classmethod
    @_only_message_errors("weights")
    def decode(cls, payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Weights:
        """Besides structure: incarnation in [0, MAX_INCARNATION], policy_version in [1, MAX_POLICY_VERSION], env_steps
        in [0, MAX_ENV_STEPS], layer
        values within +-MAX_ABS_WEIGHT, normaliser std > 0, max_action / clip_obs / clip_range finite and > 0 (all
        finite)."""
        o = _decode(payload, "weights", max_bytes)
        incarnation = _int_in(o, "incarnation", 0, MAX_INCARNATION)
        version = _int_in(o, "policy_version", 1, MAX_POLICY_VERSION)
        env_steps = _int_in(o, "env_steps", 0, MAX_ENV_STEPS)
        raw_layers = _req(o, "layers", list)
        if not raw_layers:
            raise _fail("layers", "shape", "empty")
        if len(raw_layers) > 64:
            raise _fail("layers", "shape", f"{len(raw_layers)} layers (at most 64)")
        layers = []
        prev_out = None
        for i, pair in enumerate(raw_layers):
            if not isinstance(pair, list) or len(pair) != 2:
                raise _fail(f"layers[{i}]", "malformed", "expected [W, b]")
            w = unpack_array(pair[0], f"layers[{i}].W", dtype="<f4", ndim=2)
            b = unpack_array(pair[1], f"layers[{i}].b", dtype="<f4", ndim=1)
            if w.size == 0 or b.shape[0] != w.shape[0] or (prev_out is not None and w.shape[1] != prev_out):
                raise _fail(f"layers[{i}]", "shape", f"shapes {w.shape}, {b.shape} do not chain")
            if np.abs(w).max() > MAX_ABS_WEIGHT or np.abs(b).max() > MAX_ABS_WEIGHT:
                raise _fail(f"layers[{i}]", "range", f"values beyond +-{MAX_ABS_WEIGHT:g}")
            prev_out = w.shape[0]
            layers.append((w, b))
        stats = {k: unpack_array(o.get(k), k, dtype="<f4", ndim=1) for k in ("obs_mean", "obs_std", "goal_mean", "goal_std")}
        if stats["obs_mean"].shape != stats["obs_std"].shape or stats["goal_mean"].shape != stats["goal_std"].shape:
            raise _fail("obs_std", "shape", "normaliser: mean and std shapes differ")
        for k in ("obs_std", "goal_std"):
            if stats[k].size and not (stats[k] > 0).all():
                raise _fail(k, "range", "normaliser std must be > 0")
        if layers[0][0].shape[1] != stats["obs_mean"].shape[0] + stats["goal_mean"].shape[0]:
            raise _fail("layers[0]", "shape", "input size does not match obs_dim + goal_dim")
        return cls(
            policy_version=version,
            layers=layers,
            **stats,
            max_action=_positive_finite(o, "max_action"),
            clip_obs=_positive_finite(o, "clip_obs"),
            clip_range=_positive_finite(o, "clip_range"),
            incarnation=incarnation,
            env_steps=env_steps,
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
    @_only_message_errors("stats")
    def decode(cls, payload: bytes) -> Stats:
        """values: at most MAX_STATS_VALUES entries, string keys, scalar values (int, float, bool, None, or a string of
        at most MAX_TEXT characters): what a status view can show, nothing nested."""
        o = _decode(payload, "stats", 1 << 20)
        values = _req(o, "values", dict)
        if len(values) > MAX_STATS_VALUES:
            raise _fail("values", "range", f"{len(values)} entries (at most {MAX_STATS_VALUES})")
        for k, v in values.items():
            if not isinstance(k, str) or len(k) > 128:
                raise _fail("values", "type", "keys must be strings of at most 128 characters")
            if v is not None and type(v) not in (int, float, bool, str):
                raise _fail("values", "type", f"{k}: {type(v).__name__} is not a scalar")
            if type(v) is str and len(v) > MAX_TEXT:
                raise _fail("values", "range", f"{k}: a string of {len(v)} characters")
        return cls(role=_text(o, "role", limit=64), ident=_text(o, "ident", limit=64), values=values)


CONTROL_COMMANDS = ("stop",)


@dataclass
class Control:
    """'stop': every component finishes what it is doing and exits."""

    command: str
    reason: str = ""

    def encode(self) -> bytes:
        return _encode("control", {"command": self.command, "reason": self.reason})

    @classmethod
    @_only_message_errors("control")
    def decode(cls, payload: bytes) -> Control:
        o = _decode(payload, "control", 4096)
        cmd = _req(o, "command", str)
        if cmd not in CONTROL_COMMANDS:
            raise _fail("command", "unknown", f"unknown {cmd[:64]!r}")
        return cls(cmd, _text(o, "reason"))
