"""One logging set-up for every coop process: stdlib `logging`, one format, one level.

    LOG = get_logger("learner")          # a child of the "coop" logger
    LOG.info("[learner] waiting for a replay server ...")

Lines keep their role prefix in the message (`[learner] ...`, `[actor 3] ...`, `[coop] ...`): the format is the message
alone, so a line reads the same in a terminal, a log file and a test's captured output. Records below WARNING go to
the stdout of the moment, WARNING and above to stderr (looked up at each record: pytest's capture and a redirected
stream are followed). A stream that went away (the launcher died and took the pipe) loses the line, never the
process. The level: `--log-level` of every `coop` command, else $COOP_LOG_LEVEL (which `coop train` hands to its
children), else info.
"""

from __future__ import annotations

import logging
import os
import sys

LEVELS = ("debug", "info", "warning", "error")
ENV = "COOP_LOG_LEVEL"


class _Streams(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        stream = sys.stderr if record.levelno >= logging.WARNING else sys.stdout
        try:
            stream.write(self.format(record) + "\n")
            stream.flush()
        except (OSError, ValueError):
            pass  # the stream went away (a closed pipe, a closed file): the line is lost, the process goes on


def level_from(name: str | None) -> int:
    """'debug' | 'info' | 'warning' | 'error' (any case) -> the logging level; ValueError naming the choices."""
    text = (name or "info").lower()
    if text not in LEVELS:
        raise ValueError(f"log_level: must be one of {', '.join(LEVELS)}, got {name!r}")
    return getattr(logging, text.upper())


def _root() -> logging.Logger:
    root = logging.getLogger("coop")
    if not any(isinstance(h, _Streams) for h in root.handlers):
        handler = _Streams()
        handler.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(handler)
        root.propagate = False
        root.setLevel(level_from(os.environ.get(ENV)))
    return root


def set_level(name: str) -> None:
    """This process's level, and its children's ($COOP_LOG_LEVEL)."""
    _root().setLevel(level_from(name))
    os.environ[ENV] = name.lower()


def add_log_level(parser) -> None:
    """The `--log-level` flag of every `coop` command (an argparse parser)."""
    parser.add_argument("--log-level", choices=LEVELS, default=None,
                        help="Lines shown: debug, info (the default, or $COOP_LOG_LEVEL), warning, error; `coop train` "
                             "hands it to its children.")


def get_logger(role: str) -> logging.Logger:
    _root()
    return logging.getLogger(f"coop.{role}")


class Prefixed(logging.LoggerAdapter):
    """A logger whose lines start with `prefix` (an actor's '[actor 3] ')."""

    def __init__(self, logger: logging.Logger, prefix: str) -> None:
        super().__init__(logger, {})
        self.prefix = prefix

    def process(self, msg, kwargs):
        return f"{self.prefix}{msg}", kwargs
