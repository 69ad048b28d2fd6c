"""The layering of docs/design.md ("Map"), checked with import-linter: the contracts live in pyproject.toml
([tool.importlinter]); `lint-imports` runs them by hand."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("benchmarks", "coop", "actors", "learner", "replay_server", "common")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(config_filename=sys.argv[1], no_cache=True))"
    return subprocess.run(
        [sys.executable, "-c", code, str(tree / "pyproject.toml")],
        cwd=tree,
        env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
    )


def _copy_tree(dst: Path) -> Path:
    for name in PACKAGES:
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def test_layers_hold_in_this_tree(tmp_path):
    proc = _lint(_copy_tree(tmp_path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 kept, 0 broken" in proc.stdout


def test_common_importing_the_learner_breaks_the_layers(tmp_path):
    tree = _copy_tree(tmp_path)
    module = tree / "common" / "normalizer.py"
    module.write_text(module.read_text() + "\n\ndef _upward():\n    from learner.ddpg import DDPG  # noqa: F401\n")
    proc = _lint(tree)
    assert proc.returncode != 0
    assert "BROKEN" in proc.stdout
    assert "common.normalizer -> learner.ddpg" in proc.stdout, proc.stdout


def test_torch_in_an_actor_breaks_the_torch_contract(tmp_path):
    tree = _copy_tree(tmp_path)
    module = tree / "actors" / "actor.py"
    module.write_text(module.read_text() + "\n\ndef _heavy():\n    import torch  # noqa: F401\n")
    proc = _lint(tree)
    assert proc.returncode != 0
    assert "actors.actor -> torch" in proc.stdout, proc.stdout
