"""`coop train`: the whole job on one machine, as separate OS processes over Zenoh on loopback.

The replay server (or, with --two-process, the replay server + learner pair) listens on a free loopback port; the
learner and actors connect to it as peers. The launcher waits for the learner to finish (it stops everyone with a
Control message at the end of the budget), then gives the others a bounded grace period before SIGTERM / SIGKILL.
Ctrl-C, SIGTERM or SIGHUP to the launcher stops every child the same way; if the launcher itself is killed, its
children stop on their own (coop/lifeline.py). No process is left behind. A component that dies is restarted
(`_Supervisor`, policy in coop/supervisor.py): an actor afresh, the replay server from its snapshot, the learner from
its checkpoint; with --no-restart a dead actor is reported and the run goes on with the others, and losing the replay
server or the last actor ends the run with an error (docs/design.md, "Faults and restarts").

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
from collections.abc import Callable
from pathlib import Path

from common.log import get_logger
from common.run_lock import HELD_ENV, RunDirLocked, run_lock
from common.threads import one_blas_thread
from common.transport import free_tcp_port, load_zenoh_file
from common.trust import hub_config, new_passwords, role_config, to_json5, users_file_text, write_private
from coop.components import write_run_config
from coop.lifeline import Lifeline
from coop.progress import OutputFollower, ProgressView, make_view
from coop.supervisor import RestartPolicy, RestartRecord, describe_exit, has_checkpoint, learner_finished, metrics_size

LOG = get_logger("coop")

GRACE_S = 15.0


def _child_env() -> dict:
    env = one_blas_thread(dict(os.environ))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)


class Child:
    """One component process in its own session. Its output goes to `log_path`, or, with `pipe_output`, to pipes
    (`proc.stdout`, `proc.stderr`) that the caller must drain (`follow_output`). With a `lifeline` the child ends
    when this process dies, by whatever signal (coop/lifeline.py)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, pipe_output: bool = False,
                 lifeline: Lifeline | None = None) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "ab")  # appending: a restarted component keeps its predecessor's log
        out = subprocess.PIPE if pipe_output else self._log
        env = _child_env()
        fds: tuple[int, ...] = ()
        if lifeline is not None:
            lifeline.env(env, log_path)
            fds = lifeline.fds
        self.proc = subprocess.Popen(argv, stdout=out, stderr=out, env=env, start_new_session=True, pass_fds=fds)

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


def code_version() -> str:
    """The commit of the checkout coop-rl runs from ('+dirty' if tracked files differ from it), or the package
    version where it is not a git checkout (an installed wheel)."""
    repo = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"coop-rl {version('coop-rl')}"
        except PackageNotFoundError:
            return "unknown"
    return head + ("+dirty" if dirty else "")


def train(cfgs: dict, stop: threading.Event) -> int:
    """The whole job, holding the run directory's lock (`common.run_lock`) from before its first write until every
    child has exited; its children run under it (`HELD_ENV`)."""
    run = cfgs["run"]
    run_id = run.run_id or new_run_id()
    run_dir = Path(run.run_dir or os.path.join("runs", run_id))
    try:
        with run_lock(run_dir, "coop train"):
            os.environ[HELD_ENV] = str(run_dir.resolve())
            try:
                return _train(cfgs, stop, run, run_id, run_dir)
            finally:
                os.environ.pop(HELD_ENV, None)
    except RunDirLocked as e:
        print(f"coop train: error: {e}", file=sys.stderr, flush=True)
        return 2


def _train(cfgs: dict, stop: threading.Event, run, run_id: str, run_dir: Path) -> int:
    if (run_dir / "metrics.csv").exists() and not cfgs["learner"].resume:
        print(f"coop train: error: run_dir: {run_dir} already holds a run; pass --resume to continue it or choose "
              "another --run-dir", file=sys.stderr, flush=True)
        return 2
    port = free_tcp_port()
    hub = f"tcp/127.0.0.1:{port}"
    user_zenoh = cfgs["zenoh"].zenoh_config
    cfgs["zenoh"].listen, cfgs["zenoh"].connect, cfgs["zenoh"].zenoh_config = [], [], ""
    run.launch_time = time.time()  # the learner's wall_time_s counts from here, so times include start-up
    run.code_version = run.code_version or code_version()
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
    LOG.info(f"[coop] run_id={run_id} run_dir={run_dir} env={cfgs['env'].env} mode={mode} hub={hub} {trust}")
    (run_dir / "endpoint.txt").write_text(hub + "\n")  # after the zenoh files: whoever sees it can join

    view = make_view(metrics=run_dir / "metrics.csv", total_env_steps=run.total_env_steps)
    lifeline = Lifeline()
    sup = _Supervisor(run, run_dir, view, lifeline, stop)
    logs = run_dir / "logs"
    learner_flags = ["--with-replay", *common_flags, *net("hub")] if run.two_process else [*common_flags, *net("learner")]
    if not run.two_process:
        sup.add("replay", lambda restart: base + ["replay", *common_flags, *net("hub")], logs / "replay.log")
    sup.add("learner", lambda restart: base + ["learner", *learner_flags, *sup.resume_flag(restart)], logs / "learner.log",
            pipe_output=True)
    for i in range(n_actors):
        sup.add(f"actor{i}", lambda restart, i=i: base + ["actor", *common_flags, *net("actor"), "--actor-id", str(i),
                                                          "--incarnation", str(sup.record.next_incarnation(i))],
                logs / f"actor{i}.log")

    rc = 0
    try:
        rc = sup.watch()
    finally:
        _shutdown(list(sup.children.values()), graceful=(rc == 0))
        sup.close()
        view.close()
        lifeline.close()
    if rc == 0:
        LOG.info(f"[coop] done: {run_dir / 'metrics.csv'}")
    return rc


class _Supervisor:
    """Starts the components, watches them, and restarts those that die (coop/supervisor.py has the policy).

    The learner exiting 0 ends the run. Any other component that exits before the learner has written its final
    metrics row (status 0 included: a stray Control 'stop') is dead: restarted when `run.restart`, else the run ends
    (replay server) or goes on without it (an actor, while one is left)."""

    def __init__(self, run, run_dir: Path, view: ProgressView, lifeline: Lifeline, stop: threading.Event) -> None:
        self.run, self.run_dir, self.view, self.lifeline, self.stop = run, run_dir, view, lifeline, stop
        self.policy = RestartPolicy(run.max_restarts, run.restart_window_s, run.restart_backoff_s)
        self.record = RestartRecord.load(run_dir)
        self.metrics_size_at_launch = metrics_size(run_dir)
        self.children: dict[str, Child] = {}
        self._argv: dict[str, Callable[[bool], list[str]]] = {}
        self._logs: dict[str, tuple[Path, bool]] = {}
        self._followers: list[OutputFollower] = []
        self._pending: dict[str, tuple[float, int | None]] = {}  # name -> (monotonic start time, exit status)
        self._restart_times: dict[str, list[float]] = {}
        self._lost: set[str] = set()
        self._done: set[str] = set()

    def resume_flag(self, restart: bool) -> list[str]:
        """A restarted learner resumes from its checkpoint (when it got as far as writing one)."""
        return ["--resume"] if restart and has_checkpoint(self.run_dir) else []

    def add(self, name: str, argv: Callable[[bool], list[str]], log: Path, pipe_output: bool = False) -> None:
        self._argv[name], self._logs[name] = argv, (log, pipe_output)
        self._start(name, restart=False)

    def _start(self, name: str, restart: bool) -> Child:
        log, pipe = self._logs[name]
        old = self.children.get(name)
        if old is not None:
            old.close()
        child = Child(name, self._argv[name](restart), log, pipe, self.lifeline)
        self.children[name] = child
        if pipe:
            self._followers.append(child.follow_output(self.view))
        if name.startswith("actor"):
            self.record.save()  # the incarnation counter moved
        return child

    # ------------------------------------------------------------------ the watch loop
    def watch(self) -> int:
        """Until the learner exits 0 (the run is over), the launcher is stopped, or a component cannot go on."""
        while True:
            if self.stop.is_set():
                LOG.info("[coop] interrupted: stopping all components")
                return 130
            learner = self.children["learner"]
            lrc = None if "learner" in self._pending else learner.poll()
            if lrc == 0:
                return 0
            if lrc is not None and not self._died("learner", lrc):
                LOG.warning(f"[coop] learner exited with {lrc}")
                return lrc
            for name, c in list(self.children.items()):
                if name == "learner" or name in self._pending or name in self._lost or name in self._done:
                    continue
                crc = c.poll()
                if crc is None:
                    continue
                if crc == 0 and learner_finished(self.run_dir, self.metrics_size_at_launch):
                    self._done.add(name)  # stopped by the learner's Control 'stop' at the end of the run
                    continue
                if self._died(name, crc):
                    continue
                if not name.startswith("actor"):
                    return 1  # without a replay server the run cannot go on
                self._lost.add(name)
                left = [n for n, x in self.children.items() if n.startswith("actor") and n not in self._lost
                        and (x.poll() is None or n in self._pending)]
                if not left:
                    LOG.warning("[coop] no actor left: stopping")
                    return 1
                LOG.warning(f"[coop] continuing with {len(left)} actor(s)")
            now = time.monotonic()
            for name, (when, rc) in list(self._pending.items()):
                if now >= when:
                    del self._pending[name]
                    self._restart(name, rc)
            self.stop.wait(0.2)

    def _died(self, name: str, rc: int) -> bool:
        """Report a dead component; True when a restart is scheduled."""
        c = self.children[name]
        if not self.run.restart:
            LOG.warning(f"[coop] {name} exited with {rc}:\n{c.tail()}")
            return False
        now = time.monotonic()
        delay = self.policy.delay(self._restart_times.get(name, []), now)
        if delay is None:
            LOG.warning(f"[coop] {name} {describe_exit(rc)}: restarted {self.policy.max_restarts} times within "
                 f"{self.policy.window_s:g} s already, giving up on it:\n{c.tail()}")
            self.record.note_event(name, rc, "gave up")
            self.record.save()
            return False
        how = {"replay": " from its snapshot", "learner": " from its checkpoint"}.get(name, "")
        when = "now" if delay == 0 else f"in {delay:g} s"
        LOG.warning(f"[coop] {name} {describe_exit(rc)}; restarting it{how} {when}:\n{c.tail(5)}")
        self._pending[name] = (now + delay, rc)
        return True

    def _restart(self, name: str, rc: int | None) -> None:
        self._restart_times.setdefault(name, []).append(time.monotonic())
        how = "resumed from its checkpoint" if name == "learner" and has_checkpoint(self.run_dir) else "started again"
        total = self.record.note_restart(name, rc, how)
        self.record.save()
        child = self._start(name, restart=True)
        n = self.record.by_component.get(name, 0)
        LOG.info(f"[coop] restart {total}: {name} {how} (pid {child.proc.pid}; its restart {n} in this run)")

    def close(self) -> None:
        for f in self._followers:
            f.join(timeout=5.0)  # the learner has exited: its pipes reach end of file at once
        for c in self.children.values():
            c.close()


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
