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


def test_status_shows_waiting_holding_and_policy_lag():
    from rich.console import Console

    from coop.status_board import StatusBoard
    from coop.status_render import render

    board = StatusBoard("r1")
    board.on_stats("learner", "0", {"updates": 10, "policy_version": 40, "waiting_for": "replay", "waiting_s": 12.3})
    board.on_stats("replay", "0", {"size": 500, "capacity": 1000, "policy_lag_mean": 2.5, "policy_lag_max": 7})
    board.on_stats("actor", "0", {"policy_version": 38, "insert_allowed": True, "waiting_for_replay": True,
                                  "episodes_held": 12, "episodes_dropped": 2})
    board.on_stats("actor", "1", {"policy_version": 39, "insert_allowed": False, "waiting_for_replay": False,
                                  "episodes_held": 0, "episodes_dropped": 0})
    snap = board.snapshot()
    assert snap["learner"]["waiting_for"] == "replay" and snap["replay"]["policy_lag_max"] == 7
    assert [a["episodes_held"] for a in snap["actors"]] == [12, 0]
    console = Console(width=80, no_color=True, record=True)
    console.print(render(snap, ascii_only=True))
    text = console.export_text()
    assert "replay 12 s" in text  # the learner waits for a replay server, for 12 s
    assert "2.5 / 7" in text  # replay: policy lag mean / max of its recent episodes
    assert "12 episodes held, 2 dropped" in text
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("|")]
    rows = {c[0]: c for c in cells if c[0] in ("0", "1")}
    assert rows["0"][8] == "none" and rows["1"][8] == "held"  # flow: no replay server / the rate limiter holds back
    assert max(len(line.rstrip()) for line in text.splitlines()) <= 80
