"""Wall-clock time and env steps until evaluation success reaches a threshold, over several seeds.

Value: `coop train --env FetchReach-v4 --seed S` with the defaults (one actor, 4 environments; eval every 500 env
steps, 20 episodes): seconds from starting the command to the first evaluation with success >= 0.95 (metrics.csv
stamps an evaluation with its snapshot's time; the interpreter's start before the launch time is added).
Baseline: the single-process classic loop (`benchmarks._common.classic_loop`, as in end_to_end) with the same seed and
evaluation schedule, run as its own command (`benchmarks/_classic_child.py`) and timed the same way: from starting
the command to the snapshot that first reached 0.95, its evaluations left out (they pause its training; the
distributed learner evaluates in a child process while it trains). Also reported: the ratio to the loop's acting +
learning time alone (its start-up left out too, as this benchmark measured it before), which favours the baseline.
Seeds 1, 2, 3 by default (`--seeds`), run alternately (distributed, classic, next seed); value and baseline are the
medians, so one seed's lucky or late take-off does not decide. FetchReach's 95% comes at 1,500-4,000 env steps
depending on the seed, far more than the distributed run's start-up changes, which is why one seed could not.
Full mode adds FetchPush-v4 with the recipe in deploy/fetch_push.toml (2 actors, batch 512) to 0.5 and 0.9 (eval every
10k steps, 20 episodes; about 10 min on an idle 2-core machine, far longer on a busy one; see docs/results.md). With
COOP_BENCH_PUSH_RUN_DIR=DIR the FetchPush numbers are read from an existing run's DIR/metrics.csv instead.

The FetchPush protocol, for choosing a recipe (FetchPush's take-off varies from seed to seed, so one run cannot):
    python -m benchmarks time_to_success --env FetchPush-v4 --seeds 1 2 3 [--config A.toml] [--baseline-config B.toml]
runs recipe A (default deploy/fetch_push.toml) once per seed, alternating with recipe B on the same seed when given,
and reports the median, min and max over seeds of minutes and env steps to 50% and 90% (value: A's median minutes to
90%; baseline: B's). A seed that never reaches a threshold within the budget is counted as not reached. Each seed's
run directory is kept (its path is printed). Runs made earlier, e.g. one seed per session:
    COOP_BENCH_PUSH_RUNS=DIR1:DIR2:DIR3 [COOP_BENCH_PUSH_BASELINE_RUNS=...] python -m benchmarks time_to_success \
        --env FetchPush-v4
summarises those directories' metrics.csv the same way instead of training (their seeds and recipes from their
config.toml; minutes from the run's launch, so without the ~2 s of interpreter start a fresh run counts). With
COOP_BENCH_PUSH_BASELINE_RUNS alone (and --config A), A is trained and compared with those finished baseline runs.
The budget is the recipe's own [run] total_env_steps where it sets one (a candidate may cut it), else 800k.
"""

from __future__ import annotations

import os
from pathlib import Path

from benchmarks._common import (
    FETCH_PUSH,
    FETCH_REACH,
    classic_loop_process,
    load_note,
    median,
    ratio,
    run_coop_train,
    say,
    time_to_threshold,
)

NAME = "time_to_success"
DESCRIPTION = (
    "wall time / env steps to FetchReach 95% (coop train, defaults) vs the single-process loop, median of 3 seeds; "
    "FetchPush 50/90%"
)
REACH_THRESHOLD = 0.95
REACH_BUDGET = 5000
REACH_EVAL_EVERY = 500
REACH_SEEDS = (1, 2, 3)
PUSH_RECIPE = Path(__file__).resolve().parents[1] / "deploy" / "fetch_push.toml"
PUSH_BUDGET = 800_000
PUSH_EVAL_EVERY = 10_000
EVAL_EPISODES = 20


def reach_distributed(seed: int) -> dict:
    flags = [
        "--env",
        FETCH_REACH,
        "--seed",
        str(seed),
        "--total-env-steps",
        str(REACH_BUDGET),
        "--eval-every",
        str(REACH_EVAL_EVERY),
        "--eval-episodes",
        str(EVAL_EPISODES),
        "--log-every-s",
        "5",
        "--stop-at-success",  # the single-process loop stops at its threshold too; the time to it is the same
        str(REACH_THRESHOLD),
    ]
    tr = run_coop_train(flags, 900.0, NAME)
    if tr.rc != 0 or not tr.rows:
        raise RuntimeError(f"coop train on {FETCH_REACH} failed (exit {tr.rc})")
    wall, steps = time_to_threshold(tr.rows, REACH_THRESHOLD)
    offset = tr.launch_offset_s if tr.launch_offset_s == tr.launch_offset_s else 0.0  # NaN: not known
    evals = [
        (int(r["env_steps"]), round(r["wall_time_s"], 1), r["eval_success"])
        for r in tr.rows
        if r.get("eval_success") is not None
    ]
    say(NAME, f"seed {seed}: coop train (defaults): evaluations (env_steps, wall_s from launch, success) {evals}")
    say(
        NAME,
        f"seed {seed}: coop train (defaults): {REACH_THRESHOLD:.0%} at {offset + wall:.1f} s from the command's start "
        f"({offset:.2f} s of it before the launch time; the learner's first line {tr.learner_start_s:.1f} s in), "
        f"{steps:.0f} env steps; the command took {tr.wall_s:.1f} s (it stops at {REACH_THRESHOLD:.0%}, --stop-at-success)",
    )
    return {"wall_s": offset + wall, "env_steps": steps, "launch_offset_s": offset, "learner_start_s": tr.learner_start_s,
            "launcher_wall_s": tr.wall_s, "final_success": tr.final.get("eval_success")}


def reach_classic(seed: int) -> dict:
    res = classic_loop_process(FETCH_REACH, REACH_BUDGET, NAME, seed, REACH_EVAL_EVERY, EVAL_EPISODES, REACH_THRESHOLD)
    hit = [(steps, t) for steps, t, ok in res["evals"] if ok >= REACH_THRESHOLD - 1e-9]
    steps, train = hit[0] if hit else (float("nan"), float("nan"))
    say(
        NAME,
        f"seed {seed}: single-process loop: {REACH_THRESHOLD:.0%} at {res['startup_s'] + train:.1f} s from the "
        f"command's start ({res['startup_s']:.2f} s start-up + {train:.1f} s of acting + learning), {steps} env "
        f"steps ({res['eval_s']:.1f} s of evaluation besides)",
    )
    return {"wall_s": res["startup_s"] + train, "train_s": train, "startup_s": res["startup_s"], "env_steps": steps,
            "eval_s": res["eval_s"]}


def reach(seeds: tuple[int, ...]) -> dict:
    per_seed = []
    for seed in seeds:
        d, c = reach_distributed(seed), reach_classic(seed)
        per_seed.append({"seed": seed, "distributed": d, "classic": c, "ratio": ratio(d["wall_s"], c["wall_s"])})
    med = {k: median([p[side][key] for p in per_seed]) for k, (side, key) in {
        "dist_wall_s": ("distributed", "wall_s"), "dist_env_steps": ("distributed", "env_steps"),
        "classic_wall_s": ("classic", "wall_s"), "classic_train_s": ("classic", "train_s"),
        "classic_env_steps": ("classic", "env_steps"), "dist_launch_offset_s": ("distributed", "launch_offset_s"),
        "classic_startup_s": ("classic", "startup_s")}.items()}
    say(NAME, "per seed (distributed s / classic s from the command's start, ratio): " + ", ".join(
        f"{p['seed']}: {p['distributed']['wall_s']:.1f}/{p['classic']['wall_s']:.1f} = {p['ratio']:.2f}" for p in per_seed))
    say(NAME, f"median of {len(seeds)} seeds: coop train {med['dist_wall_s']:.1f} s ({med['dist_env_steps']:.0f} env "
              f"steps), single-process loop {med['classic_wall_s']:.1f} s from its start ({med['classic_env_steps']:.0f} "
              f"env steps; {med['classic_train_s']:.1f} s of acting + learning alone): ratio "
              f"{ratio(med['dist_wall_s'], med['classic_wall_s']):.2f} (to acting + learning alone "
              f"{ratio(med['dist_wall_s'], med['classic_train_s']):.2f})")
    return {"per_seed": per_seed, **med}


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


def spread(xs: list[float]) -> dict:
    """Median, min and max of the finite values, and how many of all were finite (a seed that never got there is
    NaN: it counts against `reached`, not into the median)."""
    ok = [x for x in xs if x == x and x not in (float("inf"), float("-inf"))]
    return {"median": median(ok), "min": min(ok) if ok else float("nan"), "max": max(ok) if ok else float("nan"),
            "reached": len(ok), "of": len(xs)}


def push_budget(recipe: Path) -> int:
    """The env-step budget of one protocol run: the recipe's `[run] total_env_steps` where it sets one (a candidate
    may cut it to stop a losing seed sooner), else PUSH_BUDGET."""
    from common.compat import tomllib

    return int(tomllib.loads(recipe.read_text()).get("run", {}).get("total_env_steps", PUSH_BUDGET))


def push_seed(seed: int, recipe: Path, budget: int | None = None) -> dict:
    """One run of `recipe` on FetchPush-v4 with `seed`: seconds (from the command's start) and env steps to 50% and
    90% evaluation success (NaN if not reached within `budget`, by default `push_budget(recipe)`)."""
    budget = push_budget(recipe) if budget is None else budget
    flags = ["--config", str(recipe), "--env", FETCH_PUSH, "--seed", str(seed), "--total-env-steps", str(budget),
             "--eval-every", str(PUSH_EVAL_EVERY), "--eval-episodes", str(EVAL_EPISODES), "--log-every-s", "30",
             "--stop-at-success", "0.9"]  # nothing after 90% is measured: the next seed starts sooner
    tr = run_coop_train(flags, 4 * 3600.0, NAME, keep_dir=True)  # kept: each seed's curve is worth a look
    offset = tr.launch_offset_s if tr.launch_offset_s == tr.launch_offset_s else 0.0
    out = {"seed": seed, "recipe": str(recipe), "rc": tr.rc, "run_dir": str(tr.run_dir)}
    for thr in (0.5, 0.9):
        wall, steps = time_to_threshold(tr.rows, thr)
        out[f"wall_{int(thr * 100)}_s"], out[f"env_steps_{int(thr * 100)}"] = wall + offset, steps
    say(NAME, f"{recipe.name} seed {seed}: 50% at {out['wall_50_s'] / 60:.1f} min / {out['env_steps_50']:.0f} env "
              f"steps, 90% at {out['wall_90_s'] / 60:.1f} min / {out['env_steps_90']:.0f} env steps "
              f"(run directory kept: {tr.run_dir})")
    return out


def push_seed_from_dir(run_dir: Path) -> dict:
    """`push_seed`'s figures of a finished run directory (wall time from its launch)."""
    from common.compat import tomllib
    from learner.metrics import read_metrics

    cfg = tomllib.loads((run_dir / "config.toml").read_text())
    rows = read_metrics(run_dir / "metrics.csv")
    out = {"seed": cfg.get("run", {}).get("seed"), "recipe": f"run directory {run_dir}", "rc": None,
           "run_dir": str(run_dir), "env": cfg.get("env", {}).get("env"),
           "env_steps_run": max((r["env_steps"] for r in rows), default=0)}
    for thr in (0.5, 0.9):
        wall, steps = time_to_threshold(rows, thr)
        out[f"wall_{int(thr * 100)}_s"], out[f"env_steps_{int(thr * 100)}"] = wall, steps
    say(NAME, f"{run_dir} (seed {out['seed']}, {out['env_steps_run']} env steps run): 50% at "
              f"{out['wall_50_s'] / 60:.1f} min / {out['env_steps_50']:.0f} env steps, 90% at "
              f"{out['wall_90_s'] / 60:.1f} min / {out['env_steps_90']:.0f} env steps")
    return out


def summarize_push(runs: list[dict]) -> dict:
    """The protocol's figures over seeds: spread of minutes and env steps to 50% and 90%."""
    return {f"{what}_{thr}": spread([r[f"{key}_{thr}" + suffix] / div for r in runs])
            for thr in (50, 90)
            for what, key, suffix, div in (("minutes", "wall", "_s", 60.0), ("env_steps", "env_steps", "", 1.0))}


def push_protocol(seeds: tuple[int, ...], recipe: Path, baseline_recipe: Path | None,
                  run_dirs: list[Path] | None = None, baseline_run_dirs: list[Path] | None = None) -> dict:
    """FetchPush-v4, once per seed with `recipe` (and with `baseline_recipe` alternately, same seeds): the median and
    range of minutes and env steps to 50% and 90%. Value: the recipe's median minutes to 90%; baseline: the baseline
    recipe's (none given: no baseline, ratio null). With `run_dirs` (and `baseline_run_dirs`), finished runs are
    summarised instead of training; with `baseline_run_dirs` alone, the recipe is trained and the baseline read from
    those finished runs (the same seeds, run before on this machine)."""
    runs, base = [], []
    if run_dirs:
        runs = [push_seed_from_dir(d) for d in run_dirs]
        base = [push_seed_from_dir(d) for d in baseline_run_dirs or []]
        seeds = tuple(r["seed"] for r in runs)
        recipe = Path(f"{len(runs)} run directories")
    else:
        for seed in seeds:
            runs.append(push_seed(seed, recipe))
            if baseline_recipe is not None:
                base.append(push_seed(seed, baseline_recipe))
        if baseline_recipe is None and baseline_run_dirs:
            base = [push_seed_from_dir(d) for d in baseline_run_dirs]
    s, b = summarize_push(runs), (summarize_push(base) if base else None)
    say(NAME, f"{recipe.name}, seeds {list(seeds)}: 90% in {s['minutes_90']['median']:.1f} min median "
              f"(range {s['minutes_90']['min']:.1f}-{s['minutes_90']['max']:.1f}, "
              f"{s['minutes_90']['reached']}/{s['minutes_90']['of']} seeds reached it)")
    value = s["minutes_90"]["median"]
    baseline = b["minutes_90"]["median"] if b else float("nan")
    return {"value": value, "baseline": baseline, "ratio": ratio(value, baseline) if b else None,
            "unit": f"median minutes to {FETCH_PUSH} eval success >= 0.9 over seeds {list(seeds)}",
            "recipe": str(recipe), "baseline_recipe": str(baseline_recipe) if baseline_recipe else None,
            "summary": s, "baseline_summary": b, "runs": runs, "baseline_runs": base, "load": load_note()}


def run(quick: bool = False, seeds: list[int] | None = None, env: str | None = None, config: str | None = None,
        baseline_config: str | None = None) -> dict:
    say(NAME, load_note())
    seeds_t = tuple(seeds) if seeds else REACH_SEEDS
    if env == FETCH_PUSH:  # the FetchPush protocol alone: --env FetchPush-v4 --seeds 1 2 3 [--config A --baseline-config B]
        def dirs(var: str) -> list[Path]:
            return [Path(d) for d in os.environ.get(var, "").split(":") if d]

        return push_protocol(seeds_t, Path(config) if config else PUSH_RECIPE,
                             Path(baseline_config) if baseline_config else None,
                             dirs("COOP_BENCH_PUSH_RUNS"), dirs("COOP_BENCH_PUSH_BASELINE_RUNS"))
    if env not in (None, FETCH_REACH):
        raise ValueError(f"time_to_success: --env {env!r}: {FETCH_REACH} (the default) or {FETCH_PUSH}")
    r = reach(seeds_t)
    out = {
        "value": r["dist_wall_s"],
        "baseline": r["classic_wall_s"],
        "ratio": ratio(r["dist_wall_s"], r["classic_wall_s"]),
        "unit": f"s from the command's start to {FETCH_REACH} eval success >= {REACH_THRESHOLD}, median of "
                f"{len(seeds_t)} seeds",
        "ratio_to_acting_and_learning": ratio(r["dist_wall_s"], r["classic_train_s"]),
        "seeds": list(seeds_t),
        "env_steps": r["dist_env_steps"],
        "baseline_env_steps": r["classic_env_steps"],
        "baseline_train_s": r["classic_train_s"],
        "baseline_startup_s": r["classic_startup_s"],
        "launch_offset_s": r["dist_launch_offset_s"],
        "per_seed": r["per_seed"],
        "eval_every": REACH_EVAL_EVERY,
        "eval_episodes": EVAL_EPISODES,
        "load": load_note(),
    }
    if not quick:
        out.update(push(os.environ.get("COOP_BENCH_PUSH_RUN_DIR")))
    return out
