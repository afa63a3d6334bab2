"""The sweep package's layout: its modules import one another without a cycle. (Module
and function sizes, for the whole package: ``tests/test_layout.py``.)"""

import ast
import pathlib

SWEEP = pathlib.Path(__file__).resolve().parents[1] / "mole_jax" / "_sweep"
MODULES = sorted(SWEEP.glob("*.py"))


def _sibling_imports(path: pathlib.Path) -> set[str]:
    """The modules of the package that ``path`` imports, at any level (a function's
    import is as much a dependency as the module's own)."""
    deps = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                deps.add(node.module.split(".")[0])
            else:
                deps |= {a.name for a in node.names}
    return deps - {path.stem}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` (module -> the modules it imports), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state and (found := visit(d)):
                return found
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_cycle():
    graph = {p.stem: _sibling_imports(p) for p in MODULES if p.stem != "__init__"}
    assert graph["_distributed"] >= {"_store", "_prepare"}  # the Dask task lives there
    assert "_sweep" not in graph["_store"] and "_sweep" not in graph["_distributed"]
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
    assert _cycle({**graph, "_store": graph["_store"] | {"_sweep"}})  # the check can fail
