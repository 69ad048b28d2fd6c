"""Env steps/s and updates/s of `coop train` on FetchReach with 1 and 2 actors, against the single-process loop.

Value: `coop train --env FetchReach-v4 --actors 1` (separate replay, learner and actor processes over Zenoh on
loopback, default samples_per_insert = 100, so about 0.39 updates of batch 256 per env step), its training-phase
speed read from metrics.csv: env steps and updates between the first and last periodic rows over the learner's
wall_time_s, once the actors' lead allowed by the rate limiter's tolerance is used up (so at the configured
ratio: `benchmarks._common.steady_rates`). No periodic evaluation (--eval-every = the budget), so only the final one runs, after the phase timed.
The launcher's wall time, start-up and final evaluation included, is reported beside it. Full mode adds 2 actors.
Baseline: `benchmarks._common.classic_loop`, the classic DDPG+HER loop in one process with the same code (collect 2
episodes, insert, train at the same samples-per-insert ratio, repeat), its acting + learning time.
"""

from __future__ import annotations

from benchmarks._common import (
    FETCH_REACH,
    classic_loop,
    default_cfgs,
    load_note,
    ratio,
    run_coop_train,
    say,
    steady_rates,
)

NAME = "end_to_end"
DESCRIPTION = "env steps/s of coop train (FetchReach, 1 and 2 actors) vs the single-process act/learn loop, same ratio"


def distributed(actors: int, steps: int, timeout_s: float) -> dict:
    flags = [
        "--env",
        FETCH_REACH,
        "--actors",
        str(actors),
        "--total-env-steps",
        str(steps),
        "--eval-every",
        str(steps),
        "--eval-episodes",
        "5",
        "--log-every-s",
        "2",
    ]
    tr = run_coop_train(flags, timeout_s, NAME)
    if tr.rc != 0 or not tr.rows:
        raise RuntimeError(f"coop train --actors {actors} failed (exit {tr.rc})")
    cfgs = default_cfgs(FETCH_REACH)
    env_rate, upd_rate, covered = steady_rates(tr.rows, cfgs["replay"], cfgs["learner"].batch_size)
    final = tr.final
    out = {
        "env_steps_per_s": env_rate,
        "updates_per_s": upd_rate,
        "covered_s": covered,
        "launcher_wall_s": tr.wall_s,
        "env_steps": final.get("env_steps"),
        "updates": final.get("updates"),
        "launcher_env_steps_per_s": (final.get("env_steps") or 0) / tr.wall_s,
        "steady_updates_per_env_step": ratio(upd_rate, env_rate),
    }
    say(
        NAME,
        f"coop train, {actors} actor(s): {env_rate:.1f} env steps/s, {upd_rate:.1f} updates/s over {covered:.1f} s "
        f"of training ({out['env_steps']:.0f} steps, {out['updates']:.0f} updates; launcher wall "
        f"{tr.wall_s:.1f} s, {out['launcher_env_steps_per_s']:.1f} env steps/s start to exit)",
    )
    return out


def run(quick: bool = False) -> dict:
    say(NAME, load_note())
    # The classic loop runs at its steady ratio from the start; the distributed run needs room past its initial burst.
    classic_steps, steps = (1000, 2000) if quick else (3000, 4000)
    timeout_s = 300.0 if quick else 600.0
    classic = classic_loop(FETCH_REACH, classic_steps, NAME)
    say(
        NAME,
        f"single-process loop: {classic.env_steps_per_s:.1f} env steps/s, {classic.updates_per_s:.1f} updates/s "
        f"({classic.env_steps} steps, {classic.updates} updates in {classic.train_s:.1f} s)",
    )
    runs = {1: distributed(1, steps, timeout_s)}
    if not quick:
        runs[2] = distributed(2, steps, timeout_s)
    one = runs[1]
    out = {
        "value": one["env_steps_per_s"],
        "baseline": classic.env_steps_per_s,
        "ratio": ratio(one["env_steps_per_s"], classic.env_steps_per_s),
        "unit": "env steps/s (FetchReach, 1 actor, samples_per_insert 100)",
        "updates_per_s": one["updates_per_s"],
        "baseline_updates_per_s": classic.updates_per_s,
        "updates_per_env_step": one["steady_updates_per_env_step"],
        "baseline_updates_per_env_step": classic.updates / max(1, classic.env_steps),
        "launcher_wall_s": one["launcher_wall_s"],
        "launcher_env_steps_per_s": one["launcher_env_steps_per_s"],
        "total_env_steps": steps,
        "load": load_note(),
    }
    if 2 in runs:
        two = runs[2]
        out.update(
            actors2_env_steps_per_s=two["env_steps_per_s"],
            actors2_updates_per_s=two["updates_per_s"],
            actors2_ratio=ratio(two["env_steps_per_s"], classic.env_steps_per_s),
            actors2_launcher_wall_s=two["launcher_wall_s"],
        )
    return out
