"""An actor process: steps `envs_per_actor` environments with the latest policy plus exploration and streams every
complete episode to the replay server. No torch: the policy runs in numpy from the broadcast weights.

Call loop::

    take an id (--actor-id, or one derived from the Zenoh session id that no live actor holds and no other actor is
        claiming at the same moment: `actors.identity.claim_actor_id`)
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

import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from actors.delivery import EpisodeDelivery
from actors.identity import claim_actor_id, session_salt
from common.envs import EnvSpec, env_spec, make_env, set_grasp_start_prob
from common.log import Prefixed, get_logger
from common.messages import (
    Control,
    Episodes,
    MessageError,
    Stats,
    Weights,
    incarnation_started_s,
    key_alive,
    key_control,
    key_stats,
    key_weights,
    key_weights_latest,
)
from common.policy import EpisodeNoise, NumpyPolicy
from common.rejections import Rejections, guarded
from common.schedule import ScheduleFollower, keys_used
from common.transport import via_shared_memory
from common.validation import MAX_INCARNATION_LEAD_S, check_weights

LOG = get_logger("actor")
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
            (self._log or (lambda text: LOG.warning(f"[actor] {text}")))(line)

    @property
    def latest(self) -> Weights | None:
        return self._latest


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
        self._claim: zenoh.LivelinessToken | None = None  # a derived id's claim, held for the actor's life
        self.actor_id, salt = self._take_id()
        self.ident = str(self.actor_id)
        self.log = Prefixed(LOG, f"[actor {self.ident}] ")
        opts = self.env_cfg.env_options()
        phases = self.run_cfg.phases()  # --schedule (common.schedule): followed by the weights' env_steps
        if self.cfg.grasp_start_prob > 0.0 or "grasp_start_prob" in keys_used(phases):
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
        self.schedule = ScheduleFollower(phases, "actor", {
            "noise_eps": self.exploration[0], "random_eps": self.exploration[1],
            "grasp_start_prob": self.cfg.grasp_start_prob,
        })
        if self.cfg.exploration_pairs():
            self.log.info(f"exploration: noise_eps {self.exploration[0]}, random_eps {self.exploration[1]} (by actor id)")
        self.rejections = Rejections(f"actor {self.ident}")  # weights, replay stats, control messages turned away
        self.weights = WeightsSlot(
            self.spec.obs_dim + self.spec.goal_dim, self.spec.act_dim, self.rejections, spec=self.spec,
            log=self.log.info,
        )
        self.policy: NumpyPolicy | None = None
        self._policy_weights: Weights | None = None  # the Weights `policy` was built from
        self._learner_alive = threading.Event()
        self._started = time.monotonic()
        self._step_time = 0.0
        self._next_stats = 0.0  # when step_round next publishes stats
        # Held, unacknowledged and resent episodes, acks and the replay server's flow control (actors/delivery.py).
        self.delivery = EpisodeDelivery(session, run_id, self.actor_id, self.cfg.max_held_episodes,
                                        self.cfg.ack_timeout_s, self.run_cfg.start_timeout_s, self.rejections, stop,
                                        self.log.info)
        self._stats_pub = session.declare_publisher(key_stats(run_id, "actor", self.ident))
        rej = self.rejections
        self._subs = [
            session.declare_subscriber(key_weights(run_id), self.weights.on_sample),
            session.declare_subscriber(key_control(run_id), guarded(self._on_control, rej, "control")),
            session.liveliness().declare_subscriber(
                key_alive(run_id, "learner"), guarded(self._on_learner_alive, rej, "liveliness"), history=True
            ),
        ]
        self._token = session.liveliness().declare_token(key_alive(run_id, "actor", self.ident))

    # ------------------------------------------------------------------ identity, first weights
    def _take_id(self) -> tuple[int, int | None]:
        """(actor id, seed salt): --actor-id when given (no salt: seeds as before), else an id claimed through
        liveliness (`claim_actor_id`: hashed from this session's Zenoh id, none that a live actor holds or another
        claims at the same moment), salted seeds. The claim's token is kept until `close`."""
        if self.cfg.actor_id >= 0:
            return self.cfg.actor_id, None
        zid = str(self.session.zid())
        claim = claim_actor_id(self.session, self.run_id)
        self._claim = claim.token
        Prefixed(LOG, f"[actor {claim.actor_id}] ").info(
            f"id {claim.actor_id} derived from Zenoh session {zid} and claimed ({claim.live} other actor(s) alive in "
            f"the run, {claim.yielded} candidate(s) given up to actors claiming them at the same moment); pass "
            "--actor-id to choose one")
        return claim.actor_id, session_salt(zid)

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
            self.log.info(f"holding weights version {w.policy_version} of learner incarnation "
                      f"{w.incarnation}, {held - self._t_start:.2f} s after start (waited {max(0.0, held - t0):.2f} s "
                      "for them)")
        elif not self.stop.is_set():
            why = ("no learner alive" if not self._learner_alive.is_set()
                   else f"no weights from the learner within {self.cfg.weights_wait_s:g} s (--weights-wait-s)")
            self.log.info(f"{why}: acting at random until its first broadcast")
        return w is not None

    # ------------------------------------------------------------------ callbacks
    def _on_control(self, sample: zenoh.Sample) -> None:
        if Control.decode(sample.payload.to_bytes()).command == "stop":
            self.stop.set()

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
        if not self.schedule.phases or w is None or w.env_steps <= 0:
            return ""
        got = self.schedule.step(w.env_steps)
        if got is None:
            return ""
        phase, _, change, at = got
        eff = self.schedule.effective()
        self.exploration = (eff["noise_eps"], eff["random_eps"])
        if "grasp_start_prob" in keys_used(self.schedule.phases):
            for env in self.envs:
                set_grasp_start_prob(env, eff["grasp_start_prob"])
        self.log.info(f"schedule: phase {phase} (from {at} env steps) at the run's {w.env_steps} env steps"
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
        return self.delivery.reachable()

    def run(self) -> None:
        """Collect and send rounds until stopped. While no replay server is reachable the rounds are held (up to
        max_held_episodes; then the actor pauses) and sent, oldest first, once one is back; after start_timeout_s
        without one, TimeoutError."""
        self.fetch_weights()
        first = True
        while not self.stop.is_set():
            if not self.delivery.ready_for_round(self._stats_if_due):
                break
            seed = self._first_seed if first else None
            first = False
            self.step_round(seed)

    def step_round(self, seed: int | None = None) -> int:
        """One round: collect M episodes; put them on the episodes key (after what is held) when a replay server is
        reachable, else hold them; publish stats when due. Returns the env steps done (sent or held)."""
        eps = self.collect(seed)
        self.delivery.deliver(eps)
        self._stats_if_due()
        return eps.n * eps.horizon

    def _stats_if_due(self) -> None:
        if time.monotonic() >= self._next_stats:
            self.publish_stats()
            self._next_stats = time.monotonic() + self.cfg.stats_every_s

    def publish_stats(self) -> None:
        elapsed = max(1e-9, time.monotonic() - self._started)
        d = self.delivery
        values = {
            **d.stats_values(),
            "env_steps_per_s": d.env_steps / elapsed,
            "stepping_steps_per_s": d.env_steps / max(1e-9, self._step_time),
            "policy_version": self.policy.version if self.policy is not None else 0,
            "incarnation": self._policy_weights.incarnation if self._policy_weights is not None else 0,
            "start_weights_s": None if self.weights.held_at is None else self.weights.held_at - self._t_start,
            "weights_rejected": self.weights.rejected,
            "weights_stale": self.weights.stale,
            "clock_behind_s": self.weights.clock_behind_s,
            **self.rejections.stats_values(),
            "weights_via_shm": self.weights.via_shm,
            "schedule_phase": self.schedule.phase,
        }
        self._stats_pub.put(Stats("actor", self.ident, values).encode())

    def close(self) -> None:
        self.delivery.close()
        for e in [*self._subs, self._token, self._stats_pub, *([self._claim] if self._claim else [])]:
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001
                pass
        for env in self.envs:
            env.close()
