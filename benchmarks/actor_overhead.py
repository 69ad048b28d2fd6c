"""Env steps/s of a real actor against raw stepping of the same environments.

Value: an `actors.actor.ActorProcess` doing its own per-round work, `ActorProcess.step_round` as `run` calls it --
`collect()` (numpy policy from broadcast weights, exploration noise, M lockstepped episodes), `Episodes.encode()` and
the put on its Zenoh publisher, and its stats message once a second -- over real Zenoh on loopback to a real replay server
(`ReplayServer` + `ReplayService`, rate limiter off) in a child process, which also broadcasts default-size `Weights`
at the learner's usual rate (5/s), so the actor decodes and swaps policies as it does in training.
Baseline: the same number of the same environments stepped in lockstep with uniform random actions, same process.

The two alternate round by round (one round = reset + T lockstep steps of the M environments, 0.1 s on Fetch), so the
drift of a shared VM's speed, which moves whole-window measurements by +-10% here, hits both sides alike. Rates are
env steps per CPU-second of this process (what each side would reach on one dedicated core): each round's CPU time of
the stepping thread, and *all* CPU time of the process's other threads (Zenoh's rx / tx, the weights decode) is
charged to the actor, since raw stepping starts no threads. Wall-clock rates are reported beside them. The spread is
the range of the ratio over blocks of consecutive rounds.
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


def raw_round(envs: list, rng: np.random.Generator, horizon: int, high: float) -> int:
    """One round of raw stepping: reset, then `horizon` lockstep steps with uniform random actions; env steps done."""
    act_dim = envs[0].action_space.shape[0]
    for env in envs:
        env.reset()
    for _ in range(horizon):
        a = rng.uniform(-high, high, size=(len(envs), act_dim)).astype(np.float32)
        for i, env in enumerate(envs):
            env.step(a[i])
    return horizon * len(envs)


def measure(env_id: str, seconds: float, block: int, children: Children, session, endpoint: str) -> dict:
    """Raw rounds and actor rounds, alternating, until each side has run `seconds` of wall-clock time."""
    from actors.actor import ActorProcess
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
    horizon = envs[0].spec.max_episode_steps
    high = float(np.max(envs[0].action_space.high))
    rng = np.random.default_rng(0)
    actor = ActorProcess(cfgs, session, run_id, threading.Event())
    sides = {"raw": lambda: raw_round(envs, rng, horizon, high), "actor": actor.step_round}
    totals = {k: {"steps": 0, "cpu": 0.0, "wall": 0.0} for k in sides}
    blocks: list[dict] = []
    try:
        wait_for(lambda: actor.weights.latest is not None, 30.0, "weights from the replay child")
        wait_for(actor.delivery._replay_alive.is_set, 30.0, "the replay server's liveliness token")
        for _ in range(2):  # warm-up: the policy (not start-up random actions) acts, caches are warm
            for f in sides.values():
                f()
        cur = {k: {"steps": 0, "cpu": 0.0} for k in sides}
        pairs = 0
        c_start = time.process_time()
        while min(t["wall"] for t in totals.values()) < seconds:
            for name, f in sides.items():
                t0, c0 = time.monotonic(), time.thread_time()
                n = f()
                c, w = time.thread_time() - c0, time.monotonic() - t0
                for d in (totals[name], cur[name]):
                    d["steps"] += n
                    d["cpu"] += c
                totals[name]["wall"] += w
            pairs += 1
            if pairs % block == 0:
                blocks.append(cur)
                cur = {k: {"steps": 0, "cpu": 0.0} for k in sides}
        process_cpu = time.process_time() - c_start
        other_threads = max(0.0, process_cpu - totals["raw"]["cpu"] - totals["actor"]["cpu"])
        wait_for(lambda: received["env_steps"] > 0, 5.0, "the replay server's stats")
    finally:
        sub.undeclare()
        actor.close()
        for env in envs + actor.envs:
            env.close()
    raw, act = totals["raw"], totals["actor"]
    value = act["steps"] / (act["cpu"] + other_threads)
    baseline = raw["steps"] / raw["cpu"]
    block_ratios = [
        (b["actor"]["steps"] / b["actor"]["cpu"]) / (b["raw"]["steps"] / b["raw"]["cpu"]) for b in blocks if b["raw"]["cpu"] > 0
    ]
    out = {
        "value": value,
        "baseline": baseline,
        "ratio": ratio(value, baseline),
        "wall_value": act["steps"] / act["wall"],
        "wall_baseline": raw["steps"] / raw["wall"],
        "rounds": pairs,
        "other_threads_cpu_share": other_threads / (act["cpu"] + other_threads),
        "block_ratio_median": median(block_ratios) if block_ratios else float("nan"),
        "block_ratio_range": [min(block_ratios), max(block_ratios)] if block_ratios else [],
        "replay_env_steps": received["env_steps"],
        "envs_per_actor": len(envs),
    }
    out["wall_ratio"] = ratio(out["wall_value"], out["wall_baseline"])
    say(
        NAME,
        f"{env_id}: {pairs} rounds each; actor {value:.0f} vs raw {baseline:.0f} env steps per CPU-second -> ratio "
        f"{out['ratio']:.3f} (other threads {out['other_threads_cpu_share']:.1%} of the actor's CPU; blocks of {block} "
        f"rounds: median {out['block_ratio_median']:.3f}, range {min(block_ratios, default=float('nan')):.3f}-"
        f"{max(block_ratios, default=float('nan')):.3f}); wall clock {out['wall_value']:.0f} vs "
        f"{out['wall_baseline']:.0f} -> {out['wall_ratio']:.3f} (replay server received {received['env_steps']} steps)",
    )
    return out


def run(quick: bool = False) -> dict:
    from common.transport import open_session

    say(NAME, load_note())
    envs = [FETCH_REACH] if quick else [FETCH_REACH, FETCH_PUSH, ROBOSUITE_LIFT]
    seconds = 8.0 if quick else 30.0  # per side and environment
    results = {}
    endpoint = loopback_endpoint()
    with open_session(listen_cfg(endpoint)) as session:
        for env_id in envs:
            with Children() as children:  # one replay child per environment: each serves one spec
                block = 4 if env_id == ROBOSUITE_LIFT else 20  # rounds per block (Lift rounds are ~1 s, Fetch 0.1 s)
                results[env_id] = measure(env_id, seconds, block, children, session, endpoint)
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
        "rounds": head["rounds"],
        "block_ratio_range": head["block_ratio_range"],
        "other_threads_cpu_share": head["other_threads_cpu_share"],
        "envs_per_actor": head["envs_per_actor"],
        "target_ratio": 0.90,
        "load": load_note(),
    }
    if ROBOSUITE_LIFT in results:
        lift = results[ROBOSUITE_LIFT]
        out.update(lift_value=lift["value"], lift_baseline=lift["baseline"], lift_ratio=lift["ratio"],
                   lift_wall_ratio=lift["wall_ratio"], lift_target_ratio=0.95,
                   lift_block_ratio_range=lift["block_ratio_range"])
    if FETCH_PUSH in results:
        push = results[FETCH_PUSH]
        out.update(
            push_value=push["value"],
            push_baseline=push["baseline"],
            push_ratio=push["ratio"],
            push_wall_ratio=push["wall_ratio"],
            push_block_ratio_range=push["block_ratio_range"],
        )
    return out
