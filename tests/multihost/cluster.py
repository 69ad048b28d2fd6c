"""Real `coop` processes on the hosts of `tests.multihost.netns.Hosts`, and what the test reads back from them.

Every process is started with `ip netns exec NS ...` (which execs in place, so the pid we hold is the component's
own) and is signalled only through that pid. Each one holds the read end of a `coop.lifeline.Lifeline`, and a
SIGTERM-on-parent-death, so a test session that dies by any signal takes its processes with it. Processes on the
hosts other than the hub get a /dev/shm of their own (a fresh tmpfs in their mount namespace): on one machine the
namespaces would otherwise share /dev/shm, and Zenoh would hand payloads between "hosts" through shared memory
instead of over the link. With it, Zenoh finds the other side's memory out of reach, exactly as between machines,
and every byte crosses the veth (the actors' `weights_via_shm` stays 0).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from coop.lifeline import Lifeline, set_parent_death_signal
from tests.multihost.netns import Hosts

REPO = Path(__file__).resolve().parents[2]
PRIVATE_SHM = 'mount -t tmpfs -o size=64m,mode=1777 coopmh-shm /dev/shm && exec "$@"'


@dataclass
class Proc:
    name: str
    host: str
    popen: subprocess.Popen
    log: Path
    started: float  # wall clock
    exit_codes: list[int] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.popen.send_signal(sig)

    def wait(self, timeout: float) -> int | None:
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def tail(self, chars: int = 2500) -> str:
        try:
            return self.log.read_text(errors="replace")[-chars:]
        except OSError:
            return ""


def _child_setup() -> None:
    set_parent_death_signal(signal.SIGTERM)  # kept across `ip netns exec`'s exec: it is no setuid program


class Cluster:
    """The processes of one multi-host run, by name. `start` runs a command on a host; `stop_all` ends whatever is
    left (SIGTERM, then SIGKILL after a bounded wait), only ever through the pids it started."""

    def __init__(self, hosts: Hosts, workdir: Path, run_id: str) -> None:
        self.hosts = hosts
        self.workdir = Path(workdir)
        self.run_id = run_id
        self.run_dir = self.workdir / "run"
        self.logs = self.workdir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.observed_path = self.workdir / "observed.json"
        self.endpoint = f"tcp/{hosts.addr[hosts.hub]}:7447"
        self.procs: dict[str, Proc] = {}
        self.retired: list[Proc] = []  # processes replaced under the same name (a restarted learner)
        self._lifeline = Lifeline()

    # ------------------------------------------------------------------ processes
    def start(self, name: str, host: str, argv: list[str]) -> Proc:
        if name in self.procs:
            old = self.procs.pop(name)
            if old.alive():
                raise RuntimeError(f"{name}: still running (pid {old.pid})")
            self.retired.append(old)
        log = self.logs / f"{name}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
        self._lifeline.env(env, log)
        cmd = self.hosts.exec_prefix(host)
        if host != self.hosts.hub:
            cmd += ["sh", "-c", PRIVATE_SHM, "sh"]
        with open(log, "ab") as fh:
            fh.write(f"$ {' '.join(argv)}   # on host {host}\n".encode())
            fh.flush()
            popen = subprocess.Popen(cmd + argv, cwd=REPO, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, pass_fds=self._lifeline.fds,
                                     preexec_fn=_child_setup, start_new_session=True)
        proc = Proc(name, host, popen, log, time.time())
        self.procs[name] = proc
        return proc

    def coop(self, name: str, host: str, command: str, *args: str) -> Proc:
        """`coop COMMAND --config RUN.toml ARGS` on `host` (the run's config: see `write_config`)."""
        return self.start(name, host, [sys.executable, "-m", "coop", command, "--config", str(self.config), *args])

    def actor(self, name: str, host: str, actor_id: int, *args: str) -> Proc:
        return self.coop(name, host, "actor", "--connect", self.endpoint, "--actor-id", str(actor_id), *args)

    def learner(self, *args: str) -> Proc:
        return self.coop("learner", self.hosts.hub, "learner", "--connect", self.endpoint, *args)

    def stop_all(self, grace_s: float = 15.0) -> None:
        """SIGTERM every process still running (actors first, the router last), wait up to `grace_s`, SIGKILL the
        rest and reap them."""
        order = sorted(self.procs.values(), key=lambda p: {"router": 2, "observer": 1}.get(p.name, 0))
        for p in order:
            p.signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in order:
            p.wait(max(0.1, deadline - time.monotonic()))
        for p in [*order, *self.retired]:
            if p.alive():
                p.popen.kill()
            p.wait(10.0)
        self._lifeline.close()

    def report(self, names: list[str] | None = None) -> str:
        """The logs' tails, for failure messages."""
        procs = [self.procs[n] for n in names] if names else list(self.procs.values())
        return "\n".join(f"--- {p.name} on {p.host} (pid {p.pid}, exit {p.popen.poll()}):\n{p.tail()}" for p in procs)

    # ------------------------------------------------------------------ the run's configuration
    def write_config(self, sections: dict[str, dict]) -> Path:
        """The TOML every component of the run reads (`--config`), with run_id and run_dir filled in."""
        sections = {k: dict(v) for k, v in sections.items()}
        sections.setdefault("run", {}).update(run_id=self.run_id, run_dir=str(self.run_dir))
        lines = []
        for sec, values in sections.items():
            lines.append(f"[{sec}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
            lines.append("")
        self.config = self.workdir / "run.toml"
        self.config.write_text("\n".join(lines))
        return self.config

    # ------------------------------------------------------------------ what came back
    def observed(self) -> dict:
        """The observer's latest record (see tests/multihost/observer.py); empty lists until it wrote one."""
        try:
            return json.loads(self.observed_path.read_text())
        except (OSError, ValueError):
            return {"t": 0.0, "episodes": {}, "weights": [], "alive": [], "stats": {}, "errors": {}}

    def metrics(self) -> list[dict]:
        from learner.metrics import read_metrics

        path = self.run_dir / "metrics.csv"
        return read_metrics(path) if path.exists() else []
