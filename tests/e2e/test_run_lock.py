"""Two writers on one run directory (issue 29): RUN_DIR/.lock is held for the run's life (common/run_lock.py); a
second `coop train` or `coop learner` on it stops at once naming the holder's pid; the lock goes with its holder,
even killed; temporary files of atomic writes are unique per writer."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from common.durable import temp_path
from common.run_lock import RunDirLocked, held_by_parent, run_lock

COOP = [sys.executable, "-m", "coop"]
HOLD = "import sys, time; from common.run_lock import run_lock\nwith run_lock(sys.argv[1], 'test'):\n print('held', flush=True); time.sleep(600)"


def test_a_second_holder_is_refused_naming_the_first(tmp_path):
    with run_lock(tmp_path / "run", "first") as path:
        assert path.read_text().startswith(f"pid {os.getpid()} on ")
        with pytest.raises(RunDirLocked, match=f"in use by pid {os.getpid()} on .*first"):
            with run_lock(tmp_path / "run", "second"):
                pass
    with run_lock(tmp_path / "run", "third"):  # released with its block
        pass
    assert not held_by_parent(tmp_path / "run")


def test_temporary_names_are_unique_per_writer(tmp_path):
    names = {temp_path(tmp_path / "latest.pt") for _ in range(100)}
    assert len(names) == 100 and all(n.name.startswith(f"latest.pt.{os.getpid()}.") and n.suffix == ".tmp" for n in names)


def test_coop_train_and_a_learner_on_a_held_run_directory_stop_naming_the_holder(tmp_path):
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "held"
        train = subprocess.run([*COOP, "train", "--env", "FetchReach-v4", "--run-dir", str(run_dir),
                                "--total-env-steps", "100"], capture_output=True, text=True, timeout=300, env=env)
        assert train.returncode == 2, train.stderr
        assert f"is in use by pid {holder.pid} on " in train.stderr and "(test)" in train.stderr
        assert sorted(p.name for p in run_dir.iterdir()) == [".lock"]  # it wrote nothing into the run directory
        learner = subprocess.run([*COOP, "learner", "--env", "FetchReach-v4", "--run-dir", str(run_dir), "--mode",
                                  "peer"], capture_output=True, text=True, timeout=300, env=env)
        assert learner.returncode == 1 and f"in use by pid {holder.pid}" in learner.stderr, learner.stderr
        holder.send_signal(signal.SIGKILL)  # the lock goes with its holder, however it ends
        holder.wait(timeout=30)
        with run_lock(run_dir, "after"):
            pass
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(timeout=30)
