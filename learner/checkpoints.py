"""Learner checkpoints that survive: atomic files, a cadence of their own, the last K kept, a fallback on resume,
RNG states, and a policy-version lease.

Layout of RUN_DIR/checkpoints/::

    latest.pt                   the newest checkpoint (what `coop eval` and --resume read)
    env_steps_000012000.pt      step-numbered ones, the newest `keep` of them kept
    policy_version.lease        the highest policy_version this run may have published (see VersionLease)

Every file is written with `common.durable.atomic_write` (temporary file, fsync, rename, fsync of the directory): a
learner killed mid-write leaves the previous file intact. `load_newest` reads latest.pt and, when it is unreadable
(truncated, corrupt, missing keys), falls back to the newest readable numbered checkpoint, saying so.

Every checkpoint file is read with ``torch.load(weights_only=True)`` (`load_plain`): a `.pt` from elsewhere (a shared
file handed to `coop eval --checkpoint`, a resumed run on shared storage) cannot run code when read. So what is
written holds tensors, lists, tuples, dicts, strings and numbers only: the numpy RNG state travels as a dict of plain
values (`rng_state`), never as numpy objects; a file that holds anything else is refused, naming it.
"""

from __future__ import annotations

import io
import pickle
import random
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.durable import TMP_SUFFIX, atomic_write, atomic_write_bytes

LATEST = "latest.pt"
NUMBERED_RE = re.compile(r"^env_steps_(\d+)\.pt$")
REQUIRED_KEYS = ("agent", "o_norm", "g_norm", "updates", "policy_version")


class CheckpointError(RuntimeError):
    """No readable checkpoint; the message lists what was tried and why each failed."""


def numbered_name(env_steps: int) -> str:
    return f"env_steps_{env_steps:09d}.pt"


@dataclass
class Cadence:
    """Due every `every_updates` updates or `every_s` seconds since the last checkpoint, whichever comes first."""

    every_updates: int
    every_s: float
    last_updates: int = 0
    last_time: float = 0.0

    def reset(self, updates: int, now: float) -> None:
        self.last_updates, self.last_time = updates, now

    def due(self, updates: int, now: float) -> bool:
        return updates - self.last_updates >= self.every_updates or now - self.last_time >= self.every_s


# ------------------------------------------------------------------------------------------------------ RNG states
def numpy_rng_state() -> dict[str, Any]:
    """numpy's global generator state as plain values (a weights_only load refuses numpy arrays)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"bit_generator": str(name), "keys": [int(k) for k in keys], "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def set_numpy_rng_state(state: Any) -> None:
    """Undo `numpy_rng_state` (a tuple as `np.random.get_state` gives it is taken too)."""
    if isinstance(state, dict):
        state = (state["bit_generator"], np.asarray(state["keys"], dtype=np.uint32), int(state["pos"]),
                 int(state["has_gauss"]), float(state["cached_gaussian"]))
    np.random.set_state(state)


def rng_state() -> dict[str, Any]:
    """torch's (CPU and every CUDA device), numpy's global and Python's `random` generator states, as tensors and
    plain values (loadable with weights_only=True)."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": numpy_rng_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any] | None) -> None:
    """Undo `rng_state()`; missing parts (older checkpoints) are left as they are."""
    if not state:
        return
    if "torch" in state:
        torch.set_rng_state(torch.as_tensor(state["torch"], dtype=torch.uint8).cpu())
    if "numpy" in state:
        set_numpy_rng_state(state["numpy"])
    if "python" in state:
        random.setstate(state["python"])
    if "torch_cuda" in state and torch.cuda.is_available() and len(state["torch_cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["torch_cuda"])


# ------------------------------------------------------------------------------------------------------ plain values
def to_plain(obj: Any) -> Any:
    """`obj` with every numpy array made a tensor (same dtype) and every numpy scalar a Python number, through dicts,
    lists and tuples: what torch.load(weights_only=True) reads back."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj)).clone()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return type(obj)((k, to_plain(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return [to_plain(v) for v in obj]
    if isinstance(obj, tuple) and not hasattr(obj, "_fields"):
        return tuple(to_plain(v) for v in obj)
    return obj


def to_numpy(d: dict) -> dict:
    """A state dict whose tensors (on any device) are numpy arrays again, e.g. a `Normalizer`'s."""
    return {k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v for k, v in d.items()}


# ------------------------------------------------------------------------------------------------------ the store
class CheckpointStore:
    def __init__(self, directory: str | Path, keep: int = 5) -> None:
        if keep < 1:
            raise ValueError(f"keep_checkpoints: must be >= 1, got {keep}")
        self.dir = Path(directory)
        self.keep = keep
        self.dir.mkdir(parents=True, exist_ok=True)

    @property
    def latest(self) -> Path:
        return self.dir / LATEST

    def numbered(self) -> list[tuple[int, Path]]:
        """(env_steps, path) of the step-numbered checkpoints, oldest first."""
        out = []
        for p in self.dir.iterdir():
            m = NUMBERED_RE.match(p.name)
            if m:
                out.append((int(m.group(1)), p))
        return sorted(out)

    def save(self, state: dict[str, Any], env_steps: int, numbered: bool = True) -> Path:
        """Write `state` as latest.pt and (with `numbered`) as env_steps_<n>.pt, both atomically; keep the newest
        `keep` numbered ones. Returns latest.pt's path."""
        # Serialise once, write twice: the two files never share an inode, so damage to one leaves the other.
        buf = io.BytesIO()
        torch.save(to_plain(state), buf)  # numpy values as tensors: readable with weights_only=True
        data = buf.getvalue()
        if numbered:
            atomic_write_bytes(self.dir / numbered_name(env_steps), data)
            self.prune()
        return atomic_write_bytes(self.latest, data)

    def prune(self) -> list[Path]:
        """Delete all but the newest `keep` numbered checkpoints (and stale temporary files); returns the deleted."""
        gone = []
        for _, p in self.numbered()[: -self.keep]:
            p.unlink(missing_ok=True)
            gone.append(p)
        for p in self.dir.glob(f"*{TMP_SUFFIX}"):
            p.unlink(missing_ok=True)
        return gone

    def load_newest(self, map_location: Any = "cpu", log: Callable[[str], None] = print) -> tuple[dict, Path]:
        """The newest readable checkpoint: latest.pt, else the numbered ones from the newest down. Each one skipped is
        reported through `log`; CheckpointError when none can be read."""
        tried: list[str] = []
        candidates = [self.latest] + [p for _, p in reversed(self.numbered())]
        for path in candidates:
            if not path.exists():
                tried.append(f"{path.name}: missing")
                continue
            try:
                state = read_checkpoint(path, map_location)
            except CheckpointError as e:
                tried.append(f"{path.name}: {e}")
                log(f"[learner] resume: {path} is unreadable ({e}); trying an older checkpoint")
                continue
            if path != self.latest:
                log(f"[learner] resume: falling back to {path} (updates={state['updates']}, "
                    f"env_steps={state.get('env_steps')})")
            return state, path
        raise CheckpointError(f"resume: no readable checkpoint in {self.dir} ({'; '.join(tried)})")


class UnsafeCheckpointError(CheckpointError):
    """A file that holds more than tensors and plain values: torch.load(weights_only=True) refuses it."""


def load_plain(path: str | Path, map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``: tensors, containers, strings and numbers only, so reading a file from
    elsewhere cannot run code. UnsafeCheckpointError naming the file when it holds anything else (a pickled object;
    a checkpoint written before RNG states were stored as plain values); CheckpointError when it cannot be read."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UnsafeCheckpointError(
            f"{path}: refused, it does not load with torch.load(weights_only=True) ({first}); a checkpoint holds "
            "tensors and plain values only (one written by an older coop-rl, with numpy RNG states, is refused too)"
        ) from None
    except Exception as e:  # noqa: BLE001 - torch raises many types on a damaged file (EOFError, RuntimeError, ...)
        raise CheckpointError(f"{path}: {type(e).__name__}: {e}") from None


def read_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict:
    """A checkpoint dict (read with weights_only=True: `load_plain`), or CheckpointError (truncated file, not a torch
    file, not a learner checkpoint, or one holding more than plain values: UnsafeCheckpointError)."""
    state = load_plain(path, map_location)
    if not isinstance(state, dict):
        raise CheckpointError(f"holds a {type(state).__name__}, not a checkpoint dict")
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"missing keys {missing}")
    return state


# ------------------------------------------------------------------------------------------------------ versions
class VersionLease:
    """Keeps a restarted learner's policy versions above every version its predecessor published.

    Actors follow a restarted learner whatever its versions (its incarnation is newer), but versions that never go
    back within a run directory keep the replay server's version bound and the policy-lag figures meaningful, and a
    learner killed between two checkpoints had published versions past its checkpoint's. Before publishing any version above the lease, the
    learner extends the lease by `block` versions on disk (atomic, fsynced): one small write per `block` publishes
    (the default 1000 is 20,000 updates). A resumed learner starts above max(checkpoint's version, lease): at most
    `block` versions are skipped, never one reused."""

    def __init__(self, path: str | Path, block: int = 1000) -> None:
        if block < 1:
            raise ValueError(f"block: must be >= 1, got {block}")
        self.path = Path(path)
        self.block = block
        self.granted = self.read()

    def read(self) -> int:
        try:
            return int(self.path.read_text().strip() or 0)
        except (OSError, ValueError):
            return 0

    def reserve(self, version: int) -> None:
        """Make sure `version` may be published (extends the lease on disk when it is past it)."""
        if version > self.granted:
            self.granted = version + self.block
            atomic_write(self.path, lambda fh: fh.write(f"{self.granted}\n".encode()))
