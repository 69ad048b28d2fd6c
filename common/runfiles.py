"""Names of the run-directory files that more than one layer reads, and their readers (stdlib only).

The launcher (`coop/supervisor.py`) writes RUN_DIR/supervisor.json; the learner reads its `restarts` count into
metrics.csv; `coop status` shows it. The replay server writes RUN_DIR/replay/buffer.snapshot.
"""

from __future__ import annotations

from pathlib import Path

from common.durable import read_json

SUPERVISOR_FILE = "supervisor.json"
REPLAY_SNAPSHOT = Path("replay") / "buffer.snapshot"


def read_restarts(run_dir: str | Path) -> int:
    """The run's component restarts so far (RUN_DIR/supervisor.json; 0 when there is none)."""
    d = read_json(Path(run_dir) / SUPERVISOR_FILE, {})
    try:
        return int(d.get("restarts", 0)) if isinstance(d, dict) else 0
    except (TypeError, ValueError):
        return 0


def replay_snapshot_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / REPLAY_SNAPSHOT
