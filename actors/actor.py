"""An actor process: steps `envs_per_actor` environments with the latest policy plus exploration and streams every
complete episode to the replay server. No torch: the policy runs in numpy from the broadcast weights.

Call loop::

    take an id (--actor-id, or one derived from the Zenoh session id that no live actor holds: `derived_actor_id`)
    fetch the learner's current weights (its queryable), bounded by weights_wait_s while a learner is alive
    while not stopped:
        no replay server alive (its liveliness token, and our episodes publisher matching its subscriber): hold what
            is collected (`actors.held`, up to max_held_episodes), pause once that is full; none for start_timeout_s:
            exit with an error
        a replay server alive: first send what is held, oldest first; wait while its rate limiter asks actors to
            hold back
        reset the M environments; step them T times in lockstep with explore(pi(o, g)) -- the newest weights are
        picked up between steps as they arrive (a reference swap, never a wait); the action stored is the one each
        env executes (`executed_action_fn`: clipped, held arms zeroed)
        put the M episodes (one `Episodes` message, numbered: sender nonce, seq) on the episodes key, or hold them
            if the replay server is gone; a put message is kept until the replay server acknowledges it
            (`actors.unacked`), and what is unacknowledged is resent, oldest first, when a replay server is reachable
            again after a loss or when the oldest has waited ack_timeout_s (docs/design.md, "Delivery of episodes")
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Collection

import numpy as np
import zenoh

from actors.held import HeldEpisodes
from actors.unacked import UnackedEpisodes
from common.envs import EnvSpec, env_spec, make_env, set_grasp_start_prob
from common.messages import (
    MAX_ACTOR_ID,
    Ack,
    Control,
    Episodes,
    MessageError,
    Stats,
    Weights,
    incarnation_started_s,
    key_ack,
    key_alive,
    key_alive_all,
    key_control,
    key_episodes,
    key_stats,
    key_weights,
    key_weights_latest,
    new_sender_nonce,
)
from common.policy import EpisodeNoise, NumpyPolicy
from common.rejections import Rejections, guarded
from common.schedule import describe_change, keys_used, phase_at, settings_at
from common.transport import via_shared_memory
from common.validation import MAX_INCARNATION_LEAD_S, actor_ident, check_weights

AUTO_ACTOR_ID_MIN = 1024  # derived ids: [1024, MAX_ACTOR_ID]; 0..1023 are left to explicit ids (`coop train`: 0..N-1)
LEARNER_GRACE_S = 1.0  # at start, how long to wait for a learner's liveliness token before acting without weights
ASK_WEIGHTS_EVERY_S = 0.5  # while a live learner has not answered yet (it has not published its first weights)


def executed_action_fn(env) -> Callable[[np.ndarray], np.ndarray]:
    """The function that maps an action to the one `env.step` executes, for storing in replay: the env's own
    `executed_action` where it has one (robosuite: clipped to [-1, 1], held arms' slices zeroed), else a clip to the
    action space's bounds (what Fetch does inside `step`)."""
    own = getattr(env.unwrapped, "executed_action", None)
    if callable(own):
        return own
    low, high = env.action_space.low, env.action_space.high
    return lambda action: np.clip(action, low, high)


class WeightsSlot:
    """Holds the newest decoded `Weights`; written by Zenoh callback threads (broadcasts, query replies), read by the
    stepping loop. The newest is by `Weights.order`: the newest learner incarnation and, within it, the highest
    version, so a restarted learner (a newer incarnation) is followed whatever its versions, and a late message of an
    older incarnation, or an older version, is not adopted (counted in `stale`).

    `on_sample` never raises: a rejected message is counted by reason in `rejections`. With `spec`, weights are
    validated against the run's environment (`common.validation.check_weights`: dimensions, max_action, an
    incarnation not from the future, no absurd version jump within an incarnation); with only `in_dim` / `out_dim`,
    their shape is."""

    def __init__(
        self,
        in_dim: int | None = None,
        out_dim: int | None = None,
        rejections: Rejections | None = None,
        spec: EnvSpec | None = None,
        clock: Callable[[], float] = time.time,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.in_dim, self.out_dim = in_dim, out_dim  # when given, weights of another shape are rejected
        self.spec = spec
        self.clock = clock  # wall clock, for the incarnation's start-time check
        self._log = log
        self._latest: Weights | None = None
        self._lock = threading.Lock()  # two callback threads (broadcast, query reply) may race to adopt
        self.rejections = rejections or Rejections("actor")
        self.received = 0
        self.stale = 0  # well-formed weights not adopted: an older version, or an older learner incarnation
        self.via_shm = 0  # of those received, how many arrived in Zenoh shared memory
        self.holding = threading.Event()  # set when the first weights are adopted
        self.held_at: float | None = None  # time.monotonic() of that moment
        # How far the newest refused incarnation's start lies past this clock (`incarnation.ahead`): this host's clock
        # is behind the learner's by about that much (or the incarnation is forged). None: none refused so.
        self.clock_behind_s: float | None = None
        self.on_sample = guarded(self._on_sample, self.rejections, "weights")

    @property
    def rejected(self) -> int:
        return self.rejections.count("weights.")

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if via_shared_memory(sample.payload):
            self.via_shm += 1
        w = Weights.decode(sample.payload.to_bytes())
        if (self.in_dim is not None and w.layers[0][0].shape[1] != self.in_dim) or (
            self.out_dim is not None and w.layers[-1][0].shape[0] != self.out_dim
        ):
            # a policy for another environment: acting with it would fail
            raise MessageError("layers: input or output size is not this environment's", reason="layers.mismatch")
        with self._lock:
            latest = self._latest
            if self.spec is not None:
                now = self.clock()
                try:
                    check_weights(w, self.spec, None if latest is None else latest.policy_version,
                                  0 if latest is None else latest.incarnation, now_s=now)
                except MessageError as e:
                    if e.reason == "incarnation.ahead":
                        self._clock_behind(incarnation_started_s(w.incarnation) - now, w.incarnation)
                    raise
            self.received += 1
            if latest is not None and w.order <= latest.order:
                self.stale += 1
                return
            if latest is None:
                self.held_at = time.monotonic()
            self._latest = w  # a single reference assignment: the stepping loop reads it without the lock
        if latest is None:
            self.holding.set()
        elif w.incarnation != latest.incarnation and self._log is not None:
            self._log(f"following learner incarnation {w.incarnation} at version {w.policy_version} (was incarnation "
                      f"{latest.incarnation} at version {latest.policy_version})")

    def _clock_behind(self, ahead_s: float, incarnation: int) -> None:
        """Weights refused because their learner says it starts `ahead_s` past this clock: said once, loudly (an
        actor on a host whose clock is behind would otherwise act at random for good, seen only as a counter), and
        kept for the stats (`clock_behind_s`, shown by `coop status`)."""
        first = self.clock_behind_s is None
        self.clock_behind_s = round(ahead_s, 1)
        if first:
            line = (f"WARNING: refusing the weights of learner incarnation {incarnation}: it says its learner started "
                    f"{ahead_s:.0f} s after this host's clock (more than {MAX_INCARNATION_LEAD_S:g} s): this host's "
                    "clock is behind (check NTP) or the weights are forged; acting without them")
            (self._log or (lambda text: print(f"[actor] {text}", file=sys.stderr, flush=True)))(line)

    @property
    def latest(self) -> Weights | None:
        return self._latest


def derived_actor_id(zid: str, taken: Collection[int], lo: int = AUTO_ACTOR_ID_MIN, hi: int = MAX_ACTOR_ID) -> int:
    """The id of an actor started without --actor-id: the first candidate hashed from its Zenoh session id `zid`
    (attempt 0, 1, ...) that no live actor holds (`taken`), in [lo, hi]; after 64 taken candidates, the next free id
    from the first one on. Distinct sessions start from independent candidates, so actors on machines that know
    nothing of each other rarely even try the same id, and the liveliness check skips the ones in use."""
    span = hi - lo + 1
    first = None
    for attempt in range(64):
        h = int.from_bytes(hashlib.blake2b(f"{zid}/{attempt}".encode(), digest_size=8).digest(), "little")
        cand = lo + h % span
        first = cand if first is None else first
        if cand not in taken:
            return cand
    for k in range(span):
        cand = lo + (first - lo + k) % span
        if cand not in taken:
            return cand
    raise RuntimeError(f"actor_id: all {span} derivable ids [{lo}, {hi}] are held by live actors")


def session_salt(zid: str) -> int:
    """A 64-bit number from the Zenoh session id, mixed into the seeds of an actor with a derived id: an id freed by a
    dead actor and taken again by a later one does not bring back its predecessor's episodes."""
    return int.from_bytes(hashlib.blake2b(zid.encode(), digest_size=8, person=b"coop-seed").digest(), "little")


def actor_seed_words(seed: int, actor_id: int, incarnation: int = 0, salt: int | None = None) -> list[int]:
    """The actor's RNG seed. Incarnation 0 keeps the original (seed, actor_id); a restarted actor (incarnation k > 0)
    gets a stream of its own, so it does not replay its predecessor's exploration noise. An actor with a derived id
    also mixes in its session's `salt` (`session_salt`)."""
    if salt is not None:
        return [seed, actor_id, incarnation, salt]
    return [seed, actor_id] if incarnation == 0 else [seed, actor_id, incarnation]


def first_reset_seed(seed: int, actor_id: int, incarnation: int = 0, salt: int | None = None) -> int:
    """Seed of the first environment reset (later resets continue each env's own generator)."""
    base = seed * 1_000_003 + actor_id * 1000
    if incarnation == 0 and salt is None:
        return base
    words = [seed, actor_id, incarnation] + ([] if salt is None else [salt])
    return int(np.random.SeedSequence(words).generate_state(1)[0]) % (2**31 - 1)


class ActorProcess:
    def __init__(self, cfgs: dict, session: zenoh.Session, run_id: str, stop: threading.Event) -> None:
        self._t_start = time.monotonic()
        self.run_cfg, self.env_cfg, self.cfg = cfgs["run"], cfgs["env"], cfgs["actor"]
        self.session = session
        self.run_id = run_id
        self.stop = stop
        self.actor_id, salt = self._take_id()
        self.ident = str(self.actor_id)
        opts = self.env_cfg.env_options()
        self._phases = self.run_cfg.phases()  # --schedule (common.schedule): followed by the weights' env_steps
        self._phase = 0
        self._schedule_settings: dict[str, float] = {}
        if self.cfg.grasp_start_prob > 0.0 or "grasp_start_prob" in keys_used(self._phases):
            # training episodes only (checked against the env by config.resolve); a schedule that changes the share
            # needs the envs built with the option, even at 0
            opts["grasp_start_prob"] = self.cfg.grasp_start_prob
        self.envs = [make_env(self.env_cfg.env, **opts) for _ in range(self.cfg.envs_per_actor)]
        self._executed = [executed_action_fn(env) for env in self.envs]
        self.spec = env_spec(self.envs[0])
        seed, inc = self.run_cfg.seed, self.cfg.incarnation
        self.rng = np.random.default_rng(actor_seed_words(seed, self.actor_id, inc, salt))
        self._first_seed = first_reset_seed(seed, self.actor_id, inc, salt)
        self.exploration = self.cfg.exploration_for(self.actor_id)  # (noise_eps, random_eps)
        self._schedule_base = {
            "noise_eps": self.exploration[0], "random_eps": self.exploration[1],
            "grasp_start_prob": self.cfg.grasp_start_prob,
        }
        if self.cfg.exploration_pairs():
            self._say(f"exploration: noise_eps {self.exploration[0]}, random_eps {self.exploration[1]} (by actor id)")
        self.rejections = Rejections(f"actor {self.ident}")  # weights, replay stats, control messages turned away
        self.weights = WeightsSlot(
            self.spec.obs_dim + self.spec.goal_dim, self.spec.act_dim, self.rejections, spec=self.spec,
            log=self._say,
        )
        self.policy: NumpyPolicy | None = None
        self._policy_weights: Weights | None = None  # the Weights `policy` was built from
        self._learner_alive = threading.Event()
        self._flow_open = threading.Event()  # cleared while the replay server asks actors to hold back
        self._flow_open.set()
        self._replay_alive = threading.Event()
        # Episodes collected while no replay server is alive wait here (actors/held.py) until one is back.
        self.held = HeldEpisodes(self.cfg.max_held_episodes)
        self.held_episodes_sent = 0  # episodes sent late, after being held
        # Acknowledged delivery: this process's sender nonce and its puts' numbers; what is put stays in `unacked`
        # (bounded with `held` by max_held_episodes) until the replay server's Ack covers it.
        self.sender = new_sender_nonce()
        self.seq = 0
        # seqs kept span fewer than max_held_episodes numbers: the replay server refuses a jump past what an actor
        # can have in flight (replay_server.dedup.max_seq_ahead)
        self.unacked = UnackedEpisodes(max_span=max(1, self.cfg.max_held_episodes))
        self.episodes_resent = 0
        self.messages_resent = 0
        self.acks_other = 0  # acks for another sender (a predecessor with this actor id)
        self._replay_losses = 0  # liveliness deletions of the replay server's token heard (callback thread)
        self._losses_seen = 0
        self._missing_since: float | None = None  # since when no replay server has been reachable (None: one is)
        self._paused_said = False
        self.env_steps = 0
        self.episodes = 0
        self.flow_waits = 0
        self._success: deque = deque(maxlen=100)
        self._started = time.monotonic()
        self._step_time = 0.0
        self._next_stats = 0.0  # when step_round next publishes stats
        self._pub = session.declare_publisher(
            key_episodes(run_id), congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
        )
        self._stats_pub = session.declare_publisher(key_stats(run_id, "actor", self.ident))
        rej = self.rejections
        self._subs = [
            session.declare_subscriber(key_weights(run_id), self.weights.on_sample),
            session.declare_subscriber(key_stats(run_id, "replay"), guarded(self._on_replay_stats, rej, "replay_stats")),
            session.declare_subscriber(key_control(run_id), guarded(self._on_control, rej, "control")),
            session.declare_subscriber(key_ack(run_id, self.actor_id), guarded(self._on_ack, rej, "ack")),
            session.liveliness().declare_subscriber(
                key_alive(run_id, "replay"), guarded(self._on_replay_alive, rej, "liveliness"), history=True
            ),
            session.liveliness().declare_subscriber(
                key_alive(run_id, "learner"), guarded(self._on_learner_alive, rej, "liveliness"), history=True
            ),
        ]
        self._token = session.liveliness().declare_token(key_alive(run_id, "actor", self.ident))

    # ------------------------------------------------------------------ identity, first weights
    def _take_id(self) -> tuple[int, int | None]:
        """(actor id, seed salt): --actor-id when given (no salt: seeds as before), else `derived_actor_id` from this
        session's Zenoh id, skipping the ids of the run's live actors (asked through liveliness), salted seeds."""
        if self.cfg.actor_id >= 0:
            return self.cfg.actor_id, None
        zid = str(self.session.zid())
        taken: set[int] = set()
        for reply in self.session.liveliness().get(key_alive_all(self.run_id, "actor"), timeout=2.0):
            if reply.ok is not None:
                try:
                    taken.add(actor_ident(str(reply.ok.key_expr)))
                except MessageError:
                    pass  # a token that is no actor's holds no id
        actor_id = derived_actor_id(zid, taken)
        self._say(f"id {actor_id} derived from Zenoh session {zid} ({len(taken)} other actor(s) "
                  "alive in the run); pass --actor-id to choose one", ident=actor_id)
        return actor_id, session_salt(zid)

    def _on_learner_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._learner_alive.set()
        else:
            self._learner_alive.clear()

    def _ask_weights(self, timeout: float) -> None:
        """One query to the learner's weights/latest; its reply goes through the weights slot like a broadcast."""
        try:
            replies = self.session.get(key_weights_latest(self.run_id), timeout=timeout,
                                       consolidation=zenoh.ConsolidationMode.NONE)  # each answer to the slot's ordering
            for reply in replies:
                if reply.ok is not None:
                    self.weights.on_sample(reply.ok)
        except zenoh.ZError:
            pass  # the session is closing (a stop): no answer, as when no learner answers

    def fetch_weights(self) -> bool:
        """Before the first episode: the learner's current weights, so that episode already acts with them. Asks the
        learner's queryable (and takes broadcasts) while a learner is alive, for at most weights_wait_s; with no
        learner alive after LEARNER_GRACE_S it goes on at once. True when the actor holds weights; says in its log
        which it was, once."""
        t0 = time.monotonic()
        deadline = t0 + self.cfg.weights_wait_s
        grace = t0 + min(self.cfg.weights_wait_s, LEARNER_GRACE_S)
        next_ask = t0
        while self.weights.latest is None and not self.stop.is_set():
            now = time.monotonic()
            if now >= deadline or (not self._learner_alive.is_set() and now >= grace):
                break
            if self._learner_alive.is_set() and now >= next_ask:
                self._ask_weights(timeout=max(0.05, min(2.0, deadline - now)))
                next_ask = time.monotonic() + ASK_WEIGHTS_EVERY_S
                continue
            self.weights.holding.wait(max(0.0, min(0.05, deadline - now)))
        w = self.weights.latest
        if w is not None:
            held = self.weights.held_at
            self._say(f"holding weights version {w.policy_version} of learner incarnation "
                      f"{w.incarnation}, {held - self._t_start:.2f} s after start (waited {max(0.0, held - t0):.2f} s "
                      "for them)")
        elif not self.stop.is_set():
            why = ("no learner alive" if not self._learner_alive.is_set()
                   else f"no weights from the learner within {self.cfg.weights_wait_s:g} s (--weights-wait-s)")
            self._say(f"{why}: acting at random until its first broadcast")
        return w is not None

    # ------------------------------------------------------------------ callbacks
    def _on_replay_stats(self, sample: zenoh.Sample) -> None:
        allowed = Stats.decode(sample.payload.to_bytes()).values.get("insert_allowed", True)
        if type(allowed) is not bool:  # the string "false" is no permission to insert, nor a refusal
            raise MessageError(f"values: insert_allowed {allowed!r} is not a bool", reason="insert_allowed.type")
        if allowed:
            self._flow_open.set()
        else:
            self._flow_open.clear()

    def _on_control(self, sample: zenoh.Sample) -> None:
        if Control.decode(sample.payload.to_bytes()).command == "stop":
            self.stop.set()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = Ack.decode(sample.payload.to_bytes())
        if ack.actor_id != self.actor_id:
            raise MessageError(f"actor_id: {ack.actor_id} on actor {self.actor_id}'s ack key", reason="actor_id.mismatch")
        if ack.sender != self.sender:
            self.acks_other += 1  # for a predecessor with this id: not ours to forget
            return
        self.unacked.ack(ack.seq, ack.got)

    def _on_replay_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._replay_alive.set()
        else:
            self._replay_losses += 1  # what was put before may be lost with the link: resend when one is back
            self._replay_alive.clear()
            self._flow_open.set()  # a gone server's hold-back is void; the next one says its own at once

    # ------------------------------------------------------------------ acting
    def _refresh_policy(self) -> None:
        w = self.weights.latest
        if w is not None and w is not self._policy_weights:  # a new incarnation may repeat a version number
            self.policy = NumpyPolicy(w)
            self._policy_weights = w

    def apply_schedule(self) -> str:
        """Put the actor settings of the --schedule phase that the newest weights' env_steps are in into effect, for
        the next episodes (exploration noise, random actions, grasped starts); returns the change as logged ('' when
        none). Weights that do not say their env steps (0) leave the phase as it is."""
        w = self.weights.latest
        if not self._phases or w is None or w.env_steps <= 0:
            return ""
        phase = phase_at(self._phases, w.env_steps)
        if phase == self._phase:
            return ""
        self._phase = phase
        new = settings_at(self._phases, w.env_steps, "actor")
        eff = {**self._schedule_base, **new}
        self.exploration = (eff["noise_eps"], eff["random_eps"])
        if "grasp_start_prob" in keys_used(self._phases):
            for env in self.envs:
                set_grasp_start_prob(env, eff["grasp_start_prob"])
        change = describe_change(self._schedule_settings, new, self._schedule_base)
        self._schedule_settings = new
        at = self._phases[phase - 1].at_env_steps if phase else 0
        self._say(f"schedule: phase {phase} (from {at} env steps) at the run's {w.env_steps} env steps"
                  + (f": {change}" if change else ": no actor setting changes"))
        return change

    def act(self, obs: np.ndarray, goal: np.ndarray, noise: EpisodeNoise, t: int) -> np.ndarray:
        """explore(pi(o, g)) with step t's pre-drawn noise; uniform random actions until the first weights arrive.
        When every row's action is to be replaced by a uniform one (random_eps ** M of the steps), pi is not computed:
        the actions are the same, without the forward pass."""
        if self.policy is None or noise.all_random[t]:
            return noise.uniform[t].copy()
        return noise.apply(self.policy(obs, goal), t)

    def collect(self, seed: int | None = None) -> Episodes:
        """Run one episode in each environment, in lockstep."""
        m, t_max, s = len(self.envs), self.spec.horizon, self.spec
        obs = np.zeros((m, t_max + 1, s.obs_dim), np.float32)
        ag = np.zeros((m, t_max + 1, s.goal_dim), np.float32)
        g = np.zeros((m, t_max, s.goal_dim), np.float32)
        acts = np.zeros((m, t_max, s.act_dim), np.float32)
        ret = [0.0] * m
        infos: list[dict] = [{}] * m
        self.apply_schedule()
        noise = EpisodeNoise(self.rng, t_max, m, s.act_dim, *self.exploration, s.max_action)
        self._refresh_policy()
        version = self.policy.version if self.policy is not None else 0
        cur_g = np.zeros((m, s.goal_dim), np.float32)
        for i, env in enumerate(self.envs):
            ob, _ = env.reset(seed=None if seed is None else seed + i)
            obs[i, 0], ag[i, 0], cur_g[i] = ob["observation"], ob["achieved_goal"], ob["desired_goal"]
        t0 = time.monotonic()
        for t in range(t_max):
            self._refresh_policy()
            a = self.act(obs[:, t], cur_g, noise, t)
            g[:, t] = cur_g
            for i, env in enumerate(self.envs):
                acts[i, t] = self._executed[i](a[i])  # what the env will execute: clipped, held arms zeroed
                ob, r, _term, _trunc, infos[i] = env.step(a[i])
                obs[i, t + 1], ag[i, t + 1] = ob["observation"], ob["achieved_goal"]
                cur_g[i] = ob["desired_goal"]
                ret[i] += r
        self._step_time += time.monotonic() - t0
        success = np.array([float(info.get("is_success", 0.0)) for info in infos], np.float32)
        return Episodes(self.actor_id, version, obs, ag, g, acts, success, np.array(ret, np.float32))

    # ------------------------------------------------------------------ the loop
    def replay_reachable(self) -> bool:
        """A replay server is alive (its liveliness token) and our episodes publisher matches its subscriber: an
        episode put now reaches it."""
        return self._replay_alive.is_set() and self._pub.matching_status.matching

    def run(self) -> None:
        """Collect and send rounds until stopped. While no replay server is reachable the rounds are held (up to
        max_held_episodes; then the actor pauses) and sent, oldest first, once one is back; after start_timeout_s
        without one, TimeoutError."""
        self.fetch_weights()
        first = True
        while not self.stop.is_set():
            if not self._ready_for_round():
                break
            seed = self._first_seed if first else None
            first = False
            self.step_round(seed)

    def _ready_for_round(self) -> bool:
        """Wait until the next round may start: a replay server reachable (what is held sent first) and its rate
        limiter open, or none but room in the hold. False when stopped; TimeoutError after start_timeout_s
        without a replay server."""
        while not self.stop.is_set():
            now = time.monotonic()
            if self.replay_reachable():
                self._replay_back(now)
                if self._flow_open.is_set():
                    return True
                self.flow_waits += 1
                # Flow control: the replay server's stats message that re-opens inserts releases us (or its loss).
                while not self._flow_open.wait(0.1) and not self.stop.is_set() and self.replay_reachable():
                    self._stats_if_due()
                continue
            self._replay_missing(now)
            if not self._hold_full():
                return True  # collect, and hold the round
            if not self._paused_said:
                self._paused_said = True
                self._say(f"holding {len(self.held)} episodes (--max-held-episodes): paused until a replay server "
                          "is back")
            self._stats_if_due()
            self.stop.wait(0.05)  # not the token's event: set while the publisher does not match yet, it would spin
        return False

    def _replay_missing(self, now: float) -> None:
        timeout = self.run_cfg.start_timeout_s
        if self._missing_since is None:
            self._missing_since = now
            self._say(f"no replay server alive for run {self.run_id!r}: holding what is collected (up to "
                      f"{self.held.capacity} episodes, then pausing; giving up after {timeout:g} s, --start-timeout-s)")
        if now - self._missing_since >= timeout:
            raise TimeoutError(
                f"actor {self.ident}: no replay server alive for run {self.run_id!r} for {timeout:g} s "
                f"(start_timeout_s); {len(self.held)} held episodes not sent"
            )

    def _hold_full(self) -> bool:
        """max_held_episodes bounds what is held and what is unacknowledged together."""
        return len(self.held) + len(self.unacked) >= self.held.capacity

    def _trim(self) -> None:
        """Within max_held_episodes: the oldest unacknowledged go first (they are older than anything held)."""
        while len(self.held) + len(self.unacked) > self.held.capacity and self.unacked.drop_oldest():
            pass

    def _replay_back(self, now: float) -> None:
        resend = self._missing_since is not None
        if resend:
            sending = f": sending {len(self.held)} held episodes" if len(self.held) else ""
            unacked = f", resending {len(self.unacked)} unacknowledged" if len(self.unacked) else ""
            self._say(f"a replay server is alive after {now - self._missing_since:.1f} s{sending}{unacked}")
            self._missing_since, self._paused_said = None, False
        self._deliver(now, resend)

    def _deliver(self, now: float, resend: bool = False) -> None:
        """Before anything new: resend what is unacknowledged (after a loss of the replay server, or when its oldest
        has waited ack_timeout_s), then send what is held, oldest first."""
        losses = self._replay_losses
        if resend or losses != self._losses_seen or self.unacked.due(now, self.cfg.ack_timeout_s):
            self._losses_seen = losses
            self._resend_unacked(now)
        else:
            self._resend_unacked(now, gaps_only=True)  # what an ack showed missing (a loss liveliness missed)
        self._send_held()

    def _resend_unacked(self, now: float, gaps_only: bool = False) -> None:
        for u in self.unacked.take_gaps(now) if gaps_only else self.unacked.for_resend(now):
            if not self.replay_reachable() or self.stop.is_set():
                break
            self._pub.put(u.payload)
            self.messages_resent += 1
            self.episodes_resent += u.n

    def _send_held(self) -> None:
        """What is held, oldest first, while the replay server stays reachable."""
        while self.held.oldest() is not None and self.replay_reachable() and not self.stop.is_set():
            eps = self.held.pop_oldest()
            self._send(eps)
            self.held_episodes_sent += eps.n

    def _send(self, eps: Episodes) -> None:
        """Number the message, keep it until acknowledged, put it."""
        self.seq += 1
        keep = self.held.capacity > 0  # max_held_episodes 0: keep nothing, resend nothing
        if keep:
            self.unacked.make_room(self.seq)
        resend_from = self.unacked.resend_from(self.seq) if keep else self.seq  # the older ones are given up
        eps = dataclasses.replace(eps, sender=self.sender, seq=self.seq, resend_from=resend_from)
        payload = eps.encode()
        if keep:
            self.unacked.add(self.seq, eps.n, payload, time.monotonic())  # before the put: its ack cannot come first
            self._trim()
        self._pub.put(payload)
        self.env_steps += eps.n * eps.horizon
        self.episodes += eps.n
        self._success.extend(eps.success.tolist())

    def step_round(self, seed: int | None = None) -> int:
        """One round: collect M episodes; put them on the episodes key (after what is held) when a replay server is
        reachable, else hold them; publish stats when due. Returns the env steps done (sent or held)."""
        eps = self.collect(seed)
        if self.replay_reachable():
            self._deliver(time.monotonic())
            self._send(eps)
        else:
            self.held.add(eps)  # the oldest beyond max_held_episodes are dropped (and counted)
            self._trim()
            self._replay_missing(time.monotonic())  # the wait starts (and is said) with the first round held
        self._stats_if_due()
        return eps.n * eps.horizon

    def _stats_if_due(self) -> None:
        if time.monotonic() >= self._next_stats:
            self.publish_stats()
            self._next_stats = time.monotonic() + self.cfg.stats_every_s

    def _say(self, line: str, ident: int | str | None = None) -> None:
        """Print one line prefixed with the actor's id (`ident` before it is known); a broken stdout (the launcher
        died and took the pipe) is not an error."""
        try:
            print(f"[actor {self.ident if ident is None else ident}] {line}", flush=True)
        except (OSError, ValueError):
            pass  # stdout went away with the launcher

    def publish_stats(self) -> None:
        elapsed = max(1e-9, time.monotonic() - self._started)
        values = {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "env_steps_per_s": self.env_steps / elapsed,
            "stepping_steps_per_s": self.env_steps / max(1e-9, self._step_time),
            "success": float(np.mean(self._success)) if self._success else float("nan"),
            "policy_version": self.policy.version if self.policy is not None else 0,
            "incarnation": self._policy_weights.incarnation if self._policy_weights is not None else 0,
            "start_weights_s": None if self.weights.held_at is None else self.weights.held_at - self._t_start,
            "weights_rejected": self.weights.rejected,
            "weights_stale": self.weights.stale,
            "clock_behind_s": self.weights.clock_behind_s,
            **self.rejections.stats_values(),
            "weights_via_shm": self.weights.via_shm,
            "flow_waits": self.flow_waits,
            "insert_allowed": self._flow_open.is_set(),
            "waiting_for_replay": self._missing_since is not None,
            "episodes_held": len(self.held),
            "episodes_dropped": self.held.dropped + self.unacked.dropped,
            "held_episodes_sent": self.held_episodes_sent,
            "sender": self.sender,
            "last_seq": self.seq,
            "acked_seq": self.unacked.acked_upto,
            "episodes_unacked": len(self.unacked),
            "episodes_resent": self.episodes_resent,
            "messages_resent": self.messages_resent,
            "acks_other": self.acks_other,
            "schedule_phase": self._phase,
        }
        self._stats_pub.put(Stats("actor", self.ident, values).encode())

    def close(self) -> None:
        for e in [*self._subs, self._token, self._pub, self._stats_pub]:
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001
                pass
        for env in self.envs:
            env.close()
