"""No function in ``miner_core`` is longer than ``MAX_LINES`` lines, except today's offenders on ``LONG``: a
ratchet (issue 18). A listed function may not grow beyond its recorded length; once it is split to
``MAX_LINES`` lines or fewer (or removed) its entry must go, so that the list only ever shrinks.

Length is ``end_lineno - lineno + 1`` of the ``def`` (decorators not counted), for functions and methods,
nested ones included. Names are ``module:qualname``, with ``<locals>`` for nested functions as in Python's
``__qualname__`` (``miner_core.x:outer.<locals>.inner``, ``miner_core.x:Class.method``).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "miner_core"
MAX_LINES = 80

# function -> its length when it was listed; do not add to this list: split the function instead
LONG = {
    "miner_core.bench_features:bench_features": 89,
    "miner_core.bench_real:bench_real": 87,
    "miner_core.bench_service:run_service_bench": 91,
    "miner_core.catalogue.migrations.versions.0001_initial:upgrade": 104,
    "miner_core.features.onnx_dinov2:dinov2_state_dict_from_onnx": 91,
    "miner_core.geometry.factorization:rigid_factorization": 92,
    "miner_core.mining:file_run": 92,
    "miner_core.recon.cluster:reconstruct_cluster": 188,
    "miner_core.render.rasterize:rasterize": 87,
}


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
    over = {name: n for name, n in function_lengths().items() if n > MAX_LINES and name not in LONG}
    assert not over, f"functions longer than {MAX_LINES} lines (split them into named steps): {over}"


def test_listed_functions_do_not_grow() -> None:
    lengths = function_lengths()
    grown = {name: (limit, lengths[name]) for name, limit in LONG.items() if lengths.get(name, 0) > limit}
    assert not grown, f"listed functions grew beyond their recorded length (recorded, now): {grown}"


def test_no_stale_entries() -> None:
    lengths = function_lengths()
    stale = {name: lengths.get(name) for name in LONG if lengths.get(name, 0) <= MAX_LINES}
    assert not stale, (
        f"remove these from LONG: now {MAX_LINES} lines or fewer, or gone (length now, None when gone): {stale}"
    )
