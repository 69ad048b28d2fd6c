"""`coop status`: a live view of a running job, from the components' `Stats` messages and liveliness tokens.

    coop status --run-dir runs/reach                       # run id from config.toml, endpoint from endpoint.txt
    coop status --run-id 20260101-120000-abc123 --connect tcp/10.0.0.5:7447
    coop status --run-dir runs/reach --once --json         # one snapshot, a JSON object as the last line
    coop status --zenoh-config runs/reach/zenoh.json5      # join with the run's credentials (what --run-dir does)

It joins the run's Zenoh network as one more peer (or client), subscribes to every component's stats
(`key_stats_all`) and liveliness tokens (`key_alive_all`), and shows, per role:

- learner: updates, updates/s (derived from successive stats), policy version, env steps of the budget, eval
  success, losses (from RUN_DIR/metrics.csv when the run directory is known);
- replay: size of capacity, bytes, insert and sample rates, the rate limiter's insert permission, rejected messages;
- actors: alive, env steps, env steps/s, episodes, policy version and policy lag (learner's version - actor's),
  training success.

Without a run id it listens to ``coop/*/stats/**`` and picks the run it hears, if it hears exactly one.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

from coop.status_board import RATE_MIN_SPAN_S, StatusBoard, parse_key
from coop.status_render import render

HELP = "Live view of a running job: actors, replay server, learner, rates, eval success, policy lag."


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("status", help=HELP, description=HELP)
    p.add_argument(
        "--run-dir", help="Run directory of a `coop train` job: run id from config.toml, endpoint from endpoint.txt."
    )
    p.add_argument("--run-id", help="Run id (default: from --run-dir, or the single run heard on the network).")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable; default: --run-dir's).",
    )
    p.add_argument(
        "--mode", choices=("peer", "client"), default="peer", help="Zenoh mode of this session (default: peer)."
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh configuration (JSON5: endpoints, credentials, TLS) merged under the flags; default with --run-dir: "
        "RUN_DIR/zenoh.json5 when the run has one (a `coop train` run's credentials for joining it by hand).",
    )
    p.add_argument("--once", action="store_true", help="Print one snapshot and exit (0: stats seen, 1: nothing seen).")
    p.add_argument("--timeout", type=float, default=30.0, help="--once: seconds to wait for stats (default: 30).")
    p.add_argument("--json", action="store_true", help="--once: also print the snapshot as a JSON object, last line.")
    p.add_argument(
        "--interval", type=float, default=1.0, help="Seconds between refreshes of the live view (default: 1)."
    )
    return p


# ------------------------------------------------------------------------------------------------------ the command
def _endpoints_and_run(args: argparse.Namespace) -> tuple[list[str], str | None, str]:
    """(endpoints to connect to, run id if known, Zenoh configuration file or '')."""
    run_id, connect, zfile = args.run_id, list(args.connect or []), args.zenoh_config or ""
    if args.run_dir:
        from coop.tool_flags import read_run_config

        run_dir = Path(args.run_dir)
        run_id = run_id or read_run_config(str(run_dir))["run"].run_id or None
        if not zfile and (run_dir / "zenoh.json5").exists():
            zfile = str(run_dir / "zenoh.json5")
        ep_file = run_dir / "endpoint.txt"
        if not connect and not zfile:
            if not ep_file.exists():
                raise FileNotFoundError(f"run-dir: no endpoint.txt in {run_dir} (give --connect ENDPOINT)")
            connect = [line.strip() for line in ep_file.read_text().splitlines() if line.strip()]
    if not connect and not zfile:
        raise ValueError(
            "give --run-dir of a `coop train` job, --zenoh-config FILE, or --connect ENDPOINT of a component or router"
        )
    return connect, run_id, zfile


class _Listener:
    """The Zenoh side: stats and liveliness of one run (or of every run, until we know which) into boards."""

    def __init__(self, session, run_id: str | None, run_dir: str | None) -> None:
        from common.messages import key_alive_all, key_stats_all
        from common.rejections import Rejections, guarded

        self.run_id, self.run_dir = run_id, run_dir
        self.boards: dict[str, StatusBoard] = {}
        self._lock = threading.Lock()
        self.rejections = Rejections("status")
        stats_key = key_stats_all(run_id) if run_id else "coop/*/stats/**"
        alive_key = key_alive_all(run_id) if run_id else "coop/*/alive/*/*"
        self._subs = [
            session.declare_subscriber(stats_key, guarded(self._on_stats, self.rejections, "stats")),
            session.liveliness().declare_subscriber(
                alive_key, guarded(self._on_alive, self.rejections, "liveliness"), history=True
            ),
        ]

    def board(self, run_id: str) -> StatusBoard:
        with self._lock:
            if run_id not in self.boards:
                self.boards[run_id] = StatusBoard(run_id, self.run_dir if run_id == self.run_id else None)
            return self.boards[run_id]

    def _on_stats(self, sample) -> None:
        from common.messages import Stats

        parsed = parse_key(str(sample.key_expr))
        if parsed is None:
            return
        st = Stats.decode(sample.payload.to_bytes())
        run, _, role, ident = parsed
        self.board(run).on_stats(role, ident, st.values)

    def _on_alive(self, sample) -> None:
        import zenoh

        parsed = parse_key(str(sample.key_expr))
        if parsed is not None:
            run, _, role, ident = parsed
            self.board(run).on_alive(role, ident, sample.kind == zenoh.SampleKind.PUT)

    def current(self) -> StatusBoard | None:
        """The board of our run: the one asked for, or the single run heard (None while unknown)."""
        if self.run_id:
            return self.board(self.run_id)
        with self._lock:
            runs = sorted(self.boards)
        if len(runs) > 1:
            raise ValueError(f"run-id: several runs on this network ({', '.join(runs)}); pass --run-id")
        return self.boards[runs[0]] if runs else None

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass


def _wait_once(listener: _Listener, timeout: float) -> StatusBoard | None:
    """Poll (bounded by `timeout`) until learner and replay stats arrived, then allow a few seconds more for enough
    learner stats to derive updates/s over a window, and for every live actor's first stats."""
    deadline = time.monotonic() + timeout
    ready_at = None
    while time.monotonic() < deadline:
        board = listener.current()
        if board is not None and board.seen("learner") and board.seen("replay"):
            ready_at = ready_at or time.monotonic()
            complete = board.span("learner") >= RATE_MIN_SPAN_S and not board.waiting_for_actors()
            if complete or time.monotonic() - ready_at > 2 * RATE_MIN_SPAN_S + 1.0:
                return board
        time.sleep(0.1)
    return listener.current()


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from common.config import ZenohConfig
    from common.transport import install_stop_handlers, open_session

    connect, run_id, zfile = _endpoints_and_run(args)
    tty = sys.stdout.isatty()
    console = Console(highlight=False) if tty else Console(width=100, no_color=True, highlight=False)
    cfg = ZenohConfig(mode=args.mode, connect=connect, zenoh_config=zfile)
    cfg.validate()
    where = ", ".join(connect) or zfile
    with open_session(cfg, client_connect_timeout_s=max(1.0, args.timeout)) as session:
        listener = _Listener(session, run_id, args.run_dir)
        try:
            if args.once:
                board = _wait_once(listener, args.timeout)
                snap = board.snapshot() if board is not None else None
                if snap is None or not (snap["learner"]["seen"] or snap["replay"]["seen"] or snap["actors"]):
                    print(
                        f"coop status: no stats heard from run {run_id or '(any)'} at {where} within "
                        f"{args.timeout:g}s",
                        file=sys.stderr,
                        flush=True,
                    )
                    if args.json:
                        print(json.dumps({"run_id": run_id, "seen": False}))
                    return 1
                console.print(render(snap, ascii_only=not tty))
                if args.json:
                    print(json.dumps({**snap, "seen": True}), flush=True)
                return 0
            return _live(listener, console, tty, args.interval, install_stop_handlers)
        finally:
            listener.close()


def _live(listener: _Listener, console, tty: bool, interval: float, install_stop_handlers) -> int:
    from rich.live import Live
    from rich.text import Text

    stop = threading.Event()
    install_stop_handlers(stop)
    waiting = Text("waiting for stats ...")

    def view():
        board = listener.current()
        return render(board.snapshot()) if board is not None else waiting

    if not tty:
        while not stop.wait(interval):
            console.print(render(listener.current().snapshot(), ascii_only=True) if listener.current() else waiting)
        return 0
    with Live(view(), console=console, refresh_per_second=4, screen=False) as live:
        while not stop.wait(interval):
            live.update(view())
    return 0
