"""Env steps/s of a real actor against raw stepping of the same environments.

Value: `actors.actor.ActorProcess.run` (numpy policy from broadcast weights, exploration noise, one `Episodes` message
per round of `envs_per_actor` episodes, streamed over real Zenoh on loopback) in this process, with a real replay
server (`ReplayServer` + `ReplayService`, rate limiter off) in a child process that also broadcasts default-size
`Weights` at the learner's usual rate (5/s), so the actor decodes and swaps policies as it does in training.
Baseline: the same number of the same environments stepped in lockstep with uniform random actions, same process.
Both are timed over whole rounds (reset + T steps), in alternating windows, and the medians are compared.

The value and baseline are env steps per CPU-second of this process (all its threads, Zenoh's included): what each
would reach on one dedicated core. On a shared, oversubscribed machine wall-clock rates measure the scheduler's share
more than the code (with autogroup scheduling the actor, whose replay child keeps a second core busy in the same
group, was measured at 2-3x the raw loop's wall-clock rate); the wall-clock rates are reported beside them.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from benchmarks._common import (
    FETCH_PUSH,
    FETCH_REACH,
    Children,
    bench_run_id,
    connect_cfg,
    default_cfgs,
    listen_cfg,
    load_note,
    loopback_endpoint,
    median,
    ratio,
    replay_server_child,
    say,
    wait_for,
)

NAME = "actor_overhead"
ROBOSUITE_LIFT = "robosuite:Lift"
DESCRIPTION = "env steps/s of a real actor streaming to a replay server over Zenoh vs raw env stepping (random actions)"
WEIGHTS_HZ = 5.0


def raw_steps_per_s(envs: list, seconds: float, rng: np.random.Generator) -> tuple[float, float]:
    """(env steps per wall second, per CPU second of this process) over whole rounds of reset + T lockstep steps with
    random actions, for at least `seconds`."""
    act_dim = envs[0].action_space.shape[0]
    high = float(np.max(envs[0].action_space.high))
    horizon = envs[0].spec.max_episode_steps
    steps = 0
    t0, c0 = time.monotonic(), time.process_time()
    while time.monotonic() - t0 < seconds:
        for env in envs:
            env.reset()
        for _ in range(horizon):
            a = rng.uniform(-high, high, size=(len(envs), act_dim)).astype(np.float32)
            for i, env in enumerate(envs):
                env.step(a[i])
        steps += horizon * len(envs)
    return steps / (time.monotonic() - t0), steps / (time.process_time() - c0)


def actor_steps_per_s(cfgs: dict, session, run_id: str, seconds: float) -> tuple[float, float, float]:
    """(env steps per wall second, per CPU second of this process -- Zenoh threads included --, in-loop stepping
    steps/s) of a fresh ActorProcess running in a thread, over whole rounds."""
    from actors.actor import ActorProcess

    stop = threading.Event()
    actor = ActorProcess(cfgs, session, run_id, stop)
    thread = threading.Thread(target=actor.run, name="bench-actor", daemon=True)
    thread.start()
    try:
        wait_for(lambda: actor.weights.latest is not None, 30.0, "weights from the replay child")
        # Two rounds of warm-up, so the policy (not the random start-up actions) is acting.
        wait_for(lambda: actor.env_steps >= 2 * actor.spec.horizon * len(actor.envs), 60.0, "the actor's first rounds")
        start_steps = actor.env_steps
        wait_for(lambda: actor.env_steps > start_steps, 30.0, "a round boundary", interval=0.002)
        t_a, c_a, s_a, st_a = time.monotonic(), time.process_time(), actor.env_steps, actor._step_time
        t_b, c_b, s_b, st_b = t_a, c_a, s_a, st_a
        while time.monotonic() - t_a < seconds or s_b == s_a:
            s = actor.env_steps
            if s != s_b:
                t_b, c_b, s_b, st_b = time.monotonic(), time.process_time(), s, actor._step_time
            time.sleep(0.005)
        n = s_b - s_a
        return n / (t_b - t_a), n / (c_b - c_a), n / max(1e-9, st_b - st_a)
    finally:
        stop.set()
        thread.join(timeout=30.0)
        actor.close()


def measure(env_id: str, rounds: int, seconds: float, children: Children, session, endpoint: str) -> dict:
    """Alternating windows of raw stepping and of a real actor, with a replay child connected to `endpoint`."""
    from common.envs import make_env
    from common.messages import Stats, key_stats

    run_id = bench_run_id(NAME) + "-" + env_id.split("-")[0]
    ready = children.event()
    children.start(
        replay_server_child, connect_cfg(endpoint), run_id, env_id, 0, 0, WEIGHTS_HZ, ready, name=f"replay-{env_id}"
    )
    wait_for(ready.is_set, 120.0, "the replay child")
    received = {"env_steps": 0}

    def on_stats(sample) -> None:
        received["env_steps"] = int(Stats.decode(sample.payload.to_bytes()).values.get("env_steps", 0))

    sub = session.declare_subscriber(key_stats(run_id, "replay"), on_stats)
    cfgs = default_cfgs(env_id)
    envs = [make_env(env_id) for _ in range(cfgs["actor"].envs_per_actor)]
    rng = np.random.default_rng(0)
    raw_steps_per_s(envs, 0.5, rng)  # warm-up
    wall_base, wall_value, cpu_base, cpu_value, in_loop = [], [], [], [], []
    try:
        for r in range(rounds):
            wb, cb = raw_steps_per_s(envs, seconds, rng)
            wv, cv, il = actor_steps_per_s(cfgs, session, run_id, seconds)
            for lst, x in ((wall_base, wb), (cpu_base, cb), (wall_value, wv), (cpu_value, cv), (in_loop, il)):
                lst.append(x)
            say(
                NAME,
                f"{env_id} round {r + 1}/{rounds}: per CPU-second raw {cb:.0f}, actor {cv:.0f} steps "
                f"(ratio {cv / cb:.3f}); per wall second raw {wb:.0f}, actor {wv:.0f} (in-loop {il:.0f})",
            )
        wait_for(lambda: received["env_steps"] > 0, 5.0, "the replay server's stats")
    finally:
        sub.undeclare()
        for env in envs:
            env.close()
    out = {
        "value": median(cpu_value),
        "baseline": median(cpu_base),
        "wall_value": median(wall_value),
        "wall_baseline": median(wall_base),
        "in_loop": median(in_loop),
        "replay_env_steps": received["env_steps"],
    }
    out["ratio"] = ratio(out["value"], out["baseline"])
    out["wall_ratio"] = ratio(out["wall_value"], out["wall_baseline"])
    say(
        NAME,
        f"{env_id}: actor {out['value']:.0f} vs raw {out['baseline']:.0f} env steps per CPU-second -> ratio "
        f"{out['ratio']:.3f}; wall clock {out['wall_value']:.0f} vs {out['wall_baseline']:.0f} -> "
        f"{out['wall_ratio']:.3f} (replay server received {received['env_steps']} steps)",
    )
    return out


def run(quick: bool = False) -> dict:
    from common.transport import open_session

    say(NAME, load_note())
    envs = [FETCH_REACH] if quick else [FETCH_REACH, FETCH_PUSH, ROBOSUITE_LIFT]
    rounds, seconds = (2, 4.0) if quick else (5, 6.0)  # rounds vary by +-5% on a shared VM: medians of 5
    results = {}
    endpoint = loopback_endpoint()
    with open_session(listen_cfg(endpoint)) as session:
        for env_id in envs:
            with Children() as children:  # one replay child per environment: each serves one spec
                results[env_id] = measure(env_id, rounds, seconds, children, session, endpoint)
    head = results[FETCH_REACH]
    out = {
        "value": head["value"],
        "baseline": head["baseline"],
        "ratio": head["ratio"],
        "unit": "env steps per CPU-second (steps/s on one dedicated core)",
        "wall_value": head["wall_value"],
        "wall_baseline": head["wall_baseline"],
        "wall_ratio": head["wall_ratio"],
        "env": FETCH_REACH,
        "envs_per_actor": 2,
        "target_ratio": 0.90,
        "load": load_note(),
    }
    if ROBOSUITE_LIFT in results:
        lift = results[ROBOSUITE_LIFT]
        out.update(lift_value=lift["value"], lift_baseline=lift["baseline"], lift_ratio=lift["ratio"],
                   lift_wall_ratio=lift["wall_ratio"], lift_target_ratio=0.95)
    if FETCH_PUSH in results:
        push = results[FETCH_PUSH]
        out.update(
            push_value=push["value"],
            push_baseline=push["baseline"],
            push_ratio=push["ratio"],
            push_wall_ratio=push["wall_ratio"],
        )
    return out
