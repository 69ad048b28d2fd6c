"""The run's env steps as the learner counts them: the replay server's count, carried across replay-server restarts
(a restarted server counts from its snapshot, or from 0) so that the run's count never goes back."""

from __future__ import annotations

import time


def carry_env_steps(offset: int, seen: int, reported: int, new_server: bool) -> tuple[int, int]:
    """(offset, seen) after a replay status reporting `reported` env steps, the run's env steps being offset + the
    replay server's count.

    `seen` is the highest count seen from the current replay server. A status from a server that may be new (one
    came back after being lost, or the learner just resumed) with a lower count means that server counts from its
    snapshot (or from 0): the difference moves into the offset, so the run's count never goes back. Otherwise a
    lower count is only an older status overtaken by a newer one (prefetch threads) and changes nothing."""
    if new_server and reported < seen:
        return offset + seen - reported, reported
    return offset, max(seen, reported)


class RunEnvSteps:
    """`value` = offset + the highest count seen from the current replay server (`carry_env_steps`)."""

    def __init__(self) -> None:
        self.offset = 0
        self.seen = 0  # the replay server's env_steps in the last status seen
        self.recount = False  # the next status may come from another replay server than `seen`'s

    @property
    def value(self) -> int:
        return self.offset + self.seen

    def take(self, reported: int, new_server: bool = False) -> int:
        """Fold one status's count in (`new_server`: a replay server came back since the last status)."""
        self.offset, self.seen = carry_env_steps(self.offset, self.seen, reported, self.recount or new_server)
        self.recount = False
        return self.value

    def state(self) -> dict:
        return {"env_steps_offset": self.offset, "replay_env_steps_seen": self.seen}

    def restore(self, state: dict, env_steps: int) -> None:
        """From a checkpoint: its counters (a checkpoint without them: the replay server counted from 0 after a
        resume, so the checkpoint's env steps are the offset). The next status may come from another server."""
        if "env_steps_offset" in state:
            self.offset, self.seen = int(state["env_steps_offset"]), int(state["replay_env_steps_seen"])
        else:
            self.offset, self.seen = int(env_steps), 0
        self.recount = True


class RunClock:
    """The run's wall time: seconds since the job was launched (`coop train` passes its launch time; a resumed run
    adds the time of its earlier launches), else since this learner began (plus a resumed checkpoint's time)."""

    def __init__(self, launch_time: float, monotonic=time.monotonic, wall=time.time) -> None:
        self.launch_time = launch_time
        self._monotonic, self._wall = monotonic, wall
        self.start = monotonic()
        self.elapsed_offset = 0.0  # a resumed checkpoint's wall_time_s
        self.launch_offset_s = 0.0  # wall time of earlier launches of this run (a `coop train --resume`)

    def now(self) -> float:
        if self.launch_time > 0:
            return self.launch_offset_s + self._wall() - self.launch_time
        return self.elapsed_offset + self._monotonic() - self.start

    def resume(self, wall_time_s: float, launch_time: float | None, launch_offset_s: float) -> None:
        """From a checkpoint: a learner restarted within one `coop train` launch keeps that launch's clock; a new
        launch adds the time the run had when it stopped."""
        self.elapsed_offset = wall_time_s
        same_launch = self.launch_time > 0 and launch_time == self.launch_time
        self.launch_offset_s = launch_offset_s if same_launch else wall_time_s
