"""miner_core.bench.runner: every listed suite resolves to its function, an unknown one names the valid
ones, and ``shapeminer bench --help`` lists every suite."""

from __future__ import annotations

import inspect

import pytest
import typer

from miner_core.bench.runner import SUITES, suite_function
from miner_core.errors import UnknownNameError


@pytest.mark.parametrize("name", SUITES.names())
def test_every_suite_resolves_to_a_function_of_its_module(name: str) -> None:
    fn = suite_function(name)
    module, function = SUITES.get(name).split(":")
    assert callable(fn) and fn.__module__ == module and fn.__name__ == function
    # a suite runs with no arguments: every parameter has a default
    assert all(p.default is not inspect.Parameter.empty for p in inspect.signature(fn).parameters.values())


def test_an_unknown_suite_names_the_valid_ones() -> None:
    with pytest.raises(UnknownNameError, match="geometry"):
        suite_function("nonsense")


def test_the_bench_command_lists_every_suite() -> None:
    from miner_core.cli import app

    group = typer.main.get_command(app)
    bench = group.commands["bench"]  # type: ignore[attr-defined]
    help_text = next(p.help for p in bench.params if p.name == "suite")
    listed = {w.strip(" .") for w in help_text.split(":", 1)[1].split("(")[0].split("|")}
    assert listed == set(SUITES.names())
