"""The synergy ablation's figures and its summary of kept run directories (benchmarks/synergy_ablation.py), on
hand-made runs: no training."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.synergy_ablation import area_under, collect, steps_to, summarise, table, verdict, wilson
from learner.metrics import METRICS_COLUMNS

REPO = Path(__file__).resolve().parents[2]


def test_steps_to_and_the_area_under_a_step_curve():
    pts = [(10_000.0, 0.0), (20_000.0, 0.3), (30_000.0, 0.6), (40_000.0, 0.9)]
    assert steps_to(pts, 0.25) == 20_000 and steps_to(pts, 0.6) == 30_000 and math.isnan(steps_to(pts, 0.95))
    # held values: 0 on [0, 20k), 0.3 on [20k, 30k), 0.6 on [30k, 40k), 0.9 on [40k, 50k]
    assert area_under(pts, 50_000) == pytest.approx((0.3 + 0.6 + 0.9) * 10_000 / 50_000)
    assert area_under(pts, 25_000) == pytest.approx(0.3 * 5_000 / 25_000)


def test_wilson_interval_hand_checked():
    lo, hi = wilson(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    assert wilson(0, 100)[0] == 0.0 and wilson(100, 100)[1] == pytest.approx(1.0)


def _fake_run(root: Path, arm: str, seed: int, curve: list[tuple[int, float]], successes: int, finished=True) -> None:
    d = root / f"{arm}-s{seed}"
    d.mkdir(parents=True)
    (d / "config.toml").write_text(f'[run]\nseed = {seed}\ntotal_env_steps = 40000\ncode_version = "abc123"\n')
    with open(d / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=METRICS_COLUMNS)
        w.writeheader()
        for steps, success in curve:
            w.writerow({"env_steps": steps, "eval_success": success, "wall_time_s": steps / 100})
            w.writerow({"env_steps": steps + 500, "eval_success": "", "wall_time_s": steps / 100 + 5})
    if finished:
        outcomes = {"success": successes, "reached_then_lost": 100 - successes, "moved_not_reached": 0, "not_moved": 0}
        (d / "eval.json").write_text(json.dumps({"successes": successes, "episodes": 100,
                                                 "success_rate": successes / 100, "outcomes": outcomes}))


@pytest.fixture
def kept(tmp_path):
    for seed in (1, 2, 3):
        _fake_run(tmp_path, "extrinsic", seed, [(10_000, 0.0), (20_000, 0.1), (40_000, 0.2)], 15 + seed)
        _fake_run(tmp_path, "joint", seed, [(10_000, 0.2), (20_000, 0.5), (40_000, 0.85)], 80 + seed)
        _fake_run(tmp_path, "constant", seed, [(10_000, 0.2), (20_000, 0.5), (40_000, 0.8)], 78 + seed)
    _fake_run(tmp_path, "joint", 4, [(10_000, 0.9)], 99, finished=False)  # no eval.json: not counted
    (tmp_path / "notes").mkdir()  # not a run directory
    return tmp_path


def test_the_summary_reads_finished_runs_only_and_decides(kept, tmp_path):
    by_arm = collect(kept)
    assert sorted(by_arm) == ["constant", "extrinsic", "joint"]
    assert sorted(r["seed"] for r in by_arm["joint"]) == [1, 2, 3]
    out = summarise(by_arm, plot_path=tmp_path / "plot.png")
    assert (tmp_path / "plot.png").stat().st_size > 1000
    joint, ext = out["arms"]["joint"], out["arms"]["extrinsic"]
    assert joint["final_success_median"] == pytest.approx(0.82) and ext["final_success_median"] == pytest.approx(0.17)
    assert (out["value"], out["baseline"]) == (joint["final_success_median"], ext["final_success_median"])
    assert joint["env_steps_to_50"] == {"median": 20_000, "min": 20_000, "max": 20_000, "reached": 3, "of": 3}
    assert joint["env_steps_to_80"]["median"] == 40_000 and ext["env_steps_to_25"]["reached"] == 0
    assert joint["auc"]["median"] > ext["auc"]["median"]
    assert out["code_versions"] == ["abc123"] and out["budget"] == 40_000
    assert "joint beats extrinsic" in out["verdict"] and "joint cannot be told from constant" in out["verdict"]


def test_verdict_says_behind_when_synergy_hurts():
    arms = {
        "joint": {"final_success_pooled": 0.2, "final_success_pooled_ci": [0.15, 0.25], "seeds": [1, 2, 3]},
        "extrinsic": {"final_success_pooled": 0.6, "final_success_pooled_ci": [0.55, 0.65], "seeds": [1, 2, 3]},
    }
    assert "joint is behind extrinsic" in verdict(arms)
    arms["true-next"] = {"final_success_pooled": 0.3, "final_success_pooled_ci": [0.2, 0.4], "seeds": [1]}
    assert "(n >= 3 per arm)" in verdict(arms)  # a once-each arm beside the protocol does not count in its n


def test_the_command_summarises_kept_runs_without_training(kept):
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", "synergy_ablation", "--runs", str(kept)],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last["bench"] == "synergy_ablation" and set(last["arms"]) == {"extrinsic", "joint", "constant"}
    assert last["arms"]["joint"]["final_success_median"] == pytest.approx(0.82)
    assert isinstance(last["verdict"], str) and last["verdict"]


def test_bootstrap_difference_holds_seed_spread_and_episode_noise():
    from benchmarks.synergy_ablation import bootstrap_difference

    # one seed each, 100 episodes: only the episodes' noise; about +-0.13 around 0.1 for 0.3 vs 0.2
    one = bootstrap_difference([0.3], [0.2], [100], [100])
    assert one["difference"] == pytest.approx(0.1) and one["seeds"] == [1, 1]
    assert -0.05 < one["ci"][0] < 0.0 < 0.2 < one["ci"][1] < 0.25
    # the same means, but seeds spread widely: the interval must widen
    spread = bootstrap_difference([0.1, 0.3, 0.5], [0.0, 0.2, 0.4], [100] * 3, [100] * 3)
    assert spread["difference"] == pytest.approx(0.1)
    assert spread["ci"][1] - spread["ci"][0] > one["ci"][1] - one["ci"][0]
    # a clear difference excludes 0; the same runs give the same interval
    clear = bootstrap_difference([0.8, 0.85, 0.82], [0.2, 0.25, 0.22], [100] * 3, [100] * 3)
    assert clear["ci"][0] > 0.5 and clear == bootstrap_difference([0.8, 0.85, 0.82], [0.2, 0.25, 0.22], [100] * 3,
                                                                   [100] * 3)
    # values without episodes (area under the curve) and one seed: no interval rather than a zero-width one
    auc = bootstrap_difference([0.18], [0.13, 0.127])
    assert auc["difference"] == pytest.approx(0.18 - 0.1285) and all(math.isnan(x) for x in auc["ci"])


def test_the_summary_reports_differences_with_intervals(kept):
    out = summarise(collect(kept))
    d = out["differences"]["joint-extrinsic"]
    assert d["final_success"]["difference"] == pytest.approx(0.82 - 0.17)
    assert d["final_success"]["ci"][0] > 0.5 and d["auc"]["ci"][0] > 0  # joint ahead by far in the fake runs
    c = out["differences"]["joint-constant"]["final_success"]
    assert c["ci"][0] < c["difference"] < c["ci"][1]
    assert "joint - extrinsic +0.65" in out["verdict"]
    rows = table(collect(kept))
    assert len(rows) == 2 + 9 and rows[0].startswith("| arm, seed |")
    # joint seed 1: 25%, 50% at 20k, 80% at 40k, best 0.85 at 40k, area (0.2 x 10k + 0.5 x 20k) / 40k; 81/100;
    # 19 reached then lost; wall 40000 / 100 + 5 s
    assert rows[5] == ("| synergy (joint), 1 | 20k | 20k | 40k | 0.85 at 40k | 0.300 | 81/100 [0.72, 0.87] | 19 "
                       "| 6.8 min |")
    assert out["arms"]["joint"]["final_outcomes"]["success"] == 81 + 82 + 83
    assert out["arms"]["joint"]["final_outcomes"]["reached_then_lost"] == 300 - (81 + 82 + 83)
