"""The learner's evaluations: deterministic episodes on policy snapshots, in order, off the training thread.

    evaluator.submit(EvalJob(...))      # False (and counted in `skipped`) when `backlog` snapshots already wait
    job, result = evaluator.results.get()
    evaluator.evaluate_now(weights, seed)   # synchronous (the final evaluation)
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

from common.envs import make_env
from common.evaluation import EvalResult, run_episodes
from common.messages import Weights
from common.policy import NumpyPolicy


@dataclass
class EvalJob:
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

    def submit(self, job: EvalJob) -> bool:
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
