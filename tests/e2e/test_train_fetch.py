"""`coop train` as real processes on real Fetch: it learns, writes the contracted run directory, leaves nothing."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from common.compat import tomllib
from learner.metrics import read_metrics
from tests.e2e.helpers import coop, final_row, processes_mentioning

CONTRACT_COLUMNS = {
    "wall_time_s", "env_steps", "episodes", "updates", "policy_version", "eval_success", "train_success",
    "critic_loss", "actor_loss", "replay_size", "env_steps_per_s", "updates_per_s", "actors_alive",
}
BUDGET = 5000


def _check_run_dir(run_dir, n_actors):
    with open(run_dir / "metrics.csv") as fh:
        header = next(csv.reader(fh))
    assert CONTRACT_COLUMNS <= set(header)
    rows = read_metrics(run_dir / "metrics.csv")
    evals = [r for r in rows if r["eval_success"] is not None]
    assert len(evals) >= BUDGET // 1000  # one per --eval-every plus the final
    assert all(0.0 <= r["eval_success"] <= 1.0 for r in evals)
    steps = [r["env_steps"] for r in evals]
    assert steps == sorted(steps)
    last = final_row(run_dir)
    assert last["env_steps"] >= BUDGET and last["updates"] > 0 and last["policy_version"] > 1
    assert last["actors_alive"] == n_actors
    cfg = tomllib.loads((run_dir / "config.toml").read_text())
    assert cfg["env"]["env"] == "FetchReach-v4" and cfg["run"]["total_env_steps"] == BUDGET
    assert (run_dir / "checkpoints" / "latest.pt").exists()
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    assert processes_mentioning(str(run_dir)) == []
    _check_policy_lag(header, rows)
    return last


def _check_policy_lag(header: list[str], rows: list[dict]) -> None:
    """policy_lag_min / mean / max: learner version at insert minus the episodes' (empty in rows without episodes)."""
    assert {"policy_lag_min", "policy_lag_mean", "policy_lag_max"} <= set(header)
    lagged = [r for r in rows if r["policy_lag_mean"] is not None]
    assert lagged, "no row with a policy lag"
    for r in rows:
        cols = (r["policy_lag_min"], r["policy_lag_mean"], r["policy_lag_max"])
        assert all(c is None for c in cols) or all(c is not None for c in cols), r
    for r in lagged:
        assert 0 <= r["policy_lag_min"] <= r["policy_lag_mean"] <= r["policy_lag_max"] <= r["policy_version"], r
    # Sane for FetchReach on this machine: a broadcast every 20 updates, an actor's round of episodes well under the
    # time of 50 broadcasts
    assert sum(r["policy_lag_mean"] for r in lagged) / len(lagged) < 50, lagged


# The default suite keeps one run that learns FetchReach to its threshold (two-process) and the early stop at a
# success threshold; the other full 5,000-step learning runs are marked `slow` (`python -m pytest -m slow`; .ci/run
# runs them with COOP_CI_SLOW=1; this file's seven runs take about 12 minutes together on 2 cores): each also checks a
# feature whose mechanism has its own fast tests (exploration by actor, the normaliser's rows, the parallel update,
# n-step returns).
# Two actors keep 2 envs each: 4 environments in all, like the one-actor default (2 x 4 = 8 environments learns FetchReach
# more slowly over 5,000 steps, docs/performance.md finding 13).
@pytest.mark.parametrize(
    "mode",
    [
        pytest.param(["--two-process"], id="two-process"),
        pytest.param(["--actors", "2", "--envs-per-actor", "2", "--exploration-by-actor", "0.2:0.3,0.1:0.2"],
                     id="two-actors", marks=pytest.mark.slow),
    ],
)
def test_train_fetch_reach_learns(tmp_path, mode):
    run_dir = tmp_path / "run"
    proc = coop("train", *mode, "--env", "FetchReach-v4", "--total-env-steps", str(BUDGET), "--eval-every", "1000",
                "--eval-episodes", "40", "--run-dir", str(run_dir), "--seed", "1", timeout=400)
    assert "[coop] done" in proc.stdout
    last = _check_run_dir(run_dir, n_actors=1 if "--two-process" in mode else 2)
    # Learned: an evaluation reached 0.9; and kept: the final one is still >= 0.8 (the random policy: ~0.05). Runs are
    # not deterministic across processes, and DDPG+HER on FetchReach dips now and then on the way: one CI run of this
    # test went 0.95, 0.55, 0.50, 0.75, 0.85 (20 episodes each) where eight others ended at 1.0; a final >= 0.9 alone
    # failed that run although it had learned.
    evals = [r["eval_success"] for r in read_metrics(run_dir / "metrics.csv") if r["eval_success"] is not None]
    assert max(evals) >= 0.9, f"no evaluation reached 0.9: {evals}"
    assert last["eval_success"] >= 0.8, f"final eval success {last['eval_success']} (evaluations {evals})"
    if "--exploration-by-actor" in mode:  # each actor process took its own pair
        for i, pair in enumerate(["noise_eps 0.2, random_eps 0.3", "noise_eps 0.1, random_eps 0.2"]):
            assert f"exploration: {pair} (by actor id)" in (run_dir / "logs" / f"actor{i}.log").read_text()


def test_stop_at_success_ends_the_run_at_the_first_evaluation_that_reaches_it(tmp_path):
    run_dir = tmp_path / "run"
    proc = coop("train", "--env", "FetchReach-v4", "--total-env-steps", "50000", "--eval-every", "500",
                "--eval-episodes", "10", "--stop-at-success", "0.5", "--run-dir", str(run_dir), "--seed", "1",
                timeout=400)
    assert "[coop] done" in proc.stdout and "--stop-at-success 0.5" in proc.stdout
    rows = read_metrics(run_dir / "metrics.csv")
    evals = [r for r in rows if r["eval_success"] is not None and r["final"] != 1.0]
    reached = [i for i, r in enumerate(evals) if r["eval_success"] >= 0.5]
    assert reached, "the run stopped without an evaluation at 0.5"
    last = final_row(run_dir)
    assert last["env_steps"] < 50000 and (run_dir / "checkpoints" / "latest.pt").exists()
    # at most the evaluations already queued behind the first one that reached it came after it
    assert len(evals) - 1 - reached[0] <= 4
    assert processes_mentioning(str(run_dir)) == []
    # the policy of the best evaluation was kept, and `coop eval` takes it like a checkpoint
    best = max(r["eval_success"] for r in rows if r["eval_success"] is not None)
    kept = torch.load(run_dir / "checkpoints" / "best_policy.pt", weights_only=True)
    assert kept["eval_success"] == best and kept["env"] == "FetchReach-v4"
    out = coop("eval", "--checkpoint", str(run_dir / "checkpoints" / "best_policy.pt"), "--episodes", "5", timeout=120)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 5 and result["policy_version"] == kept["policy_version"]


def test_a_schedule_changes_the_actors_and_the_learners_settings_at_its_env_steps(tmp_path):
    """`coop train --schedule`: real processes, FetchPickAndPlace (grasped starts); each phase is applied by the
    learner (learning rates) and the actor (noise, grasped starts) and said in the log, and config.toml keeps it."""
    run_dir = tmp_path / "run"
    schedule = "1000: noise_eps=0.1, random_eps=0.05, lr_actor=5e-4; 2000: grasp_start_prob=0.5, lr_critic=2e-4"
    proc = coop("train", "--env", "FetchPickAndPlace-v4", "--total-env-steps", "3000", "--eval-every", "3000",
                "--eval-episodes", "2", "--schedule", schedule, "--run-dir", str(run_dir), "--seed", "1", timeout=400)
    out = proc.stdout
    assert "[learner] schedule: phase 1 (from 1000 env steps)" in out and "lr_actor 0.001 -> 0.0005" in out
    assert "[learner] schedule: phase 2 (from 2000 env steps)" in out and "lr_critic 0.001 -> 0.0002" in out
    actor_log = (run_dir / "logs" / "actor0.log").read_text()  # the actors' lines go to their own logs
    assert "[actor 0] schedule: phase 1 (from 1000 env steps)" in actor_log
    assert "noise_eps 0.2 -> 0.1, random_eps 0.3 -> 0.05" in actor_log
    assert "[actor 0] schedule: phase 2 (from 2000 env steps)" in actor_log and "grasp_start_prob 0 -> 0.5" in actor_log
    assert tomllib.loads((run_dir / "config.toml").read_text())["run"]["schedule"] == schedule
    assert final_row(run_dir)["env_steps"] >= 3000 and processes_mentioning(str(run_dir)) == []


@pytest.mark.slow
def test_the_normaliser_following_new_episodes_learns_and_counts_each_transition_once(tmp_path):
    """`--normalizer-source episodes` through the whole deployment (a replay server process, actors, the learner's
    Zenoh batch source): FetchReach is learned, and the checkpointed normaliser has taken in at most the run's
    transitions (each once), where the default's would hold every training sample (updates x batch)."""
    run_dir = tmp_path / "run"
    proc = coop("train", "--actors", "2", "--envs-per-actor", "2", "--env", "FetchReach-v4", "--normalizer-source",
                "episodes", "--total-env-steps", str(BUDGET), "--eval-every", "1000", "--eval-episodes", "40",
                "--run-dir", str(run_dir), "--seed", "1", timeout=400)
    assert "[coop] done" in proc.stdout
    last = _check_run_dir(run_dir, n_actors=2)
    evals = [r["eval_success"] for r in read_metrics(run_dir / "metrics.csv") if r["eval_success"] is not None]
    assert max(evals) >= 0.9, f"no evaluation reached 0.9: {evals}"
    state = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)
    count = state["o_norm"]["count"]
    # the rows of the episodes inserted after the learner's last reply never came; all the others did, once
    assert 0.5 * last["env_steps"] <= count <= last["env_steps"] < last["updates"] * 256, (count, last)
    assert state["g_norm"]["count"] == count


@pytest.mark.slow
def test_the_parallel_update_learns_through_the_whole_deployment(tmp_path):
    """`--parallel-update` (the actor's and the critic's steps in two threads) in a real `coop train`: FetchReach is
    learned and the run directory is the contracted one; the config records the choice."""
    run_dir = tmp_path / "run"
    proc = coop("train", "--actors", "2", "--envs-per-actor", "2", "--env", "FetchReach-v4", "--parallel-update",
                "--total-env-steps", str(BUDGET), "--eval-every", "1000", "--eval-episodes", "40",
                "--run-dir", str(run_dir), "--seed", "1", timeout=400)
    assert "[coop] done" in proc.stdout
    _check_run_dir(run_dir, n_actors=2)
    evals = [r["eval_success"] for r in read_metrics(run_dir / "metrics.csv") if r["eval_success"] is not None]
    assert max(evals) >= 0.9, f"no evaluation reached 0.9: {evals}"
    assert tomllib.loads((run_dir / "config.toml").read_text())["learner"]["parallel_update"] is True


@pytest.mark.slow
def test_n_step_returns_learn_through_the_whole_deployment(tmp_path):
    """`--n-step 3`: the learner asks the replay server process for 3-step returns over Zenoh and learns FetchReach."""
    run_dir = tmp_path / "run"
    proc = coop("train", "--actors", "2", "--envs-per-actor", "2", "--env", "FetchReach-v4", "--n-step", "3",
                "--total-env-steps", str(BUDGET), "--eval-every", "1000", "--eval-episodes", "40",
                "--run-dir", str(run_dir), "--seed", "1", timeout=400)
    assert "[coop] done" in proc.stdout and "one-step transitions" not in proc.stdout
    _check_run_dir(run_dir, n_actors=2)
    evals = [r["eval_success"] for r in read_metrics(run_dir / "metrics.csv") if r["eval_success"] is not None]
    assert max(evals) >= 0.9, f"no evaluation reached 0.9: {evals}"
    assert tomllib.loads((run_dir / "config.toml").read_text())["learner"]["n_step"] == 3
