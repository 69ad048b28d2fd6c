"""Entry points that run one component (or the two-process pair) until stopped, with sessions always closed."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from common.config import to_toml
from common.envs import env_spec, make_env, reward_fn
from common.log import get_logger
from common.transport import ensure_sole, open_session, refuse_open_listeners

LOG = get_logger("coop")


def _spec_and_reward(cfgs: dict):
    env = make_env(cfgs["env"].env, **cfgs["env"].env_options())
    try:
        return env_spec(env), reward_fn(env), env
    except Exception:
        env.close()
        raise


def _replay_service(cfgs: dict, spec, rfn, run_dir: Path):
    """The replay service, restored from RUN_DIR/replay/buffer.snapshot when snapshots are on and one exists, with
    its snapshotter (None when snapshots are off)."""
    from common.envs.bounds import env_bounds
    from common.runfiles import replay_snapshot_path
    from replay_server.service import ReplayService
    from replay_server.snapshot import Snapshotter, snapshot_enabled

    rc = cfgs["replay"]
    actor = cfgs.get("actor")  # the run's actors' bound on what they hold (standalone `coop replay`: the default)
    service = ReplayService(spec, rc, rfn, seed=cfgs["run"].seed,
                            max_held_episodes=None if actor is None else actor.max_held_episodes,
                            bounds=env_bounds(cfgs["env"].env))
    if not snapshot_enabled(rc.snapshot, cfgs["run"].total_env_steps, rc.snapshot_min_env_steps):
        return service, None
    snap = Snapshotter(service, replay_snapshot_path(run_dir), rc.snapshot_every_s, log=LOG.info)
    snap.restore()
    return service, snap.start()


def _run_dir(cfgs: dict, run_id: str) -> Path:
    return Path(cfgs["run"].run_dir or os.path.join("runs", run_id))


def run_replay(cfgs: dict, run_id: str, stop: threading.Event) -> None:
    """The replay server over Zenoh, until a Control 'stop' or `stop`; with snapshots on, a last snapshot at exit."""
    from replay_server.server import ReplayServer

    refuse_open_listeners(cfgs["zenoh"], "the replay server", cfgs["run"].open_run)
    spec, rfn, env = _spec_and_reward(cfgs)
    service, snap = _replay_service(cfgs, spec, rfn, _run_dir(cfgs, run_id))
    try:
        with open_session(cfgs["zenoh"]) as session:
            ensure_sole(session, run_id, "replay")
            server = ReplayServer(session, run_id, service, cfgs["replay"].stats_every_s)
            try:
                where = f", snapshots every {snap.every_s:g} s to {snap.path}" if snap else ", no snapshots"
                LOG.info(f"[replay] run_id={run_id} serving (capacity {service.buffer.max_episodes * spec.horizon} "
                     f"transitions{where})")
                server.run(external_stop=stop)
            finally:
                server.close()
    finally:
        if snap is not None:
            snap.close(final=True)
        env.close()


def write_run_config(cfgs: dict, run_dir: Path, run_id: str) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    cfgs["run"].run_id = run_id
    cfgs["run"].run_dir = str(run_dir)
    (run_dir / "config.toml").write_text(to_toml(cfgs))


def run_learner(cfgs: dict, run_id: str, run_dir: Path, stop: threading.Event, with_replay: bool = False) -> None:
    """The learner; with `with_replay`, the replay server lives in the same process and feeds it directly. It holds
    the run directory's lock (`common.run_lock`) for its life, unless its `coop train` holds it."""
    from common.run_lock import run_lock_unless_held

    if with_replay:
        refuse_open_listeners(cfgs["zenoh"], "the replay server", cfgs["run"].open_run)
    with run_lock_unless_held(run_dir, "coop learner"):
        _run_learner(cfgs, run_id, run_dir, stop, with_replay)


def _run_learner(cfgs: dict, run_id: str, run_dir: Path, stop: threading.Event, with_replay: bool) -> None:
    worker = spec = None
    if cfgs["run"].eval_process and not with_replay:
        # First thing, before torch's import: the evaluation child builds its environment meanwhile, on another core,
        # and reports the EnvSpec, so the learner builds no environment on its start-up path (learner/eval_worker.py).
        from learner.eval_worker import start_eval_worker

        worker = start_eval_worker(cfgs["env"].env, cfgs["env"].env_options(), cfgs["run"].eval_episodes, LOG.info)
    from learner.batch_source import InProcessBatchSource, ZenohBatchSource
    from learner.eval_worker import EvalWorkerError
    from learner.learner import Learner

    if worker is not None:
        try:
            spec = worker.spec()
        except EvalWorkerError as e:
            LOG.info(f"[learner] {e}: evaluating in a thread")
            worker.close(timeout=5.0)
            worker = None
    if spec is None:
        spec, rfn, env = _spec_and_reward(cfgs)
        env.close()
    run_dir.mkdir(parents=True, exist_ok=True)
    if not (run_dir / "config.toml").exists():
        write_run_config(cfgs, run_dir, run_id)
    lc = cfgs["learner"]
    with open_session(cfgs["zenoh"]) as session:
        for role in ("replay", "learner") if with_replay else ("learner",):
            ensure_sole(session, run_id, role)
        server = snap = None
        if with_replay:
            from replay_server.server import ReplayServer

            service, snap = _replay_service(cfgs, spec, rfn, run_dir)
            server = ReplayServer(session, run_id, service, cfgs["replay"].stats_every_s)
            source = InProcessBatchSource(service, lc.batch_size, **lc.request_extras())
            stats_thread = threading.Thread(target=server.run, kwargs={"external_stop": stop}, daemon=True)
            stats_thread.start()
            status_fn = service.status
        else:
            source = ZenohBatchSource(
                session, run_id, lc.batch_size, cfgs["replay"].batches_per_reply, lc.prefetch, spec=spec,
                max_abs_value=cfgs["replay"].max_abs_value, **lc.request_extras(),
            )
            status_fn = None
        try:
            learner = Learner(cfgs, spec, source, session, run_id, run_dir, stop, replay_status_fn=status_fn,
                              eval_worker=worker)
        except BaseException:
            source.close()
            if worker is not None:
                worker.close(timeout=5.0)
            raise
        try:
            launched = cfgs["run"].launch_time
            ready = f" ready_s={time.time() - launched:.2f}" if launched > 0 else ""  # start-up, from the launch
            LOG.info(f"[learner] run_id={run_id} device={learner.device} precision={learner.precision} run_dir={run_dir} "
                 f"incarnation={learner.incarnation}{ready}")
            learner.run()
        finally:
            source.close()
            learner.close()
            if server is not None:
                server.close()
            if snap is not None:
                snap.close(final=True)


def run_actor(cfgs: dict, run_id: str, stop: threading.Event) -> None:
    from actors.actor import ActorProcess

    with open_session(cfgs["zenoh"]) as session:
        actor = ActorProcess(cfgs, session, run_id, stop)
        try:
            actor.run()
        finally:
            actor.publish_stats()
            actor.close()


def run_router(cfgs: dict, stop: threading.Event, open_run: bool = False) -> None:
    """A Zenoh router; refuses to listen beyond loopback without authentication unless `open_run`."""
    z = cfgs["zenoh"]
    z.mode = "router"
    if not z.listen and not z.zenoh_config:  # a configuration file says where to listen
        z.listen = ["tcp/0.0.0.0:7447"]
    refuse_open_listeners(z, "coop router", open_run)
    with open_session(z):
        LOG.info(f"[router] listening on {', '.join(z.listen) or 'the endpoints of ' + z.zenoh_config}")
        while not stop.wait(0.5):
            pass
