"""`coop status`'s board and rendering, without Zenoh."""

from __future__ import annotations


def test_status_shows_rejections_by_component_and_reason():
    from coop.status_board import StatusBoard
    from coop.status_render import render

    board = StatusBoard("r1")
    board.on_stats("replay", "0", {"rejected": 3, "rejected.episodes.actions.range": 2, "rejected.control.command.unknown": 1})
    board.on_stats("actor", "1", {"rejected": 1, "rejected.weights.policy_version.ahead": 1})
    snap = board.snapshot()
    assert {"component": "replay", "reason": "episodes.actions.range", "count": 2} in snap["rejections"]
    assert {"component": "actor 1", "reason": "weights.policy_version.ahead", "count": 1} in snap["rejections"]
    from rich.console import Console

    console = Console(width=100, no_color=True, record=True)
    console.print(render(snap, ascii_only=True))
    text = console.export_text()
    assert "rejected messages" in text and "episodes.actions.range" in text
