"""The package's layout: every module and function of ``mole_jax/`` stays small enough to
read (issue 23: no module over ~600 lines, no function over ~80), but for the entries of
`ALLOWED`, each with its reason. (The sweep package's import graph:
``tests/test_sweep_layout.py``.)"""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "mole_jax"
MODULES = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80  # code lines, after the docstring

#: What may exceed the limits, by module path (relative to ``mole_jax/``), or
#: ``path::function``, and why. Tables of data are allowed; code waiting to be split is
#: named as such, so that the list shrinks rather than grows.
ALLOWED: dict[str, str] = {}


def _function_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """A function's length in lines, from its first statement after the docstring."""
    body = node.body
    first = body[1] if ast.get_docstring(node) and len(body) > 1 else body[0]
    return node.end_lineno - first.lineno + 1


def _oversized(path: pathlib.Path) -> list[tuple[str, int]]:
    """``(name, lines)`` of the module (name ``""``) and of each function of ``path``
    over the limits."""
    text = path.read_text()
    out = []
    if len(text.splitlines()) > MAX_MODULE_LINES:
        out.append(("", len(text.splitlines())))
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            if (n := _function_lines(node)) > MAX_FUNCTION_LINES:
                out.append((node.name, n))
    return out


def _name(path: pathlib.Path, function: str) -> str:
    rel = path.relative_to(PACKAGE).as_posix()
    return f"{rel}::{function}" if function else rel


@pytest.mark.parametrize("path", MODULES, ids=[p.relative_to(PACKAGE).as_posix() for p in MODULES])
def test_modules_and_functions_are_small(path):
    over = [(_name(path, f), n) for f, n in _oversized(path)]
    assert [(name, n) for name, n in over if name not in ALLOWED] == []


def test_the_allowances_are_needed():
    """Every entry of `ALLOWED` names something that exists and still exceeds a limit
    (once split, it leaves the list)."""
    over = {_name(p, f) for p in MODULES for f, _ in _oversized(p)}
    assert sorted(set(ALLOWED) - over) == []


def test_the_check_can_fail(tmp_path):
    long = tmp_path / "long.py"
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES + 1))
    long.write_text(f'def f():\n    """Doc."""\n{body}' + "\n" * MAX_MODULE_LINES)
    assert _oversized(long) == [
        ("", MAX_MODULE_LINES + MAX_FUNCTION_LINES + 3),
        ("f", MAX_FUNCTION_LINES + 1),
    ]
