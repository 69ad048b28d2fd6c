"""Benchmarks: each one measures a value and, in the same run and right beside it, a baseline.

A benchmark is a module `benchmarks/<name>.py` that defines::

    NAME = "<name>"
    DESCRIPTION = "one line: what is measured against what"

    def run(quick: bool = False) -> dict:
        # prints readable lines as it measures, then returns at least
        return {"value": X, "baseline": Y, "unit": "...", ...}   # "ratio" is added (X / Y) if missing

`python -m benchmarks --list` lists them; `python -m benchmarks NAME [--quick]` runs one and prints, as its last line,
``{"bench": NAME, "value": X, "baseline": Y, "ratio": X / Y, "unit": "...", ...}`` (docs/performance.md has results).
Modules whose name starts with an underscore are helpers, not benchmarks. Keep a module's top-level imports light:
`--list` imports every module.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass
from types import ModuleType


@dataclass(frozen=True)
class BenchmarkInfo:
    name: str
    description: str
    module: ModuleType


def is_benchmark(module: ModuleType) -> bool:
    """A module is a benchmark when it defines a string NAME and DESCRIPTION and a callable run."""
    return (
        isinstance(getattr(module, "NAME", None), str)
        and isinstance(getattr(module, "DESCRIPTION", None), str)
        and callable(getattr(module, "run", None))
    )


def discover() -> tuple[list[BenchmarkInfo], dict[str, str]]:
    """Every benchmark module in this package, sorted by name, and {module: error} for modules that failed to import."""
    found: list[BenchmarkInfo] = []
    errors: dict[str, str] = {}
    for mod in pkgutil.iter_modules(__path__):
        if mod.name.startswith("_"):
            continue
        try:
            module = importlib.import_module(f"{__name__}.{mod.name}")
        except Exception as e:  # noqa: BLE001 - one broken module must not hide the others
            errors[mod.name] = f"{type(e).__name__}: {e}"
            continue
        if is_benchmark(module):
            found.append(BenchmarkInfo(module.NAME, module.DESCRIPTION, module))
    return sorted(found, key=lambda b: b.name), errors
