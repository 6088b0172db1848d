"""Mirror symmetry about a vertical plane (:mod:`miner_core.recon.symmetry`): exact mirror pairs, a naive
all-pairs reference, and the filter's default against the world's families and a lopsided shape."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from miner_core.geometry.cameras import look_at
from miner_core.recon.symmetry import (
    LEVEL_TOLERANCE,
    any_plane_asymmetry,
    cameras_up,
    horizontal_basis,
    mirror_asymmetry,
    point_asymmetry,
    reflect,
)
from miner_core.settings import Settings
from miner_core.synthetic.families import FAMILIES
from miner_core.synthetic.world import build_instance

UP = np.array([0.0, 1.0, 0.0])


def _naive_asymmetry(P: np.ndarray, c: np.ndarray, n: np.ndarray) -> float:
    """The module docstring's figure at one plane by all-pairs distances (no tree)."""
    Q = P - 2 * ((P - c) @ n)[:, None] * n
    D = np.linalg.norm(P[:, None, :] - Q[None, :, :], axis=-1)
    diag = np.linalg.norm(P.max(0) - P.min(0))
    return float((D.min(axis=0).mean() + D.min(axis=1).mean()) / 2 / diag)


def test_exact_mirror_pairs_give_zero_at_their_plane() -> None:
    rng = np.random.default_rng(0)
    up = np.array([0.1, 1.0, -0.2])
    a, b = horizontal_basis(up)
    n = np.cos(np.radians(37.0)) * a + np.sin(np.radians(37.0)) * b
    half = rng.normal(size=(200, 3))
    half = np.where((half @ n < 0)[:, None], reflect(half, np.zeros(3), n), half)  # one side of the plane
    P = np.concatenate([half, reflect(half, np.zeros(3), n)])
    P += np.array([2.0, -1.0, 0.5])  # off the origin: the plane goes through the centroid
    got = point_asymmetry(P, up)
    assert got.asymmetry == pytest.approx(0.0, abs=1e-6)
    assert got.azimuth_deg == pytest.approx(37.0, abs=0.05)
    assert abs(float(got.normal @ n)) == pytest.approx(1.0, abs=1e-6)
    assert float(got.normal @ up) == pytest.approx(0.0, abs=1e-9)


def test_the_figure_matches_the_all_pairs_reference_at_the_plane_found() -> None:
    rng = np.random.default_rng(1)
    P = rng.normal(size=(300, 3)) * [1.0, 0.5, 0.3]
    got = point_asymmetry(P, UP)
    assert got.asymmetry == pytest.approx(_naive_asymmetry(P, got.point, got.normal), rel=1e-9)
    # and no plane of a fine grid does better than the one found
    a, b = horizontal_basis(UP)
    grid = [_naive_asymmetry(P, got.point, np.cos(p) * a + np.sin(p) * b) for p in np.radians(np.arange(0, 180, 1.0))]
    assert got.asymmetry <= min(grid) + 1e-9


def lopsided() -> trimesh.Trimesh:
    """A bar with a block on one end and one corner and another below the other end: no mirror plane."""
    a = trimesh.creation.box(extents=(0.8, 0.4, 0.4))
    b = trimesh.creation.box(extents=(0.3, 0.5, 0.2))
    b.apply_translation([0.25, 0.45, 0.1])
    c = trimesh.creation.box(extents=(0.2, 0.2, 0.3))
    c.apply_translation([-0.3, -0.3, -0.15])
    return trimesh.util.concatenate([a, b, c])


LIMIT = float(Settings.model_fields["accept_max_asymmetry"].default)


@pytest.mark.parametrize("family", FAMILIES.names())
def test_the_default_accepts_every_family_turned_anyhow_and_rejects_a_lopsided_shape(family: str) -> None:
    mesh = build_instance(FAMILIES.get(family)(np.random.default_rng(3)), 0).solid
    turn = Rotation.from_euler("y", 23.0, degrees=True).as_matrix()  # about the up direction: any azimuth
    mesh.apply_transform(np.block([[turn, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    got = mirror_asymmetry(mesh, UP)
    assert got.asymmetry < 0.013 < LIMIT, got  # the sampling floor (two samplings of one surface)
    # the plane found is a mirror plane of the mesh: its vertices' mirror images lie on the mesh
    far = trimesh.proximity.closest_point(mesh, reflect(np.asarray(mesh.vertices), got.point, got.normal))[1]
    assert np.percentile(far, 90) < 0.01, np.percentile(far, 90)
    assert mirror_asymmetry(lopsided(), UP).asymmetry > LIMIT


def test_same_mesh_same_figure_and_bad_input_is_named() -> None:
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.3))
    a, b = mirror_asymmetry(box, UP), mirror_asymmetry(box, UP)
    assert (a.asymmetry, a.azimuth_deg) == (b.asymmetry, b.azimuth_deg)
    assert mirror_asymmetry(box, UP, seed=1).asymmetry != a.asymmetry  # the seed draws the samples
    with pytest.raises(ValueError, match="no faces"):
        mirror_asymmetry(trimesh.Trimesh(), UP)
    with pytest.raises(ValueError, match="coincide"):
        point_asymmetry(np.ones((5, 3)), UP)
    with pytest.raises(ValueError, match=r"\(N >= 2, 3\)"):
        point_asymmetry(np.ones((5, 2)), UP)


def test_without_an_up_direction_every_plane_is_searched() -> None:
    rng = np.random.default_rng(4)
    n = np.array([0.3, -0.8, 0.52])
    n /= np.linalg.norm(n)  # neither vertical nor horizontal
    half = rng.normal(size=(300, 3)) * [1.0, 0.6, 0.4]
    half = np.where((half @ n < 0)[:, None], reflect(half, np.zeros(3), n), half)
    P = np.concatenate([half, reflect(half, np.zeros(3), n)])
    got = any_plane_asymmetry(P)
    assert got.asymmetry == pytest.approx(0.0, abs=1e-5) and got.azimuth_deg is None
    assert abs(float(got.normal @ n)) == pytest.approx(1.0, abs=1e-6)
    assert point_asymmetry(P, None).asymmetry == got.asymmetry
    # the vertical planes of any up direction do no better than every plane
    assert point_asymmetry(P, UP).asymmetry >= got.asymmetry
    assert got.asymmetry == pytest.approx(_naive_asymmetry(P, got.point, got.normal), abs=1e-12)


def test_level_cameras_give_their_up_direction_and_rolled_ones_none() -> None:
    eyes = [np.array([3 * np.cos(a), 1.0, 3 * np.sin(a)]) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    R = np.stack([look_at(e, np.zeros(3), UP)[0] for e in eyes])
    assert cameras_up(R) == pytest.approx(UP, abs=1e-9)
    roll = np.radians(15.0)  # one view rolled about its axis by more than the tolerance (10 degrees)
    Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    rolled = R.copy()
    rolled[3] = Rz @ R[3]
    assert cameras_up(rolled) is None
    five = np.radians(5.0)  # within the tolerance: still level
    Rs = np.array([[np.cos(five), -np.sin(five), 0], [np.sin(five), np.cos(five), 0], [0, 0, 1]])
    small = R.copy()
    small[3] = Rs @ R[3]
    assert cameras_up(small) is not None and LEVEL_TOLERANCE == pytest.approx(np.sin(np.radians(10.0)))
