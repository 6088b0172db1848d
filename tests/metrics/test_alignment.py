"""CPD similarity alignment recovers known transforms."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from miner_core.metrics.alignment import align_multistart, cpd_similarity, cube_rotations
from miner_core.metrics.shape import evaluate_shape
from miner_core.synthetic.families import FAMILIES
from miner_core.synthetic.world import build_instance


def test_cube_rotations_are_the_24_proper_ones() -> None:
    rs = cube_rotations()
    assert len(rs) == 24
    assert len({r.tobytes() for r in rs}) == 24
    for r in rs:
        np.testing.assert_allclose(r @ r.T, np.eye(3))
        assert np.linalg.det(r) == pytest.approx(1.0)


class TestCPD:
    def test_recovers_small_similarity_exactly(self) -> None:
        rng = np.random.default_rng(0)
        X = rng.normal(size=(200, 3)) * [1.0, 0.6, 0.3]
        R = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
        s, t = 1.3, np.array([0.2, -0.4, 0.1])
        Y = (X - t) @ R / s  # so that s R y + t = x
        res = cpd_similarity(X, Y, max_iter=200, tol=1e-12)
        np.testing.assert_allclose(res.transform.R, R, atol=1e-5)
        assert res.transform.s == pytest.approx(s, rel=1e-5)
        np.testing.assert_allclose(res.transform.t, t, atol=1e-5)
        np.testing.assert_allclose(res.transform.apply(Y), X, atol=1e-4)

    def test_multistart_undoes_large_rotation(self) -> None:
        rng = np.random.default_rng(1)
        X = rng.normal(size=(400, 3)) * [1.0, 0.5, 0.25]
        R = Rotation.from_euler("xyz", [150, -60, 100], degrees=True).as_matrix()
        Y = 0.5 * X @ R.T + [3.0, 1.0, -2.0]
        res = align_multistart(X, Y, n_coarse=200, n_fine=400)
        assert res.chamfer < 1e-3
        np.testing.assert_allclose(res.transform.apply(Y), X, atol=1e-3)


@pytest.mark.parametrize("family", ["chair", "table", "mug"])
def test_mesh_against_transformed_copy(family: str) -> None:
    """A mesh against a rotated, scaled, shifted copy: after alignment CD < 0.02 and F1 >= 0.99."""
    mesh = build_instance(FAMILIES.get(family)(np.random.default_rng(4)), 0).mesh
    moved: trimesh.Trimesh = mesh.copy()
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=7).as_matrix() * 2.5
    T[:3, 3] = [1.0, -3.0, 0.5]
    moved.apply_transform(T)
    m = evaluate_shape(moved, mesh, align=True)
    assert m.cd < 0.02
    assert m.f1 >= 0.99
    unaligned = evaluate_shape(moved, mesh, align=False)
    assert unaligned.f1 < 0.5
