"""Runs that survive: real `coop` processes killed with real signals (docs/design.md, "Faults and restarts").

Each test starts a real FetchReach run, kills one process with SIGKILL (or stops one with SIGTERM) and checks what
the run does next: nothing left behind, a component restarted, what it had restored, and that learning goes on.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from learner.metrics import read_metrics
from replay_server.snapshot import buffer_checksum, read_snapshot
from tests.conftest import wait_until
from tests.e2e.helpers import coop, final_row, processes_mentioning

REACH = ["--env", "FetchReach-v4", "--seed", "1", "--log-every-s", "1"]


class Train:
    """`coop train` as a real process, its output in a file the test can read while it runs."""

    def __init__(self, tmp_path: Path, *flags: str) -> None:
        self.run_dir = tmp_path / "run"
        self.out_path = tmp_path / "train.out"
        self._out = open(self.out_path, "a")
        argv = [sys.executable, "-m", "coop", "train", "--run-dir", str(self.run_dir), *flags]
        self.proc = subprocess.Popen(argv, stdout=self._out, stderr=subprocess.STDOUT, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1", COOP_PROGRESS="plain"))

    def out(self) -> str:
        return self.out_path.read_text(errors="replace")

    def log(self, name: str) -> str:
        p = self.run_dir / "logs" / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def rows(self) -> list[dict]:
        p = self.run_dir / "metrics.csv"
        try:
            return read_metrics(p) if p.exists() else []
        except (OSError, ValueError):
            return []

    def pid(self, role: str) -> int:
        """The pid of the one live `coop <role>` process of this run."""
        found = [p for p in processes_mentioning(str(self.run_dir)) if f" -m coop {role} " in p]
        assert len(found) == 1, found
        return int(found[0].split(":")[0])

    def kill(self, role: str) -> int:
        pid = self.pid(role)
        os.kill(pid, signal.SIGKILL)
        return pid

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self._out.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for p in processes_mentioning(str(self.run_dir)):
            try:
                os.kill(int(p.split(":")[0]), signal.SIGKILL)
            except ProcessLookupError:
                pass
        self._out.close()


def _status(run_dir: Path) -> dict:
    """One `coop status --once --json` snapshot of the run."""
    out = coop("status", "--run-dir", str(run_dir), "--once", "--json", "--timeout", "20", timeout=60)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _updates(t: Train) -> float:
    rows = t.rows()
    return max((r["updates"] for r in rows), default=0)


def test_kill9_of_coop_train_leaves_nothing_and_a_resumed_run_continues_its_curve(tmp_path):
    flags = [*REACH, "--eval-every", "1000", "--eval-episodes", "20", "--snapshot", "on"]
    t = Train(tmp_path, *flags, "--total-env-steps", "1000000")
    try:
        evals = lambda: [r for r in t.rows() if r["eval_success"] is not None]  # noqa: E731
        wait_until(lambda: any(r["env_steps"] >= 3000 for r in evals()), timeout=240, interval=0.5,
                   what="an evaluation at 3,000 env steps")
        assert len(processes_mentioning(str(t.run_dir))) >= 4  # launcher, replay, learner, actor
        os.kill(t.proc.pid, signal.SIGKILL)
        t.proc.wait()
        killed_at = time.monotonic()
        wait_until(lambda: processes_mentioning(str(t.run_dir)) == [], timeout=5, interval=0.05,
                   what="every process of the run to end within 5 s of the launcher's SIGKILL")
        print(f"nothing left {time.monotonic() - killed_at:.2f} s after kill -9 of coop train")
        before = evals()[-1]
        n_before = len(t.rows())
        last_before = t.rows()[-1]
        assert last_before["final"] == 1.0  # the orphaned learner wrote its last row (and checkpoint) before exiting
        assert "final snapshot" in t.log("replay")
    finally:
        t.close()

    budget = int(before["env_steps"]) + 1500
    coop("train", "--run-dir", str(t.run_dir), *flags, "--resume", "--total-env-steps", str(budget), timeout=400)
    resumed = read_metrics(t.run_dir / "metrics.csv")[n_before:]
    first_eval = next(r for r in resumed if r["eval_success"] is not None)
    p, n = before["eval_success"], 20
    noise = max(0.15, 2 * math.sqrt(p * (1 - p) / n))  # one evaluation's noise: two binomial standard errors
    assert first_eval["eval_success"] >= p - noise, (before, first_eval)
    # the buffer came back with its counters: no empty-buffer burst, the replay size went on from where it was
    assert "restored from snapshot" in (t.run_dir / "logs" / "replay.log").read_text()
    assert resumed[0]["replay_size"] >= last_before["replay_size"]
    assert resumed[0]["updates"] >= last_before["updates"] and resumed[0]["env_steps"] >= last_before["env_steps"]
    assert final_row(t.run_dir)["env_steps"] >= budget
    assert processes_mentioning(str(t.run_dir)) == []


def test_kill9_actor_mid_episode_is_restarted_and_no_partial_episode_is_stored(tmp_path):
    t = Train(tmp_path, *REACH, "--total-env-steps", "4000", "--eval-every", "2000", "--eval-episodes", "5",
              "--snapshot", "on", "--snapshot-every-s", "1")
    try:
        wait_until(lambda: any(r["env_steps"] >= 800 for r in t.rows()), timeout=180, interval=0.2,
                   what="episodes flowing")
        old = t.kill("actor")
        killed_at = time.monotonic()
        wait_until(lambda: "restart 1: actor0 started again" in t.out(), timeout=30, what="the actor's restart")
        steps_at_restart = max(r["env_steps"] for r in t.rows())
        wait_until(lambda: any(r["env_steps"] > steps_at_restart + 200 for r in t.rows()), timeout=120,
                   what="the restarted actor's episodes")
        print(f"episodes flowing again {time.monotonic() - killed_at:.1f} s after kill -9 of the actor")
        new = t.pid("actor")
        assert new != old and "--incarnation 1" in Path(f"/proc/{new}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        assert t.wait(timeout=300) == 0, t.out()[-3000:]
        last = final_row(t.run_dir)
        assert last["restarts"] == 1 and last["env_steps"] >= 4000 and last["replay_rejected"] == 0
        # episodes are whole messages: every stored episode has all its steps (Fetch observations are never all zero)
        meta, arrays = read_snapshot(t.run_dir / "replay" / "buffer.snapshot")
        assert np.all(np.abs(arrays["obs"]).sum(axis=-1) > 0) and np.all(np.abs(arrays["actions"]).sum(axis=-1) > 0)
        assert meta["inserted"] == arrays["actions"].shape[0] * 50 and meta["rejected"] == 0
        assert json.loads((t.run_dir / "supervisor.json").read_text())["by_component"] == {"actor0": 1}
        assert processes_mentioning(str(t.run_dir)) == []
    finally:
        t.close()


def test_kill9_replay_server_is_restored_from_its_snapshot(tmp_path):
    t = Train(tmp_path, *REACH, "--total-env-steps", "5000", "--eval-every", "2500", "--eval-episodes", "5",
              "--snapshot", "on", "--snapshot-every-s", "1")
    try:
        wait_until(lambda: re.search(r"snapshot: episodes=(\d\d+)", t.log("replay")) and _updates(t) > 0,
                   timeout=180, interval=0.2, what="a snapshot of at least 10 episodes and learner updates")
        t.kill("replay")
        killed_at = time.monotonic()
        # the snapshot as the killed server left it: every episode accepted before it must come back
        meta, arrays = read_snapshot(t.run_dir / "replay" / "buffer.snapshot")
        wait_until(lambda: "restored from snapshot" in t.log("replay"), timeout=60, what="the replay server's restore")
        restored = re.search(r"restored from snapshot .*episodes=(\d+) episodes_inserted=(\d+).*checksum=(\w+)",
                             t.log("replay"))
        assert int(restored.group(1)) == arrays["actions"].shape[0]
        assert int(restored.group(2)) == meta["episodes_inserted"]
        assert restored.group(3) == buffer_checksum(arrays) == meta["checksum"]
        assert "restart 1: replay started again" in t.out()
        # While it was gone the learner said it waited, the actor held its rounds, and both said when it was back
        wait_until(lambda: "[learner] a replay server is alive again after" in t.log("learner"), timeout=30,
                   what="the learner's line that the replay server is back")
        assert "[learner] waiting for a replay server" in t.log("learner") and "the replay server is gone" in t.log("learner")
        assert "[actor 0] no replay server alive" in t.log("actor0")
        # the actor says so when its loop next looks (it may still be finishing a round when the learner resumes)
        wait_until(lambda: "[actor 0] a replay server is alive after" in t.log("actor0"), timeout=60,
                   what="the actor's line that a replay server is back")
        assert t.wait(timeout=300) == 0, t.out()[-3000:]
        last = final_row(t.run_dir)
        assert last["restarts"] == 1 and last["env_steps"] >= 5000
        # The learner trained again after the restart: its updates rose past where the outage left them. Read from the
        # finished run's rows, not waited for while it runs: an actor sending what it held can end a 5,000-step budget
        # within a second of the restore, before any fixed number of further updates.
        after = [r for r in t.rows() if r["restarts"] == 1]
        assert after and max(r["updates"] for r in after) > min(r["updates"] for r in after), after
        again = next(r for r in after if r["updates"] > after[0]["updates"])
        print(f"learner updating again by wall_time_s {again['wall_time_s']:.1f} (replay killed {time.monotonic() - killed_at:.0f} s before the run ended)")
        assert processes_mentioning(str(t.run_dir)) == []
    finally:
        t.close()


def test_kill9_learner_resumes_with_higher_versions_that_the_actors_follow(tmp_path):
    t = Train(tmp_path, *REACH, "--total-env-steps", "5000", "--eval-every", "2500", "--eval-episodes", "5",
              "--checkpoint-every-s", "2")
    try:
        ck = t.run_dir / "checkpoints"
        wait_until(lambda: list(ck.glob("env_steps_*.pt")) and _updates(t) >= 100, timeout=180, interval=0.2,
                   what="a checkpoint after 100 updates")
        versions_before = max(r["policy_version"] for r in t.rows())
        wall_before = max(r["wall_time_s"] for r in t.rows())
        lease = int((ck / "policy_version.lease").read_text())  # every version the learner published is <= this
        t.kill("learner")
        killed_at = time.monotonic()
        wait_until(lambda: "restart 1: learner resumed from its checkpoint" in t.out(), timeout=30,
                   what="the learner's restart")
        wait_until(lambda: max(r["policy_version"] for r in t.rows()) > lease, timeout=120,
                   what="the resumed learner's rows")
        print(f"resumed learner writing rows {time.monotonic() - killed_at:.1f} s after kill -9 of the learner")
        assert "resuming from" in t.log("learner")
        snap = _status(t.run_dir)
        assert snap["actors"] and snap["actors"][0]["policy_version"] > lease  # the actor took the new weights
        assert snap["restarts"] == 1
        assert t.wait(timeout=300) == 0, t.out()[-3000:]
        rows = t.rows()
        assert max(r["policy_version"] for r in rows) > versions_before
        assert rows[-1]["wall_time_s"] > wall_before and rows[-1]["restarts"] == 1
        assert final_row(t.run_dir)["env_steps"] >= 5000
        assert processes_mentioning(str(t.run_dir)) == []
    finally:
        t.close()


def test_each_component_exits_within_seconds_of_sigterm_with_its_state_written(tmp_path):
    """By hand, as across machines: actor, replay server and learner each stop on SIGTERM in a few seconds; the
    replay server writes its snapshot, the learner its checkpoint and final row; every session is closed (the
    process exits 0 by itself)."""
    from common.transport import free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    run_dir = tmp_path / "run"
    common = ["--run-id", "clean", "--env", "FetchReach-v4", "--run-dir", str(run_dir), "--total-env-steps", "1000000"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cli = [sys.executable, "-m", "coop"]
    logs = {n: open(tmp_path / f"{n}.out", "w") for n in ("replay", "learner", "actor")}
    procs = {
        "replay": subprocess.Popen(cli + ["replay", *common, "--listen", ep, "--snapshot", "on"], stdout=logs["replay"],
                                   stderr=subprocess.STDOUT, env=env),
        "learner": subprocess.Popen(cli + ["learner", *common, "--connect", ep, "--log-every-s", "1"],
                                    stdout=logs["learner"], stderr=subprocess.STDOUT, env=env),
        "actor": subprocess.Popen(cli + ["actor", *common, "--connect", ep], stdout=logs["actor"],
                                  stderr=subprocess.STDOUT, env=env),
    }
    try:
        wait_until(lambda: (run_dir / "metrics.csv").exists() and any(r["updates"] > 0 for r in read_metrics(
            run_dir / "metrics.csv")), timeout=180, interval=0.2, what="training")
        for name in ("actor", "replay", "learner"):
            t0 = time.monotonic()
            procs[name].send_signal(signal.SIGTERM)
            rc = procs[name].wait(timeout=10)
            took = time.monotonic() - t0
            out = (tmp_path / f"{name}.out").read_text()
            assert rc == 0, f"{name} exited {rc}:\n{out[-2000:]}"
            assert took < 6.0, f"{name} took {took:.1f} s to stop"
            print(f"{name} stopped {took:.2f} s after SIGTERM")
        assert "final snapshot" in (tmp_path / "replay.out").read_text()
        _, arrays = read_snapshot(run_dir / "replay" / "buffer.snapshot")
        assert arrays["actions"].shape[0] > 0
        assert final_row(run_dir)["final"] == 1.0 and (run_dir / "checkpoints" / "latest.pt").exists()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in logs.values():
            f.close()


def test_learner_without_a_replay_server_gives_up_after_replay_wait_s(tmp_path):
    from common.transport import free_tcp_port

    run_dir = tmp_path / "run"
    t0 = time.monotonic()
    # A peer (a standalone learner is a client unless told otherwise, and a client without a router cannot start):
    # the endpoint it connects to stays empty, so no replay server ever appears.
    out = coop("learner", "--run-id", "alone", "--env", "FetchReach-v4", "--run-dir", str(run_dir), "--mode", "peer",
               "--connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--replay-wait-s", "3", timeout=120, check=False)
    assert out.returncode == 1, out.stdout + out.stderr
    # it said at once that it waits, for how long, and why it gave up
    assert "[learner] waiting for a replay server of run 'alone': no replay server alive yet (waiting up to 3 s, " \
           "--replay-wait-s)" in out.stdout, out.stdout
    assert "replay_wait_s: no replay server alive for run 'alone' for 3 s" in out.stderr
    assert "checkpointing and exiting" in out.stdout
    assert time.monotonic() - t0 < 60
    assert (run_dir / "checkpoints" / "latest.pt").exists()


def test_a_stray_stop_does_not_end_the_run(tmp_path):
    """A Control 'stop' from someone else than the learner ends the replay server and the actor with status 0 before
    the learner has finished: `coop train` treats them as dead, restarts them, and the run reaches its budget. (An
    open run: with per-run credentials, the default, no one but the learner may send a stop at all: test_trust.)"""
    from common.compat import tomllib
    from common.config import ZenohConfig
    from common.messages import Control, key_control
    from common.transport import open_session

    t = Train(tmp_path, *REACH, "--total-env-steps", "3000", "--eval-every", "3000", "--eval-episodes", "5",
              "--snapshot", "on", "--open-run")
    try:
        wait_until(lambda: _updates(t) > 0, timeout=180, interval=0.2, what="training")
        run_id = tomllib.loads((t.run_dir / "config.toml").read_text())["run"]["run_id"]
        endpoint = (t.run_dir / "endpoint.txt").read_text().strip()
        with open_session(ZenohConfig(connect=[endpoint])) as s:
            pub = s.declare_publisher(key_control(run_id))
            wait_until(lambda: pub.matching_status.matching, timeout=30, what="the components' control subscribers")
            pub.put(Control("stop", "stray").encode())
            pub.undeclare()
        wait_until(lambda: "replay exited with 0 before the learner finished" in t.out(), timeout=60,
                   what="the replay server's exit to be reported")
        assert t.wait(timeout=300) == 0, t.out()[-3000:]
        last = final_row(t.run_dir)
        assert last["env_steps"] >= 3000 and last["restarts"] >= 2  # the replay server and the actor
        assert "restored from snapshot" in t.log("replay")
        assert processes_mentioning(str(t.run_dir)) == []
    finally:
        t.close()
