"""No orphans: a child of `coop train` ends when the launcher dies, however it dies (SIGKILL included).

The launcher holds the only write end of a pipe (`Lifeline`); every child gets the read end (its number in
`$COOP_LIFELINE_FD`) and, in its own start-up (`watch_parent`), a thread that blocks reading it. The kernel closes the
write end when the launcher dies, whatever the signal, so the read returns end-of-file at once. The child then

1. points its stdout and stderr at its log file (`$COOP_LOG_FILE`; the pipes to the launcher are gone, and a print
   would raise BrokenPipeError),
2. sets its stop event: the component stops as on SIGTERM (the learner writes its checkpoint first, the replay
   server its snapshot), and
3. exits hard (`os._exit`) after `grace_s` seconds if it has not finished by then.

As a second line, the child also asks Linux for SIGTERM when its parent dies (prctl(PR_SET_PDEATHSIG)), set in the
child itself so that it binds to the launcher's main thread, which starts every child and lives as long as the
launcher. Off Linux only the pipe is used.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, MutableMapping

FD_ENV = "COOP_LIFELINE_FD"
LOG_ENV = "COOP_LOG_FILE"
ORPHAN_GRACE_S = 3.0  # from the launcher's death to the hard exit: within the 5 s in which nothing may be left
EXIT_ORPHANED = 3
PR_SET_PDEATHSIG = 1


class Lifeline:
    """The launcher's end. Create it once, pass `fds` to every child's Popen(pass_fds=...) and `env(...)` as its
    environment; keep the object alive as long as the launcher runs."""

    def __init__(self) -> None:
        self._read, self._write = os.pipe()  # both close-on-exec: only pass_fds hands the read end to a child

    @property
    def fds(self) -> tuple[int, ...]:
        return (self._read,)

    def env(self, env: MutableMapping[str, str], log_path: str | os.PathLike | None = None) -> MutableMapping[str, str]:
        env[FD_ENV] = str(self._read)
        if log_path is not None:
            env[LOG_ENV] = str(log_path)
        return env

    def close(self) -> None:
        for fd in (self._read, self._write):
            try:
                os.close(fd)
            except OSError:
                pass


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Ask Linux to send `sig` to this process when the thread that forked it ends; False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def redirect_output(log_file: str | None) -> None:
    """Point fds 1 and 2 at `log_file` (appending), or at /dev/null without one."""
    try:
        fd = os.open(log_file, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644) if log_file else os.open(os.devnull, os.O_WRONLY)
    except OSError:
        fd = os.open(os.devnull, os.O_WRONLY)
    for target in (1, 2):
        try:
            os.dup2(fd, target)
        except OSError:
            pass
    os.close(fd)


def watch_parent(stop: threading.Event, grace_s: float = ORPHAN_GRACE_S,
                 on_orphaned: Callable[[], None] | None = None) -> bool:
    """In a child of `coop train`: stop (then exit hard after `grace_s`) when the launcher dies. Returns False, doing
    nothing, in a process not started with a lifeline (a component started by hand)."""
    raw = os.environ.pop(FD_ENV, None)
    log_file = os.environ.pop(LOG_ENV, None)
    if raw is None:
        return False
    fd = int(raw)
    set_parent_death_signal(signal.SIGTERM)

    def orphaned() -> None:
        redirect_output(log_file)
        print(f"[coop] pid {os.getpid()}: the launcher is gone: stopping (hard exit in {grace_s:.0f} s)",
              file=sys.stderr, flush=True)
        if on_orphaned is not None:
            on_orphaned()
        stop.set()
        time.sleep(grace_s)
        print(f"[coop] pid {os.getpid()}: still running {grace_s:.0f} s after the launcher died: exiting",
              file=sys.stderr, flush=True)
        os._exit(EXIT_ORPHANED)

    def watch() -> None:
        try:
            while os.read(fd, 1):  # nobody writes: this returns b"" (end of file) when the launcher is gone
                pass
        except OSError:
            pass
        orphaned()

    # A launcher that died before this point has already closed the write end: the first read returns end-of-file.
    threading.Thread(target=watch, name="lifeline", daemon=True).start()
    return True
