"""Does the synergy reward help on TwoArmLift? The ablation protocol: one recipe, one actor count, one code version,
every (arm, seed) trained from step 0 with no change by hand, and its summary with intervals.

    python -m benchmarks synergy_ablation --seeds 1 2 3 --arms extrinsic joint constant [--budget ENV_STEPS]
        [--config RECIPE.toml]
    python -m benchmarks synergy_ablation --runs docs/data/twoarm/ablation        # summarise kept runs only

Arms: ``extrinsic`` (no bonus), ``joint`` (the synergy reward), and the controls ``constant``, ``shuffled``,
``surprise`` (learner/synergy.py), ``true-next``. Every run of a protocol uses `--config` (default
benchmarks/recipes/twoarm_ablation.toml, whose `[run] total_env_steps` is the budget unless `--budget` is given) and
one estimator file (`coop pretrain-estimators`, made once in OUT/estimators.pt with its error JSON beside it, unless
present). Each run lands whole in OUT/ARM-sSEED/ (OUT = COOP_BENCH_ABLATION_OUT, default docs/data/twoarm/ablation):
config.toml (its code version recorded by `coop train`), metrics.csv, the estimators' JSON for synergy arms, and
eval.json (`coop eval --episodes 100 --seed 1000000`, fixed evaluation seeds). A run whose directory already holds
eval.json is finished and is not trained again, so a protocol may be run over several sessions; an unfinished one
(no eval.json) is started afresh. Checkpoints and TensorBoard files are not kept.

The summary reads only those directories: per arm, env steps to 25 / 50 / 80% evaluation success (median and range
over seeds; a seed that never got there counts as not reached), the final fresh-episode success (median over seeds,
each seed's Wilson interval, the arm's pooled Wilson interval, and how its episodes ended: success,
reached_then_lost, moved_not_reached, not_moved), and the area under the success curve (mean
evaluation success over [0, budget], step-interpolated); a plot of each arm's mean curve with its min-max band
(ablation.png beside the runs, e.g. docs/data/twoarm/ablation/ablation.png); for joint against extrinsic and against
constant, the difference of the means over seeds in final success and in area under the curve, each with a 95%
interval from a bootstrap over seeds (and, for final success, over each seed's episodes too). Last line: value =
joint's median final success, baseline = extrinsic's, `arms` -> per-arm figures (among them `final_success_median`),
`differences`, and `verdict`, one sentence: the protocol's rule as frozen at 21efcda (pooled Wilson intervals
disjoint or not), followed by the bootstrap differences (added 2026-12-24, after four runs were kept).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from benchmarks._common import median, say

NAME = "synergy_ablation"
DESCRIPTION = "TwoArmLift: synergy vs extrinsic-only vs controls, seeds x arms from one frozen recipe (long)"

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "benchmarks" / "recipes" / "twoarm_ablation.toml"
OUT = REPO / "docs" / "data" / "twoarm" / "ablation"
PLOT_NAME = "ablation.png"  # written beside the runs it summarises
ARMS = ("extrinsic", "joint", "constant", "shuffled", "surprise", "true-next")
DEFAULT_ARMS = ("extrinsic", "joint", "constant")
THRESHOLDS = (0.25, 0.5, 0.8)
EVAL_EPISODES = 100
EVAL_SEED = 1_000_000
ESTIMATOR_EPISODES = 200
KEEP = ("config.toml", "metrics.csv", "eval.json")


# ------------------------------------------------------------------------------------------------- pure figures
def wilson(successes: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (common.evaluation's)."""
    from common.evaluation import EvalResult

    return EvalResult(n, successes, 0.0).wilson_interval()


def curve(rows: list[dict]) -> list[tuple[float, float]]:
    """(env_steps, eval_success) of a run's evaluation rows, in env-step order (the final evaluation included)."""
    pts = sorted({(r["env_steps"], r["eval_success"]) for r in rows if r.get("eval_success") is not None})
    return [(float(s), float(v)) for s, v in pts]


def steps_to(points: list[tuple[float, float]], threshold: float) -> float:
    """Env steps of the first evaluation at or above `threshold`; NaN if none."""
    for steps, success in points:
        if success >= threshold - 1e-9:
            return steps
    return float("nan")


def area_under(points: list[tuple[float, float]], budget: float) -> float:
    """Mean evaluation success over [0, budget]: each evaluation's value held until the next (0 before the first)."""
    if budget <= 0 or not points:
        return float("nan")
    total, last_s, last_v = 0.0, 0.0, 0.0
    for steps, success in points:
        steps = min(steps, budget)
        total += (steps - last_s) * last_v
        last_s, last_v = steps, success
    total += (budget - last_s) * last_v
    return total / budget


def spread(xs: list[float]) -> dict:
    ok = [x for x in xs if x == x]
    return {"median": median(ok) if ok else float("nan"), "min": min(ok) if ok else float("nan"),
            "max": max(ok) if ok else float("nan"), "reached": len(ok), "of": len(xs)}


def arm_figures(runs: list[dict], budget: float) -> dict:
    """One arm's figures from its runs' (curve, eval) records."""
    out: dict[str, Any] = {"seeds": [r["seed"] for r in runs]}
    for thr in THRESHOLDS:
        out[f"env_steps_to_{int(thr * 100)}"] = spread([steps_to(r["curve"], thr) for r in runs])
    finals = [r["eval"]["successes"] / r["eval"]["episodes"] for r in runs]
    out["final_success"] = finals
    out["final_success_median"] = median(finals) if finals else float("nan")
    out["final_success_ci"] = [list(wilson(r["eval"]["successes"], r["eval"]["episodes"])) for r in runs]
    k, n = sum(r["eval"]["successes"] for r in runs), sum(r["eval"]["episodes"] for r in runs)
    out["final_success_pooled"] = k / n if n else float("nan")
    out["final_success_pooled_ci"] = list(wilson(k, n))
    out["final_counts"] = [[r["eval"]["successes"], r["eval"]["episodes"]] for r in runs]
    # how the final policy's fresh episodes ended, summed over seeds (common.evaluation.OUTCOMES; absent: not recorded)
    outcomes: dict[str, int] = {}
    for r in runs:
        for key, count in (r["eval"].get("outcomes") or {}).items():
            outcomes[key] = outcomes.get(key, 0) + int(count)
    out["final_outcomes"] = outcomes
    out["auc_values"] = [area_under(r["curve"], budget) for r in runs]
    out["auc"] = spread(out["auc_values"])
    return out


def bootstrap_difference(a: list[float], b: list[float], a_episodes: list[int] | None = None,
                         b_episodes: list[int] | None = None, resamples: int = 10_000, seed: int = 0) -> dict:
    """Mean over seeds of arm a minus that of arm b, with a 95% percentile interval from a two-level bootstrap:
    each resample draws each arm's seeds with replacement and then, where the values are success rates on
    `*_episodes` episodes, each drawn seed's successes again (binomial), so the interval holds both the spread
    between seeds and the evaluation's own noise. With one seed in an arm only the latter is in it (`seeds` says
    how many there were); without episodes (the area under the curve) an arm with one seed gives no interval (NaN).
    Fixed `seed`: the same runs give the same interval."""
    import numpy as np

    rng = np.random.default_rng(seed)

    def means(values: list[float], episodes: list[int] | None) -> Any:
        v = np.asarray(values, dtype=float)
        idx = rng.integers(0, len(v), size=(resamples, len(v)))
        drawn = v[idx]
        if episodes is not None:
            n = np.asarray(episodes)[idx]
            drawn = rng.binomial(n, drawn) / n
        return drawn.mean(axis=1)

    if not a or not b or (a_episodes is None and min(len(a), len(b)) < 2):
        # no values, or a seed-only resample of a single seed: no interval to give (a zero-width one would mislead)
        nan = float("nan")
        return {"difference": float(np.mean(a) - np.mean(b)) if a and b else nan, "ci": [nan, nan],
                "seeds": [len(a), len(b)]}
    d = means(a, a_episodes) - means(b, b_episodes)
    lo, hi = np.percentile(d, [2.5, 97.5])
    return {"difference": float(np.mean(a) - np.mean(b)), "ci": [float(lo), float(hi)], "seeds": [len(a), len(b)]}


def differences(arms: dict[str, dict], pairs: tuple[tuple[str, str], ...] = (("joint", "extrinsic"),
                                                                              ("joint", "constant"))) -> dict:
    """Per pair present (a, b): a - b in mean final success (seeds and episodes resampled) and in the area under the
    curve (seeds resampled), each with its 95% bootstrap interval."""
    out = {}
    for a, b in pairs:
        if a not in arms or b not in arms or "final_counts" not in arms[a] or "final_counts" not in arms[b]:
            continue
        fa, fb = arms[a]["final_counts"], arms[b]["final_counts"]
        out[f"{a}-{b}"] = {
            "final_success": bootstrap_difference([k / n for k, n in fa], [k / n for k, n in fb],
                                                  [n for _, n in fa], [n for _, n in fb]),
            "auc": bootstrap_difference(arms[a]["auc_values"], arms[b]["auc_values"]),
        }
    return out


def verdict(arms: dict[str, dict], diffs: dict | None = None) -> str:
    """One sentence: joint against extrinsic and against the constant control, by the pooled final success's
    Wilson intervals (disjoint: a difference; overlapping: cannot be told)."""
    if "joint" not in arms or "extrinsic" not in arms:
        return "no verdict: the protocol needs the joint and extrinsic arms"

    def compare(a: str, b: str) -> str:
        (alo, ahi), (blo, bhi) = arms[a]["final_success_pooled_ci"], arms[b]["final_success_pooled_ci"]
        pa, pb = arms[a]["final_success_pooled"], arms[b]["final_success_pooled"]
        if alo > bhi:
            return f"{a} beats {b} ({pa:.2f} [{alo:.2f}, {ahi:.2f}] vs {pb:.2f} [{blo:.2f}, {bhi:.2f}])"
        if ahi < blo:
            return f"{a} is behind {b} ({pa:.2f} [{alo:.2f}, {ahi:.2f}] vs {pb:.2f} [{blo:.2f}, {bhi:.2f}])"
        return f"{a} cannot be told from {b} ({pa:.2f} [{alo:.2f}, {ahi:.2f}] vs {pb:.2f} [{blo:.2f}, {bhi:.2f}])"

    parts = [compare("joint", "extrinsic")]
    if "constant" in arms:
        parts.append(compare("joint", "constant"))
    n = min(len(arms[a]["seeds"]) for a in ("joint", "extrinsic", "constant") if a in arms)  # the arms compared
    text = f"Final fresh-episode success, pooled over seeds (n >= {n} per arm): " + "; ".join(parts)
    said = [f"{pair.replace('-', ' - ')} {d['final_success']['difference']:+.2f} "
            f"[{d['final_success']['ci'][0]:+.2f}, {d['final_success']['ci'][1]:+.2f}]"
            for pair, d in (differences(arms) if diffs is None else diffs).items()]
    if said:
        text += "; mean difference over seeds (95% bootstrap over seeds and episodes): " + ", ".join(said)
    return text + "."


# ---------------------------------------------------------------------------------------------------- the runs
def run_dir_name(arm: str, seed: int) -> str:
    return f"{arm}-s{seed}"


def read_run(run_dir: Path) -> dict | None:
    """A finished run's record (None where eval.json is missing: not finished)."""
    from common.compat import tomllib
    from learner.metrics import read_metrics

    if not (run_dir / "eval.json").exists():
        return None
    cfg = tomllib.loads((run_dir / "config.toml").read_text())
    rows = read_metrics(run_dir / "metrics.csv")
    return {
        "dir": str(run_dir),
        "seed": int(cfg.get("run", {}).get("seed", -1)),
        "budget": int(cfg.get("run", {}).get("total_env_steps", 0)),
        "code_version": cfg.get("run", {}).get("code_version", ""),
        "curve": curve(rows),
        "wall_s": max((r["wall_time_s"] for r in rows if r.get("wall_time_s") is not None), default=float("nan")),
        "eval": json.loads((run_dir / "eval.json").read_text()),
    }


def collect(out_dir: Path) -> dict[str, list[dict]]:
    """Every finished run under `out_dir`, by arm (directories named ARM-sSEED)."""
    by_arm: dict[str, list[dict]] = {}
    for d in sorted(p for p in out_dir.iterdir() if p.is_dir()) if out_dir.exists() else []:
        arm, sep, seed = d.name.rpartition("-s")
        if not sep or arm not in ARMS or not seed.isdigit():
            continue
        rec = read_run(d)
        if rec is not None:
            by_arm.setdefault(arm, []).append(rec)
    return by_arm


def _coop(args: list[str], log: Path) -> int:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log, "a") as fh:
        return subprocess.call([sys.executable, "-m", "coop", *args], stdout=fh, stderr=subprocess.STDOUT, env=env)


def estimators(out_dir: Path) -> Path:
    """The protocol's one estimator file (fitted once; its error JSON kept beside it)."""
    path = out_dir / "estimators.pt"
    if not path.exists():
        say(NAME, f"fitting the single-arm estimators ({ESTIMATOR_EPISODES} episodes per arm) into {path}")
        log = out_dir / "estimators.log"
        rc = _coop(["pretrain-estimators", "--env", "robosuite:TwoArmLift", "--episodes", str(ESTIMATOR_EPISODES),
                    "--out", str(path)], log)
        if rc != 0:
            raise RuntimeError(f"coop pretrain-estimators failed ({rc}); see {log}")
        lines = [ln for ln in log.read_text().splitlines() if ln.startswith("{")]
        (out_dir / "estimators.json").write_text(lines[-1] + "\n")
    return path


def train_one(arm: str, seed: int, recipe: Path, budget: int | None, out_dir: Path) -> None:
    """Train (arm, seed) from step 0 into a scratch run directory, evaluate the final policy on fixed seeds, and keep
    config.toml, metrics.csv, eval.json (and the estimators' JSON) in OUT/ARM-sSEED/."""
    dest = out_dir / run_dir_name(arm, seed)
    scratch = Path(os.environ.get("COOP_BENCH_ABLATION_SCRATCH", "runs")) / f"ablation-{arm}-s{seed}"
    shutil.rmtree(scratch, ignore_errors=True)
    flags = ["train", "--config", str(recipe), "--seed", str(seed), "--run-dir", str(scratch)]
    if budget:
        flags += ["--total-env-steps", str(budget)]
    if arm != "extrinsic":
        flags += ["--synergy", str(estimators(out_dir)), "--synergy-reward", arm]
    scratch.parent.mkdir(parents=True, exist_ok=True)
    log = scratch.parent / f"ablation-{arm}-s{seed}.log"
    say(NAME, f"training {arm} seed {seed}: coop {' '.join(flags)} (log {log})")
    if _coop(flags, log) != 0:
        raise RuntimeError(f"{arm} seed {seed}: coop train failed; see {log}")
    rc = _coop(["eval", "--run-dir", str(scratch), "--episodes", str(EVAL_EPISODES), "--seed", str(EVAL_SEED),
                "--out-json", str(scratch / "eval.json")], log)
    if rc != 0:
        raise RuntimeError(f"{arm} seed {seed}: coop eval failed; see {log}")
    dest.mkdir(parents=True, exist_ok=True)
    for name in KEEP:
        shutil.copy2(scratch / name, dest / name)
    if arm != "extrinsic":
        shutil.copy2(out_dir / "estimators.json", dest / "estimators.json")
    say(NAME, f"{arm} seed {seed}: kept in {dest}")


# ------------------------------------------------------------------------------------------------------ report
def plot(by_arm: dict[str, list[dict]], budget: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grid = np.linspace(0, budget, 101)
    fig, ax = plt.subplots(figsize=(7, 4))
    for arm, runs in sorted(by_arm.items()):
        ys = []
        for r in runs:
            pts = [(0.0, 0.0), *r["curve"]]
            steps = np.array([p[0] for p in pts])
            vals = np.array([p[1] for p in pts])
            ys.append(vals[np.searchsorted(steps, grid, side="right") - 1])
        ys = np.array(ys)
        (line,) = ax.plot(grid, ys.mean(axis=0), label=f"{arm} (n={len(runs)})")
        ax.fill_between(grid, ys.min(axis=0), ys.max(axis=0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation success (mean, min-max band)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("robosuite:TwoArmLift, synergy ablation")
    ax.legend(loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


LABELS = {"extrinsic": "extrinsic only", "joint": "synergy (joint)", "constant": "constant bonus (control)",
          "shuffled": "shuffled bonus (control)", "surprise": "surprise (control)", "true-next": "true-next"}


def table(by_arm: dict[str, list[dict]]) -> list[str]:
    """The kept runs as the Markdown table of docs/results.md and the README, one row per (arm, seed)."""

    def k(steps: float) -> str:
        return "not reached" if steps != steps else f"{steps / 1000:.0f}k"

    lines = ["| arm, seed | 25% at | 50% at | 80% at | best evaluation (20 episodes) | area under the curve "
             "| final policy, 100 fresh episodes | reached the goal, then lost it | wall clock |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    budget = max(r["budget"] for runs in by_arm.values() for r in runs)
    for arm in [a for a in ARMS if a in by_arm]:
        for r in sorted(by_arm[arm], key=lambda r: r["seed"]):
            best_v, best_s = max(((v, -s) for s, v in r["curve"]), default=(float("nan"), 0.0))
            e = r["eval"]
            lo, hi = wilson(e["successes"], e["episodes"])
            lost = (e.get("outcomes") or {}).get("reached_then_lost")
            lines.append(
                f"| {LABELS.get(arm, arm)}, {r['seed']} | " + " | ".join(k(steps_to(r["curve"], t)) for t in THRESHOLDS)
                + f" | {best_v:.2f} at {-best_s / 1000:.0f}k | {area_under(r['curve'], budget):.3f} "
                f"| {e['successes']}/{e['episodes']} [{lo:.2f}, {hi:.2f}] | {'' if lost is None else lost} "
                f"| {r['wall_s'] / 60:.1f} min |")
    return lines


def summarise(by_arm: dict[str, list[dict]], plot_path: Path | None = None) -> dict:
    if not by_arm:
        raise ValueError("synergy_ablation: no finished runs (directories ARM-sSEED holding eval.json)")
    budget = max(r["budget"] for runs in by_arm.values() for r in runs)
    versions = sorted({r["code_version"] for runs in by_arm.values() for r in runs})
    arms = {arm: arm_figures(runs, budget) for arm, runs in sorted(by_arm.items())}
    for line in table(by_arm):
        print(line, flush=True)
    for arm, f in arms.items():
        lo, hi = f["final_success_pooled_ci"]
        say(NAME, f"{arm:>10}: seeds {f['seeds']}; final success {', '.join(f'{x:.2f}' for x in f['final_success'])} "
                  f"(median {f['final_success_median']:.2f}; pooled {f['final_success_pooled']:.2f} [{lo:.2f}, "
                  f"{hi:.2f}]); area under the curve median {f['auc']['median']:.3f}")
        if f["final_outcomes"]:
            say(NAME, f"{'':>10}  final episodes ended: "
                      + ", ".join(f"{k} {v}" for k, v in f["final_outcomes"].items()))
        for thr in THRESHOLDS:
            s = f[f"env_steps_to_{int(thr * 100)}"]
            say(NAME, f"{'':>10}  {thr:.0%}: median {s['median']:.0f} env steps (range {s['min']:.0f}-{s['max']:.0f}), "
                      f"reached by {s['reached']}/{s['of']}")
    if plot_path is not None:
        plot(by_arm, budget, plot_path)
        say(NAME, f"plot: {plot_path}")
    diffs = differences(arms)
    for pair, d in diffs.items():
        f, a = d["final_success"], d["auc"]
        auc_ci = (f"[{a['ci'][0]:+.3f}, {a['ci'][1]:+.3f}]" if a["ci"][0] == a["ci"][0]
                  else "(no interval: an arm has one seed)")
        say(NAME, f"{pair:>16}: final success {f['difference']:+.3f} [{f['ci'][0]:+.3f}, {f['ci'][1]:+.3f}], "
                  f"area under the curve {a['difference']:+.3f} {auc_ci} "
                  f"(mean over seeds {f['seeds'][0]} vs {f['seeds'][1]}, 95% bootstrap)")
    text = verdict(arms, diffs)  # the bootstrap once: its differences, not drawn again
    say(NAME, "verdict: " + text)
    joint = arms.get("joint", {}).get("final_success_median", float("nan"))
    extrinsic = arms.get("extrinsic", {}).get("final_success_median", float("nan"))
    return {"value": joint, "baseline": extrinsic, "unit": "median final success on 100 fresh episodes",
            "arms": arms, "differences": diffs, "verdict": text, "budget": budget, "code_versions": versions}


def run(quick: bool = False, seeds: list[int] | None = None, arms: list[str] | None = None,
        budget: int | None = None, runs: str | None = None, config: str | None = None) -> dict:
    if runs:
        return summarise(collect(Path(runs)), Path(runs) / PLOT_NAME)
    out_dir = Path(os.environ.get("COOP_BENCH_ABLATION_OUT", OUT))
    arms_t = tuple(arms) if arms else DEFAULT_ARMS
    unknown = [a for a in arms_t if a not in ARMS]
    if unknown:
        raise ValueError(f"arms: unknown {unknown} (known: {', '.join(ARMS)})")
    if quick:
        raise ValueError("synergy_ablation: no --quick mode (each run is hours); use --budget, or --runs DIR")
    recipe = Path(config) if config else RECIPE
    out_dir.mkdir(parents=True, exist_ok=True)
    for seed in seeds or (1, 2, 3):
        for arm in arms_t:
            if (out_dir / run_dir_name(arm, seed) / "eval.json").exists():
                say(NAME, f"{arm} seed {seed}: finished earlier ({out_dir / run_dir_name(arm, seed)})")
                continue
            train_one(arm, seed, recipe, budget, out_dir)
    return summarise(collect(out_dir), out_dir / PLOT_NAME)
