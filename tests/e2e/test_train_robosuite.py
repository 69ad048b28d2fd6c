"""`coop train --env robosuite:Lift` with a small budget produces a valid run directory, as real processes."""

from __future__ import annotations

import json

import pytest

from common.compat import tomllib
from common.envs import make_env
from common.evaluation import run_episodes
from common.policy import NumpyPolicy
from learner.metrics import read_metrics
from learner.policy_files import weights_from_checkpoint
from tests.e2e.helpers import coop, final_row, processes_mentioning


def test_train_robosuite_lift_small_budget(tmp_path):
    run_dir = tmp_path / "lift"
    coop("train", "--env", "robosuite:Lift", "--actors", "1", "--envs-per-actor", "2", "--total-env-steps", "400",
         "--eval-every", "200", "--eval-episodes", "2", "--grasp-start-prob", "0.5", "--run-dir", str(run_dir),
         timeout=400)
    last = final_row(run_dir)
    assert last["env_steps"] >= 400 and last["updates"] > 0 and last["eval_success"] is not None
    cfg = tomllib.loads((run_dir / "config.toml").read_text())
    assert cfg["env"]["env"] == "robosuite:Lift" and cfg["actor"]["grasp_start_prob"] == 0.5
    rows = read_metrics(run_dir / "metrics.csv")
    assert all(r["replay_rejected"] == 0 for r in rows)
    evals = [r for r in rows if r["eval_success"] is not None]
    assert evals and all(0.0 <= r["eval_robosuite_success"] <= 1.0 for r in evals)  # robosuite's own check beside it
    assert (run_dir / "checkpoints" / "latest.pt").exists()
    assert processes_mentioning(str(run_dir)) == []
    # The checkpoint evaluates with `coop eval`: over two episodes its JSON reports what the checkpoint's policy does
    # on those seeds, evaluated here in this process from the checkpoint file (its weights, normaliser and env
    # options): the same successes, robosuite's own check and returns.
    out = coop("eval", "--run-dir", str(run_dir), "--episodes", "2", timeout=200)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    weights, state = weights_from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    env = make_env(state["env"], **dict(state.get("env_options") or {}))
    try:
        direct = run_episodes(env, NumpyPolicy(weights), 2, seed=0)  # coop eval's default --seed 0
    finally:
        env.close()
    assert result["episodes"] == 2 and result["successes"] == direct.successes
    assert result["robosuite_success_rate"] == direct.flag_rate("robosuite_success")  # robosuite's own check, too
    assert result["mean_return"] == pytest.approx(direct.mean_return, rel=1e-6, abs=1e-6)
