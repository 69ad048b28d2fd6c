"""Print constraints.txt: the exact versions installed here of coop-rl's dependency tree (with the [dev] extra).

Run from the repository root in the environment the results were measured in:
    python .ci/freeze_constraints.py > constraints.txt
Only what coop-rl needs, walked from its own requirements (markers evaluated for this interpreter); the project itself
and unrelated tools are left out. torch is written without its local label (2.13.0, not 2.13.0+cpu) so that the CPU
build from download.pytorch.org and the build from PyPI both satisfy it.
"""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
EXTRAS = ("dev",)
PROJECT = "coop-rl"


def _wanted(req: Requirement, extras: tuple[str, ...]) -> bool:
    if req.marker is None:
        return True
    return any(req.marker.evaluate({"extra": e}) for e in (extras or ("",)))


def _project_requires(extras: tuple[str, ...]) -> list[str]:
    """The project's own requirements, read from pyproject.toml (an editable install's metadata may be older)."""
    from common.compat import tomllib

    project = tomllib.loads(PYPROJECT.read_text())["project"]
    lines = list(project["dependencies"])
    for extra in extras:
        lines += [f"{r}; extra == '{extra}'" if ";" not in r else r for r in project["optional-dependencies"][extra]]
    return lines


def tree(extras: tuple[str, ...]) -> dict[str, str]:
    """{canonical name: installed version} of every distribution the project (with `extras`) needs here."""
    found: dict[str, str] = {}
    todo: list[tuple[str | None, tuple[str, ...]]] = [(None, extras)]
    seen: set[tuple[str | None, tuple[str, ...]]] = set()
    while todo:
        name, ex = todo.pop()
        if (name, ex) in seen:
            continue
        seen.add((name, ex))
        lines = _project_requires(ex) if name is None else metadata.distribution(name).requires or []
        for line in lines:
            req = Requirement(line)
            if not _wanted(req, ex):
                continue
            key = canonicalize_name(req.name)
            if key == PROJECT:  # a self-reference ([dev] is coop-rl[all] and the test tools): its extras, not a pin
                todo.append((None, tuple(sorted(req.extras))))
                continue
            try:
                version = metadata.version(req.name)
            except metadata.PackageNotFoundError:
                print(f"# not installed here: {req}", file=sys.stderr)
                continue
            found[key] = version
            todo.append((req.name, tuple(sorted(req.extras))))
    return found


def main() -> None:
    pins = tree(EXTRAS)
    print("# Exact versions of coop-rl's dependency tree (with [dev]) with which the results in docs/ were measured:")
    print(f"# Python {sys.version.split()[0]}, Linux x86_64. Install with")
    print('#   pip install torch==2.13.0 -e ".[dev]" -c constraints.txt')
    print("# Reprint with `python .ci/freeze_constraints.py > constraints.txt` in that environment.")
    for name in sorted(pins):
        version = Version(pins[name]).public  # 2.13.0+cpu -> 2.13.0
        print(f"{name}=={version}")


if __name__ == "__main__":
    main()
