"""The install matrix: the size on disk of a venv with the plain install of coop-rl (what an actor or replay host
needs, torch-free) against `[all]` (everything a learner host and the tools need), and what each extra adds.

One fresh venv (made without pip; this interpreter's pip installs into it, so its site-packages holds only what the
installs brought): `pip install <a copy of this checkout>` (not editable; on Python 3.11 with constraints.txt, the
versions docs/ were measured with), then `[robosuite]`, `[learner]`, `[tools]` on top, one at a time, which ends
with what `[all]` installs; after each step, `du` of site-packages and the distributions the step added. Run
``python -m benchmarks install_sizes`` (`--quick`: the plain install, then `[all]` in one step); docs/install.md
keeps the output (docs/data/install/).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

NAME = "install_sizes"
DESCRIPTION = "MB on disk of a fresh venv per install: the plain (actor/replay, torch-free) install against [all]"

REPO = Path(__file__).resolve().parents[1]
# What a wheel of coop-rl is built from (pyproject.toml's [tool.setuptools.packages.find] and its metadata files).
SOURCES = ("pyproject.toml", "README.md", "LICENSE", "actors", "learner", "replay_server", "common", "coop", "benchmarks")
# pip's words when it cannot reach an index or finds nothing there (not a fault of this project's metadata).
NO_INDEX = ("No matching distribution found", "Could not find a version", "Failed to establish a new connection",
            "Network is unreachable", "Temporary failure in name resolution")
STEPS = ("", "robosuite", "learner", "tools")  # the plain install, then each extra on top: [all] at the end


class InstallUnavailable(RuntimeError):
    """No virtual environment can be made here, or pip finds no package index: the machine's limit, not ours."""


def copy_sources(dest: Path) -> Path:
    """A copy of what a wheel is built from, so that builds leave this checkout alone and see no stale build/."""
    dest.mkdir(parents=True)
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "build"))
        else:
            shutil.copy2(path, dest / name)
    return dest


def fresh_install(where: Path, extra: str = "", src: Path | None = None, env: dict | None = None) -> Path:
    """Make a new venv at `where` and `pip install` coop-rl into it (with `extra`, e.g. "all"; "" for the plain
    install); return the venv's bin/ folder. InstallUnavailable where venvs or the index are missing; RuntimeError
    with pip's output where the install itself fails."""
    # Without pip of its own: this interpreter's pip installs into it (`pip --python`, pip >= 22.3), which spares the
    # venv's ensurepip run (seconds on an idle machine, minutes on a busy one) and keeps pip out of the figures.
    made = subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(where)], capture_output=True, text=True,
                          timeout=300)
    if made.returncode != 0:
        raise InstallUnavailable(f"no virtual environment could be made (python -m venv: {made.stderr.strip()[-300:]})")
    src = src if src is not None else copy_sources(where.parent / f"src-{where.name}")
    pip_install(where / "bin", src, extra, env=env)
    return where / "bin"


def pip_install(bin_dir: Path, src: Path, extra: str = "", env: dict | None = None) -> None:
    """`pip install SRC[EXTRA]` into the venv of `bin_dir` (Python 3.11: with constraints.txt)."""
    target = f"{src}[{extra}]" if extra else str(src)
    pins = ["-c", str(REPO / "constraints.txt")] if sys.version_info[:2] == (3, 11) else []  # Python 3.11's versions
    pip = subprocess.run([sys.executable, "-m", "pip", "--python", str(bin_dir / "python"), "install", "-q",
                          "--disable-pip-version-check", target, *pins], capture_output=True, text=True, timeout=3600,
                         env=env, cwd=src.parent)
    if pip.returncode != 0:
        out = pip.stdout + pip.stderr
        if "No module named pip" in out or "no such option: --python" in out:
            raise InstallUnavailable(f"this interpreter has no pip >= 22.3 to install into a venv: {out.strip()[-300:]}")
        if any(sign in out for sign in NO_INDEX):
            raise InstallUnavailable(f"pip found no package index for {target}: {out.strip()[-400:]}")
        raise RuntimeError(f"pip install {target} failed:\n{out[-3000:]}")


def site_packages_mb(bin_dir: Path) -> float:
    """`du` of the venv's site-packages, in MB (10^6 bytes)."""
    site = subprocess.run([str(bin_dir / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    kib = int(subprocess.run(["du", "-sk", site], capture_output=True, text=True, check=True).stdout.split()[0])
    return kib * 1024 / 1e6


def distributions(bin_dir: Path) -> dict[str, str]:
    """{name: version} of what the venv holds."""
    code = "import importlib.metadata as m\nfor d in m.distributions(): print(d.metadata['Name'], d.version)"
    out = subprocess.run([str(bin_dir / "python"), "-c", code], capture_output=True, text=True, check=True).stdout
    return dict(line.lower().split(" ", 1) for line in out.splitlines())


def run(quick: bool = False) -> dict:
    # One venv, the extras added one at a time: each step's size and distributions are the cumulative ones, and what an
    # extra adds is what the step brought beyond the steps before (robosuite, then learner, then tools: [all]).
    steps = ("", "all") if quick else STEPS
    figures: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="coop-install-") as tmp:
        src = copy_sources(Path(tmp) / "src")
        before: dict[str, str] = {}
        bin_dir = Path(tmp) / "venv" / "bin"
        for extra in steps:
            label = f"+{extra}" if extra else "plain"
            t0 = time.monotonic()
            if extra:
                pip_install(bin_dir, src, extra)
            else:
                fresh_install(bin_dir.parent, src=src)
            dists = distributions(bin_dir)
            f = figures[label] = {"mb": round(site_packages_mb(bin_dir), 1), "install_s": round(time.monotonic() - t0, 1),
                                  "distributions": len(dists), "adds": sorted(set(dists) - set(before))}
            print(f"{label:>10}: {f['mb']:7.1f} MB site-packages, {len(dists):3d} distributions, installed in "
                  f"{f['install_s']:.0f} s; adds {len(f['adds'])}: {' '.join(f['adds'])}", flush=True)
            before = dists
    total = figures[f"+{steps[-1]}"]["mb"]
    print(f"plain install: {figures['plain']['mb']:.1f} MB, {figures['plain']['mb'] / total:.0%} of [all]'s {total:.1f} MB")
    return {"value": figures["plain"]["mb"], "baseline": total, "unit": "MB site-packages",
            "python": f"{sys.version_info.major}.{sys.version_info.minor}", "steps": figures}
