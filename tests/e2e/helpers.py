from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from benchmarks._common import live_processes
from learner.metrics import read_metrics


def coop(*args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    """Run the real `coop` command line as a subprocess."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, "-m", "coop", *args], capture_output=True, text=True, timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"coop {' '.join(args)} exited {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
    return proc


def processes_mentioning(text: str) -> list[str]:
    """Command lines of live processes whose argv mentions `text` (e.g. a unique run directory)."""
    return [f"{pid}: {cmd}" for pid, cmd in live_processes() if text in cmd]


def final_row(run_dir: Path) -> dict:
    rows = read_metrics(run_dir / "metrics.csv")
    finals = [r for r in rows if r.get("final") == 1.0]
    assert finals, f"no final row in {run_dir / 'metrics.csv'}"
    return finals[-1]


def best_eval(run_dir: Path) -> float:
    rows = read_metrics(run_dir / "metrics.csv")
    return max(r["eval_success"] for r in rows if r["eval_success"] is not None)


def _socket_inodes(pid: int) -> set[str]:
    out = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return out
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(target[8:-1])
    return out


def _addr(hex_addr: str) -> str:
    """/proc/net/tcp's 'AABBCCDD:PPPP' (little-endian words) as 'a.b.c.d:port' or '[v6]:port'."""
    import ipaddress

    host, port = hex_addr.split(":")
    raw = bytes.fromhex(host)
    raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    ip = ipaddress.ip_address(raw)
    return f"{ip}:{int(port, 16)}" if ip.version == 4 else f"[{ip}]:{int(port, 16)}"


def bound_sockets(pid: int) -> list[tuple[str, str]]:
    """(protocol, local address) of every socket of `pid` that accepts traffic from others: TCP sockets in LISTEN and
    unconnected (bound) UDP sockets, read from /proc/<pid>/net/{tcp,tcp6,udp,udp6} matched to the process's fds."""
    inodes = _socket_inodes(pid)
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            local, remote, state, inode = f[1], f[2], f[3], f[9]
            unconnected_udp = proto.startswith("udp") and set(remote.split(":")[1]) == {"0"}
            if inode in inodes and (state == "0A" or unconnected_udp):
                out.append((proto, _addr(local)))
    return out


def is_loopback(addr: str) -> bool:
    import ipaddress

    host = addr.rsplit(":", 1)[0].strip("[]")
    return ipaddress.ip_address(host).is_loopback
