"""The progress view of `coop train`: plain, parseable lines off a terminal; a live bar on one."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from coop.progress import (
    OutputFollower,
    PlainProgress,
    ProgressState,
    RichProgress,
    is_progress,
    make_view,
    parse_progress_line,
)

START = "[learner] run_id=20260101-000000-abcdef device=cpu run_dir=runs/x"


def row(env_steps: int, wall: float, updates: int, eval_success: str = "", final: int = 0, total: int = 20000) -> str:
    return (
        f"[learner] total_env_steps={total} wall_time_s={wall} env_steps={env_steps} updates={updates} "
        f"policy_version={updates // 20} eval_success={eval_success} train_success=0.25 critic_loss=0.01 "
        f"env_steps_per_s=99.5 updates_per_s=27.86 actors_alive=1 final={final}"
    )


def test_parse_progress_line():
    f = parse_progress_line(row(5800, 30.22, 1998, eval_success="0.35"))
    assert f["env_steps"] == 5800 and f["total_env_steps"] == 20000 and f["updates"] == 1998
    assert f["wall_time_s"] == pytest.approx(30.22) and f["eval_success"] == pytest.approx(0.35)
    assert is_progress(f)
    assert parse_progress_line(row(5800, 30.22, 1998))["eval_success"] is None  # empty cell
    start = parse_progress_line(START)
    assert start["device"] == "cpu" and not is_progress(start)
    for other in ("[coop] run_id=x", "Traceback (most recent call last):", "[learner] not key value", ""):
        assert not is_progress(parse_progress_line(other))


def test_plain_view_passes_lines_through_unchanged_and_parseable():
    out, err = io.StringIO(), io.StringIO()
    view = PlainProgress(out, err)
    lines = [START, row(1000, 5.0, 100), row(1000, 6.0, 120, eval_success="0.5"), row(2000, 9.0, 200, final=1)]
    for line in lines:
        view.feed(line)
    view.feed("UserWarning: something", "err")
    view.close()
    assert out.getvalue().splitlines() == lines
    assert err.getvalue() == "UserWarning: something\n"
    rows = [f for f in map(parse_progress_line, out.getvalue().splitlines()) if is_progress(f)]
    assert [r["env_steps"] for r in rows] == [1000, 1000, 2000] and rows[-1]["final"] == 1


def test_make_view_is_plain_off_a_terminal(monkeypatch):
    monkeypatch.delenv("COOP_PROGRESS", raising=False)
    assert isinstance(make_view(io.StringIO()), PlainProgress)
    monkeypatch.setenv("COOP_PROGRESS", "plain")
    assert isinstance(make_view(io.StringIO()), PlainProgress)
    monkeypatch.setenv("COOP_PROGRESS", "rich")
    view = make_view(io.StringIO())
    try:
        assert isinstance(view, RichProgress)
    finally:
        view.close()
    monkeypatch.setenv("COOP_PROGRESS", "fancy")
    with pytest.raises(ValueError, match="COOP_PROGRESS"):
        make_view(io.StringIO())


def test_state_rates_eta_and_evaluation_rows():
    st = ProgressState(window_s=30.0)
    st.update(parse_progress_line(row(1000, 10.0, 100)))
    st.update(parse_progress_line(row(2000, 20.0, 300)))
    # An evaluation row carries the env steps and wall time of when the evaluation started: the bar must not go
    # backwards, and the rates must not see time run backwards.
    st.update(parse_progress_line(row(1500, 15.0, 310, eval_success="0.4")))
    assert st.env_steps == 2000 and st.eval_success == pytest.approx(0.4) and st.eval_at == 1500
    assert st.env_steps_per_s == pytest.approx(1000 / 10.0)
    st.update(parse_progress_line(row(2000, 21.0, 310)))
    assert st.env_steps_per_s == pytest.approx(1000 / 11.0)
    assert st.updates_per_s == pytest.approx(210 / 11.0)
    assert st.eta_s() == pytest.approx(18000 / (1000 / 11.0))
    # Old points leave the window.
    st.update(parse_progress_line(row(4000, 60.0, 700)))
    st.update(parse_progress_line(row(5000, 70.0, 800)))
    assert st.env_steps_per_s == pytest.approx((5000 - 2000) / (70.0 - 21.0))


def test_rich_view_follows_metrics_csv_not_the_learners_lines(tmp_path):
    """The bar's numbers come from the rows the learner appends to metrics.csv (a row half written is not read);
    the learner's row lines are not printed (the bar shows them), any other output is."""
    from rich.console import Console

    from coop.progress import MetricsTail
    from learner.metrics import MetricsWriter

    writer = MetricsWriter(tmp_path, tensorboard=False)
    buf = io.StringIO()
    view = RichProgress(Console(file=buf, force_terminal=True, width=120, color_system=None),
                        rows=MetricsTail(tmp_path / "metrics.csv"), total_env_steps=20000, poll_s=60.0)
    try:
        view.feed(START)
        view.feed(row(9999, 10.0, 100))  # a row line: not the bar's source, not shown
        writer.write({"wall_time_s": 10.0, "env_steps": 1000, "updates": 100, "eval_success": None})
        view.poll_once()
        assert view.state.env_steps == 1000 and view.state.total == 20000
        writer.write({"wall_time_s": 20.0, "env_steps": 2000, "updates": 300, "eval_success": 0.5, "policy_version": 15})
        with open(tmp_path / "metrics.csv", "a") as fh:
            fh.write("30.0,3000")  # a row still being written
            fh.flush()
            view.poll_once()
        assert view.state.env_steps == 2000 and view.state.eval_success == pytest.approx(0.5)
        view.feed("some other output")
    finally:
        view.close()
        writer.close()
    text = buf.getvalue()
    assert "2,000/20,000 steps" in text
    assert "eval @ 2,000 env steps: success 0.50" in text
    assert "some other output" in text and START in text
    assert "env_steps=9999" not in text
    view.feed("after close")  # ignored, no error


def test_follower_drains_both_streams_into_view_and_log(tmp_path):
    script = (
        "import sys\n"
        "for i in range(3): print(f'[learner] total_env_steps=10 env_steps={i} wall_time_s={i}', flush=True)\n"
        "print('warn', file=sys.stderr, flush=True)\n"
    )
    out, err = io.StringIO(), io.StringIO()
    log_path = tmp_path / "learner.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        follower = OutputFollower(PlainProgress(out, err), log)
        follower.follow(proc.stdout, "out")
        follower.follow(proc.stderr, "err")
        assert proc.wait(timeout=30) == 0
        assert follower.join(timeout=10)
    assert [parse_progress_line(x)["env_steps"] for x in out.getvalue().splitlines()] == [0, 1, 2]
    assert err.getvalue() == "warn\n"
    logged = log_path.read_text().splitlines()
    assert sorted(logged) == sorted(out.getvalue().splitlines() + ["warn"])
