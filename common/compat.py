"""What differs between the Python versions coop-rl supports (``requires-python >= 3.10``), given one home.

``tomllib`` joined the standard library in 3.11; on 3.10 the same parser is the ``tomli`` package, which pyproject
installs there (``tomli>=1.1; python_version < "3.11"``). Import it from here: ``from common.compat import tomllib``.
tests/unit/test_compat.py loads a TOML file through the fallback on every interpreter, so it cannot rot.
"""

from __future__ import annotations

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

__all__ = ["tomllib"]
