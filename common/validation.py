"""Validation by meaning: does a decoded message make sense for *this* run?

`common.messages` checks what holds for every run (structure, types, finiteness, sizes). The functions here check a
decoded message against the run's environment (`EnvSpec`: dimensions, horizon, action bound) and configuration
(magnitudes, batch sizes, policy versions). They are pure, raise `MessageError` with a reason code naming the field
(``<field>.mismatch`` for a disagreement with the run, ``<field>.range`` for a value out of bounds, ``<field>.ahead``
for a version from the future) and leave the message untouched; the receiver counts the rejection and drops it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from common.envs import EnvSpec
from common.envs.bounds import EnvBounds
from common.messages import (
    MAX_ACTOR_ID,
    MAX_POLICY_VERSION,
    Batches,
    Episodes,
    MessageError,
    Weights,
    incarnation_started_s,
)

ACTION_TOLERANCE = 1e-5  # relative: actors clip to max_action in float32, so a legal action exceeds it by rounding only
MAX_VERSION_JUMP = 10_000  # one broadcast moves the version by 1; an actor that has weights never sees a jump this big
# A learner incarnation says when its learner started; one that starts this far in the receiver's future is no real
# learner's (clocks of a run's machines agree within seconds under NTP), and a far-future one would hide every later
# learner from the actors for good.
MAX_INCARNATION_LEAD_S = 300.0


def _err(field: str, kind: str, text: str) -> MessageError:
    return MessageError(f"{field}: {text}", reason=f"{field}.{kind}")


def _within(a: np.ndarray, bound: float, field: str, what: str) -> None:
    if a.size:
        peak = float(np.abs(a).max())
        if peak > bound:
            raise _err(field, "range", f"|value| up to {peak:.3g} beyond {what} {bound:g}")


def _dims(arrays: dict[str, np.ndarray], want: dict[str, tuple[int, ...]]) -> None:
    for name, shape in want.items():
        got = tuple(arrays[name].shape)
        if got != shape:
            raise _err(name, "mismatch", f"shape {got} where this run's {shape} was expected")


def check_episodes(
    eps: Episodes,
    spec: EnvSpec,
    max_abs_value: float,
    max_episodes: int | None = None,
    max_policy_version: int | None = None,
    max_per_message: int | None = None,
) -> None:
    """Episodes of this run: its horizon and dimensions; actions within +-max_action (relative tolerance
    ACTION_TOLERANCE); observations and goals within +-max_abs_value; success in [0, 1]; returns within
    +-max_abs_value * horizon; at most `max_episodes` episodes (what the buffer holds) and at most `max_per_message`
    (an actor's round: its envs_per_actor); policy_version at most `max_policy_version`."""
    n, t = eps.n, spec.horizon
    _dims(
        {"obs": eps.obs, "achieved_goal": eps.achieved_goal, "desired_goal": eps.desired_goal, "actions": eps.actions},
        {
            "actions": (n, t, spec.act_dim),
            "obs": (n, t + 1, spec.obs_dim),
            "achieved_goal": (n, t + 1, spec.goal_dim),
            "desired_goal": (n, t, spec.goal_dim),
        },
    )
    if max_episodes is not None and n > max_episodes:
        raise _err("actions", "range", f"{n} episodes in one message, more than the buffer holds ({max_episodes})")
    if max_per_message is not None and n > max_per_message:
        raise _err("n", "range", f"{n} episodes in one message; an actor puts one round of at most {max_per_message} "
                   "(envs_per_actor)")
    _within(eps.actions, spec.max_action * (1 + ACTION_TOLERANCE), "actions", "the action bound")
    for name in ("obs", "achieved_goal", "desired_goal"):
        _within(getattr(eps, name), max_abs_value, name, "max_abs_value")
    if eps.success.size and not ((eps.success >= 0) & (eps.success <= 1)).all():
        raise _err("success", "range", "values outside [0, 1]")
    _within(eps.ep_return, max_abs_value * t, "ep_return", "max_abs_value x horizon")
    if max_policy_version is not None and eps.policy_version > max_policy_version:
        raise _err(
            "policy_version", "ahead", f"{eps.policy_version} is newer than the learner's latest ({max_policy_version})"
        )


def check_plausible(eps: Episodes, bounds: EnvBounds) -> None:
    """Episodes the environment could have produced (`common.envs.bounds`): each observation and goal dimension
    within its own range (``<field>.env_range``); where the env says so, the desired goal constant within each
    episode (``desired_goal.varies``) and the achieved goal equal to its slice of the observation
    (``achieved_goal.mismatch``). Call after `check_episodes` (the shapes are the run's)."""
    for name, lo, hi in (("obs", bounds.obs_lo, bounds.obs_hi), ("achieved_goal", bounds.goal_lo, bounds.goal_hi),
                         ("desired_goal", bounds.goal_lo, bounds.goal_hi)):
        a = getattr(eps, name)
        lo_, hi_ = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        if a.size and not ((a >= lo_) & (a <= hi_)).all():
            bad = np.argwhere(~((a >= lo_) & (a <= hi_)))[0]
            d = int(bad[-1])
            raise _err(name, "env_range", f"{float(a[tuple(bad)]):.3g} in dimension {d}, outside this env's plausible "
                       f"[{lo[d]:g}, {hi[d]:g}] (common/envs/bounds.py)")
    if bounds.goal_constant and eps.desired_goal.size and not (eps.desired_goal == eps.desired_goal[:, :1]).all():
        raise _err("desired_goal", "varies", "the desired goal changes within an episode; this env's is constant")
    if bounds.achieved_in_obs is not None and eps.obs.size:
        a, b = bounds.achieved_in_obs
        if not np.array_equal(eps.achieved_goal, eps.obs[:, :, a:b]):
            raise _err("achieved_goal", "mismatch", f"not the observation's [{a}:{b}], which this env's achieved goal is")


def check_weights(
    w: Weights,
    spec: EnvSpec,
    latest_version: int | None = None,
    latest_incarnation: int = 0,
    now_s: float | None = None,
) -> None:
    """Weights for this run's environment: input obs_dim + goal_dim, output act_dim, normaliser sizes, max_action
    equal to the environment's; an incarnation that started at most MAX_INCARNATION_LEAD_S after `now_s` (default:
    this clock); within the receiver's incarnation `latest_incarnation`, a policy_version not more than
    MAX_VERSION_JUMP ahead of `latest_version` (the receiver's current one, when it has one). A newer incarnation's
    versions count afresh (a learner restarted without resume, or from an older checkpoint), so they are not compared
    with the old one's; an older incarnation's weights pass here and the receiver does not adopt them (stale)."""
    in_dim, out_dim = w.layers[0][0].shape[1], w.layers[-1][0].shape[0]
    if in_dim != spec.obs_dim + spec.goal_dim or out_dim != spec.act_dim:
        raise _err("layers", "mismatch", f"a {in_dim} -> {out_dim} policy; this run's is "
                   f"{spec.obs_dim + spec.goal_dim} -> {spec.act_dim}")
    if w.obs_mean.shape != (spec.obs_dim,) or w.goal_mean.shape != (spec.goal_dim,):
        raise _err("obs_mean", "mismatch", f"normaliser sizes {w.obs_mean.shape}, {w.goal_mean.shape}")
    if not math.isclose(w.max_action, spec.max_action, rel_tol=1e-6):
        raise _err("max_action", "mismatch", f"{w.max_action:g} where the environment's is {spec.max_action:g}")
    check_incarnation(w.incarnation, now_s)
    if latest_version is not None and w.incarnation == latest_incarnation and (
        w.policy_version > latest_version + MAX_VERSION_JUMP
    ):
        raise _err("policy_version", "ahead", f"{w.policy_version} jumps more than {MAX_VERSION_JUMP} past "
                   f"{latest_version}")


def check_batches(b: Batches, spec: EnvSpec, batch_size: int, n_batches: int, max_abs_value: float) -> None:
    """What the learner asked for: `n_batches` x `batch_size` rows of this run's dimensions; observations and goals
    within +-max_abs_value, actions within +-max_action, rewards within +-max_abs_value."""
    lead = (n_batches, batch_size)
    _dims(
        {"obs": b.obs, "goal": b.goal, "actions": b.actions, "rewards": b.rewards, "next_obs": b.next_obs},
        {
            "obs": (*lead, spec.obs_dim),
            "goal": (*lead, spec.goal_dim),
            "actions": (*lead, spec.act_dim),
            "rewards": lead,
            "next_obs": (*lead, spec.obs_dim),
        },
    )
    for name in ("obs", "goal", "next_obs", "rewards"):
        _within(getattr(b, name), max_abs_value, name, "max_abs_value")
    _within(b.actions, spec.max_action * (1 + ACTION_TOLERANCE), "actions", "the action bound")
    if b.discounts is not None:  # n-step returns: gamma^n' in (0, 1] for each row
        _dims({"discounts": b.discounts}, {"discounts": lead})
        d = b.discounts
        if not (np.isfinite(d).all() and (d > 0).all() and (d <= 1).all()):
            bad = d[~(np.isfinite(d) & (d > 0) & (d <= 1))]
            raise _err("discounts", "range", f"{bad.size} value(s) outside (0, 1], e.g. {bad.flat[0]!r}")
    if b.norm_obs is not None:  # normaliser rows: this run's dimensions (the decoder has checked they pair up)
        _dims({"norm_obs": b.norm_obs, "norm_goal": b.norm_goal},
              {"norm_obs": (len(b.norm_obs), spec.obs_dim), "norm_goal": (len(b.norm_goal), spec.goal_dim)})
        for name in ("norm_obs", "norm_goal"):
            _within(getattr(b, name), max_abs_value, name, "max_abs_value")


def check_incarnation(incarnation: int, now_s: float | None = None) -> None:
    """A learner incarnation must not say its learner starts more than MAX_INCARNATION_LEAD_S after `now_s`
    (default: this clock): a far-future one would hide every later learner for good. Raises MessageError."""
    now_s = time.time() if now_s is None else now_s
    started = incarnation_started_s(incarnation)
    if started > now_s + MAX_INCARNATION_LEAD_S:
        raise _err("incarnation", "ahead", f"{incarnation} says its learner starts {started - now_s:.0f} s from now "
                   f"(at most {MAX_INCARNATION_LEAD_S:g} s of clock difference are believed)")


def reported_version(values: dict, known: int | None = None) -> int:
    """The `policy_version` of a learner's stats: an int in [0, MAX_POLICY_VERSION], not more than MAX_VERSION_JUMP
    past the `known` one (the learner reports every second, a few dozen versions at most)."""
    v = values.get("policy_version")
    if type(v) is not int or not 0 <= v <= MAX_POLICY_VERSION:
        raise _err("policy_version", "range", f"{v!r} is not a policy version")
    if known is not None and v > known + MAX_VERSION_JUMP:
        raise _err("policy_version", "ahead", f"{v} jumps more than {MAX_VERSION_JUMP} past {known}")
    return v


def actor_ident(key: str) -> int:
    """The actor id at the end of an actor's key (its liveliness token ``coop/<run>/alive/actor/<id>``, its episodes
    ``coop/<run>/episodes/<id>``): a decimal in [0, MAX_ACTOR_ID]."""
    ident = key.rsplit("/", 1)[-1]
    if not (ident.isascii() and ident.isdigit() and int(ident) <= MAX_ACTOR_ID):
        raise _err("ident", "range", f"actor id {ident[:40]!r} is not a number in [0, {MAX_ACTOR_ID}]")
    return int(ident)
