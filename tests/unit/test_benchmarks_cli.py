"""`python -m benchmarks`: the listing, and the contract that a run's last line is one JSON record."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.__main__ import result_record

ROOT = Path(__file__).resolve().parents[2]
EXPECTED = {
    "actor_overhead",
    "replay_ingest",
    "replay_sample",
    "learner_feed",
    "weights_broadcast",
    "end_to_end",
    "time_to_success",
    "synergy_update",
    "replay_scale",
}


def _bench(*args: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "benchmarks", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_list_names_every_benchmark_with_a_description():
    p = _bench("--list", timeout=120)
    assert p.returncode == 0, p.stderr
    listed = {}
    for line in p.stdout.splitlines():
        name, _, description = line.partition(" ")
        listed[name] = description.strip()
    assert EXPECTED <= set(listed), p.stdout
    assert all(listed[name] for name in EXPECTED)
    assert not any(name.startswith("_") for name in listed)


def test_an_unknown_name_is_a_usage_error():
    p = _bench("no_such_benchmark", timeout=120)
    assert p.returncode == 2
    assert "no_such_benchmark" in p.stderr


def test_record_puts_bench_first_and_computes_the_ratio():
    rec = result_record("x", {"value": 3.0, "baseline": 4.0, "unit": "things/s", "extra": 1})
    assert list(rec)[:5] == ["bench", "value", "baseline", "ratio", "unit"]
    assert rec["bench"] == "x" and rec["ratio"] == pytest.approx(0.75) and rec["extra"] == 1


def test_record_keeps_a_given_ratio_and_turns_non_finite_numbers_into_null():
    rec = result_record("x", {"value": math.nan, "baseline": 0.0, "unit": "s", "ratio": None, "n": [math.inf, 1.0]})
    assert rec["value"] is None and rec["ratio"] is None and rec["n"] == [None, 1.0]
    json.dumps(rec, allow_nan=False)
    assert result_record("x", {"value": 1.0, "baseline": 2.0, "unit": "s", "ratio": 5.0})["ratio"] == 5.0


def test_record_requires_value_baseline_and_unit():
    with pytest.raises(ValueError, match="value, baseline and unit"):
        result_record("x", {"value": 1.0, "unit": "s"})


def test_a_quick_run_prints_readable_lines_then_the_json_record_last():
    # weights_broadcast --quick is the cheapest real benchmark (about 10 s): real Zenoh, real child processes.
    p = _bench("weights_broadcast", "--quick", timeout=180)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    lines = p.stdout.strip().splitlines()
    assert len(lines) >= 2 and lines[0].startswith("[weights_broadcast]")
    rec = json.loads(lines[-1])
    assert rec["bench"] == "weights_broadcast"
    assert {"value", "baseline", "ratio", "unit"} <= set(rec)
    assert rec["value"] > 0 and rec["baseline"] > 0
    assert rec["ratio"] == pytest.approx(rec["value"] / rec["baseline"])


def test_seeds_are_refused_by_a_benchmark_that_takes_none():
    p = _bench("replay_sample", "--seeds", "1", "2", timeout=120)
    assert p.returncode == 2 and "takes no --seeds" in p.stderr


def test_the_fetchpush_protocol_summary_takes_medians_and_counts_seeds_that_never_got_there():
    from benchmarks.time_to_success import summarize_push

    nan = float("nan")
    runs = [
        {"wall_50_s": 600.0, "env_steps_50": 300e3, "wall_90_s": 1200.0, "env_steps_90": 500e3},
        {"wall_50_s": 900.0, "env_steps_50": 420e3, "wall_90_s": 1800.0, "env_steps_90": 650e3},
        {"wall_50_s": 1500.0, "env_steps_50": 700e3, "wall_90_s": nan, "env_steps_90": nan},
    ]
    s = summarize_push(runs)
    assert s["minutes_50"] == {"median": 15.0, "min": 10.0, "max": 25.0, "reached": 3, "of": 3}
    assert s["minutes_90"]["median"] == pytest.approx(25.0) and s["minutes_90"]["reached"] == 2
    assert s["env_steps_90"]["min"] == 500e3 and s["env_steps_90"]["max"] == 650e3


def _finished_push_runs(tmp_path, curves):
    """Run directories as `coop train` leaves them: {seed: (evaluation index first at 50%, at 90% or None)}."""
    dirs = []
    for seed, (at50, at90) in curves.items():
        d = tmp_path / f"s{seed}"
        d.mkdir()
        (d / "config.toml").write_text(f'[run]\nseed = {seed}\n[env]\nenv = "FetchPush-v4"\n')
        lines = ["wall_time_s,env_steps,eval_success"]
        for i in range(6):
            ok = 0.95 if at90 is not None and i >= at90 else 0.6 if i >= at50 else 0.1
            lines += [f"{60.0 * (i + 1)},{10000 * (i + 1)},", f"{60.0 * (i + 1)},{10000 * (i + 1)},{ok}"]
        (d / "metrics.csv").write_text("\n".join(lines) + "\n")
        dirs.append(d)
    return dirs


def test_the_fetchpush_protocol_summarises_finished_run_directories(tmp_path):
    from benchmarks.time_to_success import push_protocol

    dirs = _finished_push_runs(tmp_path, {1: (2, 4), 2: (3, None)})
    out = push_protocol((), Path("unused.toml"), None, run_dirs=dirs)
    assert [r["seed"] for r in out["runs"]] == [1, 2]
    assert out["runs"][0]["env_steps_50"] == 30000 and out["runs"][0]["wall_90_s"] == 300.0
    assert out["summary"]["minutes_90"]["reached"] == 1 and out["value"] == 5.0
    assert out["summary"]["env_steps_50"]["median"] == 35000


def test_the_fetchpush_protocol_trains_the_recipe_beside_finished_baseline_runs(tmp_path, monkeypatch):
    """--config A with COOP_BENCH_PUSH_BASELINE_RUNS: A is trained on each seed (push_seed, replaced here: it runs
    coop train), the baseline read from the finished runs, and the ratio is of the two medians."""
    import benchmarks.time_to_success as tts

    trained = []

    def fake_push_seed(seed, recipe, budget=None):
        trained.append((seed, recipe))
        return {"seed": seed, "wall_50_s": 60.0, "env_steps_50": 10000, "wall_90_s": 120.0, "env_steps_90": 20000}

    monkeypatch.setattr(tts, "push_seed", fake_push_seed)
    base = _finished_push_runs(tmp_path, {1: (2, 4), 2: (3, 3)})  # 90% at 300 s and 240 s: median 4.5 min
    out = tts.push_protocol((1, 2), Path("cand.toml"), None, baseline_run_dirs=base)
    assert trained == [(1, Path("cand.toml")), (2, Path("cand.toml"))]
    assert [r["seed"] for r in out["baseline_runs"]] == [1, 2]
    assert out["value"] == 2.0 and out["baseline"] == 4.5 and out["ratio"] == pytest.approx(2.0 / 4.5)


def test_the_fetchpush_protocol_budget_is_the_recipes_own_where_it_sets_one(tmp_path):
    from benchmarks.time_to_success import PUSH_BUDGET, push_budget

    root = Path(__file__).resolve().parents[2]
    assert push_budget(root / "benchmarks" / "recipes" / "fetch_push_n_step3.toml") == 600_000
    bare = tmp_path / "bare.toml"
    bare.write_text('[env]\nenv = "FetchPush-v4"\n')
    assert push_budget(bare) == PUSH_BUDGET


def test_an_env_is_refused_by_a_benchmark_that_takes_none():
    p = _bench("replay_sample", "--env", "FetchPush-v4", timeout=120)
    assert p.returncode == 2 and "takes no --env" in p.stderr
