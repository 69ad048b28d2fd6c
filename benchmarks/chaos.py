"""A chaos run: FetchReach, 20,000 env steps, one SIGKILL of an actor, of the replay server and of the learner, each
at a random moment; the run must finish and learn as well as one without faults.

Value: the final evaluation's success rate of the run with the three faults. Baseline: the same run (flags, seed)
without faults, right beside it. Per fault it reports the time to recover and what was lost:

- actor: from the kill until the replay server accepts episodes from the restarted actor (its stats count grows
  after the new process is up); accepted episodes lost: 0 by construction (the episode being collected is never
  sent: episodes travel as whole messages), checked as the replay server's episode count never going back;
- replay server: from the kill until the learner updates again from the restarted server; accepted episodes lost:
  the episodes the server had accepted (its last stats, published every 0.2 s, so a lower bound within 0.2 s of
  episodes) minus the episodes its snapshot restored (its log line);
- learner: from the kill until the restarted learner publishes stats with updates beyond its checkpoint's; lost: the
  updates between its last checkpoint and the kill (replayed from the same buffer; no episode is lost).

Kill times are drawn (seeded) between 20% and 80% of the budget, at least 15% apart. --quick: 8,000 env steps.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks._common import live_processes, load_note, say, wait_for

NAME = "chaos"
DESCRIPTION = "final eval success of FetchReach with one SIGKILL each of actor, replay server, learner vs no faults"


class _Stats:
    """The run's stats messages (latest per role/ident, with arrival times), from one Zenoh peer."""

    def __init__(self, endpoint: str, run_id: str, zenoh_config: str = "") -> None:
        from common.config import ZenohConfig
        from common.messages import key_stats_all
        from common.transport import open_session

        # With the run's credentials (RUN_DIR/zenoh.json5, the 'status' role), as `coop status --run-dir` joins.
        self._cm = open_session(ZenohConfig(mode="client" if zenoh_config else "peer", connect=[endpoint],
                                            zenoh_config=zenoh_config))
        self.session = self._cm.__enter__()
        self.lock = threading.Lock()
        self.latest: dict[tuple[str, str], tuple[float, dict]] = {}
        self.history: dict[str, list[tuple[float, dict]]] = {}
        self._sub = self.session.declare_subscriber(key_stats_all(run_id), self._on)

    def _on(self, sample) -> None:
        from common.messages import MessageError, Stats

        try:
            st = Stats.decode(sample.payload.to_bytes())
        except MessageError:
            return
        now = time.monotonic()
        with self.lock:
            self.latest[(st.role, st.ident)] = (now, st.values)
            self.history.setdefault(st.role, []).append((now, st.values))

    def value(self, role: str, key: str, ident: str = "0", default=None):
        with self.lock:
            got = self.latest.get((role, ident))
        return default if got is None else got[1].get(key, default)

    def since(self, role: str, t: float) -> list[dict]:
        with self.lock:
            return [v for (ts, v) in self.history.get(role, []) if ts >= t]

    def close(self) -> None:
        self._sub.undeclare()
        self._cm.__exit__(None, None, None)


def _pid(run_dir: Path, role: str) -> int | None:
    for pid, cmd in live_processes():
        if str(run_dir) in cmd and f" -m coop {role} " in cmd:
            return pid
    return None


def _flags(total: int, seed: int) -> list[str]:
    return ["--env", "FetchReach-v4", "--total-env-steps", str(total), "--eval-every", "2000", "--eval-episodes", "20",
            "--seed", str(seed), "--log-every-s", "1", "--snapshot", "on", "--snapshot-every-s", "2",
            "--checkpoint-every-s", "5", "--actor-stats-every-s", "0.2", "--replay-stats-every-s", "0.2"]


def _train(run_dir: Path, flags: list[str], out_path: Path) -> subprocess.Popen:
    out = open(out_path, "w")
    env = dict(os.environ, PYTHONUNBUFFERED="1", COOP_PROGRESS="plain")
    return subprocess.Popen([sys.executable, "-m", "coop", "train", "--run-dir", str(run_dir), *flags], stdout=out,
                            stderr=subprocess.STDOUT, env=env)


def _final_success(run_dir: Path) -> float:
    from learner.metrics import read_metrics

    rows = [r for r in read_metrics(run_dir / "metrics.csv") if r.get("final") == 1.0]
    return float(rows[-1]["eval_success"]) if rows and rows[-1]["eval_success"] is not None else float("nan")


def _chaos_run(run_dir: Path, total: int, seed: int, rng: np.random.Generator) -> dict:
    from common.compat import tomllib

    out_path = run_dir.parent / "chaos.out"
    proc = _train(run_dir, _flags(total, seed), out_path)
    stats = None
    faults: dict[str, dict] = {}
    try:
        wait_for(lambda: (run_dir / "endpoint.txt").exists() and (run_dir / "config.toml").exists(), 120, "the run dir")
        run_id = tomllib.loads((run_dir / "config.toml").read_text())["run"]["run_id"]
        join = run_dir / "zenoh.json5"
        stats = _Stats((run_dir / "endpoint.txt").read_text().strip(), run_id, str(join) if join.exists() else "")
        order = [str(r) for r in rng.permutation(["actor", "replay", "learner"])]
        first = rng.uniform(0.2, 0.5)  # then 15% of the budget apart: the last by 80%
        gaps = rng.uniform(0.15, 0.15 + (0.8 - first - 0.3) / 2, size=2)
        at = [first, first + gaps[0], first + gaps[0] + gaps[1]]
        for role, frac in zip(order, at, strict=True):
            steps = int(frac * total)
            wait_for(lambda s=steps: (stats.value("learner", "env_steps", default=0) or 0) >= s, 600,
                     f"{steps} env steps before killing the {role}", interval=0.05)
            faults[role] = _kill_and_recover(role, run_dir, stats, proc, total)
            say(NAME, f"{role}: killed at {faults[role]['env_steps']} env steps, recovered in "
                      f"{faults[role]['recover_s']:.1f} s; accepted episodes lost {faults[role]['episodes_lost']}"
                      + (f", updates lost {faults[role]['updates_lost']}" if "updates_lost" in faults[role] else ""))
        rc = proc.wait(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if stats is not None:
            stats.close()
    left = [r for r in ("replay", "learner", "actor") if _pid(run_dir, r) is not None]
    return {"rc": rc, "faults": faults, "success": _final_success(run_dir), "left": left,
            "out": out_path.read_text(errors="replace")}


def _kill_and_recover(role: str, run_dir: Path, stats: _Stats, proc: subprocess.Popen, total: int) -> dict:
    old = _pid(run_dir, role)
    if old is None:
        raise RuntimeError(f"no {role} process to kill")
    episodes_before = stats.value("replay", "episodes", default=0)
    updates_before = stats.value("learner", "updates", default=0)
    steps = stats.value("learner", "env_steps", default=0)
    os.kill(old, signal.SIGKILL)
    t_kill = time.monotonic()
    info: dict = {"env_steps": steps}

    def new_pid() -> int | None:
        p = _pid(run_dir, role)
        return p if p not in (None, old) else None

    wait_for(lambda: new_pid() is not None or proc.poll() is not None, 120, f"a new {role} process", interval=0.02)
    t_new = time.monotonic()
    if role == "actor":
        # the new process counts its episodes from 0; the replay server's count grows past where it was
        wait_for(lambda: any(0 < v.get("episodes", 0) for v in stats.since("actor", t_new))
                 and any(v.get("episodes", 0) > episodes_before for v in stats.since("replay", t_new)), 180,
                 "episodes from the restarted actor", interval=0.02)
        after = [v.get("episodes", 0) for v in stats.since("replay", t_kill)]
        info["episodes_lost"] = max(0, episodes_before - min(after)) if after else 0
    elif role == "replay":
        def restored() -> int | None:
            m = re.findall(r"restored from snapshot .* episodes_inserted=(\d+)",
                           (run_dir / "logs" / "replay.log").read_text(errors="replace"))
            return int(m[-1]) if m else None

        # more updates than the learner's prefetch queue holds (8 batches): it is sampling from the new server
        wait_for(lambda: restored() is not None
                 and any(v.get("updates", 0) > updates_before + 10 for v in stats.since("learner", t_kill)), 180,
                 "the learner to update from the restarted replay server", interval=0.02)
        info["episodes_lost"] = max(0, episodes_before - restored())
        info["restored_episodes"] = restored()
    else:
        def resumed() -> int | None:
            m = re.findall(r"resuming from .*: updates=(\d+)", (run_dir / "logs" / "learner.log").read_text(errors="replace"))
            return int(m[-1]) if m else None

        wait_for(lambda: resumed() is not None and any(v.get("updates", 0) > resumed() for v in
                 stats.since("learner", t_kill)), 180, "the resumed learner to update", interval=0.02)
        info["updates_lost"] = max(0, updates_before - resumed())
        info["episodes_lost"] = 0
    info["recover_s"] = time.monotonic() - t_kill
    return info


def run(quick: bool = False) -> dict:
    total = 8000 if quick else 20_000
    seed = 1
    rng = np.random.default_rng(2024)
    work = Path(tempfile.mkdtemp(prefix="coop-chaos-"))
    say(NAME, f"FetchReach, {total:,} env steps, seed {seed}; {load_note()}")
    try:
        t0 = time.monotonic()
        (work / "chaos").mkdir()
        chaos = _chaos_run(work / "chaos" / "run", total, seed, rng)
        chaos_s = time.monotonic() - t0
        say(NAME, f"with faults: exit {chaos['rc']}, final eval success {chaos['success']:.2f}, {chaos_s:.0f} s, "
                  f"processes left: {chaos['left'] or 'none'}")
        if chaos["rc"] != 0:
            say(NAME, "its last lines:\n" + "\n".join(chaos["out"].splitlines()[-20:]))
        (work / "clean").mkdir()
        t0 = time.monotonic()
        p = _train(work / "clean" / "run", _flags(total, seed), work / "clean" / "clean.out")
        rc = p.wait(timeout=900)
        clean_s = time.monotonic() - t0
        clean = _final_success(work / "clean" / "run")
        say(NAME, f"without faults: exit {rc}, final eval success {clean:.2f}, {clean_s:.0f} s")
        restarts = [ln for ln in chaos["out"].splitlines() if "] restart " in ln]
        for ln in restarts:
            say(NAME, ln)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    f = chaos["faults"]
    return {
        "value": chaos["success"],
        "baseline": clean,
        "unit": "eval success",
        "env_steps": total,
        "chaos_exit": chaos["rc"],
        "chaos_wall_s": chaos_s,
        "clean_wall_s": clean_s,
        "restarts": len(restarts),
        **{f"{role}_recover_s": f[role]["recover_s"] for role in f},
        **{f"{role}_episodes_lost": f[role]["episodes_lost"] for role in f},
        "learner_updates_lost": f.get("learner", {}).get("updates_lost"),
        "processes_left": len(chaos["left"]),
    }
