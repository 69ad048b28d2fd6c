"""What `coop status` knows of a run: one `Component` per (role, id) with its latest stats and a short history, and
the `StatusBoard` that turns them into a snapshot (a plain dict, the same one `--json` prints). Transport-free: the
listener in `coop.status_cmd` feeds it decoded stats and liveliness changes."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RATE_WINDOW_S = 10.0  # rates derived over the last this many seconds of stats ...
RATE_MIN_SPAN_S = 2.5  # ... once they span at least this long; before that, the components' since-start means


def parse_key(key: str) -> tuple[str, str, str, str] | None:
    """'coop/<run>/<kind>/<role>/<ident>' -> (run, kind, role, ident), kind 'stats' | 'alive'; None otherwise."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != "coop" or parts[2] not in ("stats", "alive"):
        return None
    return parts[1], parts[2], parts[3], parts[4]


def finite_or_none(v: Any) -> float | None:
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
        pts = [(float(t), float(v)) for t, v in pts if finite_or_none(t) is not None and finite_or_none(v) is not None]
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

    def _restarts(self, learner_values: dict[str, Any]) -> int | None:
        """Component restarts by `coop train`: RUN_DIR/supervisor.json when the run directory is known (current even
        while the learner is the one being restarted), else the learner's stats."""
        if self.run_dir is not None and (self.run_dir / "supervisor.json").exists():
            from common.runfiles import read_restarts

            return read_restarts(self.run_dir)
        v = finite_or_none(learner_values.get("restarts"))
        return None if v is None else int(v)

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
                wall = finite_or_none(lv.get("wall_time_s"))
                for key in ("updates", "env_steps"):
                    r = learner.rate(key, "wall_time_s")
                    if r is None and wall and finite_or_none(lv.get(key)) is not None:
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
                inserted = finite_or_none(rv.get("env_steps"))
                rv["samples_per_insert"] = (rv.get("samples", 0) / inserted) if inserted else None
            out["replay"] = rv

            learner_version = finite_or_none(lv.get("policy_version"))
            actors = []
            for (role, ident), c in sorted(comps.items(), key=lambda kv: _ident_order(kv[0][1])):
                if role != "actor":
                    continue
                av = {"ident": ident, **base(c)}
                recent = c.rate("env_steps")
                if recent is not None:
                    av["recent_env_steps_per_s"] = recent
                version = finite_or_none(c.values.get("policy_version"))
                # The learner's stats can be a second older than the actor's: a lag below 0 is that, not a lead.
                lag = None if learner_version is None or version is None else max(0, int(learner_version - version))
                av["policy_lag"] = lag
                actors.append(av)
            out["actors"] = actors
            out["actors_alive"] = sum(1 for a in actors if a["alive"])
            out["restarts"] = self._restarts(lv)
            out["rejections"] = rejections_by_component(comps)
        return _json_clean(out)


def rejections_by_component(comps: dict[tuple[str, str], Component]) -> list[dict[str, Any]]:
    """[{component, reason, count}] from every component's ``rejected.<message>.<reason>`` stats entries."""
    rows = []
    for (role, ident), c in sorted(comps.items(), key=lambda kv: (kv[0][0], _ident_order(kv[0][1]))):
        name = role if role in ("learner", "replay") else f"{role} {ident}"
        for key, n in sorted(c.values.items()):
            if key.startswith("rejected.") and finite_or_none(n):
                rows.append({"component": name, "reason": key[len("rejected."):], "count": int(n)})
    return rows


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
