"""Chamfer distance and F-score against closed forms and a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import cdist

from miner_core.metrics.pointcloud import fscore, nearest_distances, point_metrics, sample_surface
from miner_core.metrics.shape import evaluate_shape


def sphere(r: float) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=5, radius=r)


class TestNearest:
    @settings(max_examples=25, deadline=None)
    @given(st.integers(1, 60), st.integers(1, 60), st.integers(0, 10_000))
    def test_matches_brute_force(self, n: int, m: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
        np.testing.assert_allclose(nearest_distances(a, b), cdist(a, b).min(1), rtol=1e-12)

    def test_chamfer_definition(self) -> None:
        rng = np.random.default_rng(0)
        a, b = rng.normal(size=(50, 3)), rng.normal(size=(70, 3))
        d = cdist(a, b)
        m = point_metrics(a, b, taus=(0.5,))
        ref = (d.min(1).mean() + d.min(0).mean()) / 2
        assert m.chamfer == pytest.approx(ref) and m.chamfer_sum == pytest.approx(2 * ref)
        p, r = np.mean(d.min(1) < 0.5), np.mean(d.min(0) < 0.5)
        assert m.f1[0.5] == pytest.approx(2 * p * r / (p + r))

    def test_empty_raises(self) -> None:
        with pytest.raises(ValueError):
            point_metrics(np.zeros((0, 3)), np.zeros((3, 3)))
        assert fscore(0.0, 0.0) == 0.0


class TestConcentricSpheres:
    @pytest.mark.parametrize(("r1", "r2"), [(0.5, 0.52), (0.5, 0.6), (0.4, 0.55), (0.5, 0.5)])
    def test_chamfer_is_radius_gap(self, r1: float, r2: float) -> None:
        a, b = sample_surface(sphere(r1), 10_000, seed=1), sample_surface(sphere(r2), 10_000, seed=2)
        m = point_metrics(a, b)
        # No NN distance is below the radius gap (up to the icosphere's facet sag); the excess is the
        # tangential gap to the nearest sample, at most the mean NN spacing of a Poisson sample on the
        # larger sphere, 1 / (2 sqrt(density)) with density = n / (4 pi r^2).
        spacing = 1.0 / (2.0 * np.sqrt(10_000 / (4 * np.pi * max(r1, r2) ** 2)))
        assert abs(r1 - r2) - 1e-3 <= m.chamfer <= abs(r1 - r2) + 1.1 * spacing

    def test_f1_one_below_tau_zero_well_above(self) -> None:
        inner = sample_surface(sphere(0.5), 10_000, seed=1)
        assert point_metrics(inner, sample_surface(sphere(0.52), 10_000, seed=2)).f1[0.05] == 1.0
        assert point_metrics(inner, sample_surface(sphere(0.65), 10_000, seed=2)).f1[0.05] == 0.0

    def test_evaluate_normalises_by_ground_truth(self) -> None:
        # GT sphere r2 has longest side 2 r2: the normalised gap is |r1 - r2| / (2 r2)
        m = evaluate_shape(sphere(0.5), sphere(0.6), align=False)
        assert m.cd == pytest.approx(0.1 / 1.2, abs=0.006)
        assert m.f1_at[0.1] == 1.0 and m.f1_at[0.05] == 0.0
