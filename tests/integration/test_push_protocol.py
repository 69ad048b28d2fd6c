"""time_to_success's FetchPush protocol runs the documented recipe as a user would (a real, short coop train)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

from benchmarks.time_to_success import PUSH_RECIPE, push_seed, push_seed_from_dir


def test_one_seed_of_the_recipe_runs_and_reports_thresholds_not_reached_as_nan():
    out = push_seed(4, PUSH_RECIPE, budget=1500)
    assert out["rc"] == 0 and out["seed"] == 4 and out["recipe"].endswith("fetch_push.toml")
    # 1,500 env steps: no periodic evaluation (every 10k) and no learned push; the final row's evaluation counts
    assert all(math.isnan(out[k]) or out[k] > 0 for k in ("wall_50_s", "env_steps_50", "wall_90_s", "env_steps_90"))
    # the run directory is kept (each seed's curve is the evidence), and summarising it gives the same figures
    run_dir = Path(out["run_dir"])
    try:
        again = push_seed_from_dir(run_dir)
        assert again["seed"] == 4 and again["env"] == "FetchPush-v4"
        assert again["env_steps_90"] == out["env_steps_90"] or math.isnan(out["env_steps_90"])
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def test_a_stopped_protocol_stops_the_run_it_started(tmp_path):
    """SIGTERM to `python -m benchmarks time_to_success` (a user's kill, a job scheduler's) ends the coop train it
    launched too, children included, instead of leaving a training run on the machine."""
    import os
    import signal
    import subprocess
    import sys

    from tests.conftest import wait_until
    from tests.e2e.helpers import processes_mentioning

    env = dict(os.environ, TMPDIR=str(tmp_path))  # the run directory is made under it: its processes mention it
    bench = subprocess.Popen([sys.executable, "-m", "benchmarks", "time_to_success", "--env", "FetchPush-v4",
                              "--seeds", "7"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    try:
        wait_until(lambda: any("coop learner" in p for p in processes_mentioning(str(tmp_path))), 120.0,
                   what="the protocol's learner to start")
        bench.send_signal(signal.SIGTERM)
        assert bench.wait(timeout=90.0) == 128 + signal.SIGTERM
        wait_until(lambda: not processes_mentioning(str(tmp_path)), 30.0, what="the run's processes to end")
    finally:
        if bench.poll() is None:
            os.killpg(bench.pid, signal.SIGKILL)
        for line in processes_mentioning(str(tmp_path)):
            os.kill(int(line.split(":")[0]), signal.SIGKILL)
