"""The simulators' import notices that do not concern coop-rl, dropped before the first import; real warnings from
the same loggers still show.

- robosuite logs, at import, that `robosuite_models` (extra robot models) and the mink-based whole-body IK (for the
  GR1 humanoid) are missing, and that it has no private macro file: coop-rl uses neither those robots nor that IK,
  and configures robosuite through its own options, not macros.
- gymnasium-robotics prints a notice about the Adroit hands' reward versions (farama-notifications) in every process.
"""

from __future__ import annotations

import logging

ROBOSUITE_NOTICES = (
    "Could not import robosuite_models",
    "Could not load the mink-based whole-body IK",
    "No private macro file found",
    "It is recommended to use a private macro file",
    "To setup, run:",
)


class _DropNotices(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not message.startswith(ROBOSUITE_NOTICES)


_FILTER = _DropNotices()


def quiet_robosuite_import() -> None:
    """Drop robosuite's import notices (ROBOSUITE_NOTICES) from its logger; idempotent, call before `import robosuite`."""
    logger = logging.getLogger("robosuite_logs")
    if _FILTER not in logger.filters:
        logger.addFilter(_FILTER)
    quiet_gymnasium_robotics_import()


def quiet_gymnasium_robotics_import() -> None:
    """Drop gymnasium-robotics' Adroit notice before its first import."""
    try:
        import farama_notifications

        farama_notifications.notifications.pop("gymnasium_robotics", None)
    except ImportError:
        pass
