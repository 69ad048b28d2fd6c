"""DDPG updates per CPU-second of the learner as configured against the plain float32 update, FetchPush-sized 3x256
networks, batch 256 and 512, with the optimiser state of a long run.

As configured: LearnerConfig's default precision (fp32), subnormals flushed to zero (`learner.learner.flush_denormals`)
and glibc keeping freed memory (`common.threads.keep_freed_heap`). Baseline: float32 with neither, as the learner ran
before. A third side adds `--precision bf16` (bfloat16 hidden layers: AMX matmuls), which is faster still; whether it
learns as well is not settled (docs/performance.md), so it is opt-in. A fourth, `--parallel-update` (the actor's and
the critic's steps in two threads), is compared by wall-clock rate with the configured side (`parallel_update_wall_ratio`):
its CPU time counts both threads, and what it gains depends on a second core being free. A fifth adds
`--policy-delay 2` to it (TD3's delayed policy updates: the actor stepped at every second update), compared by
wall-clock rate with the parallel update (`policy_delay_wall_ratio`).

A long run's optimiser state is not a fresh one: in FetchPush checkpoints a third to a half of the hidden ReLU units are
dead (zero gradient for every input), and Adam's moments of their weights decay to the smallest subnormal floats and
stay there (44% of all moments of runs/push-b512 at 121k updates, docs/performance.md), where x86 arithmetic without
flush-to-zero is 10-100x slower. Each side reproduces that state: DEAD_SHARE of the units of hidden layers 2..L get a
bias of -1e4 (dead for every input) and the moments of the weights with an exactly zero gradient are set to the floor
5.6e-45 they reach in a run; the share of subnormal moments is reported.

Each side lives in its own child process (the allocator and flush settings are per process / thread and are not
undone), started once with one torch thread; the parent asks them in turn for a timed window of `DDPG.update` calls on
a fixed batch, so the slow drift of a shared machine hits every side alike; medians of the windows. Each window also
counts the minor page faults per update.
"""

from __future__ import annotations

import multiprocessing as mp
import time

from benchmarks._common import load_note, median, ratio, say

NAME = "learner_update"
DESCRIPTION = "DDPG updates per CPU-second with a long run's optimiser state: the learner as configured vs plain fp32"

OBS_DIM, GOAL_DIM, ACT_DIM = 25, 3, 4  # FetchPush-v4
SIDES = {  # name: (precision, keep_freed_heap + flush_denormals, parallel_update, policy_delay)
    "configured": (None, True, False, 1),  # LearnerConfig's default precision
    "bf16 + flush + heap": ("bf16", True, False, 1),
    "plain fp32": ("fp32", False, False, 1),
    "parallel update": (None, True, True, 1),  # --parallel-update: two threads; compare its wall-clock rate
    "parallel + policy delay 2": (None, True, True, 2),  # and --policy-delay 2 (screened on FetchPush; not adopted)
}
DEAD_SHARE = 0.4
SUBNORMAL_FLOOR = 5.605193857299268e-45  # where a run's stuck Adam moments sit (4 x the smallest subnormal)


def age_like_a_long_run(agent, batch: tuple, dead_share: float = DEAD_SHARE, seed: int = 0) -> float:
    """Give `agent` the optimiser state of a long run (see the module docstring); returns the subnormal share of
    Adam's moments afterwards."""
    import torch
    from torch import nn

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for net in (agent.actor, agent.critic):
            linears = [m for m in net.net if isinstance(m, nn.Linear)]
            for lin in linears[1:-1]:
                dead = torch.randperm(lin.out_features, generator=g)[: int(dead_share * lin.out_features)]
                lin.bias[dead] = -1e4
        agent.actor_target.load_state_dict(agent.actor.state_dict())
        agent.critic_target.load_state_dict(agent.critic.state_dict())
    agent.update(*batch)  # every parameter has a gradient and Adam state now
    tiny = torch.finfo(torch.float32).tiny
    sub = total = 0
    for opt in (agent.actor_opt, agent.critic_opt):
        for p, st in opt.state.items():
            stuck = p.grad == 0
            for name in ("exp_avg", "exp_avg_sq"):
                st[name][stuck] = SUBNORMAL_FLOOR
                m = st[name].abs()
                sub += int(((m > 0) & (m < tiny)).sum())
                total += m.numel()
    return sub / total


def _child(conn, precision: str | None, tuned: bool, parallel: bool = False, policy_delay: int = 1) -> None:
    import resource

    import torch

    from common.config import LearnerConfig
    from common.threads import keep_freed_heap
    from learner.ddpg import DDPG
    from learner.learner import flush_denormals

    torch.set_num_threads(1)
    precision = precision or LearnerConfig().precision
    if tuned:
        keep_freed_heap()
        flush_denormals()
    agents: dict[int, DDPG] = {}
    subnormal: dict[int, float] = {}
    while True:
        msg = conn.recv()
        if msg is None:
            break
        batch, seconds = msg
        if batch not in agents:
            torch.manual_seed(0)
            agents[batch] = DDPG(
                OBS_DIM, GOAL_DIM, ACT_DIM, 1.0, LearnerConfig(batch_size=batch, precision=precision, parallel_update=parallel,
                                                             policy_delay=policy_delay),
                torch.device("cpu"),
            )
        agent = agents[batch]
        g = torch.Generator().manual_seed(batch)
        og, nog = torch.randn(batch, OBS_DIM + GOAL_DIM, generator=g), torch.randn(batch, OBS_DIM + GOAL_DIM, generator=g)
        a, r = torch.rand(batch, ACT_DIM, generator=g) * 2 - 1, -torch.randint(0, 2, (batch,), generator=g).float()
        if batch not in subnormal:
            subnormal[batch] = age_like_a_long_run(agent, (og, a, r, nog))
        for _ in range(5):
            agent.update(og, a, r, nog)
        n = 0
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t0, c0 = time.monotonic(), time.process_time()
        while time.monotonic() - t0 < seconds:
            agent.update(og, a, r, nog)
            n += 1
        cpu, wall = time.process_time() - c0, time.monotonic() - t0
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
        dtype = "bf16" if agent.compute_dtype is torch.bfloat16 else "fp32"
        conn.send((n / cpu, n / wall, faults / n, dtype, subnormal[batch]))


def run(quick: bool = False) -> dict:
    say(NAME, load_note())
    rounds, seconds = (2, 2.0) if quick else (4, 4.0)
    batches = (512,) if quick else (256, 512)
    ctx = mp.get_context("spawn")
    procs, conns = {}, {}
    try:
        for name, (precision, heap, parallel, delay) in SIDES.items():
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_child, args=(child, precision, heap, parallel, delay), name=f"learner-update-{name}",
                            daemon=True)
            p.start()
            procs[name], conns[name] = p, parent
        results: dict[int, dict] = {}
        for batch in batches:
            cpu: dict[str, list[float]] = {n: [] for n in SIDES}
            wall: dict[str, list[float]] = {n: [] for n in SIDES}
            faults: dict[str, list[float]] = {n: [] for n in SIDES}
            dtypes: dict[str, str] = {}
            subnormal: dict[str, float] = {}
            for r in range(rounds):
                for name in SIDES:
                    conns[name].send((batch, seconds))
                    if not conns[name].poll(seconds + 120.0):
                        raise TimeoutError(f"{NAME}: child {name!r} gave no result")
                    c, w, f, dtypes[name], subnormal[name] = conns[name].recv()
                    cpu[name].append(c)
                    wall[name].append(w)
                    faults[name].append(f)
                say(
                    NAME,
                    f"batch {batch} round {r + 1}/{rounds}: updates per CPU-second "
                    + ", ".join(f"{n} ({dtypes[n]}) {cpu[n][-1]:.1f}" for n in SIDES),
                )
            res = {n: median(cpu[n]) for n in SIDES}
            results[batch] = {
                "cpu": res,
                "wall": {n: median(wall[n]) for n in SIDES},
                "faults_per_update": {n: median(faults[n]) for n in SIDES},
                "dtype": dtypes["configured"],
                "subnormal_share": subnormal["plain fp32"],
            }
            say(
                NAME,
                f"batch {batch}: configured ({dtypes['configured']}) {res['configured']:.1f} vs plain fp32 "
                f"{res['plain fp32']:.1f} updates per CPU-second -> ratio {ratio(res['configured'], res['plain fp32']):.2f} "
                f"(bf16 + flush + heap {res['bf16 + flush + heap']:.1f}; --parallel-update "
                f"{results[batch]['wall']['parallel update']:.1f} updates per wall-second against "
                f"{results[batch]['wall']['configured']:.1f} -> ratio "
                f"{ratio(results[batch]['wall']['parallel update'], results[batch]['wall']['configured']):.2f}; "
                f"with --policy-delay 2 {results[batch]['wall']['parallel + policy delay 2']:.1f} per wall-second -> "
                f"ratio {ratio(results[batch]['wall']['parallel + policy delay 2'], results[batch]['wall']['parallel update']):.2f} "
                "to the parallel update; "
                "subnormal Adam moments "
                f"{results[batch]['subnormal_share']:.0%}; page faults per update "
                + ", ".join(f"{n} {results[batch]['faults_per_update'][n]:.0f}" for n in SIDES)
                + ")",
            )
    finally:
        for conn in conns.values():
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for p in procs.values():
            p.join(timeout=10.0)
            if p.is_alive():
                p.kill()
    head = results[512]
    out = {
        "value": head["cpu"]["configured"],
        "baseline": head["cpu"]["plain fp32"],
        "unit": "DDPG updates of batch 512 per CPU-second (3x256, FetchPush sizes, one torch thread)",
        "configured_precision": head["dtype"],
        "bf16": head["cpu"]["bf16 + flush + heap"],
        "bf16_ratio": ratio(head["cpu"]["bf16 + flush + heap"], head["cpu"]["plain fp32"]),
        "subnormal_share": head["subnormal_share"],
        "wall_ratio": ratio(head["wall"]["configured"], head["wall"]["plain fp32"]),
        "parallel_update_wall": head["wall"]["parallel update"],
        "parallel_update_wall_ratio": ratio(head["wall"]["parallel update"], head["wall"]["configured"]),
        "policy_delay_wall": head["wall"]["parallel + policy delay 2"],
        "policy_delay_wall_ratio": ratio(head["wall"]["parallel + policy delay 2"], head["wall"]["parallel update"]),
        "faults_per_update": head["faults_per_update"],
        "load": load_note(),
    }
    if 256 in results:
        b = results[256]["cpu"]
        out.update(batch256_value=b["configured"], batch256_baseline=b["plain fp32"],
                   batch256_ratio=ratio(b["configured"], b["plain fp32"]))
    return out
