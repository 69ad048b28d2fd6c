"""deploy/slurm/coop.sbatch run by a real scheduler, not only parsed: a SLURM cluster on this machine
(deploy/slurm/one_node.sh: munged, slurmctld, a slurmd for the GPU node and one for the CPU node), the recipe
submitted as written with COOP_TLS (mutual TLS and the router's access control, certificates from
deploy/make_test_ca.sh), a small FetchReach budget on the CPU. The job must finish with exit code 0 and an
evaluation at 0.9; while it runs, its components answer `coop status` through the router over TLS, and the router
refuses a session without a certificate of the run's CA.

Marked `slurm`; needs root and Debian's slurm-wlm and munge (skipped without them; COOP_REQUIRE_SLURM=1, set by
.ci/run, fails instead)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import ZenohConfig
from common.transport import free_tcp_port, open_session
from learner.metrics import read_metrics
from tests.conftest import require_tool, wait_until
from tests.e2e.helpers import final_row, processes_mentioning

pytestmark = pytest.mark.slurm

REPO = Path(__file__).resolve().parents[2]
ONE_NODE = REPO / "deploy" / "slurm" / "one_node.sh"
# Stops at the first evaluation at 0.9 (FetchReach gets there in 2,000-4,000 env steps with one actor of 4 envs).
RECIPE = """\
[run]
total_env_steps = 5000
eval_every = 1000
eval_episodes = 20
stop_at_success = 0.9
seed = 1

[env]
env = "FetchReach-v4"
"""
# The recipe's sizes (a 4-CPU GPU node, two 16-task CPU nodes) cut to this machine's two one-host nodes:
# component 0's options, then component 1's.
SIZES = ["--cpus-per-task=2", "--mem-per-cpu=1G", ":", "--nodes=1", "--ntasks-per-node=1", "--mem-per-cpu=1G"]
DONE = ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY", "BOOT_FAIL", "DEADLINE",
        "PREEMPTED")


def _require_slurm() -> None:
    why = "the one-machine SLURM cluster of deploy/slurm/one_node.sh: apt-get install slurm-wlm munge"
    for tool in ("sbatch", "slurmctld", "slurmd", "munged"):
        require_tool(tool, "COOP_REQUIRE_SLURM", why)
    if os.geteuid() != 0:
        problem = "deploy/slurm/one_node.sh runs the SLURM daemons as root: this test is not root"
        if os.environ.get("COOP_REQUIRE_SLURM") == "1":
            pytest.fail(f"COOP_REQUIRE_SLURM=1 but {problem}")
        pytest.skip(problem)


def _port_and_next_two_free() -> int:
    """slurmctld's port, with the two after it (the slurmd's) free too."""
    for _ in range(50):
        port = free_tcp_port("0.0.0.0")
        try:
            for p in (port + 1, port + 2):
                with socket.socket() as s:
                    s.bind(("0.0.0.0", p))
        except OSError:
            continue
        return port
    raise AssertionError("no three consecutive free ports")


@pytest.fixture
def cluster(tmp_path):
    """A started one-machine cluster: the environment its clients (sbatch, squeue, scontrol) need."""
    _require_slurm()
    state = tmp_path / "slurm"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "SBATCH_", "SRUN_"))}
    env.update(COOP_SLURM_PORT=str(_port_and_next_two_free()), SLURM_CONF=str(state / "slurm.conf"))
    try:
        subprocess.run([str(ONE_NODE), "start", str(state)], env=env, check=True, capture_output=True, text=True,
                       timeout=120)
    except subprocess.CalledProcessError as e:
        subprocess.run([str(ONE_NODE), "stop", str(state)], env=env, timeout=60)
        raise AssertionError(f"one_node.sh start failed:\n{e.stdout}{e.stderr}") from None
    try:
        yield env
    finally:
        subprocess.run(["scancel", "--user", "root", "--full"], env=env, timeout=30)
        wait_until(lambda: not _squeue(env), timeout=60, interval=0.5, what="the cancelled jobs to leave the queue")
        subprocess.run([str(ONE_NODE), "stop", str(state)], env=env, check=True, timeout=60)


def _squeue(env: dict) -> str:
    return subprocess.run(["squeue", "-h"], env=env, capture_output=True, text=True, check=True).stdout.strip()


def _job_records(env: dict, job: str) -> list[dict[str, str]]:
    """`scontrol show job` as one dict per hetjob component (Key=Value words)."""
    out = subprocess.run(["scontrol", "-o", "show", "job", job], env=env, capture_output=True, text=True,
                         check=True).stdout
    return [dict(w.split("=", 1) for w in line.split() if "=" in w) for line in out.splitlines() if line.strip()]


def _submit_dir(tmp_path: Path) -> Path:
    """What coop.sbatch expects in the submit directory (deploy/zenoh, deploy/learner.sh, deploy/certs), with the
    certificates made here, not in the repository; and a `coop` of this interpreter first on the PATH."""
    sub = tmp_path / "submit"
    (sub / "deploy").mkdir(parents=True)
    (sub / "bin").mkdir()
    for name in ("zenoh", "learner.sh"):
        (sub / "deploy" / name).symlink_to(REPO / "deploy" / name)
    # The actors reach the router at this host's name (COOP_HEAD's default): the certificates must name it.
    san = f"DNS:localhost,IP:127.0.0.1,DNS:{socket.gethostname()}"
    subprocess.run([str(REPO / "deploy" / "make_test_ca.sh"), str(sub / "deploy" / "certs")], check=True,
                   capture_output=True, env=dict(os.environ, COOP_TLS_SAN=san), timeout=60)
    (sub / "bin" / "coop").write_text(f'#!/bin/sh\nexec {sys.executable} -m coop "$@"\n')
    (sub / "bin" / "coop").chmod(0o755)
    (sub / "reach.toml").write_text(RECIPE)
    return sub


@pytest.mark.timeout(900)
def test_sbatch_recipe_runs_authenticated_to_0_9_on_a_real_scheduler(cluster, tmp_path):
    require_tool("openssl", "COOP_REQUIRE_OPENSSL", "deploy/make_test_ca.sh makes the test CA with it")
    sub = _submit_dir(tmp_path)
    port = free_tcp_port("0.0.0.0")
    env = dict(cluster, PATH=f"{sub / 'bin'}:{cluster['PATH']}", PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), cluster.get("PYTHONPATH")])),
               COOP_TLS="1", COOP_CONFIG="reach.toml", COOP_DEVICE="cpu", COOP_PORT=str(port))
    proc = subprocess.run(["sbatch", "--parsable", *SIZES, str(REPO / "deploy" / "slurm" / "coop.sbatch")], cwd=sub,
                          env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    job = proc.stdout.strip().split(";")[0]
    out = sub / f"coop-rl-{job}.out"
    run_dir = sub / "runs" / f"slurm-{job}"

    def output() -> str:
        return out.read_text() if out.exists() else ""

    def wait_for_job(cond, timeout: float, what: str) -> None:
        try:
            wait_until(cond, timeout=timeout, interval=0.5, what=what)
        except AssertionError as e:
            raise AssertionError(f"{e}\nsqueue: {_squeue(cluster)!r}\n{out.name}:\n{output()[-3000:]}") from None

    wait_for_job(lambda: f"[router] listening on tls/0.0.0.0:{port}" in output(), 180, "the job's router")
    # While it runs: its replay server, learner and actor, each a TLS client of the router with its role's
    # certificate, are seen through the router by an operator's `coop status` (the status certificate).
    seen: dict = {}

    def all_seen_alive() -> bool:
        status = subprocess.run([sys.executable, "-m", "coop", "status", "--once", "--json", "--timeout", "120",
                                 "--run-id", f"slurm-{job}", "--mode", "client", "--connect", f"tls/localhost:{port}",
                                 "--zenoh-config", "deploy/zenoh/status.json5"], cwd=sub, env=env, capture_output=True,
                                text=True, timeout=180)
        assert status.returncode == 0, status.stdout[-2000:] + status.stderr[-2000:] + output()[-3000:]
        seen.update(json.loads(status.stdout.strip().splitlines()[-1]))
        return bool(seen["learner"]["alive"] and seen["replay"]["alive"]
                    and [a["alive"] for a in seen["actors"]] == [True])

    # one view may come before the actor's liveliness token reached it (seen once: its stats 0.02 s old, alive False)
    wait_for_job(all_seen_alive, 240, "coop status seeing the learner, the replay server and one actor alive")
    # and the router admits nobody else: plain TCP, or TLS without a certificate of the run's CA
    no_cert = sub / "no_cert.json5"
    no_cert.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [f"tls/localhost:{port}"]},
                                   "scouting": {"multicast": {"enabled": False}},
                                   "transport": {"link": {"tls": {"root_ca_certificate": str(sub / "deploy/certs/ca.pem")}}}}))
    for cfg in (ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"]), ZenohConfig(zenoh_config=str(no_cert))):
        with pytest.raises(RuntimeError, match="could not open"):
            with open_session(cfg, client_connect_timeout_s=2.0):
                pass

    def finished() -> bool:
        return all(r.get("JobState") in DONE for r in _job_records(cluster, job))

    wait_for_job(finished, 600, f"job {job} to finish")
    records = _job_records(cluster, job)
    assert [(r["JobState"], r["ExitCode"]) for r in records] == [("COMPLETED", "0:0")] * 2, output()[-3000:]
    assert [r["Partition"] for r in records] == ["gpu", "cpu"]
    assert "coop.sbatch: learner exited with 0" in output()
    evals = [r["eval_success"] for r in read_metrics(run_dir / "metrics.csv") if r["eval_success"] is not None]
    assert max(evals) >= 0.9, f"no evaluation reached 0.9: {evals}"
    assert final_row(run_dir)["actors_alive"] == 1
    assert (run_dir / "checkpoints" / "latest.pt").is_file()
    assert processes_mentioning(f"slurm-{job}") == [] and processes_mentioning(str(sub)) == []
