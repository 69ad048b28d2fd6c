"""The learner: pulls HER batches, trains DDPG, broadcasts weights, evaluates, writes metrics and checkpoints.

Call loop::

    publish weights (version 1 of a new incarnation; the newest weights also answer queries on weights/latest)
    until the replay server reports total_env_steps:
        batch = source.next_batch()        # prefetched, never a round trip
        update normaliser from the batch (or from the new episodes' rows it brings); [synergy: r_int with f_joint, f_joint's step, r += lambda * bonus]
        one DDPG update
        every target_update_every updates: average the target networks
        every publish_every updates: publish Weights (actor + normaliser statistics, policy_version += 1)
        every eval_every env steps: evaluate a snapshot of the policy (in a child process: learner/eval_worker.py)
        every checkpoint_every updates or checkpoint_every_s seconds: checkpoint (atomic; learner/checkpoints.py)
        no replay server alive: say so (at once, every 10 s, and when one is back; `waiting_for` in the stats);
            none for replay_wait_s: checkpoint, exit with an error
    final evaluation, final metrics row, checkpoint, Control('stop') to every component
"""

from __future__ import annotations

import io
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zenoh

from common.durable import atomic_write_bytes
from common.envs import EnvSpec, make_env
from common.evaluation import EvalResult, run_episodes
from common.messages import (
    Control,
    ReplayStatus,
    Stats,
    Weights,
    key_alive,
    key_alive_all,
    key_control,
    key_stats,
    key_weights,
    key_weights_latest,
    new_incarnation,
)
from common.normalizer import Normalizer, normalize
from common.policy import NumpyPolicy
from common.policy_lag import LagSummary
from common.rejections import Rejections, guarded
from common.runfiles import read_restarts
from common.schedule import describe_change, phase_at, settings_at
from common.threads import keep_freed_heap
from common.validation import actor_ident
from learner.batch_source import BatchSource
from learner.checkpoints import (
    Cadence,
    CheckpointError,
    CheckpointStore,
    VersionLease,
    load_plain,
    restore_rng,
    rng_state,
    to_numpy,
    to_plain,
)
from learner.ddpg import DDPG
from learner.metrics import MetricsWriter
from learner.synergy import SynergyReward, annealed_weight, mix_rewards
from learner.synergy import reward_range as synergy_reward_range

WARN_AFTER_BATCHES = 200  # batches without the normaliser rows or n-step discounts asked for before the learner says so


def flush_denormals() -> bool:
    """Treat subnormal floats as zero in this thread's CPU arithmetic (x86 FTZ/DAZ; False where unsupported).

    Adam's moment estimates of weights whose gradients are (nearly) always zero -- dead ReLU units, constant input
    features -- decay into the subnormal range, where x86 arithmetic is 10-100x slower: 44% of the optimiser moments
    of a FetchPush run were subnormal, and the fused Adam step took 8.6 ms instead of 0.6 ms. Values below 1.2e-38
    move no weight (Adam divides them by sqrt(v) + 1e-8), so flushing them changes nothing but the speed."""
    return bool(torch.set_flush_denormal(True))


def carry_env_steps(offset: int, seen: int, reported: int, new_server: bool) -> tuple[int, int]:
    """(offset, seen) after a replay status reporting `reported` env steps, the run's env steps being offset + the
    replay server's count.

    `seen` is the highest count seen from the current replay server. A status from a server that may be new (one
    came back after being lost, or the learner just resumed) with a lower count means that server counts from its
    snapshot (or from 0): the difference moves into the offset, so the run's count never goes back. Otherwise a
    lower count is only an older status overtaken by a newer one (prefetch threads) and changes nothing."""
    if new_server and reported < seen:
        return offset + seen - reported, reported
    return offset, max(seen, reported)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device: {name} requested but torch finds no CUDA device")
    return torch.device(name)


class ActorsAlive:
    """Counts actors' liveliness tokens (the callback never raises: a bad sample is counted in `rejections`)."""

    def __init__(self, session: zenoh.Session, run_id: str, rejections: Rejections | None = None) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self.rejections = rejections or Rejections("learner")
        on = guarded(self._on, self.rejections, "liveliness")
        self._sub = session.liveliness().declare_subscriber(key_alive_all(run_id, "actor"), on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            actor_ident(key)  # a token that is no actor's is counted as rejected, not as an actor
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(str(sample.key_expr))

    @property
    def count(self) -> int:
        with self._lock:
            return len(self._alive)

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class _EvalJob:
    env_steps: int
    policy_version: int
    weights: Weights
    seed: int
    wall_time_s: float  # when the snapshot was taken: the row reports the policy's time, not the evaluation's end


class Evaluator:
    """Runs deterministic evaluation episodes on policy snapshots, in order, without holding up training.

    With `in_child` (the default, RunConfig.eval_process) the episodes run in a child process (learner/eval_worker.py)
    and a thread here only waits on its pipe, so evaluation takes neither the learner's GIL nor its core; up to
    `backlog` snapshots wait their turn (further ones are skipped and counted in `skipped`). Without it, or if the
    child fails, the thread runs the episodes itself (the failure is printed once; no evaluation is lost)."""

    def __init__(self, env_id: str, env_options: dict, episodes: int, seed: int, in_child: bool = False,
                 backlog: int = 4, say=print, worker=None) -> None:
        self.env_id, self.env_options, self.episodes, self.seed = env_id, env_options, episodes, seed
        self._env = None
        self._say = say
        self.skipped = 0
        self.worker = worker  # an EvalWorker started earlier (coop.components.run_learner starts it first thing)
        if in_child and self.worker is None:
            from learner.eval_worker import start_eval_worker

            self.worker = start_eval_worker(env_id, env_options, episodes, say)
        self._jobs: queue.Queue = queue.Queue(maxsize=backlog if self.worker is not None else 1)
        self.results: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="evaluator", daemon=True)
        self._thread.start()

    def _ensure_env(self):
        if self._env is None:
            self._env = make_env(self.env_id, **self.env_options)
        return self._env

    def evaluate_now(self, weights: Weights, seed: int) -> EvalResult:
        if self.worker is not None:
            from learner.eval_worker import EvalWorkerError

            try:
                return self.worker.run(weights, seed)
            except EvalWorkerError as e:
                self._say(f"[learner] {e}: evaluating in the learner's own thread from now on")
                worker, self.worker = self.worker, None
                worker.close(timeout=2.0)
        return run_episodes(self._ensure_env(), NumpyPolicy(weights), self.episodes, seed=seed)

    def submit(self, job: _EvalJob) -> bool:
        try:
            self._jobs.put_nowait(job)
            return True
        except queue.Full:
            self.skipped += 1  # the earlier evaluations are still running: skip this one
            return False

    def busy(self) -> bool:
        return self._jobs.unfinished_tasks > 0

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                self._jobs.task_done()
                return
            try:
                self.results.put((job, self.evaluate_now(job.weights, job.seed)))
            finally:
                self._jobs.task_done()

    def wait_idle(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self.busy() and time.monotonic() < deadline:
            time.sleep(0.02)

    def close(self, timeout: float = 10.0) -> None:
        try:
            self._jobs.put(None, timeout=min(5.0, timeout))
        except queue.Full:
            pass
        self._thread.join(timeout=timeout)
        if self.worker is not None:
            # No evaluation is in flight any more (the thread has finished or given up): a child still building its
            # environment has nothing to lose, so it gets 2 s to see the end of its input, then SIGKILL.
            self.worker.close(timeout=min(2.0, timeout))
        if self._env is not None and not self._thread.is_alive():  # never close an env an evaluation still steps
            self._env.close()


class ReplayTimeout(TimeoutError):
    """No replay server alive for LearnerConfig.replay_wait_s."""


class ReplayWatch:
    """Follows the replay server's liveliness token: how long none has been alive, and whether one came back after
    being lost (a restarted replay server counts its env steps from its snapshot, not from where the last one was)."""

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self._lock = threading.Lock()
        self.alive = False
        self.lost_since = time.monotonic()  # none seen yet: waiting since start-up
        self.returned = False  # alive again after a loss; the learner clears it when it has seen the new counts
        self._was_lost = False
        self._sub = session.liveliness().declare_subscriber(key_alive(run_id, "replay"), self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive = True
                self.returned = self._was_lost
            else:
                self.alive, self._was_lost, self.lost_since = False, True, time.monotonic()

    def missing_for(self, now: float) -> float:
        """Seconds without a replay server alive (0 while one is)."""
        with self._lock:
            return 0.0 if self.alive else now - self.lost_since

    @property
    def was_lost(self) -> bool:
        """Whether a replay server was alive once and then went away (else none has been seen yet)."""
        with self._lock:
            return self._was_lost

    def close(self) -> None:
        self._sub.undeclare()


class Learner:
    def __init__(
        self,
        cfgs: dict,
        spec: EnvSpec,
        source: BatchSource,
        session: zenoh.Session,
        run_id: str,
        run_dir: Path,
        stop: threading.Event,
        replay_status_fn=None,
        eval_worker=None,
    ) -> None:
        self.run_cfg, self.env_cfg, self.cfg = cfgs["run"], cfgs["env"], cfgs["learner"]
        self._actor_cfg = cfgs.get("actor")  # the actors' settings, for metrics.csv's schedule columns
        self.spec = spec
        self.source = source
        self.session = session
        self.run_id = run_id
        self.run_dir = Path(run_dir)
        self.stop = stop
        self.replay_status_fn = replay_status_fn
        torch.set_num_threads(self.cfg.torch_threads)
        keep_freed_heap()  # no page faults on each update's fresh tensors (common/threads.py)
        flush_denormals()
        self.device = resolve_device(self.cfg.device)
        self.synergy = self._make_synergy()
        reward_range = synergy_reward_range(self.cfg.synergy_weight, self.cfg.synergy_clip) if self.synergy else (-1.0, 0.0)
        self.agent = DDPG(
            spec.obs_dim, spec.goal_dim, spec.act_dim, spec.max_action, self.cfg, self.device, reward_range=reward_range
        )
        if self.synergy is not None:
            lo, hi = self.agent.clip_return
            print(
                f"[learner] synergy: {self.cfg.synergy_reward} reward from {self.cfg.synergy}, lambda "
                f"{self.cfg.synergy_weight}, normalise {self.cfg.synergy_normalize}, clip {self.cfg.synergy_clip}, "
                f"analytic gradient {self.cfg.synergy_gradient}; TD target clipped to [{lo:.4g}, {hi:.4g}]"
                + (f"; lambda annealed to 0 from {self.cfg.synergy_anneal_start} env steps over "
                   f"{self.cfg.synergy_anneal_steps}" if self.cfg.synergy_anneal_steps else ""),
                flush=True,
            )
        if self.cfg.twin_critics:
            print("[learner] twin critics (clipped double Q): the TD target takes the smaller of two target critics",
                  flush=True)
        # What LearnerConfig.precision resolved to on this machine ("auto" -> bf16 or fp32).
        self.precision = "bf16" if self.agent.compute_dtype == torch.bfloat16 else "fp32"
        self.o_norm = Normalizer(spec.obs_dim, self.cfg.norm_eps, self.cfg.clip_range)
        self.g_norm = Normalizer(spec.goal_dim, self.cfg.norm_eps, self.cfg.clip_range)
        self.norm_from_episodes = self.cfg.normalizer_source == "episodes"
        self._norm_rows_seen = False  # a reply carried rows (maybe 0 of them): the replay server knows the request
        self._batches_without_rows = 0
        if self.norm_from_episodes and getattr(source, "norm_rows", 0) <= 0:
            raise ValueError("normalizer_source 'episodes': the batch source must ask for normaliser rows "
                             "(norm_rows=LearnerConfig.norm_rows_per_reply())")
        if self.cfg.n_step > 1 and (getattr(source, "n_step", 1), getattr(source, "gamma", None)) != (
                self.cfg.n_step, self.cfg.gamma):
            raise ValueError(f"n_step {self.cfg.n_step}: the batch source must ask for the learner's n-step returns "
                             "(**LearnerConfig.request_extras())")
        self._one_step_batches = 0  # n_step > 1: batches that came without discounts (a replay server older than us)
        self.updates = 0
        self.policy_version = 0
        self.status = ReplayStatus()
        self.start_wall = time.monotonic()
        self.elapsed_offset = 0.0
        self.launch_offset_s = 0.0  # wall time of earlier launches of this run (a `coop train --resume`)
        self.env_steps_offset = 0
        # The replay server's env_steps in the last status seen. A replay server that restarts counts from its
        # snapshot (or 0): the drop moves into env_steps_offset, so the run's env_steps never go back.
        self._replay_seen = 0
        self._recount = False  # the next status may come from another replay server than _replay_seen's
        self.restarts = 0
        self._losses: list[tuple[float, float, float]] = []
        self._synergy_rows: list[tuple[float, float, int, float, float]] = []  # (sum r, sum r^2, n, bonus, f_joint loss)
        self._recent_losses = (float("nan"), float("nan"))
        self._lag = LagSummary()  # policy lags the replay server reported since the previous metrics row
        self._waiting_since: float | None = None  # when the learner began waiting for a replay server (None: not)
        self._rates_from = (time.monotonic(), 0, 0)  # (time, env_steps, updates) at the previous metrics row
        self.last_eval_success = float("nan")
        self.checkpoints = CheckpointStore(self.run_dir / "checkpoints", self.cfg.keep_checkpoints)
        self._best_success: float | None = None  # best periodic evaluation so far (read from best_policy.pt lazily)
        self.cadence = Cadence(self.cfg.checkpoint_every, self.cfg.checkpoint_every_s)
        self.lease = VersionLease(self.checkpoints.dir / "policy_version.lease")
        self._resumed_incarnation = 0
        self._phases = self.run_cfg.phases()  # --schedule: the learning rates' phases (common.schedule)
        self._phase = 0  # phases applied so far
        self._lr_settings: dict[str, float] = {}
        if self.cfg.resume:
            self._load(self.run_dir / "checkpoints" / "latest.pt")
        # Above every version a predecessor in this run directory may have published: VersionLease. (Actors follow a
        # new incarnation whatever its versions; the lease keeps versions rising within a run directory, which the
        # replay server's version checks and the policy-lag figures read.)
        self.policy_version = max(self.policy_version, self.lease.granted)
        # This start's incarnation (common.messages.new_incarnation): newer than every earlier learner's, including
        # the one of the checkpoint resumed from, so actors follow this learner whatever its versions.
        self.incarnation = new_incarnation(previous=self._resumed_incarnation)
        self.cadence.reset(self.updates, time.monotonic())
        self._weights_pub = session.declare_publisher(key_weights(run_id), congestion_control=zenoh.CongestionControl.BLOCK)
        self._stats_pub = session.declare_publisher(key_stats(run_id, "learner"))
        # What the learner turned away: batch replies (its source's), liveliness tokens.
        self.rejections = getattr(source, "rejections", None) or Rejections("learner")
        # The newest encoded Weights, for actors that join between two broadcasts (declared before the liveliness
        # token: an actor that sees the learner alive finds the queryable too).
        self._latest_weights: bytes | None = None
        self._weights_queryable = session.declare_queryable(
            key_weights_latest(run_id), guarded(self._on_weights_query, self.rejections, "weights_query")
        )
        self._token = session.liveliness().declare_token(key_alive(run_id, "learner"))
        self.actors = ActorsAlive(session, run_id, self.rejections)
        self.replay = ReplayWatch(session, run_id) if replay_status_fn is None else None
        self.evaluator = Evaluator(self.env_cfg.env, self.env_cfg.env_options(), self.run_cfg.eval_episodes,
                                   self.run_cfg.seed + 10_000, in_child=self.run_cfg.eval_process, say=self._say,
                                   worker=eval_worker)
        self.metrics = MetricsWriter(self.run_dir)

    # ------------------------------------------------------------------ weights
    def current_weights(self) -> Weights:
        return Weights(
            policy_version=self.policy_version,
            layers=self.agent.actor.numpy_layers(),
            obs_mean=self.o_norm.mean,
            obs_std=self.o_norm.std,
            goal_mean=self.g_norm.mean,
            goal_std=self.g_norm.std,
            max_action=self.spec.max_action,
            clip_obs=self.cfg.clip_obs,
            clip_range=self.cfg.clip_range,
            incarnation=self.incarnation,
            env_steps=self.env_steps,
        )

    def apply_schedule(self) -> str:
        """Put the learning rates of the --schedule phase the run is in into effect (at the first call after a
        phase's env step, a resume included); returns the change as logged ('' when none)."""
        phase = phase_at(self._phases, self.env_steps)
        if phase == self._phase:
            return ""
        self._phase = phase
        new = settings_at(self._phases, self.env_steps, "learner")
        base = {"lr_actor": float(self.cfg.lr_actor), "lr_critic": float(self.cfg.lr_critic)}
        self.agent.set_learning_rates(new.get("lr_actor", base["lr_actor"]), new.get("lr_critic", base["lr_critic"]))
        change = describe_change(self._lr_settings, new, base)
        self._lr_settings = new
        at = self._phases[phase - 1].at_env_steps if phase else 0
        self._say(f"[learner] schedule: phase {phase} (from {at} env steps) at {self.env_steps} env steps"
                  + (f": {change}" if change else ": no learner setting changes"))
        return change

    def publish_weights(self) -> Weights:
        self.policy_version += 1
        self.lease.reserve(self.policy_version)
        w = self.current_weights()
        payload = w.encode()
        self._latest_weights = payload  # one reference assignment: the queryable's thread reads it
        self._weights_pub.put(payload)
        return w

    def _on_weights_query(self, query: zenoh.Query) -> None:
        """Answer a query on weights/latest with the newest weights published (nothing before the first)."""
        payload = self._latest_weights
        if payload is not None:
            query.reply(key_weights_latest(self.run_id), payload)

    def _make_synergy(self) -> SynergyReward | None:
        """The synergy reward of LearnerConfig.synergy (None when off); the estimator file must match the run."""
        if not self.cfg.synergy:
            return None
        c = self.cfg
        return SynergyReward.from_file(
            c.synergy, self.env_cfg.env, self.spec.obs_dim, self.spec.act_dim, reward=c.synergy_reward,
            weight=c.synergy_weight, normalize=c.synergy_normalize, clip=c.synergy_clip, device=self.device,
            seed=self.run_cfg.seed,
        )

    # ------------------------------------------------------------------ one update
    def _inputs(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        c = self.cfg.clip_obs
        o = normalize(np.clip(obs, -c, c), self.o_norm.mean, self.o_norm.std, self.cfg.clip_range)
        g = normalize(np.clip(goal, -c, c), self.g_norm.mean, self.g_norm.std, self.cfg.clip_range)
        return np.concatenate([o, g], axis=-1)

    def synergy_weight_now(self) -> float:
        """The synergy lambda at the run's env steps (`annealed_weight`; the TD clip follows it in train_step)."""
        c = self.cfg
        return annealed_weight(c.synergy_weight, self.env_steps, c.synergy_anneal_start, c.synergy_anneal_steps)

    def train_step(self, batch: dict) -> None:
        c = self.cfg.clip_obs
        if self.norm_from_episodes:  # the new episodes' rows that came with this batch (none: nothing new)
            if "norm_obs" in batch:
                self._norm_rows_seen = True
                if len(batch["norm_obs"]):
                    self.o_norm.update(np.clip(batch["norm_obs"], -c, c))
                    self.g_norm.update(np.clip(batch["norm_goal"], -c, c))
            elif not self._norm_rows_seen:
                self._batches_without_rows += 1
                if self._batches_without_rows == WARN_AFTER_BATCHES:
                    print(f"[learner] warning: normalizer_source 'episodes' but no batch reply in {WARN_AFTER_BATCHES} "
                          "updates carried normaliser rows: is the replay server older than this learner? The "
                          "normaliser learns nothing until rows come", flush=True)
        else:
            self.o_norm.update(np.clip(batch["obs"], -c, c))
            self.g_norm.update(np.clip(batch["goal"], -c, c))
        dev = self.device
        og = torch.from_numpy(self._inputs(batch["obs"], batch["goal"])).to(dev)
        nog = torch.from_numpy(self._inputs(batch["next_obs"], batch["goal"])).to(dev)
        # Batches decoded from the wire are read-only views on the payload: copy the two small arrays torch keeps.
        act = torch.from_numpy(np.array(batch["actions"], np.float32)).to(dev)
        rew = torch.from_numpy(np.array(batch["rewards"], np.float32)).to(dev)
        discounts = None  # n-step returns: gamma^n' per row; one-step batches: gamma
        if "discounts" in batch:
            discounts = torch.from_numpy(np.array(batch["discounts"], np.float32)).to(dev)
        elif self.cfg.n_step > 1:
            self._one_step_batches += 1
            if self._one_step_batches == WARN_AFTER_BATCHES:
                print(f"[learner] warning: n_step {self.cfg.n_step} but {WARN_AFTER_BATCHES} batches came as one-step "
                      "transitions (no discounts): is the replay server older than this learner? They are trained "
                      "as one-step transitions", flush=True)
        actor_bonus = None
        if self.synergy is not None:
            # Raw observations (obs, actions and next_obs are real; HER relabelled goals and rewards only). r_int
            # comes from f_joint as it was before this batch; then f_joint takes one step on the batch.
            obs_raw = torch.from_numpy(np.array(batch["obs"], np.float32)).to(dev)
            next_raw = torch.from_numpy(np.array(batch["next_obs"], np.float32)).to(dev)
            step = self.synergy.update(obs_raw, act, next_raw)
            weight = self.synergy_weight_now()
            # The TD clip follows the reward range in effect: an annealed lambda shrinks it back towards [-1/(1-g), 0]
            # (a range left open above the returns that exist lets the critic overestimate into it).
            self.agent.clip_return = self.synergy.return_range(self.cfg.gamma, weight)
            rew = mix_rewards(rew, step.bonus, weight)
            r_sum = float(step.r_int.sum())
            self._synergy_rows.append(
                (r_sum, float(step.r_int.square().sum()), int(step.r_int.numel()),
                 weight * float(step.bonus.mean()), step.joint_loss)
            )
            if self.cfg.synergy_gradient:
                synergy = self.synergy
                actor_bonus = lambda pi: weight * synergy.actor_term(obs_raw, pi)  # noqa: E731
        r = self.agent.update(og, act, rew, nog, actor_bonus=actor_bonus, discounts=discounts)
        self._losses.append((r.critic_loss, r.actor_loss, r.q_mean))
        self._recent_losses = (r.critic_loss, r.actor_loss)
        self.updates += 1
        if self.updates % self.cfg.target_update_every == 0:
            self.agent.update_targets()
        if self.updates % self.cfg.publish_every == 0:
            self.publish_weights()

    # ------------------------------------------------------------------ the loop
    @property
    def env_steps(self) -> int:
        """Env steps of the whole run: the replay server's count (the highest seen) plus what earlier replay servers
        counted (`carry_env_steps`)."""
        return self.env_steps_offset + self._replay_seen

    def wall_time(self) -> float:
        """Seconds since the job was launched (`coop train` passes its launch time; a resumed run adds the time of
        its earlier launches), else since this learner began (plus a resumed checkpoint's time)."""
        if self.run_cfg.launch_time > 0:
            return self.launch_offset_s + time.time() - self.run_cfg.launch_time
        return self.elapsed_offset + time.monotonic() - self.start_wall

    def _take_status(self, status: ReplayStatus) -> None:
        if self.replay is not None and self.replay.returned:
            self._recount, self.replay.returned = True, False
        self.env_steps_offset, self._replay_seen = carry_env_steps(
            self.env_steps_offset, self._replay_seen, status.env_steps, self._recount
        )
        self._recount = False
        self.status = status
        self._lag.merge(status.lag())

    def _check_replay(self, now: float, notice: list[float]) -> None:
        """A visible line when the learner starts waiting for a replay server, every 10 s while it waits and when one
        is back; ReplayTimeout after replay_wait_s without one."""
        if self.replay is None:
            return
        missing = self.replay.missing_for(now)
        if missing <= 0:
            if self._waiting_since is not None:
                self._say(f"[learner] a replay server is alive again after {now - self._waiting_since:.1f} s of "
                          "waiting: training goes on")
                self._waiting_since = None
            notice[0] = 10.0
            return
        wait_s = self.cfg.replay_wait_s
        limit = f"up to {wait_s:g} s" if wait_s > 0 else "for ever"
        if self._waiting_since is None:
            self._waiting_since = now - missing
            why = "the replay server is gone" if self.replay.was_lost else "no replay server alive yet"
            self._say(f"[learner] waiting for a replay server of run {self.run_id!r}: {why} (waiting {limit}, "
                      "--replay-wait-s)")
        if wait_s > 0 and missing >= wait_s:
            raise ReplayTimeout(f"replay_wait_s: no replay server alive for run {self.run_id!r} for {wait_s:g} s "
                                "(start `coop replay` with the same --run-id where this learner reaches it, or raise "
                                "--replay-wait-s)")
        if missing >= notice[0]:
            self._say(f"[learner] waiting for a replay server: none alive for {missing:.0f} s (waiting {limit}, "
                      "--replay-wait-s)")
            notice[0] += 10.0

    def waiting_for(self, now: float | None = None) -> tuple[str, float]:
        """What the learner waits for ('replay', or '' when nothing) and for how many seconds."""
        if self.replay is None:
            return "", 0.0
        missing = self.replay.missing_for(time.monotonic() if now is None else now)
        return ("replay", missing) if missing > 0 else ("", 0.0)

    @staticmethod
    def _say(line: str) -> None:
        """Print one line; a broken stdout (the launcher died and took the pipe) is not an error."""
        try:
            print(line, flush=True)
        except (OSError, ValueError):
            pass

    def run(self) -> None:
        flush_denormals()  # the flag is per thread: set it in the thread that trains
        run = self.run_cfg
        self.publish_weights()
        next_eval = (self.env_steps // run.eval_every + 1) * run.eval_every
        self._rates_from = (time.monotonic(), self.env_steps, self.updates)
        next_log = time.monotonic() + run.log_every_s
        next_stats = 0.0
        notice = [10.0]  # seconds without a replay server at which the next waiting message is printed
        try:
            while not self.stop.is_set():
                got = self.source.next_batch(timeout=0.2)
                if got is not None:
                    batch, status = got
                    self._take_status(status)
                    self.apply_schedule()
                    self.train_step(batch)
                elif self.replay_status_fn is not None:
                    self._take_status(self.replay_status_fn())
                    self.apply_schedule()
                now = time.monotonic()
                self._check_replay(now, notice)
                if self.cadence.due(self.updates, now):
                    self.save_checkpoint(numbered=True)
                if self.env_steps >= next_eval and self.env_steps < run.total_env_steps:
                    self.evaluator.submit(
                        _EvalJob(self.env_steps, self.policy_version, self.current_weights(), self._eval_seed(), self.wall_time())
                    )
                    next_eval = (self.env_steps // run.eval_every + 1) * run.eval_every
                self._drain_evaluations()
                if 0.0 < run.stop_at_success <= self.last_eval_success:  # nan (no evaluation yet) compares False
                    self._say(f"[learner] evaluation success {self.last_eval_success:.2f} >= --stop-at-success "
                              f"{run.stop_at_success:g} at {self.env_steps} env steps: finishing")
                    break
                if now >= next_log:
                    self._row(self.env_steps, self.policy_version, None)
                    next_log = now + run.log_every_s
                if now >= next_stats:
                    self._publish_stats()
                    next_stats = now + 1.0
                if self.env_steps >= run.total_env_steps:
                    break
        except ReplayTimeout as e:
            self._say(f"[learner] {e}: checkpointing and exiting")
            try:
                self._row(self.env_steps, self.policy_version, None)
            finally:
                self.save_checkpoint(numbered=True)
            raise
        self.finish()

    def _eval_seed(self) -> int:
        return self.run_cfg.seed * 1_000_003 + 10_000 + self.env_steps

    def _drain_evaluations(self) -> None:
        while not self.evaluator.results.empty():
            job, res = self.evaluator.results.get()
            self._row(job.env_steps, job.policy_version, res, wall_time_s=job.wall_time_s)
            self.keep_best(job.weights, job.env_steps, res)

    @property
    def best_policy_path(self) -> Path:
        return self.run_dir / "checkpoints" / BEST_POLICY

    def keep_best(self, weights: Weights, env_steps: int, res: EvalResult) -> bool:
        """Write the evaluated policy to checkpoints/best_policy.pt when its periodic evaluation beat every earlier one
        of the run (a restarted learner reads the file's score back): the policy a curve's peak was measured on,
        for `coop eval --checkpoint` on fresh episodes. The latest checkpoint is often in a dip by then, and the
        numbered ones are kept by time, not by score. True when written."""
        if self._best_success is None:
            self._best_success = read_best_success(self.best_policy_path)
        if not res.success_rate > self._best_success:
            return False
        state = {
            "kind": BEST_POLICY_KIND, "weights": weights.encode(), "policy_version": int(weights.policy_version),
            "env_steps": int(env_steps), "eval_success": float(res.success_rate), "eval_episodes": int(res.episodes),
            "env": self.env_cfg.env, "env_options": self.env_cfg.env_options(), "spec": self.spec.__dict__,
        }
        buf = io.BytesIO()
        torch.save(to_plain(state), buf)  # read back with weights_only=True
        atomic_write_bytes(self.best_policy_path, buf.getvalue())
        self._best_success = float(res.success_rate)
        return True

    def finish(self) -> None:
        """Final evaluation (synchronous), final row, checkpoint, then tell every component to stop.

        When stopped by a signal (Ctrl-C, SIGTERM, SIGHUP, the launcher's death) the checkpoint comes first and the
        final row carries no evaluation, so the process exits within the launcher's grace period whatever the
        environment's speed. Whatever fails in the evaluation or the row, the checkpoint is written."""
        interrupted = self.stop.is_set()
        if interrupted:
            self.save_checkpoint(numbered=True)
            self._row(self.env_steps, self.policy_version, None, final=True)
        else:
            try:
                w = self.publish_weights()
                self.evaluator.wait_idle(timeout=120.0)
                self._drain_evaluations()
                res = self.evaluator.evaluate_now(w, self._eval_seed())
                self._row(self.env_steps, self.policy_version, res, final=True)
                self.keep_best(w, self.env_steps, res)
            finally:
                self.save_checkpoint(numbered=True)
        self._publish_stats()
        reason = "interrupted" if interrupted else "budget reached"
        self.session.put(key_control(self.run_id), Control("stop", reason).encode())

    def _row(self, env_steps: int, version: int, res: EvalResult | None, final: bool = False,
             wall_time_s: float | None = None) -> None:
        """Append one metrics.csv row; rates are measured since the previous row."""
        now = time.monotonic()
        t0, steps0, updates0 = self._rates_from
        dt = max(1e-9, now - t0)
        losses = np.array(self._losses) if self._losses else np.full((1, 3), np.nan)
        self._losses = []
        row = {
            "wall_time_s": round(self.wall_time() if wall_time_s is None else wall_time_s, 3),
            "env_steps": env_steps,
            "episodes": self.status.episodes,
            "updates": self.updates,
            "policy_version": version,
            "eval_success": res.success_rate if res else None,
            "train_success": self.status.train_success,
            "critic_loss": float(np.nanmean(losses[:, 0])) if self._finite(losses[:, 0]) else None,
            "actor_loss": float(np.nanmean(losses[:, 1])) if self._finite(losses[:, 1]) else None,
            "q_mean": float(np.nanmean(losses[:, 2])) if self._finite(losses[:, 2]) else None,
            "replay_size": self.status.size,
            "env_steps_per_s": round((self.env_steps - steps0) / dt, 2),
            "updates_per_s": round((self.updates - updates0) / dt, 2),
            "actors_alive": self.actors.count,
            "eval_return": res.mean_return if res else None,
            "eval_episodes": res.episodes if res else None,
            "eval_robosuite_success": res.flag_rate("robosuite_success") if res else None,
            "replay_rejected": self.status.rejected,
            "final": int(final),
            **self._synergy_columns(),
            **self._schedule_columns(),
            "restarts": self._read_restarts(),
            **self._lag.take().columns(),
        }
        if res is not None:
            self.last_eval_success = res.success_rate
        self.metrics.write(row)
        self._print_progress(row)
        self._rates_from = (now, self.env_steps, self.updates)

    def _schedule_columns(self) -> dict:
        """The settings in effect at the row: the optimisers' learning rates (as they are, a resumed schedule
        included) and the actors' exploration and grasped-start share (their config with the --schedule phase's
        changes applied, as the actors apply them from the env steps the weights carry)."""
        lr_actor, lr_critic = self.agent.learning_rates()
        out = {"lr_actor": lr_actor, "lr_critic": lr_critic}
        actor = self._actor_cfg
        scheduled = settings_at(self._phases, self.env_steps, "actor")
        for key in ("noise_eps", "random_eps", "grasp_start_prob"):
            base = getattr(actor, key, None) if actor is not None else None
            out[key] = scheduled.get(key, base)
        return out

    def _synergy_columns(self) -> dict:
        """The row's synergy columns over the updates since the previous row (all None when synergy is off)."""
        rows, self._synergy_rows = self._synergy_rows, []
        out = dict.fromkeys(
            ("synergy_reward_mean", "synergy_reward_std", "synergy_bonus_mean", "synergy_scale", "f_joint_loss",
             "synergy_weight")
        )
        if self.synergy is None:
            return out
        out["synergy_scale"] = self.synergy.scale
        out["synergy_weight"] = self.synergy_weight_now()
        if not rows:
            return out
        a = np.array(rows, dtype=np.float64)
        n = a[:, 2].sum()
        mean = a[:, 0].sum() / n
        out["synergy_reward_mean"] = float(mean)
        out["synergy_reward_std"] = float(np.sqrt(max(0.0, a[:, 1].sum() / n - mean**2)))
        out["synergy_bonus_mean"] = float(a[:, 3].mean())
        out["f_joint_loss"] = float(np.nanmean(a[:, 4])) if self._finite(a[:, 4]) else None
        return out
    def _read_restarts(self) -> int:
        """Component restarts by `coop train` (RUN_DIR/supervisor.json, written by the launcher)."""
        self.restarts = max(self.restarts, read_restarts(self.run_dir))
        return self.restarts

    @staticmethod
    def _finite(x: np.ndarray) -> bool:
        return bool(np.isfinite(x).any())

    def _print_progress(self, row: dict) -> None:
        fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
        keys = ("wall_time_s", "env_steps", "updates", "policy_version", "eval_success", "train_success", "critic_loss",
                "env_steps_per_s", "updates_per_s", "actors_alive", "restarts", "final")
        self._say(f"[learner] total_env_steps={self.run_cfg.total_env_steps} " + " ".join(f"{k}={fmt(row[k])}" for k in keys))

    def _publish_stats(self) -> None:
        values = {
            "updates": self.updates,
            "policy_version": self.policy_version,
            "incarnation": self.incarnation,
            "env_steps": self.env_steps,
            "total_env_steps": self.run_cfg.total_env_steps,
            "eval_success": self.last_eval_success,
            "critic_loss": self._recent_losses[0],
            "actor_loss": self._recent_losses[1],
            "wall_time_s": self.wall_time(),
            "device": str(self.device),
            "precision": self.precision,
            "restarts": self.restarts,
        }
        waiting, waited = self.waiting_for()
        values["waiting_for"], values["waiting_s"] = waiting, round(waited, 1)
        if hasattr(self.source, "replies_via_shm"):  # a ZenohBatchSource: how the batches travel
            values["batch_replies"] = self.source.replies
            values["batch_replies_via_shm"] = self.source.replies_via_shm
        values.update(self.rejections.stats_values())
        self._stats_pub.put(Stats("learner", "0", values).encode())

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, numbered: bool = False) -> Path:
        state = {
            "agent": self.agent.state_dict(),
            "o_norm": self.o_norm.state_dict(),
            "g_norm": self.g_norm.state_dict(),
            "updates": self.updates,
            "policy_version": self.policy_version,
            "env_steps": self.env_steps,
            "wall_time_s": self.wall_time(),
            "spec": self.spec.__dict__,
            "env": self.env_cfg.env,
            "env_options": self.env_cfg.env_options(),
            "learner_cfg": self.cfg.__dict__,
            "synergy": self.synergy.state_dict() if self.synergy is not None else None,
        }
        state.update(self._continuation_state())
        path = self.checkpoints.save(state, self.env_steps, numbered=numbered)
        self.cadence.reset(self.updates, time.monotonic())
        return path

    def _continuation_state(self) -> dict:
        """What a resumed learner needs beyond the networks to carry on exactly: RNG states (torch, numpy, Python, and
        the in-process replay sampler's), the counters' offsets and the launch it belongs to."""
        rng = rng_state()
        sampler_state = getattr(self.source, "rng_state", None)
        if callable(sampler_state):
            rng["sampler"] = sampler_state()
        return {
            "rng": rng,
            "env_steps_offset": self.env_steps_offset,
            "replay_env_steps_seen": self._replay_seen,
            "launch_time": self.run_cfg.launch_time,
            "launch_offset_s": self.launch_offset_s,
            "restarts": self.restarts,
            "incarnation": self.incarnation,
            "saved_at": time.time(),
        }

    def _load(self, path: Path) -> None:
        """Resume from `path` (latest.pt) or, when it is unreadable, the newest readable checkpoint beside it."""
        state, path = self.checkpoints.load_newest(map_location=self.device, log=self._say)
        self._say(f"[learner] resuming from {path}: updates={state['updates']} policy_version={state['policy_version']} "
                  f"env_steps={state.get('env_steps', 0)}")
        for line in self.agent.load_state_dict(state["agent"]):
            self._say(f"[learner] resume: {line}")
        self.o_norm.load_state_dict(to_numpy(state["o_norm"]))
        self.g_norm.load_state_dict(to_numpy(state["g_norm"]))
        self.updates = int(state["updates"])
        self.policy_version = int(state["policy_version"])
        self.elapsed_offset = float(state.get("wall_time_s", 0.0))
        self.env_steps_offset = int(state.get("env_steps", 0))
        if self.synergy is not None:
            if state.get("synergy"):
                self.synergy.load_state_dict(state["synergy"])
            else:
                print(f"[learner] resume: {path} has no synergy state; f_joint and the r_int scale start fresh", flush=True)
        self._restore_continuation(state)

    def _restore_continuation(self, state: dict) -> None:
        restore_rng(state.get("rng"))
        sampler = (state.get("rng") or {}).get("sampler")
        if sampler is not None and callable(getattr(self.source, "set_rng_state", None)):
            self.source.set_rng_state(sampler)
        if "env_steps_offset" in state:  # older checkpoints: the replay server counted from 0 after a resume
            self.env_steps_offset = int(state["env_steps_offset"])
            self._replay_seen = int(state["replay_env_steps_seen"])
        self._recount = True  # the replay server may not be the one this checkpoint saw
        same_launch = self.run_cfg.launch_time > 0 and state.get("launch_time") == self.run_cfg.launch_time
        # A learner restarted within one `coop train` launch keeps that launch's clock; a new launch adds the time
        # the run had when it stopped.
        self.launch_offset_s = float(state.get("launch_offset_s", 0.0)) if same_launch else self.elapsed_offset
        self.restarts = int(state.get("restarts", 0))
        self._resumed_incarnation = int(state.get("incarnation", 0))

    def close(self) -> None:
        self.evaluator.close(timeout=2.0 if self.stop.is_set() else 10.0)
        self.agent.close()  # the parallel update's worker thread, if any
        self.metrics.close()
        self.actors.close()
        if self.replay is not None:
            self.replay.close()
        for e in (self._weights_queryable, self._weights_pub, self._stats_pub, self._token):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001
                pass


BEST_POLICY = "best_policy.pt"  # in RUN_DIR/checkpoints: the policy of the run's best periodic evaluation
BEST_POLICY_KIND = "best_policy"


def read_best_success(path: Path) -> float:
    """The evaluation success recorded in a best-policy file; -1 when there is none (or it cannot be read)."""
    try:
        return float(load_plain(path)["eval_success"])
    except (OSError, KeyError, TypeError, ValueError, RuntimeError, EOFError):
        return -1.0


def weights_from_checkpoint(path: str | Path) -> tuple[Weights, dict]:
    """The actor and normaliser of a checkpoint as broadcast `Weights`, plus the checkpoint's metadata. A best-policy
    file (`Learner.keep_best`) holds the `Weights` as they were evaluated. Read with weights_only=True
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
    on, gn = Normalizer(spec["obs_dim"], lc["norm_eps"], lc["clip_range"]), Normalizer(spec["goal_dim"], lc["norm_eps"], lc["clip_range"])
    on.load_state_dict(to_numpy(state["o_norm"]))
    gn.load_state_dict(to_numpy(state["g_norm"]))
    w = Weights(state["policy_version"], actor.numpy_layers(), on.mean, on.std, gn.mean, gn.std, spec["max_action"], lc["clip_obs"], lc["clip_range"])
    return w, state
