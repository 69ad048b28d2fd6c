"""Counting what a receiver turned away, by reason, and keeping every callback alive.

A receiver (replay server, learner, actor, status view) owns one `Rejections`: each rejected message is counted under
``<message type>.<reason>`` (the `MessageError.reason` of the failed check, e.g. ``episodes.actions.range``) and the
first of each reason is logged once, with its text; later ones are only counted. `stats_values()` gives the counts as
flat stats entries (``rejected`` = the total, ``rejected.<key>`` per reason) for `coop status`.

`guarded(callback, rejections, what)` wraps a Zenoh callback (or a worker thread's step) so that no exception escapes
into Zenoh's callback thread or ends a thread: a `MessageError` is counted under its reason, anything else under
``<what>.internal`` (a bug of ours, logged once with its traceback), and the next message is handled as usual.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from typing import Any

from common.log import get_logger
from common.messages import MessageError


class Rejections:
    """Thread-safe counts of rejected messages by reason; the first of each reason is logged."""

    def __init__(self, who: str, log: Callable[[str], None] | None = None) -> None:
        self.who = who
        self._log = log or get_logger("rejections").warning
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self.last = ""  # the text of the latest rejection

    def reject(self, what: str, reason: str, text: str) -> None:
        """Count one rejected `what` message (episodes, weights, ...) for `reason`; log it if the reason is new."""
        key = f"{what}.{reason}"
        with self._lock:
            first = key not in self._counts
            self._counts[key] = self._counts.get(key, 0) + 1
            self.last = f"{key}: {text}"
        if first:
            self._log(f"[{self.who}] rejected {what} ({reason}): {text} (further ones for this reason counted, not logged)")

    def error(self, what: str, e: MessageError) -> None:
        self.reject(what, e.reason, str(e))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def count(self, prefix: str) -> int:
        """Rejections whose key starts with `prefix` (e.g. 'weights.')."""
        with self._lock:
            return sum(n for k, n in self._counts.items() if k.startswith(prefix))

    def restore(self, counts: dict[str, int]) -> None:
        """Continue from the counts a snapshot saved (`counts()`); reasons already counted here are added to."""
        with self._lock:
            for key, n in counts.items():
                self._counts[str(key)] = self._counts.get(str(key), 0) + int(n)

    def stats_values(self) -> dict[str, Any]:
        """``rejected`` (the total) and ``rejected.<what>.<reason>`` for each reason seen."""
        counts = self.counts()
        return {"rejected": sum(counts.values()), **{f"rejected.{k}": n for k, n in sorted(counts.items())}}


def guarded(fn: Callable[..., Any], rejections: Rejections, what: str) -> Callable[..., Any]:
    """`fn`, made unable to raise: MessageError -> counted by reason; any other exception -> counted as
    ``<what>.internal`` and logged once with its traceback."""

    def inner(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except MessageError as e:
            rejections.error(what, e)
        except Exception as e:  # noqa: BLE001 - a callback must survive whatever one message does to it
            first = rejections.count(f"{what}.internal") == 0
            rejections.reject(what, "internal", f"{type(e).__name__}: {e}")
            if first:
                traceback.print_exc()
        return None

    return inner
