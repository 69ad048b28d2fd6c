"""Files that survive a crash: written whole or not at all.

`atomic_write(path, write)` writes into a temporary file of its own beside `path` (`temp_path`: the name, the
writer's pid and random bits, `.tmp`; two writers never share one), flushes and fsyncs it, renames it over
`path` (`os.replace`, atomic on POSIX) and fsyncs the directory so the rename itself is on disk. A process killed at
any point leaves either the old file or the new one, never half of one (at worst a stale `*.tmp`, replaced next time).
Used for learner checkpoints, replay snapshots, the policy-version lease and the supervisor's state file.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

TMP_SUFFIX = ".tmp"


def fsync_dir(path: str | Path) -> None:
    """fsync a directory so that renames and new names in it are durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(str(path), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_path(path: str | Path) -> Path:
    """A temporary name beside `path`, unique to this writer: ``<name>.<pid>.<random>.tmp``."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TMP_SUFFIX}")


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any], fsync: bool = True) -> Path:
    """Call `write(fh)` on a temporary file beside `path`, then make it `path` atomically; returns `path`.

    With `fsync` (the default) the data and the rename are on disk when this returns."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    if fsync:
        fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | Path, data: bytes, fsync: bool = True) -> Path:
    return atomic_write(path, lambda fh: fh.write(data), fsync=fsync)


def atomic_write_json(path: str | Path, obj: Any, fsync: bool = True) -> Path:
    return atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode(), fsync=fsync)


def read_json(path: str | Path, default: Any = None) -> Any:
    """A JSON file's content, or `default` when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return default
