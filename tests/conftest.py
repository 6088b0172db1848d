"""Shared fixtures: small synthetic worlds written once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from miner_core.scene import Scene, load_scene
from miner_core.synthetic.families import FAMILIES
from miner_core.synthetic.world import SynthConfig, generate_world


@pytest.fixture(scope="session")
def world_all_families(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    """Every family once, 3 views each, 96 px, seed 5."""
    out = tmp_path_factory.mktemp("world_all")
    generate_world(SynthConfig(shapes=len(FAMILIES), views=3, size=96, seed=5), out)
    return load_scene(out)


@pytest.fixture(scope="session")
def world_oracle(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    """Three instances with 8 views each at 96 px: enough views for a meaningful visual hull."""
    out = tmp_path_factory.mktemp("world_oracle")
    generate_world(SynthConfig(shapes=3, views=8, size=96, seed=2, families=["chair", "table", "stool"]), out)
    return load_scene(out)


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file below ``root`` by relative path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
