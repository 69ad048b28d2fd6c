"""Zenoh sessions, opened in one place.

`open_session(cfg)` returns a context manager; every session is closed on exit, so no process is kept alive by a
forgotten session. Multicast scouting is off unless asked for: components find each other through explicit endpoints.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import threading
from collections.abc import Iterator

import zenoh

from common.config import ZenohConfig


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    # Same-host payloads above transport_optimization's threshold (3 KB) go through a shared-memory pool (16 MiB):
    # a 0.5 MB weights message costs its publisher and each subscriber ~0.6x the CPU (docs/performance.md).
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(cfg.shared_memory)))
    # Keep retrying the connect endpoints instead of failing when a component starts before its peer.
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/exit_on_failure", "false")
    return conf


@contextlib.contextmanager
def open_session(cfg: ZenohConfig) -> Iterator[zenoh.Session]:
    session = zenoh.open(zenoh_config(cfg))
    try:
        yield session
    finally:
        session.close()


def via_shared_memory(payload: zenoh.ZBytes) -> bool:
    """Whether a received payload arrived in Zenoh shared memory (same host, both sides with shared_memory on)."""
    return payload.as_shm() is not None


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on `host` (for local runs and tests)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT / SIGTERM / SIGHUP set `stop` so the main loop can finish, close its sessions and exit cleanly (SIGHUP:
    the terminal went away, which must not leave a run half-stopped)."""

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        if hasattr(signal, "SIGHUP"):
            signal.signal(signal.SIGHUP, handler)
