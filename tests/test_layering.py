"""The import structure of ``miner_core`` (docs/design.md, "Layout"): every import points down the layers
below or stays inside its own area; no import cycle between modules; no module imports another module's
private name; ``miner_core`` never imports Prefect or ``flows``.

Every ``import`` statement counts: module-level, inside functions and under ``TYPE_CHECKING``. The checks
parse the source (``ast``) and import nothing.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# top to bottom; an area may import the areas of the rows below it, never its own row's other areas or a
# row above. An area is a subpackage or module of miner_core, or a module of one (the most specific wins).
LAYERS: list[list[str]] = [
    ["cli"],
    ["bench"],
    ["service"],
    ["pipeline"],
    ["evaluation"],
    ["synthetic"],
    ["recon", "acquire", "catalogue", "pretrained.fetch"],
    ["features", "store"],
    ["render", "metrics", "settings", "pretrained.catalog"],
    ["geometry", "io"],
    ["registry"],
    ["errors"],
    [""],  # miner_core/__init__.py: the version
]
RANK = {area: len(LAYERS) - i for i, row in enumerate(LAYERS) for area in row}


@dataclass(frozen=True)
class Edge:
    """``importer`` imports ``target`` (a module of miner_core) at ``line``; ``names`` are the names taken."""

    importer: str
    target: str
    line: int
    names: tuple[str, ...]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(package: str) -> dict[str, Path]:
    return {module_name(p): p for p in sorted((ROOT / package).rglob("*.py"))}


ALL = {**modules("miner_core"), **modules("flows")}


def edges(name: str, path: Path) -> list[Edge]:
    """The imports of module ``name`` whose target is a miner_core or flows module (``from pkg import sub``
    is an edge to the submodule ``pkg.sub`` when it is one)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [Edge(name, a.name, node.lineno, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against the importer's package
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append(Edge(name, sub, node.lineno, ()) if sub in ALL else Edge(name, base, node.lineno, (a.name,)))
    return [e for e in out if e.target in ALL or e.target.split(".")[0] in ("miner_core", "flows", "prefect")]


EDGES = [e for name, path in ALL.items() for e in edges(name, path)]


def area(module: str) -> str:
    """The most specific area of :data:`LAYERS` that holds ``module`` (a miner_core module)."""
    rest = module.removeprefix("miner_core").removeprefix(".")
    parts = rest.split(".") if rest else []
    for n in range(len(parts), -1, -1):
        if ".".join(parts[:n]) in RANK:
            return ".".join(parts[:n])
    raise AssertionError(f"{module} is in no layer: add its area to LAYERS in {__file__}")


def test_every_module_has_a_layer() -> None:
    for name in ALL:
        if name.startswith("miner_core"):
            area(name)


def layer_violations(es: list[Edge]) -> list[str]:
    """The imports among ``es`` that point up the layers or sideways to another area of the same row."""
    bad = []
    for e in es:
        if not (e.importer.startswith("miner_core") and e.target.startswith("miner_core")):
            continue
        a, b = area(e.importer), area(e.target)
        if a != b and RANK[b] >= RANK[a]:
            bad.append(f"{e.importer}:{e.line} imports {e.target} ({a!r} may not import {b!r})")
    return bad


def private_imports(es: list[Edge]) -> list[str]:
    """The imports among ``es`` that take a private name (``_x``, not ``__x__``) from another module."""
    return [
        f"{e.importer}:{e.line} imports {n} from {e.target}"
        for e in es
        for n in e.names
        if n.startswith("_") and not n.startswith("__") and e.target != e.importer
    ]


def test_imports_point_down_the_layers() -> None:
    bad = layer_violations(EDGES)
    assert not bad, "\n".join(bad)


def test_miner_core_never_imports_prefect_or_flows() -> None:
    bad = [
        f"{e.importer}:{e.line} imports {e.target}"
        for e in EDGES
        if e.importer.startswith("miner_core") and e.target.split(".")[0] in ("prefect", "flows")
    ]
    assert not bad, "\n".join(bad)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_cycles_finds_a_cycle_and_only_cycles() -> None:
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e2"}, "e2": set()}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_between_modules() -> None:
    graph: dict[str, set[str]] = {name: set() for name in ALL}
    for e in EDGES:
        if e.target in ALL and e.target != e.importer:
            graph[e.importer].add(e.target)
    assert cycles(graph) == []


def private_attributes(name: str, path: Path) -> list[str]:
    """Uses in module ``name`` of a private attribute (``mod._x``) of another miner_core or flows module
    that it imported (``import a.b as mod``, ``from a import b as mod``)."""
    tree = ast.parse(path.read_text(), str(path))
    bound: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            bound |= {a.asname: a.name for a in node.names if a.asname and a.name in ALL}
        elif isinstance(node, ast.ImportFrom) and node.module:
            subs = {(a.asname or a.name): f"{node.module}.{a.name}" for a in node.names}
            bound |= {k: v for k, v in subs.items() if v in ALL}
    return [
        f"{name}:{node.lineno} uses {node.attr} of {bound[node.value.id]}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Name)
        and node.value.id in bound
        and bound[node.value.id] != name
        and node.attr.startswith("_")
        and not node.attr.startswith("__")
    ]


def test_no_private_name_crosses_modules() -> None:
    bad = private_imports(EDGES) + [m for name, path in ALL.items() for m in private_attributes(name, path)]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    "source, caught",
    [
        ("from miner_core.cli.app import app\n", ["layer"]),  # up
        ("def f():\n    from miner_core.recon.optimize import ReconConfig\n", ["layer"]),  # sideways, in a function
        ("from miner_core.acquire.retry import _jitter\n", ["private"]),  # same area, private name
        ("from miner_core.acquire import retry as r\nr._jitter()\n", ["private"]),  # a private attribute
        ("from miner_core.io.images import read_rgb\nfrom miner_core.acquire import retry\n", []),  # down; own area
    ],
)
def test_the_checks_catch_what_they_forbid(tmp_path: Path, source: str, caught: list[str]) -> None:
    """The checks on a module written for the test, parsed as if it were ``miner_core/acquire/probe.py``."""
    probe = tmp_path / "probe.py"
    probe.write_text(source)
    es = edges("miner_core.acquire.probe", probe)
    assert es, "the probe's imports were not read"
    private = private_imports(es) + private_attributes("miner_core.acquire.probe", probe)
    found = (["layer"] if layer_violations(es) else []) + (["private"] if private else [])
    assert found == caught
