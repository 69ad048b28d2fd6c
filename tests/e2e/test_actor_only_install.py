"""The plain install (no extras) is an actor host: a fresh virtual environment with `pip install coop-rl` only, where
torch cannot be imported, runs `coop actor` against a learner of the full install and contributes its episodes.

Skipped with the reason where a virtual environment cannot be made or pip finds no package index; COOP_REQUIRE_INSTALL=1
(set by .ci/run) turns that skip into a failure.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks.install_sizes import InstallUnavailable, fresh_install
from common.transport import free_tcp_port
from tests.e2e.helpers import final_row, processes_mentioning

BUDGET = 1000  # env steps: 20 FetchReach episodes
HORIZON = 50


def _plain_env() -> dict:
    """The environment for the venv's processes: nothing of this checkout on their path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    return dict(env, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")


def _actor_only_venv(tmp: Path) -> Path:
    """A fresh venv with coop-rl from a copy of this checkout, no extras, not editable; returns its bin/ folder."""
    try:
        return fresh_install(tmp / "venv", env=_plain_env())
    except InstallUnavailable as e:
        if os.environ.get("COOP_REQUIRE_INSTALL") == "1":
            pytest.fail(f"COOP_REQUIRE_INSTALL=1 but {e}")
        pytest.skip(str(e))


def _finish(procs: dict[str, subprocess.Popen], timeout: float) -> dict[str, str]:
    """Each process's output once all have exited; past `timeout` seconds, kill them all and fail with their tails."""
    deadline = time.monotonic() + timeout
    outs: dict[str, str] = {}
    for name, p in procs.items():
        try:
            outs[name] = p.communicate(timeout=max(1.0, deadline - time.monotonic()))[0]
        except subprocess.TimeoutExpired:
            for q in procs.values():
                q.kill()
            tails = "\n".join(f"--- {n}:\n{(outs.get(n) or q.communicate()[0] or '')[-2000:]}" for n, q in procs.items())
            raise AssertionError(f"{name} still running after {timeout:.0f} s:\n{tails}") from None
    return outs


# On an idle 2-core machine the whole test takes about 2 minutes (docs/install.md); pip and the learner's start slow
# down most when the machine is busy, hence the margin over pytest's default 600 s.
@pytest.mark.timeout(1200)
def test_actor_only_install_contributes_episodes(tmp_path):
    t0 = time.monotonic()
    bin_dir = _actor_only_venv(tmp_path)
    installed = time.monotonic() - t0
    env = _plain_env()

    def venv_run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(bin_dir / args[0]), *args[1:]], capture_output=True, text=True, timeout=120,
                              env=env, cwd=tmp_path)

    no_torch = venv_run("python", "-c", "import torch")
    assert no_torch.returncode != 0 and "No module named 'torch'" in no_torch.stderr, no_torch.stderr
    where = venv_run("python", "-c", "import coop, actors; print(coop.__file__); print(actors.__file__)")
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(tmp_path / "venv")) for line in where.stdout.split()), where.stdout
    # a role whose extra is missing says which, in one line
    learner_here = venv_run("coop", "learner", "--env", "FetchReach-v4")
    assert learner_here.returncode == 2
    assert learner_here.stderr.strip().splitlines() == [
        "coop learner: needs the 'learner' extra (torch): pip install 'coop-rl[learner]'"]

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    run_dir = tmp_path / "run"
    common = ["--run-id", "actoronly", "--env", "FetchReach-v4"]
    full_env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    # the full install (this interpreter) hosts the learner and the replay server; the venv's actor is the only one.
    # The actor waits for them as long as the run may take to start on a busy machine (its default gives up at 120 s).
    learner = subprocess.Popen(
        [sys.executable, "-m", "coop", "learner", "--with-replay", *common, "--run-dir", str(run_dir), "--listen", ep,
         "--total-env-steps", str(BUDGET), "--eval-every", str(10 * BUDGET), "--eval-episodes", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=full_env)
    actor = subprocess.Popen([str(bin_dir / "coop"), "actor", *common, "--connect", ep, "--start-timeout-s", "600"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path)
    procs = {"learner": learner, "actor": actor}
    try:
        outs = _finish(procs, timeout=600)  # the learner's stop message ends the actor
        for name, p in procs.items():
            assert p.returncode == 0, f"{name} exited {p.returncode}:\n{outs[name][-3000:]}"
        last = final_row(run_dir)
        # every env step and episode the learner counted came from the torch-free actor, the run's only one
        assert last["env_steps"] >= BUDGET, last
        assert last["episodes"] >= BUDGET // HORIZON, last
        assert last["updates"] > 0, last
        assert "[actor " in outs["actor"], outs["actor"][-2000:]
        assert processes_mentioning(str(run_dir)) == [] and processes_mentioning(str(bin_dir)) == []
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    print(f"actor-only venv installed in {installed:.0f} s; whole test {time.monotonic() - t0:.0f} s")
