"""The command lines of deploy/compose.yaml, run as real processes on loopback (no Docker): a router, the replay server,
the learner through deploy/learner.sh and an actor, all clients of the router, each with its own role's file of
`coop credentials` (as the README makes them, with the container's mount point moved to each role's directory here),
finish a small run. What the containers add (images, volumes, the compose network) is not exercised; the commands
they run are."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from common.transport import free_tcp_port
from tests.e2e.helpers import final_row, processes_mentioning
from tests.unit.test_deploy import IMAGE_ROOT, MOUNT, REPO, _compose, compose_interpolate

SMALL = ["--env", "FetchReach-v4", "--total-env-steps", "1200", "--eval-every", "1000", "--eval-episodes", "5"]


def _service_argv(name: str, port: int, runs: str, credentials: str) -> list[str]:
    """The service's entrypoint + command with the compose defaults, moved onto this machine: the router on a free
    loopback port, the run directory under `runs`, the repository where the image has it, the role's credentials
    directory (the container's mount point) in `credentials`."""
    svc = _compose()["services"][name]
    words = [compose_interpolate(str(w)) for w in [*svc.get("entrypoint", ["coop"]), *svc["command"]]]
    out = []
    for w in words:
        w = w.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}").replace("tcp/router:7447", f"tcp/127.0.0.1:{port}")
        w = w.replace("/runs/", runs + "/").replace(IMAGE_ROOT + "/", str(REPO) + "/")
        w = w.replace(MOUNT + "/", f"{credentials}/{name}/")
        out.append(w)
    if out[0] == "coop":
        out[:1] = [sys.executable, "-m", "coop"]
    return out + (SMALL if name != "router" else [])


def test_compose_commands_run_a_job_through_the_router(tmp_path):
    port = free_tcp_port()
    runs = str(tmp_path / "runs")
    wrapper = tmp_path / "coop"  # what learner.sh execs: this interpreter's coop
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} -m coop "$@"\n')
    wrapper.chmod(0o755)
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", COOP=str(wrapper))
    credentials = str(tmp_path / "credentials")
    subprocess.run([sys.executable, "-m", "coop", "credentials", "--run-id", "run1", "--out", credentials, "--router-host",
                    "router"], check=True, capture_output=True, env=env, timeout=120)
    procs: dict[str, subprocess.Popen] = {}
    try:
        for name in ("router", "learner", "actor", "replay"):
            argv = _service_argv(name, port, runs, credentials)
            assert argv[argv.index("--zenoh-config") + 1] == f"{credentials}/{name}/{name}.json5"
            procs[name] = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                           text=True, env=env, cwd=REPO)
        outs = {}
        for name in ("learner", "replay", "actor"):  # the learner's stop message ends the other two
            outs[name] = procs[name].communicate(timeout=300)[0]
            assert procs[name].returncode == 0, f"{name} exited {procs[name].returncode}:\n{outs[name][-3000:]}"
        run_dir = tmp_path / "runs" / "run1"
        last = final_row(run_dir)
        assert last["env_steps"] >= 1200 and last["updates"] > 0
        assert (run_dir / "checkpoints" / "latest.pt").is_file()
        assert "resuming" not in outs["learner"]  # a first start: learner.sh added no --resume
        procs["router"].send_signal(signal.SIGINT)  # the router outlives the run until told to stop
        router_out = procs["router"].communicate(timeout=60)[0]
        assert procs["router"].returncode == 0, router_out
        assert f"listening on tcp/127.0.0.1:{port}" in router_out
        assert processes_mentioning(runs) == []
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
