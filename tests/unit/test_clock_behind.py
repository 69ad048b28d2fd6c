"""An actor whose clock is behind the learner's (issue 29): it refuses every weights message of that learner
(`incarnation.ahead`), and says so -- one warning line, `clock_behind_s` in its stats, a line in `coop status` --
instead of acting at random for good with only a counter to show for it."""

from __future__ import annotations

from rich.console import Console

from actors.actor import WeightsSlot
from common.envs import EnvSpec
from common.messages import new_incarnation
from coop.status_board import StatusBoard
from coop.status_render import render
from tests.unit.test_weights_slot import _from, _sample


def test_a_clock_ten_minutes_behind_is_said_once_and_shown_by_status():
    learner_clock = 1.8e9
    inc = new_incarnation(now_s=learner_clock)
    logged: list[str] = []
    slot = WeightsSlot(spec=EnvSpec(3, 2, 2, 5, 1.0), clock=lambda: learner_clock - 600, log=logged.append)
    for v in range(1, 6):
        slot.on_sample(_sample(_from(inc, v)))
    assert slot.latest is None and slot.rejections.counts() == {"weights.incarnation.ahead": 5}
    warnings = [line for line in logged if line.startswith("WARNING")]
    assert len(warnings) == 1 and "clock is behind (check NTP)" in warnings[0] and " 600 s " in warnings[0]
    assert abs(slot.clock_behind_s - 600) < 1
    board = StatusBoard("r1")
    board.on_stats("actor", "3", {"policy_version": 0, "clock_behind_s": slot.clock_behind_s})
    console = Console(width=100, no_color=True, record=True)
    console.print(render(board.snapshot(), ascii_only=True))
    assert "actor 3: refuses the learner's weights, whose incarnation starts 600 s past its clock" in console.export_text()


def test_an_actor_whose_clock_agrees_shows_nothing():
    now = 1.8e9
    slot = WeightsSlot(spec=EnvSpec(3, 2, 2, 5, 1.0), clock=lambda: now, log=[].append)
    slot.on_sample(_sample(_from(new_incarnation(now_s=now - 5), 1)))
    assert slot.latest is not None and slot.clock_behind_s is None
