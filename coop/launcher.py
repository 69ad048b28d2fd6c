"""`coop train`: the whole job on one machine, as separate OS processes over Zenoh on loopback.

The replay server (or, with --two-process, the replay server + learner pair) listens on a free loopback port; the
learner and actors connect to it as peers. The launcher waits for the learner to finish (it stops everyone with a
Control message at the end of the budget), then gives the others a bounded grace period before SIGTERM / SIGKILL.
Ctrl-C or SIGTERM to the launcher stops every child the same way. No process is left behind. An actor that dies is
reported and the run goes on with the others; losing the replay server or the last actor ends the run with an error.

The learner's stdout and stderr come back through pipes into `coop.progress` (a live bar on a terminal, the
learner's lines unchanged otherwise) and into logs/learner.log; the other children write to their own log files.
The hub endpoint is written to RUN_DIR/endpoint.txt so that `coop status --run-dir RUN_DIR` can join the run.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.threads import one_blas_thread
from common.transport import free_tcp_port
from coop.components import write_run_config
from coop.progress import OutputFollower, ProgressView, make_view

GRACE_S = 15.0


def _child_env() -> dict:
    env = one_blas_thread(dict(os.environ))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)


class Child:
    """One component process in its own session. Its output goes to `log_path`, or, with `pipe_output`, to pipes
    (`proc.stdout`, `proc.stderr`) that the caller must drain (`follow_output`)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, pipe_output: bool = False) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "wb")
        out = subprocess.PIPE if pipe_output else self._log
        self.proc = subprocess.Popen(argv, stdout=out, stderr=out, env=_child_env(), start_new_session=True)

    def follow_output(self, view: ProgressView) -> OutputFollower:
        """Drain the pipes, line by line, into `view` and this child's log file (threads, until end of file)."""
        follower = OutputFollower(view, self._log)
        follower.follow(self.proc.stdout, "out")
        follower.follow(self.proc.stderr, "err")
        return follower

    def poll(self) -> int | None:
        return self.proc.poll()

    def terminate(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def tail(self, n: int = 20) -> str:
        self._log.flush()
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def close(self) -> None:
        self._log.close()


def train(cfgs: dict, stop: threading.Event) -> int:
    run = cfgs["run"]
    run_id = run.run_id or new_run_id()
    run_dir = Path(run.run_dir or os.path.join("runs", run_id))
    if (run_dir / "metrics.csv").exists() and not cfgs["learner"].resume:
        print(f"coop train: error: run_dir: {run_dir} already holds a run; pass --resume to continue it or choose "
              "another --run-dir", file=sys.stderr, flush=True)
        return 2
    port = free_tcp_port()
    hub = f"tcp/127.0.0.1:{port}"
    cfgs["zenoh"].listen, cfgs["zenoh"].connect = [], []
    run.launch_time = time.time()  # the learner's wall_time_s counts from here, so times include start-up
    write_run_config(cfgs, run_dir, run_id)
    (run_dir / "endpoint.txt").write_text(hub + "\n")
    (run_dir / "logs").mkdir(exist_ok=True)
    cfg_path = str(run_dir / "config.toml")
    base = [sys.executable, "-m", "coop"]
    common_flags = ["--config", cfg_path, "--run-id", run_id, "--run-dir", str(run_dir)]
    n_actors = 1 if run.two_process else run.actors
    mode = "two-process" if run.two_process else f"{n_actors} actor(s)"
    print(f"[coop] run_id={run_id} run_dir={run_dir} env={cfgs['env'].env} mode={mode} hub={hub}", flush=True)

    view = make_view()
    children: list[Child] = []
    logs = run_dir / "logs"
    if run.two_process:
        learner = Child("learner", base + ["learner", "--with-replay", *common_flags, "--listen", hub], logs / "learner.log", True)
        children.append(learner)
    else:
        children.append(Child("replay", base + ["replay", *common_flags, "--listen", hub], logs / "replay.log"))
        learner = Child("learner", base + ["learner", *common_flags, "--connect", hub], logs / "learner.log", True)
        children.append(learner)
    follower = learner.follow_output(view)
    for i in range(n_actors):
        argv = base + ["actor", *common_flags, "--connect", hub, "--actor-id", str(i)]
        children.append(Child(f"actor{i}", argv, logs / f"actor{i}.log"))

    rc = 0
    lost: set[str] = set()  # actors that died: the run goes on while at least one is left
    try:
        while True:
            if stop.is_set():
                print("[coop] interrupted: stopping all components", flush=True)
                rc = 130
                break
            lrc = learner.poll()
            if lrc is not None:
                rc = lrc
                if lrc != 0:
                    print(f"[coop] learner exited with {lrc}", file=sys.stderr, flush=True)
                break
            failed = [c for c in children if c is not learner and c.poll() not in (None, 0) and c.name not in lost]
            for c in failed:
                print(f"[coop] {c.name} exited with {c.poll()}:\n{c.tail()}", file=sys.stderr, flush=True)
                lost.add(c.name)
            actors_left = [c for c in children if c.name.startswith("actor") and c.poll() is None]
            if any(not c.name.startswith("actor") for c in failed) or (failed and not actors_left):
                # Without the replay server, or with no actor left, the run cannot go on.
                rc = 1
                break
            if failed:
                print(f"[coop] continuing with {len(actors_left)} actor(s)", file=sys.stderr, flush=True)
            stop.wait(0.2)
    finally:
        _shutdown(children, graceful=(rc == 0))
        follower.join(timeout=5.0)  # the learner has exited: its pipes reach end of file at once
        view.close()
        for c in children:
            c.close()
    if rc == 0:
        print(f"[coop] done: {run_dir / 'metrics.csv'}", flush=True)
    return rc


def _shutdown(children: list[Child], graceful: bool) -> None:
    """Let children exit on their own (they got Control 'stop'), then SIGTERM, then SIGKILL: bounded throughout."""
    deadline = time.monotonic() + (GRACE_S if graceful else 0.0)
    for c in children:
        c.wait(max(0.0, deadline - time.monotonic()))
    for c in children:
        c.terminate()
    deadline = time.monotonic() + GRACE_S
    for c in children:
        c.wait(max(0.0, deadline - time.monotonic()))
    for c in children:
        if c.poll() is None:
            c.kill()
            c.wait(5.0)
