from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from learner.metrics import read_metrics


def coop(*args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    """Run the real `coop` command line as a subprocess."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, "-m", "coop", *args], capture_output=True, text=True, timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"coop {' '.join(args)} exited {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
    return proc


def processes_mentioning(text: str) -> list[str]:
    """Command lines of live processes whose argv mentions `text` (e.g. a unique run directory)."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if text in cmd and ") Z " not in stat:  # ignore zombies awaiting their reaper
            out.append(f"{pid}: {cmd}")
    return out


def final_row(run_dir: Path) -> dict:
    rows = read_metrics(run_dir / "metrics.csv")
    finals = [r for r in rows if r.get("final") == 1.0]
    assert finals, f"no final row in {run_dir / 'metrics.csv'}"
    return finals[-1]


def best_eval(run_dir: Path) -> float:
    rows = read_metrics(run_dir / "metrics.csv")
    return max(r["eval_success"] for r in rows if r["eval_success"] is not None)
