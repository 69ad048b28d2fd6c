"""The restart policy, the run's restart record and how the launcher tells a finished run from a dead component."""

from __future__ import annotations

import signal

import pytest

from common.runfiles import read_restarts
from coop.supervisor import RestartPolicy, RestartRecord, describe_exit, learner_finished, metrics_size


def test_first_restart_is_immediate_then_back_off_doubles_then_give_up():
    p = RestartPolicy(max_restarts=3, window_s=100.0, backoff_s=1.0, max_backoff_s=3.0)
    assert p.delay([], 0.0) == 0.0
    assert p.delay([0.0], 1.0) == 1.0
    assert p.delay([0.0, 1.0], 2.0) == 2.0
    assert p.delay([0.0, 1.0, 2.0], 3.0) is None  # three restarts within the window: give up
    assert p.delay([0.0, 1.0, 2.0], 150.0) == 0.0  # ... unless they are old


def test_policy_validates():
    with pytest.raises(ValueError, match="max_restarts"):
        RestartPolicy(max_restarts=-1)


def test_record_counts_restarts_and_incarnations_across_launches(tmp_path):
    r = RestartRecord.load(tmp_path)
    assert [r.next_incarnation(0), r.next_incarnation(1), r.next_incarnation(0)] == [0, 0, 1]
    r.note_restart("actor0", -9, "started again")
    r.note_restart("replay", -9, "started again")
    r.save()
    assert read_restarts(tmp_path) == 2
    again = RestartRecord.load(tmp_path)  # a resumed run continues the record
    assert again.next_incarnation(0) == 2 and again.by_component == {"actor0": 1, "replay": 1}


def test_describe_exit():
    assert describe_exit(-signal.SIGKILL) == "was killed by SIGKILL"
    assert describe_exit(1) == "exited with 1"
    assert "before the learner finished" in describe_exit(0)


def test_learner_finished_reads_the_last_row_written_in_this_launch(tmp_path):
    m = tmp_path / "metrics.csv"
    m.write_text("wall_time_s,env_steps,final\n1.0,100,0\n2.0,200,1\n")
    assert learner_finished(tmp_path)
    since = metrics_size(tmp_path)  # a resumed launch: the previous launch's final row does not count
    assert not learner_finished(tmp_path, since)
    with open(m, "a") as fh:
        fh.write("3.0,300,0\n")
    assert not learner_finished(tmp_path, since)
    with open(m, "a") as fh:
        fh.write("4.0,400,1\n")
    assert learner_finished(tmp_path, since)
