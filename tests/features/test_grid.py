"""The patch grid: shape, cell centres and per-cell means against direct computation."""

from __future__ import annotations

import numpy as np

from miner_core.features.grid import cell_centres, cell_means, grid_shape


def test_shape_and_centres() -> None:
    assert grid_shape(224, 224, 8, 4) == (55, 55)
    assert grid_shape(224, 160, 16, 16) == (14, 10)
    np.testing.assert_allclose(cell_centres(np.array([0, 1, 54]), 8, 4), [3.5, 7.5, 219.5])


def test_cell_means_match_a_loop() -> None:
    a = np.random.default_rng(0).normal(size=(20, 17, 3))
    got = cell_means(a, 6, 3)
    h, w = grid_shape(20, 17, 6, 3)
    assert got.shape == (h, w, 3)
    for r in range(h):
        for c in range(w):
            np.testing.assert_allclose(got[r, c], a[r * 3 : r * 3 + 6, c * 3 : c * 3 + 6].mean(axis=(0, 1)), atol=1e-12)
    np.testing.assert_allclose(cell_means(a[..., 0], 6, 3), got[..., 0])
