"""`coop status` shows the run's component restarts: from RUN_DIR/supervisor.json, else from the learner's stats."""

from __future__ import annotations

from rich.console import Console

from coop.status_board import StatusBoard
from coop.status_render import render
from coop.supervisor import RestartRecord


def test_restarts_from_the_learner_stats_then_from_the_run_dir(tmp_path):
    board = StatusBoard("r1", str(tmp_path))
    board.on_stats("learner", "0", {"updates": 10, "restarts": 1, "wall_time_s": 5.0})
    board.on_stats("replay", "0", {"size": 100, "snapshots": 2, "snapshot_age_s": 3.0})
    assert board.snapshot()["restarts"] == 1
    rec = RestartRecord.load(tmp_path)
    for name in ("actor0", "replay", "learner"):
        rec.note_restart(name, -9, "started again")
    rec.save()
    snap = board.snapshot()
    assert snap["restarts"] == 3
    console = Console(record=True, width=100)
    console.print(render(snap, ascii_only=True))
    text = console.export_text()
    assert "restarts 3" in text and "snapshot age s" in text
