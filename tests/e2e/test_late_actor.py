"""An actor that joins a running job by hand (as on a machine added later) acts with the learner's current weights
from its first episode, under an id of its own; real `coop replay`, `coop learner`, `coop actor` processes."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time

import pytest

from common.config import ZenohConfig
from common.messages import Episodes, Stats, key_episodes_all, key_stats
from common.transport import free_tcp_port, open_session
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(400)


def _listening(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return True
    except OSError:
        return False


def test_a_late_actor_holds_current_weights_before_its_first_episode(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    run_dir = tmp_path / "run"
    common = ["--run-id", "late", "--env", "FetchReach-v4", "--run-dir", str(run_dir), "--total-env-steps", "1000000"]
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    cli = [sys.executable, "-m", "coop"]
    outs = {n: tmp_path / f"{n}.out" for n in ("replay", "learner", "actor0", "late")}
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, *args: str) -> None:
        with open(outs[name], "w") as fh:
            procs[name] = subprocess.Popen(cli + list(args), stdout=fh, stderr=subprocess.STDOUT, env=env)

    learner_version = [0]
    first_episode: dict[int, int] = {}  # actor id -> policy_version of its first episode

    def on_stats(sample) -> None:
        learner_version[0] = int(Stats.decode(sample.payload.to_bytes()).values.get("policy_version", 0))

    def on_episodes(sample) -> None:
        e = Episodes.decode(sample.payload.to_bytes())
        first_episode.setdefault(e.actor_id, e.policy_version)

    try:
        start("replay", "replay", *common, "--listen", ep)
        wait_until(lambda: _listening(ep), timeout=60, interval=0.05, what="the replay server listening")
        # the watcher subscribes before actor 0 starts, so the first episode it records for actor 0 is actor 0's first
        with open_session(ZenohConfig(connect=[ep])) as watcher:
            subs = [watcher.declare_subscriber(key_stats("late", "learner"), on_stats),
                    watcher.declare_subscriber(key_episodes_all("late"), on_episodes)]
            start("learner", "learner", *common, "--connect", ep)
            start("actor0", "actor", *common, "--connect", ep, "--actor-id", "0")  # feeds the learner
            wait_until(lambda: learner_version[0] >= 3, timeout=240, interval=0.2, what="the learner training")
            t0 = time.monotonic()
            start("late", "actor", *common, "--connect", ep)  # no --actor-id: it derives one
            held = re.compile(r"\[actor (\d+)\] holding weights version (\d+) of learner incarnation (\d+), ([\d.]+) s "
                              r"after start \(waited ([\d.]+) s")
            wait_until(lambda: held.search(outs["late"].read_text()), timeout=120, interval=0.05,
                       what="the late actor holding weights")
            t_held = time.monotonic() - t0
            ident, version, _incarnation, after_start, waited = held.search(outs["late"].read_text()).groups()
            ident, version = int(ident), int(version)
            assert ident >= 1024 and f"id {ident} derived from Zenoh session" in outs["late"].read_text()
            assert version >= 3  # current weights, not the random start or version 1
            wait_until(lambda: ident in first_episode, timeout=120, interval=0.1, what="the late actor's first episode")
            assert first_episode[ident] >= version  # its first episode acted with them (or newer)
            # actor 0's first episode came before the learner could train (it needs actor 0's episodes to): it acted
            # with older weights than the late actor's first episode, which is what makes "current" mean something
            assert ident != 0 and first_episode[0] < version
            print(f"late actor {ident}: holding weights v{version} {float(after_start):.2f} s after ActorProcess start "
                  f"(of which {float(waited):.2f} s waiting for them, the rest its environments and id), {t_held:.2f} s "
                  "after its process was started (interpreter, imports, environments, session)")
            for s in subs:
                s.undeclare()
        for name in ("late", "actor0", "replay", "learner"):
            procs[name].send_signal(signal.SIGTERM)
            assert procs[name].wait(timeout=30) == 0, outs[name].read_text()[-3000:]
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
