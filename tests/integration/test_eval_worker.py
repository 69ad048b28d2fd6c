"""The learner's evaluations in a child process (learner/eval_worker.py): a real child, a real FetchReach env."""

from __future__ import annotations

import io
import os
import signal

import numpy as np
import pytest

from common.evaluation import run_episodes
from common.messages import Weights
from common.normalizer import Normalizer
from common.policy import NumpyPolicy
from learner.eval_worker import EvalWorker, EvalWorkerError, read_frame, write_frame
from learner.evaluator import EvalJob, Evaluator
from learner.networks import Actor
from tests.conftest import wait_until

ENV = "FetchReach-v4"
EPISODES = 3


def _weights(spec, version: int = 1, seed: int = 0) -> Weights:
    import torch

    torch.manual_seed(seed)
    net = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, 64, 3)
    return Weights(version, net.numpy_layers(), Normalizer(spec.obs_dim).mean, Normalizer(spec.obs_dim).std,
                   Normalizer(spec.goal_dim).mean, Normalizer(spec.goal_dim).std)


def _in_process(weights: Weights, seed: int):
    from common.envs import make_env

    env = make_env(ENV)
    try:
        return run_episodes(env, NumpyPolicy(weights), EPISODES, seed=seed)
    finally:
        env.close()


def test_frames_round_trip_and_reject_truncation():
    buf = io.BytesIO()
    write_frame(buf, {"seed": 3, "weights": b"\x00\x01"})
    write_frame(buf, {"ready": True})
    buf.seek(0)
    assert read_frame(buf) == {"seed": 3, "weights": b"\x00\x01"}
    assert read_frame(buf) == {"ready": True}
    assert read_frame(buf) is None  # clean end of input
    cut = io.BytesIO(buf.getvalue()[:-2])
    read_frame(cut)
    with pytest.raises(EvalWorkerError, match="truncated"):
        read_frame(cut)


def test_the_child_evaluates_exactly_as_the_learner_would_in_process(fetch):
    spec, _ = fetch
    w = _weights(spec, version=4, seed=1)
    worker = EvalWorker(ENV, {}, EPISODES)
    try:
        got = worker.run(w, seed=1234)
        again = worker.run(w, seed=1234)  # the same env, reused: still the same episodes
    finally:
        worker.close()
    want = _in_process(w, 1234)
    assert (got.episodes, got.successes) == (want.episodes, want.successes) == (again.episodes, again.successes)
    assert got.mean_return == pytest.approx(want.mean_return) and again.mean_return == pytest.approx(want.mean_return)
    assert worker.proc.returncode == 0  # end of input: the child exited on its own


def test_an_unknown_env_is_reported_not_hung():
    worker = EvalWorker("NoSuchEnv-v0", {}, 1)
    try:
        with pytest.raises(EvalWorkerError, match="cannot make 'NoSuchEnv-v0'"):
            worker.run(Weights(1, [], np.zeros(1, np.float32), np.ones(1, np.float32), np.zeros(1, np.float32),
                               np.ones(1, np.float32)), seed=0)
    finally:
        worker.close()


def test_a_killed_child_costs_no_evaluation(fetch):
    """The child dies mid-run: the evaluator says so once and evaluates in its own thread; the result is the same."""
    spec, _ = fetch
    said: list[str] = []
    ev = Evaluator(ENV, {}, EPISODES, seed=0, in_child=True, say=said.append)
    try:
        w = _weights(spec, version=2)
        first = ev.evaluate_now(w, 77)
        os.kill(ev.worker.proc.pid, signal.SIGKILL)
        ev.worker.proc.wait(timeout=10)
        second = ev.evaluate_now(w, 77)
        assert ev.worker is None and any("evaluating in the learner's own thread" in s for s in said)
        assert (first.successes, first.mean_return) == (second.successes, pytest.approx(second.mean_return))
    finally:
        ev.close()


def test_snapshots_queue_up_behind_a_running_evaluation_instead_of_being_skipped(fetch):
    spec, _ = fetch
    ev = Evaluator(ENV, {}, EPISODES, seed=0, in_child=True, backlog=4)
    try:
        for i in range(4):
            assert ev.submit(EvalJob(100 * (i + 1), i + 1, _weights(spec, version=i + 1), 10 + i, float(i)))
        got = []
        wait_until(lambda: got.extend(_drain(ev)) or len(got) == 4, timeout=60, what="four evaluations")
        assert [job.env_steps for job, _ in got] == [100, 200, 300, 400] and ev.skipped == 0
    finally:
        ev.close()


def _drain(ev: Evaluator) -> list:
    out = []
    while not ev.results.empty():
        out.append(ev.results.get())
    return out


def test_the_child_outlives_sigterm_but_not_the_end_of_its_input(fetch):
    """A stopped run signals the learner's whole process group: the evaluation in flight must still be answered."""
    spec, _ = fetch
    worker = EvalWorker(ENV, {}, 1)
    try:
        w = _weights(spec)
        worker.run(w, seed=5)
        os.kill(worker.proc.pid, signal.SIGTERM)
        assert worker.run(w, seed=5).episodes == 1  # still serving
    finally:
        worker.close()
    assert worker.proc.returncode == 0


def test_the_child_reports_the_same_env_spec_the_learner_would_build(fetch):
    spec, _ = fetch
    worker = EvalWorker(ENV, {}, 1)
    try:
        assert worker.spec() == spec
        assert worker.run(_weights(spec), seed=1).episodes == 1  # and evaluates after it
    finally:
        worker.close()
