"""`coop train --env robosuite:Lift` with a small budget produces a valid run directory, as real processes."""

from __future__ import annotations

from common.compat import tomllib
from learner.metrics import read_metrics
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
    # the checkpoint evaluates with `coop eval`
    import json

    out = coop("eval", "--run-dir", str(run_dir), "--episodes", "1", timeout=200).stdout.strip().splitlines()[-1]
    result = json.loads(out)
    assert result["episodes"] == 1 and result["robosuite_success_rate"] in (0.0, 1.0)  # robosuite's own check, too
