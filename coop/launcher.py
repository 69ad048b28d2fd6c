"""`coop train`: the whole job on one machine, as separate OS processes over Zenoh on loopback.

The replay server (or, with --two-process, the replay server + learner pair) listens on a free loopback port; the
learner and actors connect to it as peers. The launcher waits for the learner to finish (it stops everyone with a
Control message at the end of the budget), then gives the others a bounded grace period before SIGTERM / SIGKILL.
Ctrl-C or SIGTERM to the launcher stops every child the same way. No process is left behind. An actor that dies is
reported and the run goes on with the others; losing the replay server or the last actor ends the run with an error.

The learner's stdout and stderr come back through pipes into `coop.progress` (a live bar on a terminal, the
learner's lines unchanged otherwise) and into logs/learner.log; the other children write to their own log files.
The hub endpoint is written to RUN_DIR/endpoint.txt so that `coop status --run-dir RUN_DIR` can join the run.

Safe by default on one machine: the hub (the replay server's session, in Zenoh router mode) listens on 127.0.0.1
only, and the learner and actors are its clients (no listeners of their own, no direct links that would bypass the
hub). Unless `--open-run`, every role gets a fresh password at launch (RUN_DIR/zenoh/: the users file and one Zenoh
configuration per component, owner-only; passed to the children as files, never on a command line) and the hub
enforces the run's access control by role (`common.trust`). RUN_DIR/zenoh.json5 (mode 0600) holds the endpoint and
the 'status' role's credentials: `coop status --zenoh-config RUN_DIR/zenoh.json5` (or `--run-dir RUN_DIR`) joins the
run by hand. A `--zenoh-config FILE` given to `coop train` is merged under every component's configuration.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.threads import one_blas_thread
from common.transport import free_tcp_port, load_zenoh_file
from common.trust import hub_config, new_passwords, role_config, to_json5, users_file_text, write_private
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


def _merged(base: dict, over: dict) -> dict:
    """`over` deep-merged over `base` (maps merge, everything else is replaced)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_zenoh_files(run_dir: Path, run_id: str, hub: str, base_file: str, open_run: bool) -> dict[str, str]:
    """The Zenoh configuration file of each child role ('hub', 'learner', 'actor'; '' for none) and, for a run with
    credentials, RUN_DIR/zenoh.json5 for joining by hand. `base_file` (the user's --zenoh-config) lies under each."""
    base = json.loads(str(load_zenoh_file(base_file))) if base_file else {}
    if open_run:
        return {role: os.path.abspath(base_file) if base_file else "" for role in ("hub", "learner", "actor")}
    zdir = run_dir / "zenoh"
    zdir.mkdir(mode=0o700, parents=True, exist_ok=True)
    zdir.chmod(0o700)
    pw = new_passwords()
    users = zdir / "users.txt"
    write_private(users, users_file_text(pw))
    note = f"coop train run {run_id}: generated at launch, owner-only; the run's credentials for its %s."
    files = {
        "hub": hub_config([hub], str(users.resolve()), "replay", pw["replay"], run_id),
        "learner": role_config("learner", pw["learner"], [hub]),
        "actor": role_config("actor", pw["actor"], [hub]),
    }
    out = {}
    for role, cfg in files.items():
        path = zdir / f"{role}.json5"
        write_private(path, to_json5(_merged(base, cfg), note % (role if role != "hub" else "replay server (hub)")))
        out[role] = str(path.resolve())
    join = (
        f"coop train run {run_id}: how to join it by hand (owner-only; the 'status' role may read stats and "
        f"liveliness):\n  coop status --zenoh-config {run_dir / 'zenoh.json5'}"
    )
    write_private(run_dir / "zenoh.json5", to_json5(_merged(base, role_config("status", pw["status"], [hub])), join))
    return out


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
    user_zenoh = cfgs["zenoh"].zenoh_config
    cfgs["zenoh"].listen, cfgs["zenoh"].connect, cfgs["zenoh"].zenoh_config = [], [], ""
    run.launch_time = time.time()  # the learner's wall_time_s counts from here, so times include start-up
    write_run_config(cfgs, run_dir, run_id)
    (run_dir / "logs").mkdir(exist_ok=True)
    zfiles = write_zenoh_files(run_dir, run_id, hub, user_zenoh, run.open_run)
    cfg_path = str(run_dir / "config.toml")
    base = [sys.executable, "-m", "coop"]
    common_flags = ["--config", cfg_path, "--run-id", run_id, "--run-dir", str(run_dir)]

    def net(role: str) -> list[str]:
        """The hub listens (router mode, loopback only); everyone else is its client."""
        where = ["--mode", "router", "--listen", hub] if role == "hub" else ["--mode", "client", "--connect", hub]
        return where + (["--zenoh-config", zfiles[role]] if zfiles[role] else [])

    n_actors = 1 if run.two_process else run.actors
    mode = "two-process" if run.two_process else f"{n_actors} actor(s)"
    trust = "open (no credentials)" if run.open_run else "per-run credentials"
    print(f"[coop] run_id={run_id} run_dir={run_dir} env={cfgs['env'].env} mode={mode} hub={hub} {trust}", flush=True)
    (run_dir / "endpoint.txt").write_text(hub + "\n")  # after the zenoh files: whoever sees it can join

    view = make_view()
    children: list[Child] = []
    logs = run_dir / "logs"
    if run.two_process:
        learner = Child("learner", base + ["learner", "--with-replay", *common_flags, *net("hub")], logs / "learner.log", True)
        children.append(learner)
    else:
        children.append(Child("replay", base + ["replay", *common_flags, *net("hub")], logs / "replay.log"))
        learner = Child("learner", base + ["learner", *common_flags, *net("learner")], logs / "learner.log", True)
        children.append(learner)
    follower = learner.follow_output(view)
    for i in range(n_actors):
        argv = base + ["actor", *common_flags, *net("actor"), "--actor-id", str(i)]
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
