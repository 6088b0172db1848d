"""Run names: one rule at every entry point, and a run folder that cannot leave ``data_dir/runs``."""

from __future__ import annotations

from pathlib import Path

import pytest

from miner_core.errors import InputError
from miner_core.pipeline.run_names import check_run_name, default_run_name, run_dir, slug


@pytest.mark.parametrize("name", ["e2e", "chair-2026-12-14", "Run_1.v2", "a" * 200])
def test_safe_names_pass(name: str, tmp_path: Path) -> None:
    assert check_run_name(name) == name
    d = run_dir(tmp_path, name)
    assert d.parent == tmp_path / "runs" and d.resolve().is_relative_to((tmp_path / "runs").resolve())


@pytest.mark.parametrize(
    "name", ["", "..", "../..", "a/../../b", "a/b", "/etc", ".hidden", "a..b", "a b", "a\nb", "-x", "a" * 201, "ü"]
)
def test_unsafe_names_are_refused_naming_the_input(name: str, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="run name"):
        run_dir(tmp_path, name)


def test_prompt_slugs_make_safe_names() -> None:
    assert slug("  Red Chair / ../../etc ") == "red-chair-etc"
    for prompt in ("Godzilla", "../..", "   ", "chair, wooden (antique)"):
        assert check_run_name(default_run_name(prompt))
