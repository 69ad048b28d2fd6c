"""What `coop train` does when a component dies: the restart policy (pure) and the run's restart record.

- `RestartPolicy.delay(past, now)`: restart at once the first time, then with a doubling back-off; give up once a
  component has been restarted `max_restarts` times within `window_s` (a crash loop is not retried for ever).
- `RestartRecord`: restarts per component and in all, how often each actor was started (restarted actors take a new
  `--incarnation`, so their seeds differ from every earlier incarnation's), and the last events. It lives in
  RUN_DIR/supervisor.json (written atomically), where the learner reads the `restarts` count for metrics.csv and
  its progress lines, `coop status` shows it, and a resumed run continues it.
- `learner_finished(run_dir)`: whether the learner has written its final metrics row. Components stop on the
  learner's Control 'stop', which it sends after that row; a replay server or actor that exits (even with status 0)
  before it is dead, not done.
"""

from __future__ import annotations

import csv
import io
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.durable import atomic_write_json, read_json
from common.runfiles import SUPERVISOR_FILE as RECORD_FILE

MAX_EVENTS = 100


@dataclass(frozen=True)
class RestartPolicy:
    max_restarts: int = 5
    window_s: float = 600.0
    backoff_s: float = 1.0
    max_backoff_s: float = 30.0

    def __post_init__(self) -> None:
        if self.max_restarts < 0:
            raise ValueError(f"max_restarts: must be >= 0, got {self.max_restarts}")
        if self.window_s <= 0 or self.backoff_s < 0 or self.max_backoff_s < 0:
            raise ValueError("restart_window_s / restart_backoff_s: must be > 0 / >= 0")

    def delay(self, past_restarts: list[float], now: float) -> float | None:
        """Seconds to wait before restarting a component whose earlier restarts happened at `past_restarts`
        (monotonic times); None when it has used up its restarts in the window."""
        recent = [t for t in past_restarts if now - t <= self.window_s]
        if len(recent) >= self.max_restarts:
            return None
        if not recent:
            return 0.0
        return min(self.max_backoff_s, self.backoff_s * 2 ** (len(recent) - 1))


def describe_exit(rc: int | None) -> str:
    """'exited with 1', 'was killed by SIGKILL', 'exited with 0 before the learner finished'."""
    if rc is None:
        return "is running"
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    if rc == 0:
        return "exited with 0 before the learner finished"
    return f"exited with {rc}"


@dataclass
class RestartRecord:
    """The run's restarts, kept in RUN_DIR/supervisor.json."""

    path: Path
    restarts: int = 0
    by_component: dict[str, int] = field(default_factory=dict)
    actor_starts: dict[str, int] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def load(cls, run_dir: str | Path) -> RestartRecord:
        path = Path(run_dir) / RECORD_FILE
        d = read_json(path, {}) or {}
        return cls(
            path=path,
            restarts=int(d.get("restarts", 0)),
            by_component={str(k): int(v) for k, v in d.get("by_component", {}).items()},
            actor_starts={str(k): int(v) for k, v in d.get("actor_starts", {}).items()},
            events=list(d.get("events", []))[-MAX_EVENTS:],
        )

    def save(self) -> None:
        atomic_write_json(self.path, {
            "restarts": self.restarts,
            "by_component": self.by_component,
            "actor_starts": self.actor_starts,
            "events": self.events[-MAX_EVENTS:],
        })

    def next_incarnation(self, actor_id: int) -> int:
        """The incarnation number for the next start of actor `actor_id` (0 for its very first); counts the start."""
        n = self.actor_starts.get(str(actor_id), 0)
        self.actor_starts[str(actor_id)] = n + 1
        return n

    def note_restart(self, component: str, rc: int | None, action: str) -> int:
        """Count one restart of `component`; returns the run's total."""
        self.restarts += 1
        self.by_component[component] = self.by_component.get(component, 0) + 1
        self.events.append({"time": round(time.time(), 3), "component": component, "rc": rc, "action": action})
        return self.restarts

    def note_event(self, component: str, rc: int | None, action: str) -> None:
        self.events.append({"time": round(time.time(), 3), "component": component, "rc": rc, "action": action})


def last_metrics_row(path: str | Path, tail_bytes: int = 65536) -> dict[str, str] | None:
    """The last row of a metrics.csv (values as strings), reading only the header and the file's tail."""
    try:
        with open(path, "rb") as fh:
            header = fh.readline().decode(errors="replace")
            fh.seek(0, io.SEEK_END)
            size = fh.tell()
            fh.seek(max(len(header), size - tail_bytes))
            tail = fh.read().decode(errors="replace")
    except OSError:
        return None
    lines = [ln for ln in tail.splitlines() if ln.strip()]
    if not header.strip() or not lines:
        return None
    cols = next(csv.reader([header]))
    vals = next(csv.reader([lines[-1]]))
    return dict(zip(cols, vals, strict=True)) if len(vals) == len(cols) else None


def metrics_size(run_dir: str | Path) -> int:
    try:
        return (Path(run_dir) / "metrics.csv").stat().st_size
    except OSError:
        return 0


def learner_finished(run_dir: str | Path, since_size: int = 0) -> bool:
    """Whether the learner ended the run (budget reached or stopped): metrics.csv grew past `since_size` (its size
    when this launch began: a resumed run's file ends with the previous launch's final row) and its last row is a
    final one."""
    if metrics_size(run_dir) <= since_size:
        return False
    row = last_metrics_row(Path(run_dir) / "metrics.csv")
    return row is not None and row.get("final", "") in ("1", "1.0")


def has_checkpoint(run_dir: str | Path) -> bool:
    ck = Path(run_dir) / "checkpoints"
    return (ck / "latest.pt").exists() or any(ck.glob("env_steps_*.pt"))
