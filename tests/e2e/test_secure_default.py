"""Secure by default (issue 29): a `coop router` or replay server that would listen beyond loopback without
authentication refuses to start unless --open-run; with the run's credentials, or --open-run, it starts; standalone
roles are Zenoh clients unless told otherwise."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from common.transport import free_tcp_port
from common.trust import hub_config, new_passwords, to_json5, users_file_text, write_private
from coop.cli import _resolve, build_parser

COOP = [sys.executable, "-m", "coop"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def _refused(argv: list[str]) -> str:
    p = subprocess.run([*COOP, *argv], capture_output=True, text=True, timeout=120, env=ENV)
    assert p.returncode == 1, (p.returncode, p.stdout, p.stderr)
    (line,) = p.stderr.strip().splitlines()  # one line
    assert "without authentication" in line and "--open-run" in line, line
    return line


def _starts(argv: list[str]) -> str:
    """`coop ...` prints its listening line, then stops cleanly on SIGTERM."""
    p = subprocess.Popen([*COOP, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    try:
        first = p.stdout.readline()
        assert first.startswith("[router] listening"), first + p.stdout.read() if p.poll() is not None else first
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=60) == 0
        return first
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=30)


def test_an_open_router_beyond_loopback_is_refused_unless_open_run(tmp_path):
    port = free_tcp_port()
    line = _refused(["router"])  # the default: every interface, port 7447
    assert line.startswith("coop router: error: coop router would listen on tcp/0.0.0.0:7447")
    _refused(["router", "--listen", f"tcp/0.0.0.0:{port}"])
    assert f"tcp/0.0.0.0:{port}" in _starts(["router", "--listen", f"tcp/0.0.0.0:{port}", "--open-run"])
    _starts(["router", "--listen", f"tcp/127.0.0.1:{port}"])  # loopback only: nobody else can reach it


def test_a_router_with_the_runs_credentials_starts_beyond_loopback(tmp_path):
    port = free_tcp_port()
    pw = new_passwords()
    write_private(tmp_path / "users.txt", users_file_text(pw))
    hub = hub_config([f"tcp/0.0.0.0:{port}"], str(tmp_path / "users.txt"), "replay", pw["replay"], "r1")
    hub.pop("mode", None)
    write_private(tmp_path / "router.json5", to_json5(hub))
    _starts(["router", "--zenoh-config", str(tmp_path / "router.json5")])


def test_a_replay_server_listening_beyond_loopback_without_credentials_is_refused():
    port = free_tcp_port()
    line = _refused(["replay", "--env", "FetchReach-v4", "--listen", f"tcp/0.0.0.0:{port}"])
    assert line.startswith("coop replay: error: the replay server would listen")


@pytest.mark.parametrize(("argv", "mode"), [
    (["actor"], "client"),
    (["replay", "--connect", "tcp/10.0.0.5:7447"], "client"),
    (["learner"], "client"),
    (["replay", "--listen", "tcp/127.0.0.1:7447"], "peer"),  # a listener is a peer
    (["actor", "--mode", "peer"], "peer"),
])
def test_standalone_roles_are_clients_by_default(argv, mode):
    args = build_parser().parse_args(argv)
    assert _resolve(args)["zenoh"].mode == mode
