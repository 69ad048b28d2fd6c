"""`coop status` against a real `coop train --two-process` job; then Ctrl-C stops the job with nothing left behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from coop.progress import is_progress, parse_progress_line
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(300)

COOP = [sys.executable, "-m", "coop"]


def _children(pid: int) -> list[int]:
    """Direct children of `pid`, from /proc (the launcher starts each component in its own session)."""
    kids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(entry.name))
    return kids


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_status_sees_actor_replay_and_learner_then_sigint_stops_everything(tmp_path):
    run_dir = tmp_path / "reach"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COOP_PROGRESS": "plain"}
    train = subprocess.Popen(
        [
            *COOP,
            "train",
            "--two-process",
            "--env",
            "FetchReach-v4",
            "--total-env-steps",
            "20000",
            "--run-dir",
            str(run_dir),
            "--log-every-s",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(train.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        wait_until(
            lambda: (run_dir / "endpoint.txt").exists() or train.poll() is not None, timeout=60, what="endpoint.txt"
        )
        assert train.poll() is None, "".join(lines)
        endpoint = (run_dir / "endpoint.txt").read_text().strip()
        assert endpoint.startswith("tcp/127.0.0.1:")
        wait_until(lambda: bool(lines), timeout=10, what="coop train's first line")
        assert f"hub={endpoint}" in lines[0]

        status = subprocess.run(
            [*COOP, "status", "--run-dir", str(run_dir), "--once", "--json", "--timeout", "120"],
            capture_output=True,
            text=True,
            timeout=180,
            env=env,
        )
        assert status.returncode == 0, status.stdout[-3000:] + status.stderr[-3000:] + "".join(lines)[-3000:]
        snap = json.loads(status.stdout.strip().splitlines()[-1])
        assert snap["seen"] is True
        assert snap["learner"]["seen"] and snap["learner"]["alive"] is True
        assert snap["learner"]["total_env_steps"] == 20000
        assert snap["replay"]["seen"] and snap["replay"]["capacity"] > 0
        assert [a["ident"] for a in snap["actors"]] == ["0"] and snap["actors"][0]["alive"] is True
        assert snap["actors_alive"] == 1
        # nobody waits; the replay server reports its recent episodes' policy lag (None while it has counted none)
        assert snap["learner"]["waiting_for"] == "" and snap["actors"][0]["waiting_for_replay"] is False
        assert snap["actors"][0]["episodes_held"] == 0 and "policy_lag_max" in snap["replay"]
        assert "policy lag" in status.stdout and "waiting for" in status.stdout
        assert "learner" in status.stdout and "actors" in status.stdout  # the table, before the JSON

        # Without a run id, the single run heard on the network is the one shown; the run's credentials (its
        # zenoh.json5, what --run-dir used above) let a user join by hand.
        found = subprocess.run(
            [*COOP, "status", "--zenoh-config", str(run_dir / "zenoh.json5"), "--once", "--json", "--timeout", "60"],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
        assert found.returncode == 0, found.stderr[-3000:]
        assert json.loads(found.stdout.strip().splitlines()[-1])["run_id"] == snap["run_id"]

        kids = _children(train.pid)
        assert len(kids) == 2  # learner+replay, actor
        train.send_signal(signal.SIGINT)
        rc = train.wait(timeout=90)
        assert rc == 130, "".join(lines)[-3000:]
        wait_until(lambda: not any(_running(k) for k in kids), timeout=10, what="components to exit")
        reader.join(timeout=10)
        out = "".join(lines)
        assert "[coop] interrupted" in out
        rows = [f for f in map(parse_progress_line, out.splitlines()) if is_progress(f)]
        assert rows and all(r["total_env_steps"] == 20000 for r in rows)  # the learner's lines, still parseable
    finally:
        if train.poll() is None:
            train.kill()
            train.wait(timeout=30)


def test_status_once_exits_1_when_nothing_answers(tmp_path):
    from common.transport import free_tcp_port

    proc = subprocess.run(
        [
            *COOP,
            "status",
            "--run-id",
            "nobody",
            "--connect",
            f"tcp/127.0.0.1:{free_tcp_port()}",
            "--once",
            "--json",
            "--timeout",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"run_id": "nobody", "seen": False}
    assert "no stats" in proc.stderr
