"""`coop credentials`, then a real `coop router`, replay server, learner and actor started by hand, each with nothing
but its own role's file as generated (the files say where to listen and connect): a small FetchReach run to its end,
with and without --tls. Meanwhile the status role's file hears the run, and the router refuses an outsider without
credentials, an actor holding the learner's password and (with --tls) another run's certificate; an actor's
credentials cannot stop the run. With --tls the actor runs with per-actor credentials (`--actors 1`: actor-0, bound to
id 0 by the router), without it with the shared actor role."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import ZenohConfig
from common.messages import Control, key_control, key_stats_all
from common.transport import free_tcp_port, open_session
from common.trust import to_json5, write_private
from tests.conftest import require_tool, wait_until
from tests.e2e.helpers import coop, final_row, processes_mentioning

pytestmark = pytest.mark.timeout(480)

RUN = "bycreds"
COOP = [sys.executable, "-m", "coop"]


def _json5(path: Path) -> dict:
    return json.loads("".join(line for line in path.read_text().splitlines(keepends=True) if not line.startswith("//")))


def _refused(cfg: ZenohConfig, who: str) -> None:
    with pytest.raises(RuntimeError, match="could not open"):
        with open_session(cfg, client_connect_timeout_s=3.0):
            raise AssertionError(f"{who} was admitted")


@pytest.mark.parametrize("tls", [False, True], ids=["passwords", "tls"])
def test_a_run_on_its_generated_credentials_refusing_everyone_else(tmp_path, tls):
    if tls:
        require_tool("openssl", "COOP_REQUIRE_OPENSSL", "coop credentials --tls makes the CA with it")
    proto, host, port = ("tls", "localhost", free_tcp_port()) if tls else ("tcp", "127.0.0.1", free_tcp_port())
    ep = f"{proto}/{host}:{port}"
    creds, run_dir = tmp_path / "creds", tmp_path / "run"
    flags = ["--listen", f"{proto}/0.0.0.0:{port}", "--connect", ep, *(["--tls"] if tls else [])]
    coop("credentials", "--run-id", RUN, "--out", str(creds), *flags, "--actors", "1", timeout=120)
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")

    def start(role: str, *extra: str, user: str | None = None) -> subprocess.Popen:
        user = user or role
        return subprocess.Popen([*COOP, role, "--zenoh-config", str(creds / user / f"{user}.json5"), *extra],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)

    common = ["--run-id", RUN, "--env", "FetchReach-v4", "--run-dir", str(run_dir)]
    procs = {"router": start("router")}  # every interface, no --open-run: it starts because its file authenticates
    try:
        first = procs["router"].stdout.readline()
        assert first.startswith("[router] listening"), first
        procs["learner"] = start("learner", *common, "--total-env-steps", "1500", "--eval-every", "1000",
                                 "--eval-episodes", "5")
        procs["actor"] = start("actor", *common, *(["--actor-id", "0"] if tls else []), user="actor-0" if tls else None)
        procs["replay"] = start("replay", *common)
        with contextlib.ExitStack() as stack:
            # The status role's file: it hears the run's stats (so the refusals below are not a dead network).
            status = stack.enter_context(open_session(ZenohConfig(zenoh_config=str(creds / "status" / "status.json5"))))
            heard: set[str] = set()
            status.declare_subscriber(key_stats_all(RUN), lambda s: heard.add(str(s.key_expr).split("/")[-2]))
            wait_until(lambda: {"learner", "replay", "actor"} <= heard, timeout=180, interval=0.2,
                       what="the stats of the learner, the replay server and the actor")
            # Refused at connection: no credentials; the actor's name with the learner's password; another run's.
            _refused(ZenohConfig(mode="client", connect=[ep]), "an outsider")
            wrong = _json5(creds / "actor" / "actor.json5")
            wrong["transport"]["auth"]["usrpwd"]["password"] = _json5(creds / "learner" / "learner.json5")["transport"][
                "auth"]["usrpwd"]["password"]
            write_private(tmp_path / "wrong.json5", to_json5(wrong))
            _refused(ZenohConfig(zenoh_config=str(tmp_path / "wrong.json5")), "an actor with the learner's password")
            if tls:
                other = tmp_path / "other"
                coop("credentials", "--run-id", RUN, "--out", str(other), *flags, timeout=120)
                theirs = _json5(other / "actor" / "actor.json5")
                # the right password, another run's certificate
                theirs["transport"]["auth"] = _json5(creds / "actor" / "actor.json5")["transport"]["auth"]
                write_private(tmp_path / "theirs.json5", to_json5(theirs))
                _refused(ZenohConfig(zenoh_config=str(tmp_path / "theirs.json5")), "another run's certificate")
            # Admitted but not allowed: an actor's credentials cannot stop the run (the budget is reached below).
            spoof = stack.enter_context(open_session(ZenohConfig(zenoh_config=str(creds / "actor" / "actor.json5"))))
            spoof.put(key_control(RUN), Control("stop", "an actor").encode())
        outs = {}
        for name in ("learner", "replay", "actor"):  # the learner's stop message ends the other two
            outs[name] = procs[name].communicate(timeout=300)[0]
            assert procs[name].returncode == 0, f"{name} exited {procs[name].returncode}:\n{outs[name][-3000:]}"
        last = final_row(run_dir)
        assert last["env_steps"] >= 1500 and last["updates"] > 0
        procs["router"].send_signal(signal.SIGINT)
        assert procs["router"].wait(timeout=60) == 0
        assert processes_mentioning(str(run_dir)) == [] and processes_mentioning(str(creds)) == []
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
