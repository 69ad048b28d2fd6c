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

Its collaborators, each in its own module: the batches (learner/batch_source.py, `BatchSource`), the DDPG update
(learner/ddpg.py), the synergy reward (learner/synergy.py), weights to the actors (learner/publishing.py),
evaluations (learner/evaluator.py), the wire's liveliness (learner/watches.py), the run's env-step count
(learner/env_steps.py), metrics rows (learner/tallies.py, learner/metrics.py), checkpoints (learner/checkpoints.py)
and the best policy (learner/policy_files.py).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import torch
import zenoh

from common.envs import EnvSpec
from common.evaluation import EvalResult
from common.log import get_logger
from common.messages import Control, ReplayStatus, Stats, Weights, key_alive, key_control, key_stats, new_incarnation
from common.normalizer import Normalizer, normalize
from common.policy_lag import LagSummary
from common.runfiles import read_restarts
from common.schedule import ScheduleFollower
from common.threads import keep_freed_heap
from learner.batch_source import BatchSource
from learner.checkpoints import Cadence, CheckpointStore, VersionLease, restore_rng, rng_state, to_numpy
from learner.ddpg import DDPG
from learner.env_steps import RunClock, RunEnvSteps
from learner.evaluator import EvalJob, Evaluator
from learner.metrics import MetricsWriter
from learner.policy_files import BEST_POLICY, BestPolicy
from learner.publishing import WeightsPublisher
from learner.synergy import SynergyReward, annealed_weight, mix_rewards
from learner.synergy import reward_range as synergy_reward_range
from learner.tallies import LossTally, SynergyTally, schedule_columns
from learner.watches import ActorsAlive, ReplayTimeout, ReplayWatch

LOG = get_logger("learner")
WARN_AFTER_BATCHES = 200  # batches without the normaliser rows or n-step discounts asked for before the learner says so


def flush_denormals() -> bool:
    """Treat subnormal floats as zero in this thread's CPU arithmetic (x86 FTZ/DAZ; False where unsupported).

    Adam's moment estimates of weights whose gradients are (nearly) always zero -- dead ReLU units, constant input
    features -- decay into the subnormal range, where x86 arithmetic is 10-100x slower: 44% of the optimiser moments
    of a FetchPush run were subnormal, and the fused Adam step took 8.6 ms instead of 0.6 ms. Values below 1.2e-38
    move no weight (Adam divides them by sqrt(v) + 1e-8), so flushing them changes nothing but the speed."""
    return bool(torch.set_flush_denormal(True))


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device: {name} requested but torch finds no CUDA device")
    return torch.device(name)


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
        self._log_setup()
        # What LearnerConfig.precision resolved to on this machine ("auto" -> bf16 or fp32).
        self.precision = "bf16" if self.agent.compute_dtype == torch.bfloat16 else "fp32"
        self.o_norm = Normalizer(spec.obs_dim, self.cfg.norm_eps, self.cfg.clip_range)
        self.g_norm = Normalizer(spec.goal_dim, self.cfg.norm_eps, self.cfg.clip_range)
        self.norm_from_episodes = self.cfg.normalizer_source == "episodes"
        self._check_source()
        self._norm_rows_seen = False  # a reply carried rows (maybe 0 of them): the replay server knows the request
        self._batches_without_rows = 0
        self._one_step_batches = 0  # n_step > 1: batches that came without discounts (a replay server older than us)
        self.updates = 0
        self.policy_version = 0
        self.status = ReplayStatus()
        self.steps = RunEnvSteps()  # the run's env steps: the replay server's count, carried across its restarts
        self.clock = RunClock(self.run_cfg.launch_time)
        self.restarts = 0
        self.losses = LossTally()
        self.synergy_tally = SynergyTally()
        self._lag = LagSummary()  # policy lags the replay server reported since the previous metrics row
        self._rates_from = (time.monotonic(), 0, 0)  # (time, env_steps, updates) at the previous metrics row
        self.last_eval_success = float("nan")
        self.checkpoints = CheckpointStore(self.run_dir / "checkpoints", self.cfg.keep_checkpoints)
        self.best = BestPolicy(self.checkpoints.dir / BEST_POLICY, {
            "env": self.env_cfg.env, "env_options": self.env_cfg.env_options(), "spec": self.spec.__dict__})
        self.cadence = Cadence(self.cfg.checkpoint_every, self.cfg.checkpoint_every_s)
        self._resumed_incarnation = 0
        # --schedule: the learning rates' phases (common.schedule)
        self.schedule = ScheduleFollower(self.run_cfg.phases(), "learner",
                                         {"lr_actor": float(self.cfg.lr_actor), "lr_critic": float(self.cfg.lr_critic)})
        if self.cfg.resume:
            self._load()
        lease = VersionLease(self.checkpoints.dir / "policy_version.lease")
        # Above every version a predecessor in this run directory may have published: VersionLease. (Actors follow a
        # new incarnation whatever its versions; the lease keeps versions rising within a run directory, which the
        # replay server's version checks and the policy-lag figures read.)
        self.policy_version = max(self.policy_version, lease.granted)
        # This start's incarnation (common.messages.new_incarnation): newer than every earlier learner's, including
        # the one of the checkpoint resumed from, so actors follow this learner whatever its versions.
        self.incarnation = new_incarnation(previous=self._resumed_incarnation)
        self.cadence.reset(self.updates, time.monotonic())
        # What the learner turned away: batch replies (its source's), liveliness tokens, weights queries.
        self.rejections = source.rejections
        self.weights_out = WeightsPublisher(session, run_id, lease, self.rejections)
        self._stats_pub = session.declare_publisher(key_stats(run_id, "learner"))
        self._token = session.liveliness().declare_token(key_alive(run_id, "learner"))
        self.actors = ActorsAlive(session, run_id, self.rejections)
        self.replay = (ReplayWatch(session, run_id, self.cfg.replay_wait_s, LOG.info)
                       if replay_status_fn is None else None)
        self.evaluator = Evaluator(self.env_cfg.env, self.env_cfg.env_options(), self.run_cfg.eval_episodes,
                                   self.run_cfg.seed + 10_000, in_child=self.run_cfg.eval_process, say=LOG.info,
                                   worker=eval_worker)
        self.metrics = MetricsWriter(self.run_dir)

    def _log_setup(self) -> None:
        c = self.cfg
        if self.synergy is not None:
            lo, hi = self.agent.clip_return
            LOG.info(
                f"[learner] synergy: {c.synergy_reward} reward from {c.synergy}, lambda {c.synergy_weight}, normalise "
                f"{c.synergy_normalize}, clip {c.synergy_clip}, analytic gradient {c.synergy_gradient}; TD target "
                f"clipped to [{lo:.4g}, {hi:.4g}]"
                + (f"; lambda annealed to 0 from {c.synergy_anneal_start} env steps over {c.synergy_anneal_steps}"
                   if c.synergy_anneal_steps else ""))
        if c.twin_critics:
            LOG.info("[learner] twin critics (clipped double Q): the TD target takes the smaller of two target critics")

    def _check_source(self) -> None:
        """The batch source must ask for what this learner trains on (normaliser rows, n-step returns)."""
        if self.norm_from_episodes and self.source.norm_rows <= 0:
            raise ValueError("normalizer_source 'episodes': the batch source must ask for normaliser rows "
                             "(norm_rows=LearnerConfig.norm_rows_per_reply())")
        if self.cfg.n_step > 1 and (self.source.n_step, self.source.gamma) != (self.cfg.n_step, self.cfg.gamma):
            raise ValueError(f"n_step {self.cfg.n_step}: the batch source must ask for the learner's n-step returns "
                             "(**LearnerConfig.request_extras())")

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

    def publish_weights(self) -> Weights:
        self.policy_version += 1
        w = self.current_weights()
        self.weights_out.publish(w)
        return w

    def apply_schedule(self) -> str:
        """Put the learning rates of the --schedule phase the run is in into effect (at the first call after a
        phase's env step, a resume included); returns the change as logged ('' when none)."""
        got = self.schedule.step(self.env_steps)
        if got is None:
            return ""
        phase, _, change, at = got
        lr = self.schedule.effective()
        self.agent.set_learning_rates(lr["lr_actor"], lr["lr_critic"])
        LOG.info(f"[learner] schedule: phase {phase} (from {at} env steps) at {self.env_steps} env steps"
                  + (f": {change}" if change else ": no learner setting changes"))
        return change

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

    def _update_normalisers(self, batch: dict) -> None:
        c = self.cfg.clip_obs
        if not self.norm_from_episodes:
            self.o_norm.update(np.clip(batch["obs"], -c, c))
            self.g_norm.update(np.clip(batch["goal"], -c, c))
        elif "norm_obs" in batch:  # the new episodes' rows that came with this batch (none: nothing new)
            self._norm_rows_seen = True
            if len(batch["norm_obs"]):
                self.o_norm.update(np.clip(batch["norm_obs"], -c, c))
                self.g_norm.update(np.clip(batch["norm_goal"], -c, c))
        elif not self._norm_rows_seen:
            self._batches_without_rows += 1
            if self._batches_without_rows == WARN_AFTER_BATCHES:
                LOG.info(f"[learner] warning: normalizer_source 'episodes' but no batch reply in {WARN_AFTER_BATCHES} "
                          "updates carried normaliser rows: is the replay server older than this learner? The "
                          "normaliser learns nothing until rows come")

    def _discounts(self, batch: dict) -> torch.Tensor | None:
        """n-step returns: gamma^n' per row; one-step batches: None (the update uses gamma)."""
        if "discounts" in batch:
            return torch.from_numpy(np.array(batch["discounts"], np.float32)).to(self.device)
        if self.cfg.n_step > 1:
            self._one_step_batches += 1
            if self._one_step_batches == WARN_AFTER_BATCHES:
                LOG.info(f"[learner] warning: n_step {self.cfg.n_step} but {WARN_AFTER_BATCHES} batches came as "
                          "one-step transitions (no discounts): is the replay server older than this learner? They "
                          "are trained as one-step transitions")
        return None

    def _add_synergy(self, batch: dict, act: torch.Tensor, rew: torch.Tensor):
        """(rewards with lambda * bonus added, the analytic-gradient actor term or None). Raw observations (obs,
        actions and next_obs are real; HER relabelled goals and rewards only). r_int comes from f_joint as it was
        before this batch; then f_joint takes one step on the batch."""
        dev = self.device
        obs_raw = torch.from_numpy(np.array(batch["obs"], np.float32)).to(dev)
        next_raw = torch.from_numpy(np.array(batch["next_obs"], np.float32)).to(dev)
        step = self.synergy.update(obs_raw, act, next_raw)
        weight = self.synergy_weight_now()
        # The TD clip follows the reward range in effect: an annealed lambda shrinks it back towards [-1/(1-g), 0]
        # (a range left open above the returns that exist lets the critic overestimate into it).
        self.agent.clip_return = self.synergy.return_range(self.cfg.gamma, weight)
        self.synergy_tally.add(float(step.r_int.sum()), float(step.r_int.square().sum()), int(step.r_int.numel()),
                               weight * float(step.bonus.mean()), step.joint_loss)
        actor_bonus = None
        if self.cfg.synergy_gradient:
            synergy = self.synergy
            actor_bonus = lambda pi: weight * synergy.actor_term(obs_raw, pi)  # noqa: E731
        return mix_rewards(rew, step.bonus, weight), actor_bonus

    def train_step(self, batch: dict) -> None:
        self._update_normalisers(batch)
        dev = self.device
        og = torch.from_numpy(self._inputs(batch["obs"], batch["goal"])).to(dev)
        nog = torch.from_numpy(self._inputs(batch["next_obs"], batch["goal"])).to(dev)
        # Batches decoded from the wire are read-only views on the payload: copy the two small arrays torch keeps.
        act = torch.from_numpy(np.array(batch["actions"], np.float32)).to(dev)
        rew = torch.from_numpy(np.array(batch["rewards"], np.float32)).to(dev)
        discounts = self._discounts(batch)
        actor_bonus = None
        if self.synergy is not None:
            rew, actor_bonus = self._add_synergy(batch, act, rew)
        r = self.agent.update(og, act, rew, nog, actor_bonus=actor_bonus, discounts=discounts)
        self.losses.add(r.critic_loss, r.actor_loss, r.q_mean)
        self.updates += 1
        if self.updates % self.cfg.target_update_every == 0:
            self.agent.update_targets()
        if self.updates % self.cfg.publish_every == 0:
            self.publish_weights()

    # ------------------------------------------------------------------ the loop
    @property
    def env_steps(self) -> int:
        """Env steps of the whole run: the replay server's count (the highest seen) plus what earlier replay servers
        counted (learner/env_steps.py)."""
        return self.steps.value

    def wall_time(self) -> float:
        return self.clock.now()

    def _take_status(self, status: ReplayStatus) -> None:
        returned = self.replay is not None and self.replay.returned
        if returned:
            self.replay.returned = False
        self.steps.take(status.env_steps, new_server=returned)
        self.status = status
        self._lag.merge(status.lag())
        self.apply_schedule()

    def waiting_for(self, now: float | None = None) -> tuple[str, float]:
        """What the learner waits for ('replay', or '' when nothing) and for how many seconds."""
        if self.replay is None:
            return "", 0.0
        return self.replay.waiting_for(time.monotonic() if now is None else now)

    def run(self) -> None:
        flush_denormals()  # the flag is per thread: set it in the thread that trains
        run = self.run_cfg
        self.publish_weights()
        next_eval = (self.env_steps // run.eval_every + 1) * run.eval_every
        self._rates_from = (time.monotonic(), self.env_steps, self.updates)
        next_log = time.monotonic() + run.log_every_s
        next_stats = 0.0
        try:
            while not self.stop.is_set():
                got = self.source.next_batch(timeout=0.2)
                if got is not None:
                    batch, status = got
                    self._take_status(status)
                    self.train_step(batch)
                elif self.replay_status_fn is not None:
                    self._take_status(self.replay_status_fn())
                now = time.monotonic()
                if self.replay is not None:
                    self.replay.check(now)  # says so while no replay server is alive; ReplayTimeout after the wait
                if self.cadence.due(self.updates, now):
                    self.save_checkpoint(numbered=True)
                if self.env_steps >= next_eval and self.env_steps < run.total_env_steps:
                    self.evaluator.submit(EvalJob(self.env_steps, self.policy_version, self.current_weights(),
                                                  self._eval_seed(), self.wall_time()))
                    next_eval = (self.env_steps // run.eval_every + 1) * run.eval_every
                self._drain_evaluations()
                if 0.0 < run.stop_at_success <= self.last_eval_success:  # nan (no evaluation yet) compares False
                    LOG.info(f"[learner] evaluation success {self.last_eval_success:.2f} >= --stop-at-success "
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
            LOG.info(f"[learner] {e}: checkpointing and exiting")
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
            self.best.offer(job.weights, job.env_steps, res)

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
                self.best.offer(w, self.env_steps, res)
            finally:
                self.save_checkpoint(numbered=True)
        self._publish_stats()
        reason = "interrupted" if interrupted else "budget reached"
        self.session.put(key_control(self.run_id), Control("stop", reason).encode())

    # ------------------------------------------------------------------ numbers out
    def _row(self, env_steps: int, version: int, res: EvalResult | None, final: bool = False,
             wall_time_s: float | None = None) -> None:
        """Append one metrics.csv row; rates are measured since the previous row."""
        now = time.monotonic()
        t0, steps0, updates0 = self._rates_from
        dt = max(1e-9, now - t0)
        synergy_on = self.synergy is not None
        row = {
            "wall_time_s": round(self.wall_time() if wall_time_s is None else wall_time_s, 3),
            "env_steps": env_steps,
            "episodes": self.status.episodes,
            "updates": self.updates,
            "policy_version": version,
            "eval_success": res.success_rate if res else None,
            "train_success": self.status.train_success,
            **self.losses.take(),
            "replay_size": self.status.size,
            "env_steps_per_s": round((self.env_steps - steps0) / dt, 2),
            "updates_per_s": round((self.updates - updates0) / dt, 2),
            "actors_alive": self.actors.count,
            "eval_return": res.mean_return if res else None,
            "eval_episodes": res.episodes if res else None,
            "eval_robosuite_success": res.flag_rate("robosuite_success") if res else None,
            "replay_rejected": self.status.rejected,
            "final": int(final),
            **self.synergy_tally.take(self.synergy.scale if synergy_on else None,
                                      self.synergy_weight_now() if synergy_on else None),
            **schedule_columns(self.agent.learning_rates(), self.schedule.phases, self.env_steps, self._actor_cfg),
            "restarts": self._read_restarts(),
            **self._lag.take().columns(),
        }
        if res is not None:
            self.last_eval_success = res.success_rate
        self.metrics.write(row)
        self._print_progress(row)
        self._rates_from = (now, self.env_steps, self.updates)

    def _read_restarts(self) -> int:
        """Component restarts by `coop train` (RUN_DIR/supervisor.json, written by the launcher)."""
        self.restarts = max(self.restarts, read_restarts(self.run_dir))
        return self.restarts

    def _print_progress(self, row: dict) -> None:
        fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
        keys = ("wall_time_s", "env_steps", "updates", "policy_version", "eval_success", "train_success", "critic_loss",
                "env_steps_per_s", "updates_per_s", "actors_alive", "restarts", "final")
        LOG.info(f"[learner] total_env_steps={self.run_cfg.total_env_steps} " + " ".join(f"{k}={fmt(row[k])}" for k in keys))

    def _publish_stats(self) -> None:
        values = {
            "updates": self.updates,
            "policy_version": self.policy_version,
            "incarnation": self.incarnation,
            "env_steps": self.env_steps,
            "total_env_steps": self.run_cfg.total_env_steps,
            "eval_success": self.last_eval_success,
            "critic_loss": self.losses.recent[0],
            "actor_loss": self.losses.recent[1],
            "wall_time_s": self.wall_time(),
            "device": str(self.device),
            "precision": self.precision,
            "restarts": self.restarts,
        }
        waiting, waited = self.waiting_for()
        values["waiting_for"], values["waiting_s"] = waiting, round(waited, 1)
        values.update(self.source.transport_values())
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
        sampler = self.source.rng_state()
        if sampler is not None:
            rng["sampler"] = sampler
        return {
            "rng": rng,
            **self.steps.state(),
            "launch_time": self.run_cfg.launch_time,
            "launch_offset_s": self.clock.launch_offset_s,
            "restarts": self.restarts,
            "incarnation": self.incarnation,
            "saved_at": time.time(),
        }

    def _load(self) -> None:
        """Resume from checkpoints/latest.pt or, when it is unreadable, the newest readable checkpoint beside it."""
        state, path = self.checkpoints.load_newest(map_location=self.device, log=LOG.info)
        LOG.info(f"[learner] resuming from {path}: updates={state['updates']} policy_version={state['policy_version']} "
                  f"env_steps={state.get('env_steps', 0)}")
        for line in self.agent.load_state_dict(state["agent"]):
            LOG.info(f"[learner] resume: {line}")
        self.o_norm.load_state_dict(to_numpy(state["o_norm"]))
        self.g_norm.load_state_dict(to_numpy(state["g_norm"]))
        self.updates = int(state["updates"])
        self.policy_version = int(state["policy_version"])
        if self.synergy is not None:
            if state.get("synergy"):
                self.synergy.load_state_dict(state["synergy"])
            else:
                LOG.info(f"[learner] resume: {path} has no synergy state; f_joint and the r_int scale start fresh")
        restore_rng(state.get("rng"))
        sampler = (state.get("rng") or {}).get("sampler")
        if sampler is not None:
            self.source.set_rng_state(sampler)
        self.steps.restore(state, int(state.get("env_steps", 0)))  # the replay server may not be the one it saw
        self.clock.resume(float(state.get("wall_time_s", 0.0)), state.get("launch_time"),
                          float(state.get("launch_offset_s", 0.0)))
        self.restarts = int(state.get("restarts", 0))
        self._resumed_incarnation = int(state.get("incarnation", 0))

    def close(self) -> None:
        self.evaluator.close(timeout=2.0 if self.stop.is_set() else 10.0)
        self.agent.close()  # the parallel update's worker thread, if any
        self.metrics.close()
        self.actors.close()
        if self.replay is not None:
            self.replay.close()
        self.weights_out.close()
        for e in (self._stats_pub, self._token):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001
                pass
