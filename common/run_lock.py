"""One writer per run directory: an exclusive lock on RUN_DIR/.lock, held for the run's life.

`coop train` (the launcher) takes it before it writes anything into the run directory and keeps it until every
child has exited; a standalone `coop learner` takes it where it opens its run directory. A second one on the same
directory -- another `coop train`, or a learner started by hand beside a running one (on any host that shares the
directory's file system with working `flock`) -- stops at once, naming the holder's pid and host. The lock is the
kernel's (`fcntl.flock`): it goes with its holder, however that ends (a crash or SIGKILL leave no stale lock; the
file stays, with the last holder's pid, and is reused). The children of `coop train` run under their launcher's
lock: it tells them so in the environment (`HELD_ENV`), so they do not ask again.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
from collections.abc import Iterator
from pathlib import Path

LOCK_NAME = ".lock"
HELD_ENV = "COOP_RUN_LOCK_HELD"  # the run directory (resolved) whose lock the parent process holds


class RunDirLocked(RuntimeError):
    """Another process holds the run directory's lock; the message names it."""


def _holder(path: Path) -> str:
    try:
        text = path.read_text().strip()
    except OSError:
        return "an unknown process"
    return text or "an unknown process"


@contextlib.contextmanager
def run_lock(run_dir: str | Path, who: str = "coop") -> Iterator[Path]:
    """Hold RUN_DIR/.lock for the block; RunDirLocked (naming the holder's pid and host) if another process holds
    it. Creates the run directory. Yields the lock file's path."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunDirLocked(
                f"run directory {run_dir} is in use by {_holder(path)} ({path}): one learner per run directory; "
                "stop it first or choose another --run-dir"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} ({who})\n".encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the lock


def held_by_parent(run_dir: str | Path) -> bool:
    """This process runs under its parent's lock on `run_dir` (`coop train`'s children)."""
    return os.environ.get(HELD_ENV) == str(Path(run_dir).resolve())


@contextlib.contextmanager
def run_lock_unless_held(run_dir: str | Path, who: str) -> Iterator[None]:
    """`run_lock`, unless the parent holds it already (`held_by_parent`)."""
    if held_by_parent(run_dir):
        yield
        return
    with run_lock(run_dir, who):
        yield
