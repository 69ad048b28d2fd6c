"""The live progress view of `coop train`, fed by the run's numbers (RUN_DIR/metrics.csv), not by its text.

The launcher reads the learner's stdout and stderr through pipes (`follow`), copies every line into the learner's
log file, and hands it to a view:

- `PlainProgress` (stdout not a terminal: CI, tests, pipes, `| tee`): every line passes through unchanged, stdout
  lines to stdout and stderr lines to stderr; the learner's one line per metrics row
  (`[learner] total_env_steps=20000 wall_time_s=30.2 env_steps=5800 ...`) stays line-based and greppable.
- `RichProgress` (a terminal): one live bar with env steps done of the budget, env steps/s, updates/s, the latest
  evaluation's success rate and an ETA, folded from the rows the learner appends to metrics.csv (`MetricsTail`,
  polled); evaluation results and any other output are printed above it (the learner's row lines are not: the bar
  shows them).

`COOP_PROGRESS=plain|rich` overrides the choice.
"""

from __future__ import annotations

import csv
import os
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any, Protocol

PREFIX = "[learner] "
ROW_LINE_PREFIX = PREFIX + "total_env_steps="  # the learner's line per metrics row (learner.Learner._print_progress)


class MetricsTail:
    """The rows appended to a metrics.csv since the last call, as numbers (`parse_value`; empty cells None). Only
    complete lines are read; the header comes from the file's first line."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._offset = 0
        self._header: list[str] | None = None

    def new_rows(self) -> list[dict[str, Any]]:
        with open(self.path, "rb") as fh:
            fh.seek(self._offset)
            data = fh.read()
        end = data.rfind(b"\n")
        if end < 0:
            return []
        self._offset += end + 1
        rows = []
        for raw in data[: end + 1].decode("utf-8", errors="replace").splitlines():
            cells = next(csv.reader([raw]), [])
            if self._header is None:
                self._header = cells
                continue
            rows.append({k: parse_value(v) for k, v in zip(self._header, cells, strict=False)})
        return rows


def parse_value(text: str) -> int | float | str | None:
    """'' -> None, '12' -> 12, '0.35' -> 0.35, anything else stays a string."""
    if text == "":
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_progress_line(line: str) -> dict[str, Any] | None:
    """The key=value fields of a learner line (`[learner] k=v k=v ...`), or None for any other line."""
    line = line.strip()
    if not line.startswith(PREFIX):
        return None
    fields: dict[str, Any] = {}
    for token in line[len(PREFIX) :].split():
        key, eq, value = token.partition("=")
        if not eq or not key:
            return None
        fields[key] = parse_value(value)
    return fields or None


def is_progress(fields: dict[str, Any] | None) -> bool:
    """A metrics-row line (as opposed to e.g. the learner's start-up line, which is key=value too)."""
    return bool(fields) and "env_steps" in fields and "total_env_steps" in fields


class ProgressView(Protocol):
    def feed(self, line: str, stream: str = "out") -> None:
        """One line (without its newline) from the learner's 'out' or 'err' stream."""

    def close(self) -> None: ...


class PlainProgress:
    """Lines pass through unchanged: for pipes, files and CI logs."""

    def __init__(self, out: IO[str] | None = None, err: IO[str] | None = None) -> None:
        self._out, self._err = out, err
        self._lock = threading.Lock()

    def feed(self, line: str, stream: str = "out") -> None:
        target = (self._err or sys.stderr) if stream == "err" else (self._out or sys.stdout)
        with self._lock:
            try:
                target.write(line + "\n")
                target.flush()
            except (BrokenPipeError, ValueError):
                pass  # our own output went away; keep draining the child so it never blocks

    def close(self) -> None:
        pass


def _fmt_duration(seconds: float | None) -> str:
    if seconds is None or seconds != seconds or seconds < 0 or seconds == float("inf"):
        return "-:--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _fmt_rate(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) else f"{v:,.0f}" if v >= 100 else f"{v:.1f}"


class ProgressState:
    """What the bar shows, folded from successive progress lines (pure: no terminal involved).

    Rates are derived from the counters over the last `window_s` seconds of the learner's clock rather than taken
    from single rows: rows written for an evaluation carry the env steps (and wall time) of when the evaluation
    started, so one row's rate can read 0 right next to a burst."""

    def __init__(self, window_s: float = 30.0) -> None:
        self.window_s = window_s
        self.total: int | None = None
        self.env_steps = 0
        self.updates = 0
        self.eval_success: float | None = None
        self.eval_at: int | None = None
        self.actors_alive: int | None = None
        self.row_env_steps_per_s: float | None = None
        self.row_updates_per_s: float | None = None
        self._points: list[tuple[float, int, int]] = []  # (wall_time_s, env_steps, updates), counters kept monotone

    def update(self, f: dict[str, Any]) -> None:
        num = lambda k: f[k] if isinstance(f.get(k), (int, float)) else None  # noqa: E731
        if num("total_env_steps") is not None:
            self.total = int(f["total_env_steps"])
        if num("env_steps") is not None:
            self.env_steps = max(self.env_steps, int(f["env_steps"]))
        if num("updates") is not None:
            self.updates = max(self.updates, int(f["updates"]))
        if num("actors_alive") is not None:
            self.actors_alive = int(f["actors_alive"])
        self.row_env_steps_per_s = (
            num("env_steps_per_s") if num("env_steps_per_s") is not None else self.row_env_steps_per_s
        )
        self.row_updates_per_s = num("updates_per_s") if num("updates_per_s") is not None else self.row_updates_per_s
        if num("eval_success") is not None:
            self.eval_success, self.eval_at = float(f["eval_success"]), int(f.get("env_steps") or self.env_steps)
        wall = num("wall_time_s")
        # Evaluation rows are stamped with the time their policy snapshot was taken, which can be older than the
        # row before: only rows that move the clock forward feed the rates.
        if wall is not None and (not self._points or wall > self._points[-1][0]):
            self._points.append((float(wall), self.env_steps, self.updates))
            while len(self._points) > 2 and self._points[-1][0] - self._points[1][0] >= self.window_s:
                self._points.pop(0)

    def _rate(self, i: int) -> float | None:
        if len(self._points) < 2 or self._points[-1][0] - self._points[0][0] <= 0:
            return None
        (t0, *c0), (t1, *c1) = self._points[0], self._points[-1]
        return (c1[i] - c0[i]) / (t1 - t0)

    @property
    def env_steps_per_s(self) -> float | None:
        r = self._rate(0)
        return r if r is not None else self.row_env_steps_per_s

    @property
    def updates_per_s(self) -> float | None:
        r = self._rate(1)
        return r if r is not None else self.row_updates_per_s

    def eta_s(self) -> float | None:
        rate = self.env_steps_per_s
        if self.total is None or not rate or rate <= 0:
            return None
        return max(0, self.total - self.env_steps) / rate


class RichProgress:
    """A live bar on a terminal; evaluation results and other lines are printed above it."""

    def __init__(self, console=None, rows: MetricsTail | None = None, total_env_steps: int | None = None,
                 poll_s: float = 0.5) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = console or Console()
        self.state = ProgressState()
        self.state.total = total_env_steps
        self._lock = threading.Lock()
        self._progress = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            TextColumn("{task.fields[steps]}"),
            TextColumn("{task.fields[rates]}"),
            TextColumn("eval {task.fields[eval]}"),
            TextColumn("elapsed"),
            TimeElapsedColumn(),
            TextColumn("ETA {task.fields[eta]}"),
            console=self.console,
            transient=False,
        )
        self._task = self._progress.add_task(
            "train", total=None, steps="waiting for the learner", rates="", eval="-", eta="-:--:--"
        )
        self._progress.start()
        self._closed = False
        self._rows = rows
        self._stop = threading.Event()
        self._poller = None
        if rows is not None:
            self._poller = threading.Thread(target=self._poll, args=(poll_s,), name="progress-rows", daemon=True)
            self._poller.start()

    def _poll(self, every_s: float) -> None:
        while not self._stop.wait(every_s):
            self.poll_once()

    def poll_once(self) -> None:
        """Fold the rows appended to metrics.csv since the last poll into the bar."""
        try:
            rows = self._rows.new_rows() if self._rows is not None else []
        except OSError:
            return  # not there yet
        for row in rows:
            self.show_row(row)

    def feed(self, line: str, stream: str = "out") -> None:
        if stream == "out" and line.startswith(ROW_LINE_PREFIX):
            return  # the learner's row lines: the bar shows the same numbers, from metrics.csv
        with self._lock:
            if not self._closed:
                self._progress.console.print(line, markup=False, highlight=False, soft_wrap=True)

    def show_row(self, fields: dict[str, Any]) -> None:
        """One metrics.csv row (numbers, None for empty cells) into the bar; an evaluation row is also printed."""
        with self._lock:
            if self._closed:
                return
            st = self.state
            st.update(fields)
            if fields.get("eval_success") is not None:
                what = "final evaluation" if fields.get("final") else "eval"
                self._progress.console.print(
                    f"[learner] {what} @ {st.eval_at:,} env steps: success {st.eval_success:.2f} "
                    f"(policy v{fields.get('policy_version', '?')}, {_fmt_duration(fields.get('wall_time_s'))})",
                    markup=False,
                    highlight=False,
                )
            total = st.total or None
            self._progress.update(
                self._task,
                total=total,
                completed=min(st.env_steps, total) if total else st.env_steps,
                steps=f"{st.env_steps:,}/{total:,} steps" if total else f"{st.env_steps:,} steps",
                rates=f"{_fmt_rate(st.env_steps_per_s)} steps/s  {_fmt_rate(st.updates_per_s)} upd/s",
                eval="-" if st.eval_success is None else f"{st.eval_success:.2f}",
                eta=_fmt_duration(st.eta_s()),
            )

    def close(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=2.0)
            self.poll_once()  # the final rows
        with self._lock:
            if not self._closed:
                self._closed = True
                self._progress.stop()


def make_view(out: IO[str] | None = None, mode: str | None = None, metrics: Path | None = None,
              total_env_steps: int | None = None) -> ProgressView:
    """Rich on a terminal, plain otherwise; `mode` (or $COOP_PROGRESS) 'rich' | 'plain' | 'auto' overrides. The rich
    bar follows `metrics` (RUN_DIR/metrics.csv) towards `total_env_steps`."""
    out = out or sys.stdout
    mode = (mode or os.environ.get("COOP_PROGRESS") or "auto").lower()
    if mode not in ("auto", "rich", "plain"):
        raise ValueError(f"COOP_PROGRESS: must be auto, rich or plain, got {mode!r}")
    tty = bool(getattr(out, "isatty", lambda: False)()) and os.environ.get("TERM") != "dumb"
    if mode == "rich" or (mode == "auto" and tty):
        from rich.console import Console

        return RichProgress(Console(file=out, force_terminal=True if mode == "rich" else None),
                            rows=MetricsTail(metrics) if metrics is not None else None, total_env_steps=total_env_steps)
    return PlainProgress(out)


class OutputFollower:
    """Threads that read a child's stdout / stderr line by line into a view, copying every line to a log file.

    Reading never stops before end of file, whatever the view does, so the child can never block on a full pipe.
    """

    def __init__(self, view: ProgressView, log: IO[bytes] | None = None) -> None:
        self.view = view
        self._log = log
        self._log_lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    def follow(self, stream: IO[bytes], name: str) -> None:
        t = threading.Thread(target=self._pump, args=(stream, name), name=f"follow-{name}", daemon=True)
        t.start()
        self._threads.append(t)

    def _pump(self, stream: IO[bytes], name: str) -> None:
        try:
            for raw in iter(stream.readline, b""):
                if self._log is not None:
                    with self._log_lock:
                        try:
                            self._log.write(raw)
                            self._log.flush()
                        except (OSError, ValueError):
                            pass
                try:
                    self.view.feed(raw.decode("utf-8", errors="replace").rstrip("\r\n"), name)
                except Exception:  # noqa: BLE001  a display problem must not stop the draining
                    pass
        finally:
            stream.close()

    def join(self, timeout: float) -> bool:
        """Wait (bounded) until every stream reached end of file; True when all did."""
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._threads)
