"""Zenoh sessions, opened in one place.

`open_session(cfg)` returns a context manager; every session is closed on exit, so no process is kept alive by a
forgotten session. Multicast scouting is off unless asked for: components find each other through explicit endpoints.

`ZenohConfig.zenoh_config` names a Zenoh configuration file (Zenoh's JSON5: authentication, TLS, access control)
that is merged *under* the flags: a flag given with a non-default value (`--mode client`, `--connect ...`,
`--listen ...`, `--multicast-scouting`, `--no-shared-memory`) replaces the file's setting; a flag left at its default
only fills in what the file does not set.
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


def load_zenoh_file(path: str) -> zenoh.Config:
    """A Zenoh configuration file; ValueError naming the file when it is missing or not a valid configuration."""
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as e:
        raise ValueError(f"zenoh_config: {path}: {str(e).split(' at /')[0].strip()}") from None


CLIENT_CONNECT_TIMEOUT_S = 120.0  # a client's open waits this long for its router, then fails (a peer retries for good)


def zenoh_config(cfg: ZenohConfig, client_connect_timeout_s: float = CLIENT_CONNECT_TIMEOUT_S) -> zenoh.Config:
    """The session configuration: `cfg.zenoh_config`'s file (if any) with the flags merged over it."""
    defaults = ZenohConfig()
    conf = load_zenoh_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()

    def unset(key: str) -> bool:
        return not cfg.zenoh_config or conf.get_json(key) == "null"

    if cfg.mode != defaults.mode or unset("mode"):
        conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    if cfg.multicast_scouting != defaults.multicast_scouting or unset("scouting/multicast/enabled"):
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    # Same-host payloads above transport_optimization's threshold (3 KB) go through a shared-memory pool (16 MiB):
    # a 0.5 MB weights message costs its publisher and each subscriber ~0.6x the CPU (docs/performance.md).
    if cfg.shared_memory != defaults.shared_memory or not cfg.zenoh_config:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(cfg.shared_memory)))
    # A peer keeps retrying its connect endpoints instead of failing when it starts before them. A client cannot work
    # without its router, and its open blocks until connected: it gives up after a bounded time (wrong credentials or
    # a dead router must not hang a process for good).
    client = json.loads(conf.get_json("mode")) == "client"
    if unset("connect/timeout_ms"):
        conf.insert_json5("connect/timeout_ms", str(int(client_connect_timeout_s * 1000)) if client else "-1")
    if unset("connect/exit_on_failure"):
        conf.insert_json5("connect/exit_on_failure", "true" if client else "false")
    return conf


LOOPBACK_HOSTS = ("localhost", "::1", "[::1]")


def _host(endpoint: str) -> str:
    """The host of a Zenoh endpoint ``proto/host:port[#...]`` (IPv6 in brackets)."""
    addr = endpoint.split("/", 1)[-1].split("#", 1)[0]
    return addr.rsplit(":", 1)[0] if ":" in addr else addr


def is_loopback_endpoint(endpoint: str) -> bool:
    host = _host(endpoint)
    return host.startswith("127.") or host in LOOPBACK_HOSTS


def _json(conf: zenoh.Config, key: str):
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # noqa: BLE001 - a key this zenoh does not know: unset
        return None


def unauthenticated_listeners(conf: zenoh.Config) -> list[str]:
    """The endpoints a session of `conf` would listen on beyond loopback without authenticating who connects: none
    for a client; a peer's or router's listen endpoints (Zenoh's default, every interface, when none are set) unless
    user/password authentication (`transport/auth/usrpwd` with a users file) or mutual TLS (`tls/` endpoints with
    `transport/link/tls/enable_mtls`) guards them."""
    mode = _json(conf, "mode") or "peer"
    if mode == "client":
        return []
    listen = _json(conf, "listen/endpoints")
    if isinstance(listen, dict):  # per mode: {"router": [...], "peer": [...]}
        listen = listen.get(mode)
    endpoints = list(listen) if listen else [f"tcp/[::]:{7447 if mode == 'router' else 0} (Zenoh's default)"]
    if _json(conf, "transport/auth/usrpwd/dictionary_file"):
        return []
    mtls = bool(_json(conf, "transport/link/tls/enable_mtls"))
    return [ep for ep in endpoints if not is_loopback_endpoint(ep) and not (mtls and ep.startswith("tls/"))]


def refuse_open_listeners(cfg: ZenohConfig, role: str, open_run: bool) -> None:
    """Secure by default (issue 29): a `role` (router, replay server) that would listen beyond loopback without
    authentication refuses to start, unless `open_run`. RuntimeError, one line naming the flag."""
    if open_run:
        return
    bad = unauthenticated_listeners(zenoh_config(cfg))
    if bad:
        raise RuntimeError(
            f"{role} would listen on {', '.join(bad)} without authentication: give --zenoh-config with the run's "
            "credentials (user/password or mutual TLS; deploy/zenoh/), listen on loopback, or pass --open-run to "
            "accept anyone who reaches it"
        )


def zenoh_file_sets(path: str, key: str) -> bool:
    """Whether the Zenoh configuration file `path` sets `key` (False without a file)."""
    return bool(path) and load_zenoh_file(path).get_json(key) != "null"


@contextlib.contextmanager
def open_session(cfg: ZenohConfig, client_connect_timeout_s: float = CLIENT_CONNECT_TIMEOUT_S) -> Iterator[zenoh.Session]:
    """A Zenoh session for `cfg`, closed on exit. RuntimeError (with Zenoh's reason) when it cannot be opened: a
    client that found no router it may join (none up, or credentials refused) within `client_connect_timeout_s`."""
    conf = zenoh_config(cfg, client_connect_timeout_s)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        where = ", ".join(cfg.connect) or cfg.zenoh_config or "the configured endpoints"
        raise RuntimeError(f"zenoh: could not open a session ({where}): {str(e).split(' at /')[0].strip()}") from None
    try:
        yield session
    finally:
        session.close()


def ensure_sole(session: zenoh.Session, run_id: str, role: str, timeout_s: float = 2.0) -> None:
    """Refuse to start a second `role` (learner, replay) in a live run: RuntimeError when another one's liveliness
    token for this run answers. Call before declaring our own token (which would answer too)."""
    from common.messages import key_alive

    key = key_alive(run_id, role)
    alive = [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s) if r.ok is not None]
    if alive:
        raise RuntimeError(
            f"run {run_id!r} already has a live {role} (its liveliness token {key} answered): a second one would split "
            f"the run's {'weights and sampling' if role == 'learner' else 'episodes and batches'}; stop the other one "
            "or choose another --run-id"
        )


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
