"""What a replay snapshot costs: seconds and bytes for a full FetchPush buffer, and the sampling latency beside it.

Value: `Snapshotter.snapshot_now` on a ReplayService holding 1 M synthetic FetchPush transitions (obs 25, goal 3,
act 4, horizon 50; 20,000 episodes): the copy of the ring under the insert lock, the CRCs, the write and the fsyncs
of file and directory (what a replay server does every --snapshot-every-s, in its background thread). Baseline,
beside it on the same disk: a plain `np.save` of the same four arrays (no copy, no checksum, no fsync). Also: the
bytes on disk, how long inserts were held off (the copy), the restore (read, verify, load), and the latency of
`ReplayService.sample` (2 batches of 256, as one learner request) with no snapshot running and with snapshots
running back to back in a background thread. --quick: 100 k transitions.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks._common import FETCH_PUSH, load_note, median, percentile, prefilled_service, say

NAME = "replay_snapshot"
DESCRIPTION = "seconds to snapshot a 1 M-transition FetchPush replay buffer (copy + CRC + write + fsync) vs np.save"


def _np_save(arrays: dict[str, np.ndarray], directory: Path, fsync: bool = False) -> float:
    t0 = time.perf_counter()
    for name, a in arrays.items():
        with open(directory / f"{name}.npy", "wb") as fh:
            np.save(fh, a)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
    return time.perf_counter() - t0


def _sample_latencies(service, seconds: float, batch: int = 256, n_batches: int = 2) -> list[float]:
    out: list[float] = []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        if service.sample(batch, n_batches, timeout=5.0) is None:
            raise TimeoutError("sampling refused (the rate limiter should be off)")
        out.append(time.perf_counter() - t0)
    return out


def _insert_latencies(service, spec, stop: threading.Event, out: list[float]) -> None:
    """Insert one 2-episode message every 10 ms (an actor's pace, ten times over) and time each insert."""
    from benchmarks._common import synthetic_episodes

    rng = np.random.default_rng(7)
    msgs = [synthetic_episodes(spec, 2, rng) for _ in range(8)]
    i = 0
    while not stop.is_set():
        t0 = time.perf_counter()
        service.insert(msgs[i % len(msgs)])
        out.append(time.perf_counter() - t0)
        i += 1
        stop.wait(0.01)


def _with_inserts(service, fn):
    """Run fn() while a thread inserts; returns (fn's result, insert latencies)."""
    lat: list[float] = []
    stop = threading.Event()
    th = threading.Thread(target=_insert_latencies, args=(service, service.spec, stop, lat), daemon=True)
    th.start()
    try:
        return fn(), lat
    finally:
        stop.set()
        th.join()


def run(quick: bool = False) -> dict:
    from replay_server.snapshot import Snapshotter, read_snapshot

    transitions = 100_000 if quick else 1_000_000
    rounds = 3
    say(NAME, f"filling a FetchPush buffer with {transitions:,} synthetic transitions ({load_note()})")
    service = prefilled_service(FETCH_PUSH, transitions, capacity=transitions)
    arrays = service.buffer.copy_episodes()
    mib = sum(a.nbytes for a in arrays.values()) / 2**20
    work = Path(tempfile.mkdtemp(prefix="coop-snapshot-", dir="."))  # the disk a run directory would be on
    try:
        snap = Snapshotter(service, work / "buffer.snapshot", every_s=3600.0, log=lambda _: None)
        took, base, base_fsync, copies = [], [], [], []
        for i in range(rounds):
            r = snap.snapshot_now(force=True)
            took.append(r.copy_s + r.write_s)
            copies.append(r.copy_s)
            base.append(_np_save(arrays, work))
            base_fsync.append(_np_save(arrays, work, fsync=True))
            say(NAME, f"round {i + 1}: snapshot {took[-1]:.3f} s (chunked copy {r.copy_s * 1e3:.0f} ms, write+fsync "
                      f"{r.write_s:.3f} s), np.save {base[-1]:.3f} s, np.save + fsync {base_fsync[-1]:.3f} s")
        nbytes = (work / "buffer.snapshot").stat().st_size
        npy_bytes = sum((work / f"{k}.npy").stat().st_size for k in arrays)
        t0 = time.perf_counter()
        meta, back = read_snapshot(work / "buffer.snapshot")
        fresh = prefilled_service(FETCH_PUSH, 0, capacity=transitions)
        fresh.restore_state(meta, back)
        restore_s = time.perf_counter() - t0
        say(NAME, f"{nbytes / 2**20:.1f} MiB on disk for {mib:.1f} MiB of episodes (np.save: {npy_bytes / 2**20:.1f} "
                  f"MiB); restore (read + CRC + load) {restore_s:.2f} s")

        # sampling and insert latency (inserts going on throughout), without and with a snapshot in progress
        seconds = 2.0 if quick else 4.0
        idle, ins_idle = _with_inserts(service, lambda: _sample_latencies(service, seconds))
        stop = threading.Event()
        done = [0]

        def snapshots() -> None:
            while not stop.is_set():
                snap.snapshot_now(force=True)
                done[0] += 1

        th = threading.Thread(target=snapshots, daemon=True)
        th.start()
        busy, ins_busy = _with_inserts(service, lambda: _sample_latencies(service, seconds))
        stop.set()
        th.join()
        ms = lambda xs, q: percentile(xs, q) * 1e3  # noqa: E731
        say(NAME, f"sample(2 x 256) latency: median {ms(idle, 50):.2f} ms, p99 {ms(idle, 99):.2f} ms without a "
                  f"snapshot; median {ms(busy, 50):.2f} ms, p99 {ms(busy, 99):.2f} ms, max {max(busy) * 1e3:.1f} ms "
                  f"with {done[0]} snapshot(s) running back to back")
        say(NAME, f"insert(2 episodes) latency: median {ms(ins_idle, 50):.2f} ms, max {max(ins_idle) * 1e3:.1f} ms "
                  f"without; median {ms(ins_busy, 50):.2f} ms, max {max(ins_busy) * 1e3:.1f} ms during snapshots")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    value, baseline = median(took), median(base)
    say(NAME, f"snapshot of {transitions:,} transitions: {value:.3f} s; np.save of the same arrays: {baseline:.3f} s")
    return {
        "value": value,
        "baseline": baseline,
        "unit": "s",
        "transitions": transitions,
        "bytes": nbytes,
        "copy_s": median(copies),
        "np_save_fsync_s": median(base_fsync),
        "restore_s": restore_s,
        "sample_ms_median": median(idle) * 1e3,
        "sample_ms_p99": percentile(idle, 99) * 1e3,
        "sample_ms_median_during_snapshot": median(busy) * 1e3,
        "sample_ms_p99_during_snapshot": percentile(busy, 99) * 1e3,
        "sample_ms_max_during_snapshot": max(busy) * 1e3,
        "insert_ms_max": max(ins_idle) * 1e3,
        "insert_ms_max_during_snapshot": max(ins_busy) * 1e3,
    }
