"""The replay service: buffer + HER + rate limiter behind a thread-safe, transport-free interface.

The same object serves an in-process learner (`coop train --two-process`, tests) and the Zenoh front end
(`replay_server.server.ReplayServer`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from common.config import NORM_ROWS_KEPT, ReplayConfig
from common.envs import EnvSpec
from common.envs.bounds import EnvBounds
from common.messages import Ack, Batches, Episodes, MessageError, ReplayStatus
from common.policy_lag import LagSummary, episode_lag
from common.rejections import Rejections
from common.validation import check_episodes, check_plausible
from replay_server.actor_share import ActorShare, Refused
from replay_server.buffer import EpisodeBuffer
from replay_server.dedup import Arrival, SenderTable, max_seq_ahead
from replay_server.her import RewardFn, her_normalizer_rows
from replay_server.rate_limiter import RateLimiter

SNAPSHOT_CHUNK_EPISODES = 256  # episodes copied per hold of the insert lock during a snapshot
# An actor id belongs to the sender last heard on it until that actor's liveliness token goes away
# (`ReplayService.release_actor`) or it has been silent this long: a restarted actor (a new sender) takes it over.
OWNER_IDLE_S = 60.0


class ReplayService:
    def __init__(
        self,
        spec: EnvSpec,
        cfg: ReplayConfig,
        reward_fn: RewardFn,
        seed: int = 0,
        on_flow_change: Callable[[bool], None] | None = None,
        on_ack: Callable[[Ack], None] | None = None,
        max_held_episodes: int | None = None,
        bounds: EnvBounds | None = None,
    ) -> None:
        """`max_held_episodes`: the run's actors' (`ActorConfig.max_held_episodes`; None: its default), the bound on
        how far one sender's seqs may jump (`replay_server.dedup.max_seq_ahead`). `bounds`: the env's plausible
        values (`common.envs.bounds.env_bounds`; None: only --max-abs-value)."""
        self.spec = spec
        self.bounds = bounds
        self.cfg = cfg
        self.reward_fn = reward_fn
        self.buffer = EpisodeBuffer(spec, cfg.capacity)
        self.limiter = RateLimiter(cfg.min_size_to_sample, cfg.samples_per_insert, cfg.samples_per_insert_tolerance)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        # Taken by inserts (before _lock), by a snapshot's copy, which so holds off inserts but never sampling, and by
        # stats_values (the counts read together). Reentrant: an insert that changes the flow publishes stats at once
        # (`_emit_flow` -> the server's publish_stats -> stats_values), in the inserting thread.
        self._insert_lock = threading.RLock()
        self.stats_extras: list[Callable[[], dict]] = []  # more values for stats (e.g. the snapshotter's)
        self._closed = False
        self.inserted = 0  # transitions
        self.samples = 0  # sampled transitions
        self.rejections = Rejections("replay")  # every message the replay server turned away, by reason
        self.learner_version: int | None = None  # the newest policy_version the learner reported (None: not heard yet)
        self.learner_incarnation = 0  # the incarnation of the learner's newest weights (0: none heard)
        self.max_learner_version = 0  # the highest version any learner incarnation reported (episodes' bound)
        # Policy lag at insert (common/policy_lag.py): the window the next batch reply carries, the last 100 episodes'
        # lags (stats), and the episodes that had none (random policy, or no learner version heard yet).
        self._lag_window = LagSummary()
        self._recent_lags: deque = deque(maxlen=100)
        self.episodes_without_lag = 0
        self._success = deque(maxlen=100)
        self._returns = deque(maxlen=100)
        self._on_flow_change = on_flow_change
        self._flow_state = True
        # Acknowledged delivery (docs/design.md, "Delivery of episodes"): numbered messages are deduplicated per
        # sender, and each one received (inserted, rejected or a duplicate) is acknowledged through `on_ack`.
        self.on_ack = on_ack
        from common.config import ActorConfig

        if max_held_episodes is None:
            max_held_episodes = ActorConfig().max_held_episodes
        # Each actor's share (replay_server/actor_share.py): its token bucket, and what it may land while the
        # limiter is closed. A config not resolved against a run's actors (0) takes the actors' defaults.
        per_round = cfg.max_episodes_per_message or ActorConfig().envs_per_actor
        burst = cfg.actor_burst_episodes or max_held_episodes + 2 * per_round
        self.share = ActorShare(cfg.actor_env_steps_per_s, burst * spec.horizon, 2 * per_round, burst)
        self._closed_spells = 0  # how many times the limiter closed: each spell gives every actor a round's credit
        # under _insert_lock, so a snapshot's table matches its episodes
        self.senders = SenderTable(max_ahead=max_seq_ahead(max_held_episodes))
        # actor_id -> [sender, time.monotonic() it was last stored from]: who speaks for each id (under _insert_lock)
        self._owners: dict[int, list] = {}
        self.owner_idle_s = OWNER_IDLE_S
        self.seqs_given_up = 0  # seqs skipped over: given up by their actors, never received
        self.duplicate_messages = 0
        # episode messages handled (inserted, duplicate or rejected), counted under _insert_lock with their outcome,
        # so stats (read under it) never show a message whose episodes are not counted yet
        self.episode_messages = 0
        self.episodes_duplicate = 0
        self.episode_gaps = 0
        self.started = time.monotonic()
        self._rate_base = (0, 0)  # (inserted, samples) when this server started: restored counts are not its rate
        # Normaliser rows (`her_normalizer_rows`) of each insert, oldest first, until a reply takes them; their own
        # RNG, so that the training batches' draws do not depend on whether anyone asks for them.
        self._norm_rows: deque = deque()
        self._norm_pending = 0
        self._norm_rng = np.random.default_rng([seed, 0x4E4F524D])
        # How many are kept (0: none drawn). A config not resolved against a run's learner (-1) keeps the most, so a
        # service built on its own serves any learner that asks.
        self.norm_rows_kept = NORM_ROWS_KEPT if cfg.norm_rows_kept < 0 else cfg.norm_rows_kept
        self.norm_rows_dropped = 0
        self.norm_rows_sent = 0

    # ------------------------------------------------------------------ inserting
    def insert(self, eps: Episodes) -> None:
        """Insert validated episodes; raises ValueError (nothing stored) if they do not fit this buffer."""
        with self._insert_lock:
            self._insert_locked(eps)

    def _insert_locked(self, eps: Episodes) -> None:
        with self._cond:
            self.buffer.check_shapes(eps.obs, eps.achieved_goal, eps.desired_goal, eps.actions)
            self.buffer.insert(eps.obs, eps.achieved_goal, eps.desired_goal, eps.actions)
            self.inserted += eps.n * self.buffer.horizon
            self._success.extend(float(s) for s in eps.success)
            self._returns.extend(float(r) for r in eps.ep_return)
            self._note_lag_locked(eps)
            if self.norm_rows_kept:
                self._keep_norm_rows_locked(eps)
            self._cond.notify_all()
            flow = self._flow_changed_locked()
        self._emit_flow(flow)

    def _keep_norm_rows_locked(self, eps: Episodes) -> None:
        rows = her_normalizer_rows(eps.obs, eps.achieved_goal, eps.desired_goal, self.cfg.replay_k, self._norm_rng)
        self._norm_rows.append(rows)
        self._norm_pending += len(rows[0])
        while self._norm_pending > self.norm_rows_kept:  # nobody took them in time: keep the newest
            o, g = self._norm_rows.popleft()
            drop = min(len(o), self._norm_pending - self.norm_rows_kept)
            if drop < len(o):
                self._norm_rows.appendleft((o[drop:], g[drop:]))
            self._norm_pending -= drop
            self.norm_rows_dropped += drop

    def _take_norm_rows_locked(self, limit: int) -> tuple[np.ndarray, np.ndarray]:
        """Up to `limit` pending normaliser rows, oldest first (a part-taken insert keeps its rest for the next)."""
        obs, goal, n = [], [], 0
        while self._norm_rows and n < limit:
            o, g = self._norm_rows.popleft()
            if n + len(o) > limit:
                k = limit - n
                self._norm_rows.appendleft((o[k:], g[k:]))
                o, g = o[:k], g[:k]
            obs.append(o)
            goal.append(g)
            n += len(o)
        self._norm_pending -= n
        self.norm_rows_sent += n
        if not obs:
            return (np.zeros((0, self.spec.obs_dim), np.float32), np.zeros((0, self.spec.goal_dim), np.float32))
        return np.concatenate(obs), np.concatenate(goal)

    def _note_lag_locked(self, eps: Episodes) -> None:
        lag = episode_lag(self.learner_version, eps.policy_version)
        if lag is None:
            self.episodes_without_lag += eps.n
        else:
            self._lag_window.add(lag, eps.n)
            self._recent_lags.extend([lag] * eps.n)

    def note_learner_incarnation(self, incarnation: int) -> bool:
        """The learner's weights came from `incarnation` (`common.messages.new_incarnation`, ordered by start time).
        True when it is newer than the one known: a restarted learner, whose versions may start lower, so the lag
        reference restarts from its next version (the bound on episodes' versions keeps the highest ever seen, so
        episodes still in flight from the old learner are not refused)."""
        with self._lock:
            if incarnation <= self.learner_incarnation:
                return False
            fresh = self.learner_incarnation > 0
            self.learner_incarnation = incarnation
            if fresh:
                self.learner_version = None
            return fresh

    def note_learner_version(self, version: int) -> None:
        """The learner is at `version` (its weights broadcast or its stats): the reference of the policy lag, and
        episodes may not claim a policy much newer than that."""
        with self._lock:
            self.learner_version = version if self.learner_version is None else max(self.learner_version, version)
            self.max_learner_version = max(self.max_learner_version, version)

    def check(self, eps: Episodes) -> None:
        """Validation by meaning against this run (`common.validation.check_episodes`); raises MessageError."""
        lv = self.max_learner_version or self.learner_version
        check_episodes(
            eps,
            self.spec,
            self.cfg.max_abs_value,
            max_episodes=self.buffer.max_episodes,
            max_policy_version=None if lv is None else lv + self.cfg.max_version_lead,
            max_per_message=self.cfg.max_episodes_per_message or None,
        )
        if self.bounds is not None:
            check_plausible(eps, self.bounds)

    def _admit_locked(self, eps: Episodes) -> None:
        """This actor's share (`replay_server.actor_share`): its token bucket, and the samples-per-insert limiter
        enforced here, not only asked of actors; raises MessageError (``rate.actor``, ``flow.closed``)."""
        with self._lock:
            open_ = self._insert_allowed_locked()
            spell = self._closed_spells
        try:
            self.share.admit(eps.actor_id, eps.n, eps.n * self.buffer.horizon, open_, spell, time.monotonic())
        except Refused as e:
            raise MessageError(str(e), reason=e.reason) from None

    def insert_payload(self, payload: bytes, key_actor: int | None = None) -> bool:
        """Decode, validate against the run and insert one wire message; True when inserted. A bad message is
        rejected, counted by reason and leaves the buffer and the dedup table untouched; nothing raises.

        `key_actor`: the actor id of the key the message came on (`key_episodes`); a message that says another id is
        rejected (``episodes.key.mismatch``): where the hub binds each key to one actor's credentials
        (`common.trust`), no actor can speak for another. None (in-process transports): not checked.

        A numbered message (seq > 0) is deduplicated per sender (`replay_server.dedup`): a duplicate is counted, not
        inserted, and acknowledged again; a seq further past its sender's contiguous one than any actor can have in
        flight is rejected (``episodes.seq.ahead``); a sender other than the one an actor id belongs to (`_owner_check`)
        is rejected (``episodes.sender.taken``). Only a message that was validated and stored moves the table and is
        acknowledged (`on_ack`: the contiguous seq and this one), so a forged or broken message never makes an actor
        forget what it holds, and one its actor sent in vain is resent."""
        ack = None
        counted = False
        try:
            eps = Episodes.decode(payload, max_bytes=int(self.cfg.max_message_mb * 1024 * 1024))
            if key_actor is not None and eps.actor_id != key_actor:
                raise MessageError(f"key: actor {eps.actor_id}'s episodes came on actor {key_actor}'s key",
                                   reason="key.mismatch")
            with self._insert_lock:
                self.episode_messages += 1
                counted = True
                arrival = None
                if eps.seq:
                    arrival = self.senders.classify(eps.actor_id, eps.sender, eps.seq)
                    if arrival is Arrival.DUPLICATE:
                        self.duplicate_messages += 1
                        self.episodes_duplicate += eps.n
                        ack = self._ack_locked(eps)
                        return False
                    if arrival is Arrival.AHEAD:
                        c = self.senders.contiguous(eps.actor_id, eps.sender)
                        raise MessageError(
                            f"seq: {eps.seq} of actor {eps.actor_id} (sender {eps.sender}) is {eps.seq - c} past its "
                            f"contiguous seq {c}; an actor has at most {self.senders.max_ahead} in flight",
                            reason="seq.ahead",
                        )
                    self._owner_check(eps)
                self.check(eps)
                self._admit_locked(eps)
                self._insert_locked(eps)
                if eps.seq:
                    self.seqs_given_up += self.senders.accept(eps.actor_id, eps.sender, eps.seq, eps.resend_from)
                    self._owners[eps.actor_id] = [eps.sender, time.monotonic()]
                    if arrival is Arrival.GAP:
                        self.episode_gaps += 1
                    ack = self._ack_locked(eps)
            return True
        except MessageError as e:
            self.rejections.error("episodes", e)
        except ValueError as e:  # the buffer's shape check
            self.rejections.reject("episodes", "shape", str(e))
        except Exception as e:  # noqa: BLE001 - one message must not take the server down
            self.rejections.reject("episodes", "internal", f"{type(e).__name__}: {e}")
        finally:
            if not counted:  # rejected before the lock (undecodable, another actor's key)
                with self._insert_lock:
                    self.episode_messages += 1
            if ack is not None and self.on_ack is not None:
                try:
                    self.on_ack(ack)
                except Exception as e:  # noqa: BLE001 - a failed ack is resent by the actor's timeout
                    self.rejections.reject("ack", "internal", f"{type(e).__name__}: {e}")
        return False

    def _ack_locked(self, eps: Episodes) -> Ack:
        return Ack(eps.actor_id, eps.sender, self.senders.contiguous(eps.actor_id, eps.sender), eps.seq)

    def _owner_check(self, eps: Episodes) -> None:
        """An actor id speaks with one sender at a time: the one last stored from, until its liveliness token goes
        (`release_actor`) or it falls silent for `owner_idle_s`; then a new sender (a restarted actor) takes it."""
        owner = self._owners.get(eps.actor_id)
        if owner is None or owner[0] == eps.sender:
            return
        silent = time.monotonic() - owner[1]
        if silent < self.owner_idle_s:
            raise MessageError(
                f"sender: actor {eps.actor_id} speaks as sender {owner[0]} (stored from {silent:.1f} s ago), not "
                f"{eps.sender}; a new sender takes the id once that actor's liveliness token is gone or it has been "
                f"silent {self.owner_idle_s:g} s",
                reason="sender.taken",
            )

    def release_actor(self, actor_id: int) -> None:
        """Actor `actor_id`'s liveliness token went away: the next sender heard on that id (its successor) owns it."""
        with self._insert_lock:
            self._owners.pop(actor_id, None)
            self.share.release(actor_id)

    @property
    def rejected(self) -> int:
        """Messages rejected so far (all kinds: episodes, requests, control, ...)."""
        return self.rejections.total

    @property
    def last_reject_reason(self) -> str:
        return self.rejections.last

    # ------------------------------------------------------------------ sampling
    def sample(
        self, batch_size: int, n_batches: int = 1, timeout: float = 1.0, norm_rows: int = 0, n_step: int = 1,
        gamma: float = 0.0,
    ) -> Batches | None:
        """Up to `timeout` seconds for the rate limiter to allow `n_batches` x `batch_size` samples; None if not. With
        `norm_rows` > 0 the reply also carries up to that many normaliser rows of the episodes inserted since they
        were last taken (`Batches.norm_obs`, `norm_goal`; possibly none). With `n_step` > 1: n-step returns
        discounted by `gamma` and their `Batches.discounts` (`replay_server.her`)."""
        n = batch_size * n_batches
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._closed and not self.limiter.can_sample(self.inserted, self.samples):
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            if self._closed:
                return None
            parts = [self.buffer.sample(batch_size, self.cfg.replay_k, self.reward_fn, self._rng, n_step, gamma)
                     for _ in range(n_batches)]
            self.samples += n
            status = self._status_locked().with_lag(self._lag_window.take())  # each reply hands out the window once
            norm_obs, norm_goal = self._take_norm_rows_locked(norm_rows) if norm_rows > 0 else (None, None)
            flow = self._flow_changed_locked()
        self._emit_flow(flow)
        return Batches(
            obs=np.stack([p.obs for p in parts]),
            goal=np.stack([p.goal for p in parts]),
            actions=np.stack([p.actions for p in parts]),
            rewards=np.stack([p.rewards for p in parts]),
            next_obs=np.stack([p.next_obs for p in parts]),
            status=status,
            norm_obs=norm_obs,
            norm_goal=norm_goal,
            discounts=np.stack([p.discounts for p in parts]) if n_step > 1 else None,
        )

    # ------------------------------------------------------------------ status
    def insert_allowed(self) -> bool:
        with self._lock:
            return self._insert_allowed_locked()

    def _insert_allowed_locked(self) -> bool:
        return self.limiter.can_insert(self.inserted, self.samples)

    def _flow_changed_locked(self) -> bool | None:
        now = self._insert_allowed_locked()
        if now != self._flow_state:
            self._flow_state = now
            if not now:
                self._closed_spells += 1
            return now
        return None

    def _emit_flow(self, flow: bool | None) -> None:
        if flow is not None and self._on_flow_change is not None:
            self._on_flow_change(flow)

    def status(self) -> ReplayStatus:
        with self._lock:
            return self._status_locked()

    def _status_locked(self) -> ReplayStatus:
        return ReplayStatus(
            env_steps=self.inserted,
            episodes=self.buffer.episodes_inserted,
            size=self.buffer.size,
            samples=self.samples,
            train_success=float(np.mean(self._success)) if self._success else float("nan"),
            rejected=self.rejected,
            insert_allowed=self._insert_allowed_locked(),
        )

    # ------------------------------------------------------------------ persistence (replay_server/snapshot.py)
    def snapshot_state(self, chunk_episodes: int = SNAPSHOT_CHUNK_EPISODES) -> tuple[dict, dict[str, np.ndarray]]:
        """A consistent copy of the stored episodes (oldest first) and of every counter: the buffer's, the rate
        limiter's (inserted, samples), the sampler's RNG and the recent success/returns, as they were at the call.

        Sampling never waits for it. Inserts wait for at most one chunk's memcpy (`chunk_episodes` episodes, 1.8 MB
        of FetchPush): the episodes are copied oldest first, a chunk at a time under the insert lock, and a ring
        overwrites its oldest episodes first, so the inserts in between land on slots already copied (or on empty
        ones) and the copy stays the state of the call. Should inserts ever outrun the copy, the copy is redone
        holding inserts off throughout."""
        # The destination first, its fresh pages faulted in (a third of the cost at 1 M transitions), before the state
        # is taken: the chunks must follow it closely, ahead of the inserts that overwrite the oldest episodes.
        room = min(self.buffer.max_episodes, self.buffer.n_episodes + 1024)
        spare = self.buffer.empty_copy(room)
        for arr in spare.values():
            for i in range(0, len(arr), chunk_episodes):  # in chunks: one long numpy call would hold the GIL
                arr[i : i + chunk_episodes] = 0.0
        with self._insert_lock:  # the state, and the first (oldest) chunk before any insert can overwrite it
            meta = self._snapshot_meta()
            n, first, e0 = self.buffer.n_episodes, self.buffer.first_slot, self.buffer.episodes_inserted
            dest = {k: v[:n] for k, v in spare.items()} if n <= room else self.buffer.empty_copy(n)
            self.buffer.copy_range(dest, first, 0, min(n, chunk_episodes))
        for a in range(chunk_episodes, n, chunk_episodes):
            b = min(n, a + chunk_episodes)
            with self._insert_lock:
                overwritten = max(0, n + self.buffer.episodes_inserted - e0 - self.buffer.max_episodes)
                if overwritten > a:  # an insert reached episodes not yet copied
                    meta = self._snapshot_meta()
                    return meta, self.buffer.copy_episodes()
                self.buffer.copy_range(dest, first, a, b)
        return meta, dest

    def _snapshot_meta(self) -> dict:
        with self._lock:
            return {
                "inserted": self.inserted,
                "samples": self.samples,
                "rejected": self.rejected,
                "rejections": self.rejections.counts(),
                "episodes_inserted": self.buffer.episodes_inserted,
                "next_slot": self.buffer.next_slot,
                "rng": self._rng.bit_generator.state,
                "success": list(self._success),
                "returns": list(self._returns),
                "senders": self.senders.to_list(),  # under _insert_lock (held by snapshot_state): matches the episodes
                "duplicate_messages": self.duplicate_messages,
                "episodes_duplicate": self.episodes_duplicate,
                "episode_gaps": self.episode_gaps,
                "spec": {"obs_dim": self.spec.obs_dim, "goal_dim": self.spec.goal_dim,
                         "act_dim": self.spec.act_dim, "horizon": self.spec.horizon},
            }

    def restore_state(self, meta: dict, arrays: dict[str, np.ndarray]) -> int:
        """Load what `snapshot_state` gave (read back from disk); ValueError naming the field when it belongs to
        another environment. Returns the episodes stored."""
        want = {"obs_dim": self.spec.obs_dim, "goal_dim": self.spec.goal_dim, "act_dim": self.spec.act_dim,
                "horizon": self.spec.horizon}
        for k, v in want.items():
            if meta.get("spec", {}).get(k) != v:
                raise ValueError(f"snapshot: spec.{k} is {meta.get('spec', {}).get(k)!r}, this run's is {v}")
        with self._insert_lock, self._cond:
            n = self.buffer.load_episodes(arrays, int(meta["episodes_inserted"]), int(meta.get("next_slot", 0)))
            self.inserted = int(meta["inserted"])
            self.samples = int(meta["samples"])
            # by reason; a snapshot without them (older format) keeps its total under one key
            saved = meta.get("rejections") or ({"episodes.before_restore": meta["rejected"]} if meta.get("rejected") else {})
            self.rejections.restore(saved)
            self._success.extend(float(x) for x in meta.get("success", []))
            self._returns.extend(float(x) for x in meta.get("returns", []))
            if meta.get("rng"):
                self._rng.bit_generator.state = meta["rng"]
            self.senders.load(meta.get("senders") or [])  # an older snapshot has none: resent messages insert again
            self.duplicate_messages = int(meta.get("duplicate_messages", 0))
            self.episodes_duplicate = int(meta.get("episodes_duplicate", 0))
            self.episode_gaps = int(meta.get("episode_gaps", 0))
            self._flow_state = self._insert_allowed_locked()
            self._rate_base = (self.inserted, self.samples)
            self._cond.notify_all()
        return n

    def rng_state(self) -> dict:
        with self._lock:
            return self._rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        with self._lock:
            self._rng.bit_generator.state = state

    def stats_values(self) -> dict:
        """Everything `coop status` shows about the replay server; its counts read together, under the insert lock (a
        message is counted with its episodes or not at all)."""
        extras: dict = {}
        for fn in self.stats_extras:
            extras.update(fn())
        with self._insert_lock:
            return self._stats_values_locked(extras)

    def _stats_values_locked(self, extras: dict) -> dict:
        s = self.status()
        elapsed = max(1e-9, time.monotonic() - self.started)
        return {
            **{k: v for k, v in s.to_dict().items() if not k.startswith("lag_")},  # windows travel with batches only
            "bytes": self.buffer.nbytes,
            "capacity": self.buffer.max_episodes * self.buffer.horizon,
            "insert_rate": (s.env_steps - self._rate_base[0]) / elapsed,
            "sample_rate": (s.samples - self._rate_base[1]) / elapsed,
            "last_reject_reason": self.last_reject_reason[:500],
            "learner_version": self.learner_version,
            "duplicate_messages": self.duplicate_messages,
            "episode_messages": self.episode_messages,
            "episodes_duplicate": self.episodes_duplicate,
            "episode_gaps": self.episode_gaps,
            "seqs_given_up": self.seqs_given_up,
            "senders": len(self.senders),
            "norm_rows_sent": self.norm_rows_sent,
            "norm_rows_dropped": self.norm_rows_dropped,
            **self._recent_lag_values(),
            **self.rejections.stats_values(),
            "mean_return": float(np.mean(self._returns)) if self._returns else float("nan"),
            **extras,
        }

    def _recent_lag_values(self) -> dict:
        """The policy lag of the last 100 episodes inserted (None each while there is none), for `coop status`."""
        with self._lock:
            recent = LagSummary()
            for lag in self._recent_lags:
                recent.add(lag)
            without = self.episodes_without_lag
        return {**recent.columns(), "episodes_without_lag": without}

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
