"""The replay_ingest benchmark's --quick run: every transition its producers send (one actor id, flat out) is
counted, which needs the server under test to hold no per-actor bucket (a bucket refused them once, unseen)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_quick_run_counts_every_transition_and_prints_one_json_record():
    p = subprocess.run([sys.executable, "-m", "benchmarks", "replay_ingest", "--quick"], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    lines = p.stdout.strip().splitlines()
    rounds = [ln for ln in lines if "round " in ln]
    assert rounds and all("counted exactly" in ln for ln in rounds), "\n".join(rounds)
    rec = json.loads(lines[-1])
    assert rec["bench"] == "replay_ingest" and rec["value"] > 0 and rec["baseline"] > 0
    assert abs(rec["ratio"] - rec["value"] / rec["baseline"]) < 1e-9
