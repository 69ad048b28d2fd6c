"""benchmarks/_classic_child.py: the single-process loop as its own command, timed from its start (time_to_success's
baseline), on a real FetchReach env."""

from __future__ import annotations

import math

from benchmarks._common import classic_loop_process


def test_the_classic_loop_command_reports_its_start_up_and_evaluations(capsys):
    res = classic_loop_process("FetchReach-v4", 400, "test", seed=3, eval_every=200, eval_episodes=2,
                               stop_at_success=None, timeout_s=300)
    # start-up is the child's interpreter, imports, env and session: real seconds, less than the whole command
    assert 0.1 < res["startup_s"] < 120
    assert res["env_steps"] >= 400 and res["updates"] > 0 and res["train_s"] > 0
    steps = [e[0] for e in res["evals"]]
    assert steps == sorted(steps) and steps[0] >= 200 and len(steps) >= 2
    assert all(0.0 <= e[2] <= 1.0 and math.isfinite(e[1]) for e in res["evals"])
    assert "classic loop: env_steps=" in capsys.readouterr().out  # the child's progress lines are passed on


def test_stop_at_success_ends_the_loop_at_the_first_evaluation_that_reaches_it():
    res = classic_loop_process("FetchReach-v4", 2000, "test", seed=0, eval_every=200, eval_episodes=2,
                               stop_at_success=0.0, timeout_s=300)
    assert len(res["evals"]) == 1 and res["env_steps"] < 2000
