"""The replay_scale benchmark: its paced schedule and summary (pure logic), and a --quick run's JSON record."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.replay_scale import QUICK, SCENARIOS, Scenario, _paced, summarise

ROOT = Path(__file__).resolve().parents[2]


class _Pub:
    def __init__(self) -> None:
        self.times: list[float] = []

    def put(self, payload: bytes) -> None:
        self.times.append(time.monotonic())


def test_paced_actors_offer_their_schedule_and_never_put_after_the_window():
    pubs = {i: (_Pub(), b"x") for i in range(3)}
    t_go = time.monotonic() + 0.05
    t_end = t_go + 0.5
    offered, sent = _paced([0, 1, 2], pubs, 20.0, t_go, t_end, np.random.default_rng(0))
    # 20 puts/s for 0.5 s from a phase in [0, 50 ms): exactly 10 scheduled puts per actor.
    assert offered == 30
    assert sent == sum(len(p.times) for p, _ in pubs.values())
    assert 0 < sent <= offered
    # (the margin: a loaded machine may deschedule the loop between its clock check and the put)
    assert all(t_go <= t <= t_end + 0.25 for p, _ in pubs.values() for t in p.times)
    for (
        p,
        _,
    ) in pubs.values():  # one actor's puts are spaced by its period (or closer, when catching up): never burst ahead
        assert len(p.times) <= 10


def _row(n: int, accepted: float, offered: float, unpaced: float, rss: float) -> dict:
    return {
        "actors": n,
        "accepted_vs_offered": accepted / offered,
        "unpaced_accepted_tps": unpaced,
        "unpaced_tps_per_ingest_cpu_s": 2 * unpaced,
        "server_cpu_share_idle": 0.05,
        "server_rss_open_mib": rss,
    }


def test_summary_counts_actors_kept_up_ceiling_and_what_a_learner_consumes():
    sc = Scenario("FetchPush-v4", "fetch_push", 1400.0, 4, 256, 100.0)
    rows = [_row(1, 1400, 1400, 1e6, 200.0), _row(4, 5600, 5600, 1.2e6, 201.0), _row(16, 10_000, 22_400, 9e5, 204.0)]
    s = summarise(sc, rows)
    assert s["actors_kept_up"] == 4  # 16 actors got 45% of what they offered
    assert s["ceiling_tps"] == 1.2e6 and s["ceiling_actors"] == pytest.approx(1.2e6 / 1400)
    assert s["learner_consumes_tps"] == pytest.approx(100 * 256 / 100)
    assert s["actors_per_learner"] == pytest.approx(256 / 1400)
    assert s["learners_per_server_core"] == pytest.approx(20.0)
    assert s["server_rss_kib_per_actor"] == pytest.approx(1024 * 4.0 / 15)


def test_quick_run_prints_one_json_record_with_every_environment_and_n():
    p = subprocess.run(
        [sys.executable, "-m", "benchmarks", "replay_scale", "--quick"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    lines = p.stdout.strip().splitlines()
    assert lines[0].startswith("[replay_scale]")
    rec = json.loads(lines[-1])
    assert rec["bench"] == "replay_scale" and rec["actors"] == QUICK.actors[-1]
    assert rec["value"] > 0 and rec["baseline"] > 0
    assert rec["ratio"] == pytest.approx(rec["value"] / rec["baseline"])
    assert 0.5 < rec["ratio"] <= 1.0  # accepted never exceeds what the schedule offered
    assert set(rec["scale"]) == set(rec["summary"]) == {sc.env_id for sc in SCENARIOS}
    for sc in SCENARIOS:
        rows = rec["scale"][sc.env_id]
        assert [r["actors"] for r in rows] == list(QUICK.actors)
        for r in rows:
            assert r["accepted_tps"] > 0 and r["accepted_tps"] <= r["offered_tps"] * 1.001
            assert r["unpaced_accepted_tps"] > r["accepted_tps"]  # unpaced goes past a real actor's pace
            assert 0 < r["sample_p50_ms"] <= r["sample_p95_ms"] and 0 < r["sample_p50_idle_ms"]
            assert r["server_rss_mib"] > rec["summary"][sc.env_id]["buffer_mib"]  # the buffer is faulted in
            # what the server inserted never exceeds what was put, and a drop is a figure (sent - counted), not a
            # crash: on loopback with reliable, blocking publishers it is 0, but nothing resends what Zenoh loses
            for mode in ("", "unpaced_"):
                sent, counted = r[f"{mode}sent_msgs"], r[f"{mode}counted_msgs"]
                assert 0 < counted <= sent and r[f"{mode}dropped_msgs"] == sent - counted
        s = rec["summary"][sc.env_id]
        assert s["dropped_msgs"] == sum(r["dropped_msgs"] + r["unpaced_dropped_msgs"] for r in rows)
        assert s["sample_failures"] == 0
        assert s["actors_per_learner"] == pytest.approx(sc.consumed_per_s / sc.env_steps_per_s)
        assert math.isfinite(s["ceiling_tps"]) and s["ceiling_tps"] > 0
