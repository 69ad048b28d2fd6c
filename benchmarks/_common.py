"""What the benchmarks share: output, bounded waits, loopback Zenoh endpoints, child processes, synthetic replay data,
a replay server child, `coop train` runs and their metrics, and the single-process classic DDPG+HER loop.

Heavy modules (numpy aside) are imported inside the functions, so `python -m benchmarks --list` stays fast.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FETCH_PUSH = "FetchPush-v4"
FETCH_REACH = "FetchReach-v4"
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# ------------------------------------------------------------------------------------------------------ output
def say(bench: str, msg: str) -> None:
    """One readable progress line (stdout; the JSON record printed last by __main__ stays the last line)."""
    print(f"[{bench}] {msg}", flush=True)


def median(xs: Sequence[float]) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(statistics.median(xs)) if xs else float("nan")


def percentile(xs: Sequence[float], q: float) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.percentile(xs, q)) if xs else float("nan")


def ratio(a: float, b: float) -> float:
    return a / b if b and math.isfinite(a) and math.isfinite(b) else float("nan")


def load_note() -> str:
    """The 1-minute load average against the core count, so every result says how busy the machine was."""
    try:
        load = os.getloadavg()[0]
    except OSError:
        return "load unknown"
    return f"load average {load:.2f} on {os.cpu_count()} cores"


# ------------------------------------------------------------------------------------------------------ waiting
def live_processes() -> list[tuple[int, str]]:
    """(pid, command line) of every live process but this one, zombies awaiting their reaper left out (read from
    /proc); the chaos benchmark and the e2e tests find a run's processes with it."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if ") Z " not in stat:
            out.append((int(pid), cmd))
    return out


def wait_for(pred: Callable[[], bool], timeout: float, what: str, interval: float = 0.005) -> float:
    """Poll `pred` until it holds (returns the time.monotonic() when it did); TimeoutError naming `what` if not."""
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return time.monotonic()
        if time.monotonic() >= deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


# ------------------------------------------------------------------------------------------------------ zenoh
def loopback_endpoint() -> str:
    from common.transport import free_tcp_port

    return f"tcp/127.0.0.1:{free_tcp_port()}"


def listen_cfg(endpoint: str, shared_memory: bool = True):
    from common.config import ZenohConfig

    return ZenohConfig(mode="peer", listen=[endpoint], shared_memory=shared_memory)


def connect_cfg(endpoint: str, shared_memory: bool = True):
    from common.config import ZenohConfig

    return ZenohConfig(mode="peer", connect=[endpoint], shared_memory=shared_memory)


def tls_material(out_dir: str) -> str:
    """A throwaway CA and a 'bench' certificate in `out_dir` (deploy/make_test_ca.sh; needs openssl)."""
    script = Path(__file__).resolve().parents[1] / "deploy" / "make_test_ca.sh"
    subprocess.run([str(script), out_dir, "bench"], check=True, capture_output=True)
    return out_dir


def link_cfgs(link: str, shared_memory: bool = True, tls_dir: str | None = None):
    """(listen, connect) ZenohConfigs of one fresh loopback endpoint over `link`: 'tcp', or 'tls' (mutual TLS with
    the certificates of `tls_material(tls_dir)`: what a run with the deploy/zenoh configs pays per byte)."""
    import json

    from common.config import ZenohConfig
    from common.transport import free_tcp_port

    port = free_tcp_port()
    if link == "tcp":
        ep = f"tcp/127.0.0.1:{port}"
        return listen_cfg(ep, shared_memory), connect_cfg(ep, shared_memory)
    if link != "tls" or tls_dir is None:
        raise ValueError(f"link: {link!r} (tcp, or tls with a tls_dir)")
    from common.trust import tls_link

    path = Path(tls_dir) / "bench-tls.json5"
    if not path.exists():
        path.write_text(json.dumps({"transport": {"link": {"tls": tls_link(tls_dir, "bench")}}}))
    ep = f"tls/127.0.0.1:{port}"
    return (
        ZenohConfig(mode="peer", listen=[ep], shared_memory=shared_memory, zenoh_config=str(path)),
        ZenohConfig(mode="peer", connect=[ep], shared_memory=shared_memory, zenoh_config=str(path)),
    )


def bench_run_id(bench: str) -> str:
    return f"bench-{bench}-{os.getpid()}"


# ------------------------------------------------------------------------------------------------------ processes
def single_thread_env() -> None:
    """One BLAS / OpenMP thread per process, as `coop train` runs its children (set before spawning them)."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")


class Children:
    """Child processes started with the 'spawn' method (a fresh interpreter: Zenoh sessions never cross a fork).

    Used as a context manager: on exit every child still running is asked to stop (its stop event), then
    terminated, then killed, each step bounded.
    """

    def __init__(self) -> None:
        self.ctx = mp.get_context("spawn")
        self.stop = self.ctx.Event()
        self.procs: list = []

    def event(self):
        return self.ctx.Event()

    def queue(self):
        return self.ctx.Queue()

    def start(self, target: Callable, *args: Any, name: str = "bench-child"):
        """Start `target(*args, stop)` in a child; `stop` is the event `close` sets."""
        single_thread_env()
        p = self.ctx.Process(target=target, args=(*args, self.stop), name=name, daemon=True)
        p.start()
        self.procs.append(p)
        return p

    def check_alive(self) -> None:
        dead = [p for p in self.procs if p.exitcode not in (None, 0)]
        if dead:
            raise RuntimeError("child process(es) failed: " + ", ".join(f"{p.name} exit {p.exitcode}" for p in dead))

    def close(self, timeout: float = 10.0) -> None:
        self.stop.set()
        deadline = time.monotonic() + timeout
        for p in self.procs:
            p.join(max(0.1, deadline - time.monotonic()))
        for p in self.procs:
            if p.is_alive():
                p.terminate()
                p.join(3.0)
            if p.is_alive():
                p.kill()
                p.join(3.0)

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------------ configs
def default_cfgs(env_id: str = FETCH_PUSH, seed: int = 0) -> dict:
    """Every component's default configuration, as `coop train` would resolve it with no flags."""
    from common.config import resolve
    from coop.cli import COMPONENT_SECTIONS

    cfgs = resolve(COMPONENT_SECTIONS["train"])
    cfgs["env"].env = env_id
    cfgs["run"].seed = seed
    cfgs["actor"].actor_id = 0  # `coop train` passes explicit ids: the seeds stay reproducible
    return cfgs


def env_spec_and_reward(env_id: str):
    """(EnvSpec, vectorised reward function) of an environment id; the environment stays alive inside the closure."""
    from common.envs import env_spec, make_env, reward_fn

    env = make_env(env_id)
    return env_spec(env), reward_fn(env)


# ------------------------------------------------------------------------------------------------------ data
def synthetic_episodes(spec, n: int, rng: np.random.Generator, actor_id: int = 0, policy_version: int = 1):
    """`n` plausible Fetch-like episodes: achieved goals random-walk in the table's box, goals fixed per episode, so
    HER relabelling yields a mix of -1 and 0 rewards. Content is irrelevant to speed; sizes and dtypes are real."""
    from common.messages import Episodes

    t, s = spec.horizon, spec
    if s.goal_dim == 3:  # Fetch: positions on the table
        low, high = [1.05, 0.4, 0.42], [1.55, 1.1, 0.6]
        start = rng.uniform(low, high, size=(n, 1, 3))
        ag = start + np.cumsum(rng.normal(0.0, 0.01, size=(n, t + 1, 3)), axis=1)
        goal = np.repeat(rng.uniform(low, high, size=(n, 1, 3)), t, axis=1)
    else:
        ag = rng.normal(size=(n, t + 1, s.goal_dim))
        goal = rng.normal(size=(n, t, s.goal_dim))
    return Episodes(
        actor_id=actor_id,
        policy_version=policy_version,
        obs=rng.normal(size=(n, t + 1, s.obs_dim)).astype(np.float32),
        achieved_goal=np.ascontiguousarray(ag, dtype=np.float32),
        desired_goal=np.ascontiguousarray(goal, dtype=np.float32),
        actions=rng.uniform(-s.max_action, s.max_action, size=(n, t, s.act_dim)).astype(np.float32),
        success=(rng.random(n) < 0.5).astype(np.float32),
        ep_return=-rng.integers(0, t + 1, size=n).astype(np.float32),
    )


def prefilled_service(
    env_id: str,
    transitions: int,
    seed: int = 0,
    samples_per_insert: float = 0.0,
    capacity: int | None = None,
    max_batch_size: int | None = None,
    spec_and_reward: tuple | None = None,
    actor_env_steps_per_s: float | None = None,
):
    """A ReplayService of `env_id`'s spec holding `transitions` synthetic transitions (same seed, same content).
    `max_batch_size`: the largest request it serves (default: the default learner's batch_size, 256);
    `spec_and_reward`: `env_spec_and_reward(env_id)` when the caller already has it (else an environment is made);
    `actor_env_steps_per_s`: each actor id's share (ReplayConfig's; 0: no per-actor bucket)."""
    from replay_server.service import ReplayService

    cfgs = default_cfgs(env_id, seed)
    rcfg = cfgs["replay"]
    rcfg.samples_per_insert = samples_per_insert
    if capacity is not None:
        rcfg.capacity = capacity
    if max_batch_size is not None:
        rcfg.max_batch_size = max_batch_size
    if actor_env_steps_per_s is not None:
        rcfg.actor_env_steps_per_s = actor_env_steps_per_s
    spec, rfn = spec_and_reward or env_spec_and_reward(env_id)
    service = ReplayService(spec, rcfg, rfn, seed=seed)
    rng = np.random.default_rng(seed)
    left = transitions // spec.horizon
    while left > 0:
        n = min(left, 500)
        service.insert(synthetic_episodes(spec, n, rng))
        left -= n
    return service


def random_weights(spec, hidden: int = 256, layers: int = 3, version: int = 1, seed: int = 0):
    """`Weights` of the default actor size (layers x hidden) for `spec`, with random values."""
    from common.messages import Weights

    rng = np.random.default_rng(seed)
    dims = [spec.obs_dim + spec.goal_dim] + [hidden] * layers + [spec.act_dim]
    mlp = [
        (
            (rng.standard_normal((o, i)) / np.sqrt(i)).astype(np.float32),
            np.zeros(o, np.float32),
        )
        for i, o in zip(dims[:-1], dims[1:], strict=True)
    ]
    return Weights(
        policy_version=version,
        layers=mlp,
        obs_mean=np.zeros(spec.obs_dim, np.float32),
        obs_std=np.ones(spec.obs_dim, np.float32),
        goal_mean=np.zeros(spec.goal_dim, np.float32),
        goal_std=np.ones(spec.goal_dim, np.float32),
        max_action=spec.max_action,
    )


# ------------------------------------------------------------------------------------------------------ replay child
def replay_server_child(
    zcfg,
    run_id: str,
    env_id: str,
    prefill: int,
    seed: int,
    weights_hz: float,
    ready,
    stop,
) -> None:
    """A child process: a real ReplayServer (rate limiter off) on a session opened with `zcfg`, prefilled with `prefill`
    synthetic transitions; with `weights_hz` > 0 it also publishes default-size `Weights` at that rate, the way the
    learner does (every publish_every=20 updates at ~100 updates/s is 5 per second). Runs until `stop` is set."""
    import zenoh

    from common.messages import key_weights
    from common.transport import open_session
    from replay_server.server import ReplayServer

    service = prefilled_service(env_id, prefill, seed)
    with open_session(zcfg) as session:
        server = ReplayServer(session, run_id, service, stats_every_s=1.0)
        pub = None
        weights = None
        if weights_hz > 0:
            pub = session.declare_publisher(key_weights(run_id), congestion_control=zenoh.CongestionControl.BLOCK)
            weights = random_weights(service.spec)
        ready.set()
        try:
            next_w = 0.0
            next_stats = 0.0
            while not stop.is_set():
                now = time.monotonic()
                if now >= next_stats:
                    server.publish_stats()
                    next_stats = now + 1.0
                if pub is not None and now >= next_w:
                    weights.policy_version += 1
                    pub.put(weights.encode())
                    next_w = now + 1.0 / weights_hz
                stop.wait(0.01 if pub is not None else 0.1)
        finally:
            if pub is not None:
                pub.undeclare()
            server.close()


# ------------------------------------------------------------------------------------------------------ coop train
@dataclass
class TrainRun:
    rc: int
    wall_s: float  # the `coop train` command, start to exit (process start-up and final evaluation included)
    rows: list[dict]
    run_dir: Path
    log: str = ""
    # Seconds from the launcher's start to the learner's start, where metrics.csv's wall_time_s counts from (the
    # replay server and the actors may already be running, and acting, before then).
    learner_start_s: float = float("nan")
    # Seconds from this process starting the `coop train` command to its launch time (RunConfig.launch_time, where
    # metrics.csv's wall_time_s counts from): the interpreter's start and the CLI's imports, which the rows leave out.
    launch_offset_s: float = float("nan")

    @property
    def final(self) -> dict:
        return self.rows[-1] if self.rows else {}


def stop_coop_train(proc: subprocess.Popen, grace_s: float = 45.0) -> None:
    """SIGTERM to a `coop train` launcher (it stops its children and checkpoints), SIGKILL to its process group after
    `grace_s`."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # started in its own session: the group is the launcher's
        except ProcessLookupError:
            pass
        proc.wait(5.0)


def run_coop_train(flags: list[str], timeout_s: float, bench: str, keep_dir: bool = False) -> TrainRun:
    """Run `coop train FLAGS --run-dir TMP` as a subprocess (its output goes to a log, not to our stdout) and read
    its metrics.csv. On timeout the launcher gets SIGTERM (it stops its children), then SIGKILL."""
    from learner.metrics import read_metrics

    run_dir = Path(tempfile.mkdtemp(prefix=f"coop-{bench}-"))
    argv = [sys.executable, "-m", "coop", "train", *flags, "--run-dir", str(run_dir)]
    env = dict(os.environ)
    for var in THREAD_VARS:
        env.setdefault(var, "1")
    env["PYTHONUNBUFFERED"] = "1"
    say(bench, "running: coop train " + " ".join(flags))
    lines: list[str] = []
    learner_start = [float("nan")]
    t0, t0_unix = time.monotonic(), time.time()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def read() -> None:
        # The learner prints "[learner] run_id=..." right after it has set the clock its metrics rows count from.
        for raw in proc.stdout:
            line = raw.decode(errors="replace").rstrip("\n")
            if line.startswith("[learner] run_id=") and math.isnan(learner_start[0]):
                learner_start[0] = time.monotonic() - t0
            lines.append(line)

    reader = threading.Thread(target=read, name="coop-train-log", daemon=True)
    reader.start()
    try:
        rc = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        stop_coop_train(proc)
        rc = -1
    except BaseException:  # the benchmark itself is stopped (Ctrl-C, or SIGTERM: benchmarks/__main__.py): so is the run
        stop_coop_train(proc)
        raise
    wall = time.monotonic() - t0
    reader.join(timeout=10.0)
    rows = read_metrics(run_dir / "metrics.csv") if (run_dir / "metrics.csv").exists() else []
    offset = float("nan")
    try:
        from common.compat import tomllib

        launched = float(tomllib.loads((run_dir / "config.toml").read_text()).get("run", {}).get("launch_time", 0.0))
        offset = launched - t0_unix if launched > 0 else offset
    except (OSError, ValueError):
        pass
    if rc != 0:
        say(bench, f"coop train exited with {rc}; last lines:\n" + "\n".join(lines[-15:]))
    if not keep_dir:
        import shutil

        shutil.rmtree(run_dir, ignore_errors=True)
    return TrainRun(rc, wall, rows, run_dir, "\n".join(lines), learner_start[0], offset)


def steady_rates(rows: list[dict], rcfg=None, batch_size: int = 256) -> tuple[float, float, float]:
    """(env steps/s, updates/s, seconds covered) of the training phase at its steady samples-per-insert ratio: from the
    first periodic metrics row where the actors' lead over the learner has reached 80% of the rate limiter's tolerance
    (or the first row, if it never does: actor-bound), to the last non-final row. Start-up, the initial burst the
    tolerance lets the actors make, and the final evaluation are all outside it."""
    # Evaluation rows carry the evaluated snapshot's env_steps and wall time but the updates at the time of writing:
    # only the periodic rows are consistent snapshots.
    body = [
        r for r in rows if not r.get("final") and r.get("wall_time_s") is not None and r.get("eval_success") is None
    ]
    if len(body) < 2:
        return float("nan"), float("nan"), 0.0
    start = 0
    if rcfg is not None and rcfg.samples_per_insert > 0:

        def lead(r: dict) -> float:  # inserted transitions the learner has not yet 'paid for' with samples
            return (r["env_steps"] - rcfg.min_size_to_sample) - r["updates"] * batch_size / rcfg.samples_per_insert

        bound = [i for i, r in enumerate(body) if lead(r) >= 0.8 * rcfg.samples_per_insert_tolerance]
        if bound and bound[0] < len(body) - 1:
            start = bound[0]
    a, b = body[start], body[-1]
    dt = b["wall_time_s"] - a["wall_time_s"]
    if dt <= 0:
        return float("nan"), float("nan"), 0.0
    return (b["env_steps"] - a["env_steps"]) / dt, (b["updates"] - a["updates"]) / dt, dt


def time_to_threshold(rows: list[dict], threshold: float) -> tuple[float, float]:
    """(wall_time_s, env_steps) of the earliest evaluation with eval_success >= threshold; NaNs if never. Each row's
    wall_time_s is taken as written (the learner stamps an evaluation with its snapshot's time)."""
    hits = [r for r in rows if r.get("eval_success") is not None and r["eval_success"] >= threshold - 1e-9]
    if not hits:
        return float("nan"), float("nan")
    first = min(hits, key=lambda r: (r["wall_time_s"], r["env_steps"]))
    return float(first["wall_time_s"]), float(first["env_steps"])


# ------------------------------------------------------------------------------------------------------ classic loop
def classic_loop_process(env_id: str, total_env_steps: int, bench: str, seed: int, eval_every: int,
                         eval_episodes: int, stop_at_success: float | None, timeout_s: float = 900.0) -> dict:
    """`classic_loop` as a user would run it: a fresh `python` process (benchmarks/_classic_child.py), timed from
    this process starting it, so that its interpreter start, imports, environment and session count as
    `coop train`'s do. Returns the child's JSON: {"startup_s", "train_s", "eval_s", "env_steps", "updates",
    "evals": [[env_steps, train_s, success], ...]}; startup_s is from the start of the command to its first step."""
    env = dict(os.environ)
    for var in THREAD_VARS:
        env.setdefault(var, "1")
    argv = [sys.executable, "-m", "benchmarks._classic_child", "--env", env_id, "--steps", str(total_env_steps),
            "--seed", str(seed), "--eval-every", str(eval_every), "--eval-episodes", str(eval_episodes),
            "--started", repr(time.time())]
    if stop_at_success is not None:
        argv += ["--stop-at-success", str(stop_at_success)]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, env=env)
    lines = out.stdout.strip().splitlines()
    for line in lines[:-1]:
        print(line, flush=True)  # the child's own progress lines ("[bench] classic loop: ...")
    if out.returncode != 0:
        raise RuntimeError(f"classic loop process exited with {out.returncode}:\n{out.stderr[-2000:]}")
    return json.loads(lines[-1])


@dataclass
class ClassicResult:
    env_steps: int
    updates: int
    train_s: float  # acting + learning, evaluations excluded
    eval_s: float
    evals: list[tuple[int, float, float]] = field(default_factory=list)  # (env_steps, train_s, success)
    started_unix: float = float("nan")  # time.time() when acting began (imports, env, session, first weights before)

    @property
    def env_steps_per_s(self) -> float:
        return self.env_steps / self.train_s if self.train_s > 0 else float("nan")

    @property
    def updates_per_s(self) -> float:
        return self.updates / self.train_s if self.train_s > 0 else float("nan")


def classic_loop(
    env_id: str,
    total_env_steps: int,
    bench: str,
    seed: int = 0,
    eval_every: int = 0,
    eval_episodes: int = 10,
    stop_at_success: float | None = None,
) -> ClassicResult:
    """The single-process DDPG+HER loop with the project's own pieces: collect `envs_per_actor` (2) episodes with
    ActorProcess.collect (numpy policy + exploration), insert them into an in-process ReplayService, then run
    Learner.train_step until the samples-per-insert ratio is the distributed default's (100 sampled per inserted
    transition, counted past min_size_to_sample, as the rate limiter counts); repeat. The learner's weight
    broadcasts reach the actor through one local Zenoh session, so the actor decodes them as a real actor does.
    Evaluations (every `eval_every` env steps) are timed apart and left out of `train_s`."""
    import torch

    from actors.actor import ActorProcess
    from common.config import ZenohConfig
    from common.transport import open_session
    from learner.batch_source import InProcessBatchSource
    from learner.learner import Learner
    from replay_server.service import ReplayService

    cfgs = default_cfgs(env_id, seed)
    cfgs["run"].eval_episodes = eval_episodes
    cfgs["run"].eval_process = False  # one process: its evaluations run in between, timed apart (eval_s)
    spec, rfn = env_spec_and_reward(env_id)
    rcfg, lcfg = cfgs["replay"], cfgs["learner"]
    service = ReplayService(spec, rcfg, rfn, seed=seed)
    source = InProcessBatchSource(service, lcfg.batch_size, **lcfg.request_extras())
    stop = threading.Event()
    run_id = bench_run_id(bench)
    threads_before = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix=f"coop-{bench}-") as tmp, open_session(ZenohConfig()) as session:
        learner = Learner(cfgs, spec, source, session, run_id, Path(tmp), stop)
        actor = ActorProcess(cfgs, session, run_id, stop)
        try:
            learner.publish_weights()
            wait_for(lambda: actor.weights.latest is not None, 10.0, "the first weights on the local session")
            train_s = eval_s = 0.0
            started_unix = time.time()
            evals: list[tuple[int, float, float]] = []
            next_eval = eval_every if eval_every > 0 else None
            while service.inserted < total_env_steps:
                t0 = time.monotonic()
                service.insert(actor.collect())
                owed = int(
                    max(0, service.inserted - rcfg.min_size_to_sample) * rcfg.samples_per_insert // lcfg.batch_size
                )
                while learner.updates < owed:
                    got = source.next_batch(timeout=5.0)
                    if got is None:
                        raise RuntimeError("classic loop: the in-process replay refused a batch")
                    learner.train_step(got[0])
                train_s += time.monotonic() - t0
                if next_eval is not None and service.inserted >= next_eval:
                    t1 = time.monotonic()
                    res = learner.evaluator.evaluate_now(
                        learner.current_weights(), seed * 1_000_003 + 10_000 + service.inserted
                    )
                    eval_s += time.monotonic() - t1
                    evals.append((service.inserted, train_s, res.success_rate))
                    say(
                        bench,
                        f"classic loop: env_steps={service.inserted} updates={learner.updates} "
                        f"train_s={train_s:.1f} eval_success={res.success_rate:.2f}",
                    )
                    next_eval = (service.inserted // eval_every + 1) * eval_every
                    if stop_at_success is not None and res.success_rate >= stop_at_success - 1e-9:
                        break
            return ClassicResult(service.inserted, learner.updates, train_s, eval_s, evals, started_unix)
        finally:
            actor.close()
            learner.close()
            service.close()
            torch.set_num_threads(threads_before)
