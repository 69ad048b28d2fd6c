"""`coop replay`, `coop learner`, `coop actor` started separately (as in three terminals) run a job to the end."""

from __future__ import annotations

import os
import subprocess
import sys

from common.transport import free_tcp_port
from tests.e2e.helpers import final_row, processes_mentioning


def test_three_terminals(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    run_dir = tmp_path / "run"
    common = ["--run-id", "byhand", "--env", "FetchReach-v4", "--run-dir", str(run_dir)]
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    cli = [sys.executable, "-m", "coop"]
    # the learner and the actor start first: they wait for the replay server
    learner = subprocess.Popen(cli + ["learner", *common, "--connect", ep, "--total-env-steps", "1500", "--eval-every",
                                      "1000", "--eval-episodes", "5"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    actor = subprocess.Popen(cli + ["actor", *common, "--connect", ep], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    replay = subprocess.Popen(cli + ["replay", *common, "--listen", ep], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    procs = {"learner": learner, "actor": actor, "replay": replay}
    try:
        outs = {}
        for name, p in procs.items():  # the learner's stop message ends the other two
            outs[name] = p.communicate(timeout=300)[0]
            assert p.returncode == 0, f"{name} exited {p.returncode}:\n{outs[name][-3000:]}"
        last = final_row(run_dir)
        assert last["env_steps"] >= 1500 and last["updates"] > 0
        # the final row is written before the learner's stop message: the one actor is still alive and counted
        assert last["actors_alive"] == 1
        assert processes_mentioning(str(run_dir)) == []
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
