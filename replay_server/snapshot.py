"""A persistent replay buffer: snapshots of the episodes and counters, written atomically in a background thread.

File format (one file, RUN_DIR/replay/buffer.snapshot)::

    b"COOPRB01"  | header length (8 bytes, little-endian) | header (JSON) | arrays, raw, each at a 64-byte boundary

The header holds the counters (`ReplayService.snapshot_state`: inserted and sampled transitions, which are the rate
limiter's state, episodes inserted, the sampler's RNG, recent success and returns, the env's dimensions) and, per
array, its dtype, shape, offset, size and CRC-32. Reading checks all of them, so a damaged file is reported
(`SnapshotError`), never half-loaded. The file is written with `common.durable.atomic_write` (temporary file, fsync,
rename, fsync of the directory): a replay server killed while writing leaves the previous snapshot.

Off the learner's critical path: `Snapshotter` runs in its own thread. It copies the stored episodes under the
service's insert lock (inserts wait for a memcpy; sampling never waits: it does not take that lock), then writes the
copy with no lock held. Costs (1 M FetchPush transitions, 142 MB): docs/performance.md, `python -m benchmarks
replay_snapshot`.
"""

from __future__ import annotations

import json
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from common.durable import atomic_write

MAGIC = b"COOPRB01"
ALIGN = 64
ARRAY_ORDER = ("obs", "achieved_goal", "desired_goal", "actions")
CHUNK = 8 << 20  # bytes per write / CRC call: each releases the GIL


class SnapshotError(ValueError):
    """A snapshot file that cannot be trusted; the message says what is wrong."""


def snapshot_enabled(mode: str, total_env_steps: int, min_env_steps: int) -> bool:
    """ReplayConfig.snapshot: 'on', 'off', or 'auto' (on for runs of at least `min_env_steps` env steps)."""
    if mode == "on":
        return True
    if mode == "off":
        return False
    if mode == "auto":
        return total_env_steps >= min_env_steps
    raise ValueError(f"snapshot: must be auto, on or off, got {mode!r}")


def _bytes(a: np.ndarray) -> memoryview:
    return memoryview(np.ascontiguousarray(a).reshape(-1)).cast("B")  # flat: an empty array casts too


def _crc(a: np.ndarray, crc: int = 0) -> int:
    view = _bytes(a)
    for i in range(0, len(view), CHUNK):
        crc = zlib.crc32(view[i : i + CHUNK], crc)
    return crc


def array_crcs(arrays: dict[str, np.ndarray]) -> dict[str, int]:
    return {name: _crc(a) for name, a in arrays.items()}


def buffer_checksum(arrays: dict[str, np.ndarray], crcs: dict[str, int] | None = None) -> str:
    """A checksum of the episodes' contents, oldest first (8 hex digits: the CRC-32 of the arrays' CRC-32s in a fixed
    order): the same for a buffer before its snapshot and after its restore. `crcs` saves recomputing them."""
    crcs = crcs or array_crcs({k: arrays[k] for k in ARRAY_ORDER})
    return f"{zlib.crc32(struct.pack('<4I', *(crcs[k] for k in ARRAY_ORDER))):08x}"


def _pad(n: int) -> int:
    return (-n) % ALIGN


def write_snapshot(path: str | Path, meta: dict[str, Any], arrays: dict[str, np.ndarray], fsync: bool = True,
                   crcs: dict[str, int] | None = None) -> int:
    """Write `meta` and `arrays` to `path` atomically (`crcs`: the arrays' CRC-32s, when already computed); returns
    the bytes written."""
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    crcs = crcs or array_crcs(arrays)
    entries, offset = [], 0
    for name, a in arrays.items():
        entries.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
                        "nbytes": int(a.nbytes), "crc32": crcs[name]})
        offset += a.nbytes + _pad(a.nbytes)
    header = json.dumps({"format": 1, "meta": meta, "arrays": entries}).encode()
    head = MAGIC + struct.pack("<Q", len(header)) + header
    head += b"\0" * _pad(len(head))
    total = len(head) + offset

    def write(fh: IO[bytes]) -> None:
        fh.write(head)
        for a in arrays.values():
            view = _bytes(a)
            for i in range(0, len(view), CHUNK):
                fh.write(view[i : i + CHUNK])
            fh.write(b"\0" * _pad(a.nbytes))

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, write, fsync=fsync)
    return total


def read_snapshot(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(meta, arrays) of a snapshot file; SnapshotError when it is truncated, damaged or not a snapshot."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            if fh.read(len(MAGIC)) != MAGIC:
                raise SnapshotError(f"{path}: not a replay snapshot (bad magic)")
            raw = fh.read(8)
            if len(raw) != 8:
                raise SnapshotError(f"{path}: truncated header")
            (n,) = struct.unpack("<Q", raw)
            if n > 1 << 30:
                raise SnapshotError(f"{path}: header length {n} is not plausible")
            try:
                header = json.loads(fh.read(n))
            except ValueError as e:
                raise SnapshotError(f"{path}: header is not JSON ({e})") from None
            base = len(MAGIC) + 8 + n
            base += _pad(base)
            arrays: dict[str, np.ndarray] = {}
            for e in header.get("arrays", []):
                a = np.empty(e["shape"], np.dtype(e["dtype"]))
                if a.nbytes != e["nbytes"]:
                    raise SnapshotError(f"{path}: {e['name']}: shape and size disagree")
                fh.seek(base + e["offset"])
                if a.nbytes and fh.readinto(_bytes(a)) != a.nbytes:
                    raise SnapshotError(f"{path}: {e['name']}: truncated")
                if _crc(a) != e["crc32"]:
                    raise SnapshotError(f"{path}: {e['name']}: CRC mismatch")
                arrays[e["name"]] = a
    except OSError as e:
        raise SnapshotError(f"{path}: {e}") from None
    missing = [k for k in ARRAY_ORDER if k not in arrays]
    if missing or "meta" not in header:
        raise SnapshotError(f"{path}: missing {missing or 'meta'}")
    return header["meta"], arrays


@dataclass
class SnapshotResult:
    episodes: int
    bytes: int
    copy_s: float  # inserts were held off this long
    write_s: float
    checksum: str


class Snapshotter:
    """Snapshots a `ReplayService` to `path` every `every_s` seconds in a background thread, and once more on
    `close` (the replay server's exit). `restore` loads an existing snapshot at start-up."""

    def __init__(self, service, path: str | Path, every_s: float, log: Callable[[str], None] = print) -> None:
        self.service = service
        self.path = Path(path)
        self.every_s = every_s
        self.log = log
        self.last: SnapshotResult | None = None
        self.last_time = 0.0
        self.count = 0
        self.failures = 0
        self.restored_episodes = 0
        self._marker: tuple[int, int] | None = None  # (episodes_inserted, samples) of the last snapshot
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        service.stats_extras.append(self.stats)

    def restore(self) -> int:
        """Load the snapshot if there is one; returns the episodes restored (0: none, or unreadable: set aside as
        `*.bad` with a log line, and the server starts empty)."""
        if not self.path.exists():
            return 0
        t0 = time.monotonic()
        try:
            meta, arrays = read_snapshot(self.path)
        except SnapshotError as e:
            bad = self.path.with_name(self.path.name + ".bad")
            self.path.replace(bad)
            self.log(f"[replay] snapshot unreadable ({e}); moved to {bad}, starting empty")
            return 0
        n = self.service.restore_state(meta, arrays)
        # The checksum is computed from the restored ring, not copied from the file: a reader can compare the two.
        checksum = buffer_checksum(self.service.buffer.copy_episodes())
        self.restored_episodes = n
        self._marker = (int(meta["episodes_inserted"]), int(meta["samples"]))
        self.log(f"[replay] restored from snapshot {self.path}: episodes={n} episodes_inserted={meta['episodes_inserted']}"
                 f" inserted={meta['inserted']} samples={meta['samples']} checksum={checksum} "
                 f"in {time.monotonic() - t0:.2f} s")
        return n

    def snapshot_now(self, force: bool = False) -> SnapshotResult | None:
        """Copy and write one snapshot (None when nothing changed since the last and not `force`)."""
        with self._lock:
            t0 = time.monotonic()
            meta, arrays = self.service.snapshot_state()
            t1 = time.monotonic()
            marker = (int(meta["episodes_inserted"]), int(meta["samples"]))
            if marker == self._marker and not force:
                return None
            meta["written_at"] = time.time()
            crcs = array_crcs(arrays)
            checksum = buffer_checksum(arrays, crcs)
            meta["checksum"] = checksum
            nbytes = write_snapshot(self.path, meta, arrays, crcs=crcs)
            t2 = time.monotonic()
            self._marker = marker
            self.last = SnapshotResult(int(arrays["actions"].shape[0]), nbytes, t1 - t0, t2 - t1, checksum)
            self.last_time = time.monotonic()
            self.count += 1
            return self.last

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                r = self.snapshot_now()
            except Exception as e:  # noqa: BLE001 - a failed snapshot (disk full) must not end the server
                self.failures += 1
                self.log(f"[replay] snapshot failed: {type(e).__name__}: {e}")
                continue
            if r is not None:
                self.log(f"[replay] snapshot: episodes={r.episodes} bytes={r.bytes} checksum={r.checksum} "
                         f"copy {r.copy_s * 1e3:.0f} ms, write {r.write_s:.2f} s")

    def start(self) -> Snapshotter:
        self._thread = threading.Thread(target=self._loop, name="replay-snapshot", daemon=True)
        self._thread.start()
        return self

    def close(self, final: bool = True) -> SnapshotResult | None:
        """Stop the thread; with `final`, write one last snapshot (the server's exit)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=60.0)
        if not final:
            return None
        r = self.snapshot_now()
        if r is not None:
            self.log(f"[replay] final snapshot: episodes={r.episodes} bytes={r.bytes} checksum={r.checksum} "
                     f"in {r.copy_s + r.write_s:.2f} s")
        return r

    def stats(self) -> dict:
        last = self.last
        return {
            "snapshots": self.count,
            "snapshot_failures": self.failures,
            "snapshot_episodes": last.episodes if last else 0,
            "snapshot_bytes": last.bytes if last else 0,
            "snapshot_age_s": time.monotonic() - self.last_time if last else float("nan"),
            "snapshot_write_s": last.write_s if last else float("nan"),
            "restored_episodes": self.restored_episodes,
        }
