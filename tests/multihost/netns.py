"""Hosts on one machine: Linux network namespaces joined by veth pairs (iproute2), for the multi-host tests.

`Hosts(("a", "b", "c"))` makes one namespace per host. The first host is the hub: it holds a bridge `br0` with the
hub's address, and every other host is joined to it by a veth pair (`v<host>` in the hub, a bridge port; `eth0` in the
host). Addresses come from a private range, 10.77.0.0/24 by default: the hub is .1, the others .2, .3, ... Nothing is
routed out of the namespaces: traffic goes only between them (and to each one's own loopback).

    with Hosts(("a", "b", "c")) as hosts:
        subprocess.run(hosts.exec_prefix("b") + ["ping", "-c1", hosts.addr["a"]])
        hosts.set_link("b", up=False)   # b's cable pulled: its eth0 down, the hub's port loses carrier

Names are unique per test session (`coopmh-<pid>-<4 hex>-<host>`) so two sessions never share a namespace, and
`remove_stale()` deletes the namespaces of sessions whose process is gone (a run that crashed before its teardown).
`close()` deletes every namespace it made, whatever state they are in; it is idempotent.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import subprocess

PREFIX = "coopmh"
_NAME = re.compile(rf"^{PREFIX}-(\d+)-[0-9a-f]{{4}}-[a-z0-9]+$")


def ip(*args: str, check: bool = True, timeout: float = 20.0) -> subprocess.CompletedProcess:
    """Run `ip ARGS`; on failure (with `check`) a RuntimeError with the command and its stderr."""
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise RuntimeError(f"`ip {' '.join(args)}` exited {proc.returncode}: {proc.stderr.strip()}")
    return proc


def list_namespaces() -> list[str]:
    """Names of the network namespaces `ip netns list` shows (the first word of each line)."""
    out = ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Delete the namespaces this module made in sessions whose process no longer runs; returns their names.
    Processes still inside one are left alone (they are not ours to kill: deleting the name detaches the namespace,
    which the kernel frees when its last process exits)."""
    removed = []
    for name in list_namespaces():
        m = _NAME.match(name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            ip("netns", "del", name, check=False)
            removed.append(name)
    return removed


def netns_problem() -> str | None:
    """Why these tests cannot make hosts here (None when they can): not root, no `ip`, or no network namespaces,
    veth pairs or bridges in this kernel or container, or no tmpfs mount inside one (each host's own /dev/shm: see
    tests/multihost/cluster.py). Tries it: one namespace with a bridge and a veth pair, deleted again."""
    if os.geteuid() != 0:
        return "network namespaces need root: run `sudo python -m pytest -q tests/multihost`"
    if shutil.which("ip") is None:
        return "no `ip` command (install iproute2)"
    probe = f"{PREFIX}-{os.getpid()}-{secrets.token_hex(2)}-probe"
    try:
        ip("netns", "add", probe)
        ip("-n", probe, "link", "add", "br0", "type", "bridge")
        ip("-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1")
        ip("netns", "exec", probe, "mount", "-t", "tmpfs", "-o", "size=1m", "coopmh-probe", "/dev/shm")
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        return f"cannot make network namespaces with a bridge and veth pairs here: {e}"
    finally:
        ip("netns", "del", probe, check=False)
    return None


class Hosts:
    """Network namespaces as hosts: the first one the hub (a bridge), each other one joined to it by a veth pair."""

    def __init__(self, hosts: tuple[str, ...] = ("a", "b", "c"), subnet: str = "10.77.0") -> None:
        if len(hosts) < 2 or len(set(hosts)) != len(hosts) or not all(re.fullmatch(r"[a-z0-9]+", h) for h in hosts):
            raise ValueError(f"hosts: at least two distinct lower-case names, got {hosts!r}")
        self.hosts = tuple(hosts)
        self.hub = hosts[0]
        self.tag = f"{PREFIX}-{os.getpid()}-{secrets.token_hex(2)}"
        self.ns = {h: f"{self.tag}-{h}" for h in hosts}
        self.addr = {h: f"{subnet}.{i + 1}" for i, h in enumerate(hosts)}
        self._made: list[str] = []

    def create(self) -> Hosts:
        """Make the namespaces, the bridge and the links, all up. On any failure what was made is deleted."""
        try:
            for h in self.hosts:
                ip("netns", "add", self.ns[h])
                self._made.append(self.ns[h])
                ip("-n", self.ns[h], "link", "set", "lo", "up")
            hub = self.ns[self.hub]
            ip("-n", hub, "link", "add", "br0", "type", "bridge")
            ip("-n", hub, "addr", "add", f"{self.addr[self.hub]}/24", "dev", "br0")
            ip("-n", hub, "link", "set", "br0", "up")
            for h in self.hosts[1:]:
                port = f"v{h}"[:15]
                ip("-n", hub, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", self.ns[h])
                ip("-n", hub, "link", "set", port, "master", "br0")
                ip("-n", hub, "link", "set", port, "up")
                ip("-n", self.ns[h], "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
                ip("-n", self.ns[h], "link", "set", "eth0", "up")
        except BaseException:
            self.close()
            raise
        return self

    def exec_prefix(self, host: str) -> list[str]:
        """The command prefix that runs a program on `host` (`ip netns exec` execs it in place: same pid)."""
        return ["ip", "netns", "exec", self.ns[host]]

    def set_link(self, host: str, up: bool) -> None:
        """Bring `host`'s link to the hub down (its cable pulled) or up again."""
        if host == self.hub:
            raise ValueError(f"host: {host!r} is the hub; take one of its peers' links down")
        ip("-n", self.ns[host], "link", "set", "eth0", "up" if up else "down")

    def link_is_up(self, host: str) -> bool:
        return "state UP" in ip("-n", self.ns[host], "link", "show", "eth0").stdout

    def close(self) -> None:
        """Delete every namespace made (their links go with them). Idempotent; never raises for a namespace that is
        already gone."""
        for name in list(self._made):
            ip("netns", "del", name, check=False)
        self._made = [n for n in self._made if n in list_namespaces()]

    def __enter__(self) -> Hosts:
        return self.create()

    def __exit__(self, *exc) -> None:
        self.close()
