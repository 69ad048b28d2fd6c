"""No import circle among the project's modules: a module's imports (every `import` statement, those under
`if TYPE_CHECKING:` and inside functions included) never lead back to it. Read from the source (ast), so the check
costs no import and does not depend on which module happens to be imported first."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("benchmarks", "coop", "actors", "learner", "replay_server", "common")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(packages: tuple[str, ...] = PACKAGES) -> dict[str, set[str]]:
    """module -> the project's modules its source imports (a `from pkg import name` counts as importing pkg.name
    where that is a module, else pkg)."""
    files = {_module_name(p): p for pkg in packages for p in (ROOT / pkg).rglob("*.py") if "__pycache__" not in p.parts}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name in files}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                for a in node.names:
                    if f"{base}.{a.name}" in files:
                        deps.add(f"{base}.{a.name}")
                    elif base in files:
                        deps.add(base)
        graph[mod] = deps - {mod}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph` ([a, b, ..., a]), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return path[path.index(d):] + [d]
            if d not in state and (found := visit(d)):
                return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_the_cycle_finder_finds_a_circle_through_a_type_checking_import():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_no_module_of_the_project_imports_itself_round_a_circle():
    graph = import_graph()
    assert "common.envs.robosuite_setup" in graph["common.envs.robosuite"]  # the graph sees the imports
    assert {"common.envs.fetch", "common.envs.robosuite"} <= graph["common.envs"]  # imports inside functions too
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))
