"""common/log.py: one set-up, the stream of the moment by level, a level that filters, a gone stream survived."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from common.log import Prefixed, get_logger, level_from, set_level


def test_info_goes_to_stdout_and_warnings_to_stderr_as_they_are_now(capsys):
    log = get_logger("test")
    log.info("[test] hello")
    log.warning("[test] careful")
    out, err = capsys.readouterr()
    assert out == "[test] hello\n" and err == "[test] careful\n"
    Prefixed(log, "[actor 3] ").info("id taken")
    assert capsys.readouterr().out == "[actor 3] id taken\n"


def test_the_level_filters_and_a_bad_level_names_the_choices(capsys):
    log = get_logger("test")
    try:
        set_level("warning")
        log.info("hidden")
        log.error("shown")
        out, err = capsys.readouterr()
        assert out == "" and err == "shown\n"
    finally:
        set_level("info")
    with pytest.raises(ValueError, match="log_level: must be one of debug, info, warning, error"):
        level_from("loud")


def test_a_closed_stream_loses_the_line_not_the_process(monkeypatch):
    dead = io.StringIO()
    dead.close()
    monkeypatch.setattr(sys, "stdout", dead)
    get_logger("test").info("into the void")  # no exception


def test_children_take_the_level_from_the_environment():
    code = "from common.log import get_logger; l = get_logger('x'); l.info('info'); l.warning('warn')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**__import__("os").environ, "COOP_LOG_LEVEL": "warning"})
    assert out.stdout == "" and out.stderr == "warn\n"
