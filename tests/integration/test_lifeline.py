"""A child started with a lifeline stops when its parent is killed with SIGKILL, and exits hard if it dawdles."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

from tests.conftest import wait_until
from tests.e2e.helpers import processes_mentioning

PARENT = textwrap.dedent("""
    import subprocess, sys, time
    from coop.lifeline import Lifeline
    line = Lifeline()
    env = line.env(dict(__import__("os").environ), sys.argv[2])
    child = subprocess.Popen([sys.executable, "-c", sys.argv[3], sys.argv[1]], env=env, pass_fds=line.fds,
                             start_new_session=True)
    print(child.pid, flush=True)
    time.sleep(600)
""")

# The child: ignores its stop event (a component stuck in a long call), so only the hard exit ends it.
STUCK_CHILD = textwrap.dedent("""
    import sys, threading, time
    from coop.lifeline import watch_parent
    stop = threading.Event()
    assert watch_parent(stop, grace_s=1.0)
    while True:
        print("child alive", sys.argv[1], flush=True)
        time.sleep(0.2)
""")


def test_child_outlives_its_parent_by_at_most_the_grace(tmp_path):
    tag = f"lifeline-{os.getpid()}-{tmp_path.name}"
    log = tmp_path / "child.log"
    env = dict(os.environ, PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""))
    parent = subprocess.Popen([sys.executable, "-c", PARENT, tag, str(log), STUCK_CHILD], stdout=subprocess.PIPE,
                              text=True, env=env)
    try:
        child_pid = int(parent.stdout.readline())
        wait_until(lambda: log.exists() or len(processes_mentioning(tag)) >= 2, timeout=30, what="the child")
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        wait_until(lambda: not processes_mentioning(tag), timeout=5, what="the orphan to exit")
        text = log.read_text()
        assert "the launcher is gone" in text and "exiting" in text  # its output went to its log file
    finally:
        for pid in (parent.pid, locals().get("child_pid")):
            if pid:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
