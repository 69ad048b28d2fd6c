"""Fault tests with real processes: interrupting the job, killing components."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from tests.conftest import wait_until
from tests.e2e.helpers import processes_mentioning


def _start_train(run_dir, *extra):
    argv = [sys.executable, "-m", "coop", "train", "--env", "FetchReach-v4", "--total-env-steps", "10000000",
            "--eval-every", "100000", "--run-dir", str(run_dir), "--log-every-s", "1", *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _metrics_rows(run_dir):
    p = run_dir / "metrics.csv"
    return len(p.read_text().splitlines()) - 1 if p.exists() else 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=["sigint", "sigterm", "sighup"])
def test_interrupt_stops_every_process_and_keeps_a_checkpoint(tmp_path, sig):
    run_dir = tmp_path / "run"
    proc = _start_train(run_dir, "--actors", "2")
    try:
        wait_until(lambda: _metrics_rows(run_dir) >= 1, timeout=120, interval=0.2, what="training to start")
        assert len(processes_mentioning(str(run_dir))) >= 4  # launcher, replay, learner, 2 actors
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode in (0, 130), out[-2000:]
        assert "interrupted" in out
        wait_until(lambda: processes_mentioning(str(run_dir)) == [], timeout=10, what="no process left behind")
        assert (run_dir / "checkpoints" / "latest.pt").exists()
        from tests.e2e.helpers import final_row

        assert final_row(run_dir)["eval_success"] is None  # interrupted: checkpoint and row, no slow final evaluation
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_without_restarts_a_killed_actor_is_reported_and_the_run_finishes(tmp_path):
    from tests.e2e.helpers import final_row

    run_dir = tmp_path / "run"
    argv = [sys.executable, "-m", "coop", "train", "--env", "FetchReach-v4", "--actors", "2", "--total-env-steps",
            "3000", "--eval-every", "1000", "--eval-episodes", "5", "--run-dir", str(run_dir), "--log-every-s", "1",
            "--no-restart"]  # with restarts (the default) the actor would be restarted: tests/e2e/test_survive.py
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        wait_until(lambda: _metrics_rows(run_dir) >= 1, timeout=120, interval=0.2, what="training to start")
        victim = [p for p in processes_mentioning(str(run_dir)) if " actor " in p and "--actor-id 1" in p]
        assert len(victim) == 1
        os.kill(int(victim[0].split(":")[0]), signal.SIGKILL)
        out, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, out[-3000:]
        assert "actor1 exited with -9" in out and "continuing with 1 actor(s)" in out
        last = final_row(run_dir)
        assert last["env_steps"] >= 3000 and last["actors_alive"] == 1
        assert processes_mentioning(str(run_dir)) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_resume_continues_a_finished_run(tmp_path):
    from learner.metrics import read_metrics
    from tests.e2e.helpers import coop

    run_dir = tmp_path / "run"
    flags = ["train", "--two-process", "--env", "FetchReach-v4", "--eval-every", "500", "--eval-episodes", "2",
             "--run-dir", str(run_dir)]
    coop(*flags, "--total-env-steps", "500", timeout=300)
    refused = coop(*flags, "--total-env-steps", "1000", timeout=60, check=False)
    assert refused.returncode == 2 and "--resume" in refused.stderr
    coop(*flags, "--total-env-steps", "1000", "--resume", timeout=300)
    finals = [r for r in read_metrics(run_dir / "metrics.csv") if r["final"] == 1.0]
    assert len(finals) == 2
    assert finals[1]["updates"] > finals[0]["updates"] and finals[1]["policy_version"] > finals[0]["policy_version"]
    assert finals[1]["wall_time_s"] > finals[0]["wall_time_s"]
    # the budget counts the whole run; actors may run ahead of the learner by the rate limiter's tolerance (100
    # transitions by default) plus one message before the stop reaches them
    assert 500 <= finals[0]["env_steps"] <= 500 + 700 and 1000 <= finals[1]["env_steps"] <= 1000 + 700
