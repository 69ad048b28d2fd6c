"""`coop status`: a live view of a running job, from the components' `Stats` messages and liveliness tokens.

    coop status --run-dir runs/reach                       # run id from config.toml, endpoint from endpoint.txt
    coop status --run-id 20260101-120000-abc123 --connect tcp/10.0.0.5:7447
    coop status --run-dir runs/reach --once --json         # one snapshot, a JSON object as the last line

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
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HELP = "Live view of a running job: actors, replay server, learner, rates, eval success, policy lag."

RATE_WINDOW_S = 10.0  # rates derived over the last this many seconds of stats ...
RATE_MIN_SPAN_S = 2.5  # ... once they span at least this long; before that, the components' since-start means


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
    p.add_argument("--once", action="store_true", help="Print one snapshot and exit (0: stats seen, 1: nothing seen).")
    p.add_argument("--timeout", type=float, default=30.0, help="--once: seconds to wait for stats (default: 30).")
    p.add_argument("--json", action="store_true", help="--once: also print the snapshot as a JSON object, last line.")
    p.add_argument(
        "--interval", type=float, default=1.0, help="Seconds between refreshes of the live view (default: 1)."
    )
    return p


# ------------------------------------------------------------------------------------------------------ the model
def parse_key(key: str) -> tuple[str, str, str, str] | None:
    """'coop/<run>/<kind>/<role>/<ident>' -> (run, kind, role, ident), kind 'stats' | 'alive'; None otherwise."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != "coop" or parts[2] not in ("stats", "alive"):
        return None
    return parts[1], parts[2], parts[3], parts[4]


def _finite(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


@dataclass
class Component:
    """What we know of one component: its latest stats, its liveliness, and a short history for rates."""

    role: str
    ident: str
    alive: bool | None = None
    values: dict[str, Any] = field(default_factory=dict)
    messages: int = 0
    last_seen: float | None = None
    history: deque = field(default_factory=lambda: deque(maxlen=64))  # (t, values)

    def rate(self, key: str, time_key: str | None = None) -> float | None:
        """d values[key] / dt over the last RATE_WINDOW_S of stats; dt from values[time_key] when the component
        reports its own clock, else from arrival times."""
        pts = [(values.get(time_key) if time_key else t, values.get(key)) for t, values in self.history]
        pts = [(float(t), float(v)) for t, v in pts if _finite(t) is not None and _finite(v) is not None]
        if len(pts) < 2:
            return None
        t1, v1 = pts[-1]
        t0, v0 = next((t, v) for t, v in pts if t1 - t <= RATE_WINDOW_S)
        return (v1 - v0) / (t1 - t0) if t1 - t0 >= RATE_MIN_SPAN_S else None

    def span(self) -> float:
        """Seconds between the oldest and newest stats kept."""
        return self.history[-1][0] - self.history[0][0] if len(self.history) > 1 else 0.0


class StatusBoard:
    """Folds stats messages and liveliness events of one run into the snapshot `coop status` shows. Thread-safe;
    pure (no Zenoh): feed it with `on_stats` / `on_alive`."""

    def __init__(self, run_id: str, run_dir: str | None = None) -> None:
        self.run_id = run_id
        self.run_dir = Path(run_dir) if run_dir else None
        self._lock = threading.Lock()
        self._components: dict[tuple[str, str], Component] = {}
        self._metrics_cache: tuple[float, dict] | None = None

    def _get(self, role: str, ident: str) -> Component:
        return self._components.setdefault((role, ident), Component(role, ident))

    def on_stats(self, role: str, ident: str, values: dict[str, Any], now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            c = self._get(role, ident)
            c.values, c.messages, c.last_seen = dict(values), c.messages + 1, now
            c.history.append((now, dict(values)))

    def on_alive(self, role: str, ident: str, alive: bool) -> None:
        with self._lock:
            self._get(role, ident).alive = alive

    def seen(self, role: str) -> int:
        """How many stats messages of `role` arrived (all idents together)."""
        with self._lock:
            return sum(c.messages for (r, _), c in self._components.items() if r == role)

    def span(self, role: str, ident: str = "0") -> float:
        with self._lock:
            c = self._components.get((role, ident))
            return c.span() if c is not None else 0.0

    def waiting_for_actors(self) -> bool:
        """True while some actor is alive but has sent no stats yet."""
        with self._lock:
            return any(c.alive and not c.messages for (r, _), c in self._components.items() if r == "actor")

    def _latest_metrics(self) -> dict:
        if self.run_dir is None:
            return {}
        path = self.run_dir / "metrics.csv"
        try:
            mtime = path.stat().st_mtime
        except OSError:
            return {}
        if self._metrics_cache is None or self._metrics_cache[0] != mtime:
            from learner.metrics import read_metrics

            try:
                rows = read_metrics(path)
            except (OSError, ValueError):
                rows = []
            self._metrics_cache = (mtime, rows[-1] if rows else {})
        return self._metrics_cache[1]

    def snapshot(self, now: float | None = None) -> dict[str, Any]:
        """Everything shown, as plain JSON-able data (NaN -> None)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            comps = {k: c for k, c in self._components.items()}
            learner = comps.get(("learner", "0"))
            replay = comps.get(("replay", "0"))
            out: dict[str, Any] = {"run_id": self.run_id}

            def base(c: Component | None) -> dict[str, Any]:
                if c is None:
                    return {"seen": False, "alive": None}
                age = None if c.last_seen is None else round(now - c.last_seen, 2)
                return {"seen": c.messages > 0, "alive": c.alive, "age_s": age, **c.values}

            lv = base(learner)
            if learner is not None:
                wall = _finite(lv.get("wall_time_s"))
                for key in ("updates", "env_steps"):
                    r = learner.rate(key, "wall_time_s")
                    if r is None and wall and _finite(lv.get(key)) is not None:
                        r = lv[key] / wall  # the mean since the start, until there is a window of stats
                    lv[f"{key}_per_s"] = r
            metrics = self._latest_metrics()
            for col in ("critic_loss", "actor_loss", "q_mean"):
                if lv.get(col) is None and metrics.get(col) is not None:
                    lv[col] = metrics[col]
            out["learner"] = lv

            rv = base(replay)
            if replay is not None:
                rv["recent_insert_rate"] = replay.rate("env_steps")
                rv["recent_sample_rate"] = replay.rate("samples")
                inserted = _finite(rv.get("env_steps"))
                rv["samples_per_insert"] = (rv.get("samples", 0) / inserted) if inserted else None
            out["replay"] = rv

            learner_version = _finite(lv.get("policy_version"))
            actors = []
            for (role, ident), c in sorted(comps.items(), key=lambda kv: _ident_order(kv[0][1])):
                if role != "actor":
                    continue
                av = {"ident": ident, **base(c)}
                recent = c.rate("env_steps")
                if recent is not None:
                    av["recent_env_steps_per_s"] = recent
                version = _finite(c.values.get("policy_version"))
                # The learner's stats can be a second older than the actor's: a lag below 0 is that, not a lead.
                lag = None if learner_version is None or version is None else max(0, int(learner_version - version))
                av["policy_lag"] = lag
                actors.append(av)
            out["actors"] = actors
            out["actors_alive"] = sum(1 for a in actors if a["alive"])
        return _json_clean(out)


def _ident_order(ident: str) -> tuple[int, Any]:
    return (0, int(ident)) if ident.isdigit() else (1, ident)


def _json_clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# ------------------------------------------------------------------------------------------------------ rendering
def _of(part: Any, whole: Any) -> str:
    """'part / whole' of two counters, '-' when a component does not report them."""
    return "-" if part is None or whole is None else f"{_f(part)} / {_f(whole)}"


def _f(v: Any, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return format(v, spec)
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)


def _rate(v: Any) -> str:
    return "-" if _finite(v) is None else f"{v:,.0f}" if v >= 100 else f"{v:.1f}"


def _alive(v: Any) -> str:
    return "?" if v is None else "yes" if v else "gone"


def render(snap: dict[str, Any], ascii_only: bool = False):
    """The snapshot as rich renderables: a heading, learner and replay side by side, then one row per actor.
    Sized for an 80-column terminal."""
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    bx = box.ASCII if ascii_only else box.SIMPLE_HEAD
    lv, rv = snap["learner"], snap["replay"]
    steps, total = _finite(lv.get("env_steps")), _finite(lv.get("total_env_steps"))
    head = f"run {snap['run_id']}"
    if steps is not None:
        head += f"  env steps {int(steps):,}" + (f" / {int(total):,} ({100 * steps / total:.0f}%)" if total else "")
    if _finite(lv.get("wall_time_s")) is not None:
        sec = int(lv["wall_time_s"])
        head += f"  wall {sec // 3600}:{sec % 3600 // 60:02d}:{sec % 60:02d}"

    def pairs(title: str, rows: list[tuple[str, str]]) -> Table:
        t = Table(title=title, title_justify="left", box=bx, show_header=False, padding=(0, 1))
        t.add_column("what", style="dim")
        t.add_column("value", justify="right")
        for k, v in rows:
            t.add_row(k, v)
        return t

    learner_rows = [("alive", _alive(lv["alive"]))]
    if lv["seen"]:
        learner_rows += [
            ("updates", _f(lv.get("updates"))),
            ("updates/s", _rate(lv.get("updates_per_s"))),
            ("env steps/s", _rate(lv.get("env_steps_per_s"))),
            ("policy version", _f(lv.get("policy_version"))),
            ("eval success", _f(lv.get("eval_success"), ".2f")),
            ("critic loss", _f(lv.get("critic_loss"), ".3g")),
            ("actor loss", _f(lv.get("actor_loss"), ".3g")),
            ("device", _f(lv.get("device"))),
            ("batches via shm", _of(lv.get("batch_replies_via_shm"), lv.get("batch_replies"))),
            ("stats age s", _f(lv.get("age_s"), ".1f")),
        ]
    replay_rows = [("alive", _alive(rv["alive"]))]
    if rv["seen"]:
        mib = _finite(rv.get("bytes"))
        ins = rv.get("recent_insert_rate") if rv.get("recent_insert_rate") is not None else rv.get("insert_rate")
        smp = rv.get("recent_sample_rate") if rv.get("recent_sample_rate") is not None else rv.get("sample_rate")
        replay_rows += [
            ("size", f"{_f(rv.get('size'))} / {_f(rv.get('capacity'))}"),
            ("MiB", "-" if mib is None else f"{mib / 2**20:,.1f}"),
            ("inserts/s", _rate(ins)),
            ("samples/s", _rate(smp)),
            ("samples/insert", _f(rv.get("samples_per_insert"), ".1f")),
            ("insert allowed", _f(rv.get("insert_allowed"))),
            ("rejected", _f(rv.get("rejected"))),
            ("train success", _f(rv.get("train_success"), ".2f")),
            ("episodes via shm", _of(rv.get("episodes_via_shm"), rv.get("episode_messages"))),
            ("stats age s", _f(rv.get("age_s"), ".1f")),
        ]
    side = Table.grid(padding=(0, 3))
    side.add_row(pairs("learner", learner_rows), pairs("replay", replay_rows))

    t_a = Table(
        title=f"actors ({snap['actors_alive']} alive)",
        title_justify="left",
        box=bx,
        padding=(0, 1),
        collapse_padding=True,
        pad_edge=False,
    )
    for col in ("actor", "alive", "steps", "steps/s", "episodes", "policy", "lag", "success", "flow", "age s"):
        t_a.add_column(col, justify="right", no_wrap=True)
    for a in snap["actors"]:
        sps = a.get("recent_env_steps_per_s", a.get("env_steps_per_s"))
        flow = "-" if a.get("insert_allowed") is None else "open" if a["insert_allowed"] else "held"
        t_a.add_row(
            a["ident"],
            _alive(a["alive"]),
            _f(a.get("env_steps")),
            _rate(sps),
            _f(a.get("episodes")),
            _f(a.get("policy_version")),
            _f(a.get("policy_lag")),
            _f(a.get("success"), ".2f"),
            flow,
            _f(a.get("age_s"), ".1f"),
        )
    return Group(Text(head, style="bold"), side, t_a)


# ------------------------------------------------------------------------------------------------------ the command
def _endpoints_and_run(args: argparse.Namespace) -> tuple[list[str], str | None]:
    run_id, connect = args.run_id, list(args.connect or [])
    if args.run_dir:
        from common.tools import read_run_config

        run_dir = Path(args.run_dir)
        run_id = run_id or read_run_config(str(run_dir))["run"].run_id or None
        ep_file = run_dir / "endpoint.txt"
        if not connect:
            if not ep_file.exists():
                raise FileNotFoundError(f"run-dir: no endpoint.txt in {run_dir} (give --connect ENDPOINT)")
            connect = [line.strip() for line in ep_file.read_text().splitlines() if line.strip()]
    if not connect:
        raise ValueError("give --run-dir of a `coop train` job, or --connect ENDPOINT of a component or router")
    return connect, run_id


class _Listener:
    """The Zenoh side: stats and liveliness of one run (or of every run, until we know which) into boards."""

    def __init__(self, session, run_id: str | None, run_dir: str | None) -> None:
        from common.messages import key_alive_all, key_stats_all

        self.run_id, self.run_dir = run_id, run_dir
        self.boards: dict[str, StatusBoard] = {}
        self._lock = threading.Lock()
        stats_key = key_stats_all(run_id) if run_id else "coop/*/stats/**"
        alive_key = key_alive_all(run_id) if run_id else "coop/*/alive/*/*"
        self._subs = [
            session.declare_subscriber(stats_key, self._on_stats),
            session.liveliness().declare_subscriber(alive_key, self._on_alive, history=True),
        ]

    def board(self, run_id: str) -> StatusBoard:
        with self._lock:
            if run_id not in self.boards:
                self.boards[run_id] = StatusBoard(run_id, self.run_dir if run_id == self.run_id else None)
            return self.boards[run_id]

    def _on_stats(self, sample) -> None:
        from common.messages import MessageError, Stats

        parsed = parse_key(str(sample.key_expr))
        if parsed is None:
            return
        try:
            st = Stats.decode(sample.payload.to_bytes())
        except MessageError:
            return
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

    connect, run_id = _endpoints_and_run(args)
    tty = sys.stdout.isatty()
    console = Console(highlight=False) if tty else Console(width=100, no_color=True, highlight=False)
    cfg = ZenohConfig(mode=args.mode, connect=connect)
    cfg.validate()
    with open_session(cfg) as session:
        listener = _Listener(session, run_id, args.run_dir)
        try:
            if args.once:
                board = _wait_once(listener, args.timeout)
                snap = board.snapshot() if board is not None else None
                if snap is None or not (snap["learner"]["seen"] or snap["replay"]["seen"] or snap["actors"]):
                    print(
                        f"coop status: no stats heard from run {run_id or '(any)'} at {', '.join(connect)} within "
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
