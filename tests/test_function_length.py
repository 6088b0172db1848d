"""No function in ``miner_core`` is longer than ``MAX_LINES`` lines (under 80): a function that does
several things is split into named steps (issue 18; the last offenders were split and the allow-list is
gone).

Length is ``end_lineno - lineno + 1`` of the ``def`` (decorators not counted), for functions and methods,
nested ones included. Names are ``module:qualname``, with ``<locals>`` for nested functions as in Python's
``__qualname__`` (``miner_core.x:outer.<locals>.inner``, ``miner_core.x:Class.method``).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "miner_core"
MAX_LINES = 79


def _lengths(tree: ast.AST, module: str) -> dict[str, int]:
    out: dict[str, int] = {}

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                name = f"{module}:{prefix}{child.name}"
                assert child.end_lineno is not None
                out[name] = max(out.get(name, 0), child.end_lineno - child.lineno + 1)
                walk(child, f"{prefix}{child.name}.<locals>.")
            elif isinstance(child, ast.ClassDef):
                walk(child, f"{prefix}{child.name}.")
            else:
                walk(child, prefix)

    walk(tree, "")
    return out


def function_lengths() -> dict[str, int]:
    """Every function and method of the package (nested ones included) by ``module:qualname``."""
    out: dict[str, int] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        for name, n in _lengths(ast.parse(path.read_text(), filename=str(path)), module).items():
            out[name] = max(out.get(name, 0), n)
    return out


def test_lengths_are_measured() -> None:
    lengths = function_lengths()
    assert "miner_core.synthetic.world:generate_world" in lengths
    assert "miner_core.acquire.download:Report.save" in lengths  # methods are measured


def test_no_function_is_longer_than_the_limit() -> None:
    over = {name: n for name, n in function_lengths().items() if n > MAX_LINES}
    assert not over, f"functions longer than {MAX_LINES} lines (split them into named steps): {over}"
