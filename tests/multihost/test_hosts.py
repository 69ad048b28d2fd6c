"""The namespace harness itself: hosts reach each other over their links, a link taken down cuts its host off, and the
namespaces go away when the body fails and when a previous session crashed before its teardown."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.multihost import netns
from tests.multihost.netns import PREFIX, Hosts, ip, list_namespaces, remove_stale

# Accept one connection on (host, port) and print what the other side sent.
SERVER = """
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind((sys.argv[1], int(sys.argv[2]))); s.listen(1); s.settimeout(30)
print("listening", flush=True)
c, _ = s.accept(); print(c.recv(100).decode(), flush=True)
"""
# Connect to (host, port) within 3 s and send a word; exit 1 when unreachable.
CLIENT = """
import socket, sys
try:
    socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=3).sendall(sys.argv[3].encode())
except OSError as e:
    print(e); sys.exit(1)
"""


def _connect(hosts: Hosts, src: str, dst: str, word: str) -> subprocess.CompletedProcess:
    return subprocess.run(hosts.exec_prefix(src) + [sys.executable, "-c", CLIENT, hosts.addr[dst], "7000", word],
                          capture_output=True, text=True, timeout=30)


def test_hosts_talk_over_their_links_and_a_link_down_cuts_one_off(netns_possible):
    with Hosts(("a", "b", "c")) as hosts:
        assert set(hosts.ns.values()) <= set(list_namespaces())
        assert ip("-n", hosts.ns["b"], "-4", "addr", "show", "eth0").stdout.count(hosts.addr["b"]) == 1
        for src, word in (("b", "hello-from-b"), ("c", "hello-from-c")):
            server = subprocess.Popen(hosts.exec_prefix("a") + [sys.executable, "-c", SERVER, hosts.addr["a"], "7000"],
                                      stdout=subprocess.PIPE, text=True)
            try:
                assert server.stdout.readline().strip() == "listening"
                res = _connect(hosts, src, "a", word)
                assert res.returncode == 0, res.stdout
                assert server.communicate(timeout=30)[0].strip() == word
            finally:
                if server.poll() is None:
                    server.kill()
                server.wait()
        # B to C crosses the hub's bridge; with B's link down nothing gets through, and up again it does.
        server = subprocess.Popen(hosts.exec_prefix("c") + [sys.executable, "-c", SERVER, hosts.addr["c"], "7000"],
                                  stdout=subprocess.PIPE, text=True)
        try:
            assert server.stdout.readline().strip() == "listening"
            hosts.set_link("b", up=False)
            assert not hosts.link_is_up("b")
            assert _connect(hosts, "b", "c", "lost").returncode == 1
            hosts.set_link("b", up=True)
            res = _connect(hosts, "b", "c", "b-to-c")
            assert res.returncode == 0, res.stdout
            assert server.communicate(timeout=30)[0].strip() == "b-to-c"
        finally:
            if server.poll() is None:
                server.kill()
            server.wait()
    assert not set(hosts.ns.values()) & set(list_namespaces())


def test_namespaces_are_removed_when_the_body_fails(netns_possible):
    hosts = Hosts(("a", "b"))
    with pytest.raises(RuntimeError, match="boom"):
        with hosts:
            assert set(hosts.ns.values()) <= set(list_namespaces())
            raise RuntimeError("boom")
    assert not set(hosts.ns.values()) & set(list_namespaces())
    hosts.close()  # idempotent


def test_leftovers_of_a_crashed_session_are_removed_and_live_sessions_kept(netns_possible):
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(done.stdout)  # a process that has exited: its session's namespaces are stale
    stale = f"{PREFIX}-{dead_pid}-abcd-a"
    live = f"{PREFIX}-{os.getppid()}-abcd-a"  # our parent runs: not stale, whoever made it
    other = f"x{PREFIX}-{dead_pid}-abcd-a"  # not a name of ours: never touched
    try:
        for name in (stale, live, other):
            ip("netns", "add", name)
        removed = remove_stale()
        names = list_namespaces()
        assert stale in removed and stale not in names
        assert live in names and other in names
    finally:
        for name in (stale, live, other):
            ip("netns", "del", name, check=False)


def test_the_skip_reason_names_what_is_missing(monkeypatch):
    monkeypatch.setattr(netns.os, "geteuid", lambda: 1000)
    assert "sudo python -m pytest -q tests/multihost" in netns.netns_problem()
    monkeypatch.setattr(netns.os, "geteuid", lambda: 0)
    monkeypatch.setattr(netns.shutil, "which", lambda name: None)
    assert "iproute2" in netns.netns_problem()
