"""The optional parts of the install (pyproject.toml's extras) and the one line a command says when one is missing.

The plain install runs a Fetch actor, a replay server, a router and `coop status`; each extra adds what some commands
import (docs/install.md has the matrix). A command checks before it starts, so a missing extra reads

    coop learner: needs the 'learner' extra (torch): pip install 'coop-rl[learner]'

and exits 2, instead of a traceback from deep inside a child process.
"""

from __future__ import annotations

import importlib.util

# The modules each extra brings, by their import names (pyproject.toml's [project.optional-dependencies]).
EXTRAS: dict[str, tuple[str, ...]] = {
    "robosuite": ("robosuite", "numba"),
    "learner": ("torch", "tensorboard"),
    "tools": ("matplotlib", "imageio", "imageio_ffmpeg", "h5py"),
}


class MissingExtra(ImportError):
    """A command needs a module that only an extra installs; the message is the whole line to show the user."""

    def __init__(self, extra: str, module: str) -> None:
        self.extra = extra
        self.module = module
        super().__init__(f"needs the '{extra}' extra ({module}): pip install 'coop-rl[{extra}]'", name=module)


def installed(module: str) -> bool:
    """Whether `module` (a top-level import name) can be imported, without importing it."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a broken parent package, or a module entry without a spec
        return False


def require(extra: str, *modules: str) -> None:
    """Raise MissingExtra naming `extra` when any of `modules` (default: all the extra installs) is missing."""
    if extra not in EXTRAS:
        raise ValueError(f"extra: unknown extra {extra!r} (known: {', '.join(EXTRAS)})")
    for module in modules or EXTRAS[extra]:
        if not installed(module):
            raise MissingExtra(extra, module)
