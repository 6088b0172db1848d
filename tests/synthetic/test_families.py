"""Procedural families: proportions and variants differ within a family."""

from __future__ import annotations

import numpy as np
import pytest

from miner_core.synthetic.families import FAMILIES
from miner_core.synthetic.world import build_instance


@pytest.mark.parametrize("name", FAMILIES.names())
class TestFamily:
    def test_instances_differ(self, name: str) -> None:
        fn = FAMILIES.get(name)
        extents = [build_instance(fn(np.random.default_rng(s)), 0).mesh.extents for s in range(12)]
        variants = {repr(sorted(fn(np.random.default_rng(s)).variant.items())) for s in range(12)}
        # normalised (longest side 1) yet different proportions, and more than one discrete variant
        assert np.allclose([e.max() for e in extents], 1.0)
        assert np.std([e / e.max() for e in extents], axis=0).max() > 0.02
        assert len(variants) >= 2

    def test_parts_named_and_nonempty(self, name: str) -> None:
        spec = FAMILIES.get(name)(np.random.default_rng(0))
        names = [p.name for p in spec.parts]
        assert len(names) == len(set(names)) >= 2
        assert all(len(p.mesh.faces) > 0 and p.mesh.area > 0 for p in spec.parts)


def test_at_least_five_families() -> None:
    assert len(FAMILIES) >= 5
