"""deploy/launch_actors.sh passes --actor-id only when ACTOR_ID_BASE is set (else each actor derives its own)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _launch(tmp_path: Path, n: int, *args: str, base: str | None = None) -> list[str]:
    """Run the script with a stand-in `coop` on PATH that records its arguments; one line per actor started."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    log = tmp_path / "calls.txt"
    log.unlink(missing_ok=True)
    fake = bin_dir / "coop"
    fake.write_text(f'#!/usr/bin/env bash\necho "$*" >> {log}\n')
    fake.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k != "ACTOR_ID_BASE"}
    env["PATH"] = f"{bin_dir}:{env['PATH']}"
    if base is not None:
        env["ACTOR_ID_BASE"] = base
    subprocess.run([str(REPO / "deploy" / "launch_actors.sh"), str(n), *args], check=True, env=env, timeout=30)
    return sorted(log.read_text().splitlines())


def test_no_actor_ids_unless_a_base_is_given(tmp_path):
    assert _launch(tmp_path, 3, "--run-id", "r1") == ["actor --run-id r1"] * 3
    assert _launch(tmp_path, 2, "--run-id", "r1", base="100") == [
        "actor --actor-id 100 --run-id r1", "actor --actor-id 101 --run-id r1"]
