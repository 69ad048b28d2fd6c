"""Wall-clock time and env steps until evaluation success reaches a threshold.

Value: `coop train --env FetchReach-v4` with the defaults (one actor, 4 environments; eval every 500 env steps, 20
episodes): seconds from the launch
to the first metrics row with eval_success >= 0.95: its wall_time_s, which counts from the launch and is stamped
when the evaluated policy snapshot was taken.
Baseline: the single-process classic loop (`benchmarks._common.classic_loop`, as in end_to_end) on FetchReach with the
same evaluation schedule, stopped at its first evaluation >= 0.95; its acting + learning time (the evaluations, which
the distributed learner runs in a background thread, are left out, which favours the baseline).
Full mode adds FetchPush-v4 with the recipe in deploy/fetch_push.toml (2 actors, batch 512) to 0.5 and 0.9 (eval every
10k steps, 20 episodes; about 40 min on an idle 2-core machine, far longer on a busy one; see docs/results.md). With
COOP_BENCH_PUSH_RUN_DIR=DIR the FetchPush numbers are read from an existing run's DIR/metrics.csv instead.
"""

from __future__ import annotations

import os
from pathlib import Path

from benchmarks._common import (
    FETCH_PUSH,
    FETCH_REACH,
    classic_loop,
    load_note,
    ratio,
    run_coop_train,
    say,
    time_to_threshold,
)

NAME = "time_to_success"
DESCRIPTION = (
    "wall time / env steps to FetchReach 95% (coop train, defaults) vs the single-process loop; FetchPush 50/90%"
)
REACH_THRESHOLD = 0.95
REACH_BUDGET = 5000
REACH_EVAL_EVERY = 500
PUSH_RECIPE = Path(__file__).resolve().parents[1] / "deploy" / "fetch_push.toml"
PUSH_BUDGET = 800_000
PUSH_EVAL_EVERY = 10_000
EVAL_EPISODES = 20


def reach_distributed() -> dict:
    flags = [
        "--env",
        FETCH_REACH,
        "--total-env-steps",
        str(REACH_BUDGET),
        "--eval-every",
        str(REACH_EVAL_EVERY),
        "--eval-episodes",
        str(EVAL_EPISODES),
        "--log-every-s",
        "5",
    ]
    tr = run_coop_train(flags, 900.0, NAME)
    if tr.rc != 0 or not tr.rows:
        raise RuntimeError(f"coop train on {FETCH_REACH} failed (exit {tr.rc})")
    wall, steps = time_to_threshold(tr.rows, REACH_THRESHOLD)
    offset = 0.0  # metrics.csv's wall_time_s counts from the launch (RunConfig.launch_time)
    evals = [
        (int(r["env_steps"]), round(r["wall_time_s"], 1), r["eval_success"])
        for r in tr.rows
        if r.get("eval_success") is not None
    ]
    say(NAME, f"coop train (defaults), {FETCH_REACH}: evaluations (env_steps, wall_s, success) {evals}")
    say(
        NAME,
        f"coop train (defaults), {FETCH_REACH}: {REACH_THRESHOLD:.0%} at {offset + wall:.1f} s from the launch "
        f"(the learner printed its first line {tr.learner_start_s:.1f} s in), {steps:.0f} env steps; "
        f"the whole {REACH_BUDGET}-step run took {tr.wall_s:.1f} s",
    )
    return {
        "wall_s": offset + wall,
        "learner_clock_s": wall,
        "learner_start_s": offset,
        "env_steps": steps,
        "launcher_wall_s": tr.wall_s,
        "final_success": tr.final.get("eval_success"),
    }


def reach_classic() -> dict:
    res = classic_loop(
        FETCH_REACH,
        REACH_BUDGET,
        NAME,
        eval_every=REACH_EVAL_EVERY,
        eval_episodes=EVAL_EPISODES,
        stop_at_success=REACH_THRESHOLD,
    )
    hit = [(steps, t) for steps, t, s in res.evals if s >= REACH_THRESHOLD - 1e-9]
    steps, wall = hit[0] if hit else (float("nan"), float("nan"))
    say(
        NAME,
        f"single-process loop, {FETCH_REACH}: {REACH_THRESHOLD:.0%} at {wall:.1f} s of acting + learning, "
        f"{steps} env steps ({res.eval_s:.1f} s of evaluation besides)",
    )
    return {"wall_s": wall, "env_steps": steps, "eval_s": res.eval_s}


def push(rows_from: str | None) -> dict:
    if rows_from:
        from learner.metrics import read_metrics

        rows = read_metrics(Path(rows_from) / "metrics.csv")
        offset = 0.0  # not known for a run this process did not launch: learner clock only
        say(
            NAME,
            f"{FETCH_PUSH}: reading {rows_from}/metrics.csv ({len(rows)} rows) instead of training "
            f"(times on the learner's clock)",
        )
    else:
        flags = [  # the documented recipe, with this benchmark's budget and evaluation schedule
            "--config",
            str(PUSH_RECIPE),
            "--env",
            FETCH_PUSH,
            "--total-env-steps",
            str(PUSH_BUDGET),
            "--eval-every",
            str(PUSH_EVAL_EVERY),
            "--eval-episodes",
            str(EVAL_EPISODES),
            "--log-every-s",
            "30",
        ]
        tr = run_coop_train(flags, 4 * 3600.0, NAME)
        rows = tr.rows
        offset = 0.0  # wall_time_s counts from the launch
    out = {}
    for thr in (0.5, 0.9):
        wall, steps = time_to_threshold(rows, thr)
        wall += offset
        out[f"push_{int(thr * 100)}_wall_s"] = wall
        out[f"push_{int(thr * 100)}_env_steps"] = steps
        say(NAME, f"{FETCH_PUSH}, 2 actors: {thr:.0%} at {wall / 60:.1f} min, {steps:.0f} env steps")
    return out


def run(quick: bool = False) -> dict:
    say(NAME, load_note())
    dist = reach_distributed()
    base = reach_classic()
    out = {
        "value": dist["wall_s"],
        "baseline": base["wall_s"],
        "ratio": ratio(dist["wall_s"], base["wall_s"]),
        "unit": f"s to {FETCH_REACH} eval success >= {REACH_THRESHOLD}",
        "env_steps": dist["env_steps"],
        "baseline_env_steps": base["env_steps"],
        "baseline_eval_s": base["eval_s"],
        "learner_clock_s": dist["learner_clock_s"],
        "learner_start_s": dist["learner_start_s"],
        "launcher_wall_s": dist["launcher_wall_s"],
        "eval_every": REACH_EVAL_EVERY,
        "eval_episodes": EVAL_EPISODES,
        "load": load_note(),
    }
    if not quick:
        out.update(push(os.environ.get("COOP_BENCH_PUSH_RUN_DIR")))
    return out
